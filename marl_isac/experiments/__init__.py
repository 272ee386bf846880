"""The applications built on the library: what the paper's Sec. IV and the studies run, and the sweeps they run on.

* :mod:`~marl_isac.experiments.reproduction`: Sec. IV regenerated (``marl-isac reproduce``; docs/reproduction.md);
* :mod:`~marl_isac.experiments.study` and :mod:`~marl_isac.experiments.study_report`: the multi-UAV study and its
  report (``marl-isac study``; docs/study.md);
* :mod:`~marl_isac.experiments.sweepfile`: sweep files (``marl-isac sweep SWEEP.toml``; docs/sweeps.md), and
  :mod:`~marl_isac.experiments.sweep`, the sweep engine they all run on (serial, process pool, Ray).

Nothing in the library (every other module of :mod:`marl_isac` but :mod:`marl_isac.cli`) imports this package
(``tests/test_layout.py``); docs/design.md §1 draws the two layers.
"""
