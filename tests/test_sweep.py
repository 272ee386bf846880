"""The sweep API: every backend returns the tasks' results in order; bad backends are named."""

from __future__ import annotations

import pytest

from marl_isac.config import load_scenario, scenario_to_dict
from marl_isac.experiments import scripted_task
from marl_isac.sweep import Task, run_sweep


def _power(base: int, exponent: int) -> int:
    return base**exponent


def test_process_pool_matches_serial_in_order() -> None:
    tasks = [Task(_power, {"base": b, "exponent": 3}, name=str(b)) for b in range(7)]
    assert run_sweep(tasks, backend="serial") == [b**3 for b in range(7)]
    assert run_sweep(tasks, backend="process", workers=2) == [b**3 for b in range(7)]
    assert run_sweep([], backend="process") == []


def test_scripted_evaluations_are_identical_across_backends() -> None:
    paper = scenario_to_dict(load_scenario("paper"))
    tasks = [Task(scripted_task, dict(scenario=paper, beamformer=bf, policy="straight_line", episodes=1, seed=3))
             for bf in ("exact", "off")]
    serial = run_sweep(tasks, backend="serial")
    pooled = run_sweep(tasks, backend="process", workers=2)
    assert serial == pooled
    assert serial[0]["crb"][0] < 0.9 * serial[1]["crb"][0]


def test_unknown_backend_is_named() -> None:
    with pytest.raises(ValueError, match="backend = 'slurm': must be one of serial, process, ray"):
        run_sweep([Task(_power, {"base": 2, "exponent": 2})], backend="slurm")
