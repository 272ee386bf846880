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

from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium
import numpy as np
from pettingzoo import ParallelEnv
from pettingzoo.utils.conversions import parallel_to_aec_wrapper
from pettingzoo.utils.wrappers import OrderEnforcingWrapper

from marl_isac.agents.policy import AgentContext
from marl_isac.beamforming.base import Beamformer
from marl_isac.config import MAX_SLOTS, Scenario, with_overrides
from marl_isac.envs.vector import (
    CRB_OBS_SCALE,
    NO_PAIR_SEPARATION,
    RHO_UNREPORTED,
    STATE_MARGIN_CLIP_DB,
    VectorUavIsacEnv,
    check_action,
    is_seed,
    resolve_scenario,
)
from marl_isac.errors import ConfigError
from marl_isac.scene import SlotOutcome
from marl_isac.status import BeamformerStatus, Feasibility, SafetyStatus

__all__ = [
    "CRB_OBS_SCALE", "NO_PAIR_SEPARATION", "RHO_UNREPORTED", "STATE_MARGIN_CLIP_DB", "EnvOutcome", "UavIsacEnv",
    "env", "parallel_env", "raw_env", "with_max_cycles",
]


def with_max_cycles(scenario: Scenario | str | Path, overrides: Mapping[str, Any] | None, max_cycles: Any) -> Scenario:
    """The scenario (with ``overrides`` applied) with an episode of ``max_cycles`` slots: PettingZoo's horizon
    argument. The slot length stays ``dt_s``, so ``horizon_s = max_cycles x dt_s`` (T_u of the paper; N_u - 1 =
    max_cycles moves), and the result is validated as any scenario (q_F must stay reachable, (7e)).

    Raises:
        ConfigError: one line naming ``max_cycles``: not an integer in [1, MAX_SLOTS], a horizon too short for some
            UAV to reach q_F, or ``overrides`` that set ``scenario.horizon_s`` as well.
    """
    if isinstance(max_cycles, (bool, np.bool_)) or not isinstance(max_cycles, (int, np.integer)) \
            or not 1 <= max_cycles <= MAX_SLOTS:
        raise ConfigError(f"max_cycles = {max_cycles!r}: must be None or an integer in [1, {MAX_SLOTS}], the number "
                          "of slots of an episode (scenario.horizon_s = max_cycles x scenario.dt_s)")
    n = int(max_cycles)
    s = resolve_scenario(scenario, overrides)
    if overrides and s.horizon_s != resolve_scenario(scenario, None).horizon_s:
        raise ConfigError(f"max_cycles = {n} and overrides['scenario.horizon_s'] = {s.horizon_s:g} both set the "
                          "horizon: give one of them")
    if n == s.n_slots:
        return s
    horizon = n * s.dt_s
    try:
        return with_overrides(s, {"scenario.horizon_s": horizon})
    except ConfigError as exc:
        raise ConfigError(f"max_cycles = {n} (scenario.horizon_s = {n} x {s.dt_s:g} s = {horizon:g} s): {exc}"
                          ) from None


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


class UavIsacEnv(ParallelEnv):
    """Parallel environment of Sec. II generalised to K UAVs, T targets and C CUs (see module docstring).

    Agents ``uav_0 ... uav_{K-1}`` and ``bs_0``. UAV action: Box([-1, 1]^2) velocity / V_max, or Box([-1, 1]^3) with
    the AN power as third component (P_u = (a + 1) / 2 * P_um) when the beamformer is ``mrt_power`` (benchmark 4).
    BS action: Box([0, 1]^1), the beam parameter rho (1 = all power on the sensing direction, the paper's beam;
    0 = MRT to the CUs); it is used when ``bs.beam = "param"``; with ``bs.beam = "leak"`` / ``"oracle"`` it is
    Box([-1, 1]^n), the residual leak / split of :mod:`marl_isac.bs_action` (0 = the fixed beam; the oracle's
    candidate); otherwise the scenario's fixed beam rule applies.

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
        max_cycles: int | None = None,
    ) -> None:
        """``overrides``: scenario overrides in TOML terms (one mapping, as in :func:`marl_isac.config.load_scenario`;
        never keyword arguments, so a key cannot collide with a parameter name). ``max_cycles``: the number of slots
        of an episode instead of the scenario's (:func:`with_max_cycles`; None keeps ``horizon_s``)."""
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode = {render_mode!r}: must be one of {self.metadata['render_modes']} or None")
        if max_cycles is not None:
            scenario, overrides = with_max_cycles(scenario, overrides, max_cycles), None
        self.render_mode = render_mode
        self.vector = vec = VectorUavIsacEnv(scenario, 1, beamformer=beamformer, overrides=overrides)
        self.scenario = vec.scenario
        self.beamformer = vec.beamformer
        self.agent_power = vec.agent_power
        self.scene = vec.scene
        self.n_uavs = vec.n_uavs
        self.uav_agents = vec.uav_agents
        self.possible_agents = vec.possible_agents
        self.agents: list[str] = []
        self.n_slots, self.dt, self.v_max = vec.n_slots, vec.dt, vec.v_max
        self.start, self.goal = vec.start, vec.goal
        self.safety = vec.safety[0]
        self.crb_ref = vec.crb_ref
        self.state_space = vec.state_space
        self._np_random_seed: int | None = None
        self._fig = None
        self._outcome: EnvOutcome | None = None

    # ------------------------------------------------------------------------------------------------ spaces
    def observation_space(self, agent: str) -> gymnasium.spaces.Box:
        """The (cached) observation space of ``agent``."""
        return self.vector.observation_spaces[agent]

    def action_space(self, agent: str) -> gymnasium.spaces.Box:
        """The (cached) action space of ``agent``."""
        return self.vector.action_spaces[agent]

    # ------------------------------------------------------------------------------------------------ state
    @property
    def np_random(self) -> np.random.Generator:
        """The fading generator (seeded by ``reset(seed=...)``)."""
        return self.vector.np_random[0]

    @property
    def positions(self) -> np.ndarray:
        """Current UAV positions (K, 3), metres."""
        return self.vector.current.pos[0].copy()

    @property
    def steps_left(self) -> int:
        """Moves left before the horizon."""
        return self.n_slots - self.vector.t

    @property
    def trajectory(self) -> np.ndarray:
        """Positions visited so far, (n + 1, K, 3)."""
        return self.vector.trajectory[:, 0]

    @property
    def crb_history(self) -> np.ndarray:
        """Mean-over-targets CRB of every visited position so far (rad^2); its mean is (7a)."""
        return self.vector.crb_history[0]

    @property
    def last_outcome(self) -> EnvOutcome:
        """The typed outcome of the last slot (the reset slot right after ``reset()``); built once per slot."""
        if self._outcome is None:
            st = self.vector.current
            out = st.outcome
            rho = None if st.rho is None else float(st.rho[0])
            min_sep = float(st.min_sep[0]) if self.n_uavs > 1 else None
            physics = SlotOutcome(w_b=out.w_b[0], w_u=out.w_u[0], status=out.status[0], crb=out.crb[0],
                                  sinr=out.sinr[0], uav_power=out.uav_power[0], budget=out.budget[0],
                                  csi=out.csi.at((0,)))
            self._outcome = EnvOutcome(
                slot=st.t, positions_m=st.pos[0].copy(), w_b=physics.w_b, w_u=physics.w_u, rho=rho,
                crb=physics.crb, crb_mean=physics.crb_mean, sinr=physics.sinr, sinr_db=st.sinr_db[0],
                uav_power_w=physics.uav_power,
                beamformer_status=tuple(BeamformerStatus(x) for x in physics.status.tolist()),
                safety_status=SafetyStatus(int(st.safety[0])), safety_correction=st.correction[0].copy(),
                feasibility=Feasibility.FEASIBLE if physics.feasible else Feasibility.INFEASIBLE,
                min_separation_m=min_sep, physics=physics,
            )
        return self._outcome

    def state(self) -> np.ndarray:
        """The centralised state (PettingZoo's ``state()``): float32, shape ``state_space.shape`` = (2K + T + C + 2,).

        Layout (see :meth:`VectorUavIsacEnv.state`): the K UAV positions (x, y) normalised to the flight area, the
        time left, per target the normalised log-CRB, per CU the clipped SINR margin, the BS beam parameter.
        """
        return self.vector.state()[0]

    def context(self, agent: str) -> AgentContext:
        """The kinematic context of a UAV agent (or the BS) for scripted policies."""
        return self.vector.context(agent, 0)

    # ------------------------------------------------------------------------------------------------ API
    def reset(self, seed: int | None = None, options: dict | None = None) -> tuple[dict, dict]:
        """Start an episode at q_I; the first slot (position q[1]) is evaluated with fresh fading."""
        if seed is not None:
            if not is_seed(seed):
                raise ValueError(f"seed = {seed!r}: must be None or an integer >= 0")
            self._np_random_seed = int(seed)
        self.vector.restart(seed=None if seed is None else [int(seed)])
        self.agents = list(self.possible_agents)
        self._outcome = None
        return self._first_obs(), self._first_infos()

    def step(self, actions: dict[str, np.ndarray]) -> tuple[dict, dict, dict, dict, dict]:
        """Advance one slot: safety filter, move, fading, BS beam, beamformer service, SINR, CRB, rewards."""
        if not self.agents:
            raise RuntimeError("step() called on a finished episode: call reset() first")
        vec = self.vector
        uav, bs = vec.checked_actions(actions, ())
        uav_r, bs_r = vec.move(uav[None], None if bs is None else bs[None])
        self._outcome = None
        done = vec.done
        observations = self._first_obs()
        out_infos = self._first_infos()
        rewards_1 = dict(zip(self.uav_agents, uav_r[0].tolist(), strict=True))
        rewards_1["bs_0"] = bs_r.item(0)
        terminations = dict.fromkeys(self.agents, False)
        truncations = dict.fromkeys(self.agents, done)
        if done:
            self.agents = []
        if self.render_mode == "human":
            self.render()
        return observations, rewards_1, terminations, truncations, out_infos

    def _first_obs(self) -> dict[str, np.ndarray]:
        """Copy 0 of the batched observations (:meth:`VectorUavIsacEnv.observation_arrays`), (obs_dim,) each."""
        uav, bs = self.vector.observation_arrays()
        obs = {agent: uav[i, 0] for i, agent in enumerate(self.uav_agents)}
        obs["bs_0"] = bs[0]
        return obs

    def _first_infos(self) -> dict[str, dict[str, Any]]:
        """Copy 0 of the batched infos (:meth:`VectorUavIsacEnv.info_parts`): scalars as Python numbers, vectors as
        arrays, the shared keys converted once, each UAV key once for all UAVs."""
        shared, per_uav = self.vector.info_parts(fresh=False)  # views of the state: converted or copied here
        common = {k: (v.item(0) if v.ndim == 1 else v[0].copy()) for k, v in shared.items()}
        own = {k: (v[0].tolist() if v.ndim == 2 else list(v[0].copy())) for k, v in per_uav.items()}  # K each
        infos = {agent: {**common, **{k: v[i] for k, v in own.items()}} for i, agent in enumerate(self.uav_agents)}
        infos["bs_0"] = common
        return infos

    # ------------------------------------------------------------------------------------------------ render
    def render(self) -> np.ndarray | None:
        """A top-down matplotlib frame: flight area, BS, CUs, targets, UAV paths. rgb_array returns (H, W, 3)."""
        if self.render_mode is None:
            gymnasium.logger.warn("render() called without a render_mode")
            return None
        import matplotlib

        from marl_isac.viz.plots import draw_scene, new_figure

        if self.render_mode == "rgb_array":
            fig = new_figure((5, 5), dpi=80)
            draw_scene(fig.add_subplot(111), self.scenario, self.trajectory)
            fig.canvas.draw()
            return np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()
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


class _CheckedAEC(parallel_to_aec_wrapper):
    """PettingZoo's parallel-to-AEC converter, checking each agent's action when that agent gives it: the converter
    collects the actions and steps the parallel env after the last agent, so a bad first action was refused at the
    last agent's call (named after the first) and stayed stored, refusing every later step until ``reset``."""

    def step(self, action: Any) -> None:
        agent = self.agent_selection
        if not (self.terminations[agent] or self.truncations[agent]):
            check_action(agent, {agent: action}, self.action_space(agent), ())
        super().step(action)


def raw_env(scenario: Scenario | str | Path = "paper", **kwargs: Any) -> parallel_to_aec_wrapper:
    """The AEC form without PettingZoo's order-enforcing wrapper (PettingZoo's ``raw_env`` convention): the
    parallel-to-AEC converter over :func:`parallel_env`, each action checked as it is given."""
    return _CheckedAEC(parallel_env(scenario, **kwargs))


def env(scenario: Scenario | str | Path = "paper", **kwargs: Any) -> OrderEnforcingWrapper:
    """The AEC form: :func:`raw_env` in its order-enforcing wrapper, as
    ``pettingzoo.utils.conversions.parallel_to_aec`` builds it."""
    return OrderEnforcingWrapper(raw_env(scenario, **kwargs))
