"""The exact optimum of problem (12), in closed form.

With P the null-space projector (9), a = P a_t(theta_us) and b = P H_uc^H, problem (12) reads
max |a^H w|^2 s.t. |b^H w|^2 <= I, ||w||^2 <= P_um (w in range(P)). Its optimum lies in span{a, b}: writing
w = x e1 + y e2 with e1 = a/||a|| and e2 the unit part of b orthogonal to e1, b = beta1 e1 + beta2 e2, either MRT in
the null space already meets the SINR (P_um |beta1|^2 <= I), or both constraints are active, ||w||^2 = P_um and
|beta1| x - beta2 |y| = sqrt(I), which fixes the split angle phi (x = sqrt(P_um) cos phi) in closed form.

For K UAVs sharing one CU the problem stays tight (the SDR (14) of K blocks with K + 1 constraints has a rank-one
solution), and its optimum splits the CU's interference budget among the UAVs; :class:`ExactBeamformer` finds the
split by bisection on the Lagrange multiplier of (12b) and then applies the single-UAV closed form per UAV.
"""

from __future__ import annotations

import numpy as np

from marl_isac.beamforming.base import (
    STATUS_INFEASIBLE,
    STATUS_OK,
    STATUS_SILENT,
    BeamformerBase,
    BeamformerResult,
    BeamformerUnsupported,
    SlotCSI,
)
from marl_isac.beamforming.nullspace import project
from marl_isac.physics.linalg import norm, vsum

_TINY = 1e-12
_PARALLEL = 1e-10  # relative size of b's part orthogonal to a below which b is taken parallel to a


def _span_basis(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, ...]:
    """Orthonormal e1 = a/||a||, e2 and coordinates b = beta1 e1 + beta2 e2 (beta2 >= 0 real); batched (..., L)."""
    norm_a = norm(a)
    e1 = a / np.where(norm_a > 0, norm_a, 1.0)[..., None]
    beta1 = vsum(np.conj(e1) * b)
    rest = b - beta1[..., None] * e1
    beta2 = norm(rest)
    # b parallel to a (always for L = 2): the remainder is rounding noise, not a direction of the null space.
    beta2 = np.where(beta2 > _PARALLEL * norm(b), beta2, 0.0)
    e2 = np.where((beta2 > 0)[..., None], rest / np.where(beta2 > 0, beta2, 1.0)[..., None], 0.0)
    return norm_a, e1, e2, beta1, beta2


def exact_single(
    a: np.ndarray, b: np.ndarray, budget: np.ndarray, p_max: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Closed-form optimum of max |a^H w|^2 s.t. |b^H w|^2 <= budget, ||w||^2 <= p_max, batched over (...).

    a, b: (..., L) already projected into the null space; budget, p_max: (...) in W. A negative budget is
    infeasible and gives w = 0. Returns (w (..., L), objective |a^H w|^2 (...)).
    """
    budget = np.asarray(budget, dtype=float)
    p_max = np.broadcast_to(np.asarray(p_max, dtype=float), budget.shape)
    norm_a, e1, e2, beta1, beta2 = _span_basis(a, b)
    abs_b1 = np.abs(beta1)
    safe_budget = np.maximum(budget, 0.0)
    mrt_ok = p_max * abs_b1**2 <= safe_budget
    radius = np.sqrt(abs_b1**2 + beta2**2)
    ratio = np.sqrt(safe_budget / np.where(p_max > 0, p_max, 1.0)) / np.where(radius > 0, radius, 1.0)
    phi = np.arccos(np.minimum(np.maximum(ratio, 0.0), 1.0)) - np.arctan2(beta2, abs_b1)
    phi = np.where(mrt_ok, 0.0, np.minimum(np.maximum(phi, 0.0), np.pi / 2))
    x = np.sqrt(p_max) * np.cos(phi)
    phase = np.where(abs_b1 > 0, np.conj(beta1) / np.where(abs_b1 > 0, abs_b1, 1.0), 1.0)
    y = -np.sqrt(p_max) * np.sin(phi) * phase
    w = x[..., None] * e1 + y[..., None] * e2
    usable = (budget >= 0) & (norm_a > _TINY)
    w = np.where(usable[..., None], w, 0.0)
    return w, np.where(usable, norm_a**2 * x**2, 0.0)


def exact_beams(
    a_target: np.ndarray, a_bs: np.ndarray, h_uc: np.ndarray, budget: np.ndarray, p_max: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Batched single-UAV, single-CU optimum of (12) from raw steering vectors and channels.

    a_target, a_bs, h_uc: (..., L) (h_uc a row, received = h_uc @ w); budget, p_max: (...). Returns (w, gain) with
    gain = |a_t^H(theta_us) w|^2.
    """
    a = project(a_bs, a_target)
    b = project(a_bs, np.conj(h_uc))
    w, gain = exact_single(a, b, budget, p_max)
    return project(a_bs, w), gain  # re-projection removes the rounding left along a_t(theta_bu), (12c)


class ExactBeamformer(BeamformerBase):
    """Closed-form optimum of (12) for one target and one CU, any number of UAVs (Sec. III-A), batched.

    Accepts a :class:`SlotCSI` with any leading batch axes ``...``; one UAV uses :func:`exact_beams` directly, K UAVs
    sharing the CU split its interference budget by a bisection on the multiplier of (12b) run for every slot of the
    batch at once (:func:`coupled_split`), then apply the same closed form per UAV.
    """

    name = "exact"
    max_targets = 1
    max_cus = 1

    def __init__(self, bisection_steps: int = 80) -> None:
        self.bisection_steps = bisection_steps

    def __call__(self, csi: SlotCSI, power: np.ndarray | None = None) -> BeamformerResult:
        """Return the optimal beams (..., K, L); raises :class:`BeamformerUnsupported` for T > 1 or C > 1."""
        if csi.n_targets != 1 or csi.n_cus != 1:
            raise BeamformerUnsupported(
                f"beamformer 'exact' solves one target and one CU (got T = {csi.n_targets}, C = {csi.n_cus}); "
                "use beamformer 'sdr' for several targets or CUs"
            )
        budget = csi.interference_budget()[..., 0]  # (...,)
        a = project(csi.a_bs, csi.a_target[..., 0, :])  # (..., K, L)
        b = project(csi.a_bs, np.conj(csi.h_uc[..., 0, :]))
        p_max = np.asarray(csi.p_max, dtype=float)
        if csi.n_uavs == 1:
            share = budget[..., None]
        else:
            weight = np.abs(csi.alpha_us[..., 0]) ** 2
            share = coupled_split(a, b, weight, budget, p_max, self.bisection_steps)
            share = np.where((budget < 0)[..., None], -1.0, share)  # an infeasible slot: every UAV silent
        w, _ = exact_single(a, b, share, p_max)
        w = project(csi.a_bs, w)  # re-projection removes the rounding left along a_t(theta_bu), (12c)
        norm_a = norm(a)
        status = np.where(norm_a > _TINY, STATUS_OK, STATUS_SILENT)
        status = np.where((budget < 0)[..., None], STATUS_INFEASIBLE, status)
        return BeamformerResult(w, status.astype(np.int8))


def coupled_split(
    a: np.ndarray, b: np.ndarray, weight: np.ndarray, budget: np.ndarray, p_max: np.ndarray, steps: int = 80
) -> np.ndarray:
    """Each UAV's share of one CU's interference budget at the optimum of (12) for K UAVs, batched over (...).

    a, b: (..., K, L) projected target directions and CU rows; weight: (..., K) alpha_us^2; budget: (...) I of
    (12b) in W; p_max: (K,). Where MRT of every UAV fits the budget each UAV keeps its MRT interference; in the other
    slots the multiplier lam of (12b) is bisected (in log scale, ``steps`` halvings) until the UAVs' Lagrangian
    maximisers of c_k |a_k^H w|^2 - lam |b_k^H w|^2 spend the budget. Returns (..., K) budgets in W (>= 0).
    """
    norm_a, _, _, beta1, beta2 = _span_basis(a, b)
    batch = np.broadcast_shapes(norm_a.shape, np.shape(weight), (*np.shape(budget), 1))  # (..., K)
    abs_b1_sq = np.broadcast_to(beta1.real**2 + beta1.imag**2, batch)
    mrt_interference = p_max * abs_b1_sq  # (..., K)
    safe_budget = np.broadcast_to(np.maximum(budget, 0.0), batch[:-1])
    share = mrt_interference.copy()
    tight = mrt_interference.sum(axis=-1) > safe_budget  # (...,): MRT of every UAV does not fit
    if not np.any(tight):
        return share
    sub = (np.broadcast_to(weight * norm_a**2, batch)[tight], abs_b1_sq[tight],  # c ||a||^2, |beta1|^2
           np.broadcast_to(beta1, batch)[tight], np.broadcast_to(beta2, batch)[tight])
    share[tight] = _bisect_multiplier(*sub, safe_budget[tight], p_max, steps)
    return share


def _lagrangian_spend(lam: np.ndarray, gain: np.ndarray, b1_sq: np.ndarray, beta1: np.ndarray, beta2: np.ndarray,
                      p_max: np.ndarray) -> np.ndarray:
    """Interference p_max |b^H v|^2 of each UAV's maximiser v of v^H Q v, Q = c a a^H - lam b b^H (unit v).

    In the basis {e1, e2}, Q = [[g - lam |beta1|^2, -lam beta1 beta2], [conj, -lam beta2^2]] (2 x 2 Hermitian); its
    top eigenvector in closed form is the larger of [lam_max - q22, conj(q12)] and [q12, lam_max - q11].
    lam (N,), the others (N, K). Returns (N, K) in W.
    """
    lam = lam[:, None]
    q11 = gain - lam * b1_sq
    q22 = -lam * beta2**2
    q12 = -lam * beta1 * beta2
    q12_sq = q12.real**2 + q12.imag**2
    top = 0.5 * (q11 + q22) + np.sqrt(0.25 * (q11 - q22) ** 2 + q12_sq)
    x1, x2 = top - q22, top - q11  # candidate eigenvectors [x1, conj(q12)] and [q12, x2]
    first = x1 * x1 >= x2 * x2
    v0 = np.where(first, x1, q12)
    v1 = np.where(first, q12.conj(), x2)
    size = np.abs(v0) ** 2 + np.abs(v1) ** 2
    size = np.where(size > 0, size, 1.0)
    return p_max * np.abs(np.conj(beta1) * v0 + beta2 * v1) ** 2 / size


def _bisect_multiplier(gain: np.ndarray, b1_sq: np.ndarray, beta1: np.ndarray, beta2: np.ndarray,
                       budget: np.ndarray, p_max: np.ndarray, steps: int) -> np.ndarray:
    """The budget shares (N, K) of the N tight slots: bisection on log lam, then the jumps split pro rata."""
    scale = np.max(gain / np.maximum(b1_sq + beta2**2, _TINY), axis=-1)
    lo, hi = np.log(scale * 1e-12 + _TINY), np.log(scale * 1e12 + _TINY)
    for _ in range(steps):
        mid = 0.5 * (lo + hi)
        over = _lagrangian_spend(np.exp(mid), gain, b1_sq, beta1, beta2, p_max).sum(axis=-1) > budget
        lo, hi = np.where(over, mid, lo), np.where(over, hi, mid)
    # the spend jumps where a UAV's Lagrangian maximiser is not unique (b parallel to a, e.g. L = 2: its problem is
    # linear in its power): the UAVs that jump between lo and hi take the budget left at hi, pro rata.
    share_hi = _lagrangian_spend(np.exp(hi), gain, b1_sq, beta1, beta2, p_max)
    share_lo = _lagrangian_spend(np.exp(lo), gain, b1_sq, beta1, beta2, p_max)
    jump = np.maximum(share_lo - share_hi, 0.0)
    left = np.maximum(budget - share_hi.sum(axis=-1), 0.0)[:, None]
    jump_sum = jump.sum(axis=-1, keepdims=True)
    pro_rata = np.where(jump_sum > 0, jump / np.where(jump_sum > 0, jump_sum, 1.0), 1.0 / gain.shape[-1])
    return share_hi + left * pro_rata
