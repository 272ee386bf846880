"""Algorithm 1: the semidefinite relaxation (14) of problem (13), generalised to K UAVs, T targets and C CUs.

Per UAV k the beam is w_k = P_k w_1,k with P_k the null-space projector (9), so (12c) holds by construction. Lifting
W_k = w_1,k w_1,k^H with (Sec. III-A, below (13))

    A_kt = P_k a_t(theta_us,kt) a_t^H(theta_us,kt) P_k,   B_kc = P_k H_uc,kc^H H_uc,kc P_k,   C_k = P_k^H P_k = P_k,

the relaxed problem (14) solved here is the convex SDP

    max  sum_k sum_t |alpha_us[k,t]|^2 Tr(A_kt W_k)
    s.t. gamma (sigma_c^2 + sum_k Tr(B_kc W_k)) <= |H_bc w_b|^2   for every CU c   (14b), coupled over the UAVs,
         Tr(C_k W_k) <= P_um,k,  W_k >= 0                                         (14c), (14d).

(14b) is written as sum_k Tr(B_kc W_k) <= I_c with I_c = :meth:`SlotCSI.interference_budget`. For T = 1 the
objective is zeta of eq. (6) (the CRB decreases in zeta); for T > 1 the sum of the per-target zetas is only a linear
surrogate of the per-target CRBs (:func:`marl_isac.beamforming.base.objective`), and :class:`SDRBeamformer` minimises
the CRBs themselves by a sequential convex approximation whose steps are this SDP with other objective matrices.

Numerics (docs/design.md, numerics): the data are preconditioned before the solve, since raw magnitudes (|h| ~ 1e-3,
sigma^2 ~ 1e-7) make interior-point solvers return wrong optima, and so do tiny budgets: a CU row divided by the
MRT-scale interference s_c has a right-hand side I_c / s_c ~ 1e-9 in a physical slot with a tight SINR, below the
solver's accuracy, and the "optimal" W then leaks far more than I_c. Per UAV, with Q_k an orthonormal basis of
range(P_k) (dimension L - 1), W_k = T_k Z_k T_k^H where T_k = Q_k M_k^-1/2 and
M_k = I / P_um,k + sum_c Q_k^H B_kc Q_k / s_c, s_c = max(I_c, 1e-12 x MRT-scale interference): a congruence (the
rank of W_k is that of Z_k) after which the power matrix and the CU matrices of each UAV add up to the identity and
every right-hand side is 1 (I_c / s_c <= 1), whatever the magnitudes. The objective is divided by its largest
coefficient. The cvxpy problem is built once per shape with Parameters (DPP) and only re-solved in later slots.

Rank-one recovery avoids the two traps of Algorithm 1 as printed: (i) the direction a_t(theta_bu) is invisible to
A, B and C, so W_k may come out rank two; here W_k lives in range(P_k) by construction, and the decomposition is of
P_k W_k P_k, not of W_k. (ii) Gaussian-randomised candidates are scaled to the feasible boundary (the largest common
factor meeting every power and SINR constraint) before they are compared; the principal-eigenvector candidate is
always among them.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import cvxpy as cp
import numpy as np

from marl_isac.beamforming.base import (
    CRB_OBJECTIVES,
    NO_SENSING,
    STATUS_FALLBACK,
    STATUS_INFEASIBLE,
    STATUS_OK,
    STATUS_SILENT,
    BeamformerBase,
    BeamformerResult,
    SlotCSI,
    aggregate,
    crb_objective,
    per_slot,
    silent,
)
from marl_isac.beamforming.crb_fast import CRBFastBeamformer, refine_beams
from marl_isac.beamforming.exact import ExactBeamformer
from marl_isac.beamforming.mrt import MRTBeamformer
from marl_isac.beamforming.nullspace import nullspace_projector, project
from marl_isac.beamforming.reduced import reduce_slots
from marl_isac.physics.crb import crb_and_gradient_reduced, crb_reduced

_RANK_ONE_TOL = 1e-6  # lambda_2 < tol * lambda_1: P W P is numerically rank one
_SLACK = 1e-11  # polished beam: interference <= I_c + _SLACK (I_c + sigma^2), i.e. SINR >= gamma (1 - _SLACK)
_TINY = 1e-12
_BUDGET_FLOOR = 1e-12  # preconditioner: I_c counted as at least this fraction of its MRT-scale interference
_N_REFINE_STARTS = 4  # recovered candidates the local refinement of the CRB objective starts from


@dataclass
class _Compiled:
    """One cvxpy problem of shape (K, C, L - 1) with its parameters and variables (preconditioned, see the module)."""

    problem: cp.Problem
    w: list[cp.Variable]  # K Hermitian PSD (L-1, L-1): Z_k, W_k = T_k Z_k T_k^H
    a: list[cp.Parameter]  # K Hermitian (L-1, L-1): sum_t alpha_us[k,t]^2 T_k^H A_kt T_k, normalised
    b: list[list[cp.Parameter]]  # C x K Hermitian (L-1, L-1): T_k^H B_kc T_k / s_c
    c: list[cp.Parameter]  # K Hermitian (L-1, L-1): T_k^H T_k / P_um,k
    budget: cp.Parameter  # (C,) I_c / s_c, >= 0
    power_cons: list[cp.Constraint]  # K: (14c)
    sinr_cons: list[cp.Constraint]  # C: (14b)


def _build(n_uavs: int, n_cus: int, n_ant: int) -> _Compiled:
    """The DPP form of (14) for one shape: every data matrix is a Hermitian Parameter entering Tr(M @ W) linearly."""
    w = [cp.Variable((n_ant, n_ant), hermitian=True, name=f"W{k}") for k in range(n_uavs)]
    a = [cp.Parameter((n_ant, n_ant), hermitian=True, name=f"A{k}") for k in range(n_uavs)]
    c = [cp.Parameter((n_ant, n_ant), hermitian=True, name=f"C{k}") for k in range(n_uavs)]
    b = [[cp.Parameter((n_ant, n_ant), hermitian=True, name=f"B{k}_{j}") for k in range(n_uavs)] for j in range(n_cus)]
    budget = cp.Parameter(n_cus, nonneg=True, name="budget")
    objective = cp.Maximize(sum(cp.real(cp.trace(a[k] @ w[k])) for k in range(n_uavs)))
    power_cons = [cp.real(cp.trace(c[k] @ w[k])) <= 1.0 for k in range(n_uavs)]  # (14c) / P_um,k
    sinr_cons = [
        sum(cp.real(cp.trace(b[j][k] @ w[k])) for k in range(n_uavs)) <= budget[j] for j in range(n_cus)
    ]  # (14b), coupled over the UAVs
    problem = cp.Problem(objective, [wk >> 0 for wk in w] + power_cons + sinr_cons)
    if not problem.is_dpp():  # pragma: no cover - a programming error, not a data condition
        raise RuntimeError("the SDR problem (14) is not DPP; re-solves would recompile")
    return _Compiled(problem, w, a, b, c, budget, power_cons, sinr_cons)


def scale_to_boundary(csi: SlotCSI, w: np.ndarray, budget: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Largest common factor s >= 0 per candidate such that s w meets (12b) and (12d) for all UAVs jointly.

    w (..., K, L) candidate beams (already in the null spaces). Returns (s^2 (...), objective of s w (...)), the
    objective being sum_k sum_t alpha_us[k,t]^2 |a^H w_k|^2 (trap ii of Algorithm 1: compare candidates only
    after each is pushed to the boundary of the feasible set).
    """
    if budget is None:
        budget = csi.interference_budget()
    power = np.sum(np.abs(w) ** 2, axis=-1)  # (..., K)
    interf = np.sum(np.abs(np.einsum("kcl,...kl->...kc", csi.h_uc, w)) ** 2, axis=-2)  # (..., C)
    gain = np.abs(np.einsum("ktl,...kl->...kt", np.conj(csi.a_target), w)) ** 2
    value = np.sum(np.abs(csi.alpha_us) ** 2 * gain, axis=(-2, -1))
    with np.errstate(divide="ignore", invalid="ignore"):
        by_power = np.where(power > 0, csi.p_max / power, np.inf)
        by_sinr = np.where(interf > 0, np.clip(budget, 0.0, None) / interf, np.inf)
    s2 = np.minimum(np.min(by_power, axis=-1), np.min(by_sinr, axis=-1))
    s2 = np.where(np.isfinite(s2), s2, 0.0)
    return s2, s2 * value


def polish(csi: SlotCSI, w: np.ndarray) -> np.ndarray:
    """Make a near-feasible beam (K, L) strictly feasible: re-project onto the null spaces ((12c) to rounding),
    scale each UAV down to ||w_k||^2 <= P_um,k exactly (12d), then all UAVs jointly so that every CU keeps
    gamma (sigma^2 + interference) <= |H_bc w_b|^2 (1 + 1e-11) (12b)."""
    w = project(csi.a_bs, np.asarray(w, dtype=complex))
    p_max = np.asarray(csi.p_max, dtype=float)
    for k in range(w.shape[0]):
        norm2 = float(np.real(np.vdot(w[k], w[k])))
        if norm2 > p_max[k]:
            w[k] *= np.sqrt(p_max[k] / norm2)
            while float(np.real(np.vdot(w[k], w[k]))) > p_max[k]:
                w[k] *= 1.0 - 2.0**-40
    budget = csi.interference_budget()
    allowed = budget + _SLACK * (budget + csi.noise_cu)
    interf = np.sum(np.abs(np.einsum("kcl,kl->kc", csi.h_uc, w)) ** 2, axis=0)
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.where(interf > allowed, allowed / interf, 1.0)
    worst = float(np.min(ratio, initial=1.0))
    if worst < 1.0:
        w *= np.sqrt(max(worst, 0.0))
    return w


def _weights(kind: str, n_targets: int) -> np.ndarray:
    """Weights of the per-target CRBs in a smooth aggregate (mean: 1/T, sum: 1)."""
    return np.full(n_targets, 1.0 / n_targets) if kind == "mean" else np.ones(n_targets)


def _segment_search(
    gram: np.ndarray, phi: np.ndarray, noise: float, z0: np.ndarray, z1: np.ndarray, kind: str
) -> tuple[float, float]:
    """argmin over tau in [0, 1] of the CRB objective at (1 - tau) Z0 + tau Z1: a 65-point grid, then a 65-point grid
    around its best point (resolution ~2e-4 of the segment). Returns (tau, value)."""
    lo, hi = 0.0, 1.0
    best_tau, best_f = 0.0, np.inf
    for _ in range(2):
        taus = np.linspace(lo, hi, 65)
        zs = (1.0 - taus)[:, None, None] * z0 + taus[:, None, None] * z1
        vals = aggregate(crb_reduced(gram, phi, zs, noise), kind)
        i = int(np.argmin(vals))
        if vals[i] < best_f:
            best_tau, best_f = float(taus[i]), float(vals[i])
        width = (hi - lo) / 64
        lo, hi = max(0.0, taus[i] - width), min(1.0, taus[i] + width)
    return best_tau, best_f


def scale_into(csi: SlotCSI, w: np.ndarray, budget: np.ndarray | None = None) -> np.ndarray:
    """Candidates w (..., K, L) pulled into the feasible set: every UAV scaled down to ||w_k||^2 <= P_um,k (12d),
    then all UAVs of a candidate by one factor to meet every CU's budget (12b)."""
    if budget is None:
        budget = csi.interference_budget()
    power = np.sum(np.abs(w) ** 2, axis=-1)
    w = w * np.sqrt(np.minimum(1.0, csi.p_max / np.maximum(power, 1e-300)))[..., None]
    interf = np.sum(np.abs(np.einsum("kcl,...kl->...kc", csi.h_uc, w)) ** 2, axis=-2)
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.where(interf > 0, np.clip(budget, 0.0, None) / interf, np.inf)
    s = np.minimum(1.0, np.min(ratio, axis=-1, initial=np.inf))
    return w * np.sqrt(s)[..., None, None]


@dataclass
class _CompiledEpigraph:
    """The epigraph SDP of the linearised max-CRB problem: min s s.t. off_t + sum_k Tr(G_tk V_k) <= s, (14b)-(14d)."""

    problem: cp.Problem
    w: list[cp.Variable]
    g: list[list[cp.Parameter]]  # T x K Hermitian (d, d)
    off: list[cp.Parameter]  # T scalars
    b: list[list[cp.Parameter]]
    c: list[cp.Parameter]
    budget: cp.Parameter


def _build_epigraph(n_uavs: int, n_targets: int, n_cus: int, dim: int) -> _CompiledEpigraph:
    """The DPP epigraph problem for one shape (same preconditioned constraints as :func:`_build`)."""
    w = [cp.Variable((dim, dim), hermitian=True, name=f"W{k}") for k in range(n_uavs)]
    c = [cp.Parameter((dim, dim), hermitian=True, name=f"C{k}") for k in range(n_uavs)]
    b = [[cp.Parameter((dim, dim), hermitian=True, name=f"B{k}_{j}") for k in range(n_uavs)] for j in range(n_cus)]
    g = [[cp.Parameter((dim, dim), hermitian=True, name=f"G{t}_{k}") for k in range(n_uavs)] for t in range(n_targets)]
    off = [cp.Parameter(name=f"off{t}") for t in range(n_targets)]
    budget = cp.Parameter(n_cus, nonneg=True, name="budget")
    s = cp.Variable(name="s")
    cons = [wk >> 0 for wk in w]
    cons += [cp.real(cp.trace(c[k] @ w[k])) <= 1.0 for k in range(n_uavs)]
    cons += [sum(cp.real(cp.trace(b[j][k] @ w[k])) for k in range(n_uavs)) <= budget[j] for j in range(n_cus)]
    cons += [off[t] + sum(cp.real(cp.trace(g[t][k] @ w[k])) for k in range(n_uavs)) <= s for t in range(n_targets)]
    problem = cp.Problem(cp.Minimize(s), cons)
    if not problem.is_dpp():  # pragma: no cover - a programming error, not a data condition
        raise RuntimeError("the epigraph SDP is not DPP; re-solves would recompile")
    return _CompiledEpigraph(problem, w, g, off, b, c, budget)


@dataclass
class _Prepared:
    """One slot's preconditioned SDP data (module docstring): W_k = T_k V_k T_k^H in watts, V_k the SDP variable."""

    proj: np.ndarray  # (K, L, L) null-space projectors
    t: np.ndarray  # (K, L, d): T_k = Q_k M_k^-1/2
    m_isqrt: np.ndarray  # (K, d, d)
    c_mat: np.ndarray  # (K, d, d)
    b_mat: np.ndarray  # (K, C, d, d)
    budget_scaled: np.ndarray  # (C,)
    p_max: np.ndarray  # (K,)
    active: np.ndarray  # (K,) bool
    status: np.ndarray  # (K,) object


class SDRBeamformer(BeamformerBase):
    """Algorithm 1 (SDR (14) + rank-one recovery) for K UAVs, T targets and C CUs jointly, and its sequential convex
    approximation (SCA) for the CRB objectives.

    ``objective``: "mean" | "max" | "sum" over the targets' per-target CRBs (default "mean"), or "surrogate": the
    summed illumination sum_kt |alpha_us,kt|^2 |a_kt^H w_k|^2 of Algorithm 1 (the old objective for T >= 2). For one
    target every objective is the surrogate (the CRB (6) decreases in zeta): one SDP, as in the paper. A slot
    without ``sensing`` (the BS side) cannot be scored by its CRBs: it gets the surrogate, with one RuntimeWarning
    per beamformer instance.

    For T >= 2 the CRB objective Phi(Z) is a function of the UAV echo covariance Z = sum_k c_k c_k^H, which is linear
    in the lifted W_k = w_k w_k^H; Phi is neither convex nor concave in Z (checked numerically: midpoint tests fail
    both ways on the feasible set), so there is no convex program for it. The SCA used here is conditional gradient
    (Frank-Wolfe) on the lifted problem: at the lifted iterate W, G = dPhi/dZ (T x T Hermitian, analytic); the
    linearised problem min sum_k Tr(G c_k c_k^H) = sum_k Tr(R_k W_k) under (12b)-(12d) is exactly the SDR (14) with
    another objective matrix (for "max": its epigraph, min s s.t. CRB_t + Tr(G_t dZ) <= s); an exact line search on
    Phi along the segment to the SDP's solution gives the next W. Starting from the surrogate's SDR solution, this
    decreases Phi monotonically and converges to a stationary point of the relaxed (lifted) problem; it stops when the
    linearised gap Tr(G (Z - Z_lmo)) falls below ``tol`` Phi. The lifted iterate mixes several SDP solutions, so it
    is rarely rank one: the beams are recovered from its principal eigenvectors, from the last SDP's solution (rank
    one for C <= 2 by the rank bound of separable SDPs) and from ``n_randomizations`` Gaussian randomisations, each
    scaled into the feasible set (every UAV to its power, then all to the CUs' budgets), the best by Phi kept; with
    ``refine`` a local SQP on the exact objective (that of ``crb_fast``) starts from the best few of them and from
    ``crb_fast``'s start points (the SCA's stationary point can be a poor local minimum: Phi is not convex).
    Guarantee: a feasible beam never worse than the recovered candidates, a first-order stationary point of the
    rank-one problem when the refinement converges; global optimality is not guaranteed (the problem is
    non-convex), the tests measure the gap to a multi-start optimiser.

    ``basis``: the SDP variables live in an orthonormal basis of range(P_k) ("full", dimension L - 1: Algorithm 1
    as printed) or of span{P_k a_kt, P_k H_uc,kc^H} ("reduced", dimension <= T + C; exact, since an optimum lies in
    it, and far cheaper: an L = 32 full-basis SDP takes tens of seconds); "auto" = "full" for the surrogate,
    "reduced" for the CRB objectives. ``n_randomizations`` is N_gr, ``seed`` seeds the randomisation generator,
    ``solver`` the cvxpy solver (Clarabel). Problems are compiled once per shape and cached (DPP).
    ``refine`` (surrogate): a local ascent of the QCQP (13) from the recovered beam (:func:`_local_refine`).
    """

    name = "sdr"
    stateful = True  # the Gaussian randomisation draws from self.rng

    def __init__(
        self,
        n_randomizations: int = 100,
        seed: int = 0,
        solver: str = "CLARABEL",
        refine: bool = True,
        objective: str = "mean",
        basis: str = "auto",
        max_iter: int = 60,
        tol: float = 1e-7,
    ) -> None:
        if n_randomizations < 0:
            raise ValueError(f"n_randomizations = {n_randomizations}: must be >= 0")
        if objective not in (*CRB_OBJECTIVES, "surrogate"):
            raise ValueError(
                f"objective = {objective!r}: unknown, must be one of {', '.join((*CRB_OBJECTIVES, 'surrogate'))}"
            )
        if basis not in ("auto", "full", "reduced"):
            raise ValueError(f"basis = {basis!r}: unknown, must be one of auto, full, reduced")
        if max_iter < 1:
            raise ValueError(f"max_iter = {max_iter}: must be >= 1")
        self.n_randomizations = int(n_randomizations)
        self.solver = solver
        self.refine = refine
        self.objective = objective
        self.basis = basis
        self.max_iter = int(max_iter)
        self.tol = float(tol)
        self.seed = int(seed)
        self.rng = np.random.default_rng(seed)
        self._cache: dict[tuple[int, int, int, int], _Compiled] = {}
        self._cache_epi: dict[tuple[int, int, int, int], _CompiledEpigraph] = {}
        self._exact = ExactBeamformer()
        self._mrt = MRTBeamformer()
        self.last_rank_one: bool | None = None  # diagnostics of the last solve
        self.last_iterations: int = 0  # SCA iterations (SDP solves after the first) of the last CRB solve
        self._warned_no_sensing = False

    def __getstate__(self) -> dict[str, object]:
        """Pickle without the compiled cvxpy problems (they hold Clarabel solver handles, which do not pickle).

        Everything else travels, the randomisation generator's state included; the copy rebuilds each problem
        on first use, and a rebuilt problem gives the same beams as the cached one.
        """
        state = self.__dict__.copy()
        state["_cache"] = {}
        state["_cache_epi"] = {}
        return state

    def reset(self, seed: int | list[int] | None) -> None:
        """Reseed the Gaussian randomisation's generator."""
        self.rng = np.random.default_rng(seed)

    def compiled(self, n_uavs: int, n_targets: int, n_cus: int, n_ant: int, dim: int | None = None) -> _Compiled:
        """The cached cvxpy problem for this shape (built on first use); ``dim`` the basis size (L - 1 if None)."""
        dim = n_ant - 1 if dim is None else dim
        key = (n_uavs, n_targets, n_cus, dim)
        if key not in self._cache:
            self._cache[key] = _build(n_uavs, n_cus, dim)
        return self._cache[key]

    def _basis_kind(self, crb: bool) -> str:
        if self.basis != "auto":
            return self.basis
        return "reduced" if crb else "full"

    def __call__(self, csi: SlotCSI, power: np.ndarray | None = None) -> BeamformerResult:
        """Beams for every slot of ``csi`` (one at a time; module and class docstrings); ``power`` is ignored."""
        return per_slot(self.solve_slot, csi, power)

    def solve_slot(self, csi: SlotCSI, power: np.ndarray | None = None) -> BeamformerResult:
        """Beams for one slot (an unbatched CSI)."""
        budget = csi.interference_budget()
        if np.any(budget < 0):
            return silent(csi, STATUS_INFEASIBLE)
        crb = self.objective != "surrogate" and csi.n_targets > 1
        if crb and csi.sensing is None:
            if not self._warned_no_sensing:
                warnings.warn(NO_SENSING.format(name="sdr", objective=self.objective), RuntimeWarning, stacklevel=2)
                self._warned_no_sensing = True
            crb = False
        prep = self._prepare(csi, budget, self._basis_kind(crb))
        if prep is None:
            return silent(csi, STATUS_SILENT)
        if not crb:
            return self._surrogate(csi, budget, prep)
        return self._sca(csi, budget, prep)

    # ------------------------------------------------------------------------------------------------ SDP data
    def _prepare(self, csi: SlotCSI, budget: np.ndarray, basis_kind: str) -> _Prepared | None:
        """Preconditioned data of (14) (module docstring); None when no UAV can reach any target."""
        n_uavs = csi.n_uavs
        proj = nullspace_projector(csi.a_bs)  # (K, L, L), eq. (9)
        a_p = project(csi.a_bs, csi.a_target)  # (K, T, L): P a_t(theta_us)
        b_p = project(csi.a_bs, np.conj(csi.h_uc))  # (K, C, L): P H_uc^H
        p_max = np.asarray(csi.p_max, dtype=float)
        weight = np.abs(csi.alpha_us) ** 2 * np.sum(np.abs(a_p) ** 2, axis=-1)  # (K, T)
        reach = np.sum(weight, axis=-1) * p_max  # (K,) best objective of each UAV alone
        top = float(np.max(reach, initial=0.0))
        active = reach > _TINY * top if top > 0 else np.zeros(n_uavs, dtype=bool)
        if not np.any(active):
            return None
        status = np.where(active, STATUS_OK, STATUS_SILENT).astype(np.int8)
        spread = np.sum(np.sum(np.abs(b_p) ** 2, axis=-1) * p_max[:, None], axis=0)  # (C,) MRT-scale interference
        scale = np.maximum(budget, _BUDGET_FLOOR * spread)
        scale = np.where(scale > 0, scale, 1.0)
        if basis_kind == "full":
            basis = np.linalg.eigh(proj)[1][:, :, 1:]  # (K, L, L-1): P_k has eigenvalues 0, 1, ..., 1
        else:
            basis = np.swapaxes(reduce_slots(csi).basis[0], -1, -2)  # (K, L, T + C), zero columns where degenerate
        dim = basis.shape[-1]
        qb = np.einsum("klr,kcl->kcr", np.conj(basis), b_p)  # Q^H P H_uc,kc^H
        m = np.eye(dim) / np.where(p_max > 0, p_max, 1.0)[:, None, None]
        m = m + np.einsum(
            "kcr,kcs->krs", qb / np.sqrt(scale)[None, :, None], np.conj(qb) / np.sqrt(scale)[None, :, None]
        )
        m_val, m_vec = np.linalg.eigh(m)
        m_isqrt = np.einsum("krs,ks,kqs->krq", m_vec, 1.0 / np.sqrt(m_val), np.conj(m_vec))  # M_k^-1/2
        tb = np.einsum("krs,kcs->kcr", m_isqrt, qb)  # T^H P H_uc^H
        c_mat = (m_isqrt @ m_isqrt) / np.where(p_max > 0, p_max, 1.0)[:, None, None]
        b_mat = np.einsum("kcr,kcs->kcrs", tb, np.conj(tb)) / scale[None, :, None, None]
        t = np.einsum("klr,krs->kls", basis, m_isqrt)  # (K, L, d)
        return _Prepared(proj, t, m_isqrt, c_mat, b_mat, np.clip(budget / scale, 0.0, None), p_max, active, status)

    def _load(self, prob: _Compiled | _CompiledEpigraph, prep: _Prepared) -> None:
        for k in range(prep.c_mat.shape[0]):
            prob.c[k].value = _hermitian(prep.c_mat[k])
            for j in range(prep.b_mat.shape[1]):
                prob.b[j][k].value = _hermitian(prep.b_mat[k, j])
        prob.budget.value = prep.budget_scaled

    def _run(self, prob: _Compiled | _CompiledEpigraph, prep: _Prepared) -> tuple[np.ndarray | None, str]:
        """Solve the loaded problem; the lifted W_k / P_um,k (K, L, L), or None and the reason."""
        try:
            with warnings.catch_warnings():  # "solution may be inaccurate": recovery, refinement and polish handle it
                warnings.filterwarnings("ignore", message="Solution may be inaccurate", category=UserWarning)
                # raised inside cvxpy's own canonicalisation of the complex PSD cone, not by our data
                warnings.filterwarnings("ignore", message="Initializing a Constant with a nested list")
                # warm_start=False: a new Clarabel solver per slot. Updating the previous slot's solver in place
                # (cvxpy's default) makes the answer depend on the call history (~1e-5 relative), so a rebuilt
                # problem (an unpickled copy) would drift from the original; from scratch it is no slower here.
                prob.problem.solve(solver=self.solver, warm_start=False)
            ok = prob.problem.status in (cp.OPTIMAL, cp.OPTIMAL_INACCURATE)
            why = f"status {prob.problem.status!r}"
        except (cp.SolverError, ValueError, ArithmeticError) as err:
            ok, why = False, f"{type(err).__name__}: {err}"
        if not ok or any(wk.value is None for wk in prob.w):
            return None, why
        z = np.stack([np.asarray(wk.value, dtype=complex) for wk in prob.w])  # (K, d, d)
        x = (
            np.einsum("klr,krs,kms->klm", prep.t, z, np.conj(prep.t))
            / np.where(prep.p_max > 0, prep.p_max, 1.0)[:, None, None]
        )
        return x, why

    # ------------------------------------------------------------------------------------------------ surrogate
    def _surrogate(self, csi: SlotCSI, budget: np.ndarray, prep: _Prepared) -> BeamformerResult:
        """Algorithm 1: the SDR (14) of the summed illumination, rank-one recovery, refinement, polish."""
        x, why = self._solve_surrogate(csi, prep)
        if x is None:
            return self._fallback(csi, why)
        w = self._recover(csi, prep.proj, x, prep.p_max, budget)
        w[~prep.active] = 0.0
        return BeamformerResult(polish(csi, w), prep.status)

    def _recover(
        self, csi: SlotCSI, proj: np.ndarray, x: np.ndarray, p_max: np.ndarray, budget: np.ndarray
    ) -> np.ndarray:
        """Rank-one beams from the SDP solution: eigen-decompose P X P (trap i), randomise if needed (trap ii)."""
        pxp = proj @ x @ proj  # (K, L, L); P is Hermitian
        pxp = 0.5 * (pxp + np.conj(np.swapaxes(pxp, -1, -2)))
        lam, vec = np.linalg.eigh(pxp)  # ascending
        lam = np.clip(lam, 0.0, None) * p_max[:, None]  # back to watts
        principal = np.sqrt(lam[:, -1])[:, None] * vec[:, :, -1]  # (K, L)
        rank_one = bool(np.all(lam[:, -2] <= _RANK_ONE_TOL * lam[:, -1])) if x.shape[-1] > 1 else True
        self.last_rank_one = rank_one
        candidates = principal[None]
        if not rank_one and self.n_randomizations > 0:
            n, (k, ll) = self.n_randomizations, principal.shape
            v = (self.rng.standard_normal((n, k, ll)) + 1j * self.rng.standard_normal((n, k, ll))) / np.sqrt(2.0)
            rand = np.einsum("klm,km,nkm->nkl", vec, np.sqrt(lam), v)  # U Lambda^1/2 v per UAV
            rand = project(csi.a_bs[None], rand)
            candidates = np.concatenate([candidates, rand], axis=0)
        s2, value = scale_to_boundary(csi, candidates, budget)
        best = int(np.argmax(value))
        w = np.sqrt(s2[best]) * candidates[best]
        if csi.n_uavs > 1:
            w = _refine_powers(csi, w, budget)
        if self.refine:
            w = _local_refine(csi, w, budget)
        return w

    def _solve_surrogate(
        self, csi: SlotCSI, prep: _Prepared, weight: np.ndarray | None = None
    ) -> tuple[np.ndarray | None, str]:
        """The SDR (14) of sum_kt weight_kt |a_kt^H w_k|^2 (weight (K, T), default |alpha_us|^2: Algorithm 1)."""
        a_p = project(csi.a_bs, csi.a_target)
        ta = np.einsum("klr,ktl->ktr", np.conj(prep.t), a_p)  # T^H P a
        weight = np.abs(csi.alpha_us) ** 2 if weight is None else weight
        a_mat = np.einsum("kt,ktr,kts->krs", weight, ta, np.conj(ta))
        a_mat /= max(float(np.max(np.trace(a_mat, axis1=-2, axis2=-1).real)), 1e-300)
        prob = self.compiled(csi.n_uavs, csi.n_targets, csi.n_cus, csi.n_antennas, prep.t.shape[-1])
        self._load(prob, prep)
        for k in range(csi.n_uavs):
            prob.a[k].value = _hermitian(a_mat[k])
        return self._run(prob, prep)

    # ------------------------------------------------------------------------------------------------ CRB (SCA)
    def _sca(self, csi: SlotCSI, budget: np.ndarray, prep: _Prepared) -> BeamformerResult:
        """Frank-Wolfe SCA on the lifted CRB problem from T + 1 starts (class docstring), rank-one recovery,
        refinement, polish."""
        kind = self.objective
        w2 = np.abs(csi.alpha_us) ** 2
        weights = [w2] + [w2 * (np.arange(csi.n_targets) == t) for t in range(csi.n_targets)]
        cands = []
        self.last_iterations = 0
        for weight in weights:
            x0, why = self._solve_surrogate(csi, prep, weight)
            if x0 is None:
                return self._fallback(csi, why)
            lifted, last_lmo = self._frank_wolfe(csi, prep, x0 * prep.p_max[:, None, None], kind)
            cands.append(self._recover_crb(csi, prep, lifted, last_lmo, budget, kind))
        cands = np.concatenate(cands, axis=0)
        values = np.atleast_1d(crb_objective(csi, cands, kind))
        cands = cands[np.argsort(values)[:_N_REFINE_STARTS]]
        w = cands[0]
        if self.refine:
            w = refine_beams(csi, cands, kind, seed=self.seed)
        w[~prep.active] = 0.0
        return BeamformerResult(polish(csi, w), prep.status)

    def _frank_wolfe(
        self, csi: SlotCSI, prep: _Prepared, lifted: np.ndarray, kind: str
    ) -> tuple[np.ndarray, np.ndarray]:
        """Conditional gradient on the lifted problem from W (K, L, L) in watts: linearised SDP, exact segment search,
        until the linearised gap is below ``tol`` Phi; returns (final lifted W, last SDP solution), both in watts."""
        gram, phi = csi.sensing.echo_model
        noise = csi.sensing.noise
        p_max = prep.p_max
        ca = np.conj(csi.a_target) * csi.alpha_us[..., None]  # (K, T, L): c_kt = ca_kt . w_k

        def echo(w_lift: np.ndarray) -> np.ndarray:
            return np.einsum("ktl,klm,ksm->ts", ca, w_lift, np.conj(ca))  # Z = sum_k C_k W_k C_k^H

        last_lmo = lifted
        for _ in range(self.max_iter):
            z_cur = echo(lifted)
            crb, grad = crb_and_gradient_reduced(gram, phi, z_cur, noise)
            f_cur = float(aggregate(crb, kind))
            x_lmo, _ = self._lmo(csi, prep, crb / f_cur, grad / f_cur, z_cur, kind)
            if x_lmo is None:
                break  # the solver failed mid-way: keep what we have (feasible), recovery follows
            self.last_iterations += 1
            w_lmo = x_lmo * p_max[:, None, None]
            z_lmo = echo(w_lmo)
            last_lmo = w_lmo
            if kind == "max":
                model = np.max(crb + np.real(np.einsum("tab,ba->t", grad, z_lmo - z_cur)))
                gap = (f_cur - model) / f_cur
            else:
                g_agg = np.einsum("t,tab->ab", _weights(kind, csi.n_targets), grad)
                gap = float(np.real(np.trace(g_agg @ (z_cur - z_lmo)))) / f_cur
            if gap <= self.tol:
                break
            tau, f_new = _segment_search(gram, phi, noise, z_cur, z_lmo, kind)
            if f_new >= f_cur * (1.0 - 1e-12):
                break
            lifted = (1.0 - tau) * lifted + tau * w_lmo
        return lifted, last_lmo

    def _lmo(
        self, csi: SlotCSI, prep: _Prepared, crb: np.ndarray, grad: np.ndarray, z_cur: np.ndarray, kind: str
    ) -> tuple[np.ndarray | None, str]:
        """The linearised problem at Z (normalised CRBs and gradients): an SDP (14) with objective
        max -sum_k Tr(R_k W_k) (mean, sum) or the epigraph min s, CRB_t + Tr(G_t (Z(W) - Z)) <= s (max)."""
        # c_k = C_k w_k with C_k = diag(alpha_us,k) A_k^H, and W_k = T_k V_k T_k^H (V_k the SDP variable, watts):
        # Tr(R_k W_k) = Tr((C_k T_k)^H G (C_k T_k) V_k)
        ca = np.conj(csi.a_target) * csi.alpha_us[..., None]  # (K, T, L)
        ct = np.einsum("ktl,klr->ktr", ca, prep.t)  # (K, T, d)
        if kind != "max":
            g_agg = np.einsum("t,tab->ab", _weights(kind, csi.n_targets), grad)
            obj = -np.einsum("ktr,ts,ksu->kru", np.conj(ct), g_agg, ct)
            obj = obj / max(float(np.max(np.abs(obj))), 1e-300)
            prob = self.compiled(csi.n_uavs, csi.n_targets, csi.n_cus, csi.n_antennas, prep.t.shape[-1])
            self._load(prob, prep)
            for k in range(csi.n_uavs):
                prob.a[k].value = _hermitian(obj[k])
            return self._run(prob, prep)
        r_t = np.einsum("ktr,jts,ksu->jkru", np.conj(ct), grad, ct)  # (T, K, d, d)
        offset = crb - np.real(np.einsum("jab,ba->j", grad, z_cur))  # CRB_t - Tr(G_t Z)
        prob = self._epigraph(csi.n_uavs, csi.n_targets, csi.n_cus, prep.t.shape[-1])
        self._load(prob, prep)
        for j in range(csi.n_targets):
            prob.off[j].value = float(offset[j])
            for k in range(csi.n_uavs):
                prob.g[j][k].value = _hermitian(r_t[j, k])
        return self._run(prob, prep)

    def _epigraph(self, n_uavs: int, n_targets: int, n_cus: int, dim: int) -> _CompiledEpigraph:
        key = (n_uavs, n_targets, n_cus, dim)
        if key not in self._cache_epi:
            self._cache_epi[key] = _build_epigraph(n_uavs, n_targets, n_cus, dim)
        return self._cache_epi[key]

    def _recover_crb(
        self, csi: SlotCSI, prep: _Prepared, lifted: np.ndarray, last_lmo: np.ndarray, budget: np.ndarray, kind: str
    ) -> np.ndarray:
        """Rank-one candidates from the lifted iterate and the last SDP solution (principal eigenvectors) and
        Gaussian randomisations, each scaled into the feasible set; the best few (S, K, L) by the CRB objective."""
        cands = []
        eig = []
        for mat in (lifted, last_lmo):
            pmp = prep.proj @ mat @ prep.proj
            pmp = 0.5 * (pmp + np.conj(np.swapaxes(pmp, -1, -2)))
            lam, vec = np.linalg.eigh(pmp)
            lam = np.clip(lam, 0.0, None)
            cands.append(np.sqrt(lam[:, -1])[:, None] * vec[:, :, -1])
            eig.append((lam, vec))
        lam, vec = eig[0]
        self.last_rank_one = bool(np.all(lam[:, -2] <= _RANK_ONE_TOL * lam[:, -1])) if lam.shape[-1] > 1 else True
        cand = np.stack(cands)
        if not self.last_rank_one and self.n_randomizations > 0:
            n, (k, ll) = self.n_randomizations, cands[0].shape
            v = (self.rng.standard_normal((n, k, ll)) + 1j * self.rng.standard_normal((n, k, ll))) / np.sqrt(2.0)
            rand = project(csi.a_bs[None], np.einsum("klm,km,nkm->nkl", vec, np.sqrt(lam), v))
            cand = np.concatenate([cand, rand], axis=0)
        cand = scale_into(csi, cand, budget)
        values = np.atleast_1d(crb_objective(csi, cand, kind))
        return cand[np.argsort(values)[:_N_REFINE_STARTS]]

    def _fallback(self, csi: SlotCSI, why: str) -> BeamformerResult:
        """The solver failed: the closed form where it applies (T = 1, C = 1), else for the CRB objectives the
        solver-free ``crb_fast``, else MRT at the largest safe power; always with a RuntimeWarning."""
        warnings.warn(
            f"SDR beamformer: solver {self.solver} failed ({why}); falling back", RuntimeWarning, stacklevel=3
        )
        if csi.n_targets == 1 and csi.n_cus == 1:
            w = self._exact(csi).w
        elif self.objective != "surrogate" and csi.n_targets > 1:
            w = CRBFastBeamformer(self.objective, seed=self.seed)(csi).w
        else:
            w = self._mrt(csi).w
        return BeamformerResult(polish(csi, w), np.full(csi.n_uavs, STATUS_FALLBACK, dtype=np.int8))


def _hermitian(m: np.ndarray) -> np.ndarray:
    """Exactly Hermitian copy (cvxpy checks the property of Hermitian parameters)."""
    return 0.5 * (m + np.conj(m.T))


def _refine_powers(csi: SlotCSI, w: np.ndarray, budget: np.ndarray) -> np.ndarray:
    """Per-UAV power split for fixed directions; never returns a worse (or an infeasible) beam than ``w``.

    With unit directions d_k = P_k w_k / ||P_k w_k|| and t_k = ||w_k||^2 / P_um,k in [0, 1], the split is the LP
    max sum_k t_k P_um,k g_k s.t. sum_k t_k P_um,k |H_uc,kc d_k|^2 <= I_c (g_k the objective of d_k). It is solved in
    these normalised variables: in the raw scalings p_k of ||w_k||^2 a UAV the SDP left at rounding-level power
    (~1e-19 W) gets a bound p_k <= P_um,k / ||w_k||^2 ~ 1e19 and interference coefficients ~1e-14, which HiGHS drops
    as zero (its small_matrix_value), so the LP sent that UAV to full power and broke (12b). The LP answer is then
    checked against the true constraints: it and ``w`` are both scaled to the feasible boundary and the better kept.
    """
    from scipy.optimize import linprog

    p_max = np.asarray(csi.p_max, dtype=float)
    d = project(csi.a_bs, w)
    norm = np.linalg.norm(d, axis=-1)
    use = (norm > 0) & (p_max > 0)
    if np.count_nonzero(use) < 2:
        return w
    d[use] /= norm[use, None]
    d[~use] = 0.0
    gain = p_max * np.sum(
        np.abs(csi.alpha_us) ** 2 * np.abs(np.einsum("ktl,kl->kt", np.conj(csi.a_target), d)) ** 2, -1
    )
    interf = p_max * np.abs(np.einsum("kcl,kl->ck", csi.h_uc, d)) ** 2  # (C, K): at full power
    g_scale = float(np.max(gain[use]))
    if g_scale <= 0:
        return w
    rows = interf[:, use]
    row_scale = np.where(budget > 0, budget, np.max(rows, axis=-1, initial=0.0))
    rows = rows / np.where(row_scale > 0, row_scale, 1.0)[:, None]
    rhs = np.where(budget > 0, 1.0, 0.0)
    res = linprog(-gain[use] / g_scale, A_ub=rows, b_ub=rhs, bounds=[(0.0, 1.0)] * rows.shape[1], method="highs")
    if res.status != 0:
        return w
    out = np.zeros_like(w)
    out[use] = np.sqrt(np.clip(res.x, 0.0, 1.0) * p_max[use])[:, None] * d[use]
    cands = np.stack([w, out])
    s2, value = scale_to_boundary(csi, cands, budget)
    if float(value[1]) <= float(value[0]):
        return w
    return np.sqrt(s2[1]) * out


def _local_refine(csi: SlotCSI, w: np.ndarray, budget: np.ndarray) -> np.ndarray:
    """Local ascent of the non-convex QCQP (13) (SLSQP) from a beam w (K, L); never returns a worse one.

    Each w_k is kept in span{P a_kt, P H_uc,kc^H, w_k} (range(P_k), so (12c) holds): a component outside the span
    of the objective and constraint vectors only spends power, so the optimum lies in it (docs/design.md, numerics).
    Variables are normalised (w_k / sqrt(P_um,k)), the objective by its value at the start and each CU's
    constraint by its budget, so SLSQP's tolerances are relative ones. The start is first scaled to the feasible
    boundary (a local ascent from an infeasible point can settle in a worse local maximum than the scaled start).
    """
    from scipy.optimize import minimize

    p_max = np.asarray(csi.p_max, dtype=float)
    a_p = project(csi.a_bs, csi.a_target) * np.abs(csi.alpha_us)[..., None]  # (K, T, L), weights folded in
    b_p = project(csi.a_bs, np.conj(csi.h_uc))  # (K, C, L)
    w = _revive(w, a_p, b_p, p_max)
    s2, value = scale_to_boundary(csi, w[None], budget)  # start on the feasible boundary, never outside it
    w, start_value = np.sqrt(s2[0]) * w, float(value[0])
    if start_value <= 0:
        return w
    bases, gains, chans = [], [], []
    for k in range(csi.n_uavs):
        stack = np.concatenate([a_p[k], b_p[k], w[k][None]], axis=0).T  # (L, T + C + 1)
        u, sv, _ = np.linalg.svd(stack, full_matrices=False)
        q = u[:, sv > 1e-10 * max(float(sv[0]), _TINY)]
        bases.append(q)
        gains.append(np.conj(a_p[k]) @ q * np.sqrt(p_max[k]))  # (T, r): a^H Q sqrt(P)
        chans.append(np.conj(b_p[k]) @ q * np.sqrt(p_max[k]))  # (C, r): b^H Q sqrt(P)
    sizes = [q.shape[1] for q in bases]
    cuts = np.cumsum([0, *sizes])
    norm_c = np.where(budget > 0, budget, np.maximum(np.sum([np.sum(np.abs(ch) ** 2, -1) for ch in chans], 0), 1.0))
    rhs = np.where(budget > 0, 1.0, 0.0)

    def unpack(x: np.ndarray) -> list[np.ndarray]:
        n = cuts[-1]
        z = x[:n] + 1j * x[n:]
        return [z[cuts[k] : cuts[k + 1]] for k in range(len(sizes))]

    def pack(zs: list[np.ndarray]) -> np.ndarray:
        z = np.concatenate(zs)
        return np.concatenate([z.real, z.imag])

    def fun(x: np.ndarray) -> tuple[float, np.ndarray]:
        zs = unpack(x)
        val, grad = 0.0, []
        for g, z in zip(gains, zs, strict=True):
            gz = g @ z
            val += float(np.sum(np.abs(gz) ** 2))
            grad.append(2.0 * np.conj(g).T @ gz)
        return -val / start_value, -pack(grad) / start_value

    def cons(x: np.ndarray) -> np.ndarray:
        zs = unpack(x)
        power = [1.0 - float(np.real(np.vdot(z, z))) for z in zs]
        interf = sum(np.abs(ch @ z) ** 2 for ch, z in zip(chans, zs, strict=True))
        return np.concatenate([power, rhs - interf / norm_c])

    def cons_jac(x: np.ndarray) -> np.ndarray:
        zs = unpack(x)
        rows = []
        for k, z in enumerate(zs):
            g = [np.zeros(s, dtype=complex) for s in sizes]
            g[k] = -2.0 * z
            rows.append(pack(g))
        for c in range(len(budget)):
            g = [-2.0 * np.conj(ch[c]) * (ch[c] @ z) / norm_c[c] for ch, z in zip(chans, zs, strict=True)]
            rows.append(pack(g))
        return np.array(rows)

    x0 = pack(
        [
            np.conj(q).T @ w[k] / np.sqrt(p_max[k]) if p_max[k] > 0 else np.zeros(q.shape[1], complex)
            for k, q in enumerate(bases)
        ]
    )
    try:
        res = minimize(
            fun,
            x0,
            jac=True,
            method="SLSQP",
            constraints=[{"type": "ineq", "fun": cons, "jac": cons_jac}],
            options={"ftol": 1e-15, "maxiter": 200},
        )
    except (ValueError, ArithmeticError):  # pragma: no cover - SLSQP internals
        return w
    if not np.all(np.isfinite(res.x)):
        return w
    cand = np.stack([bases[k] @ z * np.sqrt(p_max[k]) for k, z in enumerate(unpack(res.x))])
    s2, value = scale_to_boundary(csi, cand[None], budget)
    if float(value[0]) <= start_value:
        return w
    return np.sqrt(s2[0]) * cand


def _revive(w: np.ndarray, a_p: np.ndarray, b_p: np.ndarray, p_max: np.ndarray) -> np.ndarray:
    """Give each silent UAV (w_k = 0, a stationary point the local ascent cannot leave) its zero-forcing beam:
    sum_t alpha_us[k,t] P a_kt with its components along every P H_uc,kc^H removed, at full power. It adds no
    interference at any CU, so a feasible w stays feasible and the objective does not decrease."""
    out = w.copy()
    for k in range(w.shape[0]):
        if float(np.real(np.vdot(w[k], w[k]))) > 1e-12 * p_max[k] or p_max[k] <= 0:
            continue
        target = np.sum(a_p[k], axis=0)
        q, _ = np.linalg.qr(b_p[k].T)  # (L, C) orthonormal basis of the CU channels
        zf = target - q @ (np.conj(q).T @ target)
        norm = float(np.linalg.norm(zf))
        if norm > 1e-9 * max(float(np.linalg.norm(target)), _TINY):
            out[k] = zf * (np.sqrt(p_max[k]) / norm)
    return out
