"""The multi-agent training loop (Algorithm 2): one learner per agent group (SAC, or a scripted policy that does not
learn), R independent runs (seeds or sweep points) trained in lockstep as one batched model.

The R runs are stepped through vector environments: one :class:`~marl_isac.envs.vector.VectorUavIsacEnv` per
distinct (scenario, beamformer) among them (usually one, with B = R), run r being copy ``i`` of vector env ``j``
(:attr:`Trainer.slots`); episode e of run r is reset with ``episode_seed(seed, r, e)``, so every run sees exactly
what a single environment reset with that seed shows. The trainer talks to its learners only through the
:class:`~marl_isac.agents.learner.Learner` protocol (built by :func:`~marl_isac.agents.spec.make_learner` from the
group's spec): act, warm-up actions, a replay buffer, an update schedule, update, state_dict / load_state_dict,
and its declared needs: a learner with ``uses_state`` (MASAC's centralised critics) gets the centralised state
``env.state()`` of every run (R, state_dim) before and after each step in its buffer, with the group's joint action.

A run directory ``runs/NAME`` holds ``run.json`` (what the run is: its identity, see below), ``checkpoint.pt``
(learners, optimisers, replay buffers, RNG states, the metric rows and the identity again; tensors plus JSON,
written atomically and read without running any code, see :mod:`marl_isac.checkpoint`), ``metrics.csv`` (one
row per episode and run, rewritten after each checkpoint) and ``.lock``. ``--resume`` continues exactly where
training stopped.

The *identity* of a run is every input that decides its numbers: the full resolved scenario of every run (as
data, with a SHA-256 of it), the beamformer of every run, which agent follows which spec and every spec as data,
the seed and the number of runs (plus, for information, the library version and the spec sources as given). A
checkpoint whose identity differs from its directory's ``run.json``, or from what ``train --resume`` is told
explicitly, is refused with an error naming the first field that differs.

Every process that writes a run directory holds an exclusive ``fcntl.flock`` on ``RUN/.lock`` (:class:`RunLock`,
a :class:`~marl_isac.locks.DirectoryLock`: a ``.lock`` that is a symbolic or hard link is refused, never written
through) for as long as its :class:`Trainer` lives; the OS drops it when the process dies, even by SIGKILL. Taking
the lock also checks that the directory is writable and removes the temporary files of saves that a killed writer
left behind. See ``docs/checkpoints.md``.
"""

from __future__ import annotations

import contextlib
import copy
import csv
import hashlib
import json
import math
import os
import signal
import tempfile
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from marl_isac import __version__
from marl_isac import checkpoint as ckpt
from marl_isac.agents import spec as agent_specs
from marl_isac.agents.custom import LearnerSpec
from marl_isac.agents.learner import FrozenLearner, Learner, RewardNorm, ScriptedLearner, declared_option
from marl_isac.agents.masac import JointReplayBuffer, MASACSpec
from marl_isac.agents.policy import AgentContext
from marl_isac.agents.replay import NStepTransition, NStepWindow, ReplayBuffer
from marl_isac.agents.sac import resolve_device
from marl_isac.agents.spec import SPEC_TYPES, AgentSpec, ScriptedSpec, load_agent_spec, make_learner, spec_from_mapping
from marl_isac.checkpoint import CheckpointError
from marl_isac.config import Scenario, key_value_pairs, scenario_from_dict, scenario_to_dict, with_overrides
from marl_isac.envs.uav_isac import UavIsacEnv
from marl_isac.envs.vector import VectorUavIsacEnv
from marl_isac.errors import ConfigError, prefix_errors
from marl_isac.locks import DirectoryLock

METRIC_FIELDS = ("episode", "run", "reward", "crb_time_avg", "alpha", "critic_loss", "actor_loss", "alpha_loss",
                 "eval_crb_time_avg", "env_steps", "wall_s")
EVAL_SEED_BASE = 1_000_000
CHECKPOINT = "checkpoint.pt"
RUN_JSON = "run.json"
METRICS = "metrics.csv"
#: The files that make a directory a run: ``train`` refuses to start in a directory holding any of them unless
#: told ``--resume`` (continue) or ``--force`` (delete them, start afresh).
RUN_FILES = (CHECKPOINT, METRICS, RUN_JSON)
_PROBE = "write-probe"
_LEGACY_TEMP = ("metrics.csv.tmp",)
_RUN_FORMAT = "marl-isac-run"
_TRAINER_OPTS = ("eval_every", "eval_episodes", "checkpoint_every")
_COUNTERS = ("episode", "run", "env_steps")  # the metric fields that are integers


class RunDirError(ValueError):
    """A run directory is locked by another process, already holds a run, holds none, or cannot be written.

    The message is one line naming the directory (or file) and what to do.
    """


def episode_seed(seed: int, run: int, episode: int) -> int:
    """The environment seed of a training episode: a hash of (seed, run, episode)."""
    return int(np.random.SeedSequence([seed, run, episode]).generate_state(1)[0])


@dataclass
class Group:
    """Agents that share one learner over R runs, its replay buffer (None when it does not learn), and the agents
    it acts for."""

    name: str
    agents: list[str]
    spec: AgentSpec
    learner: Learner
    buffer: ReplayBuffer | JointReplayBuffer | None
    low: np.ndarray
    high: np.ndarray
    #: the affine map of its stored rewards, fixed before its first update when the learner ``normalizes_rewards``
    reward_norm: RewardNorm | None = None
    #: whether the learner sees the time left appended to each agent's observation (:func:`time_column`)
    time_input: bool = False

    def observations(self, obs: Mapping[str, np.ndarray], steps_left: int, n_slots: int) -> np.ndarray:
        """The group's agents' observations ``(R, n, obs_dim)`` as its learner sees them: the env's, with the time
        left ``steps_left / n_slots`` appended when :attr:`time_input`."""
        o = np.stack([obs[a] for a in self.agents], axis=1).astype(np.float32)
        if not self.time_input:
            return o
        t = np.full((*o.shape[:2], 1), steps_left / n_slots, dtype=np.float32)
        return np.concatenate([o, t], axis=-1)

    def to_env(self, a: np.ndarray) -> np.ndarray:
        """The learner's actions ``(..., act_dim)`` in the agent's Box: as they are when the learner acts in the Box
        (``box_actions``), else mapped affinely from [-1, 1]."""
        if self.learner.box_actions:
            return np.asarray(a, dtype=np.float32)
        return (self.low + (a + 1.0) * 0.5 * (self.high - self.low)).astype(np.float32)


def time_column(spec: AgentSpec, env: UavIsacEnv, agents: Sequence[str]) -> bool:
    """Whether the learner of a group sees the time left appended to its observations: a learning spec with
    ``[sac] time_input`` for a group of UAVs whose observation lacks it (``observation.time_left`` off, as for the
    paper's single UAV; the BS observes it always). A fixed-horizon task's values and best actions depend on the
    time left (Pardo et al., "Time Limits in Reinforcement Learning", 2018)."""
    sac = getattr(spec, "sac", None)
    return bool(sac is not None and sac.time_input and "bs_0" not in agents
                and not env.vector.obs_parts["time_left"])


def vector_slots(envs: Sequence[UavIsacEnv]) -> tuple[list[VectorUavIsacEnv], list[list[int]]]:
    """One vector environment per distinct (scenario, beamformer) among the runs' environments, and for each the runs
    its copies hold (copy i of vector env j is run ``runs[j][i]``), in order of first appearance.

    Two runs share a vector env when their scenarios are equal and their beamformers have the same class and name;
    the vector env gets a copy of the first such run's beamformer (a stateful one is copied again per copy and
    reseeded by every reset, see :mod:`marl_isac.envs.vector`).
    """
    keys: list[tuple[Any, ...]] = []
    runs: list[list[int]] = []
    for r, env in enumerate(envs):
        bf = env.beamformer
        name = getattr(bf, "name", None)
        key = (env.scenario, type(bf), name if isinstance(name, str) else id(bf))
        if key in keys:
            runs[keys.index(key)].append(r)
        else:
            keys.append(key)
            runs.append([r])
    vectors = [VectorUavIsacEnv(envs[m[0]].scenario, len(m), beamformer=copy.deepcopy(envs[m[0]].beamformer))
               for m in runs]
    return vectors, runs


def parse_agent_args(items: Sequence[str]) -> dict[str, str]:
    """``["uav=agents/sac.toml", "bs=agents/bs_fixed.toml"]`` -> {"uav": path, "bs": path}; a group given twice is
    a ConfigError (which one was meant?)."""
    out: dict[str, str] = {}
    for group, spec in key_value_pairs(items, "--agent", "GROUP=SPEC, e.g. uav=agents/sac.toml"):
        if group in out:
            raise ConfigError(f"--agent {group}={spec}: {group} was given already ({group}={out[group]}); give "
                              "each group once")
        out[group] = spec
    return out


def assign_specs(env: UavIsacEnv, agent_args: Mapping[str, str | AgentSpec]
                 ) -> dict[str, tuple[str, str | AgentSpec]]:
    """For every agent, the (group name, spec path or spec) it follows. ``uav`` covers all UAVs (shared
    parameters), ``uav_k`` one UAV, ``bs``/``bs_0`` the BS. Defaults: UAVs fly straight, the BS holds its fixed
    beam."""
    known = set(env.possible_agents) | {"uav", "bs"}
    unknown = sorted(set(agent_args) - known)
    if unknown:
        raise ConfigError(f"--agent {unknown[0]}=...: unknown agent group; use one of {sorted(known)}")
    out: dict[str, tuple[str, str | AgentSpec]] = {
        a: (a, agent_args[a]) if a in agent_args else ("uav", agent_args.get("uav", "straight_line"))
        for a in env.uav_agents}
    out["bs_0"] = ("bs", agent_args.get("bs_0", agent_args.get("bs", "bs_fixed")))
    return out


def _load_spec(source: str | os.PathLike[str] | AgentSpec) -> AgentSpec:
    return source if isinstance(source, SPEC_TYPES) else load_agent_spec(source)


def spec_to_dict(spec: AgentSpec) -> dict[str, Any]:
    """An agent spec as data (the TOML file's content, resolved: every SAC field present)."""
    if isinstance(spec, ScriptedSpec):
        return {"kind": spec.kind, **json.loads(json.dumps(spec.params))}
    if isinstance(spec, (MASACSpec, LearnerSpec)):
        return spec.to_dict()
    return {"kind": spec.kind, "action": spec.action, "sac": spec.sac.to_dict()}


def scenario_sha256(scenario: Scenario | Mapping[str, Any]) -> str:
    """SHA-256 of a scenario's data (:func:`~marl_isac.config.scenario_to_dict`, canonical JSON)."""
    d = scenario_to_dict(scenario) if isinstance(scenario, Scenario) else scenario
    text = json.dumps(d, sort_keys=True, separators=(",", ":"), allow_nan=False)
    return hashlib.sha256(text.encode()).hexdigest()


def _leaves(x: Any, prefix: str = "") -> Iterator[tuple[str, Any]]:
    """(dotted key, value) of every leaf of nested mappings and lists of mappings (lists of scalars are leaves)."""
    if isinstance(x, Mapping):
        for k, v in x.items():
            yield from _leaves(v, f"{prefix}.{k}" if prefix else str(k))
    elif isinstance(x, list) and any(isinstance(v, (Mapping, list)) for v in x):
        for i, v in enumerate(x):
            yield from _leaves(v, f"{prefix}.{i}" if prefix else str(i))
    else:
        yield prefix, x


def first_difference(ours: Any, theirs: Any, ours_name: str = "in the run", theirs_name: str = "given") -> str | None:
    """``"KEY = A in the run, B given"`` for the first leaf where two nested structures differ, or None."""
    a, b = dict(_leaves(ours)), dict(_leaves(theirs))
    for key in [*a, *(k for k in b if k not in a)]:
        va, vb = a.get(key, "(absent)"), b.get(key, "(absent)")
        if va != vb:
            return f"{key or 'value'} = {va!r} {ours_name}, {vb!r} {theirs_name}"
    return None


# ----------------------------------------------------------------------------------------------- identity
@dataclass(frozen=True)
class RunIdentity:
    """What a run is (see the module docstring): enough to rebuild its :class:`Trainer` and to tell it apart.

    Attributes:
        scenarios: the resolved scenario of every run, ``(R,)``.
        beamformers: the beamformer name of every run, ``(R,)``.
        agents: agent name -> the group whose policy it follows.
        specs: group -> its agent spec.
        seed: the user seed.
        sources: the ``--agent`` arguments as given (information only: the specs are what counts).
        version: the marl-isac version that wrote it (information only).
    """

    scenarios: tuple[Scenario, ...]
    beamformers: tuple[str, ...]
    agents: dict[str, str]
    specs: dict[str, AgentSpec]
    seed: int
    sources: dict[str, str] = field(default_factory=dict)
    version: str = __version__

    @property
    def runs(self) -> int:
        """The number of runs R."""
        return len(self.scenarios)

    def comparable(self) -> dict[str, Any]:
        """The fields that must agree between two descriptions of one run, as data."""
        return {"scenarios": [scenario_to_dict(s) for s in self.scenarios], "runs": self.runs,
                "beamformers": list(self.beamformers), "seed": self.seed, "agents": dict(self.agents),
                "specs": {g: spec_to_dict(s) for g, s in self.specs.items()}}

    def describe(self) -> str:
        """One line: the scenarios (name and SHA-256 prefix), beamformers, seed and runs."""
        names = sorted({f"{s.name!r} (sha256 {scenario_sha256(s)[:12]})" for s in self.scenarios})
        return (f"scenario {', '.join(names)}, beamformer {', '.join(sorted(set(self.beamformers)))}, "
                f"seed {self.seed}, {self.runs} run(s)")

    def to_dict(self) -> dict[str, Any]:
        """As JSON-able data (with each scenario's SHA-256 and the library version)."""
        scen = [scenario_to_dict(s) for s in self.scenarios]
        return {"library": "marl-isac", "version": self.version, "seed": self.seed, "runs": self.runs,
                "scenarios": scen, "scenario_sha256": [scenario_sha256(d) for d in scen],
                "beamformers": list(self.beamformers), "agents": dict(self.agents),
                "specs": {g: spec_to_dict(s) for g, s in self.specs.items()}, "sources": dict(self.sources)}

    @classmethod
    def from_dict(cls, data: Any, where: str) -> RunIdentity:
        """Inverse of :meth:`to_dict`, validated; each scenario's stored SHA-256 must match its data.

        Raises:
            ValueError: a missing or malformed field, an invalid scenario or spec, or a hash that does not match.
        """
        w = f"{where}: identity"
        runs = ckpt.get(data, "runs", int, w)
        seed = ckpt.get(data, "seed", int, w)
        version = ckpt.get(data, "version", str, w)
        scen = ckpt.get_list(data, "scenarios", runs, w)
        hashes = ckpt.get_list(data, "scenario_sha256", runs, w)
        beamformers = ckpt.get_list(data, "beamformers", runs, w)
        scenarios = []
        for r, (d, h) in enumerate(zip(scen, hashes, strict=True)):
            if not isinstance(d, dict):
                raise ValueError(f"{w}.scenarios.{r}: expected a scenario table")
            try:
                digest = scenario_sha256(d)
            except (TypeError, ValueError):
                raise ValueError(f"{w}.scenarios.{r}: not JSON data") from None
            if digest != h:
                raise ValueError(f"{w}.scenarios.{r}: its data does not match its scenario_sha256 {str(h)[:12]}... "
                                 f"(edited or corrupt)")
            with prefix_errors(f"{w}.scenarios.{r}: ", ValueError):
                scenarios.append(scenario_from_dict(d))
        if not all(isinstance(b, str) for b in beamformers):
            raise ValueError(f"{w}.beamformers: expected {runs} beamformer names")
        agents = ckpt.get(data, "agents", dict, w)
        specs_data = ckpt.get(data, "specs", dict, w)
        if not all(isinstance(g, str) and g in specs_data for g in agents.values()):
            raise ValueError(f"{w}.agents: every agent must follow a group of 'specs' {sorted(specs_data)}")
        specs = {g: spec_from_mapping(d, f"{w}.specs.{g}") for g, d in specs_data.items()}
        sources = ckpt.get(data, "sources", dict, w)
        return cls(tuple(scenarios), tuple(beamformers), dict(agents), specs, seed,
                   {str(k): str(v) for k, v in sources.items()}, version)

    def difference(self, other: RunIdentity, ours: str, theirs: str) -> str | None:
        """The first field where two identities differ (see :func:`first_difference`), or None."""
        return first_difference(self.comparable(), other.comparable(), ours, theirs)


@dataclass(frozen=True)
class ExpectedRun:
    """What ``train --resume`` was told explicitly; every given field must agree with the run's identity.

    Attributes:
        scenario: ``--env`` (with ``--set`` applied): every run's scenario must equal it.
        overrides: ``--set`` without ``--env``: applying them to every run's scenario must change nothing.
        beamformer: ``--beamformer``.
        seed: ``--seed``.
        runs: ``--runs``.
        agent_args: ``--agent`` (group -> spec path): every agent must follow an equal spec in the same grouping.
    """

    scenario: Scenario | None = None
    overrides: Mapping[str, Any] | None = None
    beamformer: str | None = None
    seed: int | None = None
    runs: int | None = None
    agent_args: Mapping[str, str] | None = None


def _check_expected(identity: RunIdentity, expect: ExpectedRun, out: Path) -> None:
    """Refuse (ConfigError naming the flag and the first difference) what conflicts with the run's identity."""
    hint = f"drop the flag to resume {out}, or train into a new --out"
    if expect.runs is not None and expect.runs != identity.runs:
        raise ConfigError(f"--runs {expect.runs}: the run in {out} has {identity.runs} run(s); {hint}")
    if expect.seed is not None and expect.seed != identity.seed:
        raise ConfigError(f"--seed {expect.seed}: the run in {out} was trained with seed {identity.seed}; {hint}")
    if expect.beamformer is not None:
        for r, bf in enumerate(identity.beamformers):
            if bf != expect.beamformer:
                raise ConfigError(f"--beamformer {expect.beamformer}: run {r} in {out} was trained with {bf!r}; "
                                  f"{hint}")
    if expect.scenario is None and not expect.overrides:
        return
    flag = "--env/--set" if expect.scenario is not None else "--set"
    for r, s in enumerate(identity.scenarios):
        given = expect.scenario if expect.scenario is not None else with_overrides(s, expect.overrides)
        diff = first_difference(scenario_to_dict(s), scenario_to_dict(given))
        if diff is not None:
            raise ConfigError(
                f"{flag}: run {r} in {out} was trained on scenario {s.name!r} (sha256 {scenario_sha256(s)[:12]}), "
                f"the given scenario is {given.name!r} ({scenario_sha256(given)[:12]}): {diff}; {hint}")


def _check_agents(trainer: Trainer, agent_args: Mapping[str, str], out: Path) -> None:
    """Refuse ``--agent`` arguments that give any agent another spec or grouping than the run's."""
    given = assign_specs(trainer.envs[0], agent_args)
    loaded: dict[str, AgentSpec] = {}
    for agent, (group, source) in given.items():
        if group not in loaded:  # the agents of one group share its spec: read it once
            loaded[group] = _load_spec(source)
        spec = loaded[group]
        ours_group = trainer.assignment[agent][0]
        if group != ours_group:
            raise ConfigError(f"--agent: {agent} follows group {ours_group!r} in the run in {out}, {group!r} as "
                              f"given; drop --agent to resume, or train into a new --out")
        diff = first_difference(spec_to_dict(trainer.specs[ours_group]), spec_to_dict(spec))
        if diff is not None:
            raise ConfigError(f"--agent: the spec of {group!r} differs from the run's in {out}: {diff}; drop "
                              f"--agent to resume, or train into a new --out")


# ----------------------------------------------------------------------------------------------- run-directory lock
class RunLock(DirectoryLock):
    """The lock of a run directory: a :class:`~marl_isac.locks.DirectoryLock` on ``RUN/.lock`` (an exclusive
    ``flock``, the file holding the owner's pid; a ``.lock`` that is a symbolic or hard link is refused), taken with
    the checks a writer of the run needs (the directory is writable) and the clean-up only a lock holder may do
    (temporary files of interrupted saves). Use :meth:`acquire`.
    """

    def __init__(self, directory: Path, fd: int) -> None:
        super().__init__(directory, fd)
        #: Temporary files of interrupted saves removed when the lock was taken.
        self.removed: list[Path] = []

    @classmethod
    def acquire(cls, directory: str | os.PathLike[str], user: str = "training", hint: str = "pick another --out",
                error: type[ValueError] = RunDirError) -> RunLock:
        """Create ``directory`` if needed, lock it, check that it is writable, remove stale temporary files.

        Raises:
            RunDirError: the directory cannot be created or written, its lock file is a link, or another process
                (or another open Trainer of this process) holds its lock. One line naming the directory.
        """
        lock = super().acquire(directory, user, hint, error)
        assert isinstance(lock, RunLock)
        d = lock.directory
        try:
            probe_fd, probe = tempfile.mkstemp(prefix=f".{_PROBE}.", suffix=".tmp", dir=d)
            os.close(probe_fd)
            os.unlink(probe)
        except OSError as exc:
            lock.release()
            raise error(f"{d}: not writable ({exc.strerror or exc}); a run directory must hold its "
                        f"checkpoint") from None
        lock.removed = ckpt.remove_stale_temp_files(d, (*RUN_FILES, _PROBE))
        for name in _LEGACY_TEMP:
            if (d / name).exists():
                (d / name).unlink()
                lock.removed.append(d / name)
        return lock


# ----------------------------------------------------------------------------------------------- trainer
class Trainer:
    """Trains every learning group of R runs in lockstep; see the module docstring.

    ``envs`` describe the runs, one each (its scenario and beamformer; e.g. :func:`make_envs`); they stay available
    as :attr:`envs` (for rollouts and the run's identity) but are not stepped: the runs are stepped as the copies of
    :attr:`vectors` (:func:`vector_slots`), run r being copy ``slots[r][1]`` of ``vectors[slots[r][0]]``. Each group
    of agents is acted for by a :class:`~marl_isac.agents.learner.Learner`: :attr:`groups` are the ones that learn
    (with their replay buffers, stored in checkpoints), :attr:`actors` all of them in spec order.

    With ``out_dir``, checkpoints go there, under the directory's lock (taken at the first save if
    :func:`start_run` / :func:`open_run` did not already); :meth:`close` (or leaving a ``with`` block) releases it.
    ``agent_args`` maps groups to spec paths, names or :data:`~marl_isac.agents.spec.AgentSpec` objects.

    ``frozen`` maps groups to learners trained before (e.g. ``other.groups[i].learner`` of a finished trainer with
    the same runs and spaces): each such group flies its learner's deterministic policy, run r by run r's actor,
    and neither explores nor learns (:class:`~marl_isac.agents.learner.FrozenLearner`), while the other groups learn
    beside it: a BS trained beside UAV policies trained before it. A trainer with frozen groups keeps no run
    directory (``out_dir`` must be None: a run's identity cannot hold weights it does not own).
    """

    def __init__(
        self,
        envs: Sequence[UavIsacEnv],
        agent_args: Mapping[str, str | AgentSpec],
        seed: int = 0,
        out_dir: str | Path | None = None,
        eval_every: int = 50,
        eval_episodes: int = 3,
        checkpoint_every: int = 25,
        threads: int | None = None,
        device: str | None = None,
        frozen: Mapping[str, Learner] | None = None,
    ) -> None:
        if not envs:
            raise ValueError("Trainer needs at least one environment (one per run)")
        frozen = dict(frozen or {})
        if frozen and out_dir is not None:
            raise ConfigError("frozen groups: a trainer with frozen groups keeps no run directory (out_dir must be "
                              "None: the run's identity cannot hold the frozen groups' weights)")
        for name, value, lo in (("seed", seed, 0), ("eval_every", eval_every, 0), ("eval_episodes", eval_episodes, 1),
                                ("checkpoint_every", checkpoint_every, 0)):
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < lo:
                raise ConfigError(f"{name} = {value!r}: must be an integer >= {lo}")
        self.envs = list(envs)
        self.n_runs = len(self.envs)
        self.seed = int(seed)
        self.out_dir = Path(out_dir) if out_dir is not None else None
        self.eval_every = int(eval_every)
        self.eval_episodes = int(eval_episodes)
        self.checkpoint_every = int(checkpoint_every)
        self.agent_args = dict(agent_args)
        #: the ``--agent`` arguments as given (information stored with the identity)
        self.agent_sources = {k: v if isinstance(v, str) else (str(v) if isinstance(v, os.PathLike) else "inline")
                              for k, v in agent_args.items()}
        if threads is not None:
            if isinstance(threads, bool) or not isinstance(threads, int) or threads < 1:
                raise ConfigError(f"threads = {threads!r}: must be an integer >= 1")
            torch.set_num_threads(threads)
        if device is not None:
            resolve_device(device, "device")  # one error line before anything is built
        #: ``train --device``: where every learning group's tensors live (None: each spec's ``[sac] device``)
        self.device = device
        env0 = self.envs[0]
        for e in self.envs[1:]:
            if e.n_slots != env0.n_slots:
                raise ValueError(f"all runs of one Trainer need the same horizon: {e.n_slots} vs {env0.n_slots} slots")
            if e.possible_agents != env0.possible_agents or any(
                e.observation_space(a).shape != env0.observation_space(a).shape
                or e.action_space(a).shape != env0.action_space(a).shape for a in e.possible_agents
            ):
                raise ValueError("all runs of one Trainer need the same agents and space shapes")
        self.assignment = assign_specs(env0, agent_args)
        self.specs: dict[str, AgentSpec] = {}
        for group, source in self.assignment.values():
            if group not in self.specs:
                self.specs[group] = _load_spec(source)
        #: the vector envs the runs are stepped through, and the runs of each one's copies (see :func:`vector_slots`)
        self.vectors, self.vector_runs = vector_slots(self.envs)
        slot_of = {r: (j, i) for j, runs in enumerate(self.vector_runs) for i, r in enumerate(runs)}
        #: run r -> (vector env index, copy index)
        self.slots: list[tuple[int, int]] = [slot_of[r] for r in range(self.n_runs)]
        self._one_vector = self.vector_runs == [list(range(self.n_runs))]
        #: every group in spec order (learning or scripted); ``groups`` are the ones that learn
        self.actors: list[Group] = []
        if any(g not in self.specs for g in frozen):
            raise ConfigError(f"frozen = {next(g for g in frozen if g not in self.specs)!r}: not a group of this "
                              f"run (its groups: {', '.join(self.specs)})")
        #: the groups that fly a learner trained before (``frozen``)
        self.frozen: tuple[str, ...] = tuple(g for g in self.specs if g in frozen)
        for gi, (group, spec) in enumerate(self.specs.items()):
            members = [a for a, (g, _) in self.assignment.items() if g == group]
            space, obs_space = env0.action_space(members[0]), env0.observation_space(members[0])
            timed = time_column(spec, env0, members)
            obs_dim = obs_space.shape[0] + int(timed)
            if group in frozen:
                learner: Learner = FrozenLearner(frozen[group])
                want, got = (self.n_runs, obs_dim, space.shape[0]), (learner.n_runs, learner.obs_dim, learner.act_dim)
                if got != want:
                    raise ConfigError(f"frozen[{group!r}]: a learner of {got[0]} runs, obs_dim {got[1]}, act_dim "
                                      f"{got[2]}; this run's group {group!r} needs {want[0]}, {want[1]}, {want[2]}")
            else:
                learner = make_learner(spec, group=group, agents=members, obs_dim=obs_dim, act_dim=space.shape[0],
                                       n_runs=self.n_runs, seed=self.seed * 1000 + gi,
                                       state_dim=env0.state_space.shape[0], device=device)
            self.actors.append(Group(group, members, spec, learner, learner.make_buffer() if learner.learns else None,
                                     space.low.astype(float), space.high.astype(float), time_input=timed))
        self.groups: list[Group] = [g for g in self.actors if g.learner.learns]
        for g in self.actors:  # a learning BS or the BS oracle needs a beam rule that uses its action
            errors = [agent_specs.bs_beam_error(g.spec, g.learner.learns, g.name, e.scenario.bs.beam)
                      for e in self.envs if "bs_0" in g.agents]
            if any(errors):
                raise ConfigError(next(m for m in errors if m))
        #: whether any learning group declared that it needs the centralised state (``uses_state``)
        self._needs_state = any(g.learner.uses_state for g in self.groups)
        #: whether any learning group drops the env's telescoping reward terms (``drops_shaping``: Phi is tracked)
        self._needs_potential = any(declared_option(g.learner, "drops_shaping") for g in self.groups)
        #: scripted agent -> its policy (a :class:`~marl_isac.agents.policy.Policy`)
        self.scripted: dict[str, Any] = {a: p for g in self.actors if isinstance(g.learner, ScriptedLearner)
                                         for a, p in zip(g.agents, g.learner.policies, strict=True)}
        #: moves per episode (every run has the same horizon)
        self.n_slots = env0.n_slots
        #: env steps with warm-up actions: the longest warm-up of the learning groups
        self.warmup_steps = max((g.learner.schedule.warmup_steps for g in self.groups), default=0)
        self.episode = 0
        self.env_steps = 0
        self.metrics: list[dict[str, Any]] = []
        self._stop = False
        self._lock: RunLock | None = None
        self._saved_episode: int | None = None
        #: temporary files of interrupted saves that opening the run directory removed
        self.removed_temp_files: list[Path] = []

    # ------------------------------------------------------------------------------------------- vector envs
    def _gather(self, per_vector: Sequence[Mapping[str, np.ndarray]]) -> dict[str, np.ndarray]:
        """Per-agent arrays of the vector envs ``{agent: (B_j, ...)}`` as per-run arrays ``{agent: (R, ...)}``."""
        if self._one_vector:
            return dict(per_vector[0])
        out: dict[str, np.ndarray] = {}
        for agent in per_vector[0]:
            first = per_vector[0][agent]
            arr = np.empty((self.n_runs, *first.shape[1:]), dtype=first.dtype)
            for runs, values in zip(self.vector_runs, per_vector, strict=True):
                arr[runs] = values[agent]
            out[agent] = arr
        return out

    def _reset(self, seeds: Sequence[int]) -> dict[str, np.ndarray]:
        """Reset run r with ``seeds[r]``; the observations ``{agent: (R, obs_dim)}``."""
        return self._gather([v.reset(seed=[seeds[r] for r in runs])[0]
                             for v, runs in zip(self.vectors, self.vector_runs, strict=True)])

    def _step(self, actions: Mapping[str, np.ndarray]) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray], bool,
                                                                   np.ndarray]:
        """Step every run: ``actions`` ``{agent: (R, act_dim)}`` -> observations ``{agent: (R, obs_dim)}``, rewards
        ``{agent: (R,)}``, whether the episodes ended, and the running time-averaged CRB (7a) of every run (R,)."""
        results = [v.step(actions if self._one_vector else {a: x[runs] for a, x in actions.items()})
                   for v, runs in zip(self.vectors, self.vector_runs, strict=True)]
        obs = self._gather([res[0] for res in results])
        rewards = self._gather([res[1] for res in results])
        crb = self._gather([{"crb": res[4]["bs_0"]["crb_time_avg"]} for res in results])["crb"]
        return obs, rewards, self.vectors[0].done, crb

    def _states(self) -> np.ndarray | None:
        """The centralised state of every run, ``(R, state_dim)`` float32, when a learner uses it (else None)."""
        if not self._needs_state:
            return None
        return self._gather([{"state": v.state()} for v in self.vectors])["state"]

    def _potentials(self) -> dict[str, np.ndarray] | None:
        """Every UAV's shaping potential Phi after the last slot, ``{agent: (R,)}`` (see
        :meth:`~marl_isac.envs.vector.VectorUavIsacEnv.shaping_potential`), when a learner drops the telescoping
        terms (else None)."""
        if not self._needs_potential:
            return None
        phi = self._gather([{"phi": v.shaping_potential()} for v in self.vectors])["phi"]  # (R, K)
        return {a: phi[:, k] for k, a in enumerate(self.envs[0].uav_agents)}

    def step_rewards(self, g: Group, rewards: Mapping[str, np.ndarray], phi: Mapping[str, np.ndarray] | None,
                     next_phi: Mapping[str, np.ndarray] | None) -> np.ndarray:
        """The rewards ``(R, n)`` of one step of group ``g``'s agents as it learns from them: the env's; without
        the telescoping terms ``Phi(s) - Phi(s')`` of each UAV when the learner ``drops_shaping`` (``phi``,
        ``next_phi``: :meth:`_potentials` before and after the step). The buffer stores their (n-step) returns,
        mapped by the group's :class:`~marl_isac.agents.learner.RewardNorm` once it is fixed (:meth:`_store`)."""
        rw = np.stack([rewards[a] for a in g.agents], axis=1)
        if declared_option(g.learner, "drops_shaping") and phi is not None and next_phi is not None:
            zero = np.zeros(self.n_runs)
            rw = rw - np.stack([phi.get(a, zero) - next_phi.get(a, zero) for a in g.agents], axis=1)
        return rw

    def _store(self, g: Group, transitions: Sequence[NStepTransition]) -> None:
        """Add group ``g``'s released (n-step) transitions to its buffer, each return mapped by the group's
        :class:`~marl_isac.agents.learner.RewardNorm` once it is fixed."""
        assert g.buffer is not None
        for tr in transitions:
            ret = g.reward_norm.apply(tr.ret, tr.terminal) if g.reward_norm is not None else tr.ret
            # The horizon T_u is part of the problem (7a), not a time limit imposed on an endless task: the
            # last transition is terminal, so no value is bootstrapped from beyond q_F.
            extra = {"state": tr.state, "next_state": tr.next_state} if g.learner.uses_state else {}
            g.buffer.add(tr.obs, tr.act, ret, tr.next_obs, np.full_like(ret, tr.done), **extra)

    def _fix_reward_norm(self, g: Group) -> None:
        """Before group ``g``'s first update: fix its :class:`~marl_isac.agents.learner.RewardNorm` from the
        transitions stored so far (the warm-up) and map them with it."""
        assert g.buffer is not None
        g.reward_norm = RewardNorm.from_moments(*g.buffer.reward_moments())
        g.buffer.normalize_rewards(g.reward_norm)

    def _steps_left(self) -> int:
        """Moves left in the current episode (the same in every run)."""
        return self.n_slots - self.vectors[0].current.t

    def _contexts(self, agents: Sequence[str]) -> list[list[AgentContext]]:
        """``[run][i]``: the kinematic context of ``agents[i]`` in every run."""
        return [[self.vectors[j].context(a, i) for a in agents] for j, i in self.slots]

    # ------------------------------------------------------------------------------------------- acting
    def _act(self, obs: Mapping[str, np.ndarray], explore: bool, deterministic: bool
             ) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
        """Every agent's action in every run, ``{agent: (R, act_dim)}`` in its Box, and each learning group's
        learner actions ``(R, n, act_dim)`` (what its buffer stores)."""
        actions: dict[str, np.ndarray] = {}
        raw: dict[str, np.ndarray] = {}
        for g in self.actors:
            o = g.observations(obs, self._steps_left(), self.n_slots)  # (R, n, obs)
            if explore and g.learner.learns:
                if declared_option(g.learner, "warmup_contexts"):
                    a = g.learner.random_action(len(g.agents), contexts=self._contexts(g.agents))
                else:
                    a = g.learner.random_action(len(g.agents))
            else:
                ctx = self._contexts(g.agents) if g.learner.uses_context else None
                a = g.learner.act(o, deterministic=deterministic, contexts=ctx)
            if g.learner.learns:
                raw[g.name] = a
            for i, agent in enumerate(g.agents):
                actions[agent] = g.to_env(a[:, i])
        return actions, raw

    # ------------------------------------------------------------------------------------------- episodes
    def train_episode(self) -> list[dict[str, Any]]:
        """One training episode in every run; returns the per-run metric rows."""
        t0 = time.perf_counter()
        obs = self._reset([episode_seed(self.seed, r, self.episode) for r in range(self.n_runs)])
        for g in self.groups:
            if hasattr(g.learner, "begin_episode"):  # optional (marl_isac.agents.learner)
                g.learner.begin_episode(self.envs[0].n_slots)
        returns = np.zeros(self.n_runs)
        windows = {g.name: NStepWindow(g.learner.schedule.n_step, g.learner.schedule.discount) for g in self.groups}
        losses: dict[str, list[np.ndarray]] = {"alpha": [], "critic_loss": [], "actor_loss": [], "alpha_loss": []}
        uavs = self.envs[0].uav_agents
        done = False
        crb = np.zeros(self.n_runs)
        state = self._states()
        phi = self._potentials()
        while not done:
            left = self._steps_left()
            actions, raw = self._act(obs, explore=self.env_steps < self.warmup_steps, deterministic=False)
            next_obs, rewards, done, crb = self._step(actions)
            next_state = self._states()
            next_phi = self._potentials()
            for g in self.groups:
                o = g.observations(obs, left, self.n_slots)
                o2 = g.observations(next_obs, left - 1, self.n_slots)
                rw = self.step_rewards(g, rewards, phi, next_phi)
                states = (state, next_state) if g.learner.uses_state else (None, None)
                self._store(g, windows[g.name].push(o, raw[g.name], rw, o2, done, *states))
            state, phi = next_state, next_phi
            returns += np.stack([rewards[a] for a in uavs], axis=1).mean(axis=1)
            obs = next_obs
            self.env_steps += 1
            for g in self.groups:
                assert g.buffer is not None
                due = g.learner.schedule.updates_due(self.env_steps, len(g.buffer))
                if due:
                    if g.reward_norm is None and declared_option(g.learner, "normalizes_rewards"):
                        self._fix_reward_norm(g)
                    for _ in range(due):
                        out = g.learner.update(g.buffer.sample(g.learner.schedule.batch_size))
                    for k in losses:
                        losses[k].append(out[k])
        self.episode += 1
        wall = time.perf_counter() - t0
        rows = []
        for r in range(self.n_runs):
            row = {"episode": self.episode, "run": r, "reward": float(returns[r]),
                   "crb_time_avg": float(crb[r]), "env_steps": self.env_steps,
                   "wall_s": wall, "eval_crb_time_avg": ""}
            for k, v in losses.items():
                row[k] = float(np.mean([x[r] for x in v])) if v else ""
            rows.append(row)
        if self.eval_every and self.episode % self.eval_every == 0:
            for r, value in enumerate(self.evaluate(self.eval_episodes)):
                rows[r]["eval_crb_time_avg"] = value
        self.metrics.extend(rows)
        return rows

    def evaluate(self, episodes: int) -> np.ndarray:
        """Deterministic evaluation on the seeds ``EVAL_SEED_BASE + i``: the mean time-averaged CRB (7a) per run."""
        crbs = np.zeros((self.n_runs, episodes))
        for i in range(episodes):
            obs = self._reset([EVAL_SEED_BASE + i] * self.n_runs)
            done = False
            while not done:
                actions, _ = self._act(obs, explore=False, deterministic=True)
                obs, _, done, crbs[:, i] = self._step(actions)
        return crbs.mean(axis=1)

    # ------------------------------------------------------------------------------------------- persistence
    def identity(self) -> RunIdentity:
        """What this trainer is (see the module docstring)."""
        beamformers = []
        for r, env in enumerate(self.envs):
            name = getattr(env.beamformer, "name", None)
            if not isinstance(name, str):
                raise ValueError(f"run {r}: a beamformer without a name cannot be stored in a run's identity")
            beamformers.append(name)
        return RunIdentity(tuple(e.scenario for e in self.envs), tuple(beamformers),
                           {a: g for a, (g, _) in self.assignment.items()}, dict(self.specs), self.seed,
                           dict(self.agent_sources))

    def options(self) -> dict[str, int]:
        """The evaluation and checkpoint schedule (stored with the run; not part of its identity)."""
        return {k: getattr(self, k) for k in _TRAINER_OPTS}

    def state_dict(self) -> dict[str, Any]:
        """Learners, buffers and counters: enough to continue bit-identically at an episode boundary."""
        return {"episode": self.episode, "env_steps": self.env_steps, "seed": self.seed,
                "groups": {g.name: {"learner": g.learner.state_dict(), "buffer": g.buffer.state_dict(),
                                    **_norm_state(g.reward_norm)} for g in self.groups}}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """Restore :meth:`state_dict`.

        Raises:
            ValueError: a missing, malformed or mismatching entry (the message names it).
        """
        episode = ckpt.get(state, "episode", int, "state")
        env_steps = ckpt.get(state, "env_steps", int, "state")
        if episode < 0 or env_steps < 0 or env_steps > episode * self.envs[0].n_slots:
            raise ValueError(f"state: episode = {episode}, env_steps = {env_steps}: must be >= 0, with at most "
                             f"{self.envs[0].n_slots} steps per episode")
        if ckpt.get(state, "seed", int, "state") != self.seed:
            raise ValueError(f"state.seed = {state['seed']}: the run's seed is {self.seed}")
        groups = ckpt.get(state, "groups", Mapping, "state")
        if sorted(groups) != sorted(g.name for g in self.groups):
            raise ValueError(f"state.groups: {sorted(groups)}, the run's learning groups are "
                             f"{sorted(g.name for g in self.groups)}")
        for g in self.groups:
            st = ckpt.get(groups, g.name, Mapping, "state.groups")
            for what, obj in (("learner", g.learner), ("buffer", g.buffer)):
                part = ckpt.get(st, what, Mapping, f"state.groups.{g.name}")
                try:
                    obj.load_state_dict(part)
                except ValueError as exc:
                    raise ValueError(f"state.groups.{g.name}.{exc}") from None
            g.reward_norm = _read_norm(st, g, f"state.groups.{g.name}")
        self.episode = episode
        self.env_steps = env_steps

    def checkpoint_state(self) -> dict[str, Any]:
        """The content of ``checkpoint.pt``: identity, schedule, :meth:`state_dict` and the metric rows
        (a float64 tensor, one column per :data:`METRIC_FIELDS` entry, NaN for a blank)."""
        rows = torch.tensor([[_metric_number(row.get(k)) for k in METRIC_FIELDS] for row in self.metrics],
                            dtype=torch.float64).reshape(len(self.metrics), len(METRIC_FIELDS))
        return {"identity": self.identity().to_dict(), "trainer": self.options(), "state": self.state_dict(),
                "metrics": {"fields": list(METRIC_FIELDS), "rows": rows}}

    def load_checkpoint_state(self, state: Mapping[str, Any]) -> None:
        """Restore :meth:`checkpoint_state` (the identity is checked by :func:`open_run`, not here).

        Raises:
            ValueError: a missing, malformed or mismatching entry.
        """
        self.load_state_dict(ckpt.get(state, "state", Mapping, "checkpoint"))
        m = ckpt.get(state, "metrics", Mapping, "checkpoint")
        fields = ckpt.get(m, "fields", list, "metrics")
        rows = ckpt.get(m, "rows", torch.Tensor, "metrics")
        if fields != list(METRIC_FIELDS) or rows.dtype != torch.float64 or rows.ndim != 2 \
                or rows.shape[1] != len(METRIC_FIELDS):
            raise ValueError(f"metrics: expected a float64 tensor (rows, {len(METRIC_FIELDS)}) with columns "
                             f"{list(METRIC_FIELDS)}")
        metrics = [_metric_row(values) for values in rows.tolist()]
        if any(not isinstance(r["episode"], int) or not 1 <= r["episode"] <= self.episode for r in metrics):
            raise ValueError(f"metrics: rows must have episodes in [1, {self.episode}]")
        self.metrics = metrics

    def save_checkpoint(self) -> None:
        """Write ``checkpoint.pt`` atomically, then ``metrics.csv`` (its rows are also in the checkpoint).

        Raises:
            RunDirError: the directory is locked by another process, or a write failed (disk full, ...): the
                previous checkpoint is then intact.
        """
        if self.out_dir is None:
            return
        if self._lock is None or not self._lock.held:
            self._lock = RunLock.acquire(self.out_dir)
        for path, write in ((self.out_dir / CHECKPOINT,
                             lambda p: ckpt.write_checkpoint(p, "trainer", self.checkpoint_state())),
                            (self.out_dir / METRICS, lambda p: write_metrics(p, self.metrics))):
            try:
                write(path)
            except OSError as exc:
                raise RunDirError(f"{path}: cannot write ({exc.strerror or exc}; {ckpt.free_space(path.parent)} "
                                  f"free on its file system); the previous file is intact and training stopped at "
                                  f"episode {self.episode}") from None
        self._saved_episode = self.episode

    def close(self) -> None:
        """Release the run directory's lock (the trainer stays usable in memory; saving again re-locks)."""
        if self._lock is not None:
            self._lock.release()
            self._lock = None

    def __enter__(self) -> Trainer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def policies(self, run: int = 0) -> dict[str, Any]:
        """Deterministic per-agent policies of one run (the learning groups', the frozen groups' and the scripted
        ones), for :func:`marl_isac.evaluate.evaluate`."""
        out: dict[str, Any] = dict(self.scripted)
        for g in (g for g in self.actors if g.learner.learns or g.name in self.frozen):
            for i, agent in enumerate(g.agents):
                out[agent] = LearnedPolicy(g, run, i)
        return out

    # ------------------------------------------------------------------------------------------- main loop
    def fit(self, episodes: int, progress: bool = True,
            on_episode: Callable[[Trainer, list[dict[str, Any]]], None] | None = None) -> None:
        """Train until ``episodes`` episodes are done in total (a resumed trainer continues its count).

        Ctrl-C finishes the current episode, writes a checkpoint and returns.
        """
        from tqdm import tqdm

        previous = signal.getsignal(signal.SIGINT)

        def _interrupt(signum: int, frame: Any) -> None:
            if self._stop:  # second Ctrl-C: give up at once
                signal.signal(signal.SIGINT, previous)
                raise KeyboardInterrupt
            self._stop = True

        with contextlib.suppress(ValueError):  # not the main thread
            signal.signal(signal.SIGINT, _interrupt)
        bar = tqdm(total=episodes, initial=self.episode, disable=not progress, unit="ep", dynamic_ncols=True)
        t_start, steps_start = time.perf_counter(), self.env_steps
        try:
            while self.episode < episodes and not self._stop:
                rows = self.train_episode()
                if on_episode is not None:
                    on_episode(self, rows)
                sps = (self.env_steps - steps_start) * self.n_runs / max(time.perf_counter() - t_start, 1e-9)
                bar.set_postfix(reward=f"{np.mean([r['reward'] for r in rows]):.1f}",
                                crb=f"{np.mean([r['crb_time_avg'] for r in rows]):.3e}", steps_s=f"{sps:.0f}")
                bar.update(1)
                if self.checkpoint_every and self.episode % self.checkpoint_every == 0:
                    self.save_checkpoint()
        finally:
            bar.close()
            with contextlib.suppress(ValueError):
                signal.signal(signal.SIGINT, previous)
        if self._saved_episode != self.episode:
            self.save_checkpoint()


def _norm_state(norm: RewardNorm | None) -> dict[str, Any]:
    """A group's :class:`~marl_isac.agents.learner.RewardNorm` as checkpoint data (nothing before it is fixed)."""
    if norm is None:
        return {}
    return {"reward_norm": {k: torch.as_tensor(np.asarray(getattr(norm, k), dtype=float))
                            for k in ("shift", "shift_done", "scale")}}


def _read_norm(state: Mapping[str, Any], g: Group, where: str) -> RewardNorm | None:
    """Inverse of :func:`_norm_state`, checked: the layout of the group's buffer, finite, positive scales."""
    if "reward_norm" not in state:
        return None
    if not declared_option(g.learner, "normalizes_rewards"):
        raise ValueError(f"{where}.reward_norm: the group's learner does not normalise its rewards")
    assert g.buffer is not None
    shape = tuple(np.shape(g.buffer.reward_moments()[0]))
    part = ckpt.get(state, "reward_norm", Mapping, where)
    values = {k: ckpt.get_tensor(part, k, shape, torch.float64, f"{where}.reward_norm").numpy().copy()
              for k in ("shift", "shift_done", "scale")}
    if not all(np.all(np.isfinite(v)) for v in values.values()) or not np.all(values["scale"] > 0):
        raise ValueError(f"{where}.reward_norm: shifts must be finite and scales finite and > 0")
    return RewardNorm(**values)


class LearnedPolicy:
    """The deterministic (mean-action) policy of agent ``index`` of a trained group in one run (the index matters
    where the group's agents have their own actors, e.g. MASAC with ``sharing = "independent"``)."""

    def __init__(self, group: Group, run: int, index: int = 0) -> None:
        self.group = group
        self.run = run
        self.index = index

    def act(self, obs: np.ndarray, ctx: AgentContext, deterministic: bool = True) -> np.ndarray:
        """tanh(mean) of the run's actor (a sample if not deterministic), mapped to the agent's Box."""
        learner = self.group.learner
        o = np.zeros((learner.n_runs, len(self.group.agents), learner.obs_dim), dtype=np.float32)
        clock = (ctx.steps_left, ctx.n_slots) if self.group.time_input else (0, 1)  # ctx read only for time_input
        o[self.run, self.index] = self.group.observations({a: np.asarray(obs)[None] for a in self.group.agents},
                                                          *clock)[0, 0]
        a = learner.act(o, deterministic=deterministic)[self.run, self.index]
        return self.group.to_env(a)


def _metric_number(v: Any) -> float:
    return math.nan if v is None or v == "" else float(v)


def _metric_row(values: Sequence[float]) -> dict[str, Any]:
    """A metric row from its checkpoint numbers (NaN -> blank, counters as ints)."""
    row: dict[str, Any] = {}
    for k, v in zip(METRIC_FIELDS, values, strict=True):
        if math.isnan(v):
            row[k] = ""
        else:
            row[k] = int(v) if k in _COUNTERS and v.is_integer() else v
    return row


def write_metrics(path: Path, rows: Sequence[Mapping[str, Any]]) -> None:
    """Write the metric rows as CSV, atomically (see :func:`marl_isac.checkpoint.atomic_write`)."""
    ckpt.write_csv(path, [{k: row.get(k, "") for k in METRIC_FIELDS} for row in rows], METRIC_FIELDS)


def read_metrics(path: str | Path) -> list[dict[str, Any]]:
    """Read ``metrics.csv`` back (numbers as floats, blanks as None)."""
    with Path(path).open() as fh:
        rows = [{k: (float(v) if v not in ("", None) else None) for k, v in row.items()} for row in csv.DictReader(fh)]
    for row in rows:
        for k in _COUNTERS:
            if row.get(k) is not None:
                row[k] = int(row[k])
    return rows


# ----------------------------------------------------------------------------------------------- run directories
def make_envs(scenarios: Sequence[Scenario], beamformer: str | Sequence[str] | None) -> list[UavIsacEnv]:
    """One environment per run (``beamformer``: one name for all runs, or one per run)."""
    bfs = [beamformer] * len(scenarios) if beamformer is None or isinstance(beamformer, str) else list(beamformer)
    if len(bfs) != len(scenarios):
        raise ValueError(f"{len(bfs)} beamformers for {len(scenarios)} runs")
    return [UavIsacEnv(s, beamformer=bf) for s, bf in zip(scenarios, bfs, strict=True)]


def _run_description(trainer: Trainer) -> dict[str, Any]:
    """The content of ``run.json``."""
    return {"format": _RUN_FORMAT, "version": ckpt.VERSION, "identity": trainer.identity().to_dict(),
            "trainer": trainer.options()}


def _write_json(path: Path, data: Any) -> None:
    text = json.dumps(data, indent=1, allow_nan=False) + "\n"
    try:
        ckpt.atomic_write(path, lambda fh: fh.write(text.encode()))
    except OSError as exc:
        raise RunDirError(f"{path}: cannot write ({exc.strerror or exc})") from None


def start_run(out_dir: str | Path, scenarios: Sequence[Scenario], beamformer: str | None,
              agent_args: Mapping[str, str | AgentSpec], seed: int, *, force: bool = False,
              **kwargs: Any) -> Trainer:
    """A new run in ``out_dir`` and its trainer, holding the directory's lock.

    The trainer is built first (so bad specs fail before anything is written); then the directory is created,
    locked and checked writable. A directory that already holds a run (any of :data:`RUN_FILES`) is refused
    unless ``force``, which deletes those files (nothing else) and starts afresh.

    The BS agent's beam rule is set on every run's scenario where the scenario's own does not suit it
    (:func:`~marl_isac.agents.spec.bs_scenario`: ``agents/sac_bs.toml`` acts on ``bs.beam = "leak"``, ``bs_oracle``
    on ``"oracle"``); the run's identity holds the scenario as trained.

    Raises:
        RunDirError: locked by another process, not writable, or already holding a run (without ``force``).
    """
    out = Path(out_dir)
    bs = agent_args.get("bs_0", agent_args.get("bs"))
    scenarios = [agent_specs.bs_scenario(s, bs) for s in scenarios] if bs is not None else list(scenarios)
    trainer = Trainer(make_envs(scenarios, beamformer), agent_args, seed=seed, out_dir=out, **kwargs)
    try:
        trainer._lock = lock = RunLock.acquire(out)
        trainer.removed_temp_files = list(lock.removed)
        existing = [name for name in RUN_FILES if (out / name).exists()]
        if existing and not force:
            raise RunDirError(f"{out} already holds a run ({', '.join(existing)}): pass --resume to continue it, "
                              f"--force to delete it and start afresh, or pick another --out")
        for name in existing:
            (out / name).unlink()
        _write_json(out / RUN_JSON, _run_description(trainer))
    except BaseException:
        trainer.close()
        raise
    return trainer


def _read_run_json(path: Path) -> dict[str, Any]:
    try:
        data = json.loads(path.read_text(), parse_constant=ckpt._reject_constant)
    except (OSError, UnicodeDecodeError, ValueError, RecursionError) as exc:
        raise RunDirError(f"{path}: unreadable run description ({type(exc).__name__})") from None
    if not isinstance(data, dict) or data.get("format") != _RUN_FORMAT or data.get("version") != ckpt.VERSION:
        raise RunDirError(f"{path}: not a run description of this marl-isac (format {_RUN_FORMAT!r} version "
                          f"{ckpt.VERSION}); it may come from an older version: train into a new --out")
    return data


def _options(data: Any, where: str) -> dict[str, int]:
    opts = ckpt.get(data, "trainer", Mapping, where)
    return {k: ckpt.get(opts, k, int, f"{where}.trainer") for k in _TRAINER_OPTS}


def open_run(out_dir: str | Path, *, lock: bool = True, require_checkpoint: bool = False,
             expect: ExpectedRun | None = None, **kwargs: Any) -> Trainer:
    """Rebuild the trainer of an existing run directory from its identity and load its checkpoint.

    Args:
        out_dir: the run directory.
        lock: take the directory's lock (to train on; also checks that it is writable and removes stale
            temporary files). Readers (``evaluate``) pass False: a checkpoint is replaced atomically, so reading
            one while another process trains is safe.
        require_checkpoint: refuse a run that has not saved a checkpoint yet (else it starts at episode 0).
        expect: explicit ``train --resume`` arguments, each of which must agree with the run's identity.
        kwargs: trainer options (``eval_every``, ``eval_episodes``, ``checkpoint_every``, ``threads``,
            ``device``) that replace the run's.

    Raises:
        RunDirError: no such run, locked, not writable.
        CheckpointError: unreadable or tampered checkpoint, or one that belongs to another run than ``run.json``.
        ConfigError: ``expect`` conflicts with the run (the message names the flag and the first difference).
    """
    out = Path(out_dir)
    if out.exists() and not out.is_dir():  # e.g. RUN/checkpoint.pt given for RUN
        raise RunDirError(f"{out}: {'is a file' if out.is_file() else 'is not a directory'}, not a run directory: "
                          f"give the run directory ({out.parent}), the one holding {CHECKPOINT} and {RUN_JSON}")
    if not out.is_dir():
        raise RunDirError(f"{out}: no such run directory" + (" (a new run starts without --resume)" if lock else ""))
    held = RunLock.acquire(out) if lock else None
    try:
        trainer = _open(out, require_checkpoint, expect, kwargs)
    except BaseException:
        if held is not None:
            held.release()
        raise
    trainer._lock = held
    trainer.removed_temp_files = list(held.removed) if held is not None else []
    return trainer


def _open(out: Path, require_checkpoint: bool, expect: ExpectedRun | None, kwargs: Mapping[str, Any]) -> Trainer:
    meta_path, ckpt_path = out / RUN_JSON, out / CHECKPOINT
    described = _read_run_json(meta_path) if meta_path.exists() else None
    state = ckpt.read_checkpoint(ckpt_path, "trainer") if ckpt_path.exists() else None
    if state is None and described is None:
        raise RunDirError(f"{out}: not a training run directory (no {RUN_JSON}, no {CHECKPOINT})")
    if state is None and require_checkpoint:
        raise RunDirError(f"{out}: no {CHECKPOINT} yet (the run has not saved one)")
    try:
        data, where = (state, str(ckpt_path)) if state is not None else (described, str(meta_path))
        identity = RunIdentity.from_dict(data.get("identity"), where)
        opts = _options(data, where)
        if state is not None and described is not None:
            other = RunIdentity.from_dict(described.get("identity"), str(meta_path))
            diff = identity.difference(other, f"in {CHECKPOINT}", f"in {RUN_JSON}")
            if diff is not None:
                raise CheckpointError(f"{ckpt_path}: belongs to another run than {meta_path}: the checkpoint is "
                                      f"{identity.describe()}, the run {other.describe()} (first difference: "
                                      f"{diff}); copy back the right checkpoint, or train into a new --out")
    except (CheckpointError, ConfigError):
        raise
    except ValueError as exc:
        raise CheckpointError(str(exc)) from None
    if expect is not None:
        _check_expected(identity, expect, out)
    trainer = Trainer(make_envs(identity.scenarios, identity.beamformers), dict(identity.specs),
                      seed=identity.seed, out_dir=out, **{**opts, **kwargs})
    trainer.agent_sources = dict(identity.sources)
    built = {a: g for a, (g, _) in trainer.assignment.items()}
    if built != identity.agents:
        raise CheckpointError(f"{out}: the run's agents {identity.agents} do not match its scenario's {built}")
    if expect is not None and expect.agent_args is not None:
        _check_agents(trainer, expect.agent_args, out)
    if state is not None:
        try:
            trainer.load_checkpoint_state(state)
        except ValueError as exc:
            raise CheckpointError(f"{ckpt_path}: {exc}") from None
    return trainer


def load_policies(source: str | Path | Trainer, env: UavIsacEnv | None = None, run: int = 0) -> dict[str, Any]:
    """The trained policies of run ``run`` of ``runs/NAME`` (or of an open trainer), checked to fit ``env``."""
    trainer = source if isinstance(source, Trainer) else open_run(source, lock=False, require_checkpoint=True)
    where = trainer.out_dir if trainer.out_dir is not None else "the trainer"
    if not 0 <= run < trainer.n_runs:
        raise ConfigError(f"run = {run}: {where} holds runs 0..{trainer.n_runs - 1}")
    trained = trainer.envs[run]
    if env is not None:
        if env.possible_agents != trained.possible_agents:
            raise ConfigError(f"--checkpoint {where}: trained for agents {trained.possible_agents}, "
                              f"the environment has {env.possible_agents}")
        learned = {a for g in trainer.groups for a in g.agents}  # a scripted policy acts in any space
        for a in env.possible_agents:
            if a not in learned:
                continue
            for kind, ours, theirs in (("observation", env.observation_space(a), trained.observation_space(a)),
                                       ("action", env.action_space(a), trained.action_space(a))):
                if ours.shape != theirs.shape:
                    raise ConfigError(f"--checkpoint {where}: {a} was trained with {kind} shape "
                                      f"{theirs.shape}, the environment gives {ours.shape}")
    return trainer.policies(run)


def checkpoint_environment(run_dir: str | Path, run: int = 0, scenario: Scenario | None = None,
                           overrides: Mapping[str, Any] | None = None, beamformer: str | None = None
                           ) -> tuple[UavIsacEnv, dict[str, Any], list[str]]:
    """The environment and policies to evaluate run ``run`` of ``runs/NAME`` with: the run's own scenario and
    beamformer, unless ``scenario`` (``--env``), ``overrides`` (``--set``, applied to the run's scenario or to
    ``scenario``) or ``beamformer`` say otherwise.

    Returns:
        ``(env, policies, notes)``; ``notes`` says, one line each, what was overridden and how it differs.
    """
    trainer = open_run(run_dir, lock=False, require_checkpoint=True)
    if not 0 <= run < trainer.n_runs:
        raise ConfigError(f"--run {run}: {run_dir} holds runs 0..{trainer.n_runs - 1}")
    identity = trainer.identity()
    ours = identity.scenarios[run]
    chosen = scenario if scenario is not None else ours
    if overrides:
        chosen = with_overrides(chosen, overrides)
    notes = []
    diff = first_difference(scenario_to_dict(ours), scenario_to_dict(chosen))
    if diff is not None:
        notes.append(f"--env/--set override the run's scenario {ours.name!r}: evaluating on {chosen.name!r} "
                     f"({diff})")
    bf = identity.beamformers[run]
    if beamformer is not None and beamformer != bf:
        notes.append(f"--beamformer {beamformer} overrides the run's beamformer {bf!r}")
        bf = beamformer
    env = UavIsacEnv(chosen, beamformer=bf)
    return env, load_policies(trainer, env, run), notes
