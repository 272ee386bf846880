"""Train Stable-Baselines3's SAC on one UAV of the paper scenario and compare it with our SAC and the baselines.

SB3 learns on :class:`~marl_isac.envs.wrappers.SingleUavEnv` (the BS holds its fixed beam, the beamformer is
Algorithm 1, ``"exact"``) with the hyperparameters of ``agents/sac_paper.toml`` (Table I): three hidden ReLU layers of
128 units in the actor and in each of the two critics, one learning rate 3e-4, batch 128, gamma 0.99, tau 0.005,
a 100k replay buffer, 1000 uniform warm-up steps, one gradient step per environment step, and a learned
temperature starting at 0.2 with target entropy -|A| = -2. As in our Trainer, the last slot of an episode is
terminal (no value is bootstrapped past q_F) and training episode k is reset with the seed our Trainer uses for
run 0's episode k, so both learners see the same fading.

The deterministic policy is then scored through our evaluation path (:func:`marl_isac.evaluate.evaluate`) on fixed
seeds, next to the straight line (same beamformer) and the no-UAV baseline (beamformer ``"off"``). ``--ours``
also trains our :class:`~marl_isac.train.Trainer` with the same budget in the same process, so the comparison
is measured on one machine in one run. One JSON line goes to stdout.

    .venv/bin/pip install -e '.[sb3]'
    .venv/bin/python examples/sb3_single_agent.py --episodes 300 --seed 0 --ours --threads 1
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import gymnasium
import numpy as np
import torch

from marl_isac.agents.policy import AgentContext, Policy
from marl_isac.agents.sac import SACConfig, load_sac_config
from marl_isac.agents.scripted import FixedBeam, StraightLine
from marl_isac.config import load_scenario
from marl_isac.envs.uav_isac import UavIsacEnv
from marl_isac.envs.wrappers import SingleUavEnv
from marl_isac.evaluate import evaluate
from marl_isac.train import Trainer, episode_seed, make_envs

SCENARIO = "paper"
BEAMFORMER = "exact"
AGENT = "uav_0"
SAC_SPEC = Path(__file__).resolve().parents[1] / "agents" / "sac_paper.toml"
EVAL_SEED = 12_345
EVAL_EPISODES = 10


class EpisodeSeeds(gymnasium.Wrapper):
    """Reset episode k with :func:`marl_isac.train.episode_seed` ``(seed, 0, k)``, as our Trainer does for run 0.

    The ``seed`` passed to :meth:`reset` (SB3 passes the model's seed on the first reset only) is ignored.
    """

    def __init__(self, env: gymnasium.Env, seed: int) -> None:
        super().__init__(env)
        self.base_seed = seed
        self.episodes = 0

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Any, dict]:
        """Start the next episode with its Trainer seed."""
        out = self.env.reset(seed=episode_seed(self.base_seed, 0, self.episodes), options=options)
        self.episodes += 1
        return out


class SB3Policy:
    """A trained SB3 model as a :class:`~marl_isac.agents.policy.Policy` for :func:`marl_isac.evaluate.evaluate`."""

    def __init__(self, model: Any) -> None:
        self.model = model

    def act(self, obs: np.ndarray, ctx: AgentContext, deterministic: bool = True) -> np.ndarray:
        """``model.predict``'s action (tanh of the mean when deterministic), already rescaled to the agent's Box."""
        action, _ = self.model.predict(obs, deterministic=deterministic)
        return np.asarray(action, dtype=np.float32)


def sb3_sac_kwargs(cfg: SACConfig, learning_starts: int | None = None) -> dict[str, Any]:
    """The keyword arguments of ``stable_baselines3.SAC`` that reproduce our SAC configuration ``cfg``.

    ``learning_starts`` overrides ``cfg.warmup_steps`` (for quick tests). SB3 has one learning rate for the
    actor, the critics and the temperature, so the three of ``cfg`` must agree.
    """
    if not cfg.lr_actor == cfg.lr_critic == cfg.lr_alpha:
        raise ValueError(f"SB3 uses one learning rate; the spec has lr_actor = {cfg.lr_actor}, "
                         f"lr_critic = {cfg.lr_critic}, lr_alpha = {cfg.lr_alpha}")
    net = [cfg.hidden] * cfg.layers
    return {
        "learning_rate": cfg.lr_actor,
        "buffer_size": cfg.buffer_size,
        "learning_starts": cfg.warmup_steps if learning_starts is None else learning_starts,
        "batch_size": cfg.batch_size,
        "tau": cfg.tau,
        "gamma": cfg.gamma,
        "train_freq": 1,
        "gradient_steps": cfg.updates_per_step,
        "ent_coef": f"auto_{cfg.init_alpha}" if cfg.autotune else cfg.init_alpha,
        "target_entropy": "auto" if cfg.target_entropy is None else cfg.target_entropy,
        # the horizon's last slot is terminal, as in our Trainer: no bootstrap from a truncated episode's end
        "replay_buffer_kwargs": {"handle_timeout_termination": False},
        "policy_kwargs": {"net_arch": {"pi": net, "qf": net}, "activation_fn": torch.nn.ReLU, "n_critics": 2},
    }


def train_sb3(episodes: int, seed: int, learning_starts: int | None = None,
              spec: str | Path = SAC_SPEC) -> tuple[Any, dict[str, Any]]:
    """Train SB3's SAC for ``episodes`` full episodes; returns the model and {train_wall_s, timesteps}."""
    from stable_baselines3 import SAC

    env = EpisodeSeeds(SingleUavEnv(SCENARIO, beamformer=BEAMFORMER, agent=AGENT), seed)
    horizon = env.unwrapped.scenario.n_slots
    kwargs = sb3_sac_kwargs(load_sac_config(spec).sac, learning_starts)
    if kwargs["target_entropy"] == "auto":
        kwargs["target_entropy"] = -float(np.prod(env.action_space.shape))
    model = SAC("MlpPolicy", env, seed=seed, device="cpu", verbose=0, **kwargs)
    timesteps = horizon * episodes
    t0 = time.perf_counter()
    model.learn(total_timesteps=timesteps, progress_bar=False)
    wall = time.perf_counter() - t0
    env.close()
    return model, {"train_wall_s": wall, "timesteps": int(model.num_timesteps)}


def train_ours(episodes: int, seed: int, learning_starts: int | None = None,
               spec: str | Path = SAC_SPEC, threads: int | None = 1) -> tuple[Trainer, dict[str, Any]]:
    """Train our Trainer (``spec`` for the UAV, the BS's fixed beam) for ``episodes`` episodes."""
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(spec)
        if learning_starts is not None:
            text, n = re.subn(r"(?m)^warmup_steps\s*=\s*[0-9_]+", f"warmup_steps = {learning_starts}",
                              path.read_text())
            if n != 1:
                raise ValueError(f"{spec}: expected one 'warmup_steps = N' line to override, found {n}")
            path = Path(tmp) / "sac_paper.toml"
            path.write_text(text)
        trainer = Trainer(make_envs([load_scenario(SCENARIO)], BEAMFORMER),
                          {"uav": str(path), "bs": "bs_fixed"}, seed=seed, eval_every=0, checkpoint_every=0,
                          threads=threads)
        t0 = time.perf_counter()
        trainer.fit(episodes, progress=False)
        wall = time.perf_counter() - t0
    return trainer, {"train_wall_s": wall, "timesteps": int(trainer.env_steps)}


def score(policy: Policy | None, beamformer: str = BEAMFORMER, episodes: int = EVAL_EPISODES,
          seed: int = EVAL_SEED) -> dict[str, Any]:
    """Our evaluation of ``policy`` for UAV 0 (``None``: the straight line), the BS at its fixed beam and any other
    UAV flying straight, on seeds seed, seed + 1, ..."""
    env = UavIsacEnv(SCENARIO, beamformer=beamformer)
    policies: dict[str, Policy] = {a: StraightLine() for a in env.uav_agents}
    if policy is not None:
        policies[AGENT] = policy
    policies["bs_0"] = FixedBeam(1.0)
    out = evaluate(env, policies, episodes, seed)
    env.close()
    return out


def compare(episodes: int = 300, seed: int = 0, ours: bool = False, learning_starts: int | None = None,
            eval_episodes: int = EVAL_EPISODES, eval_seed: int = EVAL_SEED, threads: int | None = 1
            ) -> dict[str, Any]:
    """Train SB3 (and with ``ours`` our Trainer), evaluate them and the baselines on the same seeds; the JSON."""
    import stable_baselines3

    if threads is not None:
        torch.set_num_threads(threads)
    load_start = os.getloadavg()[0]
    model, sb3_train = train_sb3(episodes, seed, learning_starts)
    learned = score(SB3Policy(model), episodes=eval_episodes, seed=eval_seed)
    straight = score(None, episodes=eval_episodes, seed=eval_seed)
    no_uav = score(None, beamformer="off", episodes=eval_episodes, seed=eval_seed)
    out: dict[str, Any] = {
        "crb_time_avg": learned["crb_time_avg"],
        "crb_time_avg_std": learned["crb_time_avg_std"],
        "straight_line_crb_time_avg": straight["crb_time_avg"],
        "no_uav_crb_time_avg": no_uav["crb_time_avg"],
        "vs_straight_line": learned["crb_time_avg"] / straight["crb_time_avg"],
        "train_wall_s": sb3_train["train_wall_s"],
        "timesteps": sb3_train["timesteps"],
        "final_position": learned["final_position"],
        "sinr_violations": learned["sinr_violations"],
    }
    if ours:
        trainer, ours_train = train_ours(episodes, seed, learning_starts, threads=threads)
        mine = score(trainer.policies(0)[AGENT], episodes=eval_episodes, seed=eval_seed)
        out.update({
            "ours_crb_time_avg": mine["crb_time_avg"],
            "ours_crb_time_avg_std": mine["crb_time_avg_std"],
            "ours_vs_straight_line": mine["crb_time_avg"] / straight["crb_time_avg"],
            "ours_train_wall_s": ours_train["train_wall_s"],
            "ours_timesteps": ours_train["timesteps"],
            "ours_final_position": mine["final_position"],
            "ours_sinr_violations": mine["sinr_violations"],
        })
    out.update({
        "episodes": episodes, "seed": seed, "eval_episodes": eval_episodes, "eval_seed": eval_seed,
        "learning_starts": model.learning_starts, "threads": torch.get_num_threads(),
        "sb3_version": stable_baselines3.__version__, "torch_version": torch.__version__,
        "load_avg_1m": [load_start, os.getloadavg()[0]],
    })
    return out


def main(argv: list[str] | None = None) -> int:
    """Parse the options, run :func:`compare` and print its JSON line."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--episodes", type=int, default=300, help="training episodes (timesteps = 60 x episodes)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=1, help="torch.set_num_threads")
    parser.add_argument("--ours", action="store_true",
                        help="also train our Trainer (agents/sac_paper.toml), same budget")
    parser.add_argument("--learning-starts", type=int, default=None,
                        help="override the warm-up of agents/sac_paper.toml (1000) for both learners")
    parser.add_argument("--eval-episodes", type=int, default=EVAL_EPISODES)
    parser.add_argument("--eval-seed", type=int, default=EVAL_SEED)
    args = parser.parse_args(argv)
    if args.episodes < 1 or args.threads < 1 or args.eval_episodes < 1:
        parser.error("--episodes, --threads and --eval-episodes must be >= 1")
    try:
        import stable_baselines3  # noqa: F401
    except ImportError:
        parser.error("stable-baselines3 is not installed: .venv/bin/pip install -e '.[sb3]'")
    out = compare(args.episodes, args.seed, args.ours, args.learning_starts, args.eval_episodes, args.eval_seed,
                  args.threads)
    bad = [k for k, v in out.items() if isinstance(v, float) and not math.isfinite(v)]
    print(json.dumps(out))
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
