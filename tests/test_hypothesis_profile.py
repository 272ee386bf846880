"""The test run itself is reproducible: the default hypothesis profile is derandomised (tests/conftest.py)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

_DRAWN: list[int] = []


def test_default_profile_is_derandomised(pytestconfig: pytest.Config) -> None:
    """Issue 23 item 16: CI never set CI, so the default ("dev") profile drew fresh random examples every run."""
    if pytestconfig.getoption("hypothesis_profile", None) or os.environ.get("HYPOTHESIS_PROFILE", "ci") != "ci":
        pytest.skip("a hypothesis profile was chosen for this run")
    current = settings()
    assert current.derandomize is True and current.deadline is None and current.database is None


@settings(max_examples=5)
@given(x=st.integers())
def _draw(x: int) -> None:
    _DRAWN.append(x)


def test_two_runs_draw_the_same_examples(pytestconfig: pytest.Config) -> None:
    if pytestconfig.getoption("hypothesis_profile", None) or os.environ.get("HYPOTHESIS_PROFILE", "ci") != "ci":
        pytest.skip("a hypothesis profile was chosen for this run")
    _DRAWN.clear()
    _draw()
    first = list(_DRAWN)
    _DRAWN.clear()
    _draw()
    assert _DRAWN == first and len(first) == 5


def test_unknown_profile_is_one_clear_line() -> None:
    root = Path(__file__).parent.parent
    env = {**os.environ, "HYPOTHESIS_PROFILE": "nightly"}
    out = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "--co",
                          "tests/test_hypothesis_profile.py"], cwd=root, env=env, capture_output=True, text=True,
                         timeout=120)
    assert out.returncode != 0
    assert "HYPOTHESIS_PROFILE = 'nightly': unknown, must be one of ci, explore" in out.stdout + out.stderr
