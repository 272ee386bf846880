"""Environment step throughput against a raw-physics baseline measured in the same run.

Each row steps a ``UavIsacEnv`` (``parallel_env``) and, beside it, computes the same slots by direct calls
(:meth:`SafetyFilter.project`, the move, :meth:`Scene.draw_scatter` and :meth:`Scene.slot`) with the same actions
and fading seeds, so ``ratio`` = env time / raw time is the cost of the PettingZoo API (action checks, rewards,
observations, infos) on top of the physics. Resets are not timed.

    .venv/bin/python benchmarks/env_step.py                  # all rows, default budgets
    .venv/bin/python benchmarks/env_step.py --steps 5000 --seconds 2 --policy random

A later row (for example "recorder on") is one more :class:`Row` with an ``on_step`` callable, see :func:`rows`.
"""

from __future__ import annotations

import argparse
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from marl_isac.beamforming import make_beamformer
from marl_isac.envs.uav_isac import UavIsacEnv, parallel_env

#: ``on_step(env, step_output)`` is called after every timed env step (step_output = what ``env.step`` returned).
OnStep = Callable[[UavIsacEnv, tuple], None]


@dataclass(frozen=True)
class Row:
    """One benchmark row: a scenario, a beamformer, an optional per-step hook and a step budget."""

    label: str
    scenario: str
    beamformer: str
    max_steps: int | None = None  # caps --steps (the SDR rows are slow)
    on_step: OnStep | None = None


@dataclass(frozen=True)
class Timing:
    """Steps run, the wall-clock seconds they took and the CPU seconds of this thread (resets excluded).

    On a loaded machine the wall clock also counts the time the process waited for a core; the thread's CPU time
    does not, so ``cpu_us`` is the steadier number there.
    """

    steps: int
    seconds: float
    cpu_seconds: float = float("nan")

    @property
    def cpu_us(self) -> float:
        """Mean CPU time of one step in microseconds."""
        return 1e6 * self.cpu_seconds / max(self.steps, 1)

    @property
    def per_step_us(self) -> float:
        """Mean cost of one step in microseconds."""
        return 1e6 * self.seconds / max(self.steps, 1)

    @property
    def steps_per_s(self) -> float:
        """Throughput."""
        return self.steps / self.seconds if self.seconds > 0 else float("inf")


def make_actions(env: UavIsacEnv, policy: str, n: int, seed: int = 0) -> list[dict[str, np.ndarray]]:
    """``n`` action dicts for the UAV agents (the BS keeps its fixed beam): the straight line q_I -> q_F, or random.

    The straight line (benchmarks 2 and 3) is a constant velocity (q_F - q_I) / (N * dt), so its actions are
    precomputed and the policy costs nothing in the timing.
    """
    k = env.n_uavs
    dim = env.action_space(env.uav_agents[0]).shape[0]
    if policy == "straight":
        v = (env.goal[:, :2] - env.start[:, :2]) / (env.n_slots * env.dt) / env.v_max
        a = np.zeros((k, dim), dtype=np.float32)
        a[:, :2] = np.clip(v, -1.0, 1.0)
        if dim == 3:
            a[:, 2] = 1.0
        acts = np.broadcast_to(a, (n, k, dim))
    elif policy == "random":
        acts = np.random.default_rng(seed).uniform(-1.0, 1.0, (n, k, dim)).astype(np.float32)
    else:
        raise ValueError(f"policy = {policy!r}: must be 'straight' or 'random'")
    return [{agent: acts[i, j] for j, agent in enumerate(env.uav_agents)} for i in range(n)]


def time_env(
    env: UavIsacEnv, actions: list[dict[str, np.ndarray]], steps: int, seconds: float, on_step: OnStep | None = None
) -> Timing:
    """Step ``env`` up to ``steps`` times (or until ``seconds`` have passed); reset (untimed) at every horizon."""
    env.reset(seed=0)
    episode = 0
    done = 0
    spent = 0.0
    cpu_spent = 0.0
    perf, cpu = time.perf_counter, time.thread_time
    while done < steps and spent < seconds:
        if not env.agents:
            episode += 1
            env.reset(seed=episode)
        c0 = cpu()
        t0 = perf()
        out = env.step(actions[env.n_slots - env.steps_left])
        if on_step is not None:
            on_step(env, out)
        spent += perf() - t0
        cpu_spent += cpu() - c0
        done += 1
    return Timing(done, spent, cpu_spent)


def time_raw(env: UavIsacEnv, actions: list[dict[str, np.ndarray]], steps: int, seconds: float) -> Timing:
    """The same slots as :func:`time_env` by direct calls: safety projection, move, fading draw, ``Scene.slot``.

    Uses the environment's scene, safety filter and beamformer objects (not its step); the fading comes from a
    generator seeded like the environment's, so the raw loop evaluates the same physics.
    """
    scene, safety, bf = env.scene, env.safety, env.beamformer
    agents = env.uav_agents
    v_max, dt, n_slots = env.v_max, env.dt, env.n_slots
    goal_xy = env.goal[:, :2]
    vel = [np.stack([np.clip(a[ag][:2].astype(float), -1.0, 1.0) * v_max for ag in agents]) for a in actions]
    power = None
    if env.agent_power:
        power = [np.array([(float(a[ag][2]) + 1.0) / 2.0 * p for ag, p in zip(agents, scene.p_max, strict=True)])
                 for a in actions]
    done = 0
    spent = 0.0
    episode = -1
    t = n_slots
    cpu_spent = 0.0
    perf, cpu = time.perf_counter, time.thread_time
    pos = env.start.copy()
    rng = np.random.default_rng(0)
    while done < steps and spent < seconds:
        if t >= n_slots:
            episode += 1
            rng = np.random.default_rng(episode)
            safety.reset()
            pos = env.start.copy()
            scene.slot(pos, scene.draw_scatter(rng), bf)
            t = 0
        c0 = cpu()
        t0 = perf()
        steps_left = n_slots - t
        res = safety.project(pos[:, :2], vel[t], steps_left)
        pos[:, :2] = pos[:, :2] + res.velocity * dt
        if steps_left == 1:
            pos[:, :2] = goal_xy
        scene.slot(pos, scene.draw_scatter(rng), bf, power=None if power is None else power[t])
        spent += perf() - t0
        cpu_spent += cpu() - c0
        t += 1
        done += 1
    return Timing(done, spent, cpu_spent)


class RerunHook:
    """``on_step`` of the "recorder on" row: a :class:`marl_isac.viz.rerun.RerunRecorder` saving to a temp .rrd.

    Created on first use (so rows that are not run write nothing, and the warm-up pays the set-up). Its default
    batched flushes (every 8 episodes) fall inside the timed steps; the rerun-sdk's encoder/writer threads run
    beside them, so compare the CPU columns too.
    """

    def __init__(self) -> None:
        self.recorder: Any = None

    def __call__(self, env: UavIsacEnv, out: tuple) -> None:
        if self.recorder is None:
            import atexit
            import tempfile

            from marl_isac.viz.rerun import RerunRecorder

            tmp = tempfile.TemporaryDirectory(prefix="env_step_rerun_")
            self.recorder = RerunRecorder(f"{tmp.name}/bench.rrd")
            atexit.register(tmp.cleanup)
            atexit.register(self.recorder.close)
        self.recorder.on_step(env, {}, out[1], out[4])


def rows() -> list[Row]:
    """The table's rows. Add e.g. ``Row("paper / exact, recorder on", "paper", "exact", on_step=recorder)``."""
    return [
        Row("paper / exact", "paper", "exact"),
        Row("paper exact + Rerun recorder", "paper", "exact", on_step=RerunHook()),
        Row("paper / sdr", "paper", "sdr", max_steps=30),
        Row("three_uav / exact", "envs/three_uav.toml", "exact"),
        Row("three_uav / mrt", "envs/three_uav.toml", "mrt"),
    ]


def run_row(row: Row, steps: int, seconds: float, policy: str, repeat: int = 3) -> dict[str, Any]:
    """Measure one row: env and raw baseline with the same actions, interleaved ``repeat`` times.

    The fastest repeat of each is kept (as ``timeit`` does): on a shared machine the minimum is the least
    disturbed estimate. Returns the table's fields.
    """
    n = steps if row.max_steps is None else min(steps, row.max_steps)
    env = parallel_env(row.scenario, beamformer=make_beamformer(row.beamformer))
    actions = make_actions(env, policy, env.n_slots)
    time_raw(env, actions, min(n, 50), seconds)  # warm-up (imports, solver set-up, caches)
    time_env(env, actions, min(n, 50), seconds, row.on_step)
    raws, apis = [], []
    for _ in range(max(repeat, 1)):
        raws.append(time_raw(env, actions, n, seconds / repeat))
        apis.append(time_env(env, actions, n, seconds / repeat, row.on_step))
    raw = min(raws, key=lambda t: t.per_step_us)
    api = min(apis, key=lambda t: t.per_step_us)
    return {"row": row.label, "env": api, "raw": raw, "ratio": api.per_step_us / raw.per_step_us}


def main(argv: list[str] | None = None) -> None:
    """Print the table (wall-clock throughput; the CPU columns are this thread's CPU time per step)."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--steps", type=int, default=20000, help="steps per measurement (SDR rows are capped)")
    parser.add_argument("--seconds", type=float, default=3.0,
                        help="time limit per row and side (split over the repeats)")
    parser.add_argument("--repeat", type=int, default=3, help="interleaved repeats; the fastest is reported")
    parser.add_argument("--policy", choices=("straight", "random"), default="straight")
    parser.add_argument("--only", default=None, help="run only rows whose label contains this text")
    args = parser.parse_args(argv)
    warnings.simplefilter("ignore", UserWarning)  # cvxpy's "solution may be inaccurate" on some SDR slots
    header = f"{'row':<28} {'steps':>6} {'env steps/s':>12} {'env us/step':>12} {'raw steps/s':>12} " \
             f"{'raw us/step':>12} {'env/raw':>8} {'env cpu us':>11} {'raw cpu us':>11} {'cpu env/raw':>12}"
    print(header)
    print("-" * len(header))
    for row in rows():
        if args.only is not None and args.only not in row.label:
            continue
        r = run_row(row, args.steps, args.seconds, args.policy, args.repeat)
        e, w = r["env"], r["raw"]
        print(f"{r['row']:<28} {e.steps:>6} {e.steps_per_s:>12,.0f} {e.per_step_us:>12.1f} {w.steps_per_s:>12,.0f} "
              f"{w.per_step_us:>12.1f} {r['ratio']:>8.2f} {e.cpu_us:>11.1f} {w.cpu_us:>11.1f} "
              f"{e.cpu_us / w.cpu_us:>12.2f}", flush=True)


if __name__ == "__main__":
    main()
