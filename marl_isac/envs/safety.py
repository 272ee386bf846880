"""Safety filter for the UAVs' velocity commands (docs/design.md §5, docs/safety.md).

Each slot, the K UAVs' desired velocities are projected onto a safe set: the closest velocities (in the
sum of squared Euclidean distances) that

* respect the speed limit ``V_max`` ("axis": ``|v_x|, |v_y| <= V_max``; "euclidean": ``||v|| <= V_max``),
* keep the final waypoint ``q_F`` reachable with the moves that remain after this one (constraint (7e)),
* keep every UAV inside the flight area, and
* keep the UAVs apart (``||p'_i - p'_j|| >= d_min``, linearised around the current positions).

The constraints act on the next position ``p' = p + v * dt``. For the "euclidean" norm the discs
(speed and reachability) are replaced by a regular polygon with :data:`POLYGON_SIDES` sides *inscribed* in
the disc, so the polygon constraint implies the disc constraint (the filter is slightly conservative: at
most a factor ``cos(pi / POLYGON_SIDES)`` ~ 0.981 of the radius is lost in the worst direction). The speed
polygon and the reachability polygons share their orientation, so the reachable set with ``m + 1`` moves
is exactly the reachable set with ``m`` moves plus one step of the speed polygon: a UAV that starts
feasible can always stay feasible (ignoring separation).

The separation constraint ``||p'_i - p'_j|| >= d_min`` is non-convex. It is replaced by the half-space
``n_ij^T (p'_i - p'_j) >= d_min`` with ``n_ij`` the unit vector from ``p_j`` to ``p_i``; by Cauchy-Schwarz
this implies the true separation. Only pairs currently closer than ``d_min + 4 V_max dt`` are constrained
(the others cannot get closer than ``d_min`` in one slot); the rows of the others are kept with an
infinite lower bound so that the QP structure is fixed.

The QP is built once and solved with OSQP; each slot only the vectors ``q, l, u`` and the values of the
separation rows are updated, and OSQP warm-starts from the previous slot's solution. The answer is then
made exactly feasible for the per-UAV constraints (clipped into the box for "axis"; projected exactly onto
the per-UAV polygon for "euclidean"), so these constraints hold to rounding error and not merely to OSQP's
tolerance. On the last move (``steps_left == 1``) every UAV is sent exactly to its goal.

Without separation the QP decouples into one projection per UAV, solved exactly in closed form: a clip
for "axis" (a box) and a small vertex/edge enumeration for "euclidean" (a convex polygon). With
``shortcut=True`` (the default) this closed form is tried first; when it also satisfies the linearised
separation rows it *is* the QP's optimum and OSQP is skipped (always so for K = 1, which for "axis" runs
scalar code in a few microseconds). OSQP solves the coupled cases, and every case with ``shortcut=False``.
If OSQP stalls from the warm start it is retried from a cold start, then with the desired velocities
shrunk radially to ``2 V_max`` (the answer is then exactly safe, but only close to the projection).

Status strings of :class:`SafetyResult`:

* ``"ok"``: the QP (or the exact clip) was solved with all constraints.
* ``"separation_relaxed"``: the QP with separation was infeasible (e.g. separation impossible together
  with reachability); it was solved again without the separation rows.
* ``"fallback"``: OSQP failed (an exception, no usable iterate, or an answer that fails the separation
  check); the closed-form per-UAV projection is returned, which respects speed, area and reachability
  exactly but ignores separation.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import osqp
import scipy.sparse as sp

from marl_isac.errors import ActionError, ConfigError

__all__ = ["POLYGON_SIDES", "SafetyFilter", "SafetyResult"]

POLYGON_SIDES = 16
"""Number of sides of the regular polygon inscribed in the speed and reachability discs ("euclidean")."""

_INF = math.inf
_OSQP_SETTINGS: dict[str, Any] = {
    "verbose": False,
    "eps_abs": 1e-9,
    "eps_rel": 1e-9,
    "eps_prim_inf": 1e-7,
    "eps_dual_inf": 1e-7,
    "max_iter": 4000,
    "rho": 0.1,
    "check_dualgap": False,  # the gap involves the +-1e30 "infinite" bounds and never closes
    "polishing": False,  # the C library prints a message when polishing finds no active set
    "warm_starting": True,
}
_OK_STATUSES = ("solved", "solved inaccurate")
_INFEASIBLE_STATUSES = ("primal infeasible", "primal infeasible inaccurate")
_STALLED_STATUSES = ("maximum iterations reached",)


@dataclass(frozen=True)
class SafetyResult:
    """The outcome of one projection.

    Attributes:
        velocity: ``(K, 2)`` safe velocities in m/s.
        correction: ``(K,)`` size of the safety projection ``||v_safe - v_desired||`` per UAV, m/s.
        status: ``"ok"``, ``"separation_relaxed"`` or ``"fallback"`` (see the module docstring).
        position: ``(K, 2)`` next positions ``p + v * dt`` in m, clipped into the flight area to remove
            the rounding of the sum; on the last move (``steps_left == 1``) they are exactly the goals.
    """

    velocity: np.ndarray
    correction: np.ndarray
    status: str
    position: np.ndarray


def _as_pair(value: Any, name: str) -> tuple[float, float]:
    """Validate a ``(low, high)`` interval with finite ``low < high``."""
    try:
        lo, hi = (float(x) for x in value)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{name} must be a pair (low, high) of numbers, got {value!r}") from exc
    if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
        raise ConfigError(f"{name} must be finite with low < high, got {value!r}")
    return lo, hi


class SafetyFilter:
    """Projects the K UAVs' desired velocities onto the safe set of one slot.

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
        shortcut: skip OSQP when the exact per-UAV projection (the QP without separation rows, solved in
            closed form) already satisfies the linearised separation rows, since it is then the QP's
            optimum; always so for K = 1. ``False`` runs OSQP on every move but the last (which is
            closed form), which is useful for testing that both give the same answer.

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
        for i in range(k):
            for j in range(i + 1, k):
                dist = float(np.hypot(*(g[i] - g[j])))
                if dist < min_separation:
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
        self._shape = (k, 2)
        self._area_lo = np.broadcast_to(area_lo, (k, 2)).copy()
        self._area_hi = np.broadcast_to(area_hi, (k, 2)).copy()
        self._pairs = [(i, j) for i in range(k) for j in range(i + 1, k)]
        # Pairs farther apart than this cannot violate the separation in one slot.
        self._pair_range = min_separation + 4.0 * v_max * dt
        self._qp_slack = 1e-8 * v_max

        # Polygon inscribed in the unit disc: vertices at angles 2*pi*n/N, facet normals half-way.
        n_sides = POLYGON_SIDES
        angles = (2.0 * np.arange(n_sides) + 1.0) * np.pi / n_sides
        self._normals = np.stack([np.cos(angles), np.sin(angles)], axis=1)  # (N, 2)
        self._apothem = math.cos(math.pi / n_sides)
        eye = np.eye(2)
        self._facet_normals = np.concatenate([self._normals, eye, -eye], axis=0)  # (M, 2)
        fn = self._facet_normals
        self._facet_perp = np.stack([-fn[:, 1], fn[:, 0]], axis=1)  # unit tangents of the facet lines
        det = fn[:, None, 0] * fn[None, :, 1] - fn[:, None, 1] * fn[None, :, 0]  # (M, M)
        self._crossing = np.abs(det) > 1e-9  # parallel lines do not intersect
        self._inv_det = np.where(self._crossing, 1.0 / np.where(self._crossing, det, 1.0), 0.0)

        self._goal0 = (float(g[0, 0]), float(g[0, 1]))
        self.shortcut = bool(shortcut)
        self._fast = k == 1 and speed_norm == "axis" and self.shortcut
        self._solver: osqp.OSQP | None = None
        if not self._fast:
            self._build_qp()

    # ------------------------------------------------------------------ QP structure

    def _build_qp(self) -> None:
        """Set up the OSQP problem once; later slots only update vectors and the separation values."""
        k, n_var = self.n_uavs, 2 * self.n_uavs
        rows: list[int] = []
        cols: list[int] = []
        vals: list[float] = []
        r = 0
        if self.speed_norm == "axis":
            # One row per velocity component: speed, reachability and area merge into one box.
            for c in range(n_var):
                rows.append(r)
                cols.append(c)
                vals.append(1.0)
                r += 1
        else:
            # Per UAV: N polygon rows (speed and reachability share the normals), then 2 area rows.
            for u in range(k):
                for a in self._normals:
                    rows += [r, r]
                    cols += [2 * u, 2 * u + 1]
                    vals += [float(a[0]), float(a[1])]
                    r += 1
            for c in range(n_var):
                rows.append(r)
                cols.append(c)
                vals.append(1.0)
                r += 1
        self._n_local_rows = r
        sep_start = len(vals)
        for i, j in self._pairs:
            rows += [r, r, r, r]
            cols += [2 * i, 2 * i + 1, 2 * j, 2 * j + 1]
            vals += [1.0, 1.0, -1.0, -1.0]  # placeholders, replaced each slot
            r += 1
        self._n_rows = r
        self._sep_slice = slice(sep_start, len(vals))
        self._coo_vals = np.array(vals, dtype=float)
        nnz = len(vals)
        ids = sp.csc_matrix((np.arange(1, nnz + 1, dtype=float), (rows, cols)), shape=(r, n_var))
        ids.sort_indices()
        self._csc_perm = ids.data.astype(np.int64) - 1  # CSC position -> COO entry
        a_mat = sp.csc_matrix((self._coo_vals[self._csc_perm], ids.indices, ids.indptr), shape=(r, n_var))
        p_mat = sp.csc_matrix(2.0 * sp.eye(n_var, format="csc"))
        self._l = np.full(r, -_INF)
        self._u = np.full(r, _INF)
        self._solver = osqp.OSQP()
        self._solver.setup(p_mat, np.zeros(n_var), a_mat, np.full(r, -1e30), np.full(r, 1e30), **_OSQP_SETTINGS)
        self._last_status = "unsolved"

    def reset(self) -> None:
        """Forget the warm start and OSQP's adapted step size (call at the start of an episode)."""
        if self._solver is not None:
            self._solver.warm_start(x=np.zeros(2 * self.n_uavs), y=np.zeros(self._n_rows))
            self._solver.update_settings(rho=_OSQP_SETTINGS["rho"])  # undo OSQP's adaptive rho

    # ------------------------------------------------------------------ helpers

    def _reach_radius(self, m: int) -> float:
        """Radius of the set of positions from which the goal is reachable with ``m`` moves."""
        return m * self.v_max * self.dt

    def _axis_bounds(self, p: np.ndarray, m: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Velocity bounds from the area and reachability (position boxes), and the speed bound."""
        radius = self._reach_radius(m)
        lo_pos = np.maximum(self._area_lo, self.goals - radius)
        hi_pos = np.minimum(self._area_hi, self.goals + radius)
        return (lo_pos - p) / self.dt, (hi_pos - p) / self.dt, lo_pos, hi_pos

    def _axis_clip(self, p: np.ndarray, d: np.ndarray, m: int) -> np.ndarray:
        """Exact projection onto the per-UAV box (the speed bound wins if the box is empty)."""
        lo_v, hi_v, _, _ = self._axis_bounds(p, m)
        v = np.minimum(np.maximum(d, lo_v), hi_v)
        return np.minimum(np.maximum(v, -self.v_max), self.v_max)

    def _poly_rows(self, p: np.ndarray, m: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Per-UAV constraints of the "euclidean" norm as ``normals @ v_k <= b[k]`` and area bounds.

        Returns ``b`` of shape ``(K, N)`` and the velocity area bounds ``lo_v, hi_v`` of shape ``(K, 2)``.
        """
        radius = self._reach_radius(m)
        offset = (p - self.goals) @ self._normals.T  # (K, N)
        b = np.minimum(self.v_max * self._apothem, (radius * self._apothem - offset) / self.dt)
        lo_v = (self._area_lo - p) / self.dt
        hi_v = (self._area_hi - p) / self.dt
        return b, lo_v, hi_v

    def _poly_project(self, p: np.ndarray, v: np.ndarray, m: int) -> np.ndarray:
        """Exact Euclidean projection of each ``v_k`` onto its per-UAV "euclidean" constraint set.

        The set is a convex polygon in the plane (speed and reachability facets, area bounds), so the
        projection is the closest feasible point among the projections of ``v_k`` onto the violated
        facet lines and the intersections of a violated line with any other line (the nearest point has
        an active constraint with a positive multiplier, which ``v_k`` violates). Feasibility is checked
        to 1e-12 (relative), so the answer satisfies the constraints to rounding error rather than to
        OSQP's tolerance. If the set is empty (an infeasible start) the candidate with the smallest
        worst violation is returned.
        """
        b, lo_v, hi_v = self._poly_rows(p, m)
        g = self._facet_normals  # (M, 2) unit rows: polygon normals, +e_x, +e_y, -e_x, -e_y
        c = np.concatenate([b, hi_v, -lo_v], axis=1)  # (K, M)
        tol = 1e-12 * (1.0 + np.abs(c))
        viol = v @ g.T - c  # (K, M)
        if np.all(viol <= tol):
            return v
        out = v.copy()
        for k in range(self.n_uavs):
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
                scale = max(1.0, float(np.abs(vk).max()))  # keeps the squares finite; same ordering
                dist2 = (((cand - vk) / scale) ** 2).sum(axis=1)
                out[k] = cand[np.argmin(np.where(feasible, dist2, _INF))]
            else:
                out[k] = cand[np.argmin(worst)]
        return np.minimum(np.maximum(out, lo_v), hi_v)  # the area rows exactly (vertex rounding)

    def _closed_form(self, p: np.ndarray, d: np.ndarray, m: int) -> np.ndarray:
        """Closed-form safe velocities ignoring separation (used as the fallback)."""
        if self.speed_norm == "axis":
            return self._axis_clip(p, d, m)
        return self._poly_project(p, d, m)

    def _finish(self, p: np.ndarray, d: np.ndarray, v: np.ndarray, m: int, status: str) -> SafetyResult:
        """Snap the last move onto the goals and assemble the result."""
        if m == 0:
            v = (self.goals - p) / self.dt
            if self.speed_norm == "axis":
                clipped = np.minimum(np.maximum(v, -self.v_max), self.v_max)
                reached = np.all(clipped == v, axis=1)
                v = clipped
            else:
                speed = np.hypot(v[:, 0], v[:, 1])
                reached = speed <= self.v_max * (1.0 + 1e-10)  # rounding of the polygon's vertices
                # Goal out of reach (only after an infeasible start): head for it at full speed.
                v = np.where(reached[:, None], v, v * (self.v_max / np.maximum(speed, 1e-300))[:, None])
            nxt = np.where(reached[:, None], self.goals, p + v * self.dt)
        else:
            # Clip away the rounding of p + v * dt (at most an ulp) so the area bound holds exactly.
            nxt = np.minimum(np.maximum(p + v * self.dt, self._area_lo), self._area_hi)
        corr = np.hypot(v[:, 0] - d[:, 0], v[:, 1] - d[:, 1])
        return SafetyResult(velocity=v, correction=corr, status=status, position=nxt)

    def _project_single_axis(self, p: np.ndarray, d: np.ndarray, m: int) -> SafetyResult:
        """Closed-form box projection for one UAV with the "axis" norm (scalar code, a few microseconds)."""
        ((px, py),) = p.tolist()
        ((dx, dy),) = d.tolist()
        if not (math.isfinite(px) and math.isfinite(py) and math.isfinite(dx) and math.isfinite(dy)):
            raise ActionError("positions and desired velocities must be finite")
        vmax, dt = self.v_max, self.dt
        gx, gy = self._goal0
        radius = m * vmax * dt
        lox, hix = max(self.area_x[0], gx - radius), min(self.area_x[1], gx + radius)
        loy, hiy = max(self.area_y[0], gy - radius), min(self.area_y[1], gy + radius)
        vx = min(max(min(max(dx, (lox - px) / dt), (hix - px) / dt), -vmax), vmax)
        vy = min(max(min(max(dy, (loy - py) / dt), (hiy - py) / dt), -vmax), vmax)
        nx = min(max(px + vx * dt, self.area_x[0]), self.area_x[1])
        ny = min(max(py + vy * dt, self.area_y[0]), self.area_y[1])
        if m == 0 and vx == (gx - px) / dt and vy == (gy - py) / dt:
            nx, ny = gx, gy  # the last move lands exactly on the goal
        return SafetyResult(
            velocity=np.array([[vx, vy]]),
            correction=np.array([math.hypot(vx - dx, vy - dy)]),
            status="ok",
            position=np.array([[nx, ny]]),
        )

    # ------------------------------------------------------------------ projection

    def project(self, positions: np.ndarray, desired: np.ndarray, steps_left: int) -> SafetyResult:
        """Project the desired velocities onto the safe set of this slot.

        Args:
            positions: ``(K, 2)`` current positions in m.
            desired: ``(K, 2)`` desired velocities in m/s (any finite values).
            steps_left: moves remaining including this one (``T_u`` on the first move, 1 on the last).

        Returns:
            The safe velocities, the size of the correction per UAV, a status, and the next positions.

        Raises:
            ActionError: if ``positions`` or ``desired`` have the wrong shape or non-finite values.
            ValueError: if ``steps_left < 1``.
        """
        p = np.asarray(positions, dtype=float)
        d = np.asarray(desired, dtype=float)
        if p.shape != self._shape or d.shape != self._shape:
            raise ActionError(f"positions and desired must have shape {self._shape}, got {p.shape} and {d.shape}")
        m = int(steps_left) - 1
        if m < 0:
            raise ValueError(f"steps_left must be >= 1, got {steps_left!r}")
        if self._fast:
            return self._project_single_axis(p, d, m)
        if not (np.isfinite(d).all() and np.isfinite(p).all()):
            raise ActionError("positions and desired velocities must be finite")
        if m == 0:
            return self._finish(p, d, d, m, "ok")
        if self.shortcut:
            # The per-UAV projection solves the QP without separation rows; if it also satisfies the
            # linearised separation rows it is the QP's optimum and OSQP is not needed.
            v = self._closed_form(p, d, m)
            if self._separation_holds(p, v):
                return self._finish(p, d, v, m, "ok")
        return self._solve_qp(p, d, m)

    def _separation_holds(self, p: np.ndarray, v: np.ndarray, slack: float = 0.0) -> bool:
        """Whether ``v`` satisfies every linearised separation row in range (to ``slack`` metres)."""
        nxt = p + v * self.dt
        for i, j in self._pairs:
            delta = p[i] - p[j]
            dist = math.hypot(float(delta[0]), float(delta[1]))
            if dist >= self._pair_range:
                continue
            if dist <= 1e-12:
                return False
            if float((nxt[i] - nxt[j]) @ delta) / dist < self.min_separation - slack:
                return False
        return True

    def _solve_qp(self, p: np.ndarray, d: np.ndarray, m: int) -> SafetyResult:
        """Update and solve the warm-started QP, with the relaxation and fallback paths."""
        k = self.n_uavs
        lo_local, hi_local = self._local_bounds(p, d, m)
        nl = self._n_local_rows
        # Loosen the per-UAV rows by a hair for OSQP: a UAV that must fly straight at full speed to make
        # its deadline has a single feasible velocity, and ADMM then stalls or wrongly reports the QP
        # infeasible. The exact per-UAV projection below removes the slack again.
        self._l[:nl] = lo_local - self._qp_slack
        self._u[:nl] = hi_local + self._qp_slack
        sep_active = self._update_separation(p)
        # OSQP needs a sane cost scale: desired speeds beyond 1e3 V_max are shrunk radially to it (this
        # changes the projection only for directions within ~1e-3 rad of a facet normal).
        speed = np.hypot(d[:, 0], d[:, 1])
        cap = 1e3 * self.v_max
        d_qp = d * np.minimum(1.0, cap / np.maximum(speed, 1e-300))[:, None] if np.any(speed > cap) else d
        q = -2.0 * d_qp.reshape(-1)
        status = "ok"
        # Attempts: warm start; if ADMM stalls (a poor warm start, huge desired velocities), a cold start;
        # then the desired velocities shrunk radially to 2 V_max (a slightly suboptimal, still exactly safe
        # answer). A stalled iterate is kept as a candidate: it is made exactly feasible per UAV and
        # accepted if it passes the separation check below.
        shrink = np.minimum(1.0, 2.0 * self.v_max / np.maximum(speed, 1e-300))
        attempts = (q, q, -2.0 * (d * shrink[:, None]).reshape(-1))
        x: np.ndarray | None = None
        for n_try, q_try in enumerate(attempts):
            if n_try > 0:
                self.reset()
            x_try = self._run_osqp(q_try, a_values=self._coo_vals[self._csc_perm] if n_try == 0 else None)
            if x_try is not None:
                x = x_try
            if self._last_status == "solved" or self._last_status in _INFEASIBLE_STATUSES:
                break
            if self._last_status == "error":
                x = None
                break
        if x is None and sep_active and self._last_status in _INFEASIBLE_STATUSES:
            self._l[nl:] = -_INF
            x = self._run_osqp(q)
            status = "separation_relaxed"
        if x is not None:
            v = x.reshape(k, 2)
            if self.speed_norm == "axis":
                v = np.minimum(np.maximum(v, lo_local.reshape(k, 2)), hi_local.reshape(k, 2))
            else:
                v = self._poly_project(p, v, m)
            if status == "separation_relaxed" or self._separation_holds(p, v, slack=2e-7 * self.min_separation):
                return self._finish(p, d, v, m, status)
        # OSQP failed: the exact per-UAV projection ignoring separation (still the QP's optimum when it
        # happens to satisfy the separation rows).
        return self._finish(p, d, self._closed_form(p, d, m), m, "fallback")

    def _local_bounds(self, p: np.ndarray, d: np.ndarray, m: int) -> tuple[np.ndarray, np.ndarray]:
        """Bounds ``l, u`` of the per-UAV rows (never crossing, so OSQP always accepts them)."""
        if self.speed_norm == "axis":
            lo_v, hi_v, _, _ = self._axis_bounds(p, m)
            lo = np.maximum(lo_v, -self.v_max)
            hi = np.minimum(hi_v, self.v_max)
            bad = lo > hi  # infeasible start: pin to the best-effort clip
            if bad.any():
                pin = self._axis_clip(p, d, m)
                lo = np.where(bad, pin, lo)
                hi = np.where(bad, pin, hi)
            return lo.reshape(-1), hi.reshape(-1)
        b, lo_v, hi_v = self._poly_rows(p, m)
        lo = np.concatenate([np.full(b.size, -_INF), lo_v.reshape(-1)])
        hi = np.concatenate([b.reshape(-1), hi_v.reshape(-1)])
        return lo, hi

    def _update_separation(self, p: np.ndarray) -> bool:
        """Linearise the separation of each pair around ``p``; return whether any pair is active."""
        nl = self._n_local_rows
        vals = self._coo_vals[self._sep_slice].reshape(-1, 4)
        active = False
        for r, (i, j) in enumerate(self._pairs):
            delta = p[i] - p[j]
            dist = math.hypot(float(delta[0]), float(delta[1]))
            if dist > 1e-12:
                n = delta / dist
            else:  # coincident: separate along the goals' direction (or x)
                gd = self.goals[i] - self.goals[j]
                gn = math.hypot(float(gd[0]), float(gd[1]))
                n = gd / gn if gn > 1e-12 else np.array([1.0, 0.0])
            vals[r, :2] = self.dt * n
            vals[r, 2:] = -self.dt * n
            if dist < self._pair_range:
                self._l[nl + r] = self.min_separation - float(n @ delta)
                active = True
            else:
                self._l[nl + r] = -_INF
        self._coo_vals[self._sep_slice] = vals.reshape(-1)
        return active

    def _run_osqp(self, q: np.ndarray, a_values: np.ndarray | None = None) -> np.ndarray | None:
        """Update the QP and solve it; return the iterate or ``None`` (status in ``_last_status``).

        The iterate is returned for a solved, inaccurate or stalled (iteration limit) run; the caller
        checks ``_last_status`` and verifies the answer.
        """
        solver = self._solver
        assert solver is not None
        self._last_status = "error"
        try:
            if a_values is not None and self._pairs:
                solver.update(q=q, l=self._l, u=self._u, Ax=a_values)
            else:
                solver.update(q=q, l=self._l, u=self._u)
            res = solver.solve(raise_error=False)
            self._last_status = str(res.info.status)
        except Exception:  # any solver failure falls back to the closed form
            return None
        if self._last_status not in _OK_STATUSES + _STALLED_STATUSES:
            return None
        x = np.asarray(res.x, dtype=float)
        if x.shape != (2 * self.n_uavs,) or not np.isfinite(x).all():
            self._last_status = "non-finite"
            return None
        return x.copy()
