"""B copies of the UAV-ISAC environment stepped in one call: the one implementation of the environment's dynamics.

:class:`VectorUavIsacEnv` keeps a batch axis B in front of everything (positions (B, K, 3), fading (B, C, M), beams
(B, K, L), CRB (B, T), SINR (B, C)) and evaluates a slot of all copies with one call of the batched
:meth:`marl_isac.scene.Scene.slot`. The PettingZoo ``ParallelEnv`` :class:`~marl_isac.envs.uav_isac.UavIsacEnv` is
its B = 1 view, so the paper's single-UAV scenario is the degenerate case of the same code.

Per-agent arrays with B first: ``step(actions)`` takes ``{agent: (B, action_dim)}`` and returns observations
``{agent: (B, obs_dim)}`` float32, rewards ``{agent: (B,)}``, terminations and truncations ``{agent: (B,)}`` bool
and infos ``{agent: {key: (B, ...)}}`` (the keys of :class:`~marl_isac.envs.uav_isac.UavIsacEnv`, numbers only).

Seeds: ``reset(seed=[s_0, ..., s_{B-1}])`` gives copy i exactly the episode that ``parallel_env(...)`` reset with
``seed=s_i`` has (its own fading generator, and its own beamformer generator where the beamformer is stateful);
``reset(seed=s)`` with one int spawns the per-copy seeds ``numpy.random.SeedSequence(s).spawn(B)`` (copy i is seeded
with the first 32-bit word of child i's state, see :func:`copy_seeds`); ``reset()`` continues every copy's streams.
The targets' random scattering phases (``radio.reflection_phase = "random"``, T >= 2) come from a second stream of
each copy, spawned from its ``np_random`` when that is seeded, so the fading stream is the same whatever the phase
model (and bit for bit the one of earlier versions).

The Gymnasium vector view (:class:`~marl_isac.envs.gym_vector.UavIsacVectorEnv`) follows Gymnasium's rule instead:
there ``reset(seed=s)`` seeds copy i with ``s + i``, as ``SyncVectorEnv`` and ``AsyncVectorEnv`` do.

Autoreset: every copy has the same fixed horizon, so all copies end together. ``metadata["autoreset_mode"]`` is
``gymnasium.vector.AutoresetMode.NEXT_STEP`` (Gymnasium's default): after the step that ends the episodes, the next
``step()`` resets every copy (continuing its generators) and returns the first observations with zero rewards and no
truncation; ``reset()`` may be called instead.

``close()`` releases what the batch holds (see :meth:`VectorUavIsacEnv.close`); the env is closed for good then.
"""

from __future__ import annotations

import copy
import reprlib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium
import numpy as np
from gymnasium.error import ClosedEnvironmentError
from gymnasium.utils import seeding
from gymnasium.vector import AutoresetMode

from marl_isac.agents.policy import AgentContext
from marl_isac.beamforming import make_beamformer
from marl_isac.beamforming.base import Beamformer, aggregate, interference, per_slot, takes_warm_start
from marl_isac.config import BEAMFORMER_KINDS, Scenario, check_beamformer, load_scenario, with_overrides
from marl_isac.errors import ActionError, ConfigError
from marl_isac.physics.arrays import steering_derivative_norm_sq
from marl_isac.physics.crb import crb_lower_bound
from marl_isac.physics.linalg import norm, vsum
from marl_isac.safety import SafetyFilter, project_checked
from marl_isac.scene import Scene, SlotOutcome
from marl_isac.status import Feasibility, SafetyStatus

#: log-CRB observations are log(CRB / CRB_bs_only) times this factor, so that a 10 % CRB change is about 1.
CRB_OBS_SCALE = 10.0
#: the SINR margin SINR_dB - gamma_dB in the centralised state is clipped to +-this many dB (then divided by 10); the
#: same window bounds the observations on the sides the physics leaves open (:meth:`VectorUavIsacEnv.space_bounds`):
#: the BS's SINR margins above (Rician fading has unbounded support) and the CRB above 10^6 CRB_ref where the BS
#: beam may leave the targets unlit
STATE_MARGIN_CLIP_DB = 60.0
#: the SINR floor of ``sinr_db`` (infos, observations): 1e-30, -300 dB (an SINR of 0 has no dB value)
SINR_FLOOR = 1e-30
#: ``min_separation_m`` of the infos when there is no UAV pair (K = 1): a negative distance cannot occur, and unlike
#: +inf or NaN it stays valid strict JSON
NO_PAIR_SEPARATION = -1.0
#: ``rho`` in the state when ``bs.beam = "isac"`` (the Scene picks rho inside the slot, unreported)
RHO_UNREPORTED = -1.0
#: the :class:`~marl_isac.status.Feasibility` codes of the infos (np.where builds int64 codes)
_FEASIBLE, _INFEASIBLE = int(Feasibility.FEASIBLE), int(Feasibility.INFEASIBLE)
#: slots of fading drawn per generator call (bounds memory to B x FADING_BLOCK x C x M complex numbers)
FADING_BLOCK = 64
#: seed of a copy's beamformer generator, [episode seed, this] (the SDR's Gaussian randomisation)
_BEAMFORMER_SEED_TAG = 0x5D4
#: the optional UAV observation components, in the order they follow the paper's four numbers
OBS_EXTRAS = ("time_left", "other_uavs", "own_power", "agent_index")


def _short(value: Any) -> str:
    """A bounded one-line repr for error messages (huge or nested values are cut)."""
    return " ".join(reprlib.repr(value).split())


def check_action_names(actions: Any, agents: Sequence[str]) -> None:
    """``actions`` must be a mapping whose keys are agents (a list, tuple or scalar instead of a dict, or extra names,
    are one :class:`ActionError` naming what was given)."""
    if not isinstance(actions, Mapping):
        raise ActionError(f"actions = {_short(actions)}: must be a dict {{agent name: action}} over the live agents "
                          f"{', '.join(agents)}")
    for name in actions:  # the common case (every name known) without building a list
        if name not in agents:
            break
    else:
        return
    extra = [a for a in actions if a not in agents]
    if extra:
        raise ActionError(f"actions has unknown agent names {', '.join(_short(a) for a in extra[:8])}"
                          f"{' ...' if len(extra) > 8 else ''}: the live agents are {', '.join(agents)}")


def check_action(agent: str, actions: Mapping[str, Any], space: gymnasium.spaces.Box, batch: tuple[int, ...],
                 out: np.ndarray | None = None) -> np.ndarray:
    """``actions[agent]`` as a finite float64 array of shape ``batch + space.shape``, else one clear ActionError.

    ``out``: where to write it (a float64 array of that shape; a new one when None). An ndarray of the right shape
    and a numeric dtype is written straight away (the common case); anything else goes through ``np.asarray``.
    """
    if agent not in actions:
        raise ActionError(f"actions[{agent!r}] is missing: step() needs an action for every live agent")
    raw = actions[agent]
    shape = (*batch, *space.shape)
    if out is None:
        out = np.empty(shape)
    if type(raw) is np.ndarray and raw.shape == shape and raw.dtype.kind in "fiu":
        out[...] = raw
    else:
        allowed = (f"must be an array of shape {shape} of finite numbers (used in [{space.low[0]:g}, "
                   f"{space.high[0]:g}])")
        try:
            a = np.asarray(raw)
        except Exception:  # noqa: BLE001 - anything that is not array-like (ragged lists, failing __array__)
            raise ActionError(f"actions[{agent!r}] = {_short(raw)}: {allowed}") from None
        if a.dtype.kind not in "fiu":
            raise ActionError(f"actions[{agent!r}] = {_short(raw)} (dtype {a.dtype}): {allowed}")
        if a.shape != shape:
            raise ActionError(f"actions[{agent!r}] = {_short(raw)} (shape {a.shape}): {allowed}")
        out[...] = a
    if not np.all(np.isfinite(out)):
        raise ActionError(f"actions[{agent!r}] = {_short(out.tolist())}: must be finite (no NaN or inf)")
    return out


#: the most copies one vector env holds (measured: marl_isac.limits.MAX_VECTOR_ENVS, docs/limits.md)
from marl_isac.limits import MAX_VECTOR_ENVS as MAX_COPIES  # noqa: E402 - the bound lives in limits.py


def is_seed(value: Any) -> bool:
    """Whether ``value`` is a seed ``reset`` accepts: an integer >= 0 (numpy integers too; bool is not one)."""
    return isinstance(value, (int, np.integer)) and not isinstance(value, (bool, np.bool_)) and value >= 0


def checked_seeds(seed: Any, n: int) -> list[int] | None:
    """The per-copy seeds of ``reset(seed=...)`` for ``n`` copies: None, one seed (spawned by :func:`copy_seeds`)
    or a sequence of ``n`` seeds; anything else is one ValueError naming the value and the allowed forms."""
    if seed is None:
        return None
    if is_seed(seed):
        return copy_seeds(int(seed), n)
    items = list(seed) if isinstance(seed, (list, tuple, np.ndarray)) else None
    if items is None or len(items) != n or not all(is_seed(x) for x in items):
        raise ValueError(f"seed = {seed!r}: must be None, an integer >= 0, or a list of {n} integers >= 0 "
                         "(one per copy)")
    return [int(x) for x in items]


def copy_seeds(seed: int, n: int) -> list[int]:
    """The per-copy seeds ``reset(seed=seed)`` uses for ``n`` copies: SeedSequence(seed).spawn(n), one word each."""
    return [int(child.generate_state(1, dtype=np.uint32)[0]) for child in np.random.SeedSequence(seed).spawn(n)]


def resolve_scenario(scenario: Scenario | str | Path, overrides: Mapping[str, Any] | None) -> Scenario:
    """A Scenario from a Scenario, a preset name or a TOML path, with ``--set``-style overrides applied."""
    if isinstance(scenario, Scenario):
        return with_overrides(scenario, overrides) if overrides else scenario
    return load_scenario(scenario, overrides)


@dataclass(slots=True)
class BatchState:
    """What the copies hold between slots (all arrays B first); replaced, never mutated, once per slot."""

    t: int  # slots done (0 after reset); the same in every copy
    pos: np.ndarray  # (B, K, 3) m
    dist: np.ndarray  # (B, K) distance to the goal, m
    objective: np.ndarray  # (B,) the slot's CRB objective (beamformer.objective over the targets), rad^2
    log_crb: np.ndarray  # (B,) its log
    log_crb_rel: np.ndarray  # (B,) log(objective / CRB_ref), the normalised log-CRB of rewards and observations
    sinr_db: np.ndarray  # (B, C)
    min_sep: np.ndarray  # (B,) closest UAV pair (horizontal), m; NO_PAIR_SEPARATION for K = 1
    rho: np.ndarray | None  # (B,) BS beam parameter in effect (1 - leak for "leak" / "oracle"), None for "isac"
    correction: np.ndarray  # (B, K) m/s
    safety: np.ndarray  # (B,) SafetyStatus codes
    violated: np.ndarray  # (B, K) bool: this UAV's AN broke a CU's SINR (agent-powered MRT)
    outcome: SlotOutcome  # the batched physics of the slot


class VectorUavIsacEnv:
    """``num_envs`` copies of the parallel environment of Sec. II (K UAVs, T targets, C CUs) as one batch.

    Args:
        scenario: a :class:`~marl_isac.config.Scenario`, a preset name (``"paper"``) or a TOML path.
        num_envs: B >= 1.
        beamformer: a registered name (``"exact"``, ``"sdr"``, ...), a beamformer object, or None for the
            scenario's ``beamformer.kind``.
        overrides: ``--set``-style dotted keys applied to the scenario (a mapping: keys never collide with
            argument names).

    Agents, spaces (per copy), observations, rewards and infos are those of
    :class:`~marl_isac.envs.uav_isac.UavIsacEnv`, with B in front (module docstring).
    """

    metadata = {"name": "uav_isac_vector_v0", "autoreset_mode": AutoresetMode.NEXT_STEP}
    #: True once :meth:`close` ran
    closed = False

    def __init__(
        self,
        scenario: Scenario | str | Path = "paper",
        num_envs: int = 1,
        beamformer: str | Beamformer | None = None,
        *,
        overrides: Mapping[str, Any] | None = None,
    ) -> None:
        if isinstance(num_envs, bool) or not isinstance(num_envs, (int, np.integer)) or not 1 <= num_envs <= MAX_COPIES:
            raise ValueError(f"num_envs = {num_envs!r}: must be an integer in [1, {MAX_COPIES}]")
        self.scenario = s = resolve_scenario(scenario, overrides)
        self.num_envs = b = int(num_envs)
        if beamformer is None:  # the scenario's own beamformer.kind was checked on load
            beamformer = s.beamformer.kind
        elif not isinstance(beamformer, (str, Beamformer)):  # the protocol is runtime-checkable: its members
            raise ConfigError(f"beamformer = {beamformer!r}: must be a registered name ({', '.join(BEAMFORMER_KINDS)}) "
                              "or a Beamformer (marl_isac.beamforming.base.Beamformer: callable, declaring name, "
                              "agent_power, stateful, max_targets, max_cus and reset)")
        else:
            check_beamformer(s, beamformer if isinstance(beamformer, str) else beamformer.name, "beamformer")
        if isinstance(beamformer, str):
            beamformer = make_beamformer(beamformer, n_randomizations=s.beamformer.n_randomizations,
                                         objective=s.beamformer.objective, warm_start=s.beamformer.warm_start,
                                         warm_starts=s.beamformer.warm_starts)
        self.beamformer: Beamformer = beamformer
        for what, have, most in (("targets", s.n_targets, beamformer.max_targets),
                                 ("CUs", s.n_cus, beamformer.max_cus)):
            if most is not None and have > most:
                raise ConfigError(f"beamformer = {beamformer.name!r} solves at most {most} {what}, the scenario "
                                  f"{s.name!r} has {have}: choose another beamformer (e.g. 'sdr' or 'mrt')")
        # a beamformer that carries random state (the SDR) gets one instance per copy: copy i then draws exactly
        # what a single env would; a stateless one serves the whole batch in one call
        self._per_copy = ([beamformer] + [copy.deepcopy(beamformer) for _ in range(b - 1)]
                          if beamformer.stateful else None)
        self.agent_power = bool(beamformer.agent_power)
        # a warm-starting beamformer gets each copy's beams of the previous slot (the state holds them: a
        # checkpoint restores them with the rest, and copy i sees what the single env with its seed sees)
        self._warm = takes_warm_start(beamformer) and self._per_copy is None
        if s.bs.beam == "oracle" and beamformer.stateful:
            raise ConfigError(f"bs.beam = 'oracle' with beamformer = {beamformer.name!r}: the per-slot BS oracle calls "
                              "the beamformer on every candidate beam, which a stateful (randomised) beamformer "
                              "cannot serve copy by copy; use a deterministic one (e.g. 'exact', 'crb_fast', 'mrt')")
        self._mrt_safe = make_beamformer("mrt")
        self.scene = Scene(s)
        self.n_uavs = k = s.n_uavs
        self.uav_agents = [f"uav_{i}" for i in range(k)]
        self.possible_agents = [*self.uav_agents, "bs_0"]
        self.n_slots = s.n_slots
        self.dt = s.dt_s
        self.v_max = s.v_max_mps
        self.start = np.array([u.start_xyz_m for u in s.uavs], dtype=float)  # (K, 3)
        self.goal = np.array([u.end_xyz_m for u in s.uavs], dtype=float)
        self.safety = [SafetyFilter(
            n_uavs=k, v_max=self.v_max, dt=self.dt, speed_norm=s.speed_norm, area_x=tuple(s.area_x_m),
            area_y=tuple(s.area_y_m), min_separation=s.min_separation_m, goals=self.goal[:, :2],
        ) for _ in range(b)]
        self._area = (tuple(map(float, s.area_x_m)), tuple(map(float, s.area_y_m)))
        self._center = np.array([np.mean(s.area_x_m), np.mean(s.area_y_m)])
        self._half = np.array([np.ptp(s.area_x_m), np.ptp(s.area_y_m)]) / 2.0
        self.crb_ref = float(np.mean(self._bs_only_crb()))  # the BS alone (no UAV), fixed sensing beam
        self._log_crb_ref = float(np.log(self.crb_ref))

        #: the extra UAV observation components in effect (``observation.*`` with "auto" resolved for this K)
        self.obs_parts = {name: s.observation.enabled(name, k) for name in OBS_EXTRAS}
        extra_size = {"time_left": 1, "other_uavs": 2 * (k - 1), "own_power": 1, "agent_index": k}
        self._uav_obs_dim = 4 + sum(extra_size[name] for name, on in self.obs_parts.items() if on)
        self._act_dim = act_dim = 3 if self.agent_power else 2
        box = gymnasium.spaces.Box
        #: the BS action's parameterisation for ``bs.beam = "leak"`` / ``"oracle"`` (None for the rho rules); the BS
        #: then also observes the UAVs' positions and, for T >= 2, every target's log-CRB (what its split acts on)
        self.bs_rule = self.scene.bs_rule
        self._bs_leak = self.bs_rule is not None
        self._bs_extra = (2 * k + (s.n_targets if s.n_targets > 1 else 0)) if self._bs_leak else 0
        bounds = self.space_bounds()
        self._crb_clip = bounds.pop("crb_clip")  # the log-CRBs' upper clip where the physics gives no bound, or None
        self.observation_spaces = {a: copy.deepcopy(bounds["uav"]) for a in self.uav_agents}  # one Box per agent
        self.observation_spaces["bs_0"] = bounds["bs"]
        self.action_spaces = {a: box(-1.0, 1.0, shape=(act_dim,), dtype=np.float32) for a in self.uav_agents}
        if self.bs_rule is not None:  # the residual leak / split action, 0 = the fixed beam (marl_isac.bs_action)
            self.action_spaces["bs_0"] = box(-1.0, 1.0, shape=(self.bs_rule.dim,), dtype=np.float32)
        else:
            self.action_spaces["bs_0"] = box(0.0, 1.0, shape=(1,), dtype=np.float32)
        self.state_space = bounds["state"]
        self.np_random = [seeding.np_random(None)[0] for _ in range(b)]
        self._phase_rng = [g.spawn(1)[0] for g in self.np_random]  # the scattering phases' streams
        self._crb_buf = np.empty((b, self.n_slots + 1))  # mean CRB of every visited position, up to slot t
        self._path = np.empty((self.n_slots + 1, b, k, 3))
        self._state: BatchState | None = None
        self._fading = np.empty((b, 0, s.n_cus, self.scene.n_bs), dtype=complex)  # drawn blocks (B, n, C, M)
        self._phases: np.ndarray | None = None  # the block's scattering phases (B, n, T), None if not drawn
        self._fading_next = 0
        # read-only arrays shared by every slot: no UAV broke a CU's SINR; min_separation_m for K = 1; the BS beam
        # parameter of a fixed beam rule (None for "isac": the Scene picks rho inside the slot)
        self._no_violation = np.zeros((b, k), dtype=bool)
        self._no_pair = np.full(b, NO_PAIR_SEPARATION)
        fixed_rho = {"sensing": 1.0, "mrt_cu": 0.0, "param": s.bs.beam_param}.get(s.bs.beam)
        self._rho_fixed = None if fixed_rho is None else np.full(b, fixed_rho)
        for shared in (self._no_violation, self._no_pair, self._rho_fixed):
            if shared is not None:
                shared.setflags(write=False)
        self._bs_param = s.bs.beam == "param"
        self._objective_kind = s.beamformer.objective
        #: an SINR below gamma (1 - 1e-9) breaks the CU's constraint (the slack absorbs the rounding of an active one)
        self._gamma_violated = s.radio.sinr_threshold * (1.0 - 1e-9)
        self._goal_xy = self.goal[:, :2].copy()
        self._pairs = np.triu_indices(k, 1)  # the UAV pairs (i < j) of min_separation_m
        self._others = ~np.eye(k, dtype=bool)  # [i, j]: UAV j is another UAV than i (the "other_uavs" observation)
        self._diag = float(np.hypot(*(2 * self._half)))  # the flight area's diagonal, m

    # ------------------------------------------------------------------------------------------------ spaces
    def observation_space(self, agent: str) -> gymnasium.spaces.Box:
        """The observation space of ``agent`` in one copy."""
        return self.observation_spaces[agent]

    def action_space(self, agent: str) -> gymnasium.spaces.Box:
        """The action space of ``agent`` in one copy."""
        return self.action_spaces[agent]

    def space_bounds(self) -> dict[str, Any]:
        """The per-copy Boxes of the observations (``"uav"``, every UAV's; ``"bs"``) and of :meth:`state`
        (``"state"``), each component bounded as the physics bounds it, in the layout of
        :meth:`observation_arrays` and :meth:`state`; ``"crb_clip"``: the upper clip of the log-CRBs where the
        physics gives them no upper bound, else None.

        Positions (q - centre) / half-width in [-1, 1] (the safety filter keeps every UAV in the flight area), the
        other UAVs' relative positions in [-2, 2], the distance to q_F over the area's diagonal in [0, 1], the time
        left in [0, 1], the AN power over P_um in [0, 1], the one-hot index in [0, 1]. The log-CRB
        CRB_OBS_SCALE log(CRB / CRB_ref): from below, the scenario's smallest CRB
        (:func:`~marl_isac.physics.crb.crb_lower_bound`: the BS's full array gain M P_bs, every UAV at its closest
        approach to the target, at altitude H, with its full power and array gain L P_um); from above, 0 where the
        BS holds its sensing beam and T = 1 (the UAVs' AN only adds information in (6), CRB <= CRB_ref), else
        10^(STATE_MARGIN_CLIP_DB / 10) CRB_ref, where the observation is clipped (an MRT or low-rho beam can leave the
        target unlit while the UAVs are silent: the CRB has no finite bound). The BS's SINR margins
        (SINR_dB - gamma_dB) / 10: from below the SINR floor (:data:`SINR_FLOOR`, -300 dB), from above clipped at
        +STATE_MARGIN_CLIP_DB / 10 (Rician fading is unbounded); in the state +-STATE_MARGIN_CLIP_DB / 10 as before.
        """
        s, sc = self.scenario, self.scene
        k, n_t, c = self.n_uavs, s.n_targets, s.n_cus
        # each UAV's closest approach to each target: the point of the flight area nearest to it, at the UAV's altitude
        area_lo, area_hi = (np.array([s.area_x_m[i], s.area_y_m[i]], dtype=float) for i in (0, 1))
        nearest = np.empty((n_t, k, 3))
        nearest[..., :2] = np.clip(sc.target_pos[:, None, :2], area_lo, area_hi)
        nearest[..., 2] = self.start[:, 2]
        alpha_us = np.abs(sc.reflection(nearest)[1])  # (T, K, T): [t, k, s] is UAV k at target t's point, target s
        a_max = alpha_us[np.arange(n_t), :, np.arange(n_t)]  # (T, K)
        zeta_max = np.sum(a_max**2 * sc.n_uav * sc.p_max, axis=-1)  # (T,) W
        floor = crb_lower_bound(np.abs(sc.alpha_bs) ** 2, steering_derivative_norm_sq(sc.u_bt, sc.n_bs), zeta_max,
                                sc.n_bs, sc.p_bs, s.radio.noise_sensing_w)  # (T,) rad^2
        crb_lo_t = CRB_OBS_SCALE * (np.log(floor) - self._log_crb_ref)
        crb_lo = CRB_OBS_SCALE * (float(np.log(aggregate(floor, s.beamformer.objective))) - self._log_crb_ref)
        exact_high = n_t == 1 and s.bs.beam == "sensing"
        crb_hi = 0.0 if exact_high else CRB_OBS_SCALE * STATE_MARGIN_CLIP_DB / 10.0 * float(np.log(10.0))
        m = STATE_MARGIN_CLIP_DB / 10.0
        margin_lo = (10.0 * np.log10(SINR_FLOOR) - s.radio.sinr_threshold_db) / 10.0

        uav = [(-1.0, 1.0)] * 2 + [(0.0, 1.0), (crb_lo, crb_hi)]
        parts = self.obs_parts
        if parts["time_left"]:
            uav += [(0.0, 1.0)]
        if parts["other_uavs"]:
            uav += [(-2.0, 2.0)] * (2 * (k - 1))
        if parts["own_power"]:
            uav += [(0.0, 1.0)]
        if parts["agent_index"]:
            uav += [(0.0, 1.0)] * k
        bs = [(0.0, 1.0), (crb_lo, crb_hi)] + [(margin_lo, m)] * c
        if self._bs_extra:  # "leak" / "oracle": the UAVs' positions, then (T >= 2) each target's log-CRB
            bs += [(-1.0, 1.0)] * (2 * k) + ([(lo, crb_hi) for lo in crb_lo_t.tolist()] if n_t > 1 else [])
        rho_low = RHO_UNREPORTED if s.bs.beam == "isac" else 0.0
        state = ([(-1.0, 1.0)] * (2 * k) + [(0.0, 1.0)] + [(lo, crb_hi) for lo in crb_lo_t.tolist()]
                 + [(-m, m)] * c + [(rho_low, 1.0)])

        def box(pairs: list[tuple[float, float]]) -> gymnasium.spaces.Box:
            low, high = (np.array(side, dtype=np.float32) for side in zip(*pairs, strict=True))
            return gymnasium.spaces.Box(low, high, dtype=np.float32)

        return {"uav": box(uav), "bs": box(bs), "state": box(state), "crb_clip": None if exact_high else crb_hi}

    def _bs_only_crb(self) -> np.ndarray:
        sc = self.scene
        w_b = np.sqrt(sc.p_bs) * sc.sense_dir
        csi = sc.csi(self.start, np.zeros((self.scenario.n_cus, sc.n_bs), dtype=complex), w_b)
        return sc.crb(w_b, csi, np.zeros((self.n_uavs, sc.n_uav), dtype=complex))

    # ------------------------------------------------------------------------------------------------ state
    @property
    def current(self) -> BatchState:
        """The copies' state after the last slot (raises before the first ``reset()`` and after ``close()``)."""
        if self._state is None:
            self._check_open()
            raise RuntimeError("no episode yet: call reset() first")
        return self._state

    def _check_open(self) -> None:
        if self.closed:
            raise ClosedEnvironmentError(f"{type(self).__name__} is closed (close() was called): build a new one")

    def close(self) -> None:
        """Release what the batch holds, for good: the copies' state (the slot's CSI, beams, CRBs, SINRs), the path
        and CRB-history buffers (N_u B K 3 and B N_u floats for N_u positions), the block of drawn fading
        (B x 64 x C x M complex numbers, the largest part) and the per-copy instances of a stateful beamformer (with
        the SDR's compiled problems); the caller's own beamformer object is left as it was. Calling it again does
        nothing; ``reset()``, ``step()`` and ``state()`` then raise ``gymnasium.error.ClosedEnvironmentError``."""
        if self.closed:
            return
        self.closed = True
        self._state = None
        self._path = self._crb_buf = None
        self._fading, self._phases, self._fading_next = None, None, 0
        self._per_copy = None

    @property
    def t(self) -> int:
        """Slots done in the current episodes (0 right after ``reset()``)."""
        return self.current.t

    @property
    def done(self) -> bool:
        """True once the copies have reached the horizon (the next ``step()`` autoresets)."""
        return self._state is not None and self._state.t >= self.n_slots

    @property
    def trajectory(self) -> np.ndarray:
        """Positions visited so far, (t + 1, B, K, 3) m."""
        return self._path[: self.t + 1].copy()

    @property
    def crb_history(self) -> np.ndarray:
        """Mean-over-targets CRB of every visited position so far, (B, t + 1) rad^2; its mean is (7a)."""
        return self._crb_buf[:, : self.t + 1].copy()

    def context(self, agent: str, copy_index: int) -> AgentContext:
        """The kinematic context of ``agent`` in copy ``copy_index``, for scripted policies."""
        k = self.uav_agents.index(agent) if agent in self.uav_agents else -1
        st = self.current
        pos = st.pos[copy_index, k, :2].copy() if k >= 0 else np.zeros(2)
        goal = self.goal[k, :2].copy() if k >= 0 else np.zeros(2)
        return AgentContext(
            agent=agent, index=k, position=pos, goal=goal, steps_left=self.n_slots - st.t, n_slots=self.n_slots,
            v_max=self.v_max, dt=self.dt, speed_norm=self.scenario.speed_norm,
            action_dim=self.action_spaces[agent].shape[0], bs_rule=self.bs_rule if k < 0 else None,
            area=self._area,
        )

    # ------------------------------------------------------------------------------------------------ API
    def reset(self, seed: int | Sequence[int] | None = None) -> tuple[dict[str, np.ndarray], dict[str, dict]]:
        """Start every copy's episode at q_I; the first slot (position q[1]) is evaluated with fresh fading.

        ``seed``: None (continue the generators), one int (per-copy seeds :func:`copy_seeds`) or B ints.
        """
        self.restart(seed)
        return self._observations(), self._infos()

    def restart(self, seed: int | Sequence[int] | None = None) -> None:
        """:meth:`reset` without its outputs (the state then holds the reset slot)."""
        self._check_open()
        b = self.num_envs
        seeds = checked_seeds(seed, b)
        if seeds is not None:
            self.np_random = [seeding.np_random(x)[0] for x in seeds]
            self._phase_rng = [g.spawn(1)[0] for g in self.np_random]
            if self._per_copy is not None:
                for bf, x in zip(self._per_copy, seeds, strict=True):
                    bf.reset([x, _BEAMFORMER_SEED_TAG])
        for f in self.safety:
            f.reset()
        self._fading_next = self._fading.shape[1]  # a fresh block for the new episodes
        pos = np.broadcast_to(self.start, (b, self.n_uavs, 3)).copy()
        out = self._evaluate(pos, None, None)
        zeros = np.zeros((b, self.n_uavs))
        self._state = st = self._derive(0, pos, out, None, zeros, np.full(b, int(SafetyStatus.OK)),
                                        self._no_violation)
        self._path[0] = pos
        self._crb_buf[:, 0] = st.objective

    def step(self, actions: Mapping[str, Any]) -> tuple[dict, dict, dict, dict, dict]:
        """Advance every copy one slot: safety filter, move, fading, BS beam, beamformer service, SINR, CRB, rewards.

        ``actions``: ``{agent: (B, action_dim)}`` for every UAV (and ``bs_0`` when ``bs.beam`` is "param", "leak"
        or "oracle").
        """
        if self._state is None:
            self._check_open()
            raise RuntimeError("step() before reset(): call reset() first")
        if self.done:  # next-step autoreset
            obs, infos = self.reset()
            zeros = dict.fromkeys(self.possible_agents, np.zeros(self.num_envs))
            flags = dict.fromkeys(self.possible_agents, np.zeros(self.num_envs, dtype=bool))
            return obs, zeros, flags, dict(flags), infos
        return self.advance(*self.checked_actions(actions, (self.num_envs,)))

    def checked_actions(self, actions: Mapping[str, Any], batch: tuple[int, ...]
                        ) -> tuple[np.ndarray, np.ndarray | None]:
        """The UAV actions (*batch, K, action_dim) and the BS action (*batch, 1) (None when not given and not used)
        of ``actions``, validated: one :class:`ActionError` naming the agent, the value and the allowed shape."""
        check_action_names(actions, self.possible_agents)
        uav = np.empty((*batch, self.n_uavs, self._act_dim))
        for i, a in enumerate(self.uav_agents):
            check_action(a, actions, self.action_spaces[a], batch, uav[..., i, :])
        bs = None
        if "bs_0" in actions or self._bs_param or self._bs_leak:
            bs = check_action("bs_0", actions, self.action_spaces["bs_0"], batch)
        return uav, bs

    def advance(self, uav: np.ndarray, bs_action: np.ndarray | None) -> tuple[dict, dict, dict, dict, dict]:
        """:meth:`step` with validated actions: ``uav`` (B, K, action_dim), ``bs_action`` (B, 1) or None."""
        uav_r, bs_r = self.move(uav, bs_action)
        rewards = {a: uav_r[:, i].copy() for i, a in enumerate(self.uav_agents)}
        rewards["bs_0"] = bs_r
        never, done = np.zeros(self.num_envs, dtype=bool), np.full(self.num_envs, self.done)
        terminations = {a: never.copy() for a in self.possible_agents}
        truncations = {a: done.copy() for a in self.possible_agents}
        return self._observations(), rewards, terminations, truncations, self._infos()

    def move(self, uav: np.ndarray, bs_action: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
        """The slot of :meth:`advance` without its outputs: safety filter, move, physics, the new :attr:`current`
        state; returns the rewards (:meth:`_rewards`: the UAVs' (B, K), the BS's (B,)); observations and infos
        then come from the state."""
        prev = self.current
        velocity = np.clip(uav[..., :2], -1.0, 1.0) * self.v_max
        power = None
        if self.agent_power:
            power = (np.clip(uav[..., 2], -1.0, 1.0) + 1.0) / 2.0 * self.scene.p_max
        rho = leak_action = None
        if bs_action is not None and self._bs_param:
            rho = np.clip(bs_action[:, 0], 0.0, 1.0)
        elif bs_action is not None and self._bs_leak:
            leak_action = np.clip(bs_action, -1.0, 1.0)
        steps_left = self.n_slots - prev.t
        pos = prev.pos.copy()
        # every copy at once: the per-UAV closed form, or (separation couples the UAVs) the batched certificates
        # with each copy's own plan and, for the few copies that need one, its plan QP
        res = project_checked(self.safety, pos[..., :2], velocity, steps_left)
        pos[..., :2] = res.position  # p + v dt inside the area; exactly q_F after the last move (7e)
        correction, safety = res.correction, res.status  # int8 codes (the infos hold them as int64)
        out = self._evaluate(pos, rho, power, prev.outcome.w_u, leak_action)
        t = prev.t + 1
        cu_violation = out.sinr < self._gamma_violated  # (B, C)
        if self.agent_power:  # blame every UAV that sent AN a CU could not tolerate
            violated = np.any(cu_violation, axis=-1, keepdims=True) & (out.uav_power > 0)
        else:
            violated = self._no_violation
        self._state = state = self._derive(t, pos, out, rho, correction, safety, violated)
        self._path[t] = pos
        self._crb_buf[:, t] = state.objective
        return self._rewards(prev, state, cu_violation)

    # ------------------------------------------------------------------------------------------------ physics
    def _beamform(self, pos: np.ndarray, scatter: np.ndarray, bf: Beamformer, power: np.ndarray | None,
                  rho: np.ndarray | None, phase: np.ndarray | None = None, warm: np.ndarray | None = None,
                  bs_action: np.ndarray | None = None, bs_search: bool = True) -> SlotOutcome:
        """One batched slot; a stateful beamformer answers copy by copy with its own instance (same code path);
        ``warm`` (B, K, L): the previous slot's beams, for a warm-starting beamformer (None: cold); ``bs_action``
        (B, n): the BS action of ``bs.beam = "leak"`` / ``"oracle"`` (None: the fixed beam / no proposal), searched
        around by the oracle unless ``bs_search`` is False."""
        if self._per_copy is None or bf is not self.beamformer:
            return self.scene.slot(pos, scatter, bf, power=power, rho=rho, phase=phase,
                                   warm=warm if bf is self.beamformer else None, bs_action=bs_action,
                                   bs_search=bs_search)
        per_copy = iter(self._per_copy)

        def solve(csi: Any, p: np.ndarray | None) -> Any:
            return next(per_copy)(csi, p)

        return self.scene.slot(pos, scatter, lambda csi, p: per_slot(solve, csi, p), power=power, rho=rho,
                               phase=phase, bs_action=bs_action)

    def _next_fading(self) -> tuple[np.ndarray, np.ndarray | None]:
        """The next slot's fading (B, C, M) and scattering phases (B, T) or None, of every copy, from blocks of
        :data:`FADING_BLOCK` slots per copy.

        Copy i's generators fill a block in one call each; the streams are the ones successive per-slot draws give,
        so the copies and the single env see the same fading and phases (a reset discards the rest of the block:
        the generators move on by whole blocks).
        """
        if self._fading_next >= self._fading.shape[1]:
            self._fading = self.scene.draw_scatter_slots(self.np_random, FADING_BLOCK)
            self._phases = self.scene.draw_phase_slots(self._phase_rng, FADING_BLOCK)
            self._fading_next = 0
        i = self._fading_next
        self._fading_next += 1
        return self._fading[:, i], None if self._phases is None else self._phases[:, i]

    def _evaluate(self, pos: np.ndarray, rho: np.ndarray | None, power: np.ndarray | None,
                  warm: np.ndarray | None = None, bs_action: np.ndarray | None = None) -> SlotOutcome:
        scatter, phase = self._next_fading()  # (B, C, M) and (B, T) or None, copy i from its own generators
        if self.agent_power and power is None:
            # benchmark 4 at q_I: no power was chosen yet, so the first slot uses the largest SINR-safe MRT power
            return self._beamform(pos, scatter, self._mrt_safe, None, rho, phase, bs_action=bs_action)
        warm = warm if self._warm else None
        out = self._beamform(pos, scatter, self.beamformer, power, rho, phase, warm, bs_action)
        if power is not None and self.scenario.reward.power_violation == "clip":
            # benchmark 4 with clipping: scale the agents' powers down jointly until every CU meets gamma
            over = np.any(out.sinr < self.scenario.radio.sinr_threshold, axis=-1)  # (B,)
            if np.any(over):
                budget = np.maximum(out.budget, 0.0)
                leak = interference(out.csi, out.w_u)
                with np.errstate(divide="ignore", invalid="ignore"):
                    scale = np.min(np.where(leak > 0, budget / leak, np.inf), axis=-1)
                scale = np.where(over, np.minimum(scale, 1.0), 1.0)
                # the BS beam stays the one in effect (the oracle's choice for the agents' powers: the scale that
                # keeps every CU at gamma was computed under it)
                action = out.bs_action if self._bs_leak else None
                out = self._beamform(pos, scatter, self.beamformer, power * scale[:, None], rho, phase, warm,
                                     action, bs_search=False)
        return out

    def _objective(self, out: SlotOutcome) -> np.ndarray:
        """The slot's CRB objective (B,): ``beamformer.objective`` ("mean" | "max" | "sum") over the targets' CRBs,
        the per-slot term of (7a) that rewards, observations and ``crb_time_avg`` use (identical for one target)."""
        kind = self._objective_kind
        if kind == "mean":  # the slot's own mean (aggregate's numbers, computed once for the infos too)
            return np.asarray(out.crb_mean, dtype=float)
        return np.asarray(aggregate(out.crb, kind), dtype=float)

    def _derive(self, t: int, pos: np.ndarray, out: SlotOutcome, rho: np.ndarray | None, correction: np.ndarray,
                safety: np.ndarray, violated: np.ndarray) -> BatchState:
        """Per-slot quantities shared by rewards, observations and infos, computed once per slot."""
        k = self.n_uavs
        dist = norm(pos[..., :2] - self._goal_xy)  # sqrt(dx^2 + dy^2)
        if k > 1:
            i, j = self._pairs
            sep = pos[:, i, :2] - pos[:, j, :2]
            min_sep = np.min(np.hypot(sep[..., 0], sep[..., 1]), axis=-1)
        else:
            min_sep = self._no_pair
        if self._bs_leak:  # the power share of the sensing direction, 1 - leak, of the action in effect
            rho = 1.0 - self.bs_rule.leak(out.bs_action[..., 0])
        elif rho is None:
            rho = self._rho_fixed
        objective = self._objective(out)
        log_crb = np.log(objective)
        return BatchState(
            t=t, pos=pos, dist=dist, objective=objective, log_crb=log_crb, log_crb_rel=log_crb - self._log_crb_ref,
            sinr_db=10.0 * np.log10(np.maximum(out.sinr, SINR_FLOOR)), min_sep=min_sep, rho=rho,
            correction=correction, safety=safety, violated=violated, outcome=out,
        )

    # ------------------------------------------------------------------------------------------------ outputs
    def _rewards(self, prev: BatchState, st: BatchState, cu_violation: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Reward (16) per UAV plus R_c (docs/design.md), (B, K), and the BS's CRB reward, (B,)."""
        cfg = self.scenario.reward
        r_s = cfg.iota_s * (prev.log_crb - st.log_crb)
        r_c = -cfg.iota_crb * CRB_OBS_SCALE * st.log_crb_rel  # -iota_crb CRB_OBS_SCALE log(CRB / CRB_ref)
        uav_r = cfg.iota_d * (prev.dist - st.dist) + r_s[:, None] + r_c[:, None] + cfg.time_penalty  # (B, K)
        if st.t >= self.n_slots:
            uav_r = uav_r + cfg.terminal_reward * (st.dist <= cfg.terminal_tolerance_m)
        if st.violated is not self._no_violation and st.violated.any():
            uav_r = uav_r - cfg.sinr_violation_penalty * st.violated
        if cfg.team_reward:
            uav_r = np.broadcast_to(np.mean(uav_r, axis=-1, keepdims=True), uav_r.shape)
        bs_r = -st.log_crb_rel * CRB_OBS_SCALE - cfg.sinr_violation_penalty * np.sum(cu_violation, axis=-1)
        return uav_r, bs_r

    def shaping_potential(self) -> np.ndarray:
        """Phi (B, K): the potential of the telescoping part of every UAV's reward (16) after the last slot,
        ``Phi = iota_d d + iota_s log(objective)`` (d: the UAV's distance to q_F in m, the objective of the slot in
        rad^2), so that the R_d + R_s of :meth:`_rewards` for the move from slot n - 1 to n is
        ``Phi[n - 1] - Phi[n]``.

        Those terms sum to ``Phi[0] - Phi[N]`` over an episode whatever the path (q_F is reached: the safety filter
        sees to it), so they carry no information about the objective; a learner that discounts by gamma < 1
        sees them as a bias instead (an early approach to q_F counts more than a late one). :mod:`marl_isac.train`
        removes them from what it stores for learners that declare ``drops_shaping``.
        """
        st = self.current
        cfg = self.scenario.reward
        return cfg.iota_d * st.dist + cfg.iota_s * st.log_crb[:, None]

    def _observations(self) -> dict[str, np.ndarray]:
        """Each agent's observation (B, obs_dim) float32 (:meth:`observation_arrays` split by agent)."""
        uav, bs = self.observation_arrays()
        obs = {agent: uav[i] for i, agent in enumerate(self.uav_agents)}
        obs["bs_0"] = bs
        return obs

    def observation_arrays(self) -> tuple[np.ndarray, np.ndarray]:
        """The observations of all UAVs, (K, B, obs_dim), and of the BS, (B, bs_obs_dim): float32, every entry
        computed in float64 and rounded once.

        UAV k: its (x, y) normalised to the flight area, its distance to q_F over the area's diagonal and the slot's
        normalised log-CRB (the paper's four numbers), then the components of :attr:`obs_parts` that are on, in
        the order of :data:`OBS_EXTRAS`: time left (N_u - n) / N_u; the other UAVs' normalised (x, y) minus its own,
        in UAV order; its AN power over P_max; the one-hot agent index e_k of length K. The BS: the time left, the
        normalised log-CRB and each CU's SINR margin (SINR_dB - gamma_dB) / 10; with ``bs.beam = "leak"`` /
        ``"oracle"`` also every UAV's normalised (x, y) in UAV order and, for T >= 2, each target's normalised
        log-CRB 10 log(CRB_t / CRB_ref) (what its leak and split act on), (B, 2 + C + 2K (+ T)).
        """
        cfg = self.obs_parts
        st = self.current
        k, b = self.n_uavs, self.num_envs
        xy = (st.pos[..., :2] - self._center) / self._half  # (B, K, 2)
        log_crb = st.log_crb_rel * CRB_OBS_SCALE  # (B,)
        if self._crb_clip is not None:  # no physical upper bound here (space_bounds)
            log_crb = np.minimum(log_crb, self._crb_clip)
        time_left = (self.n_slots - st.t) / self.n_slots
        uav = np.empty((k, b, self._uav_obs_dim), dtype=np.float32)
        uav[..., :2] = xy.transpose(1, 0, 2)
        uav[..., 2] = (st.dist / self._diag).T
        uav[..., 3] = log_crb
        col = 4
        if cfg["time_left"]:
            uav[..., col] = time_left
            col += 1
        if cfg["other_uavs"]:  # [i, :, j] = xy_j - xy_i over the other UAVs j, in UAV order
            rel = (xy[:, None, :, :] - xy[:, :, None, :])[:, self._others]  # (B, K (K - 1), 2)
            uav[..., col:col + 2 * (k - 1)] = rel.reshape(b, k, 2 * (k - 1)).transpose(1, 0, 2)
            col += 2 * (k - 1)
        if cfg["own_power"]:
            uav[..., col] = (st.outcome.uav_power / self.scene.p_max).T
            col += 1
        if cfg["agent_index"]:
            uav[..., col:col + k] = np.eye(k)[:, None, :]
        c = self.scene.n_cus
        bs = np.empty((b, 2 + c + self._bs_extra), dtype=np.float32)
        bs[:, 0] = time_left
        bs[:, 1] = log_crb
        margin_db = st.sinr_db - self.scenario.radio.sinr_threshold_db
        bs[:, 2:2 + c] = np.minimum(margin_db / 10.0, STATE_MARGIN_CLIP_DB / 10.0)
        if self._bs_extra:  # "leak" / "oracle": the UAVs' normalised (x, y), then (T >= 2) each target's log-CRB
            bs[:, 2 + c:2 + c + 2 * k] = xy.reshape(b, 2 * k)
            if self._bs_extra > 2 * k:
                per_target = (np.log(st.outcome.crb) - self._log_crb_ref) * CRB_OBS_SCALE
                if self._crb_clip is not None:
                    per_target = np.minimum(per_target, self._crb_clip)
                bs[:, 2 + c + 2 * k:] = per_target
        return uav, bs

    def _infos(self) -> dict[str, dict[str, np.ndarray]]:
        """Numbers only, the same keys on every slot, B first (see :class:`~marl_isac.envs.uav_isac.UavIsacEnv`)."""
        shared, per_uav = self.info_parts()
        infos = {agent: {**shared, **{key: v[:, i].copy() for key, v in per_uav.items()}}
                 for i, agent in enumerate(self.uav_agents)}
        infos["bs_0"] = dict(shared)
        return infos

    def info_parts(self, fresh: bool = True) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
        """The infos of :meth:`step` in two parts: the keys every agent gets (B first), and the UAVs' own keys as
        (B, K, ...) arrays (UAV k's value at ``[:, k]``). ``fresh``: new arrays, never views of the state (False:
        some are views of the state and the beamformer statuses keep their int8 codes, for a caller that converts
        (``item`` / ``tolist``) or copies what it keeps)."""
        st = self.current
        out = st.outcome
        b = self.num_envs
        keep = np.array if fresh else np.asarray
        safety = np.empty((b, self.n_uavs), dtype=np.int64)
        safety[...] = st.safety[:, None]
        shared = {
            "slot": np.full(b, st.t),
            "crb": keep(out.crb),
            "crb_mean": keep(out.crb_mean, dtype=float),
            "crb_time_avg": vsum(self._crb_buf[:, : st.t + 1]) / float(st.t + 1),  # running (7a); np.mean's numbers
            "sinr_db": keep(st.sinr_db),
            "uav_power_w": keep(out.uav_power),
            "feasibility": np.where(out.feasible, _FEASIBLE, _INFEASIBLE),
            "min_separation_m": keep(st.min_sep),
        }
        if st.rho is not None:
            shared["rho"] = keep(st.rho, dtype=float)
        per_uav = {
            "position_m": keep(st.pos),
            "power_w": shared["uav_power_w"],
            "beamformer_status": out.status.astype(np.int64) if fresh else out.status,  # int8: the same .tolist()
            "safety_correction": keep(st.correction),
            "safety_status": safety,
            "sinr_violation": keep(st.violated),
        }
        return shared, per_uav

    def state(self) -> np.ndarray:
        """The centralised state of every copy, (B, 2K + T + C + 2) float32 (layout: ``state_space``), for
        centralised critics (:mod:`marl_isac.agents.masac`).

        Columns, in order: ``[0, 2K)`` the K UAV positions (x_0, y_0, x_1, y_1, ...) normalised to the flight area,
        (q - centre) / half-width, in [-1, 1]; ``2K`` the time left (N_u - n) / N_u in [0, 1] after n of the N_u
        moves (as in the observations); ``[2K + 1, 2K + 1 + T)`` per target the log-CRB normalised as the
        observations are, 10 log(CRB_t / CRB_ref); the next C columns per CU the SINR margin
        clip(SINR_dB - gamma_dB, -60, 60) / 10; the last column the BS beam parameter rho in effect ([0, 1];
        :data:`RHO_UNREPORTED` for ``bs.beam = "isac"``).
        """
        st = self.current
        b = self.num_envs
        xy = ((st.pos[..., :2] - self._center) / self._half).reshape(b, -1)
        time_left = np.full((b, 1), (self.n_slots - st.t) / self.n_slots)
        log_crb = (np.log(st.outcome.crb) - self._log_crb_ref) * CRB_OBS_SCALE
        if self._crb_clip is not None:  # no physical upper bound here (space_bounds)
            log_crb = np.minimum(log_crb, self._crb_clip)
        clip = STATE_MARGIN_CLIP_DB
        margin = np.clip(st.sinr_db - self.scenario.radio.sinr_threshold_db, -clip, clip) / 10.0
        rho = st.rho if st.rho is not None else np.full(b, RHO_UNREPORTED)
        return np.concatenate([xy, time_left, log_crb, margin, np.asarray(rho)[:, None]], axis=-1).astype(np.float32)
