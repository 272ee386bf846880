"""The short version of benchmarks/soak.py: a few thousand env steps of random, bang-bang and adversarial actions
over every envs/*.toml x beamformer, with zero violations of speed, area, arrival (7e), separation and finiteness.

The default run flies every action policy on every scenario with beamformer off (the safety filter does not depend
on the beamformer), a whole episode of exact / mrt / mrt_power and a few slots of crb_fast and sdr (sdr where a slot
costs well under a second); ``pytest -m slow`` adds every scenario x beamformer for two whole episodes each."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path
from types import ModuleType

import numpy as np
import pytest

from marl_isac.config import ENVS_DIR, load_scenario

SOAK_PATH = Path(__file__).resolve().parents[1] / "benchmarks" / "soak.py"


def _load_soak() -> ModuleType:
    spec = importlib.util.spec_from_file_location("marl_isac_soak", SOAK_PATH)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up while the class is built
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def soak() -> ModuleType:
    return _load_soak()


def _check(soak: ModuleType, rows: list, whole_episodes: bool) -> None:
    """No violation in any row; whole episodes arrive exactly at q_F; multi-UAV rows that flew the adversaries met
    the separation bound (binding, and it held)."""
    for r in rows:
        assert r.violations == 0, soak.format_row(r)
        assert r.nonfinite == 0 and r.speed_excess <= 1e-12 * r.v_max and r.area_excess <= 0.0
        if whole_episodes and r.beamformer != "sdr":
            assert r.episodes >= 2 and r.arrival_error == 0.0  # q_F exactly, every episode
        if whole_episodes and r.scenario != "paper" and r.beamformer != "sdr":
            # the adversaries really pushed the UAVs together: separation was binding, and it held
            assert r.min_separation - 1e-9 <= r.min_sep <= r.min_separation + 1e-6, soak.format_row(r)
            assert r.statuses.get("projected", 0) > 0


def test_short_soak_has_no_violation(soak: ModuleType) -> None:
    """Every policy (7 episodes) on every scenario with beamformer off; at least one episode of exact / mrt /
    mrt_power, two slots of crb_fast on every scenario, one slot of sdr on those with at most two targets."""
    paths = sorted(ENVS_DIR.glob("*.toml"))
    n_slots = {p.stem: load_scenario(p).n_slots for p in paths}
    policies = len(soak.POLICIES)
    off = [row for p in paths for row in soak.soak(policies * n_slots[p.stem], seed=1, scenarios=[p],
                                                   beamformers=("off",))]
    assert [(r.scenario, r.episodes) for r in off] == [(s, policies) for s in n_slots]  # every policy ran
    _check(soak, off, whole_episodes=True)
    rows = [row for k in ("exact", "mrt", "mrt_power") for row in soak.soak(sum(n_slots.values()), seed=2,
                                                                             beamformers=(k,))]
    assert all(r.episodes >= 1 and r.arrival_error == 0.0 for r in rows)  # a whole episode each
    rows += soak.soak(2 * len(paths), seed=3, beamformers=("crb_fast",))
    rows += soak.soak(4, seed=4, beamformers=("sdr",), sdr_share=1.0,
                      scenarios=[p for p in paths if load_scenario(p).n_targets <= 2])
    pairs = {(r.scenario, r.beamformer) for r in rows}
    assert ("two_uav_two_target", "exact") not in pairs  # ... with the beamformers that apply to it
    assert {("paper", k) for k in ("exact", "sdr", "mrt", "mrt_power", "crb_fast")} <= pairs
    assert {s for s, k in pairs if k in ("mrt", "crb_fast")} == set(n_slots)
    _check(soak, rows, whole_episodes=False)


@pytest.mark.slow
def test_soak_has_no_violation(soak: ModuleType) -> None:
    """Every scenario x beamformer for at least two whole episodes (sdr: a few slots; about a minute)."""
    rows = soak.soak(4000, seed=1, sdr_share=0.01)
    pairs = {(r.scenario, r.beamformer) for r in rows}
    scenarios = {p.stem for p in ENVS_DIR.glob("*.toml")}
    assert {s for s, _ in pairs} == scenarios  # every scenario ran ...
    assert ("two_uav_two_target", "exact") not in pairs  # ... with the beamformers that apply to it
    assert {("paper", k) for k in ("exact", "sdr", "mrt", "mrt_power", "off")} <= pairs
    assert sum(r.steps for r in rows) >= 3900
    _check(soak, rows, whole_episodes=True)


def test_soak_detects_violations(soak: ModuleType) -> None:
    """The checks can fail: a collision, a speed excess and a missed goal are reported."""
    row = soak.SoakRow("x", "off", min_separation=5.0, v_max=1.0, min_sep=4.0, episodes=1, arrival_error=0.0)
    assert row.violations == 1
    row.min_sep, row.speed_excess, row.arrival_error = 6.0, 1e-6, 0.5
    assert row.violations == 2
    assert soak._count_nonfinite({"a": np.array([1.0, np.nan]), "b": [np.inf, 2.0], "c": "text"}) == 2  # noqa: SLF001
    assert soak._pair_distance_along(np.array([[0.0, 0.0], [10.0, 0.0]]),  # noqa: SLF001 - they cross mid-slot
                                     np.array([[10.0, 0.0], [0.0, 0.0]])) == 0.0


def test_soak_cli_prints_table(soak: ModuleType, capsys: pytest.CaptureFixture[str]) -> None:
    assert soak.main(["--steps", "200", "--only", "two_uav", "--beamformers", "mrt,off"]) == 0
    out = capsys.readouterr().out
    assert "all checks passed" in out
    assert out.count("two_uav") >= 4  # two scenarios match, two beamformers each
    with pytest.raises(SystemExit):
        soak.main(["--steps", "0"])
