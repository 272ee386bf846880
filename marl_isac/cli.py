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

    from marl_isac.config import key_value_pairs

    out: dict[str, Any] = {}
    for key, value in key_value_pairs(pairs, "--set", "KEY=VALUE, e.g. --set radio.sinr_threshold_db=5"):
        try:
            out[key] = tomllib.loads(f"v = {value}")["v"]
        except tomllib.TOMLDecodeError:
            out[key] = value
    return out


def _add_env_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--env", default="envs/paper.toml", help="scenario TOML file or name in envs/ (default: paper)")
    p.add_argument("--beamformer", default=None, choices=["exact", "sdr", "mrt", "mrt_power", "off"],
                   help="beamformer service (default: the scenario's beamformer.kind)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a scenario field in TOML terms, e.g. --set uav.power_dbm=37 (repeatable)")
    p.add_argument("--seed", type=_at_least(0), default=0)


def _at_least(lo: int) -> Any:
    """An argparse ``type`` for integers >= ``lo`` with a message naming the allowed range."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r}: must be an integer >= {lo}") from None
        if value < lo:
            raise argparse.ArgumentTypeError(f"{value}: must be an integer >= {lo}")
        return value

    return parse


def _print_result(result: dict[str, Any], as_json: bool) -> None:
    """One JSON object (``--json``), or one ``key: value`` line per field."""
    if as_json:
        print(json.dumps(result))
        return
    width = max(len(k) for k in result)
    for k, v in result.items():
        print(f"{k:>{width}}: {v}")


def _make_env(args: argparse.Namespace, **kwargs: Any):
    from marl_isac.envs.uav_isac import parallel_env

    return parallel_env(args.env, beamformer=args.beamformer, **_overrides(args.set), **kwargs)


def _open_recorder(path: str | None) -> Any:
    """A :class:`~marl_isac.viz.rerun.RerunRecorder` saving to ``path`` (``--rerun``), or None."""
    if not path:
        return None
    from marl_isac.viz.rerun import RerunRecorder

    return RerunRecorder(path)


def _cmd_view(args: argparse.Namespace) -> int:
    from marl_isac.viz.rerun import view

    return view(args.path, web=args.web, port=args.port, web_port=args.web_port, dry_run=args.dry_run)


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
    recorder = _open_recorder(args.rerun)
    try:
        summary = evaluate(env, policies, args.episodes, args.seed,
                           on_step=recorder.on_step if recorder is not None else None)
    finally:
        if recorder is not None:
            recorder.close()
            print(f"recorded {args.episodes} episode(s) to {args.rerun}; open with: marl-isac view {args.rerun}",
                  file=sys.stderr)
    summary.update({"env": env.scenario.name, "beamformer": env.beamformer.name,
                    "policy": "checkpoint:" + args.checkpoint if args.checkpoint else args.policy})
    _print_result(summary, args.json)
    return 0


def _cmd_train(args: argparse.Namespace) -> int:
    from marl_isac.config import load_scenario
    from marl_isac.train import open_run, parse_agent_args, start_run

    opts = {"eval_every": args.eval_every, "eval_episodes": args.eval_episodes,
            "checkpoint_every": args.checkpoint_every}
    if args.resume:
        trainer = open_run(args.out, threads=args.threads)
        print(f"resuming {args.out} at episode {trainer.episode}", file=sys.stderr)
    else:
        scenario = load_scenario(args.env, **_overrides(args.set))
        agent_args = parse_agent_args(args.agent or ["uav=agents/sac.toml", "bs=agents/bs_fixed.toml"])
        seeds = [scenario] * args.runs
        trainer = start_run(args.out, seeds, args.beamformer, agent_args, args.seed, threads=args.threads, **opts)
    recorder = _open_recorder(args.rerun)
    try:
        trainer.fit(args.episodes, progress=not args.no_progress,
                    on_episode=recorder.on_episode if recorder is not None else None)
        if recorder is not None and trainer.episode >= args.episodes:
            from marl_isac.viz.rerun import record_evaluation_episode

            record_evaluation_episode(recorder, trainer)
    finally:
        if recorder is not None:
            recorder.close()
            print(f"recorded training curves (and one evaluation episode) to {args.rerun}", file=sys.stderr)
    if trainer.episode < args.episodes:
        print(f"interrupted: checkpoint saved at episode {trainer.episode}; continue with --resume", file=sys.stderr)
        return 0
    crb = trainer.evaluate(args.eval_episodes)
    summary = {"out": str(args.out), "episodes": trainer.episode, "env_steps": trainer.env_steps,
               "eval_crb_time_avg": crb.tolist()}
    print(json.dumps(summary))
    return 0


def _cmd_oracle(args: argparse.Namespace) -> int:
    import time

    from marl_isac.agents.oracle import optimal_trajectory, oracle_policy
    from marl_isac.agents.scripted import FixedBeam
    from marl_isac.config import load_scenario
    from marl_isac.envs.uav_isac import parallel_env
    from marl_isac.evaluate import evaluate

    scenario = load_scenario(args.env, **_overrides(args.set))
    t0 = time.perf_counter()
    result = optimal_trajectory(scenario, spacing=args.spacing, n_fading=args.n_fading, seed=args.seed)
    wall = time.perf_counter() - t0
    env = parallel_env(scenario, beamformer="exact")
    summary = evaluate(env, {"uav_0": oracle_policy(result), "bs_0": FixedBeam(scenario.bs.beam_param)},
                       args.episodes, args.seed)
    out = {"crb_time_avg": summary["crb_time_avg"], "crb_time_avg_std": summary["crb_time_avg_std"],
           "crb_time_avg_expected": result.crb_time_avg, "episodes": summary["episodes"],
           "path": result.path.tolist(), "spacing": result.spacing, "n_fading": result.n_fading,
           "wall_s": wall, "eval_wall_s": time.perf_counter() - t0 - wall, "env": scenario.name,
           "beamformer": "exact", "policy": "oracle"}
    _print_result(out, args.json)
    return 0


def _cmd_reproduce(args: argparse.Namespace) -> int:
    from marl_isac.experiments import parse_cli_config, reproduce

    cfg = parse_cli_config(args.quick, args.smoke, args.episodes, args.seeds)
    result = reproduce(args.out, cfg, backend=args.backend, workers=args.workers)
    if args.rerun:
        from marl_isac.experiments import record_reproduction

        record_reproduction(args.out, args.rerun)
        print(f"recorded the proposed method to {args.rerun}; open with: marl-isac view {args.rerun}", file=sys.stderr)
    held = sum(bool(c["holds"]) for c in result["claims"])
    for c in result["claims"]:
        print(f"[{'holds' if c['holds'] else 'fails'}] {c['claim']}: {c['numbers']}")
    print(f"{held}/{len(result['claims'])} claims hold; wall time {result['wall_s']:.0f} s; "
          f"figures and summary in {args.out}")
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
    ev.add_argument("--episodes", type=_at_least(1), default=10)
    ev.add_argument("--json", action="store_true", help="print one JSON object")
    ev.add_argument("--rerun", default=None, metavar="PATH.rrd", help="record the episodes to a Rerun file")
    ev.set_defaults(func=_cmd_evaluate)

    tr = sub.add_parser("train", help="train SAC agents (Algorithm 2) on a scenario")
    _add_env_args(tr)
    tr.add_argument("--agent", action="append", metavar="GROUP=SPEC",
                    help="agent spec per group: uav (all UAVs, shared), uav_K, bs; "
                         "default: uav=agents/sac.toml, bs=agents/bs_fixed.toml")
    tr.add_argument("--episodes", type=_at_least(1), default=300, help="total training episodes")
    tr.add_argument("--runs", type=_at_least(1), default=1, help="independent runs (seeds), one batched model")
    tr.add_argument("--out", default="runs/default", help="run directory")
    tr.add_argument("--resume", action="store_true", help="continue the run in --out from its checkpoint")
    tr.add_argument("--eval-every", type=_at_least(0), default=50, help="0: never")
    tr.add_argument("--eval-episodes", type=_at_least(1), default=3)
    tr.add_argument("--checkpoint-every", type=_at_least(0), default=25, help="0: only at the end")
    tr.add_argument("--threads", type=_at_least(1), default=1,
                    help="torch intra-op threads (default: 1, the fastest on a shared CPU; docs/training.md)")
    tr.add_argument("--no-progress", action="store_true")
    tr.add_argument("--rerun", default=None, metavar="PATH.rrd", help="record training curves to a Rerun file")
    tr.set_defaults(func=_cmd_train)

    rp = sub.add_parser("reproduce", help="regenerate every result of Sec. IV (figures, summary.csv/md)")
    rp.add_argument("--quick", action="store_true", help="a reduced budget (a few minutes)")
    rp.add_argument("--smoke", action="store_true", help="a tiny budget for tests (seconds)")
    rp.add_argument("--episodes", type=_at_least(1), default=None, help="training episodes per learned method")
    rp.add_argument("--seeds", type=_at_least(1), default=None, help="independent seeds per sweep point")
    rp.add_argument("--out", default="results")
    rp.add_argument("--backend", default="process", choices=["serial", "process", "ray"])
    rp.add_argument("--workers", type=_at_least(1), default=None)
    rp.add_argument("--rerun", default=None, metavar="PATH.rrd", help="record the default point's runs to Rerun")
    rp.set_defaults(func=_cmd_reproduce)
    orc = sub.add_parser("oracle", help="DP-optimal trajectory of one UAV (exact beamformer), flown through the env")
    orc.add_argument("--env", default="envs/paper.toml", help="scenario TOML file or name in envs/ (default: paper)")
    orc.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                     help="override a scenario field in TOML terms (repeatable)")
    orc.add_argument("--spacing", type=float, default=1.0, help="lattice spacing in m (must divide V_max * dt)")
    orc.add_argument("--n-fading", type=int, default=64, help="fading samples of the expected CRB (common to all)")
    orc.add_argument("--seed", type=_at_least(0), default=0, help="seed of the fading samples and of the env episodes")
    orc.add_argument("--episodes", type=_at_least(1), default=10, help="env episodes flying the oracle path")
    orc.add_argument("--json", action="store_true", help="print one JSON object")
    orc.set_defaults(func=_cmd_oracle)

    vw = sub.add_parser("view", help="open a Rerun recording (native viewer, or --web on 127.0.0.1)")
    vw.add_argument("path", metavar="PATH.rrd")
    vw.add_argument("--web", action="store_true", help="serve the web viewer on 127.0.0.1 and print its URL")
    vw.add_argument("--port", type=int, default=None, help="gRPC port of the recording server (default 9876)")
    vw.add_argument("--web-port", type=int, default=None, help="HTTP port of the web viewer (default 9090)")
    vw.add_argument("--dry-run", action="store_true", help="print the rerun command line, start nothing")
    vw.set_defaults(func=_cmd_view)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``marl-isac`` console script."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except (ConfigError, ValueError, FileExistsError, FileNotFoundError) as exc:
        print(f"marl-isac {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
