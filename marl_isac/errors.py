"""Exceptions shared across the library."""


class ConfigError(ValueError):
    """A configuration value is missing, of the wrong type, or out of its allowed range.

    The message always names the field, the offending value and what is allowed.
    """


class ActionError(ValueError):
    """An agent's action has the wrong shape, dtype, or holds a non-finite value."""
