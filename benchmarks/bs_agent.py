"""The learned BS (``agents/sac_bs.toml``, ``bs.beam = "leak"``) against the fixed beam and the per-slot BS oracle.

For each seed S this trains, as a fresh process, the command of docs/training.md::

    marl-isac train --env ENV --agent uav=UAV --agent bs=agents/sac_bs.toml --episodes E --seed S --runs R \\
        --threads 1 --out TMP/seedS --no-progress

and then flies every run's deterministic policies on the same evaluation episodes (seeds 0 .. N - 1, as
``marl-isac evaluate --checkpoint TMP/seedS --episodes N``) three ways: as trained (the learned BS), with the BS
replaced by the fixed beam (``bs_fixed``: action 0, the paper's beam; the UAV policy is the same), and with the
per-slot BS oracle (``bs.beam = "oracle"``, ``bs_oracle``: the beam searched inside every slot, knowing the slot's
fading). The gains are 1 - CRB / CRB_fixed in percent of the time-averaged CRB (7a); a positive gain is a lower CRB.

Usage: ``python benchmarks/bs_agent.py [--env paper] [--uav straight_line] [--seeds 0 1 2] [--episodes 300]
[--runs 1] [--eval-episodes 50] [--oracle-episodes 50]``. Wall time on the shared 2-core machine: about 3-6 minutes
per seed of 300 episodes beside the straight-line UAV, the oracle's 50 episodes about 15 s (paper).
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from marl_isac.agents.scripted import BsOracle, FixedBeam
from marl_isac.evaluate import evaluate
from marl_isac.train import checkpoint_environment


def measure(run_dir: Path, run: int, episodes: int, oracle_episodes: int) -> dict[str, float]:
    """Learned, fixed and oracle time-averaged CRBs of one run on the evaluation episodes 0 .. episodes - 1."""
    env, policies, _ = checkpoint_environment(run_dir, run)
    learned = evaluate(env, policies, episodes, 0)["crb_time_avg"]
    fixed = evaluate(env, {**policies, "bs_0": FixedBeam()}, episodes, 0)["crb_time_avg"]
    out = {"learned": learned, "fixed": fixed, "gain_pct": 100.0 * (1.0 - learned / fixed)}
    if oracle_episodes:
        t0 = time.perf_counter()
        env_o, pol_o, _ = checkpoint_environment(run_dir, run, overrides={"bs.beam": "oracle"})
        base = fixed if oracle_episodes == episodes else evaluate(env, {**policies, "bs_0": FixedBeam()},
                                                                   oracle_episodes, 0)["crb_time_avg"]
        oracle = evaluate(env_o, {**pol_o, "bs_0": BsOracle()}, oracle_episodes, 0)["crb_time_avg"]
        out.update(oracle=oracle, oracle_gain_pct=100.0 * (1.0 - oracle / base), oracle_s=time.perf_counter() - t0)
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--env", default="paper")
    p.add_argument("--uav", default="straight_line")
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--episodes", type=int, default=300)
    p.add_argument("--runs", type=int, default=1)
    p.add_argument("--eval-episodes", type=int, default=50)
    p.add_argument("--oracle-episodes", type=int, default=50)
    args = p.parse_args()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for seed in args.seeds:
            out = Path(tmp) / f"seed{seed}"
            t0 = time.perf_counter()
            subprocess.run([sys.executable, "-m", "marl_isac.cli", "train", "--env", args.env, "--agent",
                            f"uav={args.uav}", "--agent", "bs=sac_bs", "--episodes", str(args.episodes), "--seed",
                            str(seed), "--runs", str(args.runs), "--threads", "1", "--out", str(out),
                            "--no-progress"], check=True, capture_output=True)
            train_s = time.perf_counter() - t0
            for run in range(args.runs):
                row = {"seed": seed, "run": run, "train_wall_s": train_s,
                       **measure(out, run, args.eval_episodes, args.oracle_episodes)}
                rows.append(row)
                print(json.dumps(row), flush=True)
    gains = [r["gain_pct"] for r in rows]
    spread = statistics.stdev(gains) if len(gains) > 1 else 0.0
    print(f"learned BS vs fixed beam: {statistics.mean(gains):+.3f} % (sd {spread:.3f}, min {min(gains):+.3f}, "
          f"max {max(gains):+.3f}) over {len(gains)} runs")
    if args.oracle_episodes:
        print(f"per-slot BS oracle vs fixed beam: {statistics.mean(r['oracle_gain_pct'] for r in rows):+.3f} %")


if __name__ == "__main__":
    main()
