"""Environment throughput: the vector environment at B copies against a loop over B single environments.

For each row (scenario, beamformer) and each batch size B, the benchmark steps ``VectorUavIsacEnv(num_envs=B)``
with seeded uniform random actions and, in the same run, a Python loop over B ``parallel_env`` copies given the
same kind of actions (the baseline a user would write without the batch axis; at most 64 copies, since its rate per
env-step does not depend on B). It prints aggregate env-steps per second
(B x slots / s) of both, and their ratio. Resets are not timed. CPU time of this process is reported beside the wall
clock: on a shared machine it is the steadier number, and the one compared with the issue's targets (last
column, :data:`TARGETS`). One intra-op thread (numpy's BLAS is not used on these
shapes, and torch is not involved).

    .venv/bin/python benchmarks/env_step.py                     # the three rows at B = 1, 64, 1024
    .venv/bin/python benchmarks/env_step.py --batch 1 64 --seconds 1
    .venv/bin/python benchmarks/env_step.py --batch 1 --repeat 5   # best of 5 (a shared machine's noise is one-sided)
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from marl_isac.envs.uav_isac import parallel_env
from marl_isac.envs.vector import VectorUavIsacEnv

ROWS: tuple[tuple[str, str], ...] = (("paper", "exact"), ("three_uav", "exact"), ("two_uav_two_target", "mrt"))
#: the issue's targets, aggregate env-steps per CPU second of the vector env: (scenario, B) -> steps/s
TARGETS: dict[tuple[str, int], float] = {("paper", 1): 5_000, ("paper", 1024): 300_000, ("three_uav", 1024): 50_000}


@dataclass(frozen=True)
class Timing:
    """Env-steps run (copies x slots), wall and CPU seconds."""

    env_steps: int
    wall_s: float
    cpu_s: float

    @property
    def rate(self) -> float:
        """Aggregate env-steps per wall second."""
        return self.env_steps / self.wall_s

    @property
    def cpu_rate(self) -> float:
        """Aggregate env-steps per CPU second."""
        return self.env_steps / self.cpu_s


def _timed(step: Callable[[], None], reset: Callable[[], None], n_slots: int, copies: int, seconds: float,
           ) -> Timing:
    """Run whole episodes of ``step`` until ``seconds`` of wall time have passed (at least one episode)."""
    wall = cpu = 0.0
    steps = 0
    while wall < seconds or steps == 0:
        reset()
        w0, c0 = time.perf_counter(), time.process_time()
        for _ in range(n_slots):
            step()
        wall += time.perf_counter() - w0
        cpu += time.process_time() - c0
        steps += n_slots * copies
    return Timing(steps, wall, cpu)


def bench_vector(scenario: str, beamformer: str, batch: int, seconds: float, seed: int = 0) -> Timing:
    """The vector environment with B copies."""
    env = VectorUavIsacEnv(scenario, batch, beamformer=beamformer)
    rng = np.random.default_rng(seed)
    shapes = {a: (batch, *env.action_space(a).shape) for a in env.possible_agents}
    lows = {a: env.action_space(a).low for a in env.possible_agents}

    def step() -> None:
        env.step({a: rng.uniform(lows[a], 1.0, size=s).astype(np.float32) for a, s in shapes.items()})

    return _timed(step, lambda: env.reset(seed=seed), env.n_slots, batch, seconds)


#: the loop baseline steps at most this many single envs: its env-steps per second do not depend on B (each copy
#: costs the same), and a whole episode of 1024 single envs would take minutes
LOOP_CAP = 64


def bench_loop(scenario: str, beamformer: str, batch: int, seconds: float, seed: int = 0) -> Timing:
    """A Python loop over B (at most :data:`LOOP_CAP`) single environments with the same kind of actions."""
    batch = min(batch, LOOP_CAP)
    envs = [parallel_env(scenario, beamformer=beamformer) for _ in range(batch)]
    rng = np.random.default_rng(seed)
    env0 = envs[0]
    shapes = {a: (batch, *env0.action_space(a).shape) for a in env0.possible_agents}
    lows = {a: env0.action_space(a).low for a in env0.possible_agents}

    def step() -> None:
        acts = {a: rng.uniform(lows[a], 1.0, size=s).astype(np.float32) for a, s in shapes.items()}
        for i, e in enumerate(envs):
            e.step({a: v[i] for a, v in acts.items()})

    def reset() -> None:
        for i, e in enumerate(envs):
            e.reset(seed=seed + i)

    return _timed(step, reset, env0.n_slots, batch, seconds)


def _target(scenario: str, batch: int, cpu_rate: float) -> str:
    """The issue's target for this row, and whether the CPU rate meets it ("" where there is none)."""
    goal = TARGETS.get((scenario, batch))
    return "" if goal is None else f"{goal:,.0f} {'met' if cpu_rate >= goal else 'MISSED'}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, nargs="+", default=[1, 64, 1024])
    parser.add_argument("--seconds", type=float, default=2.0, help="wall-clock budget per measurement")
    parser.add_argument("--repeat", type=int, default=1,
                        help="measurements per cell; the fastest (by CPU time) is reported")
    args = parser.parse_args()
    if args.repeat < 1:
        parser.error(f"--repeat = {args.repeat}: must be >= 1")

    def best(bench: Callable[..., Timing], scenario: str, beamformer: str, b: int) -> Timing:
        return max((bench(scenario, beamformer, b, args.seconds) for _ in range(args.repeat)),
                   key=lambda t: t.cpu_rate)

    print(f"{'scenario / beamformer':32s} {'B':>5s} {'vector steps/s':>15s} {'(cpu)':>10s} "
          f"{'loop steps/s':>13s} {'(cpu)':>10s} {'vector/loop':>12s} {'target (cpu)':>14s}")
    for scenario, beamformer in ROWS:
        for b in args.batch:
            vec = best(bench_vector, scenario, beamformer, b)
            loop = best(bench_loop, scenario, beamformer, b)
            print(f"{scenario + ' / ' + beamformer:32s} {b:5d} {vec.rate:15,.0f} {vec.cpu_rate:10,.0f} "
                  f"{loop.rate:13,.0f} {loop.cpu_rate:10,.0f} {vec.cpu_rate / loop.cpu_rate:11.1f}x "
                  f"{_target(scenario, b, vec.cpu_rate):>14s}", flush=True)


if __name__ == "__main__":
    main()
