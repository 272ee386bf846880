"""A learner of your own through the Learner protocol, trained by ``marl-isac train`` (docs/extending.md, example 2).

Every agent of the group flies one velocity per run, theta_r in [-1, 1]^act_dim (the trainer maps [-1, 1] onto
the agent's action Box), explored with Gaussian noise of standard deviation ``sigma``. Each update is one step of a
one-step policy gradient (REINFORCE with discount 0) on a replayed minibatch, with a running reward baseline b_r:

    theta_r <- clip(theta_r + step_size * mean_i[(rew_i - b_r) (act_i - theta_r)] / sigma^2, -1, 1)
    b_r     <- b_r + 0.1 (mean_i rew_i - b_r)

A toy (it ignores the observations, and the replayed actions were drawn around older thetas), but a complete one:
seeded per run from ``(seed, r)``, its state is everything needed to continue bit-identically. Train it with

    PYTHONPATH=examples/extending marl-isac train --env paper --episodes 20 --out runs/mine \\
        --agent uav=examples/extending/my_learner.toml --agent bs=bs_fixed
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from marl_isac import checkpoint as ckpt
from marl_isac.agents.learner import UpdateSchedule
from marl_isac.agents.policy import AgentContext
from marl_isac.agents.replay import Batch, ReplayBuffer, run_seed_sequence

_STREAM = 7  # this learner's random stream of run r: run_seed_sequence(seed, r, _STREAM)


class ConstantVelocityLearner:
    """One action mean per run, shared by the group's agents, learned from immediate rewards (module docstring)."""

    learns = True  # it updates, has a replay buffer and a state in checkpoints
    box_actions = False  # act() answers in [-1, 1]^act_dim; the trainer maps that onto the agents' Box
    uses_context = False  # observations only (no AgentContext)
    uses_state = False  # no centralised state in the buffer

    def __init__(self, obs_dim: int, act_dim: int, n_runs: int, seed: int, step_size: float, sigma: float,
                 batch_size: int, capacity: int, warmup_steps: int) -> None:
        if not (step_size > 0 and sigma > 0 and 1 <= batch_size <= capacity and warmup_steps >= 0):
            raise ValueError(f"step_size = {step_size}, sigma = {sigma} must be > 0; batch_size = {batch_size} in "
                             f"[1, capacity = {capacity}]; warmup_steps = {warmup_steps} >= 0")
        self.obs_dim, self.act_dim, self.n_runs, self.seed = obs_dim, act_dim, n_runs, seed
        self.step_size, self.sigma, self.capacity = step_size, sigma, capacity
        self._schedule = UpdateSchedule(warmup_steps=warmup_steps, batch_size=batch_size, updates_per_step=1)
        self.theta = np.zeros((n_runs, act_dim))
        self.baseline = np.zeros(n_runs)
        self._rngs = [np.random.default_rng(run_seed_sequence(seed, r, _STREAM)) for r in range(n_runs)]

    @property
    def schedule(self) -> UpdateSchedule:
        return self._schedule

    def act(self, obs: Any, deterministic: bool = False,
            contexts: Sequence[Sequence[AgentContext]] | None = None) -> np.ndarray:
        """``(R, n, obs_dim) -> (R, n, act_dim)``: theta, plus noise unless deterministic, clipped to [-1, 1]."""
        n = np.shape(obs)[1]
        a = np.repeat(self.theta[:, None, :], n, axis=1)
        if not deterministic:
            a = a + self.sigma * np.stack([rng.standard_normal((n, self.act_dim)) for rng in self._rngs])
        return np.clip(a, -1.0, 1.0).astype(np.float32)

    def random_action(self, n: int | None = None) -> np.ndarray:
        """Warm-up actions: uniform in [-1, 1]^act_dim, ``(R, n, act_dim)``."""
        return np.stack([rng.uniform(-1.0, 1.0, (n or 1, self.act_dim)) for rng in self._rngs]).astype(np.float32)

    def make_buffer(self) -> ReplayBuffer:
        return ReplayBuffer(self.n_runs, self.obs_dim, self.act_dim, self.capacity, self.seed)

    def update(self, batch: Batch) -> Mapping[str, np.ndarray]:
        """One policy-gradient step per run; the trainer's metric columns (SAC's names): ``actor_loss`` the
        surrogate loss, ``critic_loss`` the baseline's squared error, ``alpha`` the exploration std, ``alpha_loss``
        0 (nothing tuned)."""
        act = batch.act.numpy().astype(float)  # (R, B, act_dim)
        rew = batch.rew.numpy().astype(float)  # (R, B)
        adv = rew - self.baseline[:, None]
        score = (act - self.theta[:, None, :]) / self.sigma**2
        self.theta = np.clip(self.theta + self.step_size * np.mean(adv[..., None] * score, axis=1), -1.0, 1.0)
        err = rew.mean(axis=1) - self.baseline
        self.baseline = self.baseline + 0.1 * err
        return {"actor_loss": -np.mean(adv[..., None] * score * act, axis=(1, 2)), "critic_loss": err**2,
                "alpha": np.full(self.n_runs, self.sigma), "alpha_loss": np.zeros(self.n_runs)}

    def state_dict(self) -> dict[str, Any]:
        """theta, the baseline and the generators (plain JSON: floats round-trip exactly)."""
        return {"theta": self.theta.tolist(), "baseline": self.baseline.tolist(),
                "rng": [rng.bit_generator.state for rng in self._rngs]}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """Restore :meth:`state_dict` (ValueError naming the entry on a mismatch)."""
        theta = np.asarray(ckpt.get_list(state, "theta", self.n_runs, "learner"), dtype=float)
        baseline = np.asarray(ckpt.get_list(state, "baseline", self.n_runs, "learner"), dtype=float)
        if theta.shape != self.theta.shape or not np.all(np.isfinite(theta)) or not np.all(np.isfinite(baseline)):
            raise ValueError(f"learner.theta: shape {theta.shape}, expected {self.theta.shape}, finite")
        for r, st in enumerate(ckpt.get_list(state, "rng", self.n_runs, "learner")):
            ckpt.set_numpy_state(self._rngs[r], st, f"learner.rng.{r}")
        self.theta, self.baseline = theta, baseline


def make_learner(*, obs_dim: int, act_dim: int, n_runs: int, n_agents: int, seed: int, state_dim: int,
                 step_size: float = 0.05, sigma: float = 0.3, batch_size: int = 32, capacity: int = 256,
                 warmup_steps: int = 0) -> ConstantVelocityLearner:
    """The factory ``my_learner.toml`` names: the trainer's arguments, then the file's ``[params]``."""
    return ConstantVelocityLearner(obs_dim, act_dim, n_runs, seed, step_size, sigma, batch_size, capacity,
                                   warmup_steps)
