"""Null-space beamformers of Sec. III-A: the closed-form optimum, Algorithm 1 (SDR), MRT and off.

:func:`make_beamformer` builds one by name from the registry (:mod:`marl_isac.beamforming.registry`); every
beamformer follows the protocol ``bf(csi: SlotCSI, power=None) -> BeamformerResult`` of
:mod:`marl_isac.beamforming.base`, batched over the CSI's leading axes.
"""

from __future__ import annotations

from marl_isac.beamforming.base import (
    CRB_OBJECTIVES,
    STATUS_FALLBACK,
    STATUS_INFEASIBLE,
    STATUS_OK,
    STATUS_SILENT,
    Beamformer,
    BeamformerBase,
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
from marl_isac.beamforming.registry import beamformer_names, describe, make_beamformer, register

#: the registered names (the built-in ones; :func:`beamformer_names` includes later registrations)
BEAMFORMER_KINDS: tuple[str, ...] = beamformer_names()


def __getattr__(name: str) -> object:
    """Lazy ``SDRBeamformer`` (importing cvxpy costs about a second; the exact/MRT paths do not need it)."""
    if name == "SDRBeamformer":
        from marl_isac.beamforming.sdr import SDRBeamformer

        return SDRBeamformer
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = [
    "BEAMFORMER_KINDS",
    "BeamformerBase",
    "CRB_OBJECTIVES",
    "CRBFastBeamformer",
    "SensingCSI",
    "crb_objective",
    "echo_covariance",
    "target_crbs",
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
    "SlotCSI",
    "exact_beams",
    "exact_single",
    "interference",
    "beamformer_names",
    "describe",
    "make_beamformer",
    "nullspace_projector",
    "objective",
    "project",
    "register",
]
