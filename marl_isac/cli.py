"""The ``marl-isac`` command line: evaluate, train, oracle, reproduce, study, sweep, view."""

from __future__ import annotations

import os

# numpy's BLAS (OpenBLAS) runs threads inside every small batched eigh / solve of the beamformers and the safety
# filter, which never gains on these sizes and loses badly on a shared machine (a cold three_uav_three_target
# crb_fast solve: 9.95 s with the default threads, 0.61 s with one, at load 8 on 2 cores; docs/training.md,
# Threads). The CLI therefore loads numpy single-threaded unless the environment sets these itself.
for _var in ("OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse
import errno
import json
import math
import os
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, NoReturn

from marl_isac.errors import ActionError, ConfigError
from marl_isac.limits import MAX_EPISODES, MAX_EVAL_EPISODES, MAX_SEEDS, MAX_THREADS

#: Exit status of every reported error (argparse's convention).
EXIT_ERROR = 2


class UsageError(Exception):
    """A command-line usage error (bad flag or flag value), reported as one line by :func:`main`."""


class _Parser(argparse.ArgumentParser):
    """An ArgumentParser whose errors are one line (raised to :func:`main`) instead of usage text and exit."""

    def error(self, message: str) -> NoReturn:
        raise UsageError(f"{message} (see {self.prog} --help)")


def _overrides(pairs: Sequence[str]) -> dict[str, Any]:
    """Parse ``--set key=value`` pairs (values as TOML values: numbers, true/false, "strings", [lists]).

    A value that is not TOML is taken as a bare string (``--set bs.beam=isac``).
    """
    import tomllib

    from marl_isac.config import key_value_pairs

    out: dict[str, Any] = {}
    for key, value in key_value_pairs(pairs, "--set", "KEY=VALUE, e.g. --set radio.sinr_threshold_db=5"):
        try:
            out[key] = tomllib.loads(f"v = {value}")["v"]
        except tomllib.TOMLDecodeError:
            out[key] = value
        except RecursionError:
            raise ConfigError(f"--set {key}=...: the value is nested too deeply to parse") from None
        except ValueError as exc:  # a value tomllib cannot convert: an integer of more digits than Python converts
            raise ConfigError(f"--set {key}=...: the value cannot be read ({str(exc).split(';')[0]})") from None
    return out


_DEFAULT_ENV = "envs/paper.toml"


def _add_env_args(p: argparse.ArgumentParser) -> None:
    from marl_isac.beamforming.registry import beamformer_names

    p.add_argument("--env", default=_DEFAULT_ENV, help="scenario TOML file or name in envs/ (default: paper)")
    p.add_argument("--beamformer", default=None, choices=beamformer_names(),  # the registry's one list
                   help="beamformer service (default: the scenario's beamformer.kind)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a scenario field in TOML terms, e.g. --set uav.power_dbm=37 (repeatable)")
    p.add_argument("--seed", type=_at_least(0), default=0)


def _checked_int(text: str, lo: int, hi: int | None, allowed: str) -> int:
    """``text`` as an integer in [lo, hi] (``hi`` None: no upper bound), else an ArgumentTypeError ``TEXT: must be
    ALLOWED`` (TEXT quoted when it is no integer, the integer's value when it is out of range)."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: must be {allowed}") from None
    if value < lo or (hi is not None and value > hi):
        raise argparse.ArgumentTypeError(f"{value}: must be {allowed}")
    return value


def _at_least(lo: int) -> Callable[[str], int]:
    """An argparse ``type`` for integers >= ``lo`` with a message naming the allowed range."""
    return lambda text: _checked_int(text, lo, None, f"an integer >= {lo}")


def _int_in(lo: int, hi: int, why: str = "") -> Any:
    """An argparse ``type`` for integers in ``[lo, hi]`` (``why``: the reason for the bound, in the message)."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            value = None
        if value is None or not lo <= value <= hi:
            raise argparse.ArgumentTypeError(f"{text!r}: must be an integer in [{lo}, {hi}]{why}")
        return value

    return parse


def _workers(text: str) -> int:
    """An argparse ``type`` for ``--workers``: the bound of :func:`marl_isac.experiments.sweep.max_workers`."""
    from marl_isac.experiments.sweep import WORKERS_PER_CPU, max_workers

    return _int_in(1, max_workers(), f" ({WORKERS_PER_CPU} x the CPUs of this machine)")(text)


def _ray_address(text: str) -> str:
    """An argparse ``type`` for ``--address``: the form HOST:PORT (:func:`marl_isac.experiments.sweep.ray_address`)."""
    from marl_isac.experiments.sweep import RayAddressError, ray_address

    try:
        ray_address(text, "--address")
    except RayAddressError as exc:
        raise argparse.ArgumentTypeError(str(exc).removeprefix("--address ")) from None
    return text


def _unit_interval(text: str) -> float:
    """An argparse ``type`` for a finite number in [0, 1] (the BS beam parameter rho)."""
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not 0.0 <= value <= 1.0:
        raise argparse.ArgumentTypeError(f"{text!r}: must be a number in [0, 1]")
    return value


#: independent runs of one ``train`` at most (resource bound, docs/limits.md)
MAX_RUNS = 256


def _nonempty_path(text: str) -> str:
    """An argparse ``type`` for a directory argument: a non-empty path (``""`` would mean the working directory)."""
    if not text.strip():
        raise argparse.ArgumentTypeError(f"{text!r}: must be a non-empty path")
    return text


def _port(text: str) -> int:
    """An argparse ``type`` for TCP ports: 0 (pick a free port) to 65535."""
    return _checked_int(text, 0, 65535, "an integer port in [0, 65535] (0: a free port)")


def _rrd_path(text: str) -> str:
    """An argparse ``type`` for ``--rerun``: a path ending in ``.rrd`` that is not a directory (it is overwritten)."""
    if not text.endswith(".rrd"):
        raise argparse.ArgumentTypeError(f"{text!r}: must be a path ending in .rrd (a Rerun recording, overwritten)")
    if Path(text).is_dir():
        raise argparse.ArgumentTypeError(f"{text!r}: is a directory; give a file path ending in .rrd")
    return text


def _check_outputs(args: argparse.Namespace) -> None:
    """Before any work: ``--rerun`` must not be one of the command's input files, and must be writable."""
    out = getattr(args, "rerun", None)
    if not out:
        return
    target = Path(out)
    for flag in ("env", "checkpoint", "path"):
        given = getattr(args, flag, None)
        if given and target.exists() and Path(given).exists() and target.resolve() == Path(given).resolve():
            raise ConfigError(f"--rerun {out}: is the --{flag} input file; the recording would overwrite it")
    parent = target.parent if str(target.parent) else Path(".")
    if not parent.is_dir():
        raise ConfigError(f"--rerun {out}: directory {parent} does not exist")
    if not os.access(parent, os.W_OK) or (target.exists() and not os.access(target, os.W_OK)):
        raise ConfigError(f"--rerun {out}: not writable (permission denied or read-only file system)")


def _strict(value: Any, where: str) -> Any:
    """``value`` with numpy scalars / arrays as Python numbers / lists; a non-finite float is an error.

    The rule: a result never holds NaN or +-inf (JSON has no such numbers, and the house rule is no silent NaN):
    a command whose result is not finite fails with one error line naming the field, instead of printing it.
    """
    if hasattr(value, "tolist") and not isinstance(value, (str, bytes)):
        value = value.tolist()
    if isinstance(value, bool) or value is None or isinstance(value, (str, int)):
        return value
    if isinstance(value, float):
        if not math.isfinite(value):
            raise ValueError(f"result {where} = {value!r} is not a finite number (JSON has no NaN/Infinity); "
                             f"the scenario's numbers left the float range: check its fields against docs/limits.md")
        return value
    if isinstance(value, dict):
        return {str(k): _strict(v, f"{where}.{k}" if where else str(k)) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_strict(v, f"{where}[{i}]") for i, v in enumerate(value)]
    return str(value)


def _print_result(result: dict[str, Any], as_json: bool) -> None:
    """The one result printer: strict JSON (``--json``, never NaN/Infinity), or one ``key: value`` line per field.

    Every number is checked first (:func:`_strict`): a non-finite one is an error, in both modes.
    """
    clean = _strict(result, "")
    if as_json:
        print(json.dumps(clean, allow_nan=False))
        return
    width = max(len(k) for k in clean)
    for k, v in clean.items():
        print(f"{k:>{width}}: {v}")


def _make_env(args: argparse.Namespace, **kwargs: Any):
    from marl_isac.envs.uav_isac import parallel_env

    return parallel_env(args.env, beamformer=args.beamformer, overrides=_overrides(args.set), **kwargs)


def _open_recorder(path: str | None) -> Any:
    """A :class:`~marl_isac.viz.rerun.RerunRecorder` saving to ``path`` (``--rerun``), or None."""
    if not path:
        return None
    from marl_isac.viz.rerun import RerunRecorder

    return RerunRecorder(path)


def _cmd_view(args: argparse.Namespace) -> int:
    from marl_isac.viz.rerun import view

    return view(args.path, web=args.web, port=args.port, web_port=args.web_port, dry_run=args.dry_run)


def _factories(specs: Any) -> set[str]:
    """The factories that agent specs name: network factories (``[sac] actor``/``critic`` other than ``"mlp"``)
    and learner factories (``kind = "learner"``: ``factory``)."""
    specs = list(specs)
    sacs = [getattr(spec, "sac", None) for spec in specs]
    learners = {spec.factory for spec in specs if getattr(spec, "kind", None) == "learner"}
    return ({getattr(sac, name, "mlp") for sac in sacs for name in ("actor", "critic")} - {"mlp"}) | learners


def _spec_factories(paths: Sequence[str]) -> set[str]:
    """The factories the agent spec files ``paths`` (paths or shipped names) name."""
    from marl_isac.agents.spec import load_agent_spec

    return _factories(load_agent_spec(path) for path in paths)


def _check_run_factories(run_dir: str | Path, trusted: bool, allowed: set[str] | frozenset[str] = frozenset(),
                         hint: str = "") -> None:
    """Refuse a run directory whose agent specs name factories (networks, learners) the user did not name.

    Rebuilding a run imports and calls the factories its ``run.json`` / checkpoint name: a copied or edited run
    directory would otherwise choose the code that ``evaluate --checkpoint``, ``train --resume`` and
    ``study --resume`` run. Factories are accepted when ``--trust-factories`` is given or when they are in
    ``allowed`` (those the user's own spec files name). A directory that cannot be read is left to the loader (it
    refuses it before building anything).
    """
    if trusted:
        return
    from marl_isac import checkpoint as ckpt
    from marl_isac.train import CHECKPOINT, RUN_JSON, RunIdentity, _read_run_json

    out = Path(run_dir)
    try:  # the loader builds from the checkpoint's identity, which must equal run.json's when both exist
        if (out / RUN_JSON).is_file():
            data, where = _read_run_json(out / RUN_JSON).get("identity"), str(out / RUN_JSON)
        elif (out / CHECKPOINT).is_file():
            data, where = ckpt.read_checkpoint(out / CHECKPOINT, "trainer").get("identity"), str(out / CHECKPOINT)
        else:
            return
        named = _factories(RunIdentity.from_dict(data, where).specs.values())
    except (ValueError, OSError):
        return
    named -= allowed
    if named:
        raise ConfigError(f"{run_dir}: its agent specs name the factories {sorted(named)}, which loading "
                          f"the run would import and call; pass --trust-factories if you trust this run directory"
                          f"{hint}")


def _cmd_evaluate(args: argparse.Namespace) -> int:
    from marl_isac.agents.scripted import FixedBeam, parse_policy
    from marl_isac.evaluate import evaluate

    if args.checkpoint and args.policy is not None:
        raise ConfigError(f"--policy {args.policy!r}: the policies come from --checkpoint; give one of the two")
    if not args.checkpoint and args.run != 0:
        raise ConfigError(f"--run {args.run}: picks a run of a --checkpoint; give --checkpoint too")
    if args.checkpoint:
        # the run's own scenario and beamformer; --env / --set / --beamformer override them, and say so
        from marl_isac.config import load_scenario
        from marl_isac.train import checkpoint_environment

        _check_run_factories(args.checkpoint, args.trust_factories)
        env, policies, notes = checkpoint_environment(
            args.checkpoint, args.run, scenario=load_scenario(args.env) if args.env is not None else None,
            overrides=_overrides(args.set), beamformer=args.beamformer)
        for note in notes:
            print(f"marl-isac evaluate: note: {note}", file=sys.stderr)
    else:
        if args.env is None:
            args.env = _DEFAULT_ENV
        env = _make_env(args)
        uav = parse_policy("straight_line" if args.policy is None else args.policy)  # "" is refused, not the default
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
                    "policy": "checkpoint:" + args.checkpoint if args.checkpoint else args.policy or "straight_line"})
    _print_result(summary, args.json)
    return 0


def _cmd_train(args: argparse.Namespace) -> int:
    from marl_isac.agents.sac import resolve_device
    from marl_isac.config import load_scenario, with_overrides
    from marl_isac.train import ExpectedRun, open_run, parse_agent_args, start_run

    opts = {k: getattr(args, k) for k in ("eval_every", "eval_episodes", "checkpoint_every")
            if getattr(args, k) is not None}
    if args.device is not None:
        resolve_device(args.device, "--device")  # one error line naming the flag before anything is built
        opts["device"] = args.device
    overrides = _overrides(args.set)
    if args.resume and args.force:
        raise ConfigError("--resume with --force: pick one (--resume continues the run, --force starts afresh)")
    if args.resume:
        agent_args = parse_agent_args(args.agent) if args.agent else None
        allowed = _spec_factories(list(agent_args.values())) if agent_args else set()
        _check_run_factories(args.out, args.trust_factories, allowed, " (or --agent with spec files naming them)")
        # everything the run is comes from its checkpoint; explicit flags must agree with it
        expect = ExpectedRun(
            scenario=with_overrides(load_scenario(args.env), overrides) if args.env is not None else None,
            overrides=overrides if args.env is None else None, beamformer=args.beamformer, seed=args.seed,
            runs=args.runs, agent_args=agent_args)
        trainer = open_run(args.out, expect=expect, threads=args.threads, **opts)
        print(f"resuming {args.out} at episode {trainer.episode}", file=sys.stderr)
    else:
        scenario = with_overrides(load_scenario(args.env if args.env is not None else _DEFAULT_ENV), overrides)
        agent_args = parse_agent_args(args.agent or ["uav=agents/sac.toml", "bs=agents/bs_fixed.toml"])
        trainer = start_run(args.out, [scenario] * (args.runs or 1), args.beamformer, agent_args, args.seed or 0,
                            force=args.force, threads=args.threads, **opts)
        ran = trainer.envs[0].scenario.bs.beam
        if ran != scenario.bs.beam:  # the BS agent's spec chose its beam rule (start_run / bs_scenario)
            print(f"marl-isac train: note: --agent bs={agent_args.get('bs_0', agent_args.get('bs'))} acts on "
                  f"bs.beam = {ran!r}: the run's scenario has it (the scenario had {scenario.bs.beam!r})",
                  file=sys.stderr)
    with trainer:  # holds the run directory's lock until the command ends
        for path in trainer.removed_temp_files:
            print(f"marl-isac train: removed {path}, left by an interrupted save", file=sys.stderr)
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
            print(f"interrupted: checkpoint saved at episode {trainer.episode}; continue with --resume",
                  file=sys.stderr)
            return 0
        crb = trainer.evaluate(trainer.eval_episodes)
    summary = {"out": str(args.out), "episodes": trainer.episode, "env_steps": trainer.env_steps,
               "eval_crb_time_avg": crb.tolist()}
    _print_result(summary, as_json=True)
    return 0


def _cmd_oracle(args: argparse.Namespace) -> int:
    import time

    from marl_isac.agents.scripted import FixedBeam
    from marl_isac.config import load_scenario
    from marl_isac.envs.uav_isac import parallel_env
    from marl_isac.evaluate import evaluate

    scenario = load_scenario(args.env, _overrides(args.set))
    from marl_isac.agents.oracle import check_lattice_budget

    check_lattice_budget(scenario, args.spacing, f"--spacing {args.spacing:g}")  # before anything is allocated
    single = scenario.n_uavs == 1 and scenario.n_targets == 1 and scenario.n_cus == 1 and args.beamformer in (
        None, "exact")
    t0 = time.perf_counter()
    if single:  # the single-UAV DP (K = T = C = 1, exact): the global optimum on the lattice
        from marl_isac.agents.oracle import optimal_trajectory, oracle_policy

        result = optimal_trajectory(scenario, spacing=args.spacing, n_fading=args.n_fading, seed=args.seed)
        policies = {"uav_0": oracle_policy(result)}
        beamformer, paths, expected = "exact", result.path.tolist(), result.crb_time_avg
        extra: dict[str, Any] = {}
    else:  # several UAVs (or targets / CUs): the best-response DP, a coordinate-wise optimum
        from marl_isac.agents.oracle_multi import best_response_oracle, oracle_team_policy

        multi = best_response_oracle(scenario, spacing=args.spacing, n_fading=args.n_fading, seed=args.seed,
                                     max_sweeps=args.max_sweeps, beamformer=args.beamformer)
        policies = oracle_team_policy(multi)
        beamformer, paths, expected = multi.beamformer, multi.paths.tolist(), multi.expected_objective
        extra = {"method": "best_response", "objective": multi.objective, "sweeps": multi.sweeps,
                 "converged": multi.converged, "updates": multi.updates, "history": multi.history}
    wall = time.perf_counter() - t0
    env = parallel_env(scenario, beamformer=beamformer)
    summary = evaluate(env, {**policies, "bs_0": FixedBeam(scenario.bs.beam_param)}, args.episodes, args.seed)
    out = {"crb_time_avg": summary["crb_time_avg"], "crb_time_avg_std": summary["crb_time_avg_std"],
           "crb_time_avg_expected": expected, "episodes": summary["episodes"], **extra,
           "path" if single else "paths": paths, "spacing": args.spacing, "n_fading": args.n_fading,
           "wall_s": wall, "eval_wall_s": time.perf_counter() - t0 - wall, "env": scenario.name,
           "beamformer": beamformer, "policy": "oracle"}
    _print_result(out, args.json)
    return 0


def _print_claims(claims: Sequence[dict[str, Any]]) -> str:
    """Print one ``[holds]`` / ``[fails]`` line per claim; return ``HELD/TOTAL``."""
    for c in claims:
        print(f"[{'holds' if c['holds'] else 'fails'}] {c['claim']}: {c['numbers']}")
    return f"{sum(bool(c['holds']) for c in claims)}/{len(claims)}"


def _cmd_reproduce(args: argparse.Namespace) -> int:
    from marl_isac.experiments.reproduction import parse_cli_config, reproduce

    cfg = parse_cli_config(args.quick, args.smoke, args.episodes, args.seeds)
    result = reproduce(args.out, cfg, backend=args.backend, workers=args.workers)
    if args.rerun:
        from marl_isac.experiments.reproduction import record_reproduction

        record_reproduction(args.out, args.rerun)
        print(f"recorded the proposed method to {args.rerun}; open with: marl-isac view {args.rerun}", file=sys.stderr)
    held = _print_claims(result["claims"])
    print(f"{held} claims hold; wall time {result['wall_s']:.0f} s; figures and summary in {args.out}")
    return 0


def _cmd_sweep(args: argparse.Namespace) -> int:
    from marl_isac.experiments.sweep import SweepError
    from marl_isac.experiments.sweepfile import run_sweep_file, summary_line

    backend = args.backend or ("ray" if args.address else "process")
    if args.address and backend != "ray":
        raise ConfigError(f"--address {args.address}: a cluster address needs --backend ray, not {backend!r}")
    try:
        spec, results, out = run_sweep_file(args.sweep, out=args.out, backend=backend, workers=args.workers,
                                            address=args.address, resume=args.resume,
                                            progress=not args.no_progress)
    except SweepError as exc:
        print(f"marl-isac sweep: error: {exc}", file=sys.stderr)
        return 2
    for r in results:
        if not r.ok:
            print(f"failed: {r.name}: {r.error}", file=sys.stderr)
    print(f"sweep {spec.name}: {summary_line(results)}; {out / 'results.csv'}, plot {out / 'sweep.png'}")
    return 0 if all(r.ok for r in results) else 1


def _cmd_study(args: argparse.Namespace) -> int:
    from marl_isac.experiments.study import load_study, run_study
    from marl_isac.experiments.sweep import SweepError

    study = load_study(args.file or args.study, quick=args.quick)
    runs = Path(args.out) / "runs"
    if args.resume and runs.is_dir():  # the learners' runs are reopened (resumed, recorded): the study's specs vouch
        allowed = _spec_factories([m.uav for m in study.methods if m.uav is not None] + [study.bs_spec])
        for run_dir in sorted(p for p in runs.iterdir() if p.is_dir()):
            _check_run_factories(run_dir, args.trust_factories, allowed, " (or a study file whose specs name them)")
    try:
        summary = run_study(args.out, study, backend=args.backend, workers=args.workers, resume=args.resume,
                            progress=not args.no_progress)
    except SweepError as exc:
        print(f"marl-isac study: error: {exc}", file=sys.stderr)
        return 2
    held = _print_claims(summary["claims"])
    print(f"study {summary['study']}: {held} claims hold; wall time {summary['budget']['wall_s']:.0f} s; summary and "
          f"figures in {args.out}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of every sub-command."""
    from marl_isac.agents.oracle import MAX_FADING_SAMPLES

    parser = _Parser(prog="marl-isac", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)

    ev = sub.add_parser("evaluate", help="fly a scripted or trained policy through a scenario, print metrics")
    _add_env_args(ev)
    ev.add_argument("--policy", default=None, help="'straight_line' (default) or 'hover_at X,Y'; not with --checkpoint")
    ev.add_argument("--checkpoint", default=None, type=_nonempty_path,
                    help="a training run directory (runs/NAME) to evaluate, on its own scenario and beamformer "
                         "unless --env/--set/--beamformer override them")
    ev.add_argument("--trust-factories", action="store_true",
                    help="allow a --checkpoint run whose specs name factories (their code is imported and run)")
    ev.add_argument("--run", type=_at_least(0), default=0, help="which run of a --checkpoint with --runs > 1")
    ev.set_defaults(env=None)  # None: the checkpoint's scenario, else paper
    ev.add_argument("--bs-rho", type=_unit_interval, default=1.0, help="BS beam parameter for bs.beam = 'param'")
    ev.add_argument("--episodes", type=_int_in(1, MAX_EVAL_EPISODES, " (resource bound)"), default=10)
    ev.add_argument("--json", action="store_true", help="print one JSON object")
    ev.add_argument("--rerun", type=_rrd_path, default=None, metavar="PATH.rrd",
                    help="record the episodes to a Rerun file")
    ev.set_defaults(func=_cmd_evaluate)

    tr = sub.add_parser("train", help="train SAC agents (Algorithm 2) on a scenario")
    _add_env_args(tr)
    tr.add_argument("--agent", action="append", metavar="GROUP=SPEC",
                    help="agent spec per group: uav (all UAVs: sac shared, masac), uav_K, bs (bs_fixed, sac_bs: "
                         "the learned leak / split, bs_oracle: the per-slot BS oracle); "
                         "default: uav=agents/sac.toml, bs=agents/bs_fixed.toml")
    tr.add_argument("--episodes", type=_int_in(1, MAX_EPISODES, " (resource bound)"), default=300,
                    help="total training episodes")
    tr.add_argument("--runs", type=_int_in(1, MAX_RUNS, " (resource bound)"), default=None,
                    help="independent runs (seeds), one batched model (default 1)")
    tr.add_argument("--out", default="runs/default", type=_nonempty_path, help="run directory (locked while training)")
    tr.add_argument("--resume", action="store_true",
                    help="continue the run in --out from its checkpoint; --env/--set/--seed/--runs/--agent/"
                         "--beamformer, if given, must agree with the run")
    tr.add_argument("--trust-factories", action="store_true",
                    help="--resume a run whose specs name factories (their code is imported and run)")
    tr.add_argument("--force", action="store_true", help="delete the run already in --out and start afresh")
    tr.add_argument("--eval-every", type=_at_least(0), default=None, help="0: never (default 50)")
    tr.add_argument("--eval-episodes", type=_int_in(1, MAX_EVAL_EPISODES, " (resource bound)"), default=None,
                    help="(default 3)")
    tr.add_argument("--checkpoint-every", type=_at_least(0), default=None, help="0: only at the end (default 25)")
    tr.set_defaults(env=None, seed=None)  # None: not given (a fresh run uses paper and seed 0)
    tr.add_argument("--threads", type=_int_in(1, MAX_THREADS, " (resource bound)"), default=1,
                    help="torch intra-op threads (default: 1, the fastest on a shared CPU; docs/training.md)")
    tr.add_argument("--device", choices=("cpu", "cuda", "auto"), default=None,
                    help="where the learners' networks and replay memory live (default: each agent spec's "
                         "[sac] device, cpu in the shipped ones); auto: cuda if torch sees a GPU, else cpu")
    tr.add_argument("--no-progress", action="store_true")
    tr.add_argument("--rerun", type=_rrd_path, default=None, metavar="PATH.rrd",
                    help="record training curves to a Rerun file")
    tr.set_defaults(func=_cmd_train)

    rp = sub.add_parser("reproduce", help="regenerate every result of Sec. IV (figures, summary.csv/md)")
    rp.add_argument("--quick", action="store_true", help="a reduced budget (a few minutes)")
    rp.add_argument("--smoke", action="store_true", help="a tiny budget for tests (seconds)")
    rp.add_argument("--episodes", type=_int_in(1, MAX_EPISODES, " (resource bound)"), default=None,
                    help="training episodes per learned method")
    rp.add_argument("--seeds", type=_int_in(1, MAX_SEEDS, " (resource bound)"), default=None,
                    help="independent seeds per sweep point")
    rp.add_argument("--out", default="results", type=_nonempty_path)
    rp.add_argument("--backend", default="process", choices=["serial", "process", "ray"])
    rp.add_argument("--workers", type=_workers, default=None)
    rp.add_argument("--rerun", type=_rrd_path, default=None, metavar="PATH.rrd",
                    help="record the default point's runs to Rerun")
    rp.set_defaults(func=_cmd_reproduce)
    st = sub.add_parser("study", help="a study from a study file: 'multi' = the CRB objective vs the number of UAVs")
    st.add_argument("study", choices=["multi"], help="the shipped study (marl_isac/presets/studies/NAME.toml)")
    st.add_argument("--out", required=True, metavar="DIR", type=_nonempty_path,
                    help="output directory (figures, summary.*, runs/)")
    st.add_argument("--quick", action="store_true", help="the study file's [quick] budget (a few minutes)")
    st.add_argument("--file", default=None, metavar="STUDY.toml", help="a study file instead of the shipped one")
    st.add_argument("--resume", action="store_true", help="reuse the tasks already finished in --out")
    st.add_argument("--backend", default="process", choices=["serial", "process", "ray"])
    st.add_argument("--workers", type=_workers, default=None)
    st.add_argument("--no-progress", action="store_true")
    st.add_argument("--trust-factories", action="store_true",
                    help="--resume with runs whose specs name factories the study file does not name")
    st.set_defaults(func=_cmd_study)
    sw = sub.add_parser("sweep", help="run a grid of trials from a SWEEP.toml (serial, process pool or Ray)")
    sw.add_argument("sweep", metavar="SWEEP.toml", help="the sweep file (see docs/sweeps.md)")
    sw.add_argument("--backend", default=None, choices=["serial", "process", "ray"],
                    help="where trials run (default: process; ray when --address is given)")
    sw.add_argument("--address", default=None, metavar="HOST:PORT", type=_ray_address,
                    help="an existing Ray cluster (default: RAY_ADDRESS, else a local instance on 127.0.0.1)")
    sw.add_argument("--out", default=None, metavar="DIR", type=_nonempty_path,
                    help="output directory (default: sweeps/NAME)")
    sw.add_argument("--resume", action="store_true", help="skip the trials already finished in --out")
    sw.add_argument("--workers", type=_workers, default=None,
                    help="parallel processes, or CPUs of the local Ray instance (default: the CPU count)")
    sw.add_argument("--no-progress", action="store_true")
    sw.set_defaults(func=_cmd_sweep)

    from marl_isac.beamforming import registry

    orc = sub.add_parser("oracle", help="DP-optimal trajectories flown through the env: the exact DP for one UAV, "
                                         "best-response DP for K <= 3 UAVs (docs/oracle.md)")
    orc.add_argument("--env", default=_DEFAULT_ENV, help="scenario TOML file or name in envs/ (default: paper)")
    orc.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                     help="override a scenario field in TOML terms (repeatable)")
    orc.add_argument("--beamformer", default=None, choices=registry.beamformer_names(),
                     help="beamformer of the oracle and the env (default: exact where it applies, else crb_fast)")
    orc.add_argument("--max-sweeps", type=_at_least(1), default=10,
                     help="best-response sweeps at most (several UAVs)")
    orc.add_argument("--spacing", type=float, default=1.0, help="lattice spacing in m (must divide V_max * dt)")
    orc.add_argument("--n-fading", type=_int_in(1, MAX_FADING_SAMPLES, " (resource bound)"), default=64,
                     help="fading samples of the expected CRB (common to all)")
    orc.add_argument("--seed", type=_at_least(0), default=0, help="seed of the fading samples and of the env episodes")
    orc.add_argument("--episodes", type=_int_in(1, MAX_EVAL_EPISODES, " (resource bound)"), default=10,
                     help="env episodes flying the oracle path")
    orc.add_argument("--json", action="store_true", help="print one JSON object")
    orc.set_defaults(func=_cmd_oracle)

    vw = sub.add_parser("view", help="open a Rerun recording (native viewer, or --web on 127.0.0.1)")
    vw.add_argument("path", metavar="PATH.rrd")
    vw.add_argument("--web", action="store_true", help="serve the web viewer on 127.0.0.1 and print its URL")
    vw.add_argument("--port", type=_port, default=None,
                    help="gRPC port of the recording server (default 9876; 0: a free port)")
    vw.add_argument("--web-port", type=_port, default=None,
                    help="HTTP port of the web viewer (default 9090; 0: a free port)")
    vw.add_argument("--dry-run", action="store_true", help="print the rerun command line, start nothing")
    vw.set_defaults(func=_cmd_view)
    return parser


def _cut(text: str, n: int = 160) -> str:
    return text if len(text) <= n else text[: n - 3] + "..."


def _raised_in(exc: BaseException, package: str) -> bool:
    """True if the innermost Python frame of ``exc``'s traceback belongs to ``package`` (e.g. the rerun SDK)."""
    tb = exc.__traceback__
    name = ""
    while tb is not None:
        name = str(tb.tb_frame.f_globals.get("__name__", ""))
        tb = tb.tb_next
    return name == package or name.startswith(package + ".")


def _describe(exc: BaseException) -> str:
    """The one-line text of an error: file, field, value and what is allowed come from the exception's message."""
    if isinstance(exc, OSError) and exc.strerror:
        name = errno.errorcode.get(exc.errno or 0, "")
        where = f"{_cut(str(exc.filename))}: " if exc.filename else ""
        hint = {"ENOSPC": " (the disk is full)", "EDQUOT": " (disk quota exceeded)"}.get(name, "")
        text = f"{where}{exc.strerror}{hint} [{name}]" if name else f"{where}{exc.strerror}"
    elif isinstance(exc, MemoryError):
        text = "out of memory" + (f": {exc}" if str(exc) else "") + " (see docs/limits.md for the resource bounds)"
    elif isinstance(exc, RecursionError):
        text = "input nested too deeply to process"
    else:
        text = str(exc) or type(exc).__name__
    return " ".join(text.split())


def _fail(exc: BaseException) -> int:
    print(f"marl-isac: error: {_describe(exc)}", file=sys.stderr)
    return EXIT_ERROR


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``marl-isac`` console script.

    Every error (bad flags, bad files or fields, bad paths, I/O on a full or read-only disk, out of memory) is one
    line ``marl-isac: error: ...`` on stderr and exit status 2, never a traceback.
    """
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
        _check_outputs(args)
        return int(args.func(args) or 0)
    except (UsageError, ConfigError, ActionError, ValueError, OSError, MemoryError, RecursionError) as exc:
        return _fail(exc)
    except KeyboardInterrupt:
        print("marl-isac: interrupted", file=sys.stderr)
        return 130
    except RuntimeError as exc:
        if not _raised_in(exc, "rerun"):
            raise  # a bug: keep its traceback
        return _fail(RuntimeError(f"writing the Rerun recording failed: {exc}"))


if __name__ == "__main__":
    sys.exit(main())
