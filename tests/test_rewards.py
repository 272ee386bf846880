"""Rewards (16) + R_c and observations, recomputed independently from the infos of a random-action episode."""

from __future__ import annotations

import numpy as np
import pytest

from marl_isac.config import load_scenario
from marl_isac.envs.uav_isac import parallel_env
from marl_isac.physics.crb import crb_closed_form
from marl_isac.physics.geometry import direction_cosine, distance
from marl_isac.physics.radar import reflection_coefficient


def _bs_only_crb(s) -> float:
    r, bs, tg = s.radio, s.bs, s.targets[0]
    d = float(distance(bs.position_m, tg.position_m))
    alpha = reflection_coefficient(d, d, r.wavelength_m, tg.rcs_m2, r.gain_tx, r.gain_rx)
    u = direction_cosine(bs.position_m, tg.position_m, bs.array_axis)
    return float(crb_closed_form(alpha, bs.power_w * bs.antennas, 0.0, u, bs.antennas, r.noise_sensing_w))


@pytest.mark.parametrize("seed", [0, 1])
def test_rewards_and_observations_follow_their_definitions(seed: int) -> None:
    s = load_scenario("paper", {"reward.iota_d": 0.7, "reward.iota_s": 3.0, "reward.iota_crb": 2.0,
                                "reward.time_penalty": -0.3, "reward.terminal_reward": 5.0})
    env = parallel_env(s, beamformer="exact")
    rng = np.random.default_rng(seed)
    obs, infos = env.reset(seed=seed)
    ref = _bs_only_crb(s)
    goal = s.uavs[0].end_m[:2]
    half = np.array([25.0, 25.0])
    diag = float(np.hypot(50.0, 50.0))
    prev_d = float(np.linalg.norm(infos["uav_0"]["position_m"][:2] - goal))
    prev_log = float(np.log(infos["uav_0"]["crb_mean"]))
    total = 0.0
    while env.agents:
        act = {"uav_0": rng.uniform(-1, 1, 2).astype(np.float32), "bs_0": np.ones(1, np.float32)}
        obs, rewards, _, trunc, infos = env.step(act)
        info = infos["uav_0"]
        d = float(np.linalg.norm(info["position_m"][:2] - goal))
        log_crb = float(np.log(info["crb_mean"]))
        expected = (0.7 * (prev_d - d) + 3.0 * (prev_log - log_crb) - 2.0 * 10.0 * np.log(info["crb_mean"] / ref)
                    - 0.3 + (5.0 if trunc["uav_0"] else 0.0))
        assert rewards["uav_0"] == pytest.approx(expected, rel=1e-9, abs=1e-9)
        o = obs["uav_0"]
        np.testing.assert_allclose(o[:2], (info["position_m"][:2] - np.array([25.0, 25.0])) / half, rtol=0, atol=1e-6)
        assert o[2] == pytest.approx(d / diag, abs=1e-6)
        assert o[3] == pytest.approx(10.0 * np.log(info["crb_mean"] / ref), abs=1e-5)
        prev_d, prev_log = d, log_crb
        total += rewards["uav_0"]
    # R_d and R_s telescope: their episode sums depend only on the first and last slot
    assert env.crb_ref == pytest.approx(ref, rel=1e-12)
    assert info["crb_time_avg"] == pytest.approx(np.mean(env.crb_history), rel=1e-12)
    assert len(env.crb_history) == 61


def test_shaping_potential_is_the_telescoping_part_of_the_reward() -> None:
    """R_d + R_s of every slot is Phi[n - 1] - Phi[n] with Phi = iota_d d + iota_s log(objective) (two UAVs, the
    other reward terms switched off), and Phi follows its definition from the infos."""
    from marl_isac.envs.vector import VectorUavIsacEnv

    s = load_scenario("two_uav", {"reward.iota_d": 0.7, "reward.iota_s": 3.0, "reward.iota_crb": 0.0,
                                  "reward.time_penalty": 0.0, "reward.terminal_reward": 0.0})
    env = VectorUavIsacEnv(s, 3, beamformer="exact")
    env.reset(seed=[1, 2, 3])
    rng = np.random.default_rng(0)
    goal = np.array([u.end_m[:2] for u in s.uavs])
    phi = env.shaping_potential()
    for _ in range(s.n_slots):
        actions = {a: rng.uniform(-1, 1, (3, 2)) for a in env.uav_agents} | {"bs_0": np.ones((3, 1))}
        _, rewards, _, _, infos = env.step(actions)
        d = np.linalg.norm(np.stack([infos[a]["position_m"][:, :2] for a in env.uav_agents], axis=1) - goal, axis=-1)
        want = 0.7 * d + 3.0 * np.log(infos["bs_0"]["crb_mean"])[:, None]
        now = env.shaping_potential()
        np.testing.assert_allclose(now, want, rtol=1e-12)
        got = np.stack([rewards[a] for a in env.uav_agents], axis=1)
        np.testing.assert_allclose(got, phi - now, rtol=1e-9, atol=1e-12)
        phi = now
