"""The training loop: exact resume, Ctrl-C checkpoints, agent specs, and the train / evaluate --checkpoint CLI."""

from __future__ import annotations

import json
import os
import signal
from pathlib import Path

import numpy as np
import pytest
import torch

from marl_isac.cli import main
from marl_isac.config import load_scenario
from marl_isac.errors import ConfigError
from marl_isac.train import Trainer, make_envs, open_run, parse_agent_args, read_metrics, start_run

TINY_SAC = """kind = "sac"
action = "velocity"
[sac]
hidden = 32
warmup_steps = 60
batch_size = 32
buffer_size = 2000
"""


@pytest.fixture()
def spec(tmp_path: Path) -> str:
    p = tmp_path / "tiny_sac.toml"
    p.write_text(TINY_SAC)
    return str(p)


def _weights(trainer: Trainer) -> list[torch.Tensor]:
    learner = trainer.groups[0].learner
    return [*learner.actor_w, *learner.actor_b, *learner.critic_w, *learner.target_w, learner.log_alpha]


def _same(a: Trainer, b: Trainer) -> None:
    for x, y in zip(_weights(a), _weights(b), strict=True):
        assert torch.equal(x.detach(), y.detach())
    ra = [(r["episode"], r["run"], r["reward"], r["crb_time_avg"]) for r in a.metrics]
    rb = [(r["episode"], r["run"], r["reward"], r["crb_time_avg"]) for r in b.metrics]
    assert np.allclose(np.array(ra), np.array(rb), rtol=1e-12, atol=0)


def test_resume_gives_the_same_weights_as_an_uninterrupted_run(tmp_path: Path, spec: str) -> None:
    paper = [load_scenario("paper")] * 2
    full = start_run(tmp_path / "full", paper, "exact", {"uav": spec}, seed=3, eval_every=0, checkpoint_every=1)
    full.fit(4, progress=False)
    part = start_run(tmp_path / "part", paper, "exact", {"uav": spec}, seed=3, eval_every=0, checkpoint_every=1)
    part.fit(2, progress=False)
    resumed = open_run(tmp_path / "part")
    assert resumed.episode == 2 and resumed.env_steps == 120
    resumed.fit(4, progress=False)
    _same(full, resumed)
    assert len(read_metrics(tmp_path / "part" / "metrics.csv")) == 8  # 4 episodes x 2 runs, no duplicates


def test_ctrl_c_saves_a_checkpoint_and_resume_continues_exactly(tmp_path: Path, spec: str) -> None:
    paper = [load_scenario("paper")]
    full = start_run(tmp_path / "full", paper, "exact", {"uav": spec}, seed=5, eval_every=0, checkpoint_every=0)
    full.fit(3, progress=False)

    def interrupt(trainer: Trainer, rows: list) -> None:
        if trainer.episode == 1:
            os.kill(os.getpid(), signal.SIGINT)  # handled by fit: finish the episode, checkpoint, return

    cut = start_run(tmp_path / "cut", paper, "exact", {"uav": spec}, seed=5, eval_every=0, checkpoint_every=0)
    cut.fit(3, progress=False, on_episode=interrupt)
    assert cut.episode == 1
    assert (tmp_path / "cut" / "checkpoint.pt").exists()
    assert not list((tmp_path / "cut").glob(".*tmp"))  # atomic write left no temporary file
    resumed = open_run(tmp_path / "cut")
    resumed.fit(3, progress=False)
    _same(full, resumed)


def test_batched_runs_are_independent(tmp_path: Path, spec: str) -> None:
    """Run 0 of a 2-run batch learns exactly what a 1-run trainer with the same seed learns."""
    one = Trainer(make_envs([load_scenario("paper")], "exact"), {"uav": spec}, seed=2, eval_every=0)
    two = Trainer(make_envs([load_scenario("paper"), load_scenario("paper", {"uav.power_dbm": 37.0})], "exact"),
                  {"uav": spec}, seed=2, eval_every=0)
    one.fit(3, progress=False)
    two.fit(3, progress=False)
    for a, b in zip(_weights(one), _weights(two), strict=True):
        np.testing.assert_allclose(a.detach()[0].numpy(), b.detach()[0].numpy(), rtol=1e-5, atol=1e-6)
    assert one.metrics[-1]["crb_time_avg"] == pytest.approx(two.metrics[-2]["crb_time_avg"], rel=1e-9)


def test_agent_arguments_are_validated(tmp_path: Path, spec: str) -> None:
    with pytest.raises(ConfigError, match="GROUP=SPEC"):
        parse_agent_args(["uav"])
    with pytest.raises(ConfigError, match="unknown agent group"):
        Trainer(make_envs([load_scenario("paper")], "exact"), {"drone": spec})
    with pytest.raises(ConfigError, match="velocity_power needs --beamformer mrt_power"):
        Trainer(make_envs([load_scenario("paper")], "exact"), {"uav": "agents/sac_mrt_power.toml"})
    with pytest.raises(ConfigError, match="no such file"):
        Trainer(make_envs([load_scenario("paper")], "exact"), {"uav": "agents/nope.toml"})
    bad = tmp_path / "bad.toml"
    bad.write_text('kind = "bs_fixed"\nrho = 2.0\n')
    with pytest.raises(ConfigError, match="rho"):
        Trainer(make_envs([load_scenario("paper")], "exact"), {"bs": str(bad)})


def test_train_and_evaluate_checkpoint_cli(tmp_path: Path, spec: str, capsys: pytest.CaptureFixture) -> None:
    out = tmp_path / "run"
    rc = main(["train", "--env", "envs/paper.toml", "--agent", f"uav={spec}", "--agent", "bs=agents/bs_fixed.toml",
               "--episodes", "2", "--seed", "1", "--out", str(out), "--no-progress", "--eval-episodes", "1"])
    assert rc == 0
    train_json = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert train_json["episodes"] == 2 and len(train_json["eval_crb_time_avg"]) == 1
    rc = main(["evaluate", "--checkpoint", str(out), "--episodes", "2", "--json"])
    assert rc == 0
    learned = json.loads(capsys.readouterr().out)
    rc = main(["evaluate", "--policy", "straight_line", "--episodes", "2", "--json"])
    scripted = json.loads(capsys.readouterr().out)
    assert set(scripted) <= set(learned)
    assert np.isfinite(learned["crb_time_avg"]) and learned["episodes"] == 2
    assert learned["final_position"] == [[25.0, 50.0, 30.0]]
    # a second train into the same directory refuses to overwrite it
    rc = main(["train", "--agent", f"uav={spec}", "--episodes", "1", "--out", str(out), "--no-progress"])
    assert rc == 2
