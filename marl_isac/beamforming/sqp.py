"""Batched sequential quadratic programming for the CRB beam problem in the reduced basis (``crb_fast``, T >= 2).

Problem (:class:`ReducedProblem`, N problems at once): minimise the mean / max / sum of the per-target CRBs
f(Z), Z = sum_k c_k c_k^H, c_k = E_k z_k (:mod:`marl_isac.beamforming.reduced`), over z (N, K, r) under the K power
constraints ||z_k||^2 <= P_um,k (12d) and the C interference constraints sum_k |h_kc z_k|^2 <= I_c (12b), all
written x^T Q_i x <= 1 in the real coordinates x = [Re z, Im z] (n = 2 K r; "max" adds the epigraph variable s).
"illumination" (minus the summed illumination, a quadratic) is the same machinery for the T = 1 slots that the
dual of :mod:`marl_isac.beamforming.illumination` does not certify.

Method (:func:`sqp_solve`), every live problem of the batch at once:

- the model: the gradient of f and the Hessian d^2 f = J^T H_Z J + 2 sum_k E_k^H G E_k (real form; G = df/dZ
  analytic, :func:`marl_isac.physics.crb.crb_and_gradient_of`; J = dZ/dx; H_Z the T^2 x T^2 Hessian in the
  coordinates of Z by forward differences of G, evaluated in the same batched call as G, at every accepted point),
  plus sum_i nu_i d^2 g_i with the multipliers of the last QP and an augmented-Lagrangian term on the constraints
  active at the last QP and now, then |eigenvalues| floored at a relative ``floor`` (a descent metric that also
  leaves saddles; Levenberg-Marquardt damping, adapted: x 0.1 after a full step, x 10 after one below 1/4, x 3
  after a full step that was capped);
- the QP on the linearised constraints solved on its (K + C)-dimensional dual (:func:`qp_active_set`): the last
  active set first, all subsets only where it is not the solution;
- a step capped at half the width of the feasible set, then Armijo backtracking (full step first), each trial
  point corrected (two Gauss-Newton steps) onto the QP's active constraints at their linearised values and scaled
  into the feasible set, so iterates stay feasible and the objective decreases monotonically;
- stop where the predicted decrease is below ``tol`` (relative), or after a full uncapped step whose predicted
  decrease is below 1e-6 relative and 1 % of the one before (superlinear convergence seen).

Only the live problems are indexed; every problem's iterates depend on its own data alone (a problem's answer does
not depend on the batch it is solved in).
"""

from __future__ import annotations

import copy

import numpy as np

from marl_isac.beamforming.reduced import Reduced
from marl_isac.physics.crb import EchoModel, crb_and_gradient_of, crb_of

_ARMIJO = 1e-4
_BACKTRACK = 0.3  # backtracking grid 0.3^k, k = 1 .. 14 (down to ~5e-8), all trial points evaluated at once
_N_BACKTRACK = 15
_FD_STEP = 1e-5  # forward-difference step for H_Z, relative to max(||Z||, sigma^2 / M)
_FLOOR_START = 3e-2  # relative eigenvalue floor of the SQP metric (module docstring), between the two bounds
_FLOOR_MIN = 1e-12
_FLOOR_CAPPED = 3.0
_AUGMENT = 10.0  # weight of the augmented-Lagrangian term, relative to the Lagrangian Hessian's size
_NEAR_ACTIVE = 1e-6  # augmented-Lagrangian term only on constraints this close to the boundary (normalised)
_LAST_STEP = 1e-6  # relative predicted decrease of a full step after which the SQP stops
_CHUNK = 2048  # CRB evaluations per numpy batch (:func:`chunked`): the FIMs stay in cache (~25 % faster)
AGGREGATES = {"mean": np.mean, "sum": np.sum, "max": np.max}
#: what :class:`ReducedProblem` minimises: an aggregate of the CRBs, or minus the summed illumination
KINDS: tuple[str, ...] = ("mean", "max", "sum", "illumination")


def hermitian_basis(n: int) -> np.ndarray:
    """An orthonormal basis B_j (n^2, n, n) of the n x n Hermitian matrices under <X, Y> = Tr(X Y)."""
    out = []
    for a in range(n):
        m = np.zeros((n, n), dtype=complex)
        m[a, a] = 1.0
        out.append(m)
    for a in range(n):
        for b in range(a + 1, n):
            m = np.zeros((n, n), dtype=complex)
            m[a, b] = m[b, a] = 1.0 / np.sqrt(2.0)
            out.append(m)
            m = np.zeros((n, n), dtype=complex)
            m[a, b], m[b, a] = 1j / np.sqrt(2.0), -1j / np.sqrt(2.0)
            out.append(m)
    return np.stack(out)


def realblock(m: np.ndarray) -> np.ndarray:
    """Real form [[Re M, -Im M], [Im M, Re M]] of a Hermitian form z^H M z in x = [Re z, Im z]; (..., 2n, 2n)."""
    n = m.shape[-1]
    out = np.empty((*m.shape[:-2], 2 * n, 2 * n))  # filled by blocks: ~10x faster than concatenating the views
    out[..., :n, :n] = out[..., n:, n:] = m.real
    out[..., :n, n:] = -m.imag
    out[..., n:, :n] = m.imag
    return out


def chunked(fn, echo: EchoModel, z: np.ndarray):
    """fn(echo, z) (Z (N, ..., T, T), the model's slots (N, ...) broadcasting against it) evaluated on slices of the
    leading axis of at most ~_CHUNK CRB evaluations each, concatenated: the same numbers as one call, but the
    intermediate arrays of the FIMs stay in cache (~25 % faster for the large batches of the first iterations)."""
    n_ = z.shape[0]
    step = max(1, _CHUNK // max(int(np.prod(z.shape[1:-2])), 1))
    if n_ <= step:
        return fn(echo, z)
    parts = [fn(echo.take(slice(lo, lo + step)), z[lo : lo + step]) for lo in range(0, n_, step)]
    if isinstance(parts[0], tuple):
        return tuple(np.concatenate(p, axis=0) for p in zip(*parts, strict=True))
    return np.concatenate(parts, axis=0)


class ReducedProblem:
    """N problems of the reduced basis in real coordinates x (N, n), n = 2 K r (+1 for the epigraph variable s of
    "max"); ``echo``: the BS side of each problem's slot (None for "illumination"). ``scale`` (N,): the value the
    objective is divided by (a start's objective, so that the tolerances are relative). :meth:`take` gives the
    problems ``rows`` as a problem of their own (views of the same data)."""

    def __init__(self, red: Reduced, kind: str, echo: EchoModel | None, scale: np.ndarray | None = None) -> None:
        self.red = red
        self.kind = kind
        n_, k, t, r = red.shape
        self.k, self.t, self.r = k, t, r
        self.m = k * r  # complex unknowns
        self.epi = kind == "max"
        self.n = 2 * self.m + (1 if self.epi else 0)
        self.echo = echo
        # quadratic constraints x^T Q_i x <= 1: K powers (Q = I on UAV i's coordinates / P_um,i), C interferences
        # (Q = the real form of blockdiag_i(h_ic^H h_ic) / I_c); never formed densely
        self.m_q = k + red.h.shape[2]
        self.p_safe = np.where(red.p_max > 0, red.p_max, 1.0)  # (N, K)
        self.scale = np.ones(n_) if scale is None else scale
        self.radius = np.sqrt(np.sum(red.p_max, axis=-1))
        n_terms = 1 if kind == "illumination" else t
        self.weights = np.full(n_terms, 1.0 / n_terms) if kind == "mean" else np.ones(n_terms)
        self.basis_h = hermitian_basis(t)
        # UAV i's r x r block inside an m x m matrix: its rows and columns (K, r, r), for block-diagonal fills
        blk = np.arange(k)[:, None, None] * r
        self._blk_row = np.broadcast_to(blk + np.arange(r)[None, :, None], (k, r, r))
        self._blk_col = np.broadcast_to(blk + np.arange(r)[None, None, :], (k, r, r))
        self._uav_of = np.arange(self.m) // r  # the UAV of complex coordinate j
        if kind == "illumination":  # -sum_kt |c_kt|^2 = -z^H blockdiag_k(E_k^H E_k) z
            full = np.zeros((n_, self.m, self.m), dtype=complex)
            full[:, self._blk_row, self._blk_col] = np.conj(np.swapaxes(red.e, -1, -2)) @ red.e
            self.illum = realblock(full)

    def take(self, rows: np.ndarray) -> ReducedProblem:
        """The problems ``rows`` (their data, scale and illumination matrices)."""
        out = copy.copy(self)
        out.red = Reduced(*(getattr(self.red, f)[rows] for f in Reduced.__dataclass_fields__))
        out.echo = None if self.echo is None else self.echo.take(rows)
        out.p_safe, out.scale, out.radius = self.p_safe[rows], self.scale[rows], self.radius[rows]
        if self.kind == "illumination":
            out.illum = self.illum[rows]
        return out

    # ------------------------------------------------------------------------------------------------ pieces
    def z_of(self, x: np.ndarray) -> np.ndarray:
        """Complex coordinates (..., K, r) of x (..., n)."""
        z = x[..., : self.m] + 1j * x[..., self.m : 2 * self.m]
        return z.reshape(*x.shape[:-1], self.k, self.r)

    def _lifted(self, a: np.ndarray, extra: int) -> np.ndarray:
        """A per-problem array (N, ...) with ``extra`` unit axes after N (to broadcast against (N, S.., ...))."""
        return a.reshape(a.shape[:1] + (1,) * extra + a.shape[1:])

    def echo_of(self, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """c (N, ..., K, T) and Z (N, ..., T, T) of z (N, ..., K, r)."""
        e = self._lifted(self.red.e, z.ndim - 3)
        c = (e @ z[..., None])[..., 0]
        return c, np.swapaxes(c, -1, -2) @ np.conj(c)

    def crbs(self, x: np.ndarray) -> np.ndarray:
        """Per-target CRBs (N, ..., T) of x (N, ..., n) (for "illumination": minus the summed illumination,
        (N, ..., 1)), unnormalised."""
        z = self.z_of(x[..., : 2 * self.m])
        c, zz = self.echo_of(z)
        if self.kind == "illumination":
            return -np.sum(c.real**2 + c.imag**2, axis=(-2, -1))[..., None]
        return chunked(crb_of, self.echo.lift(z.ndim - 3), zz)

    def merit(self, x: np.ndarray) -> np.ndarray:
        """The normalised objective (N, ...) of x (N, ..., n): the aggregate of CRB_t / scale (the epigraph variable
        ignored), or minus the normalised illumination."""
        crb = self.crbs(x) / self._lifted(self.scale, x.ndim - 2)[..., None]
        if self.epi:
            return np.max(crb, axis=-1)
        return crb @ self.weights

    def value(self, x: np.ndarray) -> np.ndarray:
        """The unnormalised objective (N,) of x (N, n): the aggregate of the CRBs (or minus the illumination)."""
        raw = self.crbs(x)
        return raw[:, 0] if self.kind == "illumination" else AGGREGATES[self.kind](raw, axis=-1)

    def restore(self, x: np.ndarray) -> np.ndarray:
        """x (N, ..., n) pulled onto the feasible set: each UAV's z_k scaled down to ||z_k||^2 <= P_um,k, then all
        jointly to every CU's budget (homogeneous constraints: a common factor <= 1 keeps the powers)."""
        z = self.z_of(x[..., : 2 * self.m])  # (N, ..., K, r)
        extra = z.ndim - 3
        power = np.sum(z.real**2 + z.imag**2, axis=-1)
        z = z * np.sqrt(np.minimum(1.0, self._lifted(self.red.p_max, extra) / np.maximum(power, 1e-300)))[..., None]
        hz = self._lifted(self.red.h, extra) @ z[..., None]  # (N, ..., K, C, 1)
        interf = np.sum(hz.real**2 + hz.imag**2, axis=(-3, -1))  # (N, ..., C)
        worst = np.max(interf / self._lifted(self.red.budget, extra), axis=-1, initial=0.0)
        z = z * np.sqrt(np.minimum(1.0, 1.0 / np.maximum(worst, 1e-300)))[..., None, None]
        out = x.copy()
        flat = z.reshape(*z.shape[:-2], self.m)
        out[..., : self.m] = flat.real
        out[..., self.m : 2 * self.m] = flat.imag
        return out

    def quadratic(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Values x^T Q_i x - 1 (N, S, K + C) and gradients (N, S, K + C, n) of the power and CU constraints at
        x (N, S, n), from the UAVs' coordinates directly (the dense Q_i never formed)."""
        z = self.z_of(x[..., : 2 * self.m])  # (N, S, K, r)
        p = self.p_safe[:, None, :]  # (N, 1, K)
        budget = self.red.budget[:, None, :]  # (N, 1, C)
        power = np.sum(z.real**2 + z.imag**2, axis=-1) / p - 1.0  # (N, S, K)
        hz = (self.red.h[:, None] @ z[..., None])[..., 0]  # (N, S, K, C)
        interf = np.sum(hz.real**2 + hz.imag**2, axis=-2) / budget - 1.0  # (N, S, C)
        k, m = self.k, self.m
        grad = np.zeros((*x.shape[:-1], k + interf.shape[-1], x.shape[-1]))
        # d ||z_i||^2 / P_i: 2 [Re z_i, Im z_i] / P_i in UAV i's block (row i, UAV i's r coordinates)
        own = (2.0 * z / p[..., None]).reshape(*z.shape[:-2], m)
        coord = np.arange(m)
        grad[..., self._uav_of, coord] = own.real
        grad[..., self._uav_of, m + coord] = own.imag
        # d sum_i |h_ic z_i|^2 / I_c: 2 [Re, Im] of h_ic^H (h_ic z_i) / I_c
        v = np.conj(self.red.h[:, None]) * (hz * (2.0 / budget[:, :, None, :]))[..., None]  # (N, S, K, C, r)
        v = np.swapaxes(v, -2, -3).reshape(*x.shape[:-1], -1, m)  # (N, S, C, K r)
        grad[..., k:, :m] = v.real
        grad[..., k:, m : 2 * m] = v.imag
        return np.concatenate([power, interf], axis=-1), grad

    def curvature(self, nu: np.ndarray) -> np.ndarray:
        """sum_i nu_i Q_i (N, n, n) of the quadratic constraints (:meth:`quadratic`) for multipliers nu (N, K + C):
        diagonal on the UAVs' power blocks, the real form of blockdiag_i(sum_c nu_c h_ic^H h_ic / I_c) for the CUs."""
        k, m = self.k, self.m
        h = self.red.h  # (N, K, C, r)
        wc = nu[:, k:] / self.red.budget  # (N, C)
        full = np.zeros((nu.shape[0], m, m), dtype=complex)
        full[:, self._blk_row, self._blk_col] = np.einsum("nc,nkci,nkcj->nkij", wc, np.conj(h), h)
        out = np.zeros((nu.shape[0], self.n, self.n))
        out[:, : 2 * m, : 2 * m] = realblock(full)
        diag = (nu[:, :k] / self.p_safe)[:, self._uav_of]  # (N, m): UAV i's r coordinates
        idx = np.arange(m)
        out[:, idx, idx] += diag
        out[:, m + idx, m + idx] += diag
        return out

    def local_model(self, x: np.ndarray) -> LocalModel:
        """Everything the SQP needs of the objective at x (N, n): per-target values, gradients and (for the CRB
        kinds) the Hessians in Z and the pieces of the Hessian in x (:class:`LocalModel`); the gradient G and its
        forward differences along the Hermitian basis come from one batched call (1 + T^2 evaluations)."""
        xs = x[:, : 2 * self.m]
        s = self.scale[:, None]
        if self.kind == "illumination":
            g = 2.0 * np.einsum("nij,nj->ni", self.illum, xs)
            val = np.einsum("ni,ni->n", xs, g) / 2.0
            return LocalModel(-val[:, None] / s, -g[:, None, :] / s[..., None], None, None, None, None)
        t = self.t
        bh = self.basis_h  # (T^2, T, T)
        c, zz = self.echo_of(self.z_of(xs))
        step = _FD_STEP * np.maximum(np.linalg.norm(zz, axis=(-2, -1)), self.echo.noise / t)
        points = np.concatenate([zz[:, None], zz[:, None] + step[:, None, None, None] * bh[None]], axis=1)
        crb, grads = chunked(crb_and_gradient_of, self.echo.lift(1), points)  # (N, 1 + T^2, T), (.., T, T, T)
        grad_z = grads[:, 0]  # (N, T, T, T)
        dg = (grads[:, 1:] - grad_z[:, None]) / step[:, None, None, None, None]  # (N, T^2, T, T, T)
        h_z = np.real(np.einsum("iab,njtba->ntij", bh, dg))
        h_z = 0.5 * (h_z + np.swapaxes(h_z, -1, -2))  # (N, T, T^2, T^2)
        g_coord = np.real(np.einsum("jab,ntba->ntj", bh, grad_z))  # (N, T, T^2): coordinates of G_t
        # J = dZ/dx in the basis: xi_j = sum_k 2 Re(c_k^H B_j E_k z_k)
        cb = np.conj(c)[:, None] @ bh[None]  # (N, T^2, K, T): c_k^H B_j
        u = (cb[..., None, :] @ self.red.e[:, None])[..., 0, :].reshape(x.shape[0], t * t, self.m)
        jac = np.concatenate([2.0 * u.real, -2.0 * u.imag], axis=-1)  # (N, T^2, 2m)
        grad = g_coord @ jac  # (N, T, 2m)
        return LocalModel(crb[:, 0] / s, grad / s[..., None], h_z, grad_z, jac, s[:, 0])

    def hessian(self, model: LocalModel, weights: np.ndarray) -> np.ndarray:
        """sum_t weights_t d^2 CRB_t / scale (N, 2m, 2m) from :meth:`local_model` (weights (N, T'): the aggregate's
        weights, or the epigraph constraints' multipliers for "max"): J^T (sum_t w_t H_Z,t) J
        + 2 blockdiag_k(E_k^H (sum_t w_t G_t) E_k) in real form; the T Hessians themselves are never formed."""
        if self.kind == "illumination":
            return -2.0 * self.illum * (weights[:, 0] / self.scale)[:, None, None]
        ws = weights / model.scale[:, None]  # (N, T)
        h_w = np.einsum("nt,ntij->nij", ws, model.h_z)
        g_w = np.einsum("nt,ntab->nab", ws, model.grad_z)
        e = self.red.e
        m_blk = np.zeros((e.shape[0], self.m, self.m), dtype=complex)
        m_blk[:, self._blk_row, self._blk_col] = np.conj(np.swapaxes(e, -1, -2)) @ g_w[:, None] @ e
        return np.swapaxes(model.jac, -1, -2) @ h_w @ model.jac + 2.0 * realblock(m_blk)


class LocalModel:
    """The objective's local model at N points (:meth:`ReducedProblem.local_model`): values (N, T') and gradients
    (N, T', 2m) of CRB_t / scale; for the CRB kinds also h_z (N, T, T^2, T^2), grad_z (N, T, T, T), jac
    (N, T^2, 2m) and scale (N,) for :meth:`ReducedProblem.hessian`."""

    __slots__ = ("values", "grads", "h_z", "grad_z", "jac", "scale")

    def __init__(self, values, grads, h_z, grad_z, jac, scale) -> None:
        self.values, self.grads, self.h_z, self.grad_z, self.jac, self.scale = values, grads, h_z, grad_z, jac, scale

    def take(self, rows: np.ndarray) -> LocalModel:
        """The models of the points ``rows``."""
        return LocalModel(*(None if v is None else v[rows] for v in (getattr(self, f) for f in self.__slots__)))


# ---------------------------------------------------------------------------------------------------- the QP
def pd_inverse(hess: np.ndarray, floor: np.ndarray) -> np.ndarray:
    """|H|^-1 (N, n, n): H's eigenvalues replaced by max(|lambda|, floor max|lambda|) (a descent metric; the
    relative ``floor`` (N,) damps steps along directions of little curvature, Levenberg-Marquardt style)."""
    lam, vec = np.linalg.eigh(hess)
    mag = np.abs(lam)
    mag = np.maximum(mag, floor[:, None] * np.max(mag, axis=-1, keepdims=True) + 1e-300)
    return (vec / mag[:, None, :]) @ np.swapaxes(vec, -1, -2)


def _subsets(m: int) -> np.ndarray:
    """All 2^m active sets as a boolean table (2^m, m)."""
    idx = np.arange(2**m)
    return ((idx[:, None] >> np.arange(m)[None, :]) & 1).astype(bool)


def _active_set_duals(mm: np.ndarray, b: np.ndarray, sets: np.ndarray) -> tuple[np.ndarray, ...]:
    """For the dual system M (N, m, m), b (N, m) of :func:`qp_active_set` and active sets (N or 1, S, m): the
    multipliers nu_S = M_SS^-1 b_S (N, S, m) (zero off S), whether each set is the QP's solution (N, S) and its
    dual value nu^T b - nu^T M nu / 2 (N, S)."""
    m = mm.shape[-1]
    on = sets[:, :, :, None] & sets[:, :, None, :]
    scale = np.max(np.abs(np.diagonal(mm, axis1=-2, axis2=-1)), axis=-1)[:, None, None, None] + 1e-300
    eye = np.eye(m, dtype=bool)[None, None]
    mat = np.where(on, mm[:, None], 0.0) + np.where(eye & ~on, scale, 0.0) + 1e-13 * scale * eye
    rhs = np.where(sets, b[:, None, :], 0.0)
    nu = np.linalg.solve(mat, rhs[..., None])[..., 0]  # (N, S, m)
    nu = np.where(sets, nu, 0.0)
    slack = b[:, None, :] - nu @ np.swapaxes(mm, -1, -2)
    size = np.abs(b[:, None, :]) + np.einsum("nkk->nk", mm)[:, None, :] * np.max(np.abs(nu), axis=-1, keepdims=True)
    tol = 1e-10 * size
    valid = np.all(np.where(sets, nu >= -tol, slack <= tol), axis=-1)
    dual = np.sum(nu * (b[:, None, :] - 0.5 * (nu @ mm)), axis=-1)
    return nu, valid, dual


def qp_active_set(
    w_inv: np.ndarray, grad: np.ndarray, a: np.ndarray, g: np.ndarray, guess: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """min grad^T d + d^T W d / 2 s.t. g_i + a_i^T d <= 0 (W positive definite), by enumerating the active sets.

    w_inv (N, n, n) = W^-1; grad (N, n); a (N, m, n) constraint gradients; g (N, m) constraint values (<= 0, so
    d = 0 is feasible). With u = W^-1 grad, M = A^T W^-1 A and b = g - A^T u, the active set S gives
    nu_S = M_SS^-1 b_S and d = -u - W^-1 A_S nu_S; it is the solution iff nu_S >= 0 and b_i - (M nu)_i <= 0 off S.
    Of the valid sets the one with the largest dual value nu^T b - nu^T M nu / 2 is taken. ``guess`` (N, m) bool,
    an active set tried first (the last iteration's): where it is valid it is the solution (the QP is strictly
    convex, its KKT point unique) and the 2^m sets are enumerated only for the other rows. Returns (d, nu (N, m)).
    """
    n_, m = g.shape
    u = (w_inv @ grad[..., None])[..., 0]
    y = w_inv @ np.swapaxes(a, -1, -2)  # (N, n, m) W^-1 A
    mm = a @ y  # (N, m, m)
    b = g - (a @ u[..., None])[..., 0]
    nu_b = np.zeros((n_, m))
    rest = np.arange(n_)
    if guess is not None:
        nu_g, valid_g, _ = _active_set_duals(mm, b, guess[:, None, :])
        nu_b = np.where(valid_g, nu_g[:, 0], 0.0)
        rest = np.flatnonzero(~valid_g[:, 0])
    if rest.size:
        nu, valid, dual = _active_set_duals(mm[rest], b[rest], _subsets(m)[None])
        best = np.argmax(np.where(valid, dual, -np.inf), axis=1)
        # none valid (numerically): the unconstrained step
        nu_b[rest] = np.where(np.any(valid, axis=1)[:, None], nu[np.arange(rest.size), best], 0.0)
    d = -u - (y @ nu_b[..., None])[..., 0]
    return d, nu_b


# ---------------------------------------------------------------------------------------------------- the SQP
def sqp_solve(prob: ReducedProblem, x0: np.ndarray, tol: float = 1e-10, max_iter: int = 60) -> np.ndarray:
    """Minimise prob's objective from x0 (N, n) by SQP (module docstring); returns x (N, n), feasible.

    The Hessian of the Lagrangian W = d^2 f + sum_i nu_i d^2 g_i (multipliers of the last QP; for "max" the
    epigraph constraints CRB_t / f_0 - s <= 0 are among the g_i) is made positive definite by |eigenvalues|; the
    QP of :func:`qp_active_set` on the linearised constraints gives the step; a backtracking (Armijo) search along
    x + alpha d with every trial point corrected onto the QP's active constraints and scaled into the feasible set
    (:func:`_line_search`) accepts it. The local model of an accepted point is kept for the next iteration.
    """
    x = prob.restore(x0)
    n_ = x.shape[0]
    m_q = prob.m_q
    m = m_q + (prob.t if prob.epi else 0)
    nu = np.zeros((n_, m))
    live = np.arange(n_)
    f_cur = prob.merit(x)
    if prob.epi:
        x[:, -1] = f_cur
    alphas = _BACKTRACK ** np.arange(1, _N_BACKTRACK)
    floor = np.full(n_, _FLOOR_START)
    prev = np.zeros(n_)  # predicted decrease of each problem's last step (0: none yet)
    model = prob.local_model(x)
    sub = prob
    for _ in range(max_iter):
        if live.size == 0:
            break
        xr, nr = x[live], nu[live]
        g_q, a_q = (v[:, 0] for v in sub.quadratic(xr[:, None]))  # x^T Q_i x - 1, 2 Q_i x
        lag = sub.curvature(2.0 * nr[:, :m_q])
        if prob.epi:
            nt = live.size
            grad = np.zeros((nt, prob.n))
            grad[:, -1] = 1.0
            g_e = model.values - xr[:, -1:]
            a_e = np.concatenate([model.grads, -np.ones((nt, prob.t, 1))], axis=-1)
            lag[:, :-1, :-1] += sub.hessian(model, nr[:, m_q:])
            lag[:, -1, -1] += 1.0  # s enters linearly: a unit curvature keeps W definite (the correction fixes s)
            g_all = np.concatenate([g_q, g_e], axis=1)
            a_all = np.concatenate([a_q, a_e], axis=1)
        else:
            grad = model.grads.swapaxes(-1, -2) @ prob.weights
            lag = lag + sub.hessian(model, np.broadcast_to(prob.weights, (live.size, prob.weights.size)))
            g_all, a_all = g_q, a_q
        # augmented Lagrangian term rho A_act^T A_act on the constraints active at the last QP and now: it leaves
        # the QP's answer on their tangent space unchanged but makes a Lagrangian Hessian that is definite only on
        # that tangent space (a constrained minimum) definite, so the flip below does not distort it
        near = (nr > 0) & (g_all > -_NEAR_ACTIVE)
        if np.any(near):
            a_n = a_all * near[..., None]
            size = np.max(np.abs(lag), axis=(-2, -1)) / np.maximum(np.max(np.sum(a_n**2, -1), -1), 1e-300)
            lag = lag + (_AUGMENT * size)[:, None, None] * (np.swapaxes(a_n, -1, -2) @ a_n)
        d, nu_new = qp_active_set(pd_inverse(lag, floor[live]), grad, a_all, np.minimum(g_all, 0.0), nr > 0)
        # a step longer than the feasible set is wide (its radius sqrt(sum_k P_um,k)) is cut to half that width
        radius = sub.radius
        length = np.linalg.norm(d[:, : 2 * prob.m], axis=-1)
        d = d * np.minimum(1.0, 0.5 * radius / np.maximum(length, 1e-300))[:, None]
        slope = np.einsum("nx,nx->n", grad, d)  # < 0 unless converged
        act = nu_new[:, :m_q] > 0  # in the QP's active set
        # converged problems (the predicted decrease below tol) take no line search: they stop here
        go = np.flatnonzero(-slope > tol * np.abs(f_cur[live]))
        pick_x, pick_f, step = xr.copy(), np.full(live.size, np.inf), np.zeros(live.size)
        if go.size:
            part = sub.take(go) if go.size < live.size else sub
            pick_x[go], pick_f[go], step[go] = _line_search(
                part, xr[go], d[go], slope[go], f_cur[live[go]], alphas, act[go], g_q[go], a_q[go]
            )
        moved = np.isfinite(pick_f) & (slope < 0)
        pick_f = np.where(moved, pick_f, f_cur[live])
        gain = f_cur[live] - pick_f
        # the floor: x 0.1 after a full step, x 10 after one below 1/4, and x _FLOOR_CAPPED after a full step that
        # was capped (the model's minimiser far outside the set: more damping turns the next step toward the
        # well-curved directions; shrinking it there made the next step longer still and capped again)
        fl = floor[live]
        full = fl * np.where(length > 0.5 * radius, _FLOOR_CAPPED, 0.1)
        floor[live] = np.clip(np.where(step >= 1.0, full, np.where(step < 0.25, fl * 10.0, fl)), _FLOOR_MIN, 1.0)
        new_x = np.where(moved[:, None], pick_x, xr)
        f_cur[live] = pick_f
        if prob.epi:
            new_x[:, -1] = pick_f  # s = max_t CRB_t / f_0: the epigraph constraints active
        x[live] = new_x
        nu[live] = nu_new
        scale = np.abs(pick_f)
        # the Newton end game: a full, uncapped step whose predicted decrease is below _LAST_STEP and below 1 % of
        # the last one (superlinear convergence seen, not a start on a saddle's flat top, where the predicted
        # decrease is as small but grows) ends the run: the point it reaches is converged to far below that
        last = moved & (step >= 1.0) & (length <= 0.5 * radius)
        last &= (-slope <= _LAST_STEP * scale) & (-slope <= 1e-2 * prev[live])
        prev[live] = np.where(moved, -slope, 0.0)  # the predicted decrease of the step just taken
        small = (-slope <= tol * scale) | (moved & (gain <= 1e-4 * tol * scale)) | last
        keep = np.flatnonzero(moved & ~small)
        if keep.size and keep.size < live.size:
            sub = sub.take(keep)
        live = live[keep]
        if live.size:
            model = sub.local_model(x[live])
    return x


def _correct(
    prob: ReducedProblem, y: np.ndarray, act: np.ndarray, target: np.ndarray
) -> np.ndarray:
    """Second-order correction: y (N, S, n) moved onto the quadratic constraints in ``act`` (N, m_q), the active
    set of the last QP, at their linearised values ``target`` (N, S, m_q) (<= 0: the boundary for a constraint
    active now, a fraction of the way to it for one the QP step reaches), by two Gauss-Newton steps
    delta = -A^T (A A^T)^-1 (g - target)_act (A their gradients); then :meth:`ReducedProblem.restore` guarantees
    feasibility. Without it a step along an active CU constraint followed by a joint down-scaling left every power
    budget slack, and the iterates zig-zagged (linear convergence); correcting only onto constraints already on
    the boundary let the second-order overshoot of a step onto a nearly active one trigger that down-scaling at
    every iteration, so the iterates crept onto it geometrically (~0.8 per iteration)."""
    if not np.any(act):
        return prob.restore(y)
    y0 = y
    on = act[:, None, :]  # (N, 1, m)
    m = act.shape[-1]
    pad = np.where(np.eye(m, dtype=bool) & ~on[..., None], 1.0, 0.0) + 1e-14 * np.eye(m)
    for _ in range(2):
        g, a = prob.quadratic(y)  # (N, S, m), (N, S, m, n)
        g = np.where(on, g - target, 0.0)
        a = a * on[..., None]
        lam = np.linalg.solve(a @ np.swapaxes(a, -1, -2) + pad, g[..., None])
        y = y - (np.swapaxes(a, -1, -2) @ lam)[..., 0]
    return prob.restore(np.where(np.isfinite(y), y, y0))


def _line_search(
    prob: ReducedProblem,
    x: np.ndarray,
    d: np.ndarray,
    slope: np.ndarray,
    f0: np.ndarray,
    alphas: np.ndarray,
    act: np.ndarray,
    g0: np.ndarray,
    a_q: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Armijo backtracking along x + alpha d, each trial corrected onto the QP's active constraints at their
    linearised values min(0, g0 + alpha a_q d) (:func:`_correct`; g0 (N, m_q) the constraint values at x, a_q
    (N, m_q, n) their gradients) and restored to feasibility; the full step is tried first, the grid ``alphas``
    only where it fails. Returns (x_new, f_new (inf where no step passes), alpha)."""
    slope = np.minimum(slope, 0.0)
    g0 = np.minimum(g0, 0.0)
    lin = np.einsum("nix,nx->ni", a_q, d)
    full = _correct(prob, (x + d)[:, None, :], act, np.minimum(g0 + lin, 0.0)[:, None, :])[:, 0]
    f_full = prob.merit(full)
    ok = np.isfinite(f_full) & (f_full <= f0 + _ARMIJO * slope)
    out_x, out_f, out_a = full, np.where(ok, f_full, np.inf), np.where(ok, 1.0, 0.0)
    bad = np.flatnonzero(~ok)
    for a in (alphas[:2], alphas[2:]):  # the first two backtracking steps, then the rest, where still needed
        if bad.size == 0:
            break
        part = prob.take(bad)
        trial = x[bad, None, :] + a[None, :, None] * d[bad, None, :]
        target = np.minimum(g0[bad, None, :] + a[None, :, None] * lin[bad, None, :], 0.0)
        cand = _correct(part, trial, act[bad], target)
        f_new = part.merit(cand)
        good = np.isfinite(f_new) & (f_new <= f0[bad, None] + _ARMIJO * a[None, :] * slope[bad, None])
        first = np.argmax(good, axis=1)
        hit = good[np.arange(bad.size), first]
        out_x[bad] = np.where(hit[:, None], cand[np.arange(bad.size), first], out_x[bad])
        out_f[bad] = np.where(hit, f_new[np.arange(bad.size), first], np.inf)
        out_a[bad] = np.where(hit, a[first], 0.0)
        bad = bad[~hit]
    return out_x, out_f, out_a
