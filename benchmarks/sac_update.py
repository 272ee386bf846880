"""Throughput of the SAC gradient step: a plain single-run reference vs both SAC backends with R runs.

Rows:
  reference    a straightforward CleanRL-style single-run SAC written here (nn.Sequential actor and critics,
               separate Adam optimizers, ``.item()`` logging, python-loop Polyak update);
  batched R=n  BatchedSAC (``backend = "kernel"``: hand-written backward of the ReLU MLPs) with n runs in one model;
  autograd R=n AutogradSAC (``backend = "autograd"``: a torch.func ensemble of nn.Modules, autograd gradients)
               with n runs, the same networks.

Every row samples from a replay buffer of random transitions (uniform indices, like the real loop), so the
numbers include batch sampling. Rows are measured in interleaved slices (``--rounds`` rounds, each row runs
``--seconds / --rounds`` per round) so that background load on a shared machine hits every row alike; the
tables report the median slice rate (and the best slice in brackets) per second of wall time, of the process's
CPU time (all threads) and of the calling thread's CPU time.

Usage: ``python benchmarks/sac_update.py [--seconds 6] [--threads 1] [--runs 1 4 8] [--rounds 6]
[--backends kernel autograd]``
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from marl_isac.agents.replay import ReplayBuffer
from marl_isac.agents.sac import BatchedSAC, SACConfig
from marl_isac.agents.sac_autograd import AutogradSAC

OBS_DIM = 4  # paper state (x, y, d, log CRB)
ACT_DIM = 2  # (v_x, v_y)
FILL = 20_000


class _RefActor(nn.Module):
    """Tanh-Gaussian actor, the usual way."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: int) -> None:
        super().__init__()
        self.net = nn.Sequential(
            nn.Linear(obs_dim, hidden), nn.ReLU(),
            nn.Linear(hidden, hidden), nn.ReLU(),
            nn.Linear(hidden, hidden), nn.ReLU(),
        )
        self.mean = nn.Linear(hidden, act_dim)
        self.log_std = nn.Linear(hidden, act_dim)

    def get_action(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        h = self.net(x)
        mean = self.mean(h)
        log_std = torch.clamp(self.log_std(h), -20, 2)
        normal = torch.distributions.Normal(mean, log_std.exp())
        u = normal.rsample()
        a = torch.tanh(u)
        log_prob = normal.log_prob(u) - torch.log(1 - a.pow(2) + 1e-6)
        return a, log_prob.sum(1, keepdim=True)


def _ref_critic(obs_dim: int, act_dim: int, hidden: int) -> nn.Module:
    return nn.Sequential(
        nn.Linear(obs_dim + act_dim, hidden), nn.ReLU(),
        nn.Linear(hidden, hidden), nn.ReLU(),
        nn.Linear(hidden, hidden), nn.ReLU(),
        nn.Linear(hidden, 1),
    )


class ReferenceSAC:
    """Single-run SAC in the CleanRL style, as a speed baseline."""

    def __init__(self, obs_dim: int, act_dim: int, cfg: SACConfig) -> None:
        self.cfg = cfg
        self.actor = _RefActor(obs_dim, act_dim, cfg.hidden)
        self.qf1 = _ref_critic(obs_dim, act_dim, cfg.hidden)
        self.qf2 = _ref_critic(obs_dim, act_dim, cfg.hidden)
        self.qf1_target = _ref_critic(obs_dim, act_dim, cfg.hidden)
        self.qf2_target = _ref_critic(obs_dim, act_dim, cfg.hidden)
        self.qf1_target.load_state_dict(self.qf1.state_dict())
        self.qf2_target.load_state_dict(self.qf2.state_dict())
        self.q_optimizer = torch.optim.Adam(
            list(self.qf1.parameters()) + list(self.qf2.parameters()), lr=cfg.lr_critic
        )
        self.actor_optimizer = torch.optim.Adam(self.actor.parameters(), lr=cfg.lr_actor)
        self.target_entropy = -float(act_dim)
        self.log_alpha = torch.full((1,), float(np.log(cfg.init_alpha)), requires_grad=True)
        self.a_optimizer = torch.optim.Adam([self.log_alpha], lr=cfg.lr_alpha)
        self.alpha = self.log_alpha.exp().item()

    def update(self, obs: torch.Tensor, act: torch.Tensor, rew: torch.Tensor, next_obs: torch.Tensor,
               done: torch.Tensor) -> dict[str, float]:
        cfg = self.cfg
        with torch.no_grad():
            next_a, next_logp = self.actor.get_action(next_obs)
            q1_next = self.qf1_target(torch.cat([next_obs, next_a], 1))
            q2_next = self.qf2_target(torch.cat([next_obs, next_a], 1))
            min_q_next = torch.min(q1_next, q2_next) - self.alpha * next_logp
            target = rew.flatten() + (1 - done.flatten()) * cfg.gamma * min_q_next.view(-1)
        q1 = self.qf1(torch.cat([obs, act], 1)).view(-1)
        q2 = self.qf2(torch.cat([obs, act], 1)).view(-1)
        qf_loss = F.mse_loss(q1, target) + F.mse_loss(q2, target)
        self.q_optimizer.zero_grad()
        qf_loss.backward()
        self.q_optimizer.step()

        pi, log_pi = self.actor.get_action(obs)
        min_q_pi = torch.min(self.qf1(torch.cat([obs, pi], 1)), self.qf2(torch.cat([obs, pi], 1)))
        actor_loss = ((self.alpha * log_pi) - min_q_pi).mean()
        self.actor_optimizer.zero_grad()
        actor_loss.backward()
        self.actor_optimizer.step()

        with torch.no_grad():
            _, log_pi = self.actor.get_action(obs)
        alpha_loss = (-self.log_alpha.exp() * (log_pi + self.target_entropy)).mean()
        self.a_optimizer.zero_grad()
        alpha_loss.backward()
        self.a_optimizer.step()
        self.alpha = self.log_alpha.exp().item()

        for param, target_param in zip(self.qf1.parameters(), self.qf1_target.parameters(), strict=True):
            target_param.data.copy_(cfg.tau * param.data + (1 - cfg.tau) * target_param.data)
        for param, target_param in zip(self.qf2.parameters(), self.qf2_target.parameters(), strict=True):
            target_param.data.copy_(cfg.tau * param.data + (1 - cfg.tau) * target_param.data)
        return {"qf_loss": qf_loss.item(), "actor_loss": actor_loss.item(), "alpha_loss": alpha_loss.item(),
                "alpha": self.alpha}


def _filled_buffer(n_runs: int, capacity: int, seed: int) -> ReplayBuffer:
    rng = np.random.default_rng(seed)
    buf = ReplayBuffer(n_runs, OBS_DIM, ACT_DIM, capacity, seed)
    for _ in range(FILL // 1000):
        buf.add(
            rng.normal(size=(n_runs, 1000, OBS_DIM)),
            rng.uniform(-1, 1, size=(n_runs, 1000, ACT_DIM)),
            rng.normal(size=(n_runs, 1000)),
            rng.normal(size=(n_runs, 1000, OBS_DIM)),
            (rng.random((n_runs, 1000)) < 1 / 60).astype(np.float32),
        )
    return buf


def _reference_step(cfg: SACConfig) -> Callable[[], None]:
    ref = ReferenceSAC(OBS_DIM, ACT_DIM, cfg)
    buf = _filled_buffer(1, cfg.buffer_size, 1)

    def step() -> None:
        b = buf.sample(cfg.batch_size)
        ref.update(b.obs[0], b.act[0], b.rew[0], b.next_obs[0], b.done[0])

    return step


def _batched_step(cfg: SACConfig, n_runs: int, backend: str = "kernel") -> Callable[[], None]:
    make = AutogradSAC if backend == "autograd" else BatchedSAC
    agent = make(OBS_DIM, ACT_DIM, n_runs, cfg, seed=0)
    buf = _filled_buffer(n_runs, cfg.buffer_size, 2)

    def step() -> None:
        agent.update(buf.sample(cfg.batch_size))

    return step


def _measure(step: Callable[[], None], seconds: float) -> tuple[float, float, float]:
    """Updates per second of ``step`` over about ``seconds``: per wall second, per second of this process's CPU
    time (all threads; ``time.process_time``) and per second of the calling thread's CPU time
    (``time.thread_time``). On a loaded machine the CPU-time rates are far less noisy than the wall rate."""
    n = 0
    t0 = time.perf_counter()
    c0 = time.process_time()
    h0 = time.thread_time()
    end = t0 + seconds
    while True:
        step()
        n += 1
        t = time.perf_counter()
        if t >= end:
            c = time.process_time() - c0
            h = time.thread_time() - h0
            return n / (t - t0), n / max(c, 1e-9), n / max(h, 1e-9)


def main(argv: list[str] | None = None) -> None:
    """Run the benchmark and print the table."""
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seconds", type=float, default=6.0, help="measured seconds per row (all rounds)")
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads")
    parser.add_argument("--runs", type=int, nargs="+", default=[1, 4, 8], help="R values of the batched rows")
    parser.add_argument("--backends", nargs="+", choices=["kernel", "autograd"], default=["kernel", "autograd"],
                        help="SAC backends to measure")
    parser.add_argument("--rounds", type=int, default=6, help="interleaved measuring rounds")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    cfg = SACConfig()
    rows: list[tuple[str, int, Callable[[], None]]] = [("reference (CleanRL-style)", 1, _reference_step(cfg))]
    names = {"kernel": "BatchedSAC", "autograd": "AutogradSAC"}
    rows += [(f"{names[b]} R={r}", r, _batched_step(cfg, r, b)) for b in args.backends for r in args.runs]
    for _, _, step in rows:  # warm-up: allocator, optimizer state, first-call overheads
        _measure(step, 0.3)
    slices: list[list[tuple[float, float, float]]] = [[] for _ in rows]
    per_slice = args.seconds / args.rounds
    for _ in range(args.rounds):
        for i, (_, _, step) in enumerate(rows):
            slices[i].append(_measure(step, per_slice))

    print(f"SAC update throughput: obs_dim={OBS_DIM} act_dim={ACT_DIM} hidden={cfg.hidden}x{cfg.layers} "
          f"batch={cfg.batch_size} threads={args.threads} torch={torch.__version__}; "
          f"{args.seconds:g} s per row in {args.rounds} interleaved rounds; median slice [best slice]")
    for col, what in enumerate(("wall time", "process CPU time (all threads)", "calling thread's CPU time")):
        med = [statistics.median(s[col] for s in sl) for sl in slices]
        best = [max(s[col] for s in sl) for sl in slices]
        print(f"\nper second of {what}")
        header = f"{'row':<28}{'updates/s (per run)':>24}{'run-updates/s (aggregate)':>30}{'x reference':>18}"
        print(header)
        print("-" * len(header))
        for (name, r, _), m, b in zip(rows, med, best, strict=True):
            ratio = f"{r * m / med[0]:.2f} [{r * b / best[0]:.2f}]"
            print(f"{name:<28}{f'{m:.0f} [{b:.0f}]':>24}{f'{r * m:.0f} [{r * b:.0f}]':>30}{ratio:>18}")

if __name__ == "__main__":
    main()
