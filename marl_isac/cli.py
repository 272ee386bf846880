"""The ``marl-isac`` command line: evaluate, train, oracle, reproduce, view."""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from typing import Any

from marl_isac.errors import ConfigError


def _overrides(pairs: Sequence[str]) -> dict[str, Any]:
    """Parse ``--set key=value`` pairs (values as TOML scalars: numbers, true/false, "strings")."""
    import tomllib

    out: dict[str, Any] = {}
    for pair in pairs:
        if "=" not in pair:
            raise ConfigError(f"--set {pair!r}: must be KEY=VALUE, e.g. --set radio.sinr_threshold_db=5")
        key, value = pair.split("=", 1)
        try:
            out[key.strip()] = tomllib.loads(f"v = {value.strip()}")["v"]
        except tomllib.TOMLDecodeError:
            out[key.strip()] = value.strip()
    return out


def _add_env_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--env", default="envs/paper.toml", help="scenario TOML file or name in envs/ (default: paper)")
    p.add_argument("--beamformer", default=None, choices=["exact", "sdr", "mrt", "mrt_power", "off"],
                   help="beamformer service (default: the scenario's beamformer.kind)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a scenario field in TOML terms, e.g. --set uav.power_dbm=37 (repeatable)")
    p.add_argument("--seed", type=int, default=0)


def _make_env(args: argparse.Namespace, **kwargs: Any):
    from marl_isac.envs.uav_isac import parallel_env

    return parallel_env(args.env, beamformer=args.beamformer, **_overrides(args.set), **kwargs)


def _cmd_evaluate(args: argparse.Namespace) -> int:
    from marl_isac.agents.scripted import FixedBeam, parse_policy
    from marl_isac.evaluate import evaluate

    env = _make_env(args)
    if args.checkpoint:
        from marl_isac.train import load_policies

        policies = load_policies(args.checkpoint, env)
    else:
        uav = parse_policy(args.policy)
        policies = {a: uav for a in env.uav_agents}
        policies["bs_0"] = FixedBeam(args.bs_rho)
    summary = evaluate(env, policies, args.episodes, args.seed)
    summary.update({"env": env.scenario.name, "beamformer": env.beamformer.name,
                    "policy": "checkpoint:" + args.checkpoint if args.checkpoint else args.policy})
    if args.json:
        print(json.dumps(summary))
    else:
        for k, v in summary.items():
            print(f"{k:>18}: {v}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of every sub-command."""
    parser = argparse.ArgumentParser(prog="marl-isac", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)

    ev = sub.add_parser("evaluate", help="fly a scripted or trained policy through a scenario, print metrics")
    _add_env_args(ev)
    ev.add_argument("--policy", default="straight_line", help="'straight_line' or 'hover_at X,Y'")
    ev.add_argument("--checkpoint", default=None, help="a training run directory (runs/NAME) to evaluate")
    ev.add_argument("--bs-rho", type=float, default=1.0, help="BS beam parameter for bs.beam = 'param'")
    ev.add_argument("--episodes", type=int, default=10)
    ev.add_argument("--json", action="store_true", help="print one JSON object")
    ev.add_argument("--rerun", default=None, metavar="PATH.rrd", help="record the episodes to a Rerun file")
    ev.set_defaults(func=_cmd_evaluate)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``marl-isac`` console script."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except (ConfigError, ValueError) as exc:
        print(f"marl-isac {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
