"""MRT in the null space (benchmarks 3 and 4): w_u = sqrt(P_u) P a_t(theta_us) / ||P a_t(theta_us)||."""

from __future__ import annotations

import numpy as np

from marl_isac.beamforming.base import (
    STATUS_INFEASIBLE,
    STATUS_OK,
    STATUS_SILENT,
    BeamformerBase,
    BeamformerResult,
    SlotCSI,
    interference,
    silent,
)
from marl_isac.beamforming.nullspace import project
from marl_isac.physics.linalg import norm


def mrt_directions(csi: SlotCSI) -> np.ndarray:
    """Unit MRT directions (..., K, L): the null-space projection of sum_t |alpha_us[k,t]| a_t(theta_us,kt),
    normalised.

    For one target this is the paper's P a_t(theta_us) / ||P a_t(theta_us)||; zero where the projection vanishes.
    """
    steer = np.einsum("...kt,...ktl->...kl", np.abs(csi.alpha_us), csi.a_target)
    d = project(csi.a_bs, steer)
    size = norm(d, keepdims=True)
    # vanishing relative to the steering vector itself (the target seen along the BS direction): no direction
    scale = norm(steer, keepdims=True)
    return np.where(size > 1e-12 * scale, d / np.where(size > 0, size, 1.0), 0.0)


class MRTBeamformer(BeamformerBase):
    """Benchmark 3 (``agent_power=False``): the largest power on the MRT direction that keeps every CU at gamma,
    scaled jointly for all UAVs. Benchmark 4 (``agent_power=True``): the power is the agent's action, passed as
    ``power`` (..., K) in W; the environment checks (12b) and penalises or clips by configuration. Batched over the
    CSI's leading axes: the joint scale is found per slot."""

    def __init__(self, agent_power: bool = False) -> None:
        self.agent_power = agent_power
        self.name = "mrt_power" if agent_power else "mrt"

    def __call__(self, csi: SlotCSI, power: np.ndarray | None = None) -> BeamformerResult:
        """Return the MRT beams of this slot."""
        d = mrt_directions(csi)
        status = np.where(norm(d) > 0, STATUS_OK, STATUS_SILENT).astype(np.int8)
        if self.agent_power:
            if power is None:
                raise ValueError("beamformer 'mrt_power' needs the agents' power (K,) in W")
            p = np.clip(np.asarray(power, dtype=float), 0.0, csi.p_max)
            return BeamformerResult(np.sqrt(p)[..., None] * d, status)
        budget = csi.interference_budget()  # (..., C)
        full = np.sqrt(csi.p_max)[:, None] * d
        at_full = interference(csi, full)  # (..., C)
        with np.errstate(divide="ignore", invalid="ignore"):
            ratio = np.where(at_full > 0, budget / at_full, np.inf)
        scale = np.minimum(1.0, np.min(ratio, axis=-1))  # (...,)
        infeasible = np.any(budget < 0, axis=-1)
        scale = np.where(infeasible, 0.0, scale)
        status = np.where(infeasible[..., None], STATUS_INFEASIBLE, status).astype(np.int8)
        return BeamformerResult(np.sqrt(scale)[..., None, None] * full, status)


class OffBeamformer(BeamformerBase):
    """Benchmark 1: the UAVs send nothing (the ISAC system without UAV assistance)."""

    name = "off"

    def __call__(self, csi: SlotCSI, power: np.ndarray | None = None) -> BeamformerResult:
        """All UAVs silent."""
        return silent(csi, STATUS_SILENT)
