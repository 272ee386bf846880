"""Algorithm 1: the semidefinite relaxation (14) of problem (13), generalised to K UAVs, T targets and C CUs.

Per UAV k the beam is w_k = P_k w_1,k with P_k the null-space projector (9), so (12c) holds by construction. Lifting
W_k = w_1,k w_1,k^H with (Sec. III-A, below (13))

    A_kt = P_k a_t(theta_us,kt) a_t^H(theta_us,kt) P_k,   B_kc = P_k H_uc,kc^H H_uc,kc P_k,   C_k = P_k^H P_k = P_k,

the relaxed problem (14) solved here is the convex SDP

    max  sum_k sum_t alpha_us[k,t]^2 Tr(A_kt W_k)
    s.t. gamma (sigma_c^2 + sum_k Tr(B_kc W_k)) <= |H_bc w_b|^2   for every CU c   (14b), coupled over the UAVs,
         Tr(C_k W_k) <= P_um,k,  W_k >= 0                                         (14c), (14d).

(14b) is written as sum_k Tr(B_kc W_k) <= I_c with I_c = :meth:`SlotCSI.interference_budget`. For T = 1 the
objective is zeta of eq. (6) (the CRB decreases in zeta); for T > 1 the sum of the per-target zetas is a linear
surrogate of the per-target CRBs, the same objective as :func:`marl_isac.beamforming.base.objective`.

Numerics (DESIGN.md section 4): the data are preconditioned before the solve, since raw magnitudes (|h| ~ 1e-3,
sigma^2 ~ 1e-7) make interior-point solvers return wrong optima, and so do tiny budgets: a CU row divided by the
MRT-scale interference s_c has a right-hand side I_c / s_c ~ 1e-9 in a physical slot with a tight SINR, below the
solver's accuracy, and the "optimal" W then leaks far more than I_c. Per UAV, with Q_k an orthonormal basis of
range(P_k) (dimension L - 1), W_k = T_k Z_k T_k^H where T_k = Q_k M_k^-1/2 and
M_k = I / P_um,k + sum_c Q_k^H B_kc Q_k / s_c, s_c = max(I_c, 1e-12 x MRT-scale interference): a congruence (the
rank of W_k is that of Z_k) after which the power matrix and the CU matrices of each UAV add up to the identity and
every right-hand side is 1 (I_c / s_c <= 1), whatever the magnitudes. The objective is divided by its largest
coefficient. The cvxpy problem is built once per shape with Parameters (DPP) and only re-solved in later slots;
every solve starts a fresh Clarabel solver, so a slot's beam depends on its data (and the randomisation generator)
alone, not on the slots solved before. The compiled problems do not pickle: a pickled :class:`SDRBeamformer` leaves
them behind (with its generator's state travelling) and rebuilds them on first use, then continues bit-identically.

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
    STATUS_FALLBACK,
    STATUS_INFEASIBLE,
    STATUS_OK,
    STATUS_SILENT,
    BeamformerBase,
    BeamformerResult,
    SlotCSI,
    per_slot,
    silent,
)
from marl_isac.beamforming.exact import ExactBeamformer
from marl_isac.beamforming.mrt import MRTBeamformer
from marl_isac.beamforming.nullspace import nullspace_projector, project

_RANK_ONE_TOL = 1e-6  # lambda_2 < tol * lambda_1: P W P is numerically rank one
_SLACK = 1e-11  # polished beam: interference <= I_c + _SLACK (I_c + sigma^2), i.e. SINR >= gamma (1 - _SLACK)
_TINY = 1e-12
_BUDGET_FLOOR = 1e-12  # preconditioner: I_c counted as at least this fraction of its MRT-scale interference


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
    value = np.sum(csi.alpha_us**2 * gain, axis=(-2, -1))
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


class SDRBeamformer(BeamformerBase):
    """Algorithm 1 (SDR (14) + rank-one recovery) for K UAVs, T targets and C CUs jointly.

    ``n_randomizations`` is N_gr of Algorithm 1, ``seed`` seeds the instance's Gaussian-randomisation generator,
    ``solver`` the cvxpy solver (Clarabel by default). Problems are compiled once per shape (K, T, C, L) and cached.
    ``refine``: finish with a local ascent of the QCQP (13) from the recovered beam (:func:`_local_refine`); an
    interior-point solution sits ~1e-9 inside the PSD cone, which costs up to ~1e-3 of the objective when a CU's
    budget is a small fraction of the interference MRT would cause, and the refinement removes that loss.
    """

    name = "sdr"
    stateful = True  # the Gaussian randomisation draws from self.rng

    def __init__(
        self, n_randomizations: int = 100, seed: int = 0, solver: str = "CLARABEL", refine: bool = True
    ) -> None:
        if n_randomizations < 0:
            raise ValueError(f"n_randomizations = {n_randomizations}: must be >= 0")
        self.n_randomizations = int(n_randomizations)
        self.solver = solver
        self.refine = refine
        self.rng = np.random.default_rng(seed)
        self._cache: dict[tuple[int, int, int, int], _Compiled] = {}
        self._exact = ExactBeamformer()
        self._mrt = MRTBeamformer()
        self.last_rank_one: bool | None = None  # diagnostics of the last solve

    def __getstate__(self) -> dict[str, object]:
        """Pickle without the compiled cvxpy problems (they hold Clarabel solver handles, which do not pickle).

        Everything else travels, the randomisation generator's state included; the copy rebuilds each problem
        on first use (:meth:`compiled`), and a rebuilt problem gives the same beams as the cached one.
        """
        state = self.__dict__.copy()
        state["_cache"] = {}
        return state

    def reset(self, seed: int | list[int] | None) -> None:
        """Reseed the Gaussian randomisation's generator."""
        self.rng = np.random.default_rng(seed)

    def compiled(self, n_uavs: int, n_targets: int, n_cus: int, n_ant: int) -> _Compiled:
        """The cached cvxpy problem for this shape (built on first use)."""
        key = (n_uavs, n_targets, n_cus, n_ant)
        if key not in self._cache:
            self._cache[key] = _build(n_uavs, n_cus, n_ant - 1)  # variables live in range(P_k), dimension L - 1
        return self._cache[key]

    def __call__(self, csi: SlotCSI, power: np.ndarray | None = None) -> BeamformerResult:
        """Solve (14) for every slot of ``csi`` (one at a time) and recover a feasible rank-one beam per UAV;
        ``power`` is ignored."""
        return per_slot(self.solve_slot, csi, power)

    def solve_slot(self, csi: SlotCSI, power: np.ndarray | None = None) -> BeamformerResult:
        """Solve (14) for one slot (unbatched CSI) and recover a feasible rank-one beam per UAV."""
        budget = csi.interference_budget()
        if np.any(budget < 0):
            return silent(csi, STATUS_INFEASIBLE)
        n_uavs, n_ant = csi.n_uavs, csi.n_antennas
        proj = nullspace_projector(csi.a_bs)  # (K, L, L), eq. (9)
        a_p = project(csi.a_bs, csi.a_target)  # (K, T, L): P a_t(theta_us)
        b_p = project(csi.a_bs, np.conj(csi.h_uc))  # (K, C, L): P H_uc^H
        p_max = np.asarray(csi.p_max, dtype=float)
        weight = csi.alpha_us**2 * np.sum(np.abs(a_p) ** 2, axis=-1)  # (K, T)
        reach = np.sum(weight, axis=-1) * p_max  # (K,) best objective of each UAV alone
        top = float(np.max(reach, initial=0.0))
        active = reach > _TINY * top if top > 0 else np.zeros(n_uavs, dtype=bool)
        if not np.any(active):
            return silent(csi, STATUS_SILENT)
        status = np.where(active, STATUS_OK, STATUS_SILENT).astype(np.int8)

        # preconditioned data (module docstring): W_k = T_k Z_k T_k^H, T_k = Q_k M_k^-1/2 with Q_k a basis of range(P_k)
        spread = np.sum(np.sum(np.abs(b_p) ** 2, axis=-1) * p_max[:, None], axis=0)  # (C,) MRT-scale interference
        scale = np.maximum(budget, _BUDGET_FLOOR * spread)
        scale = np.where(scale > 0, scale, 1.0)
        basis = np.linalg.eigh(proj)[1][:, :, 1:]  # (K, L, L-1): P_k has eigenvalues 0, 1, ..., 1
        qa = np.einsum("klr,ktl->ktr", np.conj(basis), a_p)  # Q^H P a_kt
        qb = np.einsum("klr,kcl->kcr", np.conj(basis), b_p)  # Q^H P H_uc,kc^H
        eye = np.eye(n_ant - 1)
        m = eye / np.where(p_max > 0, p_max, 1.0)[:, None, None]
        m = m + np.einsum(
            "kcr,kcs->krs", qb / np.sqrt(scale)[None, :, None], np.conj(qb) / np.sqrt(scale)[None, :, None]
        )
        m_val, m_vec = np.linalg.eigh(m)
        m_isqrt = np.einsum("krs,ks,kqs->krq", m_vec, 1.0 / np.sqrt(m_val), np.conj(m_vec))  # M_k^-1/2
        ta = np.einsum("krs,kts->ktr", m_isqrt, qa)  # T^H P a (M^-1/2 is Hermitian)
        tb = np.einsum("krs,kcs->kcr", m_isqrt, qb)  # T^H P H_uc^H
        a_mat = np.einsum("kt,ktr,kts->krs", csi.alpha_us**2, ta, np.conj(ta))
        a_mat /= float(np.max(np.trace(a_mat, axis1=-2, axis2=-1).real))
        c_mat = (m_isqrt @ m_isqrt) / np.where(p_max > 0, p_max, 1.0)[:, None, None]
        b_mat = np.einsum("kcr,kcs->kcrs", tb, np.conj(tb)) / scale[None, :, None, None]
        prob = self.compiled(n_uavs, csi.n_targets, csi.n_cus, n_ant)
        for k in range(n_uavs):
            prob.a[k].value = _hermitian(a_mat[k])
            prob.c[k].value = _hermitian(c_mat[k])
            for j in range(csi.n_cus):
                prob.b[j][k].value = _hermitian(b_mat[k, j])
        prob.budget.value = np.clip(budget / scale, 0.0, None)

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
            return self._fallback(csi, why)

        z = np.stack([np.asarray(wk.value, dtype=complex) for wk in prob.w])  # (K, L-1, L-1)
        t = np.einsum("klr,krs->kls", basis, m_isqrt)  # (K, L, L-1)
        x = np.einsum("klr,krs,kms->klm", t, z, np.conj(t)) / np.where(p_max > 0, p_max, 1.0)[:, None, None]
        w = self._recover(csi, proj, x, p_max, budget)
        w[~active] = 0.0
        return BeamformerResult(polish(csi, w), status)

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

    def _fallback(self, csi: SlotCSI, why: str) -> BeamformerResult:
        """The solver failed: the closed form where it applies (T = 1, C = 1), else MRT at the largest safe power."""
        warnings.warn(
            f"SDR beamformer: solver {self.solver} failed ({why}); falling back", RuntimeWarning, stacklevel=3
        )
        if csi.n_targets == 1 and csi.n_cus == 1:
            w = self._exact(csi).w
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
    gain = p_max * np.sum(csi.alpha_us**2 * np.abs(np.einsum("ktl,kl->kt", np.conj(csi.a_target), d)) ** 2, -1)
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
    of the objective and constraint vectors only spends power, so the optimum lies in it (DESIGN.md section 4).
    Variables are normalised (w_k / sqrt(P_um,k)), the objective by its value at the start and each CU's
    constraint by its budget, so SLSQP's tolerances are relative ones. The start is first scaled to the feasible
    boundary (a local ascent from an infeasible point can settle in a worse local maximum than the scaled start).
    """
    from scipy.optimize import minimize

    p_max = np.asarray(csi.p_max, dtype=float)
    a_p = project(csi.a_bs, csi.a_target) * csi.alpha_us[..., None]  # (K, T, L), weights folded in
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
