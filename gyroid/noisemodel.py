"""The per-sample noise of the two channels, one typed model for every command that needs it.

`ChannelNoise` holds what a fit estimates about the noise of (z_x, z_y) [output units]:

- white noise per sample: σ_x, σ_y and their correlation ρ (seed Fig. 5, eq. 17), at the sampling
  rate f_s [Hz];
- bias drift per channel (optional): a flicker (1/f) floor F [output, Allan deviation] and a random-walk
  density q [output/√s] (`gyroid.drift`), estimated from the within-plateau samples and the plateau means.

Design (`gyroid.design`), schedules (`gyroid.schedule`), the Kalman filter and the zero-search virtual
gyro take this one type, so they all see the noise the fit saw.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np


class ChannelNoise(NamedTuple):
    """Noise of (z_x, z_y): white σ [output] and ρ [1] per sample at f_s [Hz], plus flicker and random walk."""

    sigma_x: float
    sigma_y: float
    rho: float
    sample_rate_hz: float
    flicker_x: float = 0.0
    rw_x: float = 0.0
    flicker_y: float = 0.0
    rw_y: float = 0.0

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
        return max(self.flicker_x, self.rw_x, self.flicker_y, self.rw_y) > 0

    def allan_variance(self, tau_s, channel: str = "x"):
        """Allan variance of one channel at averaging time τ [s]: σ²/(f_s τ) + 2 ln 2 · h₋₁ + q²τ/3, i.e.
        white (h₀ = 2σ²/f_s), flicker (2 ln 2 · h₋₁ = F²) and random walk (h₋₂ = q²/4π²)."""
        tau = np.asarray(tau_s, dtype=np.float64)
        sigma, f, q = ((self.sigma_x, self.flicker_x, self.rw_x) if channel == "x"
                       else (self.sigma_y, self.flicker_y, self.rw_y))
        return sigma**2 / (self.sample_rate_hz * tau) + f**2 + q**2 * tau / 3.0

    @classmethod
    def from_fit_section(cls, noise: dict, sample_rate_hz: float) -> "ChannelNoise":
        """From the ``noise`` section of fit.json (KeyError/TypeError when it lacks σ_x, σ_y or ρ)."""
        d = noise.get("drift") or {}
        return cls(float(noise["sigma_x"]), float(noise["sigma_y"]), float(noise["rho"]), float(sample_rate_hz),
                   *(float(d.get(k, 0.0)) for k in ("flicker_x", "rw_x", "flicker_y", "rw_y")))
