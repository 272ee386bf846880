"""Wall and CPU time of one sweep on every backend: serial (the baseline), a local process pool, a local Ray.

Each backend runs the same sweep file (default ``examples/sweep.toml``: 8 trials, 4 scripted evaluations and 4 SAC
trainings) from scratch into a temporary directory; ``ratio`` is the backend's wall time over the serial wall time
of the same run. The process and Ray rows include their start-up (spawning workers that import torch; starting and
stopping Ray), which is what a user waits for. CPU time is that of this process and of every process below it
(pool workers, Ray's GCS, raylet and workers), sampled every 0.2 s: on a shared machine wall time also counts
waiting for a core, CPU time does not. The load average before and after each row is printed with it. The rows of
the three backends must agree (every column but the wall time); the script says whether they do.

    .venv/bin/python benchmarks/sweep_backends.py                       # examples/sweep.toml, 2 workers
    .venv/bin/python benchmarks/sweep_backends.py --sweep my.toml --workers 4 --backends serial ray
"""

from __future__ import annotations

import argparse
import csv
import os
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import psutil

from marl_isac.experiments.sweepfile import run_sweep_file

ROOT = Path(__file__).resolve().parents[1]


@dataclass(frozen=True)
class Timing:
    """One backend's run: wall seconds, CPU seconds of the process tree, trials ok, the load before and after."""

    backend: str
    wall_s: float
    cpu_s: float
    ok: int
    trials: int
    load_before: float
    load_after: float


class TreeCPU:
    """CPU seconds (user + system) of this process and all its descendants, sampled in a background thread; a
    process that exits keeps the last value seen (up to one sampling interval is missed)."""

    def __init__(self, interval: float = 0.2) -> None:
        self.interval = interval
        self.seen: dict[int, float] = {}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self.me = psutil.Process()
        self.start_self = self._cpu(self.me)

    @staticmethod
    def _cpu(p: psutil.Process) -> float:
        t = p.cpu_times()
        return t.user + t.system

    def _sample(self) -> None:
        for p in self.me.children(recursive=True):
            try:
                self.seen[p.pid] = self._cpu(p)
            except psutil.Error:
                continue

    def _run(self) -> None:
        while not self._stop.wait(self.interval):
            self._sample()

    def __enter__(self) -> TreeCPU:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join()
        self.total = self._cpu(self.me) - self.start_self + sum(self.seen.values())


def run_backend(sweep: Path, backend: str, workers: int, out: Path) -> tuple[Timing, list[dict]]:
    """Run the sweep on one backend (a local Ray keeps its files under ``out/ray``); its timing and its CSV rows."""
    load_before = os.getloadavg()[0]
    t0 = time.perf_counter()
    with TreeCPU() as cpu:
        _, results, out_dir = run_sweep_file(sweep, out=out, backend=backend, workers=workers, temp_dir=out / "ray")
    wall = time.perf_counter() - t0
    with (out_dir / "results.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    ok = sum(r.ok for r in results)
    return Timing(backend, wall, cpu.total, ok, len(results), load_before, os.getloadavg()[0]), rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sweep", type=Path, default=ROOT / "examples" / "sweep.toml")
    ap.add_argument("--workers", type=int, default=2, help="pool processes / local Ray CPUs")
    ap.add_argument("--backends", nargs="+", default=["serial", "process", "ray"],
                    choices=["serial", "process", "ray"], help="serial is the baseline and always runs first")
    args = ap.parse_args()
    backends = ["serial"] + [b for b in args.backends if b != "serial"]
    import marl_isac.train  # noqa: F401  (imports torch: the serial row should not pay for it)

    timings: list[Timing] = []
    rows: dict[str, list[dict]] = {}
    with tempfile.TemporaryDirectory(prefix="swb") as tmp:
        for b in backends:
            t, r = run_backend(args.sweep, b, args.workers, Path(tmp) / b)
            timings.append(t)
            rows[b] = [{k: v for k, v in row.items() if k != "wall_s"} for row in r]
    base = timings[0]
    print(f"sweep {args.sweep.name}: {base.trials} trials, {args.workers} workers, {os.cpu_count()} CPUs")
    print(f"{'backend':<8} {'wall s':>8} {'ratio':>6} {'CPU s':>8} {'CPU ratio':>9} {'ok':>5} "
          f"{'load before/after':>18}")
    for t in timings:
        print(f"{t.backend:<8} {t.wall_s:8.1f} {t.wall_s / base.wall_s:6.2f} {t.cpu_s:8.1f} "
              f"{t.cpu_s / base.cpu_s:9.2f} {t.ok:>2}/{t.trials:<2} {t.load_before:8.1f} / {t.load_after:<6.1f}")
    same = all(rows[b] == rows["serial"] for b in rows)
    print(f"rows identical across backends (all columns but wall_s): {'yes' if same else 'NO'}")


if __name__ == "__main__":
    main()
