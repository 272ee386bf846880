"""The README and the docs pages say what the code does: their Python examples run and print what they claim, the
README's test command is the one CI runs, and their links point at files of the repository."""

from __future__ import annotations

import math
import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

from marl_isac.envs import parallel_env

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
# pages written alongside this one that other changes add; a link to them may dangle until they land
_FLOAT = r"[-+]?\d+(?:\.\d+)?(?:e[-+]?\d+)?"


def _blocks(path: Path, lang: str) -> list[str]:
    return re.findall(rf"^```{lang}\n(.*?)^```", path.read_text(), flags=re.S | re.M)


def _section(path: Path, heading: str) -> str:
    text = path.read_text()
    start = text.index(f"\n## {heading}\n")
    end = text.find("\n## ", start + 1)
    return text[start: end if end > 0 else None]


def _run_python(code: str, tmp_path: Path) -> str:
    env = {**os.environ, "MPLBACKEND": "Agg", "PYTHONPATH": os.pathsep.join(
        [str(ROOT), *filter(None, [os.environ.get("PYTHONPATH")])])}
    res = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, env=env, capture_output=True, text=True,
                         timeout=300)
    assert res.returncode == 0, f"example failed:\n{code}\n{res.stderr[-3000:]}"
    return res.stdout


def _printed(stdout: str, label: str) -> float:
    m = re.search(rf"^{re.escape(label)}\s*({_FLOAT})\s*$", stdout, flags=re.M | re.I)
    assert m, f"no line {label!r} in:\n{stdout}"
    return float(m.group(1))


def test_readme_example_is_ten_lines_and_prints_what_it_claims(tmp_path: Path) -> None:
    (code,) = re.findall(r"^```python\n(.*?)^```", _section(README, "Ten lines of Python"), flags=re.S | re.M)
    assert len([line for line in code.splitlines() if line.strip()]) <= 10
    out = _run_python(code, tmp_path)
    straight = _printed(out, "straight line:")
    claimed = float(re.search(rf"straight\[\"crb_time_avg\"\]\)\s*#\s*({_FLOAT})", code).group(1))
    assert straight == pytest.approx(claimed, rel=1e-4)
    # the random flight's CRB is finite and below the BS-only CRB of the same slots (AN in the null space only helps)
    random_flight = _printed(out, "random flight:")
    env = parallel_env("paper", beamformer="off")
    env.reset(seed=0)
    while env.agents:
        _, _, _, _, infos = env.step({a: env.action_space(a).sample() for a in env.agents})
    bs_only = infos["uav_0"]["crb_time_avg"]
    assert math.isfinite(random_flight) and 0.0 < random_flight < bs_only


def test_physics_page_example_prints_the_claimed_crb_twice(tmp_path: Path) -> None:
    page = ROOT / "docs" / "physics.md"
    (code,) = _blocks(page, "python")
    claimed = float(re.search(rf"Both print ({_FLOAT})", page.read_text()).group(1))
    values = [float(v) for v in re.findall(rf"^{_FLOAT}$", _run_python(code, tmp_path), flags=re.M)]
    assert len(values) == 2
    for v in values:
        assert v == pytest.approx(claimed, rel=1e-4)


def test_environment_page_examples_run(tmp_path: Path) -> None:
    first, second = _blocks(ROOT / "docs" / "environment.md", "python")
    crb = float(_run_python(first, tmp_path).strip())
    assert math.isfinite(crb) and 0.0 < crb < 1e-3
    assert _run_python(second, tmp_path).split() == ["4", "sdr"]


def test_readme_test_command_is_what_ci_runs() -> None:
    readme_cmds = [block.strip() for block in _blocks(README, "bash")]
    test_cmd = next(c for c in readme_cmds if "pytest" in c)
    readme_steps = [shlex.split(step) for step in test_cmd.split(" && ")]
    ci = (ROOT / ".ci" / "run").read_text()
    ci_steps = [shlex.split(line) for line in ci.splitlines()
                if re.match(r"^(python3 -m venv|\.venv/bin/pip install|\.venv/bin/python -m pytest)", line)]
    # CI adds pip's -q only
    assert readme_steps == [[w for w in step if not (step[0].endswith("pip") and w == "-q")] for step in ci_steps]
    # the first command installs the same pinned torch and trains with the shipped presets
    main_cmd = readme_cmds[0]
    assert "torch==2.13.0" in main_cmd and "marl-isac train" in main_cmd and "marl-isac evaluate" in main_cmd
    for ref in re.findall(r"(?:envs|agents)/\w+\.toml", main_cmd):
        assert (ROOT / ref).is_file(), ref


def _doc_pages() -> list[Path]:
    return [README, *sorted((ROOT / "docs").glob("*.md"))]


@pytest.mark.parametrize("page", _doc_pages(), ids=lambda p: p.name)
def test_links_point_at_files_of_the_repository(page: Path) -> None:
    for target in re.findall(r"\]\(([^)\s]+)\)", page.read_text()):
        if re.match(r"^[a-z]+://", target) or target.startswith("#"):
            continue
        path = (page.parent / target.split("#", 1)[0]).resolve()
        assert path.is_relative_to(ROOT), f"{page.name}: {target} points outside the repository"
        assert path.exists(), f"{page.name}: {target} does not exist"
        if "#" in target and path.suffix == ".md":
            fragment = target.split("#", 1)[1]
            assert fragment in _anchors(path), f"{page.name}: {target}: no such heading in {path.name}"


def _anchors(page: Path) -> set[str]:
    """GitHub's anchors of a Markdown page's headings: lower case, punctuation dropped, spaces as hyphens."""
    headings = re.findall(r"^#+ (.+)$", re.sub(r"^```.*?^```", "", page.read_text(), flags=re.S | re.M), flags=re.M)
    return {re.sub(r"[^\w\- ]", "", h.strip().lower()).replace(" ", "-") for h in headings}


def test_readme_is_short_and_nothing_points_outside_the_repository() -> None:
    assert len(README.read_text().splitlines()) <= 200
    brief = "DESIGN" + ".md"  # the name of a developers' brief that is not part of the repository
    tracked = subprocess.run(["git", "ls-files"], cwd=ROOT, capture_output=True, text=True)
    files = tracked.stdout.split() if tracked.returncode == 0 else [
        str(p.relative_to(ROOT)) for p in ROOT.rglob("*") if p.is_file() and ".git" not in p.parts]
    for name in files:
        p = ROOT / name
        if p.suffix not in {".py", ".md", ".toml", ".txt", ".cfg", ".yml", ".yaml", ""} or not p.is_file():
            continue
        assert brief not in p.read_text(errors="ignore"), name
