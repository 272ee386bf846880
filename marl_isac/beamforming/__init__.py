"""Beamformer services: ``exact`` (closed form), ``sdr`` (Algorithm 1), ``mrt``, ``mrt_power``, ``off``."""

from __future__ import annotations

from marl_isac.beamforming.base import Beamformer, BeamformerResult, BeamformerUnsupported, SlotCSI
from marl_isac.beamforming.exact import ExactBeamformer
from marl_isac.beamforming.mrt import MRTBeamformer, OffBeamformer

BEAMFORMER_KINDS: tuple[str, ...] = ("exact", "sdr", "mrt", "mrt_power", "off")


def make_beamformer(kind: str, *, n_randomizations: int = 100, seed: int = 0) -> Beamformer:
    """The beamformer service named ``kind`` (one of :data:`BEAMFORMER_KINDS`)."""
    if kind == "exact":
        return ExactBeamformer()
    if kind == "sdr":
        from marl_isac.beamforming.sdr import SDRBeamformer

        return SDRBeamformer(n_randomizations=n_randomizations, seed=seed)
    if kind == "mrt":
        return MRTBeamformer(agent_power=False)
    if kind == "mrt_power":
        return MRTBeamformer(agent_power=True)
    if kind == "off":
        return OffBeamformer()
    raise ValueError(f"beamformer = {kind!r}: must be one of {', '.join(BEAMFORMER_KINDS)}")


__all__ = [
    "BEAMFORMER_KINDS",
    "Beamformer",
    "BeamformerResult",
    "BeamformerUnsupported",
    "ExactBeamformer",
    "MRTBeamformer",
    "OffBeamformer",
    "SlotCSI",
    "make_beamformer",
]
