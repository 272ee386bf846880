"""The multi-UAV best-response oracle (marl_isac/agents/oracle_multi.py): K = 1 reduction, joint DP and brute force,
monotone sweeps, separation, cost grids, env agreement."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from marl_isac.agents.oracle import _fading, lattice_moves, optimal_trajectory, slot_objective
from marl_isac.agents.oracle_multi import (
    best_response_oracle,
    cost_grid,
    default_beamformer,
    evaluate_paths,
    joint_dp,
    oracle_team_policy,
)
from marl_isac.agents.scripted import FixedBeam, StraightLine
from marl_isac.beamforming.registry import make_beamformer
from marl_isac.config import load_scenario, scenario_from_dict, scenario_to_dict
from marl_isac.envs.uav_isac import parallel_env
from marl_isac.evaluate import rollout
from marl_isac.scene import Scene


def _small_pair(d_min: float = 2.5, power_dbm_1: float = 40.0, horizon: float = 4.0, **extra):
    """Two UAVs in a 5 m x 5 m area next to the paper's target (5 x 5 cells of 1 m), ``horizon`` moves."""
    d = scenario_to_dict(load_scenario("two_uav"))
    d["scenario"].update(horizon_s=horizon, area_x_m=[36.0, 40.0], area_y_m=[27.0, 31.0], min_separation_m=d_min)
    d["uav"][0].update(start_m=[36.0, 27.0], end_m=[37.0, 30.0])
    d["uav"][1].update(start_m=[39.0, 27.0], end_m=[40.0, 30.0], power_dbm=power_dbm_1)
    for key, value in extra.items():
        section, name = key.split("__")
        d[section].update({name: value})
    return scenario_from_dict(d)


def _feasible_paths(scenario, k: int) -> np.ndarray:
    """Every lattice path (P, N_u, 2) in m of uav[k] (1 m lattice): inside the area, ending at q_F."""
    moves = lattice_moves(scenario, 1.0).astype(float)
    u = scenario.uavs[k]
    seqs = np.array(list(itertools.product(range(len(moves)), repeat=scenario.n_slots)))
    pts = np.concatenate([np.broadcast_to(np.asarray(u.start_m[:2]), (len(seqs), 1, 2)),
                          np.asarray(u.start_m[:2]) + np.cumsum(moves[seqs], axis=1)], axis=1)
    (x0, x1), (y0, y1) = scenario.area_x_m, scenario.area_y_m
    inside = np.all((pts[..., 0] >= x0) & (pts[..., 0] <= x1) & (pts[..., 1] >= y0) & (pts[..., 1] <= y1), axis=1)
    ends = np.all(np.abs(pts[:, -1] - np.asarray(u.end_m[:2])) < 1e-9, axis=-1)
    return pts[inside & ends]


def _segment_gap(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Smallest distance between two UAVs flying straight between slots, sampled finely: a, b (..., N_u, 2)."""
    s = np.linspace(0.0, 1.0, 1001)[:, None]
    rel = a[..., :-1, :] - b[..., :-1, :]
    drel = np.diff(a, axis=-2) - np.diff(b, axis=-2)
    gaps = np.linalg.norm(rel[..., None, :] + s * drel[..., None, :], axis=-1)  # (..., N_u - 1, 1001)
    return gaps.min(axis=(-2, -1))


def _pair_table(scenario, n_fading: int, seed: int = 0):
    """Expected slot objective of every pair of horizontal points (independent of the oracle's grouping)."""
    xs = np.arange(scenario.area_x_m[0], scenario.area_x_m[1] + 0.5)
    ys = np.arange(scenario.area_y_m[0], scenario.area_y_m[1] + 0.5)
    pts = np.stack(np.meshgrid(xs, ys, indexing="ij"), axis=-1).reshape(-1, 2)
    scene = Scene(scenario)
    pos = np.empty((len(pts), len(pts), 2, 3))
    pos[:, :, 0, :2], pos[:, :, 1, :2] = pts[:, None], pts[None]
    pos[..., 2] = 30.0
    table = slot_objective(scene, make_beamformer("exact"), pos.reshape(-1, 2, 3), _fading(scene, n_fading, seed))
    index = {tuple(p): i for i, p in enumerate(pts)}
    return table.reshape(len(pts), len(pts)), index


def _brute_values(scenario, table, index, paths0: np.ndarray, paths1: np.ndarray) -> np.ndarray:
    """J of every pair (P0, P1) of paths, inf where the pair breaks the separation (at or between slots)."""
    i0 = np.vectorize(lambda x, y: index[(x, y)])(paths0[..., 0], paths0[..., 1])  # (P0, N_u)
    i1 = np.vectorize(lambda x, y: index[(x, y)])(paths1[..., 0], paths1[..., 1])
    values = table[i0[:, None, :], i1[None, :, :]].mean(axis=-1)  # (P0, P1)
    gap = _segment_gap(paths0[:, None], paths1[None])
    return np.where(gap >= scenario.min_separation_m - 1e-9, values, np.inf)


@pytest.fixture(scope="module")
def pair():
    return _small_pair()


@pytest.fixture(scope="module")
def pair_result(pair):
    return best_response_oracle(pair, spacing=1.0, n_fading=8, seed=1)


def test_k1_is_the_single_uav_optimum() -> None:
    paper = load_scenario("paper")
    single = optimal_trajectory(paper, spacing=1.0, n_fading=16, seed=2)
    multi = best_response_oracle(paper, spacing=1.0, n_fading=16, seed=2)
    np.testing.assert_array_equal(multi.paths[0], single.path)
    assert multi.expected_objective == pytest.approx(single.crb_time_avg, rel=1e-12)
    assert multi.converged and multi.sweeps == 2 and multi.updates == 1  # one best response, then a fixed point
    assert multi.history[0] > multi.history[-1]  # the straight line is worse
    assert multi.beamformer == "exact"
    # the static cost map of the only UAV is the single-UAV oracle's grid
    grid = cost_grid(paper, 0, np.zeros((0, 2)), n_fading=16, seed=2)
    seen = np.isfinite(single.cost_grid)  # the single oracle evaluates only the cells a feasible path visits
    assert 0.5 < seen.mean() < 1.0 and np.all(np.isfinite(grid.values))
    np.testing.assert_allclose(grid.values[seen], single.cost_grid[seen], rtol=1e-12)


def test_joint_dp_is_the_brute_force_optimum_and_bounds_the_best_response(pair, pair_result) -> None:
    table, index = _pair_table(pair, n_fading=8, seed=1)
    p0, p1 = _feasible_paths(pair, 0), _feasible_paths(pair, 1)
    values = _brute_values(pair, table, index, p0, p1)
    best = float(values.min())
    joint_value, joint_paths = joint_dp(pair, spacing=1.0, n_fading=8, seed=1)
    assert joint_value == pytest.approx(best, rel=1e-12)
    assert evaluate_paths(pair, joint_paths, n_fading=8, seed=1) == pytest.approx(best, rel=1e-12)
    assert _segment_gap(joint_paths[0], joint_paths[1]) >= pair.min_separation_m - 1e-9
    # the best response: a coordinate-wise optimum, never better than the joint optimum
    res = pair_result
    assert res.expected_objective >= joint_value * (1 - 1e-12)
    assert res.expected_objective == pytest.approx(evaluate_paths(pair, res.paths, n_fading=8, seed=1), rel=1e-12)
    mine = _brute_values(pair, table, index, res.paths[0][None], res.paths[1][None])[0, 0]
    assert mine == pytest.approx(res.expected_objective, rel=1e-12)
    # no UAV alone can improve: brute force over each UAV's own paths, the other's fixed
    alone0 = _brute_values(pair, table, index, p0, res.paths[1][None])[:, 0]
    alone1 = _brute_values(pair, table, index, res.paths[0][None], p1)[0]
    assert alone0.min() >= mine * (1 - 1e-12) and alone1.min() >= mine * (1 - 1e-12)
    assert res.converged


def test_equal_to_the_joint_optimum_when_the_uavs_do_not_interact() -> None:
    # uav[1] at -30 dBm (1e-7 of uav[0]'s power) and no separation: its echo and interference are negligible, so
    # the objective is (to ~1e-7) uav[0]'s alone and its best response is the joint optimum
    s = _small_pair(d_min=0.0, power_dbm_1=-30.0)
    joint_value, joint_paths = joint_dp(s, spacing=1.0, n_fading=8)
    res = best_response_oracle(s, spacing=1.0, n_fading=8)
    assert joint_value <= res.expected_objective * (1 + 1e-12)
    assert res.expected_objective == pytest.approx(joint_value, rel=1e-6)
    np.testing.assert_array_equal(res.paths[0], joint_paths[0])
    alone = optimal_trajectory(_one_uav(s), spacing=1.0, n_fading=8)
    np.testing.assert_array_equal(res.paths[0], alone.path)


def _one_uav(s):
    d = scenario_to_dict(s)
    d["uav"] = d["uav"][:1]
    return scenario_from_dict(d)


def test_interacting_pair_is_strictly_coupled(pair, pair_result) -> None:
    # with 2.5 m separation in a 5 m box the UAVs compete for the cells next to the target: the joint optimum
    # differs from each UAV's path alone (so the check above is not vacuous)
    table, index = _pair_table(pair, n_fading=8, seed=1)
    free = _brute_values(_small_pair(d_min=0.0), table, index, _feasible_paths(pair, 0), _feasible_paths(pair, 1))
    joint_value, _ = joint_dp(pair, spacing=1.0, n_fading=8, seed=1)
    assert float(free.min()) < joint_value * (1 - 1e-6)  # the separation binds


def test_sweeps_are_monotone_and_paths_feasible() -> None:
    d = scenario_to_dict(load_scenario("three_uav"))
    d["scenario"].update(horizon_s=16.0)
    for u, x in zip(d["uav"], (25.0, 33.0, 41.0), strict=True):
        u.update(start_m=[x, 14.0], end_m=[x, 30.0])
    s = scenario_from_dict(d)
    res = best_response_oracle(s, spacing=1.0, n_fading=4, max_sweeps=6)
    h = np.array(res.history)
    assert len(h) == res.sweeps + 1
    assert np.all(np.diff(h) <= 0.0)
    assert h[-1] < h[0] * 0.99 and res.updates >= 3
    assert res.expected_objective == h[-1]
    p = res.paths
    assert p.shape == (3, s.n_positions, 2)
    for k, u in enumerate(s.uavs):
        np.testing.assert_array_equal(p[k, 0], u.start_m[:2])
        np.testing.assert_array_equal(p[k, -1], u.end_m[:2])
    assert np.all(np.abs(np.diff(p, axis=1)) <= s.v_max_mps * s.dt_s + 1e-12)
    for a, b in itertools.combinations(range(3), 2):
        assert _segment_gap(p[a], p[b]) >= s.min_separation_m - 1e-9
    if res.converged:  # a fixed point: one more sweep from it changes nothing
        assert res.history[-1] == res.history[-2]


def test_env_flies_the_paths_and_agrees() -> None:
    d = scenario_to_dict(load_scenario("two_uav"))
    d["scenario"].update(horizon_s=20.0)
    d["uav"][0].update(start_m=[30.0, 14.0], end_m=[30.0, 34.0])
    d["uav"][1].update(start_m=[38.0, 14.0], end_m=[38.0, 34.0])
    s = scenario_from_dict(d)
    res = best_response_oracle(s, spacing=1.0, n_fading=64, seed=4)
    env = parallel_env(s, beamformer="exact")
    team = oracle_team_policy(res)
    assert sorted(team) == ["uav_0", "uav_1"]
    team["bs_0"] = FixedBeam(1.0)
    episodes = 24
    out = [rollout(env, team, seed=200 + i) for i in range(episodes)]
    np.testing.assert_allclose(out[0].trajectory[:, :, :2], res.paths.swapaxes(0, 1), atol=1e-9)
    flown = np.array([o.crb_time_avg for o in out])
    # the env's episodes are independent fading draws: their mean agrees with the oracle's Monte Carlo within the
    # two sampling errors (the oracle's from the spread of its per-sample path averages)
    scene = Scene(s)
    pos = np.concatenate([res.paths.swapaxes(0, 1), np.full((s.n_positions, 2, 1), 30.0)], axis=-1)
    per_sample = slot_objective(scene, make_beamformer("exact"), pos, _fading(scene, 64, 4), average=False).mean(0)
    assert float(per_sample.mean()) == pytest.approx(res.expected_objective, rel=1e-12)
    se = np.hypot(per_sample.std(ddof=1) / 8.0, flown.std(ddof=1) / np.sqrt(episodes))
    assert abs(flown.mean() - res.expected_objective) <= 4.0 * se
    straight = {"uav_0": StraightLine(), "uav_1": StraightLine(), "bs_0": FixedBeam(1.0)}
    lines = np.array([rollout(env, straight, seed=200 + i).crb_time_avg for i in range(episodes)])
    assert np.mean(flown < lines) >= 0.9  # paired episodes: the oracle's paths win nearly always


def test_cost_grid_separation_and_per_slot() -> None:
    s = load_scenario("two_uav")
    other = np.array([[38.0, 33.0]])
    grid = cost_grid(s, 0, other, n_fading=4)
    assert grid.values.shape == (51, 51)
    pts = np.stack(np.meshgrid(grid.xs, grid.ys, indexing="ij"), axis=-1)
    close = np.linalg.norm(pts - other[0], axis=-1) < s.min_separation_m
    assert np.all(np.isinf(grid.values[close])) and np.all(np.isfinite(grid.values[~close]))
    scene = Scene(s)
    for x, y in ((10.0, 3.0), (30.0, 30.0), (40.0, 25.0)):
        pos = np.array([[[x, y, 30.0], [38.0, 33.0, 30.0]]])
        direct = slot_objective(scene, make_beamformer("exact"), pos, _fading(scene, 4, 0))[0]
        assert grid.values[int(x), int(y)] == pytest.approx(direct, rel=1e-12)
    # the other UAV standing 3 m from uav_0's best point when alone forbids it
    alone = cost_grid(s, 0, np.array([[0.0, 50.0]]), n_fading=4)
    assert np.linalg.norm(alone.best_point() - other[0]) < s.min_separation_m
    assert np.linalg.norm(grid.best_point() - other[0]) >= s.min_separation_m
    per_slot = cost_grid(s, 1, np.array([[[25.0, 0.0]], [[0.0, 50.0]], [[25.0, 0.0]]]), n_fading=4)
    assert per_slot.values.shape == (3, 51, 51)
    np.testing.assert_array_equal(per_slot.values[0], per_slot.values[2])
    assert not np.array_equal(per_slot.values[0], per_slot.values[1])


def test_cost_grid_restricted_to_cells() -> None:
    s = load_scenario("two_uav")
    other = np.array([[38.0, 33.0]])
    full = cost_grid(s, 0, other, n_fading=2)
    rng = np.random.default_rng(3)
    cells = rng.random(full.values.shape) < 0.05
    part = cost_grid(s, 0, other, n_fading=2, cells=cells)
    np.testing.assert_array_equal(part.values[cells], full.values[cells])  # the same numbers where evaluated
    assert np.all(np.isinf(part.values[~cells]))
    per_slot = cost_grid(s, 1, np.array([[[25.0, 0.0]], [[0.0, 50.0]]]), n_fading=2,
                         cells=np.stack([cells, ~cells]))
    for t, (where, at) in enumerate(((cells, [25.0, 0.0]), (~cells, [0.0, 50.0]))):
        alone = cost_grid(s, 1, np.array([at]), n_fading=2).values
        np.testing.assert_array_equal(per_slot.values[t][where], alone[where])
        assert np.all(np.isinf(per_slot.values[t][~where]))
    with pytest.raises(ValueError, match="cells has shape"):
        cost_grid(s, 0, other, n_fading=2, cells=cells[:-1])


def test_reachable_cells_give_the_full_lattice_best_response() -> None:
    """The best response evaluates only the cells UAV k can occupy at each slot; on a small case the DP over the
    whole lattice (every cell evaluated at every slot) finds the same path and value."""
    from marl_isac.agents.oracle import reachable_cells
    from marl_isac.agents.oracle_multi import _best_response, _paths_xy, _problem, _straight_lines

    s = _small_pair(d_min=1.5, horizon=5.0)
    for k in (0, 1):
        prob = _problem(s, 1.0, 4, 0, None)
        paths = _paths_xy(prob, _straight_lines(prob))
        lat = prob.lattices[k]
        reach = reachable_cells(lat, s.n_slots)
        assert 0 < reach.mean() < 0.6  # the restriction drops most (cell, slot) pairs
        fast = _best_response(prob, k, paths, reach)
        full = _best_response(_problem(s, 1.0, 4, 0, None), k, paths, np.ones_like(reach))
        np.testing.assert_array_equal(fast, full)


def test_window_restricts_the_best_response() -> None:
    """window_m: each response stays within the window of the current path; a window holding every reachable cell
    is the unrestricted best response, a narrow one a local search (never below the optimum, monotone)."""
    paper = load_scenario("paper")
    free = best_response_oracle(paper, spacing=1.0, n_fading=4, seed=1)
    wide = best_response_oracle(paper, spacing=1.0, n_fading=4, seed=1, window_m=60.0)
    np.testing.assert_array_equal(wide.paths, free.paths)
    assert wide.expected_objective == free.expected_objective and wide.window_m == 60.0
    one = best_response_oracle(paper, spacing=1.0, n_fading=4, seed=1, window_m=1.5, max_sweeps=1)
    start = one.history[0]
    assert free.history[0] == start and free.expected_objective < one.expected_objective < start
    lines = best_response_oracle(paper, spacing=1.0, n_fading=4, seed=1, max_sweeps=1, window_m=1.0)
    assert one.expected_objective == lines.expected_objective  # 1.5 m holds the same cells as 1 m
    frac = np.arange(paper.n_positions)[:, None] / paper.n_slots
    line = np.asarray(paper.uavs[0].start_m[:2]) + frac * (np.asarray(paper.uavs[0].end_m[:2])
                                                          - np.asarray(paper.uavs[0].start_m[:2]))
    assert np.max(np.abs(one.paths[0] - line)) <= 1.0 + 0.5 + 1e-9  # the start path is within 0.5 m of the line
    many = best_response_oracle(paper, spacing=1.0, n_fading=4, seed=1, window_m=1.0, max_sweeps=40)
    assert np.all(np.diff(many.history) <= 0.0) and many.expected_objective >= free.expected_objective * (1 - 1e-12)
    with pytest.raises(ValueError, match="window_m = 0.5: must be a number of metres >= spacing = 1"):
        best_response_oracle(paper, spacing=1.0, n_fading=1, window_m=0.5)


def test_two_targets_use_crb_fast_and_stay_monotone() -> None:
    d = scenario_to_dict(load_scenario("two_uav_two_target"))
    d["scenario"].update(horizon_s=3.0, area_x_m=[40.0, 42.0], area_y_m=[30.0, 32.0], min_separation_m=1.0)
    d["uav"][0].update(start_m=[40.0, 30.0], end_m=[40.0, 32.0])
    d["uav"][1].update(start_m=[42.0, 30.0], end_m=[42.0, 32.0])
    d["beamformer"]["objective"] = "max"
    s = scenario_from_dict(d)
    assert default_beamformer(s) == "crb_fast"
    res = best_response_oracle(s, spacing=1.0, n_fading=1, max_sweeps=3)
    assert res.beamformer == "crb_fast" and res.objective == "max"
    assert np.all(np.diff(res.history) <= 0.0)
    assert res.expected_objective == pytest.approx(evaluate_paths(s, res.paths, n_fading=1), rel=1e-9)


def test_errors() -> None:
    s = load_scenario("two_uav")
    d = scenario_to_dict(load_scenario("three_uav"))
    d["uav"].append(dict(d["uav"][0], start_m=[45.0, 0.0], end_m=[45.0, 50.0]))
    with pytest.raises(ValueError, match="1 to 3"):
        best_response_oracle(scenario_from_dict(d))
    with pytest.raises(ValueError, match="max_sweeps"):
        best_response_oracle(s, max_sweeps=0)
    with pytest.raises(ValueError, match="must divide"):
        best_response_oracle(s, spacing=0.3)
    with pytest.raises(ValueError, match="n_fading"):
        best_response_oracle(s, n_fading=0)
    with pytest.raises(ValueError, match="others_xy"):
        cost_grid(s, 0, np.zeros((2, 2)))
    with pytest.raises(ValueError, match="uav = 2"):
        cost_grid(s, 2, np.zeros((1, 2)))
    with pytest.raises(ValueError, match="paths has shape"):
        evaluate_paths(s, np.zeros((2, 3, 2)))
    with pytest.raises(ValueError, match="exactly two"):
        joint_dp(load_scenario("paper"))
    with pytest.raises(ValueError, match="at most 1 targets"):
        best_response_oracle(load_scenario("two_uav_two_target"), beamformer="exact")



def test_cli_oracle_for_two_uavs(capsys: pytest.CaptureFixture[str]) -> None:
    import json

    from marl_isac.cli import main

    argv = ["oracle", "--env", "envs/two_uav.toml", "--set", "scenario.horizon_s=16", "--set", "uav.0.end_m=[25, 16]",
            "--set", "uav.1.end_m=[35, 16]", "--n-fading", "4", "--episodes", "2", "--json"]
    assert main(argv) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["method"] == "best_response" and out["beamformer"] == "exact"
    paths = np.array(out["paths"])
    assert paths.shape == (2, 17, 2)
    np.testing.assert_array_equal(paths[:, -1], [[25.0, 16.0], [35.0, 16.0]])
    assert out["sweeps"] == len(out["history"]) - 1 and np.all(np.diff(out["history"]) <= 0)
    assert out["crb_time_avg_expected"] == out["history"][-1]
    assert 0.5 < out["crb_time_avg"] / out["crb_time_avg_expected"] < 1.5  # flown through the env (2 episodes)


def test_random_phases_enter_the_expectation_as_the_env_draws_them() -> None:
    """Two targets with random reflection phases: each fading sample carries its own psi (S, T), and the oracle's
    expectation equals the mean of Scene.slot over those (sample, phase) pairs one by one; one target draws none."""
    from marl_isac.agents.oracle import _phases

    s = load_scenario("two_uav_two_target")
    assert s.radio.reflection_phase == "random"
    scene = Scene(s)
    scatter, phase = _fading(scene, 4, 3), _phases(scene, 4, 3)
    assert phase is not None and phase.shape == (4, 2)
    assert np.all((phase >= 0.0) & (phase < 2 * np.pi)) and np.ptp(phase) > 0.1
    bf = make_beamformer("mrt")
    pos = np.array([[[20.0, 10.0, 30.0], [30.0, 12.0, 30.0]], [[25.0, 20.0, 30.0], [35.0, 25.0, 30.0]]])
    got = slot_objective(scene, bf, pos, scatter, "mean", phase=phase)
    want = [np.mean([scene.slot(p, scatter[i], bf, phase=phase[i]).crb.mean() for i in range(4)]) for p in pos]
    np.testing.assert_allclose(got, want, rtol=1e-12)
    blind = slot_objective(scene, bf, pos, scatter, "mean")
    assert np.max(np.abs(got / blind - 1.0)) > 1e-6  # the phases matter for two targets
    assert _phases(Scene(load_scenario("paper")), 4, 3) is None


def test_placement_chains_link_neighbours_only() -> None:
    """Placements are chained where no UAV moved more than WARM_LINK_M (per axis) from the one before, in the
    order given; a jump of another UAV or across the area starts a new chain; every placement is in one chain."""
    from marl_isac.agents.oracle import WARM_LINK_M, placement_chains

    row = np.stack([np.stack([[x, 20.0, 30.0], [40.0, 20.0, 30.0]]) for x in np.arange(0.0, 6.0)])  # (6, K, 3)
    moved = row.copy()
    moved[:, 1, 0] = 10.0  # the other UAV elsewhere: a second chain of the same cells
    far = row[:1].copy()
    far[0, 0, 1] = 50.0
    chains = placement_chains(np.concatenate([row, moved, far]))
    assert [len(c) for c in chains] == [6, 6, 1]
    assert sorted(np.concatenate(chains).tolist()) == list(range(13))
    pos = np.concatenate([row, moved, far])
    for c in chains:
        steps = np.abs(np.diff(pos[c][..., :2], axis=0))
        assert np.all(steps <= WARM_LINK_M)


def test_warm_chained_cost_grid_equals_cold_solves() -> None:
    """crb_fast's oracle evaluations chain neighbouring cells (the previous cell's beams start the next, under the
    same fading sample): on this row of a two-target cost grid (20 cells x 2 samples) they equal cold solves at
    every cell to 1e-9 (elsewhere a chain can stay in a worse basin: 6 of 216 cells, by up to 6.9e-4, measured on
    four rows; agents.oracle._chained_objective)."""
    from marl_isac.agents.oracle import uav_lattice
    from marl_isac.beamforming.crb_fast import CRBFastBeamformer

    s = load_scenario("two_uav_two_target")
    lat = uav_lattice(s, 1.0, 0)
    cells = np.zeros((len(lat.xs), len(lat.ys)), dtype=bool)
    cells[10:30, 20] = True
    grids = [cost_grid(s, 0, np.array([[40.0, 20.0]]), n_fading=2, beamformer=bf, cells=cells).values[cells]
             for bf in (CRBFastBeamformer(warm_start=False), CRBFastBeamformer())]
    assert np.all(np.isfinite(grids[0]))
    np.testing.assert_allclose(grids[1], grids[0], rtol=1e-9)
