"""Null-space projector of eq. (9): removes the component of a beam along the UAV-BS direction."""

from __future__ import annotations

import numpy as np

from marl_isac.physics.linalg import vsum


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


def projector_terms(a_bs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(conj(a) (..., L), a^H a (..., 1)) of a = a_bs: what :func:`project` needs of the direction it removes."""
    a = np.asarray(a_bs, dtype=complex)
    return np.conj(a), vsum(np.abs(a) ** 2, keepdims=True)
