"""Agent specifications (``agents/*.toml``): a learner (SAC, MASAC) or a scripted policy, validated on load."""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from marl_isac.agents.learner import Learner, ScriptedLearner
from marl_isac.agents.masac import MASAC, MASACSpec, load_masac_spec
from marl_isac.agents.sac import AgentConfig, load_sac_config, make_sac
from marl_isac.agents.scripted import FixedBeam, HoverAt, StraightLine
from marl_isac.config import read_toml
from marl_isac.errors import ConfigError
from marl_isac.presets import preset_dir, resolve_preset

#: Directory of the ready agent specs inside the package (the repository's ``agents/`` links to it).
AGENTS_DIR: Path = preset_dir("agents")

_SCRIPTED_KEYS: dict[str, dict[str, Any]] = {
    "straight_line": {"power_fraction": 1.0},
    "hover_at": {"point": None, "power_fraction": 1.0},
    "bs_fixed": {"rho": 1.0},
}
#: the scripted policy kinds (a :class:`ScriptedSpec` each)
SCRIPTED_KINDS: tuple[str, ...] = tuple(_SCRIPTED_KEYS)
#: the learning kinds (``sac``: :class:`~marl_isac.agents.sac.AgentConfig`, ``masac``:
#: :class:`~marl_isac.agents.masac.MASACSpec`)
LEARNING_KINDS: tuple[str, ...] = ("sac", "masac")
SPEC_KINDS: tuple[str, ...] = (*LEARNING_KINDS, *SCRIPTED_KINDS)


@dataclass(frozen=True)
class ScriptedSpec:
    """A scripted policy: ``kind`` (straight_line, hover_at, bs_fixed) and its parameters."""

    kind: str
    params: dict[str, Any] = field(default_factory=dict)

    def build(self) -> StraightLine | HoverAt | FixedBeam:
        """The policy object."""
        if self.kind == "straight_line":
            return StraightLine(**self.params)
        if self.kind == "hover_at":
            return HoverAt(**self.params)
        return FixedBeam(**self.params)


AgentSpec = AgentConfig | MASACSpec | ScriptedSpec
#: the spec classes (what ``--agent`` accepts besides a path or preset name)
SPEC_TYPES: tuple[type, ...] = (AgentConfig, MASACSpec, ScriptedSpec)


def resolve_spec_path(source: str | os.PathLike[str]) -> Path:
    """A spec path as given, or a ready spec by name (``"sac"`` -> the packaged ``agents/sac.toml``)."""
    return resolve_preset("agents", source)


def load_agent_spec(source: str | os.PathLike[str]) -> AgentSpec:
    """Load ``agents/NAME.toml``: ``kind = "sac"`` (see :func:`load_sac_config`), ``kind = "masac"`` (see
    :func:`~marl_isac.agents.masac.load_masac_spec`) or a scripted kind."""
    path = resolve_spec_path(source)
    data = read_toml(path)
    kind = data.get("kind", "sac")
    if kind not in SPEC_KINDS:
        raise ConfigError(f"{path}: kind = {kind!r}: must be one of {list(SPEC_KINDS)}")
    if kind == "sac":
        return load_sac_config(path)
    if kind == "masac":
        return load_masac_spec(path)
    allowed = _SCRIPTED_KEYS[kind]
    params = {k: v for k, v in data.items() if k != "kind"}
    unknown = sorted(set(params) - set(allowed))
    if unknown:
        raise ConfigError(f"{path}: unknown key(s) {unknown} for kind = {kind!r}; allowed keys are {sorted(allowed)}")
    for key, default in allowed.items():
        if default is None and key not in params:
            raise ConfigError(f"{path}: {key} is required for kind = {kind!r}")
    spec = ScriptedSpec(kind, params)
    try:
        spec.build()
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{path}: {exc}") from exc
    return spec


def _check_action(spec: AgentConfig | MASACSpec, group: str, agents: Sequence[str], act_dim: int) -> None:
    """The spec's ``action`` must fit the environment's action length (the BS's is its 1-D beam parameter)."""
    want = spec.action_dim if agents[0] != "bs_0" else 1
    if act_dim != want:
        raise ConfigError(
            f"--agent {group}: spec action = {spec.action!r} needs a {want}-D action, but the environment's "
            f"{agents[0]} has {act_dim} (velocity_power needs --beamformer mrt_power)")


def _sac_learner(spec: AgentSpec, group: str, agents: Sequence[str], obs_dim: int, act_dim: int, n_runs: int,
                 seed: int, state_dim: int) -> Learner:
    assert isinstance(spec, AgentConfig)
    _check_action(spec, group, agents, act_dim)
    return make_sac(obs_dim, act_dim, n_runs, spec.sac, seed=seed, n_agents=len(agents))


def _masac_learner(spec: AgentSpec, group: str, agents: Sequence[str], obs_dim: int, act_dim: int, n_runs: int,
                   seed: int, state_dim: int) -> MASAC:
    assert isinstance(spec, MASACSpec)
    _check_action(spec, group, agents, act_dim)
    if state_dim < 1:
        raise ConfigError(f"--agent {group}: kind = 'masac' needs the environment's centralised state "
                          f"(state_dim = {state_dim})")
    return MASAC(len(agents), obs_dim, act_dim, state_dim, n_runs, spec.sac, sharing=spec.sharing, seed=seed)


def _scripted_learner(spec: AgentSpec, group: str, agents: Sequence[str], obs_dim: int, act_dim: int, n_runs: int,
                      seed: int, state_dim: int) -> ScriptedLearner:
    assert isinstance(spec, ScriptedSpec)
    return ScriptedLearner([spec.build() for _ in agents], n_runs, obs_dim, act_dim)


#: spec kind -> factory ``(spec, group, agents, obs_dim, act_dim, n_runs, seed, state_dim) -> Learner``
LEARNER_FACTORIES: dict[str, Callable[..., Learner]] = {
    "sac": _sac_learner, "masac": _masac_learner, **dict.fromkeys(SCRIPTED_KINDS, _scripted_learner)}


def make_learner(spec: AgentSpec, *, group: str, agents: Sequence[str], obs_dim: int, act_dim: int, n_runs: int,
                 seed: int, state_dim: int = 0) -> Learner:
    """The :class:`~marl_isac.agents.learner.Learner` of group ``group`` (``agents`` share its policy, or with
    ``kind = "masac"`` and ``sharing = "independent"`` each have their own actor) over ``n_runs`` runs; ``obs_dim``
    and ``act_dim`` are one agent's observation and action lengths, ``state_dim`` the environment's centralised
    state length (needed by learners with ``uses_state``). ``seed`` seeds a learning kind's weights and random
    streams (run r from ``(seed, r)``).

    Raises:
        ConfigError: the spec's action does not fit the environment's action space (the message names the group).
    """
    return LEARNER_FACTORIES[spec.kind](spec, group, agents, obs_dim, act_dim, n_runs, seed, state_dim)
