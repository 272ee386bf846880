"""The UAV-ISAC environment as a BenchMARL task, and BenchMARL's trained policies back in marl-isac's evaluation.

Needs the optional extra: ``pip install 'marl-isac[benchmarl]'`` (BenchMARL, and the TorchRL it was released with).

* :class:`UavTeamEnv`: the PettingZoo parallel env (:class:`~marl_isac.envs.uav_isac.UavIsacEnv`) with the BS
  scripted (:class:`~marl_isac.agents.scripted.FixedBeam`), so the learners are the UAVs alone, as in
  ``marl-isac train --agent uav=sac --agent bs=bs_fixed``; with ``learn_bs`` the BS stays an agent.
* :class:`UavIsacTaskClass` / :class:`UavIsacTask` / :func:`uav_isac_task`: BenchMARL's task API. One group
  ``"uav"`` (agents ``uav_0 ... uav_{K-1}``; plus the group ``"bs"`` with ``learn_bs``), continuous actions only,
  per-agent observations (the env's observation, docs/environment-api.md), the centralised ``state``
  (2K + T + C + 2 entries) for the critics of MASAC / MAPPO, per-agent rewards (eq. (16) plus the CRB term), done
  after the N_u - 1 moves of an episode (terminated by default, see ``horizon_terminal``; nothing ends an episode
  early), ``max_steps`` = N_u - 1.
* :class:`BenchmarlPolicy` / :func:`benchmarl_policies`: a trained experiment's actor as marl-isac
  :class:`~marl_isac.agents.policy.Policy` objects, so :func:`marl_isac.evaluate.evaluate` reports for it exactly
  what ``marl-isac evaluate`` reports for a marl-isac checkpoint (time-averaged CRB (7a), SINR, ...).

The BenchMARL Task config (a mapping; every key optional):

``scenario``
    name in ``envs/`` or TOML path (default: the task's name, e.g. ``"paper"`` for ``UavIsacTask.PAPER``)
``beamformer``
    ``"exact" | "sdr" | "mrt" | "mrt_power" | "off"`` or ``None`` for the scenario's own
``overrides``
    scenario overrides in TOML terms, e.g. ``{"uav.power_dbm": 37.0}``
``bs_rho``
    the scripted BS's beam parameter rho in [0, 1] (default 1.0, the paper's sensing beam)
``learn_bs``
    ``True``: the BS is a second agent group ``"bs"`` that BenchMARL trains (useful with ``bs.beam = "param"``)
``horizon_terminal``
    ``True`` (default): the episode's last move is reported *terminated*, so no value is bootstrapped past q_F, as
    marl-isac's own Trainer does; ``False``: *truncated*, as the env itself reports it
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import gymnasium
import numpy as np
import torch
from benchmarl.environments.common import Task, TaskClass
from pettingzoo import ParallelEnv
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Composite
from torchrl.envs import EnvBase
from torchrl.envs.libs.pettingzoo import PettingZooWrapper
from torchrl.envs.utils import ExplorationType, set_exploration_type

from marl_isac.agents.policy import AgentContext, Policy
from marl_isac.agents.scripted import FixedBeam
from marl_isac.config import Scenario
from marl_isac.envs.uav_isac import UavIsacEnv
from marl_isac.errors import ActionError, ConfigError

__all__ = ["BS_AGENT", "BenchmarlPolicy", "UavIsacTask", "UavIsacTaskClass", "UavTeamEnv", "benchmarl_policies",
           "uav_isac_task"]

#: The BS agent's name in the parallel env.
BS_AGENT = "bs_0"
#: Keys of the task config and their defaults (``scenario`` defaults to the task's name).
CONFIG_DEFAULTS: dict[str, Any] = {"scenario": None, "beamformer": None, "overrides": None, "bs_rho": 1.0,
                                   "learn_bs": False, "horizon_terminal": True}


# ---------------------------------------------------------------------------------------------------- the env
class UavTeamEnv(ParallelEnv):
    """A PettingZoo ``ParallelEnv`` of the UAV agents of :class:`UavIsacEnv`; the BS follows ``bs_policy``.

    Observations, actions, rewards, infos, ``state()`` / ``state_space`` and episode ends are those of the wrapped
    env for the UAVs; each step the BS's action comes from ``bs_policy`` on its own observation. With
    ``bs_policy=None`` the BS stays an agent. With ``horizon_terminal`` the last move of an episode (the wrapped env
    truncates every agent there) is reported as a termination instead, the convention of marl-isac's Trainer (the
    fixed horizon is part of the task; nothing is bootstrapped past q_F).

    Args:
        env: the parallel env to wrap (owned: :meth:`close` closes it).
        bs_policy: the scripted BS (``act(obs, ctx, deterministic)``), or None to keep ``bs_0`` an agent.
        horizon_terminal: report the horizon as ``terminated`` (True) or, as the env does, ``truncated`` (False).
    """

    metadata = UavIsacEnv.metadata

    def __init__(self, env: UavIsacEnv, bs_policy: Policy | None, horizon_terminal: bool = False) -> None:
        self.env = env
        self.bs_policy = bs_policy
        self.horizon_terminal = horizon_terminal
        self.possible_agents = list(env.uav_agents) if bs_policy is not None else list(env.possible_agents)
        self.agents: list[str] = []
        self.state_space = env.state_space
        self.render_mode = env.render_mode
        self.n_slots = env.n_slots
        self._bs_obs: np.ndarray | None = None

    def observation_space(self, agent: str) -> gymnasium.spaces.Box:
        return self.env.observation_space(agent)

    def action_space(self, agent: str) -> gymnasium.spaces.Box:
        return self.env.action_space(agent)

    def state(self) -> np.ndarray:
        """The centralised state, (2K + T + C + 2,) float32 (:meth:`UavIsacEnv.state`)."""
        return self.env.state()

    def _keep(self, per_agent: Mapping[str, Any]) -> dict[str, Any]:
        return {a: per_agent[a] for a in self.possible_agents}

    def reset(self, seed: int | None = None, options: dict | None = None) -> tuple[dict, dict]:
        """Start an episode (``seed`` seeds the fading as in :meth:`UavIsacEnv.reset`)."""
        obs, infos = self.env.reset(seed=seed, options=options)
        self._bs_obs = obs[BS_AGENT]
        self.agents = list(self.possible_agents)
        return self._keep(obs), self._keep(infos)

    def step(self, actions: dict[str, np.ndarray]) -> tuple[dict, dict, dict, dict, dict]:
        """One slot; the BS's action is added when it is scripted (a BS action given then is refused)."""
        if self.bs_policy is not None:
            if BS_AGENT in actions:
                raise ActionError(f"actions[{BS_AGENT!r}]: the BS is scripted here (learn_bs = false); "
                                  f"give actions for {self.possible_agents} only")
            actions = {**actions, BS_AGENT: self.bs_policy.act(self._bs_obs, self.env.context(BS_AGENT), True)}
        obs, rewards, terms, truncs, infos = self.env.step(actions)
        self._bs_obs = obs[BS_AGENT]
        self.agents = [a for a in self.possible_agents if a in self.env.agents]
        terms, truncs = self._keep(terms), self._keep(truncs)
        if self.horizon_terminal:
            terms = {a: bool(terms[a] or truncs[a]) for a in terms}
            truncs = dict.fromkeys(truncs, False)
        return self._keep(obs), self._keep(rewards), terms, truncs, self._keep(infos)

    def render(self) -> np.ndarray | None:
        return self.env.render()

    def close(self) -> None:
        self.env.close()


# ---------------------------------------------------------------------------------------------------- config
def check_config(config: Mapping[str, Any] | None, default_scenario: str) -> dict[str, Any]:
    """The task config with defaults filled in; an unknown key or a bad value is one :class:`ConfigError`."""
    if config is not None and not isinstance(config, Mapping):
        raise ConfigError(f"task config = {config!r}: must be a mapping of the keys {sorted(CONFIG_DEFAULTS)}")
    config = dict(config or {})
    unknown = sorted(set(config) - set(CONFIG_DEFAULTS))
    if unknown:
        raise ConfigError(f"task config key {unknown[0]!r}: unknown; allowed keys are {sorted(CONFIG_DEFAULTS)}")
    out = {**CONFIG_DEFAULTS, **config}
    if out["scenario"] is None:
        out["scenario"] = default_scenario
    if not isinstance(out["scenario"], (str, Path, Scenario)):
        raise ConfigError(f"task config scenario = {out['scenario']!r}: must be a name in envs/, a TOML path or a "
                          f"Scenario")
    if out["overrides"] is not None and not isinstance(out["overrides"], Mapping):
        raise ConfigError(f"task config overrides = {out['overrides']!r}: must be a mapping of TOML keys to values")
    bf = out["beamformer"]
    if bf is not None:
        from marl_isac.beamforming.registry import beamformer_names

        if not isinstance(bf, str) or bf not in beamformer_names():
            raise ConfigError(f"task config beamformer = {bf!r}: must be one of {', '.join(beamformer_names())} "
                              f"or None (the scenario's own)")
    rho = out["bs_rho"]
    if isinstance(rho, bool) or not isinstance(rho, (int, float)) or not 0.0 <= float(rho) <= 1.0:
        raise ConfigError(f"task config bs_rho = {rho!r}: must be a number in [0, 1]")
    for key in ("learn_bs", "horizon_terminal"):
        if not isinstance(out[key], bool):
            raise ConfigError(f"task config {key} = {out[key]!r}: must be true or false")
    return out


def make_team_env(config: Mapping[str, Any]) -> UavTeamEnv:
    """The :class:`UavTeamEnv` of a checked task config (see :func:`check_config`)."""
    env = UavIsacEnv(config["scenario"], beamformer=config["beamformer"], overrides=config["overrides"])
    bs = None if config["learn_bs"] else FixedBeam(float(config["bs_rho"]))
    return UavTeamEnv(env, bs, horizon_terminal=config["horizon_terminal"])


def make_torchrl_env(config: Mapping[str, Any], seed: int | None, device: Any) -> PettingZooWrapper:
    """TorchRL's ``PettingZooWrapper`` of the team env with the centralised ``state`` (a module-level function, so
    BenchMARL's process-based collection can pickle ``functools.partial`` of it)."""
    return PettingZooWrapper(make_team_env(config), return_state=True, seed=seed, device=device)


# ---------------------------------------------------------------------------------------------------- the task
class UavIsacTaskClass(TaskClass):
    """BenchMARL's ``TaskClass`` of the UAV-ISAC env (module docstring: the config keys and what maps to what).

    The config is checked, and one env built, at construction: a bad scenario, override or beamformer fails here
    with one line, not inside BenchMARL's setup.
    """

    def __init__(self, name: str, config: Mapping[str, Any] | None) -> None:
        checked = check_config(config, default_scenario=name.lower())
        probe = make_team_env(checked)
        self._n_slots = int(probe.n_slots)
        self._scenario_name = probe.env.scenario.name
        probe.close()
        super().__init__(name=name, config=checked)

    def get_env_fun(self, num_envs: int, continuous_actions: bool, seed: int | None, device: Any
                    ) -> Callable[[], EnvBase]:
        """A factory of one (unbatched) TorchRL env; BenchMARL batches ``num_envs`` of them itself."""
        if not continuous_actions:
            raise ConfigError("continuous_actions = False: the UAV-ISAC task has continuous actions only "
                              "(velocity / V_max in [-1, 1]^2)")
        return functools.partial(make_torchrl_env, dict(self.config), seed, device)

    def supports_continuous_actions(self) -> bool:
        """True: velocity (and AN power, BS beam) actions are boxes."""
        return True

    def supports_discrete_actions(self) -> bool:
        return False

    def has_render(self, env: EnvBase) -> bool:
        """False: BenchMARL's video logging is not used (record episodes with marl-isac's Rerun recorder)."""
        return False

    def max_steps(self, env: EnvBase) -> int:
        """N_u - 1 = T_u / dt, the moves of one episode (60 for every shipped scenario)."""
        return self._n_slots

    def group_map(self, env: EnvBase) -> dict[str, list[str]]:
        """``{"uav": ["uav_0", ...]}`` (plus ``{"bs": ["bs_0"]}`` with ``learn_bs``)."""
        return env.group_map

    def _group_entries(self, env: EnvBase, key: str) -> Composite:
        spec = env.observation_spec.clone()
        for group in self.group_map(env):
            for entry in list(spec[group].keys()):
                if entry != key:
                    del spec[group][entry]
        if "state" in spec.keys():
            del spec["state"]
        return spec

    def observation_spec(self, env: EnvBase) -> Composite:
        """Per group ``observation``: (n_agents, obs_dim) float32."""
        return self._group_entries(env, "observation")

    def info_spec(self, env: EnvBase) -> Composite | None:
        """Per group ``info``: the env's numeric infos (``crb_time_avg``, ``sinr_db``, ``position_m``, ...)."""
        return self._group_entries(env, "info")

    def state_spec(self, env: EnvBase) -> Composite | None:
        """``state``: (2K + T + C + 2,) float32, the env's ``state()``."""
        return Composite({"state": env.observation_spec["state"].clone()})

    def action_spec(self, env: EnvBase) -> Composite:
        """Per group ``action``: (n_agents, action_dim) in the agents' boxes."""
        return env.full_action_spec

    def action_mask_spec(self, env: EnvBase) -> Composite | None:
        """None: every action is always available."""
        return None

    @staticmethod
    def env_name() -> str:
        return "marl_isac"

    @staticmethod
    def log_info(batch: TensorDictBase) -> dict[str, float]:
        """``crb_time_avg``: the mean time-averaged CRB (7a) of the episodes that ended in ``batch`` (rad^2)."""
        key = ("next", "uav", "info", "crb_time_avg")
        if key not in batch.keys(include_nested=True):
            return {}
        done = batch["next", "done"].squeeze(-1)
        if not done.any():
            return {}
        crb = batch[key][..., 0]  # a slot-wide value: the same for every UAV
        return {"crb_time_avg": float(crb[done].double().mean())}


class UavIsacTask(Task):
    """The shipped scenarios as BenchMARL tasks: ``UavIsacTask.PAPER.get_task()`` (default config) or
    ``UavIsacTask.TWO_UAV.get_task({"beamformer": "exact"})``."""

    PAPER = None
    TWO_UAV = None
    THREE_UAV = None
    TWO_UAV_TWO_TARGET = None

    @staticmethod
    def associated_class() -> type[UavIsacTaskClass]:
        return UavIsacTaskClass

    def get_from_yaml(self, path: str | None = None) -> UavIsacTaskClass:
        """The task with the default config (the scenario of the member's name), updated from the YAML file at
        ``path`` if given (BenchMARL's ``benchmarl/conf/task`` holds no file for this task)."""
        config: dict[str, Any] = {}
        if path is not None:
            import yaml
            from omegaconf import OmegaConf  # BenchMARL's own config library (through hydra-core)

            try:  # OmegaConf reads YAML safely (no Python tags); interpolations stay unresolved text
                loaded = OmegaConf.to_container(OmegaConf.load(path))
            except yaml.YAMLError as exc:
                raise ConfigError(f"task config file {path}: not valid YAML ({' '.join(str(exc).split())})") from None
            if not isinstance(loaded, dict):
                raise ConfigError(f"task config file {path}: must hold a mapping, got {type(loaded).__name__}")
            config = loaded
        return self.get_task(config)


def uav_isac_task(scenario: str | Path | Scenario = "paper", *, beamformer: str | None = None,
                  overrides: Mapping[str, Any] | None = None, bs_rho: float = 1.0, learn_bs: bool = False,
                  horizon_terminal: bool = True) -> UavIsacTaskClass:
    """A BenchMARL task of any scenario (a name in ``envs/``, a TOML path or a :class:`Scenario`), named after it;
    the keywords are the task config's keys (module docstring)."""
    name = scenario.name if isinstance(scenario, Scenario) else Path(scenario).stem
    return UavIsacTaskClass(name.upper(), {"scenario": scenario, "beamformer": beamformer, "overrides": overrides,
                                           "bs_rho": bs_rho, "learn_bs": learn_bs,
                                           "horizon_terminal": horizon_terminal})


# ---------------------------------------------------------------------------------------------------- policies
class BenchmarlPolicy:
    """One agent's view of a BenchMARL group actor, as a marl-isac :class:`~marl_isac.agents.policy.Policy`.

    ``act`` runs the actor on a group observation (n_agents, obs_dim) in which every row is this agent's
    observation and returns this agent's row. That is exact for decentralised actors (each agent's action depends on
    its own observation only), which is what BenchMARL's MASAC / MAPPO / IPPO / ISAC build with the MLP model,
    shared parameters or not; it is not for actors that mix the agents' inputs (a GNN or a centralised actor).

    Args:
        actor: the group's actor (``experiment.group_policies[group]``), reading ``(group, "observation")`` and
            writing ``(group, "action")``.
        group: the group's name.
        agents: the group's agents in BenchMARL's order (``experiment.group_map[group]``).
    """

    def __init__(self, actor: Callable[[TensorDictBase], TensorDictBase], group: str, agents: Sequence[str]) -> None:
        self.actor = actor
        self.group = group
        self.agents = list(agents)

    def act(self, obs: np.ndarray, ctx: AgentContext, deterministic: bool = True) -> np.ndarray:
        """The action of ``ctx.agent`` for observation ``obs`` (obs_dim,): float32 (action_dim,); ``deterministic``
        takes the distribution's deterministic action (as BenchMARL's evaluation does), else a sample."""
        if ctx.agent not in self.agents:
            raise ValueError(f"agent = {ctx.agent!r}: not in group {self.group!r} {self.agents}")
        n = len(self.agents)
        x = torch.as_tensor(np.asarray(obs, dtype=np.float32)).expand(n, -1)
        td = TensorDict({self.group: TensorDict({"observation": x}, batch_size=[n])}, batch_size=[])
        mode = ExplorationType.DETERMINISTIC if deterministic else ExplorationType.RANDOM
        with torch.no_grad(), set_exploration_type(mode):
            out = self.actor(td)
        return out[self.group, "action"][self.agents.index(ctx.agent)].numpy().astype(np.float32)


def benchmarl_policies(experiment: Any, env: UavIsacEnv, bs_rho: float = 1.0) -> dict[str, Policy]:
    """A policy for every agent of ``env`` from a trained BenchMARL ``experiment`` on a :class:`UavIsacTaskClass`:
    each agent of a trained group gets its group's actor (:class:`BenchmarlPolicy`); a BS not in any group holds
    ``FixedBeam(bs_rho)``. Pass the result to :func:`marl_isac.evaluate.evaluate`."""
    policies: dict[str, Policy] = {}
    for group, agents in experiment.group_map.items():
        actor = BenchmarlPolicy(experiment.group_policies[group], group, agents)
        policies.update(dict.fromkeys(agents, actor))
    if BS_AGENT not in policies:
        policies[BS_AGENT] = FixedBeam(bs_rho)
    missing = [a for a in env.possible_agents if a not in policies]
    if missing:
        raise ValueError(f"agents {missing} of the env have no group in the experiment ({dict(experiment.group_map)})")
    return policies
