"""The UAV-ISAC environments: the PettingZoo parallel / AEC forms and the single-UAV Gymnasium wrapper.

Importing this package registers the Gymnasium id :data:`ENV_ID` (``gymnasium.make("marl_isac/UavIsac-v0")``),
which builds a :class:`SingleUavEnv`; keyword arguments of ``make`` go to its constructor.
"""

from __future__ import annotations

import gymnasium

from marl_isac.envs.uav_isac import UavIsacEnv, env, parallel_env
from marl_isac.envs.wrappers import SingleUavEnv

#: Gymnasium id of :class:`SingleUavEnv`.
ENV_ID = "marl_isac/UavIsac-v0"

if ENV_ID not in gymnasium.registry:
    gymnasium.register(id=ENV_ID, entry_point="marl_isac.envs.wrappers:SingleUavEnv")

__all__ = ["ENV_ID", "SingleUavEnv", "UavIsacEnv", "env", "parallel_env"]
