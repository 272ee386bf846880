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

Backends and sharing (``[sac] backend`` / ``sharing``, see :func:`marl_isac.agents.sac_backends.make_sac`):
:class:`BatchedSAC` is the ``"kernel"`` backend; :class:`marl_isac.agents.sac_autograd.AutogradSAC` the
``"autograd"`` one (any ``torch.nn.Module``,
gradients by autograd over a ``torch.func`` ensemble). Both evaluate the same loss functions of this module
(:func:`tanh_gaussian`, :func:`soft_target`, :func:`critic_loss`, :func:`actor_loss`, :func:`temperature_loss`) and
share acting, seeding, noise and checkpoint plumbing (``_SACBase``). With ``sharing = "independent"``,
:class:`PerAgentSAC` runs one batched learner of R * n members, agent i of run r being member ``r * n + i``.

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
import itertools
import math
import os
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
import torch
import torch.nn.functional as F

from marl_isac import checkpoint as ckpt
from marl_isac.agents.learner import UpdateSchedule
from marl_isac.agents.policy import AgentContext
from marl_isac.agents.replay import (
    STREAM_EXPLORE,
    STREAM_INIT,
    STREAM_NOISE,
    Batch,
    ReplayBuffer,
    batch_size_of,
    run_seed_sequence,
)
from marl_isac.config import Field, Record, Table, declare, declared, read_toml
from marl_isac.errors import ConfigError, positive_integers, prefix_errors

__all__ = [
    "ACTION_KINDS",
    "AgentConfig",
    "AgentReplayBuffer",
    "BatchedSAC",
    "PerAgentSAC",
    "SACConfig",
    "actor_loss",
    "critic_loss",
    "learner_spec",
    "load_sac_config",
    "resolve_device",
    "soft_target",
    "squashed_gaussian_log_prob",
    "tanh_gaussian",
    "temperature_loss",
]

ACTION_KINDS = ("velocity", "velocity_power")
#: the exploration noise of training episodes (``[sac] exploration``, :func:`colored_noise`)
EXPLORATION_KINDS = ("pink", "white")
#: the spectral exponent of "pink" exploration noise: power spectral density ~ 1 / f^PINK_EXPONENT
PINK_EXPONENT = 1.0
#: the warm-up actions (``[sac] warmup_actions``, :meth:`_SACCommon.random_action`)
WARMUP_KINDS = ("excursions", "uniform")
#: the exploration noise's weight around an excursion's course (share of V_max)
EXCURSION_NOISE = 0.5
#: draws of an excursion's waypoint before it falls back to q_F (the straight line)
EXCURSION_TRIES = 64
#: where a learner's tensors live (``[sac] device``, ``train --device``; :func:`resolve_device`)
DEVICES = ("cpu", "cuda", "auto")
#: how a SAC learner takes the environment's reward terms that telescope (``[sac] shaping``)
SHAPING_KINDS = ("drop", "env")
#: how a SAC learner's rewards are scaled (``[sac] reward_norm``, :class:`~marl_isac.agents.learner.RewardNorm`)
REWARD_NORMS = ("warmup", "none")
#: the UAV action length each ``action`` kind needs: (v_x, v_y), or (v_x, v_y, P_u)
ACTION_DIMS: dict[str, int] = {"velocity": 2, "velocity_power": 3}
#: a network factory named by import path, ``package.module:function`` (``[sac] actor`` / ``critic``)
_FACTORY_PATH = r"[A-Za-z_]\w*(\.[A-Za-z_]\w*)*:[A-Za-z_]\w*(\.[A-Za-z_]\w*)*"
_LOG_SQRT_2PI = 0.5 * math.log(2.0 * math.pi)
_LOG2 = math.log(2.0)
_STATE_FORMAT = 2  # layout of BatchedSAC.state_dict
#: BatchedSAC's per-layer tensor lists in its state, in this order
_NETWORK_KEYS = ("actor_w", "actor_b", "critic_w", "critic_b", "target_w", "target_b")
#: the per-run metrics every SAC learner's ``update`` returns, in the order of its stacked ``(5, R)`` array
_METRICS = ("critic_loss", "actor_loss", "alpha_loss", "alpha", "entropy")


@dataclass(frozen=True)
class SACConfig(Record):
    """SAC hyperparameters (defaults: paper Table I where it gives them), each declared with its range and meaning
    (:func:`~marl_isac.config.declare`; rendered in docs/limits.md). ``warmup_steps`` and ``updates_per_step`` are
    read by the training loop; the learner itself does not count steps.

    ``backend``: ``"kernel"`` (:class:`BatchedSAC`) or ``"autograd"`` (any ``torch.nn.Module``, a ``torch.func``
    ensemble over the runs, :class:`marl_isac.agents.sac_autograd.AutogradSAC`); the same SAC either way.
    ``sharing``: ``"shared"`` (the n agents of a group share one actor and one pair of critics per run and all
    their transitions) or ``"independent"`` (agent i of run r has its own networks, temperature and replay memory:
    an ensemble of R * n members, see :class:`PerAgentSAC`). ``actor``: ``"mlp"`` (``layers`` ReLU layers of
    ``hidden`` units) or ``"package.module:function"``, a factory ``(obs_dim, act_dim, config) -> torch.nn.Module``
    mapping ``(N, obs_dim)`` to ``(N, 2 act_dim)`` (mean, then the unclamped log-std). ``critic``: ``"mlp"`` or a
    factory whose ``forward(obs (N, obs_dim), act (N, act_dim))`` returns ``(N,)`` or ``(N, 1)``. A factory needs
    ``backend = "autograd"``.
    """

    SECTION = "sac"
    hidden: int = declare("integer", 128, lo=1, hi=4096, why="units per hidden layer (Table I: 128)",
                          cost="resource bound: each run holds ~7 hidden^2 float32 weights per layer (actor, two "
                               "critics, two targets); 4096 is ~0.5 GB per layer and run, 1e9 asked for 16 GB at once")
    layers: int = declare("integer", 3, lo=1, hi=64, why="hidden layers in actor and each critic (Table I: 3)",
                          cost="resource bound: 1e5 layers allocated until memory ran out")
    lr_actor: float = declare("number", 3e-4, lo=0.0, lo_open=True, hi=1.0,
                              why="Adam learning rate of the actor (above 1 every step overshoots: NaN actions)")
    lr_critic: float = declare("number", 3e-4, lo=0.0, lo_open=True, hi=1.0,
                               why="Adam learning rate of the critics (above 1 every step overshoots)")
    lr_alpha: float = declare("number", 3e-4, lo=0.0, lo_open=True, hi=1.0,
                              why="Adam learning rate of log-temperature (above 1 every step overshoots)")
    batch_size: int = declare("integer", 128, lo=1, hi=65_536, why="minibatch per run per gradient step (Table I: 128)",
                              cost="resource bound: the update's activations grow as batch_size x hidden per layer")
    gamma: float = declare("number", 0.99, lo=0.0, lo_open=True, hi=1.0, hi_open=True,
                           why="discount factor chi (Table I: 0.99)")
    tau: float = declare("number", 0.005, lo=0.0, lo_open=True, hi=1.0,
                         why="Polyak rate of the target critics (Table I: 0.005)")
    buffer_size: int = declare("integer", 100_000, lo=1, hi=10_000_000, why="replay capacity per run; at least "
                               "batch_size", cost="resource bound: the memory is preallocated, (2 obs_dim + act_dim "
                               "+ 2) float32 a transition per run; 1e12 asked for 16 TB")
    warmup_steps: int = declare("integer", 1000, lo=0, hi=10_000_000,
                                why="environment steps per run with uniform random actions and no updates")
    updates_per_step: int = declare("integer", 1, lo=1, hi=1000, why="gradient steps per environment step",
                                    cost="resource bound: each is a full SAC update of every run")
    n_step: int = declare("integer", 1, lo=1, hi=1000,
                          why="rewards summed (discounted by gamma) in each stored return before the critic "
                              "bootstraps, the bootstrap then discounted by gamma^n_step (1: the one-step target of "
                              "eq. (18)); the entropy bonus enters at the bootstrap only")
    init_alpha: float = declare("number", 0.2, lo=0.0, lo_open=True, hi=1e3,
                                why="initial temperature kappa (as in Haarnoja et al.; learned with autotune); "
                                    "1e300 overflowed float32: NaN actions")
    autotune: bool = declare("boolean", True, why="learn the temperature towards the target entropy")
    target_entropy: float | None = declare("number", None, lo=-1e3, hi=1e3,
                                           why="H0; absent means minus the action length (1e308: NaN actions)")
    log_std_min: float = declare("number", -20.0, lo=-50.0, hi=10.0,
                                 why="lower clamp of the policy's log standard deviation (float32 std e^-50 .. e^10)")
    log_std_max: float = declare("number", 2.0, lo=-50.0, hi=10.0,
                                 why="upper clamp of the policy's log standard deviation (float32 std e^-50 .. e^10)")
    backend: str = declare("choice", "kernel", choices=("kernel", "autograd"),
                           why="gradients by the hand-written kernel (ReLU MLPs) or by autograd (any module)")
    sharing: str = declare("choice", "shared", choices=("shared", "independent"),
                           why="a group's agents share one learner, or each has its own (R * n members)")
    actor: str = declare("choice", "mlp", choices=("mlp",), pattern=_FACTORY_PATH,
                         pattern_text="a factory 'package.module:function'",
                         why="the actor network; a factory (obs_dim, act_dim, config) -> nn.Module needs autograd")
    critic: str = declare("choice", "mlp", choices=("mlp",), pattern=_FACTORY_PATH,
                          pattern_text="a factory 'package.module:function'",
                          why="the critic network; a factory (obs_dim, act_dim, config) -> nn.Module needs autograd")
    exploration: str = declare("choice", "white", choices=EXPLORATION_KINDS,
                               why="the training episodes' exploration noise: 'pink' (correlated over the episode, "
                                   "1/f spectrum) or 'white' (independent per step, Haarnoja et al.); warm-up "
                                   "actions stay uniform on [-1, 1] per step with either")
    time_input: bool = declare("boolean", False,
                               why="append the time left (N_u - n) / N_u to a UAV's observation where the scenario's "
                                   "observation lacks it: the task has a fixed horizon, so values and best actions "
                                   "depend on it")
    warmup_actions: str = declare("choice", "uniform", choices=WARMUP_KINDS,
                                  why="warm-up: 'excursions' (each UAV toward a random point it can visit and still "
                                      "reach q_F, with the exploration noise around that course) or 'uniform' "
                                      "(uniform on [-1, 1] at every step)")
    device: str = declare("choice", "cpu", choices=DEVICES,
                          why="where the networks, optimisers and replay memory live: 'cuda' (the GPU; an error "
                              "without one), 'auto' (cuda if torch.cuda.is_available(), else cpu); train --device "
                              "replaces it")
    shaping: str = declare("choice", "env", choices=SHAPING_KINDS,
                           why="'drop': learn without the env's telescoping reward terms R_d + R_s (path-independent "
                               "undiscounted, a bias toward q_F with gamma < 1); 'env': the rewards as the env gives")
    reward_norm: str = declare("choice", "none", choices=REWARD_NORMS,
                               why="'warmup': rewards centred and scaled by their mean and spread in the warm-up "
                                   "data (policy-invariant: fixed-length episodes); 'none': as stored")

    def __post_init__(self) -> None:
        """Check every field against its declaration, then the cross-field rules."""
        super().__post_init__()
        for name in ("actor", "critic"):
            value = getattr(self, name)
            if value != "mlp" and self.backend != "autograd":
                raise ConfigError(f"sac.{name} = {value!r}: a custom network needs sac.backend = 'autograd' "
                                  f"(the kernel backend differentiates ReLU MLPs only); got {self.backend!r}")
        if self.buffer_size < self.batch_size:
            raise ConfigError(
                f"sac.buffer_size = {self.buffer_size}: must be >= sac.batch_size = {self.batch_size}"
            )
        if not self.log_std_min < self.log_std_max:
            raise ConfigError(
                f"sac.log_std_min = {self.log_std_min}: must be < sac.log_std_max = {self.log_std_max}"
            )
        if self.n_step > 1 and np.float32(1.0 - self.gamma ** (self.n_step - 1)) >= 1.0:
            raise ConfigError(
                f"sac.n_step = {self.n_step}: with sac.gamma = {self.gamma:g} the bootstrap weight gamma^(n_step - 1) "
                f"= {self.gamma ** (self.n_step - 1):.3g} is lost in float32 (1 - it rounds to 1): use fewer steps"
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
        return learner_spec(cls, d, path)


_S = TypeVar("_S")
#: a stack of layers: every layer's weights ``(G, in, out)`` and biases ``(G, 1, out)``
_Layers = tuple[list[torch.Tensor], list[torch.Tensor]]


def colored_noise(rng: np.random.Generator, shape: tuple[int, ...], n_steps: int,
                  exponent: float = PINK_EXPONENT) -> np.ndarray:
    """Gaussian noise sequences ``(*shape, n_steps)`` whose power spectral density falls as ``1 / f^exponent``
    (0: white, 1: pink), each step of unit variance; the lowest frequency is the sequence's own, 1 / n_steps (the
    constant bin gets its amplitude).

    Drawn in the frequency domain: the real and imaginary part of bin k of ``numpy.fft.rfft``'s layout are
    independent ``N(0, a_k^2)`` with ``a_k = f_k^(-exponent / 2)`` (the constant bin and, for even n_steps, the
    Nyquist bin real), then inverse-transformed; ``irfft`` makes every step a sum of those parts with weights
    ``1 / N`` (the real bins) and ``2 / N`` (cos, sin of the others), so every step has the variance
    ``(a_0^2 + 4 sum_k a_k^2 + a_Nyq^2) / N^2``, which the result is divided by.
    """
    n = int(n_steps)
    freqs = np.fft.rfftfreq(n)
    freqs[0] = freqs[1] if n > 1 else 1.0
    amp = freqs ** (-exponent / 2.0)
    spec = rng.standard_normal((*shape, len(freqs))) * amp + 1j * rng.standard_normal((*shape, len(freqs))) * amp
    spec[..., 0] = spec[..., 0].real
    real_bins = [0]
    if n % 2 == 0 and n > 1:
        spec[..., -1] = spec[..., -1].real
        real_bins.append(len(freqs) - 1)
    var = (sum(amp[k] ** 2 for k in real_bins) + 4.0 * float(np.sum(np.delete(amp, real_bins) ** 2))) / n**2
    return np.fft.irfft(spec, n=n, axis=-1) / math.sqrt(var)


def resolve_device(device: str, source: str = "sac.device") -> torch.device:
    """The torch device a :data:`DEVICES` name means here: ``"auto"`` is ``cuda`` when
    ``torch.cuda.is_available()``, else ``cpu``; ``source`` names the setting in the error.

    Raises:
        ConfigError: a name not in :data:`DEVICES`, or ``"cuda"`` on a machine where torch sees no GPU.
    """
    if device not in DEVICES:
        raise ConfigError(f"{source} = {device!r}: must be one of {', '.join(DEVICES)}")
    available = torch.cuda.is_available()
    if device == "cuda" and not available:
        raise ConfigError(f"{source} = 'cuda': torch {torch.__version__} sees no GPU on this machine "
                          f"(torch.cuda.is_available() is False); use 'cpu', or 'auto' to take a GPU only where there "
                          f"is one")
    return torch.device("cuda" if device == "cuda" or (device == "auto" and available) else "cpu")


def learner_spec(cls: type[_S], data: Mapping[str, Any], path: str = "") -> _S:
    """A learning kind's spec (``cls``: its declared top-level keys and a ``sac`` field) read from an agent file's
    content with the shared reader; ``path`` prefixes the dotted names in messages."""
    top = Table(data, path, {**declared(cls), "sac": Field("table", {}, why="the SAC hyperparameters")})
    return cls(**top.values(), sac=SACConfig.from_mapping(top.get("sac"), top.key_path("sac")))


def load_sac_config(path: str | os.PathLike[str]) -> AgentConfig:
    """Read an agent TOML file: top-level ``kind = "sac"`` and ``action`` (both optional) and a ``[sac]`` table.

    Raises:
        ConfigError: unreadable TOML, unknown top-level key, bad ``kind``/``action``, or any ``[sac]`` error; the
            message starts with the file's path.
    """
    p = Path(path)
    data = read_toml(p)
    with prefix_errors(f"{p}: "):
        return AgentConfig.from_mapping(data)


def squashed_gaussian_log_prob(mean: torch.Tensor, log_std: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    """Log-density of ``a = tanh(u)`` for ``u ~ N(mean, exp(log_std)^2)``, summed over the last axis.

    Reference implementation (the learner uses the same formula with the standard-normal draw directly).
    """
    eps = (u - mean) * torch.exp(-log_std)
    gauss = -0.5 * eps.square() - log_std - _LOG_SQRT_2PI
    return (gauss - 2.0 * (_LOG2 - u - F.softplus(-2.0 * u))).sum(-1)


def tanh_gaussian(
    mean: torch.Tensor, log_std: torch.Tensor, eps: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The reparameterised tanh-Gaussian policy: ``(a, log pi(a|s), std)`` for a standard-normal draw ``eps``.

    ``u = mean + std * eps``, ``a = tanh(u)``; ``log pi = log N(u; mean, std^2) - sum log(1 - tanh(u)^2)`` summed
    over the last (action) axis, with ``(u - mean) / std = eps`` exactly and the Jacobian term in the
    overflow-free form ``2 (log 2 - u - softplus(-2u))``. Shapes: ``mean``, ``log_std``, ``eps`` ``(..., A)``;
    ``a``, ``std`` ``(..., A)``, ``log pi`` ``(...)``. Both backends use this function (the kernel
    differentiates it by hand, the autograd backend through torch).
    """
    std = log_std.exp()
    u = torch.addcmul(mean, std, eps)
    log_prob = (-0.5 * eps.square() - log_std - 2.0 * (_LOG2 - u - F.softplus(-2.0 * u))).sum(-1)
    return torch.tanh(u), log_prob - _LOG_SQRT_2PI * eps.shape[-1], std


def soft_target(
    rew: torch.Tensor, done: torch.Tensor, gamma: float, q_next: torch.Tensor, alpha: torch.Tensor,
    logp_next: torch.Tensor,
) -> torch.Tensor:
    """The critic target of eq. (18): ``y = r + chi (1 - done) (min_i Q'_i(s', a') - kappa log pi(a'|s'))``.

    Shapes: ``rew``, ``done``, ``logp_next`` ``(R, B)``; ``q_next`` ``(2, R, B)`` (both target critics at
    ``(s', a')``, ``a' ~ pi(.|s')``); ``alpha`` ``(R, 1)``; returns ``(R, B)``.
    """
    v_next = torch.minimum(q_next[0], q_next[1]) - alpha * logp_next
    return torch.addcmul(rew, (1.0 - done) * gamma, v_next)


def critic_loss(q: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """The critics' loss, eq. (18): the sum over both critics of the batch-mean squared TD error, per run.

    ``q`` ``(2, R, B)``, ``y`` ``(R, B)`` (held fixed) -> ``(R,)``.
    """
    return (q - y).square().mean(2).sum(0)


def actor_loss(alpha: torch.Tensor, logp: torch.Tensor, q_pi: torch.Tensor) -> torch.Tensor:
    """The actor's loss, eq. (19): ``E[kappa log pi(a|s) - min_i Q_i(s, a)]``, ``a ~ pi(.|s)``, per run.

    ``alpha`` ``(R, 1)`` (held fixed), ``logp`` ``(R, B)``, ``q_pi`` ``(2, R, B)`` -> ``(R,)``.
    """
    return (alpha * logp - torch.minimum(q_pi[0], q_pi[1])).mean(1)


def temperature_loss(alpha: torch.Tensor, mean_logp: torch.Tensor, target_entropy: float) -> torch.Tensor:
    """``J(kappa) = -kappa (E[log pi(a|s)] + H0)`` per run (below eq. (16)); its derivative with respect to
    ``log kappa`` is the loss itself. ``alpha``, ``mean_logp`` (held fixed) ``(R,)`` -> ``(R,)``."""
    return -alpha * (mean_logp + target_entropy)


def _torch_seed(ss: np.random.SeedSequence) -> int:
    """A 63-bit integer seed for ``torch.Generator.manual_seed`` from a seed sequence."""
    return int(ss.generate_state(1, dtype=np.uint64)[0] >> np.uint64(1))


class _SACCommon:
    """What the SAC backends (``_SACBase``) and :class:`~marl_isac.agents.masac.MASAC` share: the flat network
    buffers of the hand-written learners, the temperatures and the two Adams, run r's policy-noise torch generator
    and exploration numpy generator (both seeded from ``(seed, r)``), the warm-up actions, the update schedule, and
    the checked restore of a state (networks, both Adam states, the streams). The subclass sets the attributes below."""

    config: SACConfig
    #: the training episode announced by :meth:`begin_episode`: [its env steps, steps taken] (None: none announced)
    _episode: list[int] | None = None
    #: the episode's pink sequences (R, n, act_dim, steps), drawn at its first action (None until then)
    _episode_noise: np.ndarray | None = None
    #: the episode's excursion points per (run, agent), drawn at first use (None: none yet)
    _excursions: dict[tuple[int, int], np.ndarray] | None = None
    n_runs: int
    act_dim: int
    device: torch.device
    seed: int
    n_updates: int
    critic_opt: _FlatAdam
    actor_opt: _FlatAdam

    @property
    def warmup_contexts(self) -> bool:
        """``[sac] warmup_actions = "excursions"``: the warm-up steers by the agents' contexts (see
        :class:`~marl_isac.agents.learner.Learner`)."""
        return self.config.warmup_actions == "excursions"

    @property
    def drops_shaping(self) -> bool:
        """``[sac] shaping = "drop"`` (see :class:`~marl_isac.agents.learner.Learner`)."""
        return self.config.shaping == "drop"

    @property
    def normalizes_rewards(self) -> bool:
        """``[sac] reward_norm = "warmup"`` (see :class:`~marl_isac.agents.learner.RewardNorm`)."""
        return self.config.reward_norm == "warmup"

    def _flat_networks(self, actor: _Layers, critic: _Layers) -> None:
        """Keep the initial actor and critics (:func:`_initial_mlps`) in one flat buffer per network kind,
        ``_actor_flat``, ``_critic_flat`` and ``_target_flat`` (the target critics, a copy), with zero gradients
        ``_actor_grad``, ``_critic_grad``; ``actor_w``, ``actor_b``, ``critic_w``, ``critic_b``, ``target_w``,
        ``target_b`` and the gradients ``_actor_gw``, ``_actor_gb``, ``_critic_gw``, ``_critic_gb`` are per-layer
        views into them (:func:`_views`), so each Adam step is one fused kernel per buffer and the Polyak update
        one ``lerp_``."""
        self._actor_flat = _flatten(*actor).to(self.device)
        self._critic_flat = _flatten(*critic).to(self.device)
        self._target_flat = self._critic_flat.clone()
        self._actor_grad = torch.zeros_like(self._actor_flat)
        self._critic_grad = torch.zeros_like(self._critic_flat)
        self.actor_w, self.actor_b = _views(self._actor_flat, *actor)
        self.critic_w, self.critic_b = _views(self._critic_flat, *critic)
        self.target_w, self.target_b = _views(self._target_flat, *critic)
        self._actor_gw, self._actor_gb = _views(self._actor_grad, *actor)
        self._critic_gw, self._critic_gb = _views(self._critic_grad, *critic)

    def _seed_streams(self, seed: int) -> None:
        """Run r's noise and exploration generators, seeded from ``(seed, r)``."""
        self._noise_gens = [
            torch.Generator(device=self.device).manual_seed(_torch_seed(run_seed_sequence(seed, r, STREAM_NOISE)))
            for r in range(self.n_runs)
        ]
        self._explore_rngs = [np.random.default_rng(run_seed_sequence(seed, r, STREAM_EXPLORE))
                              for r in range(self.n_runs)]

    def _temperatures_and_optimisers(self, n: int, critic: tuple[torch.Tensor, torch.Tensor],
                                     actor: tuple[torch.Tensor, torch.Tensor]) -> None:
        """``n`` log-temperatures at ``log(init_alpha)`` (``log_alpha``, gradient ``_alpha_grad``), the critics'
        Adam over ``critic = (parameters, gradient)`` and the actor's over ``actor`` and, with ``autotune``, the
        log-temperatures (``critic_opt``, ``actor_opt``)."""
        cfg = self.config
        self.log_alpha = torch.full((n,), math.log(cfg.init_alpha), device=self.device)
        self._alpha_grad = torch.zeros(n, device=self.device)
        self.critic_opt = _FlatAdam([(*critic, cfg.lr_critic)])
        alpha = [(self.log_alpha, self._alpha_grad, cfg.lr_alpha)] if cfg.autotune else []
        self.actor_opt = _FlatAdam([(*actor, cfg.lr_actor), *alpha])

    def begin_episode(self, n_steps: int) -> None:
        """A training episode of ``n_steps`` env steps starts (the trainer calls this): with ``exploration =
        "pink"`` its warm-up and exploration actions follow one :func:`colored_noise` sequence of that length per
        run, agent and action component, drawn from run r's exploration generator at the episode's first action."""
        self._episode = [int(n_steps), 0]
        self._episode_noise = None
        self._excursions = {}

    def _exploration_noise(self, n: int) -> np.ndarray | None:
        """This step's ``(R, n, act_dim)`` standard-normal (per step) draws of the episode's pink sequences, or None
        (white noise: ``exploration = "white"``, no episode announced, or past its last step)."""
        episode = self._episode
        if self.config.exploration != "pink" or episode is None or episode[1] >= episode[0]:
            return None
        if self._episode_noise is None:
            self._episode_noise = np.stack([colored_noise(rng, (n, self.act_dim), episode[0])
                                            for rng in self._explore_rngs])  # (R, n, A, N)
        elif self._episode_noise.shape[1] != n:
            raise ValueError(f"{type(self).__name__}: {n} agents acting, the episode's noise was drawn for "
                             f"{self._episode_noise.shape[1]}")
        z = self._episode_noise[..., episode[1]]
        episode[1] += 1
        return z

    def random_action(self, n: int | None = None,
                      contexts: Sequence[Sequence[AgentContext]] | None = None) -> np.ndarray:
        """Warm-up actions in ``[-1, 1]``, ``(R, act_dim)`` (or ``(R, n, act_dim)``), run r from its own numpy
        generator.

        Uniform on ``[-1, 1]`` at every step: independent per step (``exploration = "white"``), or ``erf(z /
        sqrt 2)`` of the episode's colored sequences z (uniform at every step, correlated over the episode). With
        ``warmup_actions = "excursions"`` and the agents' ``contexts`` (``[run][agent]``), a UAV's velocity
        components are instead its course toward the episode's excursion point (:meth:`_excursion_point`, at full
        speed, then hovering there; the safety filter brings it to q_F in time) plus :data:`EXCURSION_NOISE` times
        those uniform draws, clipped to ``[-1, 1]``: the warm-up then visits the whole region a trajectory can
        reach instead of the neighbourhood of the straight line.
        """
        m = 1 if n is None else n
        z = self._exploration_noise(m)
        if z is not None:
            a = torch.erf(torch.from_numpy(z / math.sqrt(2.0))).numpy()
        else:
            a = np.stack([rng.uniform(-1.0, 1.0, size=(m, self.act_dim)) for rng in self._explore_rngs])
        if self.config.warmup_actions == "excursions" and contexts is not None and self.act_dim >= 2:
            for r, row in enumerate(contexts):
                for i, ctx in enumerate(row[:m]):
                    course = self._excursion_course(r, i, ctx)
                    if course is not None:
                        a[r, i, :2] = np.clip(course + EXCURSION_NOISE * a[r, i, :2], -1.0, 1.0)
        a = a.astype(np.float32)
        return a[:, 0] if n is None else a

    def _excursion_course(self, run: int, agent: int, ctx: AgentContext) -> np.ndarray | None:
        """The velocity / V_max (2,) toward the episode's excursion point of UAV ``agent`` of run ``run`` (None for
        the BS, or without the flight area)."""
        if ctx.index < 0 or ctx.area is None:
            return None
        if self._excursions is None:
            self._excursions = {}
        points = self._excursions
        key = (run, agent)
        if key not in points:
            points[key] = self._excursion_point(self._explore_rngs[run], ctx)
        step = (points[key] - np.asarray(ctx.position, dtype=float)) / (ctx.v_max * ctx.dt)
        if ctx.speed_norm == "axis":
            return np.clip(step, -1.0, 1.0)
        return step / max(1.0, float(np.hypot(*step)))

    @staticmethod
    def _excursion_point(rng: np.random.Generator, ctx: AgentContext) -> np.ndarray:
        """A point uniform over the part of the flight area from which the UAV, where ``ctx`` has it now, can
        visit and still reach q_F in ``ctx.steps_left`` moves at V_max (its norm, ``ctx.speed_norm``), by
        rejection (at most :data:`EXCURSION_TRIES` draws; then q_F itself)."""
        assert ctx.area is not None
        (x0, x1), (y0, y1) = ctx.area
        here, goal = np.asarray(ctx.position, dtype=float), np.asarray(ctx.goal, dtype=float)
        reach = ctx.steps_left * ctx.v_max * ctx.dt * (1.0 - 1e-9)
        dist = (lambda d: float(np.max(np.abs(d)))) if ctx.speed_norm == "axis" else (lambda d: float(np.hypot(*d)))
        for _ in range(EXCURSION_TRIES):
            w = np.array([rng.uniform(x0, x1), rng.uniform(y0, y1)])
            if dist(w - here) + dist(goal - w) <= reach:
                return w
        return goal

    def _acting_noise(self, eps: torch.Tensor) -> None:
        """Fill ``eps`` ``(R, n, act_dim)`` with this step's exploration draws: the episode's pink sequences, or
        white noise from run r's torch generator (:meth:`_exploration_noise`)."""
        z = self._exploration_noise(eps.shape[1])
        if z is None:
            self._draw_noise(eps)
        else:
            eps.copy_(torch.from_numpy(z).to(eps.dtype))

    def _draw_noise(self, eps: torch.Tensor) -> None:
        """Fill ``eps[r]`` (any shape after the run axis) with standard-normal draws from run r's generator."""
        for r, g in enumerate(self._noise_gens):
            torch.randn(eps.shape[1:], generator=g, out=eps[r], device=self.device)

    @property
    def schedule(self) -> UpdateSchedule:
        """Warm-up, batch size and updates per env step, from the config (read by the training loop)."""
        c = self.config
        return UpdateSchedule(c.warmup_steps, c.batch_size, c.updates_per_step, c.n_step, c.gamma)

    def _stream_state(self) -> dict[str, Any]:
        """The random streams as checkpoint data (the torch noise generators' state tensors, the numpy
        exploration generators' ``bit_generator.state`` mappings)."""
        return {"noise_gens": [g.get_state() for g in self._noise_gens],
                "explore_rngs": [rng.bit_generator.state for rng in self._explore_rngs]}

    def _set_streams(self, state: Mapping[str, Any], where: str, noise_gens: Sequence[torch.Generator],
                     explore_rngs: Sequence[np.random.Generator]) -> None:
        """Set R noise and R exploration generators to :meth:`_stream_state`'s entries of ``state`` (ValueError
        naming a malformed entry)."""
        noise = ckpt.get_list(state, "noise_gens", self.n_runs, where)
        explore = ckpt.get_list(state, "explore_rngs", self.n_runs, where)
        for r, (g, st) in enumerate(zip(noise_gens, noise, strict=True)):
            ckpt.set_torch_state(g, st, f"{where}.noise_gens.{r}")
        for r, (rng, st) in enumerate(zip(explore_rngs, explore, strict=True)):
            ckpt.set_numpy_state(rng, st, f"{where}.explore_rngs.{r}")

    def _restore(self, copies: Sequence[tuple[torch.Tensor, torch.Tensor]], state: Mapping[str, Any], where: str,
                 seed: int, n_updates: int) -> None:
        """The end of ``load_state_dict``: check both Adam states and the generator states of ``state`` on scratch
        copies, then copy every checked ``(destination, source)`` tensor pair, the Adam states and the streams (a
        failed check changes nothing)."""
        opts = (("critic_opt", self.critic_opt), ("actor_opt", self.actor_opt))
        check_adam_states(state, opts, where)
        runs = range(self.n_runs)
        self._set_streams(state, where, [torch.Generator(device=self.device) for _ in runs],
                          [np.random.default_rng(0) for _ in runs])
        with torch.no_grad():
            for dst, src in copies:
                dst.copy_(src)
            for name, opt in opts:
                load_adam_state(opt, state[name], f"{where}.{name}")
        self._set_streams(state, where, self._noise_gens, self._explore_rngs)
        self.seed = seed
        self.n_updates = n_updates


class _SACBase(_SACCommon):
    """What both SAC backends share: dims, config, seeding, the per-run random streams, acting, the replay
    buffer and the per-update noise. A subclass supplies the networks (``_actor_head``) and
    ``update``."""

    #: a :class:`~marl_isac.agents.learner.Learner` that learns, acting in [-1, 1]^act_dim
    learns = True
    box_actions = False
    uses_context = False
    uses_state = False

    def __init__(self, obs_dim: int, act_dim: int, n_runs: int, config: SACConfig | None, seed: int,
                 device: str | torch.device) -> None:
        self.obs_dim, self.act_dim, self.n_runs = positive_integers(
            type(self).__name__, obs_dim=obs_dim, act_dim=act_dim, n_runs=n_runs)
        self.config = config if config is not None else SACConfig()
        self.seed = int(seed)
        self.device = torch.device(device)
        cfg = self.config
        self.target_entropy = float(-self.act_dim if cfg.target_entropy is None else cfg.target_entropy)
        self._seed_streams(seed)
        self._eps_buf = torch.empty((self.n_runs, 2, cfg.batch_size, self.act_dim), device=self.device)
        self.n_updates = 0

    def _actor_head(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Mean and clamped log-std of every run's actor, each ``(R, N, act_dim)``, for ``obs (R, N, obs_dim)``."""
        raise NotImplementedError

    def update(self, batch: Batch) -> dict[str, np.ndarray]:
        """One gradient step of every run; per-run ``(R,)`` metrics (see :meth:`BatchedSAC.update`)."""
        raise NotImplementedError

    def state_dict(self) -> dict[str, Any]:
        """Everything needed to continue bit-identically."""
        raise NotImplementedError

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """Restore :meth:`state_dict`."""
        raise NotImplementedError

    def _sample(self, obs: torch.Tensor, eps: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Reparameterised action ``(R, N, A)`` and its log-density ``(R, N)`` for standard-normal ``eps``."""
        mean, log_std = self._actor_head(obs)
        return tanh_gaussian(mean, log_std, eps)[:2]

    def _obs_tensor(self, obs: Any) -> tuple[torch.Tensor, bool]:
        o = torch.as_tensor(np.asarray(obs, dtype=np.float32), device=self.device)
        squeeze = o.ndim == 2
        if squeeze:
            o = o.unsqueeze(1)
        if o.ndim != 3 or o.shape[0] != self.n_runs or o.shape[2] != self.obs_dim:
            raise ValueError(
                f"{type(self).__name__}: obs has shape {tuple(np.shape(obs))}, expected (R, obs_dim) or "
                f"(R, n, obs_dim) with R={self.n_runs}, obs_dim={self.obs_dim}"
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
                a = torch.tanh(self._actor_head(o)[0])
            else:
                eps = torch.empty((self.n_runs, o.shape[1], self.act_dim), device=self.device)
                self._acting_noise(eps)
                a = self._sample(o, eps)[0]
        out = a.cpu().numpy()
        return out[:, 0] if squeeze else out

    def make_buffer(self, capacity: int | None = None) -> ReplayBuffer:
        """A replay buffer matching this learner (runs, dims, seed); capacity defaults to ``buffer_size``."""
        cap = self.config.buffer_size if capacity is None else capacity
        return ReplayBuffer(self.n_runs, self.obs_dim, self.act_dim, cap, self.seed, self.device)

    def _update_noise(self, B: int) -> torch.Tensor:
        """The standard-normal draws of one update, ``(R, 2B, A)``: run r's from its own generator, samples
        ``[0, B)`` for the next states, ``[B, 2B)`` for the current ones."""
        eps = self._eps_buf
        if eps.shape[2] != B:
            eps = self._eps_buf = torch.empty((self.n_runs, 2, B, self.act_dim), device=self.device)
        self._draw_noise(eps)
        return eps.view(self.n_runs, 2 * B, self.act_dim)

    def _check_batch(self, batch: Batch) -> int:
        """The batch size B of ``batch`` (ValueError unless every field is ``(R, B, ...)`` as :class:`Batch`
        states)."""
        obs, act = (self.obs_dim,), (self.act_dim,)
        tails = {"obs": obs, "act": act, "rew": (), "next_obs": obs, "done": ()}
        return batch_size_of(batch, tails, self.n_runs, type(self).__name__)

    @property
    def alpha(self) -> np.ndarray:
        """Current temperature per run, ``(R,)``."""
        return self.log_alpha.detach().exp().cpu().numpy()

    def _check_header(self, state: Mapping[str, Any], where: str, fmt: int) -> None:
        """Check a state's format, dims, runs and config against this learner (ValueError naming the entry)."""
        if ckpt.get(state, "format", int, where) != fmt:
            raise ValueError(f"{where}.format = {state['format']!r}: expected {fmt}")
        for key in ("obs_dim", "act_dim", "n_runs"):
            if ckpt.get(state, key, int, where) != getattr(self, key):
                raise ValueError(f"{where}.{key} = {state[key]} in the state, {getattr(self, key)} here")
        with prefix_errors(f"{where}.config: ", ValueError):
            config = SACConfig.from_mapping(ckpt.get(state, "config", Mapping, where))
        if config != self.config:
            raise ValueError(f"{where}.config: the state was made with a different SACConfig")


class BatchedSAC(_SACBase):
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
        super().__init__(obs_dim, act_dim, n_runs, config, seed, device)
        cfg = self.config
        actor_sizes = [self.obs_dim] + [cfg.hidden] * cfg.layers + [2 * self.act_dim]
        critic_sizes = [self.obs_dim + self.act_dim] + [cfg.hidden] * cfg.layers + [1]
        # critic c of run r is row c * R + r
        self._flat_networks(*_initial_mlps(seed, self.n_runs, [(1, actor_sizes), (2, critic_sizes)]))
        self._temperatures_and_optimisers(self.n_runs, (self._critic_flat, self._critic_grad),
                                          (self._actor_flat, self._actor_grad))
        self._scratch: dict[str, torch.Tensor] = {}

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
        """:func:`mlp_forward`; with ``key``, the layer outputs go into scratch tensors named after it (valid until
        the next use of that key)."""
        work = None if key is None else (lambda i, shape: self._work(f"{key}{i}", shape))
        return mlp_forward(x, ws, bs, keep, work)

    def _backward_work(self, key: str, like: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        G, N = like.shape[:2]
        shape = (G, N, self.config.hidden)
        return self._work(f"{key}a", shape), self._work(f"{key}b", shape)

    def _actor_head(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Mean and clamped log-std, each ``(R, N, act_dim)``."""
        out = self._mlp(obs, self.actor_w, self.actor_b)
        mean, log_std = out.split(self.act_dim, dim=-1)
        return mean, log_std.clamp(self.config.log_std_min, self.config.log_std_max)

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

    # ------------------------------------------------------------------ learning

    @torch.no_grad()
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
        R = self.n_runs
        A = self.act_dim
        cfg = self.config
        B = self._check_batch(batch)
        obs, act, rew, next_obs, done = batch
        eps = self._update_noise(B)  # samples [0, B): next states, [B, 2B): current states
        alpha = self.log_alpha.exp().unsqueeze(1)  # (R, 1)

        # One actor pass over (s', s): the actor does not change before its own step, so its actions for the
        # critic target (at s') and for the actor loss (at s) come from the same forward pass.
        actor_in: list[torch.Tensor] = []
        out = self._mlp(torch.cat((next_obs, obs), 1), self.actor_w, self.actor_b, actor_in, "actor")
        mean, raw_log_std = out.split(A, dim=-1)
        log_std = raw_log_std.clamp(cfg.log_std_min, cfg.log_std_max)
        a, logp, std = tanh_gaussian(mean, log_std, eps)
        next_a, pi = a[:, :B], a[:, B:]

        # Critic target, eq. (18): r + chi (1 - done) (min_i Q_target_i(s', a') - kappa log pi(a'|s')).
        q_next = self._q(next_obs, next_a, self.target_w, self.target_b, key="target")
        y = soft_target(rew, done, cfg.gamma, q_next, alpha, logp[:, :B])

        # Critics: d/dq of sum_c mean_b (q_c - y)^2 is 2 (q_c - y) / B.
        critic_in: list[torch.Tensor] = []
        q = self._q(obs, act, self.critic_w, self.critic_b, critic_in, "critic")
        c_loss = critic_loss(q, y)  # (R,)
        dq = (q - y).mul_(2.0 / B).view(2 * R, B, 1)
        _mlp_backward(critic_in, self.critic_w, dq, self._critic_gw, self._critic_gb,
                      work=self._backward_work("dcritic", dq))
        self.critic_opt.step()

        # Actor, eq. (19), against the updated critics (gradients reach the actions, not the critic weights).
        logp_now = logp[:, B:]
        q_in: list[torch.Tensor] = []
        q_pi = self._q(obs, pi, self.critic_w, self.critic_b, q_in, "target")
        a_loss = actor_loss(alpha, logp_now, q_pi)  # (R,)
        mean_logp = logp_now.mean(1)
        if cfg.autotune:
            alpha_loss = temperature_loss(alpha[:, 0], mean_logp, self.target_entropy)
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
        du = torch.addcmul(da * (1.0 - pi * pi), pi, dlogp, value=2.0)
        dlog_std = torch.addcmul(-dlogp, du, eps[:, B:] * std[:, B:])
        raw = raw_log_std[:, B:]
        dlog_std.mul_(((raw >= cfg.log_std_min) & (raw <= cfg.log_std_max)).to(dlog_std.dtype))
        d_out = torch.cat((du, dlog_std), 2)
        _mlp_backward([x[:, B:] for x in actor_in], self.actor_w, d_out, self._actor_gw, self._actor_gb,
                      work=self._backward_work("dactor", d_out))
        self.actor_opt.step()

        self._target_flat.lerp_(self._critic_flat, cfg.tau)
        self.n_updates += 1
        info = torch.stack((c_loss, a_loss, alpha_loss, alpha[:, 0], -mean_logp)).cpu().numpy()
        return dict(zip(_METRICS, info, strict=True))

    # ------------------------------------------------------------------ state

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
            **{name: [t.clone() for t in getattr(self, name)] for name in _NETWORK_KEYS},
            "log_alpha": self.log_alpha.clone(),
            "critic_opt": adam_state(self.critic_opt),
            "actor_opt": adam_state(self.actor_opt),
            **self._stream_state(),
        }

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """Restore a :meth:`state_dict` of a learner with the same dims, runs and config.

        Every entry is checked (type, shape, dtype, length) before anything is changed, so a malformed state
        leaves the learner as it was.

        Raises:
            ValueError: another format, dims, runs or config, or a malformed entry (the message names it).
        """
        where = "learner"
        self._check_header(state, where, _STATE_FORMAT)
        seed = ckpt.get(state, "seed", int, where)
        n_updates = ckpt.get(state, "n_updates", int, where)
        copies: list[tuple[torch.Tensor, torch.Tensor]] = []
        for name in _NETWORK_KEYS:
            dsts = getattr(self, name)
            srcs = ckpt.get_list(state, name, len(dsts), where)
            copies += [(d, _tensor_like(s, d, f"{where}.{name}.{i}"))
                       for i, (d, s) in enumerate(zip(dsts, srcs, strict=True))]
        copies.append((self.log_alpha, _tensor_like(state.get("log_alpha"), self.log_alpha, f"{where}.log_alpha")))
        self._restore(copies, state, where, seed, n_updates)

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


class AgentReplayBuffer(ReplayBuffer):
    """The replay memory of independent SAC: one :class:`ReplayBuffer` row per (run r, agent i), member
    ``m = r * n_agents + i``, each holding only that agent's transitions and sampling from its own generator
    (seeded from ``(seed, m)``).

    :meth:`add` takes the trainer's ``(R, n_agents, ...)`` arrays; :meth:`sample` returns ``(R * n_agents, B,
    ...)`` tensors, what the ensemble of :class:`PerAgentSAC` learns from. ``len()`` is the number of transitions
    per member.
    """

    def __init__(self, n_runs: int, n_agents: int, obs_dim: int, act_dim: int, capacity: int, seed: int,
                 device: str | torch.device = "cpu") -> None:
        n_runs, self.n_agents = positive_integers("AgentReplayBuffer", n_runs=n_runs, n_agents=n_agents)
        super().__init__(n_runs * self.n_agents, obs_dim, act_dim, capacity, seed, device)

    def reward_moments(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """As :meth:`ReplayBuffer.reward_moments`, per member: ``(R, n)`` each (agent i of run r at ``[r, i]``)."""
        return tuple(x.reshape(self.n_runs // self.n_agents, self.n_agents) for x in super().reward_moments())

    def add(self, obs: Any, act: Any, rew: Any, next_obs: Any, done: Any) -> None:
        """Store one step of every agent of every run: ``obs``/``next_obs`` ``(R, n, obs_dim)``, ``act``
        ``(R, n, act_dim)``, ``rew``/``done`` ``(R, n)``; agent i of run r goes to member ``r * n + i``."""
        n, M = self.n_agents, self.n_runs
        arrays = []
        for name, x, width in (("obs", obs, self.obs_dim), ("act", act, self.act_dim), ("rew", rew, None),
                               ("next_obs", next_obs, self.obs_dim), ("done", done, None)):
            arr = np.asarray(x, dtype=np.float32)
            want = (M // n, n) if width is None else (M // n, n, width)
            if arr.shape != want:
                raise ValueError(f"AgentReplayBuffer.add: {name} has shape {arr.shape}, expected {want} "
                                 f"(runs, agents{'' if width is None else ', width'})")
            arrays.append(arr.reshape(M, *want[2:]))
        super().add(*arrays)


class PerAgentSAC:
    """Independent SAC (``[sac] sharing = "independent"``): each of the n agents of a group has its own actor,
    critics, temperature, random streams and replay memory, in every run.

    The agents are the members of one batched learner of R * n runs (``inner``, either backend), member
    ``m = r * n + i`` for agent i of run r, seeded from ``(seed, m)``; nothing couples the members (see
    :class:`BatchedSAC`), so agent i learns only from its own transitions. With n = 1 it is exactly the shared
    learner (same seeds, same draws). A :class:`~marl_isac.agents.learner.Learner` over R runs: ``act`` maps
    ``(R, n, obs_dim) -> (R, n, act_dim)``; ``update`` returns per-run ``(R,)`` metrics, the mean over the group's
    agents.
    """

    learns = True
    box_actions = False
    uses_context = False
    uses_state = False

    def __init__(self, inner: _SACBase, n_agents: int) -> None:
        (self.n_agents,) = positive_integers("PerAgentSAC", n_agents=n_agents)
        if inner.n_runs % n_agents:
            raise ValueError(f"PerAgentSAC: the inner learner's {inner.n_runs} members are not R x {n_agents}")
        self.inner = inner
        self.n_runs = inner.n_runs // self.n_agents
        self.obs_dim, self.act_dim = inner.obs_dim, inner.act_dim
        self.config = inner.config

    @property
    def schedule(self) -> UpdateSchedule:
        """The inner learner's schedule (counted per member)."""
        return self.inner.schedule

    @property
    def warmup_contexts(self) -> bool:
        """The inner learner's (one config for every member)."""
        return self.inner.warmup_contexts

    @property
    def drops_shaping(self) -> bool:
        """The inner learner's (one config for every member)."""
        return self.inner.drops_shaping

    @property
    def normalizes_rewards(self) -> bool:
        """The inner learner's (one config for every member)."""
        return self.inner.normalizes_rewards

    @property
    def alpha(self) -> np.ndarray:
        """Temperature of every agent of every run, ``(R, n)``."""
        return self.inner.alpha.reshape(self.n_runs, self.n_agents)

    def _members(self, obs: Any) -> np.ndarray:
        o = np.asarray(obs, dtype=np.float32)
        if o.ndim == 2 and self.n_agents == 1:
            o = o[:, None]
        if o.shape != (self.n_runs, self.n_agents, self.obs_dim):
            raise ValueError(f"PerAgentSAC: obs has shape {o.shape}, expected (R={self.n_runs}, "
                             f"n={self.n_agents}, obs_dim={self.obs_dim})")
        return o.reshape(self.n_runs * self.n_agents, self.obs_dim)

    def act(self, obs: Any, deterministic: bool = False, contexts: Any = None) -> np.ndarray:
        """``(R, n, obs_dim) -> (R, n, act_dim)`` in ``[-1, 1]``: agent i of run r by its own actor (and its own
        noise generator); ``(R, obs_dim) -> (R, act_dim)`` when n = 1."""
        squeeze = np.ndim(obs) == 2
        a = self.inner.act(self._members(obs), deterministic).reshape(self.n_runs, self.n_agents, self.act_dim)
        return a[:, 0] if squeeze else a

    def begin_episode(self, n_steps: int) -> None:
        """Every member's episode starts (:meth:`_SACCommon.begin_episode`)."""
        self.inner.begin_episode(n_steps)

    def random_action(self, n: int | None = None, contexts: Any = None) -> np.ndarray:
        """Warm-up actions ``(R, n, act_dim)``, agent i of run r from its own generator (and its own context
        ``contexts[r][i]``)."""
        if n is not None and n != self.n_agents:
            raise ValueError(f"PerAgentSAC.random_action: n = {n}, but the group has {self.n_agents} agents")
        members = None if contexts is None else [[ctx] for row in contexts for ctx in row]
        a = self.inner.random_action(None, members).reshape(self.n_runs, self.n_agents, self.act_dim)
        return a[:, 0] if n is None and self.n_agents == 1 else a

    def make_buffer(self, capacity: int | None = None) -> AgentReplayBuffer:
        """Every agent's own replay memory (:class:`AgentReplayBuffer`), ``buffer_size`` transitions each."""
        cap = self.config.buffer_size if capacity is None else capacity
        return AgentReplayBuffer(self.n_runs, self.n_agents, self.obs_dim, self.act_dim, cap, self.inner.seed,
                                 self.inner.device)

    def update(self, batch: Batch) -> dict[str, np.ndarray]:
        """One gradient step of every agent of every run on ``batch`` (``(R n, B, ...)``, from
        :class:`AgentReplayBuffer`); the per-run metrics are means over the agents, ``(R,)``."""
        out = self.inner.update(batch)
        return {k: np.asarray(v).reshape(self.n_runs, self.n_agents).mean(1) for k, v in out.items()}

    def state_dict(self) -> dict[str, Any]:
        """The ensemble's state, with the sharing and group size."""
        return {"sharing": "independent", "n_agents": self.n_agents, "members": self.inner.state_dict()}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """Restore :meth:`state_dict` (ValueError naming the entry on a mismatch)."""
        if state.get("sharing") != "independent":
            raise ValueError(f"learner.sharing = {state.get('sharing')!r}: expected 'independent'")
        if ckpt.get(state, "n_agents", int, "learner") != self.n_agents:
            raise ValueError(f"learner.n_agents = {state['n_agents']} in the state, {self.n_agents} here")
        self.inner.load_state_dict(ckpt.get(state, "members", Mapping, "learner"))


def _tensor_like(src: Any, like: torch.Tensor, where: str) -> torch.Tensor:
    """``src`` checked to be a tensor of ``like``'s shape and dtype, finite if floating point (raises ValueError
    naming ``where``)."""
    if not isinstance(src, torch.Tensor) or src.shape != like.shape or src.dtype != like.dtype:
        got = f"shape {tuple(src.shape)}, dtype {src.dtype}" if isinstance(src, torch.Tensor) else type(src).__name__
        raise ValueError(f"{where}: {got}; expected a tensor of shape {tuple(like.shape)}, dtype {like.dtype}")
    if src.is_floating_point() and not bool(torch.isfinite(src).all()):
        raise ValueError(f"{where}: holds NaN or inf; a learner's weights, temperature and optimiser state must be "
                         f"finite (a corrupt checkpoint, or a run that diverged)")
    return src

def _add_relu_reference(x: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    return x.add_(b).relu_()


try:  # one pass over the activations instead of two (same numbers: the add, then max(., 0))
    _add_relu_ = torch.ops.aten._add_relu_
except (AttributeError, RuntimeError):  # pragma: no cover - torch without the fused kernel
    _add_relu_ = _add_relu_reference


def _init_linear(fan_in: int, fan_out: int, g: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    """``torch.nn.Linear``'s default initialisation, U(-1/sqrt(fan_in), 1/sqrt(fan_in)), as (in, out)."""
    bound = 1.0 / math.sqrt(fan_in)
    w = (torch.rand((fan_in, fan_out), generator=g) * 2.0 - 1.0) * bound
    b = (torch.rand((fan_out,), generator=g) * 2.0 - 1.0) * bound
    return w, b


def _initial_mlps(seed: int, n_runs: int, nets: Sequence[tuple[int, Sequence[int]]]) -> list[_Layers]:
    """The initial ReLU MLPs of R = ``n_runs`` runs: for each ``(copies, sizes)`` of ``nets``, every layer's
    weights ``(copies R, in, out)`` and biases ``(copies R, 1, out)``, copy c of run r at ``c R + r``.

    Run r draws from its own :data:`~marl_isac.agents.replay.STREAM_INIT` generator, seeded from ``(seed, r)``:
    net by net, copy by copy, layer by layer (:func:`_init_linear`), so its networks are the same whatever R is.
    """
    draws = []  # draws[r][k][c][i]: layer i of copy c of net k in run r, (weight, bias)
    for r in range(n_runs):
        g = torch.Generator().manual_seed(_torch_seed(run_seed_sequence(seed, r, STREAM_INIT)))
        draws.append([[[_init_linear(i, o, g) for i, o in itertools.pairwise(sizes)] for _ in range(copies)]
                      for copies, sizes in nets])
    out = []
    for k, (copies, sizes) in enumerate(nets):
        layers = [[draws[r][k][c][i] for c in range(copies) for r in range(n_runs)] for i in range(len(sizes) - 1)]
        out.append(([torch.stack([w for w, _ in wb]) for wb in layers],
                    [torch.stack([b for _, b in wb]).unsqueeze(1) for wb in layers]))
    return out


def _flatten(ws: list[torch.Tensor], bs: list[torch.Tensor]) -> torch.Tensor:
    """Layers as one flat buffer: the first weight, its bias, the second weight, ..."""
    return torch.cat([t.reshape(-1) for wb in zip(ws, bs, strict=True) for t in wb])


def _views(flat: torch.Tensor, ws: list[torch.Tensor], bs: list[torch.Tensor]) -> _Layers:
    """Inverse of :func:`_flatten`: per-layer views into ``flat`` shaped like the weights ``ws`` and biases ``bs``."""
    shapes = [t.shape for wb in zip(ws, bs, strict=True) for t in wb]
    parts = [part.view(shape) for part, shape in zip(flat.split([math.prod(s) for s in shapes]), shapes, strict=True)]
    return parts[0::2], parts[1::2]


def mlp_forward(x: torch.Tensor, ws: Sequence[torch.Tensor], bs: Sequence[torch.Tensor],
                keep: list[torch.Tensor] | None = None,
                work: Callable[[int, tuple[int, ...]], torch.Tensor] | None = None) -> torch.Tensor:
    """The batched ReLU MLP: ``x (G, N, in)`` through layers with weights ``(G, in, out)`` and biases ``(G, 1, out)``
    (ReLU after every layer but the last).

    With ``keep``, every layer's input is appended to it (what :func:`_mlp_backward` needs); with ``work``, layer i's
    output is written into ``work(i, (G, N, out))`` instead of a new tensor.
    """
    last = len(ws) - 1
    G, N = x.shape[:2]
    for i, (w, b) in enumerate(zip(ws, bs, strict=True)):
        if keep is not None:
            keep.append(x)
        out = None if work is None else work(i, (G, N, w.shape[2]))
        if i < last:
            x = _add_relu_(torch.bmm(x, w, out=out), b)
        else:
            x = torch.baddbmm(b, x, w, out=out)
    return x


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


def adam_state(opt: _FlatAdam) -> dict[str, Any]:
    """``opt``'s moments and step counts as checkpoint data, one entry per flat tensor it steps."""
    return {"started": opt.started, "exp_avg": [m.clone() for m in opt.exp_avg],
            "exp_avg_sq": [v.clone() for v in opt.exp_avg_sq], "step": [s.clone() for s in opt.steps]}


def load_adam_state(opt: _FlatAdam, state: Any, where: str) -> None:
    """Restore :func:`adam_state` into ``opt`` (everything is checked before anything is copied)."""
    started = ckpt.get(state, "started", bool, where)
    copies = []
    for key, targets in (("exp_avg", opt.exp_avg), ("exp_avg_sq", opt.exp_avg_sq), ("step", opt.steps)):
        srcs = ckpt.get_list(state, key, len(targets), where)
        copies += [(d, _tensor_like(s, d, f"{where}.{key}.{i}"))
                   for i, (d, s) in enumerate(zip(targets, srcs, strict=True))]
    for dst, src in copies:
        dst.copy_(src)
    opt.started = started


def check_adam_states(state: Mapping[str, Any], opts: Sequence[tuple[str, _FlatAdam]], where: str) -> None:
    """Validate the :func:`adam_state` entries ``state[name]`` for ``opts`` on scratch copies (nothing changes)."""
    for name, opt in opts:
        load_adam_state(_FlatAdam([(p.clone(), g, lr) for p, g, lr in opt.groups]),
                        ckpt.get(state, name, Mapping, where), f"{where}.{name}")


class _FlatAdam:
    """Adam (torch's, without weight decay) over a few flat tensors, each with its own learning rate.

    The state is one ``exp_avg`` / ``exp_avg_sq`` per tensor and one step counter per tensor, exactly what
    ``torch.optim.Adam`` keeps per parameter; a step is one fused kernel per tensor, with none of the optimizer
    framework's per-call bookkeeping.
    """

    betas = (0.9, 0.999)  # torch's defaults
    eps = 1e-8

    def __init__(self, groups: list[tuple[torch.Tensor, torch.Tensor, float]]) -> None:
        self.groups = groups
        self.exp_avg = [torch.zeros_like(p) for p, _, _ in groups]
        self.exp_avg_sq = [torch.zeros_like(p) for p, _, _ in groups]
        self.steps = [torch.zeros((), dtype=torch.float32, device=p.device) for p, _, _ in groups]
        self.started = False
        self._fused = hasattr(torch, "_fused_adam_") and all(p.device.type in ("cpu", "cuda") for p, _, _ in groups)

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
