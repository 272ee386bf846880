"""MRT in the null space (benchmarks 3 and 4): w_u = sqrt(P_u) P a_t(theta_us) / ||P a_t(theta_us)||."""

from __future__ import annotations

import numpy as np

from marl_isac.beamforming.base import (
    STATUS_INFEASIBLE,
    STATUS_OK,
    STATUS_SILENT,
    BeamformerResult,
    SlotCSI,
    silent,
)
from marl_isac.beamforming.nullspace import project


def mrt_directions(csi: SlotCSI) -> np.ndarray:
    """Unit MRT directions (K, L): the null-space projection of sum_t |alpha_us[k,t]| a_t(theta_us,kt), normalised.

    For one target this is the paper's P a_t(theta_us) / ||P a_t(theta_us)||; zero where the projection vanishes.
    """
    steer = np.einsum("kt,ktl->kl", np.abs(csi.alpha_us), csi.a_target)
    d = project(csi.a_bs, steer)
    norm = np.linalg.norm(d, axis=-1, keepdims=True)
    # vanishing relative to the steering vector itself (the target seen along the BS direction): no direction
    scale = np.linalg.norm(steer, axis=-1, keepdims=True)
    return np.where(norm > 1e-12 * scale, d / np.where(norm > 0, norm, 1.0), 0.0)


class MRTBeamformer:
    """Benchmark 3 (``agent_power=False``): the largest power on the MRT direction that keeps every CU at gamma,
    scaled jointly for all UAVs. Benchmark 4 (``agent_power=True``): the power is the agent's action, passed as
    ``power`` (K,) in W; the environment checks (12b) and penalises or clips by configuration."""

    def __init__(self, agent_power: bool = False) -> None:
        self.agent_power = agent_power
        self.name = "mrt_power" if agent_power else "mrt"

    def __call__(self, csi: SlotCSI, power: np.ndarray | None = None) -> BeamformerResult:
        """Return the MRT beams of this slot."""
        d = mrt_directions(csi)
        status = np.where(np.linalg.norm(d, axis=-1) > 0, STATUS_OK, STATUS_SILENT).astype(object)
        if self.agent_power:
            if power is None:
                raise ValueError("beamformer 'mrt_power' needs the agents' power (K,) in W")
            p = np.clip(np.asarray(power, dtype=float), 0.0, csi.p_max)
            return BeamformerResult(np.sqrt(p)[:, None] * d, status)
        budget = csi.interference_budget()
        if np.any(budget < 0):
            return silent(csi, STATUS_INFEASIBLE)
        full = np.sqrt(csi.p_max)[:, None] * d
        at_full = np.sum(np.abs(np.einsum("kcl,kl->kc", csi.h_uc, full)) ** 2, axis=0)  # (C,)
        with np.errstate(divide="ignore", invalid="ignore"):
            ratio = np.where(at_full > 0, budget / at_full, np.inf)
        scale = float(min(1.0, np.min(ratio)))
        return BeamformerResult(np.sqrt(scale) * full, status)


class OffBeamformer:
    """Benchmark 1: the UAVs send nothing (the ISAC system without UAV assistance)."""

    name = "off"

    def __call__(self, csi: SlotCSI, power: np.ndarray | None = None) -> BeamformerResult:
        """All UAVs silent."""
        return silent(csi, STATUS_SILENT)
