"""SINR at the communication users, eq. (4) generalised to K UAVs and C CUs."""

from __future__ import annotations

import numpy as np

from marl_isac.physics.linalg import vsum


def received_power(h: np.ndarray, w: np.ndarray) -> np.ndarray:
    """|h @ w|^2 over the last axis, broadcast over leading axes."""
    return np.abs(vsum(h * w)) ** 2


def sinr(signal_cu: np.ndarray, h_uc: np.ndarray, w_u: np.ndarray, noise_cu: float) -> np.ndarray:
    """tau_c = |H_bc w_b|^2 / (sigma_c^2 + sum_k |H_uc,k w_u,k|^2), eq. (4).

    signal_cu: (..., C) received BS power |H_bc w_b|^2; h_uc: (..., K, C, L) UAV-CU rows; w_u: (..., K, L) UAV
    beams. Returns (..., C). The BS multicasts one ISAC stream, so the only interference is the UAVs' AN.
    """
    interference = np.sum(received_power(h_uc, w_u[..., :, None, :]), axis=-2)  # sum over the UAVs
    return np.asarray(signal_cu) / (noise_cu + interference)
