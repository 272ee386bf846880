"""The multi-agent training loop (Algorithm 2): one SAC learner per learning agent group, scripted policies for
the rest, R independent runs (seeds or sweep points) trained in lockstep as one batched model.

A run directory ``runs/NAME`` holds ``run.json`` (scenarios, agent specs, seed), ``metrics.csv`` (one row per
episode and run) and ``checkpoint.pt`` (learners, optimisers, replay buffers, RNG states; written atomically), so
``--resume`` continues exactly where training stopped.
"""

from __future__ import annotations

import csv
import json
import signal
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from marl_isac.agents.policy import AgentContext
from marl_isac.agents.replay import ReplayBuffer
from marl_isac.agents.sac import AgentConfig, BatchedSAC, atomic_torch_save
from marl_isac.agents.spec import AgentSpec, ScriptedSpec, load_agent_spec
from marl_isac.config import Scenario, key_value_pairs, scenario_from_dict, scenario_to_dict
from marl_isac.envs.uav_isac import UavIsacEnv
from marl_isac.errors import ConfigError

METRIC_FIELDS = ("episode", "run", "reward", "crb_time_avg", "alpha", "critic_loss", "actor_loss", "alpha_loss",
                 "eval_crb_time_avg", "env_steps", "wall_s")
EVAL_SEED_BASE = 1_000_000


def episode_seed(seed: int, run: int, episode: int) -> int:
    """The environment seed of a training episode: a hash of (seed, run, episode)."""
    return int(np.random.SeedSequence([seed, run, episode]).generate_state(1)[0])


@dataclass
class Group:
    """Agents that share one learner: a SAC over R runs, its replay buffer, and the agents it acts for."""

    name: str
    agents: list[str]
    spec: AgentConfig
    learner: BatchedSAC
    buffer: ReplayBuffer
    low: np.ndarray
    high: np.ndarray
    last_losses: dict[str, list[float]] = field(default_factory=dict)

    def to_env(self, a: np.ndarray) -> np.ndarray:
        """Map a tanh action in [-1, 1] to the agent's Box."""
        return (self.low + (a + 1.0) * 0.5 * (self.high - self.low)).astype(np.float32)


def parse_agent_args(items: Sequence[str]) -> dict[str, str]:
    """``["uav=agents/sac.toml", "bs=agents/bs_fixed.toml"]`` -> {"uav": path, "bs": path}."""
    return dict(key_value_pairs(items, "--agent", "GROUP=SPEC, e.g. uav=agents/sac.toml"))


def assign_specs(env: UavIsacEnv, agent_args: Mapping[str, str]) -> dict[str, tuple[str, str]]:
    """For every agent, the (group name, spec path) it follows. ``uav`` covers all UAVs (shared parameters),
    ``uav_k`` one UAV, ``bs``/``bs_0`` the BS. Defaults: UAVs fly straight, the BS holds its fixed beam."""
    known = set(env.possible_agents) | {"uav", "bs"}
    unknown = sorted(set(agent_args) - known)
    if unknown:
        raise ConfigError(f"--agent {unknown[0]}=...: unknown agent group; use one of {sorted(known)}")
    out: dict[str, tuple[str, str]] = {}
    for a in env.uav_agents:
        if a in agent_args:
            out[a] = (a, agent_args[a])
        else:
            out[a] = ("uav", agent_args.get("uav", "straight_line"))
    bs = agent_args.get("bs_0", agent_args.get("bs", "bs_fixed"))
    out["bs_0"] = ("bs", bs)
    return out


class Trainer:
    """Trains every learning group of R environments (one per run) in lockstep; see the module docstring."""

    def __init__(
        self,
        envs: Sequence[UavIsacEnv],
        agent_args: Mapping[str, str],
        seed: int = 0,
        out_dir: str | Path | None = None,
        eval_every: int = 50,
        eval_episodes: int = 3,
        checkpoint_every: int = 25,
        threads: int | None = None,
    ) -> None:
        if not envs:
            raise ValueError("Trainer needs at least one environment (one per run)")
        self.envs = list(envs)
        self.n_runs = len(self.envs)
        self.seed = seed
        self.out_dir = Path(out_dir) if out_dir is not None else None
        self.eval_every = eval_every
        self.eval_episodes = eval_episodes
        self.checkpoint_every = checkpoint_every
        self.agent_args = dict(agent_args)
        if threads is not None:
            if isinstance(threads, bool) or not isinstance(threads, int) or threads < 1:
                raise ConfigError(f"threads = {threads!r}: must be an integer >= 1")
            torch.set_num_threads(threads)
        env0 = self.envs[0]
        for e in self.envs[1:]:
            if e.n_slots != env0.n_slots:
                raise ValueError(f"all runs of one Trainer need the same horizon: {e.n_slots} vs {env0.n_slots} slots")
            if e.possible_agents != env0.possible_agents or any(
                e.observation_space(a).shape != env0.observation_space(a).shape
                or e.action_space(a).shape != env0.action_space(a).shape for a in e.possible_agents
            ):
                raise ValueError("all runs of one Trainer need the same agents and space shapes")
        self.assignment = assign_specs(env0, agent_args)
        specs: dict[str, AgentSpec] = {}
        for group, path in self.assignment.values():
            specs.setdefault(group, load_agent_spec(path))
        self.scripted: dict[str, Any] = {}
        self.groups: list[Group] = []
        for gi, (group, spec) in enumerate(specs.items()):
            members = [a for a, (g, _) in self.assignment.items() if g == group]
            if isinstance(spec, ScriptedSpec):
                for a in members:
                    self.scripted[a] = spec.build()
                continue
            space = env0.action_space(members[0])
            want = {"velocity": 2, "velocity_power": 3}[spec.action] if members[0] != "bs_0" else 1
            if space.shape[0] != want:
                raise ConfigError(
                    f"--agent {group}: spec action = {spec.action!r} needs a {want}-D action, but the environment's "
                    f"{members[0]} has {space.shape[0]} (velocity_power needs --beamformer mrt_power)")
            learner = BatchedSAC(env0.observation_space(members[0]).shape[0], space.shape[0], self.n_runs, spec.sac,
                                 seed=seed * 1000 + gi)
            self.groups.append(Group(group, members, spec, learner, learner.make_buffer(),
                                     space.low.astype(float), space.high.astype(float)))
        self.episode = 0
        self.env_steps = 0
        self.metrics: list[dict[str, Any]] = []
        self._stop = False

    # ------------------------------------------------------------------------------------------- acting
    def _act(self, obs: list[dict[str, np.ndarray]], explore: bool, deterministic: bool
             ) -> tuple[list[dict[str, np.ndarray]], dict[str, np.ndarray]]:
        actions: list[dict[str, np.ndarray]] = [{} for _ in self.envs]
        raw: dict[str, np.ndarray] = {}
        for g in self.groups:
            o = np.stack([[ob[a] for a in g.agents] for ob in obs]).astype(np.float32)  # (R, n, obs)
            if explore:
                a = g.learner.random_action(len(g.agents))
            else:
                a = g.learner.act(o, deterministic=deterministic)
            raw[g.name] = a
            for r in range(self.n_runs):
                for i, agent in enumerate(g.agents):
                    actions[r][agent] = g.to_env(a[r, i])
        for agent, policy in self.scripted.items():
            for r, env in enumerate(self.envs):
                actions[r][agent] = policy.act(obs[r][agent], env.context(agent), True)
        return actions, raw

    # ------------------------------------------------------------------------------------------- episodes
    def train_episode(self) -> list[dict[str, Any]]:
        """One training episode in every run; returns the per-run metric rows."""
        t0 = time.perf_counter()
        obs = [env.reset(seed=episode_seed(self.seed, r, self.episode))[0] for r, env in enumerate(self.envs)]
        returns = np.zeros(self.n_runs)
        losses: dict[str, list[np.ndarray]] = {"alpha": [], "critic_loss": [], "actor_loss": [], "alpha_loss": []}
        infos: list[dict] = [{} for _ in self.envs]
        while self.envs[0].agents:
            warm = [g.spec.sac.warmup_steps for g in self.groups]
            explore = bool(self.groups) and self.env_steps < max(warm)
            actions, raw = self._act(obs, explore=explore, deterministic=False)
            results = [env.step(act) for env, act in zip(self.envs, actions, strict=True)]
            next_obs = [res[0] for res in results]
            infos = [res[4] for res in results]
            for g in self.groups:
                o = np.stack([[ob[a] for a in g.agents] for ob in obs])
                o2 = np.stack([[ob[a] for a in g.agents] for ob in next_obs])
                rw = np.array([[res[1][a] for a in g.agents] for res in results])
                # The horizon T_u is part of the problem (7a), not a time limit imposed on an endless task: the
                # last transition is terminal, so no value is bootstrapped from beyond q_F.
                g.buffer.add(o, raw[g.name], rw, o2, np.full_like(rw, float(not self.envs[0].agents)))
            uav_rewards = [np.mean([res[1][a] for a in self.envs[0].uav_agents]) for res in results]
            returns += np.array(uav_rewards)
            obs = next_obs
            self.env_steps += 1
            for g in self.groups:
                if self.env_steps >= g.spec.sac.warmup_steps and len(g.buffer) >= g.spec.sac.batch_size:
                    for _ in range(g.spec.sac.updates_per_step):
                        out = g.learner.update(g.buffer.sample(g.spec.sac.batch_size))
                    for k in losses:
                        losses[k].append(out[k])
        self.episode += 1
        wall = time.perf_counter() - t0
        rows = []
        for r in range(self.n_runs):
            row = {"episode": self.episode, "run": r, "reward": float(returns[r]),
                   "crb_time_avg": float(infos[r]["bs_0"]["crb_time_avg"]), "env_steps": self.env_steps,
                   "wall_s": wall, "eval_crb_time_avg": ""}
            for k, v in losses.items():
                row[k] = float(np.mean([x[r] for x in v])) if v else ""
            rows.append(row)
        if self.eval_every and self.episode % self.eval_every == 0:
            for r, crb in enumerate(self.evaluate(self.eval_episodes)):
                rows[r]["eval_crb_time_avg"] = crb
        self.metrics.extend(rows)
        return rows

    def evaluate(self, episodes: int, seed_base: int = EVAL_SEED_BASE) -> np.ndarray:
        """Deterministic evaluation of every run on fixed seeds: the mean time-averaged CRB (7a) per run."""
        crbs = np.zeros((self.n_runs, episodes))
        for i in range(episodes):
            obs = [env.reset(seed=seed_base + i)[0] for env in self.envs]
            infos: list[dict] = []
            while self.envs[0].agents:
                actions, _ = self._act(obs, explore=False, deterministic=True)
                results = [env.step(a) for env, a in zip(self.envs, actions, strict=True)]
                obs = [res[0] for res in results]
                infos = [res[4] for res in results]
            crbs[:, i] = [inf["bs_0"]["crb_time_avg"] for inf in infos]
        return crbs.mean(axis=1)

    # ------------------------------------------------------------------------------------------- persistence
    def state_dict(self) -> dict[str, Any]:
        """Learners, buffers and counters: enough to continue bit-identically at an episode boundary."""
        return {"episode": self.episode, "env_steps": self.env_steps, "seed": self.seed,
                "groups": {g.name: {"learner": g.learner.state_dict(), "buffer": g.buffer.state_dict()}
                           for g in self.groups}}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """Restore :meth:`state_dict`."""
        self.episode = int(state["episode"])
        self.env_steps = int(state["env_steps"])
        for g in self.groups:
            g.learner.load_state_dict(state["groups"][g.name]["learner"])
            g.buffer.load_state_dict(state["groups"][g.name]["buffer"])

    def save_checkpoint(self) -> None:
        """Write ``checkpoint.pt`` atomically and rewrite ``metrics.csv`` up to this episode."""
        if self.out_dir is None:
            return
        atomic_torch_save(self.state_dict(), self.out_dir / "checkpoint.pt")
        write_metrics(self.out_dir / "metrics.csv", self.metrics)

    def policies(self, run: int = 0) -> dict[str, Any]:
        """Deterministic per-agent policies of one run, for :func:`marl_isac.evaluate.evaluate`."""
        out: dict[str, Any] = dict(self.scripted)
        for g in self.groups:
            for agent in g.agents:
                out[agent] = LearnedPolicy(g, run)
        return out

    # ------------------------------------------------------------------------------------------- main loop
    def fit(self, episodes: int, progress: bool = True,
            on_episode: Callable[[Trainer, list[dict[str, Any]]], None] | None = None) -> None:
        """Train until ``episodes`` episodes are done in total (a resumed trainer continues its count).

        Ctrl-C finishes the current episode, writes a checkpoint and returns.
        """
        from tqdm import tqdm

        previous = signal.getsignal(signal.SIGINT)

        def _interrupt(signum: int, frame: Any) -> None:
            if self._stop:  # second Ctrl-C: give up at once
                signal.signal(signal.SIGINT, previous)
                raise KeyboardInterrupt
            self._stop = True

        try:
            signal.signal(signal.SIGINT, _interrupt)
        except ValueError:  # not the main thread
            pass
        bar = tqdm(total=episodes, initial=self.episode, disable=not progress, unit="ep", dynamic_ncols=True)
        t_start, steps_start = time.perf_counter(), self.env_steps
        try:
            while self.episode < episodes and not self._stop:
                rows = self.train_episode()
                if on_episode is not None:
                    on_episode(self, rows)
                sps = (self.env_steps - steps_start) * self.n_runs / max(time.perf_counter() - t_start, 1e-9)
                bar.set_postfix(reward=f"{np.mean([r['reward'] for r in rows]):.1f}",
                                crb=f"{np.mean([r['crb_time_avg'] for r in rows]):.3e}", steps_s=f"{sps:.0f}")
                bar.update(1)
                if self.checkpoint_every and self.episode % self.checkpoint_every == 0:
                    self.save_checkpoint()
        finally:
            bar.close()
            try:
                signal.signal(signal.SIGINT, previous)
            except ValueError:
                pass
        self.save_checkpoint()


class LearnedPolicy:
    """The deterministic (mean-action) policy of one run of a trained group."""

    def __init__(self, group: Group, run: int) -> None:
        self.group = group
        self.run = run

    def act(self, obs: np.ndarray, ctx: AgentContext, deterministic: bool = True) -> np.ndarray:
        """tanh(mean) of the run's actor (a sample if not deterministic), mapped to the agent's Box."""
        learner = self.group.learner
        o = np.zeros((learner.n_runs, learner.obs_dim), dtype=np.float32)
        o[self.run] = obs
        a = learner.act(o, deterministic=deterministic)[self.run]
        return self.group.to_env(a)


def write_metrics(path: Path, rows: Sequence[Mapping[str, Any]]) -> None:
    """Write the metric rows as CSV (through a temporary file, then rename)."""
    tmp = path.with_suffix(".csv.tmp")
    with tmp.open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=METRIC_FIELDS)
        w.writeheader()
        for row in rows:
            w.writerow({k: row.get(k, "") for k in METRIC_FIELDS})
    tmp.replace(path)


def read_metrics(path: str | Path) -> list[dict[str, Any]]:
    """Read ``metrics.csv`` back (numbers as floats, blanks as None)."""
    with Path(path).open() as fh:
        rows = [{k: (float(v) if v not in ("", None) else None) for k, v in row.items()} for row in csv.DictReader(fh)]
    for row in rows:
        for k in ("episode", "run", "env_steps"):
            if row.get(k) is not None:
                row[k] = int(row[k])
    return rows


# ----------------------------------------------------------------------------------------------- run directories
def make_envs(scenarios: Sequence[Scenario], beamformer: str | None) -> list[UavIsacEnv]:
    """One environment per run."""
    return [UavIsacEnv(s, beamformer=beamformer) for s in scenarios]


def start_run(out_dir: str | Path, scenarios: Sequence[Scenario], beamformer: str | None,
              agent_args: Mapping[str, str], seed: int, **kwargs: Any) -> Trainer:
    """A new run directory (refuses to overwrite an existing checkpoint) and its trainer."""
    out = Path(out_dir)
    if (out / "checkpoint.pt").exists():
        raise FileExistsError(f"{out}/checkpoint.pt exists: pass --resume to continue it, or pick another --out")
    out.mkdir(parents=True, exist_ok=True)
    trainer = Trainer(make_envs(scenarios, beamformer), agent_args, seed=seed, out_dir=out, **kwargs)
    specs = {g: Path(p).read_text() if Path(p).exists() else p for g, p in agent_args.items()}
    meta = {"scenarios": [scenario_to_dict(s) for s in scenarios], "beamformer": beamformer,
            "agent_args": dict(agent_args), "agent_specs": specs, "seed": seed,
            "trainer": {k: v for k, v in kwargs.items() if k != "threads"}}
    (out / "run.json").write_text(json.dumps(meta, indent=1, default=str))
    return trainer


def open_run(out_dir: str | Path, **kwargs: Any) -> Trainer:
    """Rebuild the trainer of an existing run directory and load its checkpoint."""
    out = Path(out_dir)
    meta_path = out / "run.json"
    if not meta_path.exists():
        raise FileNotFoundError(f"{out}: not a training run directory (no run.json)")
    meta = json.loads(meta_path.read_text())
    scenarios = [scenario_from_dict(d) for d in meta["scenarios"]]
    opts = {**meta.get("trainer", {}), **kwargs}
    trainer = Trainer(make_envs(scenarios, meta["beamformer"]), meta["agent_args"], seed=meta["seed"],
                      out_dir=out, **opts)
    ckpt = out / "checkpoint.pt"
    if ckpt.exists():
        trainer.load_state_dict(torch.load(ckpt, weights_only=False))
        if (out / "metrics.csv").exists():
            rows = read_metrics(out / "metrics.csv")
            trainer.metrics = [r for r in rows if r["episode"] is not None and r["episode"] <= trainer.episode]
    return trainer


def load_policies(run_dir: str | Path, env: UavIsacEnv | None = None, run: int = 0) -> dict[str, Any]:
    """The trained policies of ``runs/NAME`` (run index ``run``), for ``marl-isac evaluate --checkpoint``."""
    trainer = open_run(run_dir)
    trained = trainer.envs[0]
    if env is not None and env.possible_agents != trained.possible_agents:
        raise ConfigError(f"--checkpoint {run_dir}: trained for agents {trained.possible_agents}, "
                          f"the environment has {env.possible_agents}")
    if env is not None:
        for a in env.possible_agents:
            for kind, ours, theirs in (("observation", env.observation_space(a), trained.observation_space(a)),
                                       ("action", env.action_space(a), trained.action_space(a))):
                if ours.shape != theirs.shape:
                    raise ConfigError(f"--checkpoint {run_dir}: {a} was trained with {kind} shape "
                                      f"{theirs.shape}, the environment gives {ours.shape}")
    if not 0 <= run < trainer.n_runs:
        raise ConfigError(f"run = {run}: the checkpoint holds runs 0..{trainer.n_runs - 1}")
    return trainer.policies(run)
