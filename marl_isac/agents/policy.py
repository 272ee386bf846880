"""The policy protocol shared by scripted policies, SAC learners and the oracle's path follower."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from marl_isac.bs_action import BsActionRule


@dataclass(frozen=True)
class AgentContext:
    """What a scripted policy may know besides its observation: its own kinematic state in SI units."""

    agent: str
    index: int
    position: np.ndarray  # (2,) m
    goal: np.ndarray  # (2,) m
    steps_left: int
    n_slots: int
    v_max: float
    dt: float
    speed_norm: str
    action_dim: int
    #: the BS's action parameterisation (:class:`marl_isac.bs_action.BsActionRule`) when ``bs.beam`` is "leak" or
    #: "oracle" (its action is then the residual leak / split, 0 = the fixed beam); None otherwise and for UAVs
    bs_rule: BsActionRule | None = None
    #: the flight area ((x_min, x_max), (y_min, y_max)) in m (None: unknown)
    area: tuple[tuple[float, float], tuple[float, float]] | None = None


class Policy(Protocol):
    """Maps an agent's observation (and context) to an action in its Box space."""

    def act(self, obs: np.ndarray, ctx: AgentContext, deterministic: bool = True) -> np.ndarray:
        """Return the action for this slot."""
        ...
