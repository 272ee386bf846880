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
import sys
import tempfile
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from marl_isac.agents.replay import (
    STREAM_EXPLORE,
    STREAM_INIT,
    STREAM_NOISE,
    Batch,
    ReplayBuffer,
    run_seed_sequence,
)
from marl_isac.errors import ConfigError

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

__all__ = [
    "ACTION_KINDS",
    "AgentConfig",
    "BatchedSAC",
    "SACConfig",
    "load_sac_config",
    "squashed_gaussian_log_prob",
]

ACTION_KINDS = ("velocity", "velocity_power")
_LOG_SQRT_2PI = 0.5 * math.log(2.0 * math.pi)
_LOG2 = math.log(2.0)
_CHECKPOINT_FORMAT = 1


@dataclass(frozen=True)
class SACConfig:
    """SAC hyperparameters (defaults: paper Table I where it gives them).

    Attributes:
        hidden: units per hidden layer (Table I: 128).
        layers: hidden layers in actor and each critic (Table I: 3).
        lr_actor: Adam learning rate of the actor.
        lr_critic: Adam learning rate of the critics.
        lr_alpha: Adam learning rate of log-temperature.
        batch_size: minibatch per run per gradient step (Table I: 128).
        gamma: discount factor chi (Table I: 0.99).
        tau: Polyak rate of the target critics (Table I: 0.005).
        buffer_size: replay capacity per run.
        warmup_steps: environment steps per run with uniform random actions and no updates (read by the
            training loop; the learner itself does not count steps).
        updates_per_step: gradient steps per environment step (read by the training loop).
        init_alpha: initial temperature kappa (0.2, as in Haarnoja et al.; with ``autotune`` it is learned).
        autotune: learn the temperature towards the target entropy; else kappa stays ``init_alpha``.
        target_entropy: H0; ``None`` means ``-|A|``.
        log_std_min: lower clamp of the policy's log standard deviation.
        log_std_max: upper clamp of the policy's log standard deviation.
    """

    hidden: int = 128
    layers: int = 3
    lr_actor: float = 3e-4
    lr_critic: float = 3e-4
    lr_alpha: float = 3e-4
    batch_size: int = 128
    gamma: float = 0.99
    tau: float = 0.005
    buffer_size: int = 100_000
    warmup_steps: int = 1000
    updates_per_step: int = 1
    init_alpha: float = 0.2
    autotune: bool = True
    target_entropy: float | None = None
    log_std_min: float = -20.0
    log_std_max: float = 2.0

    def __post_init__(self) -> None:
        """Validate every field (the same checks as :meth:`from_mapping`)."""
        for f in dataclasses.fields(self):
            _check_field(f.name, getattr(self, f.name))
        if self.buffer_size < self.batch_size:
            raise ConfigError(
                f"sac.buffer_size = {self.buffer_size}: must be >= sac.batch_size = {self.batch_size}"
            )
        if not self.log_std_min < self.log_std_max:
            raise ConfigError(
                f"sac.log_std_min = {self.log_std_min}: must be < sac.log_std_max = {self.log_std_max}"
            )

    @classmethod
    def from_mapping(cls, d: Mapping[str, Any]) -> SACConfig:
        """Build a config from a mapping (e.g. a TOML ``[sac]`` table); missing keys take the defaults.

        Raises:
            ConfigError: unknown key, wrong type or value out of range; the message names the field, the
                value and what is allowed.
        """
        if not isinstance(d, Mapping):
            raise ConfigError(f"sac: expected a table of settings, got {type(d).__name__} {d!r}")
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ConfigError(f"sac: unknown key(s) {unknown}; allowed keys are {sorted(known)}")
        for key, value in d.items():
            _check_field(key, value)
        return cls(**dict(d))

    def to_dict(self) -> dict[str, Any]:
        """The config as a plain dict (round-trips through :meth:`from_mapping`)."""
        return dataclasses.asdict(self)


# field -> (kind, lower bound, lower inclusive, upper bound, upper inclusive, description)
_FIELD_RULES: dict[str, tuple[str, float | None, bool, float | None, bool, str]] = {
    "hidden": ("int", 1, True, None, False, "an integer >= 1"),
    "layers": ("int", 1, True, None, False, "an integer >= 1"),
    "lr_actor": ("float", 0.0, False, None, False, "a finite number > 0"),
    "lr_critic": ("float", 0.0, False, None, False, "a finite number > 0"),
    "lr_alpha": ("float", 0.0, False, None, False, "a finite number > 0"),
    "batch_size": ("int", 1, True, None, False, "an integer >= 1"),
    "gamma": ("float", 0.0, False, 1.0, False, "a number in the open interval (0, 1)"),
    "tau": ("float", 0.0, False, 1.0, True, "a number in (0, 1]"),
    "buffer_size": ("int", 1, True, None, False, "an integer >= 1 (and >= batch_size)"),
    "warmup_steps": ("int", 0, True, None, False, "an integer >= 0"),
    "updates_per_step": ("int", 1, True, None, False, "an integer >= 1"),
    "init_alpha": ("float", 0.0, False, None, False, "a finite number > 0"),
    "autotune": ("bool", None, False, None, False, "true or false"),
    "target_entropy": ("float?", None, False, None, False, "a finite number, or absent for -|A|"),
    "log_std_min": ("float", None, False, None, False, "a finite number < log_std_max"),
    "log_std_max": ("float", None, False, None, False, "a finite number > log_std_min"),
}


def _check_field(name: str, value: Any) -> None:
    """Raise :class:`ConfigError` unless ``value`` is a valid value of SACConfig field ``name``."""
    kind, lo, lo_inc, hi, hi_inc, allowed = _FIELD_RULES[name]
    bad = ConfigError(f"sac.{name} = {value!r}: must be {allowed}")
    if kind == "bool":
        if not isinstance(value, bool):
            raise bad
        return
    if kind == "float?" and value is None:
        return
    if isinstance(value, bool):
        raise bad
    if kind == "int":
        if not isinstance(value, (int, np.integer)):
            raise bad
    else:
        if not isinstance(value, (int, float, np.integer, np.floating)) or not math.isfinite(float(value)):
            raise bad
    v = float(value)
    if lo is not None and (v < lo or (v == lo and not lo_inc)):
        raise bad
    if hi is not None and (v > hi or (v == hi and not hi_inc)):
        raise bad


@dataclass(frozen=True)
class AgentConfig:
    """What an agent TOML file (``agents/*.toml``) describes.

    Attributes:
        kind: learner kind; only ``"sac"``.
        action: the action space the environment must expose: ``"velocity"`` (``(v_x, v_y)``, the proposed
            method) or ``"velocity_power"`` (``(v_x, v_y, P_u)``, benchmark 4 with MRT beam direction).
        sac: the SAC hyperparameters.
    """

    kind: str = "sac"
    action: str = "velocity"
    sac: SACConfig = dataclasses.field(default_factory=SACConfig)


def load_sac_config(path: str | os.PathLike[str]) -> AgentConfig:
    """Read an agent TOML file: top-level ``kind = "sac"`` and ``action`` (both optional) and a ``[sac]`` table.

    Raises:
        ConfigError: unreadable TOML, unknown top-level key, bad ``kind``/``action``, or any ``[sac]`` error.
    """
    p = Path(path)
    try:
        with p.open("rb") as fh:
            data = tomllib.load(fh)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{p}: not valid TOML ({exc})") from exc
    allowed = {"kind", "action", "sac"}
    unknown = sorted(set(data) - allowed)
    if unknown:
        raise ConfigError(f"{p}: unknown top-level key(s) {unknown}; allowed keys are {sorted(allowed)}")
    kind = data.get("kind", "sac")
    if kind != "sac":
        raise ConfigError(f"{p}: kind = {kind!r}: must be 'sac'")
    action = data.get("action", "velocity")
    if action not in ACTION_KINDS:
        raise ConfigError(f"{p}: action = {action!r}: must be one of {list(ACTION_KINDS)}")
    try:
        sac = SACConfig.from_mapping(data.get("sac", {}))
    except ConfigError as exc:
        raise ConfigError(f"{p}: {exc}") from exc
    return AgentConfig(kind=kind, action=action, sac=sac)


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
    """R independent SAC learners evaluated as one batched model.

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

        def leaf(t: torch.Tensor) -> torch.Tensor:
            return t.to(self.device).contiguous().requires_grad_(True)

        n_act = len(actor_sizes) - 1
        self.actor_w = [leaf(torch.stack(actor_w[i])) for i in range(n_act)]
        self.actor_b = [leaf(torch.stack(actor_b[i]).unsqueeze(1)) for i in range(n_act)]
        # Critic c of run r is row c * R + r.
        self.critic_w = [leaf(torch.stack(critic_w[0][i] + critic_w[1][i])) for i in range(n_act)]
        self.critic_b = [leaf(torch.stack(critic_b[0][i] + critic_b[1][i]).unsqueeze(1)) for i in range(n_act)]
        self.target_w = [w.detach().clone() for w in self.critic_w]
        self.target_b = [b.detach().clone() for b in self.critic_b]
        self.log_alpha = torch.full((R,), math.log(cfg.init_alpha), device=self.device, requires_grad=cfg.autotune)

        self._critic_params = [*self.critic_w, *self.critic_b]
        self._target_params = [*self.target_w, *self.target_b]
        fused = self.device.type in ("cpu", "cuda")
        self.critic_opt = torch.optim.Adam(self._critic_params, lr=cfg.lr_critic, fused=fused)
        actor_groups: list[dict[str, Any]] = [{"params": [*self.actor_w, *self.actor_b], "lr": cfg.lr_actor}]
        if cfg.autotune:
            actor_groups.append({"params": [self.log_alpha], "lr": cfg.lr_alpha})
        self.actor_opt = torch.optim.Adam(actor_groups, fused=fused)

        self._noise_gens = [
            torch.Generator(device=self.device).manual_seed(_torch_seed(run_seed_sequence(seed, r, STREAM_NOISE)))
            for r in range(R)
        ]
        self._explore_rngs = [np.random.default_rng(run_seed_sequence(seed, r, STREAM_EXPLORE)) for r in range(R)]
        self._eps_buf = torch.empty((R, 2, cfg.batch_size, self.act_dim), device=self.device)
        self.n_updates = 0

    @staticmethod
    def _init_linear(fan_in: int, fan_out: int, g: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
        """``torch.nn.Linear``'s default initialisation, U(-1/sqrt(fan_in), 1/sqrt(fan_in)), as (in, out)."""
        bound = 1.0 / math.sqrt(fan_in)
        w = (torch.rand((fan_in, fan_out), generator=g) * 2.0 - 1.0) * bound
        b = (torch.rand((fan_out,), generator=g) * 2.0 - 1.0) * bound
        return w, b

    # ------------------------------------------------------------------ forward passes

    @staticmethod
    def _mlp(x: torch.Tensor, ws: list[torch.Tensor], bs: list[torch.Tensor]) -> torch.Tensor:
        """Batched MLP: ``x (G, N, in)`` through ReLU layers with weights ``(G, in, out)``."""
        last = len(ws) - 1
        for i, (w, b) in enumerate(zip(ws, bs, strict=True)):
            x = torch.baddbmm(b, x, w)
            if i < last:
                x = x.relu_()
        return x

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
        u = mean + log_std.exp() * eps
        # log N(u; mean, std) - sum log(1 - tanh(u)^2), with (u - mean) / std = eps exactly.
        log_prob = (-0.5 * eps.square() - log_std - 2.0 * (_LOG2 - u - F.softplus(-2.0 * u))).sum(-1)
        return torch.tanh(u), log_prob - _LOG_SQRT_2PI * self.act_dim

    def _q(
        self, obs: torch.Tensor, act: torch.Tensor, ws: list[torch.Tensor], bs: list[torch.Tensor]
    ) -> torch.Tensor:
        """Both critics in one batched pass: ``(2, R, N)``."""
        x = torch.cat((obs, act), dim=-1)
        x = x.unsqueeze(0).expand(2, *x.shape).reshape(2 * self.n_runs, x.shape[1], x.shape[2])
        return self._mlp(x, ws, bs).view(2, self.n_runs, -1)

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

    def act(self, obs: Any, deterministic: bool = False) -> np.ndarray:
        """Actions in ``[-1, 1]``: ``(R, obs_dim) -> (R, act_dim)`` or ``(R, n, obs_dim) -> (R, n, act_dim)``.

        Stochastic actions draw from run r's own generator; ``deterministic=True`` returns ``tanh(mean)`` and
        consumes no randomness.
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

        Returns:
            Per-run ``(R,)`` float arrays: ``critic_loss`` (sum of the two critics' MSEs), ``actor_loss``,
            ``alpha_loss``, ``alpha`` (the temperature used in this step) and ``entropy`` (minus the mean
            log-density of the actor's actions).
        """
        R = self.n_runs
        obs, act, rew, next_obs, done = batch
        B = obs.shape[1]
        if obs.shape[0] != R:
            raise ValueError(f"BatchedSAC.update: batch has {obs.shape[0]} runs, expected {R}")
        eps = self._eps_buf
        if eps.shape[2] != B:
            eps = self._eps_buf = torch.empty((R, 2, B, self.act_dim), device=self.device)
        for r, g in enumerate(self._noise_gens):
            torch.randn(eps.shape[1:], generator=g, out=eps[r], device=self.device)
        eps_next, eps_now = eps[:, 0], eps[:, 1]
        log_alpha = self.log_alpha.detach()
        alpha = log_alpha.exp().unsqueeze(1)  # (R, 1)
        gamma = self.config.gamma

        # Critic target, eq. (18): r + chi (1 - done) (min_i Q_target_i(s', a') - kappa log pi(a'|s')).
        with torch.no_grad():
            next_a, next_logp = self._sample(next_obs, eps_next)
            q_next = self._q(next_obs, next_a, self.target_w, self.target_b)
            v_next = torch.minimum(q_next[0], q_next[1]) - alpha * next_logp
            y = torch.addcmul(rew, (1.0 - done) * gamma, v_next)

        q = self._q(obs, act, self.critic_w, self.critic_b)
        critic_loss = (q - y).square().mean(2).sum(0)  # (R,)
        self.critic_opt.zero_grad(set_to_none=True)
        critic_loss.sum().backward()
        self.critic_opt.step()

        # Actor, eq. (19), against the updated critics (their weights detached: no critic gradients).
        pi, logp = self._sample(obs, eps_now)
        q_pi = self._q(
            obs, pi, [w.detach() for w in self.critic_w], [b.detach() for b in self.critic_b]
        )
        actor_loss = (alpha * logp - torch.minimum(q_pi[0], q_pi[1])).mean(1)  # (R,)
        mean_logp = logp.detach().mean(1)
        total = actor_loss.sum()
        if self.config.autotune:
            alpha_loss = -self.log_alpha.exp() * (mean_logp + self.target_entropy)
            total = total + alpha_loss.sum()
        else:
            alpha_loss = torch.zeros_like(mean_logp)
        self.actor_opt.zero_grad(set_to_none=True)
        total.backward()
        self.actor_opt.step()

        with torch.no_grad():
            torch._foreach_lerp_(self._target_params, [p.detach() for p in self._critic_params], self.config.tau)
        self.n_updates += 1
        info = torch.stack(
            (critic_loss.detach(), actor_loss.detach(), alpha_loss.detach(), alpha[:, 0], -mean_logp)
        ).cpu().numpy()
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

    def state_dict(self) -> dict[str, Any]:
        """Everything needed to continue bit-identically: networks, targets, optimizers, temperature, RNGs."""
        return {
            "format": _CHECKPOINT_FORMAT,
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
            "critic_opt": self.critic_opt.state_dict(),
            "actor_opt": self.actor_opt.state_dict(),
            "noise_gens": [g.get_state() for g in self._noise_gens],
            "explore_rngs": [rng.bit_generator.state for rng in self._explore_rngs],
        }

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """Restore a :meth:`state_dict` of a learner with the same dims, runs and config."""
        if state.get("format") != _CHECKPOINT_FORMAT:
            raise ValueError(f"BatchedSAC: checkpoint format {state.get('format')!r}, expected {_CHECKPOINT_FORMAT}")
        for key in ("obs_dim", "act_dim", "n_runs"):
            if int(state[key]) != getattr(self, key):
                raise ValueError(f"BatchedSAC.load_state_dict: {key} = {state[key]} in the state, "
                                 f"{getattr(self, key)} here")
        if SACConfig.from_mapping(state["config"]) != self.config:
            raise ValueError("BatchedSAC.load_state_dict: the checkpoint was made with a different SACConfig")
        with torch.no_grad():
            for name in ("actor_w", "actor_b", "critic_w", "critic_b", "target_w", "target_b"):
                for dst, src in zip(getattr(self, name), state[name], strict=True):
                    if dst.shape != src.shape:
                        raise ValueError(f"BatchedSAC.load_state_dict: {name} shape {tuple(src.shape)}, "
                                         f"expected {tuple(dst.shape)}")
                    dst.copy_(src)
            self.log_alpha.copy_(state["log_alpha"])
        self.critic_opt.load_state_dict(state["critic_opt"])
        self.actor_opt.load_state_dict(state["actor_opt"])
        for g, st in zip(self._noise_gens, state["noise_gens"], strict=True):
            g.set_state(st)
        for rng, st in zip(self._explore_rngs, state["explore_rngs"], strict=True):
            rng.bit_generator.state = st
        self.seed = int(state["seed"])
        self.n_updates = int(state["n_updates"])

    def save(self, path: str | os.PathLike[str], extra: Mapping[str, Any] | None = None) -> None:
        """Write :meth:`state_dict` (plus ``extra`` under key ``"extra"``, e.g. a replay buffer's state)
        atomically: a temporary file in the same directory, fsync, ``os.replace``, fsync of the directory."""
        state = self.state_dict()
        if extra is not None:
            state["extra"] = dict(extra)
        atomic_torch_save(state, path)

    def load(self, path: str | os.PathLike[str]) -> dict[str, Any]:
        """Restore from a :meth:`save` file; returns its ``extra`` mapping (empty if none)."""
        state = torch.load(Path(path), map_location=self.device, weights_only=False)
        self.load_state_dict(state)
        return dict(state.get("extra", {}))


def atomic_torch_save(obj: Any, path: str | os.PathLike[str]) -> None:
    """``torch.save`` that never leaves a partial file at ``path`` (temp file + fsync + ``os.replace``)."""
    dst = Path(path)
    dst.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{dst.name}.", suffix=".tmp", dir=dst.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            torch.save(obj, fh)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, dst)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    try:
        dir_fd = os.open(dst.parent, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)
