"""Shared test configuration: the hypothesis profiles.

Every run is deterministic by default: profile "ci" (derandomised, no deadline, no example database, so a run
depends neither on the luck of a draw nor on examples saved by earlier local runs). Random exploration is opt-in:
``HYPOTHESIS_PROFILE=explore`` or ``--hypothesis-profile=explore`` (fresh random draws each run, failures saved to
.hypothesis/ and replayed; pin a failing draw found this way as an ``@example`` on its test).
"""

from __future__ import annotations

import os

# numpy's BLAS single-threaded, as the CLI runs it (marl_isac/cli.py): its threads only slow the small batched
# linear algebra of the beamformers down, by up to 16x on a shared machine. Before anything loads numpy.
for _var in ("OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import pytest  # noqa: E402
from hypothesis import settings  # noqa: E402

PROFILES = ("ci", "explore")
settings.register_profile("ci", derandomize=True, deadline=None, database=None, print_blob=True)
settings.register_profile("explore", deadline=None, print_blob=True)


def pytest_configure(config: pytest.Config) -> None:
    """Load the profile named by ``HYPOTHESIS_PROFILE`` ("ci" when unset), unless hypothesis's own option
    ``--hypothesis-profile`` names one."""
    if config.getoption("hypothesis_profile", None):
        return
    name = os.environ.get("HYPOTHESIS_PROFILE", "ci")
    if name not in PROFILES:
        raise pytest.UsageError(f"HYPOTHESIS_PROFILE = {name!r}: unknown, must be one of {', '.join(PROFILES)}")
    settings.load_profile(name)
