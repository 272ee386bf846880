"""Tests of the velocity safety filter (marl_isac.safety): speed, area, arrival at q_F and separation.

The property tests fly whole episodes with random, bang-bang (+-1e300) and adversarial commands (towards the
nearest UAV, the centroid, the area's corners, another UAV's goal, away from the own goal) on every envs/*.toml
with K >= 2 and on random small scenarios, and check at every slot that no pair comes closer than d_min (along
the whole straight move), the speed bound and the area hold, and that every UAV ends exactly at q_F.
"""

from __future__ import annotations

import dataclasses
import json
import math
import pickle
from pathlib import Path

import cloudpickle
import numpy as np
import pytest
from hypothesis import HealthCheck, assume, example, given, settings
from hypothesis import strategies as st
from scipy.optimize import nnls

from marl_isac import safety
from marl_isac.agents.oracle_multi import best_response_oracle
from marl_isac.agents.scripted import FixedBeam, FollowPath
from marl_isac.config import ENVS_DIR, Scenario, load_scenario
from marl_isac.envs.uav_isac import UavIsacEnv, parallel_env
from marl_isac.errors import ActionError, ConfigError
from marl_isac.evaluate import rollout
from marl_isac.safety import (
    COARSE_KNOTS,
    FINE_KNOTS,
    SEPARATION_TOL_M,
    STATUSES,
    SafetyFilter,
    SafetyResult,
    check_separable,
    project_copies,
)

T_U = 60
V_MAX = 1.0
DT = 1.0
AREA = (0.0, 50.0)
MIN_SEP = 5.0
XS = {1: [25.0], 2: [15.0, 25.0], 3: [15.0, 25.0, 35.0]}
SPEED_RTOL = 1e-12  # rounding of the float positions
MULTI = sorted(p.stem for p in ENVS_DIR.glob("*.toml") if len(load_scenario(p).uavs) >= 2)

HUGE = 1e300
ADVERSARIES = ("collide", "centroid", "corner", "swap", "away", "hover")
# Finite command components, from tiny to huge.
_component = st.one_of(
    st.floats(-3.0, 3.0, allow_nan=False),
    st.floats(-1e12, 1e12, allow_nan=False),
    st.sampled_from([0.0, 1.0, -1.0, HUGE, -HUGE, 5e-324]),
)


def _make(k: int, speed_norm: str, **kw: object) -> tuple[SafetyFilter, np.ndarray, np.ndarray]:
    """The paper-like scenario with K UAVs flying from y = 0 to y = 50 on parallel lines 10 m apart."""
    starts = np.array([[x, 0.0] for x in XS[k]])
    goals = np.array([[x, 50.0] for x in XS[k]])
    filt = SafetyFilter(
        n_uavs=k, v_max=V_MAX, dt=DT, speed_norm=speed_norm, area_x=AREA, area_y=AREA, min_separation=MIN_SEP,
        goals=goals, **kw,  # type: ignore[arg-type]
    )
    return filt, starts, goals


def _from_scenario(s: Scenario, **kw: object) -> tuple[SafetyFilter, np.ndarray]:
    """The filter the env builds for scenario ``s``, and the starts."""
    goals = np.array([u.end_m[:2] for u in s.uavs])
    filt = SafetyFilter(
        n_uavs=s.n_uavs, v_max=s.v_max_mps, dt=s.dt_s, speed_norm=s.speed_norm, area_x=tuple(s.area_x_m),
        area_y=tuple(s.area_y_m), min_separation=s.min_separation_m, goals=goals, **kw,  # type: ignore[arg-type]
    )
    return filt, np.array([u.start_m[:2] for u in s.uavs])


def _adversary(kind: str, filt: SafetyFilter, p: np.ndarray) -> np.ndarray:
    """A full-speed (1e300) command that pushes the UAVs at each other, into the area's corners, or off course."""
    k = filt.n_uavs
    if kind == "collide":
        diff = p[None] - p[:, None]
        dist = np.hypot(diff[..., 0], diff[..., 1]) + np.diag(np.full(k, np.inf))
        direction = diff[np.arange(k), np.argmin(dist, axis=1)]
    elif kind == "centroid":
        direction = p.mean(axis=0) - p
    elif kind == "corner":
        centre = np.array([np.mean(filt.area_x), np.mean(filt.area_y)])
        direction = np.where(p < centre, -1.0, 1.0)
    elif kind == "swap":
        direction = np.roll(filt.goals, 1, axis=0) - p
    elif kind == "away":
        direction = p - filt.goals
    else:
        return np.zeros((k, 2))
    return np.sign(direction) * HUGE


def _command_sequence(k: int, n: int) -> st.SearchStrategy[list[object]]:
    """``n`` commands: explicit (K, 2) velocities (random, bang-bang, huge) or adversarial rules."""
    explicit = st.lists(st.tuples(_component, _component), min_size=k, max_size=k).map(np.array)
    bang = st.lists(st.tuples(st.sampled_from([-HUGE, HUGE]), st.sampled_from([-HUGE, HUGE])), min_size=k,
                    max_size=k).map(np.array)
    rule = st.sampled_from(ADVERSARIES)
    return st.one_of(
        st.lists(st.one_of(explicit, bang, rule), min_size=n, max_size=n),
        rule.map(lambda r: [r] * n),  # one adversary for the whole episode
        st.tuples(rule, rule, st.integers(0, n)).map(lambda t: [t[0]] * t[2] + [t[1]] * (n - t[2])),
    )


def _speed(move: np.ndarray, speed_norm: str) -> np.ndarray:
    """Per-UAV length of a move in the filter's norm."""
    return np.abs(move).max(axis=1) if speed_norm == "axis" else np.hypot(move[:, 0], move[:, 1])


def _closest_along(prev: np.ndarray, cur: np.ndarray) -> float:
    """Smallest pairwise distance along the straight moves prev -> cur (independent of the filter's code)."""
    best = math.inf
    for i in range(len(cur)):
        for j in range(i + 1, len(cur)):
            r0, r1 = prev[i] - prev[j], cur[i] - cur[j]
            for s in np.linspace(0.0, 1.0, 201):  # dense sampling ...
                best = min(best, float(np.hypot(*(r0 + s * (r1 - r0)))))
            dr = r1 - r0  # ... and the exact minimiser
            if float(dr @ dr) > 0.0:
                s = min(max(-float(r0 @ dr) / float(dr @ dr), 0.0), 1.0)
                best = min(best, float(np.hypot(*(r0 + s * dr))))
    return best


def _fly(filt: SafetyFilter, starts: np.ndarray, n: int, commands: list[object]) -> tuple[np.ndarray, list[str]]:
    """Fly one episode from ``starts``, checking every invariant at every slot; return final positions, statuses."""
    lo = np.array([filt.area_x[0], filt.area_y[0]])
    hi = np.array([filt.area_x[1], filt.area_y[1]])
    k = filt.n_uavs
    p = starts.copy()
    statuses = []
    filt.reset()
    for t in range(n):
        cmd = commands[t]
        d = _adversary(cmd, filt, p) if isinstance(cmd, str) else np.asarray(cmd, dtype=float)
        res = filt.project(p, d, n - t)
        assert isinstance(res, SafetyResult) and res.status in STATUSES, res.status
        statuses.append(res.status)
        assert res.velocity.shape == (k, 2) and res.correction.shape == (k,) and res.position.shape == (k, 2)
        assert np.isfinite(res.velocity).all() and np.isfinite(res.correction).all()
        move = res.position - p
        assert np.all(_speed(move, filt.speed_norm) <= filt.v_max * filt.dt * (1.0 + SPEED_RTOL)), (t, move)
        np.testing.assert_allclose(res.velocity * filt.dt, move, rtol=0, atol=1e-9 * (1.0 + np.abs(p).max()))
        assert np.all(res.position >= lo) and np.all(res.position <= hi), res.position
        if k > 1 and filt.min_separation > 0.0:
            sep = _closest_along(p, res.position)
            assert sep >= filt.min_separation - SEPARATION_TOL_M, (t, sep, res.status)
        p = res.position
    assert np.array_equal(p, filt.goals), (p, filt.goals)  # exactly q_F after the last move (7e)
    return p, statuses


_PROPERTY = settings(max_examples=12, deadline=None,
                     suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large,
                                            HealthCheck.large_base_example])  # 8 UAVs x 60 slots of commands


# ------------------------------------------------------------------------------------------------ properties
@pytest.mark.parametrize("speed_norm", ["axis", "euclidean"])
@pytest.mark.parametrize("scenario", MULTI)
@_PROPERTY
@given(data=st.data())
def test_no_collision_and_arrival_on_shipped_scenarios(scenario: str, speed_norm: str, data: st.DataObject) -> None:
    s = load_scenario(scenario, {"scenario.speed_norm": speed_norm})
    filt, starts = _from_scenario(s)
    _fly(filt, starts, s.n_slots, data.draw(_command_sequence(s.n_uavs, s.n_slots)))


@pytest.mark.parametrize("adversary", ADVERSARIES)
@pytest.mark.parametrize("scenario", MULTI)
def test_every_adversary_on_shipped_scenarios(scenario: str, adversary: str) -> None:
    s = load_scenario(scenario)
    filt, starts = _from_scenario(s)
    _, statuses = _fly(filt, starts, s.n_slots, [adversary] * s.n_slots)
    if adversary in ("collide", "centroid"):
        assert "projected" in statuses  # the UAVs really were pushed into each other


@st.composite
def _small_scenario(draw: st.DrawFn) -> tuple[SafetyFilter, np.ndarray, int]:
    """A random small scenario (K = 2..3, a tight area, d_min up to a third of it) that admits a plan."""
    k = draw(st.integers(2, 3))
    speed_norm = draw(st.sampled_from(["axis", "euclidean"]))
    w, h = draw(st.floats(6.0, 40.0)), draw(st.floats(6.0, 40.0))
    d_min = draw(st.floats(0.2, min(w, h) / 3.0))
    v_max, dt = draw(st.floats(0.3, 3.0)), draw(st.sampled_from([0.5, 1.0, 2.0]))
    n = draw(st.integers(1, 30))
    point = st.tuples(st.floats(0.0, w), st.floats(0.0, h))
    starts = np.array(draw(st.lists(point, min_size=k, max_size=k)))
    goals = starts[::-1].copy() if draw(st.booleans()) else np.array(draw(st.lists(point, min_size=k, max_size=k)))
    for pts in (starts, goals):
        rel = pts[:, None] - pts[None]
        dist = np.hypot(rel[..., 0], rel[..., 1]) + np.diag(np.full(k, np.inf))
        assume(dist.min() >= d_min)
    filt = SafetyFilter(n_uavs=k, v_max=v_max, dt=dt, speed_norm=speed_norm, area_x=(0.0, w), area_y=(0.0, h),
                        min_separation=d_min, goals=goals)
    assume(filt.initial_plan(starts, n) is not None)
    return filt, starts, n


@settings(max_examples=40, deadline=None,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large, HealthCheck.filter_too_much])
@given(data=st.data())
def test_no_collision_and_arrival_on_random_small_scenarios(data: st.DataObject) -> None:
    filt, starts, n = data.draw(_small_scenario())
    _fly(filt, starts, n, data.draw(_command_sequence(filt.n_uavs, n)))


@pytest.mark.parametrize("speed_norm", ["axis", "euclidean"])
@pytest.mark.parametrize("k", [1, 2, 3])
@pytest.mark.parametrize("shortcut", [True, False])
@settings(max_examples=8, deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large,
                                            HealthCheck.large_base_example])  # 8 UAVs x 60 slots of commands
@given(commands=_command_sequence(3, T_U))
# issue 23 item 16, found by a random draw: with shortcut=False, K = 2, "euclidean", both UAVs moved 1.0 m at slot
# 58 with a speed 6.8e-12 above V_max dt (the plan QP's knots were clipped into the 16-gon with a facet tolerance
# of 1e-12 of the absolute coordinates, ~5e-11 m, which at the vertex (1, 0) lies outside the disc)
@example(commands=["swap"] * 43 + ["corner"] * (T_U - 43))
def test_paper_like_geometry_both_paths(k: int, speed_norm: str, shortcut: bool, commands: list[object]) -> None:
    """Commands drawn for three UAVs; the first k rows of each explicit command are used."""
    filt, starts, _ = _make(k, speed_norm, shortcut=shortcut)
    _fly(filt, starts, T_U, [c if isinstance(c, str) else np.asarray(c)[:k] for c in commands])


def test_plan_is_kept_feasible() -> None:
    """The invariant behind the guarantee: after every slot the kept plan starts at the new positions, ends at
    the goals, and every segment respects speed, area and separation."""
    filt, starts, goals = _make(3, "axis")
    p = starts.copy()
    rng = np.random.default_rng(3)
    for t in range(T_U - 1):
        d = _adversary(ADVERSARIES[t % 3], filt, p) if t % 2 else rng.uniform(-2.0, 2.0, (3, 2))
        p = filt.project(p, d, T_U - t).position
        plan = filt._plan  # noqa: SLF001 - the invariant is internal
        assert plan is not None and plan.togo[0] == T_U - t - 1 and plan.togo[-1] == 0
        assert np.array_equal(plan.pos[0], p) and np.array_equal(plan.pos[-1], goals)
        lengths = -np.diff(np.asarray(plan.togo, dtype=float)) * V_MAX * DT
        assert np.all(np.abs(np.diff(plan.pos, axis=0)).max(axis=2) <= lengths[:, None] * (1 + SPEED_RTOL))
        assert np.all(plan.pos >= AREA[0]) and np.all(plan.pos <= AREA[1])
        for n in range(len(plan.togo) - 1):
            assert _closest_along(plan.pos[n], plan.pos[n + 1]) >= MIN_SEP - SEPARATION_TOL_M


def test_long_horizon_plan_stays_small() -> None:
    n = 1000
    goals = np.array([[10.0, 40.0], [40.0, 40.0]])
    filt = SafetyFilter(n_uavs=2, v_max=0.1, dt=1.0, speed_norm="axis", area_x=(0.0, 50.0), area_y=(0.0, 50.0),
                        min_separation=5.0, goals=goals)
    starts = np.array([[40.0, 10.0], [10.0, 10.0]])  # crossing paths: the initial planner must steer round
    commands = ["collide"] * 300 + ["swap"] * 300 + [np.zeros((2, 2))] * 400
    _fly(filt, starts, n, commands)
    filt.project(starts, np.zeros((2, 2)), n)
    assert len(filt._plan.togo) <= FINE_KNOTS + COARSE_KNOTS + 2  # noqa: SLF001


# ------------------------------------------------------------------------------------------------ projection
def test_converging_uavs_are_projected_exactly() -> None:
    """Two UAVs 6 m apart flying at each other: the separated move closest to the command is half a metre each."""
    filt, _, _ = _make(2, "axis")
    p = np.array([[20.0, 10.0], [26.0, 10.0]])
    res = filt.project(p, np.array([[1.0, 0.0], [-1.0, 0.0]]), 50)  # 40 m to go in 49 moves: y is free
    assert res.status == "projected"
    np.testing.assert_allclose(res.velocity, [[0.5, 0.0], [-0.5, 0.0]], atol=1e-8)
    assert MIN_SEP <= float(np.hypot(*(res.position[0] - res.position[1]))) <= MIN_SEP + 1e-8
    np.testing.assert_allclose(res.correction, 0.5, atol=1e-8)


@pytest.mark.parametrize("speed_norm", ["axis", "euclidean"])
@pytest.mark.parametrize("k", [2, 3])
def test_far_apart_command_is_unchanged(k: int, speed_norm: str) -> None:
    """Far from each other and from the bounds, a safe command passes untouched (both paths)."""
    for shortcut in (True, False):
        filt, starts, _ = _make(k, speed_norm, shortcut=shortcut)
        p = starts + np.array([0.0, 10.0])
        desired = np.tile([0.3, 0.6], (k, 1))
        res = filt.project(p, desired, 50)  # 40 m to go with 49 moves left after this one
        np.testing.assert_allclose(res.velocity, desired, atol=1e-3 if not shortcut else 0.0)  # QP: regularised
        assert res.status == ("ok" if shortcut else "projected")


@pytest.mark.parametrize("speed_norm", ["axis", "euclidean"])
@settings(max_examples=30, deadline=None)
@given(desired=st.lists(st.tuples(st.floats(-2.5, 2.5), st.floats(-2.5, 2.5)), min_size=3, max_size=3),
       y=st.floats(0.0, 30.0), steps_left=st.integers(25, 60))  # |desired| < 4 V_max: not shrunk for the QP
def test_shortcut_agrees_with_plan_qp(speed_norm: str, desired: list[tuple[float, float]], y: float,
                                      steps_left: int) -> None:
    """Where separation does not bind, the closed form (shortcut) and the plan QP give the same first move."""
    assume(50.0 - y <= 0.9 * (steps_left - 1) * V_MAX * DT)  # the goals are reachable from here
    fast, starts, _ = _make(3, speed_norm, shortcut=True)
    slow, _, _ = _make(3, speed_norm, shortcut=False)
    p = starts + np.array([0.0, y])
    d = np.array(desired)
    a, b = fast.project(p, d, steps_left), slow.project(p, d, steps_left)
    if a.status == "ok":  # the plan QP is regularised and solved to 1e-4: a few mm/s
        np.testing.assert_allclose(a.velocity, b.velocity, atol=3e-3)


def test_last_move_lands_exactly_on_goal() -> None:
    for speed_norm in ("axis", "euclidean"):
        filt, _, goals = _make(1, speed_norm)
        p = goals + np.array([[0.3, -0.7]])
        res = filt.project(p, np.array([[5.0, 5.0]]), 1)
        assert np.array_equal(res.position, goals)
        np.testing.assert_allclose(res.velocity, (goals - p) / DT, atol=1e-15)


@pytest.mark.parametrize("speed_norm", ["axis", "euclidean"])
@pytest.mark.parametrize("k", [1, 2, 3])
@settings(max_examples=30, deadline=None)
@given(desired=st.lists(st.tuples(_component, _component), min_size=3, max_size=3))
def test_correction_is_norm_of_change(k: int, speed_norm: str, desired: list[tuple[float, float]]) -> None:
    filt, starts, _ = _make(k, speed_norm)
    d = np.array(desired[:k])
    res = filt.project(starts + np.array([0.0, 5.0]), d, 50)
    expected = np.hypot(res.velocity[:, 0] - d[:, 0], res.velocity[:, 1] - d[:, 1])
    np.testing.assert_allclose(res.correction, expected, rtol=1e-12, atol=0)


def test_axis_single_uav_is_the_exact_clip() -> None:
    filt, _, _ = _make(1, "axis")
    res = filt.project(np.array([[49.5, 10.0]]), np.array([[3.0, -0.2]]), 45)
    np.testing.assert_array_equal(res.velocity, [[0.5, -0.2]])
    assert res.correction[0] == pytest.approx(2.5)
    assert res.status == "ok"


def test_euclidean_polygon_is_inscribed() -> None:
    filt, _, _ = _make(1, "euclidean")
    p = np.array([[25.0, 10.0]])
    for angle in np.linspace(0.0, 2.0 * np.pi, 97):
        d = 10.0 * np.array([[np.cos(angle), np.sin(angle)]])
        speed = float(np.hypot(*filt.project(p, d, 40).velocity[0]))
        assert np.cos(np.pi / safety.POLYGON_SIDES) - 1e-9 <= speed <= 1.0 + 1e-12


@settings(max_examples=200, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(1, 8), m=st.integers(1, 30))
def test_polyhedron_projection_is_optimal(seed: int, n: int, m: int) -> None:
    """The dual active-set projection satisfies the KKT conditions: feasible, and tau - x is a non-negative
    combination of the normals of the constraints active at x (checked by non-negative least squares)."""
    rng = np.random.default_rng(seed)
    g = rng.normal(size=(m, n))
    h = rng.uniform(0.05, 1.0, m)  # 0 is strictly feasible
    tau = rng.normal(size=n) * rng.choice([0.1, 3.0, 100.0])
    x = safety._project_polyhedron(tau, g, h)  # noqa: SLF001
    assert x is not None
    slack = g @ x - h
    assert np.all(slack <= 1e-10 * (1.0 + np.abs(h)))
    active = slack >= -1e-9 * (1.0 + np.abs(h))
    if not active.any():
        np.testing.assert_allclose(x, tau, atol=0)  # tau itself was feasible
        return
    mult, residual = nnls(g[active].T, tau - x)
    assert residual <= 1e-8 * (1.0 + float(np.abs(tau).max())), (residual, mult)


def test_polyhedron_projection_empty_set() -> None:
    g = np.array([[1.0, 0.0], [-1.0, 0.0]])
    assert safety._project_polyhedron(np.zeros(2), g, np.array([-1.0, -1.0])) is None  # noqa: SLF001


# ------------------------------------------------------------------------------------------------ statuses
class _BrokenOSQP:
    """Stands in for osqp.OSQP: every set-up raises."""

    def __init__(self, **_: object) -> None:
        pass

    def setup(self, *_: object, **__: object) -> None:
        raise RuntimeError("solver exploded")


@pytest.mark.parametrize("speed_norm", ["axis", "euclidean"])
def test_fallback_when_osqp_fails_is_still_safe(speed_norm: str, monkeypatch: pytest.MonkeyPatch) -> None:
    filt, starts, _ = _make(3, speed_norm, shortcut=False)  # the plan QP on every coupled move
    monkeypatch.setattr(safety.osqp, "OSQP", _BrokenOSQP)
    _, statuses = _fly(filt, starts, T_U, ["centroid"] * T_U)
    assert set(statuses) == {"fallback", "ok"}  # the last move is "ok"


def test_statuses_are_the_documented_set() -> None:
    assert STATUSES == ("ok", "projected", "fallback")
    filt, starts, _ = _make(2, "axis")
    seen = set()
    for adversary in ("hover", "collide"):
        seen |= set(_fly(filt, starts, T_U, [adversary] * T_U)[1])
    assert seen == {"ok", "projected"}


# ------------------------------------------------------------------------------------------------ pickling
@pytest.mark.parametrize("dumps", [pickle.dumps, cloudpickle.dumps], ids=["pickle", "cloudpickle"])
@pytest.mark.parametrize("shortcut", [True, False])
@pytest.mark.parametrize("speed_norm", ["axis", "euclidean"])
def test_pickled_filter_continues_bit_identically(dumps: object, shortcut: bool, speed_norm: str) -> None:
    filt, starts, _ = _make(3, speed_norm, shortcut=shortcut)
    rng = np.random.default_rng(7)
    commands = [rng.uniform(-0.3, 0.3, (3, 2)) + [0.0, 1.0] for _ in range(T_U)]  # random, ahead of time
    p = starts.copy()
    for t in range(25):
        p = filt.project(p, commands[t], T_U - t).position
    copy = pickle.loads(dumps(filt))  # type: ignore[operator]
    pa, pb = p.copy(), p.copy()
    statuses = set()
    press = np.array([[HUGE, 0.0], [HUGE, 0.0], [-HUGE, 0.0]])  # UAVs 1 and 2 flown into each other
    for t in range(25, T_U):
        d = press if t % 4 else commands[t]
        a, b = filt.project(pa, d, T_U - t), copy.project(pb, d, T_U - t)
        assert a.status == b.status
        statuses.add(a.status)
        for name in ("velocity", "correction", "position"):
            assert np.array_equal(getattr(a, name), getattr(b, name)), (t, name)
        pa, pb = a.position, b.position
    assert "projected" in statuses


def test_env_with_filter_pickles() -> None:
    env = UavIsacEnv("three_uav", beamformer="off")
    env.reset(seed=1)
    for _ in range(10):
        env.step({a: np.array([1.0, 0.0]) if a != "uav_2" else np.array([-1.0, 0.0]) for a in env.uav_agents})
    clone = cloudpickle.loads(cloudpickle.dumps(env))
    for _ in range(50):
        act = {a: np.array([1.0, 0.3]) if a != "uav_2" else np.array([-1.0, 0.3]) for a in env.uav_agents}
        env.step(act)
        clone.step(act)
        assert np.array_equal(env.positions, clone.positions)
    assert np.array_equal(env.positions, clone.positions) and not env.agents


# ------------------------------------------------------------------------------------------------ load checks
def test_check_separable_names_fields_of_close_starts() -> None:
    s = load_scenario("two_uav")
    bad = dataclasses.replace(s, min_separation_m=12.0)  # starts and ends are 10 m apart
    with pytest.raises(ConfigError) as err:
        check_separable(bad)
    msg = str(err.value)
    assert "\n" not in msg
    for part in ("uav[0].start_m = [25.0, 0.0]", "uav[1].start_m = [35.0, 0.0]", "scenario.min_separation_m = 12"):
        assert part in msg, msg


def test_load_rejects_scenario_without_separated_plan() -> None:
    """Two UAVs must swap places at full speed with the euclidean norm: they would meet head-on."""
    swap = {"uav.0.start_m": [10.0, 25.0], "uav.1.start_m": [40.0, 25.0], "uav.0.end_m": [40.0, 25.0],
            "uav.1.end_m": [10.0, 25.0], "scenario.speed_norm": "euclidean"}
    with pytest.raises(ConfigError) as err:
        load_scenario("two_uav", {**swap, "scenario.horizon_s": 30.0})
    msg = str(err.value)
    assert "\n" not in msg
    for part in ("uav[0].start_m = [10.0, 25.0]", "uav[0].end_m = [40.0, 25.0]", "uav[1].start_m = [40.0, 25.0]",
                 "scenario.min_separation_m = 5", "no plan"):
        assert part in msg, msg
    # with time to step aside (or the per-axis norm, which allows it at full speed) the swap is accepted and flown
    for extra in ({"scenario.horizon_s": 34.0}, {"scenario.horizon_s": 30.0, "scenario.speed_norm": "axis"}):
        s = load_scenario("two_uav", {**swap, **extra})
        filt, starts = _from_scenario(s)
        _fly(filt, starts, s.n_slots, ["swap"] * s.n_slots)


def test_load_rejects_close_ends() -> None:
    with pytest.raises(ConfigError, match=r"uav\[1\]\.end_m"):
        load_scenario("two_uav", {"uav.1.end_m": [28.0, 50.0]})


def test_env_rejects_unplannable_positions() -> None:
    filt, _, _ = _make(2, "axis")
    with pytest.raises(ActionError, match="no plan"):
        filt.project(np.array([[20.0, 10.0], [22.0, 10.0]]), np.zeros((2, 2)), 30)  # 2 m apart already


# ------------------------------------------------------------------------------------------------ inputs
def test_invalid_inputs() -> None:
    filt, starts, _ = _make(2, "axis")
    with pytest.raises(ActionError):
        filt.project(starts, np.zeros((3, 2)), 10)
    with pytest.raises(ActionError):
        filt.project(starts, np.array([[np.nan, 0.0], [0.0, 0.0]]), 10)
    with pytest.raises(ValueError):
        filt.project(starts, np.zeros((2, 2)), 0)
    single, s1, _ = _make(1, "axis")
    with pytest.raises(ActionError):
        single.project(s1, np.array([[np.inf, 0.0]]), 10)
    with pytest.raises(ConfigError):
        _make(1, "manhattan")
    kw = {"v_max": 1.0, "dt": 1.0, "speed_norm": "axis", "area_x": AREA, "area_y": AREA, "min_separation": 5.0}
    with pytest.raises(ConfigError):
        SafetyFilter(n_uavs=2, goals=np.array([[10.0, 50.0], [12.0, 50.0]]), **kw)  # type: ignore[arg-type]
    with pytest.raises(ConfigError):
        SafetyFilter(n_uavs=1, goals=np.array([[60.0, 50.0]]), **kw)  # type: ignore[arg-type]


# ------------------------------------------------------------------------------------------------ batched copies
def _mixed_commands(kinds: list[str], copies: list[SafetyFilter], p: np.ndarray, rng: np.random.Generator
                    ) -> np.ndarray:
    """(B, K, 2) commands: uniform in +-1.5 V_max for the "random" copies, an adversary's for the others."""
    k = p.shape[1]
    return np.stack([rng.uniform(-1.5, 1.5, (k, 2)) * copies[i].v_max if kind == "random"
                     else _adversary(kind, copies[i], p[i]) for i, kind in enumerate(kinds)])


def test_project_copies_refuses_an_empty_batch() -> None:
    with pytest.raises(ActionError, match="at least one SafetyFilter"):
        project_copies([], np.zeros((0, 2, 2)), np.zeros((0, 2, 2)), 3)


@pytest.mark.parametrize("scenario", ["three_uav", "two_uav"])
def test_project_copies_is_the_per_copy_filter(scenario: str) -> None:
    """B copies in one call give, bit for bit, what B filters projecting one copy each give (statuses included)."""
    s = load_scenario(scenario)
    b = 12
    batch = [_from_scenario(s)[0] for _ in range(b)]
    singles = [_from_scenario(s)[0] for _ in range(b)]
    _, starts = _from_scenario(s)
    kinds = ["random" if i % 3 == 0 else ADVERSARIES[i % len(ADVERSARIES)] for i in range(b)]
    rng = np.random.default_rng(5)
    p = np.broadcast_to(starts, (b, s.n_uavs, 2)).copy()
    seen: set[int] = set()
    for t in range(s.n_slots):
        d = _mixed_commands(kinds, batch, p, rng)
        res = project_copies(batch, p, d, s.n_slots - t)
        assert res.status.shape == (b,) and res.position.shape == p.shape
        for i, f in enumerate(singles):
            one = f.project(p[i], d[i], s.n_slots - t)
            np.testing.assert_array_equal(res.position[i], one.position, err_msg=f"slot {t} copy {i}")
            np.testing.assert_array_equal(res.velocity[i], one.velocity)
            np.testing.assert_array_equal(res.correction[i], one.correction)
            assert STATUSES[res.status[i]] == one.status
        seen.update(res.status.tolist())
        p = res.position
    assert np.array_equal(p, np.broadcast_to(batch[0].goals, p.shape))  # every copy lands on q_F (7e)
    assert {0, 1} <= seen  # both the certified closed form and the projection were exercised


def test_certified_commands_pass_as_the_closed_form_and_agree_with_the_qp() -> None:
    """Status ok means the per-UAV closed form of the command, bit for bit (the command itself when it already lies
    in the per-UAV set: correction exactly 0), and it is what the first-move QP (the projection onto moves that
    keep a linearised plan) returns for that command."""
    s = load_scenario("three_uav")
    b = 48
    copies = [_from_scenario(s)[0] for _ in range(b)]
    f = copies[0]
    _, starts = _from_scenario(s)
    rng = np.random.default_rng(11)
    p = np.broadcast_to(starts, (b, s.n_uavs, 2)).copy()
    unchanged = agreed = certified = 0
    for t in range(s.n_slots - 1):  # the last move snaps onto q_F
        n = s.n_slots - t
        d = rng.uniform([-1.2, 0.2], [1.2, 1.2], (b, s.n_uavs, 2)) * s.v_max_mps  # drifting towards q_F
        plans = [f._current_plan(c._plan, p[i], n) for i, c in enumerate(copies)]  # noqa: SLF001 - what it uses
        closed = f._closed_form(p, d, n - 1)  # noqa: SLF001
        res = project_copies(copies, p, d, n)
        ok = np.flatnonzero(res.status == 0)
        certified += ok.size
        np.testing.assert_array_equal(res.velocity[ok], closed[ok])
        inside = ok[np.all(closed[ok] == d[ok], axis=(1, 2))]
        assert np.all(res.correction[inside] == 0.0)
        unchanged += inside.size
        z, solved = f._first_move_qp(p[ok], p[ok] + d[ok] * s.dt_s, [plans[i] for i in ok], n)  # noqa: SLF001
        assert solved.all()
        agree = np.abs(z - res.position[ok]).max(axis=(1, 2)) <= 1e-12 * 50.0
        agreed += int(agree.sum())
        p = res.position
    assert unchanged > 0.1 * certified and certified > 0.8 * b * (s.n_slots - 1)
    assert agreed >= 0.95 * certified  # the rest: the QP's linearised rows are stricter than the certificate


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_batched_first_move_qp_is_the_exact_projection(seed: int) -> None:
    """The batched semi-smooth Newton projection onto a box and three pair rows equals the dual active-set method
    where it reports success (mostly, on these random sets; in the env nearly always), and leaves empty sets
    unsolved."""
    rng = np.random.default_rng(seed)
    u, k = 300, 3
    pairs = [(0, 1), (0, 2), (1, 2)]
    tau = rng.normal(0.0, 2.0, (u, 2 * k))
    lo, hi = -rng.uniform(0.2, 2.0, (u, 2 * k)), rng.uniform(0.2, 2.0, (u, 2 * k))
    angle = rng.uniform(0.0, 2 * np.pi, (u, len(pairs)))
    normal = np.stack([np.cos(angle), np.sin(angle)], axis=-1)
    rows = np.zeros((u, len(pairs), k, 2))
    for r, (i, j) in enumerate(pairs):
        rows[:, r, i], rows[:, r, j] = normal[:, r], -normal[:, r]
    rows = rows.reshape(u, len(pairs), 2 * k)
    low = rng.uniform(-1.5, 1.5, (u, len(pairs)))
    x, solved = safety._project_box_rows(tau, lo, hi, rows, low)  # noqa: SLF001
    active = empty = 0
    for n in range(u):
        g = np.concatenate([np.eye(2 * k), -np.eye(2 * k), -rows[n]])
        h = np.concatenate([hi[n], -lo[n], -low[n]])
        ref = safety._project_polyhedron(tau[n], g, h)  # noqa: SLF001
        if ref is None:
            empty += 1
            assert not solved[n]
            continue
        if solved[n]:  # an unsolved one goes to the active-set method in the filter
            np.testing.assert_allclose(x[n], ref, rtol=0, atol=1e-9)
            active += bool(np.any(rows[n] @ ref - low[n] < 1e-9))
    assert u - empty > u // 2 and solved.sum() >= 0.8 * (u - empty), (empty, solved.sum())
    assert active > u // 5  # many with binding rows


# ------------------------------------------------------------------------------------------------ separable plans
DATA = Path(__file__).parent / "data"


def _best_response_paths(name: str) -> tuple[Scenario, np.ndarray]:
    """A stored best-response DP result (``tests/data/<name>_best_response.json``: the scenario, the oracle's
    settings and its paths (K, N_u, 2) m; ``test_stored_best_response_paths_are_the_oracle_s`` regenerates them)."""
    meta = json.loads((DATA / f"{name}_best_response.json").read_text())
    source = meta["scenario"]
    s = load_scenario(DATA / source if source.endswith(".toml") else source)
    return s, np.asarray(meta["paths_m"], dtype=float)


@pytest.mark.parametrize("name", ["two_uav", "crossing_two_uav"])
def test_env_flies_separable_best_response_paths_exactly(name: str) -> None:
    """Issue 23 item 10: FollowPath on the best-response DP paths (separated at and between the slots, in the area,
    one lattice step per slot) is flown exactly, every slot of the full-length episode, status ok: the filter
    returns a command that admits a plan unchanged. The old filter bent them where its certificate's cheap
    continuations failed and the first-move QP's separation row, linearised on the old plan, cut the command off
    (two_uav: UAV 0 0.085 m off from slot 39 on; the crossing: 15 UAV-slots, up to 0.38 m)."""
    s, paths = _best_response_paths(name)
    assert _closest_along_path(paths) >= s.min_separation_m  # the plan is separable (what the DP promises)
    team = {f"uav_{k}": FollowPath(p) for k, p in enumerate(paths)}
    team["bs_0"] = FixedBeam(1.0)
    statuses: list[int] = []
    out = rollout(parallel_env(s, beamformer="off"), team, seed=0,
                  on_step=lambda env, a, r, infos: statuses.append(int(infos["uav_0"]["safety_status"])) if a else None)
    flown = out.trajectory[:, :, :2].swapaxes(0, 1)  # (K, N_u, 2)
    assert flown.shape == paths.shape
    assert np.max(np.abs(flown - paths)) <= 1e-9, np.argwhere(np.abs(flown - paths).max(axis=-1) > 1e-9)[:4]
    assert statuses == [0] * s.n_slots


def _closest_along_path(paths: np.ndarray) -> float:
    """Smallest pair distance of paths (K, N_u, 2) along every straight move (tests' own check)."""
    return min(_closest_along(paths[:, t], paths[:, t + 1]) for t in range(paths.shape[1] - 1))


def test_separable_command_the_certificate_cannot_continue_is_flown() -> None:
    """The rule itself, at the two_uav slot the old filter bent: the command keeps the pair >= d_min along the
    move, stays in the area and keeps q_F reachable, the cheap continuations of the current plan (the straight
    line to the goals) are not separated, and a plan from the commanded positions exists: the command is
    returned unchanged, status ok, and the kept plan starts there. An unseparated command is still projected."""
    s, paths = _best_response_paths("two_uav")
    filt, starts = _from_scenario(s)
    n = s.n_slots
    p = starts.astype(float)
    for t in range(38):
        p = filt.project(p, (paths[:, t + 1] - p) / s.dt_s, n - t).position
    np.testing.assert_array_equal(p, paths[:, 38])
    command = (paths[:, 39] - p) / s.dt_s
    res = filt.project(p, command, n - 38)
    assert res.status == "ok" and np.max(np.abs(res.position - paths[:, 39])) <= 1e-12
    assert np.array_equal(filt._plan.pos[0], res.position)  # noqa: SLF001 - the invariant is internal
    # from the same state, the UAVs pressed into each other: projected, still separated
    filt2, _ = _from_scenario(s)
    q = starts.astype(float)
    for t in range(38):
        q = filt2.project(q, (paths[:, t + 1] - q) / s.dt_s, n - t).position
    pressed = filt2.project(q, _adversary("collide", filt2, q), n - 38)
    assert pressed.status == "projected"
    assert _closest_along(q, pressed.position) >= s.min_separation_m - SEPARATION_TOL_M


@pytest.mark.slow
@pytest.mark.parametrize("name", ["two_uav", "crossing_two_uav"])
def test_stored_best_response_paths_are_the_oracle_s(name: str) -> None:
    """The stored paths are what best_response_oracle returns for the stored settings (~1 minute for two_uav)."""
    meta = json.loads((DATA / f"{name}_best_response.json").read_text())
    s, paths = _best_response_paths(name)
    res = best_response_oracle(s, spacing=meta["spacing"], n_fading=meta["n_fading"], seed=meta["seed"])
    np.testing.assert_array_equal(res.paths, paths)


@pytest.mark.parametrize("speed_norm", ["axis", "euclidean"])
def test_final_moves_are_scaled_into_the_speed_set(speed_norm: str) -> None:
    """The last step of the filter (issue 23 item 16): a move a rounding error longer than V_max dt (what a
    facet test at 1e-12 of its offsets or a QP leaves) is scaled back to it, inside the area; others are kept bit
    for bit."""
    filt, _, _ = _make(2, speed_norm)
    p = np.array([[[20.0, 10.0], [49.5, 30.0]]])
    step = V_MAX * DT
    over = p + np.array([[[step * (1 + 7e-12), 2e-10], [1e-11, -step * (1 + 3e-12)]]])
    out, scaled = filt._within_speed(p, over)  # noqa: SLF001 - the final step is internal
    assert scaled.tolist() == [True]
    move = out[0] - p[0]
    assert np.all(_speed(move, speed_norm) <= step * (1 + SPEED_RTOL))
    assert np.all(out <= AREA[1]) and np.all(out >= AREA[0])
    np.testing.assert_allclose(out, over, rtol=0, atol=1e-9)
    inside = p + np.array([[[0.3, 0.4], [-0.5, 0.5]]])
    kept, scaled = filt._within_speed(p, inside)  # noqa: SLF001
    assert scaled.tolist() == [False] and np.array_equal(kept, inside)
