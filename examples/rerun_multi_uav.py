"""Record a multi-UAV episode flown by scripted policies to a Rerun file.

UAV 0 flies to a hover point near the target and waits there (``HoverAt``) before leaving for q_F just in time;
the other UAVs fly straight from q_I to q_F (``StraightLine``); the BS keeps its fixed sensing beam. The null-space
beamformer ("exact") or MRT ("mrt") designs every UAV's AN beam each slot.

    .venv/bin/python examples/rerun_multi_uav.py                       # -> runs/multi_uav.rrd
    .venv/bin/python examples/rerun_multi_uav.py out.rrd --env envs/two_uav.toml --beamformer mrt
    marl-isac view runs/multi_uav.rrd                                   # or: ... --web
"""

from __future__ import annotations

import argparse
from pathlib import Path

from marl_isac.agents.scripted import FixedBeam, HoverAt, StraightLine
from marl_isac.envs.uav_isac import parallel_env
from marl_isac.evaluate import rollout
from marl_isac.viz.rerun import RerunRecorder


def main(argv: list[str] | None = None) -> int:
    """Fly one episode, record it, print the time-averaged CRB and where the file is."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("out", nargs="?", default="runs/multi_uav.rrd", help="the .rrd file to write")
    parser.add_argument("--env", default="envs/three_uav.toml", help="a multi-UAV scenario (three_uav, two_uav)")
    parser.add_argument("--beamformer", default="exact", choices=["exact", "mrt"])
    parser.add_argument("--hover", default="30,30", help="UAV 0's hover point X,Y in metres")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--spawn", action="store_true", help="also stream live to a native viewer (needs a display)")
    args = parser.parse_args(argv)

    env = parallel_env(args.env, beamformer=args.beamformer)
    if env.n_uavs < 2:
        parser.error(f"{args.env} has {env.n_uavs} UAV: use a multi-UAV scenario")
    hover = [float(x) for x in args.hover.split(",")]
    policies = {agent: StraightLine() for agent in env.uav_agents}
    policies[env.uav_agents[0]] = HoverAt(hover)
    policies["bs_0"] = FixedBeam(1.0)
    with RerunRecorder(Path(args.out), application_id="marl_isac_multi_uav", spawn=args.spawn) as recorder:
        result = rollout(env, policies, seed=args.seed, deterministic=True, on_step=recorder.on_step)
    print(f"{env.scenario.name} / {args.beamformer}: {env.n_uavs} UAVs, time-averaged CRB {result.crb_time_avg:.4e} "
          f"rad^2 -> {args.out} (open with: marl-isac view {args.out})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
