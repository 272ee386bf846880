"""Directory locks: one process at a time writes a run, sweep or study directory.

A lock is an exclusive ``fcntl.flock`` on ``DIR/.lock``, a regular file holding the owner's pid (for messages). The
OS drops the flock when the process ends, even by SIGKILL, so a dead owner never blocks a directory; the lock file
itself is never removed (removing it would let two processes lock two different files). The lock file is opened
without following a symbolic link (``O_NOFOLLOW``) and without blocking (``O_NONBLOCK``), and must be a regular file
with one link: a ``.lock`` planted as a symbolic or hard link to another file, or as a FIFO or device, is refused,
so taking a lock never writes anywhere but ``DIR/.lock``.

Stdlib only (a sweep driver takes its lock before numpy or torch load).
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import os
import stat
from pathlib import Path

__all__ = ["LOCK", "DirectoryLock", "LockError"]

#: The lock file's name in the directory it locks.
LOCK = ".lock"


class LockError(ValueError):
    """A directory cannot be locked: another process holds it, or the directory or its lock file is unusable.

    The message is one line naming the directory (and the pid of the holder, where one holds it).
    """


class DirectoryLock:
    """An exclusive ``flock`` on ``DIRECTORY/.lock``; see the module docstring. Use :meth:`acquire`.

    Held until :meth:`release` (or leaving a ``with`` block) or until this object is collected.
    """

    def __init__(self, directory: Path, fd: int) -> None:
        self.directory = directory
        self._fd: int | None = fd

    @classmethod
    def acquire(cls, directory: str | os.PathLike[str], user: str = "process", hint: str = "pick another --out",
                error: type[ValueError] = LockError) -> DirectoryLock:
        """Create ``directory`` if needed and lock it, at once or not at all (never waits).

        Args:
            user: what holds such locks, for the message (``"training"``, ``"sweep"``, ``"study"``).
            hint: what to do instead, for the message.
            error: the exception class raised (a ``ValueError`` subclass taking one message).

        Raises:
            error: the directory is not a directory or cannot be created, its ``.lock`` is a symbolic link, a hard
                link, a FIFO or device, or cannot be opened, or another process (or another lock object of this
                process) holds it: one line naming the directory and, for a held lock, the holder's pid.
        """
        d = Path(directory)
        if d.exists() and not d.is_dir():
            raise error(f"{d}: exists and is not a directory")
        try:
            d.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise error(f"{d}: cannot create the directory ({exc.strerror or exc})") from None
        lock_path = d / LOCK
        try:
            fd = os.open(lock_path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC | os.O_NOFOLLOW | os.O_NONBLOCK, 0o644)
        except OSError as exc:
            if exc.errno == errno.ELOOP or lock_path.is_symlink():
                raise error(f"{lock_path} is a symbolic link: refusing to follow it (a lock file is written); "
                            f"remove it") from None
            raise error(f"{d}: not writable, cannot open its lock file {lock_path} ({exc.strerror or exc})"
                        ) from None
        try:
            info = os.fstat(fd)
            if not stat.S_ISREG(info.st_mode) or info.st_nlink > 1:
                what = "not a regular file" if not stat.S_ISREG(info.st_mode) else \
                    f"a hard link ({info.st_nlink} names for one file)"
                raise error(f"{lock_path} is {what}: refusing to use it as the lock file (it is written); remove it")
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                holder = _holder(fd)
                who = "this process" if holder == str(os.getpid()) else f"pid {holder}"
                raise error(f"{d} is in use by another {user} ({who}; lock {lock_path}): wait for it to end, or "
                            f"{hint}") from None
            except OSError as exc:
                raise error(f"{d}: cannot lock {lock_path} ({exc.strerror or exc})") from None
        except BaseException:
            os.close(fd)
            raise
        with contextlib.suppress(OSError):  # the pid is only for messages
            os.ftruncate(fd, 0)
            os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        return cls(d, fd)

    @property
    def held(self) -> bool:
        """Whether this object still holds the lock."""
        return self._fd is not None

    def release(self) -> None:
        """Release the lock (idempotent)."""
        if self._fd is not None:
            fd, self._fd = self._fd, None
            os.close(fd)  # closing the only descriptor of the open file drops the flock

    def __enter__(self) -> DirectoryLock:
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()

    def __del__(self) -> None:
        self.release()


def _holder(fd: int) -> str:
    """The pid written in a lock file, or ``"unknown"``."""
    try:
        text = os.pread(fd, 32, 0).decode(errors="replace").strip()
    except OSError:
        text = ""
    return text if text.isdigit() else "unknown"
