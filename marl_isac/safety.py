"""Safety filter for the UAVs' velocity commands: speed, flight area, arrival at q_F (7e) and separation.

Each slot the K UAVs' desired velocities are replaced by the closest safe ones. "Safe" means that every UAV

* respects the speed limit ``V_max`` ("axis": ``|v_x|, |v_y| <= V_max``; "euclidean": ``||v|| <= V_max``),
* stays inside the flight area,
* reaches its final waypoint ``q_F`` exactly after the last move (constraint (7e)), and
* never comes closer than ``d_min`` (``min_separation``) to another UAV.

For the "euclidean" norm the speed disc is replaced by a regular polygon with :data:`POLYGON_SIDES` sides
*inscribed* in it (slightly conservative: at most a factor ``cos(pi / POLYGON_SIDES)`` ~ 0.981 of ``V_max`` is
lost in the worst direction); speed, reachability and plan steps all use this polygon.

One UAV (or ``d_min = 0``): the constraints decouple per UAV and the filter is the exact closed-form projection
(a clip for "axis", a vertex/edge enumeration for "euclidean") onto the velocities that keep ``q_F`` reachable
with the moves left, one array expression for any number of copies.

B copies of one configuration (the vector environment) are projected in one call, :func:`project_copies`; each
copy keeps its own plan, and every stage below runs over all copies still undecided (steps 1 and 2 batched, 3 and
4 per copy). :meth:`SafetyFilter.project` is the same function for one copy, and copy i's result does not depend on
the other copies (docs/safety.md, "Batched copies").

Several UAVs with ``d_min > 0``: a one-step filter cannot promise separation and arrival together (two UAVs may be
driven where the remaining moves cannot both keep them apart and bring them to ``q_F``). This filter therefore
keeps a **plan**: positions of every UAV at knots of the remaining horizon, ending at ``q_F``, with every step
within the speed set, inside the area, and every pair at least ``d_min`` apart along the whole straight segment
between consecutive knots (so the UAVs are separated at the slots *and* between them, as each flies straight
within a slot). A plan exists at the start (checked when a scenario is loaded, :func:`check_separable`; found by
:meth:`SafetyFilter.initial_plan`) and every slot flies to the first knot of a plan:

1. The exact per-UAV projection ``c`` of the command (speed, area, reachability; separation ignored) is accepted,
   status ``"ok"``, if a cheap certificate shows that it admits a plan (:meth:`SafetyFilter._certify`): ``c``,
   then straight to a later knot of the current plan (or to ``q_F``), or the current plan shifted by ``c`` minus
   its next knot with the shift tapering off in time; speed, area and separation are checked in closed form on
   the new segments. The admissible first moves lie in the per-UAV set, so ``c`` is then their projection.
   If no candidate passes but the move to ``c`` is separated within the slot, a plan of ``c``'s own is sought
   (:meth:`SafetyFilter._plan_through`: the initial planner from ``c``); if one is found ``c`` is flown, status
   ``"ok"``. So a command that admits a plan (a separated oracle path) is flown exactly.
2. Otherwise the first-move QP (``2K`` variables; for the box norm solved for all copies at once on its dual by
   :func:`_project_box_rows`, otherwise or where that does not converge exactly by a dual active-set method): the next
   positions closest to the command under the per-UAV constraints and, per pair, the separation of the first
   segment linearised around the current plan. Its answer, if certified as in 1, is flown: ``"projected"``.
3. Otherwise the plan QP (OSQP) over all knots: the first move as close as possible to the command, the change of
   the later knots regularised to fade out smoothly (weight :data:`_REG_WEIGHT` per slot; the next slot's
   certificates can then follow the new plan), speed / area / arrival as linear constraints, and the separation
   of each pair on each segment replaced by ``n^T (x_i - x_j) >= d_min`` at both ends of the segment, with ``n``
   the unit vector to the point of the current plan's relative segment closest to the origin. This is a convex
   *inner* approximation (``||r|| >= n^T r`` for a unit ``n``, and a segment whose ends satisfy the half-plane
   lies in it), and the current plan satisfies it (the closest point of a convex set defines a supporting
   half-plane). So the QP is never infeasible: **recursive feasibility**. Its answer is made exactly feasible
   per UAV (a forward pass that clips each knot into the set allowed by the previous one), checked in closed
   form for separation, and blended towards the current plan if the check fails: ``"projected"``.
4. If OSQP fails or no blend passes the check, the current plan's next knot is flown (``"fallback"``): the plan
   is feasible by construction, so even then nothing is relaxed.

Since each step only ever flies to the first knot of a checked plan and keeps the rest, a plan exists at every
slot, the last move lands exactly on ``q_F``, and no pair is ever closer than ``d_min``.

The plan has a knot at each of the next :data:`FINE_KNOTS` slots and, beyond them, every ``block`` slots
(``block = max(FINE_KNOTS, ceil(T / COARSE_KNOTS))``, fixed for the episode), so the plan QP has at most about
``FINE_KNOTS + COARSE_KNOTS`` knots whatever the horizon; a coarse segment is refined by linear interpolation
when it comes near, which keeps it feasible (a sub-segment of a separated segment is separated).

Status strings of :class:`SafetyResult` (:data:`STATUSES`):

* ``"ok"``: the exact per-UAV projection of the command was safe (it is the projection onto the admissible set);
  always so for K = 1, for ``d_min = 0``, and on the last move (which lands exactly on ``q_F``).
* ``"projected"``: separation coupled the UAVs; the command was projected by the first-move QP or the plan QP.
* ``"fallback"``: the plan QP failed; the next knot of the current plan was flown (safe; ignores the command).

Desired speeds beyond ``4 V_max`` are shrunk radially before the QPs (only the closed form of
step 1 sees them unchanged); commands of an env (at most ``sqrt(2) V_max``) are never shrunk.

Tolerances: the area holds exactly, arrival is exact, the speed bound holds to 1e-12 relative (rounding of the
float positions), and separation to :data:`SEPARATION_TOL_M` (the checks are made on the float positions that
are returned; only the linear interpolation that refines a coarse plan can shave a rounding error off them).

The filter pickles (pickle and cloudpickle): it holds no solver (each QP gets a fresh OSQP set-up from the
filter's state, including the dual warm start), so an unpickled copy continues bit-identically.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np
import osqp
import scipy.sparse as sp

from marl_isac.errors import ActionError, ConfigError

__all__ = [
    "BatchSafetyResult",
    "FINE_KNOTS",
    "POLYGON_SIDES",
    "SEPARATION_TOL_M",
    "STATUSES",
    "SafetyFilter",
    "SafetyResult",
    "check_separable",
    "project_checked",
    "project_copies",
]

POLYGON_SIDES = 16
"""Number of sides of the regular polygon inscribed in the speed and reachability discs ("euclidean")."""

STATUSES = ("ok", "projected", "fallback")
"""The values of :attr:`SafetyResult.status` (see the module docstring)."""

SEPARATION_TOL_M = 1e-9
"""Documented tolerance of the separation guarantee, metres (rounding only)."""

FINE_KNOTS = 8
"""Slots planned one by one; beyond them the plan has knots every ``block`` slots (see the module docstring)."""

COARSE_KNOTS = 16
"""At most about this many coarse knots: ``block = max(FINE_KNOTS, ceil(T / COARSE_KNOTS))``."""

_INF = math.inf
_OSQP_SETTINGS: dict[str, Any] = {
    "verbose": False,
    "eps_abs": 1e-4,
    "eps_rel": 1e-4,
    "max_iter": 500,
    "check_dualgap": False,  # the gap involves the "infinite" bounds and never closes
    "polishing": False,
    "warm_starting": True,
}
_USABLE_STATUSES = ("solved", "solved inaccurate", "maximum iterations reached")
#: margin of the plan QP's separation rows beyond d_min, in units of V_max * dt (absorbs OSQP's tolerance)
_SEP_MARGIN = 1e-3
#: margin of the first-move QP's separation rows (solved exactly), in units of V_max * dt (rounding only)
_FIRST_MARGIN = 1e-9
#: weight (per slot of segment length) of the smoothness of the plan QP's change of the later knots; the first
#: move's distance to the command has weight 1
_REG_WEIGHT = 1e-2
#: iterations of the batched first-move QP (:func:`_project_box_rows`) before a copy falls back to the active set
_NEWTON_ITERS = 30
#: desired speeds beyond this multiple of V_max are shrunk radially before the QP (keeps its scale sane)
_TARGET_CAP = 4.0
#: relative tolerance of the speed checks of the certificates (rounding of the float positions)
_SPEED_RTOL = 1e-12
#: blends of the QP's answer with the current plan tried when the answer fails the separation check
_BLENDS = (1.0, 0.5, 0.25, 0.125, 1.0 / 16.0, 1.0 / 64.0)
#: initial planner: iterations, proximal weight, slack weight
_SCP_ITERS = 40
_SCP_PROX = 0.05
_SCP_SLACK_WEIGHT = 1.0
#: number of initial plans remembered (keyed by start positions and horizon)
_CACHE_SIZE = 8


@dataclass(frozen=True)
class SafetyResult:
    """The outcome of one projection.

    Attributes:
        velocity: ``(K, 2)`` safe velocities in m/s.
        correction: ``(K,)`` size of the safety projection ``||v_safe - v_desired||`` per UAV, m/s.
        status: one of :data:`STATUSES` (see the module docstring).
        position: ``(K, 2)`` next positions in m (``p + v * dt`` kept exactly inside the area; exactly the
            goals after the last move).
    """

    velocity: np.ndarray
    correction: np.ndarray
    status: str
    position: np.ndarray


@dataclass(frozen=True)
class BatchSafetyResult:
    """The outcome of one projection of B copies (:func:`project_copies`): the fields of :class:`SafetyResult`
    with B first, and the status as codes, ``status[i]`` the index of copy i's status in :data:`STATUSES`
    (0 ``"ok"``, 1 ``"projected"``, 2 ``"fallback"``; the codes of :class:`marl_isac.status.SafetyStatus`).

    Attributes:
        velocity: ``(B, K, 2)`` m/s; correction: ``(B, K)`` m/s; status: ``(B,)`` int8; position: ``(B, K, 2)`` m.
    """

    velocity: np.ndarray
    correction: np.ndarray
    status: np.ndarray
    position: np.ndarray


class _Plan(NamedTuple):
    """Positions of all UAVs at the knots of the remaining horizon.

    ``togo[n]`` is the number of moves left at knot ``n`` (strictly decreasing; ``togo[0]`` is the current slot,
    ``togo[-1] = 0``); ``pos`` is ``(len(togo), K, 2)`` in m with ``pos[0]`` the current positions and
    ``pos[-1]`` the goals; ``block`` is the knot spacing of the coarse part (fixed for an episode).
    """

    togo: tuple[int, ...]
    pos: np.ndarray
    block: int


def _as_pair(value: Any, name: str) -> tuple[float, float]:
    """Validate a ``(low, high)`` interval with finite ``low < high``."""
    try:
        lo, hi = (float(x) for x in value)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{name} must be a pair (low, high) of numbers, got {value!r}") from exc
    if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
        raise ConfigError(f"{name} must be finite with low < high, got {value!r}")
    return lo, hi


def _pair_closer_than(points: np.ndarray, d_min: float) -> tuple[int, int, float] | None:
    """The first pair (i < j, in order) of ``points`` (K, 2) m closer than ``d_min`` m, with its distance; None if
    every pair is at least ``d_min`` apart."""
    for i in range(len(points)):
        for j in range(i + 1, len(points)):
            dist = float(np.hypot(*(points[i] - points[j])))
            if dist < d_min:
                return i, j, dist
    return None


def _segment_closest(r0: np.ndarray, r1: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Point of each segment ``r0 -> r1`` closest to the origin and its distance.

    Args:
        r0, r1: ``(..., 2)`` segment ends (relative positions of two UAVs at consecutive knots), m.

    Returns:
        ``(closest, dist)`` of shapes ``(..., 2)`` and ``(...)``; ``dist`` is also capped by the distances of
        the two ends, so rounding of the closest point can never overstate the separation.
    """
    dr = r1 - r0
    den = dr[..., 0] * dr[..., 0] + dr[..., 1] * dr[..., 1]
    num = -(r0[..., 0] * dr[..., 0] + r0[..., 1] * dr[..., 1])
    pos = den > 0.0
    s = np.where(pos, np.clip(num / np.where(pos, den, 1.0), 0.0, 1.0), 0.0)
    closest = r0 + s[..., None] * dr
    dist = np.minimum(np.hypot(closest[..., 0], closest[..., 1]),
                      np.minimum(np.hypot(r0[..., 0], r0[..., 1]), np.hypot(r1[..., 0], r1[..., 1])))
    return closest, dist


def _project_polyhedron(tau: np.ndarray, g: np.ndarray, h: np.ndarray, max_iter: int = 500) -> np.ndarray | None:
    """Euclidean projection of ``tau`` onto ``{x : g x <= h}`` by the dual active-set method of Goldfarb and Idnani.

    With an identity Hessian the method is short: start at ``tau`` (the unconstrained minimum), add the most
    violated constraint, and move along the projection of its normal onto the null space of the active normals
    until it holds, dropping any active constraint whose multiplier would turn negative. Each added constraint
    raises the objective, so the iterations end; the answer satisfies ``g x <= h`` to 1e-12 (relative to
    ``1 + |h|``). Returns ``None`` if the set is empty or the iterations run out.

    Args:
        tau: ``(n,)`` the point; g: ``(r, n)`` constraint normals; h: ``(r,)`` offsets.
    """
    x = np.array(tau, dtype=float)
    scale = 1.0 + np.abs(h)
    active: list[int] = []
    mult = np.zeros(0)
    for _ in range(max_iter):
        viol = (g @ x - h) / scale
        p = int(np.argmax(viol))
        if viol[p] <= 1e-12:
            return x
        n_p = g[p]
        added = 0.0
        while True:
            if active:
                nrm = g[active]
                r = np.linalg.solve(nrm @ nrm.T, nrm @ n_p)
                z = n_p - nrm.T @ r
            else:
                r = np.zeros(0)
                z = n_p
            zz = float(z @ n_p)
            t_full = float(n_p @ x - h[p]) / zz if zz > 1e-14 * float(n_p @ n_p) else _INF
            pos = r > 1e-14
            t_part, drop = _INF, -1
            if pos.any():
                ratios = np.where(pos, mult / np.where(pos, r, 1.0), _INF)
                drop = int(np.argmin(ratios))
                t_part = float(ratios[drop])
            t = min(t_full, t_part)
            if not math.isfinite(t):
                return None  # the new constraint contradicts the active ones: the set is empty
            if math.isfinite(t_full):
                x = x - t * z
            mult = mult - t * r
            added += t
            if t == t_full:
                active.append(p)
                mult = np.append(mult, added)
                break
            del active[drop]
            mult = np.delete(mult, drop)
    return None


def _project_box_rows(tau: np.ndarray, lo: np.ndarray, hi: np.ndarray, rows: np.ndarray, low: np.ndarray
                      ) -> tuple[np.ndarray, np.ndarray]:
    """Euclidean projections of ``tau`` onto ``{x : lo <= x <= hi, rows x >= low}`` for a batch of problems.

    The dual of each projection has one multiplier per row: ``x(mu) = clip(tau + rows^T mu, lo, hi)`` minimises
    the Lagrangian ``|x - tau|^2 / 2 - mu^T (rows x - low)`` over the box, and ``mu >= 0`` maximises the concave
    dual ``q(mu)``, whose gradient is ``low - rows x(mu)``. Each iteration, for the whole batch at once, takes the
    best (largest ``q``) of a semi-smooth Newton step (primal-dual active set: the rows with ``mu + gradient > 0``
    held with equality, the system ``rows diag(free) rows^T`` over them, ``free`` the coordinates inside the box),
    its fractions 1/2 ... 1/256, and a projected gradient step of length 1 / (sum of the squared row norms); the
    gradient step makes every iteration an ascent, the Newton step ends it in a few iterations. A problem counts as
    solved when every row holds and every positive multiplier's row is active, both to 1e-12 relative to
    ``1 + |low|`` (the tolerance of :func:`_project_polyhedron`): the answer is then the unique projection up to
    that tolerance. A solved problem keeps its multipliers, and every number of a problem is computed from that
    problem alone, so its answer does not depend on the rest of the batch.

    Args:
        tau, lo, hi: (U, n) points and box bounds; rows: (U, r, n) row normals; low: (U, r) offsets.

    Returns:
        ``(x, solved)``: (U, n) projections and (U,) bool; an unsolved problem (an empty set, or
        :data:`_NEWTON_ITERS` iterations reached) is left to the caller.
    """
    u_n, r = low.shape
    mu = np.zeros((u_n, r))
    scale = 1e-12 * (1.0 + np.abs(low))
    eye = np.eye(r)
    lip = (rows * rows).sum(axis=(1, 2))[:, None]  # >= the largest eigenvalue of rows rows^T
    fractions = 0.5 ** np.arange(9.0)

    def primal(m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``tau + rows^T m`` and its clip into the box for candidates m (U, C, r): (U, C, n) each. Explicit
        products and sums over fixed axes (not einsum), so a problem's numbers do not depend on the batch."""
        y = tau[:, None, :] + (rows[:, None, :, :] * m[..., None]).sum(axis=-2)
        return y, np.clip(y, lo[:, None, :], hi[:, None, :])

    def dual(m: np.ndarray) -> np.ndarray:
        """q at candidates m (U, C, r): (U, C)."""
        _, xc = primal(m)
        dev = xc - tau[:, None, :]
        res = (rows[:, None, :, :] * xc[:, :, None, :]).sum(axis=-1) - low[:, None, :]
        return 0.5 * (dev * dev).sum(axis=-1) - (m * res).sum(axis=-1)

    with np.errstate(all="ignore"):
        for it in range(_NEWTON_ITERS + 1):
            y, x = (v[:, 0] for v in primal(mu[:, None]))
            grad = low - (rows * x[:, None, :]).sum(axis=-1)
            solved = np.all(grad <= scale, axis=1) & np.all((mu <= 0.0) | (grad >= -scale), axis=1)
            if solved.all() or it == _NEWTON_ITERS:
                break
            act = mu + grad > 0.0
            free = ((y > lo) & (y < hi)).astype(float)
            hess = (rows[:, :, None, :] * (free[:, None, :] * rows)[:, None, :, :]).sum(axis=-1)
            both = act[:, :, None] & act[:, None, :]
            hess = np.where(both, hess, 0.0) + eye * (~act)[:, None, :]
            step = np.linalg.solve(hess + 1e-14 * eye, np.where(act, grad, -mu)[..., None])[..., 0]
            newton = np.maximum(mu + step, 0.0)
            cand = np.concatenate([mu[:, None] + fractions[None, :, None] * (newton - mu)[:, None],
                                   np.maximum(mu + grad / lip, 0.0)[:, None]], axis=1)  # (U, C, r)
            value = np.where(np.isfinite(cand).all(axis=-1), dual(cand), -np.inf)
            best = cand[np.arange(u_n), np.argmax(value, axis=1)]
            mu = np.where(solved[:, None], mu, best)
    return x, solved & np.isfinite(x).all(axis=1)


def _grid(n: int, block: int) -> list[int]:
    """Times-to-go of the plan knots from a slot with ``n`` moves left: ``n`` first, 0 last.

    All of ``n, n - 1, ..., n - FINE_KNOTS`` and, below, the multiples of ``block``. The grid at ``n - 1``
    contains the grid at ``n`` without its first knot, so shifting a plan by one slot only adds knots (by
    interpolation, which keeps it feasible).
    """
    fine_end = max(n - FINE_KNOTS, 0)
    knots = list(range(n, fine_end - 1, -1))
    if fine_end > 0:
        knots += list(range((fine_end - 1) // block * block, -1, -block))
    return knots


class SafetyFilter:
    """Projects the K UAVs' desired velocities onto the safe set of one slot (see the module docstring).

    Args:
        n_uavs: number of UAVs ``K >= 1``.
        v_max: speed limit ``V_max`` in m/s (> 0).
        dt: slot duration in s (> 0).
        speed_norm: ``"axis"`` (per-axis bound, a box) or ``"euclidean"`` (disc, approximated by an
            inscribed polygon with :data:`POLYGON_SIDES` sides).
        area_x: ``(x_min, x_max)`` of the flight area in m.
        area_y: ``(y_min, y_max)`` of the flight area in m.
        min_separation: minimum distance ``d_min >= 0`` between two UAVs in m (ignored for K = 1).
        goals: ``(K, 2)`` final waypoints ``q_F`` in m, inside the area and pairwise at least
            ``min_separation`` apart.
        shortcut: try the cheap certificate of the per-UAV projection before the plan QP (the default).
            ``False`` solves the plan QP on every coupled move (K >= 2, ``d_min > 0``), which is useful for
            testing that both agree.

    The filter is stateful for K >= 2 with ``d_min > 0``: it keeps the plan made at the previous call and uses it
    when :meth:`project` is called with the positions it returned (within 1e-9 max(1, |p|) m) and one move less.
    Any other call (the first after :meth:`reset`, or positions from elsewhere) plans afresh from the given
    positions.

    Raises:
        ConfigError: if a value is out of its allowed range.
    """

    def __init__(
        self,
        *,
        n_uavs: int,
        v_max: float,
        dt: float,
        speed_norm: str,
        area_x: tuple[float, float],
        area_y: tuple[float, float],
        min_separation: float,
        goals: np.ndarray,
        shortcut: bool = True,
    ) -> None:
        if isinstance(n_uavs, bool) or not isinstance(n_uavs, (int, np.integer)) or n_uavs < 1:
            raise ConfigError(f"n_uavs must be an integer >= 1, got {n_uavs!r}")
        v_max = float(v_max)
        dt = float(dt)
        min_separation = float(min_separation)
        if not (math.isfinite(v_max) and v_max > 0.0):
            raise ConfigError(f"v_max must be finite and > 0, got {v_max!r}")
        if not (math.isfinite(dt) and dt > 0.0):
            raise ConfigError(f"dt must be finite and > 0, got {dt!r}")
        if not (math.isfinite(min_separation) and min_separation >= 0.0):
            raise ConfigError(f"min_separation must be finite and >= 0, got {min_separation!r}")
        if speed_norm not in ("axis", "euclidean"):
            raise ConfigError(f"speed_norm must be 'axis' or 'euclidean', got {speed_norm!r}")
        ax = _as_pair(area_x, "area_x")
        ay = _as_pair(area_y, "area_y")
        k = int(n_uavs)
        g = np.array(goals, dtype=float)
        if g.shape != (k, 2) or not np.isfinite(g).all():
            raise ConfigError(f"goals must be a finite ({k}, 2) array, got shape {g.shape}")
        area_lo = np.array([ax[0], ay[0]])
        area_hi = np.array([ax[1], ay[1]])
        if np.any(g < area_lo) or np.any(g > area_hi):
            raise ConfigError(f"goals must lie inside the area x in {ax}, y in {ay}, got {g.tolist()}")
        close = _pair_closer_than(g, min_separation)
        if close is not None:
            i, j, dist = close
            raise ConfigError(
                f"goals {i} and {j} are {dist:.6g} m apart, less than min_separation="
                f"{min_separation!r}: separation and reachability would conflict on the last move"
            )

        self.n_uavs = k
        self.v_max = v_max
        self.dt = dt
        self.speed_norm = speed_norm
        self.area_x = ax
        self.area_y = ay
        self.min_separation = min_separation
        self.goals = g
        self.goals.setflags(write=False)
        self.shortcut = bool(shortcut)
        self._shape = (k, 2)
        self._area_lo = np.broadcast_to(area_lo, (k, 2)).copy()
        self._area_hi = np.broadcast_to(area_hi, (k, 2)).copy()
        self._step = v_max * dt  # the largest move per slot (axis) / the polygon's circumradius (euclidean)
        self._pi, self._pj = np.triu_indices(k, 1)  # the pairs i < j, in the order (0, 1), (0, 2), ..., (1, 2), ...
        self._coupled = k > 1 and min_separation > 0.0
        # a few ulps of the largest coordinate: the rounding of a position
        self._round = 16.0 * float(np.spacing(max(abs(ax[0]), abs(ax[1]), abs(ay[0]), abs(ay[1]), min_separation)))

        # Polygon inscribed in the unit disc: vertices at angles 2*pi*n/N, facet normals half-way.
        n_sides = POLYGON_SIDES
        angles = (2.0 * np.arange(n_sides) + 1.0) * np.pi / n_sides
        self._normals = np.stack([np.cos(angles), np.sin(angles)], axis=1)  # (N, 2); rows N/2.. are -rows ..N/2
        self._apothem = math.cos(math.pi / n_sides)
        eye = np.eye(2)
        self._facet_normals = np.concatenate([self._normals, eye, -eye], axis=0)  # (M, 2)
        fn = self._facet_normals
        self._facet_perp = np.stack([-fn[:, 1], fn[:, 0]], axis=1)  # unit tangents of the facet lines
        det = fn[:, None, 0] * fn[None, :, 1] - fn[:, None, 1] * fn[None, :, 0]  # (M, M)
        self._crossing = np.abs(det) > 1e-9  # parallel lines do not intersect
        self._inv_det = np.where(self._crossing, 1.0 / np.where(self._crossing, det, 1.0), 0.0)

        # State of the coupled filter (all plain data, so the filter pickles and continues bit-identically).
        self._plan: _Plan | None = None
        self._duals: dict[tuple, np.ndarray] = {}
        self._initial: dict[tuple[bytes, int], _Plan | None] = {}
        self._boxes: dict[int, np.ndarray] = {}  # m -> the per-axis position boxes (2, K, 2)

    # ------------------------------------------------------------------ state

    def reset(self) -> None:
        """Forget the current plan (call at the start of an episode); the next call plans from its positions."""
        self._plan = None
        self._duals = {}

    # ------------------------------------------------------------------ per-UAV closed forms

    def _axis_clip(self, p: np.ndarray, d: np.ndarray, m: int) -> np.ndarray:
        """Exact projection onto the per-UAV box of speed, area and reachability with ``m`` moves left (the speed
        bound wins if the box is empty)."""
        boxes = self._boxes.get(m)
        if boxes is None:  # the position boxes [lo, hi] (2, K, 2) depend on m only: built once per m (read-only)
            radius = m * self.v_max * self.dt  # the goal is reachable from positions within radius of it
            boxes = np.stack([np.maximum(self._area_lo, self.goals - radius),
                              np.minimum(self._area_hi, self.goals + radius)])
            boxes.setflags(write=False)
            self._boxes[m] = boxes
        bounds = (boxes - p[..., None, :, :]) / self.dt  # both velocity bounds in one pass
        v = np.clip(d, bounds[..., 0, :, :], bounds[..., 1, :, :])  # (an empty box gives its upper bound)
        return np.clip(v, -self.v_max, self.v_max)

    def _poly_project(self, p: np.ndarray, v: np.ndarray, m: int) -> np.ndarray:
        """Exact Euclidean projection of each ``v_k`` onto its per-UAV "euclidean" constraint set with ``m`` moves
        left: ``normals @ v_k <= b[k]`` (speed and reachability, ``b`` (..., K, N)) and the area bounds."""
        radius = m * self.v_max * self.dt
        offset = (p - self.goals) @ self._normals.T  # (..., K, N)
        b = np.minimum(self.v_max * self._apothem, (radius * self._apothem - offset) / self.dt)
        lo_v = (self._area_lo - p) / self.dt  # (..., K, 2)
        hi_v = (self._area_hi - p) / self.dt
        c = np.concatenate([b, hi_v, -lo_v], axis=-1)
        rows = self._polygon_point(v.reshape(-1, 2), c.reshape(-1, c.shape[-1]))
        return rows.reshape(v.shape)

    def _polygon_point(self, v: np.ndarray, c: np.ndarray) -> np.ndarray:
        """Exact projection of each row of ``v`` onto the polygon ``facet_normals @ z <= c[k]``.

        The polygon (facet normals: the :data:`POLYGON_SIDES` polygon normals, +e_x, +e_y, -e_x, -e_y; the last
        four are the box ``lo_v <= z <= hi_v``) is convex, so the projection is the closest feasible point among
        the projections of ``v_k`` onto the violated facet lines and the intersections of a violated line with
        any other line (the nearest point has an active constraint with a positive multiplier, which ``v_k``
        violates). Feasibility is checked to 1e-12 (relative), so the answer satisfies the constraints to
        rounding error. If the set is empty (an infeasible start) the candidate with the smallest worst
        violation is returned.

        Args:
            v: ``(K, 2)`` points; c: ``(K, M)`` facet offsets, ending with the box's ``hi_v`` and ``-lo_v``.
        """
        g = self._facet_normals  # (M, 2) unit rows: polygon normals, +e_x, +e_y, -e_x, -e_y
        tol = 1e-12 * (1.0 + np.abs(c))
        viol = v @ g.T - c  # (K, M)
        if np.all(viol <= tol):
            return v
        out = v.copy()
        for k in range(v.shape[0]):
            if np.all(viol[k] <= tol[k]):
                continue  # this UAV is already feasible
            vk, ck = v[k], c[k]
            # The projection lies on a violated line, or at a vertex one of whose lines is violated.
            bad = np.flatnonzero(viol[k] > 0.0)
            # Foot of v_k on each line as tangential part plus offset: no cancellation for huge v_k.
            perp = self._facet_perp[bad]
            on_line = (perp @ vk)[:, None] * perp + ck[bad, None] * g[bad]
            gb, cb = g[bad], ck[bad]
            inv = self._inv_det[bad]  # (B, M), 0 for parallel lines
            vx = (cb[:, None] * g[None, :, 1] - ck[None, :] * gb[:, 1:2]) * inv
            vy = (ck[None, :] * gb[:, 0:1] - cb[:, None] * g[None, :, 0]) * inv
            crossing = self._crossing[bad]
            cand = np.concatenate([on_line, np.stack([vx[crossing], vy[crossing]], axis=1)], axis=0)
            worst = (cand @ g.T - ck - tol[k]).max(axis=1)
            feasible = worst <= 0.0
            if feasible.any():
                fc = cand[feasible]
                scale = float(np.abs(vk).max())
                if scale <= 1.0:
                    dist2 = ((fc - vk) ** 2).sum(axis=1)
                else:
                    # ||c - v||^2 / scale up to a constant: well-conditioned even for |v| ~ 1e300, where the
                    # differences c - v all round to -v
                    dist2 = (fc * fc).sum(axis=1) / scale - 2.0 * (fc @ (vk / scale))
                out[k] = fc[np.argmin(dist2)]
            else:
                out[k] = cand[np.argmin(worst)]
        return np.clip(out, -c[:, -2:], c[:, -4:-2])  # the area rows exactly (vertex rounding)

    def _closed_form(self, p: np.ndarray, d: np.ndarray, m: int) -> np.ndarray:
        """Exact per-UAV projection of the desired velocities, ignoring separation."""
        if self.speed_norm == "axis":
            return self._axis_clip(p, d, m)
        return self._poly_project(p, d, m)

    def _project_uncoupled(self, p: np.ndarray, d: np.ndarray, n: int) -> BatchSafetyResult:
        """The uncoupled filter, ``n`` moves left, for copies (B, K, 2): the closed form, or the goals if n = 1."""
        if n == 1:
            v = (self.goals - p) / self.dt
            if self.speed_norm == "axis":
                clipped = np.clip(v, -self.v_max, self.v_max)
                reached = np.all(clipped == v, axis=-1)
                v = clipped
            else:
                speed = np.hypot(v[..., 0], v[..., 1])
                reached = speed <= self.v_max * (1.0 + 1e-10)  # rounding of the polygon's vertices
                # Goal out of reach (only after an infeasible start): head for it at full speed.
                v = np.where(reached[..., None], v, v * (self.v_max / np.maximum(speed, 1e-300))[..., None])
            nxt = np.where(reached[..., None], self.goals, p + v * self.dt)
        else:
            v = self._closed_form(p, d, n - 1)
            # Clip away the rounding of p + v * dt (at most an ulp) so the area bound holds exactly.
            nxt = np.clip(p + v * self.dt, self._area_lo, self._area_hi)
            if self.speed_norm == "euclidean":  # (a box clip is exact)
                nxt, scaled = self._within_speed(p, nxt)
                if scaled.any():
                    v = v.copy()  # (the closed form may return the command itself)
                    v[scaled] = (nxt[scaled] - p[scaled]) / self.dt
        diff = v - d
        corr = np.hypot(diff[..., 0], diff[..., 1])
        return BatchSafetyResult(velocity=v, correction=corr, status=np.zeros(p.shape[0], dtype=np.int8), position=nxt)

    # ------------------------------------------------------------------ projection

    def project(self, positions: np.ndarray, desired: np.ndarray, steps_left: int) -> SafetyResult:
        """Project the desired velocities onto the safe set of this slot (one copy: :func:`project_copies` of
        ``[self]``, the same code).

        Args:
            positions: ``(K, 2)`` current positions in m.
            desired: ``(K, 2)`` desired velocities in m/s (any finite values).
            steps_left: moves remaining including this one (``T_u / dt`` on the first move, 1 on the last).

        Returns:
            The safe velocities, the size of the correction per UAV, a status, and the next positions.

        Raises:
            ActionError: if ``positions`` or ``desired`` have the wrong shape or non-finite values, or (K >= 2,
                ``d_min > 0``) if the positions admit no separated plan to the goals (never along the filter's
                own outputs from separable starts).
            ValueError: if ``steps_left < 1``.
        """
        p = np.asarray(positions, dtype=float)
        d = np.asarray(desired, dtype=float)
        if p.shape != self._shape or d.shape != self._shape:
            raise ActionError(f"positions and desired must have shape {self._shape}, got {p.shape} and {d.shape}")
        res = project_copies([self], p[None], d[None], steps_left)
        return SafetyResult(velocity=res.velocity[0], correction=res.correction[0], status=STATUSES[res.status[0]],
                            position=res.position[0])

    # ------------------------------------------------------------------ coupled filter (K >= 2, d_min > 0)

    def _project_coupled(self, copies: list[SafetyFilter], p: np.ndarray, d: np.ndarray, n: int
                         ) -> BatchSafetyResult:
        """One slot of the plan-keeping filter for copies ``(B, K, 2)`` (``n`` moves left including this one).

        Stages, each over every copy still undecided: the closed form ``c`` and its certificate (batched), the
        first-move QP and its certificate (batched), then per copy the plan QP and the fallback. Each copy keeps
        its own plan (``copies[i]._plan``); ``self`` supplies the configuration.
        """
        b = len(copies)
        plans = self._current_plans(copies, p, n)
        status = np.zeros(b, dtype=np.int8)
        if n == 1:  # the plan's last segment ends at the goals: land on them exactly (7e)
            for f in copies:
                f._plan = None
            v = (self.goals - p) / self.dt
            corr = np.hypot(v[..., 0] - d[..., 0], v[..., 1] - d[..., 1])
            return BatchSafetyResult(v, corr, status, np.broadcast_to(self.goals, p.shape).copy())
        v = self._closed_form(p, d, n - 1)
        nxt = np.clip(p + v * self.dt, self._area_lo, self._area_hi)
        todo = np.arange(b)
        if self.shortcut:
            todo = self._advance(copies, plans, todo, nxt)
            if todo.size:
                todo = self._plan_through(copies, todo, p, nxt, n)
        if todo.size:
            v = v.copy()
            speed = np.hypot(d[todo, :, 0], d[todo, :, 1])
            cap = _TARGET_CAP * self.v_max
            # desired speeds beyond the cap shrunk radially (a factor of exactly 1 elsewhere)
            d_qp = d[todo] * np.minimum(1.0, cap / np.maximum(speed, 1e-300))[..., None]
            target = p[todo] + d_qp * self.dt  # (U, K, 2)
            rest = todo
            if self.shortcut:
                z, solved = self._first_move_qp(p[todo], target, [plans[i] for i in todo.tolist()], n)
                if solved.any():
                    left = self._advance(copies, plans, todo[solved], z[solved])
                    done = solved & ~np.isin(todo, left)
                    nxt[todo[done]] = z[done]
                    status[todo[done]] = 1
                    rest, target = todo[~done], target[~done]
            for i, tgt in zip(rest.tolist(), target, strict=True):
                plan, code = self._plan_move(copies[i], plans[i], tgt, n)
                nxt[i] = plan.pos[1]
                copies[i]._plan = _Plan(plan.togo[1:], plan.pos[1:], plan.block)
                status[i] = code
            v[todo] = (nxt[todo] - p[todo]) / self.dt  # the first knot of the projected plans
        nxt, scaled = self._within_speed(p, nxt)
        if scaled.any():  # rounding of a QP or of a facet test: the plan now starts where the UAVs are
            v = v.copy()
            v[scaled] = (nxt[scaled] - p[scaled]) / self.dt
            for i in np.flatnonzero(scaled).tolist():
                plan = copies[i]._plan
                pos = plan.pos.copy()
                pos[0] = nxt[i]
                copies[i]._plan = plan._replace(pos=pos)
        corr = np.hypot(v[..., 0] - d[..., 0], v[..., 1] - d[..., 1])
        return BatchSafetyResult(v, corr, status, nxt)

    def _within_speed(self, p: np.ndarray, nxt: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The next positions (B, K, 2) with every move ``nxt - p`` inside the speed set: a move longer than
        ``V_max dt (1 + 5e-13)`` (in the disc of "euclidean", per axis for "axis") is scaled back to ``V_max dt``.

        The projections keep their constraints to a relative tolerance (a facet test at 1e-12 of its offsets, the
        QPs' rounding), which at a vertex of the 16-gon, on the disc, can leave a move some 1e-12 too long; this
        final step makes the answer satisfy the bound the environment and the tests check,
        ``||move|| <= V_max dt (1 + 1e-12)`` (the scaled move is ``V_max dt`` to rounding, inside the area; the UAV
        moves by the excess only). Moves within the rounding of ``p + v dt`` (a few ulps of the coordinates) are left
        bit for bit. Returns (positions, which copies were scaled (B,) bool)."""
        move = nxt - p
        step = self._step
        if self.speed_norm == "axis":
            size = np.maximum(np.abs(move[..., 0]), np.abs(move[..., 1]))
        else:
            size = np.hypot(move[..., 0], move[..., 1])
        over = size > step * (1.0 + 0.5 * _SPEED_RTOL)
        if not over.any():
            return nxt, np.zeros(len(p), dtype=bool)
        shrink = np.where(over, step / np.where(over, size, 1.0), 1.0)
        out = np.where(over[..., None], p + move * shrink[..., None], nxt)
        out = np.clip(out, self._area_lo, self._area_hi)
        return out, over.any(axis=-1)

    def _plan_through(self, copies: list[SafetyFilter], idx: np.ndarray, p: np.ndarray, nxt: np.ndarray, n: int
                      ) -> np.ndarray:
        """Certify the per-UAV projections ``nxt`` of the copies ``idx`` that :meth:`_certify` left, by a plan of
        their own: where the move ``p -> nxt`` keeps every pair ``d_min`` apart along the whole slot (the per-UAV
        projection already keeps the area and q_F reachable), the planner of :meth:`initial_plan` (the straight
        lines to the goals if separated, else the sequential convex programme) is run from ``nxt`` with the moves
        left; if it finds a separated plan, ``nxt`` is flown unchanged (status ok) and that plan kept.

        This is what makes a separable command (one that admits a plan, such as the next move of a separated
        oracle path) pass unchanged: the cheap continuations of the certificate follow the *current* plan, and the
        first-move QP linearises the separation on the current plan's first segment, an inner approximation that
        can cut off a separated command far from that plan (the two_uav best-response paths were bent by 0.085 m
        this way). A move that is not separated within the slot goes on to the QPs. Returns the copies left."""
        d_min = self.min_separation
        apart = self._pairs_apart(p[idx], nxt[idx]) >= d_min
        left = np.ones(len(idx), dtype=bool)
        for u in np.flatnonzero(apart).tolist():
            i = int(idx[u])
            plan = self._plan_from(nxt[i], n - 1)
            if plan is not None:
                copies[i]._plan = plan
                left[u] = False
        return idx[left]

    def _plan_move(self, copy: SafetyFilter, plan: _Plan, target: np.ndarray, n: int) -> tuple[_Plan, int]:
        """The plan QP of one copy around its current plan, blended until separated; else the plan itself.

        Returns the plan to fly (its ``pos[1]`` is the next position) and the status code (1 projected,
        2 fallback). ``copy`` keeps its dual warm start.
        """
        ref = self._refine(plan, _grid(n, plan.block))
        x = copy._solve(ref, target=target)
        if x is not None:
            for lam in _BLENDS:
                z = self._repair(ref.togo, x if lam == 1.0 else ref.pos + lam * (x - ref.pos))
                if self._separated(z):
                    return _Plan(ref.togo, z, ref.block), 1
        return ref, 2

    def _current_plans(self, copies: list[SafetyFilter], p: np.ndarray, n: int) -> list[_Plan]:
        """Every copy's plan from ``p[i]`` with ``n`` moves left: the kept one where it stands exactly there (one
        batched comparison), else :meth:`_current_plan` (a fresh plan from the shared cache of ``self``)."""
        plans = [f._plan for f in copies]
        same = np.zeros(len(copies), dtype=bool)
        if all(pl is not None and pl.togo[0] == n for pl in plans):
            same = np.all(np.stack([pl.pos[0] for pl in plans]) == p, axis=(1, 2))
        for i in np.flatnonzero(~same).tolist():
            plans[i] = self._current_plan(plans[i], p[i], n)
        return plans

    def _current_plan(self, plan: _Plan | None, p: np.ndarray, n: int) -> _Plan:
        """``plan`` if ``p`` is where it stands (within 1e-9 max(1, |p|) m) with ``n`` moves left, else a fresh
        one (from :meth:`initial_plan` of ``self``, whose cache then serves every copy starting at the same
        positions)."""
        if plan is not None and plan.togo[0] == n:
            if plan.pos[0].tolist() == p.tolist():
                return plan
            gap = float(np.abs(plan.pos[0] - p).max())
            if gap <= 1e-9 * max(1.0, float(np.abs(p).max())):
                pos = plan.pos.copy()
                pos[0] = p
                return _Plan(plan.togo, pos, plan.block)
        fresh = self.initial_plan(p, n)
        if fresh is None:
            raise ActionError(
                f"positions {p.tolist()} admit no plan to the goals {self.goals.tolist()} in {n} moves that keeps "
                f"every pair {self.min_separation:g} m apart (the filter keeps separation along its own outputs; "
                "call reset() and start from separable positions)"
            )
        return fresh

    # ------------------------------------------------------------------ plan checks

    def _separated(self, pos: np.ndarray) -> bool:
        """Whether every pair is at least ``d_min`` apart along every segment of the knots ``pos`` (M + 1, K, 2)."""
        return bool(self._pairs_apart(pos[:-1], pos[1:]).min() >= self.min_separation)

    def _pairs_apart(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """Smallest distance of any pair along the straight moves from ``a`` to ``b`` (``(..., K, 2)``), (...) m."""
        rel_a = a[..., self._pi, :] - a[..., self._pj, :]
        rel_b = b[..., self._pi, :] - b[..., self._pj, :]
        return _segment_closest(rel_a, rel_b)[1].min(axis=-1)

    def _steps_ok(self, start: np.ndarray, end: np.ndarray, length: np.ndarray | float) -> np.ndarray:
        """Whether every UAV of each copy can move from ``start`` to ``end`` (``(G, ..., K, 2)``) in ``length``
        slots (broadcast against the middle axes); (G,) bool."""
        delta = end - start
        lim = np.asarray(length, dtype=float) * self._step * (1.0 + _SPEED_RTOL)
        if self.speed_norm == "axis":
            ok = np.abs(delta) <= lim
        else:
            ok = np.abs(delta @ self._normals[: POLYGON_SIDES // 2].T) <= lim * self._apothem
        return ok.reshape(ok.shape[0], -1).all(axis=1)

    def _advance(self, copies: list[SafetyFilter], plans: list[_Plan], idx: np.ndarray, z: np.ndarray
                 ) -> np.ndarray:
        """Certify the moves ``z`` (``(len(idx), K, 2)``) of the copies ``idx``; where certified, keep the new plan
        from ``z`` on (``copies[i]._plan``). Returns the copies left uncertified (in the order of ``idx``)."""
        groups: dict[tuple, list[int]] = {}
        for u, i in enumerate(idx.tolist()):
            pl = plans[i]
            groups.setdefault((pl.togo, pl.block), []).append(u)
        certified = np.zeros(len(idx), dtype=bool)
        for (togo, block), members in groups.items():
            rows = np.asarray(members)
            cop = idx[rows]
            pos = np.stack([plans[i].pos for i in cop.tolist()])
            for ntogo, npos, which in self._certify(togo, pos, z[rows]):
                for i, plan_pos in zip(cop[which].tolist(), npos, strict=True):
                    copies[i]._plan = _Plan(ntogo, plan_pos, block)
                certified[rows[which]] = True
        return idx[~certified]

    def _certify(self, togo: tuple[int, ...], pos: np.ndarray, z: np.ndarray
                 ) -> list[tuple[tuple[int, ...], np.ndarray, np.ndarray]]:
        """Plans that start with the moves to ``z``, for G copies whose plans share the knots ``togo``.

        ``pos`` (G, N, K, 2) are the plans' knots, ``z`` (G, K, 2) the moves. Candidates after ``z``, in order:
        straight to a later knot of the plan (the next ones, a few further, the goals), or the plan itself
        shifted by ``z`` minus its next knot with the shift tapering off linearly in time to a later knot. Speed,
        area and separation (closed form) are checked on the new segments; the rest is the plan's. Returns, per
        candidate that some copies passed first, ``(knots from z on, positions (G', N', K, 2) from z on, indices
        of those copies in 0..G-1)``; a copy in none of them has no certified plan.
        """
        d_min = self.min_separation
        undecided = self._pairs_apart(pos[:, 0], z) >= d_min
        now = togo[0] - 1  # moves left once at z
        first = 1 if togo[1] < now else 2  # the first knot of plan after z
        last = len(togo) - 1
        near, far = min(first + 2, last), min(first + 8, last)
        order = [("s", first), ("s", near)]
        if first == 2:
            order += [("t", near), ("t", far), ("t", last)]
        order += [("s", far), ("s", last)]
        out = []
        for kind, j in dict.fromkeys(order):  # each candidate once, in order
            u = np.flatnonzero(undecided)
            if not u.size:
                break
            zu, pu = z[u], pos[u]
            if kind == "s":
                good = self._steps_ok(zu, pu[:, j], now - togo[j]) & (self._pairs_apart(zu, pu[:, j]) >= d_min)
                if good.any():
                    w = u[good]
                    out.append(((now, *togo[j:]), np.concatenate([z[w, None], pos[w, j:]], axis=1), w))
            else:
                t = np.asarray(togo[1:j + 1], dtype=float)
                wt = (t - t[-1]) / (t[0] - t[-1])  # 1 at z, 0 at knot j
                seg = pu[:, 1:j + 1] + (zu - pu[:, 1])[:, None] * wt[None, :, None, None]
                seg[:, 0] = zu
                seg[:, -1] = pu[:, j]
                inside = ((seg >= self._area_lo) & (seg <= self._area_hi)).reshape(len(u), -1).all(axis=1)
                good = inside & self._steps_ok(seg[:, :-1], seg[:, 1:], (t[:-1] - t[1:])[:, None, None])
                good &= self._pairs_apart(seg[:, :-1], seg[:, 1:]).min(axis=1) >= d_min
                if good.any():
                    w = u[good]
                    out.append((togo[1:], np.concatenate([seg[good], pos[w, j + 1:]], axis=1), w))
            undecided[u[good]] = False
        return out

    def _first_move_qp(self, p: np.ndarray, target: np.ndarray, plans: list[_Plan], n: int
                       ) -> tuple[np.ndarray, np.ndarray]:
        """The next positions closest to ``target`` under the per-UAV constraints and one separation row per pair,
        for U copies at once.

        A QP per copy in the ``2K`` next coordinates: speed, area and reachability per UAV (as in the closed form)
        and ``n^T (z_i - z_j) >= d_min`` with ``n`` linearised on the plan's first segment. Its set contains every
        first move that admits a plan linearised the same way, so when :meth:`_certify` accepts its answer that
        answer is at least as close to ``target`` as the plan QP's. The answer is made exactly feasible per UAV
        by the closed form.

        ``p``, ``target``: (U, K, 2) m; ``plans``: the U copies' plans. For the "axis" norm the QPs are solved
        together by :func:`_project_box_rows` (a semi-smooth Newton method on the separation multipliers over the
        batch, to 1e-12); a copy it leaves unconverged, and every copy for "euclidean", gets the dual active-set
        method :func:`_project_polyhedron`. Returns the moves (U, K, 2) and which copies have one (U,) bool.
        """
        u_n, k_uav, a, m = len(plans), self.n_uavs, self._step, n - 1
        y1 = np.empty_like(p)  # the plans' positions one move ahead (on the first segment, as _refine would)
        for u, pl in enumerate(plans):
            pos, togo = pl.pos, pl.togo
            y1[u] = pos[1] if togo[1] == n - 1 else pos[0] + (pos[1] - pos[0]) * (1.0 / (togo[0] - togo[1]))
        normal, dist = (v[0] for v in self._normals_of(np.stack([p, y1])))  # (U, P, 2), (U, P)
        n_pair = len(self._pi)
        nx = 2 * k_uav
        # the rows as lows <= G x <= highs, x = (z - y1) / a: per-UAV rows first, then one per pair
        blocks, lows, highs = [], [], []
        lo, hi = self._area_lo, self._area_hi  # the box rows: the area ("axis": and speed and reachability)
        if self.speed_norm == "axis":
            lo = np.maximum(np.maximum(lo, self.goals - m * a), p - a)
            hi = np.minimum(np.minimum(hi, self.goals + m * a), p + a)
        else:
            nq = POLYGON_SIDES // 2
            nrm = self._normals[:nq]
            ap = self._apothem
            off_p = (y1 - p) @ nrm.T / a  # (U, K, Q)
            off_g = (y1 - self.goals) @ nrm.T / a
            poly = np.zeros((k_uav, nq, k_uav, 2))
            poly[np.arange(k_uav), :, np.arange(k_uav), :] = nrm
            blocks.append(np.broadcast_to(poly.reshape(k_uav * nq, nx), (u_n, k_uav * nq, nx)))
            lows.append(np.maximum(-ap - off_p, -m * ap - off_g).reshape(u_n, -1))
            highs.append(np.minimum(ap - off_p, m * ap - off_g).reshape(u_n, -1))
        blocks.append(np.broadcast_to(np.eye(nx), (u_n, nx, nx)))
        lows.append(((lo - y1) / a).reshape(u_n, nx))
        highs.append(((hi - y1) / a).reshape(u_n, nx))
        b = np.minimum(self.min_separation + max(_FIRST_MARGIN * a, self._round), dist)  # (U, P)
        rel = y1[:, self._pi] - y1[:, self._pj]
        sep = np.zeros((u_n, n_pair, k_uav, 2))
        sep[:, np.arange(n_pair), self._pi] = normal
        sep[:, np.arange(n_pair), self._pj] = -normal
        sep = sep.reshape(u_n, n_pair, nx)
        sep_low = (b - (normal * rel).sum(-1)) / a
        tau = ((target - y1) / a).reshape(u_n, nx)
        x = np.zeros((u_n, nx))
        solved = np.zeros(u_n, dtype=bool)
        if self.speed_norm == "axis":
            x, solved = _project_box_rows(tau, lows[0], highs[0], sep, sep_low)
        g_all = np.concatenate([*blocks, sep], axis=1)
        lo_all = np.concatenate([*lows, sep_low], axis=1)
        hi_all = np.concatenate([*highs, np.full((u_n, n_pair), _INF)], axis=1)
        for u in np.flatnonzero(~solved).tolist():
            up, dn = np.isfinite(hi_all[u]), np.isfinite(lo_all[u])
            xu = _project_polyhedron(tau[u], np.concatenate([g_all[u][up], -g_all[u][dn]]),
                                     np.concatenate([hi_all[u][up], -lo_all[u][dn]]))
            if xu is not None:
                x[u], solved[u] = xu, True
        v = self._closed_form(p, (y1 + a * x.reshape(u_n, k_uav, 2) - p) / self.dt, m)
        return np.clip(p + v * self.dt, self._area_lo, self._area_hi), solved

    # ------------------------------------------------------------------ plan construction

    def _refine(self, plan: _Plan, grid: list[int]) -> _Plan:
        """The same path with knots at ``grid`` (and the plan's own knots) by linear interpolation."""
        togo = sorted(set(grid) | set(plan.togo), reverse=True)
        if len(togo) == len(plan.togo):
            return plan
        t = np.asarray(plan.togo, dtype=float)
        want = np.asarray(togo, dtype=float)
        # knot a: the last plan knot with togo >= want (plan.togo is decreasing)
        a = np.clip(np.searchsorted(-t, -want, side="right") - 1, 0, len(t) - 2)
        b = a + 1
        w = ((t[a] - want) / (t[a] - t[b]))[:, None, None]
        pos = plan.pos[a] + (plan.pos[b] - plan.pos[a]) * w
        exact = np.isin(want, t)
        idx = {m: n for n, m in enumerate(plan.togo)}
        for n in np.flatnonzero(exact):
            pos[n] = plan.pos[idx[togo[n]]]
        return _Plan(tuple(togo), pos, plan.block)

    def _repair(self, togo: tuple[int, ...], pos: np.ndarray) -> np.ndarray:
        """Make the knots exactly feasible per UAV: each knot clipped into the set allowed by the previous one.

        Knot ``n`` must be one segment of speed away from knot ``n - 1``, within ``togo[n]`` moves of the goal,
        and inside the area; this set is never empty when knot ``n - 1`` is feasible (the straight line to the
        goal passes through it). ``pos[0]`` (the current positions) and ``pos[-1]`` (the goals) are kept; a plan
        that is already feasible is returned unchanged.
        """
        out = np.array(pos, dtype=float)
        out[-1] = self.goals
        t = np.asarray(togo, dtype=float)
        lengths = (t[:-1] - t[1:]) * self._step  # (M,)
        reach = t[1:-1] * self._step  # (M - 1,)
        lo_a, hi_a, g, normals, ap = self._area_lo, self._area_hi, self.goals, self._normals, self._apothem
        axis = self.speed_norm == "axis"
        if axis:
            step = np.abs(out[1:] - out[:-1]) - lengths[:, None, None]
            gap = np.abs(out[1:-1] - g) - reach[:, None, None]
        else:
            step = (out[1:] - out[:-1]) @ normals.T - (lengths * ap)[:, None, None]
            gap = (out[1:-1] - g) @ normals.T - (reach * ap)[:, None, None]
        inside = np.all(out[1:-1] >= lo_a) and np.all(out[1:-1] <= hi_a)
        if np.all(step <= 0.0) and np.all(gap <= 0.0) and inside:
            return out
        if axis:
            # Python floats: for a few UAVs cheaper than numpy calls on (K, 2) arrays, with the same IEEE results.
            pts = out.tolist()
            goal, alo, ahi = g.tolist(), lo_a[0].tolist(), hi_a[0].tolist()
            for n, (ln, r) in enumerate(zip(lengths.tolist(), reach.tolist(), strict=False), start=1):
                prev, cur = pts[n - 1], pts[n]
                for k, (pk, gk) in enumerate(zip(prev, goal, strict=True)):
                    cur[k] = [min(max(cur[k][c], max(pk[c] - ln, gk[c] - r, alo[c])),
                                  min(pk[c] + ln, gk[c] + r, ahi[c])) for c in (0, 1)]
            return np.array(pts)
        for n in range(1, len(t) - 1):
            # in the frame of the previous knot (the step itself): the facet test's tolerance, 1e-12 of the offsets,
            # is then relative to the step, not to the coordinates (1e-12 of 50 m let a step end 7e-12 m outside
            # the disc at a vertex of the 16-gon)
            prev = out[n - 1]
            b = np.minimum(lengths[n - 1] * ap, (g - prev) @ normals.T + reach[n - 1] * ap)
            c = np.concatenate([b, hi_a - prev, prev - lo_a], axis=1)
            out[n] = prev + self._polygon_point(out[n] - prev, c)
        return out

    def _normals_of(self, pos: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Unit normals of the linearised separation per segment and pair, and the plan's distances there.

        ``n`` points to the point of the relative segment closest to the origin (so ``n^T r >= dist`` on the
        whole segment); where that point is the origin itself (an unseparated initial guess), ``n`` is
        perpendicular to the segment (or along x for a degenerate one).
        """
        rel = pos[..., self._pi, :] - pos[..., self._pj, :]
        closest, dist = _segment_closest(rel[:-1], rel[1:])
        tiny = 1e-9 * max(1.0, self.min_separation)
        ok = dist > tiny
        norm = np.hypot(closest[..., 0], closest[..., 1])
        n = closest / np.where(ok, norm, 1.0)[..., None]
        dr = rel[1:] - rel[:-1]
        perp = np.stack([-dr[..., 1], dr[..., 0]], axis=-1)
        pn = np.hypot(perp[..., 0], perp[..., 1])
        perp = np.where((pn > 0.0)[..., None], perp / np.where(pn > 0.0, pn, 1.0)[..., None], [1.0, 0.0])
        return np.where(ok[..., None], n, perp), dist

    def _solve(self, ref: _Plan, target: np.ndarray | None, slack: bool = False,
               trust: float = _INF) -> np.ndarray | None:
        """Solve the plan QP linearised around ``ref``; return the new knots ``(M + 1, K, 2)`` or ``None``.

        Variables: the displacements ``u = (x - ref) / (V_max dt)`` of the inner knots (the current positions and
        the goals are fixed), plus one slack per segment and pair when ``slack`` (the initial planner). Rows:
        per-segment speed (a box, or the polygon's POLYGON_SIDES / 2 two-sided rows), the area (intersected with
        ``|u| <= trust``), and the linearised separation at both ends of every segment. Objective: the first
        move's distance to ``target`` (or nothing) plus a small regularisation of the rest towards ``ref``
        (proximal weight and slack penalty when ``slack``). With ``slack = False`` ``u = 0`` is feasible.
        """
        k_uav = self.n_uavs
        a = self._step
        pos = ref.pos
        t = np.asarray(ref.togo, dtype=float)
        n_seg = len(t) - 1
        nk = n_seg - 1  # inner knots
        if nk < 1:
            return pos.copy()
        k2 = 2 * k_uav
        nx = nk * k2
        n_pair = len(self._pi)
        lengths = t[:-1] - t[1:]
        var = np.arange(nx).reshape(nk, k_uav, 2)
        steps = (pos[1:] - pos[:-1]) / a  # (M, K, 2)
        rows, cols, vals, lows, highs = [], [], [], [], []
        r0 = 0
        # --- speed
        if self.speed_norm == "axis":
            n_rows = n_seg * k2
            ridx = np.arange(n_rows).reshape(n_seg, k_uav, 2)
            rows += [ridx[:-1].ravel(), ridx[1:].ravel()]
            cols += [var.ravel(), var.ravel()]
            vals += [np.ones(nx), -np.ones(nx)]
            cap = np.repeat(lengths, k2)
            val = steps.ravel()
        else:
            nq = POLYGON_SIDES // 2
            nrm = self._normals[:nq]  # (Q, 2); the other half are their negatives
            n_rows = n_seg * k_uav * nq
            ridx = np.arange(n_rows).reshape(n_seg, k_uav, nq)
            shape = (nk, k_uav, nq, 2)
            for sl, sign in ((slice(None, -1), 1.0), (slice(1, None), -1.0)):
                rows.append(np.broadcast_to(ridx[sl][..., None], shape).ravel())
                cols.append(np.broadcast_to(var[:, :, None, :], shape).ravel())
                vals.append(np.broadcast_to(sign * nrm, shape).ravel())
            cap = np.repeat(lengths * self._apothem, k_uav * nq)
            val = (steps @ nrm.T).ravel()
        lows.append(-cap - val)
        highs.append(cap - val)
        togo = ref.togo
        width = n_rows // n_seg
        blocks = [(("v", togo[s], togo[s + 1]), width) for s in range(n_seg)]
        r0 += n_rows
        # --- area (and trust region) on every variable
        rows.append(r0 + np.arange(nx))
        cols.append(np.arange(nx))
        vals.append(np.ones(nx))
        inner = pos[1:-1]
        lows.append(np.maximum((self._area_lo - inner) / a, -trust).ravel())
        highs.append(np.minimum((self._area_hi - inner) / a, trust).ravel())
        blocks += [(("a", togo[s + 1]), k2) for s in range(nk)]
        r0 += nx
        # --- separation at both ends of every segment (the fixed ends need no row)
        normal, dist = self._normals_of(pos)  # (M, P, 2), (M, P)
        d_min = self.min_separation
        if slack:
            b = np.full_like(dist, d_min + _SEP_MARGIN * 2.0 * a)
        else:
            b = np.minimum(d_min + _SEP_MARGIN * a, dist)
        rel = pos[1:-1, self._pi] - pos[1:-1, self._pj]  # (nk, P, 2) at the inner knots
        n_slack = n_seg * n_pair if slack else 0
        slack_idx = nx + np.arange(n_slack).reshape(n_seg, n_pair) if slack else None
        for side, seg in enumerate((slice(None, -1), slice(1, None))):  # the segment ending / starting at a knot
            nrm_s = normal[seg]  # (nk, P, 2)
            blocks += [(("s", side, togo[s + side], togo[s + side + 1]), n_pair) for s in range(nk)]
            ridx = r0 + np.arange(nk * n_pair).reshape(nk, n_pair)
            shape = (nk, n_pair, 2)
            for who, sign in ((self._pi, 1.0), (self._pj, -1.0)):
                rows.append(np.broadcast_to(ridx[..., None], shape).ravel())
                cols.append(var[:, who, :].ravel())
                vals.append((sign * nrm_s).ravel())
            if slack_idx is not None:
                rows.append(ridx.ravel())
                cols.append(slack_idx[seg].ravel())
                vals.append(np.ones(nk * n_pair))
            lin = (nrm_s * rel).sum(-1)
            lows.append(((b[seg] - lin) / a).ravel())
            highs.append(np.full(nk * n_pair, _INF))
            r0 += nk * n_pair
        if slack_idx is not None:
            rows.append(r0 + np.arange(n_slack))
            cols.append(slack_idx.ravel())
            vals.append(np.ones(n_slack))
            lows.append(np.zeros(n_slack))
            highs.append(np.full(n_slack, _INF))
            r0 += n_slack
        n_var = nx + n_slack
        a_mat = sp.csc_matrix(
            (np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(r0, n_var)
        )
        weight = np.full(n_var, _SCP_PROX if slack else 0.0)
        q = np.zeros(n_var)
        if target is not None:
            weight[:k2] = 1.0
            q[:k2] = -2.0 * ((target - pos[1]) / a).ravel()
        if slack:
            weight[nx:] = 1e-6
            q[nx:] = _SCP_SLACK_WEIGHT
        p_mat = sp.diags(2.0 * weight, format="csc")
        if not slack:
            # Smoothness: sum over the segments after the first of |change of the displacement|^2 / length, so
            # that the deviation from the current plan fades out gradually (a plan the next slot's certificates
            # can follow); the first move itself is not regularised.
            inv_len = _REG_WEIGHT / lengths  # (M,)
            inv_len[0] = 0.0
            diag = np.repeat(inv_len[:-1] + inv_len[1:], k2)
            off = np.repeat(inv_len[1:-1], k2)
            idx = np.arange(nx - k2)
            band = sp.csc_matrix((-2.0 * off, (idx, idx + k2)), shape=(n_var, n_var))
            p_mat = (p_mat + sp.diags(2.0 * diag, format="csc") + band).tocsc()  # no slacks: n_var = nx
        lo = np.concatenate(lows)
        hi = np.concatenate(highs)
        # Dual warm start: the multipliers of the previous slot's rows with the same knots (u = 0, the plan
        # shifted by one slot, is the primal warm start). Without slacks the blocks cover all r0 rows.
        edges = np.cumsum([width for _, width in blocks])[:-1]
        y0 = np.zeros(r0)
        if not slack and self._duals:
            for (key, width), part in zip(blocks, np.split(y0, edges), strict=True):
                prev = self._duals.get(key)
                if prev is not None and prev.shape == (width,):
                    part[:] = prev
        try:
            solver = osqp.OSQP(algebra="builtin")
            solver.setup(p_mat, q, a_mat, lo, hi, **_OSQP_SETTINGS)
            solver.warm_start(x=np.zeros(n_var), y=y0)
            res = solver.solve(raise_error=False)
            status = str(res.info.status)
        except Exception:  # noqa: BLE001 - any solver failure: the caller falls back to the current plan
            return None
        if status not in _USABLE_STATUSES:
            return None
        u = np.asarray(res.x, dtype=float)[:nx]
        if u.shape != (nx,) or not np.isfinite(u).all():
            return None
        if not slack:
            y = np.asarray(res.y, dtype=float)
            if np.isfinite(y).all():
                self._duals = {key: part.copy() for (key, _), part in zip(blocks, np.split(y, edges), strict=True)}
        out = pos.copy()
        out[1:-1] += a * u.reshape(nk, k_uav, 2)
        return out

    def initial_plan(self, start: np.ndarray, n: int) -> _Plan | None:
        """A separated plan from ``start`` (``(K, 2)``, m) to the goals in ``n`` moves, or ``None`` if none found.

        The straight lines at constant speed if they are separated; otherwise a sequential convex programme:
        the plan QP with a slack on each linearised separation row, an L1 penalty on the slacks, a proximal
        term and a trust region, relinearised around each answer until the plan is separated. Results are
        remembered per ``(start, n)``. Returns ``None`` if the starts are not separated, a goal is out of reach
        or the iterations end without a separated plan.
        """
        p = np.array(start, dtype=float).reshape(self._shape)
        n = int(n)
        key = (p.tobytes(), n)
        if key in self._initial:
            return self._initial[key]
        plan = self._plan_from(p, n)
        if len(self._initial) >= _CACHE_SIZE:
            self._initial.pop(next(iter(self._initial)))
        self._initial[key] = plan
        return plan

    def _plan_from(self, p: np.ndarray, n: int) -> _Plan | None:
        """The uncached planner of :meth:`initial_plan`."""
        if n < 1 or not np.isfinite(p).all():
            return None
        if np.any(p < self._area_lo) or np.any(p > self._area_hi):
            return None
        rel = p[self._pi] - p[self._pj]
        if self._coupled and np.hypot(rel[:, 0], rel[:, 1]).min() < self.min_separation:
            return None
        if not self._steps_ok(p[None], self.goals[None], n)[0]:
            return None
        block = max(FINE_KNOTS, -(-n // COARSE_KNOTS))
        togo = tuple(_grid(n, block))
        w = (1.0 - np.asarray(togo, dtype=float) / n)[:, None, None]
        pos = p[None] + (self.goals - p)[None] * w
        pos[0] = p
        pos = self._repair(togo, pos)
        if not self._coupled or self._separated(pos):
            return _Plan(togo, pos, block)
        trust = 2.0 * self.min_separation / self._step + 2.0
        for _ in range(_SCP_ITERS):
            x = self._solve(_Plan(togo, pos, block), target=None, slack=True, trust=trust)
            if x is None:
                return None
            pos = self._repair(togo, x)
            if self._separated(pos):
                return _Plan(togo, pos, block)
        return None

    # ------------------------------------------------------------------ pickling

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self.__dict__.setdefault("_boxes", {})
        self.goals.setflags(write=False)


def project_copies(copies: Sequence[SafetyFilter], positions: np.ndarray, desired: np.ndarray, steps_left: int
                   ) -> BatchSafetyResult:
    """:meth:`SafetyFilter.project` for B copies of one filter configuration in one call.

    Args:
        copies: B filters built with the same arguments (copy i keeps its own plan and warm start; ``copies[0]``
            supplies the configuration).
        positions: ``(B, K, 2)`` current positions in m; desired: ``(B, K, 2)`` desired velocities in m/s (finite).
        steps_left: moves remaining including this one, the same for every copy.

    One UAV or ``d_min = 0``: the per-UAV closed form of every copy at once. Otherwise the stages of the module
    docstring, each over all copies still undecided: the closed form and its certificate, the first-move QP and
    its certificate, then per copy the plan QP (OSQP) and the fallback. Copy i's result is bit for bit what
    ``copies[i].project(positions[i], desired[i], steps_left)`` returns.

    Raises:
        ActionError: wrong shapes or non-finite values, or positions that admit no separated plan.
        ValueError: ``steps_left < 1``.
    """
    if len(copies) == 0:
        raise ActionError("copies: must hold at least one SafetyFilter (B >= 1)")
    f = copies[0]
    p = np.asarray(positions, dtype=float)
    d = np.asarray(desired, dtype=float)
    shape = (len(copies), *f._shape)
    if p.shape != shape or d.shape != shape:
        raise ActionError(f"positions and desired must have shape {shape}, got {p.shape} and {d.shape}")
    n = int(steps_left)
    if n < 1:
        raise ValueError(f"steps_left must be >= 1, got {steps_left!r}")
    if not (np.isfinite(d).all() and np.isfinite(p).all()):
        raise ActionError("positions and desired velocities must be finite")
    return project_checked(copies, p, d, n)


def project_checked(copies: Sequence[SafetyFilter], positions: np.ndarray, desired: np.ndarray, steps_left: int
                    ) -> BatchSafetyResult:
    """:func:`project_copies` on inputs already known to be right (float (B, K, 2), finite, ``steps_left >= 1``):
    the same projection without re-validating what its caller (the vector environment's own state and clipped
    actions) guarantees."""
    f = copies[0]
    if not f._coupled:
        return f._project_uncoupled(positions, desired, steps_left)
    return f._project_coupled(list(copies), positions, desired, steps_left)


def check_separable(scenario: Any) -> None:
    """Reject a scenario whose starts and ends admit no plan that keeps the UAVs ``min_separation_m`` apart.

    Args:
        scenario: a :class:`marl_isac.config.Scenario` (uses ``uavs[k].start_m / end_m``, ``n_slots``,
            ``v_max_mps``, ``dt_s``, ``speed_norm``, ``area_x_m``, ``area_y_m``, ``min_separation_m``).

    Raises:
        ConfigError: one line naming the UAVs' ``start_m`` / ``end_m`` and ``scenario.min_separation_m`` with
            their values: two starts or two ends closer than the separation, or no separated plan found by
            :meth:`SafetyFilter.initial_plan`.
    """
    k = len(scenario.uavs)
    d_min = float(scenario.min_separation_m)
    if k < 2 or d_min <= 0.0:
        return
    starts = np.array([u.start_m[:2] for u in scenario.uavs], dtype=float)
    ends = np.array([u.end_m[:2] for u in scenario.uavs], dtype=float)
    for key, pts in (("start_m", starts), ("end_m", ends)):
        close = _pair_closer_than(pts, d_min)
        if close is not None:
            i, j, dist = close
            raise ConfigError(
                f"uav[{i}].{key} = {pts[i].tolist()}, uav[{j}].{key} = {pts[j].tolist()}: {dist:g} m apart, "
                f"less than scenario.min_separation_m = {d_min:g}"
            )
    filt = SafetyFilter(
        n_uavs=k, v_max=scenario.v_max_mps, dt=scenario.dt_s, speed_norm=scenario.speed_norm,
        area_x=tuple(scenario.area_x_m), area_y=tuple(scenario.area_y_m), min_separation=d_min, goals=ends,
    )
    if filt.initial_plan(starts, int(scenario.n_slots)) is None:
        points = ", ".join(
            f"uav[{i}].start_m = {starts[i].tolist()} -> uav[{i}].end_m = {ends[i].tolist()}" for i in range(k)
        )
        raise ConfigError(
            f"{points}: no plan found that keeps every pair scenario.min_separation_m = {d_min:g} m apart within "
            f"{int(scenario.n_slots)} moves at scenario.v_max_mps = {scenario.v_max_mps:g} inside the area; move the "
            "start/end points apart, lengthen scenario.horizon_s or lower scenario.min_separation_m"
        )
