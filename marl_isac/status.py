"""Status codes of the environment's infos: the one table that maps every component's status string to a number.

Infos hold numbers only (so that TorchRL, Gymnasium's vector envs, SuperSuit and Ray can stack them); the
beamformers report :class:`BeamformerStatus` codes themselves (int8 arrays, batched like their beams), the safety
filter reports strings that :func:`safety_code` turns into :class:`SafetyStatus` codes. ``env.last_outcome`` keeps
the enums.

=====================  ====  ======================  ================================================================
info key               code  name                    meaning
=====================  ====  ======================  ================================================================
``beamformer_status``  0     ``OK``                  (per UAV) the beamformer designed this UAV's AN beam
``beamformer_status``  1     ``SILENT``              w_u = 0: beamformer ``off``, or no null-space direction reaches a
                                                     target
``beamformer_status``  2     ``INFEASIBLE``          w_u = 0: a CU is below gamma even without AN (12b)
``beamformer_status``  3     ``FALLBACK``            the SDR solver failed; a simpler beamformer answered
``safety_status``      0     ``OK``                  (per slot) the exact per-UAV projection of the command was safe
``safety_status``      1     ``PROJECTED``           separation coupled the UAVs: the command was projected onto
                                                     the moves that keep a separated plan to q_F
``safety_status``      2     ``FALLBACK``            the plan QP failed: the kept plan's next move (still safe)
``feasibility``        0     ``FEASIBLE``            (per slot) every CU meets gamma with the UAVs silent
``feasibility``        1     ``INFEASIBLE``          some CU is below gamma even without AN (the UAVs stay silent)
=====================  ====  ======================  ================================================================

A status string without a code here is a programming error and raises :class:`KeyError` naming the string.
"""

from __future__ import annotations

from enum import IntEnum

__all__ = ["BeamformerStatus", "Feasibility", "SafetyStatus", "safety_code"]


class BeamformerStatus(IntEnum):
    """Per-UAV outcome of the beamformer service (``BeamStatus`` of :mod:`marl_isac.beamforming.base`)."""

    OK = 0
    SILENT = 1
    INFEASIBLE = 2
    FALLBACK = 3


class SafetyStatus(IntEnum):
    """Outcome of the slot's safety projection (the strings of :class:`marl_isac.safety.SafetyResult`)."""

    OK = 0
    PROJECTED = 1
    FALLBACK = 2


class Feasibility(IntEnum):
    """Whether the slot's BS beam leaves every CU above gamma without any AN (the budget I_c >= 0 for every c)."""

    FEASIBLE = 0
    INFEASIBLE = 1


_SAFETY = {s.name.lower(): s for s in SafetyStatus}


def safety_code(status: str) -> SafetyStatus:
    """The code of a safety-filter status string (``"ok"``, ``"projected"``, ``"fallback"``)."""
    try:
        return _SAFETY[status]
    except KeyError:
        raise KeyError(f"safety status {status!r} has no code in marl_isac.status (known: "
                       f"{', '.join(_SAFETY)})") from None
