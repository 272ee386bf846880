"""Cramer-Rao bounds on the target angles seen by the BS.

Two routes, which agree where both apply (tests/test_crb.py):
- :func:`crb_closed_form`, Proposition 1 / eq. (6), one target, any number of UAVs (zeta = sum_k zeta_k), batched;
- :func:`crb_slepian_bangs`, the Slepian-Bangs Fisher information of Appendix A, eq. (21), for T targets and K UAVs.
"""

from __future__ import annotations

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

    alpha_bs: BS-target-BS reflection magnitude; bs_gain: |a_t^H(theta_bs) w_b|^2 (W); zeta: UAV illumination
    (W, see :func:`illumination`); sin_theta_bs: direction cosine of the target at the BS array; noise: sigma_s^2
    (W). All broadcast together. Returns rad^2; infinite only if neither BS nor UAVs illuminate the target.
    """
    a2 = np.abs(np.asarray(alpha_bs, dtype=complex)) ** 2
    z = np.asarray(zeta, dtype=float)
    info = a2 * np.asarray(bs_gain, dtype=float) + z * z * n_bs / (noise + z * n_bs)
    fisher = 2.0 / noise * info * steering_derivative_norm_sq(sin_theta_bs, n_bs)
    with np.errstate(divide="ignore"):
        return 1.0 / fisher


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
    u = np.asarray(sin_theta_bs, dtype=float)
    alpha = np.asarray(alpha_bs, dtype=complex)
    w_b = np.asarray(w_b, dtype=complex)
    coupling = np.asarray(alpha_us, dtype=complex) * np.asarray(uav_gain, dtype=complex)  # (..., K, T)
    n_targets = u.shape[-1]
    a = steering_vector(u, n_bs)  # (..., T, M)
    da = steering_derivative(u, n_bs)
    bw = np.einsum("...tm,...m->...t", np.conj(a), w_b)  # a^H w_b
    dbw = np.einsum("...tm,...m->...t", np.conj(da), w_b)  # (da)^H w_b

    d_mu_theta = alpha[..., None] * (da * bw[..., None] + a * dbw[..., None])
    d_mu_re = a * bw[..., None]
    d_mu = np.concatenate([d_mu_theta, d_mu_re, 1j * d_mu_re], axis=-2)  # (..., 3T, M)

    g = np.einsum("...kt,...tm->...km", coupling, a)  # (..., K, M)
    dg = coupling[..., None] * da[..., None, :, :]  # (..., K, T, M): d g_k / d theta_t
    cov = np.einsum("...km,...kn->...mn", g, np.conj(g)) + noise * np.eye(n_bs)
    d_cov = np.einsum("...ktm,...kn->...tmn", dg, np.conj(g))
    d_cov = d_cov + np.conj(np.swapaxes(d_cov, -1, -2))  # (..., T, M, M)

    cov_inv = np.linalg.inv(cov)
    fim = 2.0 * np.real(np.einsum("...im,...mn,...jn->...ij", np.conj(d_mu), cov_inv, d_mu))
    x = np.einsum("...mn,...tnp->...tmp", cov_inv, d_cov)
    fim_cov = np.real(np.einsum("...imn,...jnm->...ij", x, x))
    fim[..., :n_targets, :n_targets] += fim_cov
    return fim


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
