"""The applications built on the library: what the paper's Sec. IV and the studies run, and the sweeps they run on.

* :mod:`~marl_isac.experiments.reproduction`: Sec. IV regenerated (``marl-isac reproduce``; docs/reproduction.md);
* :mod:`~marl_isac.experiments.study` and :mod:`~marl_isac.experiments.study_report`: the multi-UAV study and its
  report (``marl-isac study``; docs/study.md);
* :mod:`~marl_isac.experiments.sweepfile`: sweep files (``marl-isac sweep SWEEP.toml``; docs/sweeps.md), and
  :mod:`~marl_isac.experiments.sweep`, the sweep engine they all run on (serial, process pool, Ray).

Nothing in the library (every other module of :mod:`marl_isac` but :mod:`marl_isac.cli`) imports this package
(``tests/test_layout.py``); docs/design.md §1 draws the two layers.

``marl_isac.experiments`` was the Sec. IV module before it became this package: its names are served here from
:mod:`~marl_isac.experiments.reproduction` (imported on first use, so that importing the sweep engine alone, as the
Ray watchdog process does, stays light), and ``from marl_isac.experiments import reproduce`` keeps working. The
other old paths (``marl_isac.study``, ``marl_isac.study_report``, ``marl_isac.sweep``, ``marl_isac.sweepfile``) are
the moved modules under their former names.
"""

from __future__ import annotations

from typing import Any

#: the names of the Sec. IV module (the former ``marl_isac.experiments``), :mod:`marl_isac.experiments.reproduction`
__all__ = ["EVAL_SEED", "METHOD_ORDER", "ReproduceConfig", "SweepPoint", "evaluate_claims", "oracle_task",
           "parse_cli_config", "provenance", "record_reproduction", "reproduce", "scripted_task", "sweep_points",
           "train_task"]


def __getattr__(name: str) -> Any:
    """A name of the former Sec. IV module, from :mod:`~marl_isac.experiments.reproduction`."""
    if name in __all__:
        from marl_isac.experiments import reproduction

        return getattr(reproduction, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
