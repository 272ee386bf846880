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
:func:`slot_objective`, i.e. the same batched :meth:`~marl_isac.scene.Scene.slot` as the environment (positions
broadcast against the fading samples; chunked over positions, :data:`CHUNK_ENTRIES`, to bound memory and stay in
cache); the DP relaxes all cells per slot with shifted slices of an inf-padded value array. A cell from which q_F
cannot be reached in the remaining moves keeps value inf (reachability pruning falls out of the recursion, whose
final slot is inf everywhere but at q_F). :func:`solve_dp` also takes a per-slot cost grid and per-move masks, which
the best-response oracle for several UAVs (:mod:`marl_isac.agents.oracle_multi`) uses.

Scope of :func:`optimal_trajectory`: one UAV (K = 1), one target (T = 1) and one CU (C = 1), the case where the
``exact`` closed form applies; other scenarios raise :class:`ValueError` (see :mod:`marl_isac.agents.oracle_multi`
for K <= 3 UAVs and T, C >= 1). Every BS beam rule is supported: the BS beam never depends on the UAV
position, so it is formed once per fading sample (for the paper's ``"sensing"`` beam it does not depend on the
fading either); ``"param"`` uses the scenario's ``bs.beam_param``.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import numpy as np

from marl_isac.agents.scripted import FollowPath
from marl_isac.beamforming.base import Beamformer, aggregate, takes_warm_start
from marl_isac.beamforming.exact import ExactBeamformer
from marl_isac.config import Scenario
from marl_isac.physics.channels import rician_scatter
from marl_isac.scene import Scene

__all__ = [
    "Lattice", "OracleResult", "crb_samples", "expected_crb_grid", "lattice_moves", "optimal_trajectory",
    "oracle_policy", "reachable_cells", "slot_objective", "solve_dp", "uav_lattice",
]

#: Largest number of complex (position, sample, antenna) entries evaluated in one chunk of the cost grid (x K UAVs
#: in the per-UAV arrays): 2^16 (128 positions x 64 samples x 8 antennas, 1 MiB per complex array for K = 1) keeps a
#: chunk's temporaries in cache; benchmarks/oracle.py measured 2^21 (the previous value) ~1.3x slower on the paper
#: scenario and ~1.15x slower for two UAVs.
CHUNK_ENTRIES = 1 << 16
#: a warm-starting beamformer's oracle evaluations (:func:`placement_chains`): placements whose UAVs moved at most
#: this far (m, per axis) from the one before form a chain
WARM_LINK_M = 1.5
#: Fading samples of the expected CRB at most (resource bound, docs/limits.md): ``marl-isac oracle --n-fading`` and a
#: study file's ``oracle.n_fading``.
MAX_FADING_SAMPLES = 4096
#: The lattice (cells x positions per episode) at most this many entries (resource bound, docs/limits.md): each
#: float array of the DP is 8 bytes an entry (~31 MiB at the bound).
MAX_ORACLE_LATTICE = 4_000_000
#: Relative tolerance when checking that a point lies on the lattice or that h divides V_max * dt.
_LATTICE_RTOL = 1e-9


@dataclass(frozen=True)
class OracleResult:
    """The DP optimum: the path (N_u, 2) in metres, its expected time-averaged CRB (rad^2), and the lattice data.

    ``cost_grid[i, j]`` is the expected per-slot CRB at (xs[i], ys[j]) at the UAV's altitude, inf at the cells no
    feasible path visits (not evaluated; :func:`expected_crb_grid` gives the whole map).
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
    if isinstance(n_fading, bool) or not isinstance(n_fading, (int, np.integer)) or not (
            1 <= n_fading <= MAX_FADING_SAMPLES):
        raise ValueError(f"n_fading = {n_fading!r}: must be an integer in [1, {MAX_FADING_SAMPLES}] (resource bound)")
    return rician_scatter(np.random.default_rng(seed), (n_fading, len(scene.cu_pos), scene.n_bs))


def _phases(scene: Scene, n_fading: int, seed: int) -> np.ndarray | None:
    """The targets' scattering phases psi (S, T) rad paired with the fading samples, for ``radio.reflection_phase =
    "random"`` with T >= 2 (drawn like the env's, i.i.d. U[0, 2 pi), from a stream of their own,
    ``np.random.default_rng([seed, 1])``, so the fading samples stay the same); None when the scenario needs none."""
    drawn = scene.draw_phase_slots([np.random.default_rng([seed, 1])], n_fading)
    return None if drawn is None else drawn[0]


def slot_objective(
    scene: Scene,
    beamformer: Beamformer,
    positions: np.ndarray,
    scatter: np.ndarray,
    objective: str = "mean",
    average: bool = True,
    phase: np.ndarray | None = None,
) -> np.ndarray:
    """The slot's CRB objective (rad^2) at P joint placements of the K UAVs for each of S common fading samples.

    positions (P, K, 3) in m; scatter (S, C, M) fading samples G_2^H; ``objective`` "mean" | "max" | "sum" over the
    targets' CRBs (eq. (6) for one target, the FIM (21) otherwise); ``phase`` (S, T) rad the targets' scattering
    phases paired with the samples (``radio.reflection_phase = "random"``, from :func:`_phases`; None: none drawn).
    Each (placement, sample) pair is one slot of the batched :meth:`~marl_isac.scene.Scene.slot` (the env's path)
    with ``beamformer`` serving all UAVs (an agent-powered one at full power P_um). Returns (P, S), or the mean over
    the samples (P,) when ``average``.

    Chunked over placements (at most :data:`CHUNK_ENTRIES` complex (placement, sample, antenna) entries per call,
    times K in the per-UAV arrays). The ``exact`` beamformer broadcasts the placements (P, 1, K, 3) against the
    samples (S, C, M), so the position-only parts (steering vectors, null-space projections, the span basis) are
    computed once per placement; other beamformers get the fully expanded batch (P S, ...).
    """
    positions = np.asarray(positions, dtype=float)
    n_pos, k = positions.shape[:2]
    n_s = len(scatter)
    power = np.broadcast_to(scene.p_max, (n_s, k)) if beamformer.agent_power else None
    if takes_warm_start(beamformer) and n_pos > 1:
        value = _chained_objective(scene, beamformer, positions, scatter, objective, power, phase)
        return value.mean(axis=1) if average else value
    broadcast = isinstance(beamformer, ExactBeamformer)
    chunk = max(1, CHUNK_ENTRIES // (n_s * scene.n_uav))
    out = np.empty((n_pos,) if average else (n_pos, n_s))
    for lo in range(0, n_pos, chunk):
        x = positions[lo:lo + chunk]
        n = len(x)
        if broadcast:
            crb = scene.slot(x[:, None], scatter, beamformer, power, phase=phase).crb  # (n, S, T)
        else:
            flat = np.broadcast_to(x[:, None], (n, n_s, k, 3)).reshape(n * n_s, k, 3)
            fading = np.broadcast_to(scatter, (n, *scatter.shape)).reshape(n * n_s, *scatter.shape[1:])
            pw = None if power is None else np.broadcast_to(scene.p_max, (n * n_s, k))
            ph = None if phase is None else np.broadcast_to(phase, (n, *phase.shape)).reshape(n * n_s, -1)
            crb = scene.slot(flat, fading, beamformer, pw, phase=ph).crb.reshape(n, n_s, -1)
        value = aggregate(crb, objective)
        out[lo:lo + chunk] = value.mean(axis=1) if average else value
    return out


def placement_chains(positions: np.ndarray, link_m: float = WARM_LINK_M) -> list[np.ndarray]:
    """The placements (P, K, 3) in chains of neighbours, for warm starts: in the order given, a placement follows
    the one before it in the same chain where no UAV moved more than ``link_m`` (m, per axis) between them, else it
    starts a new chain. The callers' orders make chains of the natural neighbours: a cost map's cells in lattice
    order (a row of cells is one chain), a path's slots in time. Returns the chains' placement indices."""
    flat = positions[..., :2].reshape(len(positions), -1)
    step = np.max(np.abs(np.diff(flat, axis=0)), axis=-1, initial=0.0)
    return np.split(np.arange(len(positions)), np.flatnonzero(step > link_m) + 1)


def _chained_objective(
    scene: Scene,
    beamformer: Beamformer,
    positions: np.ndarray,
    scatter: np.ndarray,
    objective: str,
    power: np.ndarray | None,
    phase: np.ndarray | None,
) -> np.ndarray:
    """:func:`slot_objective` (P, S) for a warm-starting beamformer: along each chain of
    :func:`placement_chains`, the beams of placement j (per fading sample) start the solve of placement j + 1, as
    the env's previous slot starts its next one; a chain's first placement is solved cold. All chains advance in
    lockstep, one batched call per step (chunked at :data:`CHUNK_ENTRIES`). Deterministic for given placements.
    (Measured on four 54-cell rows of two_uav_two_target cost maps x 4 samples, against cold solves of every cell:
    crb_fast's default warm starts 2.3x faster, 6 of 216 cells above the cold value by up to 6.9e-4; the
    previous beams alone 4.3x faster, 28 cells up to 2.7e-3; a cold solve every 8th cell changed neither count.)"""
    n_pos, k = positions.shape[:2]
    n_s = len(scatter)
    chains = placement_chains(positions)
    length = max(len(c) for c in chains)
    out = np.empty((n_pos, n_s))
    prev: dict[int, np.ndarray] = {}  # chain -> beams (S, K, L) of its last placement
    chunk = max(1, CHUNK_ENTRIES // (n_s * scene.n_uav))
    for j in range(length):
        live = [c for c in range(len(chains)) if len(chains[c]) > j]
        for lo in range(0, len(live), chunk):
            part = live[lo:lo + chunk]
            idx = np.array([chains[c][j] for c in part])
            n = len(idx)
            flat = np.broadcast_to(positions[idx][:, None], (n, n_s, k, 3)).reshape(n * n_s, k, 3)
            fading = np.broadcast_to(scatter, (n, *scatter.shape)).reshape(n * n_s, *scatter.shape[1:])
            pw = None if power is None else np.broadcast_to(scene.p_max, (n * n_s, k))
            ph = None if phase is None else np.broadcast_to(phase, (n, *phase.shape)).reshape(n * n_s, -1)
            warm = None if j == 0 else np.concatenate([prev[c] for c in part], axis=0)
            res = scene.slot(flat, fading, beamformer, pw, phase=ph, warm=warm)
            out[idx] = aggregate(res.crb, objective).reshape(n, n_s)
            w = res.w_u.reshape(n, n_s, k, -1)
            for i, c in enumerate(part):
                prev[c] = w[i]
    return out


def _crb_batched(scenario: Scenario, xy: np.ndarray, n_fading: int, seed: int, average: bool) -> np.ndarray:
    """CRB (6) at horizontal points ``xy`` (..., 2) over the common samples, uav[0] (K = 1) at its altitude:
    (P, n_fading), or its mean over samples (P,)."""
    _check_scope(scenario)
    scene = Scene(scenario)
    xy = np.asarray(xy, dtype=float).reshape(-1, 2)
    positions = np.concatenate([xy, np.full((len(xy), 1), scenario.uavs[0].altitude_m)], axis=-1)[:, None, :]
    return slot_objective(scene, ExactBeamformer(), positions, _fading(scene, n_fading, seed), average=average)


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
    xy = np.stack(np.meshgrid(np.asarray(xs, dtype=float), np.asarray(ys, dtype=float), indexing="ij"), axis=-1)
    return _crb_batched(scenario, xy, n_fading, seed, average=True).reshape(xy.shape[:2])


def _check_spacing(spacing: float) -> None:
    """A lattice spacing must be a positive finite number of metres (ValueError naming it otherwise)."""
    if not (isinstance(spacing, (int, float, np.floating)) and math.isfinite(spacing) and spacing > 0):
        raise ValueError(f"spacing = {spacing!r}: must be a positive number of metres")


def lattice_moves(scenario: Scenario, spacing: float) -> np.ndarray:
    """The allowed per-slot moves in lattice steps, (n_moves, 2) int, the "stay" move (0, 0) first.

    ``spacing`` must divide V_max * dt (m = V_max dt / h an integer >= 1); raises :class:`ValueError` otherwise.
    """
    _check_spacing(spacing)
    reach = scenario.v_max_mps * scenario.dt_s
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


def _shifted(value: np.ndarray, moves: np.ndarray, fill: float) -> list[np.ndarray]:
    """One (nx, ny) view per move o = (di, dj): ``out[o][i, j] = value[i + di, j + dj]``, ``fill`` off the grid."""
    pad = int(np.max(np.abs(moves)))
    nx, ny = value.shape
    padded = np.full((nx + 2 * pad, ny + 2 * pad), fill, dtype=value.dtype)
    padded[pad:pad + nx, pad:pad + ny] = value
    return [padded[pad + di:pad + di + nx, pad + dj:pad + dj + ny] for di, dj in np.asarray(moves).tolist()]


def solve_dp(
    cost: np.ndarray,
    moves: np.ndarray,
    start: tuple[int, int],
    goal: tuple[int, int],
    n_moves: int,
    allowed: np.ndarray | None = None,
) -> tuple[float, np.ndarray]:
    """Minimise the summed cost over the n_moves + 1 visited cells of a path from ``start`` to ``goal``.

    ``cost``: (nx, ny), the same at every visit, or (n_moves + 1, nx, ny), a per-slot cost grid (``cost[t]`` is
    paid at the t-th visited cell; the multi-UAV best response has one because the other UAVs move). An inf entry is a
    forbidden cell. ``allowed``: optional (n_moves, n_moves_options, nx, ny) bool, False where move ``moves[o]`` from
    a cell at visit t to visit t + 1 is forbidden (e.g. it passes too close to another UAV).
    value[t][c] = cost[t][c] + min over allowed moves of value[t + 1][c + move] (inf off the lattice),
    value[n_moves] = cost at ``goal``, inf elsewhere. Returns (total cost, path of cell indices (n_moves + 1, 2));
    raises :class:`ValueError` when ``goal`` cannot be reached from ``start`` in ``n_moves`` moves.
    """
    cost = np.asarray(cost, dtype=float)
    if cost.ndim == 3 and cost.shape[0] != n_moves + 1:
        raise ValueError(f"cost has {cost.shape[0]} slots: a per-slot cost needs n_moves + 1 = {n_moves + 1}")
    shape = cost.shape[-2:]
    paid = np.broadcast_to(cost, (n_moves + 1, *shape))
    value = np.full(shape, np.inf)
    value[goal] = paid[n_moves][goal]
    choice = np.empty((n_moves, *shape), dtype=np.int16)
    for t in range(n_moves - 1, -1, -1):
        cand = np.stack(_shifted(value, moves, np.inf))
        if allowed is not None:
            cand = np.where(allowed[t], cand, np.inf)
        best = np.argmin(cand, axis=0)
        choice[t] = best
        value = paid[t] + np.take_along_axis(cand, best[None], axis=0)[0]
    total = float(value[start])
    if not math.isfinite(total):
        raise ValueError(f"q_F (cell {goal}) is unreachable from q_I (cell {start}) in {n_moves} lattice moves")
    cells = np.empty((n_moves + 1, 2), dtype=int)
    cells[0] = start
    for t in range(n_moves):
        cells[t + 1] = cells[t] + moves[choice[t][tuple(cells[t])]]
    return total, cells


@dataclass(frozen=True)
class Lattice:
    """The position lattice of one UAV: axes xs (nx,), ys (ny,) in m (anchored at its q_I), the cells of q_I and
    q_F, the allowed moves (n_moves, 2) in lattice steps and the spacing h in m."""

    xs: np.ndarray
    ys: np.ndarray
    start: tuple[int, int]
    goal: tuple[int, int]
    moves: np.ndarray
    spacing: float

    @property
    def grid(self) -> np.ndarray:
        """All lattice points (nx, ny, 2) in m."""
        return np.stack(np.meshgrid(self.xs, self.ys, indexing="ij"), axis=-1)

    def points(self, cells: np.ndarray) -> np.ndarray:
        """Horizontal positions (..., 2) in m of lattice cells (..., 2) int."""
        return np.stack([self.xs[cells[..., 0]], self.ys[cells[..., 1]]], axis=-1)


def check_lattice_budget(scenario: Scenario, spacing: float, label: str | None = None) -> None:
    """Refuse a lattice of more than :data:`MAX_ORACLE_LATTICE` entries (cells of the flight area at ``spacing`` m
    x positions per episode) before anything is allocated; the count is a float, so no spacing overflows it.
    ``label`` starts the message (default ``spacing = <spacing> m``; the CLI names its flag).

    Raises:
        ValueError: a spacing that is not a positive finite number, or a lattice above the bound (with the
            finest spacing that fits).
    """
    _check_spacing(spacing)
    label = label if label is not None else f"spacing = {spacing:g} m"
    (x0, x1), (y0, y1) = scenario.area_x_m, scenario.area_y_m
    nx, ny = (x1 - x0) / spacing + 1.0, (y1 - y0) / spacing + 1.0
    entries = nx * ny * scenario.n_positions
    if entries > MAX_ORACLE_LATTICE:
        finest = math.sqrt((x1 - x0) * (y1 - y0) * scenario.n_positions / MAX_ORACLE_LATTICE)
        cells = " x ".join(f"{math.floor(n)}" if n < 1e15 else f"{n:.3g}" for n in (nx, ny))
        size = (f"{entries:.3g} entries, more than the bound {MAX_ORACLE_LATTICE:.0e} (about "
                f"{8 * entries / 2**30:.3g} GiB per float array)" if math.isfinite(entries) else
                f"more than 1e308 entries (the bound is {MAX_ORACLE_LATTICE:.0e})")
        raise ValueError(f"{label}: the lattice has {cells} cells x {scenario.n_positions} positions = {size}; use a "
                         f"spacing of at least ~{finest:.2g} m")


def uav_lattice(scenario: Scenario, spacing: float, uav: int = 0) -> Lattice:
    """The lattice of spacing ``spacing`` (m) over the flight area for UAV ``uav``, anchored at its q_I.

    Raises :class:`ValueError` when the lattice is above :data:`MAX_ORACLE_LATTICE` entries
    (:func:`check_lattice_budget`), the spacing does not divide V_max * dt or q_F is not a lattice point.
    """
    check_lattice_budget(scenario, spacing)
    moves = lattice_moves(scenario, spacing)
    u = scenario.uavs[uav]
    xs = _lattice_axis(*scenario.area_x_m, float(u.start_m[0]), spacing)
    ys = _lattice_axis(*scenario.area_y_m, float(u.start_m[1]), spacing)
    start = (_lattice_index(xs, float(u.start_m[0]), spacing, "q_I x"),
             _lattice_index(ys, float(u.start_m[1]), spacing, "q_I y"))
    goal = (_lattice_index(xs, float(u.end_m[0]), spacing, "q_F x"),
            _lattice_index(ys, float(u.end_m[1]), spacing, "q_F y"))
    return Lattice(xs=xs, ys=ys, start=start, goal=goal, moves=moves, spacing=float(spacing))


def reachable_cells(lat: Lattice, n_moves: int) -> np.ndarray:
    """(n_moves + 1, nx, ny) bool: the cells the UAV can occupy at visit t (reachable from q_I in t moves, and q_F
    reachable from them in n_moves - t) on the lattice with its moves."""
    fwd = np.zeros((n_moves + 1, len(lat.xs), len(lat.ys)), dtype=bool)
    bwd = np.zeros_like(fwd)
    fwd[0][lat.start] = True
    bwd[n_moves][lat.goal] = True
    for t in range(n_moves):  # one move on (the move set is symmetric)
        fwd[t + 1] = np.logical_or.reduce(_shifted(fwd[t], lat.moves, False))
        bwd[n_moves - 1 - t] = np.logical_or.reduce(_shifted(bwd[n_moves - t], lat.moves, False))
    return fwd & bwd


def optimal_trajectory(scenario: Scenario, spacing: float = 1.0, n_fading: int = 64, seed: int = 0) -> OracleResult:
    """The path of uav[0] minimising the expected time-averaged CRB (7a) over the lattice of spacing ``spacing``.

    Expected per-slot CRB as :func:`expected_crb_grid` (``n_fading`` common fading samples of seed ``seed``,
    the ``exact`` beamformer) at the cells some feasible path visits (:func:`reachable_cells`), then
    :func:`solve_dp` over n_slots moves from q_I to q_F inside the flight area.
    ``crb_time_avg`` is the DP's value divided by N_u. Raises :class:`ValueError` for scenarios other than
    K = 1, T = 1, C = 1, for a spacing that does not divide V_max * dt, or when q_F is not on the lattice.
    """
    _check_scope(scenario)
    lat = uav_lattice(scenario, spacing)
    uav = scenario.uavs[0]
    visited = np.any(reachable_cells(lat, scenario.n_slots), axis=0)  # cells some feasible path visits
    cost = np.full(visited.shape, np.inf)
    cost[visited] = _crb_batched(scenario, lat.grid[visited], n_fading, seed, True)
    total, cells = solve_dp(cost, lat.moves, lat.start, lat.goal, scenario.n_slots)
    path = lat.points(cells)
    path[0] = uav.start_m[:2]
    path[-1] = uav.end_m[:2]
    return OracleResult(path=path, crb_time_avg=total / scenario.n_positions, cost_grid=cost, xs=lat.xs, ys=lat.ys,
                        spacing=float(spacing), n_fading=int(n_fading))


def oracle_policy(result: OracleResult) -> FollowPath:
    """A UAV policy that flies the oracle's path (full AN power fraction; the beamformer sets the power)."""
    return FollowPath(result.path)
