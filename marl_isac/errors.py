"""Exceptions shared across the library, and :class:`prefix_errors`, which says where a ConfigError came from."""

from typing import Any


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
