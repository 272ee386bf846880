"""A beamformer of your own, registered by name (docs/extending.md, example 1): zero-forcing sensing.

Each UAV k points its whole power P_um along its target direction projected away from every CU's channel and from
the BS direction: w_k = sqrt(P_um) P_k a_t / ||P_k a_t||, where P_k projects onto the orthogonal complement of
span{a_bs, conj(h_uc,1), ..., conj(h_uc,C)}. So the UAVs put no AN at any CU (|h_uc w_k|^2 = 0: (12b) holds
whenever the CU meets gamma without AN) and none toward the BS ((12c)), at full power ((12d)). It is feasible for
problem (12) but not optimal: ``exact`` spends part of the CU's interference budget for more illumination.

    import my_beamformer                     # registers "zero_forcing"
    env = parallel_env("paper", beamformer="zero_forcing")
"""

from __future__ import annotations

import numpy as np

from marl_isac.beamforming.base import (
    STATUS_INFEASIBLE,
    STATUS_OK,
    STATUS_SILENT,
    BeamformerBase,
    BeamformerResult,
    SlotCSI,
)
from marl_isac.beamforming.registry import register

#: a projected direction this much shorter than the steering vector counts as none (the target lies in the span
#: of the nulled directions: nothing to gain, the UAV stays silent)
_TINY = 1e-9


class ZeroForcingBeamformer(BeamformerBase):
    """Full power on the target direction, nulled at every CU and at the BS; one target (declared)."""

    name = "zero_forcing"
    agent_power = False  # the beamformer chooses the power (P_um): the UAV action stays (v_x, v_y)
    stateful = False  # no random state: reset(seed) has nothing to reseed
    max_targets = 1  # it steers toward one target: an environment with T >= 2 refuses it by name
    max_cus = None  # any number of CUs (each takes one degree of freedom of the L antennas)

    def __call__(self, csi: SlotCSI, power: np.ndarray | None = None) -> BeamformerResult:
        """The beams (..., K, L) and statuses (..., K) of a slot, or of a batch of slots (leading axes ``...``)."""
        batch = csi.batch_shape
        k, c, n = csi.n_uavs, csi.n_cus, csi.n_antennas
        target = np.broadcast_to(csi.a_target[..., 0, :], (*batch, k, n))  # (..., K, L): the one target
        nulled = np.concatenate([np.broadcast_to(csi.a_bs, (*batch, k, n))[..., None, :],
                                 np.conj(np.broadcast_to(csi.h_uc, (*batch, k, c, n)))], axis=-2)  # (..., K, C+1, L)
        q, _ = np.linalg.qr(np.swapaxes(nulled, -1, -2))  # (..., K, L, C+1): orthonormal basis of the nulled span
        z = target - (q @ (np.conj(np.swapaxes(q, -1, -2)) @ target[..., None]))[..., 0]  # P a_t, (..., K, L)
        size = np.linalg.norm(z, axis=-1)  # (..., K)
        live = size > _TINY * np.linalg.norm(target, axis=-1)
        scale = np.where(live, np.sqrt(np.broadcast_to(csi.p_max, (*batch, k))) / np.where(live, size, 1.0), 0.0)
        w = z * scale[..., None]
        status = np.where(live, STATUS_OK, STATUS_SILENT).astype(np.int8)
        # a CU below gamma even without AN: every UAV silent in that slot (the environment's convention)
        infeasible = np.any(csi.interference_budget() < 0.0, axis=-1)  # (...)
        w = np.where(infeasible[..., None, None], 0.0, w)
        status = np.where(infeasible[..., None], np.int8(STATUS_INFEASIBLE), status).astype(np.int8)
        return BeamformerResult(w, status)


def _build(n_randomizations: int, seed: int, objective: str) -> ZeroForcingBeamformer:
    """The registry's factory: (N_gr, seed, objective) -> an instance (zero forcing uses none of them)."""
    return ZeroForcingBeamformer()


register("zero_forcing", "example: full power on the target direction, nulled at every CU and the BS", _build)
