"""The exact beamformer's span basis refined in slots that have more axes than the channels (issue found by
``benchmarks/learning.py --uavs 2``: the best-response oracle's cost grid gives every fading sample its own CU
budget while a UAV's channels are shared by the samples, and ``_Span.refine`` failed to broadcast (n, 1, L)
channels to the (n, S) slots it was asked to refine)."""

from __future__ import annotations

import numpy as np

from marl_isac.beamforming.exact import _span_basis  # noqa: PLC2701 - the unit under test


def _pair(rng: np.random.Generator, shape: tuple[int, ...], L: int) -> tuple[np.ndarray, np.ndarray]:
    a = rng.normal(size=(*shape, L)) + 1j * rng.normal(size=(*shape, L))
    b = a * (1.0 + 1e-9 * rng.normal(size=(*shape, 1))) + 1e-7 * (rng.normal(size=(*shape, L)) + 0j)  # nearly || a
    return a, b


def test_refine_in_slots_with_more_axes_than_the_channels() -> None:
    rng = np.random.default_rng(3)
    n, s, L = 4, 5, 6
    a, b = _pair(rng, (n, 1), L)
    slots = rng.random((n, s)) < 0.5
    shared = _span_basis(a, b)
    shared.refine(slots)  # raised ValueError before (operands could not be broadcast)
    expanded = _span_basis(np.broadcast_to(a, (n, s, L)).copy(), np.broadcast_to(b, (n, s, L)).copy())
    expanded.refine(slots)
    assert shared.rest.shape == (n, s, L) and shared.beta2.shape == (n, s)
    np.testing.assert_array_equal(shared.rest, expanded.rest)  # each slot refined alone: the same numbers
    np.testing.assert_array_equal(shared.beta2, expanded.beta2)
    # refining really changed the refined slots only: the others keep the one-pass rest
    once = _span_basis(a, b)
    one_pass = np.broadcast_to(once.rest, (n, s, L))
    assert np.array_equal(shared.rest[~slots], one_pass[~slots]) and not np.array_equal(shared.rest[slots],
                                                                                          one_pass[slots])
    # what remains of rest along a after the second pass is at rounding level of ||b||
    along = np.abs(np.sum(np.conj(np.broadcast_to(a, (n, s, L))) * shared.rest, axis=-1))
    assert np.all(along[slots] <= 1e-12 * np.linalg.norm(np.broadcast_to(b, (n, s, L)), axis=-1)[slots]
                  * np.linalg.norm(np.broadcast_to(a, (n, s, L)), axis=-1)[slots])
