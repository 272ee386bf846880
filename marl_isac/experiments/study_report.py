"""The report of ``marl-isac study multi``: the table of the objective vs K, the claims checked against it, the figures.

Claims pick methods by what they are (their ``kind`` in the study file: straight_line, hover, best_response, learn),
never by name, and each says ``holds`` (True / False) with the numbers it was decided on. A claim whose methods the
study does not have is left out (the report says which were left out).
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from marl_isac.checkpoint import write_csv
from marl_isac.config import scenario_from_dict
from marl_isac.experiments.study_records import (
    BS_ONLY,
    BS_ONLY_VARIANT,
    BS_VARIANTS,
    StudyResult,
    Variant,
    best_learned,
)
from marl_isac.viz.plots import draw_scene, moving_average, new_figure, save_figure

FIGURES = ("crb_vs_k.png", "trajectories.png", "learning_curves.png", "bs_rho.png")
#: the learned-vs-oracle tolerance of the issue's acceptance line
ORACLE_GAP = 0.03


# ------------------------------------------------------------------------------------------------ rows
def _stats(v: Sequence[float]) -> tuple[float, float]:
    a = np.asarray(v, dtype=float)
    return float(a.mean()), float(a.std(ddof=1)) if len(a) > 1 else 0.0


def _variants(res: StudyResult) -> dict[str, Variant]:
    return {v.name: v for v in res.study.variants()}


def _labels(res: StudyResult) -> dict[str, str]:
    return {BS_ONLY: BS_ONLY_VARIANT.label} | {n: v.label for n, v in _variants(res).items()}


def _of_kind(res: StudyResult, kind: str, bs: str = "fixed") -> list[str]:
    return [n for n, v in _variants(res).items() if v.method.kind == kind and v.bs == bs]


def summary_rows(res: StudyResult) -> list[dict[str, Any]]:
    """One row per (setting, K, variant): mean and std over seeds (rad^2), the per-seed values, the gap to the
    best-response DP at the same point (%), the SINR violations of the evaluation episodes and the task's wall time."""
    labels = _labels(res)
    order = [BS_ONLY, *labels]
    br = _of_kind(res, "best_response")
    rows = []
    for s in res.study.settings:
        for k in res.study.uav_counts:
            for name in order:
                vals = res.crb(s.name, k, name)
                if vals is None:
                    continue
                mean, std = _stats(vals)
                ref = res.crb(s.name, k, br[0]) if br else None
                gap = 100.0 * (mean / float(np.mean(ref)) - 1.0) if ref else ""
                v = res.values[(s.name, k, name)]
                rows.append({"setting": s.name, "uavs": k, "method": name, "label": labels[name],
                             "crb_mean": mean, "crb_std": std, "n_seeds": len(vals),
                             "crb_per_seed": ";".join(f"{x:.12e}" for x in vals), "gap_to_br_dp_pct": gap,
                             "sinr_violations": v["violations"],
                             "wall_s": round(res.wall_s.get((s.name, k, name), 0.0), 1),
                             "cpu_s": round(float(v.get("cpu_s", 0.0)), 1)})
    return rows


# ------------------------------------------------------------------------------------------------ claims
def _mean(res: StudyResult, s: str, k: int, name: str) -> float | None:
    v = res.crb(s, k, name)
    return None if v is None else float(np.mean(v))


def _reference(res: StudyResult, s: str, k: int) -> tuple[str, float] | None:
    """The best-response DP at (s, K) if the study has it, else the best method there: (variant, mean)."""
    br = _of_kind(res, "best_response")
    if br and res.crb(s, k, br[0]) is not None:
        return br[0], float(_mean(res, s, k, br[0]))
    cands = [(float(np.mean(v["crb"])), key[2]) for key, v in res.values.items() if key[:2] == (s, k)]
    return min(cands)[::-1] if cands else None


def _paired(res: StudyResult, a: str, b: str, points: Sequence[tuple[str, int]]
            ) -> list[tuple[str, int, float, float]]:
    """(setting, K, mean of variant a, mean of variant b) at the (setting, K) ``points`` where both ran."""
    pairs = [(s, k, _mean(res, s, k, a), _mean(res, s, k, b)) for s, k in points]
    return [p for p in pairs if p[2] is not None and p[3] is not None]


def _claim(text: str, numbers: str, holds: bool) -> dict[str, Any]:
    return {"claim": text, "numbers": numbers, "holds": bool(holds)}


def marginal_claims(res: StudyResult) -> list[dict[str, Any]]:
    """The 2nd and 3rd UAV's marginal gains (on the best-response DP, else the best method at each K)."""
    out = []
    for s in res.study.settings:
        refs = {k: _reference(res, s.name, k) for k in (1, 2, 3) if k in res.study.uav_counts}
        refs = {k: r for k, r in refs.items() if r is not None}
        if not all(k in refs for k in (1, 2)):
            continue
        (n1, j1), (n2, j2) = refs[1], refs[2]
        via = f"{_labels(res)[n1]}" if n1 == n2 else "the best method at each K"
        g2 = j1 - j2
        out.append(_claim(f"[{s.title}] a 2nd UAV lowers the objective ({via})",
                          f"K=1 {j1:.4e} -> K=2 {j2:.4e}: {100 * g2 / j1:+.2f}% gain", g2 > 0))
        if 3 in refs:
            j3 = refs[3][1]
            g3 = j2 - j3
            out.append(_claim(f"[{s.title}] a 3rd UAV lowers it further ({via})",
                              f"K=2 {j2:.4e} -> K=3 {j3:.4e}: {100 * g3 / j2:+.2f}% gain", g3 > 0))
            out.append(_claim(f"[{s.title}] diminishing returns: the 3rd UAV gains less than the 2nd",
                              f"2nd {g2:.3e} ({100 * g2 / j1:+.2f}%), 3rd {g3:.3e} ({100 * g3 / j2:+.2f}%)",
                              g3 < g2))
    return out


def oracle_gap_claims(res: StudyResult) -> list[dict[str, Any]]:
    """At every (setting, K >= 1): the best learned method with the BS on its fixed beam (the beam the
    best-response DP plans with; a BS that moves its beam can end below the DP) within :data:`ORACLE_GAP` of the
    best-response DP, and better than straight lines at every seed."""
    out = []
    br = _of_kind(res, "best_response")
    straight = _of_kind(res, "straight_line")
    labels = _labels(res)
    for s in res.study.settings:
        for k in (k for k in res.study.uav_counts if k >= 1):
            best = best_learned(res, s.name, k, fixed_bs=True)
            if best is None:
                continue
            learned = res.crb(s.name, k, best)
            jl = float(np.mean(learned))
            ref = _mean(res, s.name, k, br[0]) if br else None
            if ref is not None:
                out.append(_claim(f"[{s.title}, K = {k}] the best learned method is within "
                                  f"{100 * ORACLE_GAP:g}% of the best-response DP",
                                  f"{labels[best]} {jl:.4e} vs {ref:.4e} ({100 * (jl / ref - 1):+.2f}%)",
                                  jl <= (1 + ORACLE_GAP) * ref))
            if straight and res.crb(s.name, k, straight[0]) is not None:
                base = res.crb(s.name, k, straight[0])
                n_win = sum(a < b for a, b in zip(learned, base, strict=True))
                out.append(_claim(f"[{s.title}, K = {k}] the best learned method beats straight lines at every seed",
                                  f"{labels[best]} below at {n_win} of {len(base)} seeds; means {jl:.4e} vs "
                                  f"{np.mean(base):.4e} ({100 * (jl / np.mean(base) - 1):+.2f}%)",
                                  n_win == len(base)))
    return out


def learner_claims(res: StudyResult) -> list[dict[str, Any]]:
    """Every pair of learned methods (BS fixed), in the study's order: the first beats the second at every K >= 2."""
    learned = _of_kind(res, "learn")
    labels = _labels(res)
    points = [(s.name, k) for s in res.study.settings for k in res.study.uav_counts if k >= 2]
    out = []
    for i, a in enumerate(learned):
        for b in learned[i + 1:]:
            pairs = _paired(res, a, b, points)
            if pairs:
                out.append(_claim(f"{labels[a]} beats {labels[b]} at every K >= 2", "; ".join(
                    f"{s} K={k} {ja:.4e} vs {jb:.4e} ({100 * (ja / jb - 1):+.2f}%)" for s, k, ja, jb in pairs),
                    all(ja < jb for _, _, ja, jb in pairs)))
    return out


def bs_claims(res: StudyResult) -> list[dict[str, Any]]:
    """Per learned method with the fixed-beam variant and another BS variant (learned: the leak / split by SAC,
    with the UAVs or after them; the per-slot BS oracle): that variant lowers the objective vs the fixed beam at
    every K."""
    vs = _variants(res)
    points = [(s.name, k) for s in res.study.settings for k in res.study.uav_counts if k >= 1]
    what = {"learned": "the learned BS (leak / split by SAC)",
            "learned_after": "the BS learned after the UAVs (beside their trained policies)",
            "oracle": "the per-slot BS oracle"}
    out = []
    for fixed in _of_kind(res, "learn"):
        for variant, text in what.items():
            other = fixed + BS_VARIANTS[variant].suffix
            pairs = _paired(res, fixed, other, points) if other in vs else []
            if pairs:
                out.append(_claim(f"{vs[fixed].label}: {text} lowers the objective vs the fixed beam at every K",
                                  "; ".join(f"{s} K={k} {100 * (jl / jf - 1):+.2f}%" for s, k, jf, jl in pairs),
                                  all(jl < jf for _, _, jf, jl in pairs)))
    return out


def sanity_claims(res: StudyResult) -> list[dict[str, Any]]:
    """The BS alone is the worst; the best-response DP is at or below straight lines and hovering."""
    out = []
    for s in res.study.settings:
        j0 = _mean(res, s.name, 0, BS_ONLY)
        if j0 is not None:
            rows = [(float(np.mean(v["crb"])), key) for key, v in res.values.items()
                    if key[0] == s.name and key[1] >= 1]
            if rows:
                worst, key = max(rows)
                out.append(_claim(f"[{s.title}] the BS alone (K = 0) is above every method with K >= 1",
                                  f"K=0 {j0:.4e}; the highest K >= 1 row {worst:.4e} ({key[2]}, K={key[1]})",
                                  worst < j0))
        br = _of_kind(res, "best_response")
        for kind in ("straight_line", "hover"):
            other = _of_kind(res, kind)
            if not br or not other:
                continue
            pairs = _paired(res, br[0], other[0], [(s.name, k) for k in res.study.uav_counts if k >= 1])
            if pairs:
                out.append(_claim(f"[{s.title}] the best-response DP is at or below {_labels(res)[other[0]]} at "
                                  "every K", "; ".join(f"K={k} {jb:.4e} vs {jo:.4e}" for _, k, jb, jo in pairs),
                                  all(jb <= jo * (1 + 1e-9) for _, _, jb, jo in pairs)))
    return out


CLAIM_GROUPS = (marginal_claims, oracle_gap_claims, learner_claims, bs_claims, sanity_claims)


def claims(res: StudyResult) -> list[dict[str, Any]]:
    """Every claim the study's methods allow, in the order of :data:`CLAIM_GROUPS`."""
    return [c for group in CLAIM_GROUPS for c in group(res)]


# ------------------------------------------------------------------------------------------------ files
def objective_table(res: StudyResult) -> list[str]:
    """Markdown: per setting, the objective (mean +- std over seeds, rad^2) of every method (rows) vs K (columns)."""
    labels = _labels(res)
    lines: list[str] = []
    for s in res.study.settings:
        ks = list(res.study.uav_counts)
        lines += [f"### {s.title} (`{s.name}`)", "", "| method | " + " | ".join(f"K = {k}" for k in ks) + " |",
                  "|---|" + "---|" * len(ks)]
        for name in [BS_ONLY, *_variants(res)]:
            cells = []
            for k in ks:
                v = res.crb(s.name, k, name)
                if v is None:
                    cells.append("")
                    continue
                m, sd = _stats(v)
                cells.append(f"{m:.4e} +- {sd:.1e}")
            if any(cells):
                lines.append(f"| {labels[name]} | " + " | ".join(cells) + " |")
        lines.append("")
    return lines


def _episodes_text(res: StudyResult) -> str:
    """``E training episodes (W warm-up steps)``, with the settings' own values in brackets."""
    b = res.study.budget
    per = [f"{s.episodes} in {s.name}" for s in res.study.settings if s.episodes]
    warm = [f"{s.warmup_steps} in {s.name}" for s in res.study.settings if s.warmup_steps is not None]
    return (f"{b.episodes}" + (f" ({', '.join(per)})" if per else "") + f" training episodes ({b.warmup_steps}"
            + (f" ({', '.join(warm)})" if warm else "") + " warm-up steps)")


def write_report(out: Path, res: StudyResult, wall_s: float, recording: dict[str, Any] | None) -> dict[str, Any]:
    """Write ``summary.csv``, ``summary.md``, ``summary.json`` and the figures; return the summary."""
    rows = summary_rows(res)
    cl = claims(res)
    write_csv(out / "summary.csv", rows)
    b = res.study.budget
    flies = {v.name: BS_VARIANTS[v.bs].flies for v in res.study.variants()}
    task_wall = sum(w for key, w in res.wall_s.items() if not flies.get(key[2]))  # an "also" row: in its task's
    train_wall = sum(v.get("train_wall_s", 0.0) for v in res.values.values())
    plan_wall = sum(v.get("plan_wall_s", 0.0) for v in res.values.values())
    cpu = sum(float(v.get("cpu_s", 0.0)) for v in res.values.values())
    budget = {"seeds": b.seeds, "episodes": b.episodes,
              "episodes_per_setting": {s.name: s.episodes or b.episodes for s in res.study.settings},
              "warmup_steps_per_setting": {s.name: b.warmup_steps if s.warmup_steps is None else s.warmup_steps
                                           for s in res.study.settings},
              "oracle_per_setting": {s.name: s.oracle for s in res.study.settings if s.oracle},
              "warmup_steps": b.warmup_steps,
              "eval_episodes": b.eval_episodes, "oracle_spacing": b.spacing, "oracle_fading": b.n_fading,
              "oracle_max_sweeps": b.max_sweeps, "wall_s": wall_s, "task_wall_s": task_wall,
              "train_wall_s": train_wall, "oracle_wall_s": plan_wall, "task_cpu_s": cpu, "tasks": len(res.values)}
    held = sum(c["holds"] for c in cl)
    lines = [f"# Study `{res.study.name}`: the CRB objective vs the number of UAVs", "",
             "Objective: the time-averaged (7a) of each scenario's `[beamformer] objective`, rad^2, evaluated "
             f"deterministically on {b.eval_episodes} episode(s) per seed; mean +- std over {b.seeds} seed(s). "
             f"Learned methods: {_episodes_text(res)}. K = 0: the BS alone (the K = 1 scenario with the UAV silent, "
             "beamformer `off`).", "",
             f"Wall time {wall_s:.0f} s for {len(res.values)} tasks (sum of task times {task_wall:.0f} s: training "
             f"{train_wall:.0f} s, oracle planning {plan_wall:.0f} s; the tasks' CPU time {cpu:.0f} s, what two "
             f"idle cores need ~{cpu / 2:.0f} s for).", "", "## Objective vs K", "",
             *objective_table(res), "## Claims", "", "| claim | numbers | holds |", "|---|---|---|"]
    lines += [f"| {c['claim']} | {c['numbers']} | {'yes' if c['holds'] else 'no'} |" for c in cl]
    lines += ["", f"{held} of {len(cl)} claims hold."]
    if recording:
        lines += ["", f"Rerun recording: `{Path(recording['path']).name}`, {recording['variant']} at "
                      f"{recording['setting']} K = {recording['uavs']}, objective {recording['crb_time_avg']:.4e} "
                      "(seed 0, first evaluation episode)."]
    (out / "summary.md").write_text("\n".join(lines) + "\n")
    figures = write_figures(out, res)
    summary = {"study": res.study.name, "rows": rows, "claims": cl, "budget": budget, "recording": recording,
               "figures": [p.name for p in figures]}
    (out / "summary.json").write_text(json.dumps(summary, indent=1))
    return summary


# ------------------------------------------------------------------------------------------------ figures
def _figure(figsize: tuple[float, float]) -> Any:
    return new_figure(figsize, dpi=110)


def write_figures(out: Path, res: StudyResult) -> list[Path]:
    """CRB vs K per method (error bars: std over seeds), the paths per K, the learning curves, the learned BS
    parameter rho over an evaluation episode; PNG files under ``out``."""
    st = res.study
    labels = _labels(res)
    settings = st.settings
    ks = [k for k in st.uav_counts if k >= 1]
    paths = []

    fig = _figure((5.2 * len(settings), 4.2))
    for i, s in enumerate(settings):
        ax = fig.add_subplot(1, len(settings), i + 1)
        j0 = res.crb(s.name, 0, BS_ONLY)
        if j0 is not None:
            m0, sd0 = _stats(j0)
            ax.errorbar([0], [m0], yerr=[sd0], fmt="kx", capsize=3, label=labels[BS_ONLY])
        for n, name in enumerate(_variants(res)):
            pts = [(k, _stats(res.crb(s.name, k, name))) for k in ks if res.crb(s.name, k, name) is not None]
            if pts:
                ax.errorbar([p[0] + 0.03 * (n - 3) for p in pts], [p[1][0] for p in pts],
                            yerr=[p[1][1] for p in pts], marker="os^vD*<>p"[n % 9], capsize=3, label=labels[name],
                            ls="--" if name.endswith(BS_VARIANTS["learned"].suffix) else "-")
        ax.set_xticks(list(st.uav_counts))
        ax.set_xlabel("number of UAVs K")
        ax.set_ylabel("time-averaged CRB objective (rad$^2$)")
        ax.set_yscale("log")
        ax.set_title(s.title)
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=6)
    paths.append(save_figure(fig, out / FIGURES[0]))

    fig = _figure((4.2 * max(len(ks), 1), 4.2 * len(settings)))
    show = [*_of_kind(res, "straight_line"), *_of_kind(res, "hover"), *_of_kind(res, "best_response")]
    for i, s in enumerate(settings):
        for j, k in enumerate(ks):
            ax = fig.add_subplot(len(settings), len(ks), i * len(ks) + j + 1)
            best = best_learned(res, s.name, k)
            named = {labels[n]: np.asarray(res.values[(s.name, k, n)]["path"])
                     for n in [*show, *([best] if best else [])] if (s.name, k, n) in res.values}
            draw_scene(ax, scenario_from_dict(s.scenario(k)), None, named)
            ax.set_title(f"{s.title}, K = {k}", fontsize=9)
    paths.append(save_figure(fig, out / FIGURES[1]))

    fig = _figure((4.2 * max(len(ks), 1), 3.4 * len(settings)))
    for i, s in enumerate(settings):
        for j, k in enumerate(ks):
            ax = fig.add_subplot(len(settings), len(ks), i * len(ks) + j + 1)
            for name in _variants(res):
                v = res.values.get((s.name, k, name))
                if v is None or "curves" not in v:
                    continue
                c = np.asarray(v["curves"]["crb"], dtype=float)  # (seeds, episodes)
                window = max(1, min(20, c.shape[1] // 5))
                ax.plot(np.arange(1, c.shape[1] + 1), moving_average(c.mean(axis=0), window), label=labels[name],
                        ls="--" if name.endswith(BS_VARIANTS["learned"].suffix) else "-")
            j0 = res.crb(s.name, 0, BS_ONLY)
            if j0 is not None:
                ax.axhline(float(np.mean(j0)), c="k", ls=":", lw=1, label=labels[BS_ONLY])
            ax.set_title(f"{s.title}, K = {k}", fontsize=9)
            ax.set_xlabel("training episode")
            ax.set_ylabel("training objective (rad$^2$)")
            ax.set_yscale("log")
            ax.grid(alpha=0.3)
            if ax.get_legend_handles_labels()[0]:  # a panel with no learned method and no K = 0 row has no lines
                ax.legend(fontsize=6)
    paths.append(save_figure(fig, out / FIGURES[2]))

    fig = _figure((5.2 * len(settings), 3.6))
    for i, s in enumerate(settings):
        ax = fig.add_subplot(1, len(settings), i + 1)
        for name, v in _variants(res).items():
            if not BS_VARIANTS[v.bs].learns:
                continue
            for k in ks:
                val = res.values.get((s.name, k, name))
                if val is not None and val.get("rho"):
                    ax.plot(np.arange(len(val["rho"])), val["rho"], label=f"{labels[name]}, K = {k}")
        ax.set_ylim(-0.05, 1.05)
        ax.set_xlabel("slot n")
        ax.set_ylabel("BS beam parameter rho")
        ax.set_title(f"learned BS, {s.title} (seed 0, first evaluation episode)", fontsize=8)
        ax.grid(alpha=0.3)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=6)
    paths.append(save_figure(fig, out / FIGURES[3]))
    return paths
