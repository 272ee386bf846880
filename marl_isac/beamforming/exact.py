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
from marl_isac.beamforming.nullspace import CANCELLED, project, projector_terms
from marl_isac.physics.linalg import sq_norm, vsum

_TINY = 1e-12
#: (||b|| / beta2)^2 P |beta1|^2 / I above which :meth:`_Span.refine` runs: one Gram-Schmidt pass's skew would
#: move the interference by more than ~2 eps sqrt(1e12) ~ 4e-10 of I (the feasibility tolerance is 1e-9)
_SKEW_SHOWS = 1e12
_PARALLEL = 1e-10  # relative size of b's part orthogonal to a below which b is taken parallel to a
#: the status codes as int8 scalars (np.where then builds int8 statuses directly)
_OK, _SILENT, _INFEASIBLE = (np.array(x, dtype=np.int8) for x in (STATUS_OK, STATUS_SILENT, STATUS_INFEASIBLE))
#: the floor of a norm that divides (a = 0 gives a_b = 0, a coefficient 0)
_FLOOR = 1e-300


class _Span:
    """a, b in the basis e1 = a/||a||, e2 = rest/beta2 of span{a, b}, batched (...): b = beta1 e1 + beta2 e2.

    a, rest (..., L): a and the part of b orthogonal to it (rest = 0 where b is parallel to a); norm_a, beta2
    (...) real (beta2 >= 0); a_b (...) complex a^H b = ||a|| beta1; b1_sq (...) |beta1|^2. b parallel to a (always
    for L = 2) within :data:`_PARALLEL` of ||b|| gets beta2 = 0: the remainder is rounding noise, not a direction
    of the null space. ``rest`` and ``beta2`` are computed on first use (MRT needs neither). ``aimed`` (...) bool:
    ||a|| > 1e-12, a has a usable direction (else the UAV stays silent).

    Built from a, b (..., L) and, where the caller has them, ||a||^2 and ||b||^2 (...) (``sq_norm``'s numbers) and
    the null space they were projected onto (``null`` = (a_bs (..., L), :func:`projector_terms` of it)).
    """

    __slots__ = ("_b", "_nb_sq", "_null", "_rest", "_safe_na_sq", "a", "a_b", "aimed", "b1_sq", "beta2_", "norm_a")

    def __init__(self, a: np.ndarray, b: np.ndarray, na_sq: np.ndarray | None = None,
                 nb_sq: np.ndarray | None = None, null: tuple[np.ndarray, tuple[np.ndarray, np.ndarray]] | None = None
                 ) -> None:
        na_sq = sq_norm(a) if na_sq is None else na_sq
        self.a, self._b, self._nb_sq, self._null = a, b, nb_sq, null
        self.a_b = a_b = vsum(np.conj(a) * b)
        self._safe_na_sq = safe_na_sq = np.maximum(na_sq, _FLOOR)  # a = 0 gives a_b = 0, coefficient 0
        self.norm_a = norm_a = np.sqrt(na_sq)
        self.aimed = norm_a > _TINY
        self.b1_sq = (a_b.real**2 + a_b.imag**2) / safe_na_sq
        self._rest: np.ndarray | None = None

    def _orthogonal(self) -> None:
        a, b = self.a, self._b
        rest = b - (self.a_b / self._safe_na_sq)[..., None] * a
        rest_sq = sq_norm(rest)
        nb_sq = self._nb_sq = sq_norm(b) if self._nb_sq is None else self._nb_sq
        if self._null is not None:
            # a = P a_t carries ~eps ||a_t|| along a_t(theta_bu) (one projection's rounding) and rest gets it times
            # |a^H b| / ||a||^2: where ||a|| << ||a_t|| (the target seen close to the BS direction) and b is nearly
            # parallel to a (always for L = 2), that is above _PARALLEL ||b|| and would pass for a direction of the
            # null space (L = 2 has none): projected out in those slots
            cancelled = rest_sq < CANCELLED * nb_sq
            if np.any(cancelled):
                a_bs, (conj_bs, bs_sq) = self._null
                shape = rest.shape
                pick = np.broadcast_to(cancelled, shape[:-1])
                rest[pick] = project(np.broadcast_to(a_bs, shape)[pick], rest[pick],
                                     (np.broadcast_to(conj_bs, shape)[pick],
                                      np.broadcast_to(bs_sq, (*shape[:-1], 1))[pick]))
                rest_sq = sq_norm(rest)
        keep = rest_sq > _PARALLEL**2 * nb_sq
        self._rest = rest * keep[..., None]
        self.beta2_ = np.sqrt(rest_sq * keep)

    def refine(self, slots: np.ndarray) -> None:
        """Gram-Schmidt rest against a a second time in the slots ``slots`` (bool (...)): one pass leaves it off
        orthogonal to a by ~eps ||b|| / beta2, which a beam's part along e2 turns into interference, an error of
        ~eps (||b|| / beta2) sqrt(P |beta1|^2 / I) of sqrt(I) under a tight budget I. Only those slots (each
        slot's beam does not depend on the batch it is solved in, and the others cost nothing). ``slots`` may have
        more axes or longer ones than a and b (budgets per fading sample for channels shared by the samples, as in
        the oracles' cost grids): rest is then first expanded to their common shape, so each slot is refined alone."""
        rest = self.rest
        full = np.broadcast_shapes(rest.shape[:-1], np.shape(slots))
        if full != rest.shape[:-1]:
            rest = self._rest = np.array(np.broadcast_to(rest, (*full, rest.shape[-1])))
        shape = rest.shape
        at = np.nonzero(np.broadcast_to(slots, shape[:-1]))  # index arrays, found once
        a = np.broadcast_to(self.a, shape)[at]
        part = rest[at]
        part -= (vsum(np.conj(a) * part) / np.broadcast_to(self._safe_na_sq, shape[:-1])[at])[:, None] * a
        rest[at] = part
        if self.beta2_.shape != shape[:-1] or not self.beta2_.flags.writeable:
            self.beta2_ = np.array(np.broadcast_to(self.beta2_, shape[:-1]))
        self.beta2_[at] = np.sqrt(sq_norm(part))

    @property
    def rest(self) -> np.ndarray:
        """The part of b orthogonal to a, (..., L)."""
        if self._rest is None:
            self._orthogonal()
        return self._rest

    @property
    def beta2(self) -> np.ndarray:
        """||rest||, (...)."""
        if self._rest is None:
            self._orthogonal()
        return self.beta2_


def _span_basis(a: np.ndarray, b: np.ndarray, na_sq: np.ndarray | None = None, nb_sq: np.ndarray | None = None,
                null: tuple[np.ndarray, tuple[np.ndarray, np.ndarray]] | None = None) -> _Span:
    """The :class:`_Span` of a, b (..., L) (``na_sq``, ``nb_sq``: their squared norms where the caller has them;
    ``null``: the null space they lie in)."""
    return _Span(a, b, na_sq, nb_sq, null)


def _closed_form(sp: _Span, budget: np.ndarray, p_max: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The optimum of (12) for one UAV and budget (...) in the basis of ``sp``: (w (..., L), x (...)) with
    w = x e1 + y e2, x = sqrt(P) cos phi the part along a and y = -sqrt(P) sin phi conj(beta1)/|beta1| (0 where the
    slot is unusable: budget < 0 or a = 0)."""
    safe_budget = np.maximum(budget, 0.0)
    mrt_leak = p_max * sp.b1_sq
    mrt_ok = mrt_leak <= safe_budget
    scale = np.sqrt(p_max) * ((budget >= 0.0) & sp.aimed)
    if np.all(mrt_ok):  # MRT in the null space meets the SINR in every slot (phi = 0): w = sqrt(P) a / ||a||
        return (scale / np.maximum(sp.norm_a, _FLOOR))[..., None] * sp.a, scale
    beta2 = sp.beta2
    # the slots of transmitting UAVs where rest's skew toward a would show in the interference (tight ones: where MRT
    # fits, only beta2 < 1e-6 ||b|| passes, and beta2 = 0 refines a zero rest)
    skewed = (scale > 0.0) & (mrt_leak * sp._nb_sq > _SKEW_SHOWS * safe_budget * (beta2 * beta2))
    if np.any(skewed):
        sp.refine(skewed)
    radius = np.sqrt(sp.b1_sq + sp.beta2 * sp.beta2)
    ratio = np.sqrt(safe_budget / np.maximum(p_max, 1e-300)) / np.maximum(radius, 1e-300)
    # phi <= pi/2 always (arccos of ratio >= 0 minus an angle in [0, pi/2]); phi < 0 only where MRT fits
    phi = np.maximum(np.arccos(np.minimum(ratio, 1.0)) - np.arctan2(sp.beta2, np.sqrt(sp.b1_sq)), 0.0) * ~mrt_ok
    x = scale * np.cos(phi)
    # y e2 = -scale sin(phi) (conj(a_b) / |a_b|) (rest / beta2), as a unit phase times the unit vector e2: each
    # factor is bounded (no quotient of two small numbers). e2 = 0 where b is parallel to a (beta2 = 0: always for
    # L = 2, where phi > 0 leaves power unused); the phase is 0 where a_b = 0 (then MRT fits and sin phi = 0)
    phase = np.conj(sp.a_b) / np.maximum(np.abs(sp.a_b), _FLOOR)  # |phase| <= 1 even for a tiny a_b
    beta2 = sp.beta2
    has_rest = beta2 > 0.0  # then beta2 > 1e-10 ||b||
    inv_beta2 = np.where(has_rest, 1.0 / np.where(has_rest, beta2, 1.0), 0.0)
    coef_rest = (-scale * np.sin(phi) * inv_beta2) * phase
    w = (x / np.maximum(sp.norm_a, 1e-300))[..., None] * sp.a + coef_rest[..., None] * sp.rest
    return w, x


def exact_single(
    a: np.ndarray, b: np.ndarray, budget: np.ndarray, p_max: np.ndarray,
    null: tuple[np.ndarray, tuple[np.ndarray, np.ndarray]] | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Closed-form optimum of max |a^H w|^2 s.t. |b^H w|^2 <= budget, ||w||^2 <= p_max, batched over (...).

    a, b: (..., L) already projected into the null space (``null``: (a_bs, :func:`projector_terms` of it), the
    direction they were projected off, where known); budget, p_max: (...) in W. A negative budget is infeasible and
    gives w = 0. Returns (w (..., L), objective |a^H w|^2 (...)).
    """
    sp = _span_basis(a, b, null=null)
    w, x = _closed_form(sp, np.asarray(budget, dtype=float), np.asarray(p_max, dtype=float))
    return w, sp.norm_a**2 * x**2


def exact_beams(
    a_target: np.ndarray, a_bs: np.ndarray, h_uc: np.ndarray, budget: np.ndarray, p_max: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Batched single-UAV, single-CU optimum of (12) from raw steering vectors and channels.

    a_target, a_bs, h_uc: (..., L) (h_uc a row, received = h_uc @ w); budget, p_max: (...). Returns (w, gain) with
    gain = |a_t^H(theta_us) w|^2.
    """
    null = projector_terms(a_bs)
    a = project(a_bs, a_target, null)
    b = project(a_bs, np.conj(h_uc), null)
    w, gain = exact_single(a, b, budget, p_max, (a_bs, null))
    return project(a_bs, w, null), gain  # re-projection removes the rounding left along a_t(theta_bu), (12c)


class ExactBeamformer(BeamformerBase):
    """Closed-form optimum of (12) for one target and one CU, any number of UAVs (Sec. III-A), batched.

    Accepts a :class:`SlotCSI` with any leading batch axes ``...``; one UAV uses the closed form of
    :func:`exact_single` directly, K UAVs sharing the CU split its interference budget (:func:`coupled_split`:
    the multiplier of (12b) found for every slot of the batch at once), then apply the same closed form per UAV.
    """

    name = "exact"
    max_targets = 1
    max_cus = 1

    def __init__(self, bisection_steps: int = 80) -> None:
        #: at most this many root-finder iterations (Newton or bisection steps) for the K-UAV multiplier
        self.bisection_steps = bisection_steps

    def __call__(self, csi: SlotCSI, power: np.ndarray | None = None) -> BeamformerResult:
        """Return the optimal beams (..., K, L); raises :class:`BeamformerUnsupported` for T > 1 or C > 1."""
        if csi.n_targets != 1 or csi.n_cus != 1:
            raise BeamformerUnsupported(
                f"beamformer 'exact' solves one target and one CU (got T = {csi.n_targets}, C = {csi.n_cus}); "
                "use beamformer 'sdr' for several targets or CUs"
            )
        budget = csi.interference_budget()[..., 0]  # (...,)
        # a = P a_t(theta_us) and b = P H_uc^H in one projection, (..., K, 2, L), and their squared norms (..., K, 2)
        null = projector_terms(csi.a_bs)
        both = project(csi.a_bs, np.concatenate([csi.a_target, np.conj(csi.h_uc)], axis=-2), null)
        norms = sq_norm(both)
        sp = _span_basis(both[..., 0, :], both[..., 1, :], norms[..., 0], norms[..., 1], (csi.a_bs, null))
        p_max = np.asarray(csi.p_max, dtype=float)
        infeasible = budget < 0.0
        if csi.n_uavs == 1:
            share = budget[..., None]
        else:
            weight = np.abs(csi.alpha_us[..., 0]) ** 2
            share = _split(sp, weight, budget, p_max, self.bisection_steps)
            share = np.where(infeasible[..., None], -1.0, share)  # an infeasible slot: every UAV silent
        w, _ = _closed_form(sp, share, p_max)
        # re-projection removes the rounding left along a_t(theta_bu), (12c): w ~ a / ||a|| amplifies it where the
        # target direction nearly coincides with the BS direction (||P a_t|| << ||a_t||)
        w = project(csi.a_bs, w, null)
        status = np.where(sp.aimed, _OK, _SILENT)
        if np.any(infeasible):
            status = np.where(infeasible[..., None], _INFEASIBLE, status)
        return BeamformerResult(w, status)


def coupled_split(
    a: np.ndarray, b: np.ndarray, weight: np.ndarray, budget: np.ndarray, p_max: np.ndarray, steps: int = 80
) -> np.ndarray:
    """Each UAV's share of one CU's interference budget at the optimum of (12) for K UAVs, batched over (...).

    a, b: (..., K, L) projected target directions and CU rows; weight: (..., K) alpha_us^2; budget: (...) I of
    (12b) in W; p_max: (K,). Where MRT of every UAV fits the budget each UAV keeps its MRT interference; in the other
    slots the multiplier lam of (12b) is found (:func:`_solve_multiplier`, at most ``steps`` iterations) where the
    UAVs' Lagrangian maximisers of c_k |a_k^H w|^2 - lam |b_k^H w|^2 spend the budget. Returns (..., K) budgets in W
    (>= 0; 0 where the budget is <= 0).
    """
    return _split(_span_basis(a, b), weight, budget, np.asarray(p_max, dtype=float), steps)


def _split(sp: _Span, weight: np.ndarray, budget: np.ndarray, p_max: np.ndarray, steps: int) -> np.ndarray:
    """:func:`coupled_split` from the :class:`_Span` of a, b."""
    batch = np.broadcast_shapes(sp.norm_a.shape, np.shape(weight), (*np.shape(budget), 1))  # (..., K)
    abs_b1_sq = np.broadcast_to(sp.b1_sq, batch)
    mrt_interference = p_max * abs_b1_sq  # (..., K)
    budget = np.broadcast_to(budget, batch[:-1])
    # MRT of every UAV does not fit (slots with I <= 0 get 0: nothing may reach the CU, or the slot is infeasible)
    tight = (mrt_interference.sum(axis=-1) > budget) & (budget > 0)
    share = mrt_interference * (budget > 0)[..., None]
    if tight.any():
        share[tight] = _solve_multiplier(np.broadcast_to(weight * sp.norm_a**2, batch)[tight], abs_b1_sq[tight],
                                         np.broadcast_to(sp.beta2, batch)[tight], budget[tight], p_max, steps)
    return share


class _SpendModel:
    """The interference s_k(lam) = p_k |b_k^H v_k|^2 of each UAV's Lagrangian maximiser v_k (unit) of
    c_k |a_k^H v|^2 - lam |b_k^H v|^2, in closed form, for N slots of K UAVs (arrays (N, K)).

    In the basis {e1, e2} of span{a, b} (b = beta1 e1 + beta2 e2) the Lagrangian is the real symmetric 2 x 2 matrix
    g e1 e1^T - lam b b^T (phases drop out), g = c ||a||^2. With r^2 = |beta1|^2 + beta2^2, cos 2 psi = c2 =
    (|beta1|^2 - beta2^2) / r^2 and the dimensionless multiplier rho = lam r^2 / g, its top eigenvector gives
    s = (p r^2 / 2) (1 + (c2 - rho) / D), D = sqrt((rho - c2)^2 + 1 - c2^2), and ds/drho = -(p r^2 / 2)
    (1 - c2^2) / D^3 < 0 (written so that neither cancels). For b parallel to a (beta2 = 0: always for L = 2) s is a
    step from p |beta1|^2 to 0 at rho = 1. UAVs that cannot spend (g = 0 or beta1 = 0) spend 0 for every lam > 0.
    """

    def __init__(self, gain: np.ndarray, b1_sq: np.ndarray, beta2: np.ndarray, p_max: np.ndarray) -> None:
        r_sq = b1_sq + beta2**2
        active = (gain > 0) & (b1_sq > 0)
        self.rate = np.where(active, r_sq, 1.0) / np.where(active, gain, 1.0)  # rho / lam
        self.half = np.where(active, 0.5 * p_max * r_sq, 0.0)
        safe_r_sq = np.where(active, r_sq, 1.0)
        self.one_minus_c = 2.0 * beta2**2 / safe_r_sq  # 1 - c2
        self.sin_sq = 4.0 * b1_sq * beta2**2 / (safe_r_sq * safe_r_sq)  # 1 - c2^2 = sin^2 2 psi
        self.b1_ratio = np.where(active, b1_sq / safe_r_sq, 0.5)  # cos^2 psi = |beta1|^2 / r^2 (0.5: unused)
        #: UAVs whose spend is a step (b parallel to a): its jump lies at log lam = log(1 / rate)
        self.step = active & (beta2 == 0)
        self.mrt = np.where(active, p_max * b1_sq, 0.0)  # s_k(0+)

    def spend(self, t: np.ndarray, rows: np.ndarray | slice = slice(None)) -> tuple[np.ndarray, np.ndarray]:
        """(s (n, K), ds / d log lam (n, K)) at log multipliers t (n,) of the slots ``rows``."""
        rho = np.exp(t)[:, None] * self.rate[rows]
        sin_sq = self.sin_sq[rows]
        above = (1.0 - rho) - self.one_minus_c[rows]  # c2 - rho
        gap = np.abs(above)
        d = np.sqrt(gap * gap + sin_sq)
        safe_d = np.where(d > 0, d, 1.0)  # d = 0 only on a step's jump: taken as its midpoint
        close = d + gap
        tilt = np.where(above >= 0, close, sin_sq / np.where(close > 0, close, 1.0))  # d + c2 - rho, no cancelling
        half = self.half[rows]
        s = half * tilt / safe_d
        ds = -rho * half * sin_sq / (safe_d * safe_d * safe_d)
        return s, ds

    def bounds(self, fraction: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """log lam of the closed-form single-UAV bounds (n,), (n,): lam_k solves s_k(lam_k) = fraction mrt_k, so
        with sum_k mrt_k fraction = I the root lies in [min_k lam_k, max_k lam_k] (S(lam) >= I below every lam_k,
        <= I above every one). fraction (n,) in (0, 1)."""
        f = fraction[:, None]
        q = 2.0 * f * self.b1_ratio - 1.0  # cos 2 alpha, alpha the UAV's beam tilt off b
        one_minus_c = self.one_minus_c
        # sin^2 2 psi / ((1 - q)(1 + q)) with sin^2 2 psi = 4 cos^2 psi sin^2 psi, 1 + q = 2 f cos^2 psi and
        # 1 - q = 2 (1 - f + f sin^2 psi): cos^2 psi cancels, so neither a tiny f cos^2 psi nor f -> 1 divides by 0
        sin_sq_psi = 0.5 * one_minus_c
        rho = (1.0 - one_minus_c) - q * np.sqrt(sin_sq_psi / (f * ((1.0 - f) + f * sin_sq_psi)))  # c2 - q tan-ratio
        rho = np.where(self.step, 1.0, rho)
        usable = self.half > 0
        log_lam = np.log(np.maximum(rho, 1e-300) / self.rate)
        lo = np.min(np.where(usable, log_lam, np.inf), axis=-1)
        hi = np.max(np.where(usable, log_lam, -np.inf), axis=-1)
        return lo, hi


#: the bracket on t = log lam counts as closed at this width times max(1, |t|) (a few ulps of t) ...
_ROOT_TOL = 4e-15
#: ... or where G = log(S / I) changes by at most this across it (S then varies by ~1e-14 of itself inside it,
#: near the rounding of S; so does every UAV's share, since each s_k decreases with lam)
_SPEND_TOL = 2e-14
#: paddings tried (in log lam, times max(1, |t|)) around the closed-form bracket until the spend confirms it
_PADS = (1e-9, 1e-6, 1e-3, 1.0, 30.0)


def _solve_multiplier(gain: np.ndarray, b1_sq: np.ndarray, beta2: np.ndarray, budget: np.ndarray,
                      p_max: np.ndarray, steps: int) -> np.ndarray:
    """The budget shares (N, K) of the N tight slots (sum_k mrt_k > I): the multiplier lam of (12b) by a
    safeguarded Newton iteration on G(t) = log(S(e^t) / I), S = sum_k s_k (:class:`_SpendModel`), vectorised over
    the slots.

    The bracket [lo, hi] (G(lo) > 0 >= G(hi), as evaluated) starts from the closed-form single-UAV bounds
    (:meth:`_SpendModel.bounds`). The first point is the Newton point of hi, then each step is the Newton point of
    the last one, at least a tolerance away from it (so that a converged iterate closes the bracket from the other
    side); where that leaves the bracket or the steps do not halve every two iterations, the step is the jump of a
    step UAV inside the bracket (just beside it) or else the bracket's midpoint. A slot stops when its bracket is
    closed (:data:`_ROOT_TOL`, :data:`_SPEND_TOL`), after at most ``steps`` iterations. The spend jumps where a
    UAV's maximiser is not unique (b parallel to a, e.g. L = 2: its problem is linear in its power): the UAVs that
    jump between lo and hi take the budget left at hi, pro rata. Budget 0 gives every UAV 0.
    """
    n, k = gain.shape
    model = _SpendModel(gain, b1_sq, beta2, p_max)
    reach = model.mrt.sum(axis=-1)  # what the UAVs that can spend reach at lam -> 0
    live = (budget > 0) & (reach > budget)
    if not live.all():
        # I = 0: nothing may reach the CU (the maximisers at lam -> inf); or only UAVs that cannot spend broke the
        # budget: the others keep MRT (lam -> 0)
        out = np.where((budget > 0)[:, None], model.mrt, 0.0)
        if live.any():
            out[live] = _solve_multiplier(gain[live], b1_sq[live], beta2[live], budget[live], p_max, steps)
        return out

    def evaluate(t: np.ndarray, rows: np.ndarray | slice) -> tuple[np.ndarray, np.ndarray]:
        s, ds = model.spend(t, rows)
        total = s.sum(axis=-1)
        with np.errstate(divide="ignore", invalid="ignore"):
            return np.log(total / budget[rows]), ds.sum(axis=-1) / total  # G, dG/dt

    base_lo, base_hi = model.bounds(budget / reach)
    lo, hi = base_lo.copy(), base_hi.copy()
    g_lo, g_hi, slope = np.empty(n), np.empty(n), np.empty(n)
    need_lo, need_hi = np.ones(n, dtype=bool), np.ones(n, dtype=bool)
    for pad in _PADS:  # confirm the bracket by evaluating it (widen where rounding put a bound on the wrong side)
        for need, base, sign, g in ((need_lo, base_lo, -1.0, g_lo), (need_hi, base_hi, 1.0, g_hi)):
            rows = np.flatnonzero(need)
            if rows.size:
                t = base[rows] + sign * pad * np.maximum(1.0, np.abs(base[rows]))
                g[rows], d = evaluate(t, rows)
                if sign > 0:
                    slope[rows] = d
                (lo if sign < 0 else hi)[rows] = t
                need[rows[g[rows] > 0 if sign < 0 else g[rows] <= 0]] = False
        if not (need_lo.any() or need_hi.any()):
            break
    rows = np.arange(n)
    t_cur, g_cur = hi.copy(), g_hi.copy()
    step_old = step_older = np.full(n, np.inf)  # the last two step lengths
    jumps = np.where(model.step, -np.log(model.rate), np.nan) if model.step.any() else None
    for _ in range(steps):
        lo_r, hi_r = lo[rows], hi[rows]
        tol = _ROOT_TOL * np.maximum(1.0, np.abs(lo_r))
        going = (hi_r - lo_r > 3.0 * tol) & (g_lo[rows] - g_hi[rows] > _SPEND_TOL)
        if not going.all():
            rows, lo_r, hi_r, tol = rows[going], lo_r[going], hi_r[going], tol[going]
            t_cur, g_cur, slope = t_cur[going], g_cur[going], slope[going]
            step_old, step_older = step_old[going], step_older[going]
            if not rows.size:
                break
        with np.errstate(divide="ignore", invalid="ignore"):
            step = -g_cur / slope
            least = np.maximum(tol, 0.5 * _SPEND_TOL / np.abs(slope))
        # at least a tolerance toward the root: a converged iterate then closes the bracket from the other side
        step = np.where(np.abs(step) >= least, step, np.where(g_cur > 0, least, -least))
        t_new = t_cur + step
        # bisect where Newton leaves the bracket (or is NaN) or does not shrink its steps fast enough
        bisect = ~((t_new > lo_r) & (t_new < hi_r) & (np.abs(step) <= 0.5 * step_older))
        if bisect.any():
            mid = 0.5 * (lo_r + hi_r)
            if jumps is not None:  # a step UAV's jump inside the bracket: try just beside it
                cand = np.concatenate([jumps[rows] - tol[:, None], jumps[rows] + tol[:, None]], axis=-1)
                dist = np.where((cand > lo_r[:, None]) & (cand < hi_r[:, None]), np.abs(cand - mid[:, None]), np.inf)
                pick = np.argmin(dist, axis=-1)[:, None]
                mid = np.where(np.isfinite(np.take_along_axis(dist, pick, axis=-1)[:, 0]),
                               np.take_along_axis(cand, pick, axis=-1)[:, 0], mid)
            t_new = np.where(bisect, mid, t_new)
        step_older, step_old = step_old, np.abs(t_new - t_cur)
        g_cur, slope = evaluate(t_new, rows)
        t_cur = t_new
        over = g_cur > 0
        lo[rows] = np.where(over, t_cur, lo_r)
        g_lo[rows] = np.where(over, g_cur, g_lo[rows])
        hi[rows] = np.where(over, hi_r, t_cur)
        g_hi[rows] = np.where(over, g_hi[rows], g_cur)
    share_hi, _ = model.spend(hi)
    share_lo, _ = model.spend(lo)
    jump = np.maximum(share_lo - share_hi, 0.0)
    left = np.maximum(budget - share_hi.sum(axis=-1), 0.0)[:, None]
    jump_sum = jump.sum(axis=-1, keepdims=True)
    pro_rata = np.where(jump_sum > 0, jump / np.where(jump_sum > 0, jump_sum, 1.0), 1.0 / k)
    return share_hi + left * pro_rata
