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
null-space basis of Algorithm 1 as printed: at L = 8 measured on every slot of the row (``--full-slots`` fewer; its
SCA iteration count varies a lot between slots), the ratio given both with the median and with the mean of its
times per slot (crb_fast batched: the batch's CPU time / B, a mean); at L = 32 one full-basis
SDP takes tens of seconds, so its time is measured once per (K, C) and multiplied by the number of SDPs ``sdr``
solved on the same slots (marked ~; not in ``--quick``). The surrogate runs in the reduced basis (the same optimum
as the full basis, tested; the full basis costs 10-20 s per slot at L = 32).

With ``--scenario NAME [--set KEY=VALUE ...] [--phases zero geometric random]`` it prints instead the mean-CRB
reduction by the UAVs (against silent UAVs) along the straight paths of a scenario in ``envs/``, per
reflection-phase model: old (``sdr`` with the surrogate objective) vs ``sdr`` vs ``crb_fast`` vs the multi-start
optimiser (:func:`scenario_summary`).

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
    # the surrogate in the reduced basis: the same optimum as Algorithm 1's full basis (tests/test_multi_target.py),
    # at a fraction of the cost (a full-basis SDP takes ~10-20 s at L = 32)
    sdr, sur = SDRBeamformer(), SDRBeamformer(objective="surrogate", basis="reduced")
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
    fast(stack(batch[:2]))  # warm up outside the timing (the first batched call of a process costs ~0.1 ms/slot more)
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
    n_full = len(csis) if args.full_slots is None else min(args.full_slots, len(csis))
    t_full_all: list[float] = []
    if n_ant <= 8:  # every slot of the row by default: its SCA iteration count varies a lot between slots
        full = SDRBeamformer(basis="full")
        full(csis[0])
        t_full_all = [timed(full, csi)[1] for csi in csis[:n_full]]
        t_full = float(np.median(t_full_all))
        full_note = ""
    elif args.quick:  # one full-basis SDP at L = 32 takes 10-20 s: not in the quick run
        t_full, full_note = float("nan"), ""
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
        "t_full_mean": float(np.mean(t_full_all)) if t_full_all else t_full,
        "n_full": len(t_full_all),
        "full_note": full_note,
        "n_sdp": float(np.median(n_sdp)),
    }


def _parse_sets(items: list[str] | None) -> dict[str, object]:
    """``--set key=value`` pairs as scenario overrides (numbers parsed, the rest kept as strings)."""
    out: dict[str, object] = {}
    for item in items or []:
        key, _, value = item.partition("=")
        try:
            out[key] = float(value)
        except ValueError:
            out[key] = value
    return out


def scenario_summary(name: str, sets: dict[str, object], restarts: int, stride: int, with_sdr: bool,
                     models: tuple[str, ...]) -> None:
    """The mean-CRB reduction by the UAVs along the straight start-to-end paths of a scenario in ``envs/``.

    Every ``stride``-th slot of the paths, with the environment's physics (:meth:`marl_isac.scene.Scene.csi`: BS
    beam rule, fading and, per phase model, the reflection phases of ``radio.reflection_phase``; the UAVs know
    them); the same fading and scattering phases for every method and model. Per method: the reduction of the
    path's time-averaged mean CRB (7a) against silent UAVs, and the median per-slot reduction. Methods: ``sdr`` with
    the old surrogate objective, ``sdr`` (CRB objective, with ``with_sdr``), ``crb_fast`` and the multi-start
    optimiser (started from every method's beams).
    """
    from marl_isac.config import load_scenario
    from marl_isac.scene import Scene

    methods = ["surrogate sdr", *(["sdr"] if with_sdr else []), "crb_fast", "multi-start"]
    for model in models:
        sc = load_scenario(name, {**sets, "radio.reflection_phase": model})
        scene = Scene(sc)
        rng = np.random.default_rng(0)
        sur, sdr, fast = SDRBeamformer(objective="surrogate"), SDRBeamformer(), CRBFastBeamformer()
        crb = {m: [] for m in ["silent", *methods]}
        slots = range(0, sc.n_slots + 1, stride)
        n_ok = 0
        for i in slots:
            frac = i / sc.n_slots
            pos = np.array([u.start_xyz_m + frac * (u.end_xyz_m - u.start_xyz_m) for u in sc.uavs])
            h_bc = scene.bs_channel(scene.draw_scatter(rng))
            psi = rng.uniform(0.0, 2.0 * np.pi, len(scene.u_bt))  # drawn under every model: the same fading
            csi = scene.csi(pos, h_bc, scene.bs_beam(h_bc), psi if model == "random" else None)
            if csi.interference_budget().min() < 0:  # infeasible: every method is silent
                for m in crb:
                    crb[m].append(crb_objective(csi, np.zeros((csi.n_uavs, csi.n_antennas), dtype=complex)))
                continue
            n_ok += 1
            beams = {"silent": np.zeros((csi.n_uavs, csi.n_antennas), dtype=complex), "surrogate sdr": sur(csi).w,
                     "crb_fast": fast(csi).w}
            if with_sdr:
                beams["sdr"] = sdr(csi).w
            starts = [beams[m] for m in beams if m != "silent"]
            best, ref = multistart_reference(csi, "mean", restarts=restarts, seed=i, starts=starts)
            for m, w in beams.items():
                crb[m].append(crb_objective(csi, w))
            crb["multi-start"].append(ref)
        base = np.array(crb["silent"])
        cells = []
        for m in methods:
            v = np.array(crb[m])
            cells.append(f"{100 * (1 - v.mean() / base.mean()):.1f} % ({100 * np.median(1 - v / base):.1f} %)")
        extra = ", ".join(f"{k}={v}" for k, v in sets.items())
        print(f"| {name}{' (' + extra + ')' if extra else ''} | {sc.bs.beam} | {model} | "
              f"{sc.radio.sinr_threshold_db:g} | {n_ok}/{len(slots)} | " + " | ".join(cells) + " |", flush=True)


def fmt_gap(med: float, top: float) -> str:
    return f"{100 * med:.3g} / {100 * top:.3g}"


def main() -> None:
    """Print the table, one row per config as it completes."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="a small subset of configs, 4 slots each")
    parser.add_argument("--slots", type=int, default=8, help="random slots per config")
    parser.add_argument("--restarts", type=int, default=4, help="random starts of the reference optimiser")
    parser.add_argument("--full-slots", type=int, default=None,
                        help="slots timed with the full-basis sdr at L = 8 (default: all --slots of the row)")
    parser.add_argument("--antennas", type=int, nargs="+", default=[8, 32], help="values of L (full table)")
    parser.add_argument("--batch", type=int, default=64, help="slots in crb_fast's batched call (B of the env)")
    parser.add_argument("--scenario", help="instead of the table: the UAVs' CRB reduction along this scenario's paths")
    parser.add_argument("--set", action="append", metavar="KEY=VALUE",
                        help="with --scenario: a scenario override, e.g. bs.beam=sensing (repeatable)")
    parser.add_argument("--phases", nargs="+", default=["zero", "geometric", "random"],
                        help="with --scenario: the reflection-phase models to run")
    parser.add_argument("--stride", type=int, default=3, help="with --scenario: every stride-th slot of the paths")
    parser.add_argument("--no-sdr", action="store_true", help="with --scenario: skip sdr (0.2-2 s per slot)")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    if args.scenario:
        names = ["surrogate sdr", *([] if args.no_sdr else ["sdr"]), "crb_fast", "multi-start"]
        print("| scenario | BS beam | phases | gamma (dB) | feasible slots | "
              + " | ".join(f"{m}: reduction of the mean CRB (median per slot)" for m in names) + " |")
        print("|" + "---|" * (5 + len(names)))
        scenario_summary(args.scenario, _parse_sets(args.set), args.restarts, args.stride, not args.no_sdr,
                         tuple(args.phases))
        return
    if args.quick:
        configs = [(1, 2, 2, 8), (2, 1, 1, 8), (2, 2, 2, 8), (3, 3, 2, 8), (2, 2, 2, 32)]
        args.slots = min(args.slots, 4)
        args.full_slots = 1 if args.full_slots is None else min(args.full_slots, 1)
    else:
        configs = list(itertools.product((1, 2, 3), (1, 2, 3), (1, 2), args.antennas))
        configs.sort(key=lambda x: (x[3], x[0], x[1], x[2]))
    rng = np.random.default_rng(args.seed)
    cache: dict = {}
    head = " | ".join(f"{m} gap % med / max" for m in METHODS)
    print(f"| T | K | C | L | {head} | sdr (ms) | crb_fast (ms) | crb_fast batched (ms/slot) | mrt (ms) "
          "| sdr SDPs | speed-up vs sdr | full-basis sdr (ms) med / mean (slots) | vs full-basis sdr (median) "
          "| (mean) |")  # fmt: skip
    print("|" + "---|" * (4 + len(METHODS) + 10))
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
            full_cell = "-" if not np.isfinite(speed_full) else f"{row['full_note']}{speed_full:,.0f}x"
            mean_full = row["t_full_mean"] / row["t_batch"]
            mean_cell = "-" if not np.isfinite(mean_full) else f"{row['full_note']}{mean_full:,.0f}x"
            n_cell = f"({row['n_full']})" if row["n_full"] else "(1 SDP x SDPs)"
            t_full_cell = "-" if not np.isfinite(row["t_full"]) else (
                f"{1e3 * row['t_full']:,.0f} / {1e3 * row['t_full_mean']:,.0f} {n_cell}")
            t, k, c, n_ant = cfg
            print(f"| {t} | {k} | {c} | {n_ant} | {cells} | {1e3 * tm['sdr']:.1f} | {1e3 * tm['crb_fast']:.1f} "
                  f"| {1e3 * row['t_batch']:.2f} | {1e3 * tm['mrt']:.2f} | {row['n_sdp']:.0f} | {speed:,.0f}x "
                  f"| {t_full_cell} | {full_cell} | {mean_cell} |", flush=True)  # fmt: skip
    print("\nlargest gap over all configs (%): " + ", ".join(f"{m} {100 * max(v):.3g}" for m, v in all_gaps.items()))


if __name__ == "__main__":
    main()
