"""The per-sample noise of the two channels, one typed model for every command that needs it.

`ChannelNoise` holds what a fit estimates about the noise of (z_x, z_y) [output units]:

- white noise per sample: σ_x, σ_y and their correlation ρ (seed Fig. 5, eq. 17), at the sampling
  rate f_s [Hz];
- bias drift per channel (optional): a Gauss–Markov process of standard deviation σ_d [output] and
  correlation time τ [s] (`gyroid.drift`), estimated by REML from the scatter of the plateau means.

Design (`gyroid.design`), schedules (`gyroid.schedule`), the Kalman filter and the zero-search virtual
gyro take this one type, so they all see the noise the fit saw.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np


class ChannelNoise(NamedTuple):
    """Noise of (z_x, z_y): white σ [output] and ρ [1] per sample at f_s [Hz], plus Gauss–Markov drift."""

    sigma_x: float
    sigma_y: float
    rho: float
    sample_rate_hz: float
    drift_sigma_x: float = 0.0
    drift_tau_x_s: float = 0.0
    drift_sigma_y: float = 0.0
    drift_tau_y_s: float = 0.0

    def covariance(self) -> np.ndarray:
        """Per-sample covariance Σ of (z_x, z_y) [output²]: [[σ_x², ρσ_xσ_y], [ρσ_xσ_y, σ_y²]]."""
        c = self.rho * self.sigma_x * self.sigma_y
        return np.array([[self.sigma_x**2, c], [c, self.sigma_y**2]])

    def sum_variance(self):
        """Variance of z_x + z_y per sample, σ_x² + σ_y² + 2ρσ_xσ_y [output²] (the sum channel, eq. 16)."""
        return self.sigma_x**2 + self.sigma_y**2 + 2 * self.rho * self.sigma_x * self.sigma_y

    def difference_variance(self):
        """Variance of z_y − z_x per sample, σ_x² + σ_y² − 2ρσ_xσ_y [output²] (eq. 17 before scaling)."""
        return self.sigma_x**2 + self.sigma_y**2 - 2 * self.rho * self.sigma_x * self.sigma_y

    @property
    def has_drift(self) -> bool:
        return self.drift_sigma_x > 0 or self.drift_sigma_y > 0

    @classmethod
    def from_fit_section(cls, noise: dict, sample_rate_hz: float) -> "ChannelNoise":
        """From the ``noise`` section of fit.json (KeyError/TypeError when it lacks σ_x, σ_y or ρ)."""
        d = noise.get("drift") or {}
        return cls(float(noise["sigma_x"]), float(noise["sigma_y"]), float(noise["rho"]), float(sample_rate_hz),
                   float(d.get("sigma_x", 0.0)), float(d.get("tau_x_s", 0.0)),
                   float(d.get("sigma_y", 0.0)), float(d.get("tau_y_s", 0.0)))
