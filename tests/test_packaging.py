"""Packaging: the wheel (and the wheel built from the sdist) carries every preset, loadable by name from any directory.

The wheel is built offline (``pip wheel --no-deps --no-build-isolation --no-index``) with the environment's
setuptools (the ``test`` extra pins one that reads this ``pyproject.toml``), installed with ``pip install --target``
into a temporary folder, and imported in a subprocess whose ``PYTHONPATH`` is that folder and whose working directory
is another temporary folder: neither the repository nor its ``envs/`` / ``agents/`` links are reachable from there.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import subprocess
import sys
import tarfile
import textwrap
import zipfile
from pathlib import Path

import pytest

from marl_isac.config import available_scenarios, load_scenario, scenario_to_dict
from marl_isac.errors import ConfigError
from marl_isac.presets import PRESET_KINDS, available_presets, preset_dir, resolve_preset

ROOT = Path(__file__).resolve().parents[1]
# what a build needs: the metadata, the readme it embeds, the package (presets included)
_BUILD_INPUTS = ("pyproject.toml", "README.md", "marl_isac")


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _run(cmd: list[str], cwd: Path, env: dict[str, str] | None = None, timeout: float = 120) -> str:
    res = subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout)
    assert res.returncode == 0, f"{cmd} failed ({res.returncode}):\n{res.stdout[-3000:]}\n{res.stderr[-3000:]}"
    return res.stdout


def _pip(*args: str, cwd: Path) -> str:
    return _run([sys.executable, "-m", "pip", "--disable-pip-version-check", "--no-input", *args], cwd=cwd)


@pytest.fixture(scope="module")
def built(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """A wheel built from a copy of the source tree, the wheel built from its sdist, and the first one installed."""
    pytest.importorskip("setuptools", minversion="77", reason="the test extra installs setuptools>=77")
    base = tmp_path_factory.mktemp("pkg")
    src = base / "src"
    src.mkdir()
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc", "*.egg-info")
    for name in _BUILD_INPUTS:  # a copy, so that no build/ or egg-info lands in (or is read back from) the checkout
        p = ROOT / name
        if p.is_dir():
            shutil.copytree(p, src / name, ignore=ignore)
        else:
            shutil.copy2(p, src / name)
    flags = ["--no-deps", "--no-build-isolation", "--no-index"]
    _pip("wheel", *flags, "-q", str(src), "-w", str(base / "wheel"), cwd=base)
    (wheel,) = (base / "wheel").glob("marl_isac-*.whl")
    # the sdist, then a wheel built from the unpacked sdist (what pip does with an sdist from an index)
    sdist_dir = base / "sdist"
    _run([sys.executable, "-c", f"from setuptools import build_meta as b; b.build_sdist({str(sdist_dir)!r})"],
         cwd=src)
    (sdist,) = sdist_dir.glob("marl_isac-*.tar.gz")
    with tarfile.open(sdist) as tf:
        kw = {"filter": "data"} if hasattr(tarfile, "data_filter") else {}  # the filter exists from 3.11.4 on
        tf.extractall(base / "unpacked", **kw)
    (unpacked,) = (base / "unpacked").iterdir()
    _pip("wheel", *flags, "-q", str(unpacked), "-w", str(base / "wheel_from_sdist"), cwd=base)
    (wheel2,) = (base / "wheel_from_sdist").glob("marl_isac-*.whl")
    site = base / "site"
    _pip("install", *flags, "-q", "--target", str(site), str(wheel), cwd=base)
    elsewhere = base / "elsewhere"
    elsewhere.mkdir()
    return {"wheel": wheel, "wheel_from_sdist": wheel2, "site": site, "cwd": elsewhere}


def _expected_presets() -> dict[str, str]:
    """{"marl_isac/presets/KIND/NAME.toml": sha256} of the presets in this checkout."""
    studies = preset_dir("envs").parent / "studies"  # the study files of `marl-isac study` ship beside them
    return {f"marl_isac/presets/{kind}/{name}.toml": _sha256(preset_dir(kind) / f"{name}.toml")
            for kind in PRESET_KINDS for name in available_presets(kind)} | {
        f"marl_isac/presets/studies/{p.name}": _sha256(p) for p in sorted(studies.glob("*.toml"))}


@pytest.mark.parametrize("which", ["wheel", "wheel_from_sdist"])
def test_wheels_carry_every_preset(built: dict[str, Path], which: str) -> None:
    expected = _expected_presets()
    assert len(expected) >= 8  # 4 scenarios and 4 agent specs at least
    with zipfile.ZipFile(built[which]) as zf:
        shipped = {n: hashlib.sha256(zf.read(n)).hexdigest() for n in zf.namelist() if n.endswith(".toml")}
    assert shipped == expected


_PROBE = textwrap.dedent("""
    import hashlib, json, sys
    import marl_isac
    from marl_isac.agents.spec import load_agent_spec
    from marl_isac.cli import main
    from marl_isac.config import available_scenarios, load_scenario, scenario_to_dict
    from marl_isac.envs import parallel_env
    from marl_isac.presets import available_presets, resolve_preset

    out = {"package": marl_isac.__file__, "scenarios": {}, "agents": {}}
    for name in available_scenarios():
        out["scenarios"][name] = scenario_to_dict(load_scenario(name))
        assert scenario_to_dict(load_scenario(f"envs/{name}.toml")) == out["scenarios"][name]
    for name in available_presets("agents"):
        path = resolve_preset("agents", name)
        spec = load_agent_spec(name)
        assert type(load_agent_spec(f"agents/{name}.toml")) is type(spec)
        out["agents"][name] = [hashlib.sha256(path.read_bytes()).hexdigest(), type(spec).__name__]
    env = parallel_env("paper", beamformer="exact")
    env.reset(seed=0)
    out["paper_agents"] = list(env.possible_agents)
    # the CLI's defaults (--env envs/paper.toml) and the --agent NAME form, from a directory without envs/ or agents/
    out["evaluate_rc"] = main(["evaluate", "--episodes", "1", "--json"])
    out["train_rc"] = main(["train", "--env", "three_uav", "--beamformer", "exact", "--agent", "uav=sac",
                            "--agent", "bs=bs_fixed", "--episodes", "1", "--eval-episodes", "1", "--out", "run",
                            "--threads", "1", "--no-progress"])
    print("PROBE " + json.dumps(out))
""")


def test_installed_wheel_loads_presets_by_name_from_any_directory(built: dict[str, Path]) -> None:
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME", "PYTHONSAFEPATH")}
    env["PYTHONPATH"] = str(built["site"])
    env.setdefault("MPLBACKEND", "Agg")
    stdout = _run([sys.executable, "-c", _PROBE], cwd=built["cwd"], env=env, timeout=300)
    out = json.loads(next(line for line in stdout.splitlines() if line.startswith("PROBE "))[len("PROBE "):])
    # the installed copy was imported, not the checkout
    assert Path(out["package"]).resolve().is_relative_to(built["site"].resolve())
    assert not (built["cwd"] / "envs").exists() and not (built["cwd"] / "agents").exists()
    # every scenario name loads to the same scenario as from this checkout
    assert set(out["scenarios"]) == set(available_scenarios()) >= {"paper", "two_uav", "three_uav",
                                                                    "two_uav_two_target"}
    for name, d in out["scenarios"].items():
        assert d == json.loads(json.dumps(scenario_to_dict(load_scenario(name)))), name
    # every agent spec by name is the same file, and SAC loads as a learner
    assert {n: h for n, (h, _) in out["agents"].items()} == {
        n: _sha256(preset_dir("agents") / f"{n}.toml") for n in available_presets("agents")}
    assert out["agents"]["sac"][1] == "AgentConfig"
    assert out["paper_agents"] == ["uav_0", "bs_0"]
    assert out["evaluate_rc"] == 0 and out["train_rc"] == 0
    assert (built["cwd"] / "run" / "metrics.csv").is_file()


def test_top_level_folders_are_the_packaged_presets() -> None:
    """The repository's envs/ and agents/ are the package's files (one copy), wherever the checkout has them."""
    for kind in PRESET_KINDS:
        top = ROOT / kind
        if not top.is_dir():  # an unpacked sdist has only the packaged copy (and git without symlinks a text file)
            continue
        assert sorted(p.stem for p in top.glob("*.toml")) == available_presets(kind)
        for name in available_presets(kind):
            assert (top / f"{name}.toml").resolve() == (preset_dir(kind) / f"{name}.toml").resolve(), name


def test_resolve_preset_paths_names_and_errors(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)
    paper = preset_dir("envs") / "paper.toml"
    for form in ("paper", "paper.toml", "envs/paper", "envs/paper.toml", str(paper)):
        assert resolve_preset("envs", form).resolve() == paper.resolve(), form
    assert resolve_preset("agents", "sac").resolve() == (preset_dir("agents") / "sac.toml").resolve()
    # an existing file wins over a preset of the same name
    own = tmp_path / "paper.toml"
    own.write_text(paper.read_text().replace("power_dbm = 40.0", "power_dbm = 37.0", 1))
    assert resolve_preset("envs", "paper.toml") == Path("paper.toml")
    assert load_scenario("paper.toml") != load_scenario("paper")
    # a path in some other folder is never redirected to a preset; names of the other kind are not found
    for kind, bad in (("envs", "elsewhere/paper.toml"), ("envs", "sac"), ("agents", "paper"), ("agents", "nope")):
        with pytest.raises(ConfigError) as err:
            resolve_preset(kind, bad)
        msg = str(err.value)
        assert repr(bad) in msg and "\n" not in msg
        assert all(n in msg for n in available_presets(kind)), msg
