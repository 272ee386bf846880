"""Communication channels of Sec. II-A, stored as rows h so that the received sample is h @ w."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import ArrayLike

from marl_isac.physics.arrays import steering_vector

_SQRT2 = float(np.sqrt(2.0))


def rician_scatter(rng: np.random.Generator, shape: tuple[int, ...]) -> np.ndarray:
    """Samples of CN(0, 1) (unit total variance), the G_2 term of eq. (3).

    The real parts are drawn first, then the imaginary parts (one ``standard_normal`` call of twice the size gives
    the same numbers as two calls): bit for bit ``(rng.standard_normal(shape) + 1j * rng.standard_normal(shape))
    / sqrt(2)``, with fewer temporaries.
    """
    shape = (shape,) if isinstance(shape, int) else tuple(shape)
    return rician_scatter_slots([rng], 1, shape)[0, 0]


def rician_scatter_slots(rngs: Sequence[np.random.Generator], n_slots: int, shape: tuple[int, ...]) -> np.ndarray:
    """``n_slots`` consecutive :func:`rician_scatter` samples of ``shape`` from each generator: (B, n_slots, *shape).

    Entry [i, n] is bit for bit the n-th of ``n_slots`` successive ``rician_scatter(rngs[i], shape)`` calls: each
    generator fills its slice of one buffer in one call (the draws are sequential, so one call of n_slots x (2,
    *shape) gives the same stream as n_slots calls of (2, *shape)).
    """
    x = np.empty((len(rngs), n_slots, 2, *shape))
    for g, row in zip(rngs, x, strict=True):
        g.standard_normal(out=row)
    out = np.empty((len(rngs), n_slots, *shape), dtype=complex)
    out.real = x[:, :, 0]
    out.imag = x[:, :, 1]
    out /= _SQRT2
    return out


def bs_cu_channel(
    sin_theta_bc: ArrayLike,
    distance_bc: ArrayLike,
    n_bs: int,
    beta0: float,
    rician_k: float,
    scatter: np.ndarray,
) -> np.ndarray:
    """Rician BS-CU row H_bc = sqrt(beta0 / ((K_R+1) d^2)) (sqrt(K_R) G_1^H + G_2^H), shape (..., M).

    ``scatter`` holds the CN(0, I) samples G_2^H with shape (..., M) (see :func:`rician_scatter`); passing them in
    keeps this function pure and lets callers draw all fading of a slot (or a Monte Carlo batch) at once. Callers
    with fixed BS and CUs compute :func:`rician_terms` once and call :func:`rician_channel` per slot (the same row).
    """
    return rician_channel(*rician_terms(sin_theta_bc, distance_bc, n_bs, beta0, rician_k), scatter)


def rician_terms(
    sin_theta_bc: ArrayLike, distance_bc: ArrayLike, n_bs: int, beta0: float, rician_k: float
) -> tuple[np.ndarray, np.ndarray]:
    """The fading-independent parts of :func:`bs_cu_channel`: the LoS mean sqrt(K_R) G_1^H (..., M) (unit-modulus
    entries times sqrt(K_R)) and the path-loss amplitude sqrt(beta0 / ((K_R+1) d^2)) (...)."""
    u = np.asarray(sin_theta_bc, dtype=float)
    d = np.asarray(distance_bc, dtype=float)
    los = np.sqrt(rician_k) * np.conj(steering_vector(u, n_bs))
    return los, np.sqrt(beta0 / ((rician_k + 1.0) * d * d))


def rician_channel(los: np.ndarray, scale: np.ndarray, scatter: np.ndarray) -> np.ndarray:
    """H_bc = scale (los + G_2^H) (..., M) from :func:`rician_terms` and fading samples ``scatter`` (..., M)."""
    return scale[..., None] * (los + scatter)


def uav_cu_channel(sin_theta_uc: ArrayLike, distance_uc: ArrayLike, n_uav: int, beta0: float) -> np.ndarray:
    """LoS UAV-CU row H_uc = sqrt(beta0) / d_uc G_u^H, shape (..., L)."""
    return uav_cu_row(steering_vector(sin_theta_uc, n_uav), distance_uc, beta0)


def uav_cu_row(steering: np.ndarray, distance_uc: ArrayLike, beta0: float) -> np.ndarray:
    """:func:`uav_cu_channel` from the UAV's steering vector G_u (..., L) toward the CU (already computed)."""
    d = np.asarray(distance_uc, dtype=float)
    return (np.sqrt(beta0) / d)[..., None] * np.conj(steering)
