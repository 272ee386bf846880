"""The UAV-ISAC environments: the PettingZoo parallel / AEC forms and the Gymnasium views.

Importing this package registers :data:`PETTINGZOO_ENV_ID` in PettingZoo's parallel and AEC registries (PettingZoo
1.28 or newer): ``pettingzoo.make("parallel", "marl_isac/uav_isac_v0", scenario=..., max_cycles=...)`` builds
:func:`parallel_env`, ``pettingzoo.make("aec", ...)`` builds :func:`env`. It also registers the Gymnasium ids
:data:`ENV_ID` (``gymnasium.make("marl_isac/UavIsac-v0")``), which builds a :class:`SingleUavEnv`, and
:data:`JOINT_ENV_ID`, which builds a :class:`JointUavEnv` (all UAVs under one controller); keyword arguments of
``make`` / ``make_vec`` go to the constructor. ``make_vec(ENV_ID, num_envs=B, vectorization_mode="vector_entry_point")``
builds the batched :class:`UavIsacVectorEnv` (one process, one call per
step for all B copies); :class:`VectorUavIsacEnv` is the batched multi-agent environment itself.
"""

from __future__ import annotations

import gymnasium
import pettingzoo

from marl_isac.envs.gym_vector import UavIsacVectorEnv
from marl_isac.envs.uav_isac import EnvOutcome, UavIsacEnv, env, parallel_env, raw_env
from marl_isac.envs.vector import VectorUavIsacEnv
from marl_isac.envs.wrappers import JointUavEnv, SingleUavEnv

#: Gymnasium id of :class:`SingleUavEnv`.
ENV_ID = "marl_isac/UavIsac-v0"
#: Gymnasium id of :class:`JointUavEnv`.
JOINT_ENV_ID = "marl_isac/UavIsacJoint-v0"
#: PettingZoo id of the multi-agent env, in the form PettingZoo's registry stores (``uav_isac_v0`` resolves to it)
PETTINGZOO_ENV_ID = "marl_isac/uav_isac-v0"

if ENV_ID not in gymnasium.registry:
    gymnasium.register(id=ENV_ID, entry_point="marl_isac.envs.wrappers:SingleUavEnv",
                       vector_entry_point="marl_isac.envs.gym_vector:UavIsacVectorEnv")
if JOINT_ENV_ID not in gymnasium.registry:
    gymnasium.register(id=JOINT_ENV_ID, entry_point="marl_isac.envs.wrappers:JointUavEnv")
if hasattr(pettingzoo, "register"):  # PettingZoo's registry appeared in 1.28
    for _kind, _registry, _entry in (("parallel", pettingzoo.parallel_registry, "parallel_env"),
                                     ("aec", pettingzoo.aec_registry, "env")):
        if PETTINGZOO_ENV_ID not in _registry:
            pettingzoo.register(_kind, PETTINGZOO_ENV_ID, entry_point=f"marl_isac.envs.uav_isac:{_entry}")

__all__ = ["ENV_ID", "JOINT_ENV_ID", "PETTINGZOO_ENV_ID", "EnvOutcome", "JointUavEnv", "SingleUavEnv", "UavIsacEnv",
           "UavIsacVectorEnv", "VectorUavIsacEnv", "env", "parallel_env", "raw_env"]
