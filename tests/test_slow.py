"""End-to-end runs at the full budget (excluded by default; run with ``pytest -m slow``)."""

from __future__ import annotations

import pytest

from marl_isac.agents.oracle import optimal_trajectory, oracle_policy
from marl_isac.agents.scripted import FixedBeam, StraightLine
from marl_isac.config import load_scenario
from marl_isac.envs.uav_isac import UavIsacEnv
from marl_isac.evaluate import evaluate
from marl_isac.train import Trainer, make_envs

EVAL_SEED = 777


@pytest.mark.slow
def test_full_budget_sac_is_within_two_percent_of_the_oracle() -> None:
    """agents/sac.toml for 300 episodes (about 1.5 minutes): the proposed method against the DP optimum."""
    paper = load_scenario("paper")
    trainer = Trainer(make_envs([paper], "exact"), {"uav": "agents/sac.toml", "bs": "bs_fixed"}, seed=0,
                      eval_every=0, threads=1)
    trainer.fit(300, progress=False)
    env = UavIsacEnv(paper, beamformer="exact")
    learned = evaluate(env, trainer.policies(0), episodes=10, seed=EVAL_SEED)["crb_time_avg"]
    straight = evaluate(env, {"uav_0": StraightLine(), "bs_0": FixedBeam(1.0)}, episodes=10, seed=EVAL_SEED)
    oracle = evaluate(env, {"uav_0": oracle_policy(optimal_trajectory(paper)), "bs_0": FixedBeam(1.0)},
                      episodes=10, seed=EVAL_SEED)["crb_time_avg"]
    assert learned < 0.98 * straight["crb_time_avg"]
    assert learned <= 1.02 * oracle
