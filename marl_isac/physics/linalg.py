"""Vector norms and sums over the last axis, for the small arrays of the slot physics.

``np.linalg.norm`` and ``np.sum`` spend most of their time on small arrays in argument handling; these call the
ufunc reductions directly and compute the same numbers (``sqrt(add.reduce(|x|^2))``, as ``np.linalg.norm`` does
for a vector norm along an axis).
"""

from __future__ import annotations

import numpy as np

_add = np.add.reduce


def const(value: float) -> np.ndarray:
    """A float64 constant as a read-only 0-d array, for the per-slot arithmetic on float64 (or complex128) arrays:
    the same numbers as the Python float, without numpy converting a Python scalar on every call (about a third of
    a small array's ufunc call). Not for float32 arrays, which a 0-d float64 array would promote."""
    out = np.array(value, dtype=float)
    out.setflags(write=False)
    return out


def vsum(x: np.ndarray, keepdims: bool = False) -> np.ndarray:
    """Sum over the last axis, (...)."""
    return _add(x, axis=-1, keepdims=keepdims)


def sq_norm(x: np.ndarray, keepdims: bool = False) -> np.ndarray:
    """||x||^2 over the last axis (real or complex x), (...)."""
    s = (x.conj() * x).real if x.dtype.kind == "c" else x * x
    return _add(s, axis=-1, keepdims=keepdims)


def norm(x: np.ndarray, keepdims: bool = False) -> np.ndarray:
    """||x|| over the last axis (real or complex x), (...)."""
    return np.sqrt(sq_norm(x, keepdims))
