"""The feasibility check of a beamformer's output shared by the beamforming test modules."""

from __future__ import annotations

import numpy as np

from marl_isac.beamforming import SlotCSI, interference

#: relative tolerance of every constraint check
REL = 1e-9


def assert_feasible(csi: SlotCSI, w: np.ndarray) -> None:
    """(12b) every CU's SINR >= gamma (1 - 1e-9) (its interference within the budget), (12c) |a_bs^H w_k| <= 1e-9
    sqrt(P_um), (12d) ||w_k||^2 <= P_um (1 + 1e-9); w (K, L) finite."""
    assert w.shape == (csi.n_uavs, csi.n_antennas)
    assert np.all(np.isfinite(w))
    interf = interference(csi, w)
    budget = csi.interference_budget()
    assert np.all(interf <= budget + REL * (budget + csi.noise_cu)), (interf, budget)
    sinr = csi.signal_cu / (csi.noise_cu + interf)
    assert np.all(sinr >= csi.gamma * (1 - REL)), (sinr, csi.gamma)
    power = np.sum(np.abs(w) ** 2, axis=-1)
    assert np.all(power <= csi.p_max * (1 + REL)), (power, csi.p_max)
    null = np.abs(np.sum(np.conj(csi.a_bs) * w, axis=-1))
    assert np.all(null <= REL * np.sqrt(csi.p_max)), null
