"""Exceptions shared across the library; :class:`prefix_errors`, which says where a ConfigError came from,
:func:`positive_integers`, the check of counting arguments, and :func:`is_finite_number`, the check of a number."""

import math
import numbers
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
