"""The reproduction at a smoke budget: every figure and summary file is produced and well formed."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest

from marl_isac.cli import main
from marl_isac.config import load_scenario
from marl_isac.experiments.reproduction import METHOD_ORDER, ReproduceConfig, evaluate_claims, sweep_points
from marl_isac.viz.figures import FIGURES

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def test_sweep_points_share_the_default_point() -> None:
    cfg = ReproduceConfig()
    points, sweeps = sweep_points(cfg, load_scenario("paper"))
    assert len(points) == 1 + 4 + 3 + 4  # 10 W, L = 8 and 10 dB are the paper's default point
    for sweep in ("power", "antennas", "sinr"):
        assert "default" in [k for _, k in sweeps[sweep]]
    s = points["power=2"].scenario(load_scenario("paper"))
    assert s.uavs[0].power_w == pytest.approx(2.0, rel=1e-12)


def test_claims_are_judged_from_the_numbers() -> None:
    sweeps = {"power": [(2.0, "p2"), (6.0, "p6"), (10.0, "default")], "antennas": [(4, "a4"), (8, "default")],
              "sinr": [(0.0, "s0"), (10.0, "default")]}
    crb = {("proposed_exact", "default"): [4.6], ("no_uav", "default"): [5.6], ("bm2_straight_opt", "default"): [4.8],
           ("bm3_straight_mrt", "default"): [4.9], ("bm4_traj_mrt", "default"): [4.5], ("oracle", "default"): [4.55],
           ("proposed_exact", "p2"): [5.4], ("proposed_exact", "p6"): [4.8], ("proposed_exact", "a4"): [5.0],
           ("proposed_exact", "s0"): [4.7],
           ("bm2_straight_opt", "p2"): [5.45], ("bm3_straight_mrt", "p2"): [5.5], ("bm4_traj_mrt", "p2"): [5.41],
           ("bm2_straight_opt", "s0"): [4.5], ("bm4_traj_mrt", "s0"): [4.3]}
    claims = {c["claim"]: c for c in evaluate_claims(crb, sweeps, {})}
    holds = {k: c["holds"] for k, c in claims.items()}
    assert holds["proposed reduces the time-averaged CRB by over 10% vs no UAV"]
    # below benchmark 2 at the default point (4.6 < 4.8) and at p2 (5.4 < 5.45), but not at s0 (4.7 > 4.5)
    assert not holds["proposed below benchmark 2 (shortest path + Alg. 1) at every sweep point"]
    assert "not at s0" in claims["proposed below benchmark 2 (shortest path + Alg. 1) at every sweep point"]["numbers"]
    assert holds["proposed below benchmark 3 (shortest path + MRT) at every sweep point"]
    assert not holds["proposed below benchmark 4 (trajectory + MRT power) at every sweep point"]
    assert holds["(beyond the paper) proposed within 2% of the DP oracle"]
    assert holds["proposed CRB decreasing in P_um"]
    assert not holds["proposed CRB increasing in gamma"]
    assert holds["proposed CRB saturates in P_um (smaller gains at high power)"]
    # gaps at 2 W: 0.05, 0.1, 0.01; at 10 W: 0.2, 0.3, -0.1 -> benchmark 4's gap shrinks
    assert not holds["the gap to every benchmark widens as P_um grows"]
    # rise from 0 to 10 dB: proposed -2.1 %, bm2 +6.7 %, bm4 +4.7 %
    assert holds["proposed less sensitive to gamma than benchmarks 2 and 4 (CRB rise over the gamma range)"]


def test_reproduce_smoke_writes_every_figure_and_summary(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    out = tmp_path / "results"
    rrd = tmp_path / "reproduce.rrd"
    assert main(["reproduce", "--smoke", "--out", str(out), "--workers", "2", "--rerun", str(rrd)]) == 0
    printed = capsys.readouterr().out
    assert "claims hold" in printed
    for name in FIGURES:
        data = (out / name).read_bytes()
        assert data[:8] == PNG_MAGIC and len(data) > 5_000, name
    with (out / "summary.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    methods = {r["method"] for r in rows}
    assert methods == set(METHOD_ORDER)
    for r in rows:
        assert np.isfinite(float(r["crb_mean"])) and 1e-5 < float(r["crb_mean"]) < 1e-2
        assert int(r["n"]) >= 1
    points = {r["point"] for r in rows if r["method"] == "proposed_exact"}
    assert points == {"default", "power=4", "antennas=4", "sinr=5"}
    md = (out / "summary.md").read_text()
    assert "| claim | numbers | holds |" in md and "claims hold" in md
    summary = json.loads((out / "summary.json").read_text())
    assert len(summary["claims"]) >= 11
    made_by = summary["provenance"]  # what produced it: the versions installed here, the checkout's commit
    assert made_by["numpy"] == np.__version__ and made_by["marl-isac"] and made_by["commit"]
    assert "## Provenance" in md and f"| numpy | {np.__version__} |" in md
    no_uav = [float(r["crb_mean"]) for r in rows if r["method"] == "no_uav" and r["point"] == "default"][0]
    oracle = [float(r["crb_mean"]) for r in rows if r["method"] == "oracle" and r["point"] == "default"][0]
    assert oracle < 0.9 * no_uav  # the DP optimum with the exact beamformer, whatever the training budget
    assert rrd.exists() and rrd.stat().st_size > 10_000
