"""The old path of :mod:`marl_isac.experiments.study` (moved with the applications, docs/design.md §1).

This module *is* that module (the same object, every name, private ones too): ``import marl_isac.study`` and
``from marl_isac.study import ...`` keep working; new code imports ``marl_isac.experiments.study``.
"""

import sys

from marl_isac.experiments import study as _moved

sys.modules[__name__] = _moved
