"""Wall and CPU time of the README's training command vs torch threads, with competing CPU-bound processes.

Each row runs the README's first command's training part as a fresh process::

    python -m marl_isac.cli train --env envs/paper.toml --agent uav=agents/sac.toml --agent bs=agents/bs_fixed.toml \\
        --episodes E --seed 0 --out TMP --threads T --no-progress

while ``C`` busy loops (``python -c "while True: pass"``, started before and stopped by PID after each load level)
compete for the CPU. ``T`` takes the values of ``--threads``: integers, or ``torch`` for torch's own default in a
fresh process (``torch.get_num_threads()``: the number of physical cores). Rows are interleaved over ``--repeat``
rounds (every setting runs once per round and load level) and the table shows medians. CPU time is the child's
user + system time over all its threads (``os.wait4``): when the wall time grows with the thread count, the extra
threads spin or wait for a core rather than work.

The ratios are to the 1-thread row at the same load (``/ 1 thread``) and to the same setting without competitors
(``/ no load``). On a machine that other jobs share the absolute times are noisy; the ratios are measured in one run.

Usage: ``python benchmarks/threads.py [--episodes 60] [--competitors 0 1] [--threads 1 2 torch] [--repeat 1]``
(``--episodes 300`` is the README's full command.)
"""

from __future__ import annotations

import argparse
import os
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


@dataclass(frozen=True)
class Sample:
    wall_s: float
    cpu_s: float


def torch_default_threads() -> int:
    """torch's intra-op thread count in a fresh process that does not set it."""
    out = subprocess.run([sys.executable, "-c", "import torch; print(torch.get_num_threads())"],
                         capture_output=True, text=True, check=True)
    return int(out.stdout.strip())


def train_command(episodes: int, threads: int, out: Path) -> list[str]:
    """The README's training command (paper scenario, agents/sac.toml, seed 0) with ``episodes`` and ``threads``."""
    return [sys.executable, "-m", "marl_isac.cli", "train", "--env", "envs/paper.toml",
            "--agent", "uav=agents/sac.toml", "--agent", "bs=agents/bs_fixed.toml", "--episodes", str(episodes),
            "--seed", "0", "--out", str(out), "--threads", str(threads), "--no-progress"]


def run_once(episodes: int, threads: int) -> Sample:
    """One training run in a fresh process: wall time and the child's CPU time (all threads)."""
    with tempfile.TemporaryDirectory(prefix="threads_bench_") as tmp:
        t0 = time.perf_counter()
        proc = subprocess.Popen(train_command(episodes, threads, Path(tmp) / "run"), cwd=ROOT,
                                stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        try:
            _, status, usage = os.wait4(proc.pid, 0)
        except BaseException:  # interrupted: do not leave the training process behind
            proc.kill()
            proc.wait()
            raise
        wall = time.perf_counter() - t0
        proc.returncode = os.waitstatus_to_exitcode(status)
        err = proc.stderr.read().decode() if proc.stderr else ""
        if proc.stderr:
            proc.stderr.close()
        if proc.returncode != 0:
            raise RuntimeError(f"training with --threads {threads} failed ({proc.returncode}): {err[-2000:]}")
        return Sample(wall, usage.ru_utime + usage.ru_stime)


def start_competitors(n: int) -> list[subprocess.Popen]:
    """``n`` CPU-bound busy loops."""
    return [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(n)]


def stop(procs: list[subprocess.Popen]) -> None:
    """Stop the given processes by PID."""
    for p in procs:
        p.terminate()
    for p in procs:
        try:
            p.wait(timeout=10)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()


def parse_threads(items: list[str], default: int) -> list[tuple[str, int]]:
    """``["1", "2", "torch"]`` -> [(label, threads)], merging settings that give the same count."""
    out: dict[int, list[str]] = {}
    for item in items:
        if item == "torch":
            n, label = default, f"torch default ({default})"
        else:
            n = int(item)
            if n < 1:
                raise SystemExit(f"--threads {item}: must be an integer >= 1 or 'torch'")
            label = str(n)
        out.setdefault(n, [])
        if label not in out[n]:
            out[n].append(label)
    return [(" = ".join(labels), n) for n, labels in out.items()]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--episodes", type=int, default=60, help="training episodes per run (README: 300)")
    parser.add_argument("--competitors", type=int, nargs="+", default=[0, 1], help="busy loops per load level")
    parser.add_argument("--threads", nargs="+", default=["1", "2", "torch"], help="integers or 'torch'")
    parser.add_argument("--repeat", type=int, default=1, help="interleaved rounds (medians are reported)")
    args = parser.parse_args()
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))  # run the finally blocks that stop the busy loops
    if args.episodes < 1 or args.repeat < 1 or any(c < 0 for c in args.competitors):
        parser.error("--episodes and --repeat must be >= 1, --competitors >= 0")
    default = torch_default_threads()
    settings = parse_threads(args.threads, default)
    samples: dict[tuple[int, int], list[Sample]] = {}
    for _ in range(args.repeat):
        for c in args.competitors:
            busy = start_competitors(c)
            try:
                for _, n in settings:
                    samples.setdefault((c, n), []).append(run_once(args.episodes, n))
            finally:
                stop(busy)

    def med(c: int, n: int, attr: str) -> float:
        return statistics.median(getattr(s, attr) for s in samples[(c, n)])

    print(f"README training command, {args.episodes} episodes, paper scenario, seed 0; {os.cpu_count()} logical "
          f"CPUs, torch default {default} threads; median of {args.repeat} interleaved round(s)")
    print()
    print("| competing busy loops | --threads | wall s | CPU s | CPU / wall | wall / 1 thread | wall / no load |")
    print("|---|---|---|---|---|---|---|")
    base_n = 1 if any(n == 1 for _, n in settings) else settings[0][1]
    for c in args.competitors:
        for label, n in settings:
            wall, cpu = med(c, n, "wall_s"), med(c, n, "cpu_s")
            vs_one = wall / med(c, base_n, "wall_s")
            vs_idle = f"{wall / med(0, n, 'wall_s'):.2f}" if 0 in args.competitors else "-"
            print(f"| {c} | {label} | {wall:.1f} | {cpu:.1f} | {cpu / wall:.2f} | {vs_one:.2f} | {vs_idle} |")


if __name__ == "__main__":
    main()
