"""The trajectory oracle: the optimal path of ONE UAV by dynamic programming over a position lattice.

The UAV visits N_u = n_slots + 1 positions q[1] = q_I, ..., q[N_u] = q_F (n_slots moves), exactly as the
environment does, and the time-averaged CRB (7a) averages all N_u of them. With the ``exact`` beamformer the slot's
CRB depends only on the UAV position and the slot's BS-CU fading, and the fading is i.i.d. over slots, so the
expected objective is the sum over visited positions of a per-position cost

    cost(q) = E_fading[CRB(q)]  (eq. (6), the beamformer's optimum of (12) inside),

which a dynamic program minimises exactly over all lattice paths. The expectation is a seeded Monte Carlo over
``n_fading`` samples of the Rician scatter G_2, the SAME samples at every lattice point (common random numbers), so
that the cost differences between points are not blurred by sampling noise.

Lattice: spacing h with V_max * dt / h = m an integer; the origin is q_I, so q_I is a lattice point, and q_F must
be one too. Moves per slot: for ``speed_norm = "axis"`` every (i, j) h with |i|, |j| <= m; for ``"euclidean"``
those with (i^2 + j^2) h^2 <= (V_max dt)^2. The lattice covers the flight area.

Vectorisation: :func:`expected_crb_grid` evaluates the whole lattice at once, (P positions) x (S samples), through
the same batched :meth:`~marl_isac.scene.Scene.slot` as the environment (positions broadcast against the fading
samples; chunked over positions to bound memory); the DP relaxes all cells per slot with shifted slices of an
inf-padded value array. A cell from which q_F cannot be reached in the remaining moves keeps value inf
(reachability pruning falls out of the recursion, whose final slot is inf everywhere but at q_F).

Scope: one UAV (K = 1), one target (T = 1) and one CU (C = 1), the case where the ``exact`` closed form applies;
other scenarios raise :class:`ValueError`. Every BS beam rule is supported: the BS beam never depends on the UAV
position, so it is formed once per fading sample (for the paper's ``"sensing"`` beam it does not depend on the
fading either); ``"param"`` uses the scenario's ``bs.beam_param``.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import numpy as np

from marl_isac.agents.scripted import FollowPath
from marl_isac.beamforming.exact import ExactBeamformer
from marl_isac.config import Scenario
from marl_isac.physics.channels import rician_scatter
from marl_isac.scene import Scene

__all__ = [
    "OracleResult", "crb_samples", "expected_crb_grid", "lattice_moves", "optimal_trajectory", "oracle_policy",
    "solve_dp",
]

#: Largest number of complex (position, sample, antenna) entries evaluated in one chunk of the cost grid.
_CHUNK_ENTRIES = 1 << 21
#: Relative tolerance when checking that a point lies on the lattice or that h divides V_max * dt.
_LATTICE_RTOL = 1e-9


@dataclass(frozen=True)
class OracleResult:
    """The DP optimum: the path (N_u, 2) in metres, its expected time-averaged CRB (rad^2), and the lattice data.

    ``cost_grid[i, j]`` is the expected per-slot CRB at (xs[i], ys[j]) at the UAV's altitude.
    """

    path: np.ndarray
    crb_time_avg: float
    cost_grid: np.ndarray
    xs: np.ndarray
    ys: np.ndarray
    spacing: float
    n_fading: int


def _check_scope(scenario: Scenario) -> None:
    """The oracle solves one UAV, one target and one CU (the ``exact`` closed form); raise otherwise."""
    if scenario.n_uavs != 1:
        raise ValueError(f"trajectory oracle: the scenario has {scenario.n_uavs} UAVs; it optimises one UAV (K = 1)")
    if scenario.n_targets != 1:
        raise ValueError(f"trajectory oracle: the scenario has {scenario.n_targets} targets; it needs exactly one")
    if scenario.n_cus != 1:
        raise ValueError(
            f"trajectory oracle: the scenario has {scenario.n_cus} CUs; the exact beamformer it uses needs exactly one"
        )


def _fading(scene: Scene, n_fading: int, seed: int) -> np.ndarray:
    """The common fading samples G_2^H, (S, C, M), drawn from ``np.random.default_rng(seed)``."""
    if n_fading < 1:
        raise ValueError(f"n_fading = {n_fading}: must be >= 1")
    return rician_scatter(np.random.default_rng(seed), (n_fading, len(scene.cu_pos), scene.n_bs))


def _positions(scenario: Scenario, xy: np.ndarray) -> np.ndarray:
    """Horizontal points (..., 2) -> flat 3-D UAV positions (P, 3) at the altitude of uav[0]."""
    xy = np.asarray(xy, dtype=float).reshape(-1, 2)
    return np.concatenate([xy, np.full((len(xy), 1), scenario.uavs[0].altitude_m)], axis=-1)


def _crb_batched(scenario: Scenario, xy: np.ndarray, n_fading: int, seed: int, average: bool) -> np.ndarray:
    """CRB (6) at points ``xy`` over the common samples: (P, n_fading), or its mean over samples (P,)."""
    _check_scope(scenario)
    scene = Scene(scenario)
    scatter = _fading(scene, n_fading, seed)  # (S, C, M)
    pos = _positions(scenario, xy)[:, None, None, :]  # (P, 1, K = 1, 3): broadcast against the S samples
    beamformer = ExactBeamformer()
    chunk = max(1, _CHUNK_ENTRIES // (n_fading * scene.n_uav))
    out = np.empty((len(pos),) if average else (len(pos), n_fading))
    for lo in range(0, len(pos), chunk):
        crb = scene.slot(pos[lo:lo + chunk], scatter, beamformer).crb_mean  # (P, S)
        out[lo:lo + chunk] = crb.mean(axis=1) if average else crb
    return out


def crb_samples(scenario: Scenario, xy: np.ndarray, n_fading: int = 64, seed: int = 0) -> np.ndarray:
    """Per-slot CRB (rad^2) at horizontal points ``xy`` (P, 2) for each common fading sample: (P, n_fading).

    The samples G_2 are drawn from ``np.random.default_rng(seed)`` (the same for every point); the UAV flies at
    the altitude of uav[0] and sends the ``exact`` optimum of (12); eq. (6) gives the CRB. Batched over points and
    samples (chunked over points to bound memory). Single-UAV, single-target, single-CU scenarios only
    (:class:`ValueError` otherwise).
    """
    return _crb_batched(scenario, xy, n_fading, seed, average=False)


def expected_crb_grid(
    scenario: Scenario, xs: np.ndarray, ys: np.ndarray, n_fading: int = 64, seed: int = 0
) -> np.ndarray:
    """Expected per-slot CRB (rad^2) at every (xs[i], ys[j]) at the altitude of uav[0]: (nx, ny).

    The expectation over the BS-CU fading is the mean over ``n_fading`` samples drawn from
    ``np.random.default_rng(seed)``, the same samples at every point (see :func:`crb_samples`); the AN beam is the
    ``exact`` optimum of (12). Only single-UAV, single-target, single-CU scenarios (:class:`ValueError` otherwise).
    """
    gx, gy = np.meshgrid(np.asarray(xs, dtype=float), np.asarray(ys, dtype=float), indexing="ij")
    xy = np.stack([gx.ravel(), gy.ravel()], axis=-1)
    return _crb_batched(scenario, xy, n_fading, seed, average=True).reshape(gx.shape)


def lattice_moves(scenario: Scenario, spacing: float) -> np.ndarray:
    """The allowed per-slot moves in lattice steps, (n_moves, 2) int, the "stay" move (0, 0) first.

    ``spacing`` must divide V_max * dt (m = V_max dt / h an integer >= 1); raises :class:`ValueError` otherwise.
    """
    reach = scenario.v_max_mps * scenario.dt_s
    if not (math.isfinite(spacing) and spacing > 0):
        raise ValueError(f"spacing = {spacing!r}: must be a positive number of metres")
    ratio = reach / spacing
    m = int(round(ratio))
    if m < 1 or abs(ratio - m) > _LATTICE_RTOL * max(1.0, ratio):
        raise ValueError(
            f"spacing = {spacing:g} m: must divide V_max * dt = {reach:g} m (e.g. {reach:g}, {reach / 2:g}, "
            f"{reach / 4:g} m) so that every move of the speed bound is a lattice move"
        )
    steps = range(-m, m + 1)
    moves = [(i, j) for i, j in itertools.product(steps, steps)
             if scenario.speed_norm == "axis" or i * i + j * j <= m * m]
    moves.sort(key=lambda ij: (ij != (0, 0), abs(ij[0]) + abs(ij[1])))
    return np.array(moves, dtype=int)


def _lattice_axis(lo: float, hi: float, origin: float, spacing: float) -> np.ndarray:
    """Lattice coordinates origin + k h inside [lo, hi]."""
    tol = _LATTICE_RTOL * max(1.0, abs(hi - lo) / spacing)
    k_lo = math.ceil((lo - origin) / spacing - tol)
    k_hi = math.floor((hi - origin) / spacing + tol)
    return np.clip(origin + spacing * np.arange(k_lo, k_hi + 1), lo, hi)


def _lattice_index(coords: np.ndarray, value: float, spacing: float, name: str) -> int:
    """Index of ``value`` in the lattice axis ``coords``; raises :class:`ValueError` when it is no lattice point."""
    k = (value - coords[0]) / spacing
    i = int(round(k))
    if abs(k - i) > _LATTICE_RTOL * max(1.0, abs(k)) or not 0 <= i < len(coords):
        raise ValueError(
            f"{name} = {value:g} is not on the lattice of spacing {spacing:g} m anchored at q_I: the distance "
            "q_F - q_I must be a multiple of the spacing"
        )
    return i


def _shift(value: np.ndarray, pad: int, di: int, dj: int) -> np.ndarray:
    """``out[i, j] = value[i + di, j + dj]`` with inf outside, from an array padded by ``pad`` cells of inf."""
    nx, ny = value.shape[0] - 2 * pad, value.shape[1] - 2 * pad
    return value[pad + di:pad + di + nx, pad + dj:pad + dj + ny]


def solve_dp(
    cost: np.ndarray, moves: np.ndarray, start: tuple[int, int], goal: tuple[int, int], n_moves: int
) -> tuple[float, np.ndarray]:
    """Minimise the sum of ``cost`` over the n_moves + 1 visited cells of a path from ``start`` to ``goal``.

    value[t][c] = cost[c] + min over moves of value[t + 1][c + move] (inf off the lattice), value[n_moves] = cost
    at ``goal``, inf elsewhere. Returns (total cost, path of cell indices (n_moves + 1, 2)); raises
    :class:`ValueError` when ``goal`` cannot be reached from ``start`` in ``n_moves`` moves.
    """
    cost = np.asarray(cost, dtype=float)
    pad = int(np.max(np.abs(moves)))
    value = np.full(cost.shape, np.inf)
    value[goal] = cost[goal]
    choice = np.empty((n_moves, *cost.shape), dtype=np.int16)
    padded = np.full((cost.shape[0] + 2 * pad, cost.shape[1] + 2 * pad), np.inf)
    for t in range(n_moves - 1, -1, -1):
        padded[pad:pad + cost.shape[0], pad:pad + cost.shape[1]] = value
        cand = np.stack([_shift(padded, pad, int(di), int(dj)) for di, dj in moves])
        best = np.argmin(cand, axis=0)
        choice[t] = best
        value = cost + np.take_along_axis(cand, best[None], axis=0)[0]
    total = float(value[start])
    if not math.isfinite(total):
        raise ValueError(f"q_F (cell {goal}) is unreachable from q_I (cell {start}) in {n_moves} lattice moves")
    cells = np.empty((n_moves + 1, 2), dtype=int)
    cells[0] = start
    for t in range(n_moves):
        cells[t + 1] = cells[t] + moves[choice[t][tuple(cells[t])]]
    return total, cells


def optimal_trajectory(scenario: Scenario, spacing: float = 1.0, n_fading: int = 64, seed: int = 0) -> OracleResult:
    """The path of uav[0] minimising the expected time-averaged CRB (7a) over the lattice of spacing ``spacing``.

    Expected per-slot CRB from :func:`expected_crb_grid` (``n_fading`` common fading samples of seed ``seed``,
    the ``exact`` beamformer), then :func:`solve_dp` over n_slots moves from q_I to q_F inside the flight area.
    ``crb_time_avg`` is the DP's value divided by N_u. Raises :class:`ValueError` for scenarios other than
    K = 1, T = 1, C = 1, for a spacing that does not divide V_max * dt, or when q_F is not on the lattice.
    """
    _check_scope(scenario)
    moves = lattice_moves(scenario, spacing)
    uav = scenario.uavs[0]
    xs = _lattice_axis(*scenario.area_x_m, float(uav.start_m[0]), spacing)
    ys = _lattice_axis(*scenario.area_y_m, float(uav.start_m[1]), spacing)
    start = (_lattice_index(xs, float(uav.start_m[0]), spacing, "q_I x"),
             _lattice_index(ys, float(uav.start_m[1]), spacing, "q_I y"))
    goal = (_lattice_index(xs, float(uav.end_m[0]), spacing, "q_F x"),
            _lattice_index(ys, float(uav.end_m[1]), spacing, "q_F y"))
    cost = expected_crb_grid(scenario, xs, ys, n_fading=n_fading, seed=seed)
    total, cells = solve_dp(cost, moves, start, goal, scenario.n_slots)
    path = np.stack([xs[cells[:, 0]], ys[cells[:, 1]]], axis=-1)
    path[0] = uav.start_m[:2]
    path[-1] = uav.end_m[:2]
    return OracleResult(path=path, crb_time_avg=total / scenario.n_positions, cost_grid=cost, xs=xs, ys=ys,
                        spacing=float(spacing), n_fading=int(n_fading))


def oracle_policy(result: OracleResult) -> FollowPath:
    """A UAV policy that flies the oracle's path (full AN power fraction; the beamformer sets the power)."""
    return FollowPath(result.path)
