"""Checkpoint files: tensors plus JSON metadata, written atomically and read without running any code.

A checkpoint is one file written by ``torch.save`` (its zip format) holding exactly this mapping::

    {"format": "marl-isac-checkpoint", "version": 2, "kind": KIND,
     "meta": "<a JSON text>", "tensors": {"path/of/a/tensor": Tensor, ...}}

``meta`` is the whole state as JSON (standard JSON: no NaN or Infinity) in which every tensor is replaced by
``{"$tensor": "path/of/a/tensor"}``; numpy generator states, counters, configurations and identities are plain
JSON numbers, strings, lists and objects (Python's ``json`` writes integers of any size and floats by their
shortest repr, so both round-trip exactly). The file is read with ``torch.load(..., weights_only=True)`` after
checking that it is a zip archive at all: the restricted unpickler admits tensors, strings, numbers and
containers and refuses anything else *before* calling it, so a tampered file (a pickle whose ``__reduce__``
would run a command) is refused and nothing in it runs. Every failure to read, whatever the damage (empty,
truncated, random bytes, foreign pickle, wrong structure), is one :class:`CheckpointError` with a one-line message
naming the file.

Writes go through :func:`atomic_write`: a temporary ``.NAME.XXXX.tmp`` in the same directory, flushed and
fsync'ed, then ``os.replace`` and an fsync of the directory, so ``NAME`` is always either the old or the new
complete file. A writer killed mid-save leaves its temporary file behind; :func:`remove_stale_temp_files`
removes such files (callers do it while holding the run directory's lock, when no live writer can exist).

See ``docs/checkpoints.md`` for the trainer's checkpoint contents and the run-directory rules.
"""

from __future__ import annotations

import contextlib
import csv
import io
import json
import math
import os
import pickle
import tempfile
import zipfile
from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path
from typing import IO, Any

import numpy as np
import torch

__all__ = [
    "FORMAT",
    "VERSION",
    "CheckpointError",
    "atomic_write",
    "decode",
    "encode",
    "free_space",
    "read_checkpoint",
    "remove_stale_temp_files",
    "write_checkpoint",
    "write_csv",
]

FORMAT = "marl-isac-checkpoint"
VERSION = 3  # 3: learners' reward handling (shaping, reward_norm) and exploration noise changed
_TENSOR_KEY = "$tensor"
_TOP_KEYS = {"format", "version", "kind", "meta", "tensors"}


class CheckpointError(ValueError):
    """A checkpoint cannot be read, is not a marl-isac checkpoint, or does not fit what it is loaded into.

    The message is one line naming the file (and, where it applies, the field and what was expected).
    """


# ----------------------------------------------------------------------------------------------------------------
# tensors + JSON
# ----------------------------------------------------------------------------------------------------------------
def _compact(t: torch.Tensor) -> torch.Tensor:
    """``t`` detached on the CPU with a storage of its own (``torch.save`` writes a view's whole storage)."""
    t = t.detach().cpu()
    if (not t.is_contiguous() or t.storage_offset() != 0
            or t.untyped_storage().nbytes() != t.numel() * t.element_size()):
        t = t.contiguous().clone()
    return t


def encode(tree: Any) -> tuple[Any, dict[str, torch.Tensor]]:
    """Split a state into a JSON-able tree and its tensors.

    Accepted leaves: ``None``, ``bool``, ``int``, finite ``float`` (numpy scalars too), ``str`` and tensors;
    containers: mappings with string keys and lists/tuples (tuples come back as lists). A tensor at path
    ``a/b/0`` becomes ``{"$tensor": "a/b/0"}``.

    Raises:
        TypeError: a leaf of another type, a non-string key, or a non-finite float.
    """
    tensors: dict[str, torch.Tensor] = {}

    def walk(x: Any, path: str) -> Any:
        if isinstance(x, torch.Tensor):
            tensors[path] = _compact(x)
            return {_TENSOR_KEY: path}
        if x is None or isinstance(x, (bool, str)):
            return x
        if isinstance(x, (int, np.integer)):
            return int(x)
        if isinstance(x, (float, np.floating)):
            if not math.isfinite(float(x)):
                raise TypeError(f"checkpoint state {path or '/'}: non-finite float {x!r} (not standard JSON)")
            return float(x)
        if isinstance(x, Mapping):
            out = {}
            for k, v in x.items():
                if not isinstance(k, str) or k == _TENSOR_KEY:
                    raise TypeError(f"checkpoint state {path or '/'}: key {k!r} (keys must be strings, "
                                    f"not {_TENSOR_KEY!r})")
                out[k] = walk(v, f"{path}/{k}" if path else k)
            return out
        if isinstance(x, (list, tuple)):
            return [walk(v, f"{path}/{i}" if path else str(i)) for i, v in enumerate(x)]
        raise TypeError(f"checkpoint state {path or '/'}: {type(x).__name__} is not storable "
                        f"(tensors, numbers, strings, booleans, None, lists and string-keyed mappings only)")

    return walk(tree, ""), tensors


def decode(tree: Any, tensors: Mapping[str, torch.Tensor]) -> Any:
    """Inverse of :func:`encode`.

    Raises:
        CheckpointError: a ``{"$tensor": ...}`` reference to a tensor that is not there.
    """
    if isinstance(tree, dict):
        if set(tree) == {_TENSOR_KEY}:
            name = tree[_TENSOR_KEY]
            if not isinstance(name, str) or name not in tensors:
                raise CheckpointError(f"tensor {name!r} is referenced but not stored")
            return tensors[name]
        return {k: decode(v, tensors) for k, v in tree.items()}
    if isinstance(tree, list):
        return [decode(v, tensors) for v in tree]
    return tree


def _reject_constant(name: str) -> Any:
    raise ValueError(f"{name} is not standard JSON")


# ----------------------------------------------------------------------------------------------------------------
# files
# ----------------------------------------------------------------------------------------------------------------
def _fsync_dir(directory: Path) -> None:
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:
        return
    try:
        with contextlib.suppress(OSError):
            os.fsync(fd)
    finally:
        os.close(fd)


def atomic_write(path: str | os.PathLike[str], write: Callable[[IO[bytes]], None]) -> None:
    """Write ``path`` through ``write(fh)`` so that it is never seen partial: a temporary file
    ``.NAME.XXXX.tmp`` in the same directory, fsync, ``os.replace``, fsync of the directory. On any error the
    temporary file is removed and ``path`` keeps its previous content; the error propagates (an ``OSError``
    such as ENOSPC as it is). Creates missing parent directories. The new file gets the mode of the one it
    replaces (0o644 for a new one)."""
    dst = Path(path)
    dst.parent.mkdir(parents=True, exist_ok=True)
    try:
        mode = dst.stat().st_mode & 0o777  # keep the mode of the file it replaces
    except OSError:
        mode = 0o644
    fd, tmp = tempfile.mkstemp(prefix=f".{dst.name}.", suffix=".tmp", dir=dst.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            os.fchmod(fh.fileno(), mode)
            write(fh)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, dst)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
    _fsync_dir(dst.parent)


def write_csv(path: str | os.PathLike[str], rows: Sequence[Mapping[str, Any]], fields: Sequence[str] | None = None
              ) -> None:
    """Write ``rows`` as CSV under the header ``fields`` (default: the first row's keys) with :func:`atomic_write`."""
    text = io.StringIO(newline="")
    w = csv.DictWriter(text, fieldnames=list(rows[0]) if fields is None else fields)
    w.writeheader()
    w.writerows(rows)
    atomic_write(path, lambda fh: fh.write(text.getvalue().encode()))


def remove_stale_temp_files(directory: str | os.PathLike[str], names: Iterable[str]) -> list[Path]:
    """Remove the temporary files of interrupted :func:`atomic_write` calls for ``names`` in ``directory``.

    Only safe while no writer can be alive (the caller holds the directory's lock). Returns what was removed.
    """
    d = Path(directory)
    removed = []
    for name in names:
        for p in sorted(d.glob(f".{name}.*.tmp")):  # the temporary files atomic_write makes for NAME
            try:
                p.unlink()
            except FileNotFoundError:
                continue
            removed.append(p)
    return removed


def write_checkpoint(path: str | os.PathLike[str], kind: str, state: Mapping[str, Any]) -> None:
    """Write ``state`` (see :func:`encode`) as a checkpoint of the given ``kind`` atomically.

    Raises:
        TypeError: ``state`` holds something that is not storable.
        OSError: the file could not be written (the previous file at ``path``, if any, is intact).
    """
    meta, tensors = encode(state)
    payload = {"format": FORMAT, "version": VERSION, "kind": kind,
               "meta": json.dumps(meta, allow_nan=False, separators=(",", ":")), "tensors": tensors}
    atomic_write(path, lambda fh: _torch_save(payload, fh, path))


class _Writes:
    """The file object ``torch.save`` writes through, remembering the ``OSError`` of a failed write: torch's zip
    writer reports it as ``RuntimeError: [enforce fail at inline_container.cc:...] unexpected pos`` (the OSError
    only as its context), which :func:`_torch_save` turns back into the OSError."""

    def __init__(self, fh: IO[bytes]) -> None:
        self.fh = fh
        self.error: OSError | None = None

    def write(self, data: bytes) -> int:
        try:
            return self.fh.write(data)
        except OSError as exc:
            self.error = exc
            raise

    def flush(self) -> None:
        self.fh.flush()


def _torch_save(payload: Any, fh: IO[bytes], path: str | os.PathLike[str]) -> None:
    """``torch.save(payload, fh)``; a write that failed (disk full, quota, file size limit) is raised as that
    ``OSError``, with ``path`` as its file name, not as torch's RuntimeError."""
    writer = _Writes(fh)
    try:
        torch.save(payload, writer)  # type: ignore[arg-type]
    except RuntimeError:
        if writer.error is None:
            raise
        err = writer.error
        raise OSError(err.errno, err.strerror or str(err), os.fspath(path)) from None


def free_space(directory: str | os.PathLike[str]) -> str:
    """The space left to an unprivileged writer on the file system of ``directory``, e.g. ``"1.9 MB"`` (decimal
    units), or ``"unknown"`` when it cannot be read."""
    try:
        st = os.statvfs(directory)
    except OSError:
        return "unknown"
    n = float(st.f_bavail * st.f_frsize)
    for unit in ("B", "kB", "MB", "GB"):
        if n < 1000:
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1000
    return f"{n:.1f} TB"


def read_checkpoint(path: str | os.PathLike[str], kind: str) -> dict[str, Any]:
    """Read a :func:`write_checkpoint` file of the given ``kind`` without running any code from it.

    Returns:
        The state mapping, tensors on the CPU.

    Raises:
        CheckpointError: missing, empty, truncated or corrupt file, a pickle with objects other than tensors and
            plain data (refused before anything in it runs), another format, version or kind, or metadata that
            is not standard JSON. One line, naming the file.
    """
    p = Path(path)
    if not p.is_file():
        raise CheckpointError(f"{p}: no such checkpoint file")
    try:
        size = p.stat().st_size
        is_zip = zipfile.is_zipfile(p)
    except OSError as exc:
        raise CheckpointError(f"{p}: cannot read the checkpoint ({exc.strerror or exc})") from None
    if size == 0:
        raise CheckpointError(f"{p}: empty file (0 bytes), not a checkpoint")
    if not is_zip:
        raise CheckpointError(f"{p}: not a marl-isac checkpoint (not a torch zip archive: truncated, corrupt, "
                              f"or a bare pickle, which is never loaded)")
    try:
        obj = torch.load(p, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError:
        raise CheckpointError(f"{p}: refused: the file holds objects other than tensors and plain data (a "
                              f"tampered or foreign pickle); nothing in it was run") from None
    except Exception as exc:  # noqa: BLE001 - whatever the damage, one line naming the file
        raise CheckpointError(f"{p}: unreadable checkpoint (truncated or corrupt: {type(exc).__name__})") from None
    if not isinstance(obj, dict) or obj.get("format") != FORMAT:
        raise CheckpointError(f"{p}: not a marl-isac checkpoint (no format = {FORMAT!r}; written by another "
                              f"program or by an older marl-isac)")
    if obj.get("version") != VERSION:
        raise CheckpointError(f"{p}: checkpoint format version {obj.get('version')!r}, this marl-isac reads "
                              f"version {VERSION}")
    if set(obj) != _TOP_KEYS:
        raise CheckpointError(f"{p}: unexpected top-level entries {sorted(set(obj) ^ _TOP_KEYS)}")
    if obj["kind"] != kind:
        raise CheckpointError(f"{p}: holds a {obj['kind']!r} checkpoint, expected {kind!r}")
    tensors = obj["tensors"]
    if not isinstance(tensors, dict) or not all(
            isinstance(k, str) and isinstance(v, torch.Tensor) for k, v in tensors.items()):
        raise CheckpointError(f"{p}: 'tensors' must map names to tensors")
    if not isinstance(obj["meta"], str):
        raise CheckpointError(f"{p}: 'meta' must be a JSON text")
    try:
        meta = json.loads(obj["meta"], parse_constant=_reject_constant)
    except (ValueError, RecursionError) as exc:
        raise CheckpointError(f"{p}: metadata is not standard JSON ({str(exc).splitlines()[0]})") from None
    try:
        state = decode(meta, tensors)
    except CheckpointError as exc:
        raise CheckpointError(f"{p}: {exc}") from None
    if not isinstance(state, dict):
        raise CheckpointError(f"{p}: metadata must be a JSON object")
    return state


# ----------------------------------------------------------------------------------------------------------------
# validated access to a decoded state (for load_state_dict implementations)
# ----------------------------------------------------------------------------------------------------------------
def get(state: Any, key: str, kind: type | tuple[type, ...], where: str) -> Any:
    """``state[key]``, which must be an instance of ``kind`` (``bool`` is not an ``int`` here).

    Raises:
        ValueError: ``state`` is not a mapping, the key is missing or the value has another type.
    """
    if not isinstance(state, Mapping):
        raise ValueError(f"{where}: expected a mapping, got {type(state).__name__}")
    if key not in state:
        raise ValueError(f"{where}.{key}: missing")
    value = state[key]
    kinds = kind if isinstance(kind, tuple) else (kind,)
    expected = "/".join(k.__name__ for k in kinds)
    if isinstance(value, bool) and bool not in kinds:
        raise ValueError(f"{where}.{key} = {value!r}: expected {expected}")
    if not isinstance(value, kinds):
        raise ValueError(f"{where}.{key}: expected {expected}, got {type(value).__name__}")
    return value


def get_tensor(state: Any, key: str, shape: tuple[int, ...], dtype: torch.dtype, where: str) -> torch.Tensor:
    """``state[key]`` as a tensor of exactly this shape and dtype.

    Raises:
        ValueError: missing, not a tensor, or another shape or dtype (the message names both).
    """
    t = get(state, key, torch.Tensor, where)
    if tuple(t.shape) != tuple(shape) or t.dtype != dtype:
        raise ValueError(f"{where}.{key}: tensor of shape {tuple(t.shape)} and dtype {t.dtype}, expected shape "
                         f"{tuple(shape)} and dtype {dtype}")
    return t


def get_list(state: Any, key: str, length: int, where: str) -> list[Any]:
    """``state[key]`` as a list of exactly ``length`` entries.

    Raises:
        ValueError: missing, not a list, or another length.
    """
    value = get(state, key, list, where)
    if len(value) != length:
        raise ValueError(f"{where}.{key}: {len(value)} entries, expected {length}")
    return value


def set_numpy_state(rng: np.random.Generator, state: Any, where: str) -> None:
    """Restore a numpy generator from its ``bit_generator.state`` mapping (exactly, as JSON keeps big ints).

    Raises:
        ValueError: another bit generator, or a malformed state.
    """
    name = type(rng.bit_generator).__name__
    if not isinstance(state, Mapping) or state.get("bit_generator") != name:
        raise ValueError(f"{where}: expected a {name} generator state")
    try:
        rng.bit_generator.state = dict(state)
    except (TypeError, ValueError, KeyError, OverflowError) as exc:
        raise ValueError(f"{where}: malformed {name} state ({type(exc).__name__})") from None


def set_torch_state(gen: torch.Generator, state: Any, where: str) -> None:
    """Restore a torch generator from its ``get_state()`` tensor.

    Raises:
        ValueError: not a uint8 tensor of the generator's state size, or rejected by torch.
    """
    want = gen.get_state()
    if not isinstance(state, torch.Tensor) or state.dtype != want.dtype or state.shape != want.shape:
        raise ValueError(f"{where}: expected a {want.dtype} tensor of shape {tuple(want.shape)}")
    try:
        gen.set_state(state)
    except RuntimeError:
        raise ValueError(f"{where}: rejected by torch (malformed generator state)") from None
