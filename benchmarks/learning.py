"""How much of the oracle's gain a learner captures on generated scenarios nobody tuned (issue 22).

For each seed, :func:`marl_isac.scenarios.random_scenario` draws a scenario (one target, one CU, the ``exact``
beamformer; K = ``--uavs`` UAVs); the learner (``--agent``, default ``agents/sac.toml``: shared SAC, the BS on its
fixed beam) trains ``--episodes`` episodes (default 120, the one-target budget of the study) from trainer seed
``--train-seed``, and three policies fly the same ``--eval-episodes`` evaluation episodes (seeds
``marl_isac.train.EVAL_SEED_BASE + i``, as ``Trainer.evaluate``): the learned one (deterministic), the straight
lines and the DP's paths (K = 1: the single-UAV optimum :func:`~marl_isac.agents.oracle.optimal_trajectory`; K = 2:
the best-response DP :func:`~marl_isac.agents.oracle_multi.best_response_oracle`; 1 m lattice, ``--n-fading``
common fading samples). The table gives each time-averaged CRB (7a) and the **share of the DP's gain** that the
learner captures,

    share = (straight - learned) / (straight - DP),

1 when the learner matches the DP, 0 when it is no better than the straight lines (it can exceed 1: the DP optimises
a Monte Carlo estimate of the expectation on a lattice, and the best response is only a coordinate-wise optimum).
The target of issue 22: median >= 90 %, worst >= 70 % at N = 8.

Seed sets: ``--set tuning`` (seeds 0-7, the ones changes were tried on) and ``--set heldout`` (1000-1007, used only
to measure), or ``--seeds`` explicitly. ``--sac KEY=VALUE`` replaces a ``[sac]`` value of the spec (experiments).

``--setting NAME`` measures a setting of the shipped multi-UAV study instead (``one_target``, ``two_targets``;
``marl_isac/presets/studies/multi.toml``) at each K of ``--uavs`` (its fleet of K UAVs), with ``--override
KEY=VALUE`` scenario overrides (e.g. ``beamformer.kind=mrt``) and ``--runs R`` training seeds batched in one trainer
(the row shows their mean; each run's share is in the JSON). The DP is then the best-response DP for every K (the
single-UAV DP where it applies: K = 1 with one target, one CU and ``exact``).

Run: ``.venv/bin/python benchmarks/learning.py [--set tuning|heldout] [--n 8] [--uavs 1] [--episodes 120]
[--threads 1] [--json OUT.json]``; ~1 minute of CPU per scenario at K = 1 with the defaults.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, replace
from typing import Any

from marl_isac.agents.oracle import optimal_trajectory, oracle_policy
from marl_isac.agents.oracle_multi import best_response_oracle, oracle_team_policy
from marl_isac.agents.sac import AgentConfig, SACConfig
from marl_isac.agents.scripted import FixedBeam, StraightLine
from marl_isac.agents.spec import AgentSpec, load_agent_spec
from marl_isac.config import Scenario
from marl_isac.envs.uav_isac import UavIsacEnv
from marl_isac.evaluate import evaluate
from marl_isac.scenarios import random_scenario
from marl_isac.train import EVAL_SEED_BASE, Trainer, make_envs

#: the seeds changes were tried on, and the ones only measured
SEED_SETS: dict[str, tuple[int, ...]] = {"tuning": tuple(range(8)), "heldout": tuple(range(1000, 1008))}


@dataclass(frozen=True)
class Row:
    """One scenario: the three time-averaged CRBs (rad^2, mean over the evaluation episodes; ``learned`` the mean over
    the training runs, each run's in ``learned_runs``) and the wall times."""

    seed: int
    name: str
    n_uavs: int
    n_slots: int
    straight: float
    learned: float
    dp: float
    train_wall_s: float
    dp_wall_s: float
    learned_runs: tuple[float, ...] = ()

    @property
    def dp_gain(self) -> float:
        """What the DP gains over the straight lines, relative: (straight - DP) / straight."""
        return (self.straight - self.dp) / self.straight

    @property
    def share(self) -> float:
        """The share of the DP's gain the learner captures: (straight - learned) / (straight - DP)."""
        return (self.straight - self.learned) / (self.straight - self.dp)

    @property
    def gap_to_dp(self) -> float:
        """learned / DP - 1."""
        return self.learned / self.dp - 1.0


def spec_with(source: str, sac: Mapping[str, Any] | None = None) -> AgentSpec:
    """The agent spec ``source`` with ``[sac]`` values replaced by ``sac`` (checked as in a spec file)."""
    spec = load_agent_spec(source)
    if not sac:
        return spec
    if not isinstance(spec, AgentConfig):
        raise SystemExit(f"--sac needs a kind = 'sac' spec, {source} is {spec.kind!r}")
    return replace(spec, sac=SACConfig.from_mapping({**spec.sac.to_dict(), **sac}, "--sac"))


def _team(scenario: Scenario, uav: Any) -> dict[str, Any]:
    policies = {f"uav_{k}": uav for k in range(scenario.n_uavs)}
    policies["bs_0"] = FixedBeam(scenario.bs.beam_param)
    return policies


def references(scenario: Scenario, eval_episodes: int, n_fading: int) -> tuple[float, float, float]:
    """(straight, DP, DP wall s): the straight lines and the DP's paths flown on the evaluation episodes."""
    env = UavIsacEnv(scenario)
    straight = evaluate(env, _team(scenario, StraightLine()), eval_episodes, EVAL_SEED_BASE)["crb_time_avg"]
    t0 = time.perf_counter()
    single = (scenario.n_uavs, scenario.n_targets, scenario.n_cus) == (1, 1, 1) and scenario.beamformer.kind == "exact"
    if single:
        paths = {"uav_0": oracle_policy(optimal_trajectory(scenario, spacing=1.0, n_fading=n_fading, seed=0))}
    else:
        paths = oracle_team_policy(best_response_oracle(scenario, spacing=1.0, n_fading=n_fading, seed=0,
                                                        beamformer=scenario.beamformer.kind))
    wall = time.perf_counter() - t0
    dp = evaluate(env, {**paths, "bs_0": FixedBeam(scenario.bs.beam_param)}, eval_episodes,
                  EVAL_SEED_BASE)["crb_time_avg"]
    return float(straight), float(dp), wall


def learned_crb(scenario: Scenario, spec: AgentSpec, episodes: int, seed: int, eval_episodes: int,
                threads: int | None, runs: int = 1) -> tuple[list[float], float]:
    """(learned CRB of each of ``runs`` training runs on the evaluation episodes, training wall s) of ``spec``
    trained ``episodes`` episodes (the runs batched in one trainer, run r seeded from (seed, r))."""
    t0 = time.perf_counter()
    trainer = Trainer(make_envs([scenario] * runs, None), {"uav": spec, "bs": "bs_fixed"}, seed=seed, eval_every=0,
                      checkpoint_every=0, threads=threads)
    trainer.fit(episodes, progress=False)
    wall = time.perf_counter() - t0
    env = UavIsacEnv(scenario)
    out = [float(evaluate(env, trainer.policies(r), eval_episodes, EVAL_SEED_BASE)["crb_time_avg"])
           for r in range(runs)]
    return out, wall


def measure(cases: Sequence[tuple[int, Scenario]], spec: AgentSpec, *, episodes: int = 120, train_seed: int = 0,
            eval_episodes: int = 10, n_fading: int = 64, threads: int | None = 1, runs: int = 1,
            log: Any = None) -> list[Row]:
    """Train and score on every ``(label, scenario)`` (module docstring); one :class:`Row` each."""
    rows = []
    for label, scenario in cases:
        straight, dp, dp_wall = references(scenario, eval_episodes, n_fading)
        learned, wall = learned_crb(scenario, spec, episodes, train_seed, eval_episodes, threads, runs)
        row = Row(label, scenario.name, scenario.n_uavs, scenario.n_slots, straight, statistics.fmean(learned), dp,
                  wall, dp_wall, tuple(learned))
        rows.append(row)
        if log is not None:
            print(table([row], header=not rows[:-1]), file=log, flush=True)
    return rows


def run(seeds: Sequence[int], spec: AgentSpec, *, n_uavs: int = 1, **kwargs: Any) -> list[Row]:
    """:func:`measure` on the generated scenario of every seed."""
    return measure([(seed, random_scenario(seed, n_uavs=n_uavs)) for seed in seeds], spec, **kwargs)


def study_cases(setting: str, uav_counts: Sequence[int], overrides: Mapping[str, Any]) -> list[tuple[int, Scenario]]:
    """``(K, scenario)`` of a setting of the shipped multi-UAV study at each K, with ``overrides`` applied."""
    from marl_isac.config import scenario_from_dict, with_overrides
    from marl_isac.study import load_study

    study = load_study("multi")
    found = [s for s in study.settings if s.name == setting]
    if not found:
        raise SystemExit(f"--setting {setting}: the multi study has {[s.name for s in study.settings]}")
    return [(k, with_overrides(scenario_from_dict(found[0].scenario(k)), overrides)) for k in uav_counts]


def summary(rows: Sequence[Row]) -> dict[str, float]:
    """Median, worst and mean share, the median gap to the DP and the mean training wall time."""
    shares = [r.share for r in rows]
    return {"median_share": statistics.median(shares), "worst_share": min(shares),
            "mean_share": statistics.fmean(shares), "median_gap_to_dp": statistics.median(r.gap_to_dp for r in rows),
            "mean_train_wall_s": statistics.fmean(r.train_wall_s for r in rows)}


def table(rows: Sequence[Row], header: bool = True) -> str:
    """The rows as a markdown table (CRBs in 1e-4 rad^2)."""
    lines = ["| seed / K | K | slots | straight | learned | DP | DP gain | learned vs DP | share | train s |",
             "|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"] if header else []
    lines += [f"| {r.seed} | {r.n_uavs} | {r.n_slots} | {r.straight * 1e4:.4f} | {r.learned * 1e4:.4f} | "
              f"{r.dp * 1e4:.4f} | {100 * r.dp_gain:.2f} % | {100 * r.gap_to_dp:+.2f} % | {100 * r.share:.1f} % | "
              f"{r.train_wall_s:.0f} |" for r in rows]
    return "\n".join(lines)


def _sac_overrides(items: Sequence[str], flag: str = "--sac") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep:
            raise SystemExit(f"{flag} {item}: expected KEY=VALUE (a TOML value)")
        try:
            out[key.strip()] = tomllib.loads(f"v = {value}")["v"]
        except tomllib.TOMLDecodeError:
            out[key.strip()] = value  # a bare string
    return out


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--set", choices=sorted(SEED_SETS), default="tuning", help="the seed set (default tuning)")
    p.add_argument("--seeds", type=int, nargs="+", default=None, help="explicit scenario seeds (replace --set)")
    p.add_argument("--n", type=int, default=8, help="scenarios of the set (default 8)")
    p.add_argument("--uavs", type=int, nargs="+", choices=(1, 2, 3), default=[1],
                   help="K: generated scenarios take one (1 or 2); --setting measures each")
    p.add_argument("--setting", default=None, help="a setting of the multi-UAV study instead of generated scenarios")
    p.add_argument("--override", action="append", default=[], metavar="KEY=VALUE", help="scenario override")
    p.add_argument("--runs", type=int, default=1, help="training runs per scenario, batched (default 1)")
    p.add_argument("--agent", default="sac", help="the UAVs' agent spec (default agents/sac.toml)")
    p.add_argument("--sac", action="append", default=[], metavar="KEY=VALUE", help="replace a [sac] value")
    p.add_argument("--episodes", type=int, default=120)
    p.add_argument("--train-seed", type=int, default=0)
    p.add_argument("--eval-episodes", type=int, default=10)
    p.add_argument("--n-fading", type=int, default=64, help="the DP's common fading samples (default 64)")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--json", default=None, help="write the rows and the summary to this file")
    args = p.parse_args(argv)
    spec = spec_with(args.agent, _sac_overrides(args.sac))
    overrides = _sac_overrides(args.override, "--override")
    if args.setting is not None:
        cases = study_cases(args.setting, args.uavs, overrides)
    else:
        from marl_isac.config import with_overrides

        if len(args.uavs) != 1 or args.uavs[0] > 2:
            raise SystemExit("--uavs: generated scenarios take one K, 1 or 2")
        seeds = args.seeds if args.seeds is not None else SEED_SETS[args.set][: args.n]
        cases = [(seed, with_overrides(random_scenario(seed, n_uavs=args.uavs[0]), overrides)) for seed in seeds]
    rows = measure(cases, spec, episodes=args.episodes, train_seed=args.train_seed, eval_episodes=args.eval_episodes,
                   n_fading=args.n_fading, threads=args.threads, runs=args.runs, log=sys.stdout)
    s = summary(rows)
    print(f"\nmedian share {100 * s['median_share']:.1f} %, worst {100 * s['worst_share']:.1f} %, mean "
          f"{100 * s['mean_share']:.1f} %; median learned vs DP {100 * s['median_gap_to_dp']:+.2f} %; "
          f"{s['mean_train_wall_s']:.0f} s of training per scenario")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"args": vars(args), "rows": [asdict(r) for r in rows], "summary": s}, fh, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
