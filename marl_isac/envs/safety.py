"""The old path of :mod:`marl_isac.safety` (the safety filter moved below ``envs/``: config checks a scenario with it).

This module *is* that module (the same object, every name): ``from marl_isac.envs.safety import SafetyFilter``
keeps working; new code imports ``marl_isac.safety``.
"""

import sys

from marl_isac import safety as _moved

sys.modules[__name__] = _moved
