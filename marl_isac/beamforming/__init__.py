"""Null-space beamformers of Sec. III-A: the closed-form optimum, Algorithm 1 (SDR) generalised to the CRB of several
targets, its fast batched counterpart, MRT and off.

:func:`make_beamformer` builds one by name; every beamformer follows the protocol
``bf(csi: SlotCSI, power=None) -> BeamformerResult`` of :mod:`marl_isac.beamforming.base`.
"""

from __future__ import annotations

from marl_isac.beamforming.base import (
    CRB_OBJECTIVES,
    STATUS_FALLBACK,
    STATUS_INFEASIBLE,
    STATUS_OK,
    STATUS_SILENT,
    Beamformer,
    BeamformerResult,
    BeamformerUnsupported,
    SensingCSI,
    SlotCSI,
    crb_objective,
    echo_covariance,
    interference,
    objective,
    target_crbs,
)
from marl_isac.beamforming.crb_fast import CRBFastBeamformer
from marl_isac.beamforming.exact import ExactBeamformer, exact_beams, exact_single
from marl_isac.beamforming.mrt import MRTBeamformer, OffBeamformer
from marl_isac.beamforming.nullspace import nullspace_projector, project

BEAMFORMER_KINDS: tuple[str, ...] = ("exact", "sdr", "mrt", "mrt_power", "off", "crb_fast")


def make_beamformer(kind: str, *, n_randomizations: int = 100, seed: int = 0, objective: str = "mean") -> Beamformer:
    """The beamformer named ``kind``: "exact" (closed-form optimum of (12), one target and one CU), "sdr"
    (Algorithm 1 generalised: sequential convex approximation of ``objective`` with SDR steps, N_gr =
    ``n_randomizations``, a generator seeded by ``seed``), "crb_fast" (the batched numpy solver of the same problem),
    "mrt" (benchmark 3: MRT direction at the largest power the SINR allows), "mrt_power" (benchmark 4: MRT direction
    at the agent's power) or "off" (benchmark 1). ``objective`` = "mean" | "max" | "sum" over the targets' CRBs
    (sdr also takes "surrogate", the summed illumination of Algorithm 1)."""
    if kind == "exact":
        return ExactBeamformer()
    if kind == "sdr":
        from marl_isac.beamforming.sdr import SDRBeamformer  # lazy: cvxpy is slow to import

        return SDRBeamformer(n_randomizations=n_randomizations, seed=seed, objective=objective)
    if kind == "crb_fast":
        return CRBFastBeamformer(objective=objective, seed=seed)
    if kind == "mrt":
        return MRTBeamformer(agent_power=False)
    if kind == "mrt_power":
        return MRTBeamformer(agent_power=True)
    if kind == "off":
        return OffBeamformer()
    raise ValueError(f"beamformer = {kind!r}: unknown kind, must be one of {', '.join(BEAMFORMER_KINDS)}")


def __getattr__(name: str) -> object:
    """Lazy ``SDRBeamformer`` (importing cvxpy costs about a second; the exact/MRT paths do not need it)."""
    if name == "SDRBeamformer":
        from marl_isac.beamforming.sdr import SDRBeamformer

        return SDRBeamformer
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = [
    "BEAMFORMER_KINDS",
    "CRB_OBJECTIVES",
    "CRBFastBeamformer",
    "STATUS_FALLBACK",
    "STATUS_INFEASIBLE",
    "STATUS_OK",
    "STATUS_SILENT",
    "Beamformer",
    "BeamformerResult",
    "BeamformerUnsupported",
    "ExactBeamformer",
    "MRTBeamformer",
    "OffBeamformer",
    "SDRBeamformer",
    "SensingCSI",
    "SlotCSI",
    "crb_objective",
    "echo_covariance",
    "exact_beams",
    "exact_single",
    "interference",
    "make_beamformer",
    "nullspace_projector",
    "objective",
    "project",
    "target_crbs",
]
