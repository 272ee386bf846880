"""examples/sb3_single_agent.py on a tiny budget: SB3 (and our SAC) train, evaluate through our path, give a JSON."""

from __future__ import annotations

import importlib.util
import json
import math
from pathlib import Path
from types import ModuleType

import pytest

pytest.importorskip("stable_baselines3")

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "sb3_single_agent.py"
Q_F = [[25.0, 50.0, 30.0]]  # the paper scenario's end point


def _example() -> ModuleType:
    spec = importlib.util.spec_from_file_location("sb3_single_agent", EXAMPLE)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_the_sb3_hyperparameters_are_those_of_agents_sac_toml() -> None:
    ex = _example()
    from marl_isac.agents.sac import load_sac_config

    kw = ex.sb3_sac_kwargs(load_sac_config(ex.SAC_SPEC).sac)
    assert kw["policy_kwargs"]["net_arch"] == {"pi": [128, 128, 128], "qf": [128, 128, 128]}
    assert (kw["learning_rate"], kw["batch_size"], kw["gamma"], kw["tau"]) == (3e-4, 128, 0.99, 0.005)
    assert (kw["buffer_size"], kw["learning_starts"], kw["train_freq"], kw["gradient_steps"]) == (100_000, 1000, 1, 1)
    assert kw["ent_coef"] == "auto_0.2"
    assert kw["replay_buffer_kwargs"] == {"handle_timeout_termination": False}


def test_a_tiny_comparison_gives_finite_numbers_and_ends_at_q_f() -> None:
    ex = _example()
    out = ex.compare(episodes=3, seed=0, ours=True, learning_starts=64, eval_episodes=1, threads=1)
    json.dumps(out)  # serialisable
    for key in ("crb_time_avg", "straight_line_crb_time_avg", "no_uav_crb_time_avg", "train_wall_s",
                "ours_crb_time_avg", "ours_train_wall_s"):
        assert isinstance(out[key], float) and math.isfinite(out[key]) and out[key] > 0, (key, out[key])
    assert out["timesteps"] == out["ours_timesteps"] == 3 * 60
    assert out["learning_starts"] == 64
    assert out["final_position"] == Q_F
    assert out["ours_final_position"] == Q_F
    assert out["sinr_violations"] == 0
    # the straight line with the null-space beamformer beats no UAV on the same seeds
    assert out["straight_line_crb_time_avg"] < out["no_uav_crb_time_avg"]


def test_the_episode_seeds_are_the_trainers() -> None:
    ex = _example()
    from marl_isac.envs.wrappers import SingleUavEnv
    from marl_isac.train import episode_seed

    env = ex.EpisodeSeeds(SingleUavEnv("paper", beamformer="exact"), seed=7)
    env.reset(seed=123)
    assert env.unwrapped._np_random_seed == episode_seed(7, 0, 0)
    env.reset()
    assert env.unwrapped._np_random_seed == episode_seed(7, 0, 1)
