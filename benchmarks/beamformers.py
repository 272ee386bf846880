"""Time per solve of the beamformers on paper-like slots (Sec. IV geometry, UAV along its path, L antennas).

Reports, for L in {4, 8, 16, 32}: the median time of ``exact``, ``sdr`` (warm: after its cvxpy problem is compiled)
and ``mrt``, the first-call (compile + solve) time of ``sdr``, the objective ratio sdr/exact (zeta of eq. (6)) and
the speed ratio exact/sdr. Also the cost of the single-UAV ``exact`` call that the environment makes every step.

Run: ``.venv/bin/python benchmarks/beamformers.py [--repeats N]``.
"""

from __future__ import annotations

import argparse
import time
import timeit

import numpy as np

from marl_isac.beamforming import ExactBeamformer, MRTBeamformer, SlotCSI, objective
from marl_isac.beamforming.sdr import SDRBeamformer
from marl_isac.physics.arrays import steering_vector
from marl_isac.physics.channels import bs_cu_channel, rician_scatter, uav_cu_channel
from marl_isac.physics.geometry import direction_cosine, distance
from marl_isac.physics.radar import reflection_coefficient


def paper_slot(y: float, n_ant: int, rng: np.random.Generator, gamma_db: float = 10.0) -> SlotCSI:
    """One slot of the paper scenario (BS (0,25,10), UAV (25,y,30), target (40,30,1.5), CU (10,20,1.5), Table I)."""
    bs, uav = np.array([0.0, 25.0, 10.0]), np.array([25.0, y, 30.0])
    target, cu = np.array([40.0, 30.0, 1.5]), np.array([10.0, 20.0, 1.5])
    ax_bs, ax_uav = np.array([0.0, 1.0, 0.0]), np.array([1.0, 0.0, 0.0])
    w_b = np.sqrt(10**1.8) * steering_vector(direction_cosine(bs, target, ax_bs), 8) / np.sqrt(8)
    h_bc = bs_cu_channel(direction_cosine(bs, cu, ax_bs), distance(bs, cu), 8, 1e-3, 9.0, rician_scatter(rng, (8,)))
    signal = abs(h_bc @ w_b) ** 2
    alpha = reflection_coefficient(distance(uav, target), distance(target, bs), 0.125, 4.0, 10**0.8, 10**0.8)
    return SlotCSI(
        steering_vector(direction_cosine(uav, target, ax_uav), n_ant)[None, None],
        np.array([[alpha]]),
        steering_vector(direction_cosine(uav, bs, ax_uav), n_ant)[None],
        uav_cu_channel(direction_cosine(uav, cu, ax_uav), distance(uav, cu), n_ant, 1e-3)[None, None],
        np.array([signal]),
        1e-7,
        10 ** (gamma_db / 10),
        np.array([10.0]),
    )


def median_time(fn, calls: list, repeats: int) -> float:
    """Median wall time (s) of fn(c) over the slots ``calls``, each timed ``repeats`` times in a row."""
    times = []
    for c in calls:
        for _ in range(repeats):
            t0 = time.perf_counter()
            fn(c)
            times.append(time.perf_counter() - t0)
    return float(np.median(times))


def main() -> None:
    """Print the table."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3, help="timed calls per slot and beamformer (sdr)")
    parser.add_argument("--slots", type=int, default=8, help="UAV positions along the path per L")
    args = parser.parse_args()
    rng = np.random.default_rng(0)
    exact, mrt = ExactBeamformer(), MRTBeamformer()
    rows = []
    for n_ant in (4, 8, 16, 32):
        # gamma = 20 dB makes the SINR constraint active on part of the path, 10 dB leaves it mostly inactive
        slots = [paper_slot(y, n_ant, rng, g) for y in np.linspace(0, 50, args.slots) for g in (10.0, 20.0)]
        slots = [c for c in slots if c.interference_budget()[0] >= 0]
        sdr = SDRBeamformer()
        t0 = time.perf_counter()
        sdr(slots[0])
        first = time.perf_counter() - t0
        t_sdr = median_time(sdr, slots, args.repeats)
        t_exact = median_time(exact, slots, 2000)
        t_mrt = median_time(mrt, slots, 2000)
        ratio = [objective(c, sdr(c).w) / objective(c, exact(c).w) for c in slots]
        rows.append((n_ant, t_exact, t_sdr, first, t_mrt, min(ratio), max(ratio), t_sdr / t_exact))
    print(
        "| L | exact (us) | sdr warm (ms) | sdr first call (ms) | mrt (us) | sdr/exact objective (min..max) "
        "| exact speed-up over sdr |"
    )
    print("|---|---|---|---|---|---|---|")
    for n_ant, te, ts, tf, tm, rmin, rmax, speed in rows:
        print(f"| {n_ant} | {te * 1e6:.1f} | {ts * 1e3:.2f} | {tf * 1e3:.1f} | {tm * 1e6:.1f} "
              f"| {rmin:.9f} .. {rmax:.9f} | {speed:,.0f}x |")  # fmt: skip
    c = paper_slot(25.0, 8, rng)
    n = 20000
    per_call = min(timeit.repeat(lambda: exact(c), number=n, repeat=5)) / n
    print(f"\nExactBeamformer single-UAV call (L = 8, best of 5 x {n}): {per_call * 1e6:.2f} us "
          f"-> {1 / per_call:,.0f} calls/s")  # fmt: skip


if __name__ == "__main__":
    main()
