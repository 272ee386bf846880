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

    It is the cosine between the line of sight and the array axis (docs/design.md §3): theta = 0 is broadside.
    """
    ax = np.asarray(axis, dtype=float)
    return line_of_sight(src, dst, ax / norm(ax, keepdims=True))[1]


def line_of_sight(src: ArrayLike, dst: ArrayLike, unit_axis: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
    """(distance |dst - src| in m, direction cosine sin(theta)) of the lines of sight src -> dst, from one difference.

    src, dst (..., 3) broadcast against each other; ``unit_axis`` (..., 3) the array axis at src, of unit length
    (:func:`direction_cosine` normalises it). Both outputs have the broadcast shape (...).
    """
    d = np.asarray(dst, dtype=float) - np.asarray(src, dtype=float)
    dist = norm(d)
    return dist, vsum(d * unit_axis) / dist
