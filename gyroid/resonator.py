"""A differentiable resonator simulator (JAX, `lax.scan`): the 2-D pendulum model with closed loops.

Equations of motion (docs/physics.md §2, seed eq. 3 with misprint 1 fixed), mechanical coordinates q = (x, y):

    q̈ + (C + Γ) q̇ + K q = f,     Γ = [[0, −2kΩ], [2kΩ, 0]]  (Ω in rad/s),

    C = [[2/τ + h cos 2θ_τ, h sin 2θ_τ], [h sin 2θ_τ, 2/τ − h cos 2θ_τ]],  2/τ = 1/τ₁ + 1/τ₂, h = 1/τ₁ − 1/τ₂,
    K = [[ω² − ωΔω cos 2θ_ω, −ωΔω sin 2θ_ω], [−ωΔω sin 2θ_ω, ω² + ωΔω cos 2θ_ω]],  ωΔω = (ω₁² − ω₂²)/2,
    ω² = (ω₁² + ω₂²)/2.

τ₁, τ₂ are amplitude time constants (amplitude falls by e), so free decay follows expm(−C t/2).
Pickoffs read x_o = P_x x and y_o = P_y y. The loops act on those signals only.

Reference and demodulation. The reference phase is φ = ω_r t, with ω_r = ω. A signal s has the
slow components S_s = ⟨2 s sin φ⟩ and S_c = ⟨2 s cos φ⟩: in-phase with the motion, and in
quadrature. ⟨·⟩ is two cascaded first-order low-passes with time constant τ_d each. One stage leaves
a 2ω ripple of 1/(2ωτ_d); fed back through the high-gain amplitude loops, it acts as a
displacement-phase force and shows up as spurious quadrature.

Closed loops for the differential mode, after seed eqs. (4)–(7):
- the amplitude and angle loops hold X_s = a cos 2θ and Y_s = a sin 2θ, with θ the commanded
  *electrical* angle of the pickoff signals. Each is a PI loop whose output u is a force amplitude in
  phase with the velocity, f = u cos φ;
- the quadrature loops null X_c and Y_c with a force in phase with the displacement, f = v sin φ.
  This is the stiffness control K_f of eq. (4), which trims the frequencies to ω_r (eq. 7);
- the outputs are the demodulated velocity-phase drives, normalised to the model's output units:
  z_x = u_x P_x P_y/(ω_r a), z_y = u_y P_x P_y/(ω_r a).

Force-rebalance mode is the same loops at θ = 0. Whole-angle mode drops the angle loops: an
energy loop applies isotropic velocity feedback f = g(t) (ẋ_o/P_x, ẏ_o/P_y) with g adapted to hold
the amplitude, a quadrature loop nulls the ellipticity of the wave (`_whole_angle_control`), and the
wave precesses freely. Ring-down switches every force off.

What the steady state gives (averaging the loops; tests/test_resonator.py checks it): with the
electrical angle held, the mechanical amplitudes are (a cos 2θ/P_x, a sin 2θ/P_y). So

    z_x = P_y d_xx cos 2θ + P_x (d_xy − 2kΩ) sin 2θ,    z_y = P_y (d_xy + 2kΩ) cos 2θ + P_x d_yy sin 2θ.

That is seed eq. (12) with **D_x = P_y and D_y = P_x**. The paper's "D" of the cos 2θ terms is the
*other* pickoff gain, because a larger x pickoff gain means less x motion for the same electrical
amplitude. So tan 2θ_MK = D_x/D_y = P_y/P_x is the electrical angle of equal mechanical motion,
mechanically θ = 22.5°. The physical d_xx, d_yy, d_xy and k enter unchanged.

Forcer gains: the loops output drive signals u, and the force is G·u per axis (``g_x``, ``g_y``).
The outputs are the drives, so z_x carries an extra 1/G_x and z_y an extra 1/G_y. The six products
absorb these channel scales, and the constraint D_y d_xy/D_x d_xy = k_D_y/k_D_x still holds, so
turntable fits are unaffected. Absolute values are not: products divided by ring-down d's are then off
by G_y/G_x. With G_x = G_y = G, every output scales by 1/G, which is the same as a common change of D.
`model_gains` reports the eq. (12) parameters for G_x = G_y.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from ._jax import jax, jnp
from .constants import DEG


class Resonator(NamedTuple):
    """Physical parameters: frequencies [Hz], amplitude time constants [s], axis angles [°], k, pickoff gains."""

    f_hz: float = 100.0            # mean resonant frequency, ω = 2π f
    df_hz: float = 0.0             # frequency split f₁ − f₂
    theta_omega_deg: float = 0.0   # axis of f₁ (minimum stiffness axis convention of the seed: θ_ω)
    tau1_s: float = 0.5            # shortest amplitude decay time
    tau2_s: float = 0.6            # longest amplitude decay time
    theta_tau_deg: float = 0.0     # axis of τ₁ (the most damped axis)
    k: float = 0.6                 # Coriolis coupling of seed eq. (3)
    p_x: float = 1.0               # pickoff gains [output per unit displacement]
    p_y: float = 1.0
    g_x: float = 1.0               # forcer gains: force per unit drive (the electronics assumes 1)
    g_y: float = 1.0


def damping_matrix(r: Resonator):
    """C of the module docstring [1/s]: d_xx, d_xy, d_yy from τ₁, τ₂, θ_τ (docs/physics.md §2)."""
    two_tau = 1.0 / r.tau1_s + 1.0 / r.tau2_s
    h = 1.0 / r.tau1_s - 1.0 / r.tau2_s
    c, s = jnp.cos(2 * r.theta_tau_deg * DEG), jnp.sin(2 * r.theta_tau_deg * DEG)
    return jnp.array([[two_tau + h * c, h * s], [h * s, two_tau - h * c]])


def stiffness_matrix(r: Resonator):
    """K of the module docstring [1/s²] from f, Δf and θ_ω (docs/physics.md §2, standard form)."""
    w1 = 2 * jnp.pi * (r.f_hz + 0.5 * r.df_hz)
    w2 = 2 * jnp.pi * (r.f_hz - 0.5 * r.df_hz)
    w2m = 0.5 * (w1**2 + w2**2)
    wdw = 0.5 * (w1**2 - w2**2)
    c, s = jnp.cos(2 * r.theta_omega_deg * DEG), jnp.sin(2 * r.theta_omega_deg * DEG)
    return jnp.array([[w2m - wdw * c, -wdw * s], [-wdw * s, w2m + wdw * c]])


def model_gains(r: Resonator) -> dict:
    """The parameters of seed eq. (12) that this resonator realises (module docstring): SI, D_x = P_y/G,
    D_y = P_x/G; a `ValueError` when G_x ≠ G_y (then no single (D_x, D_y) describes both channels)."""
    if r.g_x != r.g_y:
        raise ValueError("forcer gains differ: the channels carry 1/G_x and 1/G_y, not one pair (D_x, D_y)")
    C = np.asarray(damping_matrix(r))
    return {"k": r.k, "D_x": r.p_y / r.g_x, "D_y": r.p_x / r.g_x, "d_xx": C[0, 0], "d_yy": C[1, 1], "d_xy": C[0, 1]}


class Loops(NamedTuple):
    """Loop settings. ``a``: pickoff amplitude set-point; gains are set from the plant by `default_loops`."""

    a: float = 1.0
    tau_demod_s: float = 0.02
    kp_amp: float = 0.0
    ki_amp: float = 0.0
    kp_quad: float = 0.0
    ki_quad: float = 0.0
    quadrature_on: bool = True


def default_loops(r: Resonator, a: float = 1.0, bandwidth_hz: float = 2.0, quadrature_on: bool = True) -> Loops:
    """PI gains for a loop bandwidth: the averaged plant of an in-phase drive u is Ẋ_s = P G u/(2ω)."""
    w = 2 * math.pi * r.f_hz
    p = math.sqrt(r.p_x * r.p_y * r.g_x * r.g_y)
    wb = 2 * math.pi * bandwidth_hz
    kp = 2 * w * wb / p
    return Loops(a, 1.0 / (4 * wb), kp, kp * wb / 4, kp, kp * wb / 4, quadrature_on)


MODES = ("differential", "whole_angle", "ringdown")


def _differential_control(loops, theta_deg, M, I):
    """Differential-mode PI loops on the demodulated signals M (pickoff units): the drives in phase with the
    velocity u (amplitude and angle, X_s → a cos 2θ, Y_s → a sin 2θ) and with the displacement v (quadrature
    X_c, Y_c → 0), and the integrators' derivatives."""
    tgt = loops.a * jnp.array([jnp.cos(2 * theta_deg * DEG), jnp.sin(2 * theta_deg * DEG)])
    e_amp = tgt - jnp.array([M[0], M[2]])
    e_quad = jnp.array([M[1], M[3]]) * (1.0 if loops.quadrature_on else 0.0)
    u = loops.kp_amp * e_amp + loops.ki_amp * I[0:2]
    v = loops.kp_quad * e_quad + loops.ki_quad * I[2:4]
    return u, v, jnp.concatenate([e_amp, e_quad])


def _whole_angle_control(r, loops, M, I):
    """Whole-angle loops from the demodulated signals M (pickoff units) and integrators I.

    Energy: isotropic velocity feedback of gain g/ω·… holding the mechanical amplitude |Q| at ``a``.
    Quadrature: with the pattern direction e = (cos φ_p, sin φ_p) (φ_p = atan2(Re Q_y, Re Q_x), the angle in
    the (x, y) plane) and e⊥ = (−sin φ_p, cos φ_p), the quadrature is q = Im(Q)·e⊥. A displacement-phase
    force F = κ(q) e⊥ gives q̇ = −κ/(2ω) (averaging), so a PI on q nulls it. Returns (g, F_q (2,), İ)."""
    w = 2 * jnp.pi * r.f_hz
    Qr = jnp.array([M[0] / r.p_x, M[2] / r.p_y])
    Qi = jnp.array([M[1] / r.p_x, M[3] / r.p_y])
    amp = jnp.sqrt(jnp.sum(Qr**2) + jnp.sum(Qi**2))
    e = loops.a - amp
    g = loops.kp_amp * e / w + loops.ki_amp * I[0] / w
    phi = jnp.arctan2(Qr[1], Qr[0])
    e_perp = jnp.array([-jnp.sin(phi), jnp.cos(phi)])
    quad = jnp.dot(Qi, e_perp) * (1.0 if loops.quadrature_on else 0.0)
    p = jnp.sqrt(r.p_x * r.p_y * r.g_x * r.g_y)
    kappa = p * (loops.kp_quad * quad + loops.ki_quad * I[1])
    return g, kappa * e_perp, jnp.array([e, quad, 0.0, 0.0])


def _rhs(mode, r, loops, theta_deg, rate_dps, t, s):
    """Time derivative of the full state s = (x, y, ẋ, ẏ, M₁[4], M[4], I[4]) (module docstring)."""
    q, v, M1, M, I = s[0:2], s[2:4], s[4:8], s[8:12], s[12:16]
    w = 2 * jnp.pi * r.f_hz
    phi = w * t
    sp, cp = jnp.sin(phi), jnp.cos(phi)
    P = jnp.array([r.p_x, r.p_y])
    qo, vo = P * q, P * v
    M1dot = (2 * jnp.array([qo[0] * sp, qo[0] * cp, qo[1] * sp, qo[1] * cp]) - M1) / loops.tau_demod_s
    Mdot = (M1 - M) / loops.tau_demod_s
    C, K = damping_matrix(r), stiffness_matrix(r)
    om = rate_dps * DEG
    G = jnp.array([[0.0, -2 * r.k * om], [2 * r.k * om, 0.0]])
    if mode == "differential":
        u, vq, Idot = _differential_control(loops, theta_deg, M, I)
        f = jnp.array([r.g_x, r.g_y]) * (u * cp + vq * sp)
    elif mode == "whole_angle":
        g, Fq, Idot = _whole_angle_control(r, loops, M, I)
        f = g * vo / P + Fq * sp
    else:
        f = jnp.zeros(2)
        Idot = jnp.zeros(4)
    acc = f - (C + G) @ v - K @ q
    return jnp.concatenate([v, acc, M1dot, Mdot, Idot])


def differential_outputs(r: Resonator, loops: Loops, theta_deg, states):
    """(z_x, z_y) [output] of the differential loops for states (…, 12): z = u P_x P_y/(ω_r a) (module docstring)."""
    M, I = states[..., 8:12], states[..., 12:14]
    th = jnp.asarray(theta_deg)[..., None]
    tgt = loops.a * jnp.concatenate([jnp.cos(2 * th * DEG), jnp.sin(2 * th * DEG)], axis=-1)
    u = loops.kp_amp * (tgt - jnp.stack([M[..., 0], M[..., 2]], axis=-1)) + loops.ki_amp * I
    return u * r.p_x * r.p_y / (2 * jnp.pi * r.f_hz * loops.a)


def simulate(r: Resonator, loops: Loops, mode: str, theta_deg, rate_dps, t_end_s: float,
             steps_per_period: int = 64, record_every: int = 1, s0=None, rate_of=None, temperature_of=None,
             tempco: dict | None = None, t0_c: float = 25.0):
    """Fixed-step RK4 of the full model; returns (t, states (n, 16)) every `record_every` steps.

    RK4's numerical dissipation acts like extra damping of relative size ~(ω dt)⁵/ (ω τ): with 64 steps
    per period the steady outputs are within 3e-5 of seed eq. (12), with 32 within 1e-3.

    `theta_deg` and `rate_dps` are constants (or `rate_of(t)` a JAX-traceable function of time); a temperature
    profile `temperature_of(t)` acts through `tempco` (`at_temperature`).
    s0 defaults to the wave at θ with the set-point amplitude (mechanical amplitudes a cos 2θ/P_x,
    a sin 2θ/P_y), demodulators and integrators at their steady values where known (zero).
    """
    if mode not in MODES:
        raise ValueError(f"unknown mode {mode!r} (known: {', '.join(MODES)})")
    w = 2 * math.pi * r.f_hz
    dt = 2 * math.pi / w / steps_per_period
    n = int(round(t_end_s / dt))
    if s0 is None:
        c2, s2 = jnp.cos(2 * theta_deg * DEG), jnp.sin(2 * theta_deg * DEG)
        X, Y = loops.a * c2 / r.p_x, loops.a * s2 / r.p_y
        m0 = jnp.array([loops.a * c2, 0.0, loops.a * s2, 0.0])
        s0 = jnp.concatenate([jnp.zeros(2), jnp.array([w * X, w * Y]), m0, m0, jnp.zeros(4)])
    rate = (lambda t: rate_dps) if rate_of is None else rate_of
    tempco = dict(tempco or {})

    def f(t, s):
        rT = at_temperature(r, tempco, temperature_of(t), t0_c) if (tempco and temperature_of) else r
        return _rhs(mode, rT, loops, theta_deg, rate(t), t, s)

    def step(carry, _):
        t, s = carry
        k1 = f(t, s)
        k2 = f(t + dt / 2, s + dt / 2 * k1)
        k3 = f(t + dt / 2, s + dt / 2 * k2)
        k4 = f(t + dt, s + dt * k3)
        s = s + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        return (t + dt, s), s

    def block(carry, _):
        carry, _ = jax.lax.scan(step, carry, None, length=record_every)
        return carry, carry[1]

    (_, _), states = jax.lax.scan(block, (0.0, jnp.asarray(s0, jnp.float64)), None, length=n // record_every)
    t = dt * record_every * (1 + jnp.arange(n // record_every))
    return t, states


def _avg_rhs(mode, r, loops, theta_deg, rate_dps, s):
    """Slow-variable (averaged) dynamics, Lynch's method: q = Im(Q e^{iωt}), dropping Q̈ and (C + Γ)Q̇,

        Q̇ = [F − (K − ω²)Q − iω(C + Γ)Q] / (2iω),   F = v + i u for f = u cos φ + v sin φ,

    with Q = (X_s + iX_c, Y_s + iY_c) in mechanical units; state s = (Re Q_x, Im Q_x, Re Q_y, Im Q_y, M₁[4], M[4],
    I[4]): the same layout as the full state from index 4 on."""
    Q = jnp.array([s[0] + 1j * s[1], s[2] + 1j * s[3]])
    M1, M, I = s[4:8], s[8:12], s[12:16]
    w = 2 * jnp.pi * r.f_hz
    P = jnp.array([r.p_x, r.p_y])
    C, K = damping_matrix(r), stiffness_matrix(r)
    om = rate_dps * DEG
    G = jnp.array([[0.0, -2 * r.k * om], [2 * r.k * om, 0.0]])
    comp = jnp.array([P[0] * Q[0].real, P[0] * Q[0].imag, P[1] * Q[1].real, P[1] * Q[1].imag])
    M1dot = (comp - M1) / loops.tau_demod_s
    Mdot = (M1 - M) / loops.tau_demod_s
    if mode == "differential":
        u, vq, Idot = _differential_control(loops, theta_deg, M, I)
        F = jnp.array([r.g_x, r.g_y]) * (vq + 1j * u)
    elif mode == "whole_angle":
        g, Fq, Idot = _whole_angle_control(r, loops, M, I)
        F = g * 1j * w * Q + Fq
    else:
        F = jnp.zeros(2, dtype=jnp.complex128)
        Idot = jnp.zeros(4)
    Qdot = (F - (K - w**2 * jnp.eye(2)) @ Q - 1j * w * (C + G) @ Q) / (2j * w)
    return jnp.concatenate([jnp.array([Qdot[0].real, Qdot[0].imag, Qdot[1].real, Qdot[1].imag]), M1dot, Mdot, Idot])


def at_temperature(r: Resonator, tempco: dict, temperature_c, t0_c: float = 25.0) -> Resonator:
    """`r` with each field in `tempco` scaled by 1 + c·(T − T0) (c in 1/°C; e.g. {"tau1_s": -2e-3, "f_hz": -3e-5})."""
    dT = temperature_c - t0_c
    return r._replace(**{name: getattr(r, name) * (1.0 + c * dT) for name, c in tempco.items()})


def simulate_averaged(r: Resonator, loops: Loops, mode: str, theta_deg, rate_dps, t_end_s: float,
                      dt_s: float = 1e-3, s0=None, temperature_c=None, tempco: dict | None = None,
                      t0_c: float = 25.0):
    """RK4 of the averaged model (`_avg_rhs`); returns (t, states (n, 16)), the same layout of M and I as
    `simulate`, so `differential_outputs` applies to both.

    `theta_deg` and `rate_dps` are constants or arrays with one value per step (n = t_end_s/dt_s):
    piecewise-constant commands, e.g. a turntable plan, whose transients then come from the loops.
    A temperature profile (`temperature_c`, constant or per step) acts through `tempco` (`at_temperature`).
    The frequency's own drift is left out of the averaged model: it only moves ω, while the reference
    follows ω_r = ω. Detuning is the split.
    """
    if mode not in MODES:
        raise ValueError(f"unknown mode {mode!r} (known: {', '.join(MODES)})")
    n = int(round(t_end_s / dt_s))
    th_arr = jnp.broadcast_to(jnp.asarray(theta_deg, jnp.float64), (n,))
    w_arr = jnp.broadcast_to(jnp.asarray(rate_dps, jnp.float64), (n,))
    T_arr = jnp.broadcast_to(jnp.asarray(t0_c if temperature_c is None else temperature_c, jnp.float64), (n,))
    tempco = dict(tempco or {})
    if s0 is None:
        theta_deg = th_arr[0]
        c2, s2 = jnp.cos(2 * theta_deg * DEG), jnp.sin(2 * theta_deg * DEG)
        X, Y = loops.a * c2 / r.p_x, loops.a * s2 / r.p_y
        m0 = jnp.array([loops.a * c2, 0.0, loops.a * s2, 0.0])
        s0 = jnp.concatenate([jnp.array([X, 0.0, Y, 0.0]), m0, m0, jnp.zeros(4)])
    def step(s, inp):
        th, w, T = inp
        rT = at_temperature(r, tempco, T, t0_c) if tempco else r
        f = lambda x: _avg_rhs(mode, rT, loops, th, w, x)  # noqa: E731
        k1 = f(s)
        k2 = f(s + dt_s / 2 * k1)
        k3 = f(s + dt_s / 2 * k2)
        k4 = f(s + dt_s * k3)
        s = s + dt_s / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        return s, s

    _, states = jax.lax.scan(step, jnp.asarray(s0, jnp.float64), (th_arr, w_arr, T_arr))
    return dt_s * (1 + jnp.arange(n)), states


def in_phase_components(t, x, f_hz: float):
    """Boxcar demodulation over whole periods: (t_mid, ⟨2x sin φ⟩, ⟨2x cos φ⟩) per period of `x` sampled at t."""
    t, x = np.asarray(t), np.asarray(x)
    T = 1.0 / f_hz
    k = np.floor(t / T + 1e-9).astype(int)
    n = k.max()
    sel = k < n
    w = 2 * np.pi * f_hz
    cnt = np.bincount(k[sel], minlength=n)
    s = np.bincount(k[sel], weights=2 * x[sel] * np.sin(w * t[sel]), minlength=n) / cnt
    c = np.bincount(k[sel], weights=2 * x[sel] * np.cos(w * t[sel]), minlength=n) / cnt
    return (np.arange(n) + 0.5) * T, s, c


def from_model_parameters(params: dict, f_hz: float = 4000.0, df_hz: float = 0.0, theta_omega_deg: float = 0.0) -> Resonator:
    """The resonator that realises seed eq. (12) with SI `params` (k, D_x, D_y, d_xx, d_yy, d_xy): P_x = D_y,
    P_y = D_x (module docstring), and τ₁, τ₂, θ_τ from the eigen-decomposition of C = [[d_xx, d_xy], [d_xy, d_yy]]:
    eigenvalues 2/τ₁ ≥ 2/τ₂, h cos 2θ_τ = (d_xx − d_yy)/2, h sin 2θ_τ = d_xy."""
    dxx, dyy, dxy = params["d_xx"], params["d_yy"], params["d_xy"]
    mean, h = 0.5 * (dxx + dyy), math.hypot(0.5 * (dxx - dyy), dxy)
    if mean - h <= 0:
        raise ValueError("the damping matrix is not positive definite: no free decay to simulate")
    theta_tau = 0.5 * math.degrees(math.atan2(dxy, 0.5 * (dxx - dyy)))
    return Resonator(f_hz, df_hz, theta_omega_deg, 2.0 / (mean + h), 2.0 / (mean - h), theta_tau, params["k"],
                     p_x=params["D_y"], p_y=params["D_x"])
