"""The BS agent's action when ``bs.beam = "leak"`` or ``"oracle"``: its mapping to the beam, and the per-slot search.

The BS beam of these rules is w_b = sqrt(P_bm) (sqrt(1 - l) s(w) + sqrt(l) c_perp), where

- ``s(w)`` is the unit sensing direction with power weights w_t on the targets' phase-aligned steering vectors:
  s(w) = sum_t sqrt(w_t) exp(j phi_t) a(theta_t) / ||.||, phi the equal-gain max-min phases of
  :func:`marl_isac.beamforming.sensing.sensing_phases` (w = 1: the scenario's fixed sensing direction; for one
  target s = a(theta_bs) / sqrt(M), the paper's beam);
- ``c_perp`` is the unit MRT direction to the CUs (the "param" rule's c, phase-aligned with s) made orthogonal to s,
  so ``l`` is exactly the fraction of the BS power radiated outside the sensing direction (the *leak*, toward the
  CUs): for one target the BS sensing gain |a^H w_b|^2 = P_bm M (1 - l), while the CU's BS signal
  P_bm |sqrt(1 - l) h s + sqrt(l) h c_perp|^2 grows coherently. For one target and one CU this family is the whole
  Pareto boundary between the two gains (every beam in span{s, c}), the same beams as ``"param"``'s rho, only
  parameterised by the power fraction.

The action a in [-1, 1]^n (n = 1 for one target, T for T >= 2) is a residual form: a = 0 is the fixed sensing beam
exactly (``bs.beam = "sensing"``), so a policy that starts near 0 starts at the fixed beam.

- a_0, the leak on a log scale: l = 0 for a_0 <= 0, and for a_0 in (0, 1]
  l(a_0) = (l_min^(1 - a_0) - l_min) / (1 - l_min), l_min = 10^(leak_min_db / 10):
  continuous, strictly increasing, l(0) = 0 and l(1) = 1 (all power on c_perp) exactly; for l >> l_min,
  10 log10 l = leak_min_db (1 - a_0) dB, so every decibel of leak between leak_min_db and 0 dB gets the same share
  of the action (the paper scenario's useful leaks, -47 to -27 dB, are a third of a_0's positive half).
- a_t, t = 1 ... T - 1 (T >= 2), the split of the sensing beam: 10 log10(w_{t+1} / w_1) = split_range_db a_t dB
  (target 1's weight is 1), so each target's weight relative to target 1 spans +-split_range_db.

:func:`search` is the per-slot BS oracle of ``bs.beam = "oracle"``: the action minimising the slot's CRB objective
given everything the slot knows (positions, fading, the UAV beamformer's response), searched coordinate-wise on grids
with two refinements (after a joint coarse grid when there is a split) and, on the leak axis, each CU's exact
feasibility threshold; the fixed beam (a = 0) and the agent's own action are candidates, so the result is never worse
than either.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

#: the oracle's refinements: points per refinement and the half-width of each, in steps of the previous grid
REFINE_POINTS = 9
REFINE_SPANS = (1.0, 0.25)
#: coordinate sweeps of the oracle over the n action components (one suffices for the leak alone)
SWEEPS_SPLIT = 2
#: points per coordinate of the joint coarse grid that starts the sweeps when there is a split (JOINT_POINTS^n)
JOINT_POINTS = 5
#: a CU's feasibility threshold is evaluated this much (relative) above the exact crossing, on the feasible side
THRESHOLD_NUDGE = 1e-6


@dataclass(frozen=True)
class BsActionRule:
    """The action parameterisation of ``bs.beam = "leak"`` / ``"oracle"`` for a scenario (module docstring).

    Attributes:
        n_targets: T.
        leak_min_db: the smallest non-zero leak on the log scale, dB (``bs.leak_min_db``).
        split_range_db: the span of each target's weight relative to target 1, dB (``bs.split_range_db``).
        oracle: whether the slot searches the action (``bs.beam = "oracle"``) rather than taking the agent's.
    """

    n_targets: int
    leak_min_db: float = -60.0
    split_range_db: float = 20.0
    oracle: bool = False

    @property
    def dim(self) -> int:
        """Action length n: 1 (the leak) for one target, T (the leak and T - 1 split entries) otherwise."""
        return 1 if self.n_targets == 1 else self.n_targets

    @property
    def leak_min(self) -> float:
        """l_min = 10^(leak_min_db / 10), linear."""
        return 10.0 ** (self.leak_min_db / 10.0)

    def leak(self, a0: np.ndarray | float) -> np.ndarray:
        """The leak l in [0, 1] (fraction of the BS power off the sensing direction) of action entries a_0 (...)."""
        a = np.clip(np.asarray(a0, dtype=float), 0.0, 1.0)
        lmin = self.leak_min
        return (lmin ** (1.0 - a) - lmin) / (1.0 - lmin)

    def leak_action(self, leak: np.ndarray | float) -> np.ndarray:
        """The inverse of :meth:`leak` on [0, 1]: the action entry a_0 in [0, 1] giving leak ``leak`` (...)."""
        x = np.clip(np.asarray(leak, dtype=float), 0.0, 1.0)
        lmin = self.leak_min
        return np.clip(1.0 - np.log(x * (1.0 - lmin) + lmin) / np.log(lmin), 0.0, 1.0)

    def weights(self, a_split: np.ndarray) -> np.ndarray:
        """The targets' power weights w (..., T) (w_1 = 1) of the split entries a_1 ... a_{T-1} (..., T - 1)."""
        a = np.clip(np.asarray(a_split, dtype=float), -1.0, 1.0)
        rel = 10.0 ** (self.split_range_db * a / 10.0)
        return np.concatenate([np.ones((*a.shape[:-1], 1)), rel], axis=-1)

    def action(self, leak: float = 0.0, split_db: np.ndarray | None = None) -> np.ndarray:
        """The action (n,) of a leak in [0, 1] and the targets' weights relative to target 1 in dB ((T - 1,); None:
        equal weights); ``action()`` is the fixed sensing beam, all zeros."""
        out = np.zeros(self.dim)
        out[0] = float(self.leak_action(leak))
        if split_db is not None and self.n_targets > 1:
            if self.split_range_db <= 0.0:
                raise ValueError("split_db needs bs.split_range_db > 0")
            out[1:] = np.clip(np.asarray(split_db, dtype=float) / self.split_range_db, -1.0, 1.0)
        return out


def leak_thresholds(x: np.ndarray, y: np.ndarray, need: float | np.ndarray) -> np.ndarray:
    """Each CU's smallest leak l in [0, 1] at which its BS signal reaches ``need``: the first root of
    |sqrt(1 - l) x + sqrt(l) y|^2 = need, with x = h s and y = h c_perp the CU's unit-power channel gains
    (..., C) of the two directions and ``need`` = gamma sigma_c^2 / P_bm. 0 where l = 0 already serves it, NaN where
    no l does.

    With cos(theta) = sqrt(1 - l), sin(theta) = sqrt(l): |x cos + y sin|^2 = m + r cos(2 theta - psi), m = (|x|^2 +
    |y|^2) / 2, r e^{j psi} = (|x|^2 - |y|^2) / 2 + j Re(x^* y); the served set is 2 theta in psi +- arccos((need -
    m) / r), entered first at 2 theta = (psi - arccos(.)) mod 2 pi.
    """
    a2, b2 = np.abs(x) ** 2, np.abs(y) ** 2
    m, re = (a2 + b2) / 2.0, np.real(np.conj(x) * y)
    half = (a2 - b2) / 2.0
    r, psi = np.hypot(half, re), np.arctan2(re, half)
    with np.errstate(divide="ignore", invalid="ignore"):
        q = (need - m) / r
    reach = (m + r >= need) & (r > 0)
    delta = np.arccos(np.clip(q, -1.0, 1.0))
    theta = np.mod(psi - delta, 2.0 * np.pi) / 2.0
    out = np.where(reach & (theta <= np.pi / 2.0), np.sin(theta) ** 2, np.nan)
    return np.where(a2 >= need, 0.0, out)


def search(objective: Callable[[np.ndarray], np.ndarray], rule: BsActionRule, batch: tuple[int, ...],
           points: int, thresholds: Callable[[np.ndarray], np.ndarray] | None = None,
           proposal: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The per-slot BS oracle: for every slot of ``batch``, the action (n,) minimising ``objective``.

    Args:
        objective: candidate actions (G, *batch, n) -> the slots' objectives (G, *batch) (the CRB term of (7a)).
        rule: the parameterisation (its ``dim`` n).
        batch: the slots' batch shape.
        points: grid points per coordinate (the leak on a_0 in [0, 1], each split entry on [-1, 1]); each coordinate
            is then refined twice around its best point (:data:`REFINE_POINTS` points over +-1 and +-1/4 steps).
            With a split (n >= 2, ``split_range_db > 0``) a joint grid of :data:`JOINT_POINTS`^n actions comes first
            and the coordinates are swept :data:`SWEEPS_SPLIT` times.
        thresholds: actions (*batch, n) -> the leaks (*batch, C) at which each CU is first served
            (:func:`leak_thresholds`; NaN: never): evaluated just above each, and above their maximum.
        proposal: an extra candidate (*batch, n) (the BS agent's action), or None.

    Returns:
        ``(action (*batch, n), objective (*batch))``. The fixed beam a = 0 and ``proposal`` are candidates and a
        candidate replaces the best only where it is strictly better, so the result is never worse than either
        (and exactly a = 0 where nothing beats it).
    """
    n = rule.dim
    best = np.zeros((*batch, n))
    value = objective(best[None])[0]
    if proposal is not None:
        cand = np.broadcast_to(np.asarray(proposal, dtype=float), (*batch, n))
        cand = np.concatenate([np.clip(cand[..., :1], 0.0, 1.0), np.clip(cand[..., 1:], -1.0, 1.0)], axis=-1)
        best, value = _keep_best(objective, cand[None], best, value)
    sweeps = 1 if n == 1 or rule.split_range_db <= 0.0 else SWEEPS_SPLIT
    if sweeps > 1:  # a joint coarse grid first, so the sweeps start in the right valley of a coupled leak / split
        axes = [np.linspace(0.0 if d == 0 else -1.0, 1.0, JOINT_POINTS) for d in range(n)]
        joint = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, n)
        cand = np.broadcast_to(joint.reshape(len(joint), *([1] * len(batch)), n), (len(joint), *batch, n))
        best, value = _keep_best(objective, cand, best, value)
    for _ in range(sweeps):
        for d in range(n if rule.split_range_db > 0.0 else 1):
            lo = 0.0 if d == 0 else -1.0
            grid = np.linspace(lo, 1.0, points)
            values = np.broadcast_to(grid.reshape(-1, *([1] * len(batch))), (len(grid), *batch))
            best, value = _keep_best(objective, _with(best, d, values), best, value)
            if d == 0 and thresholds is not None:
                leaks = thresholds(best)  # (*batch, C)
                leaks = np.concatenate([leaks, np.nanmax(np.where(np.isnan(leaks), -np.inf, leaks), axis=-1,
                                                         keepdims=True)], axis=-1)
                ok = np.isfinite(leaks) & (leaks > 0)
                a0 = np.where(ok, rule.leak_action(np.where(ok, leaks, 0.0) * (1.0 + THRESHOLD_NUDGE)), 0.0)
                best, value = _keep_best(objective, _with(best, d, np.moveaxis(a0, -1, 0)), best, value)
            step = (1.0 - lo) / (points - 1)
            for span in REFINE_SPANS:
                offsets = np.linspace(-span, span, REFINE_POINTS) * step
                around = np.clip(best[..., d][None] + offsets.reshape(-1, *([1] * len(batch))), lo, 1.0)
                best, value = _keep_best(objective, _with(best, d, around), best, value)
    return best, value


def _with(best: np.ndarray, d: int, values: np.ndarray) -> np.ndarray:
    """Candidates (G, *batch, n): ``best`` (*batch, n) with coordinate d replaced by ``values`` (G, *batch)."""
    out = np.broadcast_to(best, (values.shape[0], *best.shape)).copy()
    out[..., d] = values
    return out


def _keep_best(objective: Callable[[np.ndarray], np.ndarray], cand: np.ndarray, best: np.ndarray,
               value: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Evaluate candidates (G, *batch, n) and keep, per slot, the first one strictly better than ``value``."""
    vals = objective(cand)  # (G, *batch)
    i = np.argmin(vals, axis=0)
    top = np.take_along_axis(vals, i[None], axis=0)[0]
    better = top < value
    pick = np.take_along_axis(cand, i[None, ..., None], axis=0)[0]
    return np.where(better[..., None], pick, best), np.where(better, top, value)
