"""The environment in the MARL ecosystem: TorchRL's PettingZoo wrapper (with the centralised state) and Gymnasium's
asynchronous vector env (worker processes), checked on behaviour: specs, episode boundaries, numbers that agree
with the env's own infos and with a serial run."""

from __future__ import annotations

import multiprocessing
import os

os.environ.setdefault("MPLBACKEND", "Agg")

import gymnasium
import numpy as np
import pytest
import torch
from gymnasium.vector import AutoresetMode

from marl_isac.envs import ENV_ID, JOINT_ENV_ID, JointUavEnv, SingleUavEnv, parallel_env
from marl_isac.envs import env as marl_env


def _import_torchrl() -> tuple:
    """TorchRL's wrapper and checker. Importing torchrl switches the process-wide multiprocessing start method to
    "spawn" unless one is fixed already; fixing the platform's default first keeps every other test (and the async
    vector env below) on the start method it would have had without this module."""
    multiprocessing.get_start_method()  # fixes the default context (allow_none=False)
    from torchrl.envs.libs.pettingzoo import PettingZooWrapper
    from torchrl.envs.utils import check_env_specs

    return PettingZooWrapper, check_env_specs

pytestmark = pytest.mark.filterwarnings("ignore:PettingZoo in TorchRL is tested:UserWarning")


# ---------------------------------------------------------------------------------------------------- TorchRL
@pytest.mark.parametrize(("scenario", "beamformer"), [("paper", "exact"), ("three_uav", "mrt")])
def test_torchrl_pettingzoo_wrapper(scenario: str, beamformer: str) -> None:
    """``PettingZooWrapper(env, return_state=True)`` passes ``check_env_specs``; a two-episode rollout ends each
    episode after N_u - 1 steps, and its state, infos and running (7a) agree with each other."""
    start_method = multiprocessing.get_start_method()
    PettingZooWrapper, check_env_specs = _import_torchrl()  # noqa: N806 - classes
    assert multiprocessing.get_start_method() == start_method
    par = parallel_env(scenario, beamformer=beamformer)  # three_uav with mrt: the fast beamformer of the API tests
    env = PettingZooWrapper(par, return_state=True, seed=0)
    check_env_specs(env, seed=0)
    k, n = par.n_uavs, par.n_slots
    assert env.observation_spec["state"].shape == par.state_space.shape
    torch.manual_seed(0)
    td = env.rollout(2 * n, break_when_any_done=False)  # TorchRL resets by itself after the first episode
    assert td.batch_size == (2 * n,)
    done = td["next", "done"].squeeze(-1)
    assert done.nonzero().squeeze(-1).tolist() == [n - 1, 2 * n - 1]
    assert td["next", "uav", "truncated"][done].all() and not td["next", "uav", "terminated"].any()

    s = par.scenario
    center = torch.tensor([np.mean(s.area_x_m), np.mean(s.area_y_m)], dtype=torch.float32)
    half = torch.tensor([np.ptp(s.area_x_m), np.ptp(s.area_y_m)], dtype=torch.float32) / 2
    pos = td["next", "uav", "info", "position_m"][..., :2]  # (2n, K, 2)
    state = td["next", "state"]
    torch.testing.assert_close(state[:, : 2 * k], ((pos - center) / half).reshape(2 * n, 2 * k), atol=1e-5, rtol=0)
    slot = td["next", "uav", "info", "slot"][:, 0]
    torch.testing.assert_close(state[:, 2 * k], (n - slot) / n, atol=1e-6, rtol=0)
    # the second episode restarts at q_I (the root entry at index n is TorchRL's reset)
    start = torch.tensor(np.array([u.start_xyz_m for u in s.uavs]), dtype=torch.float32)
    torch.testing.assert_close(td["uav", "info", "position_m"][n], start)
    torch.testing.assert_close(td["uav", "info", "position_m"][0], start)
    for ep in range(2):  # crb_time_avg at an episode's last step: the mean of crb_mean over its N_u slots
        first = td["bs", "info", "crb_mean"][ep * n, :1]  # the reset slot
        crb = torch.cat([first, td["next", "bs", "info", "crb_mean"][ep * n:(ep + 1) * n, 0]])
        got = td["next", "bs", "info", "crb_time_avg"][(ep + 1) * n - 1, 0]
        torch.testing.assert_close(got, crb.double().mean().float(), rtol=1e-5, atol=0)
    # fresh fading in the second episode: the SINR history differs
    sinr = td["next", "bs", "info", "sinr_db"][:, 0]
    assert not torch.equal(sinr[:n], sinr[n:])
    env.close()


# ---------------------------------------------------------------------------------------------------- Gymnasium
def _serial(env_id: str, kwargs: dict, seed: int, actions: np.ndarray) -> list[tuple]:
    """The same steps as one copy of the vector env, on one env in this process (NEXT_STEP autoreset by hand)."""
    env = gymnasium.make(env_id, **kwargs)
    out = [(env.reset(seed=seed)[0], 0.0, False, False)]
    reset_next = False
    for a in actions:
        if reset_next:
            out.append((env.reset()[0], 0.0, False, False))
            reset_next = False
            continue
        obs, reward, term, trunc, _ = env.step(a)
        out.append((obs, reward, term, trunc))
        reset_next = term or trunc
    env.close()
    return out


@pytest.mark.parametrize(("env_id", "kwargs", "cls"), [
    (ENV_ID, {"scenario": "paper"}, SingleUavEnv),
    (JOINT_ENV_ID, {"scenario": "two_uav", "beamformer": "exact"}, JointUavEnv),
], ids=["paper-single", "two_uav-joint"])
def test_gymnasium_async_vector_env(env_id: str, kwargs: dict, cls: type) -> None:
    """Four copies in worker processes: the autoreset mode is declared, every copy equals a serial run of its seed
    (truncation after N_u - 1 steps, then the NEXT_STEP reset), and the infos arrive as stacked numbers."""
    n_envs, seed = 4, 10
    venv = gymnasium.make_vec(env_id, num_envs=n_envs, vectorization_mode="async", **kwargs)
    try:
        assert isinstance(venv, gymnasium.vector.AsyncVectorEnv)
        assert venv.metadata["autoreset_mode"] == AutoresetMode.NEXT_STEP
        single = cls(**kwargs)
        n = single.par_env.n_slots
        assert venv.single_action_space == single.action_space
        assert venv.single_observation_space == single.observation_space
        rng = np.random.default_rng(0)
        actions = rng.uniform(-1.2, 1.2, (n + 3, n_envs, *single.action_space.shape)).astype(np.float32)
        obs, info = venv.reset(seed=seed)
        got = [[(obs[i], 0.0, False, False)] for i in range(n_envs)]
        last_info = info
        for t in range(n + 3):
            obs, reward, term, trunc, info = venv.step(actions[t])
            for i in range(n_envs):
                got[i].append((obs[i], float(reward[i]), bool(term[i]), bool(trunc[i])))
            if t == n - 1:
                last_info = info
        for i in range(n_envs):
            want = _serial(env_id, kwargs, seed + i, actions[:, i])
            assert len(got[i]) == len(want)
            for t, (g, w) in enumerate(zip(got[i], want, strict=True)):
                np.testing.assert_array_equal(g[0], w[0], err_msg=f"copy {i}, step {t}")
                assert g[1:] == w[1:], (i, t, g[1:], w[1:])
            assert [x[3] for x in got[i]].index(True) == n  # truncated on the (N_u - 1)-th step, once
        # infos: one array per key over the copies, numbers only; (7a) at the last step of every copy
        crb_avg = last_info["crb_time_avg"]
        assert crb_avg.shape == (n_envs,) and np.all(np.isfinite(crb_avg)) and np.all(crb_avg > 0)
        assert len(set(crb_avg.tolist())) == n_envs  # different seeds, different fading
        assert last_info["slot"].tolist() == [n] * n_envs
        assert last_info["beamformer_status"].dtype.kind in "iu"
    finally:
        venv.close()


# ---------------------------------------------------------------------------------------------------- PettingZoo
def test_pettingzoo_registry_builds_the_parallel_and_aec_forms() -> None:
    """``pettingzoo.make`` builds the registered env (under the id and PettingZoo's ``_v0`` spelling) with the
    constructor's arguments, and its episode is the direct constructor's; the AEC form steps the same slots."""
    import pettingzoo

    from marl_isac.envs import PETTINGZOO_ENV_ID, UavIsacEnv, raw_env

    par = pettingzoo.make("parallel", PETTINGZOO_ENV_ID, scenario="two_uav", beamformer="mrt",
                          render_mode="rgb_array")
    assert isinstance(par, UavIsacEnv) and par.render_mode == "rgb_array" and par.n_uavs == 2
    assert pettingzoo.spec("parallel", "marl_isac/uav_isac_v0").id == PETTINGZOO_ENV_ID
    ref = parallel_env("two_uav", beamformer="mrt")
    obs, _ = par.reset(seed=3)
    want, _ = ref.reset(seed=3)
    aec = pettingzoo.make("aec", "marl_isac/uav_isac_v0", scenario="two_uav", beamformer="mrt")
    assert isinstance(aec, pettingzoo.AECEnv) and isinstance(raw_env("two_uav", beamformer="mrt"), pettingzoo.AECEnv)
    aec.reset(seed=3)
    rng = np.random.default_rng(0)
    for _ in range(3):
        for a in par.agents:
            np.testing.assert_array_equal(obs[a], want[a])
            np.testing.assert_array_equal(aec.observe(a), want[a])
        acts = {a: par.action_space(a).sample() for a in par.agents}
        acts = {a: rng.uniform(-1, 1, par.action_space(a).shape).astype(np.float32) for a in acts}
        obs, *_ = par.step(acts)
        want, *_ = ref.step(acts)
        for _ in range(len(aec.agents)):
            aec.step(acts[aec.agent_selection])


def test_max_cycles_sets_the_number_of_slots() -> None:
    """``max_cycles=n`` (PettingZoo's horizon argument, through ``pettingzoo.make`` too): n slots of the scenario's
    dt_s, so horizon_s = n dt_s; every agent is truncated after n steps, the time left counts down over n, and the
    UAV still lands on q_F at the last move (7e)."""
    import pettingzoo

    from marl_isac.envs import PETTINGZOO_ENV_ID

    n = 52  # the paper's q_F is 50 slots of V_max dt away
    par = pettingzoo.make("parallel", PETTINGZOO_ENV_ID, scenario="paper", beamformer="exact", max_cycles=n)
    s = par.scenario
    assert par.n_slots == n and s.dt_s == 1.0 and s.horizon_s == n * s.dt_s
    par.reset(seed=0)
    rng = np.random.default_rng(1)
    steps = 0
    while par.agents:
        obs, _, terms, truncs, infos = par.step({a: rng.uniform(-1, 1, par.action_space(a).shape)
                                                 for a in par.agents})
        steps += 1
        assert not any(terms.values()) and all(truncs.values()) == (steps == n)
        assert obs["bs_0"][0] == pytest.approx((n - steps) / n, abs=1e-7)
    assert steps == n
    np.testing.assert_allclose(infos["uav_0"]["position_m"], s.uavs[0].end_xyz_m, atol=1e-9)
    # the same through the constructor and the AEC form; an override of dt_s applies before max_cycles
    assert parallel_env("paper", beamformer="exact", max_cycles=n).n_slots == n
    half = parallel_env("paper", beamformer="exact", max_cycles=120, overrides={"scenario.dt_s": 0.5})
    assert half.scenario.horizon_s == 60.0 and half.n_slots == 120
    assert marl_env("paper", beamformer="exact", max_cycles=n).unwrapped.n_slots == n
    assert parallel_env("paper", beamformer="exact", max_cycles=None).n_slots == 60


def test_pettingzoos_max_cycles_convention_test_passes() -> None:
    """PettingZoo's own ``max_cycles_test`` (4 cycles, parallel and AEC forms) on a paper scenario whose q_F is
    3 m from q_I, so that 4 slots reach it."""
    import functools
    from types import SimpleNamespace

    from pettingzoo.test import max_cycles_test

    kwargs = {"beamformer": "exact", "overrides": {"uav.end_m": [25.0, 3.0]}}
    max_cycles_test(SimpleNamespace(parallel_env=functools.partial(parallel_env, "paper", **kwargs),
                                    env=functools.partial(marl_env, "paper", **kwargs)))


@pytest.mark.parametrize("bad", [0, -1, 10_001, 1.5, True, "60", np.float64(60.0)])
def test_max_cycles_outside_its_range_is_one_clear_error(bad: object) -> None:
    from marl_isac.errors import ConfigError

    with pytest.raises(ConfigError, match=r"max_cycles = .*: must be None or an integer in \[1, 10000\]"):
        parallel_env("paper", beamformer="exact", max_cycles=bad)


def test_max_cycles_too_short_to_reach_q_f_or_set_twice_is_refused() -> None:
    from marl_isac.errors import ConfigError

    with pytest.raises(ConfigError, match=r"max_cycles = 49 .*uav\[0\]\.end_m .*unreachable"):
        parallel_env("paper", beamformer="exact", max_cycles=49)
    with pytest.raises(ConfigError, match=r"max_cycles = 60 and overrides\['scenario.horizon_s'\]"):
        parallel_env("paper", beamformer="exact", max_cycles=60, overrides={"scenario.horizon_s": 70.0})


# ---------------------------------------------------------------------------------------------------- SuperSuit
def test_supersuit_vector_env_with_padded_spaces() -> None:
    """SuperSuit's Markov vector env needs one observation and one action space for all agents: the BS's differ
    from the UAVs', so ``pad_observations_v0`` and ``pad_action_space_v0`` come first (docs/environment-api.md).
    Each copy's rows are then its agents' observations zero-padded (copy i seeded s + i), a full episode runs, and
    the padded BS action reaches the env as its own first entry."""
    ss = pytest.importorskip("supersuit")
    par = ss.pad_action_space_v0(ss.pad_observations_v0(parallel_env("two_uav", beamformer="mrt")))
    venv = ss.concat_vec_envs_v1(ss.pettingzoo_env_to_vec_env_v1(par), 2, num_cpus=0, base_class="gymnasium")
    agents = ["uav_0", "uav_1", "bs_0"]
    n_agents = len(agents)
    widest = max(par.unwrapped.observation_space(a).shape[0] for a in agents)  # the env's own spaces
    assert venv.num_envs == 2 * n_agents and venv.action_space.shape == (2,)
    assert venv.observation_space.shape == (widest,)
    obs, _ = venv.reset(seed=4)
    refs = [parallel_env("two_uav", beamformer="mrt") for _ in range(2)]
    want = [r.reset(seed=4 + i)[0] for i, r in enumerate(refs)]
    rng = np.random.default_rng(0)
    for step in range(refs[0].n_slots):
        for i in range(2):
            for j, a in enumerate(agents):
                row = obs[i * n_agents + j]
                np.testing.assert_array_equal(row[:want[i][a].size], want[i][a], err_msg=f"step {step} copy {i} {a}")
                assert not row[want[i][a].size:].any()
        act = rng.uniform(-1, 1, (venv.num_envs, 2)).astype(np.float32)
        act[n_agents - 1::n_agents, 0] = rng.uniform(0, 1, 2)  # the BS's rho, its first entry
        obs, reward, term, trunc, _ = venv.step(act)
        want = [r.step({a: act[i * n_agents + j][:r.action_space(a).shape[0]] for j, a in enumerate(agents)})[0]
                for i, r in enumerate(refs)]
    assert trunc.all() and not term.any()
    venv.close()
