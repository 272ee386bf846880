"""``marl-isac study multi``: the study file's validation and a smoke run of a tiny study (every output file, the
numbers checked against ``marl-isac evaluate`` and against each other)."""

from __future__ import annotations

import csv
import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pytest
from study_files import ONE_TARGET_STRAIGHT

from marl_isac.cli import main
from marl_isac.config import scenario_from_dict, scenario_to_toml
from marl_isac.errors import ConfigError
from marl_isac.experiments.study import load_study, run_study, study_tasks
from marl_isac.experiments.sweepfile import eval_seed

TINY = """
name = "tiny"
uav_counts = [0, 1, 2]
seeds = 2
episodes = 2
warmup_steps = 30
eval_episodes = 2
record = { setting = "one_target", uavs = 2 }
[oracle]
spacing = 1.0
n_fading = 4
max_sweeps = 1
""" + ONE_TARGET_STRAIGHT + """
[[method]]
name = "hover"
kind = "hover"
uavs = [1]

[[method]]
name = "br_dp"
kind = "best_response"
uavs = [1]

[[method]]
name = "shared_sac"
kind = "learn"
uav = "sac"
uavs = [2]
"""


def _write(tmp_path: Path, text: str, name: str = "study.toml") -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict, object]:
    tmp = tmp_path_factory.mktemp("study")
    study = load_study(_write(tmp, TINY))
    out = tmp / "out"
    summary = run_study(out, study, backend="serial", progress=False)
    return out, summary, study


def _row(summary: dict, k: int, method: str) -> dict:
    return next(r for r in summary["rows"] if r["uavs"] == k and r["method"] == method)


def test_smoke_files(tiny_run: tuple[Path, dict, object]) -> None:
    out, summary, _ = tiny_run
    for name in ("summary.csv", "summary.md", "summary.json", "crb_vs_k.png", "trajectories.png",
                 "learning_curves.png", "bs_rho.png", "multi_uav.rrd", "study.toml"):
        assert (out / name).stat().st_size > 0, name
    assert json.loads((out / "summary.json").read_text())["rows"] == summary["rows"]
    with (out / "summary.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert {(int(r["uavs"]), r["method"]) for r in rows} == {
        (0, "bs_only"), (1, "straight"), (2, "straight"), (1, "hover"), (1, "br_dp"), (2, "shared_sac")}
    for r in rows:  # mean and std over the seeds of the per-seed values
        per_seed = [float(x) for x in r["crb_per_seed"].split(";")]
        assert len(per_seed) == int(r["n_seeds"]) == 2
        assert all(math.isfinite(x) and 1e-7 < x < 1e-1 for x in per_seed)
        assert float(r["crb_mean"]) == pytest.approx(np.mean(per_seed), rel=1e-6)
        assert float(r["crb_std"]) == pytest.approx(np.std(per_seed, ddof=1), rel=1e-5, abs=1e-12)
    md = (out / "summary.md").read_text()
    assert "| straight_line |" not in md and "| straight |" in md  # labels default to the names
    assert summary["claims"] and all(isinstance(c["holds"], bool) and c["numbers"] for c in summary["claims"])
    assert summary["recording"]["variant"] == "shared_sac" and summary["recording"]["uavs"] == 2


def test_smoke_straight_line_equals_evaluate(tiny_run: tuple[Path, dict, object], tmp_path: Path,
                                             capsys: pytest.CaptureFixture[str]) -> None:
    """Straight lines at K = 1 are what ``marl-isac evaluate`` gives on the same scenario and episodes, and K = 0
    is the same scenario evaluated with the UAV silent (``--beamformer off``)."""
    out, summary, study = tiny_run
    setting = study.settings[0]
    env = _write(tmp_path, scenario_to_toml(scenario_from_dict(setting.scenario(1))), "k1.toml")
    per_seed = {}
    for bf in ("exact", "off"):
        vals = []
        for s in range(2):
            assert main(["evaluate", "--env", str(env), "--beamformer", bf, "--seed", str(eval_seed(s, 0)),
                         "--episodes", "2", "--json"]) == 0
            vals.append(json.loads(capsys.readouterr().out)["crb_time_avg"])
        per_seed[bf] = vals
    for k, method, bf in ((1, "straight", "exact"), (0, "bs_only", "off")):
        got = [float(x) for x in _row(summary, k, method)["crb_per_seed"].split(";")]
        assert got == pytest.approx(per_seed[bf], rel=1e-6)


def test_smoke_orderings(tiny_run: tuple[Path, dict, object]) -> None:
    """BR-DP at or below straight lines and hovering (the flown DP path, on the evaluation episodes), hovering
    below straight lines, and the BS alone above every method with UAVs."""
    _, summary, _ = tiny_run
    straight, hover, br = (_row(summary, 1, m)["crb_mean"] for m in ("straight", "hover", "br_dp"))
    assert br <= straight and br <= hover * 1.01
    assert hover < straight
    k0 = _row(summary, 0, "bs_only")["crb_mean"]
    assert all(r["crb_mean"] < k0 for r in summary["rows"] if r["uavs"] >= 1)
    assert _row(summary, 2, "straight")["crb_mean"] < _row(summary, 1, "straight")["crb_mean"]


def test_tasks_are_ordered_and_named(tmp_path: Path) -> None:
    study = load_study(_write(tmp_path, TINY))
    jobs = study_tasks(study, tmp_path)
    keys = [k for k, _ in jobs]
    assert keys[:2] == [("one_target", 1, "br_dp"), ("one_target", 2, "shared_sac")]  # the longest first
    assert len(keys) == len(set(keys)) == 6
    assert {t.name for _, t in jobs} == {f"{s}-k{k}-{m}" for s, k, m in keys}


@pytest.mark.parametrize(("edit", "message"), [
    (("seeds = 2", "seeds = 0"), "seeds = 0: must be an integer in [1, 100]"),
    (("uav_counts = [0, 1, 2]", "uav_counts = [0, 1, 1]"), "uav_counts = [0, 1, 1]: must be a non-empty list"),
    (('kind = "straight_line"', 'kind = "zigzag"'), "method[0].kind = 'zigzag': must be one of"),
    (('uav = "sac"', 'uav = "no_such_spec"'), "method[3] (shared_sac).uav: agent spec = 'no_such_spec'"),
    (("uavs = [2]", "uavs = [4]"), "method[3].uavs = [4]: must be a non-empty list of values of uav_counts"),
    (("end_m = [[15.0, 50.0], [35.0, 50.0]]", "end_m = [[15.0, 50.0]]"), "setting[0].fleet.2.end_m"),
    (("fleet.2 = { start_m = [[15.0, 0.0], [35.0, 0.0]], end_m = [[15.0, 50.0], [35.0, 50.0]] }", ""),
     "setting[0].fleet.2: missing"),
    (("n_fading = 4", "n_fading = -1"), "oracle.n_fading = -1: must be an integer in [1, 4096]"),
    (("record = { setting = \"one_target\", uavs = 2 }", "record = { setting = \"other\", uavs = 2 }"),
     "record.setting = 'other': must be one of one_target"),
    (('name = "br_dp"', 'name = "straight"'), "method.name = 'straight': method names must be distinct"),
    (("[oracle]", "colour = 3\n[oracle]"), "colour: unknown key; allowed keys"),
    (("uavs = [2]", "uavs = { nowhere = [2] }"), "method[3].uavs.nowhere: unknown setting"),
    (('env = "three_uav"', 'env = "three_uav"\noracle = { n_fading = 0 }'),
     "setting[0].oracle.n_fading = 0: must be an integer in [1, 4096]"),
    (("fleet.1 = { start_m = [[25.0, 0.0]]", "fleet.1 = { start_m = [[25.0, 90.0]]"), "fleet.1 (one_target, K = 0)"),
    (("spacing = 1.0", "spacing = 2.0"), "at K = 1 in setting 'one_target': oracle.spacing = 2: spacing = 2 m: "
                                         "must divide V_max * dt = 1 m"),
    (("spacing = 1.0", "spacing = 1.0\nhover_spacing = 1.5"),
     "oracle.hover_spacing = 1.5: must be a multiple (1, 2, ...) of oracle.spacing = 1 m"),
    (("spacing = 1.0", "spacing = 1.0\nhover_spacing = -2"), "oracle.hover_spacing = -2: must be a positive number"),
])
def test_bad_study_is_one_line_error(tmp_path: Path, edit: tuple[str, str], message: str) -> None:
    old, new = edit
    assert old in TINY
    path = _write(tmp_path, TINY.replace(old, new, 1))
    with pytest.raises(ConfigError) as info:
        load_study(path)
    text = str(info.value)
    assert message in text and "\n" not in text


def test_cli_bad_study_exits_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = _write(tmp_path, TINY.replace("seeds = 2", "seeds = -3", 1))
    assert main(["study", "multi", "--file", str(path), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "seeds = -3" in err[0]
    assert not (tmp_path / "o").exists()


def test_quick_budget_replaces_keys(tmp_path: Path) -> None:
    text = TINY.replace("[oracle]", "[quick]\nepisodes = 1\noracle = { n_fading = 2 }\n[oracle]", 1)
    text = text.replace('env = "three_uav"', 'env = "three_uav"\nepisodes = 5\nwarmup_steps = 7', 1)  # its own
    full, quick = load_study(_write(tmp_path, text)), load_study(tmp_path / "study.toml", quick=True)
    assert (full.budget.episodes, full.budget.n_fading, full.settings[0].episodes) == (2, 4, 5)
    assert (quick.budget.episodes, quick.budget.n_fading, quick.budget.seeds) == (1, 2, 2)
    assert quick.settings[0].episodes is None and quick.settings[0].warmup_steps is None  # --quick: every setting
    learn = [t for k, t in study_tasks(full, tmp_path) if k[2] == "shared_sac"]
    assert [(t.kwargs["episodes"], t.kwargs["warmup_steps"]) for t in learn] == [(5, 7)]
    learn = [t for k, t in study_tasks(quick, tmp_path) if k[2] == "shared_sac"]
    assert [(t.kwargs["episodes"], t.kwargs["warmup_steps"]) for t in learn] == [(1, 30)]


def test_quick_set_overrides_every_setting_under_quick_only(tmp_path: Path) -> None:
    """``[quick] set``: scenario overrides on top of each setting's own, in the tasks' scenarios under --quick only;
    a bad one is one error naming quick.set, even when the study is not run quick."""
    text = TINY.replace("[oracle]", '[quick]\nset = { "bs.oracle_points" = 5 }\n[oracle]', 1)
    full, quick = load_study(_write(tmp_path, text)), load_study(tmp_path / "study.toml", quick=True)
    points = {name: {scenario_from_dict(t.kwargs["scenario"]).bs.oracle_points for k, t in study_tasks(st, tmp_path)}
              for name, st in (("full", full), ("quick", quick))}
    default = scenario_from_dict(full.settings[0].base).bs.oracle_points
    assert default != 5 and points == {"full": {default}, "quick": {5}}
    bad = TINY.replace("[oracle]", '[quick]\nset = { "bs.oracle_points" = 1 }\n[oracle]', 1)
    with pytest.raises(ConfigError, match=r"quick\.set.*oracle_points"):
        load_study(_write(tmp_path, bad, "bad.toml"))


def test_setting_budget_and_per_setting_uavs(tmp_path: Path) -> None:
    """A setting's own oracle budget reaches its oracle tasks (not under --quick); ``uavs`` as a table restricts a
    method per setting."""
    text = TINY.replace('env = "three_uav"', 'env = "three_uav"\noracle = { n_fading = 7 }', 1).replace(
        'kind = "best_response"\nuavs = [1]', 'kind = "best_response"\nuavs = { one_target = [1] }', 1).replace(
        'kind = "straight_line"', 'kind = "straight_line"\nuavs = { one_target = [2] }', 1)
    study = load_study(_write(tmp_path, text))
    jobs = dict(study_tasks(study, tmp_path))
    assert jobs[("one_target", 1, "br_dp")].kwargs["budget"]["n_fading"] == 7
    assert jobs[("one_target", 1, "hover")].kwargs["budget"]["n_fading"] == 7
    assert ("one_target", 2, "straight") in jobs and ("one_target", 1, "straight") not in jobs
    quick = dict(study_tasks(load_study(tmp_path / "study.toml", quick=True), tmp_path))
    assert quick[("one_target", 1, "br_dp")].kwargs["budget"]["n_fading"] == 4


def test_oracle_tasks_get_only_the_keys_they_read(tmp_path: Path) -> None:
    """The hover and best-response tasks' arguments hold only the oracle keys each reads: a hover-only key or the
    training budget changed in the file leaves the DP task as it was (``--resume`` keeps its result), while a key it
    reads changes it."""
    base = dict(study_tasks(load_study(_write(tmp_path, TINY)), tmp_path))
    edits = {"hover_spacing": TINY.replace("max_sweeps = 1", "max_sweeps = 1\nhover_spacing = 2.0", 1),
             "episodes": TINY.replace("episodes = 2", "episodes = 3", 1),
             "window_m": TINY.replace("max_sweeps = 1", "max_sweeps = 1\nwindow_m = 2.0", 1)}
    jobs = {key: dict(study_tasks(load_study(_write(tmp_path, text, f"{key}.toml")), tmp_path))
            for key, text in edits.items()}
    dp, hover = ("one_target", 1, "br_dp"), ("one_target", 1, "hover")
    assert set(base[dp].kwargs["budget"]) == {"spacing", "n_fading", "max_sweeps", "window_m"}
    assert set(base[hover].kwargs["budget"]) == {"spacing", "n_fading", "max_sweeps", "hover_spacing"}
    assert jobs["hover_spacing"][dp].kwargs == base[dp].kwargs and jobs["episodes"][dp].kwargs == base[dp].kwargs
    assert jobs["hover_spacing"][hover].kwargs["budget"]["hover_spacing"] == 2.0
    assert jobs["window_m"][hover].kwargs == base[hover].kwargs
    assert jobs["window_m"][dp].kwargs["budget"]["window_m"] == 2.0


def test_claims_follow_the_numbers(tmp_path: Path) -> None:
    """Claims computed from known per-seed values: the marginal gains, the oracle gap, the BS-alone check."""
    from marl_isac.experiments.study import StudyResult
    from marl_isac.experiments.study_report import claims, summary_rows

    text = TINY.replace("uav_counts = [0, 1, 2]", "uav_counts = [0, 1, 2, 3]").replace(
        "uavs = [1]", "uavs = [1, 2, 3]").replace("uavs = [2]", "uavs = [1, 2, 3]").replace(
        "[[method]]\nname = \"hover\"", "[[method]]\nname = \"hover\"", 1).replace(
        'uav = "sac"\n', 'uav = "sac"\nbs = ["fixed", "learned_after"]\n', 1)
    text = text.replace(
        "fleet.2 = {", "fleet.3 = { start_m = [[15.0, 0.0], [25.0, 0.0], [35.0, 0.0]], end_m = [[15.0, 50.0], "
        "[25.0, 50.0], [35.0, 50.0]] }\nfleet.2 = {", 1)
    study = load_study(_write(tmp_path, text))
    s = "one_target"
    crb = {(s, 0, "bs_only"): [10.0, 10.0], (s, 1, "straight"): [8.0, 8.2], (s, 2, "straight"): [7.0, 7.2],
           (s, 3, "straight"): [6.5, 6.7], (s, 1, "br_dp"): [6.0, 6.2], (s, 1, "hover"): [6.5, 6.7],
           (s, 1, "shared_sac"): [6.1, 6.4], (s, 2, "shared_sac"): [6.9, 7.3], (s, 3, "shared_sac"): [6.0, 6.0]}
    crb |= {(s, 2, "br_dp"): [5.0, 5.0], (s, 3, "br_dp"): [4.5, 4.5], (s, 2, "hover"): [5.5, 5.5],
            (s, 3, "hover"): [5.0, 5.0]}
    crb[(s, 1, "shared_sac+bs_after")] = [5.0, 5.0]  # a BS moving its beam below the DP: not the DP-gap's learner
    values = {k: {"crb": v, "violations": 0, "path": None} | ({"curves": {}} if "shared_sac" in k[2] else {})
              for k, v in crb.items()}
    res = StudyResult(study, values)
    by_text = {c["claim"]: c for c in claims(res)}
    second = by_text["[one_target] a 2nd UAV lowers the objective (br_dp)"]  # on the DP: 6.1 -> 5.0
    assert "K=1 6.1000e+00 -> K=2 5.0000e+00: +18.03% gain" in second["numbers"] and second["holds"]
    third = by_text["[one_target] a 3rd UAV lowers it further (br_dp)"]
    assert "+10.00% gain" in third["numbers"] and third["holds"]
    assert by_text["[one_target] diminishing returns: the 3rd UAV gains less than the 2nd"]["holds"]
    masked = {k: v for k, v in crb.items() if k != (s, 2, "br_dp")}  # without the DP at K = 2: the best method
    res2 = StudyResult(study, {k: values[k] for k in masked})
    second2 = next(c for c in claims(res2) if "a 2nd UAV lowers" in c["claim"])
    assert "the best method at each K" in second2["claim"] and "K=2 5.5000e+00" in second2["numbers"]
    gap1 = by_text["[one_target, K = 1] the best learned method is within 3% of the best-response DP"]
    assert "+2.46%" in gap1["numbers"] and gap1["holds"]  # 6.25 vs 6.1
    won = by_text["[one_target, K = 3] the best learned method beats straight lines at every seed"]
    assert "below at 2 of 2 seeds" in won["numbers"] and won["holds"]
    alone = by_text["[one_target] the BS alone (K = 0) is above every method with K >= 1"]
    assert alone["holds"] and "8.1000e+00 (straight, K=1)" in alone["numbers"]
    rows = {(r["uavs"], r["method"]): r for r in summary_rows(res)}
    assert rows[(1, "shared_sac")]["gap_to_br_dp_pct"] == pytest.approx(100 * (6.25 / 6.1 - 1))
    assert rows[(1, "straight")]["crb_std"] == pytest.approx(np.std([8.0, 8.2], ddof=1))


def test_hover_points_search_the_reachable_sub_lattice(tmp_path: Path) -> None:
    """The hover point is the minimum of the expected cost over exactly the points the UAV can reach and leave in
    time, on the ``hover_spacing`` sub-lattice anchored at q_I (the cost grid evaluates only those points)."""
    from marl_isac.agents.oracle_multi import cost_grid
    from marl_isac.experiments.study import hover_cells, hover_points

    study = load_study(_write(tmp_path, TINY))
    d = study.settings[0].scenario(1)
    d["scenario"]["horizon_s"] = 56.0  # 6 s of slack: a band around the straight line x = 25 m
    s = scenario_from_dict(d)
    full = cost_grid(s, 0, np.zeros((0, 2)), n_fading=2)
    for hs in (None, 3.0):
        cells = hover_cells(d, 0, full.xs, full.ys, hs)
        gx, gy = np.meshgrid(full.xs, full.ys, indexing="ij")
        slack = 56.0 - (np.maximum(np.abs(gx - 25.0), gy) + np.maximum(np.abs(gx - 25.0), 50.0 - gy))
        on = np.ones_like(cells) if hs is None else (np.mod(gx - 25.0, hs) == 0) & (np.mod(gy, hs) == 0)
        np.testing.assert_array_equal(cells, (slack >= 0) & on)
        assert 0 < cells.sum() < (0.75 if hs is None else 0.1) * cells.size
        point = hover_points(d, spacing=1.0, n_fading=2, max_sweeps=1, hover_spacing=hs)[0]
        masked = np.where(cells, full.values, np.inf)
        i, j = np.unravel_index(int(np.argmin(masked)), masked.shape)
        assert point == [full.xs[i], full.ys[j]]
    coarse = np.where(hover_cells(d, 0, full.xs, full.ys, 3.0), full.values, np.inf).min()
    assert coarse >= np.where(hover_cells(d, 0, full.xs, full.ys, None), full.values, np.inf).min()


def test_batched_rollouts_are_the_single_episodes(tmp_path: Path) -> None:
    """The study flies every seed's evaluation episodes as one batch: each copy is the episode ``rollout`` flies
    with that seed (objective, path, SINR violations, the BS parameter per slot)."""
    from marl_isac.agents.scripted import FixedBeam, HoverAt, StraightLine
    from marl_isac.envs.uav_isac import UavIsacEnv
    from marl_isac.evaluate import rollout
    from marl_isac.experiments.study import rollouts

    d = load_study(_write(tmp_path, TINY)).settings[0].scenario(2)
    d["bs"].update(beam="param", beam_param=0.9)
    policies = {"uav_0": HoverAt([20.0, 30.0]), "uav_1": StraightLine(), "bs_0": FixedBeam(0.6)}
    seeds = [eval_seed(s, i) for s in range(2) for i in range(2)]
    flown = rollouts(d, [policies] * len(seeds), seeds)
    env = UavIsacEnv(scenario_from_dict(d))
    singles = [rollout(env, policies, sd) for sd in seeds]
    assert len({r.crb_time_avg for r in singles}) == len(seeds)  # the episodes differ
    for f, r in zip(flown, singles, strict=True):
        assert f["crb"] == pytest.approx(r.crb_time_avg, rel=1e-12)
        np.testing.assert_allclose(f["path"], r.trajectory[:, :, :2], rtol=0, atol=1e-12)
        assert f["violations"] == r.sinr_violations
        assert f["rho"] == pytest.approx([0.9] + [0.6] * (len(f["rho"]) - 1))  # slot 0: the reset slot's beam


def test_bs_variants_reach_the_learn_tasks(tmp_path: Path) -> None:
    """bs = ["fixed", "learned", "oracle"]: the fixed beam with bs_fixed, the learned BS with the study's bs_spec on
    bs.beam = "leak" (its residual action, 0 = the fixed beam): one training task each, named by the variant; the
    per-slot BS oracle (bs_oracle on bs.beam = "oracle") trains nothing: it is an evaluation of the fixed variant's
    task, on the same scenario but for the beam rule."""
    text = TINY.replace('uav = "sac"\nuavs = [2]', 'uav = "sac"\nuavs = [2]\nbs = ["fixed", "learned", "oracle"]')
    jobs = dict(study_tasks(load_study(_write(tmp_path, text)), tmp_path))
    from marl_isac.experiments.study import _spec_data

    got = {m: (t.kwargs["bs_spec"], scenario_from_dict(t.kwargs["scenario"]).bs.beam)
           for (s, k, m), t in jobs.items() if m.startswith("shared_sac")}
    fixed = jobs[("one_target", 2, "shared_sac")].kwargs
    base = scenario_from_dict(fixed["scenario"]).bs.beam
    assert got == {"shared_sac": (_spec_data("bs_fixed"), base), "shared_sac+bs": (_spec_data("sac_bs"), "leak")}
    (also,) = fixed["also"]
    assert (also["name"], also["bs_spec"]) == ("shared_sac+bs_oracle", _spec_data("bs_oracle"))
    oracle = scenario_from_dict(also["scenario"])
    assert oracle.bs.beam == "oracle"
    assert oracle == dataclasses.replace(scenario_from_dict(fixed["scenario"]), bs=oracle.bs)
    assert jobs[("one_target", 2, "shared_sac+bs")].kwargs["also"] == []


def test_bs_oracle_needs_the_fixed_variant(tmp_path: Path) -> None:
    text = TINY.replace('uav = "sac"\nuavs = [2]', 'uav = "sac"\nuavs = [2]\nbs = ["learned", "oracle"]')
    with pytest.raises(ConfigError, match=r"method\[3\]\.bs.*'oracle'.*'fixed'"):
        load_study(_write(tmp_path, text))


def test_bs_oracle_row_flies_the_fixed_rows_uavs(tmp_path: Path) -> None:
    """The per-slot BS oracle row is the fixed row's trained UAV policies beside the searched beam: each of its
    episodes equals a single-env rollout of those policies with ``BsOracle`` on ``bs.beam = "oracle"``; the UAVs
    see the slot's CRB, so their paths move only a little, and the searched beam lowers the objective."""
    from marl_isac.agents.scripted import BsOracle
    from marl_isac.envs.uav_isac import UavIsacEnv
    from marl_isac.evaluate import rollout
    from marl_isac.train import open_run

    text = TINY.replace('uav = "sac"\nuavs = [2]', 'uav = "sac"\nuavs = [2]\nbs = ["fixed", "oracle"]')
    text = text.replace('record = { setting = "one_target", uavs = 2 }\n', "")
    study = load_study(_write(tmp_path, text))
    summary = run_study(tmp_path / "out", study, backend="serial", progress=False)
    raw = json.loads((tmp_path / "out" / "raw.json").read_text())
    fixed, oracle = raw["one_target/2/shared_sac"], raw["one_target/2/shared_sac+bs_oracle"]
    assert "curves" not in oracle and not (tmp_path / "out" / "runs" / "one_target-k2-shared_sac+bs_oracle").exists()
    (job,) = [t for key, t in study_tasks(study, tmp_path / "out") if key == ("one_target", 2, "shared_sac")]
    env = UavIsacEnv(scenario_from_dict(job.kwargs["also"][0]["scenario"]))
    trainer = open_run(tmp_path / "out" / "runs" / "one_target-k2-shared_sac", lock=False)
    try:
        for s in range(study.budget.seeds):
            team = trainer.policies(s) | {"bs_0": BsOracle()}
            for i in range(study.budget.eval_episodes):
                r = rollout(env, team, eval_seed(s, i))
                assert oracle["episodes"][s][i] == pytest.approx(r.crb_time_avg, rel=1e-12)
    finally:
        trainer.close()
    np.testing.assert_allclose(oracle["path"], fixed["path"], atol=0.1)  # the same policies
    assert np.mean(oracle["episodes"]) < np.mean(fixed["episodes"])
    assert {(r["uavs"], r["method"]) for r in summary["rows"]} >= {(2, "shared_sac"), (2, "shared_sac+bs_oracle")}


def test_bs_learned_after_the_uavs_trains_beside_the_fixed_rows_frozen_uavs(tmp_path: Path) -> None:
    """bs = ["fixed", "learned_after"]: the BS variant learned after the UAVs has no task and no run directory of
    its own; the fixed row's task trains the study's bs_spec beside its trained UAVs, frozen, for the same episodes
    and warm-up: a trainer built here the same way (``Trainer(..., frozen=...)`` on the fixed run's learners) gives
    every one of its evaluation episodes (single-env rollouts, rel 1e-12) and its training curves."""
    from marl_isac.agents.spec import load_agent_spec
    from marl_isac.envs.uav_isac import UavIsacEnv
    from marl_isac.evaluate import rollout
    from marl_isac.experiments.study import _with_warmup
    from marl_isac.train import Trainer, make_envs, open_run

    text = TINY.replace('uav = "sac"\nuavs = [2]', 'uav = "sac"\nuavs = [2]\nbs = ["fixed", "learned_after"]')
    study = load_study(_write(tmp_path, text))
    jobs = dict(study_tasks(study, tmp_path / "out"))
    assert [m for (_, k, m) in jobs if m.startswith("shared_sac")] == ["shared_sac"]
    (also,) = jobs[("one_target", 2, "shared_sac")].kwargs["also"]
    from marl_isac.experiments.study import _spec_data

    assert (also["name"], also["bs_spec"], also["learns"]) == ("shared_sac+bs_after", _spec_data("sac_bs"), True)
    assert scenario_from_dict(also["scenario"]).bs.beam == "leak"
    run_study(tmp_path / "out", study, backend="serial", progress=False)
    after = json.loads((tmp_path / "out" / "raw.json").read_text())["one_target/2/shared_sac+bs_after"]
    assert not (tmp_path / "out" / "runs" / "one_target-k2-shared_sac+bs_after").exists()
    trained = open_run(tmp_path / "out" / "runs" / "one_target-k2-shared_sac", lock=False)
    try:
        s = scenario_from_dict(also["scenario"])
        bs = _with_warmup(load_agent_spec("sac_bs"), study.budget.warmup_steps)
        staged = Trainer(make_envs([s] * study.budget.seeds, None), {"uav": "sac", "bs": bs}, seed=study.seed,
                         eval_every=0, frozen={g.name: g.learner for g in trained.groups})
        staged.fit(study.budget.episodes, progress=False)
        env = UavIsacEnv(s)
        for seed in range(study.budget.seeds):
            for i in range(study.budget.eval_episodes):
                r = rollout(env, staged.policies(seed), eval_seed(seed, i))
                assert after["episodes"][seed][i] == pytest.approx(r.crb_time_avg, rel=1e-12)
            curve = [row["crb_time_avg"] for row in staged.metrics if row["run"] == seed]
            assert after["curves"]["crb"][seed] == pytest.approx(curve, rel=1e-12)
    finally:
        trained.close()


def test_a_learn_task_is_its_specs_content(tmp_path: Path) -> None:
    """A learn task's arguments carry its agent specs' content: editing the spec file makes it a new task for
    --resume, and its run directory, trained with the old spec, is refused rather than reused."""
    from marl_isac.experiments.study import learn_task

    spec = tmp_path / "mine.toml"
    spec.write_text('kind = "sac"\n[sac]\nhidden = 16\nbatch_size = 16\nbuffer_size = 500\n')
    text = TINY.replace('uav = "sac"', f'uav = "{spec}"')
    key = {}
    for hidden in (16, 24):
        spec.write_text(spec.read_text().replace("hidden = 16", f"hidden = {hidden}"))
        job = dict(study_tasks(load_study(_write(tmp_path, text)), tmp_path / "out"))[("one_target", 2, "shared_sac")]
        key[hidden] = job.key()
        assert job.kwargs["uav_spec"]["sac"]["hidden"] == hidden
        kwargs = {**job.kwargs, "episodes": 1, "warmup_steps": 20, "seeds": 1, "eval_episodes": 1}
        if hidden == 16:
            learn_task(**kwargs)
        else:
            with pytest.raises(ValueError, match="holds a different training job"):
                learn_task(**kwargs)
    assert key[16] != key[24]
