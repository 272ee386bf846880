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

import math

import numpy as np

from marl_isac.beamforming.base import (
    STATUS_INFEASIBLE,
    STATUS_OK,
    STATUS_SILENT,
    BeamformerResult,
    BeamformerUnsupported,
    SlotCSI,
    silent,
)
from marl_isac.beamforming.nullspace import project

_TINY = 1e-12
_PARALLEL = 1e-10  # relative size of b's part orthogonal to a below which b is taken parallel to a


def _span_basis(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, ...]:
    """Orthonormal e1 = a/||a||, e2 and coordinates b = beta1 e1 + beta2 e2 (beta2 >= 0 real); batched (..., L)."""
    norm_a = np.linalg.norm(a, axis=-1)
    e1 = a / np.where(norm_a > 0, norm_a, 1.0)[..., None]
    beta1 = np.sum(np.conj(e1) * b, axis=-1)
    rest = b - beta1[..., None] * e1
    beta2 = np.linalg.norm(rest, axis=-1)
    # b parallel to a (always for L = 2): the remainder is rounding noise, not a direction of the null space.
    beta2 = np.where(beta2 > _PARALLEL * np.linalg.norm(b, axis=-1), beta2, 0.0)
    e2 = np.where((beta2 > 0)[..., None], rest / np.where(beta2 > 0, beta2, 1.0)[..., None], 0.0)
    return norm_a, e1, e2, beta1, beta2


def exact_single(a: np.ndarray, b: np.ndarray, budget: np.ndarray, p_max: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Closed-form optimum of max |a^H w|^2 s.t. |b^H w|^2 <= budget, ||w||^2 <= p_max, batched over (...).

    a, b: (..., L) already projected into the null space; budget, p_max: (...) in W. A negative budget is
    infeasible and gives w = 0. Returns (w (..., L), objective |a^H w|^2 (...)).
    """
    budget = np.asarray(budget, dtype=float)
    p_max = np.broadcast_to(np.asarray(p_max, dtype=float), budget.shape)
    norm_a, e1, e2, beta1, beta2 = _span_basis(a, b)
    abs_b1 = np.abs(beta1)
    safe_budget = np.clip(budget, 0.0, None)
    mrt_ok = p_max * abs_b1**2 <= safe_budget
    radius = np.sqrt(abs_b1**2 + beta2**2)
    ratio = np.sqrt(safe_budget / np.where(p_max > 0, p_max, 1.0)) / np.where(radius > 0, radius, 1.0)
    phi = np.arccos(np.clip(ratio, 0.0, 1.0)) - np.arctan2(beta2, abs_b1)
    phi = np.where(mrt_ok, 0.0, np.clip(phi, 0.0, np.pi / 2))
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
    gain = |a_t^H(theta_us) w|^2. This is the fast path used by the environment and the trajectory oracle.
    """
    a = project(a_bs, a_target)
    b = project(a_bs, np.conj(h_uc))
    w, gain = exact_single(a, b, budget, p_max)
    return project(a_bs, w), gain  # re-projection removes the rounding left along a_t(theta_bu), (12c)


_OK_STATUS = np.array([STATUS_OK], dtype=object)
#: below this fraction of the unprojected norm, the Gram-matrix form of the single-UAV optimum loses digits to
#: cancellation and the explicit projection is used instead
_GRAM_SAFE = 1e-3
_SILENT_STATUS = np.array([STATUS_SILENT], dtype=object)


def _exact_one_explicit(csi: SlotCSI, budget: float) -> BeamformerResult:
    """The single-UAV closed form with explicit projections (the reference of :func:`_exact_one`).

    Same formulas as the batched version: P a and P H_uc^H via (9), basis e1, e2 of their span, then MRT if
    P_um |beta1|^2 <= I, else both (12b) and (12d) active with the split angle phi. ``budget`` = I >= 0.
    Inner products are taken against conjugated copies with ``ndarray.dot`` (the cheapest small-vector kernel).
    """
    a_bs = csi.a_bs[0]
    ca_bs = a_bs.conj()
    a_t = csi.a_target[0, 0]
    g = csi.h_uc[0, 0].conj()
    nb = ca_bs.dot(a_bs).real
    a = a_t - (ca_bs.dot(a_t) / nb) * a_bs
    ca = a.conj()
    norm_a = math.sqrt(ca.dot(a).real)
    if norm_a <= _TINY:
        return BeamformerResult(np.zeros((1, a.shape[0]), dtype=complex), _SILENT_STATUS.copy())
    p = float(csi.p_max[0])
    sqrt_p = math.sqrt(p) if p > 0 else 0.0
    b = g - (ca_bs.dot(g) / nb) * a_bs
    beta1 = complex(ca.dot(b)) / norm_a
    abs_b1 = abs(beta1)
    if p * abs_b1 * abs_b1 <= budget:
        w = (sqrt_p / norm_a) * a
    else:
        rest = b - (beta1 / norm_a) * a
        beta2 = math.sqrt(rest.conj().dot(rest).real)
        if beta2 <= _PARALLEL * math.sqrt(b.conj().dot(b).real):
            beta2 = 0.0
        radius = math.sqrt(abs_b1 * abs_b1 + beta2 * beta2)
        ratio = math.sqrt(budget / p) / radius if p > 0 and radius > 0 else 0.0
        phi = math.acos(min(max(ratio, 0.0), 1.0)) - math.atan2(beta2, abs_b1)
        phi = min(max(phi, 0.0), math.pi / 2)
        w = (sqrt_p * math.cos(phi) / norm_a) * a
        if beta2 > 0:
            phase = beta1.conjugate() / abs_b1 if abs_b1 > 0 else 1.0
            w = w + (-sqrt_p * math.sin(phi) * phase / beta2) * rest
    w = w - (ca_bs.dot(w) / nb) * a_bs  # re-projection: rounding along a_t(theta_bu) removed, (12c)
    return BeamformerResult(w[None, :], _OK_STATUS.copy())


def _exact_one(csi: SlotCSI, budget: float, buf: np.ndarray) -> BeamformerResult:
    """The single-UAV closed form of :func:`exact_single` from one Gram matrix (the environment's hot path).

    With m = [a_t(theta_bu); a_t(theta_us); H_uc^H] and G = m^* m^T, every inner product of the projected vectors
    a = P a_t(theta_us), b = P H_uc^H follows from G by scalar algebra (P of eq. (9) is never formed), and the beam
    w = c0 a_t(theta_bu) + c1 a_t(theta_us) + c2 H_uc^H is one combination of the rows. Where the projections
    cancel badly (a or b nearly along a_t(theta_bu), or b nearly along a) the explicit form takes over.
    ``buf`` is a (3, L) complex scratch array; ``budget`` = I >= 0.
    """
    m = buf
    m[0] = csi.a_bs[0]
    m[1] = csi.a_target[0, 0]
    np.conjugate(csi.h_uc[0, 0], out=m[2])
    (g0, g1, g2) = (m.conj() @ m.T).tolist()
    g00 = g0[0].real
    g01, g02 = g0[1], g0[2]
    na2 = g1[1].real - (g01.real * g01.real + g01.imag * g01.imag) / g00
    nb2 = g2[2].real - (g02.real * g02.real + g02.imag * g02.imag) / g00
    if na2 <= _GRAM_SAFE * g1[1].real or nb2 <= _GRAM_SAFE * g2[2].real:
        return _exact_one_explicit(csi, budget)
    na = math.sqrt(na2)
    beta1 = (g1[2] - g1[0] * g02 / g00) / na  # <e1, b>
    abs_b1 = abs(beta1)
    p = float(csi.p_max[0])
    sqrt_p = math.sqrt(p) if p > 0 else 0.0
    if p * abs_b1 * abs_b1 <= budget:
        ca, cb = sqrt_p / na, 0.0
    else:
        beta2_sq = nb2 - abs_b1 * abs_b1
        if beta2_sq <= _GRAM_SAFE * nb2:
            return _exact_one_explicit(csi, budget)
        beta2 = math.sqrt(beta2_sq)
        radius = math.sqrt(nb2)
        ratio = math.sqrt(budget / p) / radius if p > 0 else 0.0
        phi = math.acos(min(max(ratio, 0.0), 1.0)) - math.atan2(beta2, abs_b1)
        phi = min(max(phi, 0.0), math.pi / 2)
        phase = beta1.conjugate() / abs_b1 if abs_b1 > 0 else 1.0
        cb = -sqrt_p * math.sin(phi) * phase / beta2  # coefficient of the unit-free rest = b - beta1 e1
        ca = (sqrt_p * math.cos(phi) - cb * beta1) / na
    w = np.array([[-(ca * g01 + cb * g02) / g00, ca, cb]]) @ m  # (1, L)
    return BeamformerResult(w, _OK_STATUS.copy())


class ExactBeamformer:
    """Closed-form optimum of (12) for one target and one CU, any number of UAVs (Sec. III-A, DESIGN.md 4)."""

    name = "exact"

    def __init__(self, bisection_steps: int = 80) -> None:
        self.bisection_steps = bisection_steps
        self._buf = np.empty((3, 0), dtype=complex)  # scratch rows of the single-UAV Gram form

    def __call__(self, csi: SlotCSI, power: np.ndarray | None = None) -> BeamformerResult:
        """Return the optimal beams; raises :class:`BeamformerUnsupported` for T > 1 or C > 1."""
        shape = csi.h_uc.shape
        if csi.a_target.shape[1] != 1 or shape[1] != 1:
            raise BeamformerUnsupported(
                f"beamformer 'exact' solves one target and one CU (got T = {csi.n_targets}, C = {shape[1]}); "
                "use beamformer 'sdr' for several targets or CUs"
            )
        if shape[0] == 1:  # the environment's hot path: scalar budget, no temporary arrays
            budget = float(csi.signal_cu[0]) / csi.gamma - csi.noise_cu
            if budget < 0:
                return silent(csi, STATUS_INFEASIBLE)
            n = shape[2]
            if self._buf.shape[1] != n:
                self._buf = np.empty((3, n), dtype=complex)
            return _exact_one(csi, budget, self._buf)
        budget = float(csi.interference_budget()[0])
        if budget < 0:
            return silent(csi, STATUS_INFEASIBLE)
        a = project(csi.a_bs, csi.a_target[:, 0, :])
        b = project(csi.a_bs, np.conj(csi.h_uc[:, 0, :]))
        weight = np.abs(csi.alpha_us[:, 0]) ** 2
        w = project(csi.a_bs, self._coupled(a, b, weight, budget, np.asarray(csi.p_max, dtype=float)))
        status = np.where(np.linalg.norm(a, axis=-1) > _TINY, STATUS_OK, STATUS_SILENT).astype(object)
        return BeamformerResult(w, status)

    def _coupled(
        self, a: np.ndarray, b: np.ndarray, weight: np.ndarray, budget: float, p_max: np.ndarray
    ) -> np.ndarray:
        """K UAVs, one shared interference budget: bisection on the multiplier, then per-UAV closed form."""
        norm_a, e1, e2, beta1, beta2 = _span_basis(a, b)
        mrt_interference = p_max * np.abs(beta1) ** 2
        if mrt_interference.sum() <= budget:
            return np.sqrt(p_max)[:, None] * e1 * (norm_a > _TINY)[:, None]
        gain = weight * norm_a**2  # c ||a||^2

        # Lagrangian per UAV: max v^H Q v, Q = c a a^H - lam b b^H in the {e1, e2} basis.
        def spent(lam: float) -> np.ndarray:
            q = np.zeros((len(gain), 2, 2), dtype=complex)
            q[:, 0, 0] = gain - lam * np.abs(beta1) ** 2
            q[:, 0, 1] = -lam * beta1 * beta2
            q[:, 1, 0] = np.conj(q[:, 0, 1])
            q[:, 1, 1] = -lam * beta2**2
            _, vecs = np.linalg.eigh(q)
            v = vecs[:, :, 1]
            return p_max * np.abs(np.conj(beta1) * v[:, 0] + beta2 * v[:, 1]) ** 2

        scale = float(np.max(gain / np.maximum(beta1.real**2 + beta1.imag**2 + beta2**2, _TINY)))
        lo, hi = np.log(scale * 1e-12 + _TINY), np.log(scale * 1e12 + _TINY)
        for _ in range(self.bisection_steps):
            mid = 0.5 * (lo + hi)
            if spent(np.exp(mid)).sum() > budget:
                lo = mid
            else:
                hi = mid
        # spent() jumps where a UAV's Lagrangian maximiser is not unique (b parallel to a, e.g. L = 2: its problem
        # is linear in its power): the UAVs that jump between lo and hi take the budget left at hi, pro rata.
        share_hi, share_lo = spent(np.exp(hi)), spent(np.exp(lo))
        jump = np.clip(share_lo - share_hi, 0.0, None)
        left = max(budget - float(share_hi.sum()), 0.0)
        if jump.sum() > 0:
            share = share_hi + left * jump / jump.sum()
        else:
            share = share_hi + left / len(share_hi)
        w, _ = exact_single(a, b, share, p_max)
        return w
