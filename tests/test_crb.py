"""Tests of the CRB of the target angle at the BS: eq. (6) (Proposition 1) and the Slepian-Bangs FIM (Appendix A).

Reference values are computed independently in this file, straight from the signal model
y ~ CN(mu(xi), C(xi)) of eq. (5) (summed over targets and UAVs), never through the library's own helpers.
"""

from __future__ import annotations

import numpy as np
import pytest

from marl_isac.physics.crb import crb_closed_form, crb_slepian_bangs, fisher_information, illumination

# ----------------------------------------------------------------------------------------------------------------
# independent model helpers (written from the paper, not from marl_isac)


def _ula(theta: float, n: int) -> np.ndarray:
    """a(theta) = [e^{-j pi (n-1)/2 sin theta}, e^{-j pi (n-3)/2 sin theta}, ..., e^{j pi (n-1)/2 sin theta}]^T."""
    return np.array([np.exp(1j * np.pi * (2 * i - (n - 1)) / 2.0 * np.sin(theta)) for i in range(n)])


def _dula_norm_sq_numeric(theta: float, n: int, h: float = 1e-6) -> float:
    """||da/dtheta||^2 from a central finite difference of _ula."""
    da = (_ula(theta + h, n) - _ula(theta - h, n)) / (2 * h)
    return float(np.vdot(da, da).real)


def _crandn(rng: np.random.Generator, *shape: int) -> np.ndarray:
    return (rng.standard_normal(shape) + 1j * rng.standard_normal(shape)) / np.sqrt(2.0)


def _model_mean_cov(
    xi: np.ndarray, w_b: np.ndarray, coupling: np.ndarray, noise: float, m: int
) -> tuple[np.ndarray, np.ndarray]:
    """mu(xi), C(xi) of eq. (5) with T targets and K UAVs; xi = [theta_1..T, Re alpha_1..T, Im alpha_1..T].

    mu = sum_t alpha_t a(theta_t) a(theta_t)^H w_b (the BS echo),
    C = sigma^2 I + sum_k g_k g_k^H, g_k = sum_t c_kt a(theta_t) (UAV k's AN x_k ~ CN(0, 1) reflected by every
    target, c_kt = alpha_us,kt a_t^H(theta_us,kt) w_u,k known).
    """
    n_t = coupling.shape[1]
    thetas = xi[:n_t]
    alphas = xi[n_t : 2 * n_t] + 1j * xi[2 * n_t :]
    mu = np.zeros(m, dtype=complex)
    cov = noise * np.eye(m, dtype=complex)
    steer = [_ula(th, m) for th in thetas]
    for t in range(n_t):
        mu += alphas[t] * steer[t] * np.vdot(steer[t], w_b)
    for k in range(coupling.shape[0]):
        g = sum(coupling[k, t] * steer[t] for t in range(n_t))
        cov += np.outer(g, np.conj(g))
    return mu, cov


def _fim_finite_difference(
    xi: np.ndarray, w_b: np.ndarray, coupling: np.ndarray, noise: float, m: int, h: float = 1e-6
) -> np.ndarray:
    """J_ij = 2 Re(dmu_i^H C^-1 dmu_j) + Tr(C^-1 dC_i C^-1 dC_j), derivatives by central differences."""
    p = xi.size
    _, cov = _model_mean_cov(xi, w_b, coupling, noise, m)
    cinv = np.linalg.inv(cov)
    dmu, dcov = [], []
    for i in range(p):
        e = np.zeros(p)
        e[i] = h
        mu_p, c_p = _model_mean_cov(xi + e, w_b, coupling, noise, m)
        mu_m, c_m = _model_mean_cov(xi - e, w_b, coupling, noise, m)
        dmu.append((mu_p - mu_m) / (2 * h))
        dcov.append((c_p - c_m) / (2 * h))
    fim = np.empty((p, p))
    for i in range(p):
        for j in range(p):
            fim[i, j] = 2 * np.real(np.conj(dmu[i]) @ cinv @ dmu[j]) + np.real(
                np.trace(cinv @ dcov[i] @ cinv @ dcov[j])
            )
    return fim


def _random_single_target(rng: np.random.Generator) -> dict:
    """A random one-target instance with K UAVs; physical-like magnitudes spread over decades."""
    m = int(rng.integers(2, 17))
    n_uav = int(rng.integers(2, 17))
    k = int(rng.integers(1, 4))
    theta = rng.uniform(-1.2, 1.2)  # |sin| <= 0.93, away from endfire where ||da|| -> 0
    noise = 10.0 ** rng.uniform(-10, -2)
    alpha_bs = 10.0 ** rng.uniform(-6, -3) * np.exp(1j * rng.uniform(0, 2 * np.pi))
    w_b = np.sqrt(10.0 ** rng.uniform(-1, 2)) * _crandn(rng, m)  # generic beam, not pointed at the target
    alpha_us = 10.0 ** rng.uniform(-6, -3, size=k) * np.exp(1j * rng.uniform(0, 2 * np.pi, size=k))
    a_target = np.stack([_ula(rng.uniform(-1.2, 1.2), n_uav) for _ in range(k)])  # (K, L)
    w_u = np.sqrt(10.0 ** rng.uniform(-2, 1)) * _crandn(rng, k, n_uav)
    return dict(m=m, theta=theta, noise=noise, alpha_bs=alpha_bs, w_b=w_b, alpha_us=alpha_us,
                a_target=a_target, w_u=w_u)  # fmt: skip


# ----------------------------------------------------------------------------------------------------------------
# illumination


def test_illumination_hand_computation() -> None:
    # two UAVs, L = 2: a_t = [e^{-j phi/2}, e^{j phi/2}] with phi = pi sin(theta_us)
    a_target = np.array([[1.0, 1.0], [np.exp(-1j * np.pi / 4), np.exp(1j * np.pi / 4)]])  # sin = 0 and sin = 1/2
    w_u = np.array([[1.0, 2.0j], [1.0, 1.0]])
    alpha_us = np.array([0.5, 2.0 + 0j])
    # UAV 0: a^H w = 1 + 2j -> |.|^2 = 5, times |0.5|^2 -> 1.25
    # UAV 1: a^H w = e^{j pi/4} + e^{-j pi/4} = 2 cos(pi/4) = sqrt(2) -> |.|^2 = 2, times |2|^2 -> 8
    assert illumination(alpha_us, a_target, w_u) == pytest.approx(1.25 + 8.0, rel=1e-14)
    # complex alpha: only its magnitude matters
    assert illumination(alpha_us * np.exp(0.7j), a_target, w_u) == pytest.approx(9.25, rel=1e-14)
    # batched over a leading axis
    batched = illumination(np.stack([alpha_us, 2 * alpha_us]), np.stack([a_target] * 2), np.stack([w_u] * 2))
    np.testing.assert_allclose(batched, [9.25, 37.0], rtol=1e-14)


# ----------------------------------------------------------------------------------------------------------------
# closed form (6) vs general Slepian-Bangs FIM


def test_closed_form_matches_slepian_bangs_random_instances() -> None:
    rng = np.random.default_rng(20240601)
    for _ in range(300):
        p = _random_single_target(rng)
        uav_gain = np.sum(np.conj(p["a_target"]) * p["w_u"], axis=-1)  # (K,)
        zeta = illumination(p["alpha_us"], p["a_target"], p["w_u"])
        # zeta equals the sum of the per-UAV zeta_k
        zeta_k = np.abs(p["alpha_us"] * uav_gain) ** 2
        assert zeta == pytest.approx(zeta_k.sum(), rel=1e-12)
        a = _ula(p["theta"], p["m"])
        bs_gain = abs(np.vdot(a, p["w_b"])) ** 2
        u = np.sin(p["theta"])
        closed = crb_closed_form(p["alpha_bs"], bs_gain, zeta, u, p["m"], p["noise"])
        general = crb_slepian_bangs(
            [u], [p["alpha_bs"]], p["w_b"], p["alpha_us"][:, None], uav_gain[:, None], p["noise"], p["m"]
        )
        assert general.shape == (1,)
        np.testing.assert_allclose(closed, general[0], rtol=1e-9)


def test_closed_form_and_slepian_bangs_batched_paths() -> None:
    rng = np.random.default_rng(7)
    m, n_uav, k = 6, 4, 2
    batch = (3, 5)
    theta = rng.uniform(-1.2, 1.2, size=batch)
    u = np.sin(theta)
    noise = 1e-7
    alpha_bs = 1e-4 * _crandn(rng, *batch)
    w_b = _crandn(rng, *batch, m)
    alpha_us = 1e-4 * _crandn(rng, *batch, k)
    a_target = np.exp(1j * np.pi * (np.arange(n_uav) - (n_uav - 1) / 2) * rng.uniform(-1, 1, (*batch, k, 1)))
    w_u = _crandn(rng, *batch, k, n_uav)

    zeta = illumination(alpha_us, a_target, w_u)
    assert zeta.shape == batch
    a = np.exp(1j * np.pi * (np.arange(m) - (m - 1) / 2) * u[..., None])
    bs_gain = np.abs(np.sum(np.conj(a) * w_b, axis=-1)) ** 2
    closed = crb_closed_form(alpha_bs, bs_gain, zeta, u, m, noise)
    assert closed.shape == batch

    uav_gain = np.sum(np.conj(a_target) * w_u, axis=-1)  # (*batch, K)
    general = crb_slepian_bangs(u[..., None], alpha_bs[..., None], w_b, alpha_us[..., None], uav_gain[..., None],
                                noise, m)  # fmt: skip
    assert general.shape == (*batch, 1)
    np.testing.assert_allclose(closed, general[..., 0], rtol=1e-9)
    fim = fisher_information(u[..., None], alpha_bs[..., None], w_b, alpha_us[..., None], uav_gain[..., None],
                             noise, m)  # fmt: skip
    assert fim.shape == (*batch, 3, 3)

    # every batch element equals the unbatched call
    for idx in np.ndindex(*batch):
        single_closed = crb_closed_form(alpha_bs[idx], bs_gain[idx], zeta[idx], u[idx], m, noise)
        assert closed[idx] == pytest.approx(float(single_closed), rel=1e-12)
        single = crb_slepian_bangs([u[idx]], [alpha_bs[idx]], w_b[idx], alpha_us[idx][:, None],
                                   uav_gain[idx][:, None], noise, m)  # fmt: skip
        np.testing.assert_allclose(general[idx], single, rtol=1e-12)


# ----------------------------------------------------------------------------------------------------------------
# independent FIM by finite differences of the model


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_fisher_information_matches_finite_differences_two_targets_two_uavs(seed: int) -> None:
    rng = np.random.default_rng(seed)
    m, n_t, k = 6, 2, 2
    thetas = np.array([-0.4, 0.5]) + rng.uniform(-0.1, 0.1, 2)
    alpha_bs = 0.8 * _crandn(rng, n_t) + 0.5
    w_b = _crandn(rng, m)
    alpha_us = _crandn(rng, k, n_t)
    uav_gain = 1.5 * _crandn(rng, k, n_t)
    noise = 0.7
    coupling = alpha_us * uav_gain

    xi = np.concatenate([thetas, alpha_bs.real, alpha_bs.imag])
    reference = _fim_finite_difference(xi, w_b, coupling, noise, m)
    fim = fisher_information(np.sin(thetas), alpha_bs, w_b, alpha_us, uav_gain, noise, m)
    assert fim.shape == (3 * n_t, 3 * n_t)
    np.testing.assert_allclose(fim, reference, rtol=1e-6, atol=1e-6 * np.abs(reference).max())

    # and the CRB is the diagonal of its inverse
    crb = crb_slepian_bangs(np.sin(thetas), alpha_bs, w_b, alpha_us, uav_gain, noise, m)
    np.testing.assert_allclose(crb, np.diag(np.linalg.inv(reference))[:n_t], rtol=1e-5)


def test_fisher_information_matches_finite_differences_one_target_paper_model() -> None:
    # Appendix A exactly: xi = [theta, Re alpha, Im alpha], one UAV
    rng = np.random.default_rng(11)
    m = 8
    theta = 0.3
    alpha_bs = np.array([0.9 - 0.4j])
    w_b = _crandn(rng, m)
    alpha_us = np.array([[0.6 + 0.2j]])
    uav_gain = np.array([[1.3 - 0.7j]])
    noise = 0.5
    xi = np.array([theta, alpha_bs[0].real, alpha_bs[0].imag])
    reference = _fim_finite_difference(xi, w_b, alpha_us * uav_gain, noise, m)
    fim = fisher_information([np.sin(theta)], alpha_bs, w_b, alpha_us, uav_gain, noise, m)
    np.testing.assert_allclose(fim, reference, rtol=1e-6, atol=1e-6 * np.abs(reference).max())
    # J_rho,rho = 2 M |a^H w_b|^2 / (sigma^2 + zeta M) I_2 (Appendix A)
    zeta = abs(alpha_us[0, 0] * uav_gain[0, 0]) ** 2
    b2 = abs(np.vdot(_ula(theta, m), w_b)) ** 2
    np.testing.assert_allclose(fim[1:, 1:], 2 * m * b2 / (noise + zeta * m) * np.eye(2), rtol=1e-10, atol=1e-12)


# ----------------------------------------------------------------------------------------------------------------
# limit cases and structure


def _bs_only_crb(alpha: complex, w_b: np.ndarray, theta: float, m: int, noise: float) -> float:
    """sigma^2 / (2 |alpha|^2 |a^H w_b|^2 ||da||^2), ||da||^2 numerically."""
    b2 = abs(np.vdot(_ula(theta, m), w_b)) ** 2
    return noise / (2 * abs(alpha) ** 2 * b2 * _dula_norm_sq_numeric(theta, m))


def test_zeta_zero_gives_bs_only_crb() -> None:
    rng = np.random.default_rng(3)
    for _ in range(30):
        m = int(rng.integers(2, 17))
        theta = rng.uniform(-1.2, 1.2)
        alpha = 1e-4 * complex(_crandn(rng, 1)[0])
        w_b = 3.0 * _crandn(rng, m)
        noise = 10.0 ** rng.uniform(-9, -5)
        expected = _bs_only_crb(alpha, w_b, theta, m, noise)
        bs_gain = abs(np.vdot(_ula(theta, m), w_b)) ** 2
        assert crb_closed_form(alpha, bs_gain, 0.0, np.sin(theta), m, noise) == pytest.approx(expected, rel=1e-7)
        # tiny zeta: continuous at 0
        assert crb_closed_form(alpha, bs_gain, 1e-30, np.sin(theta), m, noise) == pytest.approx(expected, rel=1e-7)
        # general FIM with silent UAVs
        sb = crb_slepian_bangs([np.sin(theta)], [alpha], w_b, np.zeros((2, 1)), np.zeros((2, 1)), noise, m)
        assert sb[0] == pytest.approx(expected, rel=1e-7)


def test_no_illumination_at_all_is_infinite() -> None:
    assert np.isinf(crb_closed_form(1e-4, 0.0, 0.0, 0.3, 8, 1e-7))


def test_zeta_large_asymptote() -> None:
    # zeta^2 M / (sigma^2 + zeta M) = zeta - sigma^2/M + sigma^4 / (M (sigma^2 + zeta M)): the UAV term -> zeta
    m, theta, noise = 8, 0.4, 1e-7
    alpha, bs_gain = 1e-5, 2.0
    dnorm = _dula_norm_sq_numeric(theta, m)
    for ratio in [1e2, 1e4, 1e6, 1e8]:  # zeta M / sigma^2
        zeta = ratio * noise / m
        crb = float(crb_closed_form(alpha, bs_gain, zeta, np.sin(theta), m, noise))
        asym = noise / (2 * (alpha**2 * bs_gain + zeta - noise / m) * dnorm)
        # remainder is O((sigma^2 / (zeta M))^2) relative to zeta
        assert crb == pytest.approx(asym, rel=2.0 / ratio**2 + 1e-8)
        leading = noise / (2 * zeta * dnorm)
        assert crb == pytest.approx(leading, rel=3.0 / ratio + 1e-8)


def test_crb_strictly_decreasing_in_zeta() -> None:
    rng = np.random.default_rng(5)
    zeta = np.concatenate([[0.0], np.logspace(-14, 2, 200)])
    for _ in range(10):
        m = int(rng.integers(2, 17))
        u = rng.uniform(-0.9, 0.9)
        noise = 10.0 ** rng.uniform(-9, -5)
        crb = crb_closed_form(1e-4, 1.0, zeta, u, m, noise)
        assert np.all(np.diff(crb) < 0)
    # same through the general FIM, scaling the UAV gain
    m, theta, noise = 6, 0.2, 1e-6
    w_b = _crandn(np.random.default_rng(0), m)
    gains = np.logspace(-4, 2, 25)
    crb_sb = [
        crb_slepian_bangs([np.sin(theta)], [1e-3], w_b, np.array([[1e-3]]), np.array([[g]]), noise, m)[0] for g in gains
    ]
    assert np.all(np.diff(crb_sb) < 0)


def test_fim_symmetric_positive_definite_random() -> None:
    rng = np.random.default_rng(9)
    for _ in range(100):
        m = int(rng.integers(4, 17))
        n_t = int(rng.integers(1, 4))
        k = int(rng.integers(1, 4))
        # distinct angles, separated by at least ~a beamwidth
        u = np.sort(rng.uniform(-0.9, 0.9, n_t))
        if n_t > 1 and np.min(np.diff(u)) < 2.0 / m:
            continue
        alpha_bs = 10.0 ** rng.uniform(-5, -3) * np.exp(1j * rng.uniform(0, 2 * np.pi, n_t))
        w_b = _crandn(rng, m)
        alpha_us = 1e-4 * _crandn(rng, k, n_t)
        uav_gain = _crandn(rng, k, n_t)
        noise = 10.0 ** rng.uniform(-10, -6)
        fim = fisher_information(u, alpha_bs, w_b, alpha_us, uav_gain, noise, m)
        np.testing.assert_allclose(fim, fim.T, rtol=1e-10, atol=1e-10 * np.abs(fim).max())
        # scale to unit diagonal (congruence keeps definiteness) so the units of theta and alpha do not matter
        d = 1.0 / np.sqrt(np.diag(fim))
        eig = np.linalg.eigvalsh(d[:, None] * fim * d[None, :])
        assert np.all(eig > 0), eig
        crb = crb_slepian_bangs(u, alpha_bs, w_b, alpha_us, uav_gain, noise, m)
        assert np.all(crb > 0)


@pytest.mark.parametrize("m", [16, 64])
def test_two_far_apart_targets_decouple(m: int) -> None:
    # u = -1/2 and +1/2 differ by 1 = (M/2) * (2/M): a(theta_1) and a(theta_2) are orthogonal, the targets are far
    # apart, and each one's CRB tends to its single-target CRB (with the same BS beam) as M grows.
    theta = np.arcsin([-0.5, 0.5])
    u = np.sin(theta)
    a1, a2 = _ula(theta[0], m), _ula(theta[1], m)
    assert abs(np.vdot(a1, a2)) < 1e-10
    w_b = (a1 + a2) / np.sqrt(2 * m)  # one beam on each target
    alpha_bs = np.array([1e-4 * np.exp(0.3j), 2e-4 * np.exp(-1.1j)])
    noise = 1e-8
    alpha_us = np.array([[1e-4, 5e-5], [3e-5, 2e-4]], dtype=complex)  # (K=2, T=2)
    uav_gain = np.array([[2.0, 0.5j], [1.0 + 1j, 1.5]])
    joint = crb_slepian_bangs(u, alpha_bs, w_b, alpha_us, uav_gain, noise, m)
    rel = []
    for t in range(2):
        b2 = abs(np.vdot(_ula(theta[t], m), w_b)) ** 2
        zeta = float(np.sum(np.abs(alpha_us[:, t] * uav_gain[:, t]) ** 2))
        single = float(crb_closed_form(alpha_bs[t], b2, zeta, u[t], m, noise))
        rel.append(abs(joint[t] - single) / single)
    tol = {16: 0.05, 64: 0.005}[m]
    assert max(rel) < tol, rel


def test_decoupling_improves_with_separation() -> None:
    # joint-vs-single gap shrinks as the second target moves away from the first
    m, noise = 16, 1e-8
    alpha_bs = np.array([1e-4, 1e-4 * 1j])
    alpha_us = np.array([[1e-4, 1e-4]], dtype=complex)
    uav_gain = np.array([[1.0, 1.0]], dtype=complex)
    gaps = []
    for u2 in [0.15, 0.3, 0.6]:
        u = np.array([0.0, u2])
        th = np.arcsin(u)
        a1, a2 = _ula(th[0], m), _ula(th[1], m)
        w_b = (a1 + a2) / np.sqrt(2 * m)
        joint = crb_slepian_bangs(u, alpha_bs, w_b, alpha_us, uav_gain, noise, m)[0]
        single = crb_slepian_bangs(u[:1], alpha_bs[:1], w_b, alpha_us[:, :1], uav_gain[:, :1], noise, m)[0]
        gaps.append(abs(joint / single - 1))
    assert gaps[0] > gaps[2]


@pytest.mark.parametrize("n_bs, sin_theta", [(8, [0.3, 0.3]), (2, [0.3, -0.2, 0.6])])
def test_profiled_crbs_degenerate_slot_takes_the_full_fim(n_bs: int, sin_theta: list[float]) -> None:
    """Two targets on one ray from the BS, or more targets than BS antennas (G_11 singular): the profiled form does
    not apply there; the batch does not fail, that slot's CRBs are the full FIM's and the healthy slot's the
    profiled ones, both equal to [J^-1]_tt of the 3T x 3T FIM computed independently."""
    from marl_isac.physics.crb import _fim_reduced, bs_echo_model, crb_and_gradient_reduced, crb_reduced

    rng = np.random.default_rng(3)
    n_t = len(sin_theta)
    u = np.array([sin_theta, np.linspace(-0.5, 0.5, n_t)])  # slot 0 degenerate, slot 1 healthy only if n_t <= n_bs
    alpha = (rng.normal(size=(2, n_t)) + 1j * rng.normal(size=(2, n_t))) * 1e-3
    w_b = rng.normal(size=(2, n_bs)) + 1j * rng.normal(size=(2, n_bs))
    gram, phi = bs_echo_model(u, alpha, w_b, n_bs)
    c = (rng.normal(size=(2, 3, n_t)) + 1j * rng.normal(size=(2, 3, n_t))) * 1e-2
    z = np.einsum("bks,bkt->bst", c, np.conj(c))
    crb = crb_reduced(gram, phi, z, 1e-6)
    crb_g, grad = crb_and_gradient_reduced(gram, phi, z, 1e-6)
    for i in range(2):
        fim = _fim_reduced(gram[i], phi[i], z[i], 1e-6)[0]
        want = np.diagonal(np.linalg.inv(fim))[:n_t]
        assert np.allclose(crb[i], want, rtol=1e-6), (i, crb[i], want)
        assert np.allclose(crb_g[i], want, rtol=1e-6)
    assert np.all(np.isfinite(grad))
