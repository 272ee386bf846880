"""Quick start: the paper's scenario in five minutes of reading.

Builds the PettingZoo environment, flies the straight line and a hover policy with the exact beamformer and with
no UAV at all, and prints the time-averaged CRB (7a) of each; then shows one slot's physics.

    .venv/bin/python examples/quickstart.py
"""

from __future__ import annotations

from marl_isac.agents.scripted import FixedBeam, HoverAt, StraightLine
from marl_isac.envs.uav_isac import parallel_env
from marl_isac.evaluate import evaluate


def main() -> None:
    """Compare three methods on the paper scenario and print one slot's infos."""
    for beamformer, uav in (("off", StraightLine()), ("exact", StraightLine()), ("exact", HoverAt((38.0, 30.0)))):
        env = parallel_env("paper", beamformer=beamformer)
        result = evaluate(env, {"uav_0": uav, "bs_0": FixedBeam(1.0)}, episodes=5, seed=0)
        print(f"{beamformer:>5} + {type(uav).__name__:<12} time-averaged CRB = {result['crb_time_avg']:.4e} rad^2")

    env = parallel_env("paper", beamformer="exact")
    obs, infos = env.reset(seed=0)
    obs, rewards, terminations, truncations, infos = env.step(
        {"uav_0": env.action_space("uav_0").sample(), "bs_0": env.action_space("bs_0").sample()})
    print("observation of uav_0 (x, y, distance to q_F, log CRB):", obs["uav_0"])
    print("infos of uav_0:", {k: v for k, v in infos["uav_0"].items()})


if __name__ == "__main__":
    main()
