"""Null-space beamformers of Sec. III-A: the closed-form optimum, Algorithm 1 (SDR), MRT and off.

:func:`make_beamformer` builds one by name; every beamformer follows the protocol
``bf(csi: SlotCSI, power=None) -> BeamformerResult`` of :mod:`marl_isac.beamforming.base`.
"""

from __future__ import annotations

from marl_isac.beamforming.base import (
    STATUS_FALLBACK,
    STATUS_INFEASIBLE,
    STATUS_OK,
    STATUS_SILENT,
    Beamformer,
    BeamformerResult,
    BeamformerUnsupported,
    SlotCSI,
    interference,
    objective,
)
from marl_isac.beamforming.exact import ExactBeamformer, exact_beams, exact_single
from marl_isac.beamforming.mrt import MRTBeamformer, OffBeamformer
from marl_isac.beamforming.nullspace import nullspace_projector, project

BEAMFORMER_KINDS: tuple[str, ...] = ("exact", "sdr", "mrt", "mrt_power", "off")


def make_beamformer(kind: str, *, n_randomizations: int = 100, seed: int = 0) -> Beamformer:
    """The beamformer named ``kind``: "exact" (closed-form optimum of (12)), "sdr" (Algorithm 1 with N_gr =
    ``n_randomizations`` and a generator seeded by ``seed``), "mrt" (benchmark 3: MRT direction at the largest power
    the SINR allows), "mrt_power" (benchmark 4: MRT direction at the agent's power) or "off" (benchmark 1)."""
    if kind == "exact":
        return ExactBeamformer()
    if kind == "sdr":
        from marl_isac.beamforming.sdr import SDRBeamformer  # lazy: cvxpy is slow to import

        return SDRBeamformer(n_randomizations=n_randomizations, seed=seed)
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
    "make_beamformer",
    "nullspace_projector",
    "objective",
    "project",
]
