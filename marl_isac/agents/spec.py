"""Agent specifications (``agents/*.toml``): a learner (SAC, MASAC) or a scripted policy, validated on load."""

from __future__ import annotations

import os
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from marl_isac.agents.custom import LearnerSpec, build_learner, check_learner_factory
from marl_isac.agents.learner import Learner, ScriptedLearner
from marl_isac.agents.masac import MASAC, MASACSpec
from marl_isac.agents.sac import AgentConfig, SACConfig, resolve_device
from marl_isac.agents.sac_backends import make_sac
from marl_isac.agents.scripted import BsOracle, FixedBeam, HoverAt, StraightLine
from marl_isac.config import MAX_COORD_M, Field, Scenario, Table, declared, read_toml, with_overrides
from marl_isac.errors import ConfigError, prefix_errors
from marl_isac.presets import resolve_preset

_KIND = Field("choice", "sac", choices=("sac", "masac", "straight_line", "hover_at", "bs_fixed", "bs_oracle",
                                        "learner"),
              why="the policy kind")
_POWER_FRACTION = Field("number", 1.0, lo=0.0, hi=1.0, why="fraction of P_um the UAV transmits")
#: the declared parameters of each scripted policy kind (a :class:`ScriptedSpec` each)
_SCRIPTED_FIELDS: dict[str, dict[str, Field]] = {
    "straight_line": {"kind": _KIND, "power_fraction": _POWER_FRACTION},
    "hover_at": {"kind": _KIND, "point": Field("vector", size=2, hi=MAX_COORD_M, unit="m", why="hover point (x, y)"),
                 "power_fraction": _POWER_FRACTION},
    "bs_fixed": {"kind": _KIND, "rho": Field("number", 1.0, lo=0.0, hi=1.0, why="the BS beam's sensing share rho")},
    "bs_oracle": {"kind": _KIND},
}
#: which agents each scripted policy kind can drive: a UAV ("uav", a velocity action) or the BS ("bs", its beam rho)
SCRIPTED_ROLES: dict[str, str] = {"straight_line": "uav", "hover_at": "uav", "bs_fixed": "bs", "bs_oracle": "bs"}
#: the BS beam rules a learning BS acts on (its action is rho for "param", the leak / split of
#: :mod:`marl_isac.bs_action` for "leak"); ``bs_beam`` of its agent file picks the one a new run is given
LEARNING_BS_BEAMS: tuple[str, ...] = ("leak", "param")
#: ``bs_beam`` of a learning agent file: the BS beam rule it acts on when it drives the BS
_BS_BEAM = Field("choice", None, choices=LEARNING_BS_BEAMS,
                 why="the BS beam rule this spec acts on as the BS; a new run's scenario gets it unless it has one "
                     "of these already")
#: the declarations of a SAC agent file by section (docs/limits.md renders them with ``limits_table``)
AGENT_FIELDS: dict[str, dict[str, Field]] = {
    "": {**declared(AgentConfig), "kind": _KIND, "bs_beam": _BS_BEAM,
         "sac": Field("table", {}, why="the SAC hyperparameters")},
    "sac": declared(SACConfig),
}
#: the scripted policy kinds (a :class:`ScriptedSpec` each)
SCRIPTED_KINDS: tuple[str, ...] = tuple(_SCRIPTED_FIELDS)
SPEC_KINDS: tuple[str, ...] = _KIND.choices


@dataclass(frozen=True)
class ScriptedSpec:
    """A scripted policy: ``kind`` (straight_line, hover_at, bs_fixed, bs_oracle) and its parameters (as given,
    checked)."""

    kind: str
    params: dict[str, Any] = field(default_factory=dict)

    def build(self) -> StraightLine | HoverAt | FixedBeam | BsOracle:
        """The policy object."""
        if self.kind == "straight_line":
            return StraightLine(**self.params)
        if self.kind == "hover_at":
            return HoverAt(**self.params)
        if self.kind == "bs_oracle":
            return BsOracle(**self.params)
        return FixedBeam(**self.params)


AgentSpec = AgentConfig | MASACSpec | ScriptedSpec | LearnerSpec
#: the spec classes (what ``--agent`` accepts besides a path or preset name)
SPEC_TYPES: tuple[type, ...] = (AgentConfig, MASACSpec, ScriptedSpec, LearnerSpec)


def resolve_spec_path(source: str | os.PathLike[str]) -> Path:
    """A spec path as given, or a ready spec by name (``"sac"`` -> the packaged ``agents/sac.toml``)."""
    return resolve_preset("agents", source)


def spec_from_mapping(data: Any, path: str = "") -> AgentSpec:
    """An agent spec from its data (a spec file's content, at ``path`` in messages), checked against the
    declarations: ``kind = "sac"`` (the default, :meth:`AgentConfig.from_mapping`), ``kind = "masac"``
    (:meth:`~marl_isac.agents.masac.MASACSpec.from_mapping`) or a scripted kind with its parameters (a required one
    has no default).

    Raises:
        ConfigError: one line naming the field, the value and what is allowed.
    """
    has_kind = isinstance(data, Mapping) and "kind" in data
    kind = _KIND.read(f"{path}.kind" if path else "kind", data["kind"]) if has_kind else "sac"
    if kind in ("sac", "masac"):
        if isinstance(data, Mapping) and "bs_beam" in data:  # read by bs_beam_of (the run's scenario), not the spec
            _BS_BEAM.read(f"{path}.bs_beam" if path else "bs_beam", data["bs_beam"])
            data = {k: v for k, v in data.items() if k != "bs_beam"}
        return (AgentConfig if kind == "sac" else MASACSpec).from_mapping(data, path)
    if kind == "learner":  # a researcher's own learner (marl_isac.agents.custom)
        return LearnerSpec.from_mapping(data, path)
    table = Table(data, path, _SCRIPTED_FIELDS[kind])
    values = table.values()  # every parameter checked (a missing required one fails here)
    spec = ScriptedSpec(kind, {k: v for k, v in values.items() if k in data and k != "kind"})
    try:
        spec.build()
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{path + ': ' if path else ''}{exc}") from None
    return spec


def load_agent_spec(source: str | os.PathLike[str]) -> AgentSpec:
    """Load ``agents/NAME.toml`` (see :func:`spec_from_mapping`); a bad file is one ConfigError naming it.

    Loading validates: the network factories a spec names are checked without importing a module that is not
    imported yet (:func:`~marl_isac.agents.sac_autograd.check_factories`); :func:`import_factories` imports them
    when a run starts.
    """
    path = resolve_spec_path(source)
    data = read_toml(path)
    with prefix_errors(f"{path}: "):
        spec = spec_from_mapping(data)
        _check_factories(spec, import_modules=False)
        return spec


def _check_factories(spec: AgentSpec, import_modules: bool) -> None:
    if isinstance(spec, LearnerSpec):
        check_learner_factory(spec, import_modules=import_modules)
    sac = getattr(spec, "sac", None)
    if sac is not None and (sac.actor, sac.critic) != ("mlp", "mlp"):  # a spec naming a factory
        from marl_isac.agents.sac_autograd import check_factories

        check_factories(sac, import_modules=import_modules)


def import_factories(source: str | os.PathLike[str] | AgentSpec) -> None:
    """Import and check the network factories an agent spec (a file, a preset name or a spec) names: what a run
    does when it starts (a sweep or study once, before any trial), so that a bad factory fails once, not in
    every trial. A spec file's errors name the file.

    Raises:
        ConfigError: as :func:`~marl_isac.agents.sac_autograd.resolve_factory`.
    """
    if isinstance(source, SPEC_TYPES):
        _check_factories(source, import_modules=True)
        return
    path = resolve_spec_path(source)
    with prefix_errors(f"{path}: "):
        _check_factories(load_agent_spec(path), import_modules=True)


def bs_beam_of(source: str | os.PathLike[str] | AgentSpec) -> str | None:
    """The BS beam rule a BS agent ``source`` (a spec path, a shipped name or a spec) needs a new run's scenario to have
    when the scenario's ``bs.beam`` does not suit it (:func:`bs_beam_error`): ``"oracle"`` for ``kind = "bs_oracle"``,
    a learning file's ``bs_beam``; None: nothing to set (a fixed beam works under every rule; a learning spec object
    or a file without ``bs_beam`` leaves the scenario as it is)."""
    if isinstance(source, ScriptedSpec):
        return "oracle" if source.kind == "bs_oracle" else None
    if not isinstance(source, (str, os.PathLike)):
        return None
    path = resolve_spec_path(source)
    spec = load_agent_spec(path)  # every field checked, bs_beam included
    if isinstance(spec, ScriptedSpec):
        return bs_beam_of(spec)
    data = read_toml(path)
    return data.get("bs_beam") if isinstance(data, Mapping) else None


def bs_scenario(scenario: Scenario, source: str | os.PathLike[str] | AgentSpec) -> Scenario:
    """``scenario`` with the BS beam rule the BS agent ``source`` needs (:func:`bs_beam_of`), where its own rule
    does not suit the agent (a learning BS keeps "param" or "leak", the oracle needs "oracle"); otherwise as it is."""
    want = bs_beam_of(source)
    have = scenario.bs.beam
    if want is None or have == want or (want in LEARNING_BS_BEAMS and have in LEARNING_BS_BEAMS):
        return scenario
    return with_overrides(scenario, {"bs.beam": want})


def bs_beam_error(spec: AgentSpec, learns: bool, group: str, beam: str) -> str | None:
    """Why the BS agent ``spec`` (of group ``group``; ``learns``: a learning kind) cannot act in a scenario with
    ``bs.beam = beam``, as one line naming what to set; None when it can."""
    if learns and beam not in LEARNING_BS_BEAMS:
        return (f"--agent {group}: a learning BS acts on its beam parameter rho (bs.beam = 'param') or on the leak / "
                f"split of its beam (bs.beam = 'leak'), the environment uses neither with bs.beam = {beam!r}: add "
                f"--set bs.beam=leak (what agents/sac_bs.toml sets in a new run) or --set bs.beam=param, or keep "
                f"bs=bs_fixed")
    if isinstance(spec, ScriptedSpec) and spec.kind == "bs_oracle" and beam != "oracle":
        return (f"--agent {group}: kind = 'bs_oracle' searches the BS beam inside every slot, which the environment "
                f"does with bs.beam = 'oracle' (the run has bs.beam = {beam!r}): add --set bs.beam=oracle")
    return None


def _check_action(spec: AgentConfig | MASACSpec, group: str, agents: Sequence[str], act_dim: int) -> None:
    """The spec's ``action`` must fit the environment's action length (the BS's is whatever its beam rule takes)."""
    want = spec.action_dim if agents[0] != "bs_0" else act_dim
    if act_dim != want:
        raise ConfigError(
            f"--agent {group}: spec action = {spec.action!r} needs a {want}-D action, but the environment's "
            f"{agents[0]} has {act_dim} (velocity_power needs --beamformer mrt_power)")


def _device(spec: AgentConfig | MASACSpec, group: str, device: str | None) -> Any:
    """The torch device of a learning group: ``device`` (``train --device``) if given, else its spec's
    ``[sac] device``."""
    if device is not None:
        return resolve_device(device, "device")
    return resolve_device(spec.sac.device, f"--agent {group}: sac.device")


def _sac_learner(spec: AgentSpec, group: str, agents: Sequence[str], obs_dim: int, act_dim: int, n_runs: int,
                 seed: int, state_dim: int, device: str | None) -> Learner:
    assert isinstance(spec, AgentConfig)
    _check_action(spec, group, agents, act_dim)
    return make_sac(obs_dim, act_dim, n_runs, spec.sac, seed=seed, n_agents=len(agents),
                    device=_device(spec, group, device))


def _masac_learner(spec: AgentSpec, group: str, agents: Sequence[str], obs_dim: int, act_dim: int, n_runs: int,
                   seed: int, state_dim: int, device: str | None) -> MASAC:
    assert isinstance(spec, MASACSpec)
    _check_action(spec, group, agents, act_dim)
    if state_dim < 1:
        raise ConfigError(f"--agent {group}: kind = 'masac' needs the environment's centralised state "
                          f"(state_dim = {state_dim})")
    return MASAC(len(agents), obs_dim, act_dim, state_dim, n_runs, spec.sac, sharing=spec.sharing, seed=seed,
                 device=_device(spec, group, device))


def _scripted_learner(spec: AgentSpec, group: str, agents: Sequence[str], obs_dim: int, act_dim: int, n_runs: int,
                      seed: int, state_dim: int, device: str | None) -> ScriptedLearner:
    assert isinstance(spec, ScriptedSpec)
    role, needed = SCRIPTED_ROLES[spec.kind], "bs" if agents[0] == "bs_0" else "uav"
    if role != needed:
        kinds = sorted(k for k, r in SCRIPTED_ROLES.items() if r == needed)
        raise ConfigError(f"--agent {group}: kind = {spec.kind!r} is a {role.upper()} policy, but {agents[0]} is "
                          f"{'the BS' if needed == 'bs' else 'a UAV'}: use one of {kinds} (or a learning kind)")
    return ScriptedLearner([spec.build() for _ in agents], n_runs, obs_dim, act_dim)


#: spec kind -> factory ``(spec, group, agents, obs_dim, act_dim, n_runs, seed, state_dim, device) -> Learner``
LEARNER_FACTORIES: dict[str, Callable[..., Learner]] = {
    "sac": _sac_learner, "masac": _masac_learner, **dict.fromkeys(SCRIPTED_KINDS, _scripted_learner),
    "learner": build_learner}


def make_learner(spec: AgentSpec, *, group: str, agents: Sequence[str], obs_dim: int, act_dim: int, n_runs: int,
                 seed: int, state_dim: int = 0, device: str | None = None) -> Learner:
    """The :class:`~marl_isac.agents.learner.Learner` of group ``group`` (``agents`` share its policy, or with
    ``kind = "masac"`` and ``sharing = "independent"`` each have their own actor) over ``n_runs`` runs; ``obs_dim``
    and ``act_dim`` are one agent's observation and action lengths, ``state_dim`` the environment's centralised
    state length (needed by learners with ``uses_state``). ``seed`` seeds a learning kind's weights and random
    streams (run r from ``(seed, r)``). ``device`` (``"cpu"``, ``"cuda"``, ``"auto"``; ``train --device``) places a
    learning kind's tensors, replacing its spec's ``[sac] device`` (None: the spec's).

    Raises:
        ConfigError: the spec's action does not fit the environment's action space (the message names the group),
            or the device is ``"cuda"`` on a machine without a GPU.
    """
    return LEARNER_FACTORIES[spec.kind](spec, group, agents, obs_dim, act_dim, n_runs, seed, state_dim, device)
