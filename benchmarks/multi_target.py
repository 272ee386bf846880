"""Several targets, UAVs and CUs: how close each beamformer gets to the best CRB found, and what a solve costs.

For every (T, K, C, L) with T in {1, 2, 3}, K in {1, 2, 3}, C in {1, 2}, L in {8, 32} (``--quick``: a small subset)
it draws ``--slots`` random feasible slots with the geometry of ``envs/two_uav_two_target.toml`` and random
reflection phases (:func:`marl_isac.beamforming.instances.random_slot`) and reports, per beamformer,

- the median and the largest relative gap of the mean per-target CRB to the reference: the best of a generic
  multi-start local optimiser (:func:`marl_isac.beamforming.reference.multistart_reference`: SLSQP over the whole
  null space from ``--restarts`` random points and from every beamformer's answer, so no method can beat it);
- the median CPU time per solve (``time.process_time``, this process only: the machine may be shared).

Beamformers: ``sdr`` (SCA with SDR steps in the reduced basis), ``crb_fast`` (per slot, and batched: one call for
``--batch`` slots of the config, the vectorised environment's use), ``surrogate`` (``sdr`` with Algorithm 1's
summed-illumination objective, the old behaviour), ``mrt`` (benchmark 3) and silent UAVs. Speed-ups of
``crb_fast`` (batched) are given against ``sdr`` (measured in the same run) and against ``sdr`` with the full
null-space basis of Algorithm 1 as printed: measured on ``--full-slots`` slots at L = 8; at L = 32 one full-basis
SDP takes tens of seconds, so its time is measured once per (K, C) and multiplied by the number of SDPs ``sdr``
solved on the same slots (marked ~).

With ``--scenario NAME [--gamma-db G]`` it prints instead the mean-CRB reduction by the UAVs along the straight paths of
a scenario in ``envs/``, old (surrogate) vs new (``crb_fast``) vs the multi-start optimiser.

Run: ``.venv/bin/python benchmarks/multi_target.py [--quick] [--slots N] [--restarts R] [--antennas 8 32]
[--batch B]`` (BLAS
threads are pinned to one before numpy loads, for comparable CPU times).
"""

from __future__ import annotations

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import itertools  # noqa: E402
import time  # noqa: E402
import warnings  # noqa: E402

import numpy as np  # noqa: E402

from marl_isac.beamforming import CRBFastBeamformer, MRTBeamformer, SensingCSI, SlotCSI, crb_objective  # noqa: E402
from marl_isac.beamforming.instances import random_slot  # noqa: E402
from marl_isac.beamforming.reference import multistart_reference  # noqa: E402
from marl_isac.beamforming.sdr import SDRBeamformer  # noqa: E402

METHODS = ("sdr", "crb_fast", "surrogate", "mrt", "silent")


def stack(csis: list[SlotCSI]) -> SlotCSI:
    """Slots of one shape along a leading batch axis (what the vectorised environment will pass)."""

    def f(name: str) -> np.ndarray:
        return np.stack([np.asarray(getattr(c, name)) for c in csis])

    s = [c.sensing for c in csis]
    sensing = SensingCSI(
        np.stack([x.sin_theta_bs for x in s]), np.stack([x.alpha_bs for x in s]), np.stack([x.w_b for x in s]),
        np.array([x.noise for x in s]),
    )  # fmt: skip
    names = ("a_target", "alpha_us", "a_bs", "h_uc", "signal_cu", "noise_cu", "gamma", "p_max")
    return SlotCSI(*(f(n) for n in names), sensing)


def timed(fn, *args):
    """(result, CPU seconds) of fn(*args)."""
    t0 = time.process_time()
    out = fn(*args)
    return out, time.process_time() - t0


def full_sdp_time(k: int, c: int, n_ant: int, rng: np.random.Generator) -> float:
    """CPU time of one SDP (14) in the full null-space basis (dimension L - 1) for K UAVs and C CUs."""
    csi = random_slot(rng, k, 2, c, n_ant)
    sdr = SDRBeamformer(basis="full", objective="surrogate", refine=False, n_randomizations=0)
    sdr(csi)  # compile
    return timed(sdr, csi)[1]


def run_config(t: int, k: int, c: int, n_ant: int, args: argparse.Namespace, rng: np.random.Generator, cache: dict):
    """One table row (a dict) for the config (T, K, C, L)."""
    csis = [random_slot(rng, k, t, c, n_ant) for _ in range(args.slots)]
    sdr, sur = SDRBeamformer(), SDRBeamformer(objective="surrogate")
    fast, mrt = CRBFastBeamformer(), MRTBeamformer()
    beams = {m: [] for m in METHODS}
    times = {m: [] for m in METHODS}
    n_sdp = []
    sdr(csis[0])  # compile the cvxpy problems outside the timings
    sur(csis[0])
    for csi in csis:
        for name, bf in (("sdr", sdr), ("crb_fast", fast), ("surrogate", sur), ("mrt", mrt)):
            res, dt = timed(bf, csi)
            beams[name].append(res.w)
            times[name].append(dt)
        n_sdp.append(1 + sdr.last_iterations if t > 1 else 1)
        beams["silent"].append(np.zeros((k, n_ant), dtype=complex))
        times["silent"].append(0.0)
    # batched: the config's slots plus fresh ones up to --batch (the vectorised environment's B)
    more = [random_slot(rng, k, t, c, n_ant) for _ in range(max(0, args.batch - len(csis)))]
    batch = csis + more
    batched, dt_batch = timed(fast, stack(batch))
    for i, csi in enumerate(csis):  # the batched answers are the per-slot ones (checked in the tests); keep the best
        if crb_objective(csi, batched.w[i]) < crb_objective(csi, beams["crb_fast"][i]):
            beams["crb_fast"][i] = batched.w[i]
    gaps = {m: [] for m in METHODS}
    for i, csi in enumerate(csis):
        starts = [beams[m][i] for m in METHODS if m != "silent"]
        _, ref = multistart_reference(csi, "mean", restarts=args.restarts, seed=i, starts=starts)
        for m in METHODS:
            gaps[m].append(crb_objective(csi, beams[m][i]) / ref - 1.0)
    # the full-basis sdr (Algorithm 1's basis) for the speed-up
    if n_ant <= 8:
        full = SDRBeamformer(basis="full")
        full(csis[0])
        t_full = float(np.median([timed(full, csi)[1] for csi in csis[: args.full_slots]]))
        full_note = ""
    else:
        key = (k, c, n_ant)
        if key not in cache:
            cache[key] = full_sdp_time(k, c, n_ant, rng)
        t_full = cache[key] * float(np.median(n_sdp))
        full_note = "~"
    t_batch = dt_batch / len(batch)
    return {
        "config": (t, k, c, n_ant),
        "gaps": {m: (float(np.median(g)), float(np.max(g))) for m, g in gaps.items()},
        "times": {m: float(np.median(v)) for m, v in times.items()},
        "t_batch": t_batch,
        "t_full": t_full,
        "full_note": full_note,
        "n_sdp": float(np.median(n_sdp)),
    }


def scenario_summary(name: str, gamma_db: float | None, restarts: int, stride: int = 3) -> None:
    """The mean-CRB reduction by the UAVs along the straight start-to-end paths of a scenario (every ``stride``-th
    slot, BS beam and fading as in the environment, zero and random reflection phases), old (``sdr`` with the
    surrogate objective) vs new (``crb_fast``) vs the multi-start optimiser; printed as one line per phase model."""
    from dataclasses import replace

    from marl_isac.config import load_scenario
    from marl_isac.scene import Scene

    sc = load_scenario(name) if gamma_db is None else load_scenario(name, radio__sinr_threshold_db=gamma_db)
    scene = Scene(sc)
    rng = np.random.default_rng(0)
    sur, fast = SDRBeamformer(objective="surrogate"), CRBFastBeamformer()
    for phases in ("zero", "random"):
        red = {"surrogate sdr": [], "crb_fast": [], "multi-start": []}
        slots = range(0, sc.n_slots + 1, stride)
        n_ok = 0
        for i in slots:
            frac = i / sc.n_slots
            pos = np.array([u.start_xyz_m + frac * (u.end_xyz_m - u.start_xyz_m) for u in sc.uavs])
            pos[:, 2] = [u.altitude_m for u in sc.uavs]
            h_bc = scene.bs_channel(scene.draw_scatter(rng))
            w_b = scene.bs_beam(h_bc)
            csi = scene.csi(pos, h_bc, w_b)
            t = len(scene.u_bt)
            turn_bs = np.exp(2j * np.pi * rng.uniform(size=t)) if phases == "random" else np.ones(t)
            turn_us = np.exp(2j * np.pi * rng.uniform(size=csi.alpha_us.shape)) if phases == "random" else 1.0
            sensing = SensingCSI(scene.u_bt, scene.alpha_bs * turn_bs, w_b, sc.radio.noise_sensing_w)
            csi = replace(csi, alpha_us=csi.alpha_us * turn_us, sensing=sensing)
            if csi.interference_budget().min() < 0:
                continue
            n_ok += 1
            base = crb_objective(csi, np.zeros((csi.n_uavs, csi.n_antennas), dtype=complex))
            w_old, w_new = sur(csi).w, fast(csi).w
            _, ref = multistart_reference(csi, "mean", restarts=restarts, seed=i, starts=[w_old, w_new])
            red["surrogate sdr"].append(1 - crb_objective(csi, w_old) / base)
            red["crb_fast"].append(1 - crb_objective(csi, w_new) / base)
            red["multi-start"].append(1 - ref / base)
        cells = ", ".join(f"{k} {100 * np.median(v):.1f} % (mean {100 * np.mean(v):.1f} %)" for k, v in red.items())
        print(f"{name}, gamma = {sc.radio.sinr_threshold_db:g} dB, {phases} phases: {n_ok}/{len(slots)} slots "
              f"feasible; mean-CRB reduction by the UAVs, median over slots: {cells}", flush=True)  # fmt: skip


def fmt_gap(med: float, top: float) -> str:
    return f"{100 * med:.3g} / {100 * top:.3g}"


def main() -> None:
    """Print the table, one row per config as it completes."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="a small subset of configs, 4 slots each")
    parser.add_argument("--slots", type=int, default=8, help="random slots per config")
    parser.add_argument("--restarts", type=int, default=4, help="random starts of the reference optimiser")
    parser.add_argument("--full-slots", type=int, default=2, help="slots timed with the full-basis sdr at L = 8")
    parser.add_argument("--antennas", type=int, nargs="+", default=[8, 32], help="values of L (full table)")
    parser.add_argument("--batch", type=int, default=64, help="slots in crb_fast's batched call (B of the env)")
    parser.add_argument("--scenario", help="instead of the table: the UAVs' CRB reduction along this scenario's paths")
    parser.add_argument("--gamma-db", type=float, default=None, help="with --scenario: override the SINR threshold")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    if args.scenario:
        scenario_summary(args.scenario, args.gamma_db, args.restarts)
        return
    if args.quick:
        configs = [(1, 2, 2, 8), (2, 1, 1, 8), (2, 2, 2, 8), (3, 3, 2, 8), (2, 2, 2, 32)]
        args.slots = min(args.slots, 4)
    else:
        configs = list(itertools.product((1, 2, 3), (1, 2, 3), (1, 2), args.antennas))
        configs.sort(key=lambda x: (x[3], x[0], x[1], x[2]))
    rng = np.random.default_rng(args.seed)
    cache: dict = {}
    head = " | ".join(f"{m} gap % med / max" for m in METHODS)
    print(f"| T | K | C | L | {head} | sdr (ms) | crb_fast (ms) | crb_fast batched (ms/slot) | mrt (ms) "
          "| sdr SDPs | speed-up vs sdr | vs full-basis sdr |")  # fmt: skip
    print("|" + "---|" * (4 + len(METHODS) + 7))
    all_gaps = {m: [] for m in METHODS}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # cvxpy's "solution may be inaccurate" (handled by recovery)
        for cfg in configs:
            row = run_config(*cfg, args, rng, cache)
            g, tm = row["gaps"], row["times"]
            for m in METHODS:
                all_gaps[m].append(g[m][1])
            cells = " | ".join(fmt_gap(*g[m]) for m in METHODS)
            speed = tm["sdr"] / row["t_batch"]
            speed_full = row["t_full"] / row["t_batch"]
            t, k, c, n_ant = cfg
            print(f"| {t} | {k} | {c} | {n_ant} | {cells} | {1e3 * tm['sdr']:.1f} | {1e3 * tm['crb_fast']:.1f} "
                  f"| {1e3 * row['t_batch']:.2f} | {1e3 * tm['mrt']:.2f} | {row['n_sdp']:.0f} | {speed:,.0f}x "
                  f"| {row['full_note']}{speed_full:,.0f}x |", flush=True)  # fmt: skip
    print("\nlargest gap over all configs (%): " + ", ".join(f"{m} {100 * max(v):.3g}" for m, v in all_gaps.items()))


if __name__ == "__main__":
    main()
