"""Wall time of the trajectory oracles: the single-UAV DP on ``paper`` and the best-response DP on ``two_uav``.

Rows, each against a baseline measured in the same run (interleaved, best of ``--repeats``; CPU time of the process):

* ``paper`` single-UAV oracle (spacing 1 m, ``--n-fading`` samples, default 64) at several chunk sizes of the cost
  grid (complex (position, sample, UAV, antenna) entries per :meth:`Scene.slot` call); the baseline is 2^21, the
  chunk before it was tuned; "agree" is the largest relative difference of the expected CRB to the baseline's.
* ``two_uav`` best-response oracle (spacing 1 m, ``--n-fading-multi`` samples, default 64): as configured (the
  default chunk, the ``exact`` bisection at 64 halvings) against chunk 2^21 with the env's 80 halvings; the
  sweeps, the objective and whether the two found the same paths.

* with ``--two-target K [K ...]``: the best-response DP of the study's two-target setting (``two_uav_two_target``
  with the study's fleets for K = 1, 2, 3: q_I -> q_F straight up 60 m in 60 slots; ``crb_fast``, spacing 1 m,
  ``--n-fading-two`` samples, default 16, at most 3 sweeps), once per K and ``--warm-starts`` mode of the beamformer
  (default ``structured none``, the first the baseline), its CPU time, sweeps and whether it found the baseline's
  paths (issue 21: at most 10 minutes of CPU with 16 samples for every K <= 3; the study's two-target setting runs
  ``none``).

Run: ``.venv/bin/python benchmarks/oracle.py [--repeats N] [--n-fading S] [--n-fading-multi S] [--skip-multi]
[--two-target 1 2 3] [--n-fading-two S] [--warm-starts structured none]``. numpy's BLAS is pinned to one thread
before numpy loads.
"""

from __future__ import annotations

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

import marl_isac.agents.oracle as oracle  # noqa: E402
from marl_isac.agents.oracle_multi import best_response_oracle  # noqa: E402
from marl_isac.beamforming.base import WARM_STARTS  # noqa: E402
from marl_isac.beamforming.exact import ExactBeamformer  # noqa: E402
from marl_isac.config import load_scenario, scenario_from_dict, scenario_to_dict  # noqa: E402

#: the study's two-target fleets (marl_isac/presets/studies/multi.toml, setting two_targets): K -> [(q_I, q_F)]
TWO_TARGET_FLEETS = {1: [((30.0, 0.0), (30.0, 60.0))], 2: [((20.0, 0.0), (20.0, 60.0)), ((40.0, 0.0), (40.0, 60.0))],
                     3: [((15.0, 0.0), (15.0, 60.0)), ((30.0, 0.0), (30.0, 60.0)), ((45.0, 0.0), (45.0, 60.0))]}

BASELINE_CHUNK = 1 << 21
CHUNKS = (1 << 14, 1 << 15, 1 << 16, 1 << 17, 1 << 18, BASELINE_CHUNK)


def timed(fn, chunk: int):
    """(CPU s of this process, result) of fn() with the oracle's chunk size set to ``chunk``.

    CPU time, not wall time: on a shared machine the wall time mostly measures the other processes (numpy runs
    these kernels on one thread, so the two agree on a quiet machine)."""
    saved = oracle.CHUNK_ENTRIES
    oracle.CHUNK_ENTRIES = chunk
    try:
        t0 = time.process_time()
        out = fn()
        return time.process_time() - t0, out
    finally:
        oracle.CHUNK_ENTRIES = saved


def single_rows(n_fading: int, repeats: int) -> list[str]:
    paper = load_scenario("paper")

    def run():
        return oracle.optimal_trajectory(paper, spacing=1.0, n_fading=n_fading)

    best = {c: np.inf for c in CHUNKS}
    value = {}
    for _ in range(repeats):
        for c in CHUNKS:
            wall, res = timed(run, c)
            best[c] = min(best[c], wall)
            value[c] = res.crb_time_avg
    rows = []
    for c in CHUNKS:
        mark = " (baseline)" if c == BASELINE_CHUNK else (" (default)" if c == oracle.CHUNK_ENTRIES else "")
        rows.append(f"| paper single-UAV | chunk 2^{int(np.log2(c))}{mark} | {best[c] * 1e3:8.1f} ms | "
                    f"{best[BASELINE_CHUNK] / best[c]:5.2f} | {abs(value[c] / value[BASELINE_CHUNK] - 1):.1e} |")
    return rows


def multi_rows(n_fading: int, repeats: int) -> list[str]:
    two = load_scenario("two_uav")
    cases = {
        "chunk 2^21, exact 80 halvings (baseline)": (BASELINE_CHUNK, ExactBeamformer()),
        f"chunk 2^{int(np.log2(oracle.CHUNK_ENTRIES))}, exact 64 halvings (default)": (oracle.CHUNK_ENTRIES, None),
    }
    best = dict.fromkeys(cases, np.inf)
    result = {}
    for _ in range(repeats):
        for name, (chunk, bf) in cases.items():
            wall, res = timed(lambda bf=bf: best_response_oracle(two, spacing=1.0, n_fading=n_fading, beamformer=bf),
                              chunk)
            best[name] = min(best[name], wall)
            result[name] = res
    base = next(iter(cases))
    rows = []
    for name in cases:
        r = result[name]
        same = np.array_equal(r.paths, result[base].paths)
        rows.append(f"| two_uav best response | {name} | {best[name]:8.2f} s | {best[base] / best[name]:5.2f} | "
                    f"{abs(r.expected_objective / result[base].expected_objective - 1):.1e} |")
        rows.append(f"|   | sweeps {r.sweeps}, converged {r.converged}, J {r.expected_objective:.4e} rad^2, "
                    f"history {', '.join(f'{h:.4e}' for h in r.history)}, same paths as baseline: {same} | | | |")
    return rows


def two_target_rows(uavs: list[int], n_fading: int, warm_starts: list[str]) -> list[str]:
    """The study's two-target best responses (module docstring), one row per K and ``beamformer.warm_starts``
    mode; the first mode is the baseline of the speed-up, the agreement and the paths' comparison."""
    base = scenario_to_dict(load_scenario("two_uav_two_target"))
    rows = []
    for k in uavs:
        d = dict(base)
        d["uav"] = [{**base["uav"][0], "start_m": list(q_i), "end_m": list(q_f)} for q_i, q_f in TWO_TARGET_FLEETS[k]]
        first = None
        for mode in warm_starts:
            d["beamformer"] = {**base["beamformer"], "warm_starts": mode}
            t0 = time.process_time()
            res = best_response_oracle(scenario_from_dict(d), spacing=1.0, n_fading=n_fading, seed=0, max_sweeps=3)
            cpu = time.process_time() - t0
            first = first or (cpu, res)
            same = np.array_equal(res.paths, first[1].paths)
            rows.append(f"| two-target best response, K = {k}, {n_fading} samples | crb_fast warm_starts = {mode}, "
                        f"{res.sweeps} sweep(s), {'converged' if res.converged else 'not converged'}, "
                        f"J = {res.expected_objective:.6e}, same paths as {warm_starts[0]}: {same}, "
                        f"{'within' if cpu <= 600 else 'OVER'} 600 s | {cpu:.1f} s | {first[0] / cpu:5.2f} | "
                        f"{abs(res.expected_objective / first[1].expected_objective - 1):.1e} |")
    return rows


def main() -> None:
    """Print the table."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3, help="timings per row (best kept), interleaved")
    parser.add_argument("--n-fading", type=int, default=64, help="fading samples of the single-UAV oracle")
    parser.add_argument("--n-fading-multi", type=int, default=64, help="fading samples of the best response")
    parser.add_argument("--skip-multi", action="store_true", help="only the single-UAV rows")
    parser.add_argument("--two-target", type=int, nargs="*", default=[], choices=(1, 2, 3), metavar="K",
                        help="also the study's two-target best responses at these K")
    parser.add_argument("--n-fading-two", type=int, default=16, help="fading samples of the two-target rows")
    parser.add_argument("--warm-starts", nargs="+", default=["structured", "none"], choices=WARM_STARTS,
                        help="crb_fast warm_starts modes of the two-target rows (the first is their baseline)")
    parser.add_argument("--skip-single", action="store_true", help="no single-UAV rows")
    args = parser.parse_args()
    print("| oracle | configuration | CPU time | speed-up vs baseline | agree (rel.) |")
    print("|---|---|---:|---:|---:|")
    if not args.skip_single:
        for row in single_rows(args.n_fading, args.repeats):
            print(row, flush=True)
    if not args.skip_multi:
        for row in multi_rows(args.n_fading_multi, max(1, args.repeats // 3)):
            print(row, flush=True)
    for row in two_target_rows(args.two_target, args.n_fading_two, args.warm_starts):
        print(row, flush=True)


if __name__ == "__main__":
    main()
