"""The figures of Sec. IV: trajectories (Fig. 3), convergence (Fig. 5), CRB vs P_um / L / gamma (Fig. 4a-c)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from marl_isac.config import Scenario
from marl_isac.viz.plots import draw_scene, moving_average, new_figure, save_figure

LABELS = {
    "no_uav": "1) without UAV",
    "bm2_straight_opt": "2) shortest path + Alg. 1",
    "bm3_straight_mrt": "3) shortest path + MRT",
    "bm4_traj_mrt": "4) trajectory + MRT",
    "proposed_exact": "proposed (exact)",
    "proposed_sdr": "proposed (SDR)",
    "oracle": "DP oracle",
}
MARKERS = {"no_uav": "x", "bm2_straight_opt": "s", "bm3_straight_mrt": "^", "bm4_traj_mrt": "v",
           "proposed_exact": "o", "proposed_sdr": "D", "oracle": "*"}
FIGURES = ("fig3_trajectories.png", "fig5_convergence.png", "fig4a_crb_vs_power.png", "fig4b_crb_vs_antennas.png",
           "fig4c_crb_vs_sinr.png")


def _figure(figsize: tuple[float, float] = (5.0, 4.0)) -> Any:
    return new_figure(figsize, dpi=120)


def write_figures(out: Path, scenario: Scenario, paths: dict[str, list], curves: dict[str, np.ndarray],
                  crb: dict[tuple[str, str], list[float]], sweeps: dict[str, list[tuple[float, str]]]) -> list[Path]:
    """Write every figure as PNG under ``out`` and return the paths."""
    out = Path(out)
    written = []
    fig = _figure((5.5, 5.0))
    draw_scene(fig.add_subplot(111), scenario, None, {k: np.asarray(v) for k, v in paths.items()})
    fig.axes[0].set_title("Fig. 3: UAV trajectories")
    written.append(save_figure(fig, out / FIGURES[0]))

    fig = _figure()
    ax = fig.add_subplot(111)
    for name, c in curves.items():
        if c.size == 0:
            continue
        mean = c.mean(axis=0)
        window = min(100, max(1, len(mean) // 2))  # the paper's 100-episode moving average on a full budget
        ax.plot(np.arange(1, len(mean) + 1), moving_average(mean, window),
                label=f"{'proposed' if name == 'proposed' else LABELS.get(name, name)} ({window}-ep. avg)")
    ax.set_xlabel("episode")
    ax.set_ylabel("training reward")
    ax.set_title("Fig. 5: convergence")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    written.append(save_figure(fig, out / FIGURES[1]))

    for fname, sweep, xlabel in ((FIGURES[2], "power", "UAV max. power P_um (W)"),
                                 (FIGURES[3], "antennas", "UAV antennas L"),
                                 (FIGURES[4], "sinr", "SINR threshold gamma (dB)")):
        fig = _figure()
        ax = fig.add_subplot(111)
        for method, label in LABELS.items():
            pts = [(x, crb[(method, k)]) for x, k in sweeps[sweep] if (method, k) in crb]
            if len(pts) < 2:
                continue
            xs = np.array([x for x, _ in pts])
            means = np.array([np.mean(v) for _, v in pts])
            stds = np.array([np.std(v, ddof=1) if len(v) > 1 else 0.0 for _, v in pts])
            ax.errorbar(xs, means, yerr=stds, marker=MARKERS[method], capsize=3, label=label)
        ax.set_xlabel(xlabel)
        ax.set_ylabel("time-averaged CRB (rad$^2$)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
        written.append(save_figure(fig, out / fname))
    return written
