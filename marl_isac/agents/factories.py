"""Code that an agent file names by import path, ``"package.module:function"``: the one rule for reading and
importing such a reference (SAC's network factories ``[sac] actor`` / ``critic``; a learner's ``factory``).

Naming a factory runs code, as a Python config would: importing the module runs its top-level code, and the factory
is called later. So a reference is checked in two steps: its *form* when a file is loaded (:func:`parse_reference`,
nothing imported), and the *object* when a run starts (:func:`import_reference`: a Python function or class, not a
built-in such as ``os:system`` or ``builtins:eval``, reached through public attributes only).
"""

from __future__ import annotations

import importlib
import inspect
from typing import Any

from marl_isac.errors import ConfigError

__all__ = ["import_reference", "parse_reference"]


def parse_reference(where: str, value: Any) -> tuple[str, str]:
    """The (module, attribute path) of ``value`` = ``"package.module:function"``, checked by its form only (nothing
    imported): a module path and public attribute names (no ``_``-prefixed part).

    Raises:
        ConfigError: one line ``{where} = {value!r}: ...``.
    """
    module_name, _, attr = value.partition(":") if isinstance(value, str) else ("", "", "")
    if (not attr or not all(part.isidentifier() for part in module_name.split("."))
            or any(not part.isidentifier() or part.startswith("_") for part in attr.split("."))):
        raise ConfigError(f"{where} = {value!r}: expected a factory 'package.module:function' with public "
                          f"attribute names")
    return module_name, attr


def import_reference(where: str, value: str, signature: str) -> Any:
    """Import the module ``value`` names and return the function or class it names (nothing called).

    Args:
        where: the field, as messages name it (``"sac.actor"``, ``"factory"``).
        value: the reference ``"package.module:function"``.
        signature: what the factory takes and returns, for the message about an object that is no factory.

    Raises:
        ConfigError: a malformed reference, a module that cannot be imported (or raises while importing), no such
            attribute, or an object that is not a Python function or class; one line naming ``where``.
    """
    module_name, attr = parse_reference(where, value)
    at = f"{where} = {value!r}"
    try:
        obj: Any = importlib.import_module(module_name)
    except ImportError as exc:
        raise ConfigError(f"{at}: cannot import {module_name!r} ({' '.join(str(exc).split())})") from None
    except Exception as exc:  # the module's own code failed: its error, on one line
        raise ConfigError(f"{at}: importing {module_name!r} raised {type(exc).__name__}: "
                          f"{' '.join(str(exc).split())}") from None
    for part in attr.split("."):
        if not hasattr(obj, part):
            raise ConfigError(f"{at}: {module_name!r} has no attribute {attr!r}")
        obj = getattr(obj, part)
    if not (inspect.isfunction(obj) or inspect.isclass(obj)):
        what = "a built-in" if inspect.isbuiltin(obj) or inspect.ismethoddescriptor(obj) else type(obj).__name__
        raise ConfigError(f"{at}: {attr!r} is {what}, not a Python function or class {signature}")
    return obj
