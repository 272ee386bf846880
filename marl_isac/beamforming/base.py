"""The beamformer protocol: one slot's geometry and CSI for all UAVs in, each UAV's AN beam w_u out."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from functools import cached_property
from typing import NamedTuple, Protocol, runtime_checkable

import numpy as np

from marl_isac.physics.crb import bs_echo_model, crb_reduced, uav_echo_covariance
from marl_isac.status import BeamformerStatus

#: A beamformer's status per UAV and slot, stored as small integers (int8 arrays, batched like the beams); the one
#: table of codes is :class:`marl_isac.status.BeamformerStatus`.
BeamStatus = BeamformerStatus

STATUS_OK = BeamStatus.OK
STATUS_INFEASIBLE = BeamStatus.INFEASIBLE
STATUS_FALLBACK = BeamStatus.FALLBACK
STATUS_SILENT = BeamStatus.SILENT

#: aggregates of the per-target CRBs a CRB-aware beamformer minimises (all identical for one target)
CRB_OBJECTIVES: tuple[str, ...] = ("mean", "max", "sum")
#: what ``crb_fast``'s warm-started solve adds to the previous slot's beams as starts (its ``solve_warm``)
WARM_STARTS: tuple[str, ...] = ("none", "structured", "assignments")
#: the warning of a CRB-aware beamformer given a slot without its BS side (``SlotCSI.sensing = None``, T >= 2)
NO_SENSING = (
    "beamformer '{name}' (objective {objective!r}): SlotCSI.sensing = None, so the per-target CRBs cannot be "
    "evaluated; using the summed illumination (surrogate) objective for such slots"
)


class BeamformerUnsupported(ValueError):
    """The beamformer has no solution method for this configuration (for example ``exact`` with two CUs)."""


@dataclass(frozen=True)
class SensingCSI:
    """The BS side of one slot, what a CRB-aware beamformer needs to evaluate the per-target CRBs of its beams.

    sin_theta_bs (..., T): direction cosines of the targets at the BS array; alpha_bs (..., T) complex BS-target-BS
    reflection coefficients (magnitude and phase); w_b (..., M) complex BS beam (sqrt(W)); noise: sigma_s^2 in W
    (scalar or (...,)). Leading axes ``...`` are an optional batch (the same as the :class:`SlotCSI`'s).
    """

    sin_theta_bs: np.ndarray
    alpha_bs: np.ndarray
    w_b: np.ndarray
    noise: float | np.ndarray

    def __post_init__(self) -> None:
        """One-line errors for inconsistent shapes or a non-positive noise power."""
        u, alpha = np.shape(self.sin_theta_bs), np.shape(self.alpha_bs)
        if len(u) < 1 or alpha != u:
            raise ValueError(f"SensingCSI.alpha_bs shape {alpha}: must equal sin_theta_bs shape {u} (..., T)")
        if np.ndim(self.w_b) < 1 or np.shape(self.w_b)[:-1] != u[:-1]:
            raise ValueError(f"SensingCSI.w_b shape {np.shape(self.w_b)}: must be (..., M) with ... = {u[:-1]}")
        if not np.all(np.asarray(self.noise) > 0):
            raise ValueError(f"SensingCSI.noise = {self.noise!r}: must be > 0 (sigma_s^2 in W)")

    @property
    def n_bs(self) -> int:
        """M, the number of BS antennas."""
        return int(np.shape(self.w_b)[-1])

    @cached_property
    def echo_model(self) -> tuple[np.ndarray, np.ndarray]:
        """(Gram, Phi) of :func:`marl_isac.physics.crb.bs_echo_model`: the beam-independent part of the FIM."""
        return bs_echo_model(self.sin_theta_bs, self.alpha_bs, self.w_b, self.n_bs)


@dataclass(frozen=True)
class SlotCSI:
    """Everything a beamformer needs in one slot, for K UAVs, T targets, C CUs and L antennas per UAV.

    Every array may carry leading batch axes ``...`` (B copies of the scenario, or points x fading samples for the
    oracle), which broadcast against each other; the trailing axes are:
    a_target (..., K, T, L): UAV steering vectors a_t(theta_us) toward each target; alpha_us (..., K, T):
    UAV-target-BS reflection magnitudes; a_bs (..., K, L): steering vector toward the BS a_t(theta_bu) (nulled,
    (12c)); h_uc (..., K, C, L): UAV-CU rows H_uc; signal_cu (..., C): |H_bc w_b|^2 in W; noise_cu: sigma_c^2 in W;
    gamma: SINR threshold (linear); p_max (K,): P_um in W; sensing: the BS side (:class:`SensingCSI`, batched like
    the rest), needed only by CRB-aware beamformers with T >= 2 (None: not known). alpha_us may be complex: the
    echo phases matter for T >= 2 (see :func:`crb_objective`).
    """

    a_target: np.ndarray
    alpha_us: np.ndarray
    a_bs: np.ndarray
    h_uc: np.ndarray
    signal_cu: np.ndarray
    noise_cu: float
    gamma: float
    p_max: np.ndarray
    sensing: SensingCSI | None = None

    @property
    def n_uavs(self) -> int:
        """K."""
        return self.a_target.shape[-3]

    @property
    def n_targets(self) -> int:
        """T."""
        return self.a_target.shape[-2]

    @property
    def n_cus(self) -> int:
        """C."""
        return self.h_uc.shape[-2]

    @property
    def n_antennas(self) -> int:
        """L."""
        return self.a_target.shape[-1]

    @property
    def batch_shape(self) -> tuple[int, ...]:
        """The broadcast leading axes ``...`` of the arrays (``()`` for one slot)."""
        return np.broadcast_shapes(
            self.a_target.shape[:-3], np.shape(self.alpha_us)[:-2], self.a_bs.shape[:-2], self.h_uc.shape[:-3],
            np.shape(self.signal_cu)[:-1],
        )

    def interference_budget(self) -> np.ndarray:
        """I_c = |H_bc w_b|^2 / gamma - sigma_c^2: the AN power each CU tolerates under (12b); (..., C), may be < 0.

        ``gamma`` and ``noise_cu`` are scalars, or (...) per slot of a batch. Computed once per CSI (the beamformer
        and the slot's outcome both need it) and returned read-only.
        """
        budget = self.__dict__.get("_budget")
        if budget is None:
            gamma, noise = np.asarray(self.gamma, dtype=float), np.asarray(self.noise_cu, dtype=float)
            budget = (np.asarray(self.signal_cu, dtype=float) / (gamma[..., None] if gamma.ndim else gamma)
                      - (noise[..., None] if noise.ndim else noise))
            budget.setflags(write=False)
            object.__setattr__(self, "_budget", budget)  # a cache, not a field (frozen dataclass)
        return budget

    def at(self, index: tuple[int, ...]) -> SlotCSI:
        """The single slot at batch position ``index`` (for beamformers that solve one slot at a time)."""
        batch = self.batch_shape

        def per_slot_scalar(x: float | np.ndarray) -> float:
            return float(np.broadcast_to(np.asarray(x, dtype=float), batch)[index]) if np.ndim(x) else x

        def pick(x: np.ndarray, core: int) -> np.ndarray:
            x = np.asarray(x)
            return np.broadcast_to(x, batch + x.shape[x.ndim - core:])[index]

        sensing = self.sensing
        if sensing is not None:
            sensing = SensingCSI(pick(sensing.sin_theta_bs, 1), pick(sensing.alpha_bs, 1), pick(sensing.w_b, 1),
                                 per_slot_scalar(sensing.noise))
        return SlotCSI(
            a_target=pick(self.a_target, 3), alpha_us=pick(self.alpha_us, 2), a_bs=pick(self.a_bs, 2),
            h_uc=pick(self.h_uc, 3), signal_cu=pick(self.signal_cu, 1), noise_cu=per_slot_scalar(self.noise_cu),
            gamma=per_slot_scalar(self.gamma),
            p_max=pick(self.p_max, 1), sensing=sensing,
        )


class BeamformerResult(NamedTuple):
    """Each UAV's beam w (..., K, L) complex and a :class:`BeamStatus` code per UAV (..., K) int8 (a NamedTuple:
    built every slot)."""

    w: np.ndarray
    status: np.ndarray


@runtime_checkable
class Beamformer(Protocol):
    """A beamformer service: called by the environment once per slot for all UAVs (and all copies of a batch).

    Besides the call, a beamformer declares what it needs, so that the environment never tests its name:
    ``agent_power`` (the UAV agents choose each UAV's AN power; their action gets a third component),
    ``stateful`` (it carries random state: the vector environment keeps one instance per copy and reseeds it with
    ``reset(seed)`` when the copy is reset with a seed), ``max_targets`` / ``max_cus`` (the largest T and C it
    solves, None for any). Optional (read with :func:`takes_warm_start`, so that a beamformer written before it
    still satisfies the protocol): ``warm_start = True`` (it takes ``warm=``, the same copy's beams of the
    previous slot, as a start; the environment passes them on every slot after the first of an episode).
    """

    name: str
    agent_power: bool
    stateful: bool
    max_targets: int | None
    max_cus: int | None

    def reset(self, seed: int | list[int] | None) -> None:
        """Reseed the beamformer's random state (a no-op for deterministic beamformers)."""
        ...

    def __call__(self, csi: SlotCSI, power: np.ndarray | None = None) -> BeamformerResult:
        """Return the UAV beams for this slot (or batch of slots); ``power`` (..., K) is used only by agent-powered
        MRT. A beamformer with ``warm_start`` also takes ``warm`` (..., K, L): each slot's beams one slot before
        (a start, never a constraint: the answer must be a function of the slot and ``warm`` alone)."""
        ...


class BeamformerBase:
    """Defaults of the :class:`Beamformer` declarations: deterministic, beamformer-chosen power, any T and C."""

    name = "base"
    agent_power = False
    stateful = False
    warm_start = False
    max_targets: int | None = None
    max_cus: int | None = None

    def reset(self, seed: int | list[int] | None) -> None:
        """Nothing to reseed."""


def takes_warm_start(beamformer: Beamformer) -> bool:
    """Whether ``beamformer`` declares ``warm_start`` (an optional member of the protocol, False when absent)."""
    return bool(getattr(beamformer, "warm_start", False))


def uav_gain(csi: SlotCSI, w: np.ndarray) -> np.ndarray:
    """The UAV array gains a_t^H(theta_us,kt) w_k toward every target, (..., K, T) complex."""
    return np.einsum("...ktl,...kl->...kt", np.conj(csi.a_target), w)


def objective(csi: SlotCSI, w: np.ndarray) -> np.ndarray | float:
    """sum_k sum_t |alpha_us[k,t]|^2 |a_t^H(theta_us,kt) w_k|^2: zeta of eq. (6) for T = 1, the aim of (12a)/(13a).

    For T >= 2 this summed illumination is only a surrogate of the per-target CRBs (see :func:`crb_objective`).
    Returns (...) for batched inputs, a float for one slot.
    """
    value = np.sum(np.abs(csi.alpha_us) ** 2 * np.abs(uav_gain(csi, w)) ** 2, axis=(-2, -1))
    return float(value) if np.ndim(value) == 0 else value


def echo_covariance(csi: SlotCSI, w: np.ndarray) -> np.ndarray:
    """Z = sum_k c_k c_k^H, c_kt = alpha_us[k,t] a_t^H(theta_us,kt) w_k, of the beams w (..., K, L): (..., T, T)."""
    gain = np.einsum("...ktl,...kl->...kt", np.conj(csi.a_target), w)
    return uav_echo_covariance(csi.alpha_us, gain)


def _sensing(csi: SlotCSI) -> SensingCSI:
    if csi.sensing is None:
        raise ValueError(
            "SlotCSI.sensing = None: the per-target CRBs need the BS side of the slot "
            "(SensingCSI: sin_theta_bs, alpha_bs, w_b, noise)"
        )
    return csi.sensing


def _check_kind(kind: str) -> None:
    if kind not in CRB_OBJECTIVES:
        raise ValueError(f"objective = {kind!r}: unknown, must be one of {', '.join(CRB_OBJECTIVES)}")


def aggregate(crb: np.ndarray, kind: str) -> np.ndarray:
    """The objective of the per-target CRBs (..., T): their mean, max or sum (rad^2); (...)."""
    _check_kind(kind)
    if kind == "mean":
        return np.mean(crb, axis=-1)
    if kind == "max":
        return np.max(crb, axis=-1)
    return np.sum(crb, axis=-1)


def target_crbs(csi: SlotCSI, w: np.ndarray) -> np.ndarray:
    """CRB of every target angle at the BS (..., T) in rad^2 for the UAV beams w (..., K, L): the Slepian-Bangs FIM
    (Appendix A, eq. (21)) through Z (:func:`echo_covariance`); needs ``csi.sensing``."""
    sensing = _sensing(csi)
    gram, phi = sensing.echo_model
    return crb_reduced(gram, phi, echo_covariance(csi, w), sensing.noise)


def crb_objective(csi: SlotCSI, w: np.ndarray, kind: str = "mean") -> float | np.ndarray:
    """The CRB objective of the beams w (..., K, L): ``kind`` = "mean" | "max" | "sum" over the targets' CRBs
    (rad^2; identical for one target). A float for one slot, (B, ...) for a batched slot. The one place where
    every beamformer, benchmark and test evaluates what the CRB-aware beamformers minimise."""
    value = aggregate(target_crbs(csi, w), kind)
    return float(value) if np.ndim(value) == 0 else value


def interference(csi: SlotCSI, w: np.ndarray) -> np.ndarray:
    """AN power received at each CU, sum_k |H_uc,kc w_k|^2, shape (..., C)."""
    return np.sum(np.abs(np.einsum("...kcl,...kl->...kc", csi.h_uc, w)) ** 2, axis=-2)


def silent(csi: SlotCSI, status: BeamStatus) -> BeamformerResult:
    """All UAVs silent (w = 0) with one status, shaped like the CSI's batch."""
    shape = (*csi.batch_shape, csi.n_uavs)
    return BeamformerResult(np.zeros((*shape, csi.n_antennas), dtype=complex), np.full(shape, status, dtype=np.int8))


def per_slot(solve: Callable[[SlotCSI, np.ndarray | None], BeamformerResult], csi: SlotCSI,
             power: np.ndarray | None) -> BeamformerResult:
    """Apply a one-slot solver to every slot of a batched CSI (the loop that iterative solvers such as the SDR need).

    ``solve(csi_one_slot, power_one_slot)`` returns (K, L) beams and (K,) statuses; the result is (..., K, L) and
    (..., K). For an unbatched CSI this is just ``solve(csi, power)``.
    """
    batch = csi.batch_shape
    if not batch:
        return solve(csi, power)
    w = np.zeros((*batch, csi.n_uavs, csi.n_antennas), dtype=complex)
    status = np.empty((*batch, csi.n_uavs), dtype=np.int8)
    p = None if power is None else np.broadcast_to(power, (*batch, csi.n_uavs))
    for index in np.ndindex(*batch):
        w[index], status[index] = solve(csi.at(index), None if p is None else p[index])
    return BeamformerResult(w, status)
