"""Tests of the physics building blocks of Sec. II: steering vectors, geometry, channels (eq. 3), radar
reflection coefficients (Sec. IV) and the CU SINR (eq. 4). Expected values are computed by hand or independently."""

from __future__ import annotations

import math

import numpy as np
import pytest

from marl_isac.physics.arrays import (
    element_index,
    steering_derivative,
    steering_derivative_norm_sq,
    steering_vector,
)
from marl_isac.physics.channels import bs_cu_channel, rician_scatter, uav_cu_channel
from marl_isac.physics.geometry import direction_cosine, distance
from marl_isac.physics.radar import reflection_coefficient
from marl_isac.physics.sinr import received_power, sinr

# paper geometry (Sec. IV): BS (0, 25, 10), CU (10, 20, 1.5), target (40, 30, 1.5), UAV from (25, 0, 30)
BS = np.array([0.0, 25.0, 10.0])
CU = np.array([10.0, 20.0, 1.5])
TARGET = np.array([40.0, 30.0, 1.5])
UAV_START = np.array([25.0, 0.0, 30.0])
Y_AXIS = np.array([0.0, 1.0, 0.0])
X_AXIS = np.array([1.0, 0.0, 0.0])

# ----------------------------------------------------------------------------------------------------------------
# steering vectors


def test_element_index_centred() -> None:
    np.testing.assert_array_equal(element_index(1), [0.0])
    np.testing.assert_array_equal(element_index(2), [-0.5, 0.5])
    np.testing.assert_array_equal(element_index(4), [-1.5, -0.5, 0.5, 1.5])
    np.testing.assert_array_equal(element_index(5), [-2.0, -1.0, 0.0, 1.0, 2.0])
    for n in range(1, 20):
        assert element_index(n).sum() == 0.0
    with pytest.raises(ValueError):
        element_index(0)


def test_steering_vector_paper_entries() -> None:
    # G_1 = [e^{-j pi (M-1)/2 sin}, e^{-j pi (M-3)/2 sin}, ..., e^{j pi (M-1)/2 sin}]^T
    rng = np.random.default_rng(0)
    for n in [1, 2, 3, 8, 13]:
        for theta in rng.uniform(-np.pi / 2, np.pi / 2, 5):
            a = steering_vector(np.sin(theta), n)
            assert a.shape == (n,)
            assert a[0] == pytest.approx(np.exp(-1j * np.pi * (n - 1) / 2 * np.sin(theta)), abs=1e-14)
            assert a[-1] == pytest.approx(np.exp(1j * np.pi * (n - 1) / 2 * np.sin(theta)), abs=1e-14)
            if n >= 2:
                assert a[1] == pytest.approx(np.exp(-1j * np.pi * (n - 3) / 2 * np.sin(theta)), abs=1e-14)
            # adjacent elements differ by e^{j pi sin theta} (half-wavelength spacing)
            np.testing.assert_allclose(a[1:] / a[:-1], np.exp(1j * np.pi * np.sin(theta)), atol=1e-13)
    # broadside: all ones; sin = 1 with n = 2: [e^{-j pi/2}, e^{j pi/2}] = [-j, j]
    np.testing.assert_allclose(steering_vector(0.0, 6), np.ones(6), atol=0)
    np.testing.assert_allclose(steering_vector(1.0, 2), [-1j, 1j], atol=1e-15)


def test_steering_vector_unit_modulus_norm_and_orthogonal_derivative() -> None:
    rng = np.random.default_rng(1)
    for n in range(1, 17):
        u = np.sin(rng.uniform(-np.pi / 2, np.pi / 2, 50))
        a = steering_vector(u, n)
        da = steering_derivative(u, n)
        assert a.shape == da.shape == (50, n)
        np.testing.assert_allclose(np.abs(a), 1.0, atol=1e-14)
        np.testing.assert_allclose(np.sum(np.abs(a) ** 2, axis=-1), n, rtol=1e-13)
        # centred indexing: a^H da/dtheta = 0
        inner = np.sum(np.conj(a) * da, axis=-1)
        np.testing.assert_allclose(np.abs(inner), 0.0, atol=1e-12)
        # closed form ||da||^2 = pi^2 cos^2 n (n^2 - 1) / 12 against the numeric norm
        np.testing.assert_allclose(
            steering_derivative_norm_sq(u, n), np.sum(np.abs(da) ** 2, axis=-1), rtol=1e-12, atol=1e-12
        )


def test_steering_derivative_equals_finite_difference_in_theta() -> None:
    rng = np.random.default_rng(2)
    h = 1e-6
    for n in [2, 3, 7, 16]:
        for theta in rng.uniform(-1.5, 1.5, 10):  # cos(theta) > 0 branch
            fd = (steering_vector(np.sin(theta + h), n) - steering_vector(np.sin(theta - h), n)) / (2 * h)
            np.testing.assert_allclose(steering_derivative(np.sin(theta), n), fd, atol=1e-7 * n)
            numeric_norm = float(np.sum(np.abs(fd) ** 2))
            assert float(steering_derivative_norm_sq(np.sin(theta), n)) == pytest.approx(numeric_norm, rel=1e-7)


def test_steering_derivative_norm_values() -> None:
    # n = 2: k = +-1/2, ||da||^2 = pi^2 cos^2 (1/4 + 1/4) = pi^2 cos^2 / 2; formula n(n^2-1)/12 = 2*3/12 = 1/2
    assert float(steering_derivative_norm_sq(0.0, 2)) == pytest.approx(np.pi**2 / 2, rel=1e-14)
    # n = 3: k = -1, 0, 1 -> sum k^2 = 2 = 3*8/12; sin = 0.6 -> cos^2 = 0.64
    assert float(steering_derivative_norm_sq(0.6, 3)) == pytest.approx(np.pi**2 * 0.64 * 2, rel=1e-14)
    # endfire: no angular information
    assert float(steering_derivative_norm_sq(1.0, 8)) == 0.0
    # batched
    assert steering_derivative_norm_sq(np.zeros((2, 3)), 4).shape == (2, 3)
    assert steering_vector(np.zeros((2, 3)), 4).shape == (2, 3, 4)


# ----------------------------------------------------------------------------------------------------------------
# geometry


def test_direction_cosine_paper_bs_to_target() -> None:
    # BS at (0, 25, 10), array along y, target (40, 30, 1.5): LoS (40, 5, -8.5), sin = 5 / sqrt(40^2 + 5^2 + 8.5^2)
    expected = 5.0 / math.sqrt(40.0**2 + 5.0**2 + 8.5**2)
    assert float(direction_cosine(BS, TARGET, Y_AXIS)) == pytest.approx(expected, rel=1e-14)
    assert expected == pytest.approx(0.121366, rel=1e-5)
    assert float(distance(BS, TARGET)) == pytest.approx(math.sqrt(1697.25), rel=1e-14)


def test_direction_cosine_signs_and_special_directions() -> None:
    # CU at (10, 20, 1.5) lies on the -y side of the BS: negative direction cosine
    d_bc = math.sqrt(10.0**2 + 5.0**2 + 8.5**2)
    assert float(direction_cosine(BS, CU, Y_AXIS)) == pytest.approx(-5.0 / d_bc, rel=1e-14)
    # reversing the axis flips the sign; swapping src and dst flips the sign
    assert float(direction_cosine(BS, TARGET, -Y_AXIS)) == pytest.approx(-float(direction_cosine(BS, TARGET, Y_AXIS)))
    assert float(direction_cosine(TARGET, BS, Y_AXIS)) == pytest.approx(-float(direction_cosine(BS, TARGET, Y_AXIS)))
    # broadside (perpendicular to the axis) -> 0; endfire -> +-1
    assert float(direction_cosine(BS, [40.0, 25.0, 1.5], Y_AXIS)) == pytest.approx(0.0, abs=1e-15)
    assert float(direction_cosine(BS, [0.0, 60.0, 10.0], Y_AXIS)) == pytest.approx(1.0, rel=1e-15)
    assert float(direction_cosine(BS, [0.0, -5.0, 10.0], Y_AXIS)) == pytest.approx(-1.0, rel=1e-15)
    # UAV array along x: from (25, 0, 30) the target (40, 30, 1.5) has LoS (15, 30, -28.5)
    expected = 15.0 / math.sqrt(15.0**2 + 30.0**2 + 28.5**2)
    assert float(direction_cosine(UAV_START, TARGET, X_AXIS)) == pytest.approx(expected, rel=1e-14)


def test_direction_cosine_axis_normalised_and_batched() -> None:
    ref = float(direction_cosine(BS, TARGET, Y_AXIS))
    assert float(direction_cosine(BS, TARGET, [0.0, 7.5, 0.0])) == pytest.approx(ref, rel=1e-14)
    # oblique axis: (1, 1, 0)/sqrt(2) dotted with LoS (40, 5, -8.5)
    expected = (40.0 + 5.0) / math.sqrt(2.0) / math.sqrt(1697.25)
    assert float(direction_cosine(BS, TARGET, [3.0, 3.0, 0.0])) == pytest.approx(expected, rel=1e-14)
    # batch of destinations
    dst = np.stack([TARGET, CU, [40.0, 25.0, 1.5]])
    out = direction_cosine(BS, dst, Y_AXIS)
    assert out.shape == (3,)
    np.testing.assert_allclose(out, [ref, float(direction_cosine(BS, CU, Y_AXIS)), 0.0], atol=1e-15)
    assert np.all(np.abs(direction_cosine(BS, np.random.default_rng(0).normal(size=(100, 3)) * 50, Y_AXIS)) <= 1)
    np.testing.assert_allclose(distance(BS, dst), np.linalg.norm(dst - BS, axis=-1), rtol=1e-15)


# ----------------------------------------------------------------------------------------------------------------
# channels


def test_rician_scatter_is_circular_unit_variance() -> None:
    g = rician_scatter(np.random.default_rng(3), (200_000,))
    assert abs(g.mean()) < 0.01
    assert np.mean(np.abs(g) ** 2) == pytest.approx(1.0, rel=0.01)
    assert abs(np.mean(g * g)) < 0.01  # circular: E[g^2] = 0
    assert np.mean(g.real**2) == pytest.approx(0.5, rel=0.02)


def _mc_mean_power(rician_k: float, n_samples: int = 200_000, seed: int = 4) -> tuple[float, float, float]:
    """(Monte Carlo mean of |H_bc w|^2, its standard error, analytic value) for the paper CU position."""
    m, beta0 = 8, 1e-3
    u = float(direction_cosine(BS, CU, Y_AXIS))
    d = float(distance(BS, CU))
    rng = np.random.default_rng(seed)
    w = 2.0 * (rng.standard_normal(m) + 1j * rng.standard_normal(m))
    scatter = rician_scatter(rng, (n_samples, m))
    h = bs_cu_channel(np.full(n_samples, u), np.full(n_samples, d), m, beta0, rician_k, scatter)
    assert h.shape == (n_samples, m)
    p = np.abs(h @ w) ** 2
    g1 = np.exp(1j * np.pi * (np.arange(m) - (m - 1) / 2) * u)  # G_1 written out
    los = abs(np.vdot(g1, w)) ** 2  # |G_1^H w|^2
    analytic = beta0 / ((rician_k + 1) * d**2) * (rician_k * los + np.vdot(w, w).real)
    return float(p.mean()), float(p.std() / np.sqrt(n_samples)), float(analytic)


@pytest.mark.parametrize("rician_k", [9.0, 1.0, 0.0, 1e4])
def test_rician_mean_power_monte_carlo(rician_k: float) -> None:
    mean, se, analytic = _mc_mean_power(rician_k)
    assert abs(mean - analytic) < 5 * se
    assert mean == pytest.approx(analytic, rel=0.02)


def test_rician_limits() -> None:
    m, beta0, d, u = 6, 1e-3, 12.0, 0.3
    rng = np.random.default_rng(5)
    scatter = rician_scatter(rng, (m,))
    g1_h = np.conj(np.exp(1j * np.pi * (np.arange(m) - (m - 1) / 2) * u))  # G_1^H
    # K_R -> 0: pure Rayleigh, H = sqrt(beta0)/d G_2^H
    np.testing.assert_allclose(bs_cu_channel(u, d, m, beta0, 0.0, scatter), np.sqrt(beta0) / d * scatter, rtol=1e-14)
    # K_R -> inf: pure LoS, H -> sqrt(beta0)/d G_1^H, deviation O(1/sqrt(K_R))
    h = bs_cu_channel(u, d, m, beta0, 1e12, scatter)
    np.testing.assert_allclose(h, np.sqrt(beta0) / d * g1_h, atol=1e-5 * np.sqrt(beta0) / d)
    # the mean channel over fading is sqrt(beta0 K / ((K+1) d^2)) G_1^H
    k = 9.0
    many = bs_cu_channel(u, d, m, beta0, k, rician_scatter(rng, (100_000, m)))
    np.testing.assert_allclose(
        many.mean(axis=0), np.sqrt(beta0 * k / ((k + 1) * d**2)) * g1_h, atol=5e-3 * np.sqrt(beta0) / d
    )
    # Rayleigh power is exponential: P(|h w|^2 > mean) = 1/e
    w = np.ones(m) / np.sqrt(m)
    p = np.abs(bs_cu_channel(u, d, m, beta0, 0.0, rician_scatter(rng, (100_000, m))) @ w) ** 2
    assert np.mean(p > beta0 / d**2) == pytest.approx(np.exp(-1), abs=0.01)


def test_uav_cu_channel() -> None:
    beta0 = 1e-3
    for n in [2, 4, 9]:
        for u in [-0.7, 0.0, 0.45]:
            d = 37.0
            h = uav_cu_channel(u, d, n, beta0)
            assert h.shape == (n,)
            np.testing.assert_allclose(np.abs(h), np.sqrt(beta0) / d, rtol=1e-14)
            # |H_uc a(theta_uc)| = sqrt(beta0) L / d (a coherent beam toward the CU)
            a = np.exp(1j * np.pi * (np.arange(n) - (n - 1) / 2) * u)
            assert abs(h @ a) == pytest.approx(np.sqrt(beta0) * n / d, rel=1e-13)
            # H_uc = sqrt(beta0)/d G_u^H: the row is the conjugate of the steering vector
            np.testing.assert_allclose(h, np.sqrt(beta0) / d * np.conj(a), rtol=1e-13)
    # batched over positions
    hb = uav_cu_channel(np.array([0.1, 0.2, 0.3]), np.array([10.0, 20.0, 40.0]), 4, beta0)
    assert hb.shape == (3, 4)
    np.testing.assert_allclose(np.abs(hb[:, 0]), np.sqrt(beta0) / np.array([10.0, 20.0, 40.0]), rtol=1e-14)


# ----------------------------------------------------------------------------------------------------------------
# radar


def test_reflection_coefficient_paper_numbers() -> None:
    # Table I: G_T = G_R = 8 dBi, lambda = 0.125 m, rcs = 4 m^2; alpha_bs has d_T = d_R = |BS - target|
    # G = 10^0.8 = 6.309573; G_T G_R = 10^1.6 = 39.810717
    # numerator G_T G_R lambda^2 rcs = 39.810717 * 0.015625 * 4 = 2.488170
    # d^2 = 40^2 + 5^2 + 8.5^2 = 1697.25; d_T^2 d_R^2 = 1697.25^2 = 2880657.5625
    # (4 pi)^3 = 1984.401708; denominator = 1984.401708 * 2880657.5625 = 5.716382e9
    # alpha^2 = 2.488170 / 5.716382e9 = 4.352701e-10; alpha = 2.086313e-5
    d = float(distance(BS, TARGET))
    assert d**2 == pytest.approx(1697.25, rel=1e-14)
    gain = 10 ** (8 / 10)
    alpha = float(reflection_coefficient(d, d, 0.125, 4.0, gain, gain))
    assert alpha == pytest.approx(2.086313e-5, rel=1e-6)
    assert alpha**2 == pytest.approx(2.4881698 / 5.716381786e9, rel=1e-6)


def test_reflection_coefficient_scaling() -> None:
    gain = 10**0.8
    base = float(reflection_coefficient(30.0, 50.0, 0.125, 4.0, gain, gain))
    # 1 / (d_T d_R) amplitude law
    assert float(reflection_coefficient(60.0, 50.0, 0.125, 4.0, gain, gain)) == pytest.approx(base / 2, rel=1e-14)
    assert float(reflection_coefficient(30.0, 150.0, 0.125, 4.0, gain, gain)) == pytest.approx(base / 3, rel=1e-14)
    assert float(reflection_coefficient(50.0, 30.0, 0.125, 4.0, gain, gain)) == pytest.approx(base, rel=1e-14)
    # amplitude ~ lambda sqrt(G_T G_R rcs)
    assert float(reflection_coefficient(30.0, 50.0, 0.25, 4.0, gain, gain)) == pytest.approx(2 * base, rel=1e-14)
    assert float(reflection_coefficient(30.0, 50.0, 0.125, 16.0, gain, gain)) == pytest.approx(2 * base, rel=1e-14)
    assert float(reflection_coefficient(30.0, 50.0, 0.125, 4.0, 4 * gain, gain)) == pytest.approx(2 * base, rel=1e-14)
    # batched bistatic alpha_us: UAV -> target (d_T) and target -> BS (d_R)
    d_t = np.array([20.0, 40.0, 80.0])
    out = reflection_coefficient(d_t, 41.0, 0.125, 4.0, gain, gain)
    np.testing.assert_allclose(out * d_t, out[0] * d_t[0], rtol=1e-14)


# ----------------------------------------------------------------------------------------------------------------
# SINR, eq. (4)


def test_sinr_hand_computation_two_uavs_two_cus() -> None:
    h_uc = np.array(
        [
            [[1.0, 0.0], [0.0, 1j]],  # UAV 0 -> CU 0, CU 1
            [[1.0, 1.0], [2.0, -1.0]],  # UAV 1 -> CU 0, CU 1
        ]
    )  # (K=2, C=2, L=2)
    w_u = np.array([[1.0, 2.0], [1j, 1.0]])  # (K, L)
    # UAV0: CU0 1*1 + 0*2 = 1 -> 1;        CU1 0*1 + 1j*2 = 2j -> 4
    # UAV1: CU0 1*1j + 1*1 = 1 + 1j -> 2;   CU1 2*1j - 1*1 = -1 + 2j -> 5
    # interference: CU0 1 + 2 = 3; CU1 4 + 5 = 9
    signal = np.array([6.0, 20.0])
    noise = 1.5
    np.testing.assert_allclose(sinr(signal, h_uc, w_u, noise), [6.0 / 4.5, 20.0 / 10.5], rtol=1e-14)
    np.testing.assert_allclose(received_power(h_uc[1], w_u[1]), [2.0, 5.0], rtol=1e-14)
    # silent UAVs: SNR
    np.testing.assert_allclose(sinr(signal, h_uc, np.zeros((2, 2)), noise), signal / noise, rtol=1e-14)
    # batched over a leading axis
    out = sinr(np.stack([signal, 2 * signal]), np.stack([h_uc, h_uc]), np.stack([w_u, w_u]), noise)
    np.testing.assert_allclose(out, [[6.0 / 4.5, 20.0 / 10.5], [12.0 / 4.5, 40.0 / 10.5]], rtol=1e-14)


def test_sinr_paper_single_link_with_physical_channels() -> None:
    # eq. (4) with the paper's geometry, one UAV and one CU: |H_bc w_b|^2 / (sigma_c^2 + |H_uc w_u|^2)
    m, n_uav, beta0, noise = 16, 4, 1e-3, 1e-7
    rng = np.random.default_rng(6)
    u_bc = float(direction_cosine(BS, CU, Y_AXIS))
    h_bc = bs_cu_channel(u_bc, float(distance(BS, CU)), m, beta0, 9.0, rician_scatter(rng, (m,)))
    w_b = np.sqrt(63.0 / m) * steering_vector(float(direction_cosine(BS, TARGET, Y_AXIS)), m)
    uav = np.array([25.0, 20.0, 30.0])
    h_uc = uav_cu_channel(float(direction_cosine(uav, CU, X_AXIS)), float(distance(uav, CU)), n_uav, beta0)
    w_u = np.sqrt(2.0) * (rng.standard_normal(n_uav) + 1j * rng.standard_normal(n_uav)) / 2
    expected = abs(np.sum(h_bc * w_b)) ** 2 / (noise + abs(np.sum(h_uc * w_u)) ** 2)
    got = sinr(np.array([abs(h_bc @ w_b) ** 2]), h_uc[None, None, :], w_u[None, :], noise)
    assert got.shape == (1,)
    assert float(got[0]) == pytest.approx(expected, rel=1e-13)
