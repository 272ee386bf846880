"""The old path of :mod:`marl_isac.experiments.sweep` (moved with the applications, docs/design.md §1).

This module *is* that module (the same object, every name, private ones too): ``import marl_isac.sweep`` and
``from marl_isac.sweep import ...`` keep working; new code imports ``marl_isac.experiments.sweep``.
"""

import sys

from marl_isac.experiments import sweep as _moved

sys.modules[__name__] = _moved
