"""The UAV-assisted ISAC PettingZoo ``ParallelEnv``: K UAVs and the BS are agents, the beamformer is a service.

One step (one slot of dt seconds):
1. every UAV's action (velocity in [-1, 1]^2 scaled by V_max, plus the AN power for agent-powered MRT) passes the
   OSQP safety filter (speed bound, q_F reachable by the horizon (7e), flight area, separation), then the UAVs move;
2. the slot's Rician fading is drawn from ``np_random``, the BS forms its beam from its action (the beam parameter
   rho, see :meth:`marl_isac.scene.Scene.bs_beam`), and the beamformer service designs every UAV's AN beam at once;
3. SINR (4), CRB (6) (or the Slepian-Bangs CRB for several targets), rewards (16), observations and infos follow.

The paper's scenario (``envs/paper.toml``) is the degenerate case: one UAV, one target, one CU, BS on a fixed beam.
Episodes have a fixed horizon: every agent is truncated after T_u / dt moves; nothing terminates early.

For the ecosystem (TorchRL, Gymnasium vector envs, SuperSuit, Ray): infos hold numbers only, with the same keys
from ``reset()`` on (statuses as the integer codes of :mod:`marl_isac.status`); the typed outcome of the last slot
is :attr:`UavIsacEnv.last_outcome`; :meth:`UavIsacEnv.state` / ``state_space`` give the centralised state; the env
pickles (pickle and cloudpickle), and the copy continues bit-identically. docs/environment-api.md has the tables.
"""

from __future__ import annotations

import math
import reprlib
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium
import numpy as np
from gymnasium.utils import seeding
from pettingzoo import ParallelEnv
from pettingzoo.utils.conversions import parallel_to_aec

from marl_isac.agents.policy import AgentContext
from marl_isac.beamforming import make_beamformer
from marl_isac.beamforming.base import Beamformer
from marl_isac.config import Scenario, check_beamformer, load_scenario, with_overrides
from marl_isac.envs.safety import SafetyFilter
from marl_isac.errors import ActionError
from marl_isac.scene import Scene, SlotOutcome
from marl_isac.status import BeamformerStatus, Feasibility, SafetyStatus, beamformer_code, safety_code

#: log-CRB observations are log(CRB / CRB_bs_only) times this factor, so that a 10 % CRB change is about 1.
CRB_OBS_SCALE = 10.0
#: the SINR margin SINR_dB - gamma_dB in :meth:`UavIsacEnv.state` is clipped to +-this many dB (then divided by 10)
STATE_MARGIN_CLIP_DB = 60.0
#: ``min_separation_m`` of the infos when there is no UAV pair (K = 1): a negative distance cannot occur, and unlike
#: +inf or NaN it stays valid strict JSON; :attr:`EnvOutcome.min_separation_m` is ``None`` then
NO_PAIR_SEPARATION = -1.0
#: ``rho`` in :meth:`UavIsacEnv.state` when ``bs.beam = "isac"`` (the Scene picks rho inside the slot, unreported)
RHO_UNREPORTED = -1.0
_FEASIBLE, _INFEASIBLE = int(Feasibility.FEASIBLE), int(Feasibility.INFEASIBLE)


@dataclass(frozen=True)
class EnvOutcome:
    """The last slot of :class:`UavIsacEnv` (``env.last_outcome``), typed; SI units, shapes for K UAVs, T targets,
    C CUs, L antennas per UAV and M at the BS.

    Attributes:
        slot: the slot index n (0 = the reset slot, position q[1] ... N_u - 1 after the last move).
        positions_m: (K, 3) UAV positions q[n], m.
        w_b: (M,) BS beam, complex (sqrt(W)); ``rho`` the BS beam parameter in effect (None for ``bs.beam = "isac"``).
        w_u: (K, L) UAV AN beams, complex (sqrt(W)), in the null space of a_t(theta_bu) (12c).
        crb: (T,) CRB of every target angle, rad^2 (eq. (6) for T = 1); ``crb_mean`` its mean, the term of (7a).
        sinr: (C,) SINR of every CU (4), linear; ``sinr_db`` the same in dB (floored at -300 dB).
        uav_power_w: (K,) AN power ||w_u||^2, W.
        beamformer_status: (K,) per-UAV :class:`~marl_isac.status.BeamformerStatus`.
        safety_status: the slot's :class:`~marl_isac.status.SafetyStatus`; ``safety_correction`` (K,) the size of the
            safety projection ||v_safe - v_desired|| per UAV, m/s (0 at the reset slot).
        feasibility: :class:`~marl_isac.status.Feasibility` of the slot (can the CUs tolerate any AN at all).
        min_separation_m: the smallest horizontal distance between two UAVs, m (the quantity the safety filter keeps
            above the scenario's ``min_separation_m``); ``None`` for K = 1.
        physics: the :class:`~marl_isac.scene.SlotOutcome` itself (CSI, budgets) for consumers that need more.
    """

    slot: int
    positions_m: np.ndarray
    w_b: np.ndarray
    w_u: np.ndarray
    rho: float | None
    crb: np.ndarray
    crb_mean: float
    sinr: np.ndarray
    sinr_db: np.ndarray
    uav_power_w: np.ndarray
    beamformer_status: tuple[BeamformerStatus, ...]
    safety_status: SafetyStatus
    safety_correction: np.ndarray
    feasibility: Feasibility
    min_separation_m: float | None
    physics: SlotOutcome


def _short(value: Any) -> str:
    """A bounded one-line repr for error messages (huge or nested values are cut)."""
    return " ".join(reprlib.repr(value).split())


class UavIsacEnv(ParallelEnv):
    """Parallel environment of Sec. II generalised to K UAVs, T targets and C CUs (see module docstring).

    Agents ``uav_0 ... uav_{K-1}`` and ``bs_0``. UAV action: Box([-1, 1]^2) velocity / V_max, or Box([-1, 1]^3) with
    the AN power as third component (P_u = (a + 1) / 2 * P_um) when the beamformer is ``mrt_power`` (benchmark 4).
    BS action: Box([0, 1]^1), the beam parameter rho (1 = all power on the sensing direction, the paper's beam;
    0 = MRT to the CUs); it is used when ``bs.beam = "param"``, otherwise the scenario's fixed beam rule applies.

    Infos (numbers only, the same keys on every step from ``reset()`` on; see docs/environment-api.md):
    every agent gets ``slot``, ``crb`` (T,) rad^2, ``crb_mean`` rad^2, ``crb_time_avg`` (the running mean of
    ``crb_mean`` over the slots so far, (7a) at the last step) rad^2, ``sinr_db`` (C,), ``uav_power_w`` (K,) W,
    ``feasibility`` (a :class:`~marl_isac.status.Feasibility` code), ``min_separation_m`` (closest UAV pair,
    horizontal, m; :data:`NO_PAIR_SEPARATION` for K = 1) and, unless ``bs.beam = "isac"``, ``rho``; each UAV also
    ``position_m`` (3,) m, ``power_w`` W, ``beamformer_status`` and ``safety_status`` (codes of
    :mod:`marl_isac.status`), ``safety_correction`` m/s and ``sinr_violation`` (bool).

    :attr:`last_outcome` is the typed outcome of the last slot, :meth:`state` the centralised state
    (``state_space``). The env pickles; the SDR's compiled problems and the human-mode figure are left behind and
    rebuilt on use.
    """

    metadata = {"name": "uav_isac_v0", "render_modes": ["human", "rgb_array"], "is_parallelizable": True,
                "render_fps": 10}

    def __init__(
        self,
        scenario: Scenario | str | Path = "paper",
        beamformer: str | Beamformer | None = None,
        render_mode: str | None = None,
        *,
        overrides: Mapping[str, Any] | None = None,
    ) -> None:
        """``overrides``: scenario overrides in TOML terms (one mapping, as in :func:`marl_isac.config.load_scenario`;
        never keyword arguments, so a key cannot collide with a parameter name)."""
        if isinstance(scenario, Scenario):
            self.scenario = with_overrides(scenario, overrides) if overrides else scenario
        else:
            self.scenario = load_scenario(scenario, overrides)
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode = {render_mode!r}: must be one of {self.metadata['render_modes']} or None")
        if beamformer is not None:  # the scenario's own beamformer.kind was checked on load
            check_beamformer(self.scenario, beamformer if isinstance(beamformer, str) else
                             str(getattr(beamformer, "name", "")), "beamformer")
        self.render_mode = render_mode
        s = self.scenario
        if beamformer is None:
            beamformer = s.beamformer.kind
        if isinstance(beamformer, str):
            beamformer = make_beamformer(beamformer, n_randomizations=s.beamformer.n_randomizations)
        self.beamformer: Beamformer = beamformer
        self.agent_power = getattr(beamformer, "name", "") == "mrt_power"
        self._mrt_safe = make_beamformer("mrt")
        self._fixed_rho = {"sensing": 1.0, "mrt_cu": 0.0, "param": s.bs.beam_param}.get(s.bs.beam)
        self.scene = Scene(s)
        self.n_uavs = s.n_uavs
        self.uav_agents = [f"uav_{k}" for k in range(self.n_uavs)]
        self.possible_agents = [*self.uav_agents, "bs_0"]
        self.agents: list[str] = []
        self.n_slots = s.n_slots
        self.dt = s.dt_s
        self.v_max = s.v_max_mps
        self.start = np.array([u.start_m for u in s.uavs], dtype=float)  # (K, 3)
        self.goal = np.array([u.end_m for u in s.uavs], dtype=float)
        self._goal_list = [(float(g[0]), float(g[1])) for g in self.goal]
        self.safety = SafetyFilter(
            n_uavs=self.n_uavs, v_max=self.v_max, dt=self.dt, speed_norm=s.speed_norm, area_x=tuple(s.area_x_m),
            area_y=tuple(s.area_y_m), min_separation=s.min_separation_m, goals=self.goal[:, :2],
        )
        self._center = np.array([np.mean(s.area_x_m), np.mean(s.area_y_m)])
        self._half = np.array([np.ptp(s.area_x_m), np.ptp(s.area_y_m)]) / 2.0
        self._diag = float(np.hypot(*(2 * self._half)))
        # reference CRB: the BS alone (no UAV), with the fixed sensing beam
        self.crb_ref = float(np.mean(self._bs_only_crb()))
        self._log_crb_ref = float(np.log(self.crb_ref))

        obs = s.observation
        self._uav_obs_dim = 4 + int(obs.time_left) + 2 * (self.n_uavs - 1) * int(obs.other_uavs) + int(obs.own_power)
        act_dim = 3 if self.agent_power else 2
        self._observation_spaces = {a: self._box(self._uav_obs_dim) for a in self.uav_agents}
        self._observation_spaces["bs_0"] = self._box(2 + s.n_cus)
        self._action_spaces = {
            a: gymnasium.spaces.Box(-1.0, 1.0, shape=(act_dim,), dtype=np.float32) for a in self.uav_agents
        }
        self._action_spaces["bs_0"] = gymnasium.spaces.Box(0.0, 1.0, shape=(1,), dtype=np.float32)
        self.np_random, self._np_random_seed = seeding.np_random(None)
        self._fig = None
        self._outcome: EnvOutcome | None = None
        self._crb_buf = np.empty(self.n_slots + 1)  # crb_mean of every visited position, filled up to slot _t
        self.state_space = self._make_state_space()

    # ------------------------------------------------------------------------------------------------ spaces
    @staticmethod
    def _box(n: int) -> gymnasium.spaces.Box:
        return gymnasium.spaces.Box(-np.inf, np.inf, shape=(n,), dtype=np.float32)

    def observation_space(self, agent: str) -> gymnasium.spaces.Box:
        """The (cached) observation space of ``agent``."""
        return self._observation_spaces[agent]

    def action_space(self, agent: str) -> gymnasium.spaces.Box:
        """The (cached) action space of ``agent``."""
        return self._action_spaces[agent]

    # ------------------------------------------------------------------------------------------------ state
    @property
    def positions(self) -> np.ndarray:
        """Current UAV positions (K, 3), metres."""
        return self._pos.copy()

    @property
    def steps_left(self) -> int:
        """Moves left before the horizon."""
        return self.n_slots - self._t

    @property
    def trajectory(self) -> np.ndarray:
        """Positions visited so far, (n + 1, K, 3)."""
        return np.array(self._path)

    @property
    def crb_history(self) -> np.ndarray:
        """Mean-over-targets CRB of every visited position so far (rad^2); its mean is (7a)."""
        return self._crb_buf[: self._t + 1].copy()

    @property
    def last_outcome(self) -> EnvOutcome:
        """The typed outcome of the last slot (the reset slot right after ``reset()``); built once per slot."""
        if self._outcome is None:
            if not hasattr(self, "_last"):
                raise RuntimeError("last_outcome before the first reset(): call reset() first")
            out = self._last
            self._outcome = EnvOutcome(
                slot=self._t, positions_m=self._pos.copy(), w_b=out.w_b, w_u=out.w_u, rho=self._rho,
                crb=out.crb, crb_mean=out.crb_mean, sinr=out.sinr, sinr_db=self._sinr_db,
                uav_power_w=out.uav_power, beamformer_status=tuple(beamformer_code(x) for x in out.status.tolist()),
                safety_status=self._safety_code, safety_correction=self._correction.copy(),
                feasibility=Feasibility.FEASIBLE if out.feasible else Feasibility.INFEASIBLE,
                min_separation_m=self._min_sep, physics=out,
            )
        return self._outcome

    def _make_state_space(self) -> gymnasium.spaces.Box:
        """The Box of :meth:`state`: exact bounds where the layout guarantees them, unbounded log-CRBs."""
        k, t, c = self.n_uavs, len(self.scenario.targets), self.scenario.n_cus
        m = STATE_MARGIN_CLIP_DB / 10.0
        rho_low = RHO_UNREPORTED if self.scenario.bs.beam == "isac" else 0.0
        low = np.array([-1.0] * (2 * k) + [0.0] + [-np.inf] * t + [-m] * c + [rho_low], dtype=np.float32)
        high = np.array([1.0] * (2 * k) + [1.0] + [np.inf] * t + [m] * c + [1.0], dtype=np.float32)
        return gymnasium.spaces.Box(low, high, dtype=np.float32)

    def state(self) -> np.ndarray:
        """The centralised state (PettingZoo's ``state()``): float32, shape ``state_space.shape`` = (2K + T + C + 2,).

        Layout: the K UAV positions (x, y) normalised to the flight area, (q - centre) / half-width, in [-1, 1]; the
        time left (N_u - 1 - n) / (N_u - 1) in [0, 1]; per target the log-CRB normalised as the observations are,
        10 log(CRB_t / CRB_ref) (CRB_ref: the BS alone, fixed sensing beam); per CU the SINR margin
        clip(SINR_dB - gamma_dB, -60, 60) / 10; the BS beam parameter rho in effect ([0, 1];
        :data:`RHO_UNREPORTED` for ``bs.beam = "isac"``, whose rho the Scene picks inside the slot).
        """
        if not hasattr(self, "_last"):
            raise RuntimeError("state() before the first reset(): call reset() first")
        (cx, cy), (hx, hy) = self._center.tolist(), self._half.tolist()
        parts = [c for x, y in self._xy for c in ((x - cx) / hx, (y - cy) / hy)]
        parts.append((self.n_slots - self._t) / self.n_slots)
        parts.extend(((np.log(self._last.crb) - self._log_crb_ref) * CRB_OBS_SCALE).tolist())
        clip = STATE_MARGIN_CLIP_DB
        thr_db = self.scenario.radio.sinr_threshold_db
        parts.extend(min(max(v - thr_db, -clip), clip) / 10.0 for v in self._sinr_db.tolist())
        parts.append(self._rho if self._rho is not None else RHO_UNREPORTED)
        return np.array(parts, dtype=np.float32)

    def context(self, agent: str) -> AgentContext:
        """The kinematic context of a UAV agent (or the BS) for scripted policies."""
        k = self.uav_agents.index(agent) if agent in self.uav_agents else -1
        pos = self._pos[k, :2].copy() if k >= 0 else np.zeros(2)
        goal = self.goal[k, :2].copy() if k >= 0 else np.zeros(2)
        return AgentContext(
            agent=agent, index=k, position=pos, goal=goal, steps_left=self.n_slots - self._t, n_slots=self.n_slots,
            v_max=self.v_max, dt=self.dt, speed_norm=self.scenario.speed_norm,
            action_dim=self._action_spaces[agent].shape[0],
        )

    def _bs_only_crb(self) -> np.ndarray:
        sc = self.scene
        w_b = np.sqrt(sc.p_bs) * sc.sense_dir
        csi = sc.csi(self.start, np.zeros((self.scenario.n_cus, sc.n_bs), dtype=complex), w_b)
        return sc.crb(w_b, csi, np.zeros((self.n_uavs, sc.n_uav), dtype=complex))

    # ------------------------------------------------------------------------------------------------ API
    def reset(self, seed: int | None = None, options: dict | None = None) -> tuple[dict, dict]:
        """Start an episode at q_I; the first slot (position q[1]) is evaluated with fresh fading."""
        if seed is not None:
            self.np_random, self._np_random_seed = seeding.np_random(seed)
        self.agents = list(self.possible_agents)
        self.safety.reset()
        self._t = 0
        self._pos = self.start.copy()
        self._path = [self._pos.copy()]
        self._correction = np.zeros(self.n_uavs)
        self._safety_code = SafetyStatus.OK
        self._power_request = None
        if seed is not None and hasattr(self.beamformer, "rng"):  # the SDR's Gaussian randomisation
            self.beamformer.rng = np.random.default_rng([seed, 0x5D4])
        self._last = self._evaluate(None, None)
        self._outcome = None
        self._crb_buf[0] = self._last.crb_mean
        self._crb_sum = 0.0
        self._derive()
        self._prev_log_crb = self._log_crb
        self._prev_dist = self._dist
        return self._observations(), self._infos(np.zeros(self.n_uavs, dtype=bool))

    def step(self, actions: dict[str, np.ndarray]) -> tuple[dict, dict, dict, dict, dict]:
        """Advance one slot: safety filter, move, fading, BS beam, beamformer service, SINR, CRB, rewards."""
        if not self.agents:
            raise RuntimeError("step() called on a finished episode: call reset() first")
        rows = []
        power = np.zeros(self.n_uavs) if self.agent_power else None
        v_max = self.v_max
        for k, agent in enumerate(self.uav_agents):
            a = self._check_action(agent, actions)
            ax, ay = a[:2].tolist()  # clip to [-1, 1] on floats (a is finite): the same numbers as np.clip
            rows.append((min(max(ax, -1.0), 1.0) * v_max, min(max(ay, -1.0), 1.0) * v_max))
            if power is not None:
                power[k] = (np.clip(a[2], -1.0, 1.0) + 1.0) / 2.0 * self.scene.p_max[k]
        rho = None
        if "bs_0" in actions or self.scenario.bs.beam == "param":
            bs_action = self._check_action("bs_0", actions)
            if self.scenario.bs.beam == "param":
                rho = float(np.clip(bs_action[0], 0.0, 1.0))
        velocity = np.array(rows)
        steps_left = self.n_slots - self._t
        res = self.safety.project(self._pos[:, :2], velocity, steps_left)
        self._pos[:, :2] = res.position  # p + v dt kept inside the area; exactly q_F after the last move (7e)
        self._correction = res.correction
        self._safety_code = safety_code(res.status)
        self._t += 1
        self._path.append(self._pos.copy())
        self._power_request = power
        self._last = self._evaluate(rho, power)
        self._outcome = None
        self._crb_buf[self._t] = self._last.crb_mean
        self._derive()

        rewards, violated = self._rewards()
        done = self._t >= self.n_slots
        terminations = {a: False for a in self.agents}
        truncations = {a: done for a in self.agents}
        observations = self._observations()
        infos = self._infos(violated)
        if done:
            self.agents = []
        if self.render_mode == "human":
            self.render()
        return observations, rewards, terminations, truncations, infos

    def _check_action(self, agent: str, actions: Mapping[str, Any]) -> np.ndarray:
        """``actions[agent]`` as a finite float array of the agent's action shape, else one clear ActionError.

        On the first UAV of a step it also checks the whole argument: a mapping whose keys are live agents only (a
        list, tuple or scalar instead of a dict, or extra names, are ActionErrors naming what was given).
        """
        if not isinstance(actions, Mapping):
            raise ActionError(f"actions = {_short(actions)}: must be a dict {{agent name: action}} over the live "
                              f"agents {', '.join(self.agents)}")
        if agent == self.uav_agents[0]:
            extra = [a for a in actions if a not in self.agents]
            if extra:
                raise ActionError(f"actions has unknown agent names {', '.join(_short(a) for a in extra[:8])}"
                                  f"{' ...' if len(extra) > 8 else ''}: the live agents are {', '.join(self.agents)}")
        if agent not in actions:
            raise ActionError(f"actions[{agent!r}] is missing: step() needs an action for every live agent")
        space = self._action_spaces[agent]
        raw = actions[agent]
        allowed = f"must be an array of shape {space.shape} of finite numbers (used in [{space.low[0]:g}, " \
                  f"{space.high[0]:g}])"
        try:
            a = np.asarray(raw)
        except Exception:  # noqa: BLE001 - anything that is not array-like (ragged lists, failing __array__)
            raise ActionError(f"actions[{agent!r}] = {_short(raw)}: {allowed}") from None
        if a.dtype.kind not in "fiu":
            raise ActionError(f"actions[{agent!r}] = {_short(raw)} (dtype {a.dtype}): {allowed}")
        if a.shape != space.shape:
            raise ActionError(f"actions[{agent!r}] = {_short(raw)} (shape {a.shape}): {allowed}")
        a = a.astype(float)
        if not all(map(math.isfinite, a.tolist())):  # np.isfinite(a).all() without a numpy reduction
            raise ActionError(f"actions[{agent!r}] = {a.tolist()}: must be finite (no NaN or inf)")
        return a

    def _evaluate(self, rho: float | None, power: np.ndarray | None = None) -> SlotOutcome:
        scatter = self.scene.draw_scatter(self.np_random)
        self._rho = rho if rho is not None else self._fixed_rho
        if self.agent_power and power is None:
            # benchmark 4 at q_I: no power was chosen yet, so the first slot uses the largest SINR-safe MRT power
            return self.scene.slot(self._pos, scatter, self._mrt_safe, rho=rho)
        out = self.scene.slot(self._pos, scatter, self.beamformer, power=power, rho=rho)
        if power is not None and self.scenario.reward.power_violation == "clip":
            # benchmark 4 with clipping: scale the agents' powers down jointly until every CU meets gamma
            over = out.sinr < self.scenario.radio.sinr_threshold
            if np.any(over):
                budget = np.clip(out.budget, 0.0, None)
                interference = np.sum(np.abs(np.einsum("kcl,kl->kc", out.csi.h_uc, out.w_u)) ** 2, axis=0)
                scale = float(np.min(np.where(interference > 0, budget / interference, np.inf)))
                out = self.scene.slot(self._pos, scatter, self.beamformer, power=power * min(scale, 1.0), rho=rho)
        return out

    def _derive(self) -> None:
        """Per-slot quantities shared by rewards, observations and infos, computed once per slot.

        Distances and positions are kept as Python floats: for a few UAVs scalar arithmetic is cheaper than numpy
        calls on (K,) arrays and gives the same IEEE results (the distance is np.linalg.norm's sqrt(dx^2 + dy^2)).
        """
        self._xy = xy = [(p[0], p[1]) for p in self._pos.tolist()]
        self._dist = [math.sqrt((x - gx) * (x - gx) + (y - gy) * (y - gy)) for (x, y), (gx, gy) in
                      zip(xy, self._goal_list, strict=True)]
        self._min_sep = min(math.hypot(xi - xj, yi - yj) for i, (xi, yi) in enumerate(xy)
                            for xj, yj in xy[i + 1:]) if len(xy) > 1 else None
        self._crb_sum += self._last.crb_mean
        self._log_crb = float(np.log(self._last.crb_mean))
        self._sinr_db = 10.0 * np.log10(np.maximum(self._last.sinr, 1e-30))

    def _rewards(self) -> tuple[dict[str, float], np.ndarray]:
        cfg = self.scenario.reward
        out = self._last
        log_crb = self._log_crb
        dist = self._dist
        gamma = self.scenario.radio.sinr_threshold
        cu_violation = out.sinr < gamma * (1.0 - 1e-9)
        violated = np.zeros(self.n_uavs, dtype=bool)
        if self.agent_power and np.any(cu_violation):
            # blame every UAV that sent AN a CU could not tolerate
            violated = out.uav_power > 0
        r_s = cfg.iota_s * (self._prev_log_crb - log_crb)
        r_c = -cfg.iota_crb * CRB_OBS_SCALE * (log_crb - self._log_crb_ref)
        # per-UAV terms on Python floats: the same IEEE operations in the same order as on (K,) arrays
        uav_r = [cfg.iota_d * (prev - d) + r_s + r_c + cfg.time_penalty
                 for prev, d in zip(self._prev_dist, dist, strict=True)]
        if self._t >= self.n_slots:
            tol = cfg.terminal_tolerance_m
            uav_r = [r + cfg.terminal_reward * (d <= tol) for r, d in zip(uav_r, dist, strict=True)]
        uav_r = [r - cfg.sinr_violation_penalty * v for r, v in zip(uav_r, violated.tolist(), strict=True)]
        if cfg.team_reward:
            uav_r = [float(np.mean(uav_r))] * self.n_uavs
        self._prev_log_crb = log_crb
        self._prev_dist = dist
        rewards = {a: float(uav_r[k]) for k, a in enumerate(self.uav_agents)}
        rewards["bs_0"] = float(-(log_crb - self._log_crb_ref) * CRB_OBS_SCALE
                                - cfg.sinr_violation_penalty * sum(cu_violation.tolist()))
        return rewards, violated

    def _observations(self) -> dict[str, np.ndarray]:
        cfg = self.scenario.observation
        out = self._last
        (cx, cy), (hx, hy) = self._center.tolist(), self._half.tolist()
        xy_list = [((x - cx) / hx, (y - cy) / hy) for x, y in self._xy]  # (pos - center) / half
        dist = [d / self._diag for d in self._dist]
        log_crb = (self._log_crb - self._log_crb_ref) * CRB_OBS_SCALE
        time_left = (self.n_slots - self._t) / self.n_slots
        obs = {}
        # each observation is built as a list of floats and rounded once to float32 (as concatenate + astype did)
        for k, agent in enumerate(self.uav_agents):
            parts = [*xy_list[k], dist[k], log_crb]
            if cfg.time_left:
                parts.append(time_left)
            if cfg.other_uavs:
                xk, yk = xy_list[k]
                parts.extend(c for j, (x, y) in enumerate(xy_list) if j != k for c in (x - xk, y - yk))
            if cfg.own_power:
                parts.append(float(out.uav_power[k] / self.scene.p_max[k]))
            obs[agent] = np.array(parts, dtype=np.float32)
        thr_db = self.scenario.radio.sinr_threshold_db
        margin = [(v - thr_db) / 10.0 for v in self._sinr_db.tolist()]
        obs["bs_0"] = np.array([time_left, log_crb, *margin], dtype=np.float32)
        return {a: obs[a] for a in self.agents}

    def _crb_time_avg(self) -> float:
        """The running mean of crb_mean over the slots so far; at the last step np.mean(crb_history), (7a) to the bit
        as :func:`marl_isac.evaluate.rollout` reports it (a numpy mean every step would cost more than the sum)."""
        if self._t >= self.n_slots:
            return float(np.mean(self._crb_buf[: self._t + 1]))
        return self._crb_sum / (self._t + 1)

    def _infos(self, violated: np.ndarray) -> dict[str, dict[str, Any]]:
        """Numbers only, the same keys on every slot (class docstring); statuses as :mod:`marl_isac.status` codes."""
        out = self._last
        shared = {
            "slot": self._t,
            "crb": out.crb.copy(),
            "crb_mean": out.crb_mean,
            "crb_time_avg": self._crb_time_avg(),
            "sinr_db": self._sinr_db,
            "uav_power_w": out.uav_power.copy(),
            "feasibility": _FEASIBLE if out.feasible else _INFEASIBLE,
            "min_separation_m": self._min_sep if self._min_sep is not None else NO_PAIR_SEPARATION,
        }
        if self._rho is not None:
            shared["rho"] = self._rho
        safety = int(self._safety_code)
        infos: dict[str, dict[str, Any]] = {}
        for k, (agent, bf) in enumerate(zip(self.uav_agents, out.status.tolist(), strict=True)):
            infos[agent] = {
                **shared,
                "position_m": self._pos[k].copy(),
                "power_w": float(out.uav_power[k]),
                "beamformer_status": int(beamformer_code(bf)),
                "safety_correction": float(self._correction[k]),
                "safety_status": safety,
                "sinr_violation": bool(violated[k]),
            }
        infos["bs_0"] = dict(shared)
        return {a: infos[a] for a in self.agents}

    # ------------------------------------------------------------------------------------------------ render
    def render(self) -> np.ndarray | None:
        """A top-down matplotlib frame: flight area, BS, CUs, targets, UAV paths. rgb_array returns (H, W, 3)."""
        if self.render_mode is None:
            gymnasium.logger.warn("render() called without a render_mode")
            return None
        import matplotlib

        from marl_isac.viz.plots import draw_scene

        if self.render_mode == "rgb_array":
            from matplotlib.backends.backend_agg import FigureCanvasAgg
            from matplotlib.figure import Figure

            fig = Figure(figsize=(5, 5), dpi=80)
            canvas = FigureCanvasAgg(fig)
            draw_scene(fig.add_subplot(111), self.scenario, self.trajectory)
            canvas.draw()
            return np.asarray(canvas.buffer_rgba())[..., :3].copy()
        import matplotlib.pyplot as plt

        if self._fig is None:
            self._fig = plt.figure(figsize=(5, 5))
        self._fig.clf()
        draw_scene(self._fig.add_subplot(111), self.scenario, self.trajectory)
        if matplotlib.get_backend().lower() != "agg":
            plt.pause(0.001)
        return None

    def __getstate__(self) -> dict[str, Any]:
        """Pickle state: everything but the human-mode figure (reopened by the next ``render()``).

        The beamformer and the safety filter pickle themselves (solver handles are left behind and rebuilt on first
        use); the generator's state travels, so the copy continues bit-identically.
        """
        state = self.__dict__.copy()
        state["_fig"] = None
        return state

    def close(self) -> None:
        """Close the human-mode figure, if any."""
        if self._fig is not None:
            import matplotlib.pyplot as plt

            plt.close(self._fig)
            self._fig = None


def parallel_env(scenario: Scenario | str | Path = "paper", **kwargs: Any) -> UavIsacEnv:
    """The parallel environment (PettingZoo's ``parallel_env`` convention); see :class:`UavIsacEnv`."""
    return UavIsacEnv(scenario, **kwargs)


def env(scenario: Scenario | str | Path = "paper", **kwargs: Any):
    """The AEC form through PettingZoo's ``parallel_to_aec`` converter."""
    return parallel_to_aec(parallel_env(scenario, **kwargs))
