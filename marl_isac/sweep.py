"""One sweep API with interchangeable backends: in-process, a local process pool, or Ray.

A sweep is a list of :class:`Task` objects (a picklable top-level function and its keyword arguments); the backend
runs them and returns their results in order. Experiments never talk to a backend directly, so moving a sweep from
a laptop to a cluster is the change of one argument.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from typing import Any

BACKENDS: tuple[str, ...] = ("serial", "process", "ray")


@dataclass(frozen=True)
class Task:
    """A unit of sweep work: ``fn(**kwargs)``; ``fn`` must be importable (a module-level function)."""

    fn: Callable[..., Any]
    kwargs: dict[str, Any] = field(default_factory=dict)
    name: str = ""

    def __call__(self) -> Any:
        """Run the task in this process."""
        return self.fn(**self.kwargs)


def _run_task(task: Task) -> Any:
    return task()


def run_sweep(tasks: Sequence[Task], backend: str = "process", workers: int | None = None) -> list[Any]:
    """Run ``tasks`` and return their results in the same order.

    backend: ``serial`` (in this process), ``process`` (a local process pool of ``workers`` processes, default
    the CPU count) or ``ray`` (``ray.remote`` tasks on a running or local Ray cluster; ``pip install
    marl-isac[ray]``; a local cluster is started bound to 127.0.0.1 with the dashboard off).
    """
    if backend not in BACKENDS:
        raise ValueError(f"backend = {backend!r}: must be one of {', '.join(BACKENDS)}")
    if not tasks:
        return []
    if backend == "serial" or (backend == "process" and (workers == 1 or len(tasks) == 1)):
        return [t() for t in tasks]
    if backend == "process":
        n = min(workers or os.cpu_count() or 1, len(tasks))
        with ProcessPoolExecutor(max_workers=n) as pool:
            return list(pool.map(_run_task, tasks))
    return _run_ray(tasks, workers)


def _run_ray(tasks: Sequence[Task], workers: int | None) -> list[Any]:
    try:
        import ray
    except ImportError as exc:  # pragma: no cover - optional dependency
        raise RuntimeError("backend 'ray' needs Ray: pip install 'marl-isac[ray]'") from exc
    started = False
    if not ray.is_initialized():
        address = os.environ.get("RAY_ADDRESS")
        if address:
            ray.init(address=address)
        else:
            ray.init(num_cpus=workers, include_dashboard=False, _node_ip_address="127.0.0.1")
        started = True
    try:
        remote = ray.remote(_run_task)
        return ray.get([remote.remote(t) for t in tasks])
    finally:
        if started:
            ray.shutdown()
