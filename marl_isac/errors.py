"""Exceptions shared across the library; :class:`prefix_errors`, which says where a ConfigError came from,
:func:`positive_integers`, the check of counting arguments, :func:`is_finite_number`, the check of a number,
:func:`path_name`, the check of a name that becomes a file or directory name, and :func:`not_a_regular_file`, what
an input path is when it is no regular file."""

import math
import numbers
import os
import re
import stat
from typing import Any

import numpy as np


class ConfigError(ValueError):
    """A configuration value is missing, of the wrong type, or out of its allowed range.

    The message always names the field, the offending value and what is allowed.
    """


class ActionError(ValueError):
    """An agent's action has the wrong shape, dtype, or holds a non-finite value."""


class prefix_errors:
    """Context manager: a :class:`ConfigError` raised inside the block becomes one ``error`` (a ConfigError or
    ValueError class) whose message is ``prefix`` followed by the original message (the file or entry it came from).
    """

    def __init__(self, prefix: str, error: type[ValueError] = ConfigError) -> None:
        self.prefix, self.error = prefix, error

    def __enter__(self) -> None:
        return None

    def __exit__(self, kind: type[BaseException] | None, exc: BaseException | None, tb: Any) -> None:
        if isinstance(exc, ConfigError):
            raise self.error(f"{self.prefix}{exc}") from None


def positive_integers(owner: str, **values: Any) -> list[int]:
    """Constructor arguments that count something (dims, runs, capacities) as ints, in the order given.

    Raises:
        ConfigError: ``OWNER.NAME = VALUE: must be an integer >= 1`` for the first that is not (a bool is not).
    """
    for name, value in values.items():
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
            raise ConfigError(f"{owner}.{name} = {value!r}: must be an integer >= 1")
    return [int(v) for v in values.values()]


def is_finite_number(value: Any) -> bool:
    """Whether ``value`` is a real number (an int or float of Python or numpy, not a bool) whose float value is
    finite; an int beyond the float range (|x| > ~1.8e308) is not, since it cannot be converted."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Real):
        return False
    try:
        return math.isfinite(float(value))
    except OverflowError:
        return False


#: The one rule for a name that becomes a path component (a sweep's default output directory ``sweeps/NAME``, a
#: study's run directories ``runs/SETTING-kK-METHOD``): 1 to 64 ASCII letters, digits, ``_``, ``-`` and ``.``, not
#: starting with ``.`` or ``-``, so it can name neither a parent (``..``), a root (``/tmp/x``), a subdirectory
#: (``a/b``) nor a hidden file or an option.
PATH_NAME = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_.-]{0,63}")
PATH_NAME_RULE = ("a name of 1 to 64 letters, digits, '_', '-' or '.', not starting with '.' or '-' (it names a "
                  "directory: no '/' and no '..')")


def path_name(field: str, value: Any) -> str:
    """``value`` if it is a name that may become a path component (:data:`PATH_NAME`), else one ConfigError
    ``FIELD = VALUE: must be ...`` (``field`` is the message's name of the field, e.g. ``"s.toml: name"``)."""
    if not isinstance(value, str) or PATH_NAME.fullmatch(value) is None:
        raise ConfigError(f"{field} = {value!r}: must be {PATH_NAME_RULE}")
    return value


def not_a_regular_file(path: str | os.PathLike[str] | int) -> str | None:
    """What ``path`` (or an open file descriptor) is when it exists but is no regular file (symbolic links
    followed): ``"is a directory"``, ``"is not a regular file (a FIFO)"``, ... ; None when it is a regular file or
    does not exist (or cannot be examined: the caller's open then says why). Nothing is opened, so a FIFO never
    blocks and a device is never read."""
    try:
        mode = os.stat(path).st_mode
    except (OSError, ValueError, OverflowError):
        return None
    if stat.S_ISREG(mode):
        return None
    if stat.S_ISDIR(mode):
        return "is a directory"
    kinds = ((stat.S_ISFIFO, "a FIFO"), (stat.S_ISCHR, "a character device"), (stat.S_ISBLK, "a block device"),
             (stat.S_ISSOCK, "a socket"))
    kind = next((name for test, name in kinds if test(mode)), "not a file")
    return f"is not a regular file ({kind})"
