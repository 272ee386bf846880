"""The random-scenario generator (marl_isac.scenarios): every draw valid, deterministic per seed, spread out."""

from __future__ import annotations

import math

import numpy as np
import pytest

from marl_isac.agents.oracle import uav_lattice
from marl_isac.agents.scripted import FixedBeam, StraightLine
from marl_isac.config import MIN_TARGET_ANGLE_GAP, scenario_from_dict, scenario_to_dict
from marl_isac.envs.uav_isac import UavIsacEnv
from marl_isac.evaluate import rollout
from marl_isac.scenarios import AREA_M, MIN_FEASIBLE_SHARE, SLACK, feasible_share, random_scenario


def _check(s, n_uavs: int) -> dict:
    """The documented rules, computed here from the scenario's numbers; returns what the spread checks need."""
    assert scenario_from_dict(scenario_to_dict(s)) == s  # the loader's own checks pass on its data
    assert (s.n_uavs, s.n_targets, s.n_cus) == (n_uavs, 1, 1) and s.beamformer.kind == "exact"
    (x0, x1), (y0, y1) = s.area_x_m, s.area_y_m
    side = x1 - x0
    assert x0 == y0 == 0.0 and y1 == x1 and AREA_M[0] <= side <= AREA_M[1]
    bs = np.array(s.bs.position_m)
    axis = np.array(s.bs.array_axis)
    edge = [bs[0] == 0, bs[0] == side, bs[1] == 0, bs[1] == side]
    assert sum(edge) == 1 and bs[2] == 10.0 and s.bs.beam == "sensing"
    assert np.allclose(axis, [0, 1, 0] if (edge[0] or edge[1]) else [1, 0, 0])  # along its edge
    for t in s.targets:
        d = np.array(t.position_m) - bs
        cos = math.sqrt(max(0.0, 1.0 - (d @ axis / np.linalg.norm(d)) ** 2))
        assert cos >= 10 * MIN_TARGET_ANGLE_GAP  # well off the array axis
    for p in [*(t.position_m for t in s.targets), *(c.position_m for c in s.cus)]:
        assert 0.1 * side - 1e-9 <= p[0] <= 0.9 * side + 1e-9 and 0.1 * side - 1e-9 <= p[1] <= 0.9 * side + 1e-9
    longest = 0.0
    for u in s.uavs:
        q0, q1 = np.array(u.start_m), np.array(u.end_m)
        assert np.all(q0 == np.round(q0)) and np.all(q1 == np.round(q1))  # on the oracles' 1 m lattice
        assert np.all((q0 >= 0) & (q0 <= side) & (q1 >= 0) & (q1 <= side))
        trip = float(np.max(np.abs(q1 - q0)))
        assert trip >= 0.4 * side
        longest = max(longest, trip)
    # reachable at V_max with at least the smallest slack to spare (and at most the largest, up to the rounding)
    n = s.n_slots
    assert s.dt_s == 1.0 and s.v_max_mps == 1.0 and longest <= (1 - SLACK[0]) * n + 1e-9
    assert longest >= (1 - SLACK[1]) * (n - 1) - 1e-9
    for key in ("start_m", "end_m"):
        pts = [np.array(getattr(u, key)) for u in s.uavs]
        for i in range(len(pts)):
            for j in range(i):
                assert np.hypot(*(pts[i] - pts[j])) >= s.min_separation_m + 2.0
    assert feasible_share(s) >= MIN_FEASIBLE_SHARE
    uav_lattice(s, 1.0)  # q_F is a lattice point of every UAV's DP lattice
    return {"side": side, "edge": edge.index(True), "slots": n}


def test_two_hundred_one_uav_scenarios_are_valid_and_spread_out() -> None:
    seen = [_check(random_scenario(seed), 1) for seed in range(200)]
    sides = [d["side"] for d in seen]
    assert min(sides) <= AREA_M[0] + 3 and max(sides) >= AREA_M[1] - 3
    assert {d["edge"] for d in seen} == {0, 1, 2, 3}
    assert len({d["slots"] for d in seen}) > 30
    assert len({random_scenario(seed).targets[0].position_m for seed in range(20)}) == 20


def test_two_uav_scenarios_are_valid() -> None:
    for seed in range(60):
        _check(random_scenario(seed, n_uavs=2), 2)


def test_scenarios_are_deterministic_per_seed_and_family() -> None:
    a, b = random_scenario(7), random_scenario(7)
    assert a == b and a.name == "random_k1_t1_c1_s7"
    assert random_scenario(8) != a
    assert random_scenario(7, n_uavs=2).uavs[0] != a.uavs[0]
    assert random_scenario(3, n_targets=2, n_cus=2).beamformer.kind == "crb_fast"
    two = random_scenario(3, n_targets=2)
    assert two.n_targets == 2 and scenario_from_dict(scenario_to_dict(two)) == two
    for bad in ({"seed": -1}, {"seed": 1.5}, {"seed": 0, "n_uavs": 4}, {"seed": 0, "n_targets": 0}):
        with pytest.raises(ValueError, match=next(iter(k for k in bad if k != "seed"), "seed")):
            random_scenario(**bad)


def test_feasible_share_is_what_the_env_reports() -> None:
    """The feasibility rule counts the slots the env reports as feasible (BS beam alone serves every CU): on a drawn
    scenario the env's share over 8 straight-line episodes is within sampling error of feasible_share's."""
    s = random_scenario(2)  # one of the lower shares of the first seeds (~0.9)
    env = UavIsacEnv(s)
    flags = []
    for seed in range(8):
        res = rollout(env, {"uav_0": StraightLine(), "bs_0": FixedBeam(1.0)}, seed)
        flags.append(1.0 - res.infeasible_slots / s.n_positions)
    share, env_share = feasible_share(s, draws=1024, seed=1), float(np.mean(flags))
    assert share < 0.999 and abs(share - env_share) < 0.05, (share, env_share)
