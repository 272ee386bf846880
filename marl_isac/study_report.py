"""The old path of :mod:`marl_isac.experiments.study_report` (moved with the applications, docs/design.md §1).

This module *is* that module (the same object, every name, private ones too): ``import marl_isac.study_report`` and
``from marl_isac.study_report import ...`` keep working; new code imports ``marl_isac.experiments.study_report``.
"""

import sys

from marl_isac.experiments import study_report as _moved

sys.modules[__name__] = _moved
