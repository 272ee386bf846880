"""Tests for the velocity safety filter (marl_isac.envs.safety)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from marl_isac.envs import safety
from marl_isac.envs.safety import SafetyFilter, SafetyResult
from marl_isac.errors import ActionError, ConfigError

T_U = 60
V_MAX = 1.0
DT = 1.0
AREA = (0.0, 50.0)
MIN_SEP = 5.0
XS = {1: [25.0], 2: [15.0, 25.0], 3: [15.0, 25.0, 35.0]}

# Finite desired velocities, from tiny to huge.
_component = st.one_of(
    st.floats(-3.0, 3.0, allow_nan=False),
    st.floats(-1e12, 1e12, allow_nan=False),
    st.sampled_from([0.0, 1.0, -1.0, 1e300, -1e300]),
)


def _desired_sequences(k: int) -> st.SearchStrategy[np.ndarray]:
    """T_U rows of K desired velocities each."""
    return st.lists(
        st.lists(st.tuples(_component, _component), min_size=k, max_size=k), min_size=T_U, max_size=T_U
    ).map(lambda rows: np.array(rows, dtype=float))


def _make(k: int, speed_norm: str, **kw: object) -> tuple[SafetyFilter, np.ndarray, np.ndarray]:
    """The paper-like scenario with K UAVs flying from y = 0 to y = 50 on parallel lines."""
    starts = np.array([[x, 0.0] for x in XS[k]])
    goals = np.array([[x, 50.0] for x in XS[k]])
    filt = SafetyFilter(
        n_uavs=k,
        v_max=V_MAX,
        dt=DT,
        speed_norm=speed_norm,
        area_x=AREA,
        area_y=AREA,
        min_separation=MIN_SEP,
        goals=goals,
        **kw,  # type: ignore[arg-type]
    )
    return filt, starts, goals


def _speed(v: np.ndarray, speed_norm: str) -> np.ndarray:
    """Per-UAV speed in the filter's norm."""
    return np.abs(v).max(axis=1) if speed_norm == "axis" else np.hypot(v[:, 0], v[:, 1])


def _fly(filt: SafetyFilter, starts: np.ndarray, goals: np.ndarray, desired: np.ndarray) -> np.ndarray:
    """Fly one episode, checking the invariants at every step; return the final positions."""
    tol = 1e-12 if filt.speed_norm == "axis" else 1e-9
    p = starts.copy()
    k = filt.n_uavs
    for t in range(T_U):
        res = filt.project(p, desired[t], T_U - t)
        assert isinstance(res, SafetyResult)
        assert res.velocity.shape == (k, 2) and res.correction.shape == (k,)
        assert np.isfinite(res.velocity).all() and np.isfinite(res.correction).all()
        # "fallback" is allowed (OSQP may stall on adversarial inputs), but it must still be safe below.
        assert res.status in ("ok", "fallback")
        assert np.all(_speed(res.velocity, filt.speed_norm) <= V_MAX + tol)
        np.testing.assert_allclose(res.position, p + res.velocity * DT, rtol=0, atol=1e-9)
        p = res.position
        assert np.all(p >= AREA[0]) and np.all(p <= AREA[1])
        for i in range(k):
            for j in range(i + 1, k):
                assert np.hypot(*(p[i] - p[j])) >= MIN_SEP - 1e-6
    return p


_SETTINGS = settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])


@pytest.mark.parametrize("speed_norm", ["axis", "euclidean"])
@pytest.mark.parametrize("k", [1, 2, 3])
@pytest.mark.parametrize("shortcut", [True, False])
@_SETTINGS
@given(data=st.data())
def test_random_episodes_stay_safe_and_reach_goal(k: int, speed_norm: str, shortcut: bool, data: st.DataObject) -> None:
    desired = data.draw(_desired_sequences(k))
    filt, starts, goals = _make(k, speed_norm, shortcut=shortcut)
    final = _fly(filt, starts, goals, desired)
    np.testing.assert_allclose(final, goals, rtol=0, atol=1e-9)


@pytest.mark.parametrize("speed_norm", ["axis", "euclidean"])
def test_last_move_lands_exactly_on_goal(speed_norm: str) -> None:
    filt, _, goals = _make(1, speed_norm)
    p = goals + np.array([[0.3, -0.7]])
    res = filt.project(p, np.array([[5.0, 5.0]]), 1)
    assert np.array_equal(res.position, goals)
    np.testing.assert_allclose(res.velocity, (goals - p) / DT, atol=1e-15)


@pytest.mark.parametrize("speed_norm", ["axis", "euclidean"])
@pytest.mark.parametrize("k", [1, 3])
def test_safe_desired_is_unchanged(k: int, speed_norm: str) -> None:
    filt, starts, _ = _make(k, speed_norm, shortcut=False)
    p = starts + np.array([0.0, 10.0])
    desired = np.tile([0.3, 0.6], (k, 1))
    res = filt.project(p, desired, 50)  # 40 m to go with 49 moves left after this one
    np.testing.assert_allclose(res.velocity, desired, atol=1e-8)
    np.testing.assert_allclose(res.correction, 0.0, atol=1e-8)


@pytest.mark.parametrize("speed_norm", ["axis", "euclidean"])
@pytest.mark.parametrize("k", [1, 2, 3])
@settings(max_examples=40, deadline=None)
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


@pytest.mark.parametrize("speed_norm", ["axis", "euclidean"])
@pytest.mark.parametrize("k", [1, 3])
@settings(max_examples=30, deadline=None)
@given(
    desired=st.lists(st.tuples(st.floats(-4, 4), st.floats(-4, 4)), min_size=3, max_size=3),
    y=st.floats(0.0, 40.0),
    steps_left=st.integers(2, 60),
)
def test_shortcut_agrees_with_osqp(
    k: int, speed_norm: str, desired: list[tuple[float, float]], y: float, steps_left: int
) -> None:
    fast, starts, goals = _make(k, speed_norm, shortcut=True)
    slow, _, _ = _make(k, speed_norm, shortcut=False)
    p = starts + np.array([0.0, y])
    if np.any(np.abs(p - goals).max(axis=1) > (steps_left) * V_MAX * DT * 0.95):
        return  # not reachable from here: outside the tested domain
    d = np.array(desired[:k])
    a, b = fast.project(p, d, steps_left), slow.project(p, d, steps_left)
    np.testing.assert_allclose(a.velocity, b.velocity, atol=1e-6)


def test_separation_is_enforced_for_converging_uavs() -> None:
    filt, _, _ = _make(2, "axis")
    p = np.array([[20.0, 10.0], [26.0, 10.0]])
    res = filt.project(p, np.array([[1.0, 0.0], [-1.0, 0.0]]), 40)
    assert res.status == "ok"
    assert np.hypot(*(res.position[0] - res.position[1])) >= MIN_SEP - 1e-9
    assert np.all(res.correction > 0.1)


def test_separation_relaxed_when_infeasible() -> None:
    # With one move left after this one, reachability pins the two UAVs closer than min_separation.
    goals = np.array([[20.0, 50.0], [26.0, 50.0]])
    filt = SafetyFilter(
        n_uavs=2,
        v_max=1.0,
        dt=1.0,
        speed_norm="axis",
        area_x=AREA,
        area_y=AREA,
        min_separation=6.0,
        goals=goals,
    )
    p = np.array([[22.0, 49.0], [24.0, 49.0]])  # 2 m apart; reachability allows at most 4 m next
    res = filt.project(p, np.zeros((2, 2)), 2)
    assert res.status == "separation_relaxed"
    assert np.all(np.abs(res.velocity) <= 1.0 + 1e-12)
    # Reachability (7e) still holds: the goal is at most one move away.
    assert np.all(np.abs(res.position - goals) <= 1.0 + 1e-12)


class _BrokenSolver:
    """Stands in for OSQP: raises, or returns a non-solved status."""

    def __init__(self, mode: str) -> None:
        self.mode = mode

    def update(self, **_: object) -> None:
        return None

    def warm_start(self, **_: object) -> None:
        return None

    def update_settings(self, **_: object) -> None:
        return None

    def solve(self, **_: object) -> object:
        if self.mode == "raise":
            raise RuntimeError("solver exploded")

        class _Info:
            status = "maximum iterations reached"

        class _Res:
            info = _Info()
            x = np.full(6, np.nan)

        return _Res()


@pytest.mark.parametrize("mode", ["raise", "status"])
@pytest.mark.parametrize("speed_norm", ["axis", "euclidean"])
def test_fallback_when_osqp_fails(mode: str, speed_norm: str, monkeypatch: pytest.MonkeyPatch) -> None:
    filt, starts, goals = _make(3, speed_norm, shortcut=False)
    monkeypatch.setattr(filt, "_solver", _BrokenSolver(mode))
    p = starts + np.array([0.0, 20.0])
    d = np.array([[50.0, -3.0], [0.2, 0.1], [-1e9, 7.0]])
    res = filt.project(p, d, 31)
    assert res.status == "fallback"
    assert np.isfinite(res.velocity).all()
    tol = 1e-12 if speed_norm == "axis" else 1e-9
    assert np.all(_speed(res.velocity, speed_norm) <= V_MAX + tol)
    assert np.all(res.position >= AREA[0]) and np.all(res.position <= AREA[1])
    # Reachable with the 30 moves left (box radius for "axis"; the disc contains the polygon).
    dist = np.abs(res.position - goals).max(axis=1) if speed_norm == "axis" else np.hypot(*(res.position - goals).T)
    assert np.all(dist <= 30 * V_MAX * DT + 1e-9)


def test_osqp_is_really_used_and_fails_over_in_shortcut_mode(monkeypatch: pytest.MonkeyPatch) -> None:
    filt, _, _ = _make(2, "axis")
    monkeypatch.setattr(filt, "_solver", _BrokenSolver("raise"))
    p = np.array([[20.0, 10.0], [26.0, 10.0]])
    res = filt.project(p, np.array([[1.0, 0.0], [-1.0, 0.0]]), 40)  # coupled: needs the QP
    assert res.status == "fallback"
    # Far apart: the closed form is optimal and OSQP is not called.
    res = filt.project(np.array([[10.0, 10.0], [30.0, 10.0]]), np.zeros((2, 2)), 40)
    assert res.status == "ok"


@pytest.mark.parametrize("speed_norm", ["axis", "euclidean"])
def test_warm_start_repeat_gives_same_answer(speed_norm: str) -> None:
    filt, _, _ = _make(3, speed_norm, shortcut=False)
    p = np.array([[20.0, 10.0], [26.0, 10.5], [33.0, 9.0]])
    d = np.array([[1.0, 0.3], [-1.0, 0.2], [-0.8, -0.4]])
    first = filt.project(p, d, 50)
    second = filt.project(p, d, 50)
    np.testing.assert_allclose(second.velocity, first.velocity, atol=1e-8)
    filt.reset()
    third = filt.project(p, d, 50)
    np.testing.assert_allclose(third.velocity, first.velocity, atol=1e-8)
    assert first.status == second.status == third.status == "ok"


def test_euclidean_polygon_is_inscribed() -> None:
    filt, _, _ = _make(1, "euclidean")
    p = np.array([[25.0, 10.0]])
    for angle in np.linspace(0.0, 2.0 * np.pi, 97):
        d = 10.0 * np.array([[np.cos(angle), np.sin(angle)]])
        speed = float(np.hypot(*filt.project(p, d, 40).velocity[0]))
        assert np.cos(np.pi / safety.POLYGON_SIDES) - 1e-9 <= speed <= 1.0 + 1e-12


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
    with pytest.raises(ConfigError):
        SafetyFilter(
            n_uavs=2,
            v_max=1.0,
            dt=1.0,
            speed_norm="axis",
            area_x=AREA,
            area_y=AREA,
            min_separation=5.0,
            goals=np.array([[10.0, 50.0], [12.0, 50.0]]),
        )
    with pytest.raises(ConfigError):
        SafetyFilter(
            n_uavs=1,
            v_max=1.0,
            dt=1.0,
            speed_norm="axis",
            area_x=AREA,
            area_y=AREA,
            min_separation=5.0,
            goals=np.array([[60.0, 50.0]]),
        )
