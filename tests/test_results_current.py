"""The committed Sec. IV results (``docs/results/``) still match the code: the deterministic rows recomputed.

The scripted methods (no UAV, benchmark 2 = straight line + Algorithm 1, benchmark 3 = straight line + MRT) are
fixed policies evaluated on fixed seeds, so ``marl-isac reproduce`` must give exactly the committed
``summary.csv`` numbers for them; a change of the physics, of the beamformers or of the seeding that moves them
means the committed results (and the README's table) are out of date: run ``marl-isac reproduce --out
docs/results`` again. The default run recomputes the default sweep point (seconds); ``-m slow`` every point and
the DP oracle's row at the default point. The learned rows are not recomputed here (hours of training); their
provenance (commit, package versions) is in ``summary.md``.
"""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import pytest

from marl_isac.config import load_scenario, scenario_to_dict
from marl_isac.experiments.reproduction import EVAL_SEED, ReproduceConfig, oracle_task, scripted_task, sweep_points

RESULTS = Path(__file__).resolve().parents[1] / "docs" / "results"
SCRIPTED = {"no_uav": "off", "bm2_straight_opt": "exact", "bm3_straight_mrt": "mrt"}  # as reproduce() runs them
RTOL = 1e-9  # the rows are deterministic; only the last bits of floating-point sums may differ between machines


def _committed() -> dict[tuple[str, str], float]:
    with (RESULTS / "summary.csv").open() as fh:
        return {(r["method"], r["point"]): float(r["crb_mean"]) for r in csv.DictReader(fh)}


def _scenarios() -> dict[str, dict]:
    cfg = ReproduceConfig()
    base = load_scenario(cfg.scenario)
    points, _ = sweep_points(cfg, base)
    return {k: scenario_to_dict(p.scenario(base)) for k, p in points.items()}


def _check_scripted(points: list[str]) -> None:
    committed, scen, cfg = _committed(), _scenarios(), ReproduceConfig()
    for k in points:
        for method, beamformer in SCRIPTED.items():
            got = float(np.mean(scripted_task(scen[k], beamformer, "straight_line", cfg.eval_episodes,
                                              EVAL_SEED)["crb"]))
            assert got == pytest.approx(committed[(method, k)], rel=RTOL), (
                f"{method} at {k}: the code gives {got:.10e}, docs/results/summary.csv has "
                f"{committed[(method, k)]:.10e}: regenerate the results (marl-isac reproduce --out docs/results)")


def test_committed_results_cover_every_point_and_method() -> None:
    committed = _committed()
    points = set(_scenarios())
    for method in (*SCRIPTED, "oracle", "proposed_exact", "bm4_traj_mrt"):
        assert {k for m, k in committed if m == method} == points, method
    assert all(np.isfinite(v) and 1e-5 < v < 1e-2 for v in committed.values())
    md = (RESULTS / "summary.md").read_text()
    assert "## Provenance" in md and "| commit |" in md  # what produced them


def test_committed_scripted_rows_match_the_code_at_the_default_point() -> None:
    _check_scripted(["default"])


@pytest.mark.slow
def test_committed_scripted_rows_match_the_code_at_every_point() -> None:
    _check_scripted(sorted(_scenarios()))


@pytest.mark.slow
def test_committed_oracle_row_matches_the_code_at_the_default_point() -> None:
    cfg = ReproduceConfig()
    got = float(np.mean(oracle_task(_scenarios()["default"], cfg.oracle_spacing, cfg.oracle_fading,
                                    cfg.eval_episodes, EVAL_SEED)["crb"]))
    assert got == pytest.approx(_committed()[("oracle", "default")], rel=1e-9)
