"""The seam between the training loop and what acts for a group of agents: the :class:`Learner` protocol.

A *group* is one or more agents that follow one policy (the UAVs sharing parameters, or the BS). For every group the
:class:`~marl_isac.train.Trainer` holds one object satisfying :class:`Learner`, built by
:func:`marl_isac.agents.spec.make_learner` from the group's agent spec, keyed by the spec's ``kind``
(:data:`marl_isac.agents.spec.LEARNER_FACTORIES`; this module imports neither the specs nor SAC, so that both can
implement it). The Trainer only uses what the protocol declares:

* ``act(obs (R, n, obs_dim), deterministic, contexts) -> (R, n, act_dim)``: the actions of the group's n agents in
  each of the R runs (``contexts[r][i]`` is agent i's :class:`~marl_isac.agents.policy.AgentContext` in run r,
  passed when ``uses_context`` says the learner steers by kinematics); ``box_actions`` says whether they are
  already in the agent's Box (scripted policies) or squashed into [-1, 1]^act_dim and mapped affinely onto the Box
  by the trainer (SAC);
* ``random_action(n) -> (R, n, act_dim)`` for the warm-up, taken while the env-step count is below the
  largest ``schedule.warmup_steps`` of the learning groups;
* ``make_buffer()``: the replay memory the trainer adds every transition to, ``(R, n, ...)`` per step;
* ``schedule`` (:class:`UpdateSchedule`, data): how many ``update(buffer.sample(schedule.batch_size))`` calls are
  due after each env step;
* ``state_dict()`` / ``load_state_dict()``: everything a checkpoint needs to continue bit-identically (the trainer
  stores it with the buffer's state under the group's name); a group whose ``learns`` is False stores nothing;
* ``uses_state``: the learner's critics see the environment's centralised state (``env.state()``, see
  :meth:`marl_isac.envs.vector.VectorUavIsacEnv.state`): the trainer then adds every transition as
  ``buffer.add(obs, act, rew, next_obs, done, state=(R, state_dim), next_state=(R, state_dim))``, ``act`` being the
  group's joint action ``(R, n, act_dim)``, and :func:`~marl_isac.agents.spec.make_learner` passes ``state_dim``.
  The trainer reads this declaration; it never asks which learner it holds.

Optional members (:data:`OPTIONAL`; a learner that lacks one gets its default, so a learner written against the
members above keeps working):

* ``warmup_contexts`` (default False): the trainer passes ``random_action(n, contexts=...)`` (``contexts[r][i]``
  as for ``act``), e.g. for SAC's ``warmup_actions = "excursions"``;
* ``begin_episode(n_steps)``: called before every training episode (n_steps env steps), e.g. to draw exploration
  noise that is correlated over the episode (SAC's ``exploration = "pink"``);
* ``drops_shaping`` (default False): True when the learner wants each UAV's reward without the environment's
  telescoping terms R_d + R_s of (16) (``Phi[n - 1] - Phi[n]`` of
  :meth:`~marl_isac.envs.vector.VectorUavIsacEnv.shaping_potential`, whose sum over an episode does not depend on
  the path); ``normalizes_rewards`` (default False): True when the trainer should normalise the group's rewards
  from its warm-up data (:class:`RewardNorm`). The trainer applies both to what it stores
  (:meth:`marl_isac.train.Trainer.step_rewards`, then the norm on each stored return); the BS's reward has no
  telescoping terms.

:class:`~marl_isac.agents.sac.BatchedSAC` implements the protocol for ``kind = "sac"``,
:class:`~marl_isac.agents.masac.MASAC` for ``kind = "masac"`` (with ``uses_state``); :class:`ScriptedLearner`
is the learner that does not learn, through which the scripted policies (straight line, hover, fixed BS beam) act;
:class:`FrozenLearner` flies a trained learner's deterministic policy without learning (a group trained before,
beside which others learn: ``Trainer(..., frozen=...)``).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import numpy as np

from marl_isac.agents.policy import AgentContext, Policy
from marl_isac.agents.replay import Batch

__all__ = ["OPTIONAL", "FrozenLearner", "Learner", "RewardNorm", "ScriptedLearner", "UpdateSchedule",
           "declared_option"]

#: the protocol's optional declarations and their defaults (module docstring); ``begin_episode`` is optional too
OPTIONAL: dict[str, bool] = {"warmup_contexts": False, "drops_shaping": False, "normalizes_rewards": False}


def declared_option(learner: object, name: str) -> bool:
    """The learner's optional declaration ``name`` (a key of :data:`OPTIONAL`), or its default."""
    return bool(getattr(learner, name, OPTIONAL[name]))


@dataclass(frozen=True)
class UpdateSchedule:
    """When a learner explores and how often it learns, counted in environment steps of every run.

    Attributes:
        warmup_steps: env steps with uniform random actions and no updates (0: none).
        batch_size: transitions per run per gradient step.
        updates_per_step: gradient steps after each env step once warm (0: the learner never updates).
        n_step: env steps summed into each stored transition's return before the critic bootstraps
            (:class:`~marl_isac.agents.replay.NStepWindow`; 1: one-step transitions).
        discount: the discount of those sums (the learner's gamma; read only when ``n_step > 1``).
    """

    warmup_steps: int = 0
    batch_size: int = 1
    updates_per_step: int = 0
    n_step: int = 1
    discount: float = 1.0

    def updates_due(self, env_steps: int, stored: int) -> int:
        """Gradient steps due after env step ``env_steps`` with ``stored`` transitions per run in the buffer."""
        if env_steps < self.warmup_steps or stored < self.batch_size:
            return 0
        return self.updates_per_step


@dataclass(frozen=True)
class RewardNorm:
    """The affine map of a group's rewards fixed from its warm-up data, broadcastable to the stored rewards
    ``(R, n)`` (per run, or per agent where each agent has its own memory).

    A stored reward r becomes ``(r - shift) / scale`` on a non-terminal transition and ``(r - shift_done) / scale``
    on the terminal one: ``shift`` / ``shift_done`` are the mean rewards of the stored non-terminal / terminal
    transitions, ``scale`` the standard deviation of the non-terminal ones (1 where it is 0). Every episode of the
    environment has the same number of steps and ends with one terminal step, so the shifts change every return by
    the same constant and the scale multiplies all of them: no optimal policy changes, while the rewards the
    critics fit get mean ~0 and standard deviation ~1 whatever the scenario's units (a UAV that lowers the CRB by
    0.1 % and one that lowers it by 20 % give the learner signals of the same size).
    """

    shift: np.ndarray
    shift_done: np.ndarray
    scale: np.ndarray

    @classmethod
    def from_moments(cls, mean: np.ndarray, mean_done: np.ndarray, std: np.ndarray) -> RewardNorm:
        """From a buffer's :meth:`~marl_isac.agents.replay.ReplayBuffer.reward_moments` (NaN ``mean_done`` where no
        terminal transition is stored yet: the non-terminal mean is used)."""
        mean = np.asarray(mean, dtype=float)
        std = np.asarray(std, dtype=float)
        mean_done = np.where(np.isnan(mean_done), mean, mean_done)
        scale = np.where(std > 1e-12 * np.maximum(1.0, np.abs(mean)), std, 1.0)
        return cls(mean, mean_done, scale)

    def apply(self, rew: np.ndarray, done: bool) -> np.ndarray:
        """``rew`` ``(R, n)`` of one step of every run (all runs end together) mapped as the class says."""
        return (np.asarray(rew, dtype=float) - (self.shift_done if done else self.shift)) / self.scale


@runtime_checkable
class Learner(Protocol):
    """What acts (and possibly learns) for one group of n agents in R runs; see the module docstring."""

    n_runs: int
    obs_dim: int
    act_dim: int
    #: False for a policy that never updates (no buffer, no state in checkpoints)
    learns: bool
    #: True: ``act`` returns actions in the agents' Box; False: in [-1, 1]^act_dim (mapped onto the Box)
    box_actions: bool
    #: True: ``act`` needs ``contexts`` (the agents' kinematics), else it sees observations only
    uses_context: bool
    #: True: the buffer stores the centralised state with every (joint) transition (see the module docstring)
    uses_state: bool

    @property
    def schedule(self) -> UpdateSchedule:
        """Warm-up, batch size and updates per env step."""
        ...

    def act(self, obs: Any, deterministic: bool = False,
            contexts: Sequence[Sequence[AgentContext]] | None = None) -> np.ndarray:
        """``(R, n, obs_dim) -> (R, n, act_dim)`` (or ``(R, obs_dim) -> (R, act_dim)``)."""
        ...

    def random_action(self, n: int | None = None) -> np.ndarray:
        """Warm-up actions ``(R, n, act_dim)`` (with ``warmup_contexts``, also a ``contexts`` keyword)."""
        ...

    def make_buffer(self) -> Any:
        """The replay memory matching this learner (a :class:`~marl_isac.agents.replay.ReplayBuffer`, or with
        ``uses_state`` one whose ``add`` also takes ``state`` and ``next_state``; None when it does not learn)."""
        ...

    def update(self, batch: Any) -> Mapping[str, np.ndarray]:
        """One gradient step of every run on ``buffer.sample(schedule.batch_size)`` (a
        :class:`~marl_isac.agents.replay.Batch`, or the learner's own batch type); per-run ``(R,)`` metrics
        (``critic_loss``, ``actor_loss``, ``alpha_loss``, ``alpha``)."""
        ...

    def state_dict(self) -> dict[str, Any]:
        """Everything needed to continue bit-identically (tensors, numbers, strings, lists)."""
        ...

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """Restore :meth:`state_dict` (ValueError naming the entry on a mismatch)."""
        ...


class _ActsOnly:
    """What a learner that acts but never learns has in common (:class:`ScriptedLearner`, :class:`FrozenLearner`):
    no warm-up, no replay memory, no updates, nothing in checkpoints. ``_kind`` names it in the errors."""

    _kind = "this policy"
    learns = False
    uses_state = False
    drops_shaping = False
    normalizes_rewards = False

    @property
    def schedule(self) -> UpdateSchedule:
        """Never explores, never updates."""
        return UpdateSchedule()

    def random_action(self, n: int | None = None, contexts: Any = None) -> np.ndarray:
        """It does not explore."""
        raise TypeError(f"{self._kind} has no warm-up actions; call act()")

    def begin_episode(self, n_steps: int) -> None:
        """Nothing to prepare."""

    def make_buffer(self) -> None:
        """No replay memory."""
        return None

    def update(self, batch: Batch) -> Mapping[str, np.ndarray]:
        """It does not learn."""
        raise TypeError(f"{self._kind} does not learn")

    def state_dict(self) -> dict[str, Any]:
        """Nothing of its own to keep (scripted policies are rebuilt from their spec; a frozen learner's weights
        are the inner learner's)."""
        return {}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """Nothing to restore."""


class ScriptedLearner(_ActsOnly):
    """The learner that does not learn: one scripted :class:`~marl_isac.agents.policy.Policy` per agent of the
    group, the same in every run; its actions are in the agents' Box and need each agent's context."""

    _kind = "a scripted policy"
    box_actions = True
    uses_context = True

    def __init__(self, policies: Sequence[Policy], n_runs: int, obs_dim: int, act_dim: int) -> None:
        self.policies = list(policies)
        self.n_runs, self.obs_dim, self.act_dim = int(n_runs), int(obs_dim), int(act_dim)

    def act(self, obs: Any, deterministic: bool = True,
            contexts: Sequence[Sequence[AgentContext]] | None = None) -> np.ndarray:
        """Each agent's policy on its observation and context, run by run: ``(R, n, act_dim)`` float32."""
        o = np.asarray(obs)
        if o.ndim != 3 or o.shape[:2] != (self.n_runs, len(self.policies)):
            raise ValueError(f"ScriptedLearner: obs has shape {o.shape}, expected (R={self.n_runs}, "
                             f"n={len(self.policies)}, obs_dim)")
        if contexts is None:
            raise ValueError("ScriptedLearner.act needs every agent's context (contexts[run][agent])")
        out = np.empty((self.n_runs, len(self.policies), self.act_dim), dtype=np.float32)
        for r in range(self.n_runs):
            for i, policy in enumerate(self.policies):
                out[r, i] = policy.act(o[r, i], contexts[r][i], True)
        return out


class FrozenLearner(_ActsOnly):
    """A trained learner's deterministic policy, run by run, that neither explores nor learns: the group flies
    ``tanh(mean)`` of run r's actor in run r (``inner.act(obs, deterministic=True)``) while other groups learn
    beside it (:class:`~marl_isac.train.Trainer`'s ``frozen``). It stores nothing in checkpoints (its weights are
    the inner learner's, which the trainer does not own)."""

    _kind = "a frozen policy"

    def __init__(self, inner: Learner) -> None:
        self.inner = inner
        self.n_runs, self.obs_dim, self.act_dim = int(inner.n_runs), int(inner.obs_dim), int(inner.act_dim)
        self.box_actions = bool(inner.box_actions)
        self.uses_context = bool(inner.uses_context)

    def act(self, obs: Any, deterministic: bool = True,
            contexts: Sequence[Sequence[AgentContext]] | None = None) -> np.ndarray:
        """The inner learner's deterministic actions ``(R, n, act_dim)`` (``deterministic`` is ignored)."""
        return self.inner.act(obs, deterministic=True, contexts=contexts)
