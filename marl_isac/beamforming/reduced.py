"""The beam problem (12) with a CRB objective, in the reduced basis span{P_k a_kt, P_k H_uc,kc^H}, batched.

Every per-target CRB depends on the UAV beams only through a_kt^H w_k (t = 1..T), the constraints only through
H_uc,kc w_k and ||w_k||^2, and w_k lies in range(P_k) (P_k the null-space projector (9) of a_t(theta_bu,k)). The
orthogonal projection of w_k onto S_k = span{P_k a_kt, P_k H_uc,kc^H} keeps every a_kt^H w_k = (P_k a_kt)^H w_k and
every H_uc,kc w_k and does not increase ||w_k||, so an optimum lies in S_k (dimension r_k <= T + C): writing
w_k = sum_j z_kj q_kj with q_k an orthonormal basis of S_k turns (12) into a problem in z (N, K, r) with

    c_k = E_k z_k (E_k = diag(alpha_us,k) [a_kt^H q_kj]_tj, T x r),  Z = sum_k c_k c_k^H,
    power ||z_k||^2 <= P_um,k (12d),  interference sum_k |h_kc z_k|^2 <= I_c (12b) (h_kc = [H_uc,kc q_kj]_j),

and (12c) holding by construction. A CU whose budget I_c is zero (to rounding) allows no interference at all: its
channel directions are removed from the basis instead (the constraint then holds exactly). Everything here has a
leading batch axis N.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from marl_isac.beamforming.base import SlotCSI
from marl_isac.beamforming.nullspace import project, project_accurate

_RANK_TOL = 1e-12  # directions below this fraction of the largest Gram eigenvalue (of unit vectors) are dropped
_EPS = float(np.finfo(float).eps)
_SKEW_SHOWS = 1e-24  # (eps / lam)^2 (1 + P ||h||^2 / I) above which the basis gets its correction (errors ~1e-12)
_ZERO_BUDGET = 1e-12  # I_c below this fraction of the full-power interference: treated as "no interference"


@dataclass
class Reduced:
    """N slots in the reduced basis (module docstring); r = T + C padded with zero columns where S_k is smaller."""

    basis: np.ndarray  # (N, K, r, L): rows q_kj, w_k = sum_j z_kj q_kj
    e: np.ndarray  # (N, K, T, r): c_k = E_k z_k
    h: np.ndarray  # (N, K, C, r): interference rows (zero for CUs removed from the basis)
    p_max: np.ndarray  # (N, K) W
    budget: np.ndarray  # (N, C) W, > 0 where the constraint is kept, 1 where it is dropped
    useful: np.ndarray  # (N, K) bool: the UAV can reach some target at all
    weight: np.ndarray  # (N, K, T): |alpha_us|^2 ||P a_kt||^2 P_um, what each UAV alone could illuminate

    @property
    def shape(self) -> tuple[int, int, int, int]:
        """(N, K, T, r)."""
        n, k, t, r = self.e.shape
        return n, k, t, r

    def beams(self, z: np.ndarray) -> np.ndarray:
        """w (N, K, L) of the coordinates z (N, K, r)."""
        return np.einsum("nkr,nkrl->nkl", z, self.basis)


def reduce_slots(csi: SlotCSI) -> Reduced:
    """The reduced problem of a (batched) slot; ``csi`` arrays (..., K, T, L) are flattened to N = prod(...)."""
    batch = csi.batch_shape
    n = int(np.prod(batch)) if batch else 1
    k, t, c, ll = csi.n_uavs, csi.n_targets, csi.n_cus, csi.n_antennas
    a_bs = np.reshape(csi.a_bs, (n, k, ll))
    a_t = np.reshape(csi.a_target, (n, k, t, ll))
    h_uc = np.reshape(csi.h_uc, (n, k, c, ll))
    alpha = np.reshape(np.asarray(csi.alpha_us, dtype=complex), (n, k, t))
    p_max = np.broadcast_to(np.asarray(csi.p_max, dtype=float), (*batch, k)).reshape(n, k)
    budget = np.reshape(csi.interference_budget(), (n, c))

    # accurate to their own size (project_accurate): one pass leaves eps ||a_t|| along a_t(theta_bu), which the
    # normalisation below amplifies where a target or CU is seen close to the BS direction
    a_p, _ = project_accurate(a_bs, a_t)  # (N, K, T, L)
    b_p, _ = project_accurate(a_bs, np.conj(h_uc))  # (N, K, C, L): P H_uc^H
    spend = np.sum(p_max[:, :, None] * np.sum(np.abs(b_p) ** 2, axis=-1), axis=1)  # (N, C) full-power interference
    zero = budget <= _ZERO_BUDGET * spend  # no interference allowed (or none possible)
    # remove the channel directions of zero-budget CUs from every vector of the span (Gram-Schmidt over <= C vectors)
    stack = np.concatenate([a_p, b_p * ~zero[:, None, :, None]], axis=2)  # (N, K, T + C, L)
    b_p_in = b_p
    for j in range(c):
        v = b_p[:, :, j, :]
        nv = np.sum(np.abs(v) ** 2, axis=-1)
        use = zero[:, j][:, None] & (nv > 0)
        u = v / np.sqrt(np.where(nv > 0, nv, 1.0))[..., None]
        coef = np.einsum("nkl,nkil->nki", np.conj(u), stack)
        stack = stack - use[:, :, None, None] * coef[..., None] * u[:, :, None, :]
        b_p = b_p - use[:, :, None, None] * np.einsum("nkl,nkil->nki", np.conj(u), b_p)[..., None] * u[:, :, None, :]
    if c and zero.any():
        # what the removal leaves of a vector inside the removed span is rounding noise (eps ||v||, in any direction):
        # normalised below it would become a direction that does not exist (for L = 2 b_p is parallel to a_p, and
        # the noise normalised would illuminate the target through the CU's channel); such a remainder is dropped
        # by the rank rule of the Gram eigenvalues below, applied to it against the vector's size before removal
        before = np.sum(np.abs(np.concatenate([a_p, b_p_in * ~zero[:, None, :, None]], axis=2)) ** 2, axis=-1)
        left = np.sum(np.abs(stack) ** 2, axis=-1)
        stack = stack * (left > _RANK_TOL * before)[..., None]
    # unit vectors first: the CU channels are ~1e-3 of the steering vectors, and a direction of the span that only
    # a CU channel adds (what a tight SINR budget is about) must not fall under a tolerance set by the targets
    norms = np.linalg.norm(stack, axis=-1, keepdims=True)
    stack = stack / np.where(norms > 0, norms, 1.0)
    gram = np.einsum("nkil,nkjl->nkij", np.conj(stack), stack)
    lam, vec = np.linalg.eigh(gram)  # ascending
    top = lam[..., -1:]
    keep = lam > _RANK_TOL * np.where(top > 0, top, 1.0)
    scale = np.where(keep, 1.0 / np.sqrt(np.where(keep, lam, 1.0)), 0.0)
    basis = np.einsum("nkil,nkij->nkjl", stack, vec * scale[:, :, None, :])  # (N, K, r, L) orthonormal rows
    # ... to ~eps / lam only (lam the smallest kept eigenvalue, relative: small where the span's vectors are nearly
    # parallel, a target or CU close to another), and under a tight budget I the optimum's interference is off by
    # that times sqrt(P ||P h^H||^2 / I). Where the two would show above 1e-12, one symmetric (Loewdin) correction
    # q <- q - (G - I) q / 2 brings the skew to ~(eps / lam)^2, so that ||z|| is the beam's power and h z its
    # interference; projected first, since the scaling 1 / sqrt(lam) amplifies the rounding along a_t(theta_bu) as
    # well. Only those UAVs (a slot's basis does not depend on its batch, and the others cost nothing)
    lam_min = np.min(np.where(keep, lam, np.inf), axis=-1) / np.where(top[..., 0] > 0, top[..., 0], 1.0)  # (N, K)
    live = ~zero & (budget > 0)  # the CUs whose budget the beams must meet (N, C)
    tight = np.max(np.where(live[:, None, :], p_max[:, :, None] * np.sum(np.abs(b_p_in) ** 2, axis=-1)
                            / np.where(live, budget, 1.0)[:, None, :], 0.0), axis=-1, initial=0.0)  # (N, K)
    skewed = np.nonzero((_EPS / lam_min) ** 2 * (1.0 + tight) > _SKEW_SHOWS)
    if skewed[0].size:
        part = project(a_bs[skewed][:, None, :], basis[skewed])  # (M, r, L)
        skew = (part[:, :, None, :] * np.conj(part)[:, None, :, :]).sum(axis=-1) - keep[skewed][..., None] * np.eye(
            keep.shape[-1])
        basis[skewed] = part - 0.5 * (skew[..., None] * part[:, None, :, :]).sum(axis=-2)
    # a_kt^H q = (P a_kt)^H q for q in the null space; through P a_kt, the rounding the normalisation above amplified
    # along a_t(theta_bu) does not meet a_kt's large part along it (a target seen close to the BS direction)
    e = alpha[..., None] * np.einsum("nktl,nkrl->nktr", np.conj(a_p), basis)
    h = np.einsum("nkcl,nkrl->nkcr", h_uc, basis) * ~zero[:, None, :, None]
    norm_a = np.sum(np.abs(a_p) ** 2, axis=-1)
    weight = np.abs(alpha) ** 2 * norm_a * p_max[..., None]
    useful = (np.max(weight, axis=-1) > 1e-12 * np.max(weight, axis=(-2, -1), keepdims=True)[..., 0]) & (p_max > 0)
    return Reduced(basis, e, h, p_max, np.where(zero, 1.0, budget), useful, weight)
