"""A Gymnasium ``VectorEnv`` over the batched environment: B copies of the single-UAV (or joint-UAV) view.

:class:`UavIsacVectorEnv` is to :class:`~marl_isac.envs.wrappers.SingleUavEnv` (one learning UAV) and
:class:`~marl_isac.envs.wrappers.JointUavEnv` (several UAVs under one controller, actions and observations
concatenated, team reward) what :class:`~marl_isac.envs.vector.VectorUavIsacEnv` is to the parallel env: the same
observations, rewards and infos with B in front, computed for all copies in one call (no worker processes). The
other agents follow scripted policies (the BS ``FixedBeam(rho=1)``, other UAVs ``StraightLine()``), acting per copy.

``gymnasium.make_vec("marl_isac/UavIsac-v0", num_envs=B, vectorization_mode="vector_entry_point")`` builds it;
``reset(seed=s)`` seeds copy i with ``s + i``, Gymnasium's rule (``SyncVectorEnv`` / ``AsyncVectorEnv``), so the three
vectorization modes give the same episodes; ``seed=[s_0, ..., s_{B-1}]`` seeds copy i with ``s_i`` (the native
:class:`~marl_isac.envs.vector.VectorUavIsacEnv` spawns per-copy seeds from an int instead, see its module). Autoreset
is ``NEXT_STEP``; ``close()`` releases the batch (:meth:`VectorUavIsacEnv.close`).
Infos: the learning UAV's info keys as (B, ...) arrays, each with its ``_key`` mask (all True: every copy steps).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import gymnasium
import numpy as np
from gymnasium.vector import AutoresetMode, VectorEnv

from marl_isac.agents.policy import Policy
from marl_isac.beamforming.base import Beamformer
from marl_isac.config import Scenario
from marl_isac.envs.vector import VectorUavIsacEnv, is_seed
from marl_isac.envs.wrappers import joint_box, scripted_others
from marl_isac.errors import ActionError

__all__ = ["UavIsacVectorEnv"]


class UavIsacVectorEnv(VectorEnv):
    """B copies of the single- or joint-UAV Gymnasium view, stepped as one batch.

    Args:
        num_envs: B.
        scenario, beamformer, overrides: as for :class:`~marl_isac.envs.vector.VectorUavIsacEnv`.
        learners: the learning UAVs (default ``["uav_0"]``); with several, observations and actions are
            concatenated in this order and the reward is their mean.
        others: scripted policies of (some of) the other agents, by name.
    """

    metadata = {"autoreset_mode": AutoresetMode.NEXT_STEP}

    def __init__(
        self,
        num_envs: int = 1,
        scenario: Scenario | str | Path = "paper",
        beamformer: str | Beamformer | None = None,
        learners: Sequence[str] | None = None,
        others: Mapping[str, Policy] | None = None,
        overrides: Mapping[str, Any] | None = None,
        **extra_overrides: Any,
    ) -> None:
        self.vector = vec = VectorUavIsacEnv(scenario, num_envs, beamformer=beamformer,
                                             overrides={**(overrides or {}), **extra_overrides})
        self.num_envs = vec.num_envs
        if isinstance(learners, str):
            raise ValueError(f"learners = {learners!r}: must be a list of UAV agents, e.g. [{learners!r}]")
        self.learners = list(learners) if learners is not None else ["uav_0"]
        if not self.learners or any(a not in vec.uav_agents for a in self.learners) or \
                len(set(self.learners)) != len(self.learners):
            raise ValueError(f"learners = {self.learners}: must be distinct UAV agents of {vec.uav_agents}")
        self.others = scripted_others(vec.uav_agents, self.learners, others)
        act_sp = [vec.action_space(a) for a in self.learners]
        self.single_observation_space = joint_box([vec.observation_space(a) for a in self.learners])
        self.single_action_space = joint_box(act_sp)
        self.observation_space = gymnasium.vector.utils.batch_space(self.single_observation_space, self.num_envs)
        self.action_space = gymnasium.vector.utils.batch_space(self.single_action_space, self.num_envs)
        self._cuts = np.cumsum([0, *(s.shape[0] for s in act_sp)]).tolist()
        self._obs: dict[str, np.ndarray] = {}

    def _join(self, obs: Mapping[str, np.ndarray], infos: Mapping[str, Mapping[str, np.ndarray]]
              ) -> tuple[np.ndarray, dict[str, Any]]:
        self._obs = dict(obs)
        joined = np.concatenate([obs[a] for a in self.learners], axis=-1)
        info = dict(infos[self.learners[0]])
        if len(self.learners) > 1:
            shared = infos["bs_0"]
            for key in info:
                if key not in shared:
                    info[key] = np.stack([infos[a][key] for a in self.learners], axis=1)
        mask = np.ones(self.num_envs, dtype=bool)
        return joined, {**info, **{f"_{k}": mask for k in info}}

    def reset(self, *, seed: int | Sequence[int] | None = None, options: dict[str, Any] | None = None
              ) -> tuple[np.ndarray, dict[str, Any]]:
        """Start every copy's episode. ``seed``: None (continue every copy's generators), an int s (copy i gets
        s + i, as in Gymnasium's own vector envs) or B ints (copy i gets the i-th)."""
        if is_seed(seed):
            seed = [int(seed) + i for i in range(self.num_envs)]
        return self._join(*self.vector.reset(seed=seed))

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        """One slot in every copy: ``actions`` (B, action_dim) for the learners, scripted actions for the others."""
        vec = self.vector
        if not self._obs:
            raise RuntimeError("step() before reset(): call reset() first")
        try:
            a = np.asarray(actions)  # no copy for an ndarray (the common case); check_action converts per agent
        except ValueError:  # ragged lists
            a = None
        if a is None or a.dtype.kind not in "fiu":
            raise ActionError(f"actions: must be a float array of shape {self.action_space.shape}")
        if a.shape != self.action_space.shape:
            raise ActionError(f"actions have shape {a.shape}: must be {self.action_space.shape}")
        acts = {name: a[:, self._cuts[i]:self._cuts[i + 1]] for i, name in enumerate(self.learners)}
        if not vec.done:
            for name, policy in self.others.items():
                acts[name] = np.stack([policy.act(self._obs[name][i], vec.context(name, i), True)
                                       for i in range(self.num_envs)])
        else:  # the autoreset step ignores the actions
            acts.update({name: np.zeros((self.num_envs, *vec.action_space(name).shape)) for name in self.others})
        obs, rewards, terms, truncs, infos = vec.step(acts)
        joined, info = self._join(obs, infos)
        reward = np.mean([rewards[n] for n in self.learners], axis=0)
        first = self.learners[0]
        return joined, reward, terms[first], truncs[first], info

    def close_extras(self, **kwargs: Any) -> None:
        """Release the batch (:meth:`VectorUavIsacEnv.close`); ``VectorEnv.close`` calls this once."""
        self.vector.close()
