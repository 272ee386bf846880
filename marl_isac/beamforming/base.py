"""The beamformer protocol: one slot's geometry and CSI for all UAVs in, each UAV's AN beam w_u out."""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple, Protocol

import numpy as np

STATUS_OK = "ok"
STATUS_INFEASIBLE = "infeasible"  # a CU is below gamma even without AN: the UAVs stay silent (w = 0)
STATUS_FALLBACK = "fallback"  # the solver failed; a simpler beamformer answered
STATUS_SILENT = "silent"  # beamformer off, or no direction in the null space reaches the target


class BeamformerUnsupported(ValueError):
    """The beamformer has no solution method for this configuration (for example ``exact`` with two CUs)."""


@dataclass(frozen=True)
class SlotCSI:
    """Everything a beamformer needs in one slot, for K UAVs, T targets, C CUs and L antennas per UAV.

    a_target (K, T, L): UAV steering vectors a_t(theta_us) toward each target; alpha_us (K, T): UAV-target-BS
    reflection magnitudes; a_bs (K, L): steering vector toward the BS a_t(theta_bu) (nulled, (12c)); h_uc (K, C, L):
    UAV-CU rows H_uc; signal_cu (C,): |H_bc w_b|^2 in W; noise_cu: sigma_c^2 in W; gamma: SINR threshold (linear);
    p_max (K,): P_um in W.
    """

    a_target: np.ndarray
    alpha_us: np.ndarray
    a_bs: np.ndarray
    h_uc: np.ndarray
    signal_cu: np.ndarray
    noise_cu: float
    gamma: float
    p_max: np.ndarray

    @property
    def n_uavs(self) -> int:
        """K."""
        return self.a_target.shape[0]

    @property
    def n_targets(self) -> int:
        """T."""
        return self.a_target.shape[1]

    @property
    def n_cus(self) -> int:
        """C."""
        return self.h_uc.shape[1]

    @property
    def n_antennas(self) -> int:
        """L."""
        return self.a_target.shape[2]

    def interference_budget(self) -> np.ndarray:
        """I_c = |H_bc w_b|^2 / gamma - sigma_c^2: the AN power each CU tolerates under (12b); (C,), may be < 0."""
        return np.asarray(self.signal_cu, dtype=float) / self.gamma - self.noise_cu


class BeamformerResult(NamedTuple):
    """Each UAV's beam w (K, L) complex and a status string per UAV (K,) (a NamedTuple: built every slot)."""

    w: np.ndarray
    status: np.ndarray


class Beamformer(Protocol):
    """A beamformer service: called by the environment once per slot for all UAVs."""

    name: str

    def __call__(self, csi: SlotCSI, power: np.ndarray | None = None) -> BeamformerResult:
        """Return the UAV beams for this slot; ``power`` (K,) is used only by agent-powered MRT."""
        ...


def objective(csi: SlotCSI, w: np.ndarray) -> float:
    """sum_k sum_t alpha_us[k,t]^2 |a_t^H(theta_us,kt) w_k|^2: zeta of eq. (6) for T = 1, the aim of (12a)/(13a)."""
    gain = np.abs(np.einsum("ktl,kl->kt", np.conj(csi.a_target), w)) ** 2
    return float(np.sum(csi.alpha_us**2 * gain))


def interference(csi: SlotCSI, w: np.ndarray) -> np.ndarray:
    """AN power received at each CU, sum_k |H_uc,kc w_k|^2, shape (C,)."""
    return np.sum(np.abs(np.einsum("kcl,kl->kc", csi.h_uc, w)) ** 2, axis=0)


def silent(csi: SlotCSI, status: str) -> BeamformerResult:
    """All UAVs silent (w = 0) with one status."""
    return BeamformerResult(
        np.zeros((csi.n_uavs, csi.n_antennas), dtype=complex), np.full(csi.n_uavs, status, dtype=object)
    )
