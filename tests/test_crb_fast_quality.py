"""``crb_fast`` without start-point misses: its cold solve against an independent stronger search, on random slots
of many shapes and on slots of the shipped multi-target scenarios, and against its own answers of before the
warm-start redesign on the 500 optimality-test slots of ``tests/test_multi_target.py``.

The reference of a slot is the best of (a) ``crb_fast`` itself, (b) ``crb_fast`` with another seed and a much
larger start set (8 random directions, the 24 best of 2,048 sampled points, 64 assignments) and (c) the generic
multi-start SLSQP of :mod:`marl_isac.beamforming.reference` over the whole null space from random points and from
(a) and (b). A miss is (a) above the reference; the issue's bounds: never more than 0.01 % above it, below 1e-6 %
in the median. The default run checks 28 slots of small fleets; ``pytest -m slow`` 360 more slots in three parts (K
up to 8, T up to 4): a method that misses one slot in 100 passes the slow check with probability 0.99^360 = 2.7 %.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from marl_isac.beamforming import CRBFastBeamformer, SlotCSI, crb_objective
from marl_isac.beamforming.instances import random_slot, scenario_slots, stack_slots
from marl_isac.beamforming.reference import multistart_reference
from marl_isac.config import load_scenario

TODAY = Path(__file__).parent / "golden" / "crb_fast_before_warm_starts.npz"
MISS = 1e-4  # 0.01 %
MEDIAN = 1e-8  # 1e-6 %


def _batched(bf: CRBFastBeamformer, csis: list[SlotCSI]) -> list[np.ndarray]:
    """The beams of every slot, the slots of one shape (K, T, C, L) solved in one batched call."""
    out: list[np.ndarray | None] = [None] * len(csis)
    groups: dict[tuple, list[int]] = {}
    for i, c in enumerate(csis):
        groups.setdefault((c.n_uavs, c.n_targets, c.n_cus, c.n_antennas), []).append(i)
    for idx in groups.values():
        w = bf(stack_slots([csis[i] for i in idx])).w
        for j, i in enumerate(idx):
            out[i] = w[j]
    return out


def _rows(csi: SlotCSI) -> list[SlotCSI]:
    return [csi.at((i,)) for i in range(csi.batch_shape[0])]


def random_slots(seed: int, n: int, k_max: int, t_max: int, k_min: int = 1) -> list[SlotCSI]:
    """n feasible random slots (K k_min..k_max, T 2..t_max, C 1..2, L 4..8, gamma 0/10/20 dB, random or zero
    phases); every fifth with the CUs' budgets cut to 1e-3 (the SINR constraints strongly active)."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        k, t, c = int(rng.integers(k_min, k_max + 1)), int(rng.integers(2, t_max + 1)), int(rng.integers(1, 3))
        csi = random_slot(rng, k, t, c, int(rng.choice([4, 6, 8])), gamma_db=float(rng.choice([0.0, 10.0, 20.0])),
                          complex_phases=bool(rng.integers(0, 2)))
        if i % 5 == 4:
            budget = csi.interference_budget() * 1e-3
            csi = replace(csi, signal_cu=csi.gamma * (budget + csi.noise_cu))
        out.append(csi)
    return out


def shipped_slots(seed: int, per_scenario: int, names: tuple[str, ...]) -> list[SlotCSI]:
    """Slots of shipped multi-target scenarios (UAVs anywhere in the area, the env's fading, phases and BS beam)."""
    rng = np.random.default_rng(seed)
    return [c for name in names for c in _rows(scenario_slots(load_scenario(name), rng, per_scenario))]


def gaps(csis: list[SlotCSI], restarts: int) -> np.ndarray:
    """objective / reference - 1 of the default crb_fast on every slot (module docstring)."""
    fast = _batched(CRBFastBeamformer(), csis)
    strong = _batched(CRBFastBeamformer(n_random=8, n_sample=2048, n_keep=24, n_assign=64, seed=1), csis)
    out = []
    for i, (c, w, w2) in enumerate(zip(csis, fast, strong, strict=True)):
        _, ref = multistart_reference(c, "mean", restarts=restarts, seed=i, starts=[w, w2])
        ref = min(ref, crb_objective(c, w2))
        out.append(crb_objective(c, w) / ref - 1.0)
    return np.array(out)


def test_no_start_point_misses_on_small_fleets() -> None:
    """20 random slots (K <= 3, T <= 3) and 8 of two_uav_two_target and three_uav_three_target: never more than
    0.01 % above the reference (here without random SLSQP restarts), below 1e-6 % in the median."""
    csis = random_slots(2100, 20, 3, 3) + shipped_slots(2101, 4, ("two_uav_two_target", "three_uav_three_target"))
    g = gaps(csis, restarts=0)
    assert np.max(g) <= MISS, np.sort(g)[-5:]
    assert np.median(g) <= MEDIAN


@pytest.mark.slow
@pytest.mark.parametrize("part", ["small", "large", "shipped"])
def test_no_start_point_misses_many(part: str) -> None:
    """360 slots in three parts: 260 random with K <= 3 and T <= 4 ("small"); 40 random with 4 <= K <= 8 and T <= 4
    ("large", one SLSQP restart: the whole null space of 8 UAVs has up to 112 real unknowns); 60 of the three
    shipped multi-target scenarios, the 8-UAV swarm included ("shipped"). The same bounds in every part."""
    csis, restarts = {
        "small": lambda: (random_slots(2200, 260, 3, 4), 2),
        "large": lambda: (random_slots(2202, 40, 8, 4, k_min=4), 1),
        "shipped": lambda: (shipped_slots(2201, 20, ("two_uav_two_target", "three_uav_three_target",
                                                      "eight_uav_three_target")), 2),
    }[part]()
    g = gaps(csis, restarts=restarts)
    assert np.max(g) <= MISS, np.sort(g)[-5:]
    assert np.median(g) <= MEDIAN


def _never_worse(name: str, seed: int, n: int, rows: slice) -> None:
    from test_multi_target import instances

    csis = instances(seed, n)[rows]
    w = _batched(CRBFastBeamformer(), csis)
    now = np.array([crb_objective(c, x) for c, x in zip(csis, w, strict=True)])
    ratio = now / np.load(TODAY)[name][rows] - 1.0
    assert np.max(ratio) <= 1e-9, (name, np.argmax(ratio), np.max(ratio))


def test_never_worse_than_before_warm_starts() -> None:
    """The first 60 of the 500 optimality-test slots of tests/test_multi_target.py (its instances(100, 200)): the
    default crb_fast's mean CRB is nowhere above the answer of the code before this redesign (commit 40de945, frozen
    in tests/golden/crb_fast_before_warm_starts.npz) by more than rounding (1e-9 relative)."""
    _never_worse("default", 100, 200, slice(0, 60))


@pytest.mark.slow
def test_never_worse_than_before_warm_starts_all_500() -> None:
    """The same on the other 440 of the 500 slots (instances(100, 200) and instances(300, 300))."""
    _never_worse("default", 100, 200, slice(60, None))
    _never_worse("slow_mean", 300, 300, slice(None))
