"""Radar reflection coefficients (Sec. IV, after Yuan et al.)."""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike


def reflection_coefficient(
    d_tx: ArrayLike, d_rx: ArrayLike, wavelength: float, rcs: ArrayLike, gain_tx: float, gain_rx: float
) -> np.ndarray:
    """|alpha| = sqrt(G_T G_R lambda^2 eps_rcs / ((4 pi)^3 d_T^2 d_R^2)), the bistatic radar-equation amplitude.

    alpha_bs uses d_T = d_R = BS-target distance; alpha_us uses d_T = UAV-target, d_R = target-BS distance.
    """
    dt = np.asarray(d_tx, dtype=float)
    dr = np.asarray(d_rx, dtype=float)
    power = gain_tx * gain_rx * wavelength**2 * np.asarray(rcs, dtype=float)
    return np.sqrt(power / ((4 * np.pi) ** 3 * dt**2 * dr**2))
