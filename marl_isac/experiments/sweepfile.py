"""Sweep files (``marl-isac sweep SWEEP.toml``): a grid of trials, run through
:func:`marl_isac.experiments.sweep.run_sweep`.

A sweep file names a base scenario, fixed overrides and a grid; every point of the grid is one trial: an evaluation
of a scripted UAV policy, or a SAC training followed by a deterministic evaluation. The format::

    name = "power"              # the sweep's name (default: the file's stem)
    env = "paper"               # base scenario: a TOML path (relative to this file or the working directory)
                                # or a name in envs/
    episodes = 20               # training episodes of a learned agent (1 .. 100000)
    eval_episodes = 3           # evaluation episodes of every trial (1 .. 10000)
    cpus = 1                    # CPU cores (and torch/BLAS threads) per trial (1 .. 256)
    retries = 2                 # further attempts after a transient failure (>= 0)

    [set]                       # overrides applied to every trial, the keys of --set
    "radio.sinr_threshold_db" = 10

    [grid]                      # every combination of these lists is one trial (the last key varies fastest)
    uav.power_dbm = [33, 40]    # scenario fields: the dotted keys of --set, each a non-empty list of values
    agent = ["straight_line", "sac"]   # required: agent presets (agents/NAME.toml) or spec files for the UAVs
    beamformer = ["exact"]      # optional: exact, sdr, mrt, mrt_power, off (default: the scenario's; not as
                                # beamformer.kind)
    seed = [0, 1]               # optional: training seeds (default [0]); evaluation episodes depend on the seed

    [plot]
    x = "uav.power_dbm"         # a grid key (default: the first scenario key with several values, else agent)
    metric = "crb_time_avg"     # crb_time_avg, return_uav or return_bs

Every value is checked when the file is loaded (unknown keys, empty lists, repeated values, scenario values out of
range, a SAC spec whose action does not fit the beamformer); the first problem is one :class:`ConfigError` naming
the field. The BS holds its fixed beam (``agents/bs_fixed.toml``) in every trial.
"""

from __future__ import annotations

import itertools
import math
import os
import tempfile
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from marl_isac.checkpoint import write_csv
from marl_isac.config import (
    BEAMFORMER_KINDS,
    check_beamformer,
    read_toml,
    scenario_from_dict,
    scenario_to_dict,
    with_overrides,
)
from marl_isac.errors import ConfigError, is_finite_number, not_a_regular_file, path_name, prefix_errors
from marl_isac.experiments.sweep import Task, TrialResult, run_sweep, store_path
from marl_isac.limits import MAX_EPISODES, MAX_EVAL_EPISODES, MAX_SWEEP_TRIALS, MAX_THREADS
from marl_isac.locks import DirectoryLock
from marl_isac.viz.plots import new_figure, save_figure

TOP_KEYS: tuple[str, ...] = ("name", "env", "episodes", "eval_episodes", "cpus", "retries", "set", "grid", "plot")
SPECIAL_KEYS: tuple[str, ...] = ("agent", "beamformer", "seed")
PLOT_KEYS: tuple[str, ...] = ("x", "metric")
METRICS: tuple[str, ...] = ("crb_time_avg", "return_uav", "return_bs")
#: Result columns after the configuration columns (see :func:`result_rows`).
RESULT_COLUMNS: tuple[str, ...] = ("crb_time_avg", "crb_time_avg_std", "return_uav", "return_bs", "sinr_violations",
                                   "wall_s", "status", "error", "attempts")
#: First evaluation seed; seed s evaluates on EVAL_SEED + EVAL_STRIDE * s + i, i < eval_episodes.
EVAL_SEED = 3_000_000
EVAL_STRIDE = MAX_EVAL_EPISODES


@dataclass(frozen=True)
class SweepSpec:
    """A validated sweep file: the base scenario (a dict, ``set`` applied), the grid in file order, the budget."""

    name: str
    source: Path
    base: dict[str, Any]
    grid: dict[str, list[Any]]
    episodes: int
    eval_episodes: int
    cpus: int
    retries: int
    plot_x: str
    plot_metric: str
    agent_specs: dict[str, str]  # agent grid value -> the spec file's text

    @property
    def scenario_keys(self) -> list[str]:
        """The grid keys that are scenario fields."""
        return [k for k in self.grid if k not in SPECIAL_KEYS]

    @property
    def columns(self) -> list[str]:
        """The configuration columns of the results: the scenario keys, then agent, beamformer, seed."""
        return [*self.scenario_keys, *SPECIAL_KEYS]


@dataclass(frozen=True)
class Trial:
    """One point of the grid: its configuration (column -> value) and the full scenario it runs."""

    config: dict[str, Any]
    scenario: dict[str, Any]

    @property
    def name(self) -> str:
        """``key=value,...`` of the configuration."""
        return ",".join(f"{k}={v}" for k, v in self.config.items())


# ------------------------------------------------------------------------------------------------ loading
def _flatten(table: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """``{"uav": {"power_dbm": [..]}}`` (TOML's dotted keys) -> ``{"uav.power_dbm": [..]}``."""
    out: dict[str, Any] = {}
    for k, v in table.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(_flatten(v, f"{key}."))
        else:
            out[key] = v
    return out


def table_int(data: Mapping[str, Any], key: str, where: str, lo: int, hi: int | None = None,
              default: Any = None) -> int:
    """``data[key]`` (``default`` when absent), an integer (not a bool) in [lo, hi]; ``where`` is the message's
    prefix to the key (sweep and study files)."""
    value = data.get(key, default)
    if isinstance(value, bool) or not isinstance(value, int) or value < lo or (hi is not None and value > hi):
        allowed = f"in [{lo}, {hi}]" if hi is not None else f">= {lo}"
        raise ConfigError(f"{where}{key} = {value!r}: must be an integer {allowed}")
    return value


def _values(key: str, value: Any, where: str) -> list[Any]:
    """A grid entry: a non-empty list of distinct values."""
    if not isinstance(value, list) or not value:
        raise ConfigError(f"{where}: grid.{key} = {value!r}: must be a non-empty list of values")
    seen: list[Any] = []
    for v in value:
        if v in seen:
            raise ConfigError(f"{where}: grid.{key} = {value!r}: values must be distinct ({v!r} repeats)")
        seen.append(v)
    return value


def _resolve_env(env: Any, sweep_dir: Path, where: str) -> str | Path:
    if not isinstance(env, str) or not env:
        raise ConfigError(f"{where}: env = {env!r}: must be a scenario file or a name in envs/")
    local = sweep_dir / env
    return local if local.is_file() else env


def _agent_text(value: Any, sweep_dir: Path, where: str) -> str:
    """The spec file text of an agent grid value (a preset name or a path, relative to the sweep file first)."""
    from marl_isac.agents.spec import load_agent_spec, resolve_spec_path

    if not isinstance(value, str) or not value:
        raise ConfigError(f"{where}: grid.agent value {value!r}: must be a preset name (e.g. 'sac') or a spec file")
    local = sweep_dir / value
    with prefix_errors(f"{where}: grid.agent = {value!r}: "):
        path = local if local.is_file() else resolve_spec_path(value)
        load_agent_spec(path)
    return path.read_text()


def load_sweep(path: str | Path) -> SweepSpec:
    """Read and validate a sweep file (see the module docstring); a :class:`ConfigError` names the first bad field."""
    from marl_isac.config import load_scenario

    source = Path(path)
    if not source.is_file():
        raise ConfigError(f"sweep file {str(path)!r}: {not_a_regular_file(source) or 'no such file'}")
    where = str(source)
    data = read_toml(source)
    unknown = [k for k in data if k not in TOP_KEYS]
    if unknown:
        raise ConfigError(f"{where}: unknown key {unknown[0]!r}; allowed keys: {', '.join(TOP_KEYS)}")
    for table in ("set", "grid", "plot"):
        if table in data and not isinstance(data[table], dict):
            raise ConfigError(f"{where}: {table} = {data[table]!r}: must be a table ([{table}])")
    if "name" in data:
        name = path_name(f"{where}: name", data["name"])  # it names the default output directory sweeps/NAME
    else:
        try:
            name = path_name(f"{where}: name", source.stem)
        except ConfigError as exc:
            raise ConfigError(f"{exc} (the file's stem, the default name; give name = ...)") from None
    episodes = table_int(data, "episodes", f"{where}: ", 1, MAX_EPISODES, 20)
    eval_episodes = table_int(data, "eval_episodes", f"{where}: ", 1, EVAL_STRIDE, 3)  # seeds' episodes: no overlap
    cpus = table_int(data, "cpus", f"{where}: ", 1, MAX_THREADS, 1)
    retries = table_int(data, "retries", f"{where}: ", 0, default=2)

    fixed = _flatten(data.get("set", {}))
    with prefix_errors(f"{where}: {'set: ' if fixed else ''}"):
        base = load_scenario(_resolve_env(data.get("env", "paper"), source.parent, where), fixed)

    raw_grid = _flatten(data.get("grid", {}))
    if not raw_grid:
        raise ConfigError(f"{where}: grid is empty: give at least grid.agent = [...] (and scenario fields to sweep)")
    if "beamformer.kind" in raw_grid:
        raise ConfigError(f"{where}: grid.beamformer.kind: sweep the beamformer with grid.beamformer = [...]")
    if "agent" not in raw_grid:
        raise ConfigError(f"{where}: grid.agent is missing: list the UAV agent presets, e.g. agent = ['sac']")
    grid = {k: _values(k, v, where) for k, v in raw_grid.items()}
    grid.setdefault("beamformer", [base.beamformer.kind])
    grid.setdefault("seed", [0])
    n_trials = math.prod(len(v) for v in grid.values())
    if n_trials > MAX_SWEEP_TRIALS:  # before any combination is built or checked
        sizes = " x ".join(f"{len(v)} {k}" for k, v in grid.items())
        raise ConfigError(f"{where}: grid: {n_trials} trials ({sizes}): at most {MAX_SWEEP_TRIALS} (resource bound: "
                          f"loading checks every combination, ~6 ms each, and every trial runs at least one "
                          f"evaluation episode; split the sweep into several files)")
    for bf in grid["beamformer"]:
        if bf not in BEAMFORMER_KINDS:
            raise ConfigError(f"{where}: grid.beamformer = {bf!r}: must be one of {', '.join(BEAMFORMER_KINDS)}")
    for s in grid["seed"]:
        if isinstance(s, bool) or not isinstance(s, int) or s < 0:
            raise ConfigError(f"{where}: grid.seed = {s!r}: must be an integer >= 0")
    agent_specs = {a: _agent_text(a, source.parent, where) for a in grid["agent"]}
    # scenario fields: each value alone names its field if it is bad; then every combination
    for key in (k for k in grid if k not in SPECIAL_KEYS):
        for v in grid[key]:
            with prefix_errors(f"{where}: grid.{key} = {v!r}: "):
                with_overrides(base, {key: v})
    ordered = {**{k: v for k, v in grid.items() if k not in SPECIAL_KEYS}, **{k: grid[k] for k in SPECIAL_KEYS}}

    plot = data.get("plot", {})
    bad = [k for k in plot if k not in PLOT_KEYS]
    if bad:
        raise ConfigError(f"{where}: unknown key plot.{bad[0]}; allowed keys: {', '.join(PLOT_KEYS)}")
    swept = [k for k in ordered if k not in SPECIAL_KEYS and len(ordered[k]) > 1]
    plot_x = plot.get("x", swept[0] if swept else "agent")
    if plot_x not in ordered:
        raise ConfigError(f"{where}: plot.x = {plot_x!r}: must be a grid key ({', '.join(ordered)})")
    metric = plot.get("metric", "crb_time_avg")
    if metric not in METRICS:
        raise ConfigError(f"{where}: plot.metric = {metric!r}: must be one of {', '.join(METRICS)}")
    spec = SweepSpec(name=name, source=source, base=scenario_to_dict(base), grid=ordered, episodes=episodes,
                     eval_episodes=eval_episodes, cpus=cpus, retries=retries, plot_x=plot_x, plot_metric=metric,
                     agent_specs=agent_specs)
    for trial in trials(spec):  # joint validity of the combinations and agent/beamformer compatibility
        _check_trial(spec, trial, where)
    return spec


def _check_trial(spec: SweepSpec, trial: Trial, where: str) -> None:
    from marl_isac.agents.spec import SCRIPTED_ROLES
    from marl_isac.beamforming.registry import make_beamformer

    with prefix_errors(f"{where}: grid combination {trial.name}: "):
        s = scenario_from_dict(trial.scenario)
        bf = trial.config["beamformer"] or s.beamformer.kind
        check_beamformer(s, bf, "grid.beamformer")  # the beamformer's own resource bounds (sdr: <= 32 antennas)
    agent = _parse_spec(spec.agent_specs[trial.config["agent"]])
    if SCRIPTED_ROLES.get(getattr(agent, "kind", ""), "uav") != "uav":
        raise ConfigError(f"{where}: grid.agent = {trial.config['agent']!r}: kind = {agent.kind!r} drives the BS, "
                          f"but grid.agent names the UAVs' policy")
    needs = getattr(agent, "action_dim", None)  # a learner spec declares its UAV action length; scripted ones adapt
    if needs is None:
        return
    # the environment's UAV action: (v_x, v_y), plus the AN power when the beamformer declares agent_power
    has = 3 if make_beamformer(bf).agent_power else 2
    if needs != has:
        raise ConfigError(f"{where}: grid.agent = {trial.config['agent']!r} (action = {agent.action!r}, "
                          f"{needs}-D) cannot run with beamformer {bf!r}, whose UAV action is {has}-D: action "
                          f"'velocity_power' needs a beamformer with agent-chosen power (mrt_power), 'velocity' any "
                          f"other")


def _parse_spec(text: str) -> Any:
    """An agent spec from its TOML text (through a temporary file: the spec loader reads paths)."""
    from marl_isac.agents.spec import load_agent_spec

    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "agent.toml"
        path.write_text(text)
        return load_agent_spec(path)


def trials(spec: SweepSpec) -> list[Trial]:
    """Every grid combination in file order (the last key varies fastest)."""
    keys = list(spec.grid)
    out = []
    for combo in itertools.product(*(spec.grid[k] for k in keys)):
        config = dict(zip(keys, combo, strict=True))
        overrides = {k: config[k] for k in spec.scenario_keys}
        scenario = scenario_to_dict(with_overrides(scenario_from_dict(spec.base), overrides)) if overrides \
            else spec.base
        out.append(Trial(config=config, scenario=scenario))
    return out


def tasks(spec: SweepSpec) -> list[Task]:
    """One :class:`~marl_isac.experiments.sweep.Task` of :func:`run_trial` per trial; everything a worker needs
    travels in its arguments (the scenario as a dict, the agent spec as text), so no file has to be shared."""
    return [Task(run_trial, dict(scenario=t.scenario, agent_spec=spec.agent_specs[t.config["agent"]],
                                 beamformer=t.config["beamformer"], seed=t.config["seed"], episodes=spec.episodes,
                                 eval_episodes=spec.eval_episodes), name=t.name, cpus=spec.cpus)
            for t in trials(spec)]


# ------------------------------------------------------------------------------------------------ one trial
def eval_seed(seed: int, episode: int) -> int:
    """The environment seed of evaluation episode ``episode`` of a trial with training seed ``seed`` (the same for
    every trial of that seed, so policies are compared on the same episodes)."""
    return EVAL_SEED + EVAL_STRIDE * seed + episode


def run_trial(scenario: dict, agent_spec: str, beamformer: str | None, seed: int, episodes: int,
              eval_episodes: int) -> dict[str, float]:
    """Train the UAV agent of ``agent_spec`` (a SAC spec: ``episodes`` episodes, no checkpoints) or take it as is
    (a scripted spec), then evaluate it deterministically on ``eval_episodes`` episodes with the BS on its fixed beam.

    Returns the mean time-averaged CRB (7a) over the evaluation episodes and its standard deviation (rad^2), the mean
    evaluation return of the UAVs and of the BS, and the SINR violations counted over all evaluation episodes.
    """
    from marl_isac.agents.spec import ScriptedSpec, load_agent_spec
    from marl_isac.envs.uav_isac import UavIsacEnv
    from marl_isac.evaluate import rollout, summarize
    from marl_isac.train import Trainer

    s = scenario_from_dict(scenario)
    with tempfile.TemporaryDirectory() as tmp:
        spec_path = Path(tmp) / "agent.toml"
        spec_path.write_text(agent_spec)
        agent = load_agent_spec(spec_path)
        env = UavIsacEnv(s, beamformer=beamformer)
        if isinstance(agent, ScriptedSpec):
            uav = agent.build()
            policies = {a: uav for a in env.uav_agents} | {"bs_0": load_agent_spec("bs_fixed").build()}
        else:
            trainer = Trainer([UavIsacEnv(s, beamformer=beamformer)], {"uav": str(spec_path), "bs": "bs_fixed"},
                              seed=seed, eval_every=0, checkpoint_every=0)
            trainer.fit(episodes, progress=False)
            if trainer.episode < episodes:  # Ctrl-C stopped training: this is no result
                raise KeyboardInterrupt
            policies = trainer.policies(0)
    summary = summarize([rollout(env, policies, eval_seed(seed, i)) for i in range(eval_episodes)])
    returns = summary["returns"]
    return {"crb_time_avg": summary["crb_time_avg"], "crb_time_avg_std": summary["crb_time_avg_std"],
            "return_uav": float(np.mean([returns[a] for a in env.uav_agents])), "return_bs": returns["bs_0"],
            "sinr_violations": summary["sinr_violations"]}


# ------------------------------------------------------------------------------------------------ results
def result_rows(spec: SweepSpec, results: Sequence[TrialResult]) -> list[dict[str, Any]]:
    """One row per trial: ``trial`` (its index), the configuration columns, then :data:`RESULT_COLUMNS` (metrics
    blank for a failed trial)."""
    rows = []
    for i, (trial, res) in enumerate(zip(trials(spec), results, strict=True)):
        row: dict[str, Any] = {"trial": i, **trial.config}
        metrics = res.value if res.ok else {}
        row.update({c: metrics.get(c, "") for c in RESULT_COLUMNS[:5]})
        row.update({"wall_s": round(res.wall_s, 3), "status": res.status, "error": res.error,
                    "attempts": res.attempts})
        rows.append(row)
    return rows


def plot_rows(spec: SweepSpec, rows: Sequence[Mapping[str, Any]], path: Path) -> Path:
    """The swept metric against ``plot.x``: one line per combination of the other keys (seeds averaged, bars one
    standard deviation over seeds); a categorical axis when ``x`` is not numeric. Failed trials are left out."""
    x_key, metric = spec.plot_x, spec.plot_metric
    others = [k for k in spec.columns if k not in (x_key, "seed")]
    xs = spec.grid[x_key]
    numeric = all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in xs)
    pos = {v: (float(v) if numeric else float(i)) for i, v in enumerate(xs)}
    fig = new_figure((5.5, 4.0), dpi=120)
    ax = fig.add_subplot()
    ok = [r for r in rows if r["status"] == "ok"]
    for combo in itertools.product(*(spec.grid[k] for k in others)):
        sel = [r for r in ok if all(r[k] == v for k, v in zip(others, combo, strict=True))]
        pts = []
        for v in xs:
            vals = [float(r[metric]) for r in sel if r[x_key] == v]
            if vals:
                pts.append((pos[v], float(np.mean(vals)), float(np.std(vals, ddof=1)) if len(vals) > 1 else 0.0))
        if not pts:
            continue
        label = ", ".join(f"{v}" for k, v in zip(others, combo, strict=True) if len(spec.grid[k]) > 1) or metric
        px, py, pe = (list(t) for t in zip(*pts, strict=True))
        ax.errorbar(px, py, yerr=pe, marker="o", capsize=3, label=label)
    if not numeric:
        ax.set_xticks([pos[v] for v in xs], [str(v) for v in xs])
    unit = " (rad$^2$)" if metric == "crb_time_avg" else ""
    ax.set_xlabel(x_key)
    ax.set_ylabel(f"{metric}{unit}")
    ax.set_title(f"sweep {spec.name}")
    if metric == "crb_time_avg" and ok and all(float(r[metric]) > 0 for r in ok):
        ax.ticklabel_format(axis="y", style="sci", scilimits=(0, 0))
    ax.grid(True, alpha=0.3)
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=8)
    return save_figure(fig, path)


def _check_stored(value: Any, path: Path, name: str) -> None:
    """A result ``--resume`` read back must be what :func:`run_trial` returns: the metrics of
    :data:`RESULT_COLUMNS` as finite numbers (the violation count an integer >= 0); else one ConfigError naming
    the file (a damaged or edited store)."""
    if not (isinstance(value, Mapping) and all(is_finite_number(value.get(c)) for c in RESULT_COLUMNS[:5])
            and isinstance(value["sinr_violations"], int) and value["sinr_violations"] >= 0):
        raise ConfigError(f"{path}: the stored result of trial {name!r} is not a sweep result (damaged or edited): "
                          f"delete it to run that trial again with --resume")


def summary_line(results: Sequence[TrialResult]) -> str:
    """``N trials: a ok, b failed (c resumed)``."""
    ok = sum(r.ok for r in results)
    resumed = sum(r.resumed for r in results)
    return f"{len(results)} trials: {ok} ok, {len(results) - ok} failed ({resumed} resumed)"


def run_sweep_file(path: str | Path, out: str | Path | None = None, backend: str = "process",
                   workers: int | None = None, address: str | None = None, resume: bool = False,
                   progress: bool = False, temp_dir: str | os.PathLike[str] | None = None
                   ) -> tuple[SweepSpec, list[TrialResult], Path]:
    """Load a sweep file and run it; write ``OUT/trials/*.json`` (each trial as it finishes), ``OUT/results.csv``,
    ``OUT/sweep.png`` and a copy of the file (``OUT/sweep.toml``). ``OUT`` defaults to ``sweeps/NAME``. Returns
    the spec, the results (in grid order) and ``OUT``."""
    from marl_isac.agents.spec import import_factories

    spec = load_sweep(path)
    for value, text in spec.agent_specs.items():  # the run starts: the factories the specs name are imported, once
        with prefix_errors(f"{spec.source}: grid.agent = {value!r}: "):
            import_factories(_parse_spec(text))
    out_dir = Path(out) if out is not None else Path("sweeps") / spec.name
    with DirectoryLock.acquire(out_dir, "sweep"):  # one sweep at a time writes OUT (a second is refused at once)
        store = out_dir / "trials"
        if not resume and ((out_dir / "results.csv").exists() or any(store.glob("*.json"))):
            raise FileExistsError(f"{out_dir} holds a sweep's results: pass --resume to continue it, or pick another "
                                  f"--out")
        (out_dir / "sweep.toml").write_text(spec.source.read_text())
        todo = tasks(spec)

        def check_resumed(i: int, res: TrialResult) -> None:  # called for the stored results before anything runs
            if res.resumed:
                _check_stored(res.value, store_path(store, todo[i]), res.name)

        results = run_sweep(todo, backend=backend, workers=workers, retries=spec.retries, store=store,
                            resume=resume, address=address, temp_dir=temp_dir, progress=progress,
                            on_result=check_resumed)
        rows = result_rows(spec, results)
        write_csv(out_dir / "results.csv", rows)
        plot_rows(spec, rows, out_dir / "sweep.png")
    return spec, results, out_dir
