"""Matplotlib figures: the top-down scene (also the environment's rgb_array frame) and the paper's figures."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from marl_isac.config import Scenario

_COLORS = ("tab:blue", "tab:orange", "tab:green", "tab:red", "tab:purple", "tab:brown", "tab:pink", "tab:gray")


def new_figure(figsize: tuple[float, float], dpi: float) -> Any:
    """A matplotlib ``Figure`` on its own Agg canvas (no pyplot, so no global figure state: safe in sweep workers
    and threads); ``figsize`` in inches."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=figsize, dpi=dpi)
    FigureCanvasAgg(fig)
    return fig


def save_figure(fig: Any, path: Path) -> Path:
    """Lay ``fig`` out tightly and write it to ``path`` (the format from its suffix); returns ``path``."""
    fig.tight_layout()
    fig.savefig(path)
    return path


def draw_scene(ax, scenario: Scenario, trajectory: np.ndarray | None = None,
               paths: Mapping[str, np.ndarray] | None = None) -> None:
    """Draw the flight area, BS, CUs, targets, UAV start/end points and trajectories on a matplotlib Axes.

    trajectory: (N, K, 3) positions of the current run; paths: named extra trajectories (N, 2) or (N, K, 2/3).
    """
    s = scenario
    (x0, x1), (y0, y1) = s.area_x_m, s.area_y_m
    ax.add_patch(_rect(x0, y0, x1 - x0, y1 - y0))
    bs = s.bs.position_m
    ax.scatter([bs[0]], [bs[1]], marker="^", s=120, c="k", label="BS", zorder=5)
    cus = np.array([c.position_m for c in s.cus])
    ax.scatter(cus[:, 0], cus[:, 1], marker="s", s=70, c="tab:green", label="CU", zorder=5)
    tg = np.array([t.position_m for t in s.targets])
    ax.scatter(tg[:, 0], tg[:, 1], marker="*", s=180, c="tab:red", label="target", zorder=5)
    for k, u in enumerate(s.uavs):
        ax.scatter([u.start_m[0]], [u.start_m[1]], marker="o", facecolors="none", edgecolors="k", s=60, zorder=4)
        ax.scatter([u.end_m[0]], [u.end_m[1]], marker="X", c="k", s=60, zorder=4)
        if trajectory is not None and len(trajectory):
            tr = np.asarray(trajectory)
            ax.plot(tr[:, k, 0], tr[:, k, 1], "-", c=_COLORS[k % len(_COLORS)], lw=2, label=f"uav_{k}")
            ax.scatter([tr[-1, k, 0]], [tr[-1, k, 1]], c=_COLORS[k % len(_COLORS)], s=40, zorder=6)
    for i, (name, path) in enumerate((paths or {}).items()):
        p = np.asarray(path)
        if p.ndim == 2:
            p = p[:, None, :]
        style = ("--", "-.", ":", "-")[i % 4]
        for k in range(p.shape[1]):
            ax.plot(p[:, k, 0], p[:, k, 1], style, lw=1.8, c=_COLORS[(i + 1) % len(_COLORS)],
                    label=name if k == 0 else None)
    ax.set_xlim(x0 - 2, x1 + 2)
    ax.set_ylim(y0 - 2, y1 + 2)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.legend(loc="best", fontsize=7)


def _rect(x: float, y: float, w: float, h: float):
    from matplotlib.patches import Rectangle

    return Rectangle((x, y), w, h, fill=False, ls=":", ec="0.5")


def moving_average(values: Sequence[float], window: int) -> np.ndarray:
    """Trailing moving average with a window that grows up to ``window`` at the start (Fig. 5 smoothing)."""
    v = np.asarray(values, dtype=float)
    if len(v) == 0:
        return v
    c = np.cumsum(np.insert(v, 0, 0.0))
    idx = np.arange(1, len(v) + 1)
    lo = np.maximum(0, idx - window)
    return (c[idx] - c[lo]) / (idx - lo)
