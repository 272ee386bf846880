"""The physics of one slot for a whole scenario: geometry, channels, BS beam, beamformer call, SINR and CRB.

:class:`Scene` precomputes everything that does not move (BS, targets, CUs) once, and evaluates a slot from the UAV
positions and the slot's fading. It is what the environment steps, what the trajectory oracle scans, and what the
environment benchmark calls directly as its raw-physics baseline. Everything is in SI units.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from marl_isac.beamforming.base import Beamformer, SlotCSI
from marl_isac.config import Scenario
from marl_isac.physics.arrays import element_index, steering_derivative_norm_sq, steering_vector
from marl_isac.physics.channels import rician_scatter
from marl_isac.physics.crb import crb_slepian_bangs
from marl_isac.physics.radar import reflection_coefficient


@dataclass(frozen=True)
class SlotOutcome:
    """Everything one slot produced: beams, CRB per target (rad^2), SINR per CU (linear), UAV AN power (W)."""

    w_b: np.ndarray
    w_u: np.ndarray
    status: np.ndarray
    crb: np.ndarray
    sinr: np.ndarray
    uav_power: np.ndarray
    budget: np.ndarray
    csi: SlotCSI

    @cached_property
    def feasible(self) -> bool:
        """True unless some CU was below gamma even without AN (the UAVs must then stay silent); computed once."""
        return not any(b < 0 for b in self.budget.tolist())  # = not np.any(budget < 0), cheaper for few CUs

    @cached_property
    def crb_mean(self) -> float:
        """The slot's CRB averaged over targets: the per-slot term of the objective (7a) (computed once)."""
        crb = self.crb
        return float(crb[0]) if crb.shape == (1,) else float(np.mean(crb))


class Scene:
    """Static geometry of a scenario and the per-slot physics of Sec. II (one BS, K UAVs, T targets, C CUs)."""

    def __init__(self, scenario: Scenario) -> None:
        s = scenario
        antennas = {u.antennas for u in s.uavs}
        if len(antennas) != 1:
            raise ValueError(f"uav[*].antennas = {sorted(antennas)}: all UAVs of a scenario must have the same L")
        self.scenario = s
        self.n_bs = s.bs.antennas
        self.n_uav = antennas.pop()
        r = s.radio
        self.radio = r
        self.bs_pos = np.asarray(s.bs.position_m, dtype=float)
        self.bs_axis = np.asarray(s.bs.array_axis, dtype=float)
        self.target_pos = np.array([t.position_m for t in s.targets], dtype=float)  # (T, 3)
        self.cu_pos = np.array([c.position_m for c in s.cus], dtype=float)  # (C, 3)
        self.uav_axis = np.array([u.array_axis for u in s.uavs], dtype=float)  # (K, 3)
        self.p_max = np.array([u.power_w for u in s.uavs], dtype=float)
        self.rcs = np.array([t.rcs_m2 for t in s.targets], dtype=float)

        d = self.target_pos - self.bs_pos
        self.d_bt = np.linalg.norm(d, axis=-1)  # (T,)
        self.u_bt = d @ self.bs_axis / self.d_bt
        self.a_bt = steering_vector(self.u_bt, self.n_bs)  # (T, M)
        self.alpha_bs = reflection_coefficient(self.d_bt, self.d_bt, r.wavelength_m, self.rcs, r.gain_tx, r.gain_rx)
        self.darr_bt = steering_derivative_norm_sq(self.u_bt, self.n_bs)  # ||da/dtheta||^2 (T,)
        # alpha_us = c_us / d_ut: the target-BS leg and the constants are static
        self.c_us = reflection_coefficient(1.0, self.d_bt, r.wavelength_m, self.rcs, r.gain_tx, r.gain_rx)  # (T,)

        c = self.cu_pos - self.bs_pos
        self.d_bc = np.linalg.norm(c, axis=-1)  # (C,)
        self.u_bc = c @ self.bs_axis / self.d_bc
        self.h_bc_scale = np.sqrt(r.beta0 / ((r.rician_k + 1.0) * self.d_bc**2))  # (C,)
        self.h_bc_los = np.sqrt(r.rician_k) * np.conj(steering_vector(self.u_bc, self.n_bs))  # (C, M)

        sense = self.a_bt.sum(axis=0)
        self.sense_dir = sense / np.linalg.norm(sense)  # unit sensing direction (a(theta_bs)/sqrt(M) for T = 1)
        self.p_bs = s.bs.power_w
        self.beam = s.bs.beam
        self.beam_param = s.bs.beam_param
        self.isac_margin = s.bs.isac_margin
        self._init_fast_path()

    def _init_fast_path(self) -> None:
        """Constants of the scalar slot path for one UAV, one target and one CU (the paper's scenario).

        :meth:`slot` then computes geometry with ``math`` on floats, the three UAV steering vectors with one
        ``exp`` over a precomputed j pi k index vector, and the CRB (6) from precomputed BS-side terms. The
        numbers agree with the general (batched) path to rounding (tests/test_scene_fastpath.py).
        """
        self.fast_path = len(self.scenario.uavs) == 1 and len(self.target_pos) == 1 and len(self.cu_pos) == 1
        if not self.fast_path:
            return
        r = self.radio
        self._jpi_uav = 1j * np.pi * element_index(self.n_uav)  # exp(u * this) = a(theta), bit for bit
        self._tgt = tuple(float(x) for x in self.target_pos[0])
        self._bs = tuple(float(x) for x in self.bs_pos)
        self._cu = tuple(float(x) for x in self.cu_pos[0])
        self._axis = tuple(float(x) for x in self.uav_axis[0])
        self._c_us0 = float(self.c_us[0])
        self._sqrt_beta0 = math.sqrt(r.beta0)
        self._h_bc_scale0 = float(self.h_bc_scale[0])
        self._h_bc_los0 = self.h_bc_los[0]
        self._a_bt0 = self.a_bt[0]
        self._alpha_bs_sq = float(self.alpha_bs[0]) ** 2
        self._darr0 = float(self.darr_bt[0])
        self._w_sense = np.sqrt(self.p_bs) * self.sense_dir  # bs_beam's answer for beam = "sensing", rho = None
        self._w_sense.setflags(write=False)
        self._los_w_sense = complex(self._h_bc_los0 @ self._w_sense)
        self._gain_sense = abs(np.vdot(self._a_bt0, self._w_sense)) ** 2

    # ------------------------------------------------------------------------------------------------ BS side
    def draw_scatter(self, rng: np.random.Generator) -> np.ndarray:
        """The slot's fading G_2^H for every CU, (C, M), drawn from ``rng``."""
        return rician_scatter(rng, (len(self.cu_pos), self.n_bs))

    def bs_channel(self, scatter: np.ndarray) -> np.ndarray:
        """Rician BS-CU rows H_bc (C, M) of eq. (3) for given fading samples (..., C, M)."""
        return self.h_bc_scale[:, None] * (self.h_bc_los + scatter)

    def bs_beam(self, h_bc: np.ndarray, rho: float | None = None) -> np.ndarray:
        """The BS beam w_b (M,) with ||w_b||^2 = P_bm.

        The beam parameter rho in [0, 1] mixes the unit sensing direction s (a(theta_bs)/sqrt(M) for one target)
        and the unit MRT direction to the CUs c: w_b = sqrt(P_bm) (sqrt(rho) s + sqrt(1 - rho) e^{j phi} c) / norm,
        with phi aligning c to s. rho = 1 is the paper's fixed sensing beam ("sensing"), rho = 0 serves the CUs only
        ("mrt_cu"); "isac" takes the largest rho that keeps every CU's SNR above margin * gamma; "param" uses
        ``rho`` (the BS agent's action) or the scenario's ``bs.beam_param``.
        """
        if self.beam == "sensing" and rho is None:
            return np.sqrt(self.p_bs) * self.sense_dir
        comm = np.sum(np.conj(h_bc) / np.linalg.norm(h_bc, axis=-1, keepdims=True), axis=0)
        comm = comm / np.linalg.norm(comm)
        overlap = np.vdot(comm, self.sense_dir)
        if abs(overlap) > 0:
            comm = comm * (overlap / abs(overlap))
        if rho is None:
            if self.beam == "mrt_cu":
                rho = 0.0
            elif self.beam == "param":
                rho = self.beam_param
            else:  # isac
                need = self.isac_margin * self.radio.sinr_threshold * self.radio.noise_cu_w
                rho = 0.0
                for cand in np.linspace(1.0, 0.0, 41):
                    w = self._mix(cand, comm)
                    if np.all(np.abs(h_bc @ w) ** 2 >= need):
                        rho = float(cand)
                        break
        return self._mix(float(rho), comm)

    def _mix(self, rho: float, comm: np.ndarray) -> np.ndarray:
        v = np.sqrt(rho) * self.sense_dir + np.sqrt(1.0 - rho) * comm
        return np.sqrt(self.p_bs) * v / np.linalg.norm(v)

    # ------------------------------------------------------------------------------------------------ UAV side
    def csi(self, uav_pos: np.ndarray, h_bc: np.ndarray, w_b: np.ndarray) -> SlotCSI:
        """The beamformer's input for UAVs at ``uav_pos`` (K, 3), given the BS channel and beam."""
        r = self.radio
        dt = self.target_pos[None, :, :] - uav_pos[:, None, :]  # (K, T, 3)
        d_ut = np.sqrt(np.sum(dt * dt, axis=-1))
        u_ut = np.einsum("ktx,kx->kt", dt, self.uav_axis) / d_ut
        db = self.bs_pos[None, :] - uav_pos  # (K, 3)
        u_ub = np.sum(db * self.uav_axis, axis=-1) / np.sqrt(np.sum(db * db, axis=-1))
        dc = self.cu_pos[None, :, :] - uav_pos[:, None, :]  # (K, C, 3)
        d_uc = np.sqrt(np.sum(dc * dc, axis=-1))
        u_uc = np.einsum("kcx,kx->kc", dc, self.uav_axis) / d_uc
        h_uc = (np.sqrt(r.beta0) / d_uc)[..., None] * np.conj(steering_vector(u_uc, self.n_uav))
        return SlotCSI(
            a_target=steering_vector(u_ut, self.n_uav),
            alpha_us=self.c_us[None, :] / d_ut,
            a_bs=steering_vector(u_ub, self.n_uav),
            h_uc=h_uc,
            signal_cu=np.abs(h_bc @ w_b) ** 2,
            noise_cu=r.noise_cu_w,
            gamma=r.sinr_threshold,
            p_max=self.p_max,
        )

    def crb(self, w_b: np.ndarray, csi: SlotCSI, w_u: np.ndarray) -> np.ndarray:
        """CRB of every target angle (T,), rad^2: eq. (6) for one target, the Slepian-Bangs FIM otherwise."""
        uav_gain = np.einsum("ktl,kl->kt", np.conj(csi.a_target), w_u)  # (K, T)
        noise = self.radio.noise_sensing_w
        if len(self.target_pos) == 1:
            zeta = float(np.sum(csi.alpha_us[:, 0] ** 2 * np.abs(uav_gain[:, 0]) ** 2))
            bs_gain = abs(np.vdot(self.a_bt[0], w_b)) ** 2
            m = self.n_bs
            info = self.alpha_bs[0] ** 2 * bs_gain + zeta * zeta * m / (noise + zeta * m)
            return np.array([noise / (2.0 * info * self.darr_bt[0])])
        return crb_slepian_bangs(self.u_bt, self.alpha_bs, w_b, csi.alpha_us, uav_gain, noise, self.n_bs)

    def slot(
        self,
        uav_pos: np.ndarray,
        scatter: np.ndarray,
        beamformer: Beamformer,
        power: np.ndarray | None = None,
        rho: float | None = None,
    ) -> SlotOutcome:
        """Evaluate one slot: BS channel and beam, beamformer service for all UAVs, SINR (4) and CRB (6).

        uav_pos (K, 3) in m; scatter (C, M) from :meth:`draw_scatter`; ``power`` (K,) W for agent-powered MRT;
        ``rho`` the BS beam parameter (see :meth:`bs_beam`). K = T = C = 1 takes the scalar path of
        :meth:`_slot_single` (same numbers to rounding).
        """
        if self.fast_path:
            return self._slot_single(uav_pos, scatter, beamformer, power, rho)
        return self.slot_general(uav_pos, scatter, beamformer, power, rho)

    def slot_general(
        self,
        uav_pos: np.ndarray,
        scatter: np.ndarray,
        beamformer: Beamformer,
        power: np.ndarray | None = None,
        rho: float | None = None,
    ) -> SlotOutcome:
        """:meth:`slot` by the batched formulas for any K, T, C (the reference the scalar path is tested against)."""
        h_bc = self.bs_channel(scatter)
        w_b = self.bs_beam(h_bc, rho)
        csi = self.csi(uav_pos, h_bc, w_b)
        result = beamformer(csi, power)
        w_u = result.w
        interference = np.sum(np.abs(np.einsum("kcl,kl->kc", csi.h_uc, w_u)) ** 2, axis=0)
        sinr = csi.signal_cu / (csi.noise_cu + interference)
        return SlotOutcome(
            w_b=w_b,
            w_u=w_u,
            status=result.status,
            crb=self.crb(w_b, csi, w_u),
            sinr=sinr,
            uav_power=np.sum(np.abs(w_u) ** 2, axis=-1),
            budget=csi.interference_budget(),
            csi=csi,
        )

    def _slot_single(
        self,
        uav_pos: np.ndarray,
        scatter: np.ndarray,
        beamformer: Beamformer,
        power: np.ndarray | None,
        rho: float | None,
    ) -> SlotOutcome:
        """:meth:`slot_general` for K = T = C = 1 with scalar ``math`` and a handful of length-L numpy calls."""
        r = self.radio
        x, y, z = uav_pos[0].tolist()
        ax, ay, az = self._axis
        tx, ty, tz = self._tgt
        dx, dy, dz = tx - x, ty - y, tz - z
        d_ut = math.sqrt(dx * dx + dy * dy + dz * dz)
        u_ut = (dx * ax + dy * ay + dz * az) / d_ut
        bx, by, bz = self._bs
        dx, dy, dz = bx - x, by - y, bz - z
        u_ub = (dx * ax + dy * ay + dz * az) / math.sqrt(dx * dx + dy * dy + dz * dz)
        cx, cy, cz = self._cu
        dx, dy, dz = cx - x, cy - y, cz - z
        d_uc = math.sqrt(dx * dx + dy * dy + dz * dz)
        u_uc = (dx * ax + dy * ay + dz * az) / d_uc
        # rows a(theta_ut), a(theta_ub), a(theta_uc): one exp; conj(steer) gives a_t^H, the (unused) a_bs^H, G_u^H
        steer = np.exp(np.array([[u_ut], [u_ub], [u_uc]]) * self._jpi_uav)  # (3, L)
        steer_h = steer.conj()
        cu_scale = self._sqrt_beta0 / d_uc
        a_target = steer[:1, None]  # (1, 1, L)
        h_uc = (cu_scale * steer_h[2:])[None]  # (1, 1, L)

        if self.beam == "sensing" and rho is None:
            w_b = self._w_sense
            hw = self._h_bc_scale0 * (self._los_w_sense + complex(scatter[0] @ w_b))
            bs_gain = self._gain_sense
        else:
            h_bc = self.bs_channel(scatter)
            w_b = self.bs_beam(h_bc, rho)
            hw = complex(h_bc[0] @ w_b)
            bs_gain = abs(np.vdot(self._a_bt0, w_b)) ** 2
        signal = hw.real * hw.real + hw.imag * hw.imag
        alpha_us = self._c_us0 / d_ut
        csi = SlotCSI(
            a_target=a_target,
            alpha_us=np.array([[alpha_us]]),
            a_bs=steer[1:2],
            h_uc=h_uc,
            signal_cu=np.array([signal]),
            noise_cu=r.noise_cu_w,
            gamma=r.sinr_threshold,
            p_max=self.p_max,
        )
        result = beamformer(csi, power)
        w_u = result.w
        w0 = w_u[0]
        g, _, rx = (steer_h @ w0).tolist()  # a_t^H w_u and G_u^H w_u; h_uc w_u = cu_scale * G_u^H w_u
        rx = cu_scale * rx
        interference = rx.real * rx.real + rx.imag * rx.imag
        zeta = alpha_us * alpha_us * (g.real * g.real + g.imag * g.imag)
        noise = r.noise_sensing_w
        m = self.n_bs
        info = self._alpha_bs_sq * bs_gain + zeta * zeta * m / (noise + zeta * m)
        return SlotOutcome(
            w_b=w_b,
            w_u=w_u,
            status=result.status,
            crb=np.array([noise / (2.0 * info * self._darr0)]),
            sinr=np.array([signal / (r.noise_cu_w + interference)]),
            uav_power=np.array([float(np.vdot(w0, w0).real)]),
            budget=np.array([signal / r.sinr_threshold - r.noise_cu_w]),
            csi=csi,
        )
