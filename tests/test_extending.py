"""The four worked examples of docs/extending.md (examples/extending/), each run for real on a small budget, each
checked on a property of what it produced: a beamformer, a learner, a scenario file and a study method."""

from __future__ import annotations

import importlib
import json
import sys
from collections.abc import Iterator
from pathlib import Path
from types import ModuleType

import numpy as np
import pytest
import torch

from marl_isac.agents.replay import Batch
from marl_isac.agents.scripted import FixedBeam, StraightLine
from marl_isac.beamforming import registry
from marl_isac.cli import main
from marl_isac.config import load_scenario, scenario_from_dict, scenario_to_dict
from marl_isac.envs.uav_isac import parallel_env
from marl_isac.errors import ConfigError
from marl_isac.evaluate import evaluate, rollout
from marl_isac.experiments import study

REPO = Path(__file__).resolve().parents[1]
EXAMPLES = REPO / "examples" / "extending"
MODULES = ("my_beamformer", "my_learner", "my_study_method")


@pytest.fixture
def example(monkeypatch: pytest.MonkeyPatch) -> Iterator[object]:
    """Import an example module by name, as a user would with examples/extending on the path; what it registers
    (a beamformer, a method kind) is undone after the test, so no other test sees it."""
    monkeypatch.syspath_prepend(str(EXAMPLES))
    monkeypatch.setattr(registry, "_REGISTRY", dict(registry._REGISTRY))
    monkeypatch.setattr(study, "METHOD_KINDS", dict(study.METHOD_KINDS))

    def load(name: str) -> ModuleType:
        sys.modules.pop(name, None)
        return importlib.import_module(name)

    yield load
    for name in MODULES:  # imported by a test or by the trainer (a learner factory)
        sys.modules.pop(name, None)


def _straight(env: object) -> dict[str, object]:
    return {a: StraightLine() for a in env.uav_agents} | {"bs_0": FixedBeam(1.0)}


def _error_line(capsys: pytest.CaptureFixture[str], argv: list[str]) -> str:
    """Run the CLI in-process: exit 2 and one error line, returned."""
    rc = main(argv)
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "Traceback" not in err[0], (rc, err)
    return err[0]


# ------------------------------------------------------------------------------------------------ 1. a beamformer
def test_beamformer_is_feasible_and_between_the_optimum_and_silence(example) -> None:
    """Registered by name, used by parallel_env and rollout: along the same straight-line episode (same fading)
    every slot's CRB lies between the exact optimum of (12) and the BS alone, the CUs never drop below gamma, and
    the UAV sends its full P_um wherever a CU allows any AN."""
    example("my_beamformer")
    assert "zero_forcing" in registry.beamformer_names()
    runs = {}
    for name in ("exact", "zero_forcing", "off"):
        env = parallel_env("paper", beamformer=name)
        runs[name] = rollout(env, _straight(env), seed=3)
    ex, zf, off = (runs[n].crb for n in ("exact", "zero_forcing", "off"))
    assert np.all(zf >= ex * (1 - 1e-12)) and np.all(zf <= off * (1 + 1e-12))
    assert np.mean(zf) < 0.95 * np.mean(off)  # it illuminates the target: well below the BS alone
    assert runs["zero_forcing"].sinr_violations == 0
    p_max = env.scenario.uavs[0].power_w
    power = runs["zero_forcing"].uav_power_w[:, 0]
    sent = power > 0
    assert sent.sum() == len(power) - runs["zero_forcing"].infeasible_slots  # silent only in infeasible slots
    np.testing.assert_allclose(power[sent], p_max, rtol=1e-12)


def test_beamformer_batches_and_declares_its_limits(example) -> None:
    """Three UAVs share the CU (evaluate by name: no violation), a batch of copies gives each copy's single-env
    episode, and a two-target scenario is refused by its max_targets declaration, by name."""
    example("my_beamformer")
    env = parallel_env("three_uav", beamformer="zero_forcing")
    summary = evaluate(env, _straight(env), episodes=1, seed=0)
    assert summary["sinr_violations"] == 0 and summary["uav_power_mean_w"] > 0
    from marl_isac.envs.vector import VectorUavIsacEnv

    vec = VectorUavIsacEnv("three_uav", 3, beamformer="zero_forcing")
    vec.reset(seed=[5, 6, 7])
    singles = [parallel_env("three_uav", beamformer="zero_forcing") for _ in range(3)]
    for c, e in enumerate(singles):
        e.reset(seed=5 + c)
    for _ in range(4):
        actions = {a: np.zeros((3, *vec.action_space(a).shape), dtype=np.float32) for a in vec.possible_agents}
        vec.step(actions)
        for c, e in enumerate(singles):
            e.step({a: actions[a][c] for a in e.agents})
    for c, e in enumerate(singles):
        np.testing.assert_allclose(vec.crb_history[c], e.crb_history, rtol=1e-12)
    with pytest.raises(ConfigError, match="zero_forcing.*at most 1 targets"):
        parallel_env("two_uav_two_target", beamformer="zero_forcing")


# ------------------------------------------------------------------------------------------------ 2. a learner
def _train(out: Path, episodes: int, *extra: str) -> int:
    return main(["train", "--env", "paper", "--episodes", str(episodes), "--out", str(out), "--no-progress",
                 "--eval-every", "0", "--eval-episodes", "1", *extra])


AGENTS = ["--agent", f"uav={EXAMPLES / 'my_learner.toml'}", "--agent", "bs=bs_fixed"]


def _learner_state(out: Path) -> dict:
    from marl_isac import checkpoint as ckpt

    return ckpt.read_checkpoint(out / "checkpoint.pt", "trainer")["state"]["groups"]["uav"]["learner"]


def _rows(out: Path) -> list[list[str]]:
    lines = (out / "metrics.csv").read_text().splitlines()
    wall = lines[0].split(",").index("wall_s")
    return [[v for i, v in enumerate(line.split(",")) if i != wall] for line in lines]


def test_learner_trains_from_an_agent_file_and_resumes_exactly(example, tmp_path: Path,
                                                                capsys: pytest.CaptureFixture[str]) -> None:
    """``marl-isac train`` builds the learner the agent file names; 2 episodes then --resume to 4 give the same
    learner state and metrics as 4 at once (its state_dict is complete); the learner moved (theta != 0); resuming
    without naming the factory is refused (the run's code is not run unasked)."""
    assert _train(tmp_path / "once", 4, *AGENTS) == 0  # the fixture put examples/extending on the path
    assert _train(tmp_path / "twice", 2, *AGENTS) == 0
    line = _error_line(capsys, ["train", "--resume", "--episodes", "4", "--out", str(tmp_path / "twice")])
    assert "my_learner:make_learner" in line and "--trust-factories" in line
    assert _train(tmp_path / "twice", 4, "--resume", *AGENTS) == 0
    once, twice = _learner_state(tmp_path / "once"), _learner_state(tmp_path / "twice")
    assert once == twice and np.any(np.asarray(once["theta"]) != 0.0)
    assert _rows(tmp_path / "once") == _rows(tmp_path / "twice") and len(_rows(tmp_path / "once")) == 5
    run = json.loads((tmp_path / "once" / "run.json").read_text())
    assert run["identity"]["specs"]["uav"] == {"kind": "learner", "factory": "my_learner:make_learner",
                                               "params": {"step_size": 0.05, "sigma": 0.3, "batch_size": 32,
                                                          "capacity": 256}}


def test_learner_update_climbs_the_reward(example) -> None:
    """The learning rule is a policy gradient: on a reward -(a - a*)^2, on-policy batches drive theta to a*."""
    mod = example("my_learner")
    learner = mod.make_learner(obs_dim=3, act_dim=2, n_runs=2, n_agents=1, seed=0, state_dim=0, step_size=0.01,
                               sigma=0.15)
    goal = np.array([[0.3, -0.2], [-0.35, 0.1]])  # one a* per run, inside [-1, 1] (no clipping)
    obs = np.zeros((2, 64, 3), dtype=np.float32)
    for _ in range(400):
        act = learner.act(obs, deterministic=False).astype(float)  # (R, 64, 2): 64 draws per run
        rew = -np.sum((act - goal[:, None, :]) ** 2, axis=-1)
        t = torch.as_tensor
        learner.update(Batch(t(obs), t(act, dtype=torch.float32), t(rew, dtype=torch.float32), t(obs),
                             torch.zeros(2, 64)))
    np.testing.assert_allclose(learner.act(obs[:, :1], deterministic=True)[:, 0], goal, atol=0.05)


def test_learner_file_is_checked_on_load_and_imports_nothing(example, tmp_path: Path) -> None:
    from marl_isac.agents.spec import load_agent_spec

    sys.modules.pop("my_learner", None)
    spec = load_agent_spec(EXAMPLES / "my_learner.toml")
    assert spec.kind == "learner" and "my_learner" not in sys.modules  # loading runs no code it only names
    bad = tmp_path / "bad.toml"
    for text, field in (('kind = "learner"\nfactory = "my_learner"\n', "factory"),
                        ('kind = "learner"\nfactory = "my_learner:make_learner"\n[params]\nseed = 3\n', "params.seed"),
                        ('kind = "learner"\nfactory = "m:f"\nnets = 2\n', "nets")):
        bad.write_text(text)
        with pytest.raises(ConfigError, match=f"bad.toml: {field}"):
            load_agent_spec(bad)


# ------------------------------------------------------------------------------------------------ 3. a scenario
def test_scenario_file_is_validated_and_runs(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """Loaded as written (and exactly back), refused on one line naming a bad field, and evaluated and trained by
    the CLI: the second CU binds (12b) (less than P_um on average, no violation), and the UAV's AN still lowers the
    CRB below the BS alone's."""
    path = EXAMPLES / "my_scenario.toml"
    s = load_scenario(path)
    assert (s.name, s.n_cus, s.radio.sinr_threshold_db, s.beamformer.kind) == ("two_cu", 2, 15.0, "crb_fast")
    assert scenario_from_dict(scenario_to_dict(s)) == s
    bad = tmp_path / "bad.toml"
    bad.write_text(path.read_text().replace("sinr_threshold_db = 15.0", "sinr_threshold_db = 150.0"))
    line = _error_line(capsys, ["evaluate", "--env", str(bad), "--episodes", "1"])
    assert "bad.toml" in line and "radio.sinr_threshold_db = 150" in line
    out = {}
    for bf in ("crb_fast", "off"):
        assert main(["evaluate", "--env", str(path), "--episodes", "1", "--json", "--beamformer", bf]) == 0
        out[bf] = json.loads(capsys.readouterr().out)
    assert out["crb_fast"]["sinr_violations"] == 0
    assert 0 < out["crb_fast"]["uav_power_mean_w"] < 0.95 * s.uavs[0].power_w
    assert out["crb_fast"]["crb_time_avg"] < 0.95 * out["off"]["crb_time_avg"]
    assert main(["train", "--env", str(path), "--episodes", "1", "--out", str(tmp_path / "run"), "--no-progress",
                 "--eval-every", "0", "--eval-episodes", "1"]) == 0
    run = json.loads((tmp_path / "run" / "run.json").read_text())
    assert scenario_from_dict(run["identity"]["scenarios"][0]) == s


# ------------------------------------------------------------------------------------------------ 4. a study method
def test_study_method_runs_in_a_study(example, tmp_path: Path) -> None:
    """The registered kind runs beside the built-in ones: its UAVs pass exactly over the target (the straight line
    does not), every K >= 1 row lies below the BS alone, and a bad key value is refused when the file is loaded."""
    example("my_study_method")
    summary = study.run_study(tmp_path / "out", study.load_study(EXAMPLES / "my_study.toml"), backend="serial",
                              progress=False)
    rows = {(r["uavs"], r["method"]): r["crb_mean"] for r in summary["rows"]}
    assert {(1, "over_target"), (2, "over_target"), (1, "straight"), (0, "bs_only")} <= set(rows)
    assert all(v < rows[(0, "bs_only")] for (k, _), v in rows.items() if k >= 1)
    raw = json.loads((tmp_path / "out" / "raw.json").read_text())
    target = np.array([40.0, 30.0])
    for k in (1, 2):
        path = np.asarray(raw[f"paper/{k}/over_target"]["path"])  # (N_u, K, 2)
        spots = target + np.array([[5.0 * (i - (k - 1) / 2), 0.0] for i in range(k)])
        assert np.min(np.linalg.norm(path - spots, axis=-1), axis=0).max() < 1e-9
    straight = np.asarray(raw["paper/1/straight"]["path"])
    assert np.min(np.linalg.norm(straight[:, 0] - target, axis=-1)) > 10.0
    bad = tmp_path / "bad.toml"
    bad.write_text((EXAMPLES / "my_study.toml").read_text().replace("target = 0", "target = 5"))
    with pytest.raises(ConfigError, match="over_target.*target = 5"):
        study.load_study(bad)
    with pytest.raises(ValueError, match="already registered"):
        study.register_method("over_target", study.METHOD_KINDS["over_target"])


def test_examples_are_complete_files() -> None:
    """Every file docs/extending.md walks through exists (and nothing else hides there)."""
    assert sorted(p.name for p in EXAMPLES.iterdir() if p.suffix in (".py", ".toml")) == [
        "my_beamformer.py", "my_learner.py", "my_learner.toml", "my_scenario.toml", "my_study.toml",
        "my_study_method.py"]
