"""Distances and direction cosines in 3-D (x, y horizontal, z up, metres)."""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike

from marl_isac.physics.linalg import norm, vsum


def distance(src: ArrayLike, dst: ArrayLike) -> np.ndarray:
    """Euclidean distance between points of shape (..., 3), broadcast against each other."""
    return norm(np.asarray(dst, dtype=float) - np.asarray(src, dtype=float))


def direction_cosine(src: ArrayLike, dst: ArrayLike, axis: ArrayLike) -> np.ndarray:
    """sin(theta) of the line of sight src -> dst seen by an array at src whose axis is ``axis``.

    It is the cosine between the line of sight and the array axis (DESIGN.md section 3): theta = 0 is broadside.
    """
    d = np.asarray(dst, dtype=float) - np.asarray(src, dtype=float)
    ax = np.asarray(axis, dtype=float)
    ax = ax / norm(ax, keepdims=True)
    return vsum(d * ax) / norm(d)
