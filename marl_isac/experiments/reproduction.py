"""Section IV of the paper, regenerated: every method, the three sweeps, the figures and a table of the claims.

Methods are triples (scenario, beamformer, agent spec per agent), never code paths of their own (docs/design.md §2):

========================  ============  ==========================================
method                    beamformer    UAV agent
========================  ============  ==========================================
proposed (exact)          exact         SAC, action (v_x, v_y)
proposed (sdr)            sdr           the same trained SAC policy, SDR service
no_uav (benchmark 1)      off           straight line
bm2_straight_opt          exact         straight line
bm3_straight_mrt          mrt           straight line
bm4_traj_mrt              mrt_power     SAC, action (v_x, v_y, P_u)
oracle                    exact         DP-optimal path (marl_isac.agents.oracle)
========================  ============  ==========================================

The SAC runs of all sweep points and seeds of one method train together as ONE batched model
(:class:`~marl_isac.train.Trainer` with one environment per run), so a sweep costs little more than one run; the
jobs go through :func:`marl_isac.experiments.sweep.run_sweep` (local process pool by default, Ray on request).
"""

from __future__ import annotations

import json
import math
import platform
import subprocess
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np

from marl_isac.checkpoint import write_csv
from marl_isac.config import Scenario, load_scenario, scenario_from_dict, scenario_to_dict, with_overrides
from marl_isac.experiments.sweep import Task, run_sweep, unwrap

EVAL_SEED = 2_000_000
#: the installed packages whose versions a reproduction records (:func:`provenance`)
RECORDED_PACKAGES = ("numpy", "scipy", "torch", "cvxpy", "osqp", "clarabel", "gymnasium", "pettingzoo", "matplotlib")


@dataclass(frozen=True)
class ReproduceConfig:
    """Budget and sweep grid of a reproduction (``quick`` shrinks it to a few minutes)."""

    scenario: str = "paper"
    episodes: int = 250
    seeds: int = 2
    eval_episodes: int = 10
    sdr_eval_episodes: int = 10
    power_w: tuple[float, ...] = (2.0, 4.0, 6.0, 8.0, 10.0)
    antennas: tuple[int, ...] = (4, 8, 12, 16)
    sinr_db: tuple[float, ...] = (0.0, 5.0, 10.0, 15.0, 20.0)
    oracle_spacing: float = 1.0
    oracle_fading: int = 256
    sac_spec: str = "agents/sac_paper.toml"
    bm4_spec: str = "agents/sac_mrt_power.toml"
    warmup_steps: int | None = None
    sdr_all_points: bool = False

    @classmethod
    def quick(cls) -> ReproduceConfig:
        """A smoke budget: few episodes, one seed, three points per sweep."""
        return cls(episodes=40, seeds=1, eval_episodes=2, sdr_eval_episodes=1, power_w=(2.0, 6.0, 10.0),
                   antennas=(4, 8, 16), sinr_db=(0.0, 10.0, 20.0), oracle_fading=64, warmup_steps=600)

    @classmethod
    def smoke(cls) -> ReproduceConfig:
        """The test budget: seconds, two points per sweep."""
        return cls(episodes=3, seeds=1, eval_episodes=1, sdr_eval_episodes=1, power_w=(4.0, 10.0),
                   antennas=(4, 8), sinr_db=(5.0, 10.0), oracle_fading=16, oracle_spacing=1.0, warmup_steps=60)


@dataclass(frozen=True)
class SweepPoint:
    """One point of Fig. 4: the sweep it belongs to (``power``/``antennas``/``sinr``), its value, its overrides."""

    key: str
    overrides: dict[str, Any] = field(default_factory=dict)

    def scenario(self, base: Scenario) -> Scenario:
        """The scenario of this point."""
        return with_overrides(base, self.overrides)


def sweep_points(
    cfg: ReproduceConfig, base: Scenario
) -> tuple[dict[str, SweepPoint], dict[str, list[tuple[float, str]]]]:
    """Unique scenarios of the three sweeps, and per sweep the (value, point key) pairs in order."""
    default_power = base.uavs[0].power_w
    default_l = base.uavs[0].antennas
    default_gamma = base.radio.sinr_threshold_db
    points: dict[str, SweepPoint] = {"default": SweepPoint("default")}
    sweeps: dict[str, list[tuple[float, str]]] = {"power": [], "antennas": [], "sinr": []}

    def add(sweep: str, value: float, is_default: bool, overrides: dict[str, Any]) -> None:
        key = "default" if is_default else f"{sweep}={value:g}"
        if key not in points:
            points[key] = SweepPoint(key, overrides)
        sweeps[sweep].append((value, key))

    for p in cfg.power_w:
        add("power", p, math.isclose(p, default_power, rel_tol=1e-9),
            {"uav.power_dbm": 10.0 * math.log10(p * 1e3)})
    for n in cfg.antennas:
        add("antennas", n, n == default_l, {"uav.antennas": int(n)})
    for g in cfg.sinr_db:
        add("sinr", g, math.isclose(g, default_gamma), {"radio.sinr_threshold_db": float(g)})
    return points, sweeps


# ---------------------------------------------------------------------------------------------------------- tasks
def scripted_task(scenario: dict, beamformer: str, policy: str, episodes: int, seed: int) -> dict:
    """Evaluate a scripted UAV policy (BS on its fixed beam): per-episode time-averaged CRBs and the path."""
    from marl_isac.agents.scripted import FixedBeam, parse_policy
    from marl_isac.envs.uav_isac import UavIsacEnv
    from marl_isac.evaluate import rollout

    env = UavIsacEnv(scenario_from_dict(scenario), beamformer=beamformer)
    uav = parse_policy(policy)
    policies = {a: uav for a in env.uav_agents} | {"bs_0": FixedBeam(1.0)}
    res = [rollout(env, policies, seed + i) for i in range(episodes)]
    return {"crb": [r.crb_time_avg for r in res], "path": res[0].trajectory[:, 0, :2].tolist(),
            "violations": int(sum(r.sinr_violations for r in res))}


def oracle_task(scenario: dict, spacing: float, n_fading: int, episodes: int, seed: int) -> dict:
    """The DP-optimal path of :mod:`marl_isac.agents.oracle`, flown through the environment with ``exact``."""
    from marl_isac.agents.oracle import optimal_trajectory, oracle_policy
    from marl_isac.agents.scripted import FixedBeam
    from marl_isac.envs.uav_isac import UavIsacEnv
    from marl_isac.evaluate import rollout

    s = scenario_from_dict(scenario)
    t0 = time.perf_counter()
    result = optimal_trajectory(s, spacing=spacing, n_fading=n_fading, seed=seed)
    env = UavIsacEnv(s, beamformer="exact")
    policies = {"uav_0": oracle_policy(result), "bs_0": FixedBeam(1.0)}
    res = [rollout(env, policies, seed + i) for i in range(episodes)]
    return {"crb": [r.crb_time_avg for r in res], "path": result.path.tolist(),
            "expected": result.crb_time_avg, "wall_s": time.perf_counter() - t0}


def train_task(scenarios: list[dict], beamformer: str, spec: str, seed: int, episodes: int, eval_episodes: int,
               eval_beamformers: dict[str, list[int]], out_dir: str, warmup_steps: int | None,
               sdr_eval_episodes: int, eval_overrides: dict[str, Any] | None = None) -> dict:
    """Train one batched SAC over all given scenarios (one run each), then evaluate every run deterministically.

    eval_beamformers: beamformer -> run indices to evaluate with it (the training beamformer evaluates all runs).
    eval_overrides: scenario overrides for evaluation only (benchmark 4 is scored with its powers clipped to the
    SINR constraint (7b), so that no reported CRB comes from a slot that broke it).
    An ``out_dir`` that already holds this job's checkpoint is resumed (a finished one is only re-evaluated).
    Returns per-run metric rows, evaluation CRBs per beamformer and run, and each run's evaluation path.
    """
    import torch

    from marl_isac.agents.spec import load_agent_spec
    from marl_isac.envs.uav_isac import UavIsacEnv
    from marl_isac.evaluate import rollout
    from marl_isac.train import open_run, start_run

    torch.set_num_threads(1)
    spec_path = spec
    if warmup_steps is not None:  # a reduced budget: shorten the warm-up of the spec
        from marl_isac.agents.spec import resolve_spec_path

        agent = load_agent_spec(spec)
        text = resolve_spec_path(spec).read_text()
        spec_path = str(Path(out_dir) / f"{Path(spec).stem}_warmup.toml")
        Path(out_dir).mkdir(parents=True, exist_ok=True)
        lines = [ln for ln in text.splitlines() if not ln.strip().startswith("warmup_steps")]
        if not any(ln.strip() == "[sac]" for ln in lines):
            lines.append("[sac]")
        idx = next(i for i, ln in enumerate(lines) if ln.strip() == "[sac]")
        lines.insert(idx + 1, f"warmup_steps = {min(warmup_steps, agent.sac.buffer_size)}")
        Path(spec_path).write_text("\n".join(lines) + "\n")
    scen = [scenario_from_dict(d) for d in scenarios]
    if (Path(out_dir) / "checkpoint.pt").exists():
        trainer = open_run(out_dir)
        if [e.scenario for e in trainer.envs] != scen or trainer.envs[0].beamformer.name != beamformer:
            raise ValueError(f"{out_dir} holds a different training job: pick a new --out")
    else:
        trainer = start_run(out_dir, scen, beamformer, {"uav": spec_path, "bs": "bs_fixed"}, seed, force=True,
                            eval_every=0, checkpoint_every=max(episodes // 4, 1))  # force: no checkpoint to keep
    trainer.fit(episodes, progress=False)
    # training wall time: the per-episode times of the metrics (resumed jobs included)
    train_wall = float(sum({int(r["episode"]): float(r["wall_s"]) for r in trainer.metrics}.values()))
    if eval_overrides:
        scen = [with_overrides(x, eval_overrides) for x in scen]
    evals: dict[str, dict[int, list[float]]] = {}
    paths: dict[int, list] = {}
    for bf, runs in {beamformer: list(range(len(scen))), **eval_beamformers}.items():
        evals[bf] = {}
        n_ep = eval_episodes if bf == beamformer else sdr_eval_episodes
        for r in runs:
            env = UavIsacEnv(scen[r], beamformer=bf)
            res = [rollout(env, trainer.policies(r), EVAL_SEED + i) for i in range(n_ep)]
            evals[bf][r] = [x.crb_time_avg for x in res]
            if bf == beamformer:
                paths[r] = res[0].trajectory[:, 0, :2].tolist()
    return {"metrics": trainer.metrics, "evals": evals, "paths": paths, "train_wall_s": train_wall}


# ---------------------------------------------------------------------------------------------------------- driver
def reproduce(out: str | Path, cfg: ReproduceConfig | None = None, backend: str = "process",
              workers: int | None = None, progress: bool = True) -> dict:
    """Run every method on every sweep point, write figures, ``summary.csv`` and ``summary.md``; return a dict."""
    cfg = cfg or ReproduceConfig()
    out = Path(out).resolve()  # absolute: the jobs may run on other nodes
    out.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()
    base = load_scenario(cfg.scenario)
    points, sweeps = sweep_points(cfg, base)
    keys = list(points)
    scen = {k: scenario_to_dict(points[k].scenario(base)) for k in keys}

    # learned methods: one batched job per method over (points x seeds)
    runs = [(k, s) for s in range(cfg.seeds) for k in keys]
    run_scen = [scen[k] for k, _ in runs]
    sdr_runs = [i for i, (k, _) in enumerate(runs) if cfg.sdr_all_points or k == "default"]

    def train(name: str, beamformer: str, spec: str, seed: int, eval_beamformers: dict, **extra: Any) -> Task:
        return Task(train_task, dict(scenarios=run_scen, beamformer=beamformer, spec=spec, seed=seed,
                                     episodes=cfg.episodes, eval_episodes=cfg.eval_episodes,
                                     eval_beamformers=eval_beamformers, out_dir=str(out / "runs" / name),
                                     warmup_steps=cfg.warmup_steps, sdr_eval_episodes=cfg.sdr_eval_episodes, **extra),
                    name)

    def straight_line(name: str, k: str, beamformer: str, episodes: int = cfg.eval_episodes) -> Task:
        return Task(scripted_task, dict(scenario=scen[k], beamformer=beamformer, policy="straight_line",
                                        episodes=episodes, seed=EVAL_SEED), f"{name}@{k}")

    tasks = [train("proposed", "exact", cfg.sac_spec, 0, {"sdr": sdr_runs}),
             train("bm4", "mrt_power", cfg.bm4_spec, 1, {}, eval_overrides={"reward.power_violation": "clip"})]
    scripted = {"no_uav": "off", "bm2_straight_opt": "exact", "bm3_straight_mrt": "mrt"}  # beamformer per method
    for k in keys:
        tasks += [straight_line(name, k, bf) for name, bf in scripted.items()]
        tasks.append(Task(oracle_task, dict(scenario=scen[k], spacing=cfg.oracle_spacing, n_fading=cfg.oracle_fading,
                                            episodes=cfg.eval_episodes, seed=EVAL_SEED), f"oracle@{k}"))
    tasks.append(straight_line("bm2_sdr", "default", "sdr", cfg.sdr_eval_episodes))
    # train_task writes its checkpoints on the node that runs it: on Ray that directory must be shared
    results = unwrap(run_sweep(tasks, backend=backend, workers=workers, progress=progress,
                               shared_dirs=[out / "runs"] if backend == "ray" else ()))
    by_name = {t.name: r for t, r in zip(tasks, results, strict=True)}

    # collect per (method, point): the CRB samples (over seeds for learned, over episodes for scripted)
    crb: dict[tuple[str, str], list[float]] = {}
    for name in [*scripted, "oracle"]:
        for k in keys:
            crb[(name, k)] = by_name[f"{name}@{k}"]["crb"]
    crb[("bm2_straight_sdr", "default")] = by_name["bm2_sdr@default"]["crb"]
    paths: dict[str, list] = {"shortest path": by_name["bm2_straight_opt@default"]["path"],
                              "oracle": by_name["oracle@default"]["path"]}
    learned = {"proposed": by_name["proposed"], "bm4_traj_mrt": by_name["bm4"]}
    for method, job in learned.items():
        train_bf = "exact" if method == "proposed" else "mrt_power"
        for i, (k, _) in enumerate(runs):
            crb.setdefault((method if method != "proposed" else "proposed_exact", k), []).append(
                float(np.mean(job["evals"][train_bf][_key(job["evals"][train_bf], i)])))
            if method == "proposed" and i in sdr_runs:
                crb.setdefault(("proposed_sdr", k), []).append(
                    float(np.mean(job["evals"]["sdr"][_key(job["evals"]["sdr"], i)])))
        paths["proposed" if method == "proposed" else "benchmark 4"] = job["paths"][_key(job["paths"], 0)]

    curves = {m: _reward_curves(job["metrics"], [i for i, (k, _) in enumerate(runs) if k == "default"])
              for m, job in learned.items()}
    raw = {"crb": [[m, k, v] for (m, k), v in crb.items()], "paths": paths,
           "curves": {m: c.tolist() for m, c in curves.items()}, "sweeps": sweeps}
    (out / "raw.json").write_text(json.dumps(raw, default=float))
    rows = _summary_rows(crb, sweeps)
    claims = evaluate_claims(crb, sweeps, curves)
    wall = time.perf_counter() - t_start
    write_csv(out / "summary.csv", rows)
    made_by = provenance()
    _write_md(out / "summary.md", rows, claims, cfg, wall, {m: j["train_wall_s"] for m, j in learned.items()},
              made_by)
    from marl_isac.viz.figures import write_figures

    write_figures(out, base, paths, curves, crb, sweeps)
    result = {"rows": rows, "claims": claims, "wall_s": wall, "config": asdict(cfg), "provenance": made_by}
    (out / "summary.json").write_text(json.dumps(result, indent=1, default=float))
    return result


def record_reproduction(out: str | Path, path: str | Path) -> float:
    """Record the proposed method of a finished reproduction to Rerun: the training curves of the default point's
    runs and one deterministic evaluation episode of its first run. Returns that episode's time-averaged CRB."""
    from marl_isac.train import open_run
    from marl_isac.viz.rerun import RerunRecorder, record_evaluation_episode

    trainer = open_run(Path(out) / "runs" / "proposed", lock=False)
    base = trainer.envs[0].scenario
    default_runs = {r for r, env in enumerate(trainer.envs) if env.scenario == base}
    with RerunRecorder(path) as rec:
        by_episode: dict[int, list[dict]] = {}
        for row in trainer.metrics:
            if int(row["run"]) in default_runs:
                by_episode.setdefault(int(row["episode"]), []).append(row)
        for ep in sorted(by_episode):
            rec.on_episode(trainer, by_episode[ep])
        rec.log_scene(trainer.envs[0])
        return record_evaluation_episode(rec, trainer, seed=EVAL_SEED)


def _key(d: dict, i: int) -> Any:
    """Run-index keys survive pickling as ints but JSON as strings; accept both."""
    return i if i in d else str(i)


def _reward_curves(metrics: list[dict], run_ids: list[int]) -> np.ndarray:
    """Per-episode training reward of the given runs, (n_runs, episodes)."""
    per_run: dict[int, list[tuple[int, float]]] = {r: [] for r in run_ids}
    for row in metrics:
        r = int(row["run"])
        if r in per_run:
            per_run[r].append((int(row["episode"]), float(row["reward"])))
    return np.array([[v for _, v in sorted(per_run[r])] for r in run_ids])


METHOD_ORDER = ("no_uav", "bm2_straight_opt", "bm2_straight_sdr", "bm3_straight_mrt", "bm4_traj_mrt",
                "proposed_exact", "proposed_sdr", "oracle")


def _summary_rows(crb: dict, sweeps: dict) -> list[dict]:
    rows = []
    for (method, key), vals in sorted(crb.items(), key=lambda kv: (METHOD_ORDER.index(kv[0][0]), kv[0][1])):
        v = np.asarray(vals, dtype=float)
        sweep_of = [f"{s}={val:g}" for s, pairs in sweeps.items() for val, k in pairs if k == key]
        rows.append({"method": method, "point": key, "sweeps": ";".join(sweep_of), "crb_mean": float(v.mean()),
                     "crb_std": float(v.std(ddof=1)) if len(v) > 1 else 0.0, "n": len(v)})
    return rows


def _mean(crb: dict, method: str, key: str) -> float:
    return float(np.mean(crb[(method, key)]))


def _episodes_to_converge(curve: np.ndarray, window: int) -> int:
    """First episode where the moving-average reward (trailing ``window``, the Fig. 5 smoothing) has covered 90 % of
    the way from its first to its last value."""
    from marl_isac.viz.plots import moving_average

    ma = moving_average(curve, window)
    if len(ma) < 2:
        return len(ma)
    start, final = ma[0], ma[-1]
    target = start + 0.9 * (final - start)
    hit = np.nonzero(ma >= target)[0] if final >= start else np.nonzero(ma <= target)[0]
    return int(hit[0]) + 1 if len(hit) else len(ma)


def evaluate_claims(crb: dict, sweeps: dict, curves: dict[str, np.ndarray]) -> list[dict]:
    """The paper's claims of Sec. IV, each with its numbers and whether it holds here."""
    c = []
    p, n = _mean(crb, "proposed_exact", "default"), _mean(crb, "no_uav", "default")
    c.append({"claim": "proposed reduces the time-averaged CRB by over 10% vs no UAV",
              "numbers": f"{p:.4e} vs {n:.4e} ({100 * (1 - p / n):.1f}% lower)", "holds": p < 0.9 * n})
    all_keys = sorted({k for pairs in sweeps.values() for _, k in pairs})
    for bm, label in (("bm2_straight_opt", "benchmark 2 (shortest path + Alg. 1)"),
                      ("bm3_straight_mrt", "benchmark 3 (shortest path + MRT)"),
                      ("bm4_traj_mrt", "benchmark 4 (trajectory + MRT power)")):
        b = _mean(crb, bm, "default")
        keys = [k for k in all_keys if (bm, k) in crb and ("proposed_exact", k) in crb]
        below = [k for k in keys if _mean(crb, "proposed_exact", k) < _mean(crb, bm, k)]
        missed = sorted(set(keys) - set(below))
        c.append({"claim": f"proposed below {label} at every sweep point",
                  "numbers": f"default {p:.4e} vs {b:.4e} ({100 * (1 - p / b):.2f}%); below at {len(below)} of "
                             f"{len(keys)} points" + (f" (not at {', '.join(missed)})" if missed else ""),
                  "holds": bool(keys) and not missed})
    o = _mean(crb, "oracle", "default")
    c.append({"claim": "(beyond the paper) proposed within 2% of the DP oracle",
              "numbers": f"{p:.4e} vs {o:.4e} (+{100 * (p / o - 1):.2f}%)", "holds": p <= 1.02 * o})
    for sweep, label, sign in (("power", "decreasing in P_um", -1), ("antennas", "decreasing in L", -1),
                               ("sinr", "increasing in gamma", +1)):
        vals = [_mean(crb, "proposed_exact", k) for _, k in sweeps[sweep]]
        xs = [x for x, _ in sweeps[sweep]]
        diffs = np.diff(vals)
        mono = bool(np.all(sign * diffs > 0)) if len(diffs) else False
        c.append({"claim": f"proposed CRB {label}",
                  "numbers": ", ".join(f"{x:g}: {v:.4e}" for x, v in zip(xs, vals, strict=True)), "holds": mono})
    vals = [_mean(crb, "proposed_exact", k) for _, k in sweeps["power"]]
    if len(vals) >= 3:
        first, last = vals[0] - vals[1], vals[-2] - vals[-1]
        c.append({"claim": "proposed CRB saturates in P_um (smaller gains at high power)",
                  "numbers": f"first step {first:.3e}, last step {last:.3e}", "holds": bool(last < first)})
    if len(sweeps["power"]) >= 2:
        lo, hi = sweeps["power"][0][1], sweeps["power"][-1][1]
        gaps = {bm: tuple(_mean(crb, bm, k) - _mean(crb, "proposed_exact", k) for k in (lo, hi))
                for bm in ("bm2_straight_opt", "bm3_straight_mrt", "bm4_traj_mrt")}
        c.append({"claim": "the gap to every benchmark widens as P_um grows",
                  "numbers": "; ".join(f"{bm.split('_')[0]}: {g0:.2e} -> {g1:.2e}" for bm, (g0, g1) in gaps.items()),
                  "holds": all(g1 > g0 for g0, g1 in gaps.values())})
    if len(sweeps["sinr"]) >= 2:
        lo, hi = sweeps["sinr"][0][1], sweeps["sinr"][-1][1]
        rise = {m: _mean(crb, m, hi) / _mean(crb, m, lo) - 1
                for m in ("proposed_exact", "bm2_straight_opt", "bm4_traj_mrt")}
        c.append({"claim": "proposed less sensitive to gamma than benchmarks 2 and 4 (CRB rise over the gamma range)",
                  "numbers": ", ".join(f"{m.split('_')[0]} +{100 * r:.1f}%" for m, r in rise.items()),
                  "holds": rise["proposed_exact"] < min(rise["bm2_straight_opt"], rise["bm4_traj_mrt"])})
    if "proposed" in curves and "bm4_traj_mrt" in curves and curves["proposed"].size and curves["bm4_traj_mrt"].size:
        window = min(100, max(1, curves["proposed"].shape[1] // 2))  # the smoothing of Fig. 5
        ep = [int(np.mean([_episodes_to_converge(r, window) for r in curves[m]])) for m in ("proposed", "bm4_traj_mrt")]
        c.append({"claim": "benchmark 4 converges more slowly than the proposed method",
                  "numbers": f"episodes until the {window}-episode average covers 90% of its rise: "
                             f"proposed {ep[0]}, benchmark 4 {ep[1]}",
                  "holds": ep[1] > ep[0]})
    return c


def provenance() -> dict[str, str]:
    """What produced a result: marl-isac's version, the git commit of the checkout it runs from (``+dirty`` when
    ``marl_isac/``, ``agents/`` or ``envs/`` differ from it; ``unknown`` outside a git checkout), Python, the
    platform and the versions of :data:`RECORDED_PACKAGES` (``absent`` if one is not installed)."""
    from marl_isac import __version__

    root = Path(__file__).resolve().parents[2]

    def git(*args: str) -> str | None:
        try:
            done = subprocess.run(["git", "-C", str(root), *args], capture_output=True, text=True, timeout=10)
        except (OSError, subprocess.SubprocessError):
            return None
        return done.stdout.strip() if done.returncode == 0 else None

    commit = git("rev-parse", "HEAD") if (root / ".git").exists() else None
    if commit and git("status", "--porcelain", "--", "marl_isac", "agents", "envs"):
        commit += "+dirty"
    out = {"marl-isac": __version__, "commit": commit or "unknown", "python": platform.python_version(),
           "platform": platform.platform()}
    for name in RECORDED_PACKAGES:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = "absent"
    return out


def _write_md(path: Path, rows: list[dict], claims: list[dict], cfg: ReproduceConfig, wall: float,
              train_wall: dict[str, float], made_by: dict[str, str]) -> None:
    lines = ["# Reproduction of Sec. IV", "",
             f"Budget: {cfg.episodes} training episodes, {cfg.seeds} seed(s), {cfg.eval_episodes} evaluation episodes; "
             f"wall time of this invocation {wall:.0f} s; SAC training time recorded in the run checkpoints: "
             + ", ".join(f"{k} {v:.0f} s" for k, v in train_wall.items()) + ".",
             "", "## Claims", "", "| claim | numbers | holds |", "|---|---|---|"]
    lines += [f"| {c['claim']} | {c['numbers']} | {'yes' if c['holds'] else 'no'} |" for c in claims]
    held = sum(bool(c["holds"]) for c in claims)
    lines += ["", f"{held} of {len(claims)} claims hold.", "", "## Time-averaged CRB (rad^2)", "",
              "| method | point | sweeps | mean | std | n |", "|---|---|---|---|---|---|"]
    lines += [f"| {r['method']} | {r['point']} | {r['sweeps']} | {r['crb_mean']:.4e} | {r['crb_std']:.1e} | {r['n']} |"
              for r in rows]
    lines += ["", "## Provenance", "", "| | |", "|---|---|"] + [f"| {k} | {v} |" for k, v in made_by.items()]
    path.write_text("\n".join(lines) + "\n")


def parse_cli_config(quick: bool, smoke: bool, episodes: int | None, seeds: int | None) -> ReproduceConfig:
    """The configuration selected by ``marl-isac reproduce`` flags."""
    from dataclasses import replace

    cfg = ReproduceConfig.smoke() if smoke else ReproduceConfig.quick() if quick else ReproduceConfig()
    if episodes is not None:
        cfg = replace(cfg, episodes=episodes)
    if seeds is not None:
        cfg = replace(cfg, seeds=seeds)
    return cfg


__all__: Sequence[str] = ["ReproduceConfig", "evaluate_claims", "parse_cli_config", "provenance", "reproduce",
                          "sweep_points"]
