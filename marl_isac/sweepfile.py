"""The old path of :mod:`marl_isac.experiments.sweepfile` (moved with the applications, docs/design.md §1).

This module *is* that module (the same object, every name, private ones too): ``import marl_isac.sweepfile`` and
``from marl_isac.sweepfile import ...`` keep working; new code imports ``marl_isac.experiments.sweepfile``.
"""

import sys

from marl_isac.experiments import sweepfile as _moved

sys.modules[__name__] = _moved
