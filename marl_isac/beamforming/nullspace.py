"""Null-space projector of eq. (9): removes the component of a beam along the UAV-BS direction."""

from __future__ import annotations

import numpy as np

from marl_isac.physics.linalg import sq_norm, vsum


def nullspace_projector(a_bs: np.ndarray) -> np.ndarray:
    """w_perp = I - a a^H / (a^H a) for a = a_t(theta_bu), eq. (9); a_bs (..., L) -> (..., L, L)."""
    a = np.asarray(a_bs, dtype=complex)
    eye = np.eye(a.shape[-1])
    outer = a[..., :, None] * np.conj(a[..., None, :])
    return eye - outer / vsum(np.abs(a) ** 2)[..., None, None]


def project(a_bs: np.ndarray, v: np.ndarray, terms: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
    """P v without forming P: v - a (a^H v) / (a^H a); a_bs (..., L), v (..., L) or (..., X, L) broadcast.

    ``terms``: :func:`projector_terms` of ``a_bs`` where the caller projects several arrays onto one null space."""
    a = np.asarray(a_bs, dtype=complex)
    conj_a, a_sq = projector_terms(a) if terms is None else terms
    if v.ndim > a.ndim:
        a, conj_a, a_sq = a[..., None, :], conj_a[..., None, :], a_sq[..., None, :]
    return v - (vsum(conj_a * v, keepdims=True) / a_sq) * a


#: a projection that keeps less than this fraction of |v|^2 gets a second pass (:func:`project_accurate`)
CANCELLED = 1e-6


def project_accurate(a_bs: np.ndarray, v: np.ndarray, terms: tuple[np.ndarray, np.ndarray] | None = None
                     ) -> tuple[np.ndarray, np.ndarray]:
    """(P v, ||P v||^2) with P v accurate to the rounding of P v itself, not of v: shapes as :func:`project`.

    One projection leaves ~eps ||v|| along a_bs, which is large relative to P v where v nearly lies along a_bs (a
    target or CU seen close to the BS direction: ||P a_t|| << ||a_t||) and which a beam built from P v / ||P v||
    amplifies. A vector that keeps less than :data:`CANCELLED` of its squared norm gets a second pass (classical
    Gram-Schmidt with one reorthogonalisation, "twice is enough"), which leaves ~eps ||P v||; for the others one
    pass leaves at most ~1e3 eps ||P v|| (eps ||v|| <= 1e3 eps ||P v||)."""
    a = np.asarray(a_bs, dtype=complex)
    conj_a, a_sq = projector_terms(a) if terms is None else terms
    if v.ndim > a.ndim:
        a, conj_a, a_sq = a[..., None, :], conj_a[..., None, :], a_sq[..., None, :]
    coef = vsum(conj_a * v, keepdims=True) / a_sq  # (..., 1): v = P v + coef a
    out = v - coef * a
    out_sq = sq_norm(out)
    removed = (coef.real**2 + coef.imag**2)[..., 0] * a_sq[..., 0]  # |coef|^2 ||a||^2 = ||v||^2 - ||P v||^2
    cancelled = out_sq < CANCELLED * (out_sq + removed)
    if np.any(cancelled):  # (the second pass only there: each vector's answer is the batch's)
        out = np.where(cancelled[..., None], out - (vsum(conj_a * out, keepdims=True) / a_sq) * a, out)
        out_sq = sq_norm(out)
    return out, out_sq


def projector_terms(a_bs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(conj(a) (..., L), a^H a (..., 1)) of a = a_bs: what :func:`project` needs of the direction it removes."""
    a = np.asarray(a_bs, dtype=complex)
    return np.conj(a), vsum(np.abs(a) ** 2, keepdims=True)
