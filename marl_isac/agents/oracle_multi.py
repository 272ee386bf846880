"""The trajectory oracle for several UAVs: best-response dynamic programming on the expected objective.

Problem: K <= 3 UAVs fly n_slots moves each from q_I,k to q_F,k on the lattice of :func:`~marl_isac.agents.oracle.
uav_lattice` (spacing h dividing V_max dt, anchored at each UAV's q_I), never closer than d_min =
``scenario.min_separation_m`` (horizontal distance, as the env's safety filter), minimising the expected
time-averaged objective (7a)

    J(q_1, ..., q_K) = (1 / N_u) sum_n E_fading[ f(q_1[n], ..., q_K[n]; G_2[n]) ],

where f is the scenario's ``[beamformer] objective`` ("mean" | "max" | "sum" over the targets' CRBs, eq. (6) for
one target and the FIM (21) otherwise) with the beams of the beamformer serving all UAVs jointly in that slot. The
fading is i.i.d. over slots, so the expectation of a slot depends only on the K positions of that slot; it is a
Monte Carlo mean over ``n_fading`` samples of the Rician scatter G_2 drawn from ``np.random.default_rng(seed)``,
the SAME samples at every slot and every placement (common random numbers, as the single-UAV oracle); with
``radio.reflection_phase = "random"`` and T >= 2 each sample carries the targets' scattering phases too, drawn as
the env draws them (from a stream of their own, so the fading samples do not change).

Method (Gauss-Seidel best response): UAV k's path is replaced by its optimum given the other UAVs' current paths,
for k = 0, ..., K-1 (a sweep), sweep after sweep until a sweep changes no path (a fixed point) or ``max_sweeps``.
With the others' positions o_j[n] fixed, UAV k's problem is a single-UAV shortest path with a **per-slot cost
grid**: the others move, so cost_n(c) = E[f(c, o[n])] depends on the slot n, and the DP
(:func:`~marl_isac.agents.oracle.solve_dp`) pays cost[n] at the n-th visited cell. Slots in which the others stand
at the same positions share one grid (a hovering partner costs one evaluation), and only cells UAV k can occupy at
slot n (reachable from q_I in n moves and able to reach q_F in the moves left) are evaluated (the others get inf).
Separation: a cell closer than d_min to another UAV's position in that slot costs inf (forbidden), and so does a
move whose straight segment passes closer than d_min to another UAV's segment in that slot (both fly straight
within a slot; the env's safety filter checks the same), so every path is separated at and between the slots.

Start: the straight lines, each UAV's lattice path closest (least squares) to its straight line from q_I to q_F,
built in UAV order with the separation from the UAVs before it (a ValueError if none exists). Monotonicity: a new
path is accepted only if it lowers J as evaluated by :func:`evaluate_paths` (one fixed batch, deterministic), so the
objective after each sweep, ``history``, never increases; the old path is always feasible for the DP (the others
kept their separation from it), so with a deterministic beamformer (``exact``) the DP's value is at most the old one
and the acceptance test only settles ties.

Restricted best response (``window_m``): each response searches only the cells within ``window_m`` (per axis) of
the UAV's current path at each slot, a local search for a smaller budget; everything above holds (monotone,
separated, an upper bound), but a fixed point is only optimal within that window.

What it is: a **coordinate-wise optimum** (no single UAV can improve by changing its own path alone), not the joint
optimum over all K paths; the joint optimum's objective is <= the best response's, so the best response is an
**upper bound on the true optimum's CRB** on the lattice (a learner may in principle beat it, never the joint
optimum, which :func:`joint_dp` computes exactly for K = 2 on small lattices). The accepted path of a best response
is evaluated in one fixed batch (``evaluate_paths``), and the time average uses all N_u positions, as the env's
``crb_time_avg``. For K = 1 it is the single-UAV optimum of :func:`~marl_isac.agents.oracle.optimal_trajectory`
(one best response from any start).

Beamformer: ``exact`` (closed form, K UAVs sharing one CU) where it applies (T = 1, C = 1), else ``crb_fast``
(K, T, C general; a local method: the grid values are its answers), or any registered name / instance. Cost: one
best response evaluates up to N_u x (reachable cells) x n_fading slots, memoised per configuration of the other
UAVs across sweeps; two_uav (1 m lattice, 64 samples, exact) takes ~6.5 s of CPU (benchmarks/oracle.py,
docs/oracle.md).
``crb_fast`` costs ~10 ms per slot, so T >= 2 needs few samples or a small area. A stateful beamformer (``sdr``) is
reseeded before every evaluation.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from marl_isac.agents.oracle import Lattice, _fading, _phases, reachable_cells, slot_objective, solve_dp, uav_lattice
from marl_isac.agents.scripted import FollowPath
from marl_isac.beamforming.base import Beamformer
from marl_isac.beamforming.exact import ExactBeamformer
from marl_isac.beamforming.registry import make_beamformer
from marl_isac.config import Scenario
from marl_isac.scene import Scene

__all__ = [
    "MAX_UAVS", "CostGrid", "MultiOracleResult", "best_response_oracle", "cost_grid", "default_beamformer",
    "evaluate_paths", "joint_dp", "oracle_team_policy",
]

#: The largest K the best-response oracle accepts.
MAX_UAVS = 3
#: Relative improvement of J below which a best response counts as a tie (the old path is kept).
_IMPROVE_RTOL = 1e-12
#: Halvings of the ``exact`` beamformer's bisection on log lam (K >= 2): its bracket is ~55 wide, so 64 halvings
#: leave 3e-18, below double precision; the env's 80 give the same beams (benchmarks/oracle.py checks the grids
#: agree; their cost is within its noise, docs/oracle.md).
_BISECTION_STEPS = 64
#: Slack (m) in favour of "separated" when comparing a distance with d_min (rounding only).
_SEP_SLACK_M = 1e-9


@dataclass(frozen=True)
class MultiOracleResult:
    """The best-response fixed point (module docstring).

    paths (K, N_u, 2): each UAV's positions in m (paths[k, 0] = q_I, paths[k, -1] = q_F); expected_objective: J of
    the paths (time-averaged objective, rad^2, from :func:`evaluate_paths`); history: J of the start and after each
    sweep (non-increasing); converged: the last sweep changed no path (a fixed point); sweeps: sweeps run;
    updates: accepted best responses; beamformer, objective, spacing (m), n_fading, seed, window_m (m, None: the
    unrestricted best response): how it was computed.
    """

    paths: np.ndarray
    expected_objective: float
    history: list[float]
    converged: bool
    sweeps: int
    updates: int
    beamformer: str
    objective: str
    spacing: float
    n_fading: int
    seed: int
    window_m: float | None = None


@dataclass(frozen=True)
class CostGrid:
    """A UAV's expected slot objective (rad^2) on its lattice: values (nx, ny), or (N, nx, ny) per slot when the
    others' positions were given per slot; inf where the cell is closer than d_min to another UAV. xs (nx,), ys
    (ny,) the lattice axes in m."""

    values: np.ndarray
    xs: np.ndarray
    ys: np.ndarray

    def best_point(self, slot: int | None = None) -> np.ndarray:
        """The lattice point (2,) in m of the lowest cost (of slot ``slot`` for a per-slot grid)."""
        v = self.values if self.values.ndim == 2 else self.values[0 if slot is None else slot]
        i, j = np.unravel_index(int(np.argmin(v)), v.shape)
        return np.array([self.xs[i], self.ys[j]])


@dataclass
class _Problem:
    """What every evaluation needs: the scene, the common fading samples, the beamformer and the UAVs' lattices."""

    scenario: Scenario
    scene: Scene
    scatter: np.ndarray
    beamformer: Beamformer
    objective: str
    lattices: list[Lattice]
    seed: int
    #: the targets' scattering phases (S, T) paired with the fading samples (None: the scenario draws none)
    phase: np.ndarray | None
    #: the UAVs' altitudes (K,) in m
    altitude: np.ndarray
    #: memoised cost maps: (uav, others' positions as bytes) -> (nx, ny) expected objective, NaN = not evaluated
    cache: dict[tuple[int, bytes], np.ndarray] = field(init=False, default_factory=dict)

    def positions(self, xy: np.ndarray) -> np.ndarray:
        """Joint horizontal positions (..., K, 2) in m -> (..., K, 3) at the UAVs' altitudes."""
        return np.concatenate([xy, np.broadcast_to(self.altitude[:, None], (*xy.shape[:-1], 1))], axis=-1)

    def placements(self, k: int, xy: np.ndarray, others: np.ndarray) -> np.ndarray:
        """Joint positions (P, K, 3): UAV k at the points ``xy`` (P, 2), the others at ``others`` (K-1, 2)."""
        return self.positions(np.insert(np.broadcast_to(others, (len(xy), *others.shape)), [k], xy[:, None], axis=1))

    def evaluate(self, pos: np.ndarray) -> np.ndarray:
        """Expected slot objective (P,) at joint positions (P, K, 3) (a stateful beamformer, e.g. ``sdr``, is
        reseeded first, so that an evaluation depends only on its input)."""
        if self.beamformer.stateful:
            self.beamformer.reset(self.seed)
        return slot_objective(self.scene, self.beamformer, pos, self.scatter, self.objective, phase=self.phase)


def default_beamformer(scenario: Scenario) -> str:
    """``"exact"`` where its closed form applies (one target, one CU), else ``"crb_fast"``."""
    return "exact" if scenario.n_targets == 1 and scenario.n_cus == 1 else "crb_fast"


def _problem(scenario: Scenario, spacing: float | None, n_fading: int, seed: int,
             beamformer: str | Beamformer | None) -> _Problem:
    """Validate the inputs and build the shared evaluation state (no lattices for ``spacing`` None)."""
    if scenario.n_uavs > MAX_UAVS:
        raise ValueError(f"best-response oracle: the scenario has {scenario.n_uavs} UAVs; it solves 1 to {MAX_UAVS}")
    bf = default_beamformer(scenario) if beamformer is None else beamformer
    if bf == "exact":
        bf = ExactBeamformer(bisection_steps=_BISECTION_STEPS)
    if isinstance(bf, str):
        bf = make_beamformer(bf, n_randomizations=scenario.beamformer.n_randomizations, seed=seed,
                             objective=scenario.beamformer.objective, warm_start=scenario.beamformer.warm_start,
                             warm_starts=scenario.beamformer.warm_starts)
    for what, have, most in (("targets", scenario.n_targets, bf.max_targets), ("CUs", scenario.n_cus, bf.max_cus)):
        if most is not None and have > most:
            raise ValueError(f"beamformer = {bf.name!r} solves at most {most} {what}; the scenario has {have}")
    scene = Scene(scenario)
    lattices = [] if spacing is None else [uav_lattice(scenario, spacing, k) for k in range(scenario.n_uavs)]
    return _Problem(scenario, scene, _fading(scene, n_fading, seed), bf, scenario.beamformer.objective, lattices,
                    seed, _phases(scene, n_fading, seed), np.array([u.altitude_m for u in scenario.uavs], dtype=float))


# ---------------------------------------------------------------------------------------------- separation
def _separated(points: np.ndarray, others: np.ndarray, d_min: float) -> np.ndarray:
    """True where a point (..., 2) is at least d_min (horizontally) from every other UAV position (J, 2)."""
    if d_min <= 0 or len(others) == 0:
        return np.ones(points.shape[:-1], dtype=bool)
    gap = np.linalg.norm(points[..., None, :] - others, axis=-1)  # (..., J)
    return np.all(gap >= d_min - _SEP_SLACK_M, axis=-1)


def _moves_separated(lat: Lattice, others: np.ndarray, d_min: float) -> np.ndarray | None:
    """allowed (n_moves, n_options, nx, ny): the move from cell c at slot t stays d_min from every other UAV over
    the whole slot (straight segments c -> c + move and o[t] -> o[t + 1]); others (N_u, J, 2). None if no UAV."""
    if d_min <= 0 or others.shape[1] == 0:
        return None
    pts = lat.grid
    step = lat.moves * lat.spacing  # (O, 2)
    n_t = len(others) - 1
    allowed = np.ones((n_t, len(step), *pts.shape[:2]), dtype=bool)
    for t in range(n_t):
        for o0, o1 in zip(others[t], others[t + 1], strict=True):
            # relative position at the start of the slot (nx, ny, 2) and relative displacement over it (O, 2)
            allowed[t] &= _segments_clear((pts - o0)[None], (step - (o1 - o0))[:, None, None], d_min)
    return allowed


def _segments_clear(rel: np.ndarray, d: np.ndarray, d_min: float) -> np.ndarray:
    """True where two UAVs flying straight over a slot stay d_min apart: ``rel`` (..., 2) their relative position
    at the start of the slot, ``d`` (..., 2) the relative displacement over it (broadcast against each other)."""
    dd = np.sum(d * d, axis=-1)
    s = -np.einsum("...i,...i->...", rel, d) / np.where(dd > 0, dd, 1.0)
    s = np.clip(np.where(dd > 0, s, 0.0), 0.0, 1.0)
    return np.linalg.norm(rel + s[..., None] * d, axis=-1) >= d_min - _SEP_SLACK_M


# ---------------------------------------------------------------------------------------------- cost grids
def _slot_costs(prob: _Problem, k: int, others: np.ndarray, needed: np.ndarray) -> np.ndarray:
    """UAV k's per-slot cost grid (N, nx, ny): the expected slot objective where ``needed`` (N, nx, ny) and the
    cell is separated from the others' positions ``others`` (N, K-1, 2) in that slot, inf elsewhere.

    Slots with the same others' positions share one cost map, memoised in ``prob.cache`` across calls (a later
    sweep re-evaluates only the cells and configurations it has not seen), so each (configuration, cell) is
    evaluated once per run."""
    pts = prob.lattices[k].grid
    d_min = prob.scenario.min_separation_m
    cost = np.full(needed.shape, np.inf)
    groups: dict[bytes, list[int]] = {}
    for t in range(len(others)):
        groups.setdefault(np.round(others[t], 9).tobytes(), []).append(t)
    todo = []  # (cache entry, its cells to evaluate, their placements), evaluated together in one batch
    separated = {key: _separated(pts, others[slots[0]], d_min) for key, slots in groups.items()}
    for key, slots in groups.items():
        ok = separated[key]
        known = prob.cache.setdefault((k, key), np.full(ok.shape, np.nan))
        idx = np.flatnonzero(np.any(needed[slots], axis=0) & ok & np.isnan(known))
        if idx.size:
            todo.append((known, idx, prob.placements(k, pts.reshape(-1, 2)[idx], others[slots[0]])))
    if todo:
        values = prob.evaluate(np.concatenate([pl for _, _, pl in todo]))
        for (known, idx, _), part in zip(todo, np.split(values, np.cumsum([len(i) for _, i, _ in todo])[:-1]),
                                         strict=True):
            known.reshape(-1)[idx] = part
    for key, slots in groups.items():
        ok, known = separated[key], prob.cache[(k, key)]
        for t in slots:
            use = needed[t] & ok
            cost[t][use] = known[use]
    return cost


def cost_grid(
    scenario: Scenario,
    uav: int,
    others_xy: np.ndarray,
    *,
    spacing: float = 1.0,
    n_fading: int = 64,
    seed: int = 0,
    beamformer: str | Beamformer | None = None,
    cells: np.ndarray | None = None,
) -> CostGrid:
    """UAV ``uav``'s expected slot objective (rad^2) at every point of its lattice, the other UAVs standing still.

    others_xy: the other K-1 UAVs' horizontal positions in m, in UAV order without ``uav``: (K-1, 2), or (N, K-1, 2)
    for N slots (one grid per slot; slots with equal positions share one evaluation). Cells closer than
    ``min_separation_m`` to another UAV are inf. Same Monte Carlo (``n_fading`` common samples of ``seed``),
    beamformer and objective as :func:`best_response_oracle`; the static map behind "hover at the best point".
    cells: optional bool (nx, ny), or (N, nx, ny) per slot, the only cells evaluated (one batched beamformer call
    per grid); the others are inf, so a grid restricted to the points a UAV can reach costs only those points.
    """
    prob = _problem(scenario, spacing, n_fading, seed, beamformer)
    if not 0 <= uav < scenario.n_uavs:
        raise ValueError(f"uav = {uav}: must be in [0, {scenario.n_uavs - 1}]")
    others = np.asarray(others_xy, dtype=float)
    per_slot = others.ndim == 3
    others = others if per_slot else others[None]
    if others.shape[1:] != (scenario.n_uavs - 1, 2):
        raise ValueError(f"others_xy has shape {np.shape(others_xy)}: must be ({scenario.n_uavs - 1}, 2) or "
                         f"(N, {scenario.n_uavs - 1}, 2), the other UAVs' positions in m")
    lat = prob.lattices[uav]
    shape = (len(others), len(lat.xs), len(lat.ys))
    mask = np.ones(shape, dtype=bool) if cells is None else np.asarray(cells)
    if mask.dtype != bool or mask.shape not in (shape[1:], shape):
        raise ValueError(f"cells has shape {mask.shape} and dtype {mask.dtype}: must be bool {shape[1:]} or "
                         f"{shape}, the lattice cells to evaluate")
    values = _slot_costs(prob, uav, others, np.broadcast_to(mask, shape))
    return CostGrid(values if per_slot else values[0], lat.xs, lat.ys)


def evaluate_paths(
    scenario: Scenario,
    paths: np.ndarray,
    *,
    n_fading: int = 64,
    seed: int = 0,
    beamformer: str | Beamformer | None = None,
) -> float:
    """J of the paths (K, N_u, 2) in m: the time-averaged expected slot objective (rad^2), one batched evaluation
    of the N_u slots over the common fading samples (deterministic for a given input)."""
    paths = np.asarray(paths, dtype=float)
    if paths.shape != (scenario.n_uavs, scenario.n_positions, 2):
        raise ValueError(f"paths has shape {paths.shape}: must be (K, N_u, 2) = "
                         f"({scenario.n_uavs}, {scenario.n_positions}, 2) positions in m")
    return _evaluate_paths(_problem(scenario, None, n_fading, seed, beamformer), paths)


def _evaluate_paths(prob: _Problem, paths: np.ndarray) -> float:
    return float(np.mean(prob.evaluate(prob.positions(np.swapaxes(paths, 0, 1)))))


# ---------------------------------------------------------------------------------------------- best response
def _straight_lines(prob: _Problem) -> list[np.ndarray]:
    """Each UAV's lattice path (N_u, 2 cells) closest in least squares to its straight line q_I -> q_F, built in UAV
    order, separated from the UAVs before it."""
    s = prob.scenario
    n = s.n_slots
    frac = np.arange(n + 1)[:, None] / n
    cells: list[np.ndarray] = []
    for k, lat in enumerate(prob.lattices):
        q_i, q_f = np.asarray(s.uavs[k].start_m[:2]), np.asarray(s.uavs[k].end_m[:2])
        line = q_i + frac * (q_f - q_i)  # (N_u, 2)
        pts = lat.grid
        cost = np.sum((pts[None] - line[:, None, None, :]) ** 2, axis=-1)  # (N_u, nx, ny)
        others = (np.stack([prob.lattices[j].points(cells[j]) for j in range(k)], axis=1) if k
                  else np.zeros((n + 1, 0, 2)))
        for t in range(n + 1):
            cost[t][~_separated(pts, others[t], s.min_separation_m)] = np.inf
        try:
            _, path = solve_dp(cost, lat.moves, lat.start, lat.goal, n,
                               _moves_separated(lat, others, s.min_separation_m))
        except ValueError:
            raise ValueError(f"best-response oracle: no lattice path of uav[{k}] near its straight line keeps "
                             f"min_separation_m = {s.min_separation_m:g} m from uav[0..{k - 1}]") from None
        cells.append(path)
    return cells


def _paths_xy(prob: _Problem, cells: list[np.ndarray]) -> np.ndarray:
    """(K, N_u, 2) positions in m of the cell paths, with q_I and q_F exact."""
    paths = np.stack([lat.points(c) for lat, c in zip(prob.lattices, cells, strict=True)])
    for k, u in enumerate(prob.scenario.uavs):
        paths[k, 0], paths[k, -1] = u.start_m[:2], u.end_m[:2]
    return paths


def _best_response(prob: _Problem, k: int, paths: np.ndarray, needed: np.ndarray) -> np.ndarray:
    """UAV k's optimal cell path (N_u, 2) given the others' paths (from ``paths`` (K, N_u, 2))."""
    lat = prob.lattices[k]
    others = np.delete(paths, k, axis=0).swapaxes(0, 1)  # (N_u, K-1, 2)
    cost = _slot_costs(prob, k, others, needed)
    _, cells = solve_dp(cost, lat.moves, lat.start, lat.goal, prob.scenario.n_slots,
                        _moves_separated(lat, others, prob.scenario.min_separation_m))
    return cells


def _tube(shape: tuple[int, int], path: np.ndarray, width: int) -> np.ndarray:
    """(N_u, nx, ny) bool: the cells within ``width`` lattice steps (per axis) of the cell path (N_u, 2) at each
    slot."""
    i, j = np.arange(shape[0]), np.arange(shape[1])
    near_i = np.abs(i[None, :] - path[:, :1]) <= width  # (N_u, nx)
    near_j = np.abs(j[None, :] - path[:, 1:]) <= width  # (N_u, ny)
    return near_i[:, :, None] & near_j[:, None, :]


def best_response_oracle(
    scenario: Scenario,
    *,
    spacing: float = 1.0,
    n_fading: int = 64,
    seed: int = 0,
    max_sweeps: int = 10,
    beamformer: str | Beamformer | None = None,
    window_m: float | None = None,
) -> MultiOracleResult:
    """Best-response DP for K <= 3 UAVs (module docstring): sweeps of per-UAV optimal paths to a fixed point.

    spacing: lattice spacing in m (must divide V_max dt); n_fading: common fading samples of the Monte Carlo;
    seed: their seed; max_sweeps: at most this many sweeps (>= 1); beamformer: a registered name or instance
    (default :func:`default_beamformer`). window_m: None (default) for the best response over every reachable
    cell; else a **restricted** best response, a local search: UAV k's new path stays within ``window_m`` (per
    axis, m) of its current path at every slot, so a response costs ~(2 window_m / spacing + 1)^2 cells per slot
    instead of all reachable ones. Still monotone, feasible and an upper bound on the optimum's objective, but its
    fixed point is only a local optimum within the window (a smaller budget, e.g. a smoke run; for K = 1 it is
    not the single-UAV optimum unless the window holds every reachable cell). Raises :class:`ValueError` for
    K > 3, a bad spacing or window, q_F off the lattice, or a start without separated straight lines.
    """
    if max_sweeps < 1:
        raise ValueError(f"max_sweeps = {max_sweeps}: must be >= 1")
    if window_m is not None and not (math.isfinite(window_m) and window_m >= spacing):
        raise ValueError(f"window_m = {window_m!r}: must be a number of metres >= spacing = {spacing:g} (or None)")
    prob = _problem(scenario, spacing, n_fading, seed, beamformer)
    n = scenario.n_slots
    needed = [reachable_cells(lat, n) for lat in prob.lattices]
    width = None if window_m is None else int(math.floor(window_m / spacing + 1e-9))
    cells = _straight_lines(prob)
    paths = _paths_xy(prob, cells)
    value = _evaluate_paths(prob, paths)
    history = [value]
    converged, sweeps, updates = False, 0, 0
    while sweeps < max_sweeps and not converged:
        sweeps += 1
        changed = False
        for k in range(scenario.n_uavs):
            where = needed[k] if width is None else needed[k] & _tube(needed[k].shape[1:], cells[k], width)
            new = _best_response(prob, k, paths, where)
            if np.array_equal(new, cells[k]):
                continue
            trial = list(cells)
            trial[k] = new
            trial_paths = _paths_xy(prob, trial)
            trial_value = _evaluate_paths(prob, trial_paths)
            if trial_value < value * (1.0 - _IMPROVE_RTOL):
                cells, paths, value = trial, trial_paths, trial_value
                changed = True
                updates += 1
        history.append(value)
        converged = not changed
    return MultiOracleResult(paths=paths, expected_objective=value, history=history, converged=converged,
                             sweeps=sweeps, updates=updates, beamformer=prob.beamformer.name,
                             objective=prob.objective, spacing=float(spacing), n_fading=int(n_fading),
                             seed=int(seed), window_m=None if window_m is None else float(window_m))


def oracle_team_policy(result: MultiOracleResult) -> dict[str, FollowPath]:
    """Each UAV's policy flying its best-response path: ``{"uav_k": FollowPath(paths[k])}`` (full AN power
    fraction; add ``"bs_0"``, e.g. ``FixedBeam(scenario.bs.beam_param)``, for an env rollout)."""
    return {f"uav_{k}": FollowPath(p) for k, p in enumerate(result.paths)}


# ---------------------------------------------------------------------------------------------- joint DP
def joint_dp(
    scenario: Scenario,
    *,
    spacing: float = 1.0,
    n_fading: int = 64,
    seed: int = 0,
    beamformer: str | Beamformer | None = None,
) -> tuple[float, np.ndarray]:
    """The exact joint optimum for K = 2 by DP over PAIRS of cells (the reference for the best response).

    State: (cell of UAV 0, cell of UAV 1) at a slot; stage cost: the expected slot objective of the pair (the same
    Monte Carlo as :func:`best_response_oracle`), inf for pairs closer than d_min; a joint move is any pair of
    lattice moves whose segments stay d_min apart over the slot. Minimises J over all pairs of lattice paths, so
    J(joint) <= J(best response) <= J(start). Cost: (nx ny)^2 placements x n_fading slots and (nx ny)^2 x O^2 per
    move: only for small lattices (e.g. 5 x 5 cells). Returns (J in rad^2, paths (2, N_u, 2) in m).
    """
    if scenario.n_uavs != 2:
        raise ValueError(f"joint_dp: the scenario has {scenario.n_uavs} UAVs; it solves exactly two")
    prob = _problem(scenario, spacing, n_fading, seed, beamformer)
    lat0, lat1 = prob.lattices
    p0, p1 = lat0.grid.reshape(-1, 2), lat1.grid.reshape(-1, 2)  # (A, 2), (B, 2)
    a, b = len(p0), len(p1)
    d_min = scenario.min_separation_m
    xy = np.stack(np.broadcast_arrays(p0[:, None], p1[None]), axis=2)  # (A, B, 2 UAVs, 2)
    sep = np.linalg.norm(p0[:, None] - p1[None], axis=-1) >= d_min - _SEP_SLACK_M  # (A, B)
    cost = np.full((a, b), np.inf)
    cost[sep] = prob.evaluate(prob.positions(xy[sep]))
    ny0, ny1 = len(lat0.ys), len(lat1.ys)

    def successors(lat: Lattice) -> np.ndarray:
        """(A, O) index of the cell after each move, -1 off the lattice."""
        shape = (len(lat.xs), len(lat.ys))
        ij = np.stack(np.unravel_index(np.arange(shape[0] * shape[1]), shape), axis=-1)[:, None, :] + lat.moves[None]
        inside = np.all((ij >= 0) & (ij < shape), axis=-1)
        return np.where(inside, ij[..., 0] * shape[1] + ij[..., 1], -1)

    nxt0, nxt1 = successors(lat0), successors(lat1)  # (A, O)
    n_o = len(lat0.moves)
    # joint move (o0, o1) from pair (i, j): both inside, and the relative segment stays d_min from the origin
    ok = (nxt0[:, None, :, None] >= 0) & (nxt1[None, :, None, :] >= 0)  # (A, B, O, O)
    if d_min > 0:
        d = (lat0.moves[:, None] - lat1.moves[None]) * spacing  # (O, O, 2)
        ok &= _segments_clear((p0[:, None] - p1[None])[:, :, None, None], d, d_min)
    n = scenario.n_slots
    start = (lat0.start[0] * ny0 + lat0.start[1], lat1.start[0] * ny1 + lat1.start[1])
    goal = (lat0.goal[0] * ny0 + lat0.goal[1], lat1.goal[0] * ny1 + lat1.goal[1])
    value = np.full((a, b), np.inf)
    value[goal] = cost[goal]
    choice = np.empty((n, a, b), dtype=np.int64)
    i0 = np.maximum(nxt0, 0)[:, None, :, None]
    i1 = np.maximum(nxt1, 0)[None, :, None, :]
    for t in range(n - 1, -1, -1):
        cand = np.where(ok, value[i0, i1], np.inf).reshape(a, b, n_o * n_o)
        best = np.argmin(cand, axis=-1)
        choice[t] = best
        value = cost + np.take_along_axis(cand, best[..., None], axis=-1)[..., 0]
    total = float(value[start])
    if not math.isfinite(total):
        raise ValueError("joint_dp: no pair of separated lattice paths reaches q_F")
    pair = np.empty((n + 1, 2), dtype=int)
    pair[0] = start
    for t in range(n):
        o0, o1 = divmod(int(choice[t][tuple(pair[t])]), n_o)
        pair[t + 1] = nxt0[pair[t, 0], o0], nxt1[pair[t, 1], o1]
    paths = np.stack([p0[pair[:, 0]], p1[pair[:, 1]]])
    return total / scenario.n_positions, paths
