"""One sweep engine with interchangeable backends: in-process, a local process pool, or Ray.

A sweep is a list of :class:`Task` objects (an importable top-level function, its keyword arguments, the CPUs it
needs). :func:`run_sweep` runs them on a backend and returns one :class:`TrialResult` per task, in submission order,
whatever order they finish in. Nothing is lost on the way:

* a task that raises is recorded as ``failed`` with a one-line error (``"ExcType: message"``) and the others go on;
* transient failures are retried (``retries`` times): the worker process or node died under the task
  (a killed or out-of-memory process: ``BrokenProcessPool``, Ray's worker-crashed / node-died / object-lost
  errors), or the task raised one of ``retry_on`` (default :data:`TRANSIENT_ERRORS`: ``ConnectionError``,
  ``TimeoutError``). Any other exception is a property of the trial's configuration (the same seed gives the same
  error), so it is recorded, not retried;
* with a ``store`` directory every successful result is written there as it arrives (one JSON file per trial,
  through a temporary file and a rename), and ``resume=True`` loads those instead of rerunning them.

Results always travel back to the driver, which alone writes the store, so a cluster needs no shared filesystem.
Tasks that themselves write files on the node that runs them (SAC checkpoints of ``reproduce``) name those
directories in ``shared_dirs``; on Ray they must be absolute and visible from every node (checked before any task
runs).

Each task runs with ``cpus`` threads: ``torch.set_num_threads`` and the OpenMP / BLAS thread variables, in every
backend (the same thread count gives the same floating-point results, so rows match across backends). The local
Ray instance started when no address is given listens on 127.0.0.1 only (see :func:`ray_session`).
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import re
import secrets
import select
import signal
import socket
import subprocess
import sys
import threading
import time
from collections import deque
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from contextlib import ExitStack, closing, contextmanager
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from marl_isac.limits import MAX_THREADS

BACKENDS: tuple[str, ...] = ("serial", "process", "ray")
#: Exceptions raised by a task that are worth another attempt (a flaky connection, a timeout).
TRANSIENT_ERRORS: tuple[type[BaseException], ...] = (ConnectionError, TimeoutError)
#: The only address a local Ray instance listens on.
LOOPBACK = "127.0.0.1"
WORKERS_PER_CPU = 4  # upper bound of ``workers``: more processes than cores only wait, and each one loads torch


def max_workers() -> int:
    """The largest ``workers`` accepted: ``WORKERS_PER_CPU`` x the CPUs of this machine (the pool's processes and a
    local Ray instance's CPUs run here; on a cluster given by ``address`` the count is not used)."""
    return WORKERS_PER_CPU * (os.cpu_count() or 1)
#: Longest Ray temp dir: a Unix socket path (at most 107 bytes) ends in /session_<date>_<time>_<us>_<pid>/sockets/...
MAX_RAY_TEMP_CHARS = 107 - len("/session_2026-01-01_00-00-00_000000_4194304/sockets/plasma_store")
#: Thread-count variables read by OpenMP / BLAS libraries when they load.
THREAD_ENV_VARS: tuple[str, ...] = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")


class SweepError(RuntimeError):
    """Trials of a sweep failed (raised by :func:`unwrap`), or a sweep cannot start (unsafe or unshared paths)."""


class RayAddressError(ValueError):
    """A Ray cluster address (``--address``, ``RAY_ADDRESS``) is not ``HOST:PORT``, or nothing answers there."""


#: A Ray cluster address: the head node's GCS ``HOST:PORT`` (a host name, an IPv4 address or a bracketed IPv6
#: address, and a port in 1..65535).
_RAY_ADDRESS = re.compile(r"(\[[0-9A-Fa-f:.]+\]|[A-Za-z0-9](?:[A-Za-z0-9.-]*[A-Za-z0-9])?):([0-9]{1,5})")
#: Seconds to wait for a TCP connection to a Ray cluster's address before reporting it unreachable.
RAY_CONNECT_TIMEOUT_S = 5.0


def ray_address(text: str, source: str = "--address") -> tuple[str, int]:
    """The (host, port) of a Ray cluster address ``HOST:PORT``; ``source`` names where it came from in the message.

    Raises:
        RayAddressError: one line ``SOURCE 'TEXT': must be HOST:PORT ...``.
    """
    match = _RAY_ADDRESS.fullmatch(text) if isinstance(text, str) else None
    if match is None or not 1 <= int(match.group(2)) <= 65535:
        raise RayAddressError(f"{source} {text!r}: must be HOST:PORT, the Ray head node's GCS address with a port in "
                              f"1..65535 (e.g. 10.0.0.5:6379)")
    return match.group(1).strip("[]"), int(match.group(2))


def check_ray_address(text: str, source: str = "--address") -> None:
    """:func:`ray_address`, then a TCP connection to it (closed at once): a cluster that does not answer is one
    line naming the address, instead of whatever Ray reports after its own retries.

    Raises:
        RayAddressError: malformed, or nothing accepts a connection there within :data:`RAY_CONNECT_TIMEOUT_S`.
    """
    host, port = ray_address(text, source)
    try:
        with socket.create_connection((host, port), timeout=RAY_CONNECT_TIMEOUT_S):
            pass
    except OSError as exc:
        reason = "timed out" if isinstance(exc, TimeoutError) else (exc.strerror or type(exc).__name__)
        raise RayAddressError(f"{source} {text!r}: cannot reach a Ray cluster there ({reason}); start one with "
                              f"'ray start --head' on that host, or leave the address out for a local instance"
                              ) from None


#: modules that moved (docs/design.md §1) -> the name their task functions had in the keys of stored results
FORMER_MODULES = {"marl_isac.experiments.reproduction": "marl_isac.experiments",
                  "marl_isac.experiments.study": "marl_isac.study",
                  "marl_isac.experiments.sweepfile": "marl_isac.sweepfile"}


@dataclass(frozen=True)
class Task:
    """A unit of sweep work: ``fn(**kwargs)`` on ``cpus`` cores; ``fn`` must be importable (module level)."""

    fn: Callable[..., Any]
    kwargs: dict[str, Any] = field(default_factory=dict)
    name: str = ""
    cpus: int = 1

    def __post_init__(self) -> None:
        if isinstance(self.cpus, bool) or not isinstance(self.cpus, int) or not 1 <= self.cpus <= MAX_THREADS:
            raise ValueError(f"Task {self.name!r}: cpus = {self.cpus!r}: must be an integer in [1, {MAX_THREADS}] "
                             "(resource bound: each is a torch / OpenMP thread)")

    def __call__(self) -> Any:
        """Run the task in this process."""
        return self.fn(**self.kwargs)

    def key(self) -> str:
        """A stable identity of (function, arguments): the file name of its stored result (a function of a moved
        module is named by its former module, :data:`FORMER_MODULES`, so stores written before the move resume)."""
        module = FORMER_MODULES.get(self.fn.__module__, self.fn.__module__)
        text = json.dumps({"fn": f"{module}.{self.fn.__qualname__}", "kwargs": self.kwargs},
                          sort_keys=True, default=repr)
        return hashlib.sha256(text.encode()).hexdigest()[:20]


@dataclass(frozen=True)
class TrialResult:
    """The outcome of one task: ``status`` is ``"ok"`` (``value`` holds its return) or ``"failed"`` (``error``)."""

    name: str
    status: str
    value: Any = None
    error: str = ""
    attempts: int = 1
    wall_s: float = 0.0
    resumed: bool = False

    @property
    def ok(self) -> bool:
        """Whether the task returned."""
        return self.status == "ok"


def unwrap(results: Sequence[TrialResult]) -> list[Any]:
    """The values of ``results``; a :class:`SweepError` naming every failed trial if any failed."""
    failed = [r for r in results if not r.ok]
    if failed:
        listing = "; ".join(f"{r.name or '#'}: {r.error}" for r in failed)
        raise SweepError(f"{len(failed)} of {len(results)} trials failed: {listing}")
    return [r.value for r in results]


def error_line(exc: BaseException) -> str:
    """``"ExcType: message"`` on one line (whitespace of the message collapsed)."""
    message = " ".join(str(exc).split())
    return f"{type(exc).__name__}: {message}" if message else type(exc).__name__


# ------------------------------------------------------------------------------------------------ worker side
@dataclass(frozen=True)
class _Outcome:
    """What a worker sends back for one attempt."""

    ok: bool
    value: Any
    error: str
    transient: bool
    wall_s: float


def _set_thread_env(n: int) -> None:
    """Thread limits for numerical libraries loaded after this call (a fresh worker process)."""
    os.environ.update(dict.fromkeys(THREAD_ENV_VARS, str(n)))


@contextmanager
def thread_limit(n: int) -> Iterator[None]:
    """Run with ``n`` torch (intra-op) threads, and the thread variables of libraries loaded meanwhile set to ``n``
    (torch reads ``OMP_NUM_THREADS`` when it is first imported); the variables and torch's previous count are
    restored afterwards."""
    saved_env = {v: os.environ.get(v) for v in THREAD_ENV_VARS}
    torch = sys.modules.get("torch")
    saved_threads = torch.get_num_threads() if torch is not None else None
    _set_thread_env(n)
    if torch is not None:
        torch.set_num_threads(n)
    try:
        yield
    finally:
        for var, value in saved_env.items():
            if value is None:
                os.environ.pop(var, None)
            else:
                os.environ[var] = value
        if torch is not None and saved_threads is not None:
            torch.set_num_threads(saved_threads)


def _execute(task: Task, retry_on: tuple[type[BaseException], ...]) -> _Outcome:
    """One attempt of ``task`` with its thread limit; an exception becomes a failed outcome (never propagates)."""
    t0 = time.perf_counter()
    with thread_limit(task.cpus):
        try:
            value = task()
        except Exception as exc:  # the trial's own failure: recorded by the driver
            return _Outcome(False, None, error_line(exc), isinstance(exc, retry_on), time.perf_counter() - t0)
    return _Outcome(True, value, "", False, time.perf_counter() - t0)


def _lost(error: str) -> _Outcome:
    """A transient failure outside the task body (its worker process or node died)."""
    return _Outcome(False, None, error, True, 0.0)


# ------------------------------------------------------------------------------------------------ backends
class _Serial:
    """Runs each task in this process when the driver waits for it."""

    capacity = 1

    def __init__(self, retry_on: tuple[type[BaseException], ...]) -> None:
        self.retry_on = retry_on
        self.queue: deque[tuple[int, Task]] = deque()

    def submit(self, index: int, task: Task) -> None:
        self.queue.append((index, task))

    def wait(self) -> list[tuple[int, _Outcome]]:
        index, task = self.queue.popleft()
        return [(index, _execute(task, self.retry_on))]

    def close(self) -> None:
        self.queue.clear()


class _Pool:
    """A pool of ``workers`` spawned processes (fresh interpreters: no inherited threads, thread limits applied
    before numpy/torch load). A dead worker breaks the whole pool: every task in flight then counts one transient
    failure and a new pool takes over; at most ``workers`` tasks are in flight, so only those pay for a crash."""

    def __init__(self, workers: int, threads: int, retry_on: tuple[type[BaseException], ...]) -> None:
        import multiprocessing

        self.capacity = workers
        self.threads = threads
        self.retry_on = retry_on
        self.context = multiprocessing.get_context("spawn")
        self.pool = self._new_pool()
        self.inflight: dict[Future, int] = {}

    def _new_pool(self) -> ProcessPoolExecutor:
        return ProcessPoolExecutor(max_workers=self.capacity, mp_context=self.context,
                                   initializer=_set_thread_env, initargs=(self.threads,))

    def submit(self, index: int, task: Task) -> None:
        self.inflight[self.pool.submit(_execute, task, self.retry_on)] = index

    def wait(self) -> list[tuple[int, _Outcome]]:
        done, _ = wait(self.inflight, return_when=FIRST_COMPLETED)
        out: list[tuple[int, _Outcome]] = []
        broken = False
        for fut in done:
            index = self.inflight.pop(fut)
            try:
                out.append((index, fut.result()))
            except BrokenProcessPool as exc:
                broken = True
                out.append((index, _lost(f"worker process died ({error_line(exc)})")))
        if broken:  # the remaining futures fail the same way; collect them and start afresh
            for fut, index in list(self.inflight.items()):
                exc = fut.exception()  # waits until the pool has settled it
                out.append((index, fut.result() if exc is None else _lost(f"worker process died ({error_line(exc)})")))
            self.inflight.clear()
            self.pool.shutdown(wait=True, cancel_futures=True)
            self.pool = self._new_pool()
        return out

    def close(self) -> None:
        self.pool.shutdown(wait=True, cancel_futures=True)


class _Ray:
    """Ray tasks (``num_cpus`` = the task's ``cpus``, Ray's own retries off: this engine retries)."""

    capacity = sys.maxsize  # Ray queues tasks by their resources

    def __init__(self, ray: Any, retry_on: tuple[type[BaseException], ...]) -> None:
        self.ray = ray
        self.retry_on = retry_on
        self.remote = ray.remote(max_retries=0)(_execute)
        self.inflight: dict[Any, int] = {}

    def submit(self, index: int, task: Task) -> None:
        ref = self.remote.options(num_cpus=task.cpus, name=f"trial:{task.name or index}").remote(task, self.retry_on)
        self.inflight[ref] = index

    def wait(self) -> list[tuple[int, _Outcome]]:
        ready, _ = self.ray.wait(list(self.inflight), num_returns=1)
        out = []
        for ref in ready:
            index = self.inflight.pop(ref)
            try:
                out.append((index, self.ray.get(ref)))
            except self.ray.exceptions.RayTaskError as exc:  # failed outside the task body, e.g. unpickling it
                cause = exc.cause if isinstance(getattr(exc, "cause", None), BaseException) else exc
                out.append((index, _Outcome(False, None, error_line(cause), False, 0.0)))
            except self.ray.exceptions.RayError as exc:  # the worker, its node or the result object was lost
                out.append((index, _lost(f"worker lost ({error_line(exc)})")))
        return out

    def close(self) -> None:
        for ref in self.inflight:
            self.ray.cancel(ref, force=True)
        self.inflight.clear()


# ------------------------------------------------------------------------------------------------ Ray sessions
@contextmanager
def _environ(updates: dict[str, str]) -> Iterator[None]:
    """Set environment variables (inherited by every process started meanwhile); restore the whole environment
    afterwards, including variables the code inside set (Ray sets ``RAY_AUTH_MODE``)."""
    saved = dict(os.environ)
    os.environ.update(updates)
    try:
        yield
    finally:
        for key in set(os.environ) - set(saved):
            del os.environ[key]
        os.environ.update(saved)


def local_ray_env() -> dict[str, str]:
    """The environment of a local, loopback-only Ray instance and of every process it starts.

    ``RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0`` keeps Ray's node address on 127.0.0.1 (see
    :func:`_loopback_node_address`); usage statistics are off; the session's token travels in ``RAY_AUTH_TOKEN``
    (a fresh random one, unless the user set a token or ``RAY_AUTH_MODE=disabled``) so that Ray does not write
    ``~/.ray/auth_token``.
    """
    env = {"RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0", "RAY_USAGE_STATS_ENABLED": "0"}
    if os.environ.get("RAY_AUTH_MODE", "token").lower() == "token" and not os.environ.get("RAY_AUTH_TOKEN_PATH"):
        env["RAY_AUTH_TOKEN"] = os.environ.get("RAY_AUTH_TOKEN") or secrets.token_hex(32)
    return env


def _import_ray() -> Any:
    """``import ray`` with the loopback setting in place (it only counts if this is the first import)."""
    with _environ({"RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0"}):
        try:
            import ray
        except ImportError as exc:
            raise SweepError("backend 'ray' needs Ray: pip install 'marl-isac[ray]'") from exc
    return ray


def _reset_ray_auth() -> None:
    """Forget the auth mode and token Ray's C++ core cached in this process, so that the next session reads its own
    (Ray caches them on first use; this is what Ray's own test utilities do between clusters)."""
    try:
        from ray._raylet import AuthenticationTokenLoader, Config
    except ImportError:  # pragma: no cover - other Ray versions: nothing cached to reset
        return
    Config.initialize("")
    AuthenticationTokenLoader.instance().reset_cache()


@contextmanager
def ray_session(address: str | None = None, temp_dir: str | os.PathLike[str] | None = None,
                num_cpus: int | None = None) -> Iterator[Any]:
    """Connect to Ray for the duration of the block; yields the ``ray`` module.

    * Already connected (``ray.is_initialized()``): that connection is used and left open.
    * ``address`` (or ``RAY_ADDRESS``): connect to that cluster; disconnect afterwards. The address must be
      ``HOST:PORT`` and accept a TCP connection (:func:`check_ray_address`, before Ray is imported).
    * Neither: start a local instance of ``num_cpus`` CPUs whose every listening socket (GCS, raylet, object
      manager, workers, runtime-env agent) is on 127.0.0.1, without dashboard or usage statistics, its files under
      ``temp_dir`` (default: ``RAY_TMPDIR``, else Ray's default ``/tmp/ray``; keep the path short, Ray's Unix
      sockets live below it), no file written in ``$HOME``; it is shut down when the block ends (also when
      the instance reports any address but 127.0.0.1: a :class:`SweepError`). This holds whether or not Ray
      was imported before (see :func:`_loopback_node_address`). On Linux a :class:`Watchdog` kills every process
      the instance started if this process dies, even by SIGKILL, and whatever ``ray.shutdown`` leaves.
    """
    loaded = sys.modules.get("ray")
    if loaded is None or not loaded.is_initialized():  # a cluster address is checked before Ray is imported
        source = "--address" if address else "RAY_ADDRESS"
        address = address or os.environ.get("RAY_ADDRESS") or None
        if address:
            check_ray_address(address, source)
    ray = _import_ray()
    if ray.is_initialized():
        yield ray
        return
    if address:
        ray.init(address=address, log_to_driver=True)
        try:
            yield ray
        finally:
            ray.shutdown()
        return
    temp = ray_temp_dir(temp_dir)
    watchdog = start_watchdog()  # kills what the instance starts if this process dies, even by SIGKILL
    with _environ(local_ray_env()), _loopback_node_address(ray):
        _reset_ray_auth()
        try:
            with _registering(watchdog):  # the processes ray.init starts: GCS, raylet, monitors (agents below them)
                ctx = ray.init(num_cpus=num_cpus, include_dashboard=False, _temp_dir=str(temp),
                               _node_ip_address=LOOPBACK, log_to_driver=True)
            info = ctx.address_info
            hosts = {info["node_ip_address"], info["gcs_address"].rsplit(":", 1)[0]}
            if hosts != {LOOPBACK}:
                raise SweepError(f"the local Ray instance reports address(es) {sorted(hosts)}, not only {LOOPBACK}: "
                                 "stopped it")
            yield ray
        finally:
            ray.shutdown()
            _reset_ray_auth()
            if watchdog is not None:
                watchdog.close()  # kills what shutdown left behind (the agents may outlive the raylet)


# ------------------------------------------------------------------------------------------------ the watchdog
#: Seconds between the watchdog's looks for new descendants of the processes it watches.
WATCHDOG_POLL_S = 0.5


def _process_table() -> dict[int, tuple[int, int]]:
    """Every process of this machine as pid -> (parent pid, start time in clock ticks since boot), from /proc."""
    table = {}
    for entry in os.scandir("/proc"):
        if not entry.name.isdigit():
            continue
        with contextlib.suppress(OSError, IndexError, ValueError):
            with open(f"/proc/{entry.name}/stat", "rb") as fh:
                fields = fh.read().rsplit(b")", 1)[1].split()  # after the command name, which may hold anything
            table[int(entry.name)] = (int(fields[1]), int(fields[19]))
    return table


def _children(pid: int) -> list[int]:
    """The pids of ``pid``'s children (Linux; empty elsewhere)."""
    if not os.path.isdir("/proc"):
        return []
    return [p for p, (ppid, _) in _process_table().items() if ppid == pid]


class Watchdog:
    """A helper process that kills, by pid, the processes registered with :meth:`watch` and every descendant they
    start, once the process that started it is gone (its pipe reaches end of file: a normal :meth:`close`, a
    crash, SIGKILL), then exits. Each pid is recorded with its start time, so a pid the system reuses for another
    process is never signalled. Linux only (it reads /proc); see :func:`start_watchdog`.

    Used for the local Ray instance: its GCS and raylet follow a killed driver, but Ray's DashboardAgent and
    RuntimeEnvAgent outlived the raylet (they try to report its death to the dead GCS), and stayed.
    """

    def __init__(self, proc: subprocess.Popen[bytes]) -> None:
        self.proc = proc

    @property
    def pid(self) -> int:
        """The watchdog's own pid."""
        return self.proc.pid

    def watch(self, pids: Sequence[int]) -> None:
        """Register processes (and, from now on, their descendants) to be killed when this process is gone."""
        if pids and self.proc.stdin is not None and not self.proc.stdin.closed:
            with contextlib.suppress(OSError):
                self.proc.stdin.write("".join(f"{int(p)}\n" for p in pids).encode())
                self.proc.stdin.flush()

    def close(self, timeout: float = 10.0) -> None:
        """Let the watchdog kill what is still alive of the registered processes now, and wait for it to exit."""
        if self.proc.stdin is not None and not self.proc.stdin.closed:
            with contextlib.suppress(OSError):
                self.proc.stdin.close()
        try:
            self.proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()


@contextmanager
def _registering(watchdog: Watchdog | None, every_s: float = 0.2) -> Iterator[None]:
    """Register with ``watchdog`` every child this process starts during the block (looked up every ``every_s``
    and once at the end, also when the block fails), so that a driver killed in the middle of ``ray.init`` leaves
    nothing behind either. The block must start no other process (``ray.init`` is all this process does then)."""
    if watchdog is None:
        yield
        return
    me, before = os.getpid(), set(_children(os.getpid())) | {watchdog.pid}
    stop = threading.Event()

    def register() -> None:
        watchdog.watch(sorted(set(_children(me)) - before))

    def poll() -> None:
        while not stop.wait(every_s):
            register()

    thread = threading.Thread(target=poll, name="marl-isac-ray-watchdog", daemon=True)
    thread.start()
    try:
        yield
    finally:
        stop.set()
        thread.join()
        register()


def start_watchdog() -> Watchdog | None:
    """Start a :class:`Watchdog` for this process; None where there is no /proc (not Linux).

    It runs in its own session (a Ctrl-C in the terminal reaches the driver, which shuts Ray down itself, not the
    watchdog) and imports only this module and the standard library.
    """
    if not os.path.isdir("/proc/self"):
        return None
    root = str(Path(__file__).resolve().parents[2])  # the marl_isac this process runs
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([root, *filter(None, [os.environ.get("PYTHONPATH")])])}
    code = "from marl_isac.experiments.sweep import _watchdog_main; _watchdog_main()"
    proc = subprocess.Popen([sys.executable, "-c", code],
                            stdin=subprocess.PIPE, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True, env=env)
    return Watchdog(proc)


def _watchdog_main() -> None:
    """The watchdog process (:class:`Watchdog`): read pids from stdin, follow their descendants every
    :data:`WATCHDOG_POLL_S`, and at end of file SIGKILL every one of them that is still the process it was."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    tracked: dict[int, int] = {}  # pid -> start time
    pending = b""
    while True:
        ready, _, _ = select.select([0], [], [], WATCHDOG_POLL_S)
        data = os.read(0, 65536) if ready else None
        table = _process_table()
        if data:
            *lines, pending = (pending + data).split(b"\n")
            for line in lines:
                pid = int(line) if line.strip().isdigit() else 0
                if pid in table:
                    tracked.setdefault(pid, table[pid][1])
        _add_descendants(tracked, table)
        if data == b"":  # end of file: the driver closed the pipe, or died
            break
    for pid, start in tracked.items():
        if table.get(pid, (0, None))[1] == start:
            with contextlib.suppress(OSError):
                os.kill(pid, signal.SIGKILL)


def _add_descendants(tracked: dict[int, int], table: dict[int, tuple[int, int]]) -> None:
    """Add to ``tracked`` (pid -> start time) every live descendant of a tracked process that is still the one
    recorded (pid and start time)."""
    children: dict[int, list[int]] = {}
    for pid, (ppid, _) in table.items():
        children.setdefault(ppid, []).append(pid)
    stack = [p for p, start in tracked.items() if table.get(p, (0, None))[1] == start]
    while stack:
        for child in children.get(stack.pop(), ()):
            if child not in tracked:
                tracked[child] = table[child][1]
                stack.append(child)


@contextmanager
def _loopback_node_address(ray: Any) -> Iterator[None]:
    """Make this process resolve the local node's address to 127.0.0.1 while Ray starts.

    Ray turns ``localhost``/``127.0.0.1`` into the machine's external address unless its cluster mode is off, a
    setting it reads from ``RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER`` once, at ``import ray``. If Ray was imported before
    that variable was set, the setting is switched here for the duration of the start (and restored), which is
    what the variable would have done; the processes Ray starts get the variable itself.
    """
    from ray._private import ray_constants

    saved = ray_constants.ENABLE_RAY_CLUSTER
    ray_constants.ENABLE_RAY_CLUSTER = False
    try:
        yield
    finally:
        ray_constants.ENABLE_RAY_CLUSTER = saved


def ray_temp_dir(temp_dir: str | os.PathLike[str] | None = None) -> Path:
    """The root of a local Ray instance's files: ``temp_dir``, else ``$RAY_TMPDIR/ray`` (Ray's own rule), else
    ``/tmp/ray``; a :class:`SweepError` if it is too long for the Unix socket paths Ray puts below it."""
    if temp_dir is not None:
        root = Path(temp_dir).resolve()
    else:
        root = Path(os.environ.get("RAY_TMPDIR") or os.environ.get("TMPDIR") or "/tmp").resolve() / "ray"
    if len(str(root)) > MAX_RAY_TEMP_CHARS:
        raise SweepError(f"Ray temp dir {str(root)!r} is {len(str(root))} characters long: Ray's Unix sockets below "
                         f"it need at most {MAX_RAY_TEMP_CHARS}; pick a shorter one (RAY_TMPDIR or temp_dir)")
    return root


def check_shared_dirs(ray: Any, dirs: Sequence[str | os.PathLike[str]]) -> None:
    """Every directory must be absolute and visible from every alive Ray node: the driver writes a random marker
    into each and a task pinned to each node reads it back. A :class:`SweepError` names the first that is not."""
    paths = [Path(d) for d in dirs]
    for p in paths:
        if not p.is_absolute():
            raise SweepError(f"output directory {str(p)!r}: must be an absolute path on a filesystem shared by "
                             "every Ray node (tasks write there on the node that runs them)")
    if not paths:
        return
    from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

    token = secrets.token_hex(8)
    markers = []
    for p in paths:
        p.mkdir(parents=True, exist_ok=True)
        marker = p / f".shared-check-{token}"
        marker.write_text(token)
        markers.append(str(marker))
    try:
        probe = ray.remote(num_cpus=0, max_retries=0)(_read_markers)
        nodes = [n for n in ray.nodes() if n.get("Alive")]
        refs = {n["NodeManagerAddress"]: probe.options(scheduling_strategy=NodeAffinitySchedulingStrategy(
            n["NodeID"], soft=False)).remote(markers, token) for n in nodes}
        for host, ref in refs.items():
            missing = ray.get(ref)
            if missing:
                raise SweepError(f"output directory {str(Path(missing[0]).parent)!r} is not shared with the Ray "
                                 f"node {host}: put it on a filesystem every node mounts at the same path")
    finally:
        for m in markers:
            Path(m).unlink(missing_ok=True)


def _read_markers(markers: list[str], token: str) -> list[str]:
    """The markers this node cannot read (or reads with other contents)."""
    missing = []
    for m in markers:
        try:
            if Path(m).read_text() != token:
                missing.append(m)
        except OSError:
            missing.append(m)
    return missing


# ------------------------------------------------------------------------------------------------ the store
def store_path(store: Path, task: Task) -> Path:
    """Where ``task``'s result is kept in the store directory ``store`` (``<store>/<task key>.json``)."""
    return store / f"{task.key()}.json"


def _save(store: Path, task: Task, result: TrialResult) -> None:
    """Write one finished trial atomically (temporary file, fsync, rename)."""
    path = store_path(store, task)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    arguments = json.loads(json.dumps(task.kwargs, default=repr))  # provenance only: repr what JSON cannot hold
    try:
        text = json.dumps(asdict(result) | {"key": task.key(), "kwargs": arguments})
    except TypeError as exc:  # a value that would come back changed on resume
        raise TypeError(f"trial {task.name!r}: its result cannot be stored as JSON ({exc}); return plain numbers, "
                        "strings, lists and dicts, or run without a store") from None
    with tmp.open("w") as fh:
        fh.write(text)
        fh.flush()
        os.fsync(fh.fileno())
    tmp.replace(path)


def _load(store: Path, task: Task) -> TrialResult | None:
    path = store_path(store, task)
    if not path.exists():
        return None
    try:  # NaN / Infinity are refused: a stored result is standard JSON, never a silent NaN
        rec = json.loads(path.read_text(), parse_constant=_no_constant)
    except (OSError, UnicodeDecodeError, ValueError, RecursionError):  # a damaged file: run the trial again
        return None
    attempts, wall = (rec.get("attempts"), rec.get("wall_s")) if isinstance(rec, dict) else (None, None)
    if (not isinstance(rec, dict) or rec.get("status") != "ok" or rec.get("key") != task.key() or "value" not in rec
            or isinstance(attempts, bool) or not isinstance(attempts, int) or attempts < 1
            or isinstance(wall, bool) or not isinstance(wall, (int, float)) or not wall >= 0):
        return None  # failed, another trial's result copied here, or damaged: run the trial again
    return TrialResult(name=task.name, status="ok", value=rec["value"], attempts=attempts, wall_s=float(wall),
                       resumed=True)


def _no_constant(name: str) -> Any:
    raise ValueError(f"non-standard JSON constant {name}")


# ------------------------------------------------------------------------------------------------ the engine
def run_sweep(
    tasks: Sequence[Task],
    backend: str = "process",
    workers: int | None = None,
    *,
    retries: int = 2,
    retry_on: tuple[type[BaseException], ...] = TRANSIENT_ERRORS,
    store: str | os.PathLike[str] | None = None,
    resume: bool = False,
    address: str | None = None,
    temp_dir: str | os.PathLike[str] | None = None,
    shared_dirs: Sequence[str | os.PathLike[str]] = (),
    progress: bool = False,
    on_result: Callable[[int, TrialResult], None] | None = None,
) -> list[TrialResult]:
    """Run ``tasks``; return one :class:`TrialResult` per task, in the order of ``tasks``.

    backend: ``serial`` (in this process), ``process`` (a pool of ``workers`` spawned processes, default
      ``cpu_count // max(cpus)``) or ``ray`` (``pip install 'marl-isac[ray]'``; the cluster at ``address`` /
      ``RAY_ADDRESS``, else a loopback-only local instance of ``workers`` CPUs with its files under ``temp_dir``,
      see :func:`ray_session`).
    retries: further attempts after a transient failure (see the module docstring); ``retry_on`` the exception
      types of a task that count as transient.
    store: a directory on the driver where each successful result is written as it arrives (values must be JSON
      serialisable); ``resume`` loads the results found there instead of rerunning those trials (a store that
      holds results refuses to be reused without it).
    shared_dirs: directories the tasks themselves write on the node that runs them; on Ray each must be absolute and
      shared by every node (checked first).
    progress: a tqdm bar over trials; ``on_result(index, result)`` is called for each trial as it is settled (for
      the results loaded by ``resume`` first, before any task runs; an exception it raises stops the sweep).
    """
    if backend not in BACKENDS:
        raise ValueError(f"backend = {backend!r}: must be one of {', '.join(BACKENDS)}")
    if workers is not None and (isinstance(workers, bool) or not isinstance(workers, int)
                                or not 1 <= workers <= max_workers()):
        raise ValueError(f"workers = {workers!r}: must be an integer in [1, {max_workers()}] ({WORKERS_PER_CPU} x the "
                         "CPUs of this machine)")
    if isinstance(retries, bool) or not isinstance(retries, int) or retries < 0:
        raise ValueError(f"retries = {retries!r}: must be an integer >= 0")
    results: list[TrialResult | None] = [None] * len(tasks)
    store_dir = Path(store) if store is not None else None
    if store_dir is not None:
        store_dir.mkdir(parents=True, exist_ok=True)
        if resume:
            results = [_load(store_dir, t) for t in tasks]
        elif any(store_path(store_dir, t).exists() for t in tasks):
            raise FileExistsError(f"{store_dir} holds results of this sweep: resume it (--resume) or pick another "
                                  "output directory")
    todo = [i for i, r in enumerate(results) if r is None]
    from tqdm import tqdm

    bar = tqdm(total=len(tasks), initial=len(tasks) - len(todo), disable=not progress, unit="trial",
               dynamic_ncols=True)
    try:
        for i, r in enumerate(results):
            if r is not None and on_result is not None:
                on_result(i, r)
        if todo:
            with _open_backend(backend, tasks, todo, workers, retry_on, address, temp_dir, shared_dirs) as runner:
                _drive(runner, tasks, todo, results, retries, store_dir, bar, on_result)
    finally:
        bar.close()
    return [r for r in results if r is not None]


@contextmanager
def _open_backend(backend: str, tasks: Sequence[Task], todo: list[int], workers: int | None,
                  retry_on: tuple[type[BaseException], ...], address: str | None,
                  temp_dir: str | os.PathLike[str] | None, shared_dirs: Sequence[str | os.PathLike[str]]
                  ) -> Iterator[Any]:
    threads = max(tasks[i].cpus for i in todo)
    with ExitStack() as stack:
        if backend == "serial":
            runner: Any = _Serial(retry_on)
        elif backend == "process":
            n = workers or max((os.cpu_count() or 1) // threads, 1)
            runner = _Pool(min(n, len(todo)), threads, retry_on)
        else:
            ray = stack.enter_context(ray_session(address, temp_dir, num_cpus=workers))
            check_shared_dirs(ray, shared_dirs)
            runner = _Ray(ray, retry_on)
        with closing(runner):
            yield runner


def _drive(runner: Any, tasks: Sequence[Task], todo: list[int], results: list[TrialResult | None], retries: int,
           store: Path | None, bar: Any, on_result: Callable[[int, TrialResult], None] | None) -> None:
    """Keep the runner fed (at most its capacity in flight), retry transient failures, settle the rest."""
    queue = deque(todo)
    attempts = dict.fromkeys(todo, 0)
    inflight = 0
    while queue or inflight:
        while queue and inflight < runner.capacity:
            i = queue.popleft()
            runner.submit(i, tasks[i])
            inflight += 1
        for i, out in runner.wait():
            inflight -= 1
            attempts[i] += 1
            if not out.ok and out.transient and attempts[i] <= retries:
                queue.appendleft(i)
                continue
            res = TrialResult(name=tasks[i].name, status="ok" if out.ok else "failed", value=out.value,
                              error=out.error, attempts=attempts[i], wall_s=out.wall_s)
            if res.ok and store is not None:
                _save(store, tasks[i], res)
            results[i] = res
            bar.update(1)
            if on_result is not None:
                on_result(i, res)
