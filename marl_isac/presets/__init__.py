"""The ready scenarios and agent specs, shipped inside the package and found by name.

The TOML files live in this package (``marl_isac/presets/envs/*.toml``, ``marl_isac/presets/agents/*.toml``), so a
wheel carries them; the repository's top-level ``envs/`` and ``agents/`` are symbolic links to these two folders,
the user-facing names of the same files (one copy). :func:`resolve_preset` is the one place where a scenario or
agent-spec argument becomes a file:

- an existing file path is used as given (``"my_runs/scenario.toml"``, ``"envs/paper.toml"`` in the repository);
- otherwise a bare name (``"paper"``, ``"sac.toml"``) or the repository-relative form (``"envs/paper.toml"``,
  ``"agents/sac.toml"``) names a preset, from any working directory and in any install (editable, wheel, sdist).
"""

from __future__ import annotations

import os
from importlib.resources import files
from pathlib import Path

from marl_isac.errors import ConfigError, not_a_regular_file

__all__ = ["PRESET_KINDS", "available_presets", "preset_dir", "resolve_preset"]

#: Preset folders and what their files describe (used in error messages).
PRESET_KINDS: dict[str, str] = {"envs": "scenario", "agents": "agent spec"}


def preset_dir(kind: str) -> Path:
    """The folder of the ready presets of ``kind`` (``"envs"`` or ``"agents"``) inside the installed package."""
    if kind not in PRESET_KINDS:
        raise ValueError(f"kind = {kind!r}: must be one of {list(PRESET_KINDS)}")
    root = files(__name__) / kind
    if not isinstance(root, Path):  # a zipped install: the loaders below need real files
        raise RuntimeError(f"marl_isac presets at {root}: the package must be installed as files, not zipped")
    return root


def available_presets(kind: str) -> list[str]:
    """Names (file stems) of the ready presets of ``kind``, sorted."""
    d = preset_dir(kind)
    return sorted(p.stem for p in d.glob("*.toml")) if d.is_dir() else []


def resolve_preset(kind: str, source: str | os.PathLike[str]) -> Path:
    """The TOML file that ``source`` names: an existing file as given, else a ready preset of ``kind``.

    Raises a :class:`ConfigError` naming the argument and the available preset names when neither exists, or
    saying what it is when it exists but is no regular file (a directory, a FIFO, a device).
    """
    path = Path(source)
    if path.is_file():
        return path
    what = not_a_regular_file(path)
    if what is not None:  # it exists: say what it is (a directory, a FIFO, a device), never read it
        raise ConfigError(f"{PRESET_KINDS[kind]} = {str(source)!r}: {what}, not a {PRESET_KINDS[kind]} TOML file")
    if not path.is_absolute() and path.parent in (Path("."), Path(kind)):
        d = preset_dir(kind)
        for cand in (d / path.name, d / f"{path.name}.toml"):
            if cand.is_file():
                return cand
    what = PRESET_KINDS[kind]
    raise ConfigError(f"{what} = {str(source)!r}: no such file, and not the name of a ready {what} "
                      f"(available: {', '.join(available_presets(kind)) or 'none'})")
