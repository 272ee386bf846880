"""A study method of your own (docs/extending.md, example 4): every UAV hovers above a target.

A study file names methods by ``kind``; :func:`marl_isac.experiments.study.register_method` adds a kind: how a
declared method becomes one task per (setting, K) (``build``), its own TOML keys, and what it refuses at load time
(``check``). This kind, ``over_target``, flies every UAV to the point above target ``target`` (default 0), the UAVs
spread along x by the scenario's ``min_separation_m``, waits there and leaves in time to reach q_F; it takes the
key ``target``::

    [[method]]
    name = "over_target"
    kind = "over_target"
    target = 0

Run a study that names it from Python (the kind must be registered in the process that loads the file; the
process and Ray backends import this module in their workers, so it must be importable there too)::

    import my_study_method                       # registers "over_target"
    from marl_isac.experiments.study import load_study, run_study
    run_study("runs/over_target", load_study("examples/extending/my_study.toml"), backend="serial")
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np

from marl_isac.errors import ConfigError
from marl_isac.experiments.study import (
    Method,
    MethodKind,
    Setting,
    Study,
    Variant,
    fly,
    reachable_mask,
    register_method,
    task_name,
)
from marl_isac.experiments.sweep import Task


def hover_points(scenario: dict[str, Any], target: int) -> list[list[float]]:
    """The UAVs' points (m): above target ``target``, spread along x by ``min_separation_m``."""
    x, y = scenario["target"][target]["position_m"][:2]
    k = len(scenario["uav"])
    gap = float(scenario["scenario"]["min_separation_m"])
    return [[x + gap * (i - (k - 1) / 2), y] for i in range(k)]


def over_target_task(scenario: dict[str, Any], seeds: int, eval_episodes: int, target: int) -> dict[str, Any]:
    """The task (module level: the sweep backends pickle it by name): fly the plans on every seed's evaluation
    episodes; the value every study task returns (:func:`marl_isac.experiments.study.fly`), plus the points."""
    c0 = time.process_time()
    points = hover_points(scenario, target)
    out = fly(scenario, [{"kind": "hover_at", "point": p} for p in points], seeds, eval_episodes)
    return out | {"points": points, "cpu_s": time.process_time() - c0}


def _build(study: Study, setting: Setting, k: int, variant: Variant, out: Path) -> Task:
    """One task of this method at (setting, K): its arguments are all it needs (no file is shared)."""
    return Task(over_target_task, {"scenario": setting.scenario(k), "seeds": study.budget.seeds,
                                   "eval_episodes": study.budget.eval_episodes,
                                   "target": int(method_target(variant.method))},
                name=task_name(setting.name, k, variant.name))


def method_target(method: Method) -> Any:
    """The method's ``target`` key (0 when absent)."""
    return method.params.get("target", 0)


def _check(study: Study, setting: Setting, k: int, method: Method) -> None:
    """Refuse, when the study file is loaded, a bad ``target`` or a point the UAVs cannot reach and leave in time."""
    where = f"{study.source}: method {method.name!r} at K = {k} in setting {setting.name!r}"
    scenario = setting.scenario(k)
    target = method_target(method)
    if isinstance(target, bool) or not isinstance(target, int) or not 0 <= target < len(scenario["target"]):
        raise ConfigError(f"{where}: target = {target!r}: must be a target index in [0, {len(scenario['target'])})")
    sc = scenario["scenario"]
    for i, (px, py) in enumerate(hover_points(scenario, target)):
        inside = sc["area_x_m"][0] <= px <= sc["area_x_m"][1] and sc["area_y_m"][0] <= py <= sc["area_y_m"][1]
        if not inside or not reachable_mask(scenario, i, np.array([px]), np.array([py]))[0, 0]:
            raise ConfigError(f"{where}: uav[{i}] cannot hover at {[px, py]} (outside the area, or not reachable "
                              f"from q_I and back to q_F within the horizon)")


register_method("over_target", MethodKind(build=_build, keys=("target",), check=_check))
