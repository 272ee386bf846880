"""Vector norms and sums over the last axis, for the small arrays of the slot physics.

``np.linalg.norm`` and ``np.sum`` spend most of their time on small arrays in argument handling; these call the
ufunc reductions directly and compute the same numbers (``sqrt(add.reduce(|x|^2))``, as ``np.linalg.norm`` does
for a vector norm along an axis).
"""

from __future__ import annotations

import numpy as np

_add = np.add.reduce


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
