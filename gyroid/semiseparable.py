"""The plateau means' covariance under drift as a semiseparable matrix, and its exact O(N) factorisation.

The drift of `gyroid.drift` is a sum of Gauss–Markov terms (the flicker mixture, correlation times τ_k,
`gyroid.drift.flicker_taus`) and a random walk per channel. Averaged over the kept intervals [a_i, b_i] of the
plateaus of one file, taken in time order, the covariance of plateau means i < j is, per term k,

    flicker:  C_ji = σ_k² s_ik s_jk e^{−(a_j − b_i)/τ_k},   s_ik = (1 − e^{−L_i/τ_k}) τ_k / L_i,
    walk:     C_ji = q² (a_i − t₀ + L_i/2),

and a_j − b_i = g_j + Σ_{l=i+1}^{j−1} (L_l + g_l), g_l = a_l − b_{l−1} the gap before interval l. So every
off-diagonal 2 × 2 block is C_ji = U_jᵀ Γ(i→j) V_i with the generators U_i, V_i (J × 2; J the terms of both
channels, each term in its own channel) and the diagonal transfer Γ(i→j) = ψ_j Π_{l=i+1}^{j−1} (E_l ψ_l),
ψ_l = e^{−g_l/τ}, E_l = e^{−L_l/τ} (1 for the walk; ψ = 0 at a file's first interval: files are independent).
The diagonal blocks A_i hold the white noise S/n_i, the measured inputs' share and each mean's own drift
variance (`gyroid.drift.NoiseBasis`).

The block factorisation C = L D Lᵀ, L unit lower block-triangular with L_ji = U_jᵀ Γ(i→j) W_i, follows
celerite's (Foreman-Mackey et al. 2017) for interval means, every factor ≤ 1 (no e^{+L/τ} is formed):

    S_i = ψ_i [E_{i−1} S_{i−1} E_{i−1} + W_{i−1} D_{i−1} W_{i−1}ᵀ] ψ_i,   S_first = 0,
    D_i = A_i − U_iᵀ S_i U_i,   W_i = (V_i − E_i S_i U_i) D_i⁻¹,

and with D_i = R_i R_iᵀ (2 × 2 Cholesky) C = G Gᵀ, G = L R. The whitening G⁻¹ v, Gᵀ-solves and G v are one
recursion each over the plateaus (`whiten`, `whiten_transpose`, `lower_times`), log det C = 2 Σ log diag R_i.
Time and memory are O(N J²) and O(N J); at 5 142 plateaus and 28 terms the factor is 7 MB where the dense C,
L and W were 2.5 GB. D_i ≥ the white share S/n_i, so the recursion cannot break down for a positive S.

The rows of a whitened vector are in the factor's plateau order `perm` (file, then time): a whitened residual is
the innovation of each plateau given the earlier ones of its file, as with a dense Cholesky factor in time order.
The recursions are `jax.lax.scan`s, jitted: `whiten` runs inside the fit's least-squares residuals.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import numpy as np

from ._jax import jax, jnp

TINY = 1e-300
"""Transfer factors e^{−x} below this are set to 0 (denormal floats make the recursions many times slower)."""


class Factor(NamedTuple):
    """The O(N) factor C = G Gᵀ of a `DriftCovariance` (module docstring), arrays in plateau order ``perm``:
    ``U`` (N, J, 2) generators, ``psi`` (N, J) the gap transfer into each plateau, ``ex`` (N, J) the transfer
    across it, ``W`` (N, J, 2) L's generators, ``R`` / ``Rinv`` (N, 2, 2) the Cholesky factors of D_i and their
    inverses, ``perm`` (N,) the plateau indices in factor order, ``half_logdet`` = ½ log det C (a 0-d array)."""
    U: jnp.ndarray
    psi: jnp.ndarray
    ex: jnp.ndarray
    W: jnp.ndarray
    R: jnp.ndarray
    Rinv: jnp.ndarray
    perm: jnp.ndarray
    half_logdet: jnp.ndarray


class Lower(NamedTuple):
    """G = L R of a `Factor` (C = G Gᵀ): what `gyroid.fitting.whitener` returns as ``L`` for a `DriftCovariance`."""
    factor: Factor


class Whitener(NamedTuple):
    """G⁻¹ of a `Factor`: what `gyroid.fitting.whitener` returns as ``W`` for a `DriftCovariance` (a pytree: it is
    passed to the jitted solver as it is)."""
    factor: Factor


def _exportable():
    """`jax.export` serialises a program's argument tree only with its NamedTuple types registered: the fit's solver
    is exported with a `Whitener` argument (`gyroid._jax.traced_once`)."""
    from jax import export

    for cls in (Factor, Whitener):
        try:
            export.register_namedtuple_serialization(cls, serialized_name=f"gyroid.semiseparable.{cls.__name__}")
        except ValueError:          # registered already (a module reloaded)
            pass


_exportable()


def _chol2(D):
    """Cholesky factor, its inverse and ½ log det of a symmetric positive 2 × 2 D (closed form)."""
    r00 = jnp.sqrt(D[0, 0])
    r10 = D[1, 0] / r00
    r11 = jnp.sqrt(D[1, 1] - r10 * r10)
    z = jnp.zeros_like(r00)
    R = jnp.stack([jnp.stack([r00, z]), jnp.stack([r10, r11])])
    Ri = jnp.stack([jnp.stack([1.0 / r00, z]), jnp.stack([-r10 / (r00 * r11), 1.0 / r11])])
    return R, Ri, jnp.log(r00) + jnp.log(r11)


@jax.jit
def _factorise(A, U, V, psi, ex):
    """The recursion of the module docstring over plateaus in factor order: (W (N, J, 2), R, Rinv, ½ log det)."""
    J = U.shape[1]

    def step(P, x):
        A_i, U_i, V_i, psi_i, ex_i = x
        S = psi_i[:, None] * P * psi_i[None, :]
        SU = S @ U_i                                        # (J, 2)
        D = A_i - U_i.T @ SU
        D = 0.5 * (D + D.T)
        R, Ri, hl = _chol2(D)
        WD = V_i - ex_i[:, None] * SU                       # W_i D_i
        Dinv = Ri.T @ Ri
        W_i = WD @ Dinv
        P_next = ex_i[:, None] * S * ex_i[None, :] + W_i @ WD.T
        return 0.5 * (P_next + P_next.T), (W_i, R, Ri, hl)

    _, (W, R, Ri, hl) = jax.lax.scan(step, jnp.zeros((J, J), A.dtype), (A, U, V, psi, ex))
    return W, R, Ri, jnp.sum(hl)


def _whiten_ordered(f: Factor, v):
    """G⁻¹ v for v (N, 2, k) in factor order (traceable)."""
    def step(g, x):
        U_i, psi_i, ex_i, W_i, Ri_i, v_i = x
        h = psi_i[:, None] * g                              # f_i (J, k)
        y = v_i - U_i.T @ h                                 # (L⁻¹ v)_i
        return ex_i[:, None] * h + W_i @ y, Ri_i @ y

    k = v.shape[-1]
    _, z = jax.lax.scan(step, jnp.zeros((f.U.shape[1], k), v.dtype), (f.U, f.psi, f.ex, f.W, f.Rinv, v))
    return z


def whiten_traced(w: Whitener, e):
    """G⁻¹ e for e (2N,) ordered [x_0, y_0, x_1, …] (plateau order), the result in factor order: for traced code
    (`gyroid.fitting._residual`)."""
    f = w.factor
    v = e.reshape(-1, 2)[f.perm][..., None]
    return _whiten_ordered(f, v).reshape(-1)


_whiten_jit = jax.jit(_whiten_ordered)


@jax.jit
def _whiten_transpose_ordered(f: Factor, v):
    """G⁻ᵀ v for v (N, 2, k) in factor order: x = L⁻ᵀ (R⁻ᵀ v), by a backward recursion."""
    y = jnp.einsum("nji,njk->nik", f.Rinv, v)
    psi_next = jnp.concatenate([f.psi[1:], jnp.zeros_like(f.psi[:1])])

    def step(h, x):
        U_i, pn_i, ex_i, W_i, y_i = x
        g = pn_i[:, None] * h                               # g_i = ψ_{i+1}(U_{i+1} x_{i+1} + E_{i+1} g_{i+1})
        x_i = y_i - W_i.T @ g
        return U_i @ x_i + ex_i[:, None] * g, x_i

    k = v.shape[-1]
    _, x = jax.lax.scan(step, jnp.zeros((f.U.shape[1], k), v.dtype), (f.U, psi_next, f.ex, f.W, y), reverse=True)
    return x


@jax.jit
def _lower_times_ordered(f: Factor, v):
    """G v = L (R v) for v (N, 2, k) in factor order."""
    def step(g, x):
        U_i, psi_i, ex_i, W_i, R_i, v_i = x
        h = psi_i[:, None] * g
        w = R_i @ v_i
        return ex_i[:, None] * h + W_i @ w, w + U_i.T @ h

    k = v.shape[-1]
    _, out = jax.lax.scan(step, jnp.zeros((f.U.shape[1], k), v.dtype), (f.U, f.psi, f.ex, f.W, f.R, v))
    return out


COLUMN_WIDTHS = (1, 8, 32, 128)
"""Column counts the numpy-side recursions are compiled for (a wider block in chunks of the last): the checks and
the noise steps apply them to a few dozen different widths."""


def _columns(fn, f: Factor, v: np.ndarray, in_plateau_order: bool, out_plateau_order: bool) -> np.ndarray:
    """Apply a recursion to v (2N,) or (2N, k), padding k to a `COLUMN_WIDTHS` width."""
    v = np.asarray(v, dtype=np.float64)
    N = f.U.shape[0]
    flat = v.reshape(2 * N, -1)
    k = flat.shape[1]
    perm = np.asarray(f.perm)
    out = np.empty_like(flat)
    top = COLUMN_WIDTHS[-1]
    for s in range(0, k, top):
        blk = flat[:, s:s + top]
        width = next(w for w in COLUMN_WIDTHS if w >= blk.shape[1])
        x = blk.reshape(N, 2, -1)
        if in_plateau_order:
            x = x[perm]
        x = np.pad(x, ((0, 0), (0, 0), (0, width - x.shape[2])))
        y = np.asarray(fn(f, jax.device_put(x)))[..., :blk.shape[1]]
        if out_plateau_order:
            y = y[np.argsort(perm)]
        out[:, s:s + blk.shape[1]] = y.reshape(2 * N, -1)
    return out.reshape(v.shape)


def whiten(f: Factor, v: np.ndarray) -> np.ndarray:
    """G⁻¹ v (v in plateau order [x_0, y_0, …], the result in factor order): the whitened rows."""
    return _columns(_whiten_jit, f, v, True, False)


def whiten_transpose(f: Factor, v: np.ndarray) -> np.ndarray:
    """G⁻ᵀ v (v in factor order, the result in plateau order), so that G⁻ᵀ G⁻¹ = C⁻¹."""
    return _columns(_whiten_transpose_ordered, f, v, False, True)


def lower_times(f: Factor, v: np.ndarray) -> np.ndarray:
    """G v (v in factor order, the result in plateau order): G G⁻¹ e = e."""
    return _columns(_lower_times_ordered, f, v, False, True)


class DriftCovariance:
    """The covariance (2N, 2N) of N plateau means under white noise, measured inputs and drift (flicker of floor
    F_c as the Gauss–Markov mixture `taus`, random walk q_c from each file's origin), held by its generators
    (module docstring): O(N J) memory. ``blocks`` (N, 2, 2) are its diagonal blocks A_i. Built by
    `gyroid.drift.NoiseBasis.covariance` above `gyroid.drift.DENSE_WHITENING_MAX` plateaus; `factor` is
    computed once."""

    def __init__(self, blocks, start_s, length_s, group, origin_s, taus, flicker_weight: float, drift: dict):
        self.blocks = np.asarray(blocks, dtype=np.float64)
        self.drift = {k: float(drift.get(k, 0.0)) for k in ("flicker_x", "rw_x", "flicker_y", "rw_y")}
        a, L = np.asarray(start_s, float), np.asarray(length_s, float)
        g = np.asarray(group)
        self.perm = np.lexsort((a, g))
        self._a, self._L, self._g = a, L, g
        self._origin = np.asarray(origin_s, float)
        self._taus = np.asarray(taus, float)
        self._w = float(flicker_weight)

    def __len__(self) -> int:
        return len(self.blocks)

    def _generators(self):
        """(A, U, V, psi, ex) in factor order (module docstring)."""
        p = self.perm
        a, L, g = self._a[p], self._L[p], self._g[p]
        N = len(a)
        gap = np.zeros(N)
        gap[1:] = np.maximum(a[1:] - (a[:-1] + L[:-1]), 0.0)
        first = np.ones(N, bool)
        first[1:] = g[1:] != g[:-1]
        cols_u, cols_v, cols_psi, cols_ex, chan = [], [], [], [], []
        for c, ch in enumerate("xy"):
            F, q = self.drift[f"flicker_{ch}"], self.drift[f"rw_{ch}"]
            if F > 0:
                for tau in self._taus:
                    s = -np.expm1(-L / tau) * tau / L
                    cols_u.append(s)
                    cols_v.append(F**2 * self._w * s)
                    cols_psi.append(np.exp(-gap / tau))
                    cols_ex.append(np.exp(-L / tau))
                    chan.append(c)
            if q > 0:
                cols_u.append(np.ones(N))
                cols_v.append(q**2 * (a - self._origin[p] + L / 2.0))
                cols_psi.append(np.ones(N))
                cols_ex.append(np.ones(N))
                chan.append(c)
        J = len(chan)
        U, V = np.zeros((N, J, 2)), np.zeros((N, J, 2))
        for k, c in enumerate(chan):
            U[:, k, c], V[:, k, c] = cols_u[k], cols_v[k]
        psi = np.array(cols_psi).T.reshape(N, J) * ~first[:, None]
        ex = np.array(cols_ex).T.reshape(N, J)
        psi[psi < TINY] = 0.0
        ex[ex < TINY] = 0.0
        return self.blocks[p], U, V, psi, ex

    @functools.cached_property
    def factor(self) -> Factor:
        """C = G Gᵀ (module docstring); a `numpy.linalg.LinAlgError` where a D_i is not positive definite."""
        A, U, V, psi, ex = self._generators()
        put = jax.device_put
        W, R, Ri, hl = _factorise(put(A), put(U), put(V), put(psi), put(ex))
        if not np.all(np.isfinite(np.asarray(R))):
            raise np.linalg.LinAlgError("the plateau covariance's semiseparable factor is not positive definite")
        return Factor(put(U), put(psi), put(ex), W, R, Ri, put(self.perm), hl)

    def dense(self) -> np.ndarray:
        """The dense (2N, 2N) matrix, ordered [x_0, y_0, …] (O(N²): tests and small logs): G Gᵀ."""
        N = len(self)
        G = lower_times(self.factor, np.eye(2 * N))
        return G @ G.T

    def diagonal(self) -> np.ndarray:
        """The (N, 2, 2) diagonal blocks."""
        return self.blocks
