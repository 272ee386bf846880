"""Uniform linear array steering vectors with the paper's centred indexing.

a(theta) = [exp(-j pi (n-1)/2 sin theta), ..., exp(j pi (n-1)/2 sin theta)]^T (the vectors G_1, G_u, a_t, a_r of
Sec. II), half-wavelength spacing. With this indexing a^H da/dtheta = 0, which makes Proposition 1 exact.
Angles enter through u = sin(theta), the direction cosine between the line of sight and the array axis.
"""

from __future__ import annotations

import functools

import numpy as np
from numpy.typing import ArrayLike


@functools.lru_cache(maxsize=64)
def _phase_index(n: int) -> np.ndarray:
    """pi k for the centred indices k of an n-element ULA (read-only, cached: built once per array size)."""
    out = np.pi * element_index(n)
    out.setflags(write=False)
    return out


def element_index(n: int) -> np.ndarray:
    """Centred element indices k = -(n-1)/2, ..., (n-1)/2 of an n-element ULA."""
    if n < 1:
        raise ValueError(f"number of antennas n = {n}: must be >= 1")
    return np.arange(n, dtype=float) - (n - 1) / 2.0


def steering_vector(sin_theta: ArrayLike, n: int) -> np.ndarray:
    """Steering vector a(theta), shape (..., n), for direction cosines of any shape (...)."""
    phase = _phase_index(n) * np.asarray(sin_theta, dtype=float)[..., None]  # pi k u
    out = np.empty(phase.shape, dtype=complex)  # exp(j phase) as cos + j sin: two real kernels, not a complex exp
    np.cos(phase, out=out.real)
    np.sin(phase, out=out.imag)
    return out


def steering_derivative(sin_theta: ArrayLike, n: int) -> np.ndarray:
    """da/dtheta = j pi k cos(theta) a(theta), shape (..., n), with cos(theta) = sqrt(1 - u^2) >= 0."""
    u = np.asarray(sin_theta, dtype=float)
    cos_theta = np.sqrt(np.clip(1.0 - u * u, 0.0, None))[..., None]
    k = element_index(n)
    return 1j * np.pi * k * cos_theta * np.exp(1j * np.pi * k * u[..., None])


def steering_derivative_norm_sq(sin_theta: ArrayLike, n: int) -> np.ndarray:
    """||da/dtheta||^2 = pi^2 cos^2(theta) n (n^2 - 1) / 12, the array factor of eq. (6)."""
    u = np.asarray(sin_theta, dtype=float)
    return np.pi**2 * (1.0 - u * u) * n * (n * n - 1) / 12.0
