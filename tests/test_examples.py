"""examples/quickstart.py and examples/rerun_multi_uav.py run as documented and print what they claim."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from marl_isac.agents.scripted import FixedBeam, HoverAt, StraightLine
from marl_isac.envs.uav_isac import parallel_env
from marl_isac.evaluate import evaluate, rollout

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def _run(script: str, *args: str, cwd: Path) -> str:
    done = subprocess.run([sys.executable, str(EXAMPLES / script), *args], cwd=cwd, capture_output=True, text=True,
                          timeout=300, check=False)
    assert done.returncode == 0, done.stderr
    return done.stdout


def test_quickstart_prints_the_three_methods_crbs(tmp_path: Path) -> None:
    out = _run("quickstart.py", cwd=tmp_path)
    printed = {m.group(1).strip(): float(m.group(2))
               for m in re.finditer(r"^(.+?) time-averaged CRB = ([0-9.e+-]+) rad\^2$", out, re.MULTILINE)}
    assert list(printed) == ["off + StraightLine", "exact + StraightLine", "exact + HoverAt"]
    # each number is evaluate()'s, to the 5 digits printed
    for (label, value), (bf, uav) in zip(printed.items(), (("off", StraightLine()), ("exact", StraightLine()),
                                                           ("exact", HoverAt((38.0, 30.0)))), strict=True):
        ref = evaluate(parallel_env("paper", beamformer=bf), {"uav_0": uav, "bs_0": FixedBeam(1.0)}, episodes=5,
                       seed=0)["crb_time_avg"]
        assert value == pytest.approx(ref, rel=1e-4), label
    # the UAV's AN lowers the CRB, and hovering near the target lowers it further (Sec. IV's ordering)
    assert printed["off + StraightLine"] > printed["exact + StraightLine"] > printed["exact + HoverAt"] > 0


def test_rerun_multi_uav_records_every_uav(tmp_path: Path) -> None:
    pytest.importorskip("rerun")
    from rerun.chunk import RrdReader

    path = tmp_path / "multi.rrd"
    out = _run("rerun_multi_uav.py", str(path), "--env", "two_uav", cwd=tmp_path)
    value = float(re.search(r"time-averaged CRB ([0-9.e+-]+) rad\^2", out).group(1))
    env = parallel_env("two_uav", beamformer="exact")
    policies = {"uav_0": HoverAt((30.0, 30.0)), "uav_1": StraightLine(), "bs_0": FixedBeam(1.0)}  # its defaults
    ref = rollout(env, policies, seed=0, deterministic=True).crb_time_avg
    assert value == pytest.approx(ref, rel=1e-4)
    entities = {chunk.entity_path for chunk in RrdReader(path).stream()}
    assert {"/world/uav_0/position", "/world/uav_1/position"} <= entities
    assert np.isfinite(value)
