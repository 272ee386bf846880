"""Multi-agent soft actor-critic (MASAC): decentralised actors, twin centralised critics, for R runs at once.

For a group of n agents (the UAVs of ``--agent uav=masac``), in each of R independent runs:

* **actors** pi_i(a_i | o_i) see their own observation only (so they act decentralised, exactly as the env's agents
  do): one actor shared by the n agents (``sharing = "shared"``, the default for identical UAVs; the observation's
  one-hot agent index, on by default for K > 1, lets it tell them apart) or one per agent
  (``sharing = "independent"``);
* **critics**: agent i has twin centralised critics Q_{i,1}, Q_{i,2}(s, a_1, ..., a_n) on the environment's
  centralised state ``s = env.state()`` (2K + T + C + 2 numbers, see
  :meth:`marl_isac.envs.vector.VectorUavIsacEnv.state`) and the group's joint action, each with a Polyak-averaged
  target copy;
* a learned temperature kappa per actor (target entropy -|A| per agent, as in :mod:`marl_isac.agents.sac`).

Losses per run (paper eqs. (17)-(19) with the critic's input replaced by (s, a)): agent i's critics regress
``y_i = r_i + chi (1 - done) (min_j Q^targ_{i,j}(s', a') - kappa_i log pi_i(a'_i | o'_i))`` with every
``a'_k ~ pi_k(. | o'_k)``; agent i's actor loss is ``E[kappa_i log pi_i(a_i | o_i) - min_j Q_{i,j}(s, a)]`` with
every agent's action drawn afresh from its current policy and the gradient taken through a_i only (the
multi-agent policy gradient of agent i; the other agents' actions are held as drawn). A shared actor minimises the
mean of its agents' losses; an independent actor its own. Update order per gradient step as in SAC (Algorithm 2):
critics, actors against the updated critics, temperature, Polyak update.

The implementation reuses :mod:`marl_isac.agents.sac`'s building blocks: the batched ReLU-MLP backward kernel
(:func:`~marl_isac.agents.sac._mlp_backward`), the flat fused Adam, the flat-buffer weight views, the
initialisation and the squashed-Gaussian log-density. Every tensor has a run axis: actors are stacked
``(P R, in, out)`` (P = 1 shared, n independent; actor p of run r at ``p R + r``), critics ``(2 n R, in, out)``
(critic j of agent i of run r at ``(j n + i) R + r``); nothing couples the runs (losses summed over runs,
element-wise Adam, per-run generators seeded from ``(seed, r)``), so run r is the same whatever R is.

The replay memory (:class:`JointReplayBuffer`) stores one *joint* transition per run and env step: every agent's
observation, action and reward, the centralised state before and after, and the done flag. The trainer fills it
because the learner declares ``uses_state = True`` (see :mod:`marl_isac.agents.learner`).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np
import torch

from marl_isac import checkpoint as ckpt
from marl_isac.agents.replay import (
    STREAM_REPLAY,
    batch_size_of,
    read_cursor,
    reward_moments,
    run_seed_sequence,
    sample_rows,
    terminal,
)
from marl_isac.agents.sac import (
    _METRICS,
    ACTION_DIMS,
    ACTION_KINDS,
    SACConfig,
    _initial_mlps,
    _mlp_backward,
    _SACCommon,
    _tensor_like,
    adam_state,
    learner_spec,
    mlp_forward,
    squashed_gaussian_log_prob,
)
from marl_isac.config import Record, declare
from marl_isac.errors import ConfigError, positive_integers, prefix_errors

__all__ = ["SHARING", "JointBatch", "JointReplayBuffer", "MASAC", "MASACSpec"]

#: how the actors of a group relate: one actor for all agents, or one per agent
SHARING = ("shared", "independent")
_STATE_FORMAT = 1  # layout of MASAC.state_dict


@dataclass(frozen=True)
class MASACSpec(Record):
    """What an agent TOML file with ``kind = "masac"`` describes (``agents/masac.toml``): ``action`` (as for SAC;
    the BS's action is its beam parameter whatever this says), ``sharing`` and the ``[sac]`` hyperparameters (the
    same table and meaning as SAC's; the critics are sized by ``hidden`` and ``layers`` too)."""

    kind: str = declare("choice", "masac", choices=("masac",), why="learner kind")
    action: str = declare("choice", "velocity", choices=ACTION_KINDS, why="the UAV action space")
    sharing: str = declare("choice", "shared", choices=SHARING,
                           why="one actor for the group's agents, or one actor per agent")
    sac: SACConfig = field(default_factory=SACConfig)

    @property
    def action_dim(self) -> int:
        """The UAV action length ``action`` needs."""
        return ACTION_DIMS[self.action]

    def to_dict(self) -> dict[str, Any]:
        """As data (the TOML content, every SAC field present); :meth:`from_mapping` inverts it."""
        return {"kind": self.kind, "action": self.action, "sharing": self.sharing, "sac": self.sac.to_dict()}

    @classmethod
    def from_mapping(cls, data: Mapping[str, Any], path: str = "") -> MASACSpec:
        """Read a spec mapping (at ``path`` in messages) with the shared reader (:func:`learner_spec`)."""
        return learner_spec(cls, data, path)


# ----------------------------------------------------------------------------------------------- replay
class JointBatch(NamedTuple):
    """A sampled minibatch of joint transitions, one row per run (float32 tensors).

    Attributes:
        obs: ``(R, B, n, obs_dim)`` every agent's observation.
        act: ``(R, B, n, act_dim)`` every agent's action, in ``[-1, 1]``.
        rew: ``(R, B, n)`` every agent's reward.
        next_obs: ``(R, B, n, obs_dim)``.
        done: ``(R, B)`` 1.0 where the episode terminated (see :class:`~marl_isac.agents.replay.Batch`).
        state: ``(R, B, state_dim)`` the centralised state before the step.
        next_state: ``(R, B, state_dim)`` after it.
    """

    obs: torch.Tensor
    act: torch.Tensor
    rew: torch.Tensor
    next_obs: torch.Tensor
    done: torch.Tensor
    state: torch.Tensor
    next_state: torch.Tensor


class JointReplayBuffer:
    """FIFO memory of joint transitions for R independent runs (run r samples from its own generator, seeded
    from ``(seed, r)`` as :class:`~marl_isac.agents.replay.ReplayBuffer` does).

    Args:
        n_runs: R.
        n_agents: n, the agents of the group.
        obs_dim: one agent's observation length.
        act_dim: one agent's action length.
        state_dim: the centralised state's length.
        capacity: joint transitions kept per run.
        seed: user seed.
        device: where the storage and the sampled batches live (the learner's device; default CPU).
    """

    def __init__(self, n_runs: int, n_agents: int, obs_dim: int, act_dim: int, state_dim: int, capacity: int,
                 seed: int, device: str | torch.device = "cpu") -> None:
        self.n_runs, self.n_agents, self.obs_dim, self.act_dim, self.state_dim, self.capacity = positive_integers(
            "JointReplayBuffer", n_runs=n_runs, n_agents=n_agents, obs_dim=obs_dim, act_dim=act_dim,
            state_dim=state_dim, capacity=capacity)
        self.seed = int(seed)
        n = self.n_agents
        #: field -> the shape of one transition's entry
        self.fields: dict[str, tuple[int, ...]] = {
            "obs": (n, self.obs_dim), "act": (n, self.act_dim), "rew": (n,), "next_obs": (n, self.obs_dim),
            "done": (), "state": (self.state_dim,), "next_state": (self.state_dim,)}
        self.device = torch.device(device)
        self._store = {k: torch.zeros((self.n_runs, self.capacity, *s), device=self.device)
                       for k, s in self.fields.items()}
        self._ptr = 0
        self._size = 0
        self._rngs = [np.random.default_rng(run_seed_sequence(seed, r, STREAM_REPLAY)) for r in range(self.n_runs)]
        self._run_offset = (np.arange(self.n_runs, dtype=np.int64) * self.capacity)[:, None]
        self._out: dict[int, JointBatch] = {}

    def __len__(self) -> int:
        """Joint transitions stored per run."""
        return self._size

    def add(self, obs: Any, act: Any, rew: Any, next_obs: Any, done: Any, *, state: Any, next_state: Any) -> None:
        """Store one joint transition per run.

        Args:
            obs, next_obs: ``(R, n, obs_dim)``; act: ``(R, n, act_dim)``; rew: ``(R, n)``.
            done: ``(R,)``, or ``(R, n)`` with the same flag for every agent.
            state, next_state: ``(R, state_dim)`` (keyword only).

        Raises:
            ValueError: a shape that does not fit (the message names the field).
        """
        R = self.n_runs
        d = np.asarray(done, dtype=np.float32)
        if d.ndim == 2 and d.shape[0] == R:
            if np.any(d != d[:, :1]):
                raise ValueError("JointReplayBuffer.add: done differs between the agents of one run")
            d = d[:, 0]
        given = {"obs": obs, "act": act, "rew": rew, "next_obs": next_obs, "done": d, "state": state,
                 "next_state": next_state}
        arrays = {}
        for name, value in given.items():
            arr = np.asarray(value, dtype=np.float32)
            want = (R, *self.fields[name])
            if arr.shape != want:
                raise ValueError(f"JointReplayBuffer.add: {name} has shape {arr.shape}, expected {want}")
            arrays[name] = torch.from_numpy(arr).to(self.device)
        for name, arr in arrays.items():
            self._store[name][:, self._ptr] = arr
        self._ptr = (self._ptr + 1) % self.capacity
        self._size = min(self._size + 1, self.capacity)

    def sample(self, batch_size: int) -> JointBatch:
        """``batch_size`` joint transitions per run, uniformly with replacement, run r from its own generator.

        The returned tensors are reused by the next call with the same ``batch_size``; copy them if kept.
        """
        flat = sample_rows(self._rngs, self._size, batch_size, self._run_offset, "JointReplayBuffer", self.device)
        out = self._out.get(batch_size)
        if out is None:
            out = self._out[batch_size] = JointBatch(**{
                k: torch.empty((self.n_runs, batch_size, *s), device=self.device) for k, s in self.fields.items()})
        rc = self.n_runs * self.capacity
        for name, shape in self.fields.items():
            width = math.prod(shape)
            torch.index_select(self._store[name].view(rc, width), 0, flat, out=getattr(out, name).view(-1, width))
        return out

    def reward_moments(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """As :meth:`~marl_isac.agents.replay.ReplayBuffer.reward_moments`, per run and agent (each agent's critics
        learn its own reward): ``(R, n)`` each."""
        n = self._size
        return reward_moments(self._store["rew"][:, :n], self._store["done"][:, :n])

    def normalize_rewards(self, norm: Any) -> None:
        """Map every stored reward with ``norm`` (a :class:`~marl_isac.agents.learner.RewardNorm`, ``(R, n)``)."""
        n = self._size
        dev = self.device
        shift, shift_done, scale = (torch.as_tensor(np.broadcast_to(x, (self.n_runs, self.n_agents)),
                                                    dtype=torch.float64, device=dev)[:, None]
                                    for x in (norm.shift, norm.shift_done, norm.scale))
        rew = self._store["rew"][:, :n].to(torch.float64)
        done = terminal(self._store["done"][:, :n])[..., None]
        self._store["rew"][:, :n] = ((rew - torch.where(done, shift_done, shift)) / scale).to(torch.float32)

    def state_dict(self) -> dict[str, Any]:
        """The filled part of every field (tensors), the cursor and each run's generator state."""
        n = self._size
        return {"n_runs": self.n_runs, "n_agents": self.n_agents, "obs_dim": self.obs_dim, "act_dim": self.act_dim,
                "state_dim": self.state_dim, "capacity": self.capacity, "seed": self.seed, "ptr": self._ptr,
                "size": n, **{k: v[:, :n].clone() for k, v in self._store.items()},
                "rng": [rng.bit_generator.state for rng in self._rngs]}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """Restore :meth:`state_dict` (same runs, dims and capacity); everything is checked before anything changes.

        Raises:
            ValueError: another shape or a malformed entry (the message names it).
        """
        where = "buffer"
        n, ptr, seed = read_cursor(state, self, ("n_runs", "n_agents", "obs_dim", "act_dim", "state_dim", "capacity"),
                                   where)
        data = {k: ckpt.get_tensor(state, k, (self.n_runs, n, *s), torch.float32, where)
                for k, s in self.fields.items()}
        rngs = ckpt.get_list(state, "rng", self.n_runs, where)
        for r, st in enumerate(rngs):
            ckpt.set_numpy_state(np.random.default_rng(0), st, f"{where}.rng.{r}")
        for k, src in data.items():
            self._store[k].zero_()
            self._store[k][:, :n] = src
        self._size, self._ptr, self.seed = n, ptr, seed
        for r, (rng, st) in enumerate(zip(self._rngs, rngs, strict=True)):
            ckpt.set_numpy_state(rng, st, f"{where}.rng.{r}")


# ----------------------------------------------------------------------------------------------- learner
class MASAC(_SACCommon):
    """R independent MASAC learners of one group of n agents, batched (a
    :class:`~marl_isac.agents.learner.Learner` with ``uses_state = True``); see the module docstring.

    Args:
        n_agents: n, the agents of the group (each acts on its own observation).
        obs_dim: one agent's observation length.
        act_dim: one agent's action length |A|; actions in ``[-1, 1]^|A|``.
        state_dim: the centralised state's length (``env.state_space.shape[0]``).
        n_runs: R.
        config: hyperparameters (:class:`~marl_isac.agents.sac.SACConfig`).
        sharing: ``"shared"`` or ``"independent"`` actors.
        seed: run r's weights and random streams derive from ``(seed, r)`` only.
        device: torch device.
    """

    learns = True
    box_actions = False
    uses_context = False
    #: the trainer stores ``env.state()`` and the joint action in this learner's buffer
    uses_state = True

    def __init__(self, n_agents: int, obs_dim: int, act_dim: int, state_dim: int, n_runs: int,
                 config: SACConfig | None = None, sharing: str = "shared", seed: int = 0,
                 device: str | torch.device = "cpu") -> None:
        self.n_agents, self.obs_dim, self.act_dim, self.state_dim, self.n_runs = positive_integers(
            "MASAC", n_agents=n_agents, obs_dim=obs_dim, act_dim=act_dim, state_dim=state_dim, n_runs=n_runs)
        if sharing not in SHARING:
            raise ConfigError(f"MASAC.sharing = {sharing!r}: must be one of {list(SHARING)}")
        self.config = cfg = config if config is not None else SACConfig()
        self.seed, self.sharing = int(seed), sharing
        self.device = torch.device(device)
        n, R, A = self.n_agents, self.n_runs, self.act_dim
        #: actor networks per run (P): 1 shared, n independent
        self.n_actors = P = 1 if sharing == "shared" else n
        self.target_entropy = float(-A if cfg.target_entropy is None else cfg.target_entropy)

        actor_sizes = [self.obs_dim] + [cfg.hidden] * cfg.layers + [2 * A]
        critic_sizes = [self.state_dim + n * A] + [cfg.hidden] * cfg.layers + [1]
        # per run, from its own generator: the P actors (actor p of run r at p R + r), then critic j of agent i for
        # j in (0, 1), i in 0..n-1 (at (j n + i) R + r)
        self._flat_networks(*_initial_mlps(seed, R, [(P, actor_sizes), (2 * n, critic_sizes)]))
        # the log-temperature of actor p in run r is log_alpha[p R + r]
        self._temperatures_and_optimisers(P * R, (self._critic_flat, self._critic_grad),
                                          (self._actor_flat, self._actor_grad))
        self._seed_streams(seed)
        self.n_updates = 0

    # ------------------------------------------------------------------ layouts
    def _to_actor(self, x: torch.Tensor) -> torch.Tensor:
        """``(R, H, n, N, D)`` (H halves of N samples per agent) -> the actors' ``(P R, H n N / P, D)`` input:
        shared ``(R, H n N, D)``, independent ``(n R, H N, D)``; in both, the last half of axis 1 is half H - 1."""
        R, H, n, N, D = x.shape
        if self.n_actors == 1:
            return x.reshape(R, H * n * N, D)
        return x.permute(2, 0, 1, 3, 4).reshape(n * R, H * N, D)

    def _from_actor(self, y: torch.Tensor, halves: int) -> torch.Tensor:
        """Inverse of :meth:`_to_actor`: ``(R, H, n, N, D)``."""
        R, n = self.n_runs, self.n_agents
        if self.n_actors == 1:
            return y.view(R, halves, n, -1, y.shape[-1])
        return y.view(n, R, halves, -1, y.shape[-1]).permute(1, 2, 0, 3, 4)

    def _agent_alpha(self) -> torch.Tensor:
        """The temperature of every agent's actor, ``(R, n)``."""
        a = self.log_alpha.exp().view(self.n_actors, self.n_runs).T  # (R, P)
        return a.expand(self.n_runs, self.n_agents) if self.n_actors == 1 else a

    def _heads(self, obs: torch.Tensor, keep: list[torch.Tensor] | None = None
               ) -> tuple[torch.Tensor, torch.Tensor]:
        """Actor mean and raw (unclamped) log-std for ``obs (R, H, n, N, obs_dim)``, each ``(R, H, n, N, A)``."""
        out = self._from_actor(mlp_forward(self._to_actor(obs), self.actor_w, self.actor_b, keep), obs.shape[1])
        return out[..., : self.act_dim], out[..., self.act_dim:]

    def critic_input(self, state: torch.Tensor, joint: torch.Tensor) -> torch.Tensor:
        """``(state (R, N, S), joint action (R, N, n A))`` -> every critic's input ``(2 n R, N, S + n A)``."""
        R, N = state.shape[:2]
        x = torch.empty((2 * self.n_agents, R, N, self.state_dim + joint.shape[-1]), device=state.device)
        x[..., : self.state_dim] = state
        x[..., self.state_dim:] = joint
        return x.view(-1, N, x.shape[-1])

    def q_values(self, state: torch.Tensor, joint: torch.Tensor, target: bool = False,
                 keep: list[torch.Tensor] | None = None) -> torch.Tensor:
        """Every agent's twin centralised critics (or their targets): ``(2, n, R, N)`` for state ``(R, N, S)``
        and joint action ``(R, N, n A)`` (agent i's action at columns ``[i A, (i + 1) A)``)."""
        ws, bs = (self.target_w, self.target_b) if target else (self.critic_w, self.critic_b)
        q = mlp_forward(self.critic_input(state, joint), ws, bs, keep)
        return q.view(2, self.n_agents, self.n_runs, -1)

    # ------------------------------------------------------------------ acting
    def act(self, obs: Any, deterministic: bool = False, contexts: Any = None) -> np.ndarray:
        """Every agent's action from its own observation: ``(R, n, obs_dim) -> (R, n, act_dim)`` in ``[-1, 1]``
        (``tanh(mean)`` when deterministic; else a sample from run r's own generator). ``contexts`` is unused."""
        o = torch.as_tensor(np.asarray(obs, dtype=np.float32), device=self.device)
        R, n = self.n_runs, self.n_agents
        if o.shape != (R, n, self.obs_dim):
            raise ValueError(f"MASAC: obs has shape {tuple(o.shape)}, expected (R={R}, n={n}, "
                             f"obs_dim={self.obs_dim})")
        with torch.no_grad():
            mean, raw = self._heads(o.view(R, 1, n, 1, self.obs_dim))
            if deterministic:
                a = torch.tanh(mean)
            else:
                eps = torch.empty((R, n, self.act_dim), device=self.device)
                self._acting_noise(eps)
                eps = eps.view(mean.shape)
                std = raw.clamp(self.config.log_std_min, self.config.log_std_max).exp()
                a = torch.tanh(torch.addcmul(mean, std, eps))
        return a.reshape(R, n, self.act_dim).cpu().numpy()

    def random_action(self, n: int | None = None, contexts: Any = None) -> np.ndarray:
        """Warm-up actions ``(R, n, act_dim)``, run r from its own numpy generator (see
        :meth:`~marl_isac.agents.sac._SACCommon.random_action`)."""
        return super().random_action(self.n_agents if n is None else n, contexts)

    def make_buffer(self, capacity: int | None = None) -> JointReplayBuffer:
        """The joint replay memory (runs, agents, dims, seed); capacity defaults to ``buffer_size``."""
        cap = self.config.buffer_size if capacity is None else capacity
        return JointReplayBuffer(self.n_runs, self.n_agents, self.obs_dim, self.act_dim, self.state_dim, cap,
                                 self.seed, self.device)

    # ------------------------------------------------------------------ learning
    @torch.no_grad()
    def update(self, batch: JointBatch) -> dict[str, np.ndarray]:
        """One gradient step of every run (gradients written out by hand, see the module docstring).

        Returns:
            Per-run ``(R,)`` arrays: ``critic_loss`` (sum of the twin critics' MSEs, mean over agents),
            ``actor_loss`` (mean over agents), ``alpha_loss`` and ``alpha`` (means over actors) and ``entropy``
            (minus the mean log-density of the actors' actions).
        """
        cfg = self.config
        R, n, A, S, P = self.n_runs, self.n_agents, self.act_dim, self.state_dim, self.n_actors
        tails = {"obs": (n, self.obs_dim), "act": (n, A), "rew": (n,), "next_obs": (n, self.obs_dim), "done": (),
                 "state": (S,), "next_state": (S,)}
        B = batch_size_of(batch, tails, R, "MASAC")
        obs, act, rew, next_obs, done, state, next_state = batch
        alpha = self._agent_alpha()  # (R, n)

        # One actor pass over (o', o): halves 0 (next) and 1 (now), every agent.
        x = torch.stack((next_obs.transpose(1, 2), obs.transpose(1, 2)), 1)  # (R, 2, n, B, O)
        actor_in: list[torch.Tensor] = []
        mean, raw = self._heads(x, actor_in)  # (R, 2, n, B, A)
        eps = torch.empty(mean.shape, device=self.device)  # (R, 2, n, B, A), contiguous: run r draws eps[r]
        self._draw_noise(eps)
        log_std = raw.clamp(cfg.log_std_min, cfg.log_std_max)
        std = log_std.exp()
        u = torch.addcmul(mean, std, eps)
        a = torch.tanh(u)
        logp = squashed_gaussian_log_prob(mean, log_std, u)  # (R, 2, n, B)

        def joint(actions: torch.Tensor) -> torch.Tensor:  # (R, n, B, A) -> (R, B, n A)
            return actions.transpose(1, 2).reshape(R, B, n * A)

        # Critic targets: y_i = r_i + chi (1 - done) (min_j Q^targ_ij(s', a') - kappa_i log pi_i(a'_i | o'_i)).
        q_next = self.q_values(next_state, joint(a[:, 0]), target=True)  # (2, n, R, B)
        v_next = torch.minimum(q_next[0], q_next[1]) - alpha.T[:, :, None] * logp[:, 0].transpose(0, 1)
        y = rew.permute(2, 0, 1) + cfg.gamma * (1.0 - done)[None] * v_next  # (n, R, B)
        critic_in: list[torch.Tensor] = []
        diff = self.q_values(state, act.reshape(R, B, n * A), keep=critic_in) - y
        critic_loss = diff.square().mean(3).sum(0).mean(0)  # (R,)
        dq = diff.mul_(2.0 / B).view(2 * n * R, B, 1)
        _mlp_backward(critic_in, self.critic_w, dq, self._critic_gw, self._critic_gb)
        self.critic_opt.step()

        # Actors against the updated critics: every agent's action afresh, agent i's gradient through a_i only.
        pi, logp_now = a[:, 1], logp[:, 1]  # (R, n, B, A), (R, n, B)
        q_in: list[torch.Tensor] = []
        q_pi = self.q_values(state, joint(pi), keep=q_in)  # (2, n, R, B)
        min_q = torch.minimum(q_pi[0], q_pi[1])
        per_agent = (alpha[:, :, None] * logp_now - min_q.permute(1, 0, 2)).mean(2)  # (R, n)
        weight = P / n  # an actor minimises the mean loss of the agents it acts for
        first = (q_pi[0] < q_pi[1]).to(q_pi.dtype) + 0.5 * (q_pi[0] == q_pi[1]).to(q_pi.dtype)
        dq = torch.stack((first, 1.0 - first)).mul_(-weight / B).view(2 * n * R, B, 1)
        dx = _mlp_backward(q_in, self.critic_w, dq, input_cols=slice(S, None)).view(2, n, R, B, n, A)
        agents = torch.arange(n, device=self.device)
        da = dx[:, agents, :, :, agents].sum(1).transpose(0, 1)  # (R, n, B, A): dQ_i / da_i
        dlogp = (alpha * (weight / B))[:, :, None, None]  # (R, n, 1, 1)
        du = torch.addcmul(da * (1.0 - pi * pi), pi, dlogp, value=2.0)  # d log pi / du = 2 tanh(u)
        dlog_std = torch.addcmul(-dlogp, du, eps[:, 1] * std[:, 1])
        dlog_std.mul_(((raw[:, 1] >= cfg.log_std_min) & (raw[:, 1] <= cfg.log_std_max)).to(dlog_std.dtype))
        d_out = self._to_actor(torch.cat((du, dlog_std), -1).unsqueeze(1))
        half = actor_in[0].shape[1] // 2
        _mlp_backward([t[:, half:] for t in actor_in], self.actor_w, d_out, self._actor_gw, self._actor_gb)
        mean_logp = (logp_now.mean(2) if P > 1 else logp_now.mean((1, 2))[:, None]).T.reshape(-1)  # (P R,)
        alpha_p = self.log_alpha.exp()
        if cfg.autotune:
            alpha_loss = -alpha_p * (mean_logp + self.target_entropy)
            self._alpha_grad.copy_(alpha_loss)  # d alpha_loss / d log_alpha = alpha_loss
        else:
            alpha_loss = torch.zeros_like(mean_logp)
        self.actor_opt.step()
        self._target_flat.lerp_(self._critic_flat, cfg.tau)
        self.n_updates += 1
        info = torch.stack((critic_loss, per_agent.mean(1), alpha_loss.view(P, R).mean(0), alpha_p.view(P, R).mean(0),
                            -logp_now.mean((1, 2)))).cpu().numpy()
        return dict(zip(_METRICS, info, strict=True))

    @property
    def alpha(self) -> np.ndarray:
        """Current temperature per actor and run, ``(P, R)``."""
        return self.log_alpha.detach().exp().view(self.n_actors, self.n_runs).cpu().numpy()

    # ------------------------------------------------------------------ state
    def _dims(self) -> dict[str, Any]:
        return {"n_agents": self.n_agents, "obs_dim": self.obs_dim, "act_dim": self.act_dim,
                "state_dim": self.state_dim, "n_runs": self.n_runs, "sharing": self.sharing}

    def state_dict(self) -> dict[str, Any]:
        """Everything needed to continue bit-identically: networks, targets, optimisers, temperatures, RNGs."""
        return {"format": _STATE_FORMAT, **self._dims(), "seed": self.seed, "config": self.config.to_dict(),
                "n_updates": self.n_updates, "actor": self._actor_flat.clone(), "critic": self._critic_flat.clone(),
                "target": self._target_flat.clone(), "log_alpha": self.log_alpha.clone(),
                "critic_opt": adam_state(self.critic_opt), "actor_opt": adam_state(self.actor_opt),
                **self._stream_state()}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """Restore :meth:`state_dict` of a learner with the same dims, runs, sharing and config; every entry is
        checked before anything changes.

        Raises:
            ValueError: a mismatch or a malformed entry (the message names it).
        """
        where = "learner"
        if ckpt.get(state, "format", int, where) != _STATE_FORMAT:
            raise ValueError(f"{where}.format = {state['format']!r}: expected {_STATE_FORMAT}")
        for key, ours in self._dims().items():
            if ckpt.get(state, key, type(ours), where) != ours:
                raise ValueError(f"{where}.{key} = {state[key]!r} in the state, {ours!r} here")
        with prefix_errors(f"{where}.config: ", ValueError):
            config = SACConfig.from_mapping(ckpt.get(state, "config", Mapping, where))
        if config != self.config:
            raise ValueError(f"{where}.config: the state was made with different hyperparameters")
        seed = ckpt.get(state, "seed", int, where)
        n_updates = ckpt.get(state, "n_updates", int, where)
        copies = [(dst, _tensor_like(state.get(key), dst, f"{where}.{key}")) for key, dst in (
            ("actor", self._actor_flat), ("critic", self._critic_flat), ("target", self._target_flat),
            ("log_alpha", self.log_alpha))]
        self._restore(copies, state, where, seed, n_updates)
