"""Single-agent Gymnasium view of the UAV-ISAC parallel environment.

:class:`SingleUavEnv` lets one UAV learn while every other agent (the BS and the other UAVs) follows a scripted
policy, so that off-the-shelf single-agent libraries (Stable-Baselines3, CleanRL) train on it unchanged. It is
registered as ``marl_isac/UavIsac-v0`` (see :mod:`marl_isac.envs`).
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import gymnasium
import numpy as np

from marl_isac.agents.policy import Policy
from marl_isac.agents.scripted import FixedBeam, StraightLine
from marl_isac.beamforming.base import Beamformer
from marl_isac.config import Scenario
from marl_isac.envs.uav_isac import UavIsacEnv

__all__ = ["SingleUavEnv"]


class SingleUavEnv(gymnasium.Env):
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

    metadata = {"render_modes": ["human", "rgb_array"], "render_fps": UavIsacEnv.metadata["render_fps"]}

    def __init__(
        self,
        scenario: Scenario | str | Path = "paper",
        beamformer: str | Beamformer | None = None,
        agent: str = "uav_0",
        others: Mapping[str, Policy] | None = None,
        render_mode: str | None = None,
        overrides: Mapping[str, Any] | None = None,
    ) -> None:
        self.par_env = UavIsacEnv(scenario, beamformer=beamformer, render_mode=render_mode, overrides=overrides)
        par = self.par_env
        if agent not in par.uav_agents:
            raise ValueError(f"agent = {agent!r}: must be one of the UAV agents {par.uav_agents}")
        self.agent = agent
        policies: dict[str, Policy] = {a: StraightLine() for a in par.uav_agents if a != agent}
        policies["bs_0"] = FixedBeam(rho=1.0)
        for name, policy in (others or {}).items():
            if name not in policies:
                raise ValueError(
                    f"others[{name!r}]: not a scripted agent; the others are {sorted(policies)} (agent = {agent!r})"
                )
            if not callable(getattr(policy, "act", None)):
                raise TypeError(f"others[{name!r}] = {policy!r}: must have an act(obs, ctx, deterministic) method")
            policies[name] = policy
        self.others: dict[str, Policy] = policies
        self.render_mode = render_mode
        self.observation_space = par.observation_space(agent)
        self.action_space = par.action_space(agent)
        self._obs: dict[str, np.ndarray] = {}

    @property
    def scenario(self) -> Scenario:
        """The parallel env's validated scenario."""
        return self.par_env.scenario

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict]:
        """Start an episode; ``seed`` seeds the fading generator (``None`` continues the current one)."""
        self._obs, infos = self.par_env.reset(seed=seed, options=options)
        # one generator for the whole episode: the parallel env's, which draws the fading
        self._np_random = self.par_env.np_random
        self._np_random_seed = self.par_env._np_random_seed
        return self._obs[self.agent], infos[self.agent]

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """One slot: ``action`` for the learning UAV, scripted actions for the others.

        Raises :class:`~marl_isac.errors.ActionError` for a malformed action, RuntimeError after the episode ended.
        """
        par = self.par_env
        if not par.agents:
            raise RuntimeError("step() called on a finished episode (or before reset()): call reset() first")
        actions: dict[str, Any] = {
            name: policy.act(self._obs.get(name), par.context(name), True)
            for name, policy in self.others.items()
            if name in par.agents
        }
        actions[self.agent] = action
        self._obs, rewards, terminations, truncations, infos = par.step(actions)
        return (
            self._obs[self.agent],
            float(rewards[self.agent]),
            bool(terminations[self.agent]),
            bool(truncations[self.agent]),
            infos[self.agent],
        )

    def render(self) -> np.ndarray | None:
        """Delegated to the parallel env: an (H, W, 3) uint8 frame for ``"rgb_array"``, a figure for ``"human"``."""
        return self.par_env.render()

    def close(self) -> None:
        """Close the parallel env (its human-mode figure); safe to call twice."""
        self.par_env.close()
