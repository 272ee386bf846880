"""``crb_fast``: the CRB-minimising beams of K UAVs for T targets and C CUs, batched over slots (numpy only).

Problem: minimise the mean / max / sum of the per-target CRBs (Slepian-Bangs FIM of Appendix A through the UAV echo
covariance Z) over the beams that meet (12b) for every CU, (12c) and (12d). It is solved in the reduced basis of
:mod:`marl_isac.beamforming.reduced` (exact: an optimum lies in span{P a_kt, P H_uc,kc^H}), where the unknowns are
n = 2 K (T + C) <= 30 real coordinates x = [Re z, Im z] and the constraints are K + C convex quadratics.

Method: sequential quadratic programming (:func:`sqp_solve`) for all N = B x S (slots x starts) problems at once.
Each iteration uses the exact gradient and the Hessian

    d^2 f = J^T H_Z J + 2 sum_k E_k^H G E_k (in real form),

with G = df/dZ (analytic, :func:`marl_isac.physics.crb.crb_and_gradient_reduced`), J = dZ/dx and H_Z the T^2 x T^2
Hessian in Z (forward differences of G every few iterations, SR1 updates in between). The objective is not convex
(neither in z nor in Z, checked numerically), so the Lagrangian's Hessian gets an augmented-Lagrangian term on the
active constraints and then |eigenvalues| (a descent metric that also leaves saddles); the QP on the linearised
constraints is solved exactly by enumerating its active sets; steps are accepted by Armijo backtracking, each trial
point corrected onto the active constraints and scaled into the feasible set, so iterates stay feasible and the
objective decreases monotonically. "max" uses the epigraph: minimise s subject to CRB_t / f_0 <= s. For one target
every aggregate is the same and the CRB decreases in the illumination zeta (Proposition 1), so T = 1 maximises zeta
(a quadratic) instead and needs no ``sensing``: by the Lagrange dual in the C CU multipliers
(:func:`illumination_dual`, projected Newton), whose duality gap certifies the beams globally optimal (for one
target whenever C <= 2, the relaxation being tight); slots it does not certify go to the SQP.

Guarantee: every answer is feasible and at least as good as silent UAVs and as every start point. For T >= 2 each
start converges to a first-order stationary (KKT) point of the non-convex problem. It is a local method: the starts
of :func:`start_points` plus the best of many random feasible points (:func:`_sampled_starts`) guard against poor
local minima (the tests and ``benchmarks/multi_target.py`` measure the gap to a multi-start optimiser). For T = 1
the answer is the global optimum (to a relative duality gap of 1e-10) wherever the dual certifies it.
"""

from __future__ import annotations

import warnings

import numpy as np

from marl_isac.beamforming.base import (
    CRB_OBJECTIVES,
    NO_SENSING,
    STATUS_FALLBACK,
    STATUS_INFEASIBLE,
    STATUS_OK,
    STATUS_SILENT,
    BeamformerBase,
    BeamformerResult,
    SensingCSI,
    SlotCSI,
    crb_objective,
)
from marl_isac.beamforming.nullspace import project
from marl_isac.beamforming.reduced import Reduced, reduce_slots
from marl_isac.physics.crb import EchoModel, crb_and_gradient_of, crb_of, echo_model

_ARMIJO = 1e-4
_BACKTRACK = 0.3  # backtracking grid 0.3^k, k = 1 .. 14 (down to ~5e-8), all trial points evaluated at once
_N_BACKTRACK = 15
_FD_STEP = 1e-5  # central-difference step for H_Z, relative to max(||Z||, sigma^2 / M)
_SLACK = 1e-11
_FLOOR_START = 3e-2  # relative eigenvalue floor of the SQP metric: adapted (x 0.1 after a full step, x 10 after a
_FLOOR_MIN = 1e-12  # step below 1/4, x _FLOOR_CAPPED after a capped full step), between these bounds
_FLOOR_CAPPED = 3.0
_AUGMENT = 10.0  # weight of the augmented-Lagrangian term, relative to the Lagrangian Hessian's size
_NEAR_ACTIVE = 1e-6  # augmented-Lagrangian term only on constraints this close to the boundary (normalised)
_LAST_STEP = 1e-6  # relative predicted decrease of a full step after which the SQP stops (see sqp_solve)
_CHUNK = 2048  # CRB evaluations per numpy batch (_chunked, _sampled_starts): the FIMs stay in cache (~25 % faster)
_REFRESH = 4  # iterations between finite-difference Hessians in Z (SR1 updates in between)
_AGGREGATE = {"mean": np.mean, "sum": np.sum, "max": np.max}
KINDS: tuple[str, ...] = (
    "mean",
    "max",
    "sum",
    "illumination",
)  # final polish: SINR >= gamma (1 - ~1e-11), as sdr.polish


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


def _realblock(m: np.ndarray) -> np.ndarray:
    """Real form [[Re M, -Im M], [Im M, Re M]] of a Hermitian form z^H M z in x = [Re z, Im z]; (..., 2n, 2n)."""
    n = m.shape[-1]
    out = np.empty((*m.shape[:-2], 2 * n, 2 * n))  # filled by blocks: ~10x faster than concatenating the views
    out[..., :n, :n] = out[..., n:, n:] = m.real
    out[..., :n, n:] = -m.imag
    out[..., n:, :n] = m.imag
    return out


class _Problem:
    """The batched reduced problem in real coordinates x (N, n), n = 2 K r (+1 for the epigraph variable of max)."""

    def __init__(self, red: Reduced, kind: str, echo: EchoModel | None):
        self.red = red
        self.kind = kind
        n_, k, t, r = red.shape
        self.k, self.t, self.r = k, t, r
        self.m = k * r  # complex unknowns
        self.epi = kind == "max"
        self.n = 2 * self.m + (1 if self.epi else 0)
        self.echo = echo  # the BS side of every problem's slot (None for "illumination")
        # quadratic constraints x^T Q_i x <= 1: K powers (Q = I on UAV i's coordinates / P_um,i), C interferences
        # (Q = the real form of blockdiag_i(h_ic^H h_ic) / I_c); never formed densely (quadratic, curvature)
        self.m_q = k + red.h.shape[2]
        self.p_safe = np.where(red.p_max > 0, red.p_max, 1.0)  # (N, K)
        if kind == "illumination":  # -sum_kt |c_kt|^2 = -z^H (E^H E) z per UAV, normalised later
            blk = np.zeros((n_, self.m, self.m), dtype=complex)
            for i in range(k):
                ei = red.e[:, i]
                blk[:, i * r : (i + 1) * r, i * r : (i + 1) * r] = np.einsum("ntr,nts->nrs", np.conj(ei), ei)
            self.illum = _realblock(blk)
        else:
            self.basis_h = hermitian_basis(t)
        self.scale = np.ones(n_)
        self.radius = np.sqrt(np.sum(red.p_max, axis=-1))
        n_terms = 1 if kind == "illumination" else t
        self.weights = np.full(n_terms, 1.0 / n_terms) if kind == "mean" else np.ones(n_terms)

    # ------------------------------------------------------------------------------------------------ pieces
    def z_of(self, x: np.ndarray) -> np.ndarray:
        """Complex coordinates (..., K, r) of x (..., n)."""
        z = x[..., : self.m] + 1j * x[..., self.m : 2 * self.m]
        return z.reshape(*x.shape[:-1], self.k, self.r)

    def echo_of(self, x: np.ndarray, rows: np.ndarray | slice = slice(None)) -> tuple[np.ndarray, np.ndarray]:
        """c (..., K, T) and Z (..., T, T) for x (N', ..., n) belonging to problems ``rows``."""
        e = self.red.e[rows]
        z = self.z_of(x)
        extra = z.ndim - 3
        e = e.reshape(e.shape[:1] + (1,) * extra + e.shape[1:])
        c = (e @ z[..., None])[..., 0]
        return c, np.swapaxes(c, -1, -2) @ np.conj(c)

    def crbs(self, x: np.ndarray, rows: np.ndarray | slice = slice(None)) -> np.ndarray:
        """Per-target CRBs (N', ..., T) (for "illumination": minus the summed illumination, (N', ..., 1))."""
        if self.kind == "illumination":
            z = self.z_of(x)
            e = self.red.e[rows]
            e = e.reshape(e.shape[:1] + (1,) * (z.ndim - 3) + e.shape[1:])
            c = (e @ z[..., None])[..., 0]
            return -np.sum(np.abs(c) ** 2, axis=(-2, -1))[..., None]
        _, z = self.echo_of(x, rows)
        return _chunked(crb_of, self.echo.take(rows).lift(z.ndim - 3), z)

    def merit(self, x: np.ndarray, rows: np.ndarray | slice = slice(None)) -> np.ndarray:
        """The normalised objective (N', ...) of x (N', ..., n): mean / sum / max of CRB_t / f_0 (the epigraph
        variable ignored), or minus the normalised illumination."""
        crb = self.crbs(x[..., : 2 * self.m], rows)
        scale = self.scale[rows].reshape((-1,) + (1,) * (crb.ndim - 1))
        crb = crb / scale
        if self.epi:
            return np.max(crb, axis=-1)
        return np.einsum("t,...t->...", self.weights, crb)

    def restore(self, x: np.ndarray, rows: np.ndarray | slice = slice(None)) -> np.ndarray:
        """x (N', ..., n) pulled onto the feasible set: each UAV's z_k scaled down to ||z_k||^2 <= P_um,k, then all
        jointly to every CU's budget (homogeneous constraints: a common factor <= 1 keeps the powers)."""
        z = self.z_of(x[..., : 2 * self.m])  # (N', ..., K, r)
        extra = z.ndim - 3
        p = self.red.p_max[rows].reshape((-1,) + (1,) * extra + (self.k,))
        power = np.sum(z.real**2 + z.imag**2, axis=-1)
        z = z * np.sqrt(np.minimum(1.0, p / np.maximum(power, 1e-300)))[..., None]
        h = self.red.h[rows]
        h = h.reshape(h.shape[:1] + (1,) * extra + h.shape[1:])
        hz = np.einsum("...kcr,...kr->...kc", h, z)
        interf = np.sum(hz.real**2 + hz.imag**2, axis=-2)  # (..., C)
        budget = self.red.budget[rows].reshape((-1,) + (1,) * extra + (interf.shape[-1],))
        worst = np.max(interf / budget, axis=-1, initial=0.0)
        z = z * np.sqrt(np.minimum(1.0, 1.0 / np.maximum(worst, 1e-300)))[..., None, None]
        out = x.copy()
        flat = z.reshape(*z.shape[:-2], self.m)
        out[..., : self.m] = flat.real
        out[..., self.m : 2 * self.m] = flat.imag
        return out

    def quadratic(self, x: np.ndarray, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Values x^T Q_i x - 1 (N', S, K + C) and gradients (N', S, K + C, n) of the power and CU constraints at
        x (N', S, n), from the UAVs' coordinates directly (the dense Q_i only in the SQP's linearisation)."""
        z = self.z_of(x[..., : 2 * self.m])  # (N', S, K, r)
        p = self.p_safe[rows][:, None, :]  # (N', 1, K)
        h = self.red.h[rows][:, None]  # (N', 1, K, C, r)
        budget = self.red.budget[rows][:, None, :]  # (N', 1, C)
        power = np.sum(z.real**2 + z.imag**2, axis=-1) / p - 1.0  # (N', S, K)
        hz = (h @ z[..., None])[..., 0]  # (N', S, K, C)
        interf = np.sum(hz.real**2 + hz.imag**2, axis=-2) / budget - 1.0  # (N', S, C)
        k, r, m = self.k, self.r, self.m
        grad = np.zeros((*x.shape[:-1], k + interf.shape[-1], x.shape[-1]))
        for i in range(k):  # d ||z_i||^2 / P_i: 2 [Re z_i, Im z_i] / P_i in UAV i's block
            grad[..., i, i * r : (i + 1) * r] = 2.0 * z[..., i, :].real / p[..., i, None]
            grad[..., i, m + i * r : m + (i + 1) * r] = 2.0 * z[..., i, :].imag / p[..., i, None]
        # d sum_i |h_ic z_i|^2 / I_c: 2 [Re, Im] of h_ic^H (h_ic z_i) / I_c
        v = np.conj(h) * hz[..., None] * 2.0 / budget[:, :, None, :, None]  # (N', S, K, C, r)
        v = np.swapaxes(v, -2, -3).reshape(*x.shape[:-1], -1, m)  # (N', S, C, K r)
        grad[..., k:, :m] = v.real
        grad[..., k:, m : 2 * m] = v.imag
        return np.concatenate([power, interf], axis=-1), grad

    def curvature(self, nu: np.ndarray, rows: np.ndarray) -> np.ndarray:
        """sum_i nu_i Q_i (N', n, n) of the quadratic constraints (:meth:`quadratic`) for multipliers nu (N', K + C):
        diagonal on the UAVs' power blocks, the real form of blockdiag_i(sum_c nu_c h_ic^H h_ic / I_c) for the CUs."""
        k, r, m = self.k, self.r, self.m
        h = self.red.h[rows]  # (N', K, C, r)
        wc = nu[:, k:] / self.red.budget[rows]  # (N', C)
        blk = np.einsum("nc,nkci,nkcj->nkij", wc, np.conj(h), h)  # (N', K, r, r)
        full = np.zeros((rows.size, m, m), dtype=complex)
        for i in range(k):
            full[:, i * r : (i + 1) * r, i * r : (i + 1) * r] = blk[:, i]
        out = np.zeros((rows.size, self.n, self.n))
        out[:, : 2 * m, : 2 * m] = _realblock(full)
        diag = np.repeat(nu[:, :k] / self.p_safe[rows], r, axis=1)  # (N', m): UAV i's r coordinates
        idx = np.arange(m)
        out[:, idx, idx] += diag
        out[:, m + idx, m + idx] += diag
        return out

    def derivatives(
        self, x: np.ndarray, rows: np.ndarray, weights: np.ndarray, memory: _Curvature | None = None
    ) -> tuple[np.ndarray, ...]:
        """Per-target normalised CRB values (N', T'), gradients (N', T', 2m) and the weighted sum of their Hessians
        sum_t weights_t d^2 CRB_t / f_0 (N', 2m, 2m) at x (N', n) of the problems ``rows`` (T' = 1 for
        "illumination": minus the summed illumination); ``weights`` (N', T') (the aggregate's weights, or the
        epigraph constraints' multipliers for "max"). Only the weighted sum is ever needed, so the T' Hessians are
        never formed: the Hessians in Z and the gradients G_t are contracted with the weights first.

        H_Z comes from ``memory`` (forward differences where it asks for a refresh, else its SR1 update)."""
        xs = x[:, : 2 * self.m]
        n_ = x.shape[0]
        s = self.scale[rows][:, None]
        if self.kind == "illumination":
            illum = self.illum[rows]
            g = 2.0 * np.einsum("nij,nj->ni", illum, xs)
            val = np.einsum("ni,ni->n", xs, g) / 2.0
            hess = -2.0 * illum * (weights[:, 0] / s[:, 0])[:, None, None]
            return -val[:, None] / s, -g[:, None, :] / s[..., None], hess
        t = self.t
        e = self.red.e[rows]
        echo = self.echo.take(rows)
        c, z = self.echo_of(xs, rows)
        crb, grad_z = crb_and_gradient_of(echo, z)  # (N', T), (N', T, T, T)
        bh = self.basis_h  # (T^2, T, T)
        xi = np.real(np.einsum("jab,nba->nj", bh, z))  # coordinates of Z
        g_coord = np.real(np.einsum("jab,ntba->ntj", bh, grad_z))  # (N', T, T^2): coordinates of G_t
        if memory is None:
            memory = _Curvature(n_, t, self.basis_h.shape[0])
            rows_m = np.arange(n_)
        else:
            rows_m = rows
        fresh = memory.stale(rows_m)
        h_z = memory.update(rows_m, xi, g_coord)
        if np.any(fresh):
            sel = np.flatnonzero(fresh)
            h_z[sel] = _fd_hessian(echo.take(sel), z[sel], bh, grad_z[sel])
            memory.store(rows_m[sel], h_z[sel])
        # J = dZ/dx in the basis: xi_j = sum_k 2 Re(c_k^H B_j E_k v_k)
        cb = np.conj(c)[:, None] @ bh[None]  # (N', T^2, K, T): c_k^H B_j
        u = (cb[..., None, :] @ e[:, None])[..., 0, :].reshape(n_, t * t, self.m)  # c_k^H B_j E_k
        jac = np.concatenate([2.0 * u.real, -2.0 * u.imag], axis=-1)  # (N, T^2, 2m)
        grad = np.einsum("ntj,njx->ntx", g_coord, jac)
        ws = weights / s  # (N', T)
        h_w = np.einsum("nt,ntij->nij", ws, h_z)  # sum_t w_t H_Z,t / f_0
        g_w = np.einsum("nt,ntab->nab", ws, grad_z)  # sum_t w_t G_t / f_0
        m_blk = np.zeros((n_, self.m, self.m), dtype=complex)
        for i in range(self.k):
            ei = e[:, i]
            sl = slice(i * self.r, (i + 1) * self.r)
            m_blk[:, sl, sl] = np.conj(np.swapaxes(ei, -1, -2)) @ g_w @ ei
        hess = np.swapaxes(jac, -1, -2) @ h_w @ jac + 2.0 * _realblock(m_blk)
        return crb / s, grad / s[..., None], hess


def _chunked(fn, echo: EchoModel, z: np.ndarray):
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


def _fd_hessian(echo: EchoModel, z: np.ndarray, bh: np.ndarray, g0: np.ndarray) -> np.ndarray:
    """H_Z,t (N, T, T^2, T^2): the Hessians of the CRBs in the coordinates of Z, by forward differences of the
    analytic gradient along the Hermitian basis ``bh`` from g0 = G (N, T, T, T) at Z (step 1e-5 max(||Z||,
    sigma^2 / M); T^2 gradients; central differences cost twice as much, with no measurable gain)."""
    m_bs = echo.gram.shape[-1] // 2
    step = _FD_STEP * np.maximum(np.linalg.norm(z, axis=(-2, -1)), echo.noise / max(m_bs, 1))
    zz = z[:, None] + step[:, None, None, None] * bh[None]
    _, g_fd = _chunked(crb_and_gradient_of, echo.lift(1), zz)
    dg = (g_fd - g0[:, None]) / step[:, None, None, None, None]  # (N, T^2, T, T, T)
    h_z = np.real(np.einsum("iab,njtba->ntij", bh, dg))
    return 0.5 * (h_z + np.swapaxes(h_z, -1, -2))


class _Curvature:
    """Per problem and target, the T^2 x T^2 Hessian H_Z in the coordinates of Z: forward differences every
    ``refresh`` iterations, symmetric-rank-one (SR1) secant updates from the gradients in between (H_Z may be
    indefinite: the CRBs are not convex in Z)."""

    def __init__(self, n: int, t: int, dim: int, refresh: int = _REFRESH) -> None:
        self.h = np.zeros((n, t, dim, dim))
        self.xi = np.full((n, dim), np.nan)
        self.g = np.zeros((n, t, dim))
        self.age = np.full(n, refresh)
        self.refresh = refresh

    def stale(self, rows: np.ndarray) -> np.ndarray:
        """Rows whose H_Z is recomputed by differences this time."""
        return self.age[rows] >= self.refresh

    def update(self, rows: np.ndarray, xi: np.ndarray, g: np.ndarray) -> np.ndarray:
        """SR1 update of the rows' H_Z with the step in Z and the change of the gradients; returns (N', T, d, d)."""
        h = self.h[rows].copy()
        ds = xi - self.xi[rows]  # (N', d)
        dy = g - self.g[rows]  # (N', T, d)
        known = np.all(np.isfinite(ds), axis=-1)
        r = dy - np.einsum("ntij,nj->nti", h, np.where(known[:, None], ds, 0.0))
        sr = np.einsum("nti,ni->nt", r, np.where(known[:, None], ds, 0.0))
        ok = known[:, None] & (np.abs(sr) > 1e-8 * np.linalg.norm(ds, axis=-1)[:, None] * np.linalg.norm(r, axis=-1))
        h = h + np.where(
            ok[..., None, None], r[..., :, None] * r[..., None, :] / np.where(ok, sr, 1.0)[..., None, None], 0.0
        )
        self.h[rows] = h
        self.xi[rows] = xi
        self.g[rows] = g
        self.age[rows] += 1
        return h

    def store(self, rows: np.ndarray, h: np.ndarray) -> None:
        """Fresh finite-difference Hessians for ``rows``."""
        self.h[rows] = h
        self.age[rows] = 0


def _pd_inverse(hess: np.ndarray, floor: np.ndarray) -> np.ndarray:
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


def sqp_solve(prob: _Problem, x0: np.ndarray, tol: float = 1e-10, max_iter: int = 60) -> np.ndarray:
    """Minimise prob's objective from x0 (N, n) by SQP; returns x (N, n), feasible.

    Each iteration: the Hessian of the Lagrangian W = d^2 f + sum_i nu_i d^2 g_i (multipliers of the last QP; for
    "max" the epigraph constraints CRB_t / f_0 - s <= 0 are among the g_i), made positive definite by |eigenvalues|;
    the QP of :func:`qp_active_set` on the linearised constraints; then a backtracking (Armijo) search along
    x + alpha d, each trial point pulled back onto the feasible set by :meth:`_Problem.restore` (a second-order
    correction: every UAV scaled to its power budget, then all jointly to the CUs' budgets, and s = max_t CRB_t / f_0).
    Iterates are always feasible and the objective decreases monotonically.
    """
    x = prob.restore(x0)
    n_ = x.shape[0]
    m_q = prob.m_q
    m = m_q + (prob.t if prob.epi else 0)
    nu = np.zeros((n_, m))
    active = np.ones(n_, dtype=bool)
    f_cur = prob.merit(x, np.arange(n_))
    if prob.epi:
        x[:, -1] = f_cur
    weights = None if prob.epi else prob.weights
    alphas = _BACKTRACK ** np.arange(1, _N_BACKTRACK)
    memory = _Curvature(n_, prob.t, prob.t * prob.t) if prob.kind != "illumination" else None
    floor = np.full(n_, _FLOOR_START)
    prev = np.zeros(n_)  # predicted decrease of each problem's last step (0: none yet)
    for _ in range(max_iter):
        rows = np.flatnonzero(active)
        if rows.size == 0:
            break
        xr, nr = x[rows], nu[rows]
        hess_w = nr[:, m_q:] if prob.epi else np.broadcast_to(prob.weights, (rows.size, prob.weights.size))
        val, grad_t, hess = prob.derivatives(xr, rows, hess_w, memory)
        g_q, a_q = (v[:, 0] for v in prob.quadratic(xr[:, None], rows))  # x^T Q_i x - 1, 2 Q_i x
        lag = prob.curvature(2.0 * nr[:, :m_q], rows)
        if prob.epi:
            nt = rows.size
            grad = np.zeros((nt, prob.n))
            grad[:, -1] = 1.0
            g_e = val - xr[:, -1:]
            a_e = np.concatenate([grad_t, -np.ones((nt, prob.t, 1))], axis=-1)
            lag[:, :-1, :-1] += hess
            lag[:, -1, -1] += 1.0  # s enters linearly: a unit curvature keeps W definite (the correction fixes s)
            g_all = np.concatenate([g_q, g_e], axis=1)
            a_all = np.concatenate([a_q, a_e], axis=1)
        else:
            grad = np.einsum("t,ntx->nx", weights, grad_t)
            lag = lag + hess
            g_all, a_all = g_q, a_q
        # augmented Lagrangian term rho A_act^T A_act on the constraints active at the last QP and now: it leaves
        # the QP's answer on their tangent space unchanged but makes a Lagrangian Hessian that is definite only on
        # that tangent space (a constrained minimum) definite, so the flip below does not distort it
        near = (nu[rows] > 0) & (g_all > -_NEAR_ACTIVE)
        if np.any(near):
            a_n = a_all * near[..., None]
            size = np.max(np.abs(lag), axis=(-2, -1)) / np.maximum(np.max(np.sum(a_n**2, -1), -1), 1e-300)
            lag = lag + (_AUGMENT * size)[:, None, None] * (np.swapaxes(a_n, -1, -2) @ a_n)
        d, nu_new = qp_active_set(_pd_inverse(lag, floor[rows]), grad, a_all, np.minimum(g_all, 0.0), nr > 0)
        # a step longer than the feasible set is wide (its radius sqrt(sum_k P_um,k)) is cut to half that width
        radius = prob.radius[rows]
        length = np.linalg.norm(d[:, : 2 * prob.m], axis=-1)
        d = d * np.minimum(1.0, 0.5 * radius / np.maximum(length, 1e-300))[:, None]
        slope = np.einsum("nx,nx->n", grad, d)  # < 0 unless converged
        act = nu_new[:, :m_q] > 0  # in the QP's active set
        # converged rows (the predicted decrease below tol) take no line search: they stop here
        go = np.flatnonzero(-slope > tol * np.abs(f_cur[rows]))
        pick_x, pick_f, step = xr.copy(), np.full(rows.size, np.inf), np.zeros(rows.size)
        if go.size:
            pick_x[go], pick_f[go], step[go] = _line_search(
                prob, xr[go], d[go], slope[go], f_cur[rows[go]], rows[go], alphas, act[go], g_q[go], a_q[go]
            )
        moved = np.isfinite(pick_f) & (slope < 0)
        pick_f = np.where(moved, pick_f, f_cur[rows])
        gain = f_cur[rows] - pick_f
        # the floor: x 0.1 after a full step, x 10 after one below 1/4, and x _FLOOR_CAPPED after a full step that
        # was capped (the model's minimiser far outside the set: more damping turns the next step toward the
        # well-curved directions; shrinking it there made the next step longer still and capped again)
        full = floor[rows] * np.where(length > 0.5 * radius, _FLOOR_CAPPED, 0.1)
        floor[rows] = np.clip(
            np.where(step >= 1.0, full, np.where(step < 0.25, floor[rows] * 10.0, floor[rows])),
            _FLOOR_MIN,
            1.0,
        )
        new_x = np.where(moved[:, None], pick_x, xr)
        f_cur[rows] = np.where(moved, pick_f, f_cur[rows])
        if prob.epi:
            new_x[:, -1] = f_cur[rows]  # s = max_t CRB_t / f_0: the epigraph constraints active
        x[rows] = new_x
        nu[rows] = nu_new
        scale = np.abs(f_cur[rows])
        # the Newton end game: a full, uncapped step whose predicted decrease is below _LAST_STEP and below 1 % of
        # the last one (superlinear convergence seen, not a start on a saddle's flat top, where the predicted
        # decrease is as small but grows) ends the run: the point it reaches is converged to far below that
        last = moved & (step >= 1.0) & (length <= 0.5 * radius)
        last &= (-slope <= _LAST_STEP * scale) & (-slope <= 1e-2 * prev[rows])
        prev[rows] = np.where(moved, -slope, 0.0)  # the predicted decrease of the step just taken
        small = (-slope <= tol * scale) | (moved & (gain <= 1e-4 * tol * scale)) | last
        active[rows[~moved | small]] = False
    return x


def _correct(prob: _Problem, y: np.ndarray, act: np.ndarray, rows: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Second-order correction: y (N', S, n) moved onto the quadratic constraints in ``act`` (N', m_q), the active
    set of the last QP, at their linearised values ``target`` (N', S, m_q) (<= 0: the boundary for a constraint
    active now, a fraction of the way to it for one the QP step reaches), by two Gauss-Newton steps
    delta = -A^T (A A^T)^-1 (g - target)_act (A their gradients); then :meth:`_Problem.restore` guarantees
    feasibility. Without it a step along an active CU constraint followed by a joint down-scaling left every power
    budget slack, and the iterates zig-zagged (linear convergence); correcting only onto constraints already on
    the boundary let the second-order overshoot of a step onto a nearly active one trigger that down-scaling at
    every iteration, so the iterates crept onto it geometrically (~0.8 per iteration)."""
    if not np.any(act):
        return prob.restore(y, rows)
    y0 = y
    on = act[:, None, :]  # (N', 1, m)
    eye = np.eye(act.shape[-1], dtype=bool)
    for _ in range(2):
        g, a = prob.quadratic(y, rows)  # (N', S, m), (N', S, m, n)
        g = np.where(on, g - target, 0.0)
        a = a * on[..., None]
        mm = a @ np.swapaxes(a, -1, -2) + np.where(eye & ~on[..., None], 1.0, 0.0)
        lam = np.linalg.solve(mm + 1e-14 * np.eye(act.shape[-1]), g[..., None])[..., 0]
        y = y - (np.swapaxes(a, -1, -2) @ lam[..., None])[..., 0]
    return prob.restore(np.where(np.isfinite(y), y, y0), rows)


def _line_search(
    prob: _Problem,
    x: np.ndarray,
    d: np.ndarray,
    slope: np.ndarray,
    f0: np.ndarray,
    rows: np.ndarray,
    alphas: np.ndarray,
    act: np.ndarray,
    g0: np.ndarray,
    a_q: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Armijo backtracking along x + alpha d, each trial corrected onto the QP's active constraints at their
    linearised values min(0, g0 + alpha a_q d) (:func:`_correct`; g0 (N', m_q) the constraint values at x, a_q
    (N', m_q, n) their gradients) and restored to feasibility; the full step is tried first, the grid ``alphas``
    only where it fails. Returns (x_new, f_new (inf where no step passes), alpha)."""
    slope = np.minimum(slope, 0.0)
    g0 = np.minimum(g0, 0.0)
    lin = np.einsum("nix,nx->ni", a_q, d)

    def target(a: np.ndarray, sel: np.ndarray | slice) -> np.ndarray:  # (N'', S, m_q)
        return np.minimum(g0[sel, None, :] + a[None, :, None] * lin[sel, None, :], 0.0)

    full = _correct(prob, (x + d)[:, None, :], act, rows, target(np.ones(1), slice(None)))[:, 0]
    f_full = prob.merit(full, rows)
    ok = np.isfinite(f_full) & (f_full <= f0 + _ARMIJO * slope)
    out_x, out_f, out_a = full, np.where(ok, f_full, np.inf), np.where(ok, 1.0, 0.0)
    bad = np.flatnonzero(~ok)
    for a in (alphas[:2], alphas[2:]):  # the first two backtracking steps, then the rest, where still needed
        if bad.size == 0:
            break
        trial = x[bad, None, :] + a[None, :, None] * d[bad, None, :]
        cand = _correct(prob, trial, act[bad], rows[bad], target(a, bad))
        f_new = prob.merit(cand, rows[bad])
        good = np.isfinite(f_new) & (f_new <= f0[bad, None] + _ARMIJO * a[None, :] * slope[bad, None])
        first = np.argmax(good, axis=1)
        hit = good[np.arange(bad.size), first]
        out_x[bad] = np.where(hit[:, None], cand[np.arange(bad.size), first], out_x[bad])
        out_f[bad] = np.where(hit, f_new[np.arange(bad.size), first], np.inf)
        out_a[bad] = np.where(hit, a[first], 0.0)
        bad = bad[~hit]
    return out_x, out_f, out_a


# ---------------------------------------------------------------------------------------------------- start points
def _scale_inside(red: Reduced, z: np.ndarray, margin: float = 0.5) -> np.ndarray:
    """z (N, S, K, r) scaled per UAV to ||z_k||^2 = margin P_um,k, then jointly to interference <= margin I_c."""
    norm = np.linalg.norm(z, axis=-1, keepdims=True)
    p = red.p_max[:, None, :, None]
    z = z * np.sqrt(margin * p) / np.where(norm > 0, norm, 1.0)
    interf = np.sum(np.abs(np.einsum("nkcr,nskr->nskc", red.h, z)) ** 2, axis=-2)  # (N, S, C)
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.where(interf > 0, margin * red.budget[:, None, :] / interf, np.inf)
    s = np.minimum(1.0, np.min(ratio, axis=-1, initial=np.inf))
    return z * np.sqrt(s)[..., None, None]


def _zero_forcing(red: Reduced, z: np.ndarray, cus: np.ndarray) -> np.ndarray:
    """z (N, S, K, r) with each UAV's components along the channels h_kc of the CUs in ``cus`` (C,) bool removed
    (no interference at those CUs); where nothing is left the direction is kept."""
    h = red.h[:, :, cus, :]  # (N, K, C', r)
    if h.shape[2] == 0:
        return z
    gram = np.einsum("nkcr,nkdr->nkcd", h, np.conj(h))
    lam, vec = np.linalg.eigh(gram)
    keep = lam > 1e-12 * np.max(lam, axis=-1, keepdims=True) + 1e-300
    scale = keep / np.sqrt(np.where(keep, lam, 1.0))
    basis = np.einsum("nkcd,nkcr->nkdr", vec, np.conj(h)) * scale[..., None]  # orthonormal rows spanning the h_kc^H
    zf = z - np.einsum("nkdr,nskd->nskr", basis, np.einsum("nkdq,nskq->nskd", np.conj(basis), z))
    left = np.linalg.norm(zf, axis=-1, keepdims=True) > 1e-9 * np.linalg.norm(z, axis=-1, keepdims=True)
    return np.where(left, zf, z)


def start_points(red: Reduced, n_random: int, rng: np.random.Generator) -> np.ndarray:
    """Feasible starts (N, 2 + n_random, K, r) on the boundary of the feasible set (each at full power, then scaled
    jointly to the CUs' budgets by :func:`_scale_inside`): every UAV toward the sum of the targets,
    sum_t E_k[t]^H / ||E_k[t]||, once zero-forcing toward all CUs (:func:`_zero_forcing`) and once as it is; and
    ``n_random`` complex Gaussian directions. (The first-order best direction at silence is no start: at Z = 0
    the CRBs' gradient in Z can be zero or even positive, the gain being second order. Starts toward each target
    alone and with other relative echo phases did not change any result on 500 slots, so they are not used.)"""
    n_, k, t, r = red.shape
    each = np.conj(np.swapaxes(red.e, 1, 2))  # (N, T, K, r): maximises |c_kt|
    norm = np.linalg.norm(each, axis=-1, keepdims=True)
    both = np.sum(each / np.where(norm > 0, norm, 1.0), axis=1, keepdims=True)
    everyone = np.ones(red.h.shape[2], dtype=bool)
    rand = rng.standard_normal((n_, n_random, k, r)) + 1j * rng.standard_normal((n_, n_random, k, r))
    z = np.concatenate([_zero_forcing(red, both, everyone), both, rand], axis=1)
    dead = np.linalg.norm(z, axis=-1, keepdims=True) <= 1e-300
    z = np.where(dead, 1.0 + 0j, z) * red.useful[:, None, :, None]
    return _scale_inside(red, z, margin=1.0)


def _sampled_starts(red: Reduced, kind: str, echo: EchoModel, n: int, keep: int, rng) -> np.ndarray:
    """The ``keep`` best of ``n`` random feasible points (complex Gaussian directions at full power, scaled jointly
    to the CUs' budgets), by the objective itself: a cheap look at the whole feasible set. (N, keep, K, r)."""
    n_, k, t, r = red.shape
    raw = rng.standard_normal((n_, n, k, r)) + 1j * rng.standard_normal((n_, n, k, r))
    out = np.empty((n_, min(keep, n), k, r), dtype=complex)
    step = max(1, _CHUNK // max(n, 1))  # slots per chunk: the FIMs of ~_CHUNK points at a time stay in cache
    for lo in range(0, n_, step):
        sl = slice(lo, lo + step)
        z = _scale_inside(_take(red, np.arange(n_)[sl]), raw[sl], margin=1.0)
        c = (red.e[sl, None] @ z[..., None])[..., 0]  # (N'', n, K, T)
        zz = np.swapaxes(c, -1, -2) @ np.conj(c)
        crb = crb_of(echo.take(sl).lift(1), zz)
        best = np.argsort(_AGGREGATE[kind](crb, axis=-1), axis=1)[:, :keep]
        out[sl] = np.take_along_axis(z, best[..., None, None], axis=1)
    return out


# ---------------------------------------------------------------------------------------------------- illumination
_DUAL_ITER = 60
_DUAL_TOL = 1e-13  # projected-gradient tolerance of the dual (the CUs' budgets normalised to 1)
_DUAL_GAP = 1e-10  # relative duality gap below which the dual's beams are certified optimal


def _dual_value(a: np.ndarray, b: np.ndarray, lam: np.ndarray) -> np.ndarray:
    """The dual function D (...,) of :func:`illumination_dual` at lam (..., C) (eigenvalues only)."""
    top = np.linalg.eigvalsh(a - np.einsum("...c,...kcij->...kij", lam, b))[..., -1]
    return np.sum(lam, axis=-1) + np.sum(np.maximum(top, 0.0), axis=-1)


def _dual_parts(a: np.ndarray, b: np.ndarray, lam: np.ndarray, hessian: bool) -> tuple[np.ndarray, ...]:
    """Value D (N,), gradient (N, C), Hessian (N, C, C) (if ``hessian``) of the dual function of the illumination
    problem at lam (N, C) >= 0, and each UAV's top eigenpair (sigma (N, K), v (N, K, r)); see
    :func:`illumination_dual` for a (N, K, r, r) and b (N, K, C, r, r)."""
    m = a - np.einsum("nc,nkcij->nkij", lam, b)
    mu, u = np.linalg.eigh(m)
    sigma, v = mu[..., -1], u[..., :, -1]  # (N, K), (N, K, r)
    on = sigma > 0
    bv = np.einsum("nkcij,nkj->nkci", b, v)  # B_c v
    quad = np.real(np.einsum("nki,nkci->nkc", np.conj(v), bv))  # v^H B_c v
    value = np.sum(lam, axis=-1) + np.sum(np.where(on, sigma, 0.0), axis=-1)
    grad = 1.0 - np.sum(np.where(on[..., None], quad, 0.0), axis=1)
    if not hessian:
        return value, grad, None, sigma, v
    # d^2 sigma / dlam_c dlam_d = 2 sum_j Re[(v^H B_c u_j)(u_j^H B_d v)] / (sigma - mu_j): sigma is simple where > 0
    # (a rank-T' matrix minus a PSD one has at most T' positive eigenvalues; T' = 1 for one target)
    proj = np.einsum("nkij,nkci->nkjc", np.conj(u[..., :, :-1]), bv)  # (N, K, r-1, C): u_j^H B_c v
    gap = sigma[..., None] - mu[..., :-1]
    inv = np.where(on[..., None] & (gap > 0), 1.0 / np.where(gap > 0, gap, 1.0), 0.0)
    hess = 2.0 * np.real(np.einsum("nkjc,nkjd,nkj->ncd", np.conj(proj), proj, inv))
    return value, grad, hess, sigma, v


def illumination_dual(red: Reduced) -> tuple[np.ndarray, np.ndarray]:
    """The summed illumination's maximum by its Lagrange dual; returns z (N, K, r) and a mask (N,) of the slots
    where the duality gap certifies z globally optimal.

    With u_k = z_k / sqrt(P_um,k), A_k = P_um,k E_k^H E_k / s and B_kc = P_um,k h_kc^H h_kc / I_c, the problem
    max sum_k u_k^H A_k u_k s.t. ||u_k|| <= 1, sum_k u_k^H B_kc u_k <= 1 has the dual
    D(lam) = sum_c lam_c + sum_k max(0, lambda_max(A_k - sum_c lam_c B_kc)), lam >= 0 (convex, smooth where every
    top eigenvalue is positive: then it is simple for one target). D is minimised by projected Newton steps with
    an Armijo search (the Hessian from eigenvalue perturbation); the primal candidate is every UAV at full power
    along its top eigenvector, scaled into the CUs' budgets. Weak duality makes D an upper bound of the
    illumination, so a relative gap D - f below 1e-10 certifies z (the relaxation (14) is then tight; for one
    target it is whenever C <= 2: a rank-reduction of the separable SDP with K + C constraints gives
    sum_k rank(W_k)^2 <= K + C). Slots not certified go to the SQP (:func:`solve_reduced`)."""
    n_, k, t, r = red.shape
    c = red.h.shape[2]
    e = red.e
    p = red.p_max
    ata = np.einsum("nkti,nktj->nkij", np.conj(e), e) * p[..., None, None]
    scale = np.max(np.real(np.einsum("nkii->nk", ata)), axis=-1)
    scale = np.where(scale > 0, scale, 1.0)
    a = ata / scale[:, None, None, None]
    b = np.einsum("nkci,nkcj->nkcij", np.conj(red.h), red.h) * (p[..., None] / red.budget[:, None, :])[..., None, None]
    lam = np.zeros((n_, c))
    live = np.ones(n_, dtype=bool)
    steps = 0.5 ** np.arange(0, 30)
    for _ in range(_DUAL_ITER):
        rows = np.flatnonzero(live)
        if rows.size == 0:
            break
        ar, br, lr = a[rows], b[rows], lam[rows]
        value, grad, hess, _, _ = _dual_parts(ar, br, lr, True)
        free = (lr > 0) | (grad < 0)
        done = np.all(np.where(free, np.abs(grad), 0.0) <= _DUAL_TOL, axis=-1)
        both = free[:, :, None] & free[:, None, :]
        eye = np.eye(c, dtype=bool)[None]
        size = np.max(np.abs(hess), axis=(-2, -1), initial=0.0)[:, None, None] + 1e-300
        mat = np.where(both, hess, 0.0) + np.where(eye & ~both, 1.0, 0.0) + 1e-14 * size * eye
        d = -np.linalg.solve(mat, np.where(free, grad, 0.0)[..., None])[..., 0]
        done |= np.max(np.abs(d), axis=-1) <= 1e-15 * np.max(lr, axis=-1)  # at the rounding floor of lam
        # Armijo with a rounding allowance: near the minimum the decrease (~ grad^2 / Hessian) is below the
        # resolution of D (1e-13 relative: eigh and eigvalsh round differently), and the Newton steps are then
        # taken on the gradient alone (quadratic convergence);
        # the full step first, the halvings only where it fails
        new = lr.copy()
        hit = np.zeros(rows.size, dtype=bool)
        todo = np.flatnonzero(~done)
        for grid in (steps[:1], steps[1:]):
            if todo.size == 0:
                break
            trial = np.maximum(lr[todo, None, :] + grid[None, :, None] * d[todo, None, :], 0.0)  # (N'', S, C)
            v_trial = _dual_value(ar[todo, None], br[todo, None], trial)  # (N'', S)
            slack = 1e-4 * np.einsum("nc,nsc->ns", grad[todo], trial - lr[todo, None, :])
            armijo = v_trial <= value[todo, None] + slack + 1e-13 * np.abs(value[todo])[:, None]
            first = np.argmax(armijo, axis=1)
            ok = armijo[np.arange(todo.size), first]
            new[todo] = np.where(ok[:, None], trial[np.arange(todo.size), first], lr[todo])
            hit[todo] = ok
            todo = todo[~ok]
        hit &= np.any(new != lr, axis=-1)
        lam[rows] = new
        live[rows[~hit]] = False
    value, _, _, sigma, v = _dual_parts(a, b, lam, False)
    z = np.where((sigma > 0)[..., None], v * np.sqrt(p)[..., None], 0.0)
    z = _scale_inside(red, z[:, None], margin=1.0)[:, 0]  # full power, then jointly into the CUs' budgets
    f = np.sum(np.abs(np.einsum("nktr,nkr->nkt", e, z)) ** 2, axis=(-2, -1)) / scale
    certified = np.isfinite(value) & np.isfinite(f) & (value - f <= _DUAL_GAP * np.maximum(value, 1e-300))
    return z, certified


# ---------------------------------------------------------------------------------------------------- the solve
def _take(red: Reduced, idx: np.ndarray) -> Reduced:
    return Reduced(*(getattr(red, f)[idx] for f in Reduced.__dataclass_fields__))


def solve_reduced(
    red: Reduced,
    kind: str,
    sensing: EchoModel | None,
    n_random: int = 1,
    seed: int = 0,
    tol: float = 1e-10,
    starts: np.ndarray | None = None,
    default_starts: bool = True,
    n_sample: int = 0,
    n_keep: int = 2,
) -> tuple[np.ndarray, np.ndarray]:
    """Best coordinates z (N, K, r) over all starts and silence, and the objective value (N,) (rad^2, or minus the
    illumination in W for kind = "illumination"). ``sensing``: the BS side of the N slots (:class:`EchoModel`);
    ``starts`` (N, S', K, r) extra start coordinates (made feasible first), ``default_starts`` adds those of
    :func:`start_points` and the ``n_keep`` best of ``n_sample`` random feasible points (:func:`_sampled_starts`)."""
    if kind == "illumination" and default_starts and starts is None:
        z_dual, certified = illumination_dual(red)
        if np.all(certified):
            return z_dual, -np.sum(np.abs(np.einsum("nktr,nkr->nkt", red.e, z_dual)) ** 2, axis=(-2, -1))
        z = z_dual.copy()
        rest = np.flatnonzero(~certified)
        z[rest], _ = solve_reduced(_take(red, rest), kind, None, n_random, seed, tol, z_dual[rest, None], True)
        return z, -np.sum(np.abs(np.einsum("nktr,nkr->nkt", red.e, z)) ** 2, axis=(-2, -1))
    n_, k, t, r = red.shape
    rng = np.random.default_rng(seed)
    if kind != "illumination":
        crb0 = crb_of(sensing, np.zeros((n_, t, t), dtype=complex))
    parts = [start_points(red, n_random, rng)] if default_starts else []
    if default_starts and n_sample > 0 and kind != "illumination":
        parts.append(_sampled_starts(red, kind, sensing, n_sample, n_keep, rng))
    if starts is not None:
        parts.append(starts)
    z0 = np.concatenate(parts, axis=1)  # (N, S, K, r)
    n_s = z0.shape[1]
    idx = np.repeat(np.arange(n_), n_s)
    rep = _take(red, idx)
    prob = _Problem(rep, kind, None if kind == "illumination" else sensing.take(idx))
    zf = z0.reshape(n_ * n_s, k, r)
    x0 = np.concatenate([zf.real.reshape(n_ * n_s, -1), zf.imag.reshape(n_ * n_s, -1)], axis=-1)
    raw = prob.crbs(x0)  # (N S, T')
    if kind == "illumination":
        start_val = -raw[:, 0]
    else:
        start_val = _AGGREGATE[kind](raw, axis=-1)
    prob.scale = np.where(np.isfinite(start_val) & (np.abs(start_val) > 0), np.abs(start_val), 1.0)
    if prob.epi:
        x0 = np.concatenate([x0, np.zeros((x0.shape[0], 1))], axis=-1)
    x = sqp_solve(prob, x0, tol=tol)
    x[~np.all(np.isfinite(x), axis=-1)] = 0.0  # a numerical failure of one start: silence (never chosen if worse)
    z = prob.z_of(x[:, : 2 * prob.m]).reshape(n_, n_s, k, r)
    value = _value(prob, x).reshape(n_, n_s)
    best = np.argmin(np.where(np.isfinite(value), value, np.inf), axis=1)
    z_best = z[np.arange(n_), best]
    v_best = value[np.arange(n_), best]
    if kind != "illumination":  # silence is a candidate too
        v_silent = _AGGREGATE[kind](crb0, axis=-1)
        quiet = v_silent < v_best
        z_best = np.where(quiet[:, None, None], 0.0, z_best)
        v_best = np.where(quiet, v_silent, v_best)
    return z_best, v_best


def _value(prob: _Problem, x: np.ndarray) -> np.ndarray:
    """Unnormalised objective of x (N, n): the aggregate of the CRBs (or minus the illumination)."""
    raw = prob.crbs(x[:, : 2 * prob.m])
    if prob.kind == "illumination":
        return raw[:, 0]
    return _AGGREGATE[prob.kind](raw, axis=-1)


# ---------------------------------------------------------------------------------------------------- beamformer
def polish_batch(csi: SlotCSI, w: np.ndarray) -> np.ndarray:
    """Strictly feasible copies of near-feasible beams w (N, K, L) of the flattened slots of ``csi``: re-projected
    onto the null spaces ((12c) to rounding), each UAV scaled to ||w_k||^2 <= P_um,k (12d), then all jointly to
    interference <= I_c + 1e-11 (I_c + sigma_c^2) for every CU (12b), as :func:`marl_isac.beamforming.sdr.polish`."""
    n_, k, ll = w.shape
    a_bs = np.reshape(csi.a_bs, (n_, k, ll))
    w = project(a_bs, np.asarray(w, dtype=complex))
    p_max = np.broadcast_to(np.asarray(csi.p_max, dtype=float), (*csi.batch_shape, k)).reshape(n_, k)
    power = np.sum(np.abs(w) ** 2, axis=-1)
    shrink = np.where(power > p_max, np.sqrt(p_max / np.where(power > 0, power, 1.0)) * (1.0 - 1e-15), 1.0)
    w = w * shrink[..., None]
    budget = np.reshape(csi.interference_budget(), (n_, -1))
    noise = np.broadcast_to(np.asarray(csi.noise_cu, dtype=float), csi.batch_shape).reshape(n_)
    allowed = budget + _SLACK * (budget + noise[:, None])
    h = np.reshape(csi.h_uc, (n_, k, -1, ll))
    interf = np.sum(np.abs(np.einsum("nkcl,nkl->nkc", h, w)) ** 2, axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.where(interf > allowed, allowed / interf, 1.0)
    worst = np.clip(np.min(ratio, axis=-1, initial=1.0), 0.0, 1.0)
    return w * np.sqrt(worst)[:, None, None]


def _flat_sensing(csi: SlotCSI, n_: int) -> EchoModel:
    if csi.sensing is None:
        raise ValueError(
            "SlotCSI.sensing = None: beamformer 'crb_fast' needs the BS side of the slot (SensingCSI) for T >= 2"
        )
    gram, phi = csi.sensing.echo_model
    t2 = gram.shape[-1]
    noise = np.broadcast_to(np.asarray(csi.sensing.noise, dtype=float), csi.batch_shape).reshape(n_)
    return echo_model(gram.reshape(n_, t2, t2), phi.reshape(n_, t2, -1), noise)


class CRBFastBeamformer(BeamformerBase):
    """``crb_fast``: the beams of all UAVs minimising the slot's CRB objective (module docstring), numpy only.

    ``objective``: "mean" | "max" | "sum" over the targets' CRBs (one target: the illumination zeta, maximised by
    the certified dual of :func:`illumination_dual`; for one CU the optimum of ``exact``). Starts (T >= 2, and
    slots the dual does not certify): the structured ones of :func:`start_points`, ``n_random`` random directions
    and the ``n_keep`` best of ``n_sample`` random feasible points; ``seed`` seeds them (per call, so answers are
    reproducible). A slot may carry leading batch axes (all solved at once);
    the result then has w (..., K, L) and status (..., K). A slot without ``sensing`` gets the summed illumination
    (one RuntimeWarning per instance). Statuses: "ok"; "silent" for a UAV that cannot reach
    any target; "infeasible" (all UAVs silent) where a CU is below gamma even without AN; "fallback" (MRT at the
    largest safe power, with a RuntimeWarning) where the solve produced non-finite numbers.
    """

    name = "crb_fast"
    warm_start = True

    def __init__(
        self, objective: str = "mean", n_random: int = 1, n_sample: int = 128, n_keep: int = 3, seed: int = 0
    ) -> None:
        if objective not in CRB_OBJECTIVES:
            raise ValueError(f"objective = {objective!r}: unknown, must be one of {', '.join(CRB_OBJECTIVES)}")
        for name, value in (("n_random", n_random), ("n_sample", n_sample), ("n_keep", n_keep)):
            if value < 0:
                raise ValueError(f"{name} = {value}: must be >= 0")
        self.objective = objective
        self.n_random = int(n_random)
        self.n_sample = int(n_sample)
        self.n_keep = int(n_keep)
        self.seed = int(seed)
        self._warned_no_sensing = False

    def __call__(
        self, csi: SlotCSI, power: np.ndarray | None = None, warm: np.ndarray | None = None
    ) -> BeamformerResult:
        """Beams for this slot (or batch of slots); ``power`` is ignored. ``warm`` (..., K, L): the same slots'
        beams one slot before (the environment's warm start, T >= 2): where it is not all zero the SQP starts from
        it alone (:func:`solve_warm`), elsewhere from the full set of starts."""
        batch = csi.batch_shape
        n_ = int(np.prod(batch)) if batch else 1
        k, c, ll = csi.n_uavs, csi.n_cus, csi.n_antennas
        budget = np.reshape(csi.interference_budget(), (n_, c))
        feasible = np.all(budget >= 0, axis=-1)
        w = np.zeros((n_, k, ll), dtype=complex)
        status = np.full((n_, k), STATUS_INFEASIBLE, dtype=np.int8)
        rows = np.flatnonzero(feasible)
        if rows.size:
            prev = None if warm is None else np.reshape(np.asarray(warm, dtype=complex), (n_, k, ll))[rows]
            w_ok, st_ok = self._solve(csi, rows, n_, prev)
            w[rows], status[rows] = w_ok, st_ok
        if not batch:
            return BeamformerResult(w[0], status[0])
        return BeamformerResult(w.reshape(*batch, k, ll), status.reshape(*batch, k))

    def _solve(
        self, csi: SlotCSI, rows: np.ndarray, n_: int, warm: np.ndarray | None
    ) -> tuple[np.ndarray, np.ndarray]:
        t = csi.n_targets
        red = _take(reduce_slots(csi), rows)
        if t == 1 or csi.sensing is None:
            if t > 1 and not self._warned_no_sensing:
                warnings.warn(NO_SENSING.format(name=self.name, objective=self.objective), RuntimeWarning, 3)
                self._warned_no_sensing = True
            kind, sensing = "illumination", None
        else:
            kind, sensing = self.objective, _flat_sensing(csi, n_).take(rows)
        why = "non-finite beams"
        try:
            with np.errstate(all="ignore"):
                z = self._coordinates(red, kind, sensing, warm)
                w = red.beams(z)
        except np.linalg.LinAlgError as err:
            why = f"LinAlgError: {err}"
            w = np.full((rows.size, csi.n_uavs, csi.n_antennas), np.nan, dtype=complex)
        flat = _flatten(csi, n_)
        sub = _rows(flat, rows)
        status = np.where(red.useful, STATUS_OK, STATUS_SILENT).astype(np.int8)
        bad = ~np.all(np.isfinite(w), axis=(-2, -1))
        if np.any(bad):
            from marl_isac.beamforming.mrt import MRTBeamformer

            warnings.warn(f"crb_fast: {why} in {int(bad.sum())} slot(s); falling back to MRT", RuntimeWarning, 3)
            mrt = MRTBeamformer()
            for i in np.flatnonzero(bad):
                w[i] = mrt(_row(flat, rows[i])).w
                status[i] = STATUS_FALLBACK
        w = polish_batch(sub, w * red.useful[..., None])
        return w, status


    def _coordinates(
        self, red: Reduced, kind: str, sensing: EchoModel | None, warm: np.ndarray | None
    ) -> np.ndarray:
        """The solution z (N, K, r): warm-started (:func:`solve_warm`) where ``warm`` (N, K, L) has a beam and the
        objective is a CRB, from every start elsewhere (each slot's answer depends on its own data alone)."""
        cold = np.arange(red.shape[0])
        z = np.zeros(red.shape[:2] + red.shape[3:], dtype=complex)
        if warm is not None and kind != "illumination":
            z_warm = np.einsum("nkrl,nkl->nkr", np.conj(red.basis), warm)
            has = np.any(z_warm != 0, axis=(-2, -1))
            hot = np.flatnonzero(has)
            if hot.size:
                z[hot] = solve_warm(_take(red, hot), kind, sensing.take(hot), z_warm[hot])
            cold = np.flatnonzero(~has)
        if cold.size:
            z[cold], _ = solve_reduced(
                _take(red, cold), kind, None if sensing is None else sensing.take(cold), self.n_random, self.seed,
                n_sample=self.n_sample, n_keep=self.n_keep,
            )  # fmt: skip
        return z


def solve_warm(red: Reduced, kind: str, sensing: EchoModel, z_warm: np.ndarray) -> np.ndarray:
    """The SQP of :func:`solve_reduced` from one start per slot, the previous slot's beams z_warm (N, K, r) in
    this slot's basis (silence is still a candidate); returns z (N, K, r)."""
    z, _ = solve_reduced(red, kind, sensing, starts=z_warm[:, None], default_starts=False)
    return z


def _flatten(csi: SlotCSI, n_: int) -> SlotCSI:
    """The slot with its batch axes merged into one leading axis N (N = 1 for an unbatched slot)."""
    k, t, c, ll = csi.n_uavs, csi.n_targets, csi.n_cus, csi.n_antennas
    batch = csi.batch_shape

    def flat(x: object, tail: tuple[int, ...]) -> np.ndarray:
        return np.broadcast_to(np.asarray(x), (*batch, *tail)).reshape(n_, *tail)

    sensing = None
    if csi.sensing is not None:
        s = csi.sensing
        sensing = SensingCSI(
            flat(s.sin_theta_bs, (t,)), flat(s.alpha_bs, (t,)), flat(s.w_b, (s.n_bs,)), flat(s.noise, ())
        )
    return SlotCSI(
        flat(csi.a_target, (k, t, ll)), flat(csi.alpha_us, (k, t)), flat(csi.a_bs, (k, ll)), flat(csi.h_uc, (k, c, ll)),
        flat(csi.signal_cu, (c,)), flat(csi.noise_cu, ()), flat(csi.gamma, ()), flat(csi.p_max, (k,)), sensing,
    )  # fmt: skip


def _rows(csi: SlotCSI, rows: np.ndarray) -> SlotCSI:
    """Rows of a flattened slot (still batched)."""
    s = csi.sensing
    sensing = None if s is None else SensingCSI(s.sin_theta_bs[rows], s.alpha_bs[rows], s.w_b[rows], s.noise[rows])
    return SlotCSI(
        csi.a_target[rows], csi.alpha_us[rows], csi.a_bs[rows], csi.h_uc[rows], csi.signal_cu[rows],
        csi.noise_cu[rows], csi.gamma[rows], csi.p_max[rows], sensing,
    )  # fmt: skip


def _row(csi: SlotCSI, i: int) -> SlotCSI:
    """One row of a flattened slot, unbatched."""
    s = csi.sensing
    sensing = None if s is None else SensingCSI(s.sin_theta_bs[i], s.alpha_bs[i], s.w_b[i], float(s.noise[i]))
    return SlotCSI(
        csi.a_target[i], csi.alpha_us[i], csi.a_bs[i], csi.h_uc[i], csi.signal_cu[i], float(csi.noise_cu[i]),
        float(csi.gamma[i]), csi.p_max[i], sensing,
    )  # fmt: skip


def refine_beams(csi: SlotCSI, w: np.ndarray, objective: str, seed: int = 0, with_starts: bool = True) -> np.ndarray:
    """The SQP of :func:`sqp_solve` started from each of the beams w (S, K, L) (or one (K, L)) of one slot (T >= 2,
    ``sensing`` given), and with ``with_starts`` also from the start points of :class:`CRBFastBeamformer`; the best
    result, never worse than the best of w (the projection onto the reduced basis keeps a beam's objective;
    silence is also a candidate). Returns (K, L)."""
    w = np.asarray(w, dtype=complex)
    if w.ndim == 2:
        w = w[None]
    red = reduce_slots(csi)
    z = np.einsum("nkrl,skl->nskr", np.conj(red.basis), w)  # (1, S, K, r)
    with np.errstate(all="ignore"):
        zb, _ = solve_reduced(
            red, objective, _flat_sensing(csi, 1), seed=seed, starts=z, default_starts=with_starts,
            n_sample=256 if with_starts else 0,
        )  # fmt: skip
    out = red.beams(zb)[0]
    start = w[int(np.argmin(np.atleast_1d(crb_objective(csi, w, objective))))]
    if not np.all(np.isfinite(out)):
        return start
    return out if crb_objective(csi, out, objective) <= crb_objective(csi, start, objective) else start
