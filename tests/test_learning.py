"""A short real training run: SAC on the paper scenario must beat the straight line with the same beamformer."""

from __future__ import annotations

from pathlib import Path

import pytest

from marl_isac.agents.scripted import FixedBeam, StraightLine
from marl_isac.config import load_scenario
from marl_isac.envs.uav_isac import UavIsacEnv
from marl_isac.evaluate import evaluate
from marl_isac.train import EVAL_SEED_BASE, Trainer, make_envs

EVAL_SEED = 12_345


def test_sac_beats_the_straight_line_on_the_paper_scenario(tmp_path: Path) -> None:
    spec = tmp_path / "sac.toml"
    # agents/sac.toml (Table I) with a shorter warm-up, to fit the CI budget
    spec.write_text(Path("agents/sac.toml").read_text().replace("warmup_steps = 1000", "warmup_steps = 600"))
    trainer = Trainer(make_envs([load_scenario("paper")], "exact"), {"uav": str(spec), "bs": "bs_fixed"}, seed=0,
                      eval_every=0, threads=1)
    trainer.fit(45, progress=False)
    env = UavIsacEnv(load_scenario("paper"), beamformer="exact")
    learned = evaluate(env, trainer.policies(0), episodes=4, seed=EVAL_SEED)
    straight = evaluate(env, {"uav_0": StraightLine(), "bs_0": FixedBeam(1.0)}, episodes=4, seed=EVAL_SEED)
    off = evaluate(UavIsacEnv(load_scenario("paper"), beamformer="off"),
                   {"uav_0": StraightLine(), "bs_0": FixedBeam(1.0)}, episodes=4, seed=EVAL_SEED)
    # the straight line with the exact beamformer is ~14 % below no UAV; the trained policy must do better still
    assert straight["crb_time_avg"] < 0.9 * off["crb_time_avg"]
    assert learned["crb_time_avg"] < 0.99 * straight["crb_time_avg"], (learned, straight)
    assert learned["final_position"] == [[25.0, 50.0, 30.0]]
    assert learned["sinr_violations"] == 0


@pytest.mark.slow
def test_shared_sac_beats_two_straight_lines_on_two_uav() -> None:
    """Shared SAC (agents/sac.toml, one policy for both UAVs) on two_uav, 60 episodes at seed 0 (about 2 minutes on a
    quiet machine; docs/study.md has the 3-seed table against the best-response DP): the two learned paths must
    beat the two straight lines by more than 1 % on the trainer's evaluation seeds (straight lines are ~4 % above the
    best-response DP there, so this fails for a policy that only learned to fly to q_F)."""
    two = load_scenario("two_uav")  # K > 1 observations on ("auto"): time left, the other UAV, agent index
    trainer = Trainer(make_envs([two], "exact"), {"uav": "agents/sac.toml", "bs": "bs_fixed"}, seed=0,
                      eval_every=0, threads=1)
    trainer.fit(60, progress=False)
    env = UavIsacEnv(two, beamformer="exact")
    bs = FixedBeam(two.bs.beam_param)
    learned = evaluate(env, trainer.policies(0), episodes=10, seed=EVAL_SEED_BASE)
    straight = evaluate(env, {"uav_0": StraightLine(), "uav_1": StraightLine(), "bs_0": bs}, episodes=10,
                        seed=EVAL_SEED_BASE)
    assert learned["crb_time_avg"] < 0.99 * straight["crb_time_avg"], (learned, straight)
    assert learned["final_position"] == [[25.0, 50.0, 30.0], [35.0, 50.0, 30.0]]
    assert learned["sinr_violations"] == 0
    assert learned["min_separation_m"] >= two.min_separation_m - 1e-9


def _benchmark():
    import importlib.util
    import sys

    path = Path(__file__).resolve().parents[1] / "benchmarks" / "learning.py"
    spec = importlib.util.spec_from_file_location("learning_benchmark", path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # its dataclasses look their module up
    spec.loader.exec_module(module)
    return module


def test_learning_benchmark_table_on_a_tiny_budget(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    """benchmarks/learning.py end to end on one generated scenario and 2 training episodes: its straight line and DP
    are the ones flown through the env, the share is computed from the three CRBs, and the table and JSON hold it."""
    import json

    bench = _benchmark()
    out = tmp_path / "bench.json"
    assert bench.main(["--seeds", "7", "--episodes", "2", "--eval-episodes", "1", "--n-fading", "4",
                       "--sac", "warmup_steps=60", "--sac", "batch_size=16", "--json", str(out)]) == 0
    text = capsys.readouterr().out
    data = json.loads(out.read_text())
    (row,) = data["rows"]
    assert row["seed"] == 7 and row["n_slots"] == 40 and row["n_uavs"] == 1
    assert row["dp"] < row["straight"]  # the DP's paths beat the straight line on the flown episode
    share = (row["straight"] - row["learned"]) / (row["straight"] - row["dp"])
    assert data["summary"]["median_share"] == pytest.approx(share)
    assert f"{100 * share:.1f} %" in text and "| seed / K | K | slots |" in text and "median share" in text
    from marl_isac.scenarios import random_scenario

    s = random_scenario(7)
    env = UavIsacEnv(s)
    straight = evaluate(env, {"uav_0": StraightLine(), "bs_0": FixedBeam(1.0)}, 1, EVAL_SEED_BASE)["crb_time_avg"]
    assert row["straight"] == pytest.approx(straight, rel=1e-12)
    with pytest.raises(SystemExit, match="KEY=VALUE"):
        bench.main(["--seeds", "7", "--sac", "hidden"])
