"""``crb_fast``: the CRB-minimising beams of K UAVs for T targets and C CUs, batched over slots (numpy only).

Problem: minimise the mean / max / sum of the per-target CRBs (Slepian-Bangs FIM of Appendix A through the UAV echo
covariance Z) over the beams that meet (12b) for every CU, (12c) and (12d). It is solved in the reduced basis of
:mod:`marl_isac.beamforming.reduced` (exact: an optimum lies in span{P a_kt, P H_uc,kc^H}), where the unknowns are
n = 2 K (T + C) <= 30 real coordinates x = [Re z, Im z] and the constraints are K + C convex quadratics.

Method: sequential quadratic programming (:func:`sqp_solve`) for all N = B x S (slots x starts) problems at once.
Each iteration uses the exact gradient and the Hessian

    d^2 f = J^T H_Z J + 2 sum_k E_k^H G E_k (in real form),

with G = df/dZ (analytic, :func:`marl_isac.physics.crb.crb_and_gradient_reduced`), J = dZ/dx and H_Z the T^2 x T^2
Hessian in Z (forward differences of G every few iterations, SR1 updates in between). The objective is not convex
(neither in z nor in Z, checked numerically), so the Lagrangian's Hessian gets an augmented-Lagrangian term on the
active constraints and then |eigenvalues| (a descent metric that also leaves saddles); the QP on the linearised
constraints is solved exactly by enumerating its active sets; steps are accepted by Armijo backtracking, each trial
point corrected onto the active constraints and scaled into the feasible set, so iterates stay feasible and the
objective decreases monotonically. "max" uses the epigraph: minimise s subject to CRB_t / f_0 <= s. For one target
every aggregate is the same and the CRB decreases in the illumination zeta (Proposition 1), so T = 1 maximises zeta
(a quadratic) instead and needs no ``sensing``: by the Lagrange dual in the C CU multipliers
(:func:`illumination_dual`, projected Newton), whose duality gap certifies the beams globally optimal (for one
target whenever C <= 2, the relaxation being tight); slots it does not certify go to the SQP.

Guarantee: every answer is feasible and at least as good as silent UAVs and as every start point. For T >= 2 each
start converges to a first-order stationary (KKT) point of the non-convex problem. It is a local method: the starts
of :func:`start_points` plus the best of many random feasible points (:func:`_sampled_starts`) guard against poor
local minima (the tests and ``benchmarks/multi_target.py`` measure the gap to a multi-start optimiser). For T = 1
the answer is the global optimum (to a relative duality gap of 1e-10) wherever the dual certifies it.
"""

from __future__ import annotations

import warnings

import numpy as np

from marl_isac.beamforming.base import (
    CRB_OBJECTIVES,
    NO_SENSING,
    STATUS_FALLBACK,
    STATUS_INFEASIBLE,
    STATUS_OK,
    STATUS_SILENT,
    WARM_STARTS,
    BeamformerBase,
    BeamformerResult,
    SensingCSI,
    SlotCSI,
    crb_objective,
)
from marl_isac.beamforming.nullspace import project
from marl_isac.beamforming.reduced import Reduced, reduce_slots
from marl_isac.beamforming.sqp import AGGREGATES, ReducedProblem, sqp_solve
from marl_isac.physics.crb import EchoModel, crb_of, echo_model

_SLACK = 1e-11
_CHUNK = 2048  # CRB evaluations per numpy batch in _sampled_starts: the FIMs stay in cache


# ---------------------------------------------------------------------------------------------------- start points
def _scale_inside(red: Reduced, z: np.ndarray, margin: float = 0.5) -> np.ndarray:
    """z (N, S, K, r) scaled per UAV to ||z_k||^2 = margin P_um,k, then jointly to interference <= margin I_c."""
    norm = np.linalg.norm(z, axis=-1, keepdims=True)
    p = red.p_max[:, None, :, None]
    z = z * np.sqrt(margin * p) / np.where(norm > 0, norm, 1.0)
    interf = np.sum(np.abs(np.einsum("nkcr,nskr->nskc", red.h, z)) ** 2, axis=-2)  # (N, S, C)
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.where(interf > 0, margin * red.budget[:, None, :] / interf, np.inf)
    s = np.minimum(1.0, np.min(ratio, axis=-1, initial=np.inf))
    return z * np.sqrt(s)[..., None, None]


def _zero_forcing(red: Reduced, z: np.ndarray, cus: np.ndarray) -> np.ndarray:
    """z (N, S, K, r) with each UAV's components along the channels h_kc of the CUs in ``cus`` (C,) bool removed
    (no interference at those CUs); where nothing is left the direction is kept."""
    h = red.h[:, :, cus, :]  # (N, K, C', r)
    if h.shape[2] == 0:
        return z
    gram = np.einsum("nkcr,nkdr->nkcd", h, np.conj(h))
    lam, vec = np.linalg.eigh(gram)
    keep = lam > 1e-12 * np.max(lam, axis=-1, keepdims=True) + 1e-300
    scale = keep / np.sqrt(np.where(keep, lam, 1.0))
    basis = np.einsum("nkcd,nkcr->nkdr", vec, np.conj(h)) * scale[..., None]  # orthonormal rows spanning the h_kc^H
    zf = z - np.einsum("nkdr,nskd->nskr", basis, np.einsum("nkdq,nskq->nskd", np.conj(basis), z))
    left = np.linalg.norm(zf, axis=-1, keepdims=True) > 1e-9 * np.linalg.norm(z, axis=-1, keepdims=True)
    return np.where(left, zf, z)


def start_points(red: Reduced, n_random: int, rng: np.random.Generator) -> np.ndarray:
    """Feasible starts (N, 2 + n_random, K, r) on the boundary of the feasible set (each at full power, then scaled
    jointly to the CUs' budgets by :func:`_scale_inside`): every UAV toward the sum of the targets,
    sum_t E_k[t]^H / ||E_k[t]||, once zero-forcing toward all CUs (:func:`_zero_forcing`) and once as it is; and
    ``n_random`` complex Gaussian directions. (The first-order best direction at silence is no start: at Z = 0
    the CRBs' gradient in Z can be zero or even positive, the gain being second order. Starts toward each target
    alone and with other relative echo phases did not change any result on 500 slots, so they are not used.)"""
    n_, k, t, r = red.shape
    each = np.conj(np.swapaxes(red.e, 1, 2))  # (N, T, K, r): maximises |c_kt|
    norm = np.linalg.norm(each, axis=-1, keepdims=True)
    both = np.sum(each / np.where(norm > 0, norm, 1.0), axis=1, keepdims=True)
    everyone = np.ones(red.h.shape[2], dtype=bool)
    rand = rng.standard_normal((n_, n_random, k, r)) + 1j * rng.standard_normal((n_, n_random, k, r))
    z = np.concatenate([_zero_forcing(red, both, everyone), both, rand], axis=1)
    dead = np.linalg.norm(z, axis=-1, keepdims=True) <= 1e-300
    z = np.where(dead, 1.0 + 0j, z) * red.useful[:, None, :, None]
    return _scale_inside(red, z, margin=1.0)


def assignment_starts(red: Reduced, cap: int) -> np.ndarray:
    """Starts (N, S, K, r) that point every UAV at one target alone (E_k[t]^H, the direction of its largest echo
    from t): all T^K assignments where there are at most ``cap`` of them, else the T in which every UAV points at
    the same target and, if K T <= ``cap``, the K T in which one UAV points at one target and the others at the
    sum of the targets;
    each once as it is and once zero-forcing toward every CU, at full power scaled into the CUs' budgets. (A UAV
    serving one target or sharing its power between two are different local optima: the AN's gain in the CRB is
    convex in the illumination at low echo SNR.)"""
    n_, k, t, r = red.shape
    each = np.conj(red.e)  # (N, K, T, r)
    if t**k <= cap:
        plans = np.array(list(np.ndindex(*(t,) * k)), dtype=int).reshape(-1, k)  # (T^K, K): UAV i -> target
    else:
        plans = np.repeat(np.arange(t)[:, None], k, axis=1)  # every UAV at target t
        if k * t <= cap:  # one UAV at one target, the others at the sum (target index t)
            single = np.full((k * t, k), t)
            single[np.arange(k * t), np.repeat(np.arange(k), t)] = np.tile(np.arange(t), k)
            plans = np.concatenate([plans, single], axis=0)
    norm = np.linalg.norm(each, axis=-1, keepdims=True)
    both = np.sum(each / np.where(norm > 0, norm, 1.0), axis=2, keepdims=True)  # (N, K, 1, r)
    choices = np.concatenate([each, both], axis=2)  # (N, K, T + 1, r)
    z = choices[:, np.arange(k)[None, :], plans, :]  # (N, S, K, r)
    z = np.concatenate([z, _zero_forcing(red, z, np.ones(red.h.shape[2], dtype=bool))], axis=1)
    dead = np.linalg.norm(z, axis=-1, keepdims=True) <= 1e-300
    z = np.where(dead, 1.0 + 0j, z) * red.useful[:, None, :, None]
    return _scale_inside(red, z, margin=1.0)


def _sampled_starts(red: Reduced, kind: str, echo: EchoModel, n: int, keep: int, rng) -> np.ndarray:
    """The ``keep`` best of ``n`` random feasible points (complex Gaussian directions at full power, scaled jointly
    to the CUs' budgets), by the objective itself: a cheap look at the whole feasible set. (N, keep, K, r)."""
    n_, k, t, r = red.shape
    raw = rng.standard_normal((n_, n, k, r)) + 1j * rng.standard_normal((n_, n, k, r))
    out = np.empty((n_, min(keep, n), k, r), dtype=complex)
    step = max(1, _CHUNK // max(n, 1))  # slots per chunk: the FIMs of ~_CHUNK points at a time stay in cache
    for lo in range(0, n_, step):
        sl = slice(lo, lo + step)
        z = _scale_inside(_take(red, np.arange(n_)[sl]), raw[sl], margin=1.0)
        c = (red.e[sl, None] @ z[..., None])[..., 0]  # (N'', n, K, T)
        zz = np.swapaxes(c, -1, -2) @ np.conj(c)
        crb = crb_of(echo.take(sl).lift(1), zz)
        best = np.argsort(AGGREGATES[kind](crb, axis=-1), axis=1)[:, :keep]
        out[sl] = np.take_along_axis(z, best[..., None, None], axis=1)
    return out


# ---------------------------------------------------------------------------------------------------- illumination
_DUAL_ITER = 60
_DUAL_TOL = 1e-13  # projected-gradient tolerance of the dual (the CUs' budgets normalised to 1)
_DUAL_GAP = 1e-10  # relative duality gap below which the dual's beams are certified optimal


def _dual_value(a: np.ndarray, b: np.ndarray, lam: np.ndarray) -> np.ndarray:
    """The dual function D (...,) of :func:`illumination_dual` at lam (..., C) (eigenvalues only)."""
    top = np.linalg.eigvalsh(a - np.einsum("...c,...kcij->...kij", lam, b))[..., -1]
    return np.sum(lam, axis=-1) + np.sum(np.maximum(top, 0.0), axis=-1)


def _dual_parts(a: np.ndarray, b: np.ndarray, lam: np.ndarray, hessian: bool) -> tuple[np.ndarray, ...]:
    """Value D (N,), gradient (N, C), Hessian (N, C, C) (if ``hessian``) of the dual function of the illumination
    problem at lam (N, C) >= 0, and each UAV's top eigenpair (sigma (N, K), v (N, K, r)); see
    :func:`illumination_dual` for a (N, K, r, r) and b (N, K, C, r, r)."""
    m = a - np.einsum("nc,nkcij->nkij", lam, b)
    mu, u = np.linalg.eigh(m)
    sigma, v = mu[..., -1], u[..., :, -1]  # (N, K), (N, K, r)
    on = sigma > 0
    bv = np.einsum("nkcij,nkj->nkci", b, v)  # B_c v
    quad = np.real(np.einsum("nki,nkci->nkc", np.conj(v), bv))  # v^H B_c v
    value = np.sum(lam, axis=-1) + np.sum(np.where(on, sigma, 0.0), axis=-1)
    grad = 1.0 - np.sum(np.where(on[..., None], quad, 0.0), axis=1)
    if not hessian:
        return value, grad, None, sigma, v
    # d^2 sigma / dlam_c dlam_d = 2 sum_j Re[(v^H B_c u_j)(u_j^H B_d v)] / (sigma - mu_j): sigma is simple where > 0
    # (a rank-T' matrix minus a PSD one has at most T' positive eigenvalues; T' = 1 for one target)
    proj = np.einsum("nkij,nkci->nkjc", np.conj(u[..., :, :-1]), bv)  # (N, K, r-1, C): u_j^H B_c v
    gap = sigma[..., None] - mu[..., :-1]
    inv = np.where(on[..., None] & (gap > 0), 1.0 / np.where(gap > 0, gap, 1.0), 0.0)
    hess = 2.0 * np.real(np.einsum("nkjc,nkjd,nkj->ncd", np.conj(proj), proj, inv))
    return value, grad, hess, sigma, v


def illumination_dual(red: Reduced) -> tuple[np.ndarray, np.ndarray]:
    """The summed illumination's maximum by its Lagrange dual; returns z (N, K, r) and a mask (N,) of the slots
    where the duality gap certifies z globally optimal.

    With u_k = z_k / sqrt(P_um,k), A_k = P_um,k E_k^H E_k / s and B_kc = P_um,k h_kc^H h_kc / I_c, the problem
    max sum_k u_k^H A_k u_k s.t. ||u_k|| <= 1, sum_k u_k^H B_kc u_k <= 1 has the dual
    D(lam) = sum_c lam_c + sum_k max(0, lambda_max(A_k - sum_c lam_c B_kc)), lam >= 0 (convex, smooth where every
    top eigenvalue is positive: then it is simple for one target). D is minimised by projected Newton steps with
    an Armijo search (the Hessian from eigenvalue perturbation); the primal candidate is every UAV at full power
    along its top eigenvector, scaled into the CUs' budgets. Weak duality makes D an upper bound of the
    illumination, so a relative gap D - f below 1e-10 certifies z (the relaxation (14) is then tight; for one
    target it is whenever C <= 2: a rank-reduction of the separable SDP with K + C constraints gives
    sum_k rank(W_k)^2 <= K + C). Slots not certified go to the SQP (:func:`solve_reduced`)."""
    n_, k, t, r = red.shape
    c = red.h.shape[2]
    e = red.e
    p = red.p_max
    ata = np.einsum("nkti,nktj->nkij", np.conj(e), e) * p[..., None, None]
    scale = np.max(np.real(np.einsum("nkii->nk", ata)), axis=-1)
    scale = np.where(scale > 0, scale, 1.0)
    a = ata / scale[:, None, None, None]
    b = np.einsum("nkci,nkcj->nkcij", np.conj(red.h), red.h) * (p[..., None] / red.budget[:, None, :])[..., None, None]
    lam = np.zeros((n_, c))
    live = np.ones(n_, dtype=bool)
    steps = 0.5 ** np.arange(0, 30)
    for _ in range(_DUAL_ITER):
        rows = np.flatnonzero(live)
        if rows.size == 0:
            break
        ar, br, lr = a[rows], b[rows], lam[rows]
        value, grad, hess, _, _ = _dual_parts(ar, br, lr, True)
        free = (lr > 0) | (grad < 0)
        done = np.all(np.where(free, np.abs(grad), 0.0) <= _DUAL_TOL, axis=-1)
        both = free[:, :, None] & free[:, None, :]
        eye = np.eye(c, dtype=bool)[None]
        size = np.max(np.abs(hess), axis=(-2, -1), initial=0.0)[:, None, None] + 1e-300
        mat = np.where(both, hess, 0.0) + np.where(eye & ~both, 1.0, 0.0) + 1e-14 * size * eye
        d = -np.linalg.solve(mat, np.where(free, grad, 0.0)[..., None])[..., 0]
        done |= np.max(np.abs(d), axis=-1) <= 1e-15 * np.max(lr, axis=-1)  # at the rounding floor of lam
        # Armijo with a rounding allowance: near the minimum the decrease (~ grad^2 / Hessian) is below the
        # resolution of D (1e-13 relative: eigh and eigvalsh round differently), and the Newton steps are then
        # taken on the gradient alone (quadratic convergence);
        # the full step first, the halvings only where it fails
        new = lr.copy()
        hit = np.zeros(rows.size, dtype=bool)
        todo = np.flatnonzero(~done)
        for grid in (steps[:1], steps[1:]):
            if todo.size == 0:
                break
            trial = np.maximum(lr[todo, None, :] + grid[None, :, None] * d[todo, None, :], 0.0)  # (N'', S, C)
            v_trial = _dual_value(ar[todo, None], br[todo, None], trial)  # (N'', S)
            slack = 1e-4 * np.einsum("nc,nsc->ns", grad[todo], trial - lr[todo, None, :])
            armijo = v_trial <= value[todo, None] + slack + 1e-13 * np.abs(value[todo])[:, None]
            first = np.argmax(armijo, axis=1)
            ok = armijo[np.arange(todo.size), first]
            new[todo] = np.where(ok[:, None], trial[np.arange(todo.size), first], lr[todo])
            hit[todo] = ok
            todo = todo[~ok]
        hit &= np.any(new != lr, axis=-1)
        lam[rows] = new
        live[rows[~hit]] = False
    value, _, _, sigma, v = _dual_parts(a, b, lam, False)
    z = np.where((sigma > 0)[..., None], v * np.sqrt(p)[..., None], 0.0)
    z = _scale_inside(red, z[:, None], margin=1.0)[:, 0]  # full power, then jointly into the CUs' budgets
    f = np.sum(np.abs(np.einsum("nktr,nkr->nkt", e, z)) ** 2, axis=(-2, -1)) / scale
    certified = np.isfinite(value) & np.isfinite(f) & (value - f <= _DUAL_GAP * np.maximum(value, 1e-300))
    return z, certified


# ---------------------------------------------------------------------------------------------------- the solve
def _take(red: Reduced, idx: np.ndarray) -> Reduced:
    return Reduced(*(getattr(red, f)[idx] for f in Reduced.__dataclass_fields__))


def solve_reduced(
    red: Reduced,
    kind: str,
    sensing: EchoModel | None,
    n_random: int = 1,
    seed: int = 0,
    tol: float = 1e-10,
    starts: np.ndarray | None = None,
    default_starts: bool = True,
    n_sample: int = 0,
    n_keep: int = 2,
    n_assign: int = 0,
) -> tuple[np.ndarray, np.ndarray]:
    """Best coordinates z (N, K, r) over all starts and silence, and the objective value (N,) (rad^2, or minus the
    illumination in W for kind = "illumination"). ``sensing``: the BS side of the N slots (:class:`EchoModel`);
    ``starts`` (N, S', K, r) extra start coordinates (made feasible first), ``default_starts`` adds those of
    :func:`start_points`, the ``n_keep`` best of ``n_sample`` random feasible points (:func:`_sampled_starts`) and,
    for a CRB objective, :func:`assignment_starts` with at most ``n_assign`` assignments enumerated (0: none)."""
    if kind == "illumination" and default_starts and starts is None:
        z_dual, certified = illumination_dual(red)
        if np.all(certified):
            return z_dual, -np.sum(np.abs(np.einsum("nktr,nkr->nkt", red.e, z_dual)) ** 2, axis=(-2, -1))
        z = z_dual.copy()
        rest = np.flatnonzero(~certified)
        z[rest], _ = solve_reduced(_take(red, rest), kind, None, n_random, seed, tol, z_dual[rest, None], True)
        return z, -np.sum(np.abs(np.einsum("nktr,nkr->nkt", red.e, z)) ** 2, axis=(-2, -1))
    n_, k, t, r = red.shape
    rng = np.random.default_rng(seed)
    if kind != "illumination":
        crb0 = crb_of(sensing, np.zeros((n_, t, t), dtype=complex))
    parts = [start_points(red, n_random, rng)] if default_starts else []
    if default_starts and n_sample > 0 and kind != "illumination":
        parts.append(_sampled_starts(red, kind, sensing, n_sample, n_keep, rng))
    if default_starts and n_assign > 0 and kind != "illumination":
        parts.append(assignment_starts(red, n_assign))
    if starts is not None:
        parts.append(starts)
    z0 = np.concatenate(parts, axis=1)  # (N, S, K, r)
    n_s = z0.shape[1]
    idx = np.repeat(np.arange(n_), n_s)
    rep = _take(red, idx)
    prob = ReducedProblem(rep, kind, None if kind == "illumination" else sensing.take(idx))
    zf = z0.reshape(n_ * n_s, k, r)
    x0 = np.concatenate([zf.real.reshape(n_ * n_s, -1), zf.imag.reshape(n_ * n_s, -1)], axis=-1)
    raw = prob.crbs(x0)  # (N S, T')
    if kind == "illumination":
        start_val = -raw[:, 0]
    else:
        start_val = AGGREGATES[kind](raw, axis=-1)
    prob.scale = np.where(np.isfinite(start_val) & (np.abs(start_val) > 0), np.abs(start_val), 1.0)
    if prob.epi:
        x0 = np.concatenate([x0, np.zeros((x0.shape[0], 1))], axis=-1)
    x = sqp_solve(prob, x0, tol=tol)
    x[~np.all(np.isfinite(x), axis=-1)] = 0.0  # a numerical failure of one start: silence (never chosen if worse)
    z = prob.z_of(x[:, : 2 * prob.m]).reshape(n_, n_s, k, r)
    value = prob.value(x).reshape(n_, n_s)
    best = np.argmin(np.where(np.isfinite(value), value, np.inf), axis=1)
    z_best = z[np.arange(n_), best]
    v_best = value[np.arange(n_), best]
    if kind != "illumination":  # silence is a candidate too
        v_silent = AGGREGATES[kind](crb0, axis=-1)
        quiet = v_silent < v_best
        z_best = np.where(quiet[:, None, None], 0.0, z_best)
        v_best = np.where(quiet, v_silent, v_best)
    return z_best, v_best


# ---------------------------------------------------------------------------------------------------- beamformer
def polish_batch(csi: SlotCSI, w: np.ndarray) -> np.ndarray:
    """Strictly feasible copies of near-feasible beams w (N, K, L) of the flattened slots of ``csi``: re-projected
    onto the null spaces ((12c) to rounding), each UAV scaled to ||w_k||^2 <= P_um,k (12d), then all jointly to
    interference <= I_c + 1e-11 (I_c + sigma_c^2) for every CU (12b), as :func:`marl_isac.beamforming.sdr.polish`."""
    n_, k, ll = w.shape
    a_bs = np.reshape(csi.a_bs, (n_, k, ll))
    w = project(a_bs, np.asarray(w, dtype=complex))
    p_max = np.broadcast_to(np.asarray(csi.p_max, dtype=float), (*csi.batch_shape, k)).reshape(n_, k)
    power = np.sum(np.abs(w) ** 2, axis=-1)
    shrink = np.where(power > p_max, np.sqrt(p_max / np.where(power > 0, power, 1.0)) * (1.0 - 1e-15), 1.0)
    w = w * shrink[..., None]
    budget = np.reshape(csi.interference_budget(), (n_, -1))
    noise = np.broadcast_to(np.asarray(csi.noise_cu, dtype=float), csi.batch_shape).reshape(n_)
    allowed = budget + _SLACK * (budget + noise[:, None])
    h = np.reshape(csi.h_uc, (n_, k, -1, ll))
    interf = np.sum(np.abs(np.einsum("nkcl,nkl->nkc", h, w)) ** 2, axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.where(interf > allowed, allowed / interf, 1.0)
    worst = np.clip(np.min(ratio, axis=-1, initial=1.0), 0.0, 1.0)
    return w * np.sqrt(worst)[:, None, None]


def _flat_sensing(csi: SlotCSI, n_: int) -> EchoModel:
    if csi.sensing is None:
        raise ValueError(
            "SlotCSI.sensing = None: beamformer 'crb_fast' needs the BS side of the slot (SensingCSI) for T >= 2"
        )
    gram, phi = csi.sensing.echo_model
    t2 = gram.shape[-1]
    noise = np.broadcast_to(np.asarray(csi.sensing.noise, dtype=float), csi.batch_shape).reshape(n_)
    return echo_model(gram.reshape(n_, t2, t2), phi.reshape(n_, t2, -1), noise)


class CRBFastBeamformer(BeamformerBase):
    """``crb_fast``: the beams of all UAVs minimising the slot's CRB objective (module docstring), numpy only.

    ``objective``: "mean" | "max" | "sum" over the targets' CRBs (one target: the illumination zeta, maximised by
    the certified dual of :func:`illumination_dual`; for one CU the optimum of ``exact``). Starts (T >= 2, and
    slots the dual does not certify): the structured ones of :func:`start_points`, ``n_random`` random directions
    and the ``n_keep`` best of ``n_sample`` random feasible points; ``seed`` seeds them (per call, so answers are
    reproducible). A slot may carry leading batch axes (all solved at once);
    the result then has w (..., K, L) and status (..., K). A slot without ``sensing`` gets the summed illumination
    (one RuntimeWarning per instance). Statuses: "ok"; "silent" for a UAV that cannot reach
    any target; "infeasible" (all UAVs silent) where a CU is below gamma even without AN; "fallback" (MRT at the
    largest safe power, with a RuntimeWarning) where the solve produced non-finite numbers.
    """

    name = "crb_fast"
    warm_start = True

    def __init__(
        self,
        objective: str = "mean",
        n_random: int = 4,
        n_sample: int = 512,
        n_keep: int = 8,
        n_assign: int = 16,
        seed: int = 0,
        warm_start: bool = True,
        warm_starts: str = "structured",
    ) -> None:
        if objective not in CRB_OBJECTIVES:
            raise ValueError(f"objective = {objective!r}: unknown, must be one of {', '.join(CRB_OBJECTIVES)}")
        if warm_starts not in WARM_STARTS:
            raise ValueError(f"warm_starts = {warm_starts!r}: unknown, must be one of {', '.join(WARM_STARTS)}")
        for name, value in (("n_random", n_random), ("n_sample", n_sample), ("n_keep", n_keep), ("n_assign", n_assign)):
            if value < 0:
                raise ValueError(f"{name} = {value}: must be >= 0")
        self.objective = objective
        self.n_random = int(n_random)
        self.n_sample = int(n_sample)
        self.n_keep = int(n_keep)
        self.n_assign = int(n_assign)
        self.seed = int(seed)
        self.warm_start = bool(warm_start)  # the instance's declaration (a cold solve every slot when False)
        self.warm_starts = warm_starts
        self._warned_no_sensing = False

    def __call__(
        self, csi: SlotCSI, power: np.ndarray | None = None, warm: np.ndarray | None = None
    ) -> BeamformerResult:
        """Beams for this slot (or batch of slots); ``power`` is ignored. ``warm`` (..., K, L): the same slots'
        beams one slot before (the environment's warm start, T >= 2): where it is not all zero the SQP starts from
        it alone (:func:`solve_warm`), elsewhere from the full set of starts."""
        batch = csi.batch_shape
        n_ = int(np.prod(batch)) if batch else 1
        k, c, ll = csi.n_uavs, csi.n_cus, csi.n_antennas
        budget = np.reshape(csi.interference_budget(), (n_, c))
        feasible = np.all(budget >= 0, axis=-1)
        w = np.zeros((n_, k, ll), dtype=complex)
        status = np.full((n_, k), STATUS_INFEASIBLE, dtype=np.int8)
        rows = np.flatnonzero(feasible)
        if rows.size:
            prev = None if warm is None else np.reshape(np.asarray(warm, dtype=complex), (n_, k, ll))[rows]
            w_ok, st_ok = self._solve(csi, rows, n_, prev)
            w[rows], status[rows] = w_ok, st_ok
        if not batch:
            return BeamformerResult(w[0], status[0])
        return BeamformerResult(w.reshape(*batch, k, ll), status.reshape(*batch, k))

    def _solve(
        self, csi: SlotCSI, rows: np.ndarray, n_: int, warm: np.ndarray | None
    ) -> tuple[np.ndarray, np.ndarray]:
        t = csi.n_targets
        red = _take(reduce_slots(csi), rows)
        if t == 1 or csi.sensing is None:
            if t > 1 and not self._warned_no_sensing:
                warnings.warn(NO_SENSING.format(name=self.name, objective=self.objective), RuntimeWarning, 3)
                self._warned_no_sensing = True
            kind, sensing = "illumination", None
        else:
            kind, sensing = self.objective, _flat_sensing(csi, n_).take(rows)
        why = "non-finite beams"
        try:
            with np.errstate(all="ignore"):
                z = self._coordinates(red, kind, sensing, warm)
                w = red.beams(z)
        except np.linalg.LinAlgError as err:
            # numpy raises for the whole batch where one slot's matrix fails: solve slot by slot, so that only the
            # slots that fail on their own fall back (a slot's answer never depends on the batch it is solved in)
            why = f"LinAlgError: {err}"
            w = np.full((rows.size, csi.n_uavs, csi.n_antennas), np.nan, dtype=complex)
            for i in range(rows.size):
                one = np.array([i])
                red_i = _take(red, one)
                try:
                    with np.errstate(all="ignore"):
                        z_i = self._coordinates(red_i, kind, None if sensing is None else sensing.take(one),
                                                None if warm is None else warm[one])
                    w[i] = red_i.beams(z_i)[0]
                except np.linalg.LinAlgError:
                    pass  # this slot's own failure: MRT below
        flat = _flatten(csi, n_)
        sub = _rows(flat, rows)
        status = np.where(red.useful, STATUS_OK, STATUS_SILENT).astype(np.int8)
        bad = ~np.all(np.isfinite(w), axis=(-2, -1))
        if np.any(bad):
            from marl_isac.beamforming.mrt import MRTBeamformer

            warnings.warn(f"crb_fast: {why} in {int(bad.sum())} slot(s); falling back to MRT", RuntimeWarning, 3)
            mrt = MRTBeamformer()
            for i in np.flatnonzero(bad):
                w[i] = mrt(_row(flat, rows[i])).w
                status[i] = STATUS_FALLBACK
        w = polish_batch(sub, w * red.useful[..., None])
        return w, status


    def _coordinates(
        self, red: Reduced, kind: str, sensing: EchoModel | None, warm: np.ndarray | None
    ) -> np.ndarray:
        """The solution z (N, K, r): warm-started (:func:`solve_warm`) where ``warm`` (N, K, L) has a beam and the
        objective is a CRB, from every start elsewhere (each slot's answer depends on its own data alone)."""
        cold = np.arange(red.shape[0])
        z = np.zeros(red.shape[:2] + red.shape[3:], dtype=complex)
        if warm is not None and kind != "illumination":
            z_warm = np.einsum("nkrl,nkl->nkr", np.conj(red.basis), warm)
            has = np.any(z_warm != 0, axis=(-2, -1))
            hot = np.flatnonzero(has)
            if hot.size:
                z[hot] = solve_warm(_take(red, hot), kind, sensing.take(hot), z_warm[hot], self.warm_starts,
                                    self.n_assign)
            cold = np.flatnonzero(~has)
        if cold.size:
            z[cold], _ = solve_reduced(
                _take(red, cold), kind, None if sensing is None else sensing.take(cold), self.n_random, self.seed,
                n_sample=self.n_sample, n_keep=self.n_keep, n_assign=self.n_assign,
            )  # fmt: skip
        return z


def solve_warm(
    red: Reduced, kind: str, sensing: EchoModel, z_warm: np.ndarray, extra: str = "structured", n_assign: int = 16
) -> np.ndarray:
    """The SQP of :func:`solve_reduced` from the previous slot's beams z_warm (N, K, r) in this slot's basis,
    re-fitted to this slot's CU budgets (:func:`rebudget`), and the starts :data:`WARM_STARTS` names by ``extra``:
    "none", "structured" (also the two deterministic starts of :func:`start_points`: every UAV toward the sum of
    the targets, zero-forcing toward the CUs or not) or "assignments" (also :func:`assignment_starts` with at most
    ``n_assign`` plans); silence is still a candidate. Returns z (N, K, r). Measured against cold solves along
    straight-line episodes (docs/beamforming.md): "none" leaves 1.6-9 % of the slots more than 0.01 % worse,
    "structured" 0-2 % (time averages within 3e-5), "assignments" none."""
    starts = [rebudget(red, z_warm)[:, None]]
    if extra in ("structured", "assignments"):
        starts.append(start_points(red, 0, np.random.default_rng(0)))
    if extra == "assignments":
        starts.append(assignment_starts(red, n_assign))
    z, _ = solve_reduced(red, kind, sensing, starts=np.concatenate(starts, axis=1), default_starts=False)
    return z


def rebudget(red: Reduced, z: np.ndarray) -> np.ndarray:
    """z (N, K, r) with each CU's interference amplitudes h_kc z_k scaled down to that CU's budget (a CU whose
    interference sum_k |h_kc z_k|^2 exceeds I_c: by sqrt(I_c / interference)) and every echo E_k z_k kept: the
    minimum-norm change of each z_k doing both. The fading of the BS-CU channels is drawn afresh each slot, so the
    previous slot's beams meet the old budgets; scaled jointly into the new ones they lose echo on every CU's
    account (from this start the SQP needs ~10 % fewer iterations, measured on random two-target episodes)."""
    d = np.einsum("nkcr,nkr->nkc", red.h, z)
    interf = np.sum(d.real**2 + d.imag**2, axis=1)  # (N, C)
    shrink = np.sqrt(np.minimum(1.0, red.budget / np.maximum(interf, 1e-300)))
    rows = np.concatenate([red.e, red.h], axis=2)  # (N, K, T + C, r): z_k -> (echo, interference amplitudes)
    change = np.concatenate([np.zeros(red.e.shape[:3], dtype=complex), d * (shrink[:, None, :] - 1.0)], axis=2)
    return z + (np.linalg.pinv(rows) @ change[..., None])[..., 0]


def _flatten(csi: SlotCSI, n_: int) -> SlotCSI:
    """The slot with its batch axes merged into one leading axis N (N = 1 for an unbatched slot)."""
    k, t, c, ll = csi.n_uavs, csi.n_targets, csi.n_cus, csi.n_antennas
    batch = csi.batch_shape

    def flat(x: object, tail: tuple[int, ...]) -> np.ndarray:
        return np.broadcast_to(np.asarray(x), (*batch, *tail)).reshape(n_, *tail)

    sensing = None
    if csi.sensing is not None:
        s = csi.sensing
        sensing = SensingCSI(
            flat(s.sin_theta_bs, (t,)), flat(s.alpha_bs, (t,)), flat(s.w_b, (s.n_bs,)), flat(s.noise, ())
        )
    return SlotCSI(
        flat(csi.a_target, (k, t, ll)), flat(csi.alpha_us, (k, t)), flat(csi.a_bs, (k, ll)), flat(csi.h_uc, (k, c, ll)),
        flat(csi.signal_cu, (c,)), flat(csi.noise_cu, ()), flat(csi.gamma, ()), flat(csi.p_max, (k,)), sensing,
    )  # fmt: skip


def _rows(csi: SlotCSI, rows: np.ndarray) -> SlotCSI:
    """Rows of a flattened slot (still batched)."""
    s = csi.sensing
    sensing = None if s is None else SensingCSI(s.sin_theta_bs[rows], s.alpha_bs[rows], s.w_b[rows], s.noise[rows])
    return SlotCSI(
        csi.a_target[rows], csi.alpha_us[rows], csi.a_bs[rows], csi.h_uc[rows], csi.signal_cu[rows],
        csi.noise_cu[rows], csi.gamma[rows], csi.p_max[rows], sensing,
    )  # fmt: skip


def _row(csi: SlotCSI, i: int) -> SlotCSI:
    """One row of a flattened slot, unbatched."""
    s = csi.sensing
    sensing = None if s is None else SensingCSI(s.sin_theta_bs[i], s.alpha_bs[i], s.w_b[i], float(s.noise[i]))
    return SlotCSI(
        csi.a_target[i], csi.alpha_us[i], csi.a_bs[i], csi.h_uc[i], csi.signal_cu[i], float(csi.noise_cu[i]),
        float(csi.gamma[i]), csi.p_max[i], sensing,
    )  # fmt: skip


def refine_beams(csi: SlotCSI, w: np.ndarray, objective: str, seed: int = 0, with_starts: bool = True) -> np.ndarray:
    """The SQP of :func:`sqp_solve` started from each of the beams w (S, K, L) (or one (K, L)) of one slot (T >= 2,
    ``sensing`` given), and with ``with_starts`` also from the start points of :class:`CRBFastBeamformer`; the best
    result, never worse than the best of w (the projection onto the reduced basis keeps a beam's objective;
    silence is also a candidate). Returns (K, L)."""
    w = np.asarray(w, dtype=complex)
    if w.ndim == 2:
        w = w[None]
    red = reduce_slots(csi)
    z = np.einsum("nkrl,skl->nskr", np.conj(red.basis), w)  # (1, S, K, r)
    with np.errstate(all="ignore"):
        zb, _ = solve_reduced(
            red, objective, _flat_sensing(csi, 1), seed=seed, starts=z, default_starts=with_starts,
            n_sample=256 if with_starts else 0,
        )  # fmt: skip
    out = red.beams(zb)[0]
    start = w[int(np.argmin(np.atleast_1d(crb_objective(csi, w, objective))))]
    if not np.all(np.isfinite(out)):
        return start
    return out if crb_objective(csi, out, objective) <= crb_objective(csi, start, objective) else start
