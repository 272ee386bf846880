"""Roll policies through the environment and summarise the sensing and communication metrics of Sec. IV."""

from __future__ import annotations

import numbers
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field

import numpy as np

from marl_isac.agents.policy import Policy
from marl_isac.envs.uav_isac import UavIsacEnv
from marl_isac.status import Feasibility

_INFEASIBLE = int(Feasibility.INFEASIBLE)


@dataclass
class EpisodeResult:
    """One episode: the time-averaged CRB (7a), per-slot histories, returns and the path.

    ``min_separation_m`` is the smallest horizontal distance between two UAVs over the episode's positions (m),
    ``None`` for one UAV.
    """

    crb_time_avg: float
    crb: np.ndarray  # (N_u,) mean-over-targets CRB per visited position
    sinr_db: np.ndarray  # (N_u, C)
    uav_power_w: np.ndarray  # (N_u, K)
    trajectory: np.ndarray  # (N_u, K, 3)
    returns: dict[str, float] = field(default_factory=dict)
    sinr_violations: int = 0
    infeasible_slots: int = 0
    min_separation_m: float | None = None


def rollout(
    env: UavIsacEnv,
    policies: Mapping[str, Policy],
    seed: int | None,
    deterministic: bool = True,
    on_step: Callable[[UavIsacEnv, dict, dict, dict], None] | None = None,
) -> EpisodeResult:
    """Run one episode with one policy per agent; ``on_step(env, actions, rewards, infos)`` sees every slot
    (``actions``/``rewards`` are empty for the reset slot).

    Raises:
        TypeError: ``env`` is not an environment (e.g. a scenario name: build it with ``parallel_env``) or a policy
            has no ``act``. ValueError: a missing or unknown agent in ``policies``.
    """
    if not isinstance(env, UavIsacEnv):
        raise TypeError(f"env = {env!r}: must be a UavIsacEnv (marl_isac.envs.parallel_env(scenario))")
    if not isinstance(policies, Mapping):
        raise TypeError(f"policies = {policies!r}: must be a mapping agent -> policy")
    missing = [a for a in env.possible_agents if a not in policies]
    if missing:
        raise ValueError(f"no policy for agents {missing}: give one per agent of {env.possible_agents}")
    unknown = [a for a in policies if a not in env.possible_agents]
    if unknown:
        raise ValueError(f"policies for unknown agents {unknown}: the agents are {env.possible_agents}")
    for a, p in policies.items():
        if not callable(getattr(p, "act", None)):
            raise TypeError(f"policies[{a!r}] = {p!r}: must have an act(obs, ctx, deterministic) method")
    obs, infos = env.reset(seed=seed)
    gamma_db = env.scenario.radio.sinr_threshold_db
    slots = [infos["bs_0"]]  # the shared info of every slot, the reset slot first
    returns = dict.fromkeys(env.possible_agents, 0.0)
    if on_step is not None:
        on_step(env, {}, {}, infos)
    while env.agents:
        actions = {a: policies[a].act(obs[a], env.context(a), deterministic) for a in env.agents}
        obs, rewards, _, _, infos = env.step(actions)
        for a, r in rewards.items():
            returns[a] += r
        slots.append(infos["bs_0"])
        if on_step is not None:
            on_step(env, actions, rewards, infos)
    sinr_arr = np.array([info["sinr_db"] for info in slots])
    power_arr = np.array([info["uav_power_w"] for info in slots])
    infeasible = sum(int(info["feasibility"] == _INFEASIBLE) for info in slots)
    # a violation is a slot where the UAVs' AN pushed a CU below gamma (infeasible slots with w = 0 are not)
    violations = int(np.sum(np.any(sinr_arr < gamma_db - 1e-6, axis=1) & np.any(power_arr > 0, axis=1)))
    crb = env.crb_history
    return EpisodeResult(
        crb_time_avg=float(np.mean(crb)), crb=crb, sinr_db=sinr_arr, uav_power_w=power_arr,
        trajectory=env.trajectory, returns=returns, sinr_violations=violations, infeasible_slots=infeasible,
        min_separation_m=float(min(info["min_separation_m"] for info in slots)) if env.n_uavs > 1 else None,
    )


def summarize(results: list[EpisodeResult]) -> dict:
    """The JSON summary of ``marl-isac evaluate`` over episodes (strict JSON: no NaN or infinity).

    ``min_separation_m`` is the smallest UAV pair distance (horizontal, m) over all episodes, ``None`` (JSON null)
    for one UAV.
    """
    crb = np.array([r.crb_time_avg for r in results])
    separations = [r.min_separation_m for r in results if r.min_separation_m is not None]
    return {
        "crb_time_avg": float(np.mean(crb)),
        "crb_time_avg_std": float(np.std(crb, ddof=1)) if len(crb) > 1 else 0.0,
        "episodes": len(results),
        "sinr_min_db": float(min(np.min(r.sinr_db) for r in results)),
        "sinr_violations": int(sum(r.sinr_violations for r in results)),
        "infeasible_slots": int(sum(r.infeasible_slots for r in results)),
        "uav_power_mean_w": float(np.mean([np.mean(r.uav_power_w) for r in results])),
        "min_separation_m": float(min(separations)) if separations else None,
        "final_position": results[-1].trajectory[-1, :, :].tolist(),
        "returns": {a: float(np.mean([r.returns[a] for r in results])) for a in results[0].returns},
    }


def evaluate(env: UavIsacEnv, policies: Mapping[str, Policy], episodes: int, seed: int,
             on_step: Callable[[UavIsacEnv, dict, dict, dict], None] | None = None) -> dict:
    """Run ``episodes`` episodes with seeds seed, seed + 1, ... and summarise them (see :func:`summarize`);
    ``on_step`` is passed to every :func:`rollout` (e.g. a Rerun recorder's hook)."""
    if isinstance(episodes, bool) or not isinstance(episodes, numbers.Integral) or episodes < 1:
        raise ValueError(f"episodes = {episodes!r}: must be an integer >= 1")
    if isinstance(seed, bool) or not isinstance(seed, numbers.Integral) or seed < 0:
        raise ValueError(f"seed = {seed!r}: must be an integer >= 0 (episode i uses seed + i)")
    return summarize([rollout(env, policies, seed + i, on_step=on_step) for i in range(episodes)])
