"""Beamformers of Sec. III-A: feasibility of (12b)-(12d), optimality of ``exact`` (eqs. (12)-(13)), Algorithm 1
(``sdr``, eq. (14)) against it, MRT (benchmark 3), infeasible slots, solver fallback and the factory."""

from __future__ import annotations

import warnings

import cvxpy as cp
import numpy as np
import pytest
from feasibility import REL, assert_feasible
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy.optimize import minimize

from marl_isac.beamforming import (
    BEAMFORMER_KINDS,
    STATUS_FALLBACK,
    STATUS_INFEASIBLE,
    STATUS_OK,
    BeamformerUnsupported,
    ExactBeamformer,
    MRTBeamformer,
    OffBeamformer,
    SlotCSI,
    interference,
    make_beamformer,
    objective,
)
from marl_isac.beamforming.exact import coupled_split, exact_single
from marl_isac.beamforming.nullspace import project
from marl_isac.beamforming.sdr import SDRBeamformer, _local_refine, _refine_powers, scale_to_boundary
from marl_isac.physics.arrays import steering_vector
from marl_isac.physics.channels import bs_cu_channel, rician_scatter, uav_cu_channel
from marl_isac.physics.geometry import direction_cosine, distance
from marl_isac.physics.radar import reflection_coefficient

SDR_SETTINGS = settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
FAST_SETTINGS = settings(max_examples=200, deadline=None)


def dbm(x: float) -> float:
    """dBm -> W."""
    return 10.0 ** (x / 10.0 - 3.0)


# --------------------------------------------------------------------------------------------- instances


def random_csi(
    seed: int,
    n_uavs: int = 1,
    n_targets: int = 1,
    n_cus: int = 1,
    n_ant: int | None = None,
    physical: bool | None = None,
) -> SlotCSI:
    """A random slot: directions as direction cosines, steering vectors of physics.arrays, L in 2..16.

    ``physical``: realistic magnitudes (|h| ~ 1e-4..3e-3, sigma^2 = 1e-7 W, P_um ~ 1-10 W, alpha ~ 1e-5..1e-3) or
    normalised ones (all O(1)); None draws either. Each CU's budget I_c is P_um ||h||^2 times 10^U(-6, 1), so the
    SINR constraint spans very active (I_c a millionth of what MRT would spend) to inactive.
    """
    rng = np.random.default_rng(seed)
    if n_ant is None:
        n_ant = int(rng.integers(2, 17))
    if physical is None:
        physical = bool(rng.integers(2))
    k, t, c, ll = n_uavs, n_targets, n_cus, n_ant
    a_target = steering_vector(rng.uniform(-1, 1, (k, t)), ll)
    a_bs = steering_vector(rng.uniform(-1, 1, k), ll)
    phase = np.exp(1j * rng.uniform(0, 2 * np.pi, (k, c, 1)))
    h_dir = np.conj(steering_vector(rng.uniform(-1, 1, (k, c)), ll)) * phase
    if physical:
        h_uc = 10 ** rng.uniform(-4, -2.5, (k, c, 1)) * h_dir
        p_max = 10 ** rng.uniform(0, 1, k)
        noise, alpha = 1e-7, 10 ** rng.uniform(-5, -3, (k, t))
    else:
        h_uc = rng.uniform(0.3, 3.0, (k, c, 1)) * h_dir
        p_max = rng.uniform(0.5, 2.0, k)
        noise, alpha = 1.0, rng.uniform(0.3, 3.0, (k, t))
    spend = np.sum(p_max[:, None] * np.sum(np.abs(h_uc) ** 2, axis=-1), axis=0)  # (C,)
    budget = spend * 10 ** rng.uniform(-6, 1, c)
    gamma = 10.0
    return SlotCSI(a_target, alpha, a_bs, h_uc, gamma * (budget + noise), noise, gamma, p_max)


def paper_csi(y: float, seed: int = 0, gamma_db: float = 10.0, n_ant: int = 8) -> SlotCSI:
    """The paper's scenario (Sec. IV, Table I) with the UAV at (25, y, 30): BS (0, 25, 10), array along y, M = 8,
    48 dBm on the beam a(theta_bs)/sqrt(M) toward the target; UAV array along x, L antennas, 40 dBm; target
    (40, 30, 1.5) with RCS 4 m^2; CU (10, 20, 1.5); lambda = 0.125 m, 8 dBi antennas, beta0 = -30 dB, K_R = 9,
    sigma^2 = -40 dBm. The Rician scatter of H_bc is drawn from a seeded Generator."""
    rng = np.random.default_rng(seed)
    bs, uav = np.array([0.0, 25.0, 10.0]), np.array([25.0, y, 30.0])
    target, cu = np.array([40.0, 30.0, 1.5]), np.array([10.0, 20.0, 1.5])
    axis_bs, axis_uav = np.array([0.0, 1.0, 0.0]), np.array([1.0, 0.0, 0.0])
    n_bs, wavelength, gain, beta0, k_r = 8, 0.125, 10**0.8, 1e-3, 9.0
    w_b = np.sqrt(dbm(48.0)) * steering_vector(direction_cosine(bs, target, axis_bs), n_bs) / np.sqrt(n_bs)
    h_bc = bs_cu_channel(
        direction_cosine(bs, cu, axis_bs), distance(bs, cu), n_bs, beta0, k_r, rician_scatter(rng, (n_bs,))
    )
    signal = abs(h_bc @ w_b) ** 2
    a_t = steering_vector(direction_cosine(uav, target, axis_uav), n_ant)
    a_b = steering_vector(direction_cosine(uav, bs, axis_uav), n_ant)
    h_uc = uav_cu_channel(direction_cosine(uav, cu, axis_uav), distance(uav, cu), n_ant, beta0)
    alpha = reflection_coefficient(distance(uav, target), distance(target, bs), wavelength, 4.0, gain, gain)
    gamma = 10 ** (gamma_db / 10)
    return SlotCSI(
        a_t[None, None], np.array([[alpha]]), a_b[None], h_uc[None, None], np.array([signal]), dbm(-40.0), gamma,
        np.array([dbm(40.0)]),
    )  # fmt: skip


def with_budget_scale(csi: SlotCSI, factor: float) -> SlotCSI:
    """The same slot with each CU's interference budget multiplied by ``factor``."""
    budget = csi.interference_budget() * factor
    signal = csi.gamma * (budget + csi.noise_cu)
    return SlotCSI(csi.a_target, csi.alpha_us, csi.a_bs, csi.h_uc, signal, csi.noise_cu, csi.gamma, csi.p_max)


def rel_gap(value: float, reference: float) -> float:
    """(reference - value) / reference (positive: value is worse)."""
    return (reference - value) / reference


# --------------------------------------------------------------------------------------------- feasibility


@FAST_SETTINGS
@given(seed=st.integers(0, 2**32 - 1), n_uavs=st.integers(1, 3))
def test_fast_beamformers_feasible(seed: int, n_uavs: int) -> None:
    csi = random_csi(seed, n_uavs=n_uavs)
    for bf in (ExactBeamformer(), MRTBeamformer(), OffBeamformer()):
        assert_feasible(csi, bf(csi).w)


@FAST_SETTINGS
@given(seed=st.integers(0, 2**32 - 1), n_targets=st.integers(1, 2), n_cus=st.integers(1, 3))
def test_mrt_feasible_several_targets_and_cus(seed: int, n_targets: int, n_cus: int) -> None:
    csi = random_csi(seed, n_uavs=2, n_targets=n_targets, n_cus=n_cus)
    assert_feasible(csi, MRTBeamformer()(csi).w)


@SDR_SETTINGS
@given(seed=st.integers(0, 2**32 - 1))
def test_sdr_matches_exact_single_uav(seed: int) -> None:
    csi = random_csi(seed)
    exact, sdr = ExactBeamformer()(csi), SDRBeamformer()(csi)
    assert_feasible(csi, exact.w)
    assert_feasible(csi, sdr.w)
    ref = objective(csi, exact.w)
    if ref > 0:
        assert abs(rel_gap(objective(csi, sdr.w), ref)) <= 1e-4


@settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2**32 - 1))
def test_sdr_matches_exact_two_uavs_one_cu(seed: int) -> None:
    csi = random_csi(seed, n_uavs=2, n_ant=int(np.random.default_rng(seed).integers(2, 10)))
    exact, sdr = ExactBeamformer()(csi), SDRBeamformer()(csi)
    assert_feasible(csi, exact.w)
    assert_feasible(csi, sdr.w)
    ref = objective(csi, exact.w)
    assert abs(rel_gap(objective(csi, sdr.w), ref)) <= 1e-4


def knapsack_optimum(csi: SlotCSI) -> float:
    """Optimum of (12) for K UAVs, one target and one CU with L = 2 (1-D null spaces): a fractional knapsack."""
    a = project(csi.a_bs, csi.a_target[:, 0])
    b = project(csi.a_bs, np.conj(csi.h_uc[:, 0]))
    gain = csi.alpha_us[:, 0] ** 2 * np.sum(np.abs(a) ** 2, -1)  # objective per W
    cost = np.abs(np.sum(np.conj(b) * a, -1)) ** 2 / np.sum(np.abs(a) ** 2, -1)  # interference per W
    left, best = csi.interference_budget()[0], 0.0
    for k in np.argsort(-gain / cost):
        p = min(csi.p_max[k], left / cost[k])
        best, left = best + p * gain[k], left - p * cost[k]
    return float(best)


def test_exact_two_uavs_parallel_channels() -> None:
    """L = 2 (b parallel to a in the 1-D null space): each UAV's problem is linear in its power, the budget must go
    to the UAV with the best gain per unit of interference (regression: the bisection split it evenly)."""
    for seed in range(20):
        csi = random_csi(seed, n_uavs=2, n_ant=2, physical=True)
        w = ExactBeamformer()(csi).w
        assert_feasible(csi, w)
        assert abs(rel_gap(objective(csi, w), knapsack_optimum(csi))) <= 1e-9


def bisection_split(a: np.ndarray, b: np.ndarray, weight: np.ndarray, budget: float, p_max: np.ndarray,
                    steps: int = 200) -> np.ndarray:
    """Reference for coupled_split on one slot, independent of its closed forms: plain bisection on log lam over
    [scale 1e-20, scale 1e20], each UAV's spend p_k |b_k^H v_k|^2 from the top eigenvector v_k of the L x L
    Lagrangian c_k a_k a_k^H - lam b_k b_k^H (numpy's eigh), the UAVs that jump inside the final bracket sharing
    the budget left at its top pro rata (their maximiser is not unique there)."""
    def spend(lam: float) -> np.ndarray:
        outer_a, outer_b = a[:, :, None] * np.conj(a[:, None, :]), b[:, :, None] * np.conj(b[:, None, :])
        q = weight[:, None, None] * outer_a - lam * outer_b
        v = np.linalg.eigh(q)[1][..., -1]  # (K, L), the top eigenvector of each UAV
        return p_max * np.abs(np.sum(np.conj(b) * v, axis=-1)) ** 2

    mrt = p_max * np.abs(np.sum(np.conj(a) * b, axis=-1)) ** 2 / np.sum(np.abs(a) ** 2, axis=-1)
    if mrt.sum() <= budget:
        return mrt
    scale = np.max(weight * np.sum(np.abs(a) ** 2, -1) / np.sum(np.abs(b) ** 2, -1))
    lo, hi = np.log(scale * 1e-20), np.log(scale * 1e20)
    assert spend(np.exp(lo)).sum() > budget >= spend(np.exp(hi)).sum()  # the reference's bracket is valid
    for _ in range(steps):
        mid = 0.5 * (lo + hi)
        if spend(np.exp(mid)).sum() > budget:
            lo = mid
        else:
            hi = mid
    top, bottom = spend(np.exp(hi)), spend(np.exp(lo))
    jump = np.maximum(bottom - top, 0.0)
    left = max(budget - top.sum(), 0.0)
    return top + left * (jump / jump.sum() if jump.sum() > 0 else 1.0 / len(top))


def split_instances(seed: int, n: int) -> list[tuple[np.ndarray, ...]]:
    """Random K-UAV instances (a, b projected, weight, budget, p_max) for K in 2..4, L in {2, 3, 4, 8}: generic ones
    and near-degenerate ones where P h is nearly parallel to P a_t (relative offsets 1e-3 .. 1e-12), where the
    target direction nearly coincides with the BS direction, and L = 2 (P h always parallel to P a_t)."""
    rng = np.random.default_rng(seed)
    powers = 10 ** rng.uniform(0, 1, 4)  # P_um of UAV k (one vector per seed: batched calls share p_max)
    out = []
    for i in range(n):
        k, n_ant = int(rng.integers(2, 5)), int(rng.choice([2, 3, 4, 8]))
        u_bs = rng.uniform(-1, 1, k)
        u_t = rng.uniform(-1, 1, k)
        kind = i % 4
        if kind == 2:  # target direction close to the BS direction: ||P a_t|| small
            u_t = np.clip(u_bs + 10.0 ** rng.uniform(-6, -2, k) * rng.choice([-1, 1], k), -1, 1)
        a_bs = steering_vector(u_bs, n_ant)
        a = project(a_bs, steering_vector(u_t, n_ant))
        h = np.conj(steering_vector(rng.uniform(-1, 1, k), n_ant)) * 10 ** rng.uniform(-4, -2.5, (k, 1))
        b = project(a_bs, np.conj(h))
        if kind == 1:  # the CU row nearly parallel to the target direction in the null space
            tilt = 10.0 ** rng.uniform(-12, -3, (k, 1))
            b = np.abs(b).sum(-1, keepdims=True) / n_ant * (a / np.linalg.norm(a, axis=-1, keepdims=True) + tilt * b)
        weight = 10 ** rng.uniform(-10, -6, k)
        p_max = powers[:k]
        mrt = p_max * np.abs(np.sum(np.conj(a) * b, axis=-1)) ** 2 / np.sum(np.abs(a) ** 2, axis=-1)
        out.append((a, b, weight, float(mrt.sum() * 10 ** rng.uniform(-6, 0.2)), p_max))
    return out


@pytest.mark.parametrize("seed", range(3))
def test_coupled_split_equals_plain_bisection(seed: int) -> None:
    """The K-UAV budget split (safeguarded Newton on the closed-form spends, bracketed by the single-UAV bounds)
    equals a plain 200-step bisection on eigendecompositions of the Lagrangians to 1e-12 of the budget, one
    instance at a time and all of them in one batched call, generic and near-degenerate geometry alike."""
    cases = split_instances(seed, 60)
    refs = [bisection_split(*case) for case in cases]
    for case, ref in zip(cases, refs, strict=True):
        got = coupled_split(*case)
        assert np.all(got >= 0)
        np.testing.assert_allclose(got, ref, rtol=0, atol=1e-12 * case[3])
        assert got.sum() <= case[3] * (1 + 1e-12)
    # batched: the instances of one (K, L) stacked along a batch axis give the same shares in one call
    batched = 0
    for shape in {c[0].shape for c in cases}:
        group = [(c, r) for c, r in zip(cases, refs, strict=True) if c[0].shape == shape]
        stacked = [np.stack([c[j] for c, _ in group]) for j in range(4)]
        err = np.abs(coupled_split(*stacked, group[0][0][4]) - np.stack([r for _, r in group]))
        assert np.all(err <= 1e-12 * stacked[3][:, None]), (shape, np.max(err / stacked[3][:, None]))
        batched += len(group)
    assert batched == len(cases)


def two_uav_tiny_budget_csi(n_ant: int, budget: float = 7.2112695e-05) -> SlotCSI:
    """The falsifying example of test_sdr_matches_exact_two_uavs_one_cu (K = 2, one CU, normalised magnitudes,
    I = 7.2e-5): UAV 0 has ~2600 times UAV 1's gain per unit of interference, so the optimum gives UAV 1 no power
    and the SDP leaves it at rounding level (~1e-19 W)."""
    sin_t, sin_b, sin_h = (
        np.array([-0.0830088878, 0.8700137017]),
        np.array([0.8936513915, -0.8064293726]),
        np.array([0.8166519349, 0.6211127132]),
    )
    phase = np.exp(1j * np.array([0.0056047369, 2.8480921031]))[:, None, None]
    h_uc = np.array([2.7417963472, 2.4949502975])[:, None, None] * np.conj(steering_vector(sin_h[:, None], n_ant))
    return SlotCSI(
        steering_vector(sin_t[:, None], n_ant), np.array([[1.2663576386], [0.3027699877]]),
        steering_vector(sin_b, n_ant), h_uc * phase, np.array([10.0 * (budget + 1.0)]), 1.0, 10.0,
        np.array([0.7441326584, 1.9684739496]),
    )  # fmt: skip


@pytest.mark.parametrize("n_ant", [2, 3])
def test_sdr_two_uavs_tiny_budget_regression(n_ant: int) -> None:
    """Regression: the LP power re-split saw the rounding-level UAV's interference coefficients (~1e-14, dropped by
    HiGHS) with a bound ~1e19, sent it to full power (infeasible), and the local refinement then climbed from that
    infeasible start to a worse local maximum (objective 0.000392 instead of 0.001055 for L = 2)."""
    csi = two_uav_tiny_budget_csi(n_ant)
    exact, sdr = ExactBeamformer()(csi), SDRBeamformer()(csi)
    assert_feasible(csi, exact.w)
    assert_feasible(csi, sdr.w)
    ref = objective(csi, exact.w)
    if n_ant == 2:
        assert abs(rel_gap(ref, knapsack_optimum(csi))) <= 1e-9
        assert ref == pytest.approx(0.0010552951656754, rel=1e-6)
    assert abs(rel_gap(objective(csi, sdr.w), ref)) <= 1e-6


@pytest.mark.parametrize("n_ant", [2, 3, 6])
def test_sdr_power_resplit_and_refine_keep_feasibility(n_ant: int) -> None:
    """_refine_powers and _local_refine from the exact beam with UAV 1 replaced by rounding-level power (1e-20 W) in
    a random null-space direction: both stay feasible and never lose objective against that start; for L = 2 (where
    the optimum gives UAV 1 no power) the start is the optimum and is kept."""
    csi = two_uav_tiny_budget_csi(n_ant)
    budget = csi.interference_budget()
    w = ExactBeamformer()(csi).w
    ref = objective(csi, w)
    rng = np.random.default_rng(n_ant)
    noise = project(csi.a_bs[1], rng.standard_normal(n_ant) + 1j * rng.standard_normal(n_ant))
    w[1] = 1e-10 * noise / np.linalg.norm(noise)
    s2, _ = scale_to_boundary(csi, w[None], budget)
    w = np.sqrt(min(float(s2[0]), 1.0)) * w
    assert_feasible(csi, w)
    start = objective(csi, w)
    for step in (_refine_powers, _local_refine):
        out = step(csi, w, budget)
        assert_feasible(csi, out)
        assert objective(csi, out) >= start * (1 - 1e-12)
        if n_ant == 2:
            assert objective(csi, out) >= ref * (1 - 1e-9)


def tiny_budget(csi: SlotCSI, fraction: float) -> SlotCSI:
    """The same slot with the CU's budget set to ``fraction`` of the interference of all UAVs at full power along
    their channel (sum_k P_um,k ||h_k||^2)."""
    spend = float(np.sum(csi.p_max * np.sum(np.abs(csi.h_uc[:, 0]) ** 2, axis=-1)))
    return with_budget_scale(csi, fraction * spend / csi.interference_budget()[0])


@pytest.mark.parametrize(("seed", "n_ant"), [(0, 4), (0, 8), (0, 14), (4, 4), (4, 8), (5, 16)])
def test_sdr_two_uavs_physical_tiny_budget(seed: int, n_ant: int) -> None:
    """Physical magnitudes with a budget 1e-9 of the full-power interference (I ~ 1e-13 W): with the CU rows divided
    by the MRT-scale interference the SDP's right-hand side was below the solver's accuracy and the SDR lost up to
    all of the objective (seed 0, L = 8); the preconditioned SDP matches exact."""
    csi = tiny_budget(random_csi(seed, n_uavs=2, n_ant=n_ant, physical=True), 1e-9)
    exact, sdr = ExactBeamformer()(csi), SDRBeamformer()(csi)
    assert_feasible(csi, exact.w)
    assert_feasible(csi, sdr.w)
    assert abs(rel_gap(objective(csi, sdr.w), objective(csi, exact.w))) <= 1e-6


@settings(max_examples=10, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2**32 - 1), n_ant=st.integers(2, 16), exponent=st.floats(-10.0, -3.0))
def test_sdr_matches_exact_two_uavs_tiny_budget(seed: int, n_ant: int, exponent: float) -> None:
    csi = tiny_budget(random_csi(seed, n_uavs=2, n_ant=n_ant), 10.0**exponent)
    exact, sdr = ExactBeamformer()(csi), SDRBeamformer()(csi)
    assert_feasible(csi, exact.w)
    assert_feasible(csi, sdr.w)
    if n_ant == 2:
        assert abs(rel_gap(objective(csi, exact.w), knapsack_optimum(csi))) <= 1e-9
    assert abs(rel_gap(objective(csi, sdr.w), objective(csi, exact.w))) <= 1e-4


@pytest.mark.parametrize("y", [0.0, 12.5, 25.0, 37.5, 50.0])
@pytest.mark.parametrize("gamma_db", [10.0, 20.0])
def test_paper_geometry_sdr_matches_exact(y: float, gamma_db: float) -> None:
    csi = paper_csi(y, seed=int(y), gamma_db=gamma_db)
    if csi.interference_budget()[0] < 0:
        csi = with_budget_scale(paper_csi(y, seed=int(y)), 1e-3)  # keep an active SINR constraint
    exact, sdr = ExactBeamformer()(csi), SDRBeamformer()(csi)
    assert_feasible(csi, exact.w)
    assert_feasible(csi, sdr.w)
    assert list(exact.status) == [STATUS_OK] and list(sdr.status) == [STATUS_OK]
    assert abs(rel_gap(objective(csi, sdr.w), objective(csi, exact.w))) <= 1e-4


def test_paper_geometry_sinr_active_and_inactive() -> None:
    """The paper instance covers both regimes of (13): MRT at full power, and the SINR-limited split."""
    ex = ExactBeamformer()
    loose = paper_csi(25.0, seed=0, gamma_db=0.0)
    w = ex(loose).w
    assert np.sum(np.abs(w) ** 2) == pytest.approx(loose.p_max[0], rel=1e-12)
    tight = with_budget_scale(paper_csi(25.0, seed=0), 1e-3)
    w = ex(tight).w
    assert interference(tight, w)[0] == pytest.approx(tight.interference_budget()[0], rel=1e-9)
    assert np.sum(np.abs(w) ** 2) == pytest.approx(tight.p_max[0], rel=1e-9)


# --------------------------------------------------------------------------------------------- optimality of exact


@FAST_SETTINGS
@given(seed=st.integers(0, 2**32 - 1))
def test_no_random_feasible_beam_beats_exact(seed: int) -> None:
    csi = random_csi(seed)
    ref = objective(csi, ExactBeamformer()(csi).w)
    rng = np.random.default_rng(seed)
    v = rng.standard_normal((2000, 1, csi.n_antennas)) + 1j * rng.standard_normal((2000, 1, csi.n_antennas))
    s2, value = scale_to_boundary(csi, project(csi.a_bs[None], v))
    assert np.max(value) <= ref * (1 + REL) + 1e-300


def brute_force(csi: SlotCSI, restarts: int = 30) -> float:
    """Independent optimum of (12) for one UAV/target/CU: SLSQP over the full null space (orthonormal basis from an
    SVD of P, not the 2-D span of ``exact``), on normalised data, best of many random starts."""
    p = np.eye(csi.n_antennas) - np.outer(csi.a_bs[0], np.conj(csi.a_bs[0])) / csi.n_antennas
    u, s, _ = np.linalg.svd(p)
    q = u[:, s > 0.5]  # (L, L-1)
    a = np.conj(q).T @ csi.a_target[0, 0]  # a^H w = conj(a)^T Q z
    h = csi.h_uc[0, 0] @ q
    budget = csi.interference_budget()[0] / csi.p_max[0]  # z = w / sqrt(P_um), ||z|| <= 1
    hn = np.linalg.norm(h)
    hs, bs = h / hn, budget / hn**2
    n = q.shape[1]

    def cz(x: np.ndarray) -> np.ndarray:
        return x[:n] + 1j * x[n:]

    def fun(x: np.ndarray) -> float:
        return -(abs(np.vdot(a, cz(x))) ** 2) / np.sum(np.abs(a) ** 2)

    cons = [
        {"type": "ineq", "fun": lambda x: 1.0 - np.sum(x**2)},
        {"type": "ineq", "fun": lambda x: (bs - abs(hs @ cz(x)) ** 2) / max(bs, 1e-12)},
    ]
    rng = np.random.default_rng(0)
    best = 0.0
    for _ in range(restarts):
        x0 = rng.standard_normal(2 * n)
        x0 /= np.linalg.norm(x0)
        res = minimize(fun, x0, method="SLSQP", constraints=cons, options={"ftol": 1e-15, "maxiter": 500})
        z = cz(res.x)
        z = z * min(1.0, 1.0 / max(np.linalg.norm(z), 1e-300))
        z = z * min(1.0, np.sqrt(bs / max(abs(hs @ z) ** 2, 1e-300)))  # make it feasible
        best = max(best, abs(np.vdot(a, z)) ** 2)
    return float(best * csi.p_max[0] * csi.alpha_us[0, 0] ** 2)


@settings(max_examples=12, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n_ant=st.integers(2, 5))
def test_exact_equals_brute_force(seed: int, n_ant: int) -> None:
    csi = random_csi(seed, n_ant=n_ant, physical=False)
    ref = objective(csi, ExactBeamformer()(csi).w)
    best = brute_force(csi)
    assert best <= ref * (1 + 1e-9)
    assert abs(rel_gap(best, ref)) <= 1e-6


@FAST_SETTINGS
@given(seed=st.integers(0, 2**32 - 1))
def test_exact_class_equals_closed_form(seed: int) -> None:
    """ExactBeamformer for one UAV is the closed form exact_single of the projected vectors."""
    csi = random_csi(seed)
    w = ExactBeamformer()(csi).w
    a = project(csi.a_bs, csi.a_target[:, 0])
    b = project(csi.a_bs, np.conj(csi.h_uc[:, 0]))
    w_ref, _ = exact_single(a, b, csi.interference_budget(), csi.p_max)
    np.testing.assert_allclose(w, w_ref, rtol=0, atol=1e-9 * np.sqrt(csi.p_max[0]))


# --------------------------------------------------------------------------------------------- infeasible, fallback


@pytest.mark.parametrize("kind", ["exact", "sdr", "mrt"])
def test_infeasible_slot_is_silent(kind: str) -> None:
    csi = random_csi(3, n_uavs=2)
    bad = SlotCSI(csi.a_target, csi.alpha_us, csi.a_bs, csi.h_uc, np.array([0.5 * csi.gamma * csi.noise_cu]),
                  csi.noise_cu, csi.gamma, csi.p_max)  # fmt: skip
    assert bad.interference_budget()[0] < 0
    res = make_beamformer(kind)(bad)
    assert np.all(res.w == 0) and np.all(np.isfinite(res.w))
    assert list(res.status) == [STATUS_INFEASIBLE] * 2


def test_sdr_infeasible_does_not_call_solver(monkeypatch: pytest.MonkeyPatch) -> None:
    def boom(*args: object, **kwargs: object) -> None:
        raise AssertionError("solver called")

    monkeypatch.setattr(cp.Problem, "solve", boom)
    csi = random_csi(4, n_cus=2)
    bad = with_budget_scale(csi, 1.0)
    bad = SlotCSI(bad.a_target, bad.alpha_us, bad.a_bs, bad.h_uc, np.array([1.0, 0.0]), 1.0, 10.0, bad.p_max)
    assert list(SDRBeamformer()(bad).status) == [STATUS_INFEASIBLE]


@pytest.mark.parametrize("shape", [(1, 1, 1), (2, 1, 1), (2, 2, 2)])
def test_sdr_solver_failure_falls_back(monkeypatch: pytest.MonkeyPatch, shape: tuple[int, int, int]) -> None:
    def boom(*args: object, **kwargs: object) -> None:
        raise cp.SolverError("simulated failure")

    monkeypatch.setattr(cp.Problem, "solve", boom)
    k, t, c = shape
    csi = random_csi(11, n_uavs=k, n_targets=t, n_cus=c, n_ant=6)
    with pytest.warns(RuntimeWarning, match="falling back"):
        res = SDRBeamformer()(csi)
    assert list(res.status) == [STATUS_FALLBACK] * k
    assert_feasible(csi, res.w)
    if t == 1 and c == 1:
        np.testing.assert_allclose(res.w, ExactBeamformer()(csi).w, atol=1e-9)
    else:
        assert objective(csi, res.w) > 0


def test_sdr_solver_bad_status_falls_back(monkeypatch: pytest.MonkeyPatch) -> None:
    sdr = SDRBeamformer()
    csi = random_csi(12)

    def unsolved(self: cp.Problem, *args: object, **kwargs: object) -> None:
        self._status = cp.SOLVER_ERROR

    monkeypatch.setattr(cp.Problem, "solve", unsolved)
    with pytest.warns(RuntimeWarning):
        res = sdr(csi)
    assert list(res.status) == [STATUS_FALLBACK]
    assert_feasible(csi, res.w)


# --------------------------------------------------------------------------------------------- general shapes


@pytest.mark.parametrize("shape", [(1, 2), (2, 1), (2, 2)])
def test_exact_rejects_several_targets_or_cus(shape: tuple[int, int]) -> None:
    t, c = shape
    with pytest.raises(BeamformerUnsupported):
        ExactBeamformer()(random_csi(0, n_targets=t, n_cus=c))


@settings(max_examples=10, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2**32 - 1))
def test_sdr_general_shape_feasible_and_beats_mrt(seed: int) -> None:
    csi = random_csi(seed, n_uavs=2, n_targets=2, n_cus=2, n_ant=int(np.random.default_rng(seed).integers(3, 9)))
    res = SDRBeamformer(n_randomizations=50, seed=seed)(csi)
    assert res.w.shape == (2, csi.n_antennas)
    assert_feasible(csi, res.w)
    assert objective(csi, res.w) >= objective(csi, MRTBeamformer()(csi).w) * (1 - 1e-9)


def test_sdr_caches_compiled_problem_and_is_dpp() -> None:
    sdr = SDRBeamformer()
    csi = random_csi(5, n_ant=6)
    sdr(csi)
    sdr(random_csi(6, n_ant=6))
    assert len(sdr._cache) == 1
    prob = next(iter(sdr._cache.values())).problem
    assert prob.is_dpp()


def test_sdr_seeded_reproducible() -> None:
    csi = random_csi(7, n_uavs=2, n_targets=2, n_cus=2, n_ant=5)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # cvxpy's "solution may be inaccurate"
        w1 = SDRBeamformer(seed=3)(csi).w
        w2 = SDRBeamformer(seed=3)(csi).w
    np.testing.assert_array_equal(w1, w2)


# --------------------------------------------------------------------------------------------- MRT


@FAST_SETTINGS
@given(seed=st.integers(0, 2**32 - 1))
def test_mrt_direction_and_largest_power(seed: int) -> None:
    csi = random_csi(seed)
    w = MRTBeamformer()(csi).w[0]
    pa = project(csi.a_bs[0], csi.a_target[0, 0])
    if np.linalg.norm(pa) < 1e-9:
        return
    power = float(np.sum(np.abs(w) ** 2))
    np.testing.assert_allclose(w / np.sqrt(power), pa / np.linalg.norm(pa), atol=1e-12)
    budget = csi.interference_budget()[0]
    if power < csi.p_max[0] * (1 - 1e-12):
        assert interference(csi, w[None])[0] == pytest.approx(budget, rel=1e-9)
    else:
        assert power == pytest.approx(csi.p_max[0], rel=1e-12)
        assert interference(csi, w[None])[0] <= budget * (1 + 1e-12)


def test_mrt_power_uses_agent_power() -> None:
    csi = random_csi(8, n_uavs=2)
    res = MRTBeamformer(agent_power=True)(csi, power=np.array([0.25, 1e9]))
    np.testing.assert_allclose(np.sum(np.abs(res.w) ** 2, -1), [0.25, csi.p_max[1]], rtol=1e-12)
    with pytest.raises(ValueError):
        MRTBeamformer(agent_power=True)(csi)


# --------------------------------------------------------------------------------------------- factory


def test_factory_kinds_and_names() -> None:
    assert BEAMFORMER_KINDS == ("exact", "sdr", "mrt", "mrt_power", "off", "crb_fast")
    for kind in BEAMFORMER_KINDS:
        assert make_beamformer(kind).name == kind
    sdr = make_beamformer("sdr", n_randomizations=7, seed=1)
    assert isinstance(sdr, SDRBeamformer) and sdr.n_randomizations == 7
    with pytest.raises(ValueError, match="exact, sdr, mrt, mrt_power, off"):
        make_beamformer("zf")


def test_exact_batched_equals_per_slot_near_degenerate() -> None:
    """One batched call over 3000 slots equals 3000 single-slot calls, and every beam meets (12b)-(12d), including
    geometries where the target direction nearly coincides with the BS direction or the CU with the target."""
    rng = np.random.default_rng(11)
    n_ant, n = 8, 3000
    u_bs = rng.uniform(-1, 1, n)
    u_t = np.clip(u_bs + rng.choice([1e-9, 1e-6, 1e-3, 0.1, 1.0], n) * rng.uniform(-1, 1, n), -1, 1)
    near = rng.random(n) < 0.3
    u_c = np.where(near, np.clip(u_t + 1e-4 * rng.uniform(-1, 1, n), -1, 1), rng.uniform(-1, 1, n))
    h = np.sqrt(1e-3) / 40 * np.conj(steering_vector(u_c, n_ant))
    noise, gamma, p_max = 1e-7, 10.0, np.array([10.0])
    signal = gamma * noise * rng.choice([1.0, 50.0, 99.0], n) + rng.choice([0.0, 1e-9, 1e-6], n)
    csi = SlotCSI(steering_vector(u_t, n_ant)[:, None, None], np.full((n, 1, 1), 1e-5),
                  steering_vector(u_bs, n_ant)[:, None], h[:, None, None], signal[:, None], noise, gamma, p_max)
    batched = ExactBeamformer()(csi)
    assert batched.w.shape == (n, 1, n_ant) and batched.status.shape == (n, 1)
    for i in range(n):
        one = ExactBeamformer()(csi.at((i,)))
        np.testing.assert_array_equal(one.status, batched.status[i])
        np.testing.assert_allclose(one.w, batched.w[i], rtol=0, atol=1e-12 * np.sqrt(p_max[0]))
    for i in range(n):
        assert_feasible(csi.at((i,)), batched.w[i])


def _degenerate_slots(n_ant: int, n_uavs: int, rng: np.random.Generator, n: int) -> SlotCSI:
    """n slots of K UAVs with L antennas near the degeneracies of the closed form: the target direction cosine 1e-7
    to 0.3 off the BS direction (||P a_t|| / ||a_t|| down to ~1e-7), the CU often 1e-3 off the target, reflection
    coefficients down to 1e-8, CU channels down to 1e-6 (far CUs) and interference budgets from 1e-9 to 10 x the
    leakage of MRT without the null-space constraint (noise = budget, so that signal / gamma - noise keeps it)."""
    k = n_uavs
    u_bs = rng.uniform(-0.9, 0.9, (n, k))
    offset = rng.choice([1e-7, 1e-6, 1e-5, 1e-4, 1e-3, 1e-2, 0.3], (n, k)) * rng.choice([-1.0, 1.0], (n, k))
    u_t = u_bs + offset
    u_c = np.where(rng.random((n, k)) < 0.3, u_t + 1e-3 * rng.uniform(-1, 1, (n, k)), rng.uniform(-1, 1, (n, k)))
    scale = rng.choice([1e-3, 1e-4, 3e-5, 1e-6], (n, k))
    h = scale[..., None] * np.conj(steering_vector(u_c, n_ant)) * np.exp(1j * rng.uniform(0, 2 * np.pi, (n, k, 1)))
    a_t = steering_vector(u_t, n_ant)
    p_max = np.full(k, 10.0)
    full_mrt = np.sum(p_max * np.abs(np.sum(h * a_t, axis=-1)) ** 2 / n_ant, axis=-1)  # (n,)
    # ... but at least 1e-11 of the full-power interference P ||h||^2: below it float64 cannot even evaluate
    # |h w|^2 of a beam of power P to the feasibility check's 1e-9 (its rounding is ~eps ||h|| sqrt(P))
    floor = 1e-11 * np.sum(p_max * np.sum(np.abs(h) ** 2, axis=-1), axis=-1)
    budget = np.maximum(full_mrt * rng.choice([1e-9, 1e-6, 1e-3, 0.1, 1.0, 10.0], n), floor)
    alpha = rng.choice([1e-3, 1e-5, 1e-8], (n, k, 1)) * np.exp(1j * rng.uniform(0, 2 * np.pi, (n, k, 1)))
    gamma = 10.0
    return SlotCSI(a_t[:, :, None], alpha, steering_vector(u_bs, n_ant), h[:, :, None],
                   (gamma * 2.0 * budget)[:, None], budget, gamma, p_max)


def test_exact_target_near_bs_direction_is_finite_and_optimal() -> None:
    """Issue 23 item 9: one UAV, L = 2, BS at direction cosine 0.2, target at 0.2001, CU at -0.5 (1 km), alpha_us =
    1e-5, P = 10 W, budget 1e-3 x the full-MRT leakage. The old closed form divided sin(phi) by max(beta2, 1e-300)
    and |a^H b| (~1e-13 here) before multiplying by the zero remainder of b: inf x 0 = NaN beams with status ok."""
    n_ant, p_max = 2, 10.0
    a_t = steering_vector(np.array([[0.2001]]), n_ant)  # (K, T, L)
    a_bs = steering_vector(np.array([0.2]), n_ant)
    h = uav_cu_channel(np.array([[-0.5]]), np.array([[1000.0]]), n_ant, 1e-3)  # (K, C, L)
    leak = p_max * abs(h[0, 0] @ a_t[0, 0]) ** 2 / n_ant  # MRT sqrt(P) a_t / ||a_t|| without the null space
    noise, gamma = 1e-7, 1.0
    csi = SlotCSI(a_t, np.array([[1e-5]]), a_bs, h, np.array([gamma * (1e-3 * leak + noise)]), noise, gamma,
                  np.array([p_max]))
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)  # no overflow on the way either
        result = ExactBeamformer()(csi)
    assert np.all(np.isfinite(result.w)) and result.status[0] == STATUS_OK
    assert_feasible(csi, result.w)
    gain = abs(np.vdot(a_t[0, 0], result.w[0])) ** 2  # |a_t^H w|^2
    reference = make_beamformer("crb_fast")(csi)
    assert gain == pytest.approx(abs(np.vdot(a_t[0, 0], reference.w[0])) ** 2, rel=1e-9)
    assert gain == pytest.approx(1.280365e-10, rel=1e-6)
    # the closed form of L = 2 (the null space is one line, P a_t): all the budget, |b^H w|^2 = I
    a = project(a_bs[0], a_t[0, 0])
    b = project(a_bs[0], np.conj(h[0, 0]))
    budget = csi.interference_budget()[0]
    assert gain == pytest.approx(budget * np.vdot(a, a).real ** 2 / abs(np.vdot(a, b)) ** 2, rel=1e-9)


@pytest.mark.parametrize("n_uavs", [1, 2])
@pytest.mark.parametrize("n_ant", [2, 3, 4, 5, 6, 7, 8])
def test_exact_near_degenerate_sweep_equals_certified_crb_fast(n_ant: int, n_uavs: int) -> None:
    """``exact`` on near-degenerate slots (:func:`_degenerate_slots`) is finite (no RuntimeWarning either) and
    feasible, and equals the illumination optimum that crb_fast's dual certifies (:func:`illumination_dual`, its
    beams polished as ``crb_fast`` returns them) on every certified slot where crb_fast keeps the CU's constraint
    (it treats a budget below 1e-12 of the full-power interference as zero): to 1e-9 relative plus the rounding
    of P a_t itself, 1000 eps ||a_t|| / ||P a_t|| (the inputs carry no more): crb_fast's certified answer is never
    better than exact's by more than that, and within 10 x that of it. For two UAVs crb_fast's certificate is
    looser in the tightest slots (its primal leaves ~1e-6 of the budget unspent, up to 2e-6 below exact; exact
    agrees with a 50-digit evaluation of the two-UAV split to 1e-10 there): within 1e-5."""
    from marl_isac.beamforming.crb_fast import illumination_dual, polish_batch
    from marl_isac.beamforming.reduced import reduce_slots

    rng = np.random.default_rng(1000 * n_ant + n_uavs)
    n = 400
    csi = _degenerate_slots(n_ant, n_uavs, rng, n)
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        result = ExactBeamformer()(csi)
    assert np.all(np.isfinite(result.w))
    for i in range(n):
        assert_feasible(csi.at((i,)), result.w[i])
    red = reduce_slots(csi)
    z, certified = illumination_dual(red)
    kept = np.all(red.budget != 1.0, axis=-1) | (csi.interference_budget()[:, 0] == 1.0)  # 1.0: a dropped CU
    check = certified & kept
    assert check.mean() > 0.3  # (L = 2: the dual's kink at the optimum leaves many slots uncertified)
    ours, best = objective(csi, result.w), objective(csi, polish_batch(csi, red.beams(z)))
    a_p = project(csi.a_bs, csi.a_target[:, :, 0])
    kappa = np.max(np.sqrt(n_ant) / np.linalg.norm(a_p, axis=-1), axis=-1)  # ||a_t|| / ||P a_t||, worst UAV
    tol = 1e-9 + 1000 * np.finfo(float).eps * kappa
    rel = (best - ours) / np.maximum(best, 1e-300)  # > 0: crb_fast's certified answer better than exact
    assert np.all(rel[check] <= tol[check]), np.max(rel[check] / tol[check])
    assert np.all(np.abs(rel[check]) <= (10 * tol if n_uavs == 1 else np.maximum(10 * tol, 1e-5))[check])
