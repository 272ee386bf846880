"""Soft actor-critic (paper Sec. III-B, eqs. (17)-(19), Algorithm 2, Table I) for R independent runs at once.

One :class:`BatchedSAC` holds R complete, independent SAC learners: every parameter tensor has a leading run
axis (weights ``(R, in, out)``, the two critics stacked as ``(2R, in, out)``, index ``c * R + r``), and the
layers are evaluated with ``torch.baddbmm``. Nothing couples the runs:

* the losses are *summed* over runs (each run's term is its own batch mean), so run r's gradient is exactly its
  own loss's gradient;
* Adam is element-wise, so one Adam over the stacked tensors is R independent Adams (no gradient clipping, no
  global norms);
* each run has its own temperature ``log_alpha[r]``, its own torch generator for the policy noise and its own
  numpy generator for exploration actions, all seeded from ``(seed, r)`` (see
  :func:`marl_isac.agents.replay.run_seed_sequence`); the replay buffer (:class:`ReplayBuffer`) likewise.

A single run is R = 1 of the same code.

Speed (see ``benchmarks/sac_update.py``): the networks are plain Linear+ReLU stacks, so the gradients are written
out by hand (:func:`_mlp_backward`: ``dW = x^T dy``, ``db = sum dy``, ``dx = (dy W^T) * [h > 0]``) instead of
taken with autograd; all weights (and their gradients) are views into one flat buffer per network kind, so each
Adam step is one fused kernel per segment and the Polyak update one ``lerp_``; the large activations live in
scratch tensors reused across updates; and the actor is evaluated once per update, on ``s'`` and ``s``
together (it does not change before its own step).

Update order per gradient step (Algorithm 2): critics with (18), then the actor with (19) against the freshly
updated critics, then the temperature, then the Polyak update of the target critics. The temperature loss is
``J(kappa) = E[-kappa (log pi(a|s) + H0)]`` with ``kappa = exp(log_alpha)`` and the target entropy
``H0 = -|A|`` (paper, below eq. (16)); it uses the same actions as the actor loss.

Policy: ``u ~ N(mu(s), sigma(s)^2)``, ``a = tanh(u)`` in ``[-1, 1]^|A|``, ``log sigma`` clamped to
``[log_std_min, log_std_max]``, log-density with the tanh change-of-variables term
``-sum log(1 - tanh(u)^2)`` written in the overflow-free form ``2 (log 2 - u - softplus(-2u))``.
Deterministic evaluation is ``tanh(mu(s))``.
"""

from __future__ import annotations

import dataclasses
import math
import os
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from marl_isac import checkpoint as ckpt
from marl_isac.agents.learner import UpdateSchedule
from marl_isac.agents.replay import (
    STREAM_EXPLORE,
    STREAM_INIT,
    STREAM_NOISE,
    Batch,
    ReplayBuffer,
    run_seed_sequence,
)
from marl_isac.config import Field, Record, Table, declare, declared, read_toml
from marl_isac.errors import ConfigError

__all__ = [
    "ACTION_KINDS",
    "AgentConfig",
    "BatchedSAC",
    "SACConfig",
    "load_sac_config",
    "squashed_gaussian_log_prob",
]

ACTION_KINDS = ("velocity", "velocity_power")
#: the UAV action length each ``action`` kind needs: (v_x, v_y), or (v_x, v_y, P_u)
ACTION_DIMS: dict[str, int] = {"velocity": 2, "velocity_power": 3}
_LOG_SQRT_2PI = 0.5 * math.log(2.0 * math.pi)
_LOG2 = math.log(2.0)
_STATE_FORMAT = 2  # layout of BatchedSAC.state_dict


@dataclass(frozen=True)
class SACConfig(Record):
    """SAC hyperparameters (defaults: paper Table I where it gives them), each declared with its range and meaning
    (:func:`~marl_isac.config.declare`; rendered in docs/limits.md). ``warmup_steps`` and ``updates_per_step`` are
    read by the training loop; the learner itself does not count steps."""

    SECTION = "sac"
    hidden: int = declare("integer", 128, lo=1, why="units per hidden layer (Table I: 128)")
    layers: int = declare("integer", 3, lo=1, why="hidden layers in actor and each critic (Table I: 3)")
    lr_actor: float = declare("number", 3e-4, lo=0.0, lo_open=True, why="Adam learning rate of the actor")
    lr_critic: float = declare("number", 3e-4, lo=0.0, lo_open=True, why="Adam learning rate of the critics")
    lr_alpha: float = declare("number", 3e-4, lo=0.0, lo_open=True, why="Adam learning rate of log-temperature")
    batch_size: int = declare("integer", 128, lo=1, why="minibatch per run per gradient step (Table I: 128)")
    gamma: float = declare("number", 0.99, lo=0.0, lo_open=True, hi=1.0, hi_open=True,
                           why="discount factor chi (Table I: 0.99)")
    tau: float = declare("number", 0.005, lo=0.0, lo_open=True, hi=1.0,
                         why="Polyak rate of the target critics (Table I: 0.005)")
    buffer_size: int = declare("integer", 100_000, lo=1, why="replay capacity per run; at least batch_size")
    warmup_steps: int = declare("integer", 1000, lo=0,
                                why="environment steps per run with uniform random actions and no updates")
    updates_per_step: int = declare("integer", 1, lo=1, why="gradient steps per environment step")
    init_alpha: float = declare("number", 0.2, lo=0.0, lo_open=True,
                                why="initial temperature kappa (as in Haarnoja et al.; learned with autotune)")
    autotune: bool = declare("boolean", True, why="learn the temperature towards the target entropy")
    target_entropy: float | None = declare("number", None, why="H0; absent means minus the action length")
    log_std_min: float = declare("number", -20.0, why="lower clamp of the policy's log standard deviation")
    log_std_max: float = declare("number", 2.0, why="upper clamp of the policy's log standard deviation")

    def __post_init__(self) -> None:
        """Check every field against its declaration, then the cross-field rules."""
        super().__post_init__()
        if self.buffer_size < self.batch_size:
            raise ConfigError(
                f"sac.buffer_size = {self.buffer_size}: must be >= sac.batch_size = {self.batch_size}"
            )
        if not self.log_std_min < self.log_std_max:
            raise ConfigError(
                f"sac.log_std_min = {self.log_std_min}: must be < sac.log_std_max = {self.log_std_max}"
            )

    @classmethod
    def from_mapping(cls, d: Mapping[str, Any], path: str = "sac") -> SACConfig:
        """Build a config from a mapping (e.g. a TOML ``[sac]`` table at ``path``); missing keys take the defaults.

        Raises:
            ConfigError: unknown key, wrong type or value out of range; the message names the field, the
                value and what is allowed.
        """
        return cls(**Table(d, path, declared(cls)).values())

    def to_dict(self) -> dict[str, Any]:
        """The config as a plain dict (round-trips through :meth:`from_mapping`)."""
        return dataclasses.asdict(self)


@dataclass(frozen=True)
class AgentConfig(Record):
    """What a SAC agent file (``agents/*.toml``) describes: ``kind = "sac"``, the ``action`` space the environment
    must expose (``"velocity"``: ``(v_x, v_y)``, the proposed method; ``"velocity_power"``: ``(v_x, v_y, P_u)``,
    benchmark 4 with MRT beam direction) and the ``[sac]`` hyperparameters."""

    kind: str = declare("choice", "sac", choices=("sac",), why="learner kind")
    action: str = declare("choice", "velocity", choices=ACTION_KINDS, why="the UAV action space")
    sac: SACConfig = dataclasses.field(default_factory=SACConfig)

    @property
    def action_dim(self) -> int:
        """The UAV action length ``action`` needs (:data:`ACTION_DIMS`)."""
        return ACTION_DIMS[self.action]

    @classmethod
    def from_mapping(cls, d: Mapping[str, Any], path: str = "") -> AgentConfig:
        """Build the spec from an agent file's content (at ``path`` in messages); every key is optional."""
        top = Table(d, path, {**declared(cls), "sac": Field("table", {}, why="the SAC hyperparameters")})
        return cls(**top.values(), sac=SACConfig.from_mapping(top.get("sac"), top.key_path("sac")))


def load_sac_config(path: str | os.PathLike[str]) -> AgentConfig:
    """Read an agent TOML file: top-level ``kind = "sac"`` and ``action`` (both optional) and a ``[sac]`` table.

    Raises:
        ConfigError: unreadable TOML, unknown top-level key, bad ``kind``/``action``, or any ``[sac]`` error; the
            message starts with the file's path.
    """
    p = Path(path)
    data = read_toml(p)
    try:
        return AgentConfig.from_mapping(data)
    except ConfigError as exc:
        raise ConfigError(f"{p}: {exc}") from None


def squashed_gaussian_log_prob(mean: torch.Tensor, log_std: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    """Log-density of ``a = tanh(u)`` for ``u ~ N(mean, exp(log_std)^2)``, summed over the last axis.

    Reference implementation (the learner uses the same formula with the standard-normal draw directly).
    """
    eps = (u - mean) * torch.exp(-log_std)
    gauss = -0.5 * eps.square() - log_std - _LOG_SQRT_2PI
    return (gauss - 2.0 * (_LOG2 - u - F.softplus(-2.0 * u))).sum(-1)


def _torch_seed(ss: np.random.SeedSequence) -> int:
    """A 63-bit integer seed for ``torch.Generator.manual_seed`` from a seed sequence."""
    return int(ss.generate_state(1, dtype=np.uint64)[0] >> np.uint64(1))


class BatchedSAC:
    """R independent SAC learners evaluated as one batched model (a :class:`~marl_isac.agents.learner.Learner`).

    Args:
        obs_dim: observation length.
        act_dim: action length |A|; actions are in ``[-1, 1]^|A|``.
        n_runs: number of independent runs R.
        config: hyperparameters.
        seed: user seed; run r's initial weights and random streams derive from ``(seed, r)`` only, so run r
            is the same whatever R is.
        device: torch device (the update is written for CPU but runs anywhere torch does).
    """

    def __init__(
        self,
        obs_dim: int,
        act_dim: int,
        n_runs: int,
        config: SACConfig | None = None,
        seed: int = 0,
        device: str | torch.device = "cpu",
    ) -> None:
        for name, value in (("obs_dim", obs_dim), ("act_dim", act_dim), ("n_runs", n_runs)):
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
                raise ConfigError(f"BatchedSAC.{name} = {value!r}: must be an integer >= 1")
        self.config = config if config is not None else SACConfig()
        self.obs_dim = int(obs_dim)
        self.act_dim = int(act_dim)
        self.n_runs = int(n_runs)
        self.seed = int(seed)
        self.device = torch.device(device)
        cfg = self.config
        R = self.n_runs
        self.target_entropy = float(-self.act_dim if cfg.target_entropy is None else cfg.target_entropy)

        actor_sizes = [self.obs_dim] + [cfg.hidden] * cfg.layers + [2 * self.act_dim]
        critic_sizes = [self.obs_dim + self.act_dim] + [cfg.hidden] * cfg.layers + [1]
        actor_w: list[list[torch.Tensor]] = [[] for _ in actor_sizes[1:]]
        actor_b: list[list[torch.Tensor]] = [[] for _ in actor_sizes[1:]]
        critic_w: list[list[list[torch.Tensor]]] = [[[] for _ in critic_sizes[1:]] for _ in range(2)]
        critic_b: list[list[list[torch.Tensor]]] = [[[] for _ in critic_sizes[1:]] for _ in range(2)]
        for r in range(R):
            g = torch.Generator().manual_seed(_torch_seed(run_seed_sequence(seed, r, STREAM_INIT)))
            for layer, (fan_in, fan_out) in enumerate(zip(actor_sizes[:-1], actor_sizes[1:], strict=True)):
                w, b = self._init_linear(fan_in, fan_out, g)
                actor_w[layer].append(w)
                actor_b[layer].append(b)
            for c in range(2):
                for layer, (fan_in, fan_out) in enumerate(zip(critic_sizes[:-1], critic_sizes[1:], strict=True)):
                    w, b = self._init_linear(fan_in, fan_out, g)
                    critic_w[c][layer].append(w)
                    critic_b[c][layer].append(b)

        # All weights live in two flat buffers, actor then critics (each layer's weight (G, in, out), then its
        # bias (G, 1, out)); the attributes below are views into them, and so are the gradients. Adam and the
        # Polyak update are then one kernel each over a contiguous segment.
        n_layers = len(actor_sizes) - 1
        actor_shapes = [((R, i, o), (R, 1, o)) for i, o in zip(actor_sizes[:-1], actor_sizes[1:], strict=True)]
        critic_shapes = [((2 * R, i, o), (2 * R, 1, o)) for i, o in zip(critic_sizes[:-1], critic_sizes[1:],
                                                                        strict=True)]
        n_actor = sum(math.prod(w) + math.prod(b) for w, b in actor_shapes)
        n_critic = sum(math.prod(w) + math.prod(b) for w, b in critic_shapes)
        self._shapes = (actor_shapes, critic_shapes)
        self._flat = torch.empty(n_actor + n_critic, device=self.device)
        self._grad = torch.zeros(n_actor + n_critic, device=self.device)
        self._actor_flat, self._critic_flat = self._flat[:n_actor], self._flat[n_actor:]
        self._actor_grad, self._critic_grad = self._grad[:n_actor], self._grad[n_actor:]
        self._target_flat = torch.empty(n_critic, device=self.device)
        self.actor_w, self.actor_b = _views(self._actor_flat, actor_shapes)
        self.critic_w, self.critic_b = _views(self._critic_flat, critic_shapes)
        self.target_w, self.target_b = _views(self._target_flat, critic_shapes)
        self._actor_gw, self._actor_gb = _views(self._actor_grad, actor_shapes)
        self._critic_gw, self._critic_gb = _views(self._critic_grad, critic_shapes)
        for i in range(n_layers):
            self.actor_w[i].copy_(torch.stack(actor_w[i]))
            self.actor_b[i].copy_(torch.stack(actor_b[i]).unsqueeze(1))
            # Critic c of run r is row c * R + r.
            self.critic_w[i].copy_(torch.stack(critic_w[0][i] + critic_w[1][i]))
            self.critic_b[i].copy_(torch.stack(critic_b[0][i] + critic_b[1][i]).unsqueeze(1))
        self._target_flat.copy_(self._critic_flat)
        self.log_alpha = torch.full((R,), math.log(cfg.init_alpha), device=self.device)
        self._alpha_grad = torch.zeros(R, device=self.device)

        self.critic_opt = _FlatAdam([(self._critic_flat, self._critic_grad, cfg.lr_critic)])
        actor_groups = [(self._actor_flat, self._actor_grad, cfg.lr_actor)]
        if cfg.autotune:
            actor_groups.append((self.log_alpha, self._alpha_grad, cfg.lr_alpha))
        self.actor_opt = _FlatAdam(actor_groups)
        self._noise_gens = [
            torch.Generator(device=self.device).manual_seed(_torch_seed(run_seed_sequence(seed, r, STREAM_NOISE)))
            for r in range(R)
        ]
        self._explore_rngs = [np.random.default_rng(run_seed_sequence(seed, r, STREAM_EXPLORE)) for r in range(R)]
        self._eps_buf = torch.empty((R, 2, cfg.batch_size, self.act_dim), device=self.device)
        self._scratch: dict[str, torch.Tensor] = {}
        self.n_updates = 0

    #: a :class:`~marl_isac.agents.learner.Learner` that learns, acting in [-1, 1]^act_dim
    learns = True
    box_actions = False
    uses_context = False

    @property
    def schedule(self) -> UpdateSchedule:
        """Warm-up, batch size and updates per env step, from the config (read by the training loop)."""
        c = self.config
        return UpdateSchedule(c.warmup_steps, c.batch_size, c.updates_per_step)

    @staticmethod
    def _init_linear(fan_in: int, fan_out: int, g: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
        """``torch.nn.Linear``'s default initialisation, U(-1/sqrt(fan_in), 1/sqrt(fan_in)), as (in, out)."""
        bound = 1.0 / math.sqrt(fan_in)
        w = (torch.rand((fan_in, fan_out), generator=g) * 2.0 - 1.0) * bound
        b = (torch.rand((fan_out,), generator=g) * 2.0 - 1.0) * bound
        return w, b

    # ------------------------------------------------------------------ forward passes

    def _work(self, key: str, shape: tuple[int, ...]) -> torch.Tensor:
        """A scratch tensor kept between updates (the large activations: allocating them afresh every update
        costs thousands of page faults per update once they exceed the allocator's mmap threshold)."""
        t = self._scratch.get(key)
        if t is None or t.shape != shape:
            t = self._scratch[key] = torch.empty(shape, device=self.device)
        return t

    def _mlp(
        self, x: torch.Tensor, ws: list[torch.Tensor], bs: list[torch.Tensor], keep: list[torch.Tensor] | None = None,
        key: str | None = None,
    ) -> torch.Tensor:
        """Batched MLP: ``x (G, N, in)`` through ReLU layers with weights ``(G, in, out)``.

        With ``keep``, every layer's input is appended to it (what :func:`_mlp_backward` needs); with ``key``,
        the layer outputs go into scratch tensors named after it (valid until the next use of that key).
        """
        last = len(ws) - 1
        G, N = x.shape[:2]
        for i, (w, b) in enumerate(zip(ws, bs, strict=True)):
            if keep is not None:
                keep.append(x)
            out = None if key is None else self._work(f"{key}{i}", (G, N, w.shape[2]))
            if i < last:
                x = _add_relu_(torch.bmm(x, w, out=out), b)
            else:
                x = torch.baddbmm(b, x, w, out=out)
        return x

    def _backward_work(self, key: str, like: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        G, N = like.shape[:2]
        shape = (G, N, self.config.hidden)
        return self._work(f"{key}a", shape), self._work(f"{key}b", shape)

    def _actor_head(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Mean and clamped log-std, each ``(R, N, act_dim)``."""
        out = self._mlp(obs, self.actor_w, self.actor_b)
        mean, log_std = out.split(self.act_dim, dim=-1)
        return mean, log_std.clamp(self.config.log_std_min, self.config.log_std_max)

    def _sample(
        self, obs: torch.Tensor, eps: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Reparameterised action ``(R, N, A)`` and its log-density ``(R, N)`` for standard-normal ``eps``."""
        mean, log_std = self._actor_head(obs)
        return self._squash(mean, log_std, eps)[:2]

    def _squash(
        self, mean: torch.Tensor, log_std: torch.Tensor, eps: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``(tanh(u), log pi, std)`` for ``u = mean + std * eps``."""
        std = log_std.exp()
        u = torch.addcmul(mean, std, eps)
        # log N(u; mean, std) - sum log(1 - tanh(u)^2), with (u - mean) / std = eps exactly.
        log_prob = (-0.5 * eps.square() - log_std - 2.0 * (_LOG2 - u - F.softplus(-2.0 * u))).sum(-1)
        return torch.tanh(u), log_prob - _LOG_SQRT_2PI * self.act_dim, std

    def _critic_input(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        """``(obs, act)`` for both critics: ``(2R, N, obs_dim + act_dim)``, critic c of run r at ``c * R + r``."""
        R, N = obs.shape[:2]
        x = torch.empty((2, R, N, self.obs_dim + self.act_dim), device=obs.device, dtype=obs.dtype)
        x[:, :, :, : self.obs_dim] = obs
        x[:, :, :, self.obs_dim :] = act
        return x.view(2 * R, N, -1)

    def _q(
        self, obs: torch.Tensor, act: torch.Tensor, ws: list[torch.Tensor], bs: list[torch.Tensor],
        keep: list[torch.Tensor] | None = None, key: str | None = None,
    ) -> torch.Tensor:
        """Both critics in one batched pass: ``(2, R, N)``."""
        return self._mlp(self._critic_input(obs, act), ws, bs, keep, key).view(2, self.n_runs, -1)

    # ------------------------------------------------------------------ acting

    def _obs_tensor(self, obs: Any) -> tuple[torch.Tensor, bool]:
        o = torch.as_tensor(np.asarray(obs, dtype=np.float32), device=self.device)
        squeeze = o.ndim == 2
        if squeeze:
            o = o.unsqueeze(1)
        if o.ndim != 3 or o.shape[0] != self.n_runs or o.shape[2] != self.obs_dim:
            raise ValueError(
                f"BatchedSAC: obs has shape {tuple(np.shape(obs))}, expected (R, obs_dim) or (R, n, obs_dim) "
                f"with R={self.n_runs}, obs_dim={self.obs_dim}"
            )
        return o, squeeze

    def act(self, obs: Any, deterministic: bool = False, contexts: Any = None) -> np.ndarray:
        """Actions in ``[-1, 1]``: ``(R, obs_dim) -> (R, act_dim)`` or ``(R, n, obs_dim) -> (R, n, act_dim)``.

        Stochastic actions draw from run r's own generator; ``deterministic=True`` returns ``tanh(mean)`` and
        consumes no randomness. ``contexts`` (the agents' kinematics) is not used: the policy sees observations.
        """
        o, squeeze = self._obs_tensor(obs)
        with torch.no_grad():
            if deterministic:
                mean, _ = self._actor_head(o)
                a = torch.tanh(mean)
            else:
                eps = torch.empty((self.n_runs, o.shape[1], self.act_dim), device=self.device)
                for r, g in enumerate(self._noise_gens):
                    torch.randn(eps.shape[1:], generator=g, out=eps[r], device=self.device)
                a, _ = self._sample(o, eps)
        out = a.cpu().numpy()
        return out[:, 0] if squeeze else out

    def random_action(self, n: int | None = None) -> np.ndarray:
        """Uniform actions in ``[-1, 1]`` for warm-up, ``(R, act_dim)`` (or ``(R, n, act_dim)``), run r from
        its own numpy generator."""
        shape = (self.act_dim,) if n is None else (n, self.act_dim)
        return np.stack([rng.uniform(-1.0, 1.0, size=shape) for rng in self._explore_rngs]).astype(np.float32)

    def make_buffer(self, capacity: int | None = None) -> ReplayBuffer:
        """A replay buffer matching this learner (runs, dims, seed); capacity defaults to ``buffer_size``."""
        cap = self.config.buffer_size if capacity is None else capacity
        return ReplayBuffer(self.n_runs, self.obs_dim, self.act_dim, cap, self.seed)

    # ------------------------------------------------------------------ learning

    def update(self, batch: Batch) -> dict[str, np.ndarray]:
        """One gradient step of every run on ``batch`` (tensors ``(R, B, ...)``, see :class:`Batch`).

        The gradients are written out by hand (the networks are plain Linear+ReLU stacks; see
        :func:`_mlp_backward`) rather than taken with autograd: the same quantities up to float rounding, at a
        fraction of the per-operation overhead.

        Returns:
            Per-run ``(R,)`` float arrays: ``critic_loss`` (sum of the two critics' MSEs), ``actor_loss``,
            ``alpha_loss``, ``alpha`` (the temperature used in this step) and ``entropy`` (minus the mean
            log-density of the actor's actions).
        """
        with torch.no_grad():
            return self._update(batch)

    def _update(self, batch: Batch) -> dict[str, np.ndarray]:
        R = self.n_runs
        A = self.act_dim
        cfg = self.config
        obs, act, rew, next_obs, done = batch
        B = obs.shape[1]
        if obs.shape[0] != R:
            raise ValueError(f"BatchedSAC.update: batch has {obs.shape[0]} runs, expected {R}")
        eps = self._eps_buf
        if eps.shape[2] != B:
            eps = self._eps_buf = torch.empty((R, 2, B, A), device=self.device)
        for r, g in enumerate(self._noise_gens):
            torch.randn(eps.shape[1:], generator=g, out=eps[r], device=self.device)
        eps = eps.view(R, 2 * B, A)  # samples [0, B): next states, [B, 2B): current states
        alpha = self.log_alpha.exp().unsqueeze(1)  # (R, 1)

        # One actor pass over (s', s): the actor does not change before its own step, so its actions for the
        # critic target (at s') and for the actor loss (at s) come from the same forward pass.
        actor_in: list[torch.Tensor] = []
        out = self._mlp(torch.cat((next_obs, obs), 1), self.actor_w, self.actor_b, actor_in, "actor")
        mean, raw_log_std = out.split(A, dim=-1)
        log_std = raw_log_std.clamp(cfg.log_std_min, cfg.log_std_max)
        a, logp, std = self._squash(mean, log_std, eps)
        next_a, pi = a[:, :B], a[:, B:]

        # Critic target, eq. (18): r + chi (1 - done) (min_i Q_target_i(s', a') - kappa log pi(a'|s')).
        q_next = self._q(next_obs, next_a, self.target_w, self.target_b, key="target")
        v_next = torch.minimum(q_next[0], q_next[1]) - alpha * logp[:, :B]
        y = torch.addcmul(rew, (1.0 - done) * cfg.gamma, v_next)

        # Critics: d/dq of sum_c mean_b (q_c - y)^2 is 2 (q_c - y) / B.
        critic_in: list[torch.Tensor] = []
        q = self._q(obs, act, self.critic_w, self.critic_b, critic_in, "critic")
        diff = q - y
        critic_loss = diff.square().mean(2).sum(0)  # (R,)
        dq = diff.mul_(2.0 / B).view(2 * R, B, 1)
        _mlp_backward(critic_in, self.critic_w, dq, self._critic_gw, self._critic_gb,
                      work=self._backward_work("dcritic", dq))
        self.critic_opt.step()

        # Actor, eq. (19), against the updated critics (gradients reach the actions, not the critic weights).
        logp_now = logp[:, B:]
        q_in: list[torch.Tensor] = []
        q_pi = self._q(obs, pi, self.critic_w, self.critic_b, q_in, "target")
        actor_loss = (alpha * logp_now - torch.minimum(q_pi[0], q_pi[1])).mean(1)  # (R,)
        mean_logp = logp_now.mean(1)
        if cfg.autotune:
            alpha_loss = -alpha[:, 0] * (mean_logp + self.target_entropy)
            self._alpha_grad.copy_(alpha_loss)  # d alpha_loss / d log_alpha = alpha_loss
        else:
            alpha_loss = torch.zeros_like(mean_logp)
        # d(-min(q1, q2))/dq_c with torch.minimum's convention: a tie splits the gradient evenly.
        first = (q_pi[0] < q_pi[1]).to(q_pi.dtype) + 0.5 * (q_pi[0] == q_pi[1]).to(q_pi.dtype)
        dq = torch.stack((first, 1.0 - first)).mul_(-1.0 / B).view(2 * R, B, 1)
        dx = _mlp_backward(q_in, self.critic_w, dq, input_cols=slice(self.obs_dim, None),
                           work=self._backward_work("dcritic", dq))
        da = dx.unflatten(0, (2, R)).sum(0)  # (R, B, A)
        # a = tanh(u), u = mean + std * eps; log pi has -log_std and -log(1 - tanh(u)^2), whose u-derivative
        # is 2 tanh(u).
        dlogp = (alpha / B).unsqueeze(2)  # (R, 1, 1)
        a_now = pi
        du = torch.addcmul(da * (1.0 - a_now * a_now), a_now, dlogp, value=2.0)
        dlog_std = torch.addcmul(-dlogp, du, eps[:, B:] * std[:, B:])
        raw = raw_log_std[:, B:]
        dlog_std.mul_(((raw >= cfg.log_std_min) & (raw <= cfg.log_std_max)).to(dlog_std.dtype))
        d_out = torch.cat((du, dlog_std), 2)
        _mlp_backward([x[:, B:] for x in actor_in], self.actor_w, d_out, self._actor_gw, self._actor_gb,
                      work=self._backward_work("dactor", d_out))
        self.actor_opt.step()

        self._target_flat.lerp_(self._critic_flat, cfg.tau)
        self.n_updates += 1
        info = torch.stack((critic_loss, actor_loss, alpha_loss, alpha[:, 0], -mean_logp)).cpu().numpy()
        return {
            "critic_loss": info[0],
            "actor_loss": info[1],
            "alpha_loss": info[2],
            "alpha": info[3],
            "entropy": info[4],
        }

    @property
    def alpha(self) -> np.ndarray:
        """Current temperature per run, ``(R,)``."""
        return self.log_alpha.detach().exp().cpu().numpy()

    # ------------------------------------------------------------------ state

    def _adam_state(self, opt: _FlatAdam) -> dict[str, Any]:
        """``opt``'s moments and step counts, one entry per flat tensor it steps."""
        return {"started": opt.started, "exp_avg": [m.clone() for m in opt.exp_avg],
                "exp_avg_sq": [v.clone() for v in opt.exp_avg_sq], "step": [s.clone() for s in opt.steps]}

    @staticmethod
    def _load_adam_state(opt: _FlatAdam, state: Any, where: str) -> None:
        """Restore :meth:`_adam_state` into ``opt`` (everything is checked before anything is copied)."""
        started = ckpt.get(state, "started", bool, where)
        copies = []
        for key, targets in (("exp_avg", opt.exp_avg), ("exp_avg_sq", opt.exp_avg_sq), ("step", opt.steps)):
            srcs = ckpt.get_list(state, key, len(targets), where)
            copies += [(d, _tensor_like(s, d, f"{where}.{key}.{i}"))
                       for i, (d, s) in enumerate(zip(targets, srcs, strict=True))]
        for dst, src in copies:
            dst.copy_(src)
        opt.started = started

    def state_dict(self) -> dict[str, Any]:
        """Everything needed to continue bit-identically: networks, targets, optimizers, temperature, RNGs.

        Tensors (cloned), numbers, strings and lists only (see :mod:`marl_isac.checkpoint`): the numpy
        exploration generators as their ``bit_generator.state`` mappings, the torch noise generators as their
        state tensors, each Adam as per-tensor moments and step counts.
        """
        return {
            "format": _STATE_FORMAT,
            "obs_dim": self.obs_dim,
            "act_dim": self.act_dim,
            "n_runs": self.n_runs,
            "seed": self.seed,
            "config": self.config.to_dict(),
            "n_updates": self.n_updates,
            "actor_w": [t.detach().clone() for t in self.actor_w],
            "actor_b": [t.detach().clone() for t in self.actor_b],
            "critic_w": [t.detach().clone() for t in self.critic_w],
            "critic_b": [t.detach().clone() for t in self.critic_b],
            "target_w": [t.clone() for t in self.target_w],
            "target_b": [t.clone() for t in self.target_b],
            "log_alpha": self.log_alpha.detach().clone(),
            "critic_opt": self._adam_state(self.critic_opt),
            "actor_opt": self._adam_state(self.actor_opt),
            "noise_gens": [g.get_state() for g in self._noise_gens],
            "explore_rngs": [rng.bit_generator.state for rng in self._explore_rngs],
        }

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """Restore a :meth:`state_dict` of a learner with the same dims, runs and config.

        Every entry is checked (type, shape, dtype, length) before anything is changed, so a malformed state
        leaves the learner as it was.

        Raises:
            ValueError: another format, dims, runs or config, or a malformed entry (the message names it).
        """
        where = "learner"
        if ckpt.get(state, "format", int, where) != _STATE_FORMAT:
            raise ValueError(f"{where}.format = {state['format']!r}: expected {_STATE_FORMAT}")
        for key in ("obs_dim", "act_dim", "n_runs"):
            if ckpt.get(state, key, int, where) != getattr(self, key):
                raise ValueError(f"{where}.{key} = {state[key]} in the state, {getattr(self, key)} here")
        try:
            config = SACConfig.from_mapping(ckpt.get(state, "config", Mapping, where))
        except ConfigError as exc:
            raise ValueError(f"{where}.config: {exc}") from None
        if config != self.config:
            raise ValueError(f"{where}.config: the state was made with a different SACConfig")
        seed = ckpt.get(state, "seed", int, where)
        n_updates = ckpt.get(state, "n_updates", int, where)
        copies: list[tuple[torch.Tensor, torch.Tensor]] = []
        for name in ("actor_w", "actor_b", "critic_w", "critic_b", "target_w", "target_b"):
            dsts = getattr(self, name)
            srcs = ckpt.get_list(state, name, len(dsts), where)
            copies += [(d, _tensor_like(s, d, f"{where}.{name}.{i}"))
                       for i, (d, s) in enumerate(zip(dsts, srcs, strict=True))]
        copies.append((self.log_alpha, _tensor_like(state.get("log_alpha"), self.log_alpha, f"{where}.log_alpha")))
        noise = ckpt.get_list(state, "noise_gens", self.n_runs, where)
        explore = ckpt.get_list(state, "explore_rngs", self.n_runs, where)
        # Validate the optimizer and generator states on scratch copies before touching the learner.
        for name, opt in (("critic_opt", self.critic_opt), ("actor_opt", self.actor_opt)):
            self._load_adam_state(_FlatAdam([(p.clone(), g, lr) for p, g, lr in opt.groups]),
                                  ckpt.get(state, name, Mapping, where), f"{where}.{name}")
        for r, st in enumerate(noise):
            ckpt.set_torch_state(torch.Generator(device=self.device), st, f"{where}.noise_gens.{r}")
        for r, st in enumerate(explore):
            ckpt.set_numpy_state(np.random.default_rng(0), st, f"{where}.explore_rngs.{r}")
        with torch.no_grad():
            for dst, src in copies:
                dst.copy_(src)
            self._load_adam_state(self.critic_opt, state["critic_opt"], f"{where}.critic_opt")
            self._load_adam_state(self.actor_opt, state["actor_opt"], f"{where}.actor_opt")
        for r, (g, st) in enumerate(zip(self._noise_gens, noise, strict=True)):
            ckpt.set_torch_state(g, st, f"{where}.noise_gens.{r}")
        for r, (rng, st) in enumerate(zip(self._explore_rngs, explore, strict=True)):
            ckpt.set_numpy_state(rng, st, f"{where}.explore_rngs.{r}")
        self.seed = seed
        self.n_updates = n_updates

    def save(self, path: str | os.PathLike[str], extra: Mapping[str, Any] | None = None) -> None:
        """Write :meth:`state_dict` (plus ``extra``, e.g. a replay buffer's state, which must be storable: see
        :func:`marl_isac.checkpoint.encode`) as a checkpoint of kind ``"batched_sac"``, atomically (temporary
        file in the same directory, fsync, ``os.replace``, fsync of the directory).

        Raises:
            OSError: the file could not be written (a previous file at ``path`` is intact).
        """
        ckpt.write_checkpoint(path, "batched_sac", {"learner": self.state_dict(), "extra": dict(extra or {})})

    def load(self, path: str | os.PathLike[str]) -> dict[str, Any]:
        """Restore from a :meth:`save` file, read without running code from it; returns its ``extra`` mapping.

        Raises:
            CheckpointError: unreadable, tampered or foreign file, or a state that does not fit this learner.
        """
        state = ckpt.read_checkpoint(path, "batched_sac")
        try:
            self.load_state_dict(ckpt.get(state, "learner", Mapping, "checkpoint"))
            extra = ckpt.get(state, "extra", Mapping, "checkpoint")
        except ValueError as exc:
            raise ckpt.CheckpointError(f"{path}: {exc}") from None
        return dict(extra)


def _tensor_like(src: Any, like: torch.Tensor, where: str) -> torch.Tensor:
    """``src`` checked to be a tensor of ``like``'s shape and dtype (raises ValueError naming ``where``)."""
    if not isinstance(src, torch.Tensor) or src.shape != like.shape or src.dtype != like.dtype:
        got = f"shape {tuple(src.shape)}, dtype {src.dtype}" if isinstance(src, torch.Tensor) else type(src).__name__
        raise ValueError(f"{where}: {got}; expected a tensor of shape {tuple(like.shape)}, dtype {like.dtype}")
    return src

def _add_relu_reference(x: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    return x.add_(b).relu_()


try:  # one pass over the activations instead of two (same numbers: the add, then max(., 0))
    _add_relu_ = torch.ops.aten._add_relu_
except (AttributeError, RuntimeError):  # pragma: no cover - torch without the fused kernel
    _add_relu_ = _add_relu_reference


def _views(
    flat: torch.Tensor, shapes: list[tuple[tuple[int, ...], tuple[int, ...]]]
) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
    """Split a flat buffer into per-layer weight and bias views of the given shapes (weight, bias, weight, ...)."""
    ws, bs, at = [], [], 0
    for w_shape, b_shape in shapes:
        for shape, out in ((w_shape, ws), (b_shape, bs)):
            n = math.prod(shape)
            out.append(flat[at : at + n].view(shape))
            at += n
    if at != flat.numel():
        raise ValueError(f"flat buffer of {flat.numel()} elements does not match the layer shapes ({at})")
    return ws, bs


def _mlp_backward(
    inputs: list[torch.Tensor],
    ws: list[torch.Tensor],
    grad_out: torch.Tensor,
    grad_ws: list[torch.Tensor] | None = None,
    grad_bs: list[torch.Tensor] | None = None,
    input_cols: slice | None = None,
    work: tuple[torch.Tensor, torch.Tensor] | None = None,
) -> torch.Tensor:
    """Backward pass of :meth:`BatchedSAC._mlp` (ReLU after every layer but the last).

    Args:
        inputs: each layer's input ``(G, N, in)`` from the forward pass (for layers after the first these are
            the ReLU outputs, whose sign is the ReLU mask).
        ws: the weights ``(G, in, out)`` used in the forward pass.
        grad_out: gradient of the loss with respect to the MLP output ``(G, N, out)``.
        grad_ws: if given, the weight gradients ``x^T dy`` are written into these ``(G, in, out)`` tensors ...
        grad_bs: ... and the bias gradients ``sum_n dy`` into these ``(G, 1, out)`` tensors.
        input_cols: if given, also propagate to these columns of the first layer's input.
        work: two scratch tensors ``(G, N, hidden)`` for the hidden layers' gradients (alternately).

    Returns:
        The gradient with respect to ``input[..., input_cols]`` ``(G, N, ncols)`` if ``input_cols`` is given,
        else the first layer's output gradient.
    """
    dy = grad_out
    for i in range(len(ws) - 1, -1, -1):
        if grad_ws is not None and grad_bs is not None:
            gw = grad_ws[i]
            if gw.shape[2] == 1:  # one output: dy^T x is the same numbers as x^T dy and a far faster gemm shape
                torch.bmm(dy.transpose(1, 2), inputs[i], out=gw.view(gw.shape[0], 1, gw.shape[1]))
            else:
                torch.bmm(inputs[i].transpose(1, 2), dy, out=gw)
            torch.sum(dy, 1, keepdim=True, out=grad_bs[i])
        if i == 0:
            if input_cols is None:
                return dy
            # (W[cols] dy^T)^T: a wide gemm instead of one with a handful of output columns.
            return torch.bmm(ws[0][:, input_cols], dy.transpose(1, 2)).transpose(1, 2)
        dx = torch.bmm(dy, ws[i].transpose(1, 2), out=None if work is None else work[i % 2])
        dy = torch.ops.aten.threshold_backward.grad_input(dx, inputs[i], 0.0, grad_input=dx)
    return dy


class _FlatAdam:
    """Adam (torch's, without weight decay) over a few flat tensors, each with its own learning rate.

    The state is one ``exp_avg`` / ``exp_avg_sq`` per tensor and one step counter per tensor, exactly what
    ``torch.optim.Adam`` keeps per parameter; a step is one fused kernel per tensor, with none of the optimizer
    framework's per-call bookkeeping.
    """

    def __init__(
        self, groups: list[tuple[torch.Tensor, torch.Tensor, float]], betas: tuple[float, float] = (0.9, 0.999),
        eps: float = 1e-8,
    ) -> None:
        self.groups = groups
        self.betas = betas
        self.eps = eps
        self.exp_avg = [torch.zeros_like(p) for p, _, _ in groups]
        self.exp_avg_sq = [torch.zeros_like(p) for p, _, _ in groups]
        self.steps = [torch.zeros((), dtype=torch.float32, device=p.device) for p, _, _ in groups]
        self.started = False
        fused_ok = hasattr(torch, "_fused_adam_") and all(p.device.type in ("cpu", "cuda") for p, _, _ in groups)
        self._fused = fused_ok

    def reset(self) -> None:
        for t in (*self.exp_avg, *self.exp_avg_sq, *self.steps):
            t.zero_()
        self.started = False

    def step(self) -> None:
        self.started = True
        b1, b2 = self.betas
        for (p, g, lr), m, v, s in zip(self.groups, self.exp_avg, self.exp_avg_sq, self.steps, strict=True):
            s.add_(1.0)
            if self._fused:
                torch._fused_adam_([p], [g], [m], [v], [], [s], lr=lr, beta1=b1, beta2=b2, weight_decay=0.0,
                                   eps=self.eps, amsgrad=False, maximize=False)
            else:  # pragma: no cover - torch without the fused kernel
                torch.optim.adam.adam([p], [g], [m], [v], [], [s], foreach=False, amsgrad=False, beta1=b1,
                                      beta2=b2, lr=lr, weight_decay=0.0, eps=self.eps, maximize=False)
