"""The autograd SAC backend: any ``torch.nn.Module`` actor and critics, R runs as one ``torch.func`` ensemble.

:class:`AutogradSAC` is the same learner as :class:`~marl_isac.agents.sac.BatchedSAC` (paper Sec. III-B, eqs.
(17)-(19), Algorithm 2) with the gradients taken by autograd instead of written out by hand, so the networks can be
anything a researcher writes as an ``nn.Module``:

* one module per run (and two critics per run) is built by a *factory* ``(obs_dim, act_dim, config) -> nn.Module``
  under a torch RNG seeded from ``(seed, r)`` (:data:`~marl_isac.agents.replay.STREAM_INIT`), so run r starts
  from the same weights whatever R is; the default MLPs get the kernel backend's initial weights (the same
  draws), so both backends start from the same networks;
* their parameters are stacked (``torch.func.stack_module_state``) into one flat buffer per network kind
  (actor; critics, critic c of run r at index ``c * R + r`` like the kernel; target critics), every parameter a
  view ``(R, ...)`` (critics ``(2, R, ...)``) into it; a forward pass is ``torch.func.functional_call`` of one
  parameter-free copy of the module, vectorised over the runs (and the two critics) with ``torch.func.vmap``;
* the losses are the kernel's own functions (:func:`~marl_isac.agents.sac.tanh_gaussian`,
  :func:`~marl_isac.agents.sac.soft_target`, :func:`~marl_isac.agents.sac.critic_loss`,
  :func:`~marl_isac.agents.sac.actor_loss`, :func:`~marl_isac.agents.sac.temperature_loss`), summed over runs
  (each run's gradient is its own loss's gradient), differentiated with respect to the flat buffers by
  ``torch.autograd.grad``;
* Adam, the update order (critics, then the actor and temperature against the updated critics, then Polyak), the
  noise streams, the warm-up actions and the replay buffer are those of the kernel backend (one element-wise Adam
  over the stacked tensors is R independent Adams).

With the default networks (``actor = critic = "mlp"``: ``layers`` Linear+ReLU layers of ``hidden`` units, a linear
output), which start from the kernel's weights (or get them copied in by :func:`copy_kernel_weights`), an update
gives the kernel's gradients and parameters up to float rounding (``tests/test_sac_autograd.py``).

Network contract:

* actor: ``forward(obs (N, obs_dim)) -> (N, 2 act_dim)``, the mean then the unclamped log standard deviation
  (clamped to ``[log_std_min, log_std_max]`` by the learner);
* critic: ``forward(obs (N, obs_dim), act (N, act_dim)) -> (N,)`` or ``(N, 1)``;
* deterministic forward passes that do not change the module's state (registered buffers are carried as
  constants; no dropout, no batch-norm statistics updates).
"""

from __future__ import annotations

import copy
import inspect
import math
import sys
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np
import torch
from torch import nn
from torch.func import functional_call, stack_module_state, vmap

from marl_isac import checkpoint as ckpt
from marl_isac.agents.factories import import_reference, parse_reference
from marl_isac.agents.replay import STREAM_INIT, Batch, run_seed_sequence
from marl_isac.agents.sac import (
    _METRICS,
    BatchedSAC,
    SACConfig,
    _init_linear,
    _SACBase,
    _tensor_like,
    _torch_seed,
    actor_loss,
    adam_state,
    critic_loss,
    soft_target,
    tanh_gaussian,
    temperature_loss,
)
from marl_isac.errors import ConfigError

__all__ = [
    "AutogradSAC",
    "MLPActor",
    "MLPCritic",
    "NetworkFactory",
    "check_factories",
    "copy_kernel_weights",
    "resolve_factory",
]

#: ``(obs_dim, act_dim, config) -> nn.Module``: builds one actor or one critic (see the module docstring)
NetworkFactory = Callable[[int, int, SACConfig], nn.Module]
_STATE_FORMAT = 1


def _relu_mlp(sizes: list[int]) -> nn.Sequential:
    """Linear layers of the given sizes with a ReLU after every one but the last (the kernel's network)."""
    layers: list[nn.Module] = []
    for i, (n_in, n_out) in enumerate(zip(sizes[:-1], sizes[1:], strict=True)):
        layers.append(nn.Linear(n_in, n_out))
        if i < len(sizes) - 2:
            layers.append(nn.ReLU())
    return nn.Sequential(*layers)


class MLPActor(nn.Module):
    """The default actor: ``config.layers`` ReLU layers of ``config.hidden`` units, output ``(N, 2 act_dim)``."""

    def __init__(self, obs_dim: int, act_dim: int, config: SACConfig) -> None:
        super().__init__()
        self.net = _relu_mlp([obs_dim] + [config.hidden] * config.layers + [2 * act_dim])

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        """``(N, obs_dim) -> (N, 2 act_dim)``: mean, then unclamped log-std."""
        return self.net(obs)


class MLPCritic(nn.Module):
    """The default critic: ``Q(s, a)`` by ``config.layers`` ReLU layers of ``config.hidden`` units on ``(s, a)``."""

    def __init__(self, obs_dim: int, act_dim: int, config: SACConfig) -> None:
        super().__init__()
        self.net = _relu_mlp([obs_dim + act_dim] + [config.hidden] * config.layers + [1])

    def forward(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        """``(N, obs_dim), (N, act_dim) -> (N, 1)``."""
        return self.net(torch.cat((obs, act), -1))


def resolve_factory(name: str, value: str) -> NetworkFactory:
    """The network factory a ``[sac] actor``/``critic`` value names: ``"mlp"`` (:class:`MLPActor` /
    :class:`MLPCritic`) or ``"package.module:function"``.

    Naming a factory runs code, as a Python config would: the module is imported (its top-level code runs) and
    the factory is later called as ``factory(obs_dim, act_dim, config)``. What is accepted is checked here: a
    Python function or class (not a built-in such as ``os:system`` or ``builtins:eval``), reached through public
    attributes (no ``_``-prefixed part), whose signature takes those three positional arguments.

    Raises:
        ConfigError: the module cannot be imported (or raises while importing), has no such attribute, or the
            object is not a Python function/class taking ``(obs_dim, act_dim, config)``; one line naming the field.
    """
    if value == "mlp":
        return MLPActor if name == "actor" else MLPCritic
    where = f"sac.{name} = {value!r}"
    obj = import_reference(f"sac.{name}", value, "(obs_dim, act_dim, config) -> torch.nn.Module")
    attr = value.partition(":")[2]
    if inspect.isclass(obj) and not issubclass(obj, nn.Module):
        raise ConfigError(f"{where}: {attr!r} is a class but not a torch.nn.Module subclass")
    try:
        inspect.signature(obj).bind(1, 1, SACConfig())
    except (TypeError, ValueError):
        raise ConfigError(f"{where}: {attr!r} does not take the factory's arguments (obs_dim, act_dim, config)"
                          ) from None
    return obj


def check_factories(config: SACConfig, import_modules: bool = True) -> None:
    """Resolve the factories ``config.actor`` / ``config.critic`` name (:func:`resolve_factory`: import, kind and
    signature checks, nothing called), so that a bad one fails before any training (a sweep or study checks its
    specs once when it starts, not in every trial).

    ``import_modules=False`` is validation (loading a spec file, a sweep or a study file): it never imports a
    module, so it runs no code the user has only named. The form of every reference is checked; a factory whose
    module is already imported in this process (``builtins``, ``os``, ``torch.nn``, ...) is resolved in full; one
    whose module is not is left to the run's start (``import_modules=True``, or the learner's construction).

    Raises:
        ConfigError: as :func:`resolve_factory`.
    """
    for name in ("actor", "critic"):
        value = getattr(config, name)
        if value == "mlp":
            continue
        module_name, _ = parse_reference(f"sac.{name}", value)
        if import_modules or module_name in sys.modules:
            resolve_factory(name, value)


def _build(make: NetworkFactory, name: str, obs_dim: int, act_dim: int, cfg: SACConfig) -> nn.Module:
    """``make(obs_dim, act_dim, cfg)``, checked to be a ``torch.nn.Module``; an error it raises is one ConfigError
    naming the field ``sac.<name>``."""
    where = f"sac.{name} = {getattr(cfg, name)!r}"
    try:
        net = make(obs_dim, act_dim, cfg)
    except ConfigError:
        raise
    except Exception as exc:
        raise ConfigError(f"{where}: the factory raised {type(exc).__name__}: {' '.join(str(exc).split())}"
                          ) from None
    if not isinstance(net, nn.Module):
        raise ConfigError(f"{where}: the factory returned {type(net).__name__}, not a torch.nn.Module")
    return net


class _Ensemble:
    """G copies of one module as a flat parameter buffer plus stacked buffers, evaluated with ``vmap``.

    ``groups`` is the leading shape of every stacked tensor: ``(R,)`` for the actor, ``(2, R)`` for the critics
    (one ``vmap`` level per axis).
    """

    def __init__(self, modules: list[nn.Module], groups: tuple[int, ...], device: torch.device) -> None:
        params, buffers = stack_module_state(modules)
        self.names = list(params)
        self.shapes = {k: (*groups, *v.shape[1:]) for k, v in params.items()}
        self.flat = torch.empty(sum(math.prod(s) for s in self.shapes.values()), device=device)
        for k, view in self.views(self.flat).items():
            view.copy_(params[k].detach().reshape(view.shape))
        self.buffers = {k: v.detach().to(device).reshape(*groups, *v.shape[1:]).clone() for k, v in buffers.items()}
        self.base = copy.deepcopy(modules[0]).to("meta")
        self.groups = groups

    def views(self, flat: torch.Tensor) -> dict[str, torch.Tensor]:
        """Every parameter as a view ``(*groups, ...)`` into ``flat`` (differentiable when ``flat`` is)."""
        out, at = {}, 0
        for k in self.names:
            shape = self.shapes[k]
            n = math.prod(shape)
            out[k] = flat[at : at + n].view(shape)
            at += n
        return out

    def __call__(self, flat: torch.Tensor, *inputs: torch.Tensor) -> torch.Tensor:
        """The module of every ensemble member on its inputs; ``inputs`` have one leading axis per group axis
        after the first (the critics' inputs ``(R, N, .)`` are shared by both critics)."""
        base = self.base

        def one(p: dict[str, torch.Tensor], b: dict[str, torch.Tensor], *x: torch.Tensor) -> torch.Tensor:
            return functional_call(base, (p, b), x)

        fn = vmap(one)  # over runs
        for _ in self.groups[:-1]:  # over the outer axes (the two critics), inputs shared
            fn = vmap(fn, in_dims=(0, 0, *([None] * len(inputs))))
        return fn(self.views(flat), self.buffers, *inputs)


class AutogradSAC(_SACBase):
    """R independent SAC learners with networks built by factories, gradients by autograd (a
    :class:`~marl_isac.agents.learner.Learner`; see the module docstring).

    Args:
        obs_dim: observation length.
        act_dim: action length |A|; actions are in ``[-1, 1]^|A|``.
        n_runs: number of independent runs R.
        config: hyperparameters (``backend`` is not read: this class is the autograd backend).
        seed: user seed; run r's initial weights and random streams derive from ``(seed, r)`` only.
        device: torch device.
        actor: the actor factory; default: the one ``config.actor`` names (:func:`resolve_factory`).
        critic: the critic factory; default: the one ``config.critic`` names.

    Raises:
        ConfigError: bad dims, a factory that raises or returns no ``nn.Module``, or a network whose forward
            pass raises, does not have the contract's shape or is not finite on zero inputs.
    """

    def __init__(
        self,
        obs_dim: int,
        act_dim: int,
        n_runs: int,
        config: SACConfig | None = None,
        seed: int = 0,
        device: str | torch.device = "cpu",
        actor: NetworkFactory | None = None,
        critic: NetworkFactory | None = None,
    ) -> None:
        super().__init__(obs_dim, act_dim, n_runs, config, seed, device)
        cfg = self.config
        R = self.n_runs
        make_actor = actor if actor is not None else resolve_factory("actor", cfg.actor)
        make_critic = critic if critic is not None else resolve_factory("critic", cfg.critic)
        actors: list[nn.Module] = []
        critics: list[list[nn.Module]] = [[], []]
        for r in range(R):
            with torch.random.fork_rng(devices=[]):
                torch.manual_seed(_torch_seed(run_seed_sequence(seed, r, STREAM_INIT)))
                actors.append(_build(make_actor, "actor", self.obs_dim, self.act_dim, cfg))
                for c in range(2):
                    critics[c].append(_build(make_critic, "critic", self.obs_dim, self.act_dim, cfg))
        self._check_networks(actors[0], critics[0][0], cfg)
        self._actor = _Ensemble(actors, (R,), self.device)
        self._critic = _Ensemble(critics[0] + critics[1], (2, R), self.device)
        if make_actor is MLPActor and make_critic is MLPCritic:
            self._kernel_init()
        self._target_flat = self._critic.flat.clone()
        self._actor_grad = torch.zeros_like(self._actor.flat)
        self._critic_grad = torch.zeros_like(self._critic.flat)
        self._temperatures_and_optimisers(R, (self._critic.flat, self._critic_grad),
                                          (self._actor.flat, self._actor_grad))

    def _kernel_init(self) -> None:
        """Give the default MLPs :class:`BatchedSAC`'s initial weights: the same draws from run r's
        :data:`~marl_isac.agents.replay.STREAM_INIT` generator in the same order (actor layers, then critic 0's,
        then critic 1's), so that both backends start from the same networks."""
        actor, critic = self.parameters("actor"), self.parameters("critic")
        a_layers = list(dict.fromkeys(k.rsplit(".", 1)[0] for k in actor))
        c_layers = list(dict.fromkeys(k.rsplit(".", 1)[0] for k in critic))
        with torch.no_grad():
            for r in range(self.n_runs):
                g = torch.Generator().manual_seed(_torch_seed(run_seed_sequence(self.seed, r, STREAM_INIT)))
                for params, layers, index in [(actor, a_layers, (r,))] + [(critic, c_layers, (c, r)) for c in range(2)]:
                    for k in layers:
                        weight = params[f"{k}.weight"][index]  # (out, in)
                        w, b = _init_linear(weight.shape[1], weight.shape[0], g)
                        weight.copy_(w.T)
                        params[f"{k}.bias"][index].copy_(b)

    def _check_networks(self, actor: nn.Module, critic: nn.Module, cfg: SACConfig) -> None:
        """One forward pass of each on two zero rows; ConfigError unless it runs, follows the contract's shapes
        and gives finite values (a network that is NaN at the start would train to NaN silently)."""
        obs, act = torch.zeros(2, self.obs_dim), torch.zeros(2, self.act_dim)
        outs = {}
        for name, net, inputs in (("actor", actor, (obs,)), ("critic", critic, (obs, act))):
            try:
                with torch.no_grad():
                    outs[name] = net(*inputs)
            except Exception as exc:
                raise ConfigError(f"sac.{name} = {getattr(cfg, name)!r}: its forward pass raised "
                                  f"{type(exc).__name__}: {' '.join(str(exc).split())}") from None
            if not isinstance(outs[name], torch.Tensor):
                raise ConfigError(f"sac.{name} = {getattr(cfg, name)!r}: its forward pass returned "
                                  f"{type(outs[name]).__name__}, not a tensor")
        a_out, q_out = outs["actor"], outs["critic"]
        if tuple(a_out.shape) != (2, 2 * self.act_dim):
            raise ConfigError(f"sac.actor = {cfg.actor!r}: maps (N=2, obs_dim={self.obs_dim}) to "
                              f"{tuple(a_out.shape)}, expected (N, 2 act_dim) = (2, {2 * self.act_dim})")
        if tuple(q_out.shape) not in ((2,), (2, 1)):
            raise ConfigError(f"sac.critic = {cfg.critic!r}: maps (N=2, obs_dim), (N=2, act_dim) to "
                              f"{tuple(q_out.shape)}, expected (N,) or (N, 1)")
        for name, out in outs.items():
            if not out.is_floating_point() or not bool(torch.isfinite(out).all()):
                raise ConfigError(f"sac.{name} = {getattr(cfg, name)!r}: its output on zero inputs is not finite "
                                  f"floating point (dtype {out.dtype}); the network must start finite")

    # ------------------------------------------------------------------ networks

    def parameters(self, kind: str) -> dict[str, torch.Tensor]:
        """The stacked parameters of ``kind`` (``"actor"``: ``(R, ...)``; ``"critic"``, ``"target"``:
        ``(2, R, ...)``), by the module's parameter names, as views into the learner's buffers."""
        if kind == "actor":
            return self._actor.views(self._actor.flat)
        return self._critic.views(self._critic.flat if kind == "critic" else self._target_flat)

    def gradients(self, kind: str) -> dict[str, torch.Tensor]:
        """The last update's gradients of ``kind`` (``"actor"`` or ``"critic"``), shaped like :meth:`parameters`."""
        if kind == "actor":
            return self._actor.views(self._actor_grad)
        return self._critic.views(self._critic_grad)

    def _actor_out(self, flat: torch.Tensor, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Mean and clamped log-std ``(R, N, A)`` of the actors with parameters ``flat``."""
        mean, log_std = self._actor(flat, obs).split(self.act_dim, dim=-1)
        return mean, log_std.clamp(self.config.log_std_min, self.config.log_std_max)

    def _actor_head(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self._actor_out(self._actor.flat, obs)

    def _q(self, flat: torch.Tensor, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        """Both critics with parameters ``flat`` on ``(obs, act)`` ``(R, N, .)``: ``(2, R, N)``."""
        q = self._critic(flat, obs, act)
        return q.reshape(q.shape[:3])

    # ------------------------------------------------------------------ learning

    def update(self, batch: Batch) -> dict[str, np.ndarray]:
        """One gradient step of every run on ``batch`` (tensors ``(R, B, ...)``), in the kernel's order; the
        same per-run ``(R,)`` metrics as :meth:`BatchedSAC.update`."""
        cfg = self.config
        B = self._check_batch(batch)
        obs, act, rew, next_obs, done = batch
        with torch.no_grad():
            eps = self._update_noise(B).clone()
            alpha = self.log_alpha.exp().unsqueeze(1)  # (R, 1)
        # One actor pass over (s', s), as in the kernel: the actor does not change before its own step.
        actor_flat = self._actor.flat.detach().requires_grad_(True)
        mean, log_std = self._actor_out(actor_flat, torch.cat((next_obs, obs), 1))
        a, logp, _ = tanh_gaussian(mean, log_std, eps)
        with torch.no_grad():  # eq. (18)'s target from the target critics
            y = soft_target(rew, done, cfg.gamma, self._q(self._target_flat, next_obs, a[:, :B]), alpha,
                            logp[:, :B])
        critic_flat = self._critic.flat.detach().requires_grad_(True)
        c_loss = critic_loss(self._q(critic_flat, obs, act), y)
        (g_critic,) = torch.autograd.grad(c_loss.sum(), critic_flat)
        with torch.no_grad():
            self._critic_grad.copy_(g_critic)
            self.critic_opt.step()
        # Actor, eq. (19), against the updated critics (their weights are constants here).
        pi, logp_now = a[:, B:], logp[:, B:]
        a_loss = actor_loss(alpha, logp_now, self._q(self._critic.flat, obs, pi))
        mean_logp = logp_now.detach().mean(1)
        if cfg.autotune:
            log_alpha = self.log_alpha.detach().requires_grad_(True)
            t_loss = temperature_loss(log_alpha.exp(), mean_logp, self.target_entropy)
            g_actor, g_alpha = torch.autograd.grad(a_loss.sum() + t_loss.sum(), (actor_flat, log_alpha))
        else:
            (g_actor,) = torch.autograd.grad(a_loss.sum(), actor_flat)
            t_loss = g_alpha = torch.zeros_like(mean_logp)
        with torch.no_grad():
            self._actor_grad.copy_(g_actor)
            self._alpha_grad.copy_(g_alpha)
            self.actor_opt.step()
            self._target_flat.lerp_(self._critic.flat, cfg.tau)
        self.n_updates += 1
        info = torch.stack((c_loss, a_loss, t_loss, alpha[:, 0], -mean_logp)).detach().cpu().numpy()
        return dict(zip(_METRICS, info, strict=True))

    # ------------------------------------------------------------------ state

    def _tensors(self) -> dict[str, torch.Tensor]:
        """The learner's tensors by checkpoint key (the live ones: load copies into them)."""
        out = {"actor": self._actor.flat, "critic": self._critic.flat, "target": self._target_flat,
               "log_alpha": self.log_alpha}
        out.update({f"actor_buffer.{k}": v for k, v in self._actor.buffers.items()})
        out.update({f"critic_buffer.{k}": v for k, v in self._critic.buffers.items()})
        return out

    def state_dict(self) -> dict[str, Any]:
        """Everything needed to continue bit-identically: the flat actor, critic and target buffers (with the
        parameter names they hold), the modules' buffers, temperature, both Adams and the random streams."""
        return {
            "format": _STATE_FORMAT,
            "backend": "autograd",
            "obs_dim": self.obs_dim,
            "act_dim": self.act_dim,
            "n_runs": self.n_runs,
            "seed": self.seed,
            "config": self.config.to_dict(),
            "n_updates": self.n_updates,
            "actor_params": list(self._actor.names),
            "critic_params": list(self._critic.names),
            "tensors": {k: v.detach().clone() for k, v in self._tensors().items()},
            "critic_opt": adam_state(self.critic_opt),
            "actor_opt": adam_state(self.actor_opt),
            **self._stream_state(),
        }

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """Restore a :meth:`state_dict` of a learner with the same dims, runs, config and networks; everything
        is checked before anything changes.

        Raises:
            ValueError: another format, backend, dims, runs, config or network, or a malformed entry.
        """
        where = "learner"
        self._check_header(state, where, _STATE_FORMAT)
        if state.get("backend") != "autograd":
            raise ValueError(f"{where}.backend = {state.get('backend')!r}: expected 'autograd'")
        for key, names in (("actor_params", self._actor.names), ("critic_params", self._critic.names)):
            if list(state.get(key) or []) != names:
                raise ValueError(f"{where}.{key}: the state's network has parameters {state.get(key)!r}, this "
                                 f"one {names!r}")
        seed = ckpt.get(state, "seed", int, where)
        n_updates = ckpt.get(state, "n_updates", int, where)
        tensors = state.get("tensors")
        if not isinstance(tensors, Mapping) or set(tensors) != set(self._tensors()):
            raise ValueError(f"{where}.tensors: expected the entries {sorted(self._tensors())}")
        copies = [(dst, _tensor_like(tensors[k], dst, f"{where}.tensors.{k}")) for k, dst in self._tensors().items()]
        self._restore(copies, state, where, seed, n_updates)


def copy_kernel_weights(dst: AutogradSAC, src: BatchedSAC) -> None:
    """Give ``dst`` (default MLP networks) ``src``'s actor, critics, target critics and temperature.

    The kernel stores layer i as ``W (G, in, out)``, ``b (G, 1, out)``; ``nn.Linear`` as ``weight (out, in)``,
    ``bias (out,)``: the weights are transposed. Raises ValueError for other networks or dims.
    """
    if (dst.obs_dim, dst.act_dim, dst.n_runs) != (src.obs_dim, src.act_dim, src.n_runs):
        raise ValueError("copy_kernel_weights: the learners differ in obs_dim, act_dim or n_runs")
    with torch.no_grad():
        for kind, ws, bs in (("actor", src.actor_w, src.actor_b), ("critic", src.critic_w, src.critic_b),
                             ("target", src.target_w, src.target_b)):
            params = dst.parameters(kind)
            linear = list(dict.fromkeys(k.rsplit(".", 1)[0] for k in params))  # module order
            if len(linear) != len(ws) or any(f"{k}.weight" not in params for k in linear):
                raise ValueError(f"copy_kernel_weights: {kind} is not the kernel's {len(ws)}-layer MLP")
            for k, w, b in zip(linear, ws, bs, strict=True):
                # (G, in, out) -> (G, out, in); G = R, or 2R = (2, R) for the critics (index c * R + r).
                params[f"{k}.weight"].copy_(w.transpose(1, 2).reshape(params[f"{k}.weight"].shape))
                params[f"{k}.bias"].copy_(b[:, 0].reshape(params[f"{k}.bias"].shape))
        dst.log_alpha.copy_(src.log_alpha)
