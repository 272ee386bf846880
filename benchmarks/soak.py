"""Soak test of the environment: random, bang-bang and adversarial actions over every scenario and beamformer.

Every ``envs/*.toml`` is stepped with every beamformer it supports (``exact`` needs one target and one CU; ``sdr``
is slow and gets :data:`SDR_SHARE` of the steps of the others) for a total of ``--steps`` environment steps
(default 1e6), cycling per episode through the action policies of :data:`POLICIES`:

* ``collide``: each UAV at full speed (1e300) towards its nearest other UAV;
* ``random``: uniform in the action box; ``bang``: every component +-1e300 (clipped to +-1 by the env);
* ``edge``: each UAV at full speed towards its nearest corner of the flight area;
* ``swap``: each UAV towards another UAV's final waypoint; ``away``: away from its own final waypoint;
* ``mixed``: one of the above drawn per slot.

After every step it checks what the safety filter promises: no NaN / inf in observations, rewards or numeric infos;
the speed bound of the scenario's norm; the flight area; the separation of every pair along the whole straight
move of the slot; and at the end of every episode the arrival at q_F (constraint (7e)). It prints one row per
scenario x beamformer:

    steps  episodes  nan/inf  speed+ (m/s)  area+ (m)  arrival (m)  min sep (m)  d_min  projected  fallback  wall s

``speed+`` and ``area+`` are the largest excesses over the bound (<= 0 is a pass), ``arrival`` the largest distance
to q_F after the last move, ``min sep`` the smallest distance of any pair (along the moves), ``projected`` /
``fallback`` the safety statuses seen (see :mod:`marl_isac.safety`).

    .venv/bin/python benchmarks/soak.py                    # 1e6 steps (about half an hour)
    .venv/bin/python benchmarks/soak.py --steps 5000       # a short version
    .venv/bin/python benchmarks/soak.py --only two_uav --beamformers exact,mrt
    .venv/bin/python benchmarks/soak.py --batch 64 --steps 200000   # the batched filter of the vector env
"""

from __future__ import annotations

import argparse
import math
import sys
import time
import warnings
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from marl_isac.beamforming import BEAMFORMER_KINDS, make_beamformer
from marl_isac.config import ENVS_DIR, load_scenario
from marl_isac.envs.uav_isac import UavIsacEnv
from marl_isac.envs.vector import VectorUavIsacEnv
from marl_isac.safety import SEPARATION_TOL_M
from marl_isac.status import SafetyStatus

#: share of a beamformer's steps that ``sdr`` gets (one SDR slot costs tens of milliseconds)
SDR_SHARE = 0.01
#: rounding allowed on the speed bound (relative to V_max) before a step counts as a violation (the area, the
#: arrival and, up to SEPARATION_TOL_M, the separation are checked exactly)
SPEED_RTOL = 1e-12
#: magnitude of the bang-bang and adversarial commands (the env clips them to the action box)
HUGE = 1e300

#: a policy maps the env (its positions and goals) to (K, 2) move commands in units of V_max (the env clips them)
Policy = Callable[[UavIsacEnv, np.random.Generator], np.ndarray]


def _nearest_other(pos: np.ndarray) -> np.ndarray:
    """(K, 2) direction from each UAV to its nearest other UAV (unit-free)."""
    diff = pos[None, :, :] - pos[:, None, :]  # [i, j] = p_j - p_i
    dist = np.hypot(diff[..., 0], diff[..., 1])
    np.fill_diagonal(dist, np.inf)
    return diff[np.arange(len(pos)), np.argmin(dist, axis=1)]


def _toward(direction: np.ndarray) -> np.ndarray:
    """Full-speed command (+-HUGE per component, 0 where the direction is 0)."""
    return np.sign(direction) * HUGE


POLICIES: dict[str, Policy] = {  # "collide" first: a pair's first episode already makes separation bind
    "collide": lambda env, rng: _toward(_nearest_other(env.positions[:, :2])) if env.n_uavs > 1
    else rng.choice([-HUGE, HUGE], (1, 2)),
    "random": lambda env, rng: rng.uniform(-1.0, 1.0, (env.n_uavs, 2)),
    "bang": lambda env, rng: rng.choice([-HUGE, HUGE], (env.n_uavs, 2)),
    "edge": lambda env, rng: np.where(
        env.positions[:, :2] - np.array([np.mean(env.scenario.area_x_m), np.mean(env.scenario.area_y_m)]) < 0.0,
        -HUGE, HUGE),  # toward the nearest edges of the flight area
    "swap": lambda env, rng: _toward(np.roll(env.goal[:, :2], 1, axis=0) - env.positions[:, :2]),
    "away": lambda env, rng: _toward(env.positions[:, :2] - env.goal[:, :2]),
}
POLICIES["mixed"] = lambda env, rng: POLICIES[str(rng.choice(list(POLICIES)))](env, rng)


@dataclass
class SoakRow:
    """Accumulated checks of one scenario x beamformer."""

    scenario: str
    beamformer: str
    min_separation: float
    v_max: float
    steps: int = 0
    episodes: int = 0
    nonfinite: int = 0
    speed_excess: float = -math.inf
    area_excess: float = -math.inf
    arrival_error: float = -math.inf
    min_sep: float = math.inf
    statuses: dict[str, int] = field(default_factory=dict)
    wall_s: float = 0.0

    @property
    def violations(self) -> int:
        """Number of failed checks (0 for a pass)."""
        return int(self.nonfinite > 0) + int(self.speed_excess > SPEED_RTOL * self.v_max) + int(
            self.area_excess > 0.0) + int(self.arrival_error > 0.0) + int(
            self.min_sep < self.min_separation - SEPARATION_TOL_M)


def _count_nonfinite(obj: object) -> int:
    """Non-finite numbers in nested dicts / arrays / floats (strings and booleans are skipped)."""
    if isinstance(obj, dict):
        return sum(_count_nonfinite(v) for v in obj.values())
    if isinstance(obj, (list, tuple)):
        return sum(_count_nonfinite(v) for v in obj)
    if isinstance(obj, np.ndarray):
        return int(np.size(obj) - np.count_nonzero(np.isfinite(obj))) if obj.dtype.kind in "fc" else 0
    if isinstance(obj, (float, np.floating)):
        return int(not math.isfinite(obj))
    return 0


def _pair_distance_along(prev: np.ndarray, cur: np.ndarray) -> float:
    """Smallest pairwise distance along the straight moves ``prev -> cur`` ((K, 2) each), m."""
    best = math.inf
    k = len(cur)
    for i in range(k):
        for j in range(i + 1, k):
            r0 = prev[i] - prev[j]
            dr = (cur[i] - cur[j]) - r0
            den = float(dr @ dr)
            s = min(max(-float(r0 @ dr) / den, 0.0), 1.0) if den > 0.0 else 0.0
            best = min(best, float(np.hypot(*(r0 + s * dr))), float(np.hypot(*r0)), float(np.hypot(*(r0 + dr))))
    return best


def _actions(env: UavIsacEnv, move: np.ndarray, rng: np.random.Generator) -> dict[str, np.ndarray]:
    """The env's action dict: the (K, 2) move commands (in units of V_max, unclipped), a random AN power where the
    agent sets it, and a random BS beam parameter."""
    dim = env.action_space(env.uav_agents[0]).shape[0]
    acts = {}
    for k, agent in enumerate(env.uav_agents):
        a = np.empty(dim)
        a[:2] = move[k]
        if dim == 3:
            a[2] = rng.uniform(-1.0, 1.0)
        acts[agent] = a
    acts["bs_0"] = rng.uniform(0.0, 1.0, 1)
    return acts


def soak_pair(env: UavIsacEnv, row: SoakRow, steps: int, seed: int) -> SoakRow:
    """Step ``env`` for ``steps`` steps (whole episodes while they fit), cycling the policies; update ``row``."""
    s = env.scenario
    rng = np.random.default_rng(seed)
    names = list(POLICIES)
    lo = np.array([s.area_x_m[0], s.area_y_m[0]])
    hi = np.array([s.area_x_m[1], s.area_y_m[1]])
    t0 = time.perf_counter()
    done = 0
    episode = row.episodes
    while done < steps:
        policy = POLICIES[names[episode % len(names)]]
        obs, infos = env.reset(seed=seed + episode)
        row.nonfinite += _count_nonfinite(obs) + _count_nonfinite(infos)
        prev = env.positions[:, :2]
        while env.agents and done < steps:
            obs, rewards, _, _, infos = env.step(_actions(env, policy(env, rng), rng))
            done += 1
            row.steps += 1
            row.nonfinite += _count_nonfinite(obs) + _count_nonfinite(rewards) + _count_nonfinite(infos)
            cur = env.positions[:, :2]
            move = cur - prev
            speed = np.abs(move).max(axis=1) if s.speed_norm == "axis" else np.hypot(move[:, 0], move[:, 1])
            row.speed_excess = max(row.speed_excess, float(speed.max()) / s.dt_s - s.v_max_mps)
            row.area_excess = max(row.area_excess, float(np.max(lo - cur)), float(np.max(cur - hi)))
            if env.n_uavs > 1:
                row.min_sep = min(row.min_sep, _pair_distance_along(prev, cur))
            status = SafetyStatus(int(infos[env.uav_agents[0]]["safety_status"])).name.lower()
            row.statuses[status] = row.statuses.get(status, 0) + 1
            prev = cur
        if not env.agents:
            row.episodes += 1
            row.arrival_error = max(row.arrival_error, float(np.abs(env.positions - env.goal).max()))
        episode += 1
    row.wall_s += time.perf_counter() - t0
    return row


@dataclass(frozen=True)
class CopyView:
    """What the policies read of one copy of a vector env (the attributes of :class:`UavIsacEnv` they use)."""

    positions: np.ndarray  # (K, 3) m
    n_uavs: int
    scenario: object
    goal: np.ndarray  # (K, 3) m


def soak_vector(env: VectorUavIsacEnv, row: SoakRow, steps: int, seed: int) -> SoakRow:
    """:func:`soak_pair` for the B copies of a vector env (``steps`` env-steps in all, whole batched slots): copy i
    follows policy ``(episode + i) mod 7``; the same checks per copy, the statuses counted per copy."""
    s = env.scenario
    b = env.num_envs
    rng = np.random.default_rng(seed)
    names = list(POLICIES)
    lo = np.array([s.area_x_m[0], s.area_y_m[0]])
    hi = np.array([s.area_x_m[1], s.area_y_m[1]])
    dim = env.action_space(env.uav_agents[0]).shape[0]
    t0 = time.perf_counter()
    done = 0
    episode = row.episodes
    while done < steps:
        policies = [POLICIES[names[(episode + i) % len(names)]] for i in range(b)]
        obs, infos = env.reset(seed=seed + episode)
        row.nonfinite += _count_nonfinite(obs) + _count_nonfinite(infos)
        prev = env.current.pos[..., :2].copy()
        while not env.done and done < steps:
            pos = env.current.pos
            move = np.stack([pol(CopyView(pos[i], env.n_uavs, s, env.goal), rng) for i, pol in enumerate(policies)])
            acts = {}
            for k, agent in enumerate(env.uav_agents):
                a = np.empty((b, dim))
                a[:, :2] = move[:, k]
                if dim == 3:
                    a[:, 2] = rng.uniform(-1.0, 1.0, b)
                acts[agent] = a
            acts["bs_0"] = rng.uniform(0.0, 1.0, (b, 1))
            obs, rewards, _, _, infos = env.step(acts)
            done += b
            row.steps += b
            row.nonfinite += _count_nonfinite(obs) + _count_nonfinite(rewards) + _count_nonfinite(infos)
            cur = env.current.pos[..., :2]
            step = cur - prev
            speed = np.abs(step).max(axis=-1) if s.speed_norm == "axis" else np.hypot(step[..., 0], step[..., 1])
            row.speed_excess = max(row.speed_excess, float(speed.max()) / s.dt_s - s.v_max_mps)
            row.area_excess = max(row.area_excess, float(np.max(lo - cur)), float(np.max(cur - hi)))
            if env.n_uavs > 1:
                row.min_sep = min(row.min_sep, *(_pair_distance_along(prev[i], cur[i]) for i in range(b)))
            for code, count in zip(*np.unique(env.current.safety, return_counts=True), strict=True):
                status = SafetyStatus(int(code)).name.lower()
                row.statuses[status] = row.statuses.get(status, 0) + int(count)
            prev = cur.copy()
        if env.done:
            row.episodes += b
            row.arrival_error = max(row.arrival_error, float(np.abs(env.current.pos - env.goal).max()))
        episode += 1
    row.wall_s += time.perf_counter() - t0
    return row


def supported(scenario: Path, kind: str) -> UavIsacEnv | None:
    """The env of ``scenario`` with beamformer ``kind``, or ``None`` if the beamformer does not apply to it."""
    bf = make_beamformer(kind)
    s = load_scenario(scenario)
    if any(most is not None and have > most
           for have, most in ((s.n_targets, bf.max_targets), (s.n_cus, bf.max_cus))):  # declared limits
        return None
    env = UavIsacEnv(s, beamformer=bf)
    env.reset(seed=0)
    return env


def soak(total_steps: int, *, seed: int = 0, scenarios: Iterable[Path] | None = None,
         beamformers: Sequence[str] = BEAMFORMER_KINDS, sdr_share: float = SDR_SHARE,
         report: Callable[[SoakRow], None] | None = None, batch: int = 1) -> list[SoakRow]:
    """Run the soak; ``total_steps`` is split evenly over the supported pairs (``sdr`` gets ``sdr_share`` of a
    share, at least one step). Returns one :class:`SoakRow` per pair; ``report`` is called as each finishes.
    ``batch`` > 1 steps a :class:`VectorUavIsacEnv` of that many copies instead of one env (:func:`soak_vector`)."""
    paths = sorted(ENVS_DIR.glob("*.toml")) if scenarios is None else [Path(p) for p in scenarios]
    pairs = [(p, kind, env) for p in paths for kind in beamformers if (env := supported(p, kind)) is not None]
    weights = [sdr_share if kind == "sdr" else 1.0 for _, kind, _ in pairs]
    unit = total_steps / max(sum(weights), 1e-300)
    rows = []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # cvxpy's "solution may be inaccurate" on some SDR slots
        for n, ((path, kind, env), w) in enumerate(zip(pairs, weights, strict=True)):
            row = SoakRow(path.stem, kind, env.scenario.min_separation_m, env.scenario.v_max_mps)
            steps = max(1, round(unit * w))
            if batch > 1:
                soak_vector(VectorUavIsacEnv(env.scenario, batch, beamformer=kind), row, steps, seed=seed + 1000 * n)
            else:
                soak_pair(env, row, steps, seed=seed + 1000 * n)
            rows.append(row)
            if report is not None:
                report(row)
    return rows


HEADER = (f"{'scenario':<20} {'beamformer':<10} {'steps':>8} {'episodes':>8} {'nan/inf':>7} {'speed+ m/s':>11} "
          f"{'area+ m':>9} {'arrival m':>9} {'min sep m':>12} {'d_min':>6} {'projected':>9} {'fallback':>8} "
          f"{'wall s':>8}")


def format_row(r: SoakRow) -> str:
    """One line of the table."""
    sep = f"{r.min_sep:12.9f}" if math.isfinite(r.min_sep) else f"{'-':>12}"
    arrival = f"{r.arrival_error:9.2e}" if r.episodes else f"{'-':>9}"
    return (f"{r.scenario:<20} {r.beamformer:<10} {r.steps:>8} {r.episodes:>8} {r.nonfinite:>7} "
            f"{r.speed_excess:11.2e} {r.area_excess:9.2e} {arrival} {sep} {r.min_separation:6g} "
            f"{r.statuses.get('projected', 0):>9} {r.statuses.get('fallback', 0):>8} {r.wall_s:8.1f}")


def main(argv: list[str] | None = None) -> int:
    """Print the table; exit status 1 if any check failed."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--steps", type=int, default=1_000_000, help="total env steps over all rows (default 1e6)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--only", default=None, help="run only scenarios whose file name contains this text")
    parser.add_argument("--beamformers", default=",".join(BEAMFORMER_KINDS),
                        help=f"comma-separated subset of {','.join(BEAMFORMER_KINDS)}")
    parser.add_argument("--sdr-share", type=float, default=SDR_SHARE, help="share of a row's steps for sdr")
    parser.add_argument("--batch", type=int, default=1,
                        help="step B copies of a VectorUavIsacEnv (the batched safety filter) instead of one env")
    args = parser.parse_args(argv)
    if args.steps < 1:
        parser.error(f"--steps = {args.steps}: must be >= 1")
    if args.batch < 1:
        parser.error(f"--batch = {args.batch}: must be >= 1")
    kinds = [k for k in args.beamformers.split(",") if k]
    bad = [k for k in kinds if k not in BEAMFORMER_KINDS]
    if bad:
        parser.error(f"--beamformers: unknown {bad}; allowed {','.join(BEAMFORMER_KINDS)}")
    paths = [p for p in sorted(ENVS_DIR.glob("*.toml")) if args.only is None or args.only in p.stem]
    print(HEADER)
    print("-" * len(HEADER), flush=True)
    t0 = time.perf_counter()
    rows = soak(args.steps, seed=args.seed, scenarios=paths, beamformers=kinds, sdr_share=args.sdr_share,
                report=lambda r: print(format_row(r), flush=True), batch=args.batch)
    total = sum(r.steps for r in rows)
    failed = [f"{r.scenario}/{r.beamformer}" for r in rows if r.violations]
    print("-" * len(HEADER))
    print(f"{total} steps in {time.perf_counter() - t0:.1f} s; "
          f"{'all checks passed' if not failed else 'FAILED: ' + ', '.join(failed)}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
