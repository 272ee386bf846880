"""The BenchMARL task (marl_isac.integrations.benchmarl), checked on behaviour when BenchMARL is installed (the
``benchmarl`` extra; skipped otherwise): the specs BenchMARL reads, a rollout through TorchRL that equals the env
itself with the BS on its fixed beam, the config errors, and tiny MASAC / MAPPO experiments end to end whose
actors score the same CRB through marl-isac's evaluation as through a TorchRL rollout."""

from __future__ import annotations

import multiprocessing
import os

os.environ.setdefault("MPLBACKEND", "Agg")

import numpy as np
import pytest

multiprocessing.get_start_method()  # importing torchrl otherwise switches the process to "spawn"
pytest.importorskip("benchmarl")

import torch  # noqa: E402
from torchrl.envs.utils import ExplorationType, check_env_specs, set_exploration_type  # noqa: E402

from marl_isac.agents.scripted import FixedBeam  # noqa: E402
from marl_isac.envs.uav_isac import UavIsacEnv  # noqa: E402
from marl_isac.errors import ActionError, ConfigError  # noqa: E402
from marl_isac.evaluate import evaluate  # noqa: E402
from marl_isac.integrations.benchmarl import (  # noqa: E402
    UavIsacTask,
    UavIsacTaskClass,
    UavTeamEnv,
    benchmarl_policies,
    uav_isac_task,
)

pytestmark = pytest.mark.filterwarnings("ignore:PettingZoo in TorchRL is tested:UserWarning",
                                        "ignore::DeprecationWarning")


def _env(task: UavIsacTaskClass, seed: int = 0):
    return task.get_env_fun(num_envs=1, continuous_actions=True, seed=seed, device="cpu")()


# ---------------------------------------------------------------------------------------------------- specs
@pytest.mark.parametrize(("task", "k"), [(UavIsacTask.PAPER.get_task(), 1),
                                         (uav_isac_task("two_uav", beamformer="exact"), 2)], ids=["paper", "two_uav"])
def test_task_specs_are_the_envs(task: UavIsacTaskClass, k: int) -> None:
    """One group ``uav`` of K agents; observation, action and state specs have the env's shapes and bounds;
    ``max_steps`` is the episode's 60 moves; continuous actions only; TorchRL's spec check passes."""
    env = _env(task)
    par = UavIsacEnv(task.config["scenario"], beamformer=task.config["beamformer"])
    check_env_specs(env, seed=0)
    assert task.group_map(env) == {"uav": [f"uav_{i}" for i in range(k)]}
    assert task.max_steps(env) == par.n_slots == 60
    assert task.supports_continuous_actions() and not task.supports_discrete_actions()
    with pytest.raises(ConfigError, match="continuous_actions"):
        task.get_env_fun(1, False, 0, "cpu")
    obs = task.observation_spec(env)
    assert set(obs.keys()) == {"uav"} and set(obs["uav"].keys()) == {"observation"}
    assert obs["uav", "observation"].shape == (k, *par.observation_space("uav_0").shape)
    act = task.action_spec(env)["uav", "action"]
    assert act.shape == (k, 2)
    torch.testing.assert_close(act.space.low, -torch.ones(k, 2))
    torch.testing.assert_close(act.space.high, torch.ones(k, 2))
    assert task.state_spec(env)["state"].shape == par.state_space.shape == (2 * k + 1 + 1 + 2,)
    assert "crb_time_avg" in task.info_spec(env)["uav", "info"].keys()
    assert task.action_mask_spec(env) is None
    env.close()


def test_learn_bs_adds_the_bs_group() -> None:
    """With ``learn_bs`` the BS is a second group acting on rho in [0, 1]."""
    task = uav_isac_task("paper", learn_bs=True, overrides={"bs.beam": "param"})
    env = _env(task)
    assert task.group_map(env) == {"uav": ["uav_0"], "bs": ["bs_0"]}
    act = task.action_spec(env)["bs", "action"]
    assert act.shape == (1, 1)
    torch.testing.assert_close(act.space.low, torch.zeros(1, 1))
    torch.testing.assert_close(act.space.high, torch.ones(1, 1))
    check_env_specs(env, seed=0)
    env.close()


# ---------------------------------------------------------------------------------------------------- rollout
@pytest.mark.parametrize("horizon_terminal", [True, False])
def test_torchrl_rollout_equals_the_env_with_a_fixed_beam(horizon_terminal: bool) -> None:
    """Two-UAV task, fixed random actions: the TorchRL rollout's observations, rewards, state and infos equal the
    parallel env's own with ``bs_0`` on ``FixedBeam(1.0)`` (same seed); the episode ends after 60 moves, terminated
    or truncated as configured."""
    task = uav_isac_task("two_uav", beamformer="exact", horizon_terminal=horizon_terminal)
    env = _env(task)
    n, seed = 60, 7
    actions = torch.as_tensor(np.random.default_rng(0).uniform(-1, 1, (n, 2, 2)), dtype=torch.float32)
    td = env.reset(seed=seed)
    steps = []
    for t in range(n):
        td["uav", "action"] = actions[t]
        td = env.step(td)
        steps.append(td["next"].clone())
        td = td["next"]
    par = UavIsacEnv("two_uav", beamformer="exact")
    obs, _ = par.reset(seed=seed)
    bs = FixedBeam(1.0)
    for t in range(n):
        a = {"uav_0": actions[t, 0].numpy(), "uav_1": actions[t, 1].numpy(), "bs_0": bs.act(obs["bs_0"])}
        obs, rewards, _, _, infos = par.step(a)
        got = steps[t]
        np.testing.assert_allclose(got["uav", "observation"].numpy(), np.stack([obs["uav_0"], obs["uav_1"]]),
                                   rtol=1e-6, atol=1e-6)
        np.testing.assert_allclose(got["uav", "reward"].squeeze(-1).numpy(), [rewards["uav_0"], rewards["uav_1"]],
                                   rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(got["state"].numpy(), par.state(), rtol=1e-6, atol=1e-6)
        assert float(got["uav", "info", "crb_time_avg"][0]) == pytest.approx(infos["uav_0"]["crb_time_avg"],
                                                                             rel=1e-6)
        last = t == n - 1
        assert bool(got["done"]) is last
        assert bool(got["terminated"]) is (last and horizon_terminal)
        assert bool(got["truncated"]) is (last and not horizon_terminal)
    assert not par.agents  # the env's episode ended on the same step
    assert float(steps[-1]["uav", "info", "crb_time_avg"][0]) == pytest.approx(np.mean(par.crb_history), rel=1e-6)
    env.close()


def test_team_env_refuses_a_bs_action_when_scripted() -> None:
    env = UavTeamEnv(UavIsacEnv("paper"), FixedBeam(1.0))
    assert env.possible_agents == ["uav_0"]
    env.reset(seed=0)
    with pytest.raises(ActionError, match="bs_0"):
        env.step({"uav_0": np.zeros(2, np.float32), "bs_0": np.ones(1, np.float32)})


@pytest.mark.parametrize(("config", "field"), [
    ({"scenerio": "paper"}, "scenerio"),
    ({"bs_rho": 1.5}, "bs_rho"),
    ({"learn_bs": "yes"}, "learn_bs"),
    ({"horizon_terminal": 1}, "horizon_terminal"),
    ({"overrides": ["uav.power_dbm", 37]}, "overrides"),
    ({"scenario": "no_such_scenario"}, "no_such_scenario"),
])
def test_bad_config_is_one_config_error(config: dict, field: str) -> None:
    with pytest.raises(ConfigError, match=field):
        UavIsacTask.PAPER.get_task(config)


# ---------------------------------------------------------------------------------------------------- experiments
def _tiny_experiment(algorithm: str, tmp_path):
    from benchmarl.algorithms import MappoConfig, MasacConfig
    from benchmarl.experiment import Experiment, ExperimentConfig
    from benchmarl.models.mlp import MlpConfig

    cfg = ExperimentConfig.get_from_yaml()
    cfg.max_n_frames = 240
    cfg.evaluation = False
    cfg.render = False
    cfg.loggers = []
    cfg.create_json = False
    cfg.checkpoint_at_end = False
    cfg.save_folder = str(tmp_path)
    cfg.lr = 1e-3
    cfg.off_policy_collected_frames_per_batch = cfg.on_policy_collected_frames_per_batch = 120
    cfg.off_policy_n_envs_per_worker = cfg.on_policy_n_envs_per_worker = 2
    cfg.off_policy_n_optimizer_steps = 4
    cfg.off_policy_train_batch_size = 32
    cfg.on_policy_minibatch_size = 60
    cfg.on_policy_n_minibatch_iters = 2
    algo = {"masac": MasacConfig, "mappo": MappoConfig}[algorithm].get_from_yaml()
    model = MlpConfig.get_from_yaml()
    model.num_cells = [32, 32]
    task = uav_isac_task("two_uav", beamformer="exact")
    return Experiment(task=task, algorithm_config=algo, model_config=model, critic_model_config=model, seed=0,
                      config=cfg)


@pytest.mark.parametrize("algorithm", ["masac", "mappo"])
def test_tiny_experiment_trains_and_scores_through_marl_isac(algorithm: str, tmp_path) -> None:
    """240 frames (4 episodes) of BenchMARL on two UAVs: the actor's parameters move, and its deterministic
    actions give the same time-averaged CRB (7a) through :func:`marl_isac.evaluate.evaluate` (one UAV's row at a
    time) as through a TorchRL rollout of BenchMARL's own policy on the joint observation, for two seeds."""
    torch.manual_seed(0)
    experiment = _tiny_experiment(algorithm, tmp_path)
    actor = experiment.group_policies["uav"]
    before = [p.detach().clone() for p in actor.parameters()]
    experiment.run()
    assert experiment.total_frames == 240
    assert any(not torch.equal(b, p) for b, p in zip(before, actor.parameters(), strict=True))

    par = UavIsacEnv("two_uav", beamformer="exact")
    policies = benchmarl_policies(experiment, par)
    assert set(policies) == {"uav_0", "uav_1", "bs_0"}
    env = _env(experiment.task)
    for seed in (3, 4):
        ours = evaluate(par, policies, episodes=1, seed=seed)["crb_time_avg"]
        with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
            td = env.rollout(60, policy=actor, auto_reset=False, tensordict=env.reset(seed=seed))
        assert td["next", "done"][-1].all() and not td["next", "done"][:-1].any()
        theirs = float(td["next", "uav", "info", "crb_time_avg"][-1, 0])
        assert np.isfinite(ours) and 1e-5 < ours < 1e-3
        assert ours == pytest.approx(theirs, rel=1e-5)
    # the task's log_info: the mean (7a) of the episodes that ended in a batch
    logged = UavIsacTaskClass.log_info(td.unsqueeze(0))
    assert logged["crb_time_avg"] == pytest.approx(theirs, rel=1e-6)
    env.close()
    experiment.close()
