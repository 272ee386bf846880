"""Shared test configuration: hypothesis profiles ("ci" when the environment variable CI is set, else "dev")."""

from __future__ import annotations

import os

# numpy's BLAS single-threaded, as the CLI runs it (marl_isac/cli.py): its threads only slow the small batched
# linear algebra of the beamformers down, by up to 16x on a shared machine. Before anything loads numpy.
for _var in ("OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

from hypothesis import settings  # noqa: E402

settings.register_profile("ci", derandomize=True, deadline=None, print_blob=True)
settings.register_profile("dev", deadline=None)
settings.load_profile("ci" if os.environ.get("CI") else "dev")
