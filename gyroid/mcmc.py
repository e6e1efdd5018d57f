"""Posterior sampling of the turntable model with emcee (affine-invariant ensemble sampler).

Likelihood: the same GLS likelihood as `gyroid.fitting`, on plateau means, log L = −½‖W(m − z(p))‖²
with W the whitening of the plateau-mean covariance C. The noise is **profiled**: C (white
within-plateau covariance plus the REML Gauss–Markov drift) is fixed at its least-squares
estimate, so the posterior carries the fit's honest noise model, not a white-noise one.
Working on the ~80 plateau means instead of ~400k samples is exact for a Gaussian model (the
plateau statistics are sufficient) and makes one ensemble step cost microseconds.

Priors: `gyroid.priors`, one per parameter. If no prior pins the gauge (docs/physics.md §5), the
sampler runs in the internal gauge k = 1 and only products and derived quantities are reported.

Convergence: the integrated autocorrelation time τ of every reported quantity is emcee's
estimator (`emcee.autocorr.integrated_time`, tol = 0, with a warning below 50 τ); burn-in is
2·max τ of the sampled parameters, thinning ½·min τ; ESS = (post-burn samples) / τ.
"""

from __future__ import annotations

import math
import sys
import time
from dataclasses import dataclass, field

import numpy as np

from ._jax import jax, jnp
from .drift import dense
from .errors import InputError, OptionError
from .fitting import FitResult, whitened_residuals
from .model import PRODUCT_NAMES, derived, products
from .params import PARAM_NAMES, Params
from .reduction import Plateaus
from .priors import Prior, pins_gauge

REPORTED_DERIVED = ("theta_mk_deg", "theta_b_deg", "theta0_y_deg", "theta0_x_deg", "mk_d",
                    "diff_bias_at_mk_dps", "b_y_0", "mk_y_0")


@dataclass
class Posterior:
    """A finished (or resumed) run. ``chain``: (steps, walkers, ndim) of the sampled parameters."""

    names: tuple[str, ...]
    chain: np.ndarray
    log_prob: np.ndarray
    accepted: np.ndarray
    random_state: tuple
    gauge_pinned: bool
    priors: Params
    burn: int = 0
    thin: int = 1
    tau: dict = field(default_factory=dict)
    ess: dict = field(default_factory=dict)
    samples: dict = field(default_factory=dict)
    warnings: list = field(default_factory=list)
    timings_s: dict = field(default_factory=dict)
    kind: str = "gauge"          # "gauge": u-coordinates (`U_NAMES`); "coefficients": temperature-model coefficients
    to_params: object = None     # chain rows (K, ndim) -> parameters at T_ref (K, 6)
    to_coef: object = None       # chain rows (K, ndim) -> coefficient matrices (K, 6, n_basis), coefficient runs

    def summary(self) -> str:
        """Median, sd and ESS of the derived angles, one line each."""
        lines = [f"{'quantity':<22}{'median':>14}{'sd':>11}{'ESS':>9}"]
        for k in ("theta_mk_deg", "theta_b_deg", "theta0_y_deg", "mk_d", "diff_bias_at_mk_dps"):
            d = stats(self.samples[k])
            lines.append(f"{k:<22}{d['median']:>14.6g}{d['sd']:>11.3g}{self.ess[k] or float('nan'):>9.0f}")
        return "\n".join(lines)

    def plot(self) -> dict:
        """Corner plots of the parameters (or products) and derived angles, and the trace: name → Figure."""
        from .plots import corner_figure, trace_figure

        figs = {}
        if self.gauge_pinned:
            figs["corner_parameters"] = corner_figure(self.samples, self.sampled_parameters)
        else:
            figs["corner_products"] = corner_figure(self.samples, list(PRODUCT_NAMES))
        figs["corner_derived"] = corner_figure(
            self.samples, ["theta_mk_deg", "theta_b_deg", "theta0_y_deg", "diff_bias_at_mk_dps"],
            ["θ_MK [°]", "θ_B [°]", "θ₀ [°]", "B_d [°/s]"])
        figs["trace"] = trace_figure(self)
        return figs

    @property
    def sampled_parameters(self) -> list[str]:
        """The SI parameters that vary in the chain."""
        if self.kind == "coefficients":
            return sorted({n.partition("[")[0] for n in self.names}, key=PARAM_NAMES.index)
        return [PARAM_NAMES[U_NAMES.index(n)] for n in self.names]

    @property
    def acceptance_fraction(self) -> np.ndarray:
        return self.accepted / max(len(self.chain), 1)


U_NAMES = ("k", "k*D_x", "k*D_y", "D_x*d_xx", "D_y*d_yy", "D_x*d_xy")
"""Sampling coordinates u: the gauge k and five identifiable products, in SI units.

The posterior in the SI parameters is a thin curved ridge along the gauge symmetry (docs/physics.md §5),
which an affine-invariant ensemble cannot cross efficiently. In u the ridge is straight and
axis-aligned (products fixed by the data, k by its prior). The map θ(u) =
(k, u₁/k, u₂/k, u₃k/u₁, u₄k/u₂, u₅k/u₁) is triangular, so a fixed parameter fixes its own
coordinate, and the density carries the Jacobian Π|∂θ_i/∂u_i| over the sampled coordinates.
"""


def theta_from_u(u, tree: Params, sampled):
    """Parameters (JAX array, `Params` order) and log|Jacobian| from sampled coordinates u."""
    logj, j = 0.0, 0
    full = []
    for i, prior in enumerate(tree):
        if i in sampled:
            ui = u[j]
            j += 1
        else:  # invert θ_i(u) for the fixed value, given the coordinates before it
            k = full[0] if full else None
            v = prior.a
            ui = {0: lambda: v, 1: lambda: v * k, 2: lambda: v * k, 3: lambda: v * full[1] / k,
                  4: lambda: v * full[2] / k, 5: lambda: v * full[1] / k}[i]()
        full.append(ui)
    k, a, b, p, q, r = full
    theta = [k, a / k, b / k, p * k / a, q * k / b, r * k / a]
    diag = [1.0, 1.0 / k, 1.0 / k, k / a, k / b, k / a]
    for i in sampled:
        logj = logj + jnp.log(jnp.abs(diag[i]))
    return jnp.stack([jnp.asarray(t, dtype=jnp.float64) for t in theta]), logj


def u_from_theta(p) -> np.ndarray:
    p = np.asarray(p, dtype=np.float64)
    k, dx, dy, dxx, dyy, dxy = p
    return np.array([k, k * dx, k * dy, dx * dxx, dy * dyy, dx * dxy])


def _whitener(C):
    """The whitening of the fit's plateau covariance for the log densities: W = L⁻¹ dense, or the O(N)
    `gyroid.semiseparable.Whitener` of a covariance with drift on many plateaus."""
    if hasattr(C, "factor"):
        from .fitting import whitener

        return whitener(C)[1]
    return jnp.asarray(np.linalg.inv(np.linalg.cholesky(dense(C))))


def make_log_posterior(pl: Plateaus, fit: FitResult, priors: Params):
    """Jitted, walker-vectorised log posterior over the sampled coordinates u (`U_NAMES`).

    Returns (logp, names, tree, sampled): ``logp(x)`` takes (walkers, ndim) and returns (walkers,)
    numpy log-densities (−inf outside the prior support). Unpinned gauge: k = 1 and a flat prior
    on the products.
    """
    pinned = pins_gauge(priors)
    tree = priors if pinned else priors._replace(k=Prior("fixed", 1.0))
    sampled = tuple(i for i, p in enumerate(tree) if p.kind != "fixed")
    w = _whitener(fit.plateau_cov)
    theta, rate = jnp.asarray(pl.theta_deg), jnp.asarray(pl.table_rate_dps + fit.earth_rate_dps)
    mean = jnp.asarray(pl.mean)
    used = [(i, p) for i, p in enumerate(tree) if p.kind not in ("flat", "fixed")]

    def one(x):
        p, logj = theta_from_u(x, tree, sampled)
        r = whitened_residuals(p, theta, rate, mean, w)
        lp = -0.5 * r @ r + (logj if pinned else 0.0)
        for i, prior in used:
            lp = lp + prior.logpdf(p[i])
        return jnp.where(jnp.isfinite(lp), lp, -jnp.inf)

    batched = jax.jit(jax.vmap(one))

    def logp(x):
        return np.asarray(batched(jnp.asarray(x, dtype=jnp.float64)))

    return logp, tuple(U_NAMES[i] for i in sampled), tree, sampled


def make_coefficient_log_posterior(pl: Plateaus, fit: FitResult):
    """Log posterior over the free temperature-model coefficients (scaled as in the fit), flat priors.

    The likelihood is the fit's, penalty rows of a smoothing spline included (they act as its
    Gaussian smoothness prior). Returns (logp, to_coef, to_params).
    """
    from .fitting import _coef

    y_ls, scale, fixed_flat, free_index, cov_y = fit.solution[:5]
    tm = fit.temperature_model
    m = tm.n_basis
    n_free = len(free_index) // m
    D2 = tm.penalty()
    pen = jnp.asarray(np.sqrt(tm.smoothing) * np.kron(np.eye(n_free), D2) if len(D2) else np.zeros((0, len(free_index))))
    basis = jnp.asarray(tm.basis(pl.temperature_c))
    w = _whitener(fit.plateau_cov)
    theta, rate = jnp.asarray(pl.theta_deg), jnp.asarray(pl.table_rate_dps + fit.earth_rate_dps)
    mean = jnp.asarray(pl.mean)
    sc, ff = jnp.asarray(scale), jnp.asarray(fixed_flat)
    b_ref = jnp.asarray(tm.basis(np.array([tm.t_ref_c]))[0])

    def coef(y):
        return _coef(y, sc, ff, free_index, m)

    def one(y):
        r = whitened_residuals(coef(y) @ basis.T, theta, rate, mean, w)
        q = pen @ y
        lp = -0.5 * (r @ r + q @ q)
        return jnp.where(jnp.isfinite(lp), lp, -jnp.inf)

    batched = jax.jit(jax.vmap(one))
    to_coef = jax.jit(jax.vmap(coef))
    to_params = jax.jit(jax.vmap(lambda y: coef(y) @ b_ref))
    return (lambda x: np.asarray(batched(jnp.asarray(x, dtype=jnp.float64)))), to_coef, to_params


def initial_walkers(fit: FitResult, tree: Params, sampled, n_walkers: int, rng) -> np.ndarray:
    """Walkers about the least-squares products (jitter 0.1 σ); k drawn from its prior when sampled."""
    u = u_from_theta(fit.params)
    u_se = np.abs(u) * 1e-6
    # a product without a stderr (the covariance indefinite there: the fit's `covariance` check) jitters by 1e-6
    q_se = np.nan_to_num(np.asarray(fit.product_stderr), nan=1e-6 * np.abs(np.asarray(fit.products))) / np.maximum(
        np.abs(np.asarray(fit.products)), 1e-300)
    u_se[1:] = np.abs(u[1:]) * q_se[:5]
    x = u[None, :] + 0.1 * rng.standard_normal((n_walkers, 6)) * u_se[None, :]
    kp = tree.k
    if 0 in sampled:
        draws = kp.sample(rng, n_walkers)
        x[:, 0] = draws if draws is not None else u[0] * (1 + 1e-3 * rng.standard_normal(n_walkers))
        # move along the gauge ridge: the products stay, so the start is as good as the fit
    return x[:, list(sampled)]


def _progress(enabled: bool):
    t0 = time.perf_counter()

    def show(done: int, total: int):
        if enabled:
            frac = done / total
            bar = "#" * int(30 * frac)
            print(f"\r  sampling [{bar:<30}] {done}/{total} steps, {time.perf_counter() - t0:5.1f} s",
                  end="" if done < total else "\n", file=sys.stderr, flush=True)

    return show


def run_ensemble(logp, x0, n_steps: int, seed: int = 0, start=None, progress: bool = False, on_chunk=None,
                 chunk: int = 500):
    """emcee's EnsembleSampler (vectorised) from walkers x0, or continuing ``start``.

    ``start`` is (chain, log_prob, accepted, random_state) of an earlier run; the result is that
    run extended by `n_steps`, in the same form. ``on_chunk(result)`` is called every `chunk` steps.
    """
    import emcee

    if start is not None:
        chains, lps, accepted, rs = [start[0]], [start[1]], start[2].copy(), start[3]
        x, lp = start[0][-1], start[1][-1]
    else:
        chains, lps, accepted = [], [], np.zeros(len(x0))
        rs = np.random.RandomState(seed).get_state()
        x, lp = x0, logp(x0)
        if not np.all(np.isfinite(lp)):
            raise OptionError("priors", "the starting point lies outside the prior support")
    n_walkers, ndim = x.shape
    sampler = emcee.EnsembleSampler(n_walkers, ndim, logp, vectorize=True)
    state = emcee.State(x, log_prob=lp, random_state=rs)
    show = _progress(progress)
    done = 0
    while done < n_steps:
        k = min(chunk, n_steps - done)
        sampler.reset()
        state = sampler.run_mcmc(state, k, progress=False)
        chains.append(sampler.get_chain())
        lps.append(sampler.get_log_prob())
        accepted += sampler.backend.accepted
        done += k
        show(done, n_steps)
        result = (np.concatenate(chains), np.concatenate(lps), accepted.copy(), state.random_state)
        if on_chunk is not None:
            on_chunk(result)
    return result


def sample(pl: Plateaus, fit: FitResult, priors: Params, n_walkers: int = 32, n_steps: int = 3000, seed: int = 0,
           previous: Posterior | None = None, progress: bool = False, checkpoint=None) -> Posterior:
    """Sample the turntable posterior (or continue `previous`); `summarize` adds the statistics.

    `checkpoint(posterior)` is called every 500 steps (for the resumable store).
    """
    t0 = time.perf_counter()
    kind = "coefficients" if fit.temperature_model is not None and fit.temperature_model.n_basis > 1 else "gauge"
    pinned = pins_gauge(priors)
    to_coef = None
    if kind == "coefficients":
        if any(p.kind not in ("flat", "fixed") for p in priors) or not fit.identifiable:
            raise OptionError("priors", "with a temperature model, pin the gauge with a fixed value (e.g. k=0.6); "
                              "the coefficients get flat priors (and a spline its smoothness penalty)")
        logp, to_coef, to_params = make_coefficient_log_posterior(pl, fit)
        names, tree = fit.free_names, priors
    else:
        logp, names, tree, sampled = make_log_posterior(pl, fit, priors)
        to_params = jax.jit(jax.vmap(lambda x: theta_from_u(x, tree, sampled)[0]))
    start, x0 = None, None
    if previous is not None:
        if tuple(previous.names) != names or previous.chain.shape[1] != n_walkers:
            raise InputError("chain.npz", None, f"cannot resume: the stored chain samples {previous.names} with "
                             f"{previous.chain.shape[1]} walkers, this run {names} with {n_walkers}")
        start = (previous.chain, previous.log_prob, previous.accepted, previous.random_state)
    else:
        if n_walkers < 2 * len(names):
            raise OptionError("n_walkers", f"need at least {2 * len(names)} walkers for {len(names)} "
                              "sampled coordinates")
        rng = np.random.default_rng(seed)
        if kind == "coefficients":
            y_ls, cov_y = fit.solution.y, fit.solution.cov_y
            x0 = y_ls + 0.1 * rng.standard_normal((n_walkers, len(y_ls))) @ np.linalg.cholesky(cov_y).T
        else:
            x0 = initial_walkers(fit, tree, sampled, n_walkers, rng)
        logp(x0[:2])  # compile now, so that the timing below separates it
    compile_s = time.perf_counter() - t0

    def wrap(r):
        return Posterior(names, r[0], r[1], r[2], r[3], pinned, tree, kind=kind, to_params=to_params, to_coef=to_coef)

    r = run_ensemble(logp, x0, n_steps, seed, start, progress,
                     None if checkpoint is None else (lambda r: checkpoint(wrap(r))))
    post = wrap(r)
    post.timings_s = {"setup_incl_compile": compile_s, "sampling": time.perf_counter() - t0 - compile_s}
    return post


def sample_posterior(fit: FitResult, priors: dict | None = None, n_walkers: int = 32, n_steps: int = 3000,
                     seed: int = 0, previous: Posterior | None = None, progress: bool = False,
                     checkpoint=None) -> Posterior:
    """The posterior around a least-squares fit, summarized: ``gyroid.sample(fit, {"k": "normal(0.6,0.03)"})``.

    priors : parameter name → `gyroid.priors.Prior` or its text (``normal(mu,sigma)``, ``lognormal``,
        ``uniform``, ``halfnormal``, ``flat``, ``fixed(v)``), SI units; the fit's fixed values are kept.
    Same likelihood and profiled noise model as the fit (module docstring).
    """
    from .priors import parse_prior, prior_tree

    fixed = {n: v for n, v in zip(PARAM_NAMES, fit.spec.fixed) if v is not None}
    given = {n: parse_prior(p) if isinstance(p, str) else p for n, p in (priors or {}).items()}
    both = sorted(set(given) & set(fixed))
    if both:
        raise OptionError("priors", f"{both[0]} is both fixed and given a prior")
    unknown = sorted(set(given) - set(PARAM_NAMES))
    if unknown:
        raise OptionError("priors", f"unknown parameter {unknown[0]!r}; choose from {', '.join(PARAM_NAMES)}")
    if n_walkers < 2 or n_steps < 1:
        raise OptionError("n_walkers" if n_walkers < 2 else "n_steps", "must be a positive count (walkers >= 2)")
    if fit.scale_factor:
        from .errors import InputError

        raise InputError(fit.inputs[0][0] if fit.inputs else "<plateaus>", None,
                         "the fit needed the IEEE 1431 scale-factor terms (a nonlinear scale factor), which the "
                         "sampler's model does not have yet: use the least-squares fit (gyroid fit) for this log")
    if fit.transient:
        from .errors import InputError

        raise InputError(fit.inputs[0][0] if fit.inputs else "<plateaus>", None,
                         "the fit modelled a control-loop transient longer than half a plateau, which the sampler's "
                         "model does not have: use the least-squares fit (gyroid fit), or log longer plateaus")
    post = sample(fit.plateaus, fit, prior_tree(given, fixed), n_walkers, n_steps, seed, previous, progress, checkpoint)
    return summarize(post)


def _quantities(post: Posterior, chain: np.ndarray) -> dict:
    """Parameters (at T_ref), products and derived quantities of every state in `chain` (S, W, ndim) → name → (S, W)."""

    @jax.jit
    @jax.vmap
    def f(p):
        q = products(Params(*p))
        d = derived(q)
        return jnp.concatenate([p, jnp.stack(q), jnp.stack([d[n] for n in REPORTED_DERIVED])])

    s, w, nd = chain.shape
    params = post.to_params(jnp.asarray(chain.reshape(-1, nd)))
    v = np.asarray(f(params)).reshape(s, w, -1)
    keys = [*PARAM_NAMES, *PRODUCT_NAMES, *REPORTED_DERIVED]
    return {k: v[:, :, i] for i, k in enumerate(keys)}


def coefficient_samples(post: Posterior) -> np.ndarray:
    """Thinned post-burn-in coefficient matrices (K, 6, n_basis) (for `gyroid lut` and `gyroid schedule`).

    A run without a temperature model gives (K, 6, 1): the parameters themselves, at the internal gauge
    k = 1 when no prior pins it (products, which is what the consumers use, are gauge invariant).
    """
    x = post.chain[post.burn:: post.thin]
    rows = jnp.asarray(x.reshape(-1, x.shape[-1]))
    if post.kind == "coefficients":
        return np.asarray(post.to_coef(rows))
    return np.asarray(post.to_params(rows))[:, :, None]


def summarize(post: Posterior) -> Posterior:
    """Burn-in, thinning, τ and ESS for every quantity, and the thinned samples (see module docstring)."""
    import emcee

    n = len(post.chain)
    tau_par = np.atleast_1d(emcee.autocorr.integrated_time(post.chain, tol=0, quiet=True))
    post.burn = int(min(math.ceil(2 * tau_par.max()), n // 2))
    post.thin = max(1, int(0.5 * tau_par.min()))
    if n < 50 * tau_par.max():
        post.warnings.append(
            f"chain of {n} steps is shorter than 50 τ = {50 * tau_par.max():.0f} steps (max τ = {tau_par.max():.1f}): "
            "τ and the ESS are unreliable; run longer (more steps, or resume the chain)")
    q = _quantities(post, post.chain[post.burn:])
    post.samples, post.tau, post.ess = {}, {}, {}
    n_post = q[PARAM_NAMES[0]].size
    for k, v in q.items():
        if np.ptp(v) <= 1e-12 * np.abs(v).max():  # a fixed parameter
            post.tau[k], post.ess[k] = None, None
        else:
            tau = float(emcee.autocorr.integrated_time(v[:, :, None], tol=0, quiet=True)[0])
            post.tau[k], post.ess[k] = tau, n_post / tau
        post.samples[k] = v[:: post.thin].ravel()
    return post


def stats(x: np.ndarray) -> dict:
    """mean, sd, median and the 2.5/16/84/97.5 % quantiles of a sample."""
    q = np.percentile(x, [2.5, 16, 50, 84, 97.5])
    return {"mean": float(x.mean()), "sd": float(x.std(ddof=1)), "median": float(q[2]),
            "q2.5": float(q[0]), "q16": float(q[1]), "q84": float(q[3]), "q97.5": float(q[4])}


# --- the resumable store: one .npz, rewritten atomically at every checkpoint ---------------------

