"""Several targets and CUs: the CRB objective with complex reflection coefficients, its gradient, and the beamformers
that minimise it (``sdr``'s sequential convex approximation and the batched ``crb_fast``) against a generic
multi-start optimiser (:mod:`marl_isac.beamforming.reference`), on random slots with the geometry and magnitudes of
``envs/two_uav_two_target.toml`` (:mod:`marl_isac.beamforming.instances`).

Reference values of the CRB come from an independent model written in this file (mean and covariance of the BS
echo, eq. (5) summed over targets and UAVs, derivatives by central differences), never from the library's FIM.
``pytest -m slow`` runs the optimality checks on several hundred more slots and on every objective.
"""

from __future__ import annotations

import warnings
from dataclasses import replace

import cvxpy as cp
import numpy as np
import pytest
from feasibility import assert_feasible

from marl_isac.agents.scripted import StraightLine
from marl_isac.beamforming import (
    STATUS_FALLBACK,
    STATUS_INFEASIBLE,
    STATUS_OK,
    CRBFastBeamformer,
    ExactBeamformer,
    SensingCSI,
    SlotCSI,
    crb_objective,
    echo_covariance,
    interference,
    make_beamformer,
    objective,
    target_crbs,
)
from marl_isac.beamforming import crb_fast as crb_fast_module
from marl_isac.beamforming import sqp as sqp_module
from marl_isac.beamforming.instances import random_slot
from marl_isac.beamforming.reduced import reduce_slots
from marl_isac.beamforming.reference import multistart_reference
from marl_isac.beamforming.sdr import SDRBeamformer
from marl_isac.beamforming.sensing import sensing_direction, sensing_gains, sensing_phases
from marl_isac.config import available_scenarios, load_scenario, scenario_to_dict
from marl_isac.envs.uav_isac import parallel_env
from marl_isac.envs.vector import VectorUavIsacEnv
from marl_isac.errors import ConfigError
from marl_isac.physics.arrays import steering_vector
from marl_isac.physics.channels import rician_scatter
from marl_isac.physics.crb import (
    bs_echo_model,
    crb_and_gradient_reduced,
    crb_closed_form,
    crb_reduced,
    crb_slepian_bangs,
    fisher_information,
    fisher_information_z,
)
from marl_isac.physics.radar import reflection_coefficient
from marl_isac.scene import Scene
from marl_isac.status import Feasibility

# --------------------------------------------------------------------------------------------- helpers


def _ula(u: float, n: int) -> np.ndarray:
    """a(theta) with entries exp(j pi (i - (n-1)/2) sin theta), i = 0..n-1, from the paper's formula."""
    return np.array([np.exp(1j * np.pi * (i - (n - 1) / 2.0) * u) for i in range(n)])


def _crandn(rng: np.random.Generator, *shape: int) -> np.ndarray:
    return (rng.standard_normal(shape) + 1j * rng.standard_normal(shape)) / np.sqrt(2.0)


def instances(seed: int, n: int, n_ant: tuple[int, ...] = (4, 6, 8)) -> list[SlotCSI]:
    """n random feasible slots, K in 1..3, T in 2..3, C in 1..2, L from ``n_ant``; every fifth with the CUs' budgets
    cut to 1e-3 of what they were (the SINR constraint strongly active)."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        k, t, c = int(rng.integers(1, 4)), int(rng.integers(2, 4)), int(rng.integers(1, 3))
        csi = random_slot(rng, k, t, c, int(rng.choice(n_ant)), gamma_db=float(rng.choice([0.0, 10.0, 20.0])))
        if i % 5 == 4:
            csi = scale_budget(csi, 1e-3)
        out.append(csi)
    return out


def scale_budget(csi: SlotCSI, factor: float) -> SlotCSI:
    """The same slot with every CU's interference budget multiplied by ``factor``."""
    budget = csi.interference_budget() * factor
    return replace(csi, signal_cu=csi.gamma * (budget + csi.noise_cu))


def gaps(csis: list[SlotCSI], beams: list[np.ndarray], kind: str, restarts: int) -> np.ndarray:
    """(objective / reference - 1) per slot, the reference being the multi-start optimiser started from
    ``restarts`` random points and from the beams under test."""
    out = []
    for i, (csi, w) in enumerate(zip(csis, beams, strict=True)):
        _, ref = multistart_reference(csi, kind, restarts=restarts, seed=i, starts=[w])
        out.append(crb_objective(csi, w, kind) / ref - 1.0)
    return np.array(out)


def stack(csis: list[SlotCSI]) -> SlotCSI:
    """Slots of one shape stacked along a leading batch axis."""

    def f(name: str) -> np.ndarray:
        return np.stack([np.asarray(getattr(c, name)) for c in csis])

    sensing = SensingCSI(
        np.stack([c.sensing.sin_theta_bs for c in csis]),
        np.stack([c.sensing.alpha_bs for c in csis]),
        np.stack([c.sensing.w_b for c in csis]),
        np.array([c.sensing.noise for c in csis]),
    )
    return SlotCSI(
        f("a_target"), f("alpha_us"), f("a_bs"), f("h_uc"), f("signal_cu"), f("noise_cu"), f("gamma"), f("p_max"),
        sensing,
    )  # fmt: skip


# --------------------------------------------------------------------------------------------- the CRB itself


def _echo_model(xi: np.ndarray, w_b: np.ndarray, coupling: np.ndarray, noise: float, m: int) -> tuple[np.ndarray, ...]:
    """mu(xi), C(xi) of the BS echo: xi = [theta_1..T, Re alpha_1..T, Im alpha_1..T];
    mu = sum_t alpha_t a(theta_t) a(theta_t)^H w_b, C = sigma^2 I + sum_k g_k g_k^H with g_k = sum_t coupling_kt
    a(theta_t) (UAV k's AN, CN(0, 1), reflected by every target; coupling_kt = alpha_us,kt a_t^H(theta_us,kt) w_k)."""
    n_t = coupling.shape[1]
    th, alpha = xi[:n_t], xi[n_t : 2 * n_t] + 1j * xi[2 * n_t :]
    steer = [_ula(np.sin(v), m) for v in th]
    mu = sum(alpha[t] * steer[t] * np.vdot(steer[t], w_b) for t in range(n_t))
    cov = noise * np.eye(m, dtype=complex)
    for k in range(coupling.shape[0]):
        g = sum(coupling[k, t] * steer[t] for t in range(n_t))
        cov = cov + np.outer(g, np.conj(g))
    return mu, cov


def _fim_numeric(xi: np.ndarray, w_b: np.ndarray, coupling: np.ndarray, noise: float, m: int) -> np.ndarray:
    """Gaussian FIM 2 Re(dmu^H C^-1 dmu) + Tr(C^-1 dC C^-1 dC), every derivative by central differences."""
    h, p = 1e-6, xi.size
    cinv = np.linalg.inv(_echo_model(xi, w_b, coupling, noise, m)[1])
    dmu, dcov = [], []
    for i in range(p):
        e = np.zeros(p)
        e[i] = h
        (mp, cp_), (mm, cm) = _echo_model(xi + e, w_b, coupling, noise, m), _echo_model(xi - e, w_b, coupling, noise, m)
        dmu.append((mp - mm) / (2 * h))
        dcov.append((cp_ - cm) / (2 * h))
    return np.array(
        [
            [
                2 * np.real(np.conj(dmu[i]) @ cinv @ dmu[j]) + np.real(np.trace(cinv @ dcov[i] @ cinv @ dcov[j]))
                for j in range(p)
            ]
            for i in range(p)
        ]
    )


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_two_target_crb_with_complex_phases_equals_numerical_fim(seed: int) -> None:
    """A two-target, two-UAV slot with random phases on every alpha: target_crbs (through Z and the reduced FIM)
    equals the inverse of the numerically differentiated FIM of the echo's log-likelihood to 1e-6."""
    rng = np.random.default_rng(seed)
    csi = random_slot(rng, 2, 2, 1, 6)
    w = _crandn(rng, 2, 6) * 2.0
    s = csi.sensing
    coupling = csi.alpha_us * np.einsum("ktl,kl->kt", np.conj(csi.a_target), w)
    assert np.all(np.abs(np.angle(s.alpha_bs)) > 0) and np.any(np.abs(np.imag(csi.alpha_us)) > 0)
    xi = np.concatenate([np.arcsin(s.sin_theta_bs), s.alpha_bs.real, s.alpha_bs.imag])
    ref = np.linalg.inv(_fim_numeric(xi, s.w_b, coupling, s.noise, s.n_bs))
    np.testing.assert_allclose(target_crbs(csi, w), np.diag(ref)[:2], rtol=1e-6)
    fim = fisher_information(
        s.sin_theta_bs,
        s.alpha_bs,
        s.w_b,
        csi.alpha_us,
        np.einsum("ktl,kl->kt", np.conj(csi.a_target), w),
        s.noise,
        s.n_bs,
    )
    np.testing.assert_allclose(np.linalg.inv(fim)[:2, :2], ref[:2, :2], rtol=1e-6)
    assert crb_objective(csi, w, "mean") == pytest.approx(np.mean(np.diag(ref)[:2]), rel=1e-6)
    assert crb_objective(csi, w, "max") == pytest.approx(np.max(np.diag(ref)[:2]), rel=1e-6)
    assert crb_objective(csi, w, "sum") == pytest.approx(np.sum(np.diag(ref)[:2]), rel=1e-6)


def _fim_dense(u: np.ndarray, alpha: np.ndarray, w_b: np.ndarray, z: np.ndarray, noise: float, m: int) -> np.ndarray:
    """eq. (21) with M x M matrices: C = A Z A^H + sigma^2 I, dC_t = da_t z_t^H A^H + A z_t da_t^H."""
    k = np.arange(m) - (m - 1) / 2
    a = np.stack([_ula(v, m) for v in u], axis=1)
    da = 1j * np.pi * k[:, None] * np.sqrt(1 - u**2)[None, :] * a
    b, db = np.conj(a).T @ w_b, np.conj(da).T @ w_b
    dmu = np.concatenate([alpha * (da * b + a * db), a * b, 1j * a * b], axis=1)
    cov = a @ z @ np.conj(a).T + noise * np.eye(m)
    ci = np.linalg.inv(cov)
    fim = 2 * np.real(np.conj(dmu).T @ ci @ dmu)
    dcs = [np.outer(da[:, t], np.conj(a @ z[:, t])) + np.outer(a @ z[:, t], np.conj(da[:, t])) for t in range(len(u))]
    for t, dt in enumerate(dcs):
        for s, ds in enumerate(dcs):
            fim[t, s] += np.real(np.trace(ci @ dt @ ci @ ds))
    return fim


def test_reduced_fim_equals_dense_formula() -> None:
    """The 2T x 2T reduced FIM equals eq. (21) evaluated with full M x M matrices (any PSD Z, 1..3 targets, M up to
    64), so nothing is lost by working in the span of the steering vectors and their derivatives."""
    rng = np.random.default_rng(7)
    for _ in range(30):
        t, m = int(rng.integers(1, 4)), int(rng.choice([4, 8, 16, 64]))
        u = np.sort(rng.uniform(-0.9, 0.9, t))
        alpha = 1e-4 * _crandn(rng, t)
        w_b = _crandn(rng, m)
        c = 1e-3 * _crandn(rng, 3, t)
        z = np.conj(c).T @ c
        noise = 10.0 ** rng.uniform(-9, -6)
        dense = _fim_dense(u, alpha, w_b, z, noise, m)
        np.testing.assert_allclose(
            fisher_information_z(u, alpha, w_b, z, noise, m), dense, rtol=1e-8, atol=1e-10 * np.abs(dense).max()
        )


def test_crb_gradient_in_z_matches_differences() -> None:
    """d CRB_t = Tr(G_t dZ) for Hermitian dZ: the analytic gradient against central differences, T = 1..3.

    The difference quotient is taken at steps 1e-4 .. 1e-7 and the best one must agree to 1e-6 relative: at a fixed
    step, rounding in the CRB's solves (amplified by the FIM's condition number, which depends on the CPU's LAPACK
    path) or truncation can reach ~2e-6 on some of these instances; a wrong gradient is off at every step.
    """
    rng = np.random.default_rng(3)
    for _ in range(20):
        t, m = int(rng.integers(1, 4)), 8
        gram, phi = bs_echo_model(np.sort(rng.uniform(-0.8, 0.8, t)), _crandn(rng, t), _crandn(rng, m), m)
        c = _crandn(rng, 2, t)
        z = np.conj(c).T @ c
        crb, grad = crb_and_gradient_reduced(gram, phi, z, 0.5)
        d = _crandn(rng, t, t)
        d = d + np.conj(d).T
        analytic = np.real(np.einsum("tab,ba->t", grad, d))
        scale = np.abs(analytic) + 1e-9 * np.abs(crb).max()
        errors = []
        for h in (1e-4, 1e-5, 1e-6, 1e-7):
            fd = (crb_reduced(gram, phi, z + h * d, 0.5) - crb_reduced(gram, phi, z - h * d, 0.5)) / (2 * h)
            errors.append(np.max(np.abs(fd - analytic) / scale))
        assert min(errors) < 1e-6, errors


def test_one_target_phases_do_not_matter() -> None:
    """T = 1: the CRB depends on |alpha_bs| and |alpha_us| only (eq. (6)), for any beams; and it equals eq. (6)."""
    rng = np.random.default_rng(11)
    for _ in range(20):
        csi = random_slot(rng, int(rng.integers(1, 4)), 1, 1, 8)
        w = _crandn(rng, csi.n_uavs, 8) * 3.0
        base = target_crbs(csi, w)[0]
        turned = replace(
            csi,
            alpha_us=csi.alpha_us * np.exp(1j * rng.uniform(0, 2 * np.pi, csi.alpha_us.shape)),
            sensing=replace(csi.sensing, alpha_bs=csi.sensing.alpha_bs * np.exp(1j * rng.uniform(0, 2 * np.pi))),
        )
        assert target_crbs(turned, w)[0] == pytest.approx(base, rel=1e-10)
        s = csi.sensing
        zeta = float(np.real(echo_covariance(csi, w))[0, 0])
        bs_gain = abs(np.vdot(_ula(s.sin_theta_bs[0], s.n_bs), s.w_b)) ** 2
        assert base == pytest.approx(
            float(crb_closed_form(s.alpha_bs[0], bs_gain, zeta, s.sin_theta_bs[0], s.n_bs, s.noise)), rel=1e-9
        )


def test_two_target_phases_matter() -> None:
    """T = 2: redrawing the relative phases of the echoes changes the CRBs of the same beams (by more than 1 % for
    some draw), so the phases must be part of the slot."""
    rng = np.random.default_rng(12)
    changes = []
    for _ in range(10):
        csi = random_slot(rng, 2, 2, 1, 8)
        w = make_beamformer("mrt")(csi).w
        base = crb_objective(csi, w)
        turned = replace(csi, alpha_us=csi.alpha_us * np.exp(1j * rng.uniform(0, 2 * np.pi, csi.alpha_us.shape)))
        changes.append(abs(crb_objective(turned, w) / base - 1))
    assert max(changes) > 1e-2


def test_crb_objective_is_neither_convex_nor_concave_in_z() -> None:
    """Why sdr needs sequential convex approximation: along segments between echo covariances of feasible beams of
    realistic slots, the mean CRB violates midpoint convexity by more than 1 % (on some slots) and midpoint
    concavity by more than 1 % (on others), so no convex program in the lifted W_k has it as objective."""
    rng = np.random.default_rng(5)
    worst_convex, worst_concave = 0.0, 0.0
    for _ in range(10):
        csi = random_slot(rng, 2, 2, 1, 8)
        gram, phi = csi.sensing.echo_model

        def random_z(n: int, csi: SlotCSI = csi) -> np.ndarray:
            w = _crandn(rng, n, 2, 8)
            w *= np.sqrt(csi.p_max * rng.uniform(0, 1, (n, 2)))[..., None] / np.linalg.norm(w, axis=-1, keepdims=True)
            return echo_covariance(csi, w)

        z1, z2 = random_z(200), random_z(200)

        def f(z: np.ndarray, gram: np.ndarray = gram, phi: np.ndarray = phi, csi: SlotCSI = csi) -> np.ndarray:
            return np.mean(crb_reduced(gram, phi, z, csi.sensing.noise), axis=-1)

        excess = f(0.5 * (z1 + z2)) / (0.5 * (f(z1) + f(z2))) - 1
        worst_convex, worst_concave = max(worst_convex, excess.max()), min(worst_concave, excess.min())
    assert worst_convex > 1e-2 and worst_concave < -1e-2, (worst_convex, worst_concave)


def test_sensing_csi_validation() -> None:
    u, a, w = np.array([0.1, 0.5]), np.array([1e-4, 2e-4j]), np.ones(8, complex)
    with pytest.raises(ValueError, match="alpha_bs"):
        SensingCSI(u, a[:1], w, 1e-7)
    with pytest.raises(ValueError, match="noise"):
        SensingCSI(u, a, w, 0.0)
    with pytest.raises(ValueError, match="w_b"):
        SensingCSI(u, a, np.ones((2, 8)), 1e-7)
    with pytest.raises(ValueError, match="objective"):
        crb_objective(random_slot(np.random.default_rng(0), 1, 2, 1, 4), np.zeros((1, 4)), "median")


# --------------------------------------------------------------------------------------------- one target


@pytest.mark.parametrize("kind", ["mean", "max", "sum"])
def test_one_target_every_beamformer_is_exact(kind: str) -> None:
    """T = 1, one CU: sdr (any objective) and crb_fast equal the closed form to 1e-9, and random reflection phases
    change neither the beams' objective nor the CRB."""
    rng = np.random.default_rng(21)
    sdr, fast, exact = SDRBeamformer(objective=kind), CRBFastBeamformer(objective=kind), ExactBeamformer()
    for _ in range(8):
        csi = random_slot(rng, int(rng.integers(1, 3)), 1, 1, 8, gamma_db=float(rng.choice([10.0, 20.0])))
        ref = objective(csi, exact(csi).w)
        for bf in (sdr, fast):
            w = bf(csi).w
            assert_feasible(csi, w)
            assert objective(csi, w) == pytest.approx(ref, rel=1e-9)
            assert crb_objective(csi, w, kind) == pytest.approx(crb_objective(csi, exact(csi).w, kind), rel=1e-9)


def paper_slot(y: float, gamma_db: float, phase: complex) -> SlotCSI:
    """The paper's scenario (Sec. IV, Table I) with the UAV at (25, y, 30): BS (0, 25, 10) with M = 8 along y and
    48 dBm on a(theta_bs)/sqrt(M), UAV with L = 8 along x and 40 dBm, target (40, 30, 1.5) with RCS 4 m^2, CU
    (10, 20, 1.5), lambda = 0.125 m, 8 dBi, beta0 = -30 dB, K_R = 9, sigma^2 = -40 dBm; ``phase`` multiplies
    both reflection coefficients."""
    from marl_isac.physics.arrays import steering_vector
    from marl_isac.physics.channels import bs_cu_channel, rician_scatter, uav_cu_channel
    from marl_isac.physics.geometry import direction_cosine, distance
    from marl_isac.physics.radar import reflection_coefficient

    bs, uav = np.array([0.0, 25.0, 10.0]), np.array([25.0, y, 30.0])
    tgt, cu = np.array([40.0, 30.0, 1.5]), np.array([10.0, 20.0, 1.5])
    ax_bs, ax_u = np.array([0.0, 1.0, 0.0]), np.array([1.0, 0.0, 0.0])
    g = 10**0.8
    u_bt = direction_cosine(bs, tgt, ax_bs)
    w_b = np.sqrt(10**1.8) * steering_vector(u_bt, 8) / np.sqrt(8)
    scatter = rician_scatter(np.random.default_rng(int(y)), (8,))
    h_bc = bs_cu_channel(direction_cosine(bs, cu, ax_bs), distance(bs, cu), 8, 1e-3, 9.0, scatter)
    d_bt = distance(bs, tgt)
    alpha_bs = reflection_coefficient(d_bt, d_bt, 0.125, 4.0, g, g) * phase
    alpha_us = reflection_coefficient(distance(uav, tgt), d_bt, 0.125, 4.0, g, g) * phase
    return SlotCSI(
        steering_vector(direction_cosine(uav, tgt, ax_u), 8)[None, None], np.array([[alpha_us]]),
        steering_vector(direction_cosine(uav, bs, ax_u), 8)[None],
        uav_cu_channel(direction_cosine(uav, cu, ax_u), distance(uav, cu), 8, 1e-3)[None, None],
        np.array([abs(h_bc @ w_b) ** 2]), 1e-7, 10 ** (gamma_db / 10), np.array([10.0]),
        SensingCSI(np.array([u_bt]), np.array([alpha_bs]), w_b, 1e-7),
    )  # fmt: skip


@pytest.mark.parametrize("gamma_db", [10.0, 15.0, 20.0])
def test_paper_geometry_exact_equals_sdr_and_crb_fast(gamma_db: float) -> None:
    """The paper's one-target scenario along the UAV's path, with a complex reflection phase: sdr (every objective,
    and the surrogate) and crb_fast give the closed form's illumination to 1e-9, hence its CRB; the phase changes
    neither the beams' objective nor the CRB."""
    exact = ExactBeamformer()
    bfs = [SDRBeamformer(objective=k) for k in ("mean", "max", "sum", "surrogate")] + [CRBFastBeamformer()]
    tested = 0
    for y in np.linspace(0.0, 50.0, 6):
        csi = paper_slot(float(y), gamma_db, np.exp(0.7j))
        if csi.interference_budget()[0] < 0:
            continue
        tested += 1
        ref = objective(csi, exact(csi).w)
        plain = paper_slot(float(y), gamma_db, 1.0)
        assert objective(plain, exact(plain).w) == pytest.approx(ref, rel=1e-12)
        assert crb_objective(plain, exact(plain).w) == pytest.approx(crb_objective(csi, exact(csi).w), rel=1e-10)
        for bf in bfs:
            w = bf(csi).w
            assert_feasible(csi, w)
            assert objective(csi, w) == pytest.approx(ref, rel=1e-9), bf
    assert tested >= 2


def test_one_target_two_cus_fast_matches_sdr() -> None:
    """T = 1 with two CUs (no closed form): crb_fast maximises the illumination as well as the SDR (tight here)."""
    rng = np.random.default_rng(22)
    sdr, fast = SDRBeamformer(), CRBFastBeamformer()
    for _ in range(8):
        csi = random_slot(rng, int(rng.integers(1, 4)), 1, 2, 6)
        ws, wf = sdr(csi).w, fast(csi).w
        assert_feasible(csi, wf)
        assert objective(csi, wf) >= objective(csi, ws) * (1 - 1e-6)


def test_sqp_correction_reaches_the_linearised_constraint_values() -> None:
    """The line search's second-order correction puts a perturbed point back on each constraint of the QP's active
    set at its requested (linearised) value, also where that value is inside the feasible set (< 0, a constraint
    the step only approaches), and leaves it feasible; correcting onto the boundary instead, or not at all, would
    leave a residual of the size of the value or of the perturbation."""
    rng = np.random.default_rng(7)
    for _ in range(5):
        red = reduce_slots(random_slot(rng, 2, 2, 2, 6))
        prob = sqp_module.ReducedProblem(red, "illumination", None)
        z = 0.8 * crb_fast_module.start_points(red, 1, rng)[:, 2]  # a random direction, strictly inside
        x = np.concatenate([z.real.reshape(1, -1), z.imag.reshape(1, -1)], axis=-1)
        y = x + 1e-3 * np.linalg.norm(x) * rng.standard_normal(x.shape)
        act = np.array([[True, False, True, False]])  # UAV 0's power and CU 0's interference
        target, _ = prob.quadratic(x[:, None])  # the unperturbed point's values (< 0)
        out = sqp_module._correct(prob, y[:, None], act, target)
        g_out, _ = prob.quadratic(out)
        assert np.max(np.abs(g_out[0, 0, act[0]] - target[0, 0, act[0]])) <= 1e-9
        assert np.all(g_out <= 1e-12)


def test_illumination_dual_certifies_the_sqp_optimum() -> None:
    """T = 1, C in {1, 2}, K in 1..3 (64 slots in one batch): the dual of crb_fast certifies (duality gap <= 1e-10)
    on nearly every slot, its beams are feasible, and the SQP from all its starts never finds more illumination
    (the dual value is an upper bound: a wrong gradient, Hessian or certificate would show here)."""
    rng = np.random.default_rng(23)
    for k, c in ((1, 1), (2, 2), (3, 2)):
        csis = [random_slot(rng, k, 1, c, 6, gamma_db=float(rng.choice([0.0, 10.0, 20.0]))) for _ in range(64)]
        red = reduce_slots(stack(csis))
        z, certified = crb_fast_module.illumination_dual(red)
        assert np.mean(certified) >= 0.9
        w = red.beams(z)
        zero = np.zeros((64, 0, k, red.shape[-1]), dtype=complex)
        z_sqp, _ = crb_fast_module.solve_reduced(red, "illumination", None, starts=zero)  # the SQP, no dual
        w_sqp = red.beams(z_sqp)
        for i, csi in enumerate(csis):
            assert_feasible(csi, w[i])
            if certified[i]:
                assert objective(csi, w[i]) >= objective(csi, w_sqp[i]) * (1 - 1e-9)


# --------------------------------------------------------------------------------------------- optimality


def test_crb_fast_near_multistart_optimum() -> None:
    """60 random slots (K 1..3, T 2..3, C 1..2, L 4..8, tight budgets on a fifth; 31 of the 36 shapes): crb_fast's
    mean CRB is never more than 1 % above the best of a multi-start SLSQP over the full null space (from a random
    point and from the beam under test), and within 0.1 % in the median; every beam meets (12b)-(12d) (300 slots per
    objective and 6 restarts: the slow test below)."""
    csis = instances(100, 60)
    fast = CRBFastBeamformer()
    beams = [fast(c).w for c in csis]
    for c, w in zip(csis, beams, strict=True):
        assert_feasible(c, w)
    g = gaps(csis, beams, "mean", restarts=1)
    assert np.max(g) <= 1e-2, np.sort(g)[-5:]
    assert np.median(g) <= 1e-3


def test_sdr_near_multistart_optimum() -> None:
    """8 random slots: sdr (SCA with SDR steps) is never more than 1 % above the multi-start optimum, within
    0.1 % in the median, and feasible; the surrogate objective of Algorithm 1 is markedly worse in the median (8 %
    there; 100 slots per objective: the slow test below)."""
    csis = instances(200, 8, n_ant=(4, 6))
    sdr, sur = SDRBeamformer(), SDRBeamformer(objective="surrogate")
    beams = [sdr(c).w for c in csis]
    for c, w in zip(csis, beams, strict=True):
        assert_feasible(c, w)
    g = gaps(csis, beams, "mean", restarts=1)
    assert np.max(g) <= 1e-2, np.sort(g)[-5:]
    assert np.median(g) <= 1e-3
    old = np.array([crb_objective(c, sur(c).w) / crb_objective(c, w) - 1 for c, w in zip(csis, beams, strict=True)])
    assert np.median(old) > 1e-2 and np.min(old) >= -1e-6


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["mean", "max", "sum"])
def test_fast_and_sdr_near_multistart_optimum_many(kind: str) -> None:
    """Several hundred slots per objective (pytest -m slow): the same bounds, L up to 8, more restarts."""
    csis = instances({"mean": 300, "max": 301, "sum": 302}[kind], 300)
    fast = CRBFastBeamformer(objective=kind)
    beams = [fast(c).w for c in csis]
    for c, w in zip(csis, beams, strict=True):
        assert_feasible(c, w)
    g = gaps(csis, beams, kind, restarts=6)
    assert np.max(g) <= 1e-2 and np.median(g) <= 1e-3, np.sort(g)[-5:]
    sub = csis[:100]
    sdr = SDRBeamformer(objective=kind)
    beams = [sdr(c).w for c in sub]
    for c, w in zip(sub, beams, strict=True):
        assert_feasible(c, w)
    g = gaps(sub, beams, kind, restarts=6)
    assert np.max(g) <= 1e-2 and np.median(g) <= 1e-3, np.sort(g)[-5:]


@pytest.mark.parametrize("kind", ["max", "sum"])
def test_other_objectives_near_optimum(kind: str) -> None:
    """max and sum: crb_fast (8 slots) and sdr (3 slots) within 1 % of the multi-start optimum of the same
    objective, and each at least as good on its own objective as the mean-CRB beams."""
    csis = instances(400 + len(kind), 8, n_ant=(4, 6))
    mean = CRBFastBeamformer()
    for bf, sub in ((CRBFastBeamformer(objective=kind), csis), (SDRBeamformer(objective=kind), csis[:3])):
        beams = [bf(c).w for c in sub]
        assert np.max(gaps(sub, beams, kind, restarts=1)) <= 1e-2
        for c, w in zip(sub, beams, strict=True):
            assert_feasible(c, w)
            assert crb_objective(c, w, kind) <= crb_objective(c, mean(c).w, kind) * (1 + 1e-6)


def test_reduced_basis_sdr_equals_full_basis() -> None:
    """The SDPs over span{P a_kt, P H_uc^H} reach the same CRB as over the whole null space (Algorithm 1's basis)."""
    for csi in instances(500, 2, n_ant=(5,)):
        full = SDRBeamformer(basis="full")(csi).w
        red = SDRBeamformer(basis="reduced")(csi).w
        assert crb_objective(csi, red) == pytest.approx(crb_objective(csi, full), rel=1e-6)


# --------------------------------------------------------------------------------------------- batch, edge cases


def test_crb_fast_batched_equals_per_slot() -> None:
    """A stack of slots (leading batch axis) gives the same beams' objectives and statuses as one call per slot."""
    rng = np.random.default_rng(31)
    csis = [random_slot(rng, 2, 2, 2, 6) for _ in range(6)]
    csis[2] = replace(csis[2], signal_cu=np.array([0.5, 1.0]) * csis[2].gamma * csis[2].noise_cu)  # infeasible
    fast = CRBFastBeamformer()
    batched = fast(stack(csis))
    assert batched.w.shape == (6, 2, 6) and batched.status.shape == (6, 2)
    for i, c in enumerate(csis):
        one = fast(c)
        assert list(batched.status[i]) == list(one.status)
        assert crb_objective(c, batched.w[i]) == pytest.approx(crb_objective(c, one.w), rel=1e-9)
        assert_feasible(c, batched.w[i]) if c.interference_budget().min() >= 0 else None
    assert list(batched.status[2]) == [STATUS_INFEASIBLE] * 2 and np.all(batched.w[2] == 0)


@pytest.mark.parametrize("kind", ["sdr", "crb_fast"])
def test_infeasible_slot_is_silent(kind: str) -> None:
    csi = random_slot(np.random.default_rng(41), 2, 2, 2, 6)
    bad = replace(csi, signal_cu=np.array([2.0, 0.5]) * csi.gamma * csi.noise_cu)
    assert bad.interference_budget().min() < 0
    res = make_beamformer(kind)(bad)
    assert np.all(res.w == 0) and list(res.status) == [STATUS_INFEASIBLE] * 2


@pytest.mark.parametrize("kind", ["sdr", "crb_fast"])
def test_edge_geometries_feasible(kind: str) -> None:
    """L = 2 (one-dimensional null spaces), a CU with a zero budget (no interference allowed at all), three UAVs
    and two CUs: feasible beams, never worse than silence."""
    rng = np.random.default_rng(42)
    bf = make_beamformer(kind)
    cases = [random_slot(rng, 2, 2, 1, 2), random_slot(rng, 3, 3, 2, 4)]
    zero = random_slot(rng, 2, 2, 2, 6)
    budget = zero.interference_budget()
    cases.append(replace(zero, signal_cu=zero.gamma * (np.array([0.0, budget[1]]) + zero.noise_cu)))
    for csi in cases:
        res = bf(csi)
        assert_feasible(csi, res.w)
        silent = crb_objective(csi, np.zeros_like(res.w))
        assert crb_objective(csi, res.w) <= silent * (1 + 1e-12)
        assert set(res.status) <= {STATUS_OK, "silent"}
    assert interference(cases[2], bf(cases[2]).w)[0] <= 1e-9 * cases[2].noise_cu


def test_sdr_solver_failure_falls_back_with_warning(monkeypatch: pytest.MonkeyPatch) -> None:
    def boom(*args: object, **kwargs: object) -> None:
        raise cp.SolverError("simulated failure")

    monkeypatch.setattr(cp.Problem, "solve", boom)
    csi = random_slot(np.random.default_rng(51), 2, 2, 2, 6)
    with pytest.warns(RuntimeWarning, match="falling back"):
        res = SDRBeamformer()(csi)
    assert list(res.status) == [STATUS_FALLBACK] * 2
    assert_feasible(csi, res.w)
    assert crb_objective(csi, res.w) < crb_objective(csi, np.zeros_like(res.w))


def test_crb_fast_numerical_failure_falls_back_with_warning(monkeypatch: pytest.MonkeyPatch) -> None:
    def broken(*args: object, **kwargs: object) -> np.ndarray:
        raise np.linalg.LinAlgError("simulated singular matrix")

    monkeypatch.setattr(crb_fast_module, "sqp_solve", broken)
    csi = random_slot(np.random.default_rng(52), 2, 2, 1, 6)
    with pytest.warns(RuntimeWarning, match="falling back"):
        res = CRBFastBeamformer()(csi)
    assert list(res.status) == [STATUS_FALLBACK] * 2
    assert_feasible(csi, res.w)


def test_crb_fast_failure_of_one_slot_leaves_the_others_of_its_batch_alone(monkeypatch: pytest.MonkeyPatch) -> None:
    """A LinAlgError that numpy raises for a whole batch because of one slot sends only that slot to the MRT
    fallback: the other slots get the answer they get alone (it sent the whole batch to MRT)."""
    real = crb_fast_module.sqp_solve

    def fragile(prob, x0, *args, **kwargs):  # fails wherever the marked slot (P_um = 7 W) is in the batch
        if np.any(prob.red.p_max == 7.0):
            raise np.linalg.LinAlgError("simulated singular matrix")
        return real(prob, x0, *args, **kwargs)

    rng = np.random.default_rng(54)
    csis = [random_slot(rng, 2, 2, 1, 6) for _ in range(3)]
    csis[1] = replace(csis[1], p_max=np.array([7.0, 7.0]))
    alone = [CRBFastBeamformer()(c) for c in (csis[0], csis[2])]
    monkeypatch.setattr(crb_fast_module, "sqp_solve", fragile)
    with pytest.warns(RuntimeWarning):
        res = CRBFastBeamformer()(stack(csis))
    assert list(res.status[1]) == [STATUS_FALLBACK] * 2
    for i, one in zip((0, 2), alone, strict=True):
        assert list(res.status[i]) == list(one.status) == [STATUS_OK] * 2
        assert crb_objective(csis[i], res.w[i]) == pytest.approx(crb_objective(csis[i], one.w), rel=1e-12)


def test_slot_without_sensing_uses_the_surrogate_once_warned() -> None:
    csi = replace(random_slot(np.random.default_rng(53), 2, 2, 1, 6), sensing=None)
    for bf in (SDRBeamformer(), CRBFastBeamformer()):
        with pytest.warns(RuntimeWarning, match="sensing"):
            w = bf(csi).w
        assert_feasible(csi, w)
        with warnings.catch_warnings():
            warnings.simplefilter("error", RuntimeWarning)
            bf(csi)  # warned once per instance
    with pytest.raises(ValueError, match="sensing"):
        crb_objective(csi, w)


def test_factory_objective_and_errors() -> None:
    assert make_beamformer("crb_fast", objective="max").objective == "max"
    assert make_beamformer("sdr", objective="surrogate").objective == "surrogate"
    with pytest.raises(ValueError, match="objective"):
        make_beamformer("crb_fast", objective="surrogate")
    with pytest.raises(ValueError, match="basis"):
        SDRBeamformer(basis="half")


def test_crb_slepian_bangs_unchanged_by_the_z_route() -> None:
    """crb_slepian_bangs (now through Z) still equals the dense eq. (21) for K UAVs with complex couplings."""
    rng = np.random.default_rng(61)
    u, alpha, w_b = np.array([-0.3, 0.4]), 1e-4 * _crandn(rng, 2), _crandn(rng, 8)
    alpha_us, gain = 1e-4 * _crandn(rng, 3, 2), 5 * _crandn(rng, 3, 2)
    c = alpha_us * gain
    dense = _fim_dense(u, alpha, w_b, c.T @ np.conj(c), 1e-8, 8)
    np.testing.assert_allclose(
        crb_slepian_bangs(u, alpha, w_b, alpha_us, gain, 1e-8, 8), np.diag(np.linalg.inv(dense))[:2], rtol=1e-8
    )


# --------------------------------------------------------------------------------------------- reflection phases
def _scene(name: str, **overrides: object) -> Scene:
    return Scene(load_scenario(name, {k.replace("__", "."): v for k, v in overrides.items()}))


def _slot_positions(scene: Scene, frac: float) -> np.ndarray:
    """The UAVs at fraction ``frac`` of their straight start-to-end paths, (K, 3) m."""
    s = scene.scenario
    return np.array([u.start_xyz_m + frac * (u.end_xyz_m - u.start_xyz_m) for u in s.uavs])


def test_reflection_coefficient_phase_models() -> None:
    """The three phase models against their definitions: magnitude unchanged (the radar equation), random = the
    given scattering phase, geometric = exp(-j 2 pi (d_T + d_R) / lambda) written out here, zero = real."""
    rng = np.random.default_rng(3)
    d_t, d_r = rng.uniform(10.0, 3000.0, 6), rng.uniform(10.0, 3000.0, 6)
    lam, rcs, g = 0.125, 4.0, 10**0.8
    size = np.sqrt(g * g * lam**2 * rcs / ((4 * np.pi) ** 3 * d_t**2 * d_r**2))
    assert np.allclose(reflection_coefficient(d_t, d_r, lam, rcs, g, g), size, rtol=1e-12)
    psi = rng.uniform(0, 2 * np.pi, 6)
    rand = reflection_coefficient(d_t, d_r, lam, rcs, g, g, phase="random", scatter_phase=psi)
    assert np.allclose(rand, size * (np.cos(psi) + 1j * np.sin(psi)), rtol=1e-12)
    geo = reflection_coefficient(d_t, d_r, lam, rcs, g, g, phase="geometric")
    path = d_t + d_r
    assert np.allclose(geo, size * (np.cos(2 * np.pi * path / lam) - 1j * np.sin(2 * np.pi * path / lam)), rtol=1e-9)
    zero = reflection_coefficient(d_t, d_r, lam, rcs, g, g, phase="zero")
    assert zero.dtype == complex and np.all(zero.imag == 0) and np.allclose(zero.real, size, rtol=1e-12)
    with pytest.raises(ValueError, match="reflection_phase = 'magic'"):
        reflection_coefficient(d_t, d_r, lam, rcs, g, g, phase="magic")
    with pytest.raises(ValueError, match="scatter_phase"):
        reflection_coefficient(d_t, d_r, lam, rcs, g, g, phase="random")


def test_scene_reflection_uses_the_stated_paths() -> None:
    """Scene: geometric alpha_bs,t has d_T + d_R = 2 |BS - target t|, alpha_us,kt has |UAV k - target t| +
    |target t - BS|; random gives every path through target t the same phase psi_t."""
    geo = _scene("two_uav_two_target", radio__reflection_phase="geometric")
    pos = _slot_positions(geo, 0.3)
    lam = geo.radio.wavelength_m
    a_bs, a_us = geo.reflection(pos)
    d_bt = np.linalg.norm(geo.target_pos - geo.bs_pos, axis=-1)
    d_ut = np.linalg.norm(pos[:, None, :] - geo.target_pos[None], axis=-1)
    assert np.allclose(np.exp(1j * np.angle(a_bs)), np.exp(-2j * np.pi * 2 * d_bt / lam), atol=1e-9)
    assert np.allclose(np.exp(1j * np.angle(a_us)), np.exp(-2j * np.pi * (d_ut + d_bt) / lam), atol=1e-9)
    rnd = _scene("two_uav_two_target", radio__reflection_phase="random")
    psi = np.array([0.4, 2.9])
    a_bs, a_us = rnd.reflection(pos, psi)
    assert np.allclose(np.angle(a_bs), psi) and np.allclose(np.angle(a_us), np.broadcast_to(psi, (2, 2)))
    zero = _scene("two_uav_two_target", radio__reflection_phase="zero")
    assert np.all(zero.reflection(pos)[1].imag == 0)
    with pytest.raises(ValueError, match="reflection_phase = 'zero'"):
        zero.reflection(pos, psi)


@pytest.mark.parametrize("kind", ["exact", "sdr", "crb_fast", "mrt", "mrt_power", "off"])
def test_one_target_three_phase_models_same_crb(kind: str) -> None:
    """T = 1 (the paper scenario): the three phase models give the same CRB to 1e-9 for every beamformer, through
    the Scene and through the general Slepian-Bangs FIM with the slot's complex coefficients."""
    rng = np.random.default_rng(7)
    bf = make_beamformer(kind)
    for frac in (0.1, 0.5, 0.8):
        scatter = rician_scatter(rng, (1, 8))
        psi = rng.uniform(0, 2 * np.pi, 1)
        crbs = []
        for model in ("zero", "geometric", "random"):
            scene = _scene("paper", radio__reflection_phase=model)
            pos = _slot_positions(scene, frac)
            out = scene.slot(pos, scatter, bf, power=np.array([0.5]), phase=psi if model == "random" else None)
            if model != "zero":
                assert abs(np.angle(out.csi.alpha_us[0, 0])) > 1e-3  # the phase is really there
            alpha_bs = scene.reflection(pos, psi if model == "random" else None)[0]
            gain = np.einsum("ktl,kl->kt", np.conj(out.csi.a_target), out.w_u)
            general = crb_slepian_bangs(scene.u_bt, alpha_bs, out.w_b, out.csi.alpha_us, gain,
                                        scene.radio.noise_sensing_w, scene.n_bs)
            assert general[0] == pytest.approx(out.crb[0], rel=1e-9)
            crbs.append(out.crb[0])
        assert crbs[1] == pytest.approx(crbs[0], rel=1e-9) and crbs[2] == pytest.approx(crbs[0], rel=1e-9)


def test_two_target_scene_phases_change_the_crb_but_not_the_fading() -> None:
    """T = 2 in the env: the random and geometric phases change the CRBs of the same slots; the fading stream (hence
    every CU's SNR with silent UAVs) is the same under every phase model; the UAVs' CSI carries the drawn phase."""
    runs = {}
    for model in ("zero", "random", "geometric"):
        env = VectorUavIsacEnv("two_uav_two_target", 2, beamformer="off", overrides={"radio.reflection_phase": model})
        env.reset(seed=[5, 6])
        sinr, crb = [env.current.sinr_db], [env.current.outcome.crb]
        for _ in range(4):
            env.step({a: np.zeros((2, 2)) for a in env.uav_agents})
            sinr.append(env.current.sinr_db)
            crb.append(env.current.outcome.crb)
        runs[model] = (np.array(sinr), np.array(crb), env.current.outcome.csi)
    for model in ("random", "geometric"):
        np.testing.assert_array_equal(runs[model][0], runs["zero"][0])
        assert np.max(np.abs(runs[model][1] / runs["zero"][1] - 1)) > 1e-3
    csi = runs["random"][2]
    psi = np.angle(csi.sensing.alpha_bs)  # (B, T)
    assert np.ptp(psi) > 0.1
    assert np.allclose(np.exp(1j * np.angle(csi.alpha_us)), np.exp(1j * psi)[:, None, :], atol=1e-12)


def test_vector_env_phases_match_parallel_env_per_copy() -> None:
    """reset(seed=[...]) gives copy i the episode (fading and scattering phases) of parallel_env reset(seed=s_i)."""
    seeds = [3, 14, 15]
    vec = VectorUavIsacEnv("two_uav_two_target", 3, beamformer="mrt")
    vec.reset(seed=seeds)
    rng = np.random.default_rng(0)
    actions = [rng.uniform(-1, 1, (3, 2, 2)) for _ in range(5)]
    vec_crb = [vec.current.outcome.crb]
    for a in actions:
        vec.step({f"uav_{k}": a[:, k] for k in range(2)})
        vec_crb.append(vec.current.outcome.crb)
    for i, s in enumerate(seeds):
        one = parallel_env("two_uav_two_target", beamformer="mrt")
        _, infos = one.reset(seed=s)
        got = [infos["bs_0"]["crb"]]
        for a in actions:
            _, _, _, _, infos = one.step({f"uav_{k}": a[i, k] for k in range(2)})
            got.append(infos["bs_0"]["crb"])
        np.testing.assert_allclose(np.array(got), np.array(vec_crb)[:, i], rtol=1e-12)


def test_perfect_csi_beams_beat_phase_blind_beams() -> None:
    """The UAVs design with the slot's phases known: crb_fast given the true complex coefficients does better on
    average than crb_fast designed for zero phases and evaluated under the true ones (the phases matter, T = 2)."""
    rng = np.random.default_rng(21)
    fast = CRBFastBeamformer()
    ratios = []
    for _ in range(12):
        csi = random_slot(rng, 2, 2, 1, 8)
        blind = replace(csi, alpha_us=np.abs(csi.alpha_us).astype(complex),
                        sensing=replace(csi.sensing, alpha_bs=np.abs(csi.sensing.alpha_bs).astype(complex)))
        ratios.append(crb_objective(csi, fast(csi).w) / crb_objective(csi, fast(blind).w))
    assert np.max(ratios) < 1 + 1e-3 and np.mean(ratios) < 0.99


def test_reflection_phase_config() -> None:
    """radio.reflection_phase: default random, round trip, one clear error naming the field for a bad value."""
    assert load_scenario("paper").radio.reflection_phase == "random"
    s = load_scenario("paper", {"radio.reflection_phase": "geometric"})
    assert s.radio.reflection_phase == "geometric"
    assert scenario_to_dict(s)["radio"]["reflection_phase"] == "geometric"
    with pytest.raises(ConfigError, match="radio.reflection_phase = 'magic'") as err:
        load_scenario("paper", {"radio.reflection_phase": "magic"})
    assert "\n" not in str(err.value) and "zero" in str(err.value)


# --------------------------------------------------------------------------------------------- BS sensing beam
def _min_gain(a: np.ndarray, w: np.ndarray) -> float:
    return float(np.min(np.abs(np.conj(a) @ w) ** 2) / np.vdot(w, w).real)


def test_sensing_direction_one_target_is_the_paper_beam() -> None:
    a = steering_vector(np.array([0.37]), 8)
    np.testing.assert_allclose(sensing_direction(a), a[0] / np.sqrt(8), rtol=1e-15, atol=0)


@pytest.mark.parametrize("u2", [0.2, 0.31, 0.45, 0.6, -0.5])
def test_sensing_direction_two_targets_closed_form_is_max_min(u2: float) -> None:
    """T = 2: equal gains, (M + |a_1^H a_2|) / 2 each, no worse than any phase on a fine grid; the old
    (a_1 + a_2)/||.|| is worse whenever a_1^H a_2 < 0 (targets in each other's odd sidelobes)."""
    m = 8
    a = steering_vector(np.array([0.05, u2]), m)
    s = sensing_direction(a)
    gains = np.abs(np.conj(a) @ s) ** 2
    rho = np.vdot(a[0], a[1])
    assert gains[0] == pytest.approx(gains[1], rel=1e-12)
    assert gains[0] == pytest.approx((m + abs(rho)) / 2, rel=1e-12)
    grid = np.linspace(0, 2 * np.pi, 4001)
    best = max(_min_gain(a, a[0] + np.exp(1j * p) * a[1]) for p in grid)
    assert gains[0] >= best * (1 - 1e-12)
    old = _min_gain(a, a[0] + a[1])
    if rho.real < -1e-3:
        assert old < gains[0] * (1 - 1e-3)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_sensing_direction_three_targets_vs_exhaustive_grid(seed: int) -> None:
    """T = 3: the search reaches the best of an exhaustive 181 x 181 grid of the two relative phases (to 1e-3)."""
    rng = np.random.default_rng(seed)
    a = steering_vector(np.sort(rng.uniform(-0.8, 0.8, 3)), 8)
    s = sensing_direction(a)
    grid = np.linspace(0, 2 * np.pi, 181)
    p2, p3 = np.meshgrid(grid, grid)
    phases = np.stack([np.zeros(p2.size), p2.ravel(), p3.ravel()], axis=-1)
    best = float(np.max(np.min(sensing_gains(a, phases), axis=-1)))
    assert _min_gain(a, s) >= best * (1 - 1e-3)
    assert np.all(sensing_phases(a) >= 0) and sensing_phases(a)[0] == 0.0


# --------------------------------------------------------------------------------------------- shipped scenarios
def _feasible_fraction(name: str, seeds: list[int]) -> float:
    """Share of feasible slots (every CU meets gamma without AN) along the straight start-to-end paths."""
    env = VectorUavIsacEnv(name, len(seeds), beamformer="off")
    obs, infos = env.reset(seed=seeds)
    line = StraightLine()
    ok = [infos["bs_0"]["feasibility"] == int(Feasibility.FEASIBLE)]
    while not env.done:
        actions = {a: np.stack([line.act(obs[a][i], env.context(a, i), True) for i in range(len(seeds))])
                   for a in env.uav_agents}
        obs, _, _, _, infos = env.step(actions)
        ok.append(infos["bs_0"]["feasibility"] == int(Feasibility.FEASIBLE))
    return float(np.mean(ok))


def test_shipped_multi_target_scenarios_are_mostly_feasible() -> None:
    """Every scenario in envs/ with T >= 2: at least 80 % of the slots along the straight paths are feasible over
    four seeds (measured: 100 % for two_uav_two_target with the "isac" BS beam; 93 % with "sensing" at 10 dB and
    26 % at 20 dB, the measurement in the scenario's comment)."""
    names = [n for n in available_scenarios() if load_scenario(n).n_targets >= 2]
    assert "two_uav_two_target" in names
    for name in names:
        assert _feasible_fraction(name, [0, 1, 2, 3]) >= 0.8, name


def test_slot_at_picks_every_batched_field_of_the_slot() -> None:
    """SlotCSI.at gives the slot's own values, the sensing noise and the power budgets included (it kept the whole
    batch's arrays, so a batched slot whose sigma_s^2 or P_um differ per slot could not be taken apart)."""
    rng = np.random.default_rng(41)
    a, b = random_slot(rng, 2, 2, 1, 4), random_slot(rng, 2, 2, 1, 4)
    b = replace(b, sensing=replace(b.sensing, noise=2e-7), p_max=np.array([10.0, 5.0]))
    batch = stack([a, b])
    for i, one in enumerate((a, b)):
        got = batch.at((i,))
        assert np.ndim(got.sensing.noise) == 0 and got.sensing.noise == one.sensing.noise
        assert np.array_equal(got.p_max, one.p_max)
        assert crb_objective(got, np.zeros((2, 4), dtype=complex)) == pytest.approx(
            crb_objective(one, np.zeros((2, 4), dtype=complex)), rel=1e-12)
