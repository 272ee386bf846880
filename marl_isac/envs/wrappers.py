"""Gymnasium views of the UAV-ISAC parallel environment: one UAV learning, or all UAVs under one joint controller.

Both are one implementation (:class:`_UavGymEnv`): a set of *learning* UAVs acts through the Gymnasium ``step``,
every other agent (the BS and the UAVs not learning) follows a scripted policy.

* :class:`SingleUavEnv` (``marl_isac/UavIsac-v0``): one UAV learns; its observation, action, reward and infos are
  exactly those of that agent in the parallel env, so single-agent libraries (Stable-Baselines3, CleanRL) train on
  it unchanged.
* :class:`JointUavEnv` (``marl_isac/UavIsacJoint-v0``): the multi-UAV view, a centralised controller of all UAVs
  (or a chosen subset). The action is the UAVs' actions concatenated in agent order (K x 2, or K x 3 for
  ``mrt_power``), the observation their observations concatenated, the reward the team reward (the mean of the
  UAVs' rewards, which equals each UAV's reward when the scenario sets ``reward.team_reward = true``). Its info
  holds the slot-wide keys of the parallel env's infos plus the per-UAV keys stacked over the controlled UAVs
  (``position_m`` (n, 3), ``power_w`` (n,), ...), numbers only.

Episodes have a fixed horizon (``truncated`` after T_u / dt steps, never ``terminated``), so both views work with
every autoreset mode of Gymnasium's vector envs; ``gymnasium.make_vec(..., vectorization_mode="async")`` builds the
copies in worker processes (the default mode, ``AutoresetMode.NEXT_STEP``, is declared in the vector env's
``metadata["autoreset_mode"]``).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import gymnasium
import numpy as np

from marl_isac.agents.policy import Policy
from marl_isac.agents.scripted import FixedBeam, StraightLine
from marl_isac.beamforming.base import Beamformer
from marl_isac.config import Scenario
from marl_isac.envs.uav_isac import UavIsacEnv
from marl_isac.errors import ActionError

__all__ = ["JointUavEnv", "SingleUavEnv"]


def joint_box(spaces: Sequence[gymnasium.spaces.Box]) -> gymnasium.spaces.Box:
    """The float32 Box of several agents' spaces concatenated in order (a joint action or observation)."""
    return gymnasium.spaces.Box(np.concatenate([sp.low for sp in spaces]),
                                np.concatenate([sp.high for sp in spaces]), dtype=np.float32)


def scripted_others(uav_agents: Sequence[str], learners: Sequence[str], others: Mapping[str, Policy] | None
                    ) -> dict[str, Policy]:
    """The policies of the agents that do not learn: ``others`` where given, else the defaults (a UAV flies
    :class:`~marl_isac.agents.scripted.StraightLine` to q_F, the BS holds :class:`~marl_isac.agents.scripted.FixedBeam`
    with rho = 1).

    Raises:
        ValueError: an ``others`` key that is a learner or not an agent. TypeError: a policy without ``act``.
    """
    policies: dict[str, Policy] = {a: StraightLine() for a in uav_agents if a not in learners}
    policies["bs_0"] = FixedBeam(rho=1.0)
    for name, policy in (others or {}).items():
        if name not in policies:
            raise ValueError(f"others[{name!r}]: not a scripted agent; the others are {sorted(policies)} "
                             f"(learning: {list(learners)})")
        if not callable(getattr(policy, "act", None)):
            raise TypeError(f"others[{name!r}] = {policy!r}: must have an act(obs, ctx, deterministic) method")
        policies[name] = policy
    return policies


class _UavGymEnv(gymnasium.Env):
    """Some UAVs of :class:`~marl_isac.envs.uav_isac.UavIsacEnv` as one Gymnasium ``Env``, the other agents scripted.

    Args:
        scenario, beamformer, render_mode, overrides: as for :class:`~marl_isac.envs.uav_isac.UavIsacEnv`.
        learners: the learning UAVs (a non-empty, duplicate-free list of ``"uav_k"`` names, in any order);
            ``None`` for all of them.
        others: policies of (some of) the other agents, by agent name; the rest keep the defaults: the BS holds
            ``FixedBeam(rho=1.0)`` and every UAV not learning flies ``StraightLine()``.
    """

    metadata = {"render_modes": ["human", "rgb_array"], "render_fps": UavIsacEnv.metadata["render_fps"]}

    def __init__(
        self,
        scenario: Scenario | str | Path,
        beamformer: str | Beamformer | None,
        learners: Sequence[str] | None,
        others: Mapping[str, Policy] | None,
        render_mode: str | None,
        overrides: Mapping[str, Any] | None,
    ) -> None:
        self.par_env = UavIsacEnv(scenario, beamformer=beamformer, render_mode=render_mode, overrides=overrides)
        par = self.par_env
        learners = list(learners) if learners is not None else list(par.uav_agents)
        for name in learners:
            if name not in par.uav_agents:
                raise ValueError(f"agent = {name!r}: must be one of the UAV agents {par.uav_agents}")
        if not learners or len(set(learners)) != len(learners):
            raise ValueError(f"agents = {learners}: must be a non-empty list of distinct UAV agents of "
                             f"{par.uav_agents}")
        self.learners = learners
        self.others = scripted_others(par.uav_agents, learners, others)
        self.render_mode = render_mode
        spaces = [par.action_space(a) for a in learners]
        self._cuts = np.cumsum([0, *(sp.shape[0] for sp in spaces)]).tolist()
        if len(learners) == 1:
            self.observation_space = par.observation_space(learners[0])
            self.action_space = spaces[0]
        else:
            self.observation_space = joint_box([par.observation_space(a) for a in learners])
            self.action_space = joint_box(spaces)
        self._obs: dict[str, np.ndarray] = {}

    @property
    def scenario(self) -> Scenario:
        """The parallel env's validated scenario."""
        return self.par_env.scenario

    # ------------------------------------------------------------------------------------------------ joining
    def _join_obs(self, obs: Mapping[str, np.ndarray]) -> np.ndarray:
        if len(self.learners) == 1:
            return obs[self.learners[0]]
        return np.concatenate([obs[a] for a in self.learners])

    def _join_info(self, infos: Mapping[str, Mapping[str, Any]]) -> dict[str, Any]:
        if len(self.learners) == 1:
            return infos[self.learners[0]]
        shared = infos["bs_0"]  # the slot-wide keys
        out = dict(shared)
        per_uav = [infos[a] for a in self.learners]
        for key in per_uav[0]:
            if key not in shared:
                out[key] = np.array([info[key] for info in per_uav])
        return out

    def _split_action(self, action: Any) -> dict[str, Any]:
        if len(self.learners) == 1:
            return {self.learners[0]: action}
        shape = self.action_space.shape
        try:
            a = np.asarray(action)
        except Exception:  # noqa: BLE001 - anything that is not array-like
            raise ActionError(f"action = {action!r}: must be an array of shape {shape}") from None
        if a.shape != shape:
            raise ActionError(f"action has shape {a.shape}: must be {shape} (the actions of {self.learners} "
                              f"concatenated)")
        c = self._cuts
        return {name: a[c[i]:c[i + 1]] for i, name in enumerate(self.learners)}

    # ------------------------------------------------------------------------------------------------ API
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict]:
        """Start an episode; ``seed`` seeds the fading generator (``None`` continues the current one)."""
        self._obs, infos = self.par_env.reset(seed=seed, options=options)
        # one generator for the whole episode: the parallel env's, which draws the fading
        self._np_random = self.par_env.np_random
        self._np_random_seed = self.par_env._np_random_seed
        return self._join_obs(self._obs), self._join_info(infos)

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """One slot: ``action`` for the learning UAV(s), scripted actions for the others.

        Raises :class:`~marl_isac.errors.ActionError` for a malformed action, RuntimeError after the episode ended.
        """
        par = self.par_env
        if not par.agents:
            raise RuntimeError("step() called on a finished episode (or before reset()): call reset() first")
        own = self._split_action(action)
        actions: dict[str, Any] = {name: policy.act(self._obs.get(name), par.context(name), True)
                                   for name, policy in self.others.items()}  # every agent is live until the end
        actions.update(own)
        self._obs, rewards, terminations, truncations, infos = par.step(actions)
        first = self.learners[0]
        if len(self.learners) == 1:
            reward = float(rewards[first])
        else:
            reward = float(np.mean([rewards[a] for a in self.learners]))
        return (
            self._join_obs(self._obs),
            reward,
            bool(terminations[first]),
            bool(truncations[first]),
            self._join_info(infos),
        )

    def render(self) -> np.ndarray | None:
        """Delegated to the parallel env: an (H, W, 3) uint8 frame for ``"rgb_array"``, a figure for ``"human"``."""
        return self.par_env.render()

    def close(self) -> None:
        """Close the parallel env (its human-mode figure); safe to call twice."""
        self.par_env.close()


class SingleUavEnv(_UavGymEnv):
    """One UAV of :class:`~marl_isac.envs.uav_isac.UavIsacEnv` as a Gymnasium ``Env``; the other agents scripted.

    Args:
        scenario: a :class:`~marl_isac.config.Scenario`, a TOML path or a scenario name in ``envs/``.
        beamformer: the beamformer service (kind name or instance); ``None`` takes the scenario's.
        agent: the learning UAV (``"uav_0"`` ... ``"uav_{K-1}"``).
        others: policies of (some of) the other agents, by agent name; the rest keep the defaults: the BS holds
            ``FixedBeam(rho=1.0)`` and every other UAV flies ``StraightLine()``.
        render_mode: ``None``, ``"human"`` or ``"rgb_array"``; rendering is delegated to the parallel env.
        overrides: scenario overrides (one mapping, keys in TOML terms), as in :func:`marl_isac.config.load_scenario`.

    The observation and action spaces, the reward and the infos are those of ``agent`` in the parallel env.
    Episodes have a fixed horizon: ``terminated`` is always False and ``truncated`` becomes True after T_u / dt
    steps. ``reset(seed=...)`` seeds the parallel env's generator (the slot fading), which this env exposes as its
    own ``np_random``.
    """

    def __init__(
        self,
        scenario: Scenario | str | Path = "paper",
        beamformer: str | Beamformer | None = None,
        agent: str = "uav_0",
        others: Mapping[str, Policy] | None = None,
        render_mode: str | None = None,
        overrides: Mapping[str, Any] | None = None,
    ) -> None:
        super().__init__(scenario, beamformer, [agent], others, render_mode, overrides)
        self.agent = agent


class JointUavEnv(_UavGymEnv):
    """All (or some) UAVs of :class:`~marl_isac.envs.uav_isac.UavIsacEnv` under one joint controller (see the module).

    Args:
        scenario, beamformer, others, render_mode, overrides: as for :class:`SingleUavEnv`.
        agents: the controlled UAVs, in the order of the concatenation; ``None`` takes all of them.

    Action: Box, the controlled UAVs' actions concatenated; observation: Box, their observations concatenated;
    reward: the mean of their rewards (the team reward); info: the slot-wide info keys, plus every per-UAV key as an
    array over the controlled UAVs. Truncated after T_u / dt steps, never terminated.
    """

    def __init__(
        self,
        scenario: Scenario | str | Path = "two_uav",
        beamformer: str | Beamformer | None = None,
        agents: Sequence[str] | None = None,
        others: Mapping[str, Policy] | None = None,
        render_mode: str | None = None,
        overrides: Mapping[str, Any] | None = None,
    ) -> None:
        if isinstance(agents, str):
            raise ValueError(f"agents = {agents!r}: must be a list of UAV agents (or None for all)")
        super().__init__(scenario, beamformer, agents, others, render_mode, overrides)
