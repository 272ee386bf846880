"""``marl-isac study multi``: the CRB objective vs the number of UAVs K, for every method, through the sweep engine.

The study is data (``marl_isac/presets/studies/multi.toml``, docs/study.md): settings (a base scenario plus the
UAVs' start and end points per K), methods, the budget and the seeds, validated on load (:func:`load_study`; the
first problem is one :class:`~marl_isac.errors.ConfigError` line naming the field, its value and what is allowed).

Every method is a ``kind`` of :data:`METHOD_KINDS`, the one table that maps a declared method to the code that runs
it; a learned method maps its ``grouping`` through :data:`GROUPINGS` and each BS variant through
:data:`BS_VARIANTS` to the trainer's agent specs, so no method name is tested anywhere. What a method needs and
cannot have (an agent spec that does not exist, more UAVs than the best-response DP solves) is a ConfigError at
load time, never a stand-in.

The objective is the time-averaged (7a) of the scenario's ``[beamformer] objective`` over the N_u visited
positions, rad^2. Seed s (0 <= s < ``seeds``) is run s of every batched training (one
:class:`~marl_isac.train.Trainer` per method variant, setting and K, its runs trained in lockstep) and is scored on
the deterministic evaluation episodes ``eval_seed(s, i)`` (:func:`marl_isac.experiments.sweepfile.eval_seed`), the
same episodes for every method; error bars are the standard deviation over seeds. K = 0 is the BS alone: the
scenario of K = 1 with the UAV silent (beamformer ``off``: w_u = 0, so the CRB is the BS-only CRB of the same
physics path; a scenario cannot have zero UAVs).

One :class:`~marl_isac.experiments.sweep.Task` per (setting, K, method variant) goes through
:func:`marl_isac.experiments.sweep.run_sweep` (serial, process pool or Ray); :func:`run_study` then writes the
figures, ``summary.csv`` / ``summary.md`` / ``summary.json`` (claims checked against the numbers,
:mod:`marl_isac.experiments.study_report`) and a Rerun recording of the best learned method's episode at the
study's ``record`` point.
"""

from __future__ import annotations

import dataclasses
import json
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from importlib.resources import files
from pathlib import Path
from typing import Any

import numpy as np

from marl_isac.agents.oracle import MAX_FADING_SAMPLES
from marl_isac.config import load_scenario, read_toml, scenario_from_dict, scenario_to_dict, with_overrides
from marl_isac.errors import ConfigError, is_finite_number, not_a_regular_file, path_name, prefix_errors
from marl_isac.experiments.study_records import (
    BS_ONLY,
    BS_ONLY_VARIANT,
    BS_VARIANTS,
    SILENT_BEAMFORMER,
    Budget,
    Method,
    Setting,
    Study,
    StudyResult,
    Variant,
    best_learned,
)
from marl_isac.experiments.study_report import write_report
from marl_isac.experiments.sweep import Task, TrialResult, run_sweep, store_path, unwrap
from marl_isac.experiments.sweepfile import eval_seed, table_int
from marl_isac.limits import MAX_EPISODES, MAX_EVAL_EPISODES, MAX_SEEDS
from marl_isac.locks import DirectoryLock

#: The studies shipped with the package (``marl_isac/presets/studies/*.toml``).
STUDIES_DIR = Path(str(files("marl_isac.presets") / "studies"))
TOP_KEYS = ("name", "uav_counts", "seeds", "seed", "episodes", "warmup_steps", "eval_episodes", "bs_spec", "record",
            "oracle", "quick", "setting", "method")
BUDGET_KEYS = ("seeds", "episodes", "warmup_steps", "eval_episodes", "oracle")
ORACLE_KEYS = ("spacing", "n_fading", "max_sweeps", "hover_spacing", "window_m")
#: the ``[oracle]`` keys that the hover and the best-response tasks read (their task arguments)
HOVER_KEYS = ("spacing", "n_fading", "max_sweeps", "hover_spacing")
BEST_RESPONSE_KEYS = ("spacing", "n_fading", "max_sweeps", "window_m")
SETTING_KEYS = ("name", "title", "env", "set", "fleet", "episodes", "warmup_steps", "oracle")
#: the integer budget keys (top level, ``[quick]``, ``oracle``): (lowest, highest, default)
INT_LIMITS = {"seeds": (1, MAX_SEEDS, 3), "episodes": (1, MAX_EPISODES, 150),
              "warmup_steps": (0, 10_000_000, 1000), "eval_episodes": (1, MAX_EVAL_EPISODES, 3),
              "n_fading": (1, MAX_FADING_SAMPLES, 32), "max_sweeps": (1, 100, 6)}
MAX_UAVS_STUDY = 8


# ------------------------------------------------------------------------------------------------ method table
@dataclass(frozen=True)
class MethodKind:
    """What a method ``kind`` runs: ``build(study, setting, k, variant, out) -> Task``, its extra TOML keys (a
    non-learning kind finds their values in ``method.params``), and ``check(study, setting, k, method)`` raising
    :class:`ConfigError` when this installation cannot run it (or a value of its keys is wrong); ``learns``: its
    tasks train agents (the ``uav``, ``grouping`` and ``bs`` keys, as ``learn``'s)."""

    build: Callable[..., Task]
    keys: tuple[str, ...]
    check: Callable[..., None]
    learns: bool = False


#: grouping -> the trainer's ``agent_args`` for the UAVs: (uav spec, K) -> {group: spec}
GROUPINGS: dict[str, Callable[[Any, int], dict[str, Any]]] = {
    "shared": lambda spec, k: {"uav": spec},
    "per_uav": lambda spec, k: {f"uav_{i}": spec for i in range(k)},
}
# ------------------------------------------------------------------------------------------------ loading
def _str(data: Mapping[str, Any], key: str, where: str, default: Any = None) -> str:
    value = data.get(key, default)
    if not isinstance(value, str) or not value or not value.isprintable():  # a newline could forge output lines
        raise ConfigError(f"{where}{key} = {value!r}: must be a non-empty string (printable: no newlines or other "
                          "control characters)")
    return value


def _unknown(data: Mapping[str, Any], allowed: Sequence[str], where: str) -> None:
    bad = [k for k in data if k not in allowed]
    if bad:
        raise ConfigError(f"{where}{bad[0]}: unknown key; allowed keys: {', '.join(allowed)}")


def resolve_study(source: str | Path) -> Path:
    """A study file as given, or a shipped study by name (``"multi"`` -> ``presets/studies/multi.toml``)."""
    path = Path(source)
    if path.is_file():
        return path
    what = not_a_regular_file(path)
    if what is not None:  # it exists: say what it is, never read it
        raise ConfigError(f"study = {str(source)!r}: {what}, not a study TOML file")
    for cand in (STUDIES_DIR / path.name, STUDIES_DIR / f"{path.name}.toml"):
        if path.parent == Path(".") and cand.is_file():
            return cand
    names = sorted(p.stem for p in STUDIES_DIR.glob("*.toml"))
    raise ConfigError(f"study = {str(source)!r}: no such file, and not a shipped study (available: {', '.join(names)})")


def _budget(data: Mapping[str, Any], where: str, base: Budget | None = None) -> Budget:
    """The budget of ``data`` (keys absent from it: ``base``'s, or the defaults when there is no ``base``)."""
    d = dataclasses.asdict(base) if base else {}
    for key in ("seeds", "episodes", "warmup_steps", "eval_episodes"):
        if key in data or base is None:
            d[key] = table_int(data, key, where, *INT_LIMITS[key])
    oracle = data.get("oracle", {})
    if not isinstance(oracle, Mapping):
        raise ConfigError(f"{where}oracle = {oracle!r}: must be a table")
    _unknown(oracle, ORACLE_KEYS, f"{where}oracle.")
    metres = {"spacing": 1.0, "hover_spacing": None, "window_m": None}  # the other oracle keys: their defaults
    for key in (k for k in ORACLE_KEYS if k in oracle or base is None):  # in ORACLE_KEYS order: the first error
        if key in INT_LIMITS:
            d[key] = table_int(oracle, key, f"{where}oracle.", *INT_LIMITS[key])
            continue
        v = oracle.get(key, metres[key])  # None (absent) is allowed only where it is the default
        if (v is not None or metres[key] is not None) and not (is_finite_number(v) and v > 0):
            raise ConfigError(f"{where}oracle.{key} = {v!r}: must be a positive number of metres")
        d[key] = None if v is None else float(v)
    return Budget(**d)


def _point(value: Any, where: str) -> tuple[float, float]:
    if not isinstance(value, list) or len(value) != 2 or not all(is_finite_number(x) for x in value):
        raise ConfigError(f"{where} = {value!r}: must be two finite numbers [x, y] in metres")
    return float(value[0]), float(value[1])


def _setting(data: Any, where: str, uav_counts: Sequence[int]) -> Setting:
    if not isinstance(data, Mapping):
        raise ConfigError(f"{where}: must be a table ([[setting]])")
    _unknown(data, SETTING_KEYS, f"{where}.")
    name = path_name(f"{where}.name", data.get("name"))  # a part of its run directories' names
    title = _str(data, "title", f"{where}.", name)
    overrides = data.get("set", {})
    if not isinstance(overrides, Mapping):
        raise ConfigError(f"{where}.set = {overrides!r}: must be a table of scenario overrides")
    with prefix_errors(f"{where} ({name}): "):
        base = load_scenario(_str(data, "env", f"{where}."), dict(overrides))
    fleet_data = data.get("fleet", {})
    if not isinstance(fleet_data, Mapping):
        raise ConfigError(f"{where}.fleet = {fleet_data!r}: must be a table fleet.K = {{start_m, end_m}}")
    fleets: dict[int, tuple] = {}
    for key, entry in fleet_data.items():
        w = f"{where}.fleet.{key}"
        if not (isinstance(key, str) and key.isdigit() and 1 <= int(key) <= MAX_UAVS_STUDY):
            raise ConfigError(f"{w}: the key must be a number of UAVs in [1, {MAX_UAVS_STUDY}]")
        k = int(key)
        if not isinstance(entry, Mapping):
            raise ConfigError(f"{w} = {entry!r}: must be a table {{start_m = [[x, y], ...], end_m = [[x, y], ...]}}")
        _unknown(entry, ("start_m", "end_m"), f"{w}.")
        starts, ends = entry.get("start_m"), entry.get("end_m")
        for label, pts in (("start_m", starts), ("end_m", ends)):
            if not isinstance(pts, list) or len(pts) != k:
                raise ConfigError(f"{w}.{label} = {pts!r}: must list {k} points [x, y] (one per UAV)")
        fleets[k] = tuple((_point(s, f"{w}.start_m[{i}]"), _point(e, f"{w}.end_m[{i}]"))
                          for i, (s, e) in enumerate(zip(starts, ends, strict=True)))
    need = sorted({max(k, 1) for k in uav_counts} - set(fleets))
    if need:
        raise ConfigError(f"{where}.fleet.{need[0]}: missing; uav_counts needs the start and end points of "
                          f"{need[0]} UAV(s)" + (" (K = 0 flies the K = 1 fleet silently)" if need[0] == 1 else ""))
    episodes = table_int(data, "episodes", f"{where}.", *INT_LIMITS["episodes"][:2]) if "episodes" in data else None
    oracle = data.get("oracle", {})
    if not isinstance(oracle, Mapping):
        raise ConfigError(f"{where}.oracle = {oracle!r}: must be a table of oracle budget keys")
    checked = _budget({"oracle": dict(oracle)}, f"{where}.", Budget(1, 1, 0, 1, 1.0, 1, 1))  # validates them
    oracle_d = {k: getattr(checked, k) for k in oracle}
    warmup = (table_int(data, "warmup_steps", f"{where}.", *INT_LIMITS["warmup_steps"][:2])
              if "warmup_steps" in data else None)
    setting = Setting(name, title, scenario_to_dict(base), fleets, episodes, oracle_d, warmup)
    for k in uav_counts:  # each K's scenario must be valid (area, separation, reachability of q_F)
        with prefix_errors(f"{where}.fleet.{max(k, 1)} ({name}, K = {k}): "):
            scenario_from_dict(setting.scenario(k))
    return setting


def _method(data: Any, where: str, uav_counts: Sequence[int], settings: Sequence[str]) -> Method:
    if not isinstance(data, Mapping):
        raise ConfigError(f"{where}: must be a table ([[method]])")
    kind = data.get("kind")
    if kind not in METHOD_KINDS:
        raise ConfigError(f"{where}.kind = {kind!r}: must be one of {', '.join(METHOD_KINDS)}")
    mk = METHOD_KINDS[kind]
    _unknown(data, ("name", "label", "kind", "uavs", *mk.keys), f"{where}.")
    name = path_name(f"{where}.name", data.get("name"))  # a part of its run directories' names
    label = _str(data, "label", f"{where}.", name)
    uavs = data.get("uavs")
    table = uavs if isinstance(uavs, Mapping) else {} if uavs is None else {"*": uavs}
    uavs_t: dict[str, tuple[int, ...]] = {}
    for key, ks in table.items():
        w = f"{where}.uavs" + (f".{key}" if isinstance(uavs, Mapping) else "")
        if key != "*" and key not in settings:
            raise ConfigError(f"{w}: unknown setting; uavs is a list of K, or a table SETTING = [K, ...] over "
                              f"{', '.join(settings)}")
        if not isinstance(ks, list) or not ks or any(
                isinstance(k, bool) or not isinstance(k, int) or k not in uav_counts or k < 1 for k in ks):
            raise ConfigError(f"{w} = {ks!r}: must be a non-empty list of values of uav_counts >= 1 "
                              f"{[k for k in uav_counts if k >= 1]}")
        uavs_t[key] = tuple(ks)
    if not mk.learns:  # its own keys (MethodKind.keys) as given: its check validates them
        return Method(name, label, kind, uavs=uavs_t, params={key: data[key] for key in mk.keys if key in data})
    uav = _str(data, "uav", f"{where}.")
    grouping = data.get("grouping", "shared")
    if grouping not in GROUPINGS:
        raise ConfigError(f"{where}.grouping = {grouping!r}: must be one of {', '.join(GROUPINGS)}")
    bs = data.get("bs", ["fixed"])
    if (not isinstance(bs, list) or not bs or any(b not in BS_VARIANTS for b in bs) or len(set(bs)) != len(bs)):
        raise ConfigError(f"{where}.bs = {bs!r}: must be a non-empty list of distinct values from "
                          f"{', '.join(BS_VARIANTS)}")
    for b in bs:
        needs = BS_VARIANTS[b].flies
        if needs is not None and needs not in bs:
            raise ConfigError(f"{where}.bs = {bs!r}: {b!r} flies the UAVs trained in the {needs!r} variant; "
                              f"add {needs!r} to the list")
    from marl_isac.agents.spec import load_agent_spec

    with prefix_errors(f"{where} ({name}).uav: "):
        load_agent_spec(uav)
    return Method(name, label, kind, uav, grouping, tuple(bs), uavs_t)


def load_study(source: str | Path = "multi", quick: bool = False) -> Study:
    """Read and validate a study file (a path or a shipped name); ``quick`` applies its ``[quick]`` budget.

    Raises:
        ConfigError: the first problem, one line naming the field, its value and what is allowed (including a
            method this installation cannot run, e.g. an agent spec or the multi-UAV oracle it lacks).
    """
    path = resolve_study(source)
    data = read_toml(path)
    where = f"{path}: "
    _unknown(data, TOP_KEYS, where)
    name = path_name(f"{where}name", data.get("name", path.stem))
    counts = data.get("uav_counts", [0, 1, 2, 3])
    if (not isinstance(counts, list) or not counts or len(set(counts)) != len(counts)
            or any(isinstance(k, bool) or not isinstance(k, int) or not 0 <= k <= MAX_UAVS_STUDY for k in counts)):
        raise ConfigError(f"{where}uav_counts = {counts!r}: must be a non-empty list of distinct integers in "
                          f"[0, {MAX_UAVS_STUDY}]")
    counts = sorted(counts)
    seed = table_int(data, "seed", where, 0, 2**31 - 1, 0)
    budget = _budget(data, where)
    quick_data = data.get("quick", {})
    if not isinstance(quick_data, Mapping):
        raise ConfigError(f"{where}quick = {quick_data!r}: must be a table of budget keys")
    _unknown(quick_data, (*BUDGET_KEYS, "set"), f"{where}quick.")
    quick_budget = _budget({k: v for k, v in quick_data.items() if k != "set"}, f"{where}quick.", budget)
    quick_set = quick_data.get("set", {})
    if not isinstance(quick_set, Mapping):
        raise ConfigError(f"{where}quick.set = {quick_set!r}: must be a table of scenario overrides")
    bs_spec = _str(data, "bs_spec", where, "sac_bs")
    from marl_isac.agents.spec import load_agent_spec

    with prefix_errors(f"{where}bs_spec: "):
        load_agent_spec(bs_spec)
    settings_data = data.get("setting")
    if not isinstance(settings_data, list) or not settings_data:
        raise ConfigError(f"{where}setting: missing; give at least one [[setting]] table")
    settings = tuple(_setting(s, f"{where}setting[{i}]", counts) for i, s in enumerate(settings_data))
    quick_bases = []  # every setting's scenario with [quick].set on top of its own set (checked even when not quick)
    for s in settings:
        with prefix_errors(f"{where}quick.set (setting {s.name!r}): "):
            quick_bases.append(scenario_to_dict(with_overrides(scenario_from_dict(s.base), dict(quick_set))))
    dup = _duplicate([s.name for s in settings])
    if dup:
        raise ConfigError(f"{where}setting.name = {dup!r}: setting names must be distinct")
    methods_data = data.get("method")
    if not isinstance(methods_data, list) or not methods_data:
        raise ConfigError(f"{where}method: missing; give at least one [[method]] table")
    methods = tuple(_method(m, f"{where}method[{i}]", counts, [s.name for s in settings])
                    for i, m in enumerate(methods_data))
    dup = _duplicate([m.name for m in methods])
    if dup:
        raise ConfigError(f"{where}method.name = {dup!r}: method names must be distinct")
    record = data.get("record")
    rec: tuple[str, int] | None = None
    if record is not None:
        if not isinstance(record, Mapping):
            raise ConfigError(f"{where}record = {record!r}: must be a table {{setting = NAME, uavs = K}}")
        _unknown(record, ("setting", "uavs"), f"{where}record.")
        rs, rk = record.get("setting"), record.get("uavs")
        if rs not in [s.name for s in settings]:
            raise ConfigError(f"{where}record.setting = {rs!r}: must be one of {', '.join(s.name for s in settings)}")
        if rk not in counts or rk == 0:
            raise ConfigError(f"{where}record.uavs = {rk!r}: must be one of uav_counts >= 1 {[k for k in counts if k]}")
        rec = (rs, rk)
    if quick:  # the quick budget holds for every setting
        settings = tuple(dataclasses.replace(s, episodes=None, oracle={}, warmup_steps=None, base=b)
                         for s, b in zip(settings, quick_bases, strict=True))
    study = Study(name, path, tuple(counts), seed, bs_spec, rec, quick_budget if quick else budget, settings, methods)
    for m in methods:
        for s in settings:
            for k in counts:
                if m.runs_at(k, s.name):
                    METHOD_KINDS[m.kind].check(study, s, k, m)
    if rec is not None and not any(METHOD_KINDS[m.kind].learns and m.runs_at(rec[1], rec[0]) for m in methods):
        raise ConfigError(f"{where}record: no learned method runs at K = {rec[1]} to record")
    return study


def _duplicate(names: Sequence[str]) -> str | None:
    """The first name that repeats an earlier one, None if they are distinct."""
    return next((n for i, n in enumerate(names) if n in names[:i]), None)


# ------------------------------------------------------------------------------------------------ oracles
def oracle_budget(study: Study, setting: Setting) -> Budget:
    """The oracle tasks' budget in ``setting``: the study's, with the setting's own ``oracle`` keys."""
    return dataclasses.replace(study.budget, **setting.oracle)


def _check_oracle(study: Study, setting: Setting, k: int, method: Method) -> None:
    from marl_isac.agents.oracle import uav_lattice
    from marl_isac.agents.oracle_multi import MAX_UAVS

    where = f"{study.source}: method {method.name!r} (kind {method.kind!r}) at K = {k} in setting {setting.name!r}"
    if k > MAX_UAVS:
        raise ConfigError(f"{where}: the best-response DP (marl_isac.agents.oracle_multi) solves at most "
                          f"{MAX_UAVS} UAVs; restrict the method with uavs = [...]")
    b = oracle_budget(study, setting)
    scenario = scenario_from_dict(setting.scenario(k))
    try:
        for u in range(k):
            uav_lattice(scenario, b.spacing, u)
    except ValueError as exc:
        raise ConfigError(f"{where}: oracle.spacing = {b.spacing:g}: {exc}") from None
    if b.window_m is not None and b.window_m < b.spacing:
        raise ConfigError(f"{where}: oracle.window_m = {b.window_m:g}: must be at least oracle.spacing = "
                          f"{b.spacing:g} m")
    if b.hover_spacing is not None:
        ratio = b.hover_spacing / b.spacing
        if round(ratio) < 1 or abs(ratio - round(ratio)) > 1e-9 * ratio:
            raise ConfigError(f"{where}: oracle.hover_spacing = {b.hover_spacing:g}: must be a multiple (1, 2, "
                              f"...) of oracle.spacing = {b.spacing:g} m")


def _check_none(study: Study, setting: Setting, k: int, method: Method) -> None:
    return None  # learn: the specs were loaded with the method; the trainer checks their actions against the env


def reachable_mask(scenario: dict[str, Any], k: int, xs: np.ndarray, ys: np.ndarray) -> np.ndarray:
    """Lattice points (nx, ny) where UAV k can hover: q_I -> point -> q_F fits in the horizon at V_max (the
    norm of ``speed_norm``: per-axis max for "axis", Euclidean for "euclidean")."""
    sc = scenario["scenario"]
    n_slots = round(sc["horizon_s"] / sc["dt_s"])
    budget = n_slots * sc["v_max_mps"] * sc["dt_s"] + 1e-9
    gx, gy = np.meshgrid(xs, ys, indexing="ij")
    u = scenario["uav"][k]

    def reach(px: float, py: float) -> np.ndarray:
        dx, dy = np.abs(gx - px), np.abs(gy - py)
        return np.maximum(dx, dy) if sc["speed_norm"] == "axis" else np.hypot(dx, dy)

    return reach(*u["start_m"]) + reach(*u["end_m"]) <= budget


def hover_cells(scenario: dict[str, Any], k: int, xs: np.ndarray, ys: np.ndarray, hover_spacing: float | None
                ) -> np.ndarray:
    """The points (nx, ny) of UAV k's oracle lattice (axes xs, ys in m, anchored at its q_I) searched for its hover
    point: those it can reach and leave in time (:func:`reachable_mask`) and, with ``hover_spacing`` (m), only those
    at a multiple of it from q_I in x and y (a coarser search for a smaller budget)."""
    mask = reachable_mask(scenario, k, xs, ys)
    if hover_spacing is not None:
        x0, y0 = scenario["uav"][k]["start_m"]

        def on_grid(v: np.ndarray, origin: float) -> np.ndarray:
            r = (v - origin) / hover_spacing
            return np.abs(r - np.round(r)) < 1e-6

        mask &= on_grid(xs, x0)[:, None] & on_grid(ys, y0)[None, :]
    return mask


def hover_points(scenario: dict[str, Any], spacing: float, n_fading: int, max_sweeps: int,
                 hover_spacing: float | None = None) -> list[list[float]]:
    """Each UAV's hover point (m), coordinate-wise: starting from the midpoints of their straight lines, each UAV in
    turn takes the point of least expected objective (``oracle_multi.cost_grid``: the best-response DP's Monte Carlo,
    beamformer and objective; inf within the separation of another UAV) given the others standing at their points,
    among the points it can reach and leave in time (:func:`hover_cells`: only those are evaluated, in one batch);
    ``max_sweeps`` rounds or until no point moves (a UAV whose others have not moved since its last grid keeps its
    point without a new grid). For K = 1 this is the minimum of the single UAV's static cost grid over those
    points. ``spacing`` (m), ``n_fading``, ``hover_spacing`` (m): the study file's ``[oracle]`` keys
    (:data:`HOVER_KEYS`)."""
    from marl_isac.agents.oracle import uav_lattice
    from marl_isac.agents.oracle_multi import cost_grid

    s = scenario_from_dict(scenario)
    points = np.array([(np.asarray(u["start_m"], float) + np.asarray(u["end_m"], float)) / 2 for u in scenario["uav"]])
    seen: list[np.ndarray | None] = [None] * len(points)  # the others' points of each UAV's last grid
    for _ in range(max_sweeps):
        moved = False
        for k in range(len(points)):
            others = np.delete(points, k, axis=0)
            if seen[k] is not None and np.array_equal(seen[k], others):
                continue  # the same grid as last time: its point is already the minimum
            seen[k] = others
            lat = uav_lattice(s, spacing, k)
            cells = hover_cells(scenario, k, lat.xs, lat.ys, hover_spacing)
            grid = cost_grid(s, k, others, spacing=spacing, n_fading=n_fading, seed=0,
                             beamformer=s.beamformer.kind, cells=cells)
            p = np.array(_argmin_point(grid.values, cells, grid.xs, grid.ys))
            moved |= not np.allclose(p, points[k])
            points[k] = p
        if not moved:
            break
    return points.tolist()


def _argmin_point(cost: np.ndarray, mask: np.ndarray, xs: np.ndarray, ys: np.ndarray) -> list[float]:
    masked = np.where(mask, cost, np.inf)
    i, j = np.unravel_index(int(np.argmin(masked)), masked.shape)
    return [float(xs[i]), float(ys[j])]


def best_response_paths(scenario: dict[str, Any], spacing: float, n_fading: int, max_sweeps: int,
                        window_m: float | None = None) -> tuple[np.ndarray, float, dict[str, Any]]:
    """The best-response DP's paths (K, N_u, 2) m, its expected objective (rad^2) and its diagnostics (converged,
    sweeps, the objective after each sweep); for K = 1 (and no ``window_m``) it is the single-UAV DP optimum.
    ``spacing`` (m), ``n_fading``, ``max_sweeps``, ``window_m`` (m): the study file's ``[oracle]`` keys
    (:data:`BEST_RESPONSE_KEYS`)."""
    from marl_isac.agents.oracle_multi import best_response_oracle

    s = scenario_from_dict(scenario)
    res = best_response_oracle(s, spacing=spacing, n_fading=n_fading, seed=0, max_sweeps=max_sweeps,
                               beamformer=s.beamformer.kind, window_m=window_m)
    return (np.asarray(res.paths, dtype=float), float(res.expected_objective),
            {"converged": bool(res.converged), "sweeps": int(res.sweeps), "history": [float(x) for x in res.history]})


# ------------------------------------------------------------------------------------------------ tasks
def rollouts(scenario: dict[str, Any], policies: Sequence[Mapping[str, Any]], seeds: Sequence[int]
             ) -> list[dict[str, Any]]:
    """Fly copy c with the policies ``policies[c]`` (one per agent, deterministic) on the episode of seed
    ``seeds[c]``, all copies as one batch of :class:`~marl_isac.envs.vector.VectorUavIsacEnv` (one beamformer call
    per slot for every copy; copy c draws what a single env reset with ``seeds[c]`` draws, so each copy is the
    episode :func:`marl_isac.evaluate.rollout` flies). Returns per copy: ``crb`` the time-averaged (7a) objective
    (rad^2), ``violations`` the slots where the UAVs' AN pushed a CU below gamma (as ``rollout`` counts them),
    ``path`` (N_u, K, 2) m, and ``rho`` the BS parameter per slot (N_u,), None unless ``bs.beam = "param"``."""
    from marl_isac.envs.vector import VectorUavIsacEnv

    env = VectorUavIsacEnv(scenario_from_dict(scenario), num_envs=len(seeds))
    obs, infos = env.reset(seed=list(seeds))
    info = [infos["bs_0"]]
    while not env.done:
        actions = {a: np.stack([policies[c][a].act(obs[a][c], env.context(a, c), True) for c in range(len(seeds))])
                   for a in env.possible_agents}
        obs, _, _, _, infos = env.step(actions)
        info.append(infos["bs_0"])
    gamma_db = env.scenario.radio.sinr_threshold_db
    sinr = np.stack([np.asarray(i["sinr_db"]) for i in info], axis=1)  # (B, N_u, C)
    power = np.stack([np.asarray(i["uav_power_w"]) for i in info], axis=1)  # (B, N_u, K)
    violations = np.sum(np.any(sinr < gamma_db - 1e-6, axis=2) & np.any(power > 0, axis=2), axis=1)
    rho = np.stack([np.asarray(i["rho"]) for i in info], axis=1) if "rho" in info[0] else None
    crb, path = env.crb_history, env.trajectory[..., :2]  # (B, N_u), (N_u, B, K, 2)
    return [{"crb": float(np.mean(crb[c])), "violations": int(violations[c]), "path": path[:, c].tolist(),
             "rho": None if rho is None else rho[c].tolist()} for c in range(len(seeds))]


def _per_seed(flown: list[dict[str, Any]], seeds: int, eval_episodes: int) -> dict[str, Any]:
    """Copies ordered (seed, episode) -> per seed the mean objective, the episodes' values, the violations."""
    episodes = [[flown[s * eval_episodes + i]["crb"] for i in range(eval_episodes)] for s in range(seeds)]
    return {"crb": [float(np.mean(e)) for e in episodes], "episodes": episodes,
            "violations": int(sum(f["violations"] for f in flown))}


def _eval_seeds(seeds: int, eval_episodes: int) -> list[int]:
    """The evaluation episodes of every seed, (seed, episode) order: ``eval_seed(s, i)``."""
    return [eval_seed(s, i) for s in range(seeds) for i in range(eval_episodes)]


def fly(scenario: dict[str, Any], plans: Sequence[Mapping[str, Any]], seeds: int, eval_episodes: int
        ) -> dict[str, Any]:
    """Fly one scripted plan per UAV (``{"kind": "straight_line"}``, ``{"kind": "hover_at", "point": [x, y]}`` or
    ``{"kind": "follow", "path": [[x, y], ...]}``) with the BS on its fixed beam, every seed's evaluation episodes
    (``eval_seed(s, i)``, the episodes of every method) in one batch (:func:`rollouts`).

    Returns what every study task returns (and ``--resume`` checks): ``crb`` the per-seed mean objective (rad^2),
    ``episodes`` the per-seed lists of the episodes' values, ``violations`` the SINR violations of all of them, and
    ``path`` the first episode's (N_u, K, 2) m."""
    from marl_isac.agents.scripted import FixedBeam, FollowPath, HoverAt, StraightLine

    build = {"straight_line": lambda p: StraightLine(), "hover_at": lambda p: HoverAt(p["point"]),
             "follow": lambda p: FollowPath(np.asarray(p["path"]))}
    policies: dict[str, Any] = {f"uav_{k}": build[p["kind"]](p) for k, p in enumerate(plans)}
    policies["bs_0"] = FixedBeam(1.0)
    ep_seeds = _eval_seeds(seeds, eval_episodes)
    flown = rollouts(scenario, [policies] * len(ep_seeds), ep_seeds)
    return _per_seed(flown, seeds, eval_episodes) | {"path": flown[0]["path"]}


def straight_task(scenario: dict[str, Any], seeds: int, eval_episodes: int) -> dict[str, Any]:
    """Every UAV on its straight line q_I -> q_F (benchmark 2 of the paper, for K UAVs)."""
    c0 = time.process_time()
    out = fly(scenario, [{"kind": "straight_line"}] * len(scenario["uav"]), seeds, eval_episodes)
    return out | {"cpu_s": time.process_time() - c0}


def hover_task(scenario: dict[str, Any], budget: dict[str, Any], seeds: int, eval_episodes: int) -> dict[str, Any]:
    """Every UAV flies to its hover point (:func:`hover_points`), waits, and leaves in time to reach q_F."""
    t0, c0 = time.perf_counter(), time.process_time()
    points = hover_points(scenario, **budget)
    plan_s = time.perf_counter() - t0
    out = fly(scenario, [{"kind": "hover_at", "point": p} for p in points], seeds, eval_episodes)
    return out | {"points": points, "plan_wall_s": plan_s, "cpu_s": time.process_time() - c0}


def best_response_task(scenario: dict[str, Any], budget: dict[str, Any], seeds: int, eval_episodes: int
                       ) -> dict[str, Any]:
    """The best-response DP's paths (:func:`best_response_paths`), flown through the environment."""
    t0, c0 = time.perf_counter(), time.process_time()
    paths, expected, info = best_response_paths(scenario, **budget)
    plan_s = time.perf_counter() - t0
    out = fly(scenario, [{"kind": "follow", "path": p.tolist()} for p in paths], seeds, eval_episodes)
    return out | {"expected": expected, "plan_wall_s": plan_s, "oracle": info, "cpu_s": time.process_time() - c0}


def _with_warmup(spec: Any, warmup_steps: int) -> Any:
    """A learning spec with its warm-up replaced (capped at its buffer size); scripted specs as they are."""
    sac = getattr(spec, "sac", None)
    if sac is None or not hasattr(sac, "warmup_steps"):
        return spec
    return dataclasses.replace(spec, sac=dataclasses.replace(sac, warmup_steps=min(warmup_steps, sac.buffer_size)))


def _spec_data(source: str) -> dict[str, Any]:
    """An agent spec (a name or a path) as data, resolved (every field present): a learn task's arguments carry
    the specs' content, not their names, so a task whose spec file changed is a new task for ``--resume``."""
    from marl_isac.agents.spec import load_agent_spec
    from marl_isac.train import spec_to_dict

    return spec_to_dict(load_agent_spec(source))


def _spec(data: Mapping[str, Any]) -> Any:
    """The agent spec of a task argument (:func:`_spec_data`'s data)."""
    from marl_isac.agents.spec import spec_from_mapping

    return spec_from_mapping(data)


def learn_task(scenario: dict[str, Any], uav_spec: Mapping[str, Any], grouping: str, bs_spec: Mapping[str, Any],
               seed: int, seeds: int, episodes: int, warmup_steps: int, eval_episodes: int, out_dir: str,
               also: Sequence[Mapping[str, Any]] = ()) -> dict[str, Any]:
    """Train ``seeds`` runs of one batched trainer (UAV groups by ``grouping``, the BS by ``bs_spec``), then fly
    each run's deterministic policy on its seed's evaluation episodes.

    Returns per seed the mean objective (rad^2), the episodes' values, run 0's first evaluation path (N_u, K, 2)
    and its BS parameter rho per slot (N_u,), the training curves (per run and episode: the training episode's
    objective and the UAVs' mean return) and the training wall time (s). A finished checkpoint in ``out_dir`` is
    reused (only re-evaluated); one of a different job is refused.

    ``also``: further evaluations of the same trained UAVs (the BS variants that ``flies`` this one), each
    ``{"name", "scenario", "bs_spec", "learns"}``: the UAV policies flown in that scenario (the same but for its BS
    overrides) beside the BS of that spec; a scripted one (the per-slot BS oracle) as it is, a learning one
    (``learns``) first trained for ``episodes`` episodes (``warmup_steps`` of warm-up, the same seeds) beside the
    trained UAV policies, which fly frozen (``Trainer(..., frozen=...)``). Their results, keyed by name under
    ``"also"``, have the evaluation keys above (``crb``, ``episodes``, ``violations``, ``path``, ``rho``) and their
    own ``cpu_s``; a trained BS also its training ``curves`` (no run directory: it is trained again when the task
    is).
    """
    from marl_isac.train import open_run, spec_to_dict, start_run

    c0 = time.process_time()
    s = scenario_from_dict(scenario)
    uav = _with_warmup(_spec(uav_spec), warmup_steps)
    agents = GROUPINGS[grouping](uav, s.n_uavs) | {"bs": _with_warmup(_spec(bs_spec), warmup_steps)}
    out = Path(out_dir)
    if (out / "checkpoint.pt").exists():
        trainer = open_run(out)
        same_specs = {g: spec_to_dict(x) for g, x in trainer.specs.items()} == {
            g: spec_to_dict(x) for g, x in agents.items()}
        if [e.scenario for e in trainer.envs] != [s] * seeds or not same_specs:
            trainer.close()
            raise ValueError(f"{out} holds a different training job (scenario or agent specs): pick a new --out")
    else:
        trainer = start_run(out, [s] * seeds, None, agents, seed, force=True, eval_every=0,
                            checkpoint_every=max(episodes // 4, 1))
    try:
        trainer.fit(episodes, progress=False)
        if trainer.episode < episodes:  # Ctrl-C stopped training: no result
            raise KeyboardInterrupt
        train_wall = float(sum({int(r["episode"]): float(r["wall_s"]) for r in trainer.metrics}.values()))
        team = [trainer.policies(r) for r in range(seeds)]
        scored = _fly_team(scenario, team, eval_episodes)
        extra = {e["name"]: (_train_beside(e, trainer, episodes, warmup_steps, eval_episodes) if e.get("learns")
                             else _fly_beside(e, team, eval_episodes)) for e in also}
        curves = _curves(trainer)
    finally:
        trainer.close()
    cpu = time.process_time() - c0 - sum(v["cpu_s"] for v in extra.values())
    return scored | {"curves": curves, "train_wall_s": train_wall, "cpu_s": cpu} | ({"also": extra} if extra else {})


def _curves(trainer: Any) -> dict[str, list[list[float]]]:
    """A trainer's training curves: per run and episode, the episode's objective and the UAVs' mean return."""
    curves: dict[str, list[list[float]]] = {"crb": [[] for _ in range(trainer.n_runs)],
                                            "reward": [[] for _ in range(trainer.n_runs)]}
    for row in sorted(trainer.metrics, key=lambda x: (int(x["run"]), int(x["episode"]))):
        curves["crb"][int(row["run"])].append(float(row["crb_time_avg"]))
        curves["reward"][int(row["run"])].append(float(row["reward"]))
    return curves


def _train_beside(evaluation: Mapping[str, Any], trained: Any, episodes: int, warmup_steps: int,
                  eval_episodes: int) -> dict[str, Any]:
    """One of :func:`learn_task`'s ``also`` evaluations with a learning BS: ``evaluation["bs_spec"]`` trained for
    ``episodes`` episodes in ``evaluation["scenario"]`` beside the UAV groups of the finished trainer ``trained``,
    frozen (each run's UAVs fly that run's trained policy), then every run flown on its seed's evaluation
    episodes; with the training curves."""
    from marl_isac.train import Trainer, make_envs

    t0, c0 = time.perf_counter(), time.process_time()
    bs = _with_warmup(_spec(evaluation["bs_spec"]), warmup_steps)
    uavs = {name: source for name, source in trained.agent_args.items() if name != "bs"}
    envs = make_envs([scenario_from_dict(evaluation["scenario"])] * trained.n_runs, None)
    staged = Trainer(envs, uavs | {"bs": bs}, seed=trained.seed, eval_every=0,
                     frozen={g.name: g.learner for g in trained.groups})
    staged.fit(episodes, progress=False)
    train_wall = time.perf_counter() - t0
    scored = _fly_team(evaluation["scenario"], [staged.policies(r) for r in range(staged.n_runs)], eval_episodes)
    return scored | {"curves": _curves(staged), "train_wall_s": train_wall, "cpu_s": time.process_time() - c0,
                     "wall_s": time.perf_counter() - t0}


def _fly_team(scenario: dict[str, Any], team: Sequence[Mapping[str, Any]], eval_episodes: int) -> dict[str, Any]:
    """Run s's policies ``team[s]`` on seed s's evaluation episodes, all in one batch: per seed the mean objective,
    the episodes' values, the violations (:func:`_per_seed`), and run 0's first path and BS parameter rho."""
    ep_seeds = _eval_seeds(len(team), eval_episodes)
    flown = rollouts(scenario, [team[c // eval_episodes] for c in range(len(ep_seeds))], ep_seeds)
    return _per_seed(flown, len(team), eval_episodes) | {"path": flown[0]["path"], "rho": flown[0]["rho"]}


def _fly_beside(evaluation: Mapping[str, Any], team: Sequence[Mapping[str, Any]], eval_episodes: int
                ) -> dict[str, Any]:
    """One of :func:`learn_task`'s ``also`` evaluations: every run's UAV policies with the BS of
    ``evaluation["bs_spec"]`` in ``evaluation["scenario"]``, on the same evaluation episodes."""
    t0, c0 = time.perf_counter(), time.process_time()
    bs = _spec(evaluation["bs_spec"]).build()
    scored = _fly_team(evaluation["scenario"], [{**t, "bs_0": bs} for t in team], eval_episodes)
    return scored | {"cpu_s": time.process_time() - c0, "wall_s": time.perf_counter() - t0}


def _build_scripted(task_fn: Callable[..., dict[str, Any]], oracle_keys: Sequence[str] = ()) -> Callable[..., Task]:
    """A scripted method's task builder: ``task_fn(scenario, seeds, eval_episodes[, budget])``, ``budget`` the
    setting's values of exactly the ``oracle_keys`` the task reads (so that a key it does not read, or the training
    budget, never changes its arguments: ``--resume`` keeps its result)."""
    def build(study: Study, setting: Setting, k: int, variant: Variant, out: Path) -> Task:
        kwargs: dict[str, Any] = {"scenario": setting.scenario(k), "seeds": study.budget.seeds,
                                  "eval_episodes": study.budget.eval_episodes}
        if oracle_keys:
            b = oracle_budget(study, setting)
            kwargs["budget"] = {key: getattr(b, key) for key in oracle_keys}
        return Task(task_fn, kwargs, name=task_name(setting.name, k, variant.name))
    return build


def _variant_scenario(setting: Setting, k: int, bs: str) -> dict[str, Any]:
    """The scenario (as data) of K UAVs in ``setting`` with BS variant ``bs``'s overrides."""
    scen = setting.scenario(k)
    overrides = BS_VARIANTS[bs].overrides
    return scenario_to_dict(with_overrides(scenario_from_dict(scen), overrides)) if overrides else scen


def _build_learn(study: Study, setting: Setting, k: int, variant: Variant, out: Path) -> Task:
    """The training task of ``variant``, which also evaluates every variant of the method that flies its UAVs
    (``BsVariant.flies``)."""
    m, b = variant.method, study.budget
    bs = BS_VARIANTS[variant.bs].spec or study.bs_spec
    name = task_name(setting.name, k, variant.name)
    also = [{"name": Variant(m, o).name, "scenario": _variant_scenario(setting, k, o),
             "bs_spec": _spec_data(BS_VARIANTS[o].spec or study.bs_spec), "learns": BS_VARIANTS[o].learns}
            for o in m.bs if BS_VARIANTS[o].flies == variant.bs]
    return Task(learn_task, dict(scenario=_variant_scenario(setting, k, variant.bs), uav_spec=_spec_data(m.uav),
                                 grouping=m.grouping, bs_spec=_spec_data(bs), seed=study.seed, seeds=b.seeds,
                                 episodes=setting.episodes or b.episodes,
                                 warmup_steps=b.warmup_steps if setting.warmup_steps is None else setting.warmup_steps,
                                 eval_episodes=b.eval_episodes, out_dir=str(out / "runs" / name), also=also),
                name=name)


#: method kind -> how it runs (the one table from declared methods to code)
METHOD_KINDS: dict[str, MethodKind] = {
    "straight_line": MethodKind(_build_scripted(straight_task), (), _check_none),
    "hover": MethodKind(_build_scripted(hover_task, HOVER_KEYS), (), _check_oracle),
    "best_response": MethodKind(_build_scripted(best_response_task, BEST_RESPONSE_KEYS), (), _check_oracle),
    "learn": MethodKind(_build_learn, ("uav", "grouping", "bs"), _check_none, learns=True),
}
def register_method(name: str, kind: MethodKind) -> None:
    """Add the method kind ``name`` to :data:`METHOD_KINDS`, before :func:`load_study` reads a file that names it
    (docs/extending.md). A name already taken is refused: a study's rows must not change meaning silently.

    Raises:
        ValueError: ``name`` is not an identifier or is taken, or ``kind`` is not a :class:`MethodKind`.
    """
    if not isinstance(name, str) or not name.isidentifier():
        raise ValueError(f"method kind {name!r}: must be an identifier (letters, digits, underscores)")
    if name in METHOD_KINDS:
        raise ValueError(f"method kind {name!r}: already registered (kinds: {', '.join(METHOD_KINDS)})")
    if not isinstance(kind, MethodKind):
        raise ValueError(f"method kind {name!r}: {kind!r} is not a MethodKind(build, keys, check, learns)")
    METHOD_KINDS[name] = kind


def task_name(setting: str, k: int, variant: str) -> str:
    """``SETTING/kK/VARIANT``: the name of a trial (and of its run directory)."""
    return f"{setting}-k{k}-{variant}"


def study_tasks(study: Study, out: Path) -> list[tuple[tuple[str, int, str], Task]]:
    """Every (setting, K, variant) of the study and its task, the longest first (so that no long task starts last):
    the best-response DPs, then the learners, then hover and the rest, each by K from the largest; K = 0 is one
    BS-only task per setting."""
    jobs: list[tuple[tuple[str, int, str], Task]] = []
    for s in study.settings:
        for k in study.uav_counts:
            variants = [BS_ONLY_VARIANT] if k == 0 else [v for v in study.variants() if v.method.runs_at(k, s.name)
                                                          and BS_VARIANTS[v.bs].flies is None]
            jobs += [((s.name, k, v.name), METHOD_KINDS[v.method.kind].build(study, s, k, v, out)) for v in variants]
    rank = {best_response_task: 0, learn_task: 1, hover_task: 2}
    return sorted(jobs, key=lambda j: (rank.get(j[1].fn, 3), -j[0][1]))


# ------------------------------------------------------------------------------------------------ driver
def run_study(out: str | Path, study: Study, backend: str = "process", workers: int | None = None,
              resume: bool = False, progress: bool = True) -> dict[str, Any]:
    """Run every task of ``study`` through the sweep engine (results stored in ``OUT/trials`` as they finish;
    ``resume`` reuses them), then write the figures, ``summary.csv`` / ``summary.md`` / ``summary.json`` and, with
    a ``record`` point in the study, ``OUT/multi_uav.rrd``. Returns the summary as a dict."""
    out = Path(out).resolve()  # absolute: tasks may run on other Ray nodes
    _import_factories(study)  # the run starts: the factories its specs name are imported, once
    with DirectoryLock.acquire(out, "study"):  # one study at a time writes OUT (a second is refused at once)
        return _run_study(out, study, backend, workers, resume, progress)


def _import_factories(study: Study) -> None:
    """Import and check the network factories of every spec the study's learners use (once, before any task)."""
    from marl_isac.agents.spec import import_factories

    for m in study.methods:
        if METHOD_KINDS[m.kind].learns:
            with prefix_errors(f"{study.source}: method {m.name!r}: "):
                import_factories(m.uav)
                if any(BS_VARIANTS[b].learns for b in m.bs):
                    import_factories(study.bs_spec)


def _run_study(out: Path, study: Study, backend: str, workers: int | None, resume: bool, progress: bool
               ) -> dict[str, Any]:
    t0 = time.perf_counter()
    jobs = study_tasks(study, out)

    def check_resumed(i: int, r: TrialResult) -> None:  # called for the stored results before anything runs
        if r.resumed:
            task = jobs[i][1]
            _check_stored(r.value, task, store_path(out / "trials", task))

    results = run_sweep([t for _, t in jobs], backend=backend, workers=workers, store=out / "trials", resume=resume,
                        progress=progress, shared_dirs=[out / "runs"] if backend == "ray" else (),
                        on_result=check_resumed)
    values = unwrap(results)
    (out / "study.toml").write_text(study.source.read_text())
    rows: dict[tuple[str, int, str], dict[str, Any]] = {}
    walls: dict[tuple[str, int, str], float] = {}
    for (key, _), v, r in zip(jobs, values, results, strict=True):
        rows[key], walls[key] = v, r.wall_s
        for name, flown in v.get("also", {}).items():  # the variants evaluated on this task's trained UAVs
            rows[(key[0], key[1], name)], walls[(key[0], key[1], name)] = flown, flown["wall_s"]
    res = StudyResult(study, rows, walls)
    wall = time.perf_counter() - t0
    recording = record_best(out, res, out / "multi_uav.rrd") if study.record is not None else None
    summary = write_report(out, res, wall, recording)
    (out / "raw.json").write_text(json.dumps({"/".join(map(str, k)): v for k, v in res.values.items()}))
    return summary


def _finite_array(x: Any, ndim: int) -> bool:
    try:
        a = np.asarray(x, dtype=float)
    except (TypeError, ValueError):
        return False
    return a.ndim == ndim and bool(np.all(np.isfinite(a)))


def _evaluation_ok(value: Any, seeds: int | None) -> bool:
    """Whether ``value`` has an evaluation's keys: per-seed positive finite CRBs (``seeds`` of them unless None),
    per-episode CRBs, a path (N_u, K, 2) and a non-negative violation count."""
    if not isinstance(value, Mapping):
        return False
    crb, violations = value.get("crb"), value.get("violations")
    return (_finite_array(crb, 1) and bool(np.all(np.asarray(crb, dtype=float) > 0))
            and (seeds is None or len(crb) == seeds) and _finite_array(value.get("episodes"), 2)
            and _finite_array(value.get("path"), 3) and isinstance(violations, int)
            and not isinstance(violations, bool) and violations >= 0)


def _check_stored(value: Any, task: Task, path: Path) -> None:
    """A result ``--resume`` read back must have the shape a study task returns (per-seed positive finite CRBs,
    per-episode CRBs, a path (N_u, K, 2), a violation count, and for learned methods finite curves); else one
    ConfigError naming the file (a damaged or edited store)."""
    seeds = task.kwargs.get("seeds")
    v = value if isinstance(value, Mapping) else {}
    ok = _evaluation_ok(value, seeds)
    if ok and "also" in v:  # the variants evaluated on the task's trained UAVs: the same evaluation keys
        ok = isinstance(v["also"], Mapping) and all(_evaluation_ok(a, seeds) for a in v["also"].values())
    if ok and "curves" in v:
        curves = v["curves"]
        ok = isinstance(curves, Mapping) and all(
            isinstance(curves.get(k), list) and all(_finite_array(c, 1) for c in curves[k]) for k in ("crb", "reward"))
    if not ok:
        raise ConfigError(f"{path}: the stored result of {task.name!r} is not a study result (damaged or edited): "
                          f"delete it to run that task again with --resume")


def record_best(out: Path, res: StudyResult, path: Path) -> dict[str, Any] | None:
    """Record run 0 of the best learned variant with a run directory of its own at the study's ``record`` point: its
    scene and one deterministic evaluation episode (seed 0's first). Returns what was recorded (variant, objective,
    path)."""
    from marl_isac.train import open_run
    from marl_isac.viz.rerun import RerunRecorder, record_evaluation_episode

    assert res.study.record is not None
    setting, k = res.study.record
    variant = best_learned(res, setting, k, own_run=True)
    if variant is None:
        return None
    trainer = open_run(out / "runs" / task_name(setting, k, variant), lock=False)
    try:
        with RerunRecorder(path) as rec:
            rec.log_scene(trainer.envs[0])
            crb = record_evaluation_episode(rec, trainer, seed=eval_seed(0, 0))
    finally:
        trainer.close()
    return {"setting": setting, "uavs": k, "variant": variant, "crb_time_avg": crb, "path": str(path)}


#: the records (:mod:`~marl_isac.experiments.study_records`) are this module's names too
__all__: Sequence[str] = ["BS_ONLY", "BS_ONLY_VARIANT", "BS_VARIANTS", "GROUPINGS", "METHOD_KINDS", "SILENT_BEAMFORMER",
                          "Budget", "Method", "MethodKind", "Setting", "Study", "StudyResult", "Variant",
                          "best_learned", "fly", "load_study", "register_method", "run_study", "study_tasks"]
