"""Task functions of the sweep tests (tests/test_sweep.py), in a module of their own: a spawned pool worker or a Ray
worker imports the module of the function it runs, and this one loads in a fraction of a second (the test module
loads the whole package, seconds per worker)."""

from __future__ import annotations

import os
import signal
from pathlib import Path


def _power(base: int, exponent: int) -> int:
    if base < 0:
        raise ValueError(f"base = {base}: negative\n(second line)")
    return base**exponent


def _flaky(marker: str) -> str:
    """Fails transiently (ConnectionError) on the first attempt, succeeds on the next."""
    if not Path(marker).exists():
        Path(marker).write_text("attempted")
        raise ConnectionError("link dropped")
    return "ok"


def _crash_once(marker: str) -> int:
    """Kills its own worker process on the first attempt; returns the torch and OpenMP thread counts on the next."""
    if not Path(marker).exists():
        Path(marker).write_text("attempted")
        os.kill(os.getpid(), signal.SIGKILL)
    import torch

    return torch.get_num_threads() * 100 + int(os.environ["OMP_NUM_THREADS"])
