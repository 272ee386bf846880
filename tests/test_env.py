"""Tests of the UAV-ISAC environment: PettingZoo API, kinematic guarantees, seeding, physics, errors, rendering,
benchmark 4 (agent-powered MRT) and the single-UAV Gymnasium wrapper."""

from __future__ import annotations

import os

os.environ["MPLBACKEND"] = "Agg"  # before anything imports matplotlib.pyplot

import dataclasses
import json
import math
import numbers
import pickle
import re
import warnings
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import gymnasium
import hypothesis.strategies as st
import matplotlib
import numpy as np
import pytest
from gymnasium.utils import seeding
from gymnasium.utils.env_checker import check_env
from hypothesis import HealthCheck, given, settings
from hypothesis.extra.numpy import arrays
from pettingzoo.test import api_test, parallel_api_test, parallel_seed_test

from marl_isac.agents.scripted import FixedBeam, HoverAt, StraightLine
from marl_isac.beamforming import ExactBeamformer, SlotCSI
from marl_isac.beamforming.exact import exact_beams
from marl_isac.config import ENVS_DIR, load_scenario
from marl_isac.envs import ENV_ID, JOINT_ENV_ID, JointUavEnv, SingleUavEnv, env, parallel_env
from marl_isac.envs.uav_isac import NO_PAIR_SEPARATION, UavIsacEnv
from marl_isac.errors import ActionError, ConfigError
from marl_isac.physics.arrays import steering_vector
from marl_isac.physics.channels import bs_cu_channel, rician_scatter, uav_cu_channel
from marl_isac.physics.crb import crb_closed_form
from marl_isac.physics.geometry import direction_cosine, distance
from marl_isac.physics.radar import reflection_coefficient
from marl_isac.status import BeamformerStatus, Feasibility, SafetyStatus, safety_code

matplotlib.use("Agg")

MULTI = ["two_uav", "three_uav", "two_uav_two_target"]
ALL_SCENARIOS = ["paper", *MULTI]
#: (scenario, beamformer) pairs of the API tests: mrt everywhere, exact where it applies (1 target, 1 CU)
API_CASES = [("paper", None), ("paper", "mrt"), ("two_uav", "exact"), ("two_uav", "mrt"), ("three_uav", "exact"),
             ("three_uav", "mrt"), ("two_uav_two_target", "mrt")]
#: beamformer kinds that apply to each scenario (sdr is tested separately, briefly: it is slow)
KINDS = {"paper": ["exact", "mrt", "mrt_power", "off"], "two_uav": ["exact", "mrt", "mrt_power", "off"],
         "three_uav": ["exact", "mrt", "mrt_power", "off"], "two_uav_two_target": ["mrt", "mrt_power", "off"]}


# ---------------------------------------------------------------------------------------------------- helpers
def make(scenario: str = "paper", beamformer: str | None = None, overrides: dict | None = None,
         **kw: Any) -> UavIsacEnv:
    """A parallel env; the default beamformer of multi-target scenarios (sdr) is replaced by mrt for speed."""
    if beamformer is None and scenario == "two_uav_two_target":
        beamformer = "mrt"
    if beamformer is None and scenario in ("two_uav", "three_uav"):
        beamformer = "exact"
    return parallel_env(scenario, beamformer=beamformer, overrides=overrides, **kw)


def random_actions(e: UavIsacEnv, rng: np.random.Generator, scale: float = 1.5) -> dict[str, np.ndarray]:
    """Uniform actions in [-scale, scale] (outside the box too) for every live agent; the BS in [0, 1]."""
    out = {}
    for a in e.agents:
        space = e.action_space(a)
        if a == "bs_0":
            out[a] = rng.uniform(0.0, 1.0, size=space.shape).astype(np.float32)
        else:
            out[a] = rng.uniform(-scale, scale, size=space.shape).astype(np.float32)
    return out


def scripted_actions(e: UavIsacEnv, obs: dict[str, np.ndarray], power_fraction: float = 1.0) -> dict[str, np.ndarray]:
    """Straight line for every UAV, the paper's fixed sensing beam for the BS."""
    line, beam = StraightLine(power_fraction), FixedBeam(1.0)
    return {a: (beam if a == "bs_0" else line).act(obs[a], e.context(a)) for a in e.agents}


def numbers_in(value: Any, path: str = "") -> Iterator[tuple[str, float]]:
    """Every numeric scalar inside nested dicts / lists / arrays, with its path (complex: real and imag parts)."""
    if isinstance(value, dict):
        for k, v in value.items():
            yield from numbers_in(v, f"{path}.{k}")
    elif isinstance(value, (list, tuple)):
        for i, v in enumerate(value):
            yield from numbers_in(v, f"{path}[{i}]")
    elif isinstance(value, np.ndarray):
        if value.dtype.kind in "biufc":
            for i, v in enumerate(np.asarray(value).ravel()):
                yield from numbers_in(v.item(), f"{path}[{i}]")
        else:
            for i, v in enumerate(value.ravel()):
                yield from numbers_in(v, f"{path}[{i}]")
    elif isinstance(value, (bool, np.bool_)):
        return
    elif isinstance(value, numbers.Complex):
        c = complex(value)
        yield path, c.real
        yield path, c.imag


def assert_finite(tree: Any, where: str) -> None:
    """No NaN or inf anywhere in ``tree``."""
    bad = [(p, v) for p, v in numbers_in(tree) if not math.isfinite(v)]
    assert not bad, f"{where}: non-finite values {bad[:5]}"


def assert_same(a: Any, b: Any, path: str = "") -> None:
    """Exact recursive equality of observations / rewards / infos."""
    assert type(a) is type(b), f"{path}: {type(a)} != {type(b)}"
    if isinstance(a, dict):
        assert a.keys() == b.keys(), f"{path}: keys {a.keys()} != {b.keys()}"
        for k in a:
            assert_same(a[k], b[k], f"{path}.{k}")
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b), f"{path}: lengths {len(a)} != {len(b)}"
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            assert_same(x, y, f"{path}[{i}]")
    elif isinstance(a, np.ndarray):
        assert a.dtype == b.dtype and a.shape == b.shape, path
        assert np.array_equal(a, b), f"{path}: {a} != {b}"
    else:
        assert a == b, f"{path}: {a!r} != {b!r}"


def full_rollout(e: UavIsacEnv, seed: int, action_seed: int) -> list[tuple]:
    """(obs, rewards, terminations, truncations, infos) of reset and every step with random actions."""
    rng = np.random.default_rng(action_seed)
    obs, infos = e.reset(seed=seed)
    out: list[tuple] = [(obs, {}, {}, {}, infos)]
    while e.agents:
        out.append(e.step(random_actions(e, rng)))
    return out


# ---------------------------------------------------------------------------------------------------- PettingZoo API
# The checkers' advisory warnings (unbounded boxes, agents with different space sizes) are upstream wording, not API
# failures: these tests pass when the checkers raise nothing, whatever they print.
@pytest.mark.parametrize(("scenario", "beamformer"), API_CASES)
def test_parallel_api(scenario: str, beamformer: str | None) -> None:
    parallel_api_test(make(scenario, beamformer), num_cycles=130)


@pytest.mark.parametrize(("scenario", "beamformer"), API_CASES)
def test_parallel_seed(scenario: str, beamformer: str | None) -> None:
    parallel_seed_test(lambda: make(scenario, beamformer))


def test_aec_refuses_a_bad_action_at_its_own_step_and_goes_on() -> None:
    """The AEC form checks each action when its agent gives it (the converter used to store it and fail at the last
    agent's step, and every later step, until reset); after a refusal the same agent acts again."""
    e = env("paper")
    e.reset(seed=0)
    first = e.agent_selection
    for bad in ("garbage", np.array([np.nan, 0.0]), np.zeros(3)):
        with pytest.raises(ActionError, match=re.escape(f"actions['{first}']")):
            e.step(bad)
        assert e.agent_selection == first
    ref = env("paper")
    ref.reset(seed=0)
    for _ in range(6):
        a = np.full(e.action_space(e.agent_selection).shape, 0.5)
        e.step(a)
        ref.step(a)
    np.testing.assert_array_equal(e.observe("uav_0"), ref.observe("uav_0"))  # the refused calls changed nothing


@pytest.mark.parametrize(("scenario", "beamformer"), API_CASES)
def test_aec_api(scenario: str, beamformer: str | None) -> None:
    if beamformer is None:
        beamformer = "exact" if scenario != "two_uav_two_target" else "mrt"
    api_test(env(scenario, beamformer=beamformer), num_cycles=130)


# ---------------------------------------------------------------------------------------------------- bounded spaces
# Every observation and state component has the bounds the physics gives it (docs/environment-api.md): positions in
# the flight area, distances within its diagonal, time left in [0, 1], the log-CRB above the scenario's best CRB.
BOUND_CASES = [("paper", "exact", None), ("paper", "mrt_power", {"observation.own_power": True}),
               ("three_uav", "mrt", None), ("two_uav_two_target", "mrt", None),
               ("paper", "off", {"bs.beam": "param"}), ("paper", "exact", {"bs.beam": "mrt_cu"}),
               ("paper", "exact", {"bs.beam": "leak"}), ("two_uav_two_target", "mrt", {"bs.beam": "leak"})]


@pytest.mark.parametrize(("scenario", "beamformer", "overrides"), BOUND_CASES,
                         ids=["paper", "mrt_power", "three_uav", "two_target", "param", "mrt_cu", "leak",
                              "leak_two_target"])
def test_every_space_is_bounded_and_holds_every_observation(scenario: str, beamformer: str,
                                                            overrides: dict | None) -> None:
    """Finite low < high in every observation Box and the state Box, and every observation and state of random
    (beyond the box), bang-bang and, for the BS, uniform-rho episodes lies inside them."""
    e = make(scenario, beamformer, overrides)
    spaces = {a: e.observation_space(a) for a in e.possible_agents} | {"state": e.state_space}
    for name, sp in spaces.items():
        assert np.all(np.isfinite(sp.low)) and np.all(np.isfinite(sp.high)) and np.all(sp.low < sp.high), name
    rng = np.random.default_rng(5)
    for episode in range(3):
        obs, _ = e.reset(seed=episode)
        while True:
            for a, o in obs.items():
                assert spaces[a].contains(o), (episode, a, o, spaces[a])
            assert spaces["state"].contains(e.state()), (episode, e.state(), spaces["state"])
            if not e.agents:
                break
            acts = random_actions(e, rng, scale=1.5)
            if episode == 1:
                acts = {a: np.sign(v) if a != "bs_0" else np.round(v) for a, v in acts.items()}
            obs, *_ = e.step(acts)


def test_log_crb_bounds_are_the_scenarios() -> None:
    """Paper (one target, the BS on its sensing beam): the log-CRB lies in [10 log(CRB_min / CRB_ref), 0], CRB_min
    from (6) at the BS's full array gain M P_bs and the largest UAV illumination L P_um |alpha_us|^2 at the UAV's
    closest approach to the target (the point of the flight area below the target, at altitude H); the silent UAV
    (beamformer off) sits on the upper bound."""
    e = make("paper", "exact")
    s = e.scenario
    r, t, u = s.radio, s.targets[0], s.uavs[0]
    bs = np.array(s.bs.position_m, dtype=float)
    tgt = np.array(t.position_m, dtype=float)
    near = np.array([np.clip(tgt[0], *s.area_x_m), np.clip(tgt[1], *s.area_y_m), u.altitude_m])
    d_bt = distance(bs, tgt)
    a_bs = reflection_coefficient(d_bt, d_bt, r.wavelength_m, t.rcs_m2, r.gain_tx, r.gain_rx)
    a_us = reflection_coefficient(distance(near, tgt), d_bt, r.wavelength_m, t.rcs_m2, r.gain_tx, r.gain_rx)
    m = s.bs.antennas
    zeta = float(np.abs(a_us) ** 2 * u.antennas * u.power_w)
    crb_min = crb_closed_form(a_bs, m * s.bs.power_w, zeta, direction_cosine(bs, tgt, np.array(s.bs.array_axis)), m,
                              r.noise_sensing_w)
    want = 10.0 * np.log(float(crb_min) / e.crb_ref)
    for sp, col in ((e.observation_space("uav_0"), 3), (e.observation_space("bs_0"), 1), (e.state_space, 3)):
        assert sp.low[col] == pytest.approx(want, rel=1e-6) and sp.high[col] == 0.0
    off = make("paper", "off")
    obs, _ = off.reset(seed=0)
    assert obs["uav_0"][3] == 0.0 and off.state()[3] == 0.0


def test_crb_lower_bound_holds_for_random_slepian_bangs_fims() -> None:
    """The T >= 2 bound of physics.crb.crb_lower_bound is below [J^-1]_tt of the FIM (21) for random geometries,
    BS beams of power <= P_bs and UAV echoes within the illumination bound; for one target it is (6) at the extremes."""
    from marl_isac.physics.arrays import steering_derivative_norm_sq
    from marl_isac.physics.crb import crb_lower_bound, fisher_information

    rng = np.random.default_rng(11)
    ratios = []
    for _ in range(300):
        t, m, k, ell = int(rng.integers(2, 5)), int(rng.integers(5, 16)), int(rng.integers(1, 4)), 4
        u = rng.uniform(-0.9, 0.9, t)
        a_bs = 1e-3 * rng.lognormal(0, 2, t) * np.exp(2j * np.pi * rng.uniform(size=t))
        p, noise = rng.lognormal(0, 1), rng.lognormal(-3, 2)
        w = rng.normal(size=m) + 1j * rng.normal(size=m)
        w *= np.sqrt(p * rng.uniform(0.2, 1.0)) / np.linalg.norm(w)
        a_max, p_k = 1e-3 * rng.lognormal(0, 2, (k, t)), rng.lognormal(0, 1, k)
        a_us = a_max * rng.uniform(0.2, 1.0, (k, t)) * np.exp(2j * np.pi * rng.uniform(size=(k, t)))
        gain = np.sqrt(ell * p_k[:, None]) * rng.uniform(0, 1, (k, t)) * np.exp(2j * np.pi * rng.uniform(size=(k, t)))
        floor = crb_lower_bound(np.abs(a_bs) ** 2, steering_derivative_norm_sq(u, m),
                                np.sum(a_max**2 * ell * p_k[:, None], axis=0), m, p, noise)
        crb = np.diagonal(np.linalg.inv(fisher_information(u, a_bs, w, a_us, gain, noise, m)))[:t]
        ratios.append(np.min(crb / floor))
    assert min(ratios) > 1.0
    one = crb_lower_bound([2e-6], [3.0], [4e-9], 8, 2.0, 1e-9)
    assert one[0] == pytest.approx(float(crb_closed_form(np.sqrt(2e-6), 16.0, 4e-9, 0.0, 8, 1e-9)) * (
        np.pi**2 * 8 * 63 / 12) / 3.0, rel=1e-12)


def _checker_warnings(par: UavIsacEnv) -> set[str]:
    """The distinct warnings PettingZoo's API, parallel-API and state checkers give for ``par``."""
    from pettingzoo.test import state_test
    from pettingzoo.utils.conversions import parallel_to_aec

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        api_test(parallel_to_aec(par), num_cycles=130)
        parallel_api_test(par, num_cycles=130)
        state_test(parallel_to_aec(par), par)
    return {str(w.message) for w in caught}


def _with_boxes(par: UavIsacEnv, bound: float) -> UavIsacEnv:
    """``par`` with every observation Box and the state Box replaced by [-bound, bound] of the same shape."""
    box = gymnasium.spaces.Box
    for a in par.possible_agents:
        par.vector.observation_spaces[a] = box(-bound, bound, par.observation_space(a).shape, np.float32)
    par.state_space = box(-bound, bound, par.state_space.shape, np.float32)
    return par


@pytest.mark.parametrize(("scenario", "beamformer"), [("paper", "exact"), ("two_uav_two_target", "mrt")])
def test_pettingzoo_checkers_find_nothing_unbounded(scenario: str, beamformer: str) -> None:
    """PettingZoo's checkers give the env exactly the warnings they give a copy whose boxes are finite by construction
    ([-f32 max, f32 max]): the heterogeneous agents' advisories, nothing about the bounds; boxes of +-inf (the
    control) draw more, so this comparison notices an unbounded space without reading any warning's wording."""
    got = _checker_warnings(make(scenario, beamformer))
    finite = _checker_warnings(_with_boxes(make(scenario, beamformer), float(np.finfo(np.float32).max)))
    unbounded = _checker_warnings(_with_boxes(make(scenario, beamformer), np.inf))
    assert got == finite
    assert unbounded > finite


def test_gymnasium_env_checker_raises_no_warning() -> None:
    """Gymnasium's env checker, every warning an error, on both views (bounds, observations inside the spaces,
    seeding, render modes)."""
    for env_id, kwargs in ((ENV_ID, {"scenario": "paper", "beamformer": "exact"}),
                           (JOINT_ENV_ID, {"scenario": "two_uav", "beamformer": "mrt"})):
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            check_env(gymnasium.make(env_id, **kwargs).unwrapped)


def test_paper_defaults() -> None:
    e = parallel_env("paper")
    assert e.possible_agents == ["uav_0", "bs_0"]
    assert e.beamformer.name == "exact"
    assert e.action_space("uav_0").shape == (2,)
    assert e.action_space("bs_0").shape == (1,)
    assert e.action_space("uav_0") is e.action_space("uav_0")  # cached
    assert e.observation_space("uav_0").shape == (4,)


# ---------------------------------------------------------------------------------------------------- kinematics
_ELEMENTS = st.one_of(
    st.floats(-1.0, 1.0),
    st.floats(-20.0, 20.0),
    st.floats(allow_nan=False, allow_infinity=False),
    st.sampled_from([-1e300, 1e300, -1.0, 1.0, 0.0, -1e-300, 5e-324]),
)


def _check_kinematics(scenario: str, actions: np.ndarray, speed_norm: str = "axis") -> None:
    overrides = {"scenario.speed_norm": speed_norm} if speed_norm != "axis" else {}
    e = make(scenario, "off", overrides)
    s = e.scenario
    e.reset(seed=0)
    step_max = s.v_max_mps * s.dt_s
    for n in range(s.n_slots):
        prev = e.positions[:, :2]
        act = {a: actions[n, k] for k, a in enumerate(e.uav_agents)}
        act["bs_0"] = np.array([1.0])
        _, _, _, trunc, infos = e.step(act)
        pos = e.positions[:, :2]
        move = pos - prev
        if speed_norm == "axis":
            assert np.all(np.abs(move) <= step_max + 1e-9), (n, move)
        else:
            assert np.all(np.linalg.norm(move, axis=-1) <= step_max + 1e-9), (n, move)
        assert np.all(pos[:, 0] >= s.area_x_m[0] - 1e-9) and np.all(pos[:, 0] <= s.area_x_m[1] + 1e-9), pos
        assert np.all(pos[:, 1] >= s.area_y_m[0] - 1e-9) and np.all(pos[:, 1] <= s.area_y_m[1] + 1e-9), pos
        for i in range(e.n_uavs):
            for j in range(i + 1, e.n_uavs):
                sep = float(np.linalg.norm(pos[i] - pos[j]))
                assert sep >= s.min_separation_m - 1e-6, (n, i, j, sep, infos["uav_0"]["safety_status"])
        assert all(trunc.values()) == (n == s.n_slots - 1)
    goal = np.array([u.end_xyz_m for u in s.uavs])
    np.testing.assert_array_equal(e.positions, goal)  # q_F exactly at T_u, (7e)
    assert e.trajectory.shape == (s.n_slots + 1, e.n_uavs, 3)


@pytest.mark.parametrize("scenario", ALL_SCENARIOS)
@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
@given(data=st.data())
def test_kinematics_any_actions(scenario: str, data: st.DataObject) -> None:
    s = load_scenario(scenario)
    actions = data.draw(arrays(np.float64, (s.n_slots, s.n_uavs, 2), elements=_ELEMENTS))
    _check_kinematics(scenario, actions)


@pytest.mark.parametrize("scenario", ["paper", "two_uav"])
@settings(max_examples=10, deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
@given(data=st.data())
def test_kinematics_euclidean(scenario: str, data: st.DataObject) -> None:
    s = load_scenario(scenario)
    actions = data.draw(arrays(np.float64, (s.n_slots, s.n_uavs, 2), elements=_ELEMENTS))
    _check_kinematics(scenario, actions, speed_norm="euclidean")


@pytest.mark.parametrize("scenario", ALL_SCENARIOS)
@pytest.mark.parametrize("pattern", ["away", "toward_each_other", "wall"])
def test_kinematics_adversarial(scenario: str, pattern: str) -> None:
    """Deterministic worst cases: full speed away from q_F, UAVs pushed into each other, into the area's edge."""
    s = load_scenario(scenario)
    a = np.zeros((s.n_slots, s.n_uavs, 2))
    if pattern == "away":
        a[:, :, 1] = -1e9
    elif pattern == "toward_each_other":
        a[:, :, 0] = np.where(np.arange(s.n_uavs) < s.n_uavs / 2, 1.0, -1.0)
    else:
        a[:, :, 0] = -1.0
        a[:, :, 1] = 1.0
    _check_kinematics(scenario, a)


# ---------------------------------------------------------------------------------------------------- seeding
@pytest.mark.parametrize("scenario", ["paper", "two_uav", "two_uav_two_target"])
def test_same_seed_same_rollout(scenario: str) -> None:
    a = full_rollout(make(scenario), seed=11, action_seed=5)
    b = full_rollout(make(scenario), seed=11, action_seed=5)
    assert_same(a, b)
    # the same instance, reset with the same seed again, repeats itself too
    e = make(scenario)
    full_rollout(e, seed=3, action_seed=0)
    assert_same(full_rollout(e, seed=11, action_seed=5), a)


@pytest.mark.parametrize("scenario", ["paper", "two_uav"])
def test_different_seed_different_fading(scenario: str) -> None:
    a = full_rollout(make(scenario), seed=1, action_seed=5)
    b = full_rollout(make(scenario), seed=2, action_seed=5)
    sinr_a = np.array([step[4]["bs_0"]["sinr_db"] for step in a])
    sinr_b = np.array([step[4]["bs_0"]["sinr_db"] for step in b])
    assert not np.array_equal(sinr_a, sinr_b)
    # fresh fading every slot (the exact beamformer pins the SINR to gamma where (12b) is active)
    differ = np.any(sinr_a != sinr_b, axis=1)
    assert np.mean(differ) > 0.5
    assert np.all(differ | (np.abs(sinr_a - 10.0) < 1e-6).all(axis=1))


def test_reset_without_seed_continues_generator() -> None:
    e = make("paper")
    first = full_rollout(e, seed=4, action_seed=0)
    second = full_rollout(e, seed=None, action_seed=0)  # type: ignore[arg-type]
    assert not np.array_equal(first[0][4]["bs_0"]["sinr_db"], second[0][4]["bs_0"]["sinr_db"])


# ---------------------------------------------------------------------------------------------------- infos finite
@pytest.mark.parametrize(("scenario", "kind"), [(s, k) for s, kinds in KINDS.items() for k in kinds])
def test_infos_finite(scenario: str, kind: str) -> None:
    e = make(scenario, kind)
    rng = np.random.default_rng(0)
    obs, infos = e.reset(seed=0)
    assert_finite(infos, "reset infos")
    assert_finite(obs, "reset obs")
    steps = 0
    while e.agents:
        obs, rewards, _, _, infos = e.step(random_actions(e, rng))
        steps += 1
        assert_finite(infos, f"infos of step {steps}")
        assert_finite(obs, f"obs of step {steps}")
        assert_finite(rewards, f"rewards of step {steps}")
        for a in e.uav_agents:
            assert infos[a]["beamformer_status"] in {int(c) for c in BeamformerStatus}
            assert infos[a]["safety_status"] in {int(c) for c in SafetyStatus}
    assert steps == e.n_slots
    assert math.isfinite(infos["uav_0"]["crb_time_avg"])


def test_infos_finite_sdr_briefly() -> None:
    e = parallel_env("paper", beamformer="sdr")
    rng = np.random.default_rng(0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # cvxpy's "solution may be inaccurate"
        obs, infos = e.reset(seed=0)
        assert_finite(infos, "reset infos")
        for n in range(3):
            obs, rewards, _, _, infos = e.step(random_actions(e, rng))
            assert_finite((obs, rewards, infos), f"sdr step {n}")
    assert infos["uav_0"]["power_w"] > 0


def test_infos_content() -> None:
    e = make("two_uav")
    obs, infos = e.reset(seed=0)
    for key in ("crb", "crb_mean", "crb_time_avg", "sinr_db", "uav_power_w", "feasibility", "min_separation_m",
                "rho", "position_m", "power_w", "beamformer_status", "safety_correction", "safety_status",
                "sinr_violation"):
        assert key in infos["uav_0"], key
    assert infos["uav_0"]["crb"].shape == (1,)
    assert infos["bs_0"]["sinr_db"].shape == (1,)


def _leaves(info: dict[str, Any]) -> dict[str, tuple[type, tuple[int, ...]]]:
    """Key -> (Python kind, shape) of an info dict; fails on anything that is not a number or a numeric array."""
    out = {}
    for key, value in info.items():
        if isinstance(value, np.ndarray):
            assert value.dtype.kind in "biuf", (key, value.dtype)
            out[key] = (np.ndarray, value.shape)
        else:
            assert type(value) in (int, float, bool), (key, type(value))  # plain numbers, no str / enum / None
            out[key] = (type(value), ())
    return out


@pytest.mark.parametrize(("scenario", "kind"), [("paper", "exact"), ("three_uav", "mrt"),
                                                ("two_uav_two_target", "mrt_power"), ("two_uav", "off")])
def test_infos_numbers_only_same_keys_every_step(scenario: str, kind: str) -> None:
    """Numbers only, with the keys, kinds and shapes of reset() on every step (what TorchRL builds its spec from)."""
    e = make(scenario, kind)
    rng = np.random.default_rng(1)
    _, infos = e.reset(seed=0)
    layout = {a: _leaves(i) for a, i in infos.items()}
    assert layout["bs_0"].keys() < layout["uav_0"].keys()  # the BS gets the slot-wide keys
    crb = [infos["bs_0"]["crb_mean"]]
    assert infos["bs_0"]["crb_time_avg"] == crb[0]
    while e.agents:
        _, _, _, _, infos = e.step(random_actions(e, rng))
        assert {a: _leaves(i) for a, i in infos.items()} == layout
        crb.append(infos["bs_0"]["crb_mean"])
        assert infos["bs_0"]["crb_time_avg"] == pytest.approx(np.mean(crb), rel=1e-14)  # running mean of (7a)
        assert infos["uav_0"]["slot"] == len(crb) - 1
    assert infos["bs_0"]["crb_time_avg"] == float(np.mean(e.crb_history))  # (7a) at the last step, bit for bit
    json.dumps({a: {k: np.asarray(v).tolist() for k, v in i.items()} for a, i in infos.items()}, allow_nan=False)


def test_status_table_covers_every_component_string() -> None:
    from marl_isac.beamforming import base

    codes = [v for k, v in vars(base).items() if k.startswith("STATUS_")]
    assert sorted(codes) == sorted(BeamformerStatus)  # every beamformer status constant is a code of the one table
    from marl_isac.safety import STATUSES

    for text in STATUSES:  # the strings of safety.SafetyResult
        assert safety_code(text).name.lower() == text
    assert len({int(c) for c in BeamformerStatus}) == len(BeamformerStatus)
    with pytest.raises(KeyError, match="'bogus'"):
        safety_code("bogus")


def test_infeasible_slot_codes() -> None:
    """A CU below gamma without any AN: feasibility and the beamformer status say so, in codes and in the outcome."""
    e = make("paper", "exact", {"radio.sinr_threshold_db": 40.0})
    _, infos = e.reset(seed=0)
    assert infos["bs_0"]["feasibility"] == Feasibility.INFEASIBLE
    assert infos["uav_0"]["beamformer_status"] == BeamformerStatus.INFEASIBLE and infos["uav_0"]["power_w"] == 0.0
    out = e.last_outcome
    assert out.feasibility is Feasibility.INFEASIBLE and out.beamformer_status == (BeamformerStatus.INFEASIBLE,)
    e2 = make("paper", "off")
    _, infos = e2.reset(seed=0)
    assert infos["bs_0"]["feasibility"] == Feasibility.FEASIBLE
    assert infos["uav_0"]["beamformer_status"] == BeamformerStatus.SILENT


def test_min_separation() -> None:
    e = make("three_uav", "mrt")
    obs, infos = e.reset(seed=0)
    seps = []
    while e.agents:
        xy = e.positions[:, :2]
        expected = min(float(np.linalg.norm(xy[i] - xy[j])) for i in range(3) for j in range(i + 1, 3))
        assert infos["uav_0"]["min_separation_m"] == pytest.approx(expected, rel=1e-12)
        assert e.last_outcome.min_separation_m == infos["uav_0"]["min_separation_m"]
        seps.append(expected)
        obs, _, _, _, infos = e.step(scripted_actions(e, obs))
    assert min(seps) >= e.scenario.min_separation_m - 1e-6
    one = make("paper")
    _, infos = one.reset(seed=0)
    assert infos["uav_0"]["min_separation_m"] == NO_PAIR_SEPARATION < 0
    assert one.last_outcome.min_separation_m is None


def test_last_outcome_matches_infos() -> None:
    e = make("two_uav_two_target", "mrt", overrides={"bs.beam": "sensing"})  # a fixed BS beam: rho = 1 reported
    with pytest.raises(RuntimeError, match="reset"):
        e.last_outcome  # noqa: B018
    with pytest.raises(RuntimeError, match="reset"):
        e.state()
    obs, infos = e.reset(seed=4)
    rng = np.random.default_rng(2)
    for _ in range(5):
        obs, _, _, _, infos = e.step(random_actions(e, rng))
    out = e.last_outcome
    assert out is e.last_outcome  # built once per slot
    assert out.slot == 5 == infos["bs_0"]["slot"]
    np.testing.assert_array_equal(out.positions_m, e.positions)
    np.testing.assert_array_equal(out.crb, infos["bs_0"]["crb"])
    np.testing.assert_array_equal(out.sinr_db, infos["bs_0"]["sinr_db"])
    np.testing.assert_array_equal(out.uav_power_w, np.sum(np.abs(out.w_u) ** 2, axis=-1))
    np.testing.assert_allclose(10 * np.log10(out.sinr), out.sinr_db, rtol=1e-12)
    assert out.w_u.shape == (2, 8) and out.w_b.shape == (8,) and out.crb.shape == (2,) and out.sinr.shape == (2,)
    assert np.abs(np.vdot(out.w_b, out.w_b).real - e.scene.p_bs) < 1e-9 * e.scene.p_bs
    assert [int(c) for c in out.beamformer_status] == [infos[a]["beamformer_status"] for a in e.uav_agents]
    assert int(out.safety_status) == infos["uav_0"]["safety_status"]
    assert out.rho == infos["bs_0"]["rho"] == 1.0
    e.step(random_actions(e, rng))
    assert e.last_outcome.slot == 6 and out.slot == 5  # a new outcome, the old one unchanged


# ---------------------------------------------------------------------------------------------------- state()
@pytest.mark.parametrize(("scenario", "kind", "overrides"), [
    ("paper", "exact", {}), ("three_uav", "mrt", {}), ("two_uav_two_target", "mrt", {}),
    ("paper", "exact", {"bs.beam": "param"}), ("paper", "exact", {"bs.beam": "isac"})])
def test_state(scenario: str, kind: str, overrides: dict[str, Any]) -> None:
    e = make(scenario, kind, overrides)
    s = e.scenario
    k, t, c = e.n_uavs, len(s.targets), s.n_cus
    space = e.state_space
    assert isinstance(space, gymnasium.spaces.Box) and space.shape == (2 * k + t + c + 2,) and space.dtype == np.float32
    obs, infos = e.reset(seed=0)
    rng = np.random.default_rng(3)
    center = np.array([np.mean(s.area_x_m), np.mean(s.area_y_m)])
    half = np.array([np.ptp(s.area_x_m), np.ptp(s.area_y_m)]) / 2
    n = 0
    while True:
        st = e.state()
        assert st.dtype == np.float32 and st in space, st
        np.testing.assert_allclose(st[:2 * k], ((e.positions[:, :2] - center) / half).ravel(), atol=1e-6)
        assert st[2 * k] == pytest.approx((s.n_slots - n) / s.n_slots, abs=1e-7)
        log_crb = 10.0 * np.log(infos["bs_0"]["crb"] / e.crb_ref)
        np.testing.assert_allclose(st[2 * k + 1:2 * k + 1 + t], log_crb, rtol=1e-5, atol=1e-5)
        margin = np.clip(infos["bs_0"]["sinr_db"] - s.radio.sinr_threshold_db, -60, 60) / 10
        np.testing.assert_allclose(st[2 * k + 1 + t:-1], margin, rtol=1e-6, atol=1e-6)
        rho = infos["bs_0"].get("rho", -1.0)
        assert st[-1] == pytest.approx(rho, abs=1e-7)
        if k == 1 and t == 1:  # the paper's UAV observation holds the same normalised numbers
            np.testing.assert_allclose(st[:2], obs["uav_0"][:2], atol=1e-6)
            assert st[3] == pytest.approx(obs["uav_0"][3], abs=1e-5)
        if not e.agents:
            break
        actions = random_actions(e, rng)
        obs, _, _, _, infos = e.step(actions)
        n += 1
        if overrides.get("bs.beam") == "param":
            assert infos["bs_0"]["rho"] == pytest.approx(float(np.clip(actions["bs_0"][0], 0, 1)), abs=1e-7)
    assert ("rho" in infos["bs_0"]) == (s.bs.beam != "isac")


# ---------------------------------------------------------------------------------------------------- observations
def test_paper_observation_is_the_papers_four_numbers() -> None:
    e = make("paper", "exact")
    assert e.observation_space("uav_0").shape == (4,)
    assert not any(e.vector.obs_parts.values())  # "auto" is off for K = 1
    on = make("paper", "exact", {"observation.time_left": True, "observation.agent_index": True})
    assert on.observation_space("uav_0").shape == (6,)
    a, _ = e.reset(seed=1)
    b, _ = on.reset(seed=1)
    np.testing.assert_array_equal(b["uav_0"][:4], a["uav_0"])
    assert b["uav_0"][4] == 1.0 and b["uav_0"][5] == 1.0  # full time left, one-hot of the only UAV


@pytest.mark.parametrize("scenario", ["two_uav", "three_uav"])
def test_multi_uav_observation_layout(scenario: str) -> None:
    """K > 1: time left, the others' relative positions and the one-hot index follow the paper's four numbers, each
    checked against the positions of the infos (not the env's own normalisation code)."""
    e = make(scenario)
    s = e.scenario
    k = e.n_uavs
    assert e.observation_space("uav_0").shape == (4 + 1 + 2 * (k - 1) + k,)
    center = np.array([np.mean(s.area_x_m), np.mean(s.area_y_m)])
    half = np.array([np.ptp(s.area_x_m), np.ptp(s.area_y_m)]) / 2
    obs, infos = e.reset(seed=4)
    rng = np.random.default_rng(5)
    n = 0
    while True:
        xy = np.array([(infos[f"uav_{i}"]["position_m"][:2] - center) / half for i in range(k)])
        for i in range(k):
            o = obs[f"uav_{i}"]
            np.testing.assert_allclose(o[:2], xy[i], atol=1e-6)
            assert o[4] == pytest.approx((s.n_slots - n) / s.n_slots, abs=1e-7)
            others = [j for j in range(k) if j != i]
            np.testing.assert_allclose(o[5:5 + 2 * (k - 1)], (xy[others] - xy[i]).ravel(), atol=1e-6)
            np.testing.assert_array_equal(o[5 + 2 * (k - 1):], np.eye(k)[i])
        if not e.agents or n == 6:
            break
        obs, _, _, _, infos = e.step(random_actions(e, rng))
        n += 1


def test_observation_switches_explicit_false_honoured_and_physics_unchanged() -> None:
    off = {f"observation.{key}": False for key in ("time_left", "other_uavs", "agent_index")}
    a, b = make("two_uav"), make("two_uav", overrides=off)
    assert b.observation_space("uav_0").shape == (4,)
    assert a.state_space.shape == b.state_space.shape  # the centralised state does not depend on the switches
    oa, ia = a.reset(seed=2)
    ob, ib = b.reset(seed=2)
    rng = np.random.default_rng(0)
    while a.agents:
        np.testing.assert_array_equal(oa["uav_1"][:4], ob["uav_1"])
        assert_same(ia, ib)  # positions, CRBs, SINRs: the physics does not read the observations
        np.testing.assert_array_equal(a.state(), b.state())
        actions = random_actions(a, rng)
        oa, ra, _, _, ia = a.step(actions)
        ob, rb, _, _, ib = b.step(actions)
        assert_same(ra, rb)
    with pytest.raises(ConfigError, match=r"observation\.other_uavs = 'on': must be true, false or 'auto'"):
        make("two_uav", overrides={"observation.other_uavs": "on"})


def test_state_margin_clipped_when_infeasible() -> None:
    e = make("paper", "exact", {"radio.sinr_threshold_db": 40.0})
    e.reset(seed=0)
    st = e.state()
    assert -6.0 <= st[4] < 0 and st in e.state_space


# ---------------------------------------------------------------------------------------------------- physics
def straight_path(scenario: str) -> np.ndarray:
    """q[n] = q_I + n / N (q_F - q_I), n = 0..N, for every UAV: (N_u, K, 3)."""
    s = load_scenario(scenario)
    start = np.array([u.start_xyz_m for u in s.uavs])
    end = np.array([u.end_xyz_m for u in s.uavs])
    frac = np.arange(s.n_slots + 1)[:, None, None] / s.n_slots
    return start[None] + frac * (end - start)[None]


def independent_crb(scenario: str, seed: int, path: np.ndarray) -> np.ndarray:
    """CRB (N_u,) of every position of ``path`` (N_u, K, 3) with the env's fading for ``seed``, from the physics
    functions and exact_beams / ExactBeamformer alone (no Scene)."""
    s = load_scenario(scenario)
    r = s.radio
    n = s.n_slots
    m = s.bs.antennas
    n_uav = s.uavs[0].antennas
    bs, target, cu = s.bs.position_m, s.targets[0].position_m, s.cus[0].position_m
    u_bt = direction_cosine(bs, target, s.bs.array_axis)
    d_bt = distance(bs, target)
    a_bt = steering_vector(u_bt, m)
    w_b = np.sqrt(s.bs.power_w) * a_bt / np.sqrt(m)  # the paper's fixed sensing beam
    bs_gain = abs(np.vdot(a_bt, w_b)) ** 2
    alpha_bs = reflection_coefficient(d_bt, d_bt, r.wavelength_m, s.targets[0].rcs_m2, r.gain_tx, r.gain_rx)
    u_bc = direction_cosine(bs, cu, s.bs.array_axis)
    d_bc = distance(bs, cu)
    p_max = np.array([u.power_w for u in s.uavs])
    axis = np.array([u.array_axis for u in s.uavs])

    # the env's fading: gymnasium's generator, one (C, M) complex draw per slot, real then imaginary parts
    rng, _ = seeding.np_random(seed)
    twin, _ = seeding.np_random(seed)
    crb = np.empty(n + 1)
    for t in range(n + 1):
        re = rng.standard_normal((1, m))
        im = rng.standard_normal((1, m))
        scatter = (re + 1j * im) / np.sqrt(2.0)
        np.testing.assert_array_equal(scatter, rician_scatter(twin, (1, m)))
        h_bc = bs_cu_channel(u_bc, d_bc, m, r.beta0, r.rician_k, scatter)[0]
        budget = abs(h_bc @ w_b) ** 2 / r.sinr_threshold - r.noise_cu_w
        q = path[t]  # (K, 3)
        u_ut = direction_cosine(q, target, axis)
        alpha_us = reflection_coefficient(distance(q, target), d_bt, r.wavelength_m, s.targets[0].rcs_m2,
                                          r.gain_tx, r.gain_rx)
        a_t = steering_vector(u_ut, n_uav)  # (K, L)
        a_bs = steering_vector(direction_cosine(q, bs, axis), n_uav)
        h_uc = uav_cu_channel(direction_cosine(q, cu, axis), distance(q, cu), n_uav, r.beta0)  # (K, L)
        if len(s.uavs) == 1:
            w, _ = exact_beams(a_t[0], a_bs[0], h_uc[0], np.asarray(budget), p_max[0])
            w = w[None]
        else:
            csi = SlotCSI(a_target=a_t[:, None, :], alpha_us=alpha_us[:, None], a_bs=a_bs, h_uc=h_uc[:, None, :],
                          signal_cu=np.array([abs(h_bc @ w_b) ** 2]), noise_cu=r.noise_cu_w, gamma=r.sinr_threshold,
                          p_max=p_max)
            w = ExactBeamformer()(csi).w
        zeta = float(np.sum(alpha_us**2 * np.abs(np.sum(np.conj(a_t) * w, axis=-1)) ** 2))
        crb[t] = float(crb_closed_form(alpha_bs, bs_gain, zeta, u_bt, m, r.noise_sensing_w))
    return crb


@pytest.mark.parametrize("scenario", ["paper", "two_uav"])
@pytest.mark.parametrize("seed", [0, 1])
def test_straight_line_crb_matches_physics(scenario: str, seed: int) -> None:
    e = parallel_env(scenario, beamformer="exact")
    obs, infos = e.reset(seed=seed)
    crbs = [infos["uav_0"]["crb_mean"]]
    while e.agents:
        obs, _, _, _, infos = e.step(scripted_actions(e, obs))
        crbs.append(infos["uav_0"]["crb_mean"])
    path = e.trajectory
    # the straight line (float32 actions: within ~1e-6 m), ending exactly at q_F
    np.testing.assert_allclose(path, straight_path(scenario), rtol=0, atol=1e-5)
    np.testing.assert_array_equal(path[-1], straight_path(scenario)[-1])
    crb = independent_crb(scenario, seed, path)
    np.testing.assert_allclose(crbs, crb, rtol=1e-12)
    np.testing.assert_allclose(infos["uav_0"]["crb_time_avg"], np.mean(crb), rtol=1e-12)
    np.testing.assert_allclose(np.mean(e.crb_history), np.mean(crb), rtol=1e-12)
    assert np.mean(crb) < e.crb_ref  # the UAV helps


# ---------------------------------------------------------------------------------------------------- bad input
def _ok_actions(e: UavIsacEnv) -> dict[str, np.ndarray]:
    return {a: np.zeros(e.action_space(a).shape, dtype=np.float32) + (1.0 if a == "bs_0" else 0.0) for a in e.agents}


@pytest.mark.parametrize("agent", ["uav_0", "bs_0"])
@pytest.mark.parametrize(
    "bad",
    [np.zeros(3), np.zeros((1, 2)), np.zeros(1), 0.5, np.array(["a", "b"]), np.array([object(), None], dtype=object),
     "up", [None, None], np.array([np.nan, 0.0]), np.array([0.0, np.inf]), np.array([-np.inf, 0.0]),
     np.array([1 + 1j, 0.0]), np.array([True, False])],
    ids=lambda v: type(v).__name__,
)
def test_bad_action(agent: str, bad: Any) -> None:
    e = make("paper")
    e.reset(seed=0)
    actions = _ok_actions(e)
    if agent == "bs_0" and isinstance(bad, np.ndarray):
        if bad.shape == (1,) and bad.dtype.kind == "f":
            bad = np.zeros(2)  # (1,) is the BS's shape
        elif bad.shape == (2,):  # the BS's shape, keeping the wrong dtype / value
            finite = np.isfinite(bad) if bad.dtype.kind in "fc" else np.ones(2, dtype=bool)
            bad = bad[[int(np.argmin(finite))]]
    actions[agent] = bad
    before = e.positions
    with pytest.raises(ActionError, match=agent):
        e.step(actions)
    np.testing.assert_array_equal(e.positions, before)  # nothing moved
    e.step(_ok_actions(e))  # and the env still works


@pytest.mark.parametrize("scenario", ["paper", "two_uav"])
def test_missing_action(scenario: str) -> None:
    e = make(scenario)
    e.reset(seed=0)
    for missing in e.uav_agents:
        actions = _ok_actions(e)
        del actions[missing]
        with pytest.raises(ActionError, match=missing):
            e.step(actions)


def test_bs_action_required_for_param_beam() -> None:
    e = make("paper", overrides={"bs.beam": "param"})
    e.reset(seed=0)
    with pytest.raises(ActionError, match="bs_0"):
        e.step({"uav_0": np.zeros(2)})


def test_unknown_override_key() -> None:
    with pytest.raises(ConfigError, match="foo"):
        parallel_env("paper", overrides={"radio.foo": 1.0})
    with pytest.raises(ConfigError, match="bogus"):
        parallel_env("paper", overrides={"bogus.x": 1.0})
    with pytest.raises(ConfigError):
        SingleUavEnv("paper", overrides={"scenario.dt": 1.0})


def test_unknown_toml_key(tmp_path: Path) -> None:
    text = (ENVS_DIR / "paper.toml").read_text()
    bad = tmp_path / "bad.toml"
    bad.write_text(text.replace("[radio]\n", "[radio]\nantenna_gain_db = 3.0\n", 1))
    with pytest.raises(ConfigError, match="antenna_gain_db"):
        parallel_env(bad)
    bad.write_text(text + "\n[extra]\nx = 1\n")
    with pytest.raises(ConfigError, match="extra"):
        parallel_env(bad)
    with pytest.raises(ConfigError):
        parallel_env(tmp_path / "missing.toml")


def test_step_after_end() -> None:
    e = make("paper")
    with pytest.raises(RuntimeError, match="reset"):
        e.step(_ok_actions(e))  # before reset: no live agent
    obs, _ = e.reset(seed=0)
    while e.agents:
        e.step({"uav_0": np.zeros(2), "bs_0": np.ones(1)})
    with pytest.raises(RuntimeError, match="reset"):
        e.step({"uav_0": np.zeros(2), "bs_0": np.ones(1)})
    e.reset(seed=0)  # a new episode works
    assert e.agents == e.possible_agents


def test_bad_constructor_arguments() -> None:
    with pytest.raises(ValueError, match="render_mode"):
        parallel_env("paper", render_mode="ascii")
    with pytest.raises(ValueError, match="beamformer"):
        parallel_env("paper", beamformer="magic")
    with pytest.raises(ConfigError):
        parallel_env("no_such_scenario")


# ---------------------------------------------------------------------------------------------------- episode flags
@pytest.mark.parametrize("scenario", ["paper", "two_uav", "three_uav"])
def test_truncation_and_spaces(scenario: str) -> None:
    e = make(scenario)
    rng = np.random.default_rng(0)
    obs, _ = e.reset(seed=0)
    for a, o in obs.items():
        assert o.dtype == np.float32 and o in e.observation_space(a), (a, o)
    for n in range(1, e.n_slots + 1):
        assert e.agents == e.possible_agents
        obs, rewards, terms, truncs, infos = e.step(random_actions(e, rng))
        assert set(obs) == set(rewards) == set(terms) == set(truncs) == set(infos) == set(e.possible_agents)
        assert not any(terms.values())
        assert all(truncs.values()) if n == e.n_slots else not any(truncs.values()), n
        for a, o in obs.items():
            assert o.dtype == np.float32 and o in e.observation_space(a), (a, o)
            assert np.all(np.abs(o) < 1e3), (a, o)  # normalised to O(1)
        assert all(isinstance(r, float) for r in rewards.values())
    assert e.agents == []
    assert e.steps_left == 0


# ---------------------------------------------------------------------------------------------------- render
def test_render_rgb_array() -> None:
    e = make("two_uav", render_mode="rgb_array")
    obs, _ = e.reset(seed=0)
    for _ in range(5):
        obs, *_ = e.step(scripted_actions(e, obs))
    frame = e.render()
    assert isinstance(frame, np.ndarray) and frame.ndim == 3 and frame.shape[2] == 3 and frame.dtype == np.uint8
    assert frame.shape[0] > 50 and frame.shape[1] > 50
    assert frame.std() > 0  # not a blank image
    e.close()


def test_render_human_agg(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("MPLBACKEND", "Agg")
    assert matplotlib.get_backend().lower() == "agg"
    e = make("paper", render_mode="human")
    obs, _ = e.reset(seed=0)
    for _ in range(3):
        obs, *_ = e.step(scripted_actions(e, obs))  # human mode renders on every step
    assert e.render() is None
    e.close()
    e.close()


def test_render_without_mode_warns() -> None:
    e = make("paper")
    e.reset(seed=0)
    with pytest.warns(UserWarning, match="render_mode"):
        assert e.render() is None


# ---------------------------------------------------------------------------------------------------- benchmark 4
def _mrt_power_run(seed: int, **overrides: Any) -> list[tuple]:
    e = make("paper", "mrt_power", overrides)
    assert e.action_space("uav_0").shape == (3,)
    obs, infos = e.reset(seed=seed)
    out = []
    while e.agents:
        obs, rewards, _, _, infos = e.step(scripted_actions(e, obs, power_fraction=1.0))  # full power
        out.append((rewards, infos))
    return out


def test_mrt_power_penalize() -> None:
    penalized = _mrt_power_run(0, **{"reward.power_violation": "penalize"})
    free = _mrt_power_run(0, **{"reward.power_violation": "penalize", "reward.sinr_violation_penalty": 0.0})
    gamma_db = 10.0
    p_max = load_scenario("paper").uavs[0].power_w
    n_violations = 0
    for (rew, info), (rew_free, _) in zip(penalized, free, strict=True):
        i = info["uav_0"]
        np.testing.assert_allclose(i["power_w"], p_max, rtol=1e-12)  # full power, as asked
        breaks = bool(i["sinr_db"][0] < gamma_db - 1e-9)
        assert i["sinr_violation"] == breaks
        n_violations += breaks
        expected = rew_free["uav_0"] - (1.0 if breaks else 0.0)
        assert rew["uav_0"] == pytest.approx(expected, abs=1e-12)
    assert n_violations > 0, "no slot where full power breaks the SINR: the test needs another seed"


def test_mrt_power_clip() -> None:
    penalized = _mrt_power_run(0, **{"reward.power_violation": "penalize"})
    clipped = _mrt_power_run(0, **{"reward.power_violation": "clip"})
    gamma_db = 10.0
    p_max = load_scenario("paper").uavs[0].power_w
    n_clipped = 0
    for (_, info_p), (_, info_c) in zip(penalized, clipped, strict=True):
        p, c = info_p["uav_0"], info_c["uav_0"]
        assert not c["sinr_violation"]
        if c["feasibility"] == Feasibility.INFEASIBLE:  # a CU below gamma without any AN: the UAV must stay silent
            assert c["power_w"] == 0.0
            continue
        assert c["sinr_db"][0] >= gamma_db - 1e-9
        if p["sinr_violation"]:
            n_clipped += 1
            assert 0.0 <= c["power_w"] < p_max
            assert c["sinr_db"][0] == pytest.approx(gamma_db, abs=1e-6)  # clipped exactly onto the constraint
            assert c["crb_mean"] >= p["crb_mean"]  # less AN, less illumination
        else:
            assert c["power_w"] == pytest.approx(p_max, rel=1e-12)
            assert c["crb_mean"] == pytest.approx(p["crb_mean"], rel=1e-12)
    assert n_clipped > 0


def test_mrt_power_action_sets_power() -> None:
    e = make("paper", "mrt_power")
    e.reset(seed=0)
    p_max = e.scenario.uavs[0].power_w
    _, _, _, _, infos = e.step({"uav_0": np.array([0.0, 1.0, -1.0]), "bs_0": np.ones(1)})
    assert infos["uav_0"]["power_w"] == 0.0
    _, _, _, _, infos = e.step({"uav_0": np.array([0.0, 1.0, 0.0]), "bs_0": np.ones(1)})
    assert infos["uav_0"]["power_w"] == pytest.approx(p_max / 2, rel=1e-12)
    _, _, _, _, infos = e.step({"uav_0": np.array([0.0, 1.0, 7.0]), "bs_0": np.ones(1)})
    assert infos["uav_0"]["power_w"] == pytest.approx(p_max, rel=1e-12)
    with pytest.raises(ActionError, match="uav_0"):
        e.step({"uav_0": np.array([0.0, 1.0]), "bs_0": np.ones(1)})


# ---------------------------------------------------------------------------------------------------- SingleUavEnv
def test_single_uav_check_env() -> None:
    e = gymnasium.make(ENV_ID)
    check_env(e.unwrapped)  # with a spec: the other render modes are checked too
    check_env(SingleUavEnv("two_uav", beamformer="mrt", agent="uav_1"), skip_render_check=True)
    e.close()


def test_joint_uav_check_env_and_matches_parallel() -> None:
    """The joint view: concatenated actions and observations, the mean reward, stacked per-UAV infos."""
    check_env(JointUavEnv("three_uav", beamformer="mrt"), skip_render_check=True)
    joint = gymnasium.make(JOINT_ENV_ID, scenario="two_uav", beamformer="exact")
    par = make("two_uav", "exact")
    # per UAV: the paper's 4, time left 1, the other UAV 2, one-hot index 2 (K = 2 turns the extras on)
    assert joint.action_space.shape == (4,) and joint.observation_space.shape == (18,)
    obs_j, info_j = joint.reset(seed=2)
    obs_p, infos_p = par.reset(seed=2)
    assert_same(obs_j, np.concatenate([obs_p["uav_0"], obs_p["uav_1"]]))
    rng = np.random.default_rng(0)
    steps = 0
    while par.agents:
        a = rng.uniform(-1.2, 1.2, 4).astype(np.float32)
        obs_p, rew_p, _, trunc_p, infos_p = par.step({"uav_0": a[:2], "uav_1": a[2:], "bs_0": np.ones(1)})
        obs_j, rew_j, term_j, trunc_j, info_j = joint.step(a)
        steps += 1
        assert_same(obs_j, np.concatenate([obs_p["uav_0"], obs_p["uav_1"]]))
        assert rew_j == (rew_p["uav_0"] + rew_p["uav_1"]) / 2 and not term_j and trunc_j == trunc_p["uav_0"]
        assert info_j["crb_time_avg"] == infos_p["bs_0"]["crb_time_avg"]
        np.testing.assert_array_equal(info_j["position_m"], [infos_p[a]["position_m"] for a in par.uav_agents])
        np.testing.assert_array_equal(info_j["safety_correction"],
                                      [infos_p[a]["safety_correction"] for a in par.uav_agents])
    assert steps == par.n_slots and trunc_j
    with pytest.raises(ActionError, match="shape"):
        joint.reset(seed=0)
        joint.step(np.zeros(2, dtype=np.float32))
    with pytest.raises(ValueError, match="uav_5"):
        JointUavEnv("two_uav", agents=["uav_0", "uav_5"])
    with pytest.raises(ValueError, match="distinct"):
        JointUavEnv("two_uav", agents=["uav_0", "uav_0"])
    joint.close()


def test_single_uav_rollout() -> None:
    e = gymnasium.make(ENV_ID)
    assert e.observation_space.shape == (4,) and e.action_space.shape == (2,)
    obs, info = e.reset(seed=0)
    assert obs in e.observation_space and "crb" in info
    e.action_space.seed(0)
    steps, ret = 0, 0.0
    while True:
        obs, reward, terminated, truncated, info = e.step(e.action_space.sample())
        steps += 1
        ret += reward
        assert isinstance(reward, float) and not terminated
        assert obs.dtype == np.float32 and obs in e.observation_space
        if truncated:
            break
        assert steps < 1000
    assert steps == 60
    assert math.isfinite(ret) and math.isfinite(info["crb_time_avg"])
    np.testing.assert_array_equal(info["position_m"], load_scenario("paper").uavs[0].end_xyz_m)
    with pytest.raises(RuntimeError, match="reset"):
        e.unwrapped.step(np.zeros(2, dtype=np.float32))
    e.close()


def test_single_uav_matches_parallel() -> None:
    """The wrapper's reward / obs / infos are the parallel env's with the scripted others."""
    single = SingleUavEnv("two_uav", beamformer="exact", agent="uav_0")
    par = make("two_uav", "exact")
    obs_s, _ = single.reset(seed=3)
    obs_p, _ = par.reset(seed=3)
    rng = np.random.default_rng(0)
    while par.agents:
        a = rng.uniform(-1, 1, 2).astype(np.float32)
        actions = {"uav_0": a, "uav_1": StraightLine().act(obs_p["uav_1"], par.context("uav_1")),
                   "bs_0": FixedBeam(1.0).act(obs_p["bs_0"])}
        obs_p, rew_p, _, trunc_p, info_p = par.step(actions)
        obs_s, rew_s, term_s, trunc_s, info_s = single.step(a)
        assert_same(obs_s, obs_p["uav_0"])
        assert rew_s == rew_p["uav_0"] and trunc_s == trunc_p["uav_0"] and not term_s
        assert_same(info_s, info_p["uav_0"])


def test_single_uav_others_and_options() -> None:
    e = SingleUavEnv("two_uav", beamformer="mrt", agent="uav_1", others={"uav_0": HoverAt((25.0, 25.0))})
    obs, _ = e.reset(seed=0)
    for _ in range(10):
        obs, *_ = e.step(np.zeros(2, dtype=np.float32))
    pos0 = e.par_env.positions[0, :2]
    assert pos0[1] == pytest.approx(10.0)  # uav_0 heads to its hover point at full speed
    with pytest.raises(ValueError, match="uav_3"):
        SingleUavEnv("two_uav", others={"uav_3": StraightLine()})
    with pytest.raises(ValueError, match="agent"):
        SingleUavEnv("paper", agent="bs_0")
    with pytest.raises(ActionError, match="uav_1"):
        e.step(np.array([np.nan, 0.0]))
    g = gymnasium.make(ENV_ID, scenario="two_uav_two_target", beamformer="mrt_power", agent="uav_1")
    assert g.action_space.shape == (3,)
    obs, _ = g.reset(seed=1)
    obs, reward, *_ = g.step(g.action_space.sample())
    assert math.isfinite(reward)
    g.close()


def test_single_uav_render() -> None:
    e = SingleUavEnv(render_mode="rgb_array")
    e.reset(seed=0)
    e.step(np.zeros(2, dtype=np.float32))
    frame = e.render()
    assert frame is not None and frame.dtype == np.uint8 and frame.ndim == 3 and frame.shape[2] == 3
    e.close()


# ---------------------------------------------------------------------------------------------------- pickling
SCENARIO_FILES = sorted(p.stem for p in ENVS_DIR.glob("*.toml"))


def _outcome_tree(e: UavIsacEnv) -> dict[str, Any]:
    """``last_outcome`` as nested dicts (its SlotOutcome and SlotCSI included) for :func:`assert_same`."""
    return dataclasses.asdict(e.last_outcome)


@pytest.mark.parametrize(("scenario", "kind"), [
    # sdr with three targets costs 10-30 s here (an SDP per SCA step): pytest -m slow; two_uav_two_target stays
    pytest.param(s, k, marks=[pytest.mark.slow] if k == "sdr" and load_scenario(s).n_targets > 2 else [])
    for s in SCENARIO_FILES for k in ["exact", "sdr", "mrt", "mrt_power", "off"]])
def test_pickle_round_trip_continues_bit_identically(scenario: str, kind: str) -> None:
    """pickle and cloudpickle copies taken mid-episode continue exactly as the original (every envs/*.toml)."""
    import cloudpickle

    try:
        e = parallel_env(scenario, beamformer=kind)
    except ConfigError:  # the beamformer declares fewer targets / CUs than the scenario has
        pytest.skip(f"beamformer {kind!r} rejects scenario {scenario!r}")
    e.reset(seed=7)
    rng = np.random.default_rng(0)
    for _ in range(3):
        e.step(random_actions(e, rng))
    copies = [pickle.loads(pickle.dumps(e)), cloudpickle.loads(cloudpickle.dumps(e))]
    if kind == "sdr":  # the compiled problems stay behind and are rebuilt on use; the generator's state travels
        for c in copies:
            assert c.beamformer._cache == {}
            assert c.beamformer.rng.bit_generator.state == e.beamformer.rng.bit_generator.state
    n_steps = 4 if kind == "sdr" else e.n_slots  # sdr is slow; the others run past the episode's end
    for _ in range(n_steps):
        if not e.agents:  # a new episode without a seed: the fading generator continues in every copy
            ref = e.reset()
            for c in copies:
                assert_same(c.reset(), ref)
            continue
        actions = random_actions(e, rng)
        ref = e.step(actions)
        for c in copies:
            assert_same(c.step({a: v.copy() for a, v in actions.items()}), ref)
            assert_same(c.state(), e.state())
            assert_same(_outcome_tree(c), _outcome_tree(e))
            assert_same(c.crb_history, e.crb_history)
    if kind == "sdr":
        assert all(c.beamformer._cache for c in copies)  # rebuilt lazily


def test_pickle_round_trip_keeps_the_warm_start() -> None:
    """crb_fast's warm start (the previous slot's beams, part of the env's state): a copy pickled mid-episode
    continues bit for bit, and a copy that starts every slot cold gives other beams (the warm start is real)."""
    e = parallel_env("two_uav_two_target", beamformer="crb_fast")
    e.reset(seed=3)
    rng = np.random.default_rng(0)
    for _ in range(2):
        e.step(random_actions(e, rng))
    twin = pickle.loads(pickle.dumps(e))
    cold = parallel_env("two_uav_two_target", beamformer="crb_fast", overrides={"beamformer.warm_start": False})
    cold.reset(seed=3)
    rng_c = np.random.default_rng(0)
    for _ in range(2):
        cold.step(random_actions(cold, rng_c))
    for _ in range(4):
        actions = random_actions(e, rng)
        ref = e.step(actions)
        assert_same(twin.step({a: v.copy() for a, v in actions.items()}), ref)
        assert_same(_outcome_tree(twin), _outcome_tree(e))
        cold.step({a: v.copy() for a, v in actions.items()})
    assert not np.array_equal(cold.last_outcome.w_u, e.last_outcome.w_u)


def test_pickle_fresh_env_and_gymnasium_views() -> None:
    """An env pickled before reset, and the Gymnasium views, behave as the original after the round trip."""
    e = parallel_env("paper")
    twin = pickle.loads(pickle.dumps(e))
    assert_same(full_rollout(twin, seed=5, action_seed=1), full_rollout(e, seed=5, action_seed=1))
    for g in (SingleUavEnv("paper"), JointUavEnv("paper")):
        g.reset(seed=3)
        h = pickle.loads(pickle.dumps(g))
        a = np.full(g.action_space.shape, 0.3, dtype=np.float32)
        assert_same(h.step(a), g.step(a))


def test_pickle_human_render_env() -> None:
    """The human-mode figure is left behind and reopened by the copy's next render()."""
    e = make("paper", render_mode="human")
    obs, _ = e.reset(seed=0)
    e.step(scripted_actions(e, obs))
    assert e._fig is not None
    c = pickle.loads(pickle.dumps(e))
    assert c._fig is None
    c.render()
    assert c._fig is not None
    c.close()
    e.close()


# ---------------------------------------------------------------------------------------------------- evaluate
def test_evaluate_summary_min_separation() -> None:
    """``summarize``: the closest UAV pair over all episodes' positions; JSON null for one UAV; strict JSON."""
    from marl_isac.evaluate import evaluate, rollout, summarize

    e = make("three_uav", "mrt")
    policies = {a: HoverAt((25.0, 25.0)) for a in e.uav_agents}  # all head for one point: separation is tested
    policies["bs_0"] = FixedBeam(1.0)
    results = [rollout(e, policies, seed) for seed in (0, 1)]
    per_episode = []
    for r in results:
        xy = r.trajectory[:, :, :2]
        d = [np.linalg.norm(xy[:, i] - xy[:, j], axis=-1) for i in range(3) for j in range(i + 1, 3)]
        per_episode.append(float(np.min(d)))
        assert r.min_separation_m == pytest.approx(per_episode[-1], rel=1e-12)
    summary = summarize(results)
    assert summary["min_separation_m"] == pytest.approx(min(per_episode), rel=1e-12)
    assert e.scenario.min_separation_m - 1e-6 <= summary["min_separation_m"] < 10.0  # they did close in
    json.dumps(summary, allow_nan=False)
    one = make("paper")
    s1 = evaluate(one, {"uav_0": StraightLine(), "bs_0": FixedBeam(1.0)}, episodes=1, seed=0)
    assert s1["min_separation_m"] is None and '"min_separation_m": null' in json.dumps(s1, allow_nan=False)
