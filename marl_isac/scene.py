"""The physics of one slot for a whole scenario: geometry, channels, BS beam, beamformer call, SINR and CRB.

:class:`Scene` precomputes everything that does not move (BS, targets, CUs) once and evaluates slots from the UAV
positions and the slots' fading. There is one code path for one slot and for a batch: every per-slot input may
carry leading batch axes ``...`` (B copies of the scenario for the vector environment, points x fading samples for
the trajectory oracle), and they broadcast against each other. The paper's scenario (K = T = C = 1, one slot) is
the degenerate case of the same formulas. Every formula comes from :mod:`marl_isac.physics`; this module only
composes them. Everything is in SI units.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from marl_isac.beamforming.base import Beamformer, SensingCSI, SlotCSI, aggregate, uav_gain
from marl_isac.beamforming.sensing import sensing_direction, sensing_phases
from marl_isac.bs_action import BsActionRule, leak_thresholds, search
from marl_isac.config import LEAK_BEAMS, Scenario
from marl_isac.physics.arrays import steering_derivative_norm_sq, steering_vector
from marl_isac.physics.channels import (
    rician_channel,
    rician_scatter,
    rician_scatter_slots,
    rician_terms,
    uav_cu_row,
)
from marl_isac.physics.crb import crb_closed_form_terms, crb_slepian_bangs, illumination
from marl_isac.physics.geometry import direction_cosine, distance, line_of_sight
from marl_isac.physics.linalg import norm, sq_norm, vsum
from marl_isac.physics.radar import reflection_coefficient, scatter_phase_slots
from marl_isac.physics.sinr import received_power, sinr

#: candidate beam parameters of the "isac" BS beam rule, from pure sensing down to pure MRT
_ISAC_RHOS = np.linspace(1.0, 0.0, 41)
#: the BS oracle evaluates its candidates in chunks of at most this many slots (candidates x batch)
_ORACLE_CHUNK = 1 << 15


class _once:  # noqa: N801 - used as a decorator, like functools.cached_property
    """``functools.cached_property`` without its per-access lock (Python < 3.12): the value is computed on first
    access and stored in the instance's ``__dict__`` (so it also works on frozen dataclasses)."""

    def __init__(self, func: Callable[[Any], Any]) -> None:
        self.func = func
        self.name = func.__name__
        self.__doc__ = func.__doc__

    def __get__(self, obj: Any, owner: type | None = None) -> Any:
        if obj is None:
            return self
        value = obj.__dict__[self.name] = self.func(obj)
        return value


@dataclass(frozen=True)
class SlotOutcome:
    """Everything a slot (or a batch of slots, leading axes ``...``) produced.

    w_b (..., M) and w_u (..., K, L): BS and UAV beams (complex, sqrt(W)); status (..., K): beamformer status per
    UAV; crb (..., T): CRB of every target angle (rad^2); sinr (..., C): linear SINR (4) per CU; uav_power (..., K):
    ||w_u,k||^2 (W); budget (..., C): interference budget I_c of (12b) (W, < 0 where a CU is below gamma without
    AN); csi: the beamformer's input; bs_action (..., n): the BS action in effect for ``bs.beam = "leak"`` /
    ``"oracle"`` (:mod:`marl_isac.bs_action`; the oracle's choice), None for the other beam rules.
    """

    w_b: np.ndarray
    w_u: np.ndarray
    status: np.ndarray
    crb: np.ndarray
    sinr: np.ndarray
    uav_power: np.ndarray
    budget: np.ndarray
    csi: SlotCSI
    bs_action: np.ndarray | None = None

    @_once
    def feasible(self) -> np.ndarray | bool:
        """True unless some CU was below gamma even without AN (the UAVs must then stay silent); (...,)."""
        ok = np.all(self.budget >= 0.0, axis=-1)
        return bool(ok) if ok.ndim == 0 else ok

    @_once
    def crb_mean(self) -> np.ndarray | float:
        """The slot's CRB averaged over targets: the per-slot term of the objective (7a); (...,)."""
        mean = vsum(self.crb) / float(self.crb.shape[-1])  # np.mean over the targets
        return float(mean) if mean.ndim == 0 else mean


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
        # the SI values the slots use, derived once (the config derives them from the dB fields on every access)
        self._beta0, self._noise_cu, self._gamma = r.beta0, r.noise_cu_w, r.sinr_threshold
        self._noise_s, self._gains = r.noise_sensing_w, (r.wavelength_m, r.gain_tx, r.gain_rx)
        self._n_targets = len(s.targets)
        self.n_cus = len(s.cus)
        self.bs_pos = np.asarray(s.bs.position_m, dtype=float)
        self.bs_axis = np.asarray(s.bs.array_axis, dtype=float)
        self.target_pos = np.array([t.position_m for t in s.targets], dtype=float)  # (T, 3)
        self.cu_pos = np.array([c.position_m for c in s.cus], dtype=float)  # (C, 3)
        self.uav_axis = np.array([u.array_axis for u in s.uavs], dtype=float)  # (K, 3)
        self.p_max = np.array([u.power_w for u in s.uavs], dtype=float)
        self.rcs = np.array([t.rcs_m2 for t in s.targets], dtype=float)

        self.d_bt = distance(self.bs_pos, self.target_pos)  # (T,)
        self.u_bt = direction_cosine(self.bs_pos, self.target_pos, self.bs_axis)
        self.a_bt = steering_vector(self.u_bt, self.n_bs)  # (T, M)
        self.alpha_bs = self._alpha(self.d_bt)
        self.phase_model = r.reflection_phase
        #: whether the slots need drawn scattering phases: "random" with T >= 2 (for one target the phase provably
        #: does not change the CRB (eq. (6) has |alpha| only) nor any beam, so nothing is drawn)
        self.draws_phase = self.phase_model == "random" and self._n_targets > 1
        self.d_bc = distance(self.bs_pos, self.cu_pos)  # (C,)
        self.u_bc = direction_cosine(self.bs_pos, self.cu_pos, self.bs_axis)

        # unit sensing direction: a(theta_bs)/sqrt(M) for T = 1, equal gain with max-min phases for T >= 2
        self.sense_dir = sensing_direction(self.a_bt)
        self.p_bs = s.bs.power_w
        self.beam = s.bs.beam
        self.beam_param = s.bs.beam_param
        self.isac_margin = s.bs.isac_margin
        #: the BS action's parameterisation (``bs.beam = "leak"`` / ``"oracle"``; None for the other rules)
        self.bs_rule = BsActionRule(self._n_targets, s.bs.leak_min_db, s.bs.split_range_db,
                                    oracle=s.bs.beam == "oracle") if s.bs.beam in LEAK_BEAMS else None
        self.oracle_points = s.bs.oracle_points
        self._objective_kind = s.beamformer.objective
        # the targets' phase-aligned steering vectors e^{j phi_t} a(theta_t), (T, M): s(w) of the split (the phase
        # search runs again only where a split is used)
        self._sense_terms = (np.exp(1j * sensing_phases(self.a_bt))[:, None] * self.a_bt
                             if self.bs_rule is not None and self._n_targets > 1 else None)

        # what the slots reuse: the fixed nodes a UAV looks at (targets, CUs, the BS: one line of sight each), the
        # UAVs' unit array axes (shaped for that line of sight), the LoS part of the BS-CU channels, the BS's own
        # sensing factors of eq. (6)
        self._nodes = np.concatenate([self.target_pos, self.cu_pos, self.bs_pos[None]])  # (T + C + 1, 3)
        self._axis_rows = (self.uav_axis / norm(self.uav_axis, keepdims=True))[:, None, :]  # (K, 1, 3)
        self._bs_los, self._bs_scale = rician_terms(self.u_bc, self.d_bc, self.n_bs, r.beta0, r.rician_k)
        self._w_sense = np.sqrt(self.p_bs) * self.sense_dir
        self._a_bt_h = np.conj(self.a_bt)  # rows a^H(theta_bs,t), (T, M)
        self._bs_gain_sense = received_power(self._a_bt_h[0], self._w_sense)  # |a^H w_b|^2 of the fixed beam (T = 1)
        # where no scattering phase is drawn alpha_bs does not move ("random" with psi = 0 gives the "zero" numbers)
        self._fixed_model = "zero" if self.phase_model == "random" else self.phase_model
        self._alpha_bs_fixed = self._alpha(self.d_bt, phase=self._fixed_model)
        # target 0's |alpha_bs|^2 (the phase model leaves it unchanged) and ||da/dtheta||^2 at the BS, for eq. (6)
        self._alpha_bs_sq0 = float(np.abs(self.alpha_bs[0]) ** 2)
        self._deriv_sq0 = float(steering_derivative_norm_sq(self.u_bt, self.n_bs)[0])

    # ------------------------------------------------------------------------------------------------ BS side
    def draw_scatter(self, rng: np.random.Generator) -> np.ndarray:
        """One slot's fading G_2^H for every CU, (C, M), drawn from ``rng``."""
        return rician_scatter(rng, (self.n_cus, self.n_bs))

    def draw_scatter_slots(self, rngs: Sequence[np.random.Generator], n_slots: int) -> np.ndarray:
        """The fading of ``n_slots`` consecutive slots for each of B copies, (B, n_slots, C, M): [i, n] is the n-th of
        successive :meth:`draw_scatter` calls on ``rngs[i]``."""
        return rician_scatter_slots(rngs, n_slots, (self.n_cus, self.n_bs))

    def draw_phase_slots(self, rngs: Sequence[np.random.Generator], n_slots: int) -> np.ndarray | None:
        """The targets' scattering phases psi (rad) of ``n_slots`` slots for each of B copies, (B, n_slots, T), from
        ``rngs`` (i.i.d. U[0, 2 pi)); None when the scenario needs none (:attr:`draws_phase` False)."""
        if not self.draws_phase:
            return None
        return scatter_phase_slots(rngs, n_slots, self._n_targets)

    def reflection(self, uav_pos: np.ndarray, phase: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """The complex reflection coefficients (alpha_bs (..., T), alpha_us (..., K, T)) of eq. (5) for UAVs at
        ``uav_pos`` (..., K, 3) m, with the scenario's ``radio.reflection_phase``: "random" uses the scattering
        phases ``phase`` (..., T) rad (None: psi = 0), common to the BS-target-BS and every UAV-target-BS path;
        "geometric" the path lengths (d_T + d_R = 2 d_bt, and d_ut + d_bt); "zero" none.
        """
        return self._reflection(distance(uav_pos[..., :, None, :], self.target_pos), phase)

    def _alpha(self, d_tx: np.ndarray, **phase: Any) -> np.ndarray:
        """The reflection coefficients of eq. (5) of the paths d_tx (m) -> target -> BS (d_bt), (..., T)."""
        wavelength, gain_tx, gain_rx = self._gains
        return reflection_coefficient(d_tx, self.d_bt, wavelength, self.rcs, gain_tx, gain_rx, **phase)

    def _reflection(self, d_ut: np.ndarray, phase: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`reflection` from the UAV-target distances d_ut (..., K, T) m."""
        model = self.phase_model
        if phase is not None and model != "random":
            raise ValueError(f"Scene.slot(phase=...): radio.reflection_phase = {model!r} takes no scattering phases "
                             f"(only 'random' does)")
        if phase is None:
            return self._alpha_bs_fixed, self._alpha(d_ut, phase=self._fixed_model)
        psi = np.asarray(phase, dtype=float)
        alpha_bs = self._alpha(self.d_bt, phase=model, scatter_phase=psi)
        return alpha_bs, self._alpha(d_ut, phase=model, scatter_phase=psi[..., None, :])

    def bs_channel(self, scatter: np.ndarray) -> np.ndarray:
        """Rician BS-CU rows H_bc (..., C, M) of eq. (3) for fading samples ``scatter`` (..., C, M)."""
        return rician_channel(self._bs_los, self._bs_scale, scatter)

    def bs_beam(self, h_bc: np.ndarray, rho: np.ndarray | float | None = None,
                bs_action: np.ndarray | None = None) -> np.ndarray:
        """The BS beam w_b (..., M) with ||w_b||^2 = P_bm, for channels h_bc (..., C, M).

        The beam parameter rho in [0, 1] mixes the unit sensing direction s (a(theta_bs)/sqrt(M) for one target)
        and the unit MRT direction to the CUs c: w_b = sqrt(P_bm) (sqrt(rho) s + sqrt(1 - rho) e^{j phi} c) / norm,
        with phi aligning c to s. rho = 1 is the paper's fixed sensing beam ("sensing"), rho = 0 serves the CUs only
        ("mrt_cu"); "isac" takes the largest rho on a grid of 41 that keeps every CU's SNR above margin * gamma;
        "param" uses ``rho`` (the BS agent's action, scalar or (...)) or the scenario's ``bs.beam_param``.
        "leak" and "oracle" take ``bs_action`` (..., n) (None: all zeros, the fixed sensing beam), see
        :meth:`leak_beam`.
        """
        if self.bs_rule is not None:
            return self.leak_beam(h_bc, bs_action)
        batch = h_bc.shape[:-2]
        if self.beam == "sensing" and rho is None:
            out = np.empty((*batch, self.n_bs), dtype=complex)
            out[...] = self._w_sense
            return out
        comm = self._cu_direction(h_bc, self.sense_dir)
        if rho is None:
            if self.beam == "mrt_cu":
                rho = 0.0
            elif self.beam == "param":
                rho = self.beam_param
            else:  # isac: the first candidate (largest rho) that serves every CU
                need = self.isac_margin * self._gamma * self._noise_cu
                cand = self._mix(_ISAC_RHOS.reshape(-1, *([1] * len(batch))), comm)  # (41, ..., M)
                ok = np.all(np.abs(np.einsum("...cm,...m->...c", h_bc, cand)) ** 2 >= need, axis=-1)  # (41, ...)
                rho = np.where(ok.any(axis=0), _ISAC_RHOS[np.argmax(ok, axis=0)], 0.0)
        return self._mix(rho, comm)

    def _mix(self, rho: np.ndarray, comm: np.ndarray) -> np.ndarray:
        rho = np.asarray(rho, dtype=float)[..., None]
        v = np.sqrt(rho) * self.sense_dir + np.sqrt(1.0 - rho) * comm
        return np.sqrt(self.p_bs) * v / norm(v, keepdims=True)

    @staticmethod
    def _cu_direction(h_bc: np.ndarray, sense: np.ndarray) -> np.ndarray:
        """The unit MRT direction to the CUs c (..., M): the sum of the CUs' unit conjugate channels, normalised and
        rotated into phase with the sensing direction ``sense`` (M,) or (..., M) (s^H c real and >= 0)."""
        comm = np.sum(np.conj(h_bc) / norm(h_bc, keepdims=True), axis=-2)
        comm = comm / norm(comm, keepdims=True)
        overlap = vsum(np.conj(comm) * sense, keepdims=True)  # np.vdot(comm, s)
        size = np.abs(overlap)
        return np.where(size > 0, comm * (overlap / np.where(size > 0, size, 1.0)), comm)

    def _leak_directions(self, h_bc: np.ndarray, bs_action: np.ndarray | None
                         ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The leak l (...), the unit sensing direction s(w) (M,) or (..., M) and the unit leak direction c_perp
        (..., M) (orthogonal to s; 0 where c is parallel to s) of BS actions (..., n) (None: zeros)."""
        rule = self.bs_rule
        assert rule is not None
        if bs_action is None:
            bs_action = np.zeros(rule.dim)
        a = np.asarray(bs_action, dtype=float)
        leak = rule.leak(a[..., 0])
        if self._n_targets == 1 or rule.split_range_db <= 0.0:
            sense = self.sense_dir
        else:
            v = np.einsum("...t,tm->...m", np.sqrt(rule.weights(a[..., 1:])), self._sense_terms)
            sense = v / norm(v, keepdims=True)
        comm = self._cu_direction(h_bc, sense)
        perp = comm - vsum(np.conj(sense) * comm, keepdims=True) * sense
        size = norm(perp, keepdims=True)
        perp = np.where(size > 1e-12, perp / np.where(size > 1e-12, size, 1.0), 0.0)
        return leak, sense, perp

    def leak_beam(self, h_bc: np.ndarray, bs_action: np.ndarray | None) -> np.ndarray:
        """The BS beam of ``bs.beam = "leak"`` / ``"oracle"`` (:mod:`marl_isac.bs_action`), (..., M):
        w_b = sqrt(P_bm) (sqrt(1 - l) s(w) + sqrt(l) c_perp) for channels h_bc (..., C, M) and BS actions
        ``bs_action`` (..., n) (None: zeros, the fixed sensing beam); ||w_b||^2 = P_bm exactly (s and c_perp are
        orthonormal; where c is parallel to s, c_perp = 0 and w_b = sqrt(P_bm (1 - l)) s)."""
        leak, sense, perp = self._leak_directions(h_bc, bs_action)
        leak = leak[..., None]
        v = np.sqrt(1.0 - leak) * sense + np.sqrt(leak) * perp
        return np.sqrt(self.p_bs) * v

    def bs_thresholds(self, h_bc: np.ndarray, bs_action: np.ndarray) -> np.ndarray:
        """The leaks (..., C) at which each CU's BS signal first reaches gamma sigma_c^2 (its interference budget
        (12b) turns >= 0), for the sensing split of ``bs_action`` (..., n): :func:`~marl_isac.bs_action.leak_thresholds`
        (0: served at l = 0; NaN: at no l)."""
        _, sense, perp = self._leak_directions(h_bc, bs_action)
        x = np.einsum("...cm,...m->...c", h_bc, np.broadcast_to(sense, perp.shape))
        y = np.einsum("...cm,...m->...c", h_bc, perp)
        return leak_thresholds(x, y, self._gamma * self._noise_cu / self.p_bs)

    def oracle_action(self, uav_pos: np.ndarray, h_bc: np.ndarray, beamformer: Beamformer,
                      power: np.ndarray | None = None, phase: np.ndarray | None = None,
                      warm: np.ndarray | None = None, proposal: np.ndarray | None = None
                      ) -> tuple[np.ndarray, np.ndarray]:
        """The per-slot BS oracle of ``bs.beam = "oracle"``: for every slot, the BS action (..., n) that minimises the
        slot's CRB objective (``beamformer.objective`` over the targets, the term of (7a)) given the slot (UAV
        positions (..., K, 3) m, BS channels h_bc (..., C, M), the beamformer's response to each candidate beam with
        ``power`` (..., K) W, ``phase`` (..., T) rad and ``warm`` (..., K, L) as :meth:`slot` takes them), searched
        by :func:`marl_isac.bs_action.search` with ``bs.oracle_points`` grid points per coordinate. ``proposal``
        (..., n): the BS agent's action, a candidate besides the fixed beam (a = 0). Returns (action, objective).
        """
        lead = [uav_pos.shape[:-2], h_bc.shape[:-2]]
        lead += [x.shape[:-1] for x in (power, phase) if x is not None]
        lead += [warm.shape[:-2]] if warm is not None else []
        batch = np.broadcast_shapes(*lead)
        size = max(int(np.prod(batch)), 1)

        def objective(cand: np.ndarray) -> np.ndarray:
            g = cand.shape[0]
            out = np.empty((g, *batch))
            step = max(_ORACLE_CHUNK // size, 1)
            for i in range(0, g, step):
                c = cand[i:i + step]
                shape = (c.shape[0], *batch)
                h = np.broadcast_to(h_bc, (*shape, *h_bc.shape[-2:]))
                w_b = self.leak_beam(h, c)
                csi = self.csi(np.broadcast_to(uav_pos, (*shape, *uav_pos.shape[-2:])), h, w_b,
                               None if phase is None else np.broadcast_to(phase, (*shape, phase.shape[-1])))
                p = None if power is None else np.broadcast_to(power, (*shape, power.shape[-1]))
                if warm is not None:
                    res = beamformer(csi, p, warm=np.broadcast_to(warm, (*shape, *warm.shape[-2:])))
                else:
                    res = beamformer(csi, p)
                out[i:i + step] = aggregate(self.crb(w_b, csi, res.w), self._objective_kind)
            return out

        def thresholds(best: np.ndarray) -> np.ndarray:
            return self.bs_thresholds(np.broadcast_to(h_bc, (*batch, *h_bc.shape[-2:])), best)

        assert self.bs_rule is not None
        return search(objective, self.bs_rule, batch, self.oracle_points, thresholds, proposal)

    # ------------------------------------------------------------------------------------------------ UAV side
    def csi(self, uav_pos: np.ndarray, h_bc: np.ndarray, w_b: np.ndarray, phase: np.ndarray | None = None) -> SlotCSI:
        """The beamformer's input for UAVs at ``uav_pos`` (..., K, 3) m, BS channels (..., C, M), BS beam (..., M)
        and scattering phases ``phase`` (..., T) rad (see :meth:`reflection`): perfect CSI, the UAVs know the
        slot's complex reflection coefficients."""
        t, c = self._n_targets, self.n_cus
        # one line of sight from each UAV to every fixed node (targets, CUs, BS) and one steering vector each
        dist, u = line_of_sight(uav_pos[..., :, None, :], self._nodes, self._axis_rows)
        steer = steering_vector(u, self.n_uav)  # (..., K, T + C + 1, L)
        alpha_bs, alpha_us = self._reflection(dist[..., :t], phase)
        return SlotCSI(
            a_target=steer[..., :t, :],
            alpha_us=alpha_us,
            a_bs=steer[..., t + c, :],
            h_uc=uav_cu_row(steer[..., t:t + c, :], dist[..., t:t + c], self._beta0),
            signal_cu=received_power(h_bc, w_b[..., None, :]),
            noise_cu=self._noise_cu,
            gamma=self._gamma,
            p_max=self.p_max,
            sensing=self._sensing(w_b, alpha_bs) if t > 1 else None,
        )

    def _sensing(self, w_b: np.ndarray, alpha_bs: np.ndarray) -> SensingCSI:
        """The BS side of the slots (what a CRB-aware beamformer needs for T >= 2): w_b (..., M) and the complex
        alpha_bs (..., T) broadcast to one batch."""
        batch = np.broadcast_shapes(w_b.shape[:-1], alpha_bs.shape[:-1])
        shape = (*batch, self._n_targets)
        return SensingCSI(np.broadcast_to(self.u_bt, shape), np.broadcast_to(alpha_bs, shape),
                          np.broadcast_to(w_b, (*batch, self.n_bs)), self._noise_s)

    def crb(self, w_b: np.ndarray, csi: SlotCSI, w_u: np.ndarray, fixed_beam: bool = False) -> np.ndarray:
        """CRB of every target angle (..., T), rad^2: eq. (6) for one target, the Slepian-Bangs FIM (21) otherwise.

        ``fixed_beam``: w_b is the scenario's fixed sensing beam in every slot (its BS gain |a^H w_b|^2 is then the
        one computed once)."""
        if self._n_targets == 1:
            zeta = illumination(csi.alpha_us[..., 0], csi.a_target[..., 0, :], w_u)
            bs_gain = self._bs_gain_sense if fixed_beam else received_power(self._a_bt_h[0], w_b)
            return crb_closed_form_terms(self._alpha_bs_sq0, bs_gain, zeta, self._deriv_sq0, self.n_bs,
                                         self._noise_s)[..., None]
        alpha_bs = csi.sensing.alpha_bs if csi.sensing is not None else self.alpha_bs
        return crb_slepian_bangs(self.u_bt, alpha_bs, w_b, csi.alpha_us, uav_gain(csi, w_u), self._noise_s,
                                 self.n_bs)

    def slot(
        self,
        uav_pos: np.ndarray,
        scatter: np.ndarray,
        beamformer: Beamformer,
        power: np.ndarray | None = None,
        rho: np.ndarray | float | None = None,
        phase: np.ndarray | None = None,
        warm: np.ndarray | None = None,
        bs_action: np.ndarray | None = None,
        bs_search: bool = True,
    ) -> SlotOutcome:
        """Evaluate slots: BS channel and beam, the beamformer service for all UAVs, SINR (4) and CRB (6)/(21).

        uav_pos (..., K, 3) in m; scatter (..., C, M) from :meth:`draw_scatter`; ``power`` (..., K) W for
        agent-powered MRT; ``rho`` the BS beam parameter, scalar or (...) (see :meth:`bs_beam`). The leading axes
        broadcast (the oracle passes points (P, 1, K, 3) against fading samples (S, C, M)). ``phase`` (..., T) rad:
        the targets' scattering phases for ``radio.reflection_phase = "random"`` (from :meth:`draw_phase_slots`;
        None: psi = 0, the only choice that needs no draw; for one target every choice gives the same slot).
        ``warm`` (..., K, L): the previous slot's UAV beams, for a beamformer that declares ``warm_start``
        (:func:`~marl_isac.beamforming.base.takes_warm_start`; the caller passes None to any other, and for a cold
        solve). ``bs_action`` (..., n): the BS agent's action for ``bs.beam = "leak"`` (None: the fixed beam); for
        ``"oracle"`` the slot's beam is :meth:`oracle_action`'s, ``bs_action`` one of its candidates (with
        ``bs_search`` False: ``bs_action`` as given, e.g. the oracle's choice re-evaluated).
        """
        h_bc = self.bs_channel(scatter)
        if self.beam == "oracle" and bs_search:
            bs_action = self.oracle_action(uav_pos, h_bc, beamformer, power, phase, warm, bs_action)[0]
        elif self.bs_rule is not None and bs_action is None:  # the fixed beam, one action per slot
            bs_action = np.zeros((*np.broadcast_shapes(uav_pos.shape[:-2], h_bc.shape[:-2]), self.bs_rule.dim))
        w_b = self.bs_beam(h_bc, rho, bs_action)
        csi = self.csi(uav_pos, h_bc, w_b, phase)
        result = beamformer(csi, power, warm=warm) if warm is not None else beamformer(csi, power)
        w_u = result.w
        return SlotOutcome(
            w_b=w_b,
            w_u=w_u,
            status=result.status,
            crb=self.crb(w_b, csi, w_u, fixed_beam=self.beam == "sensing" and rho is None),
            sinr=sinr(csi.signal_cu, csi.h_uc, w_u, self._noise_cu),
            uav_power=sq_norm(w_u),
            budget=csi.interference_budget(),
            csi=csi,
            bs_action=bs_action if self.bs_rule is not None else None,
        )
