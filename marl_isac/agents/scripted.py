"""Scripted policies: straight line (benchmarks 2 and 3), hover at a point, follow a given path, fixed BS beam, and the
per-slot BS oracle."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from marl_isac.agents.policy import AgentContext
from marl_isac.config import MAX_COORD_M


def _reach(delta: np.ndarray, ctx: AgentContext) -> float:
    """Distance in the norm of the speed bound (max-axis for "axis", Euclidean otherwise)."""
    return float(np.max(np.abs(delta)) if ctx.speed_norm == "axis" else np.linalg.norm(delta))


def _limit(v: np.ndarray, ctx: AgentContext) -> np.ndarray:
    """Scale a velocity (m/s) into the speed bound, keeping its direction."""
    n = _reach(v, ctx)
    return v if n <= ctx.v_max else v * (ctx.v_max / n)


def _action(velocity: np.ndarray, ctx: AgentContext, power_fraction: float) -> np.ndarray:
    a = np.clip(velocity / ctx.v_max, -1.0, 1.0)
    if ctx.action_dim == 3:
        a = np.append(a, 2.0 * power_fraction - 1.0)
    return a.astype(np.float32)


class StraightLine:
    """Constant velocity from q_I to q_F over T_u: v = (q_F - q) / (steps left * dt); the shortest path."""

    def __init__(self, power_fraction: float = 1.0) -> None:
        if not 0.0 <= power_fraction <= 1.0:
            raise ValueError(f"power_fraction = {power_fraction}: must lie in [0, 1]")
        self.power_fraction = power_fraction

    def act(self, obs: np.ndarray, ctx: AgentContext, deterministic: bool = True) -> np.ndarray:
        """Head for q_F at the speed that arrives exactly at the horizon."""
        v = (ctx.goal - ctx.position) / (max(ctx.steps_left, 1) * ctx.dt)
        return _action(_limit(v, ctx), ctx, self.power_fraction)


class HoverAt:
    """Fly to a point at full speed, wait there, and leave just in time to reach q_F at T_u."""

    def __init__(self, point: Sequence[float], power_fraction: float = 1.0) -> None:
        p = np.asarray(point, dtype=float)
        if p.shape != (2,) or not np.all(np.isfinite(p)):
            raise ValueError(f"hover point = {point!r}: must be two finite numbers X,Y in metres")
        self.point = p
        self.power_fraction = power_fraction

    def act(self, obs: np.ndarray, ctx: AgentContext, deterministic: bool = True) -> np.ndarray:
        """Move toward the hover point while q_F stays reachable afterwards, else toward q_F."""
        step = ctx.v_max * ctx.dt
        toward = _limit((self.point - ctx.position) / ctx.dt, ctx)
        nxt = ctx.position + toward * ctx.dt
        if _reach(ctx.goal - nxt, ctx) <= (ctx.steps_left - 1) * step + 1e-9:
            return _action(toward, ctx, self.power_fraction)
        return _action(_limit((ctx.goal - ctx.position) / ctx.dt, ctx), ctx, self.power_fraction)


class FollowPath:
    """Follow a given sequence of N_u positions (N_u, 2), e.g. the oracle's optimal path."""

    def __init__(self, path: np.ndarray, power_fraction: float = 1.0) -> None:
        p = np.asarray(path, dtype=float)
        if p.ndim != 2 or p.shape[1] != 2 or not np.all(np.isfinite(p)):
            raise ValueError(f"path has shape {p.shape}: must be (N_u, 2) finite positions in metres")
        self.path = p
        self.power_fraction = power_fraction

    def act(self, obs: np.ndarray, ctx: AgentContext, deterministic: bool = True) -> np.ndarray:
        """Velocity to the path's next waypoint."""
        n = ctx.n_slots - ctx.steps_left
        nxt = self.path[min(n + 1, len(self.path) - 1)]
        return _action(_limit((nxt - ctx.position) / ctx.dt, ctx), ctx, self.power_fraction)


class FixedBeam:
    """The BS's scripted policy: a constant beam parameter rho (1 = the paper's sensing beam).

    Under ``bs.beam = "leak"`` / ``"oracle"`` (the context carries the BS's :class:`~marl_isac.bs_action.BsActionRule`)
    rho is the power share of the sensing direction: the action is the leak 1 - rho with equal target weights
    (rho = 1: all zeros, the fixed beam exactly)."""

    def __init__(self, rho: float = 1.0) -> None:
        if not 0.0 <= rho <= 1.0:
            raise ValueError(f"rho = {rho}: must lie in [0, 1]")
        self.rho = rho

    def act(self, obs: np.ndarray, ctx: AgentContext | None = None, deterministic: bool = True) -> np.ndarray:
        """Return [rho] (the leak action of 1 - rho under "leak" / "oracle")."""
        rule = None if ctx is None else ctx.bs_rule
        if rule is not None:
            return rule.action(leak=1.0 - self.rho).astype(np.float32)
        return np.array([self.rho], dtype=np.float32)


class BsOracle:
    """The per-slot BS oracle as the BS's scripted policy (``--agent bs=bs_oracle``): the beam is searched inside every
    slot (:meth:`marl_isac.scene.Scene.oracle_action`: the leak / split with the lowest CRB given the slot's positions,
    fading and UAV beamformer response), which ``bs.beam = "oracle"`` makes the environment do; this policy proposes
    the fixed beam (all zeros), one of the oracle's candidates. In any other beam rule it refuses to act: it would
    silently be a fixed beam."""

    def act(self, obs: np.ndarray, ctx: AgentContext | None = None, deterministic: bool = True) -> np.ndarray:
        """The fixed-beam proposal (n,) zeros; ValueError unless the environment runs ``bs.beam = "oracle"``."""
        rule = None if ctx is None else ctx.bs_rule
        if rule is None or not rule.oracle:
            raise ValueError("the BS oracle (kind = 'bs_oracle') searches the beam inside the slot: it needs "
                             "bs.beam = 'oracle' (--set bs.beam=oracle)")
        return np.zeros(rule.dim, dtype=np.float32)


def parse_policy(spec: str) -> StraightLine | HoverAt:
    """A UAV policy from a CLI string: ``straight_line`` or ``hover_at X,Y``/``hover_at:X,Y``."""
    text = spec.strip()
    if text == "straight_line":
        return StraightLine()
    if text.startswith("hover_at"):
        rest = text[len("hover_at"):].strip(" :=")
        try:
            x, y = (float(v) for v in rest.split(","))
        except ValueError:
            raise ValueError(f"--policy {spec!r}: hover_at needs a point, e.g. 'hover_at 35,25'") from None
        if not all(math.isfinite(v) and abs(v) <= MAX_COORD_M for v in (x, y)):
            raise ValueError(f"--policy {spec!r}: the point must be finite with |x|, |y| <= {MAX_COORD_M:g} m "
                             "(the bound of scenario coordinates)")
        return HoverAt((x, y))
    raise ValueError(f"--policy {spec!r}: must be 'straight_line' or 'hover_at X,Y'")
