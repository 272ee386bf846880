"""The training loop: exact resume, Ctrl-C checkpoints, agent specs, run identity, and the train / evaluate
--checkpoint CLI."""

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
    with start_run(tmp_path / "part", paper, "exact", {"uav": spec}, seed=3, eval_every=0,
                   checkpoint_every=1) as part:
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
    cut.close()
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
    # a scripted kind drives the agents it declares (spec.SCRIPTED_ROLES): straight_line on the BS failed at its
    # first step with a numpy broadcast error, bs_fixed on a UAV trained silently
    with pytest.raises(ConfigError, match=r"--agent bs: kind = 'straight_line' is a UAV policy, but bs_0 is the BS"):
        Trainer(make_envs([load_scenario("paper")], "exact"), {"bs": "straight_line"})
    with pytest.raises(ConfigError, match=r"--agent uav: kind = 'bs_fixed' is a BS policy, but uav_0 is a UAV"):
        Trainer(make_envs([load_scenario("paper")], "exact"), {"uav": "bs_fixed"})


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
    # a second train into the same directory refuses to overwrite it ...
    before = (out / "checkpoint.pt").read_bytes()
    capsys.readouterr()
    rc = main(["train", "--agent", f"uav={spec}", "--episodes", "1", "--out", str(out), "--no-progress"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and str(out) in err[0] and "--resume" in err[0] and "--force" in err[0]
    assert (out / "checkpoint.pt").read_bytes() == before
    assert {r["episode"] for r in read_metrics(out / "metrics.csv")} == {1, 2}
    # ... unless told --force: then it starts afresh
    rc = main(["train", "--agent", f"uav={spec}", "--episodes", "1", "--out", str(out), "--no-progress", "--force",
               "--eval-episodes", "1"])
    assert rc == 0
    assert [r["episode"] for r in read_metrics(out / "metrics.csv")] == [1]
    assert open_run(out, lock=False).episode == 1


def _empty_run(path: Path, scenario: str, spec: str, seed: int = 3) -> None:
    """A run directory with a checkpoint at episode 0 (no training: cheap)."""
    with start_run(path, [load_scenario(scenario)], None, {"uav": spec}, seed=seed, eval_every=0) as trainer:
        trainer.fit(0, progress=False)


@pytest.mark.parametrize(("flags", "named"), [
    (["--seed", "4"], ["--seed 4", "seed 3"]),
    (["--runs", "2"], ["--runs 2", "1 run"]),
    (["--env", "envs/two_uav.toml"], ["--env", "'paper'", "'two_uav'"]),
    (["--set", "uav.power_dbm=37"], ["--set", "uav.0.power_dbm", "40", "37"]),
    (["--beamformer", "mrt"], ["--beamformer mrt", "'exact'"]),
    (["--agent", "uav=straight_line"], ["--agent", "'uav'", "kind"]),
])
def test_resume_refuses_flags_that_conflict_with_the_run(tmp_path: Path, spec: str, flags: list[str],
                                                         named: list[str], capsys: pytest.CaptureFixture) -> None:
    out = tmp_path / "run"
    _empty_run(out, "paper", spec)
    before = (out / "checkpoint.pt").read_bytes()
    rc = main(["train", "--resume", "--out", str(out), "--episodes", "1", "--no-progress", *flags])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1, err
    for text in named:
        assert text in err[0], (text, err[0])
    assert (out / "checkpoint.pt").read_bytes() == before  # nothing was trained or written


def test_resume_accepts_flags_equal_to_the_run(tmp_path: Path, spec: str, capsys: pytest.CaptureFixture) -> None:
    out = tmp_path / "run"
    _empty_run(out, "paper", spec)
    rc = main(["train", "--resume", "--out", str(out), "--episodes", "1", "--no-progress", "--seed", "3",
               "--runs", "1", "--env", "paper", "--set", "uav.power_dbm=40", "--beamformer", "exact",
               "--agent", f"uav={spec}", "--agent", "bs=bs_fixed", "--eval-episodes", "1"])
    assert rc == 0, capsys.readouterr().err
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["episodes"] == 1


def test_a_checkpoint_of_another_run_is_refused(tmp_path: Path, spec: str, capsys: pytest.CaptureFixture) -> None:
    """A two_uav checkpoint copied into a paper run directory: evaluate and --resume both refuse it."""
    _empty_run(tmp_path / "paper", "paper", spec)
    _empty_run(tmp_path / "two", "two_uav", spec)
    (tmp_path / "paper" / "checkpoint.pt").write_bytes((tmp_path / "two" / "checkpoint.pt").read_bytes())
    for argv in (["evaluate", "--checkpoint", str(tmp_path / "paper"), "--episodes", "1"],
                 ["train", "--resume", "--out", str(tmp_path / "paper"), "--episodes", "1", "--no-progress"]):
        assert main(argv) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "belongs to another run" in err[0] and "two_uav" in err[0], err


def test_evaluate_checkpoint_uses_the_runs_scenario_and_beamformer(tmp_path: Path, spec: str,
                                                                   capsys: pytest.CaptureFixture) -> None:
    out = tmp_path / "three"
    rc = main(["train", "--env", "envs/three_uav.toml", "--beamformer", "mrt", "--agent", f"uav={spec}",
               "--episodes", "2", "--out", str(out), "--no-progress", "--eval-episodes", "1"])
    assert rc == 0
    capsys.readouterr()
    assert main(["evaluate", "--checkpoint", str(out), "--episodes", "1", "--json"]) == 0
    captured = capsys.readouterr()
    own = json.loads(captured.out)
    assert own["env"] == "three_uav" and own["beamformer"] == "mrt" and captured.err == ""
    assert own["final_position"] == [[15.0, 50.0, 30.0], [25.0, 50.0, 30.0], [35.0, 50.0, 30.0]]
    # explicit flags override the run's settings, and say so on stderr
    assert main(["evaluate", "--checkpoint", str(out), "--episodes", "1", "--json", "--beamformer", "off",
                 "--set", "uav.power_dbm=37"]) == 0
    captured = capsys.readouterr()
    other = json.loads(captured.out)
    notes = captured.err.strip().splitlines()
    assert other["env"] == "three_uav" and other["beamformer"] == "off"
    assert len(notes) == 2 and "uav.0.power_dbm = 40.0 in the run, 37.0 given" in notes[0]
    assert "--beamformer off" in notes[1] and "'mrt'" in notes[1]
    assert other["uav_power_mean_w"] == 0.0 < own["uav_power_mean_w"]  # the override really applied
    # a scenario whose agents the run was not trained for: one clear line
    assert main(["evaluate", "--checkpoint", str(out), "--env", "paper", "--episodes", "1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "uav_2" in err[0] and "note" not in err[0]


# ----------------------------------------------------------------------------------------------- vector stepping
def _scripted_rollout(scenario: object, seed: int) -> tuple[float, float]:
    """(return, time-averaged CRB) of one straight-line episode in a single env reset with ``seed``."""
    from marl_isac.agents.scripted import FixedBeam, StraightLine
    from marl_isac.envs.uav_isac import UavIsacEnv

    env = UavIsacEnv(scenario, beamformer="exact")
    obs, _ = env.reset(seed=seed)
    line, beam, total, infos = StraightLine(), FixedBeam(), 0.0, {}
    while env.agents:
        acts = {a: line.act(obs[a], env.context(a)) for a in env.uav_agents}
        acts["bs_0"] = beam.act(obs["bs_0"])
        obs, rewards, _, _, infos = env.step(acts)
        total += float(np.mean([rewards[a] for a in env.uav_agents]))
    return total, float(infos["bs_0"]["crb_time_avg"])


def test_runs_are_slots_of_vector_envs_seeded_per_run() -> None:
    """Runs 0 and 2 (equal scenarios) share one vector env, run 1 gets its own; every run's episode is exactly a
    single env's episode reset with episode_seed(seed, run, episode)."""
    from marl_isac.train import episode_seed

    paper, louder = load_scenario("paper"), load_scenario("paper", {"uav.power_dbm": 37.0})
    trainer = Trainer(make_envs([paper, louder, paper], "exact"), {"uav": "straight_line"}, seed=4, eval_every=0)
    assert [v.num_envs for v in trainer.vectors] == [2, 1]
    assert trainer.vector_runs == [[0, 2], [1]] and trainer.slots == [(0, 0), (1, 0), (0, 1)]
    assert trainer.groups == [] and sorted(trainer.scripted) == ["bs_0", "uav_0"]
    for episode in range(2):
        rows = trainer.train_episode()
        for r, scenario in enumerate([paper, louder, paper]):
            ret, crb = _scripted_rollout(scenario, episode_seed(4, r, episode))
            assert rows[r]["crb_time_avg"] == crb and rows[r]["reward"] == pytest.approx(ret, rel=1e-12)
    assert rows[0]["crb_time_avg"] != rows[2]["crb_time_avg"]  # same scenario, different per-run seeds
    # evaluation resets every run with the same seed: equal scenarios give equal CRBs
    crbs = trainer.evaluate(1)
    assert crbs[0] == crbs[2] == _scripted_rollout(paper, 1_000_000)[1] and crbs[1] != crbs[0]


# ----------------------------------------------------------------------------------------------- learner protocol
def test_learners_are_built_by_spec_kind_and_declare_their_schedule(spec: str) -> None:
    from marl_isac.agents.learner import Learner, ScriptedLearner, UpdateSchedule
    from marl_isac.agents.masac import MASAC
    from marl_isac.agents.sac import BatchedSAC
    from marl_isac.agents.spec import (
        SCRIPTED_KINDS,
        SCRIPTED_ROLES,
        SPEC_KINDS,
        ScriptedSpec,
        load_agent_spec,
        make_learner,
    )

    sac = make_learner(load_agent_spec(spec), group="uav", agents=["uav_0", "uav_1"], obs_dim=5, act_dim=2,
                       n_runs=3, seed=7)
    assert isinstance(sac, BatchedSAC) and isinstance(sac, Learner) and sac.learns and not sac.box_actions
    assert sac.schedule == UpdateSchedule(warmup_steps=60, batch_size=32, updates_per_step=1, n_step=1, discount=0.99)
    assert sac.act(np.zeros((3, 2, 5)), deterministic=True).shape == (3, 2, 2)
    assert sac.random_action(2).shape == (3, 2, 2) and np.all(np.abs(sac.random_action(2)) <= 1.0)
    assert sac.make_buffer().n_runs == 3
    with pytest.raises(ConfigError, match="--agent uav: spec action = 'velocity' needs a 2-D action"):
        make_learner(load_agent_spec(spec), group="uav", agents=["uav_0"], obs_dim=5, act_dim=3, n_runs=1, seed=0)
    scripted_specs = [load_agent_spec("straight_line"), load_agent_spec("bs_fixed"), load_agent_spec("bs_oracle"),
                      ScriptedSpec("hover_at", {"point": [35.0, 25.0]})]
    assert sorted(s.kind for s in scripted_specs) == sorted(SCRIPTED_KINDS)  # every scripted kind
    assert set(SPEC_KINDS) == {"sac", "masac", "learner", *SCRIPTED_KINDS}
    assert not sac.uses_state
    masac = make_learner(load_agent_spec("masac"), group="uav", agents=["uav_0", "uav_1"], obs_dim=5, act_dim=2,
                         n_runs=3, seed=7, state_dim=8)
    assert isinstance(masac, MASAC) and isinstance(masac, Learner) and masac.uses_state and masac.n_agents == 2
    buf = masac.make_buffer(10)
    assert (buf.n_runs, buf.n_agents, buf.obs_dim, buf.act_dim, buf.state_dim) == (3, 2, 5, 2, 8)
    for scripted_spec in scripted_specs:  # each on the agent its kind drives (a UAV, or the BS)
        on_bs = SCRIPTED_ROLES[scripted_spec.kind] == "bs"
        learner = make_learner(scripted_spec, group="g", agents=["bs_0" if on_bs else "uav_0"], obs_dim=5,
                               act_dim=1 if on_bs else 2, n_runs=2, seed=0)
        assert isinstance(learner, ScriptedLearner) and isinstance(learner, Learner)
        assert not learner.learns and learner.make_buffer() is None and learner.state_dict() == {}
        assert not learner.uses_state
        assert learner.schedule.updates_due(10**6, 10**6) == 0


def test_update_schedule_counts_warmup_and_batch() -> None:
    from marl_isac.agents.learner import UpdateSchedule

    s = UpdateSchedule(warmup_steps=100, batch_size=32, updates_per_step=2)
    assert s.updates_due(99, 500) == 0  # still warming up
    assert s.updates_due(100, 31) == 0  # not a full batch yet
    assert s.updates_due(100, 32) == 2 and s.updates_due(10_000, 10_000) == 2


def test_scripted_learner_acts_per_run_from_each_context() -> None:
    """The straight line through the protocol: run r's action is the policy's on run r's own position."""
    from marl_isac.agents.learner import ScriptedLearner
    from marl_isac.agents.scripted import StraightLine
    from marl_isac.envs.vector import VectorUavIsacEnv

    vec = VectorUavIsacEnv("two_uav", 2, beamformer="mrt")
    vec.reset(seed=[1, 2])
    move = {a: np.array([[1.0, 0.0], [0.0, -1.0]]) for a in vec.uav_agents}
    observations = vec.step(move)[0]  # the copies now stand at different positions
    learner = ScriptedLearner([StraightLine(), StraightLine()], n_runs=2,
                              obs_dim=vec.observation_space("uav_0").shape[0], act_dim=2)
    ctx = [[vec.context(a, i) for a in vec.uav_agents] for i in range(2)]
    obs = np.stack([observations[a] for a in vec.uav_agents], axis=1)
    acts = learner.act(obs, contexts=ctx)
    assert acts.shape == (2, 2, 2) and acts.dtype == np.float32
    for r in range(2):
        for i in range(2):
            np.testing.assert_array_equal(acts[r, i], StraightLine().act(obs[r, i], ctx[r][i]))
    assert not np.array_equal(acts[0], acts[1])
    with pytest.raises(ValueError, match="context"):
        learner.act(obs)


# ----------------------------------------------------------------------------------------------- device
def test_device_flag_cpu_equals_the_default_run_bit_for_bit(tmp_path: Path, spec: str,
                                                            capsys: pytest.CaptureFixture) -> None:
    """``train --device cpu`` trains exactly the run that no flag trains (weights, metrics), and the learner's
    tensors (networks, optimiser, replay memory) live on the CPU."""
    def train(name: str, *flags: str) -> Trainer:
        out = tmp_path / name
        rc = main(["train", "--env", "paper", "--beamformer", "exact", "--agent", f"uav={spec}", "--episodes", "2",
                   "--seed", "2", "--out", str(out), "--no-progress", "--eval-every", "0", "--eval-episodes", "1",
                   *flags])
        assert rc == 0, capsys.readouterr().err
        return open_run(out, lock=False)

    default, cpu, auto = train("default"), train("cpu", "--device", "cpu"), train("auto", "--device", "auto")
    assert default.env_steps == 120 and default.groups[0].learner.n_updates > 0  # warm-up 60: it learned
    _same(default, cpu)
    if not torch.cuda.is_available():  # auto is the CPU here
        _same(default, auto)
    learner, buffer = cpu.groups[0].learner, cpu.groups[0].buffer
    tensors = [*_weights(cpu), *learner.critic_opt.exp_avg, buffer.sample(4).obs, buffer._obs]
    assert all(t.device == torch.device("cpu") for t in tensors)


def test_device_names_are_checked_and_auto_follows_torch(monkeypatch: pytest.MonkeyPatch, spec: str,
                                                         tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    from marl_isac.agents.sac import SACConfig, resolve_device

    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert resolve_device("auto") == torch.device("cpu") and resolve_device("cpu") == torch.device("cpu")
    with pytest.raises(ConfigError, match=r"^sac.device = 'cuda': .*no GPU"):
        resolve_device("cuda")
    with pytest.raises(ConfigError, match="'tpu': must be one of cpu, cuda, auto"):
        resolve_device("tpu")
    with pytest.raises(ConfigError, match="sac.device = 'gpu'"):
        SACConfig.from_mapping({"device": "gpu"})
    # the CLI: one error line naming the flag, nothing written
    out = tmp_path / "run"
    rc = main(["train", "--agent", f"uav={spec}", "--episodes", "1", "--out", str(out), "--no-progress",
               "--device", "cuda"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "--device = 'cuda'" in err[0] and "no GPU" in err[0]
    assert not out.exists()
    # a spec asking for cuda: refused naming the group's field; --device cpu replaces it
    cuda_spec = tmp_path / "cuda.toml"
    cuda_spec.write_text(Path(spec).read_text() + 'device = "cuda"\n')
    with pytest.raises(ConfigError, match=r"--agent uav: sac.device = 'cuda'"):
        Trainer(make_envs([load_scenario("paper")], "exact"), {"uav": str(cuda_spec)})
    trainer = Trainer(make_envs([load_scenario("paper")], "exact"), {"uav": str(cuda_spec)}, device="cpu")
    assert trainer.groups[0].learner.device == torch.device("cpu")
    with pytest.raises(ConfigError, match="device = 'cuda'"):
        Trainer(make_envs([load_scenario("paper")], "exact"), {"uav": spec}, device="cuda")
    # with a GPU, auto takes it (resolution only: nothing is allocated)
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    assert resolve_device("auto") == torch.device("cuda") and resolve_device("cuda") == torch.device("cuda")


# ------------------------------------------------------------------------------------- rewards the learner sees
def _stored(tmp_path: Path, name: str, extra: str, episodes: int, warmup: int = 600) -> Trainer:
    spec = tmp_path / f"{name}.toml"
    spec.write_text(TINY_SAC.replace("warmup_steps = 60", f"warmup_steps = {warmup}") + extra)
    trainer = Trainer(make_envs([load_scenario("paper")], "exact"), {"uav": str(spec)}, seed=5, eval_every=0)
    trainer.fit(episodes, progress=False)
    return trainer


def test_dropped_shaping_leaves_the_crb_reward(tmp_path: Path) -> None:
    """shaping = "drop": the stored UAV reward is the env's without R_d + R_s, i.e. -iota_crb 10 log(CRB / CRB_ref) +
    time penalty (+ the terminal reward at q_F), read here off the stored next observation (its log-CRB entry);
    "env" stores the env's rewards, which differ from it by exactly the telescoping terms."""
    env_r = _stored(tmp_path, "env", 'shaping = "env"\nreward_norm = "none"\n', 2)
    drop = _stored(tmp_path, "drop", 'shaping = "drop"\nreward_norm = "none"\n', 2)
    s = load_scenario("paper")
    n = 2 * s.n_slots
    buf_d, buf_e = drop.groups[0].buffer, env_r.groups[0].buffer
    assert torch.equal(buf_d._obs[0, :n], buf_e._obs[0, :n])  # the same warm-up episodes
    next_obs = buf_d._next_obs[0, :n].double().numpy()
    done = buf_d._done[0, :n].numpy() > 0.5
    want = -s.reward.iota_crb * next_obs[:, 3] + s.reward.time_penalty + s.reward.terminal_reward * done
    np.testing.assert_allclose(buf_d._rew[0, :n].numpy(), want, rtol=1e-5, atol=1e-5)
    assert done.sum() == 2 and np.abs(buf_e._rew[0, :n].numpy() - want).max() > 0.5  # R_d is ~1 per move


def test_rewards_are_normalised_from_the_warmup(tmp_path: Path) -> None:
    """reward_norm = "warmup": at the first update the warm-up transitions' rewards are mapped to mean 0 and
    standard deviation 1 (non-terminal) and mean 0 (terminal), and every later reward by the same map."""
    raw = _stored(tmp_path, "raw", 'shaping = "drop"\nreward_norm = "none"\n', 2, warmup=70)
    norm = _stored(tmp_path, "norm", 'shaping = "drop"\nreward_norm = "warmup"\n', 2, warmup=70)
    g = norm.groups[0]
    assert g.reward_norm is not None and raw.groups[0].reward_norm is None
    size = len(g.buffer)
    assert size == 120
    r_raw = raw.groups[0].buffer._rew[0, :size].double().numpy()
    r_norm = g.buffer._rew[0, :size].double().numpy()
    done = g.buffer._done[0, :size].numpy() > 0.5
    warm = np.arange(len(r_raw)) < 70  # before the first update both runs are the same
    live = warm & ~done
    assert abs(r_raw[live].mean() - g.reward_norm.shift[0, 0]) < 1e-6
    assert abs(r_raw[live].std() - g.reward_norm.scale[0, 0]) < 1e-6 * max(1.0, r_raw[live].std())
    assert abs(r_raw[warm & done].mean() - g.reward_norm.shift_done[0, 0]) < 1e-5
    assert abs(r_norm[live].mean()) < 1e-5 and abs(r_norm[live].std() - 1.0) < 1e-5
    np.testing.assert_allclose(r_norm[warm & done], 0.0, atol=1e-5)
    # after the first update the rewards are the normalised ones of their own transitions (stored next obs)
    s = load_scenario("paper")
    later = ~warm
    next_obs = g.buffer._next_obs[0, :size].double().numpy()
    raw_later = -s.reward.iota_crb * next_obs[:, 3] + s.reward.time_penalty + s.reward.terminal_reward * done
    want = (raw_later - np.where(done, g.reward_norm.shift_done[0, 0], g.reward_norm.shift[0, 0])) / \
        g.reward_norm.scale[0, 0]
    np.testing.assert_allclose(r_norm[later], want[later], rtol=1e-4, atol=1e-3)


def test_time_input_is_appended_where_the_scenario_lacks_it(tmp_path: Path) -> None:
    """time_input: a single paper UAV's learner sees 4 + 1 inputs, the last the time left (N_u - n) / N_u, in acting,
    in its buffer and in evaluate() (the same CRB as the trainer's own evaluation); two_uav observes it already."""
    from marl_isac.envs.uav_isac import UavIsacEnv
    from marl_isac.evaluate import evaluate
    from marl_isac.train import EVAL_SEED_BASE

    timed = _stored(tmp_path, "timed", "time_input = true\n", 1, warmup=30)
    g = timed.groups[0]
    assert g.time_input and g.learner.obs_dim == 5
    n = load_scenario("paper").n_slots
    np.testing.assert_allclose(g.buffer._obs[0, :n, 4].numpy(), (n - np.arange(n)) / n, rtol=1e-6)
    np.testing.assert_allclose(g.buffer._next_obs[0, :n, 4].numpy(), (n - 1 - np.arange(n)) / n, rtol=1e-6, atol=1e-7)
    env = UavIsacEnv(load_scenario("paper"), beamformer="exact")
    ours = evaluate(env, timed.policies(0), 1, EVAL_SEED_BASE)["crb_time_avg"]
    assert ours == pytest.approx(float(timed.evaluate(1)[0]), rel=1e-12)
    plain = _stored(tmp_path, "plain", "time_input = false\n", 1, warmup=30)
    assert not plain.groups[0].time_input and plain.groups[0].learner.obs_dim == 4
    spec = tmp_path / "two.toml"
    spec.write_text(TINY_SAC + "time_input = true\n")
    two = Trainer(make_envs([load_scenario("two_uav")], "exact"), {"uav": str(spec)}, seed=0)
    assert not two.groups[0].time_input and two.groups[0].learner.obs_dim == two.envs[0].observation_space(
        "uav_0").shape[0]


def test_a_frozen_group_flies_its_trained_policy_run_by_run(tmp_path: Path, spec: str) -> None:
    """Frozen UAVs fly each run's trained deterministic policy: a training episode beside the fixed beam is the
    rollout of that run's trained policies on the episode's seed (the two runs have different weights)."""
    from marl_isac.evaluate import rollout
    from marl_isac.train import episode_seed

    paper = [load_scenario("paper")] * 2
    trained = Trainer(make_envs(paper, "exact"), {"uav": spec}, seed=4, eval_every=0)
    trained.fit(2, progress=False)
    staged = Trainer(make_envs(paper, "exact"), {"uav": spec}, seed=9, eval_every=0,
                     frozen={"uav": trained.groups[0].learner})
    assert staged.groups == [] and staged.frozen == ("uav",) and staged.warmup_steps == 0
    staged.fit(1, progress=False)
    env = make_envs(paper[:1], "exact")[0]
    got = [rollout(env, trained.policies(r), episode_seed(9, r, 0)).crb_time_avg for r in range(2)]
    assert [row["crb_time_avg"] for row in staged.metrics] == pytest.approx(got, rel=1e-12)
    assert got[0] != pytest.approx(rollout(env, trained.policies(1), episode_seed(9, 0, 0)).crb_time_avg, rel=1e-6)


def test_a_bs_learns_beside_frozen_uavs_and_leaves_them_as_they_were(tmp_path: Path, spec: str) -> None:
    """Only the BS learns beside frozen UAVs (their weights untouched, through the BS's warm-up and updates); a
    frozen trainer keeps no run directory; a frozen learner of other shapes or an unknown group is one error."""
    paper = [load_scenario("paper", {"bs.beam": "leak"})] * 2
    trained = Trainer(make_envs(paper, "exact"), {"uav": spec}, seed=4, eval_every=0)
    trained.fit(2, progress=False)
    before = [w.detach().clone() for w in _weights(trained)]
    bs = tmp_path / "bs.toml"
    bs.write_text('kind = "sac"\nbs_beam = "leak"\n[sac]\nhidden = 16\nlayers = 2\nwarmup_steps = 60\n'
                  'batch_size = 32\nbuffer_size = 2000\ngamma = 0.01\n')
    staged = Trainer(make_envs(paper, "exact"), {"uav": spec, "bs": str(bs)}, seed=4, eval_every=0,
                     frozen={"uav": trained.groups[0].learner})
    assert [g.name for g in staged.groups] == ["bs"]
    staged.fit(3, progress=False)  # 60 warm-up steps, then 120 BS updates
    assert staged.env_steps == 180 and staged.metrics[-1]["critic_loss"] != ""
    for a, b in zip(before, _weights(trained), strict=True):
        assert torch.equal(a, b.detach())
    assert set(staged.policies(0)) == {"uav_0", "bs_0"}
    with pytest.raises(ConfigError, match="out_dir must be None"):
        Trainer(make_envs(paper, "exact"), {"uav": spec}, out_dir=tmp_path / "run",
                frozen={"uav": trained.groups[0].learner})
    with pytest.raises(ConfigError, match=r"frozen\['uav'\]: a learner of 2 runs.*needs 1"):
        Trainer(make_envs(paper[:1], "exact"), {"uav": spec}, frozen={"uav": trained.groups[0].learner})
    with pytest.raises(ConfigError, match="frozen = 'drone': not a group of this run"):
        Trainer(make_envs(paper, "exact"), {"uav": spec}, frozen={"drone": trained.groups[0].learner})


def test_the_training_docs_frozen_example_runs_as_written() -> None:
    """docs/training.md's frozen-group example, with one training episode instead of 120: the UAVs train beside the
    fixed beam, then only the BS learns beside them, and run 0's policies include both."""
    import re

    text = (Path(__file__).resolve().parents[1] / "docs" / "training.md").read_text()
    start = text.index("**Frozen groups.**")
    (code,) = re.findall(r"^```python\n(.*?)^```", text[start: text.index("\n## ", start)], flags=re.S | re.M)
    assert code.count(".fit(120)") == 2
    scope: dict = {}
    exec(code.replace(".fit(120)", ".fit(1, progress=False)"), scope)  # noqa: S102 - the docs' own example
    assert [g.name for g in scope["bs"].groups] == ["bs"] and scope["bs"].frozen == ("uav",)
    assert set(scope["policies"]) == {"uav_0", "uav_1", "bs_0"}


def test_n_step_window_releases_discounted_returns_and_bootstrap_weights() -> None:
    """NStepWindow(3, 0.9) on a 5-step episode, computed by hand: the returns, the observation n steps later, and
    the stored done value that makes the critic target r + gamma (1 - done) V = R_n + gamma^n V; n = 1 is the
    one-step transition unchanged."""
    from marl_isac.agents.replay import NStepWindow

    g, T = 0.9, 5
    rew = np.arange(1.0, T + 1)[:, None, None] * np.array([1.0, -2.0])[None, :, None]  # (T, R=2, n=1)
    obs = np.arange(T + 1, dtype=np.float32)[:, None, None, None] * np.ones((1, 2, 1, 3), np.float32)
    for n in (1, 3):
        window, out = NStepWindow(n, g), []
        for t in range(T):
            got = window.push(obs[t], obs[t][..., :2], rew[t], obs[t + 1], t == T - 1)
            released = min(n, T) if t == T - 1 else int(t >= n - 1)  # the last step releases every step held
            assert len(got) == released
            out += got
        assert len(out) == T
        for t, tr in enumerate(out):
            m = min(n, T - t)
            np.testing.assert_allclose(tr.ret, sum(g ** k * rew[t + k] for k in range(m)), rtol=1e-15)
            np.testing.assert_array_equal(tr.obs, obs[t])
            np.testing.assert_array_equal(tr.next_obs, obs[t + m])
            assert tr.terminal == (t + n >= T)
            if tr.terminal:
                assert tr.done == 1.0
            else:
                assert g * (1.0 - tr.done) == pytest.approx(g ** n, rel=1e-15) and (n > 1 or tr.done == 0.0)
    with pytest.raises(ValueError, match="n_step = 0"):
        NStepWindow(0, g)


def test_the_trainer_stores_n_step_returns_of_the_env_rewards(tmp_path: Path, spec: str) -> None:
    """With [sac] n_step = 3 the buffer holds, in order, the discounted 3-step sums of the rewards that the
    one-step run of the same seed stores (the warm-up actions do not depend on n_step), the observation 3 steps
    later, and the bootstrap weight 1 - gamma^2 (1 on the episode's last 3 transitions)."""
    one = Trainer(make_envs([load_scenario("paper")] * 2, "exact"), {"uav": spec}, seed=1, eval_every=0)
    n3 = tmp_path / "n3.toml"
    n3.write_text(TINY_SAC + "n_step = 3\n")
    three = Trainer(make_envs([load_scenario("paper")] * 2, "exact"), {"uav": str(n3)}, seed=1, eval_every=0)
    for t in (one, three):
        t.train_episode()  # 60 steps of warm-up: stored, no update
    b1, b3 = one.groups[0].buffer, three.groups[0].buffer
    T, g = one.n_slots, 0.99
    assert len(b1) == len(b3) == T
    r1 = b1._rew[:, :T].double().numpy()
    want = np.stack([sum(g ** k * r1[:, t + k] for k in range(min(3, T - t))) for t in range(T)], axis=1)
    np.testing.assert_allclose(b3._rew[:, :T].double().numpy(), want, rtol=1e-6)
    torch.testing.assert_close(b3._obs[:, :T], b1._obs[:, :T], rtol=0, atol=0)
    torch.testing.assert_close(b3._next_obs[:, : T - 3], b1._next_obs[:, 2: T - 1], rtol=0, atol=0)
    done = b3._done[:, :T].double().numpy()
    np.testing.assert_allclose(done[:, : T - 3], 1 - g ** 2, rtol=1e-6)
    assert np.all(done[:, T - 3:] == 1.0) and np.all(b1._done[:, : T - 1].numpy() == 0.0)


def test_n_step_returns_with_the_warmup_norm_stay_finite_whatever_the_bootstrap_weight(tmp_path: Path) -> None:
    """gamma = 0.3, n_step = 3 stores done = 1 - 0.09 = 0.91 on every bootstrapping transition: the norm still tells
    them from the terminal ones (done == 1), so its moments, the stored returns and the losses are finite and the
    non-terminal returns are centred; an n_step whose weight float32 cannot hold is one error."""
    spec = tmp_path / "n3.toml"
    spec.write_text(TINY_SAC + 'gamma = 0.3\nn_step = 3\nreward_norm = "warmup"\n')
    trainer = Trainer(make_envs([load_scenario("paper")], "exact"), {"uav": str(spec)}, seed=2, eval_every=0)
    trainer.fit(2, progress=False)
    g = trainer.groups[0]
    assert np.all(np.isfinite([g.reward_norm.shift, g.reward_norm.shift_done, g.reward_norm.scale]))
    done = g.buffer._done[:, :len(g.buffer)].numpy()
    rew = g.buffer._rew[:, :len(g.buffer)].double().numpy()
    assert np.all(np.isfinite(rew))
    np.testing.assert_allclose(np.unique(done), [0.91, 1.0], rtol=1e-6)
    warm = rew[:, :60][done[:, :60] < 1.0]  # the warm-up episode's bootstrapping returns, mapped by their own moments
    assert abs(warm.mean()) < 1e-6 and warm.std() == pytest.approx(1.0, rel=1e-6)
    assert np.isfinite(trainer.metrics[-1]["critic_loss"])
    with pytest.raises(ConfigError, match=r"sac.n_step = 20: with sac.gamma = 0.3 the bootstrap weight"):
        bad = tmp_path / "bad.toml"
        bad.write_text(TINY_SAC + "gamma = 0.3\nn_step = 20\n")
        Trainer(make_envs([load_scenario("paper")], "exact"), {"uav": str(bad)})
