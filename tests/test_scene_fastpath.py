"""The scalar slot path of Scene (K = T = C = 1) against the batched general path, and the env on both paths."""

from __future__ import annotations

import numpy as np
import pytest

from marl_isac.beamforming import make_beamformer
from marl_isac.config import load_scenario
from marl_isac.envs.uav_isac import parallel_env
from marl_isac.physics.channels import rician_scatter
from marl_isac.scene import Scene, SlotOutcome

RTOL = 1e-12


def _close(a: np.ndarray, b: np.ndarray, what: str) -> None:
    """Equal shapes and dtypes, and max |a - b| <= RTOL * max |a| (relative to the array's scale)."""
    a, b = np.asarray(a), np.asarray(b)
    assert a.shape == b.shape and a.dtype == b.dtype, (what, a.shape, b.shape, a.dtype, b.dtype)
    scale = float(np.max(np.abs(a), initial=0.0))
    err = float(np.max(np.abs(a - b), initial=0.0))
    assert err <= RTOL * scale or err == 0.0, f"{what}: |diff| = {err:.3g} vs scale {scale:.3g}"


def _same_outcome(fast: SlotOutcome, ref: SlotOutcome) -> None:
    for name in ("w_b", "w_u", "crb", "sinr", "uav_power", "budget"):
        _close(getattr(fast, name), getattr(ref, name), name)
    assert np.array_equal(fast.status, ref.status)
    assert fast.feasible == ref.feasible
    assert fast.crb_mean == pytest.approx(ref.crb_mean, rel=RTOL)
    for name in ("a_target", "alpha_us", "a_bs", "h_uc", "signal_cu", "p_max"):
        _close(getattr(fast.csi, name), getattr(ref.csi, name), f"csi.{name}")
    assert (fast.csi.noise_cu, fast.csi.gamma) == (ref.csi.noise_cu, ref.csi.gamma)


def _random_positions(scene: Scene, rng: np.random.Generator) -> np.ndarray:
    k = scene.scenario.n_uavs
    xy = rng.uniform([-20.0, -20.0], [70.0, 70.0], (k, 2))
    return np.column_stack([xy, rng.uniform(5.0, 80.0, k)])


@pytest.mark.parametrize("beamformer", ["exact", "mrt", "mrt_power", "off"])
@pytest.mark.parametrize(
    "overrides",
    [{}, {"bs.beam": "mrt_cu"}, {"bs.beam": "isac"}, {"bs.beam": "param", "bs.beam_param": 0.3},
     {"radio.sinr_threshold_db": 40.0}],  # the last one makes many slots infeasible (UAV silent)
    ids=["sensing", "mrt_cu", "isac", "param", "infeasible"],
)
def test_paper_fast_path_matches_general(beamformer: str, overrides: dict) -> None:
    scene = Scene(load_scenario("paper", overrides))
    assert scene.fast_path
    bf = make_beamformer(beamformer)
    rng = np.random.default_rng(7)
    for _ in range(150):
        pos = _random_positions(scene, rng)
        scatter = scene.draw_scatter(rng)
        power = rng.uniform(0.0, scene.p_max) if beamformer == "mrt_power" else None
        rho = float(rng.uniform()) if rng.uniform() < 0.3 else None
        _same_outcome(scene.slot(pos, scatter, bf, power, rho), scene.slot_general(pos, scatter, bf, power, rho))


def test_fast_path_near_degenerate_geometry() -> None:
    """UAV right above the target or the CU, and on the BS's array axis: the scalar path still agrees."""
    scene = Scene(load_scenario("paper"))
    bf = make_beamformer("exact")
    rng = np.random.default_rng(3)
    for xy in ([40.0, 30.0], [10.0, 20.0], [0.0, 25.0], [25.0, 25.0]):
        pos = np.array([[*xy, 30.0]])
        scatter = scene.draw_scatter(rng)
        _same_outcome(scene.slot(pos, scatter, bf), scene.slot_general(pos, scatter, bf))


@pytest.mark.parametrize("name,beamformer", [("three_uav", "exact"), ("three_uav", "mrt"), ("two_uav", "exact")])
def test_multi_uav_takes_general_path(name: str, beamformer: str) -> None:
    """K > 1: no scalar path; slot() is slot_general(); one UAV of the scenario alone agrees on both paths."""
    scenario = load_scenario(name)
    scene = Scene(scenario)
    assert not scene.fast_path
    bf = make_beamformer(beamformer)
    rng = np.random.default_rng(11)
    for _ in range(30):
        pos = _random_positions(scene, rng)
        scatter = scene.draw_scatter(rng)
        a, b = scene.slot(pos, scatter, bf), scene.slot_general(pos, scatter, bf)
        for field in ("w_u", "crb", "sinr", "uav_power", "budget"):
            assert np.array_equal(getattr(a, field), getattr(b, field))
    # each UAV of the multi-UAV scenario flying alone goes through the scalar path
    for k in range(scenario.n_uavs):
        single = Scene(load_scenario(name, {"uav": [{
            "start_m": list(u.start_m[:2]), "end_m": list(u.end_m[:2]), "altitude_m": float(u.altitude_m),
            "antennas": u.antennas, "array_axis": list(u.array_axis), "power_dbm": 10 * np.log10(u.power_w) + 30,
        } for u in scenario.uavs[k:k + 1]]}))
        assert single.fast_path
        for _ in range(30):
            pos = _random_positions(single, rng)
            scatter = single.draw_scatter(rng)
            _same_outcome(single.slot(pos, scatter, bf), single.slot_general(pos, scatter, bf))


def test_rician_scatter_draw_order() -> None:
    """One draw of twice the size: bit for bit the two-call formula, and the generator ends in the same state."""
    for shape in [(1, 8), (3, 8), (2, 4, 6)]:
        a, b = np.random.default_rng(5), np.random.default_rng(5)
        for _ in range(20):
            ref = (a.standard_normal(shape) + 1j * a.standard_normal(shape)) / np.sqrt(2.0)
            assert np.array_equal(rician_scatter(b, shape).view(float), ref.view(float))
        assert a.standard_normal() == b.standard_normal()


@pytest.mark.parametrize("beamformer", ["exact", "mrt"])
def test_env_fast_path_matches_general(beamformer: str, monkeypatch: pytest.MonkeyPatch) -> None:
    """Whole episodes of the paper env with random actions: the same observations, rewards and infos."""

    def episode(fast: bool) -> list:
        env = parallel_env("paper", beamformer=beamformer)
        if not fast:
            monkeypatch.setattr(env.scene, "fast_path", False)
        rng = np.random.default_rng(2)
        obs, infos = env.reset(seed=4)
        steps = [(obs, {}, infos)]
        while env.agents:
            acts = {a: rng.uniform(-1, 1, env.action_space(a).shape).astype(np.float32) for a in env.agents}
            obs, rew, _, _, infos = env.step(acts)
            steps.append((obs, rew, infos))
        return steps

    fast, ref = episode(True), episode(False)
    assert len(fast) == len(ref)
    for (o1, r1, i1), (o2, r2, i2) in zip(fast, ref, strict=True):
        assert o1.keys() == o2.keys() and r1.keys() == r2.keys() and i1.keys() == i2.keys()
        for a in o1:
            # float32 observations: the rounding to float32 may flip in the last bit
            np.testing.assert_allclose(o1[a], o2[a], rtol=1e-6, atol=1e-6)
        for a in r1:
            assert r1[a] == pytest.approx(r2[a], rel=RTOL, abs=1e-12)  # rewards difference logs of nearby CRBs
        for a in i1:
            for key, v in i1[a].items():
                if isinstance(v, np.ndarray) and v.dtype.kind == "f":
                    _close(v, i2[a][key], f"info[{a}][{key}]")
                elif isinstance(v, float):
                    assert v == pytest.approx(i2[a][key], rel=RTOL, abs=1e-12), key
                else:
                    assert np.all(v == i2[a][key]), key
