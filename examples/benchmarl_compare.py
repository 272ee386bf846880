"""Train BenchMARL's MASAC and MAPPO on the UAV-ISAC env and compare them with marl-isac's SAC, same budget.

For every scenario (default ``paper`` and ``two_uav``) and method, one training of ``--episodes`` episodes
(60 env steps each: the env-step budget is the same for all), then the deterministic policy is scored by
:func:`marl_isac.evaluate.evaluate` on seeds ``--eval-seed`` ... ``--eval-seed + --eval-episodes - 1``: the
time-averaged CRB (7a) that ``marl-isac evaluate --checkpoint RUN --episodes 10`` reports. Wall time and this
process's CPU time are the training alone (setup included, evaluation excluded), all on ``--threads`` torch
threads; on a shared machine the CPU time is the steadier of the two.

* ``sac`` (ours): ``marl-isac train --env SCENARIO --agent uav=sac --agent bs=bs_fixed --episodes N --seed S``
  (parameter-shared over the UAVs), through the same :func:`marl_isac.train.start_run` the command calls, with
  the periodic evaluation off.
* ``masac`` / ``mappo``: BenchMARL's algorithms on :func:`marl_isac.integrations.benchmarl.uav_isac_task` (the UAV
  group, the BS on its fixed beam rho = 1, the centralised state for the critics), actor and critics MLPs of three
  ReLU layers of 128 units (``agents/sac_paper.toml``), lr 3e-4, gamma 0.99, policy parameters shared in the group.
  MASAC: 10 envs x 60 steps per iteration (gcd(episodes, 10) envs for budgets that are not a multiple of 10, so
  that BenchMARL collects exactly episodes * 60 frames), one gradient step per env step, batch 128, 1000 random
  warm-up frames, tau 0.005, initial temperature 0.2 (ours' values). MAPPO: the same iterations, 10 epochs of
  minibatches of 120 frames. Everything else is BenchMARL's default.
* ``straight``: the straight line q_I -> q_F at constant speed, no training (the reference of Sec. IV).

The beamformer is ``--beamformer`` (default ``exact``, the closed-form null-space beam) for every method, so the
two-UAV runs do not spend their time in the SDR solver. Prints a Markdown table; ``--json PATH`` writes all numbers.

    pip install -e '.[benchmarl]'
    python examples/benchmarl_compare.py --episodes 100 --seed 0 --json benchmarl.json
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
import time
import warnings
from pathlib import Path
from typing import Any

import torch

from marl_isac.agents.scripted import FixedBeam, StraightLine
from marl_isac.envs.uav_isac import UavIsacEnv
from marl_isac.evaluate import evaluate
from marl_isac.train import checkpoint_environment, start_run

STEPS_PER_EPISODE = 60  # T_u / dt of every shipped scenario (checked against the env below)
METHODS = ("straight", "sac", "masac", "mappo")
HIDDEN = [128, 128, 128]  # agents/sac_paper.toml: 3 hidden layers of 128 units


def _score(env: UavIsacEnv, policies: dict, episodes: int, seed: int) -> dict[str, float]:
    summary = evaluate(env, policies, episodes, seed)
    return {"crb_time_avg": summary["crb_time_avg"], "crb_time_avg_std": summary["crb_time_avg_std"],
            "sinr_min_db": summary["sinr_min_db"]}


def run_straight(scenario: str, beamformer: str, args: argparse.Namespace) -> dict[str, Any]:
    """The straight line, scored on the evaluation seeds."""
    env = UavIsacEnv(scenario, beamformer=beamformer)
    policies = {a: StraightLine() for a in env.uav_agents} | {"bs_0": FixedBeam(1.0)}
    return {"wall_s": 0.0, "cpu_s": 0.0, "env_steps": 0,
            **_score(env, policies, args.eval_episodes, args.eval_seed)}


def run_ours(scenario: str, beamformer: str, args: argparse.Namespace, out: Path) -> dict[str, Any]:
    """marl-isac's SAC (``marl-isac train ... --agent uav=sac``), then ``marl-isac evaluate --checkpoint``'s path."""
    from marl_isac.config import load_scenario

    t0, c0 = time.perf_counter(), time.process_time()
    trainer = start_run(out, [load_scenario(scenario)], beamformer, {"uav": "sac_paper", "bs": "bs_fixed"}, args.seed,
                        force=True, threads=args.threads, eval_every=0, checkpoint_every=0)
    with trainer:
        trainer.fit(args.episodes, progress=False)
        steps = int(trainer.env_steps)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    env, policies, _ = checkpoint_environment(out, 0)
    return {"wall_s": wall, "cpu_s": cpu, "env_steps": steps,
            **_score(env, policies, args.eval_episodes, args.eval_seed)}


def benchmarl_experiment(algorithm: str, scenario: str, beamformer: str, episodes: int, seed: int,
                         out: Path) -> Any:
    """The BenchMARL ``Experiment`` of ``algorithm`` ("masac" | "mappo") on the scenario, for ``episodes`` * 60
    env steps (see the module docstring for the settings)."""
    from benchmarl.algorithms import MappoConfig, MasacConfig
    from benchmarl.experiment import Experiment, ExperimentConfig
    from benchmarl.models.mlp import MlpConfig

    from marl_isac.integrations.benchmarl import uav_isac_task

    task = uav_isac_task(scenario, beamformer=beamformer)
    cfg = ExperimentConfig.get_from_yaml()
    cfg.max_n_frames = episodes * STEPS_PER_EPISODE
    cfg.lr = 3e-4
    cfg.gamma = 0.99
    cfg.share_policy_params = True
    cfg.evaluation = False  # scored afterwards through marl-isac's evaluation
    cfg.render = False
    cfg.loggers = []
    cfg.create_json = False
    cfg.checkpoint_interval = 0
    cfg.checkpoint_at_end = False
    cfg.save_folder = str(out)
    n_envs = math.gcd(episodes, 10)  # 10 episodes per iteration where the budget allows: exactly episodes * 60 frames
    if algorithm == "masac":
        algo = MasacConfig.get_from_yaml()
        algo.alpha_init = 0.2
        cfg.off_policy_n_envs_per_worker = n_envs
        cfg.off_policy_collected_frames_per_batch = n_envs * STEPS_PER_EPISODE
        cfg.off_policy_n_optimizer_steps = n_envs * STEPS_PER_EPISODE
        cfg.off_policy_train_batch_size = 128
        cfg.off_policy_memory_size = 100_000
        cfg.off_policy_init_random_frames = 1000
        cfg.polyak_tau = 0.005
    elif algorithm == "mappo":
        algo = MappoConfig.get_from_yaml()
        cfg.on_policy_n_envs_per_worker = n_envs
        cfg.on_policy_collected_frames_per_batch = n_envs * STEPS_PER_EPISODE
        cfg.on_policy_minibatch_size = 2 * STEPS_PER_EPISODE if n_envs % 2 == 0 else STEPS_PER_EPISODE
        cfg.on_policy_n_minibatch_iters = 10
    else:
        raise ValueError(f"algorithm = {algorithm!r}: must be 'masac' or 'mappo'")
    model = MlpConfig.get_from_yaml()
    model.num_cells = list(HIDDEN)
    model.activation_class = torch.nn.ReLU
    return Experiment(task=task, algorithm_config=algo, model_config=model, critic_model_config=model, seed=seed,
                      config=cfg)


def run_benchmarl(algorithm: str, scenario: str, beamformer: str, args: argparse.Namespace,
                  out: Path) -> dict[str, Any]:
    """Train with BenchMARL, then score its actor with marl-isac's evaluation."""
    from marl_isac.integrations.benchmarl import benchmarl_policies

    t0, c0 = time.perf_counter(), time.process_time()
    experiment = benchmarl_experiment(algorithm, scenario, beamformer, args.episodes, args.seed, out)
    experiment.run()
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    steps = int(experiment.total_frames)
    env = UavIsacEnv(scenario, beamformer=beamformer)
    score = _score(env, benchmarl_policies(experiment, env), args.eval_episodes, args.eval_seed)
    experiment.close()
    return {"wall_s": wall, "cpu_s": cpu, "env_steps": steps, **score}


def markdown(rows: list[dict[str, Any]]) -> str:
    """The comparison table: CRB (mean +- std over the evaluation episodes) and training wall time."""
    lines = ["| scenario | method | env steps | CRB (7a) (rad^2) | vs straight | train wall (s) | train CPU (s) |",
             "|---|---|---|---|---|---|---|"]
    straight = {r["scenario"]: r["crb_time_avg"] for r in rows if r["method"] == "straight"}
    for r in rows:
        ref = straight.get(r["scenario"])
        rel = f"{100 * (r['crb_time_avg'] / ref - 1):+.2f} %" if ref and r["method"] != "straight" else "-"
        lines.append(f"| {r['scenario']} | {r['method']} | {r['env_steps']:,} | {r['crb_time_avg']:.4e} "
                     f"+- {r['crb_time_avg_std']:.1e} | {rel} | {r['wall_s']:.0f} | {r['cpu_s']:.0f} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--episodes", type=int, default=100, help="training episodes per method (60 env steps each)")
    p.add_argument("--seed", type=int, default=0, help="training seed of every method")
    p.add_argument("--scenario", action="append", default=None, help="scenario name (repeat; default paper, two_uav)")
    p.add_argument("--method", action="append", default=None, choices=METHODS, help="(repeat; default: all)")
    p.add_argument("--beamformer", default="exact", help="beamformer of every method (default exact)")
    p.add_argument("--eval-episodes", type=int, default=10)
    p.add_argument("--eval-seed", type=int, default=0, help="first evaluation seed (marl-isac evaluate's default)")
    p.add_argument("--threads", type=int, default=1, help="torch threads for every method (default 1)")
    p.add_argument("--out", default=None, help="directory for the runs (default: a temporary one)")
    p.add_argument("--json", default=None, metavar="PATH", help="write the rows and settings as JSON")
    args = p.parse_args(argv)
    if args.episodes < 1 or args.eval_episodes < 1 or args.threads < 1:
        p.error(f"--episodes {args.episodes}, --eval-episodes {args.eval_episodes}, --threads {args.threads}: "
                f"each must be >= 1")
    warnings.filterwarnings("ignore", message="PettingZoo in TorchRL is tested", category=UserWarning)
    torch.set_num_threads(args.threads)
    scenarios = args.scenario or ["paper", "two_uav"]
    methods = args.method or list(METHODS)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(args.out) if args.out else Path(tmp)
        for scenario in scenarios:
            n = UavIsacEnv(scenario, beamformer=args.beamformer).n_slots
            if n != STEPS_PER_EPISODE:
                raise SystemExit(f"scenario {scenario!r}: {n} steps per episode, this comparison assumes "
                                 f"{STEPS_PER_EPISODE}")
            for method in methods:
                out = root / f"{scenario}-{method}"
                if method == "straight":
                    row = run_straight(scenario, args.beamformer, args)
                elif method == "sac":
                    row = run_ours(scenario, args.beamformer, args, out)
                else:
                    out.mkdir(parents=True, exist_ok=True)
                    row = run_benchmarl(method, scenario, args.beamformer, args, out)
                row = {"scenario": scenario, "method": method, **row}
                rows.append(row)
                print(json.dumps(row), file=sys.stderr, flush=True)
    table = markdown(rows)
    print(table)
    if args.json:
        import benchmarl

        settings = {k: getattr(args, k) for k in ("episodes", "seed", "beamformer", "eval_episodes", "eval_seed",
                                                  "threads")}
        settings |= {"benchmarl": benchmarl.__version__, "torch": torch.__version__}
        Path(args.json).write_text(json.dumps({"settings": settings, "rows": rows}, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
