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


def project(a_bs: np.ndarray, v: np.ndarray) -> np.ndarray:
    """P v without forming P: v - a (a^H v) / (a^H a); a_bs (..., L), v (..., L) or (..., X, L) broadcast."""
    a = np.asarray(a_bs, dtype=complex)
    if v.ndim > a.ndim:
        a = a[..., None, :]
    coef = vsum(np.conj(a) * v, keepdims=True) / vsum(np.abs(a) ** 2, keepdims=True)
    return v - coef * a
