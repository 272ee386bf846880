"""The trajectory oracle (marl_isac/agents/oracle.py): DP vs brute force, lattice refinement, env agreement."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from marl_isac.agents.oracle import (
    crb_samples,
    expected_crb_grid,
    lattice_moves,
    optimal_trajectory,
    oracle_policy,
    solve_dp,
)
from marl_isac.agents.scripted import FixedBeam, HoverAt, StraightLine
from marl_isac.beamforming.exact import ExactBeamformer
from marl_isac.config import load_scenario, scenario_from_dict, scenario_to_dict, with_overrides
from marl_isac.envs.uav_isac import parallel_env
from marl_isac.evaluate import rollout
from marl_isac.physics.channels import rician_scatter
from marl_isac.scene import Scene


@pytest.fixture(scope="module")
def paper():
    """The paper's scenario (envs/paper.toml)."""
    return load_scenario("paper")


@pytest.fixture(scope="module")
def paper_oracle(paper):
    """The oracle on the paper scenario with enough fading samples for a tight Monte-Carlo comparison."""
    return optimal_trajectory(paper, spacing=1.0, n_fading=1024, seed=3)


def _tiny(speed_norm: str = "axis", beam: str = "sensing"):
    """A 6 s episode in a 4 m x 4 m area next to the target (brute-forceable: 9^6 move sequences)."""
    d = scenario_to_dict(load_scenario("paper"))
    d["scenario"].update(horizon_s=6.0, area_x_m=[36.0, 40.0], area_y_m=[26.0, 30.0], speed_norm=speed_norm)
    d["uav"][0].update(start_m=[37.0, 26.0], end_m=[38.0, 29.0])
    d["bs"]["beam"] = beam
    return scenario_from_dict(d)


def _brute_force(cost: np.ndarray, moves: np.ndarray, start: tuple, goal: tuple, n_moves: int) -> float:
    """Minimum over ALL feasible move sequences (inside the lattice, ending at goal) of the summed cost."""
    seqs = np.array(list(itertools.product(range(len(moves)), repeat=n_moves)))  # (N, n_moves)
    steps = moves[seqs]  # (N, n_moves, 2)
    cells = np.concatenate([np.broadcast_to(np.array(start), (len(seqs), 1, 2)),
                            np.array(start) + np.cumsum(steps, axis=1)], axis=1)  # (N, n_moves + 1, 2)
    inside = np.all((cells >= 0) & (cells < np.array(cost.shape)), axis=(1, 2))
    ends = np.all(cells[:, -1] == np.array(goal), axis=-1)
    ok = cells[inside & ends]
    assert len(ok) > 0
    totals = cost[ok[..., 0], ok[..., 1]].sum(axis=1)
    return float(totals.min())


@pytest.mark.parametrize(("speed_norm", "beam"), [("axis", "sensing"), ("euclidean", "sensing"), ("axis", "isac")])
def test_dp_equals_brute_force(speed_norm: str, beam: str) -> None:
    s = _tiny(speed_norm, beam)
    res = optimal_trajectory(s, spacing=1.0, n_fading=16, seed=0)
    moves = lattice_moves(s, 1.0)
    assert len(moves) == (9 if speed_norm == "axis" else 5)
    start = (int(np.argmin(np.abs(res.xs - 37.0))), int(np.argmin(np.abs(res.ys - 26.0))))
    goal = (int(np.argmin(np.abs(res.xs - 38.0))), int(np.argmin(np.abs(res.ys - 29.0))))
    best = _brute_force(res.cost_grid, moves, start, goal, s.n_slots)
    assert res.crb_time_avg * s.n_positions == pytest.approx(best, rel=1e-12)
    # the returned path is feasible and its cost is the optimum
    cells = np.stack([np.searchsorted(res.xs, res.path[:, 0]), np.searchsorted(res.ys, res.path[:, 1])], axis=-1)
    np.testing.assert_allclose(res.xs[cells[:, 0]], res.path[:, 0])
    np.testing.assert_allclose(res.ys[cells[:, 1]], res.path[:, 1])
    assert {tuple(m) for m in np.diff(cells, axis=0)} <= {tuple(m) for m in moves}
    assert float(res.cost_grid[cells[:, 0], cells[:, 1]].sum()) == pytest.approx(best, rel=1e-12)


def test_halving_the_spacing_barely_moves_the_optimum(paper) -> None:
    coarse = optimal_trajectory(paper, spacing=1.0)
    fine = optimal_trajectory(paper, spacing=0.5)
    assert fine.cost_grid.shape == (101, 101)
    assert fine.crb_time_avg <= coarse.crb_time_avg * (1 + 1e-12)  # the 1 m lattice paths are 0.5 m lattice paths
    assert abs(fine.crb_time_avg - coarse.crb_time_avg) / coarse.crb_time_avg < 1e-3


def test_path_is_feasible(paper, paper_oracle) -> None:
    p = paper_oracle.path
    assert p.shape == (paper.n_positions, 2)
    np.testing.assert_array_equal(p[0], paper.uavs[0].start_m[:2])
    np.testing.assert_array_equal(p[-1], paper.uavs[0].end_m[:2])
    step = np.abs(np.diff(p, axis=0))
    assert np.all(step <= paper.v_max_mps * paper.dt_s + 1e-12)
    assert np.all((p[:, 0] >= paper.area_x_m[0]) & (p[:, 0] <= paper.area_x_m[1]))
    assert np.all((p[:, 1] >= paper.area_y_m[0]) & (p[:, 1] <= paper.area_y_m[1]))
    eu = optimal_trajectory(with_overrides(paper, {"scenario.speed_norm": "euclidean"}), spacing=0.5, n_fading=16)
    assert np.all(np.linalg.norm(np.diff(eu.path, axis=0), axis=-1) <= paper.v_max_mps * paper.dt_s + 1e-12)


def test_env_reproduces_dp_and_beats_baselines(paper, paper_oracle) -> None:
    res = paper_oracle
    # the DP's value is the mean of the per-sample path averages; their spread gives its Monte-Carlo error
    per_sample = crb_samples(paper, res.path, n_fading=res.n_fading, seed=3).mean(axis=0)  # (S,)
    assert float(per_sample.mean()) == pytest.approx(res.crb_time_avg, rel=1e-12)
    se_dp = float(per_sample.std(ddof=1) / np.sqrt(len(per_sample)))

    env = parallel_env(paper, beamformer="exact")
    episodes = 30

    def fly(policy) -> tuple[np.ndarray, np.ndarray]:
        out = [rollout(env, {"uav_0": policy, "bs_0": FixedBeam(1.0)}, seed=100 + i) for i in range(episodes)]
        return np.array([r.crb_time_avg for r in out]), out[0].trajectory[:, 0, :2]

    oracle_crb, flown = fly(oracle_policy(res))
    np.testing.assert_allclose(flown, res.path, atol=1e-6)
    se_env = float(oracle_crb.std(ddof=1) / np.sqrt(episodes))
    diff = abs(float(oracle_crb.mean()) - res.crb_time_avg)
    assert diff <= 4.0 * np.hypot(se_dp, se_env)
    assert diff / res.crb_time_avg < 5e-3

    straight, _ = fly(StraightLine())
    hover, _ = fly(HoverAt((38.0, 30.0)))  # the best single point of the cost grid
    assert oracle_crb.mean() < hover.mean() < straight.mean()
    # paired (same seeds, same fading draws): the oracle wins in (nearly) every episode against the straight line
    assert np.mean(oracle_crb < straight) >= 0.9


def test_grid_matches_scene_slot(paper) -> None:
    for s in (paper, with_overrides(paper, {"bs.beam": "isac"}), with_overrides(paper, {"bs.beam": "mrt_cu"})):
        scene = Scene(s)
        n, seed = 24, 5
        scatter = rician_scatter(np.random.default_rng(seed), (n, 1, scene.n_bs))
        xs, ys = np.array([3.0, 25.0, 38.0, 47.5]), np.array([0.0, 12.0, 30.0])
        grid = expected_crb_grid(s, xs, ys, n_fading=n, seed=seed)
        bf = ExactBeamformer()
        for i, x in enumerate(xs):
            for j, y in enumerate(ys):
                pos = np.array([[x, y, s.uavs[0].altitude_m]])
                direct = np.mean([scene.slot(pos, scatter[k], bf).crb_mean for k in range(n)])
                assert grid[i, j] == pytest.approx(direct, rel=1e-9)


def test_errors(paper) -> None:
    with pytest.raises(ValueError, match="one UAV"):
        optimal_trajectory(load_scenario("two_uav"))
    with pytest.raises(ValueError, match="must divide"):
        optimal_trajectory(paper, spacing=0.3)
    with pytest.raises(ValueError, match="not on the lattice"):
        optimal_trajectory(with_overrides(paper, {"uav.0.end_m": [25.5, 50.0]}), n_fading=4)
    # euclidean with h = 1: only the 4 axis moves; Manhattan distance 65 > 60 moves
    far = with_overrides(paper, {"scenario.speed_norm": "euclidean", "uav.0.end_m": [45.0, 45.0]})
    with pytest.raises(ValueError, match="unreachable"):
        optimal_trajectory(far, n_fading=4)
    with pytest.raises(ValueError, match="n_fading"):
        expected_crb_grid(paper, [25.0], [25.0], n_fading=0)


def test_solve_dp_per_slot_cost_and_move_masks_equal_brute_force() -> None:
    rng = np.random.default_rng(7)
    moves = lattice_moves(_tiny(), 1.0)  # the 9 axis moves, "stay" first
    n_moves, shape = 4, (4, 5)
    cost = rng.uniform(1.0, 2.0, (n_moves + 1, *shape))
    cost[2, 1, 1] = cost[3, 2, 2] = np.inf  # forbidden cells at some slots
    allowed = rng.uniform(size=(n_moves, len(moves), *shape)) > 0.3
    start, goal = (0, 0), (2, 3)
    total, cells = solve_dp(cost, moves, start, goal, n_moves, allowed)
    best = np.inf
    for seq in itertools.product(range(len(moves)), repeat=n_moves):
        c, value, ok = np.array(start), cost[0][start], True
        for t, o in enumerate(seq):
            nxt = c + moves[o]
            if not (0 <= nxt[0] < shape[0] and 0 <= nxt[1] < shape[1]) or not allowed[t, o, c[0], c[1]]:
                ok = False
                break
            c = nxt
            value += cost[t + 1][tuple(c)]
        if ok and tuple(c) == goal:
            best = min(best, value)
    assert np.isfinite(best) and total == pytest.approx(best, rel=1e-12)
    assert tuple(cells[0]) == start and tuple(cells[-1]) == goal
    assert sum(cost[t][tuple(c)] for t, c in enumerate(cells)) == pytest.approx(total, rel=1e-12)
    steps = [tuple(m) for m in np.diff(cells, axis=0)]
    index = {tuple(m): i for i, m in enumerate(moves)}
    assert all(allowed[t, index[m], cells[t][0], cells[t][1]] for t, m in enumerate(steps))
    # a static cost is the per-slot cost repeated
    static = cost[0]
    assert solve_dp(static, moves, start, goal, n_moves)[0] == pytest.approx(
        solve_dp(np.broadcast_to(static, cost.shape), moves, start, goal, n_moves)[0], rel=0)
    with pytest.raises(ValueError, match="n_moves \\+ 1 = 5"):
        solve_dp(cost[:3], moves, start, goal, n_moves)
