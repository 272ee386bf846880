"""Golden rollouts: the behaviour that a redesign of the physics/env path must preserve (issue: one batched path).

Each case is computed from public APIs only (the environment, scripted policies, the oracle, the trainer), so the
same functions regenerate the records from any later version of the code. ``python -m tests.golden.make`` writes
``tests/golden/golden.npz``; ``tests/test_golden.py`` recomputes every case and compares.

What is recorded per rollout case (one episode per seed): every agent's observations and rewards, the UAV
trajectory, the per-target CRB, the per-CU SINR (dB) and the UAV AN powers of every slot. Scripted actions only
(straight lines, or seeded uniform random velocities for the single UAV, whose safety projection is a closed form).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

#: (name, scenario, beamformer, action rule, seeds)
ROLLOUT_CASES: tuple[tuple[str, str, str, str, tuple[int, ...]], ...] = (
    ("paper_exact_straight", "paper", "exact", "straight", (0, 1)),
    ("paper_exact_random", "paper", "exact", "random", (2, 3)),
    ("paper_sdr_straight", "paper", "sdr", "straight", (0,)),
    ("paper_sdr_random", "paper", "sdr", "random", (4,)),
    ("paper_mrt_random", "paper", "mrt", "random", (5,)),
    ("paper_mrt_power_random", "paper", "mrt_power", "random", (6,)),
    ("paper_off_random", "paper", "off", "random", (7,)),
    ("three_uav_exact_straight", "three_uav", "exact", "straight", (0,)),
    ("two_uav_two_target_mrt_straight", "two_uav_two_target", "mrt", "straight", (0,)),
)

SAC_EPISODES = 20


def _make_env(scenario: str, beamformer: str) -> Any:
    from marl_isac.envs.uav_isac import parallel_env

    return parallel_env(scenario, beamformer=beamformer)


def _policies(env: Any, rule: str, seed: int) -> dict[str, Callable[[str, Any], np.ndarray]]:
    from marl_isac.agents.scripted import FixedBeam, StraightLine

    rng = np.random.default_rng([seed, 0x901D])
    straight = StraightLine()
    fixed = FixedBeam(1.0)

    def uav(agent: str, obs: Any) -> np.ndarray:
        ctx = env.context(agent)
        if rule == "straight":
            return straight.act(obs, ctx, True)
        return rng.uniform(-1.0, 1.0, size=env.action_space(agent).shape).astype(np.float32)

    def bs(agent: str, obs: Any) -> np.ndarray:
        return fixed.act(obs, None, True)

    return {a: (bs if a.startswith("bs") else uav) for a in env.possible_agents}


def rollout_record(scenario: str, beamformer: str, rule: str, seed: int) -> dict[str, np.ndarray]:
    """One episode's arrays (see the module docstring); keys are flat strings."""
    env = _make_env(scenario, beamformer)
    policies = _policies(env, rule, seed)
    obs, infos = env.reset(seed=seed)
    rec: dict[str, list[Any]] = {"crb": [], "sinr_db": [], "uav_power_w": []}
    for a in env.possible_agents:
        rec[f"obs/{a}"] = [obs[a]]
        rec[f"reward/{a}"] = []

    def keep(infos: dict) -> None:
        info = infos["bs_0"]
        rec["crb"].append(np.asarray(info["crb"], dtype=float))
        rec["sinr_db"].append(np.asarray(info["sinr_db"], dtype=float))
        rec["uav_power_w"].append(np.asarray(info["uav_power_w"], dtype=float))

    keep(infos)
    while env.agents:
        actions = {a: policies[a](a, obs[a]) for a in env.agents}
        obs, rewards, _, _, infos = env.step(actions)
        for a in env.possible_agents:
            rec[f"obs/{a}"].append(obs[a])
            rec[f"reward/{a}"].append(rewards[a])
        keep(infos)
    out = {k: np.asarray(v, dtype=float) for k, v in rec.items()}
    out["trajectory"] = np.asarray(env.trajectory, dtype=float)
    return out


def oracle_record() -> dict[str, np.ndarray]:
    """The single-UAV DP oracle on the paper scenario (spacing 1 m, 64 fading samples, seed 0)."""
    from marl_isac.agents.oracle import optimal_trajectory
    from marl_isac.config import load_scenario

    result = optimal_trajectory(load_scenario("paper"), spacing=1.0, n_fading=64, seed=0)
    return {"path": np.asarray(result.path, dtype=float), "crb_time_avg": np.asarray(result.crb_time_avg)}


def sac_record() -> dict[str, np.ndarray]:
    """A 20-episode run of the paper's SAC (agents/sac_paper.toml, Algorithm 2) on the paper scenario at seed 0 (one
    thread): per-episode reward and CRB."""
    from marl_isac.config import load_scenario
    from marl_isac.train import Trainer, make_envs

    trainer = Trainer(make_envs([load_scenario("paper")], "exact"), {"uav": "sac_paper", "bs": "bs_fixed"}, seed=0,
                      eval_every=0, threads=1)
    trainer.fit(SAC_EPISODES, progress=False)
    rows = [r for r in trainer.metrics if r["run"] == 0]
    out = {"reward": np.array([r["reward"] for r in rows]), "crb_time_avg": np.array([r["crb_time_avg"] for r in rows])}
    for key in ("critic_loss", "actor_loss", "alpha"):
        out[key] = np.array([np.nan if r[key] == "" else r[key] for r in rows], dtype=float)
    return out


def all_records() -> dict[str, np.ndarray]:
    """Every case flattened into one ``name/key`` dictionary (the layout of golden.npz)."""
    flat: dict[str, np.ndarray] = {}
    for name, scenario, beamformer, rule, seeds in ROLLOUT_CASES:
        for seed in seeds:
            for k, v in rollout_record(scenario, beamformer, rule, seed).items():
                flat[f"{name}/seed{seed}/{k}"] = v
    for k, v in oracle_record().items():
        flat[f"oracle/{k}"] = v
    for k, v in sac_record().items():
        flat[f"sac/{k}"] = v
    return flat
