"""Random slots with realistic geometry and magnitudes, for tests and benchmarks of the beamformers.

The geometry follows ``envs/two_uav_two_target.toml`` (Table I radio parameters): a 60 m x 60 m area, the BS at
(0, 30, 10) m with an 8-element ULA along y and 48 dBm, UAVs at 30 m altitude with L-element ULAs along x and 40 dBm,
targets (RCS 4 m^2) and CUs at 1.5 m, lambda = 0.125 m, 8 dBi antennas, beta0 = -30 dB, K_R = 9, sigma_s^2 =
sigma_c^2 = -40 dBm. Every quantity comes from :mod:`marl_isac.physics` (steering vectors, channels, radar equation).
Reflection phases are i.i.d. uniform on every path (alpha_bs,t and each alpha_us,kt independently: more general than
the environment's ``radio.reflection_phase = "random"``, whose phase is common to the paths through a target). The
BS beam mixes a sum of the targets' steering vectors with random relative phases (a wider family than the
environment's max-min sensing direction) with the MRT direction toward the CUs (share ``rho`` drawn per slot), so
that both SINR-active and SINR-inactive slots occur.
"""

from __future__ import annotations

import numpy as np

from marl_isac.beamforming.base import SensingCSI, SlotCSI
from marl_isac.config import Scenario
from marl_isac.physics.arrays import steering_vector
from marl_isac.physics.channels import bs_cu_channel, rician_scatter, uav_cu_channel
from marl_isac.physics.geometry import direction_cosine, distance
from marl_isac.physics.radar import reflection_coefficient
from marl_isac.scene import Scene

_BS = np.array([0.0, 30.0, 10.0])
_BS_AXIS = np.array([0.0, 1.0, 0.0])
_UAV_AXIS = np.array([1.0, 0.0, 0.0])
_AREA = 60.0
_N_BS = 8
_WAVELENGTH = 0.125
_GAIN = 10.0**0.8
_BETA0 = 1e-3
_K_R = 9.0
_NOISE = 1e-7  # -40 dBm
_P_BS = 10.0**1.8  # 48 dBm
_P_UAV = 10.0  # 40 dBm
_RCS = 4.0


def _phase(rng: np.random.Generator, shape: tuple[int, ...]) -> np.ndarray:
    return np.exp(1j * rng.uniform(0.0, 2.0 * np.pi, shape))


def random_slot(
    rng: np.random.Generator,
    n_uavs: int,
    n_targets: int,
    n_cus: int,
    n_ant: int,
    gamma_db: float = 10.0,
    min_bs_separation: float = 0.15,
    complex_phases: bool = True,
    max_tries: int = 200,
) -> SlotCSI:
    """One feasible slot (every CU's interference budget >= 0) with ``sensing`` filled in.

    Positions are uniform in the area (UAVs at 30 m, targets and CUs at 1.5 m); targets whose direction cosines at
    the BS differ by less than ``min_bs_separation`` are redrawn (two targets in one BS beam make the FIM nearly
    singular). ``complex_phases``: uniform phases on every alpha_bs and alpha_us (else real, zero phase).
    """
    for _ in range(max_tries):
        uav = np.column_stack([rng.uniform(0, _AREA, (n_uavs, 2)), np.full(n_uavs, 30.0)])
        tgt = np.column_stack([rng.uniform(0, _AREA, (n_targets, 2)), np.full(n_targets, 1.5)])
        cu = np.column_stack([rng.uniform(0, _AREA, (n_cus, 2)), np.full(n_cus, 1.5)])
        u_bt = direction_cosine(_BS, tgt, _BS_AXIS)
        if n_targets > 1 and np.min(np.diff(np.sort(u_bt))) < min_bs_separation:
            continue
        d_bt = distance(_BS, tgt)
        alpha_bs = reflection_coefficient(d_bt, d_bt, _WAVELENGTH, _RCS, _GAIN, _GAIN).astype(complex)
        d_ut = distance(uav[:, None, :], tgt[None, :, :])  # (K, T)
        alpha_us = reflection_coefficient(d_ut, d_bt[None, :], _WAVELENGTH, _RCS, _GAIN, _GAIN).astype(complex)
        if complex_phases:
            alpha_bs = alpha_bs * _phase(rng, (n_targets,))
            alpha_us = alpha_us * _phase(rng, (n_uavs, n_targets))
        a_bt = steering_vector(u_bt, _N_BS)  # (T, M)
        sense = np.sum(a_bt * _phase(rng, (n_targets, 1)), axis=0)
        sense /= np.linalg.norm(sense)
        u_bc = direction_cosine(_BS, cu, _BS_AXIS)
        h_bc = bs_cu_channel(u_bc, distance(_BS, cu), _N_BS, _BETA0, _K_R, rician_scatter(rng, (n_cus, _N_BS)))
        comm = np.sum(np.conj(h_bc) / np.linalg.norm(h_bc, axis=-1, keepdims=True), axis=0)
        comm /= np.linalg.norm(comm)
        rho = rng.uniform(0.2, 1.0)
        mix = np.sqrt(rho) * sense + np.sqrt(1.0 - rho) * comm
        w_b = np.sqrt(_P_BS) * mix / np.linalg.norm(mix)
        signal = np.abs(h_bc @ w_b) ** 2
        gamma = 10.0 ** (gamma_db / 10.0)
        if np.any(signal / gamma < _NOISE):
            continue
        a_target = steering_vector(direction_cosine(uav[:, None, :], tgt[None, :, :], _UAV_AXIS), n_ant)
        a_bs = steering_vector(direction_cosine(uav, _BS, _UAV_AXIS), n_ant)
        u_uc = direction_cosine(uav[:, None, :], cu[None, :, :], _UAV_AXIS)
        h_uc = uav_cu_channel(u_uc, distance(uav[:, None, :], cu[None, :, :]), n_ant, _BETA0)
        sensing = SensingCSI(u_bt, alpha_bs, w_b, _NOISE)
        return SlotCSI(a_target, alpha_us, a_bs, h_uc, signal, _NOISE, gamma, np.full(n_uavs, _P_UAV), sensing)
    raise RuntimeError(f"random_slot: no feasible slot in {max_tries} draws (gamma_db = {gamma_db})")


def scenario_slots(scenario: Scenario, rng: np.random.Generator, n: int, feasible: bool = True) -> SlotCSI:
    """``n`` slots (a batch, leading axis n) of a shipped or user scenario as its environment builds them: the UAVs
    at uniform random positions of the flight area at their altitudes, apart by at least ``min_separation_m``,
    fresh BS-CU fading and (``radio.reflection_phase = "random"``) scattering phases from ``rng``, the BS beam of
    the scenario's rule. With ``feasible``, slots where a CU is below gamma even without AN are redrawn."""
    scene = Scene(scenario)
    k = scenario.n_uavs
    lo = np.array([scenario.area_x_m[0], scenario.area_y_m[0]])
    hi = np.array([scenario.area_x_m[1], scenario.area_y_m[1]])
    alt = np.array([u.altitude_m for u in scenario.uavs], dtype=float)
    out: list[SlotCSI] = []
    while len(out) < n:
        xy = rng.uniform(lo, hi, (k, 2))
        if k > 1 and np.min(distance(xy[:, None, :], xy[None, :, :]) + np.eye(k) * 1e9) < scenario.min_separation_m:
            continue
        h_bc = scene.bs_channel(scene.draw_scatter(rng))
        phase = scene.draw_phase_slots([rng], 1)
        csi = scene.csi(np.column_stack([xy, alt]), h_bc, scene.bs_beam(h_bc),
                        None if phase is None else phase[0, 0])
        if feasible and np.any(csi.interference_budget() < 0):
            continue
        out.append(csi)
    return stack_slots(out)


def stack_slots(csis: list[SlotCSI]) -> SlotCSI:
    """Slots of one shape (K, T, C, L) along a new leading batch axis."""

    def f(name: str) -> np.ndarray:
        return np.stack([np.asarray(getattr(c, name)) for c in csis])

    s = [c.sensing for c in csis]
    sensing = None if s[0] is None else SensingCSI(
        np.stack([x.sin_theta_bs for x in s]), np.stack([x.alpha_bs for x in s]), np.stack([x.w_b for x in s]),
        np.array([x.noise for x in s], dtype=float),
    )  # fmt: skip
    names = ("a_target", "alpha_us", "a_bs", "h_uc", "signal_cu", "noise_cu", "gamma", "p_max")
    return SlotCSI(*(f(n) for n in names), sensing)
