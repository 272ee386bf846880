"""Cramer-Rao bounds on the target angles seen by the BS.

Two routes, which agree where both apply (tests/test_crb.py):
- :func:`crb_closed_form`, Proposition 1 / eq. (6), one target, any number of UAVs (zeta = sum_k zeta_k), batched;
- :func:`crb_slepian_bangs`, the Slepian-Bangs Fisher information of Appendix A, eq. (21), for T targets and K UAVs.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from marl_isac.physics.arrays import steering_derivative, steering_derivative_norm_sq, steering_vector
from marl_isac.physics.linalg import vsum


def illumination(alpha_us: ArrayLike, a_target: np.ndarray, w_u: np.ndarray) -> np.ndarray:
    """zeta = sum_k |alpha_us,k a_t^H(theta_us,k) w_u,k|^2 (Proposition 1), summed over the UAV axis.

    alpha_us: (..., K); a_target: (..., K, L) steering vectors toward the target; w_u: (..., K, L). Returns (...).
    """
    gain = np.abs(vsum(np.conj(a_target) * w_u)) ** 2
    return vsum(np.abs(np.asarray(alpha_us)) ** 2 * gain)


def crb_closed_form(
    alpha_bs: ArrayLike,
    bs_gain: ArrayLike,
    zeta: ArrayLike,
    sin_theta_bs: ArrayLike,
    n_bs: int,
    noise: float,
) -> np.ndarray:
    """CRB_bs = [2/sigma_s^2 (|alpha_bs|^2 |a^H w_b|^2 + zeta^2 M / (sigma_s^2 + zeta M)) ||da/dtheta||^2]^-1, eq. (6).

    alpha_bs: BS-target-BS reflection coefficient (its magnitude enters); bs_gain: |a_t^H(theta_bs) w_b|^2 (W);
    zeta: UAV illumination (W, see :func:`illumination`); sin_theta_bs: direction cosine of the target at the BS
    array; noise: sigma_s^2 (W). All broadcast together. Returns rad^2; infinite only if neither BS nor UAVs
    illuminate the target. Callers with a fixed target precompute the two geometry factors once and call
    :func:`crb_closed_form_terms`.
    """
    alpha_sq = np.abs(np.asarray(alpha_bs, dtype=complex)) ** 2
    return crb_closed_form_terms(alpha_sq, bs_gain, zeta, steering_derivative_norm_sq(sin_theta_bs, n_bs), n_bs, noise)


def crb_closed_form_terms(
    alpha_sq: ArrayLike, bs_gain: ArrayLike, zeta: ArrayLike, deriv_sq: ArrayLike, n_bs: int, noise: float
) -> np.ndarray:
    """Eq. (6) from |alpha_bs|^2 and ||da/dtheta||^2 (:func:`~marl_isac.physics.arrays.steering_derivative_norm_sq`)
    instead of alpha_bs and sin(theta_bs): the one place of the formula (see :func:`crb_closed_form`)."""
    z = np.asarray(zeta, dtype=float)
    info = alpha_sq * np.asarray(bs_gain, dtype=float) + z * z * n_bs / (noise + z * n_bs)
    fisher = 2.0 / noise * info * deriv_sq
    with np.errstate(divide="ignore"):
        return 1.0 / fisher


def crb_lower_bound(
    alpha_sq: ArrayLike, deriv_sq: ArrayLike, zeta_max: ArrayLike, n_bs: int, p_bs: float, noise: float
) -> np.ndarray:
    """A lower bound on each target's CRB over every BS beam of power P_bs and every UAV illumination up to
    ``zeta_max``, (T,) rad^2: what bounds the normalised log-CRB of the observations from below.

    alpha_sq (T,): |alpha_bs,t|^2; deriv_sq (T,): ||da/dtheta_t||^2 at the BS; zeta_max (T,): a bound on each
    target's UAV illumination, zeta_t <= sum_k |alpha_us,kt|^2 L P_k (|a^H w_k|^2 <= L ||w_k||^2), |alpha_us,kt| at
    UAV k's closest approach to target t; n_bs M; p_bs P_bs (W); noise sigma_s^2 (W).

    One target: eq. (6) at the largest BS gain |a^H w_b|^2 = M P_bs and zeta = zeta_max (the information grows with
    both), the exact minimum. T >= 2: CRB_t = [J^-1]_tt >= 1 / J_tt (J positive definite), and from (21) with
    C >= sigma^2 I, ||A||_2^2 <= T M and ||Z||_2 <= tr Z <= sum_t zeta_t:
    J_tt <= 2 ||d mu / d theta_t||^2 / sigma^2 + ||dC / d theta_t||_F^2 / sigma^4
    <= 8 |alpha_bs,t|^2 M P_bs ||da_t||^2 / sigma^2 + 4 T M ||da_t||^2 (sum_s zeta_s)^2 / sigma^4 (loose, finite).
    """
    a2, d2, z = (np.atleast_1d(np.asarray(x, dtype=float)) for x in (alpha_sq, deriv_sq, zeta_max))
    if a2.shape[-1] == 1:
        return np.asarray(crb_closed_form_terms(a2, n_bs * p_bs, z, d2, n_bs, noise), dtype=float)
    n_t = a2.shape[-1]
    total = np.sum(z, axis=-1, keepdims=True)
    j_tt = 8.0 * a2 * n_bs * p_bs * d2 / noise + 4.0 * n_t * n_bs * d2 * total**2 / noise**2
    return 1.0 / j_tt


def uav_echo_covariance(alpha_us: ArrayLike, uav_gain: ArrayLike) -> np.ndarray:
    """Z = sum_k c_k c_k^H, c_k = [alpha_us,kt a_t^H(theta_us,kt) w_u,k]_t: the UAV echo covariance in target space.

    alpha_us (..., K, T) complex reflection coefficients; uav_gain (..., K, T) complex array gains
    a_t^H(theta_us,kt) w_u,k. Returns the Hermitian PSD (..., T, T) in W (the AN symbols are CN(0, 1), independent
    across UAVs): the UAV part of the BS echo covariance is A Z A^H, A = [a(theta_1) .. a(theta_T)] at the BS.
    """
    c = np.asarray(alpha_us, dtype=complex) * np.asarray(uav_gain, dtype=complex)
    return np.einsum("...kt,...ks->...ts", c, np.conj(c))


def bs_echo_model(
    sin_theta_bs: ArrayLike, alpha_bs: ArrayLike, w_b: np.ndarray, n_bs: int
) -> tuple[np.ndarray, np.ndarray]:
    """The BS side of the FIM (21) in the basis V = [a(theta_1) .. a(theta_T), da_1 .. da_T] (M x 2T) of the echo.

    Every vector in the FIM lies in range(V): the mean derivatives d mu / d xi = V Phi and the covariance derivatives
    dC / d theta_t = V d_t V^H. With mu = sum_t alpha_bs,t a_t (a_t^H w_b) and xi = [theta_1..T, Re alpha_bs,1..T,
    Im alpha_bs,1..T]: d mu / d theta_t = alpha_bs,t (da_t (a_t^H w_b) + a_t (da_t^H w_b)),
    d mu / d Re alpha_bs,t = a_t (a_t^H w_b), d mu / d Im alpha_bs,t = j a_t (a_t^H w_b).

    Shapes (leading axes broadcast): sin_theta_bs (..., T); alpha_bs (..., T) complex; w_b (..., M). Returns
    (Gram = V^H V (..., 2T, 2T), Phi (..., 2T, 3T)); neither depends on the UAV beams.
    """
    u = np.asarray(sin_theta_bs, dtype=float)
    alpha = np.asarray(alpha_bs, dtype=complex)
    w_b = np.asarray(w_b, dtype=complex)
    n_t = u.shape[-1]
    rows = np.concatenate([steering_vector(u, n_bs), steering_derivative(u, n_bs)], axis=-2)  # (..., 2T, M) = V^T
    gram = np.einsum("...im,...jm->...ij", np.conj(rows), rows)
    proj = np.einsum("...im,...m->...i", np.conj(rows), w_b)  # [a_t^H w_b, da_t^H w_b]
    b, db = proj[..., :n_t], proj[..., n_t:]
    batch = np.broadcast_shapes(b.shape[:-1], alpha.shape[:-1])
    b, db, alpha = (np.broadcast_to(x, (*batch, n_t)) for x in (b, db, alpha))
    phi = np.zeros((*batch, 2 * n_t, 3 * n_t), dtype=complex)
    t = np.arange(n_t)
    phi[..., t, t] = alpha * db
    phi[..., n_t + t, t] = alpha * b
    phi[..., t, n_t + t] = b
    phi[..., t, 2 * n_t + t] = 1j * b
    return np.broadcast_to(gram, (*batch, 2 * n_t, 2 * n_t)), phi


def _echo_information(gram: np.ndarray, z: np.ndarray, noise: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
    """H = V^H C^-1 V (..., 2T, 2T) from :func:`bs_echo_model`'s Gram and Z (..., T, T), and the trace term
    [Re Tr(H d_t H d_s)]_ts (..., T, T) of the FIM's theta block.

    C = V diag(Z, 0) V^H + sigma^2 I gives C^-1 V = V (diag(Z, 0) Gram + sigma^2 I)^-1, hence
    H = Gram (diag(Z, 0) Gram + sigma^2 I)^-1. The matrix inverted is block upper triangular,
    [[A, Z G_12], [0, sigma^2 I]] with A = Z G_11 + sigma^2 I, so only X = A^-1 (T x T) is needed: H_11 = G_11 X,
    H_21 = G_21 X = H_12^H, H_22 = (G_22 - G_21 X Z G_12) / sigma^2. With d_t = u_t f_t^T + f_t u_t^H
    (u_t = [z_t; 0], f_t = [0; e_t]) the trace term is 2 Re(P o P^T + H_22 o W^T), P = H_21 Z, W = Z H_11 Z
    (o: elementwise).
    """
    n_t = z.shape[-1]
    noise = np.asarray(noise, dtype=float)[..., None, None]
    g11, g12, g21, g22 = gram[..., :n_t, :n_t], gram[..., :n_t, n_t:], gram[..., n_t:, :n_t], gram[..., n_t:, n_t:]
    x = np.linalg.inv(z @ g11 + noise * np.eye(n_t))
    h21 = g21 @ x
    h = np.empty((*np.broadcast_shapes(gram.shape[:-2], z.shape[:-2]), 2 * n_t, 2 * n_t), dtype=complex)
    h[..., :n_t, :n_t] = _hermitian_part(g11 @ x)
    h[..., n_t:, :n_t] = h21
    h[..., :n_t, n_t:] = np.conj(np.swapaxes(h21, -1, -2))
    h[..., n_t:, n_t:] = _hermitian_part(g22 - h21 @ z @ g12) / noise
    p = h21 @ z
    w = z @ h[..., :n_t, :n_t] @ z
    return h, 2.0 * np.real(p * np.swapaxes(p, -1, -2) + h[..., n_t:, n_t:] * np.swapaxes(w, -1, -2))


def _fim_reduced(gram: np.ndarray, phi: np.ndarray, z: np.ndarray, noise: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
    """FIM (..., 3T, 3T) from :func:`bs_echo_model` and Z (..., T, T); also H = V^H C^-1 V (..., 2T, 2T).

    J = 2 Re(Phi^H H Phi) + [Re Tr(H d_t H d_s)]_ts (theta block), H and the trace term from
    :func:`_echo_information`: eq. (21) exactly, for any M, at the cost of 2T x 2T algebra.
    """
    n_t = z.shape[-1]
    h, trace = _echo_information(gram, z, noise)
    fim = 2.0 * np.real(np.conj(np.swapaxes(phi, -1, -2)) @ (h @ phi))
    fim[..., :n_t, :n_t] += trace
    return fim, h


_G11_RCOND = 1e-10  # smallest eigenvalue of G_11 relative to its largest below which a slot is degenerate


@dataclass(frozen=True)
class EchoModel:
    """The beam-independent part of the per-target CRBs of a batch of slots (:func:`echo_model`), computed once per
    slot and reused for every Z a beamformer tries there.

    gram (..., 2T, 2T), phi (..., 2T, 3T): :func:`bs_echo_model`; noise (...): sigma_s^2 in W; mean_info
    (..., T, T): the mean term of the profiled theta information S (:func:`_theta_information`), independent of
    Z; degenerate (...) bool: G_11 = [a_s^H a_t] singular, where the profiling does not apply (the CRBs then come
    from the full 3T x 3T FIM). Every array has the same leading batch shape.
    """

    gram: np.ndarray
    phi: np.ndarray
    noise: np.ndarray
    mean_info: np.ndarray
    degenerate: np.ndarray

    def take(self, rows: np.ndarray | slice) -> EchoModel:
        """The slots ``rows`` of the leading axis."""
        return EchoModel(*(getattr(self, f)[rows] for f in _ECHO_FIELDS))

    def lift(self, extra: int) -> EchoModel:
        """The same slots with ``extra`` unit axes after the leading one, to broadcast against Z (N, S.., T, T)."""
        if extra == 0:
            return self
        return EchoModel(*(_lift(getattr(self, f), extra, core) for f, core in _ECHO_FIELDS.items()))


_ECHO_FIELDS = {"gram": 2, "phi": 2, "noise": 0, "mean_info": 2, "degenerate": 0}  # field -> trailing core axes


def _lift(x: np.ndarray, extra: int, core: int) -> np.ndarray:
    lead = x.shape[: x.ndim - core]
    return x.reshape(lead[:1] + (1,) * extra + lead[1:] + x.shape[x.ndim - core :])


def echo_model(gram: np.ndarray, phi: np.ndarray, noise: ArrayLike) -> EchoModel:
    """:class:`EchoModel` of slots with :func:`bs_echo_model`'s Gram (..., 2T, 2T) and Phi (..., 2T, 3T) and
    sigma_s^2 ``noise`` (...) W.

    In Phi the alpha columns are b_t e_t and j b_t e_t (b_t = a_t^H w_b, the first T rows only), so for b_t != 0
    (else alpha_bs,t is not identifiable and J singular) profiling them out removes from the mean term every
    component along the first T rows: 2 Re(Phi_t^H H Phi_t) becomes 2 Re(conj(f) f^T o H_s), with
    f_t = alpha_bs,t b_t = Phi[T + t, t] and H_s = H_22 - H_21 H_11^-1 H_12 = (G_22 - G_21 G_11^-1 G_12) / sigma^2
    (H^-1 = diag(Z, 0) + sigma^2 Gram^-1): independent of Z (the trace term, in J_tt only, carries all of Z).
    """
    n_t = gram.shape[-1] // 2
    g11, g12, g21, g22 = gram[..., :n_t, :n_t], gram[..., :n_t, n_t:], gram[..., n_t:, :n_t], gram[..., n_t:, n_t:]
    # G_11 is a Gram matrix (Hermitian, PSD): singular to working precision where its eigenvalues spread by > 1e10
    lam, vec = np.linalg.eigh(g11)
    bad = ~(lam[..., 0] > _G11_RCOND * lam[..., -1])
    inv_lam = np.where(bad[..., None], 0.0, 1.0 / np.where(bad[..., None], 1.0, lam))
    schur = g22 - (g21 @ vec) @ (inv_lam[..., :, None] * (np.conj(np.swapaxes(vec, -1, -2)) @ g12))
    t = np.arange(n_t)
    f = phi[..., n_t + t, t]  # (..., T)
    batch = np.broadcast_shapes(gram.shape[:-2], phi.shape[:-2], np.shape(noise))
    noise = np.broadcast_to(np.asarray(noise, dtype=float), batch)
    mean = 2.0 * np.real(np.conj(f)[..., :, None] * schur * f[..., None, :]) / noise[..., None, None]
    return EchoModel(
        np.broadcast_to(gram, (*batch, *gram.shape[-2:])), np.broadcast_to(phi, (*batch, *phi.shape[-2:])), noise,
        np.broadcast_to(mean, (*batch, n_t, n_t)), np.broadcast_to(bad, batch),
    )  # fmt: skip


def _theta_information(model: EchoModel, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The FIM's theta block with the reflection coefficients alpha_bs profiled out, S = J_tt - J_ta J_aa^-1 J_at
    (..., T, T) (so [S^-1]_tt = [J^-1]_tt, the CRBs): ``model.mean_info`` (:func:`echo_model`) plus the trace term
    of :func:`_echo_information`; also H (..., 2T, 2T). Not meaningful on ``model.degenerate`` slots."""
    h, trace = _echo_information(model.gram, z, model.noise)
    return model.mean_info + trace, h


def _profiled_crbs(model: EchoModel, z: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(S^-1 (..., T, T), CRBs (..., T), H, degenerate (...,)) from :func:`_theta_information`; the degenerate slots'
    CRBs from the full 3T x 3T FIM (:func:`_full_crbs`), their S^-1 the identity (not used)."""
    s, h = _theta_information(model, z)
    bad = np.broadcast_to(model.degenerate, s.shape[:-2])
    kappa = _inverse(np.where(bad[..., None, None], np.eye(s.shape[-1]), s))
    crb = np.diagonal(kappa, axis1=-2, axis2=-1).copy()
    if np.any(bad):
        crb[bad] = _full_crbs(model.gram, model.phi, z, model.noise, bad)
    return kappa, crb, h, bad


def _full_crbs(gram: np.ndarray, phi: np.ndarray, z: np.ndarray, noise: ArrayLike, rows: np.ndarray) -> np.ndarray:
    """[J^-1]_tt (N, T) of the full FIM for the degenerate slots ``rows`` (a boolean mask over the batch)."""
    n_t = z.shape[-1]
    batch = rows.shape
    g = np.broadcast_to(gram, (*batch, *gram.shape[-2:]))[rows]
    p = np.broadcast_to(phi, (*batch, *phi.shape[-2:]))[rows]
    zz = np.broadcast_to(z, (*batch, n_t, n_t))[rows]
    nn = np.broadcast_to(np.asarray(noise, dtype=float), batch)[rows]
    fim = _fim_reduced(g, p, zz, nn)[0]
    return np.diagonal(_inverse(fim), axis1=-2, axis2=-1)[..., :n_t]


def _hermitian_part(a: np.ndarray) -> np.ndarray:
    """(A + A^H) / 2 over the last two axes."""
    return 0.5 * (a + np.conj(np.swapaxes(a, -1, -2)))


def fisher_information_z(
    sin_theta_bs: ArrayLike, alpha_bs: ArrayLike, w_b: np.ndarray, z: np.ndarray, noise: ArrayLike, n_bs: int
) -> np.ndarray:
    """Slepian-Bangs FIM (Appendix A, eq. (21)) as a function of the UAV echo covariance Z (..., T, T) in W.

    Same model and unknowns as :func:`fisher_information` (which calls this), Z from :func:`uav_echo_covariance`.
    Returns the real (..., 3T, 3T) FIM. The per-target CRBs depend on the UAV beams only through Z.
    """
    gram, phi = bs_echo_model(sin_theta_bs, alpha_bs, w_b, n_bs)
    return _fim_reduced(gram, phi, np.asarray(z, dtype=complex), noise)[0]


def _inverse(fim: np.ndarray) -> np.ndarray:
    """J^-1 over a batch; where a J is singular (an angle the echo does not identify, or non-finite input) its
    inverse is set to +inf, so that CRB = inf there instead of one bad matrix failing the whole batch."""
    try:
        return np.linalg.inv(fim)
    except np.linalg.LinAlgError:
        flat = fim.reshape(-1, *fim.shape[-2:])
        out = np.full(flat.shape, np.inf)
        for i, mat in enumerate(flat):
            if np.all(np.isfinite(mat)):
                try:
                    out[i] = np.linalg.inv(mat)
                except np.linalg.LinAlgError:
                    pass
        return out.reshape(fim.shape)


def crb_reduced(gram: np.ndarray, phi: np.ndarray, z: np.ndarray, noise: ArrayLike) -> np.ndarray:
    """Per-target CRBs [J^-1]_tt (..., T) in rad^2 from :func:`bs_echo_model` and the UAV echo covariance Z, as
    [S^-1]_tt of the profiled theta block S of :func:`_theta_information` (T x T instead of 3T x 3T)."""
    return crb_of(echo_model(gram, phi, noise), z)


def crb_of(model: EchoModel, z: np.ndarray) -> np.ndarray:
    """:func:`crb_reduced` from a precomputed :class:`EchoModel` (its batch broadcasting against Z (..., T, T))."""
    return _profiled_crbs(model, np.asarray(z, dtype=complex))[1]


def crb_and_gradient_reduced(
    gram: np.ndarray, phi: np.ndarray, z: np.ndarray, noise: ArrayLike
) -> tuple[np.ndarray, np.ndarray]:
    """Per-target CRBs (..., T) and their gradients dCRB_t / dZ (..., T, T, T): :func:`crb_and_gradient_of` of
    :func:`echo_model` (gram, phi, noise)."""
    return crb_and_gradient_of(echo_model(gram, phi, noise), z)


def crb_and_gradient_of(model: EchoModel, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-target CRBs (..., T) and their gradients dCRB_t / dZ (..., T, T, T), from a precomputed
    :class:`EchoModel` (batch broadcasting against Z (..., T, T)).

    The gradient G_t is the Hermitian T x T matrix with d CRB_t = Tr(G_t dZ) for every Hermitian dZ. With
    K = J^-1, kappa_t = K[:T, t] (the t-th column of S^-1, :func:`_theta_information`), D_t = sum_s kappa_t,s d_s
    (reverse-mode differentiation of [J^-1]_tt through eq. (21)):
    G_t = herm(2 [H D_t H D_t H]_{:T,:T} - 4 diag(kappa_t) [H D_t H]_{T:,:T}). (The mean term's contribution
    2 (L k_t)(L k_t)^H, L = P0^H H Phi, vanishes: the alpha rows of J k_t = e_t give b_t^* (L k_t)_t = 0.) With
    D_t = U_t F^T + F U_t^H (U_t = [Z diag(kappa_t); 0], F = [0; I]) and A_t = H U_t:
    H D_t H = A_t H_{T:,:} + H_{:,T:} A_t^H and [H D_t H D_t H]_{:T,:T} = A_t[:T] [H D_t H]_{T:,:T}
    + H_12 U_t[:T]^H [H D_t H]_{:T,:T}.

    Degenerate slots (G_11 singular, :func:`_theta_information`): the CRBs of the full FIM and a zero gradient.
    """
    z = np.asarray(z, dtype=complex)
    n_t = z.shape[-1]
    kappa, crb, h, bad = _profiled_crbs(model, z)  # kappa symmetric: row t = kappa_t
    u = z[..., None, :, :] * kappa[..., :, None, :]  # (..., T, T, T): Z diag(kappa_t)
    a = h[..., None, :, :n_t] @ u  # (..., T, 2T, T)
    hdh = a @ h[..., None, n_t:, :] + h[..., None, :, n_t:] @ np.conj(np.swapaxes(a, -1, -2))
    low = hdh[..., n_t:, :n_t]
    grad = a[..., :n_t, :] @ low + h[..., None, :n_t, n_t:] @ (np.conj(np.swapaxes(u, -1, -2)) @ hdh[..., :n_t, :n_t])
    grad = _hermitian_part(2.0 * grad - 4.0 * kappa[..., :, :, None] * low)
    grad[bad] = 0.0
    return crb, grad


def fisher_information(
    sin_theta_bs: ArrayLike,
    alpha_bs: ArrayLike,
    w_b: np.ndarray,
    alpha_us: ArrayLike,
    uav_gain: ArrayLike,
    noise: float,
    n_bs: int,
) -> np.ndarray:
    """Slepian-Bangs FIM (Appendix A, eq. (21)) of y ~ CN(mu(xi), C(xi)) for T targets and K UAVs.

    Model (eq. (5) summed over targets): mu = sum_t alpha_bs,t a(theta_t) a^H(theta_t) w_b and
    C = sum_k g_k g_k^H + sigma_s^2 I with g_k = sum_t alpha_us,kt (a_t^H(theta_us,kt) w_u,k) a(theta_t).
    Unknowns xi = [theta_1..theta_T, Re alpha_bs,1..T, Im alpha_bs,1..T]; the UAV terms are known.

    Shapes (leading batch axes ``...`` broadcast): sin_theta_bs (..., T); alpha_bs (..., T) complex; w_b (..., M);
    alpha_us (..., K, T) complex; uav_gain (..., K, T) complex, the UAV array gains a_t^H(theta_us,kt) w_u,k.
    Returns the real (..., 3T, 3T) FIM.
    """
    z = uav_echo_covariance(alpha_us, uav_gain)
    return fisher_information_z(sin_theta_bs, alpha_bs, w_b, z, noise, n_bs)


def crb_slepian_bangs(
    sin_theta_bs: ArrayLike,
    alpha_bs: ArrayLike,
    w_b: np.ndarray,
    alpha_us: ArrayLike,
    uav_gain: ArrayLike,
    noise: float,
    n_bs: int,
) -> np.ndarray:
    """CRB of each target angle, [J^-1]_tt of :func:`fisher_information` (eq. (25)); shape (..., T), rad^2."""
    fim = fisher_information(sin_theta_bs, alpha_bs, w_b, alpha_us, uav_gain, noise, n_bs)
    n_targets = np.asarray(sin_theta_bs).shape[-1]
    return np.diagonal(np.linalg.inv(fim), axis1=-2, axis2=-1)[..., :n_targets].copy()
