"""crb_fast's warm starts against cold solves along straight-line episodes (docs/beamforming.md, "Warm starts").

For each ``[beamformer] warm_starts`` mode (and ``warm_start = false``, every slot solved cold), B copies of the
vector environment fly every UAV along its straight line to q_F (seeds 0 .. B-1, the same fading and phases for
every mode) and the table gives the CPU time of the episode, the share of slots whose objective is more than
0.01 % above the cold solve's (and the largest such gap), and the time-averaged objective (7a) relative to cold.

    .venv/bin/python benchmarks/warm_starts.py                                  # two_uav_two_target, B = 4
    .venv/bin/python benchmarks/warm_starts.py --env three_uav_three_target --batch 4
"""

from __future__ import annotations

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")  # as the CLI runs: BLAS threads only slow the small batched solves

import argparse  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

from marl_isac.beamforming.base import WARM_STARTS  # noqa: E402
from marl_isac.envs.vector import VectorUavIsacEnv  # noqa: E402

GAP = 1e-4  # 0.01 %


def straight_episode(scenario: str, batch: int, overrides: dict[str, object]) -> tuple[np.ndarray, float]:
    """The per-slot objective ``crb_history`` (B, N) of one straight-line episode and its CPU seconds."""
    env = VectorUavIsacEnv(scenario, batch, beamformer="crb_fast", overrides=overrides)
    env.reset(seed=list(range(batch)))
    t0 = time.process_time()
    for _ in range(env.n_slots):
        left = max(env.n_slots - env.current.t, 1)
        env.step({a: np.clip((env.goal[i, :2] - env.current.pos[:, i, :2]) / (left * env.v_max * env.dt), -1.0, 1.0)
                  .astype(np.float32) for i, a in enumerate(env.uav_agents)})
    return env.crb_history.copy(), time.process_time() - t0


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="two_uav_two_target", help="a multi-target scenario (name or TOML path)")
    parser.add_argument("--batch", type=int, default=4, help="copies (episodes), seeds 0 .. B-1")
    args = parser.parse_args()
    if args.batch < 1:
        parser.error(f"--batch = {args.batch}: must be >= 1")
    cold, cold_s = straight_episode(args.env, args.batch, {"beamformer.warm_start": False})
    print(f"{'warm_starts':<14s} {'CPU s':>7s} {'vs cold':>8s} {'slots > 0.01 %':>15s} {'max gap':>9s} "
          f"{'(7a) vs cold':>13s}")
    print(f"{'cold':<14s} {cold_s:7.1f} {'1x':>8s} {'-':>15s} {'-':>9s} {'-':>13s}")
    for mode in WARM_STARTS:
        hist, secs = straight_episode(args.env, args.batch, {"beamformer.warm_starts": mode})
        gap = hist / cold - 1.0
        worse = gap > GAP
        print(f"{mode:<14s} {secs:7.1f} {cold_s / secs:7.1f}x {100 * worse.mean():14.1f}% "
              f"{gap.max():9.1e} {float(hist.mean() / cold.mean() - 1.0):+13.1e}")


if __name__ == "__main__":
    main()
