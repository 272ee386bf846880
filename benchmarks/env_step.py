"""Environment throughput: the vector environment at B copies against a loop over B single environments.

For each row (scenario, beamformer) and each batch size B, the benchmark steps ``VectorUavIsacEnv(num_envs=B)``
with seeded uniform random actions and, in the same run, a Python loop over B ``parallel_env`` copies given the
same kind of actions (the baseline a user would write without the batch axis; at most 64 copies, since its rate per
env-step does not depend on B). It prints aggregate env-steps per second
(B x slots / s) of both, and their ratio. Resets are not timed. CPU time of this process is reported beside the wall
clock: on a shared machine it is the steadier number, and the one compared with the issue's targets (last
column, :data:`TARGETS`). numpy's BLAS is pinned to one thread before numpy loads, as the CLI runs it (its threads
only slow the small batched eigh / solve of crb_fast and the safety filter), and torch is not involved.

Multi-target rows (``crb_fast``, the default beamformer of the multi-target scenarios) also print their rate as a
fraction of the same scenario's ``mrt`` row at the same B, measured in the same run (issue 21's targets: at least
0.5 at B = 64 and 0.25 at B = 1 for two_uav_two_target, 0.25, "within 4x", for the 3- and 8-UAV rows); they run at
B <= 64 (``--batch`` larger values are skipped for them: one slot of 1024 copies takes seconds) and their loop
baseline steps at most 4 single envs. ``--baseline DIR`` times every row a second time with the code of another
checkout DIR (a subprocess with DIR first on the path; the scenario files of this tree), printed beside.

    .venv/bin/python benchmarks/env_step.py                     # every row at B = 1, 64, 1024
    .venv/bin/python benchmarks/env_step.py --batch 1 64 --seconds 1
    .venv/bin/python benchmarks/env_step.py --batch 1 --repeat 5   # best of 5 (a shared machine's noise is one-sided)
    .venv/bin/python benchmarks/env_step.py --rows multi --baseline ../old   # multi-target rows, old code beside
    .venv/bin/python benchmarks/env_step.py --rows multi --batch 1 64 --no-loop --warm-starts none  # fast warm starts
"""

from __future__ import annotations

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import functools  # noqa: E402
import json  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from collections.abc import Callable  # noqa: E402
from dataclasses import dataclass  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from marl_isac.beamforming.base import WARM_STARTS  # noqa: E402
from marl_isac.envs.uav_isac import parallel_env  # noqa: E402
from marl_isac.envs.vector import VectorUavIsacEnv  # noqa: E402

ROWS: tuple[tuple[str, str], ...] = (
    ("paper", "exact"), ("three_uav", "exact"),
    ("two_uav_two_target", "mrt"), ("two_uav_two_target", "crb_fast"),
    ("three_uav_three_target", "mrt"), ("three_uav_three_target", "crb_fast"),
    ("eight_uav_three_target", "mrt"), ("eight_uav_three_target", "crb_fast"),
)
#: row groups for ``--rows``
GROUPS = {"all": ROWS, "single": ROWS[:2], "multi": ROWS[2:]}
#: rows whose beamformer is an iterative solver: B <= 64, at most 4 copies in the loop baseline
COSTLY = frozenset({"crb_fast"})
#: issue 21: a crb_fast row's rate as a fraction of the scenario's mrt row at the same B, (scenario, B) -> fraction
MRT_FRACTION: dict[tuple[str, int], float] = {
    ("two_uav_two_target", 64): 0.5, ("two_uav_two_target", 1): 0.25,
    ("three_uav_three_target", 1): 0.25, ("three_uav_three_target", 64): 0.25,
    ("eight_uav_three_target", 1): 0.25, ("eight_uav_three_target", 64): 0.25,
}
#: the issue's targets, aggregate env-steps per CPU second of the vector env: (scenario, B) -> steps/s
#: the vector env's rate targets (CPU env-steps/s); the former single-env target (paper, B = 1: 5,000) is no longer a
#: goal, the vector env being the fast path (issue 24)
TARGETS: dict[tuple[str, int], float] = {("paper", 1024): 300_000, ("three_uav", 1024): 50_000}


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


def bench_vector(scenario: str, beamformer: str, batch: int, seconds: float, seed: int = 0,
                 overrides: dict[str, object] | None = None) -> Timing:
    """The vector environment with B copies (``overrides``: scenario overrides, e.g. the beamformer's warm starts)."""
    env = VectorUavIsacEnv(scenario, batch, beamformer=beamformer, overrides=overrides)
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
    """A Python loop over B (at most :data:`LOOP_CAP`, 4 for :data:`COSTLY` rows) single environments with the same
    kind of actions."""
    batch = min(batch, 4 if beamformer in COSTLY else LOOP_CAP)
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


def _scenario_path(scenario: str) -> str:
    """The TOML file of a shipped scenario in this tree (a baseline checkout may predate the file)."""
    return str(Path(__file__).resolve().parents[1] / "envs" / f"{scenario}.toml")


def bench_baseline(tree: str, scenario: str, beamformer: str, batch: int, seconds: float) -> Timing:
    """:func:`bench_vector` run by the code of the checkout ``tree`` (a subprocess with it first on the path: ahead
    of the working directory, which ``python -c`` puts first and which is this checkout when run from its root)."""
    code = ("import json, pathlib, sys; tree = pathlib.Path(sys.argv[6]); sys.path[:0] = [str(tree), sys.argv[1]]; "
            "import marl_isac; assert pathlib.Path(marl_isac.__file__).resolve().is_relative_to(tree), "
            "marl_isac.__file__; import env_step as e; "
            "t = e.bench_vector(sys.argv[2], sys.argv[3], int(sys.argv[4]), float(sys.argv[5])); "
            "print(json.dumps([t.env_steps, t.wall_s, t.cpu_s]))")
    root = Path(tree).resolve()
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(root), str(Path(__file__).parent)])}
    out = subprocess.run([sys.executable, "-c", code, str(Path(__file__).parent), _scenario_path(scenario),
                          beamformer, str(batch), str(seconds), str(root)], env=env, capture_output=True, text=True,
                         check=True)
    return Timing(*json.loads(out.stdout.strip().splitlines()[-1]))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, nargs="+", default=[1, 64, 1024])
    parser.add_argument("--seconds", type=float, default=2.0, help="wall-clock budget per measurement")
    parser.add_argument("--repeat", type=int, default=1,
                        help="measurements per cell; the fastest (by CPU time) is reported")
    parser.add_argument("--rows", choices=sorted(GROUPS), default="all")
    parser.add_argument("--no-loop", action="store_true", help="skip the loop baseline")
    parser.add_argument("--baseline", metavar="DIR", help="also time every row with the code of checkout DIR")
    parser.add_argument("--warm-starts", choices=WARM_STARTS, default=None,
                        help="the crb_fast rows' [beamformer] warm_starts in this tree (default: the scenario's)")
    args = parser.parse_args()
    if args.repeat < 1:
        parser.error(f"--repeat = {args.repeat}: must be >= 1")

    def best(bench: Callable[..., Timing], scenario: str, beamformer: str, b: int) -> Timing:
        return max((bench(scenario, beamformer, b, args.seconds) for _ in range(args.repeat)),
                   key=lambda t: t.cpu_rate)

    print(f"{'scenario / beamformer':36s} {'B':>5s} {'vector steps/s':>15s} {'(cpu)':>10s} "
          f"{'loop (cpu)':>11s} {'vector/loop':>12s} {'baseline (cpu)':>15s} {'new/base':>9s} "
          f"{'vs mrt (cpu)':>13s} {'target (cpu)':>16s}")
    mrt: dict[tuple[str, int], float] = {}
    for scenario, beamformer in GROUPS[args.rows]:
        for b in args.batch:
            if beamformer in COSTLY and b > 64:
                continue
            warm = {"beamformer.warm_starts": args.warm_starts} if args.warm_starts and beamformer in COSTLY else None
            vec = best(functools.partial(bench_vector, overrides=warm), scenario, beamformer, b)
            cells = [f"{scenario + ' / ' + beamformer:36s} {b:5d} {vec.rate:15,.0f} {vec.cpu_rate:10,.0f}"]
            if args.no_loop:
                cells.append(f"{'-':>11s} {'-':>12s}")
            else:
                loop = best(bench_loop, scenario, beamformer, b)
                cells.append(f"{loop.cpu_rate:11,.0f} {vec.cpu_rate / loop.cpu_rate:11.1f}x")
            if args.baseline:
                base = max((bench_baseline(args.baseline, scenario, beamformer, b, args.seconds)
                            for _ in range(args.repeat)), key=lambda t: t.cpu_rate)
                cells.append(f"{base.cpu_rate:15,.0f} {vec.cpu_rate / base.cpu_rate:8.1f}x")
            else:
                cells.append(f"{'-':>15s} {'-':>9s}")
            if beamformer == "mrt":
                mrt[(scenario, b)] = vec.cpu_rate
            frac = vec.cpu_rate / mrt[(scenario, b)] if (scenario, b) in mrt and beamformer != "mrt" else None
            goal = MRT_FRACTION.get((scenario, b)) if beamformer in COSTLY else None
            cells.append(f"{'-' if frac is None else f'{frac:.3f}':>13s}")
            if goal is not None and frac is not None:
                cells.append(f"{f'>= {goal:g} ' + ('met' if frac >= goal else 'MISSED'):>16s}")
            else:
                cells.append(f"{_target(scenario, b, vec.cpu_rate):>16s}")
            print(" ".join(cells), flush=True)


if __name__ == "__main__":
    main()
