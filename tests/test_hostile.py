"""Hostile but fair inputs: every one gets exactly one error line naming the field / file / value, never a traceback.

Families (table-driven): bad TOML files, ``--set`` overrides (every declared bound, type misuse, names that were
Python argument names), CLI misuse, bad paths, bad actions. The CLI runs in-process through
``marl_isac.cli.main`` (fast); a few cases run as subprocesses to see the real stderr and exit status. Beside them:
strict JSON results, the field table of docs/limits.md, physics that stays finite at every declared bound, and the
``view --web`` server's lifetime (SIGKILL of its parent) and sockets (127.0.0.1 only).
"""

from __future__ import annotations

import contextlib
import errno
import json
import math
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from study_files import ONE_TARGET_STRAIGHT

from marl_isac import cli
from marl_isac.cli import main
from marl_isac.config import ENVS_DIR, FIELDS, MAX_SLOTS, limits_table, load_scenario, with_overrides
from marl_isac.envs.uav_isac import UavIsacEnv, parallel_env
from marl_isac.errors import ActionError, ConfigError

REPO = Path(__file__).resolve().parents[1]
PAPER_TEXT = (ENVS_DIR / "paper.toml").read_text()
PREFIX = "marl-isac: error: "


def one_error_line(capsys: pytest.CaptureFixture[str], argv: list[str], *needles: str) -> str:
    """Run the CLI in-process; assert exit 2, exactly one stderr line starting with PREFIX holding every needle."""
    rc = main(argv)
    captured = capsys.readouterr()
    lines = captured.err.splitlines()
    assert rc == 2, (rc, captured.err)
    assert len(lines) == 1, captured.err
    line = lines[0]
    assert line.startswith(PREFIX), line
    assert "Traceback" not in captured.err and "Traceback" not in captured.out
    for needle in needles:
        assert needle in line, (needle, line)
    return line


def _declared_bounds() -> list[tuple[str, str, Any]]:
    """(--set key, the dotted field the error names, a value just outside) for every declared numeric bound."""
    cases = []
    for section, fields in FIELDS.items():
        for key, f in fields.items():
            if f.kind not in ("number", "integer") or not section:
                continue
            name = f"{section}[0].{key}" if section in ("uav", "target", "cu") else f"{section}.{key}"
            integer = f.kind == "integer"
            if f.hi is not None:
                cases.append((f"{section}.{key}", name, int(f.hi) * 10 + 7 if integer else abs(f.hi) * 10 + 1.5))
            if f.lo is not None:
                cases.append((f"{section}.{key}", name, int(f.lo) - 1 if integer else (f.lo if f.lo_open else
                                                                                          f.lo - abs(f.lo) - 1.5)))
    return cases


DECLARED = _declared_bounds()


# ------------------------------------------------------------------------------------------ family 1: --set bounds
@pytest.mark.parametrize(("key", "name", "value"), DECLARED, ids=[f"{k}={v}" for k, _, v in DECLARED])
def test_set_outside_every_declared_bound(capsys: pytest.CaptureFixture[str], key: str, name: str, value: Any
                                          ) -> None:
    line = one_error_line(capsys, ["evaluate", "--set", f"{key}={value!r}"], f"{name} = ", "must be", "paper.toml")
    assert re.search(r"\[|\(|>", line.split(f"{name} = ", 1)[1])  # the allowed range is stated


def test_declared_bounds_are_many() -> None:
    assert len(DECLARED) >= 50


# ------------------------------------------------------------------------------------ family 2: --set misuse / names
SET_CASES: list[tuple[str, list[str], tuple[str, ...]]] = [
    # the issue's silent wrong numbers
    ("rcs_1e300", ["target.0.rcs_m2=1e300"], ("target[0].rcs_m2 = 1e+300", "[1e-06, 1e+06]")),
    ("power_250", ["uav.power_dbm=250"], ("uav[0].power_dbm = 250", "[-30, 50] dBm")),
    ("rician_1e308", ["radio.rician_k=1e308"], ("radio.rician_k = 1e+308", "[0, 10000]")),
    ("wavelength_1e200", ["radio.wavelength_m=1e200"], ("radio.wavelength_m = 1e+200", "[0.0001, 10] m")),
    ("power_1e309_is_inf", ["uav.power_dbm=1e309"], ("uav[0].power_dbm = inf", "finite")),
    # names that used to collide with Python parameter names
    ("scenario_5", ["scenario=5"], ("scenario = 5: must be a table",)),
    ("beamformer_5", ["beamformer=5"], ("beamformer = 5: must be a table",)),
    ("source_1", ["source=1"], ("source = 1: unknown key",)),
    ("render_mode", ['render_mode="human"'], ("render_mode = 'human': unknown key",)),
    ("overrides_1", ["overrides=1"], ("overrides = 1: unknown key",)),
    ("self_1", ["self=1"], ("self = 1: unknown key",)),
    ("kwargs_1", ["kwargs={a=1}"], ("kwargs = {a: 1}: unknown key",)),
    ("env_str", ["env=paper"], ("env = 'paper': unknown key",)),
    # resource bounds, with their cost
    ("horizon_1e7", ["scenario.horizon_s=1e7"], ("scenario.horizon_s = 10000000.0", f"1 to {MAX_SLOTS} slots",
                                                 "resource bound", "s and")),
    ("antennas_1e8", ["uav.antennas=100000000"], ("uav[0].antennas = 100000000", "[2, 1024]", "resource bound")),
    ("bs_antennas_1e6", ["bs.antennas=1000000"], ("bs.antennas = 1000000", "[2, 1024]", "resource bound")),
    ("sdr_64", ["uav.antennas=64", 'beamformer.kind="sdr"'], ("uav[0].antennas = 64", "at most 32",
                                                              "beamformer.kind = 'sdr'", "resource bound")),
    ("too_many_uavs", ["uav=[" + ",".join(["{}"] * 17) + "]"], ("uav: 17 [[uav]] entries", "at most 16")),
    ("too_many_cus", ["cu=[" + ",".join(["{}"] * 65) + "]"], ("cu: 65 [[cu]] entries", "at most 64")),
    ("randomizations", ["beamformer.n_randomizations=1000000"], ("beamformer.n_randomizations = 1000000",
                                                                "[1, 10000]")),
    ("link_budget", ["uav.power_dbm=50", "radio.noise_cu_dbm=-180"], ("uav[0].power_dbm = 50.0", "cu[0]",
                                                                      "at most 150 dB")),
    # values of the wrong type
    ("nan", ["uav.power_dbm=nan"], ("uav[0].power_dbm = nan", "finite")),
    ("inf", ["radio.beta0_db=inf"], ("radio.beta0_db = inf", "finite")),
    ("minus_inf", ["bs.power_dbm=-inf"], ("bs.power_dbm = -inf", "finite")),
    ("bool", ["uav.power_dbm=true"], ("uav[0].power_dbm = True", "finite number")),
    ("word", ["uav.power_dbm=high"], ("uav[0].power_dbm = 'high'", "finite number")),
    ("list", ["uav.power_dbm=[1, 2]"], ("uav[0].power_dbm = [1, 2]", "finite number")),
    ("inline_table", ["radio.rician_k={a=1}"], ("radio.rician_k = {a: 1}", "finite number")),
    ("float_antennas", ["uav.antennas=8.5"], ("uav[0].antennas = 8.5", "an integer")),
    ("start_huge", ["uav.start_m=[1e300, 0]"], ("uav[0].start_m = [1e+300, 0]", "|x| <= 100000")),
    ("target_2d", ["target.0.position_m=[1, 2]"], ("target[0].position_m = [1, 2]", "3 finite numbers")),
    ("axis_zero", ["bs.array_axis=[0, 0, 0]"], ("bs.array_axis = [0.0, 0.0, 0.0]", "non-zero length")),
    ("name_empty", ['name=""'], ("name = ''", "non-empty string")),
    ("name_long", ["name=" + "x" * 300], ("name = 'xxx", "at most 200 characters")),
    # a newline in a name forged a second "marl-isac: error:" line in the output
    ("name_newline", ['name="a\\nmarl-isac: error: fake"'], ("name = 'a\\nmarl-isac", "printable")),
    ("speed_norm", ["scenario.speed_norm=manhattan"], ("scenario.speed_norm = 'manhattan'", "'axis'")),
    ("kind", ["beamformer.kind=magic"], ("beamformer.kind = 'magic'", "'exact'")),
    ("time_penalty_positive", ["reward.time_penalty=1"], ("reward.time_penalty = 1", "[-10000, 0]")),
    ("uav_entry_incomplete", ["uav=[{start_m=[1, 2]}]"], ("uav[0].altitude_m: missing required key",)),
    ("radio_list", ["radio=[1]"], ("radio = [1]: must be a table",)),
    ("uav_scalar", ["uav=5"], ("uav = 5: must be an array of tables",)),
    ("uav_empty", ["uav=[]"], ("uav = []: must have at least one",)),
    ("int_400_digits", ["uav.power_dbm=1" + "0" * 400], ("uav[0].power_dbm = ~1e400", "finite number")),
    ("int_5000_digits", ["uav.power_dbm=" + "1" * 5000], ("uav.power_dbm", "cannot be read")),
    ("deep_value", ["uav.power_dbm=" + "[" * 3000 + "]" * 3000], ("uav.power_dbm", "nested too deeply")),
    # malformed keys
    ("index_out_of_range", ["uav.7.power_dbm=40"], ("uav.7.power_dbm", "index 7 out of range")),
    ("too_many_levels", ["uav[0].start_m.1=4"], ("uav[0].start_m.1", "too many levels")),
    ("empty_part", ["uav..power_dbm=1"], ("uav..power_dbm", "dotted keys")),
    ("empty_key", ["=5"], ("override key ''",)),
    ("no_equals", ["uav.power_dbm"], ("--set 'uav.power_dbm'", "KEY=VALUE")),
    ("unknown_field", ["radio.foo=1"], ("radio.foo = 1: unknown key", "allowed keys")),
    ("section_not_table", ["name.x=1"], ("override 'name.x'", "is not a table")),
]


@pytest.mark.parametrize(("sets", "needles"), [(s, n) for _, s, n in SET_CASES], ids=[i for i, _, _ in SET_CASES])
def test_set_misuse(capsys: pytest.CaptureFixture[str], sets: list[str], needles: tuple[str, ...]) -> None:
    argv = ["evaluate"] + [x for item in sets for x in ("--set", item)]
    line = one_error_line(capsys, argv, *needles)
    assert len(line) < 1200


@pytest.mark.parametrize("command", ["train", "oracle"])
@pytest.mark.parametrize("key", ["source", "scenario", "beamformer", "render_mode"])
def test_former_argument_names_on_every_command(capsys: pytest.CaptureFixture[str], tmp_path: Path, command: str,
                                                key: str) -> None:
    argv = [command, "--set", f"{key}=1"] + (["--out", str(tmp_path / "run")] if command == "train" else [])
    one_error_line(capsys, argv, f"{key} = 1")
    assert not (tmp_path / "run" / "checkpoint.pt").exists()


def test_sdr_bound_applies_to_the_beamformer_flag(capsys: pytest.CaptureFixture[str]) -> None:
    one_error_line(capsys, ["evaluate", "--beamformer", "sdr", "--set", "uav.antennas=33"],
                   "uav[0].antennas = 33", "at most 32 with beamformer = 'sdr'")
    with pytest.raises(ConfigError, match=re.escape("uav[0].antennas = 64: must be at most 32")):
        UavIsacEnv("paper", beamformer="sdr", overrides={"uav.antennas": 64})


def test_overrides_are_one_mapping_in_the_api() -> None:
    for key in ("scenario", "source", "beamformer", "render_mode", "overrides"):
        with pytest.raises(ConfigError, match=re.escape(f"{key} = 1")):
            load_scenario("paper", {key: 1})
        with pytest.raises(ConfigError, match=re.escape(f"{key} = 1")):
            parallel_env("paper", overrides={key: 1})
    with pytest.raises(ConfigError, match="must be a mapping"):
        load_scenario("paper", [("uav.power_dbm", 37.0)])  # type: ignore[arg-type]
    s = load_scenario("paper", {"uav.power_dbm": 37.0})
    assert parallel_env(s, overrides={"uav.power_dbm": 30.0}).scenario.uavs[0].power_w == pytest.approx(1.0)
    assert with_overrides(s, {"uav[0].power_dbm": 30.0}) == parallel_env("paper", overrides={"uav.power_dbm": 30}
                                                                         ).scenario


@pytest.mark.parametrize(("key", "value", "shown"), [
    ("uav.power_dbm", 10**400, "uav[0].power_dbm = ~1e400: must be a finite number"),
    ("uav.antennas", -(10**4000), "uav[0].antennas = -~1e4000: must be an integer in [2, 1024]"),
    ("bs.position_m", [10**400, 0, 0], "bs.position_m = [~1e400, 0, 0]: must be a list of 3 finite numbers"),
    ("uav.antennas", 10**30, "uav[0].antennas = 1e+30: must be an integer"),
])
def test_an_int_beyond_the_float_range_is_one_config_error(key: str, value: object, shown: str) -> None:
    """Python ints have no size limit (TOML's stop at 64 bits): such an override was an OverflowError traceback."""
    with pytest.raises(ConfigError, match=re.escape(shown)):
        load_scenario("paper", {key: value})


@pytest.mark.parametrize(("scenario", "key", "where", "needle"), [
    ("paper", "target.0.position_m", [0.0, 40.0, 10.0], "lies on the BS array axis"),  # endfire: CRB inf, obs NaN
    ("paper", "target.0.position_m", [0.0, 0.0, 10.0], "lies on the BS array axis"),
    ("two_uav_two_target", "target.1.position_m", [45.1, 35.0, 1.5], "almost the direction of target[0]"),  # CRB < 0
    ("two_uav_two_target", "target.1.position_m", [22.5, 32.5, 5.75], "almost the direction of target[0]"),  # one ray
])
def test_targets_the_bs_cannot_tell_apart_are_refused(scenario: str, key: str, where: list[float],
                                                      needle: str) -> None:
    """Valid-looking target positions gave an infinite CRB (and NaN observations), negative CRBs, or a LinAlgError
    traceback: they are refused at load, naming the target."""
    index = key.split(".")[1]
    with pytest.raises(ConfigError, match=re.escape(f"target[{index}].position_m = ") + ".*" + re.escape(needle)):
        load_scenario(scenario, {key: where})


def test_close_targets_above_the_angle_gap_give_finite_positive_crbs() -> None:
    """Just above the gap (sin theta 1.2e-3 apart) the scenario loads and every slot's CRBs are finite and > 0."""
    env = parallel_env("two_uav_two_target", beamformer="off", overrides={"target.1.position_m": [45.5, 35.0, 1.5]})
    env.reset(seed=0)
    for _ in range(5):
        _, rewards, _, _, infos = env.step({a: np.zeros(env.action_space(a).shape) for a in env.agents})
        crb = np.asarray(infos["uav_0"]["crb"])
        assert crb.shape == (2,) and np.all(np.isfinite(crb)) and np.all(crb > 0)
        assert all(np.isfinite(r) for r in rewards.values())


def test_python_api_misuse_is_one_clear_error() -> None:
    """Raw KeyError / AttributeError / numpy errors of the Python API (found by probing) are one named error."""
    from marl_isac.envs.gym_vector import UavIsacVectorEnv

    venv = UavIsacVectorEnv(2)
    with pytest.raises(RuntimeError, match=r"step\(\) before reset\(\)"):  # was KeyError: 'bs_0'
        venv.step(np.zeros((2, 2)))
    venv.reset(seed=0)
    for bad in ([[0.0, 0.0], [0.0]], "ab"):  # was numpy's "setting an array element with a sequence"
        with pytest.raises(ActionError, match=r"actions: must be a float array of shape \(2, 2\)"):
            venv.step(bad)
    assert np.all(np.isfinite(venv.step(np.zeros((2, 2)))[1]))  # still usable
    with pytest.raises(ValueError, match=re.escape("learners = 'uav_0': must be a list of UAV agents")):
        UavIsacVectorEnv(2, learners="uav_0")  # was read as the letters ['u', 'a', 'v', '_', '0']
    from marl_isac.beamforming import make_beamformer

    for kw, needle in (({"seed": -1}, "seed = -1: must be an integer >= 0"),  # was numpy's own message
                       ({"n_randomizations": 0}, "n_randomizations = 0: must be an integer in [1, 10000]"),
                       ({"n_randomizations": 10**12}, "n_randomizations = 1000000000000: must be an integer")):
        with pytest.raises(ValueError, match=re.escape(needle)):
            make_beamformer("sdr", **kw)
    assert make_beamformer("sdr", seed=np.int64(3)).name == "sdr"
    from marl_isac.agents.scripted import FixedBeam, StraightLine
    from marl_isac.evaluate import evaluate

    env = parallel_env("paper")
    policies = {"uav_0": StraightLine(), "bs_0": FixedBeam(1.0)}
    for args, error, needle in (  # were TypeErrors / AttributeErrors from deep inside, or silently accepted
            ((env, policies, 1, None), ValueError, "seed = None: must be an integer >= 0"),
            ((env, policies, 1.5, 0), ValueError, "episodes = 1.5: must be an integer >= 1"),
            (("paper", policies, 1, 0), TypeError, "env = 'paper': must be a UavIsacEnv"),
            ((env, {**policies, "uav_0": 5}, 1, 0), TypeError, "policies['uav_0'] = 5: must have an act"),
            ((env, {**policies, "uav_9": StraightLine()}, 1, 0), ValueError, "policies for unknown agents ['uav_9']")):
        with pytest.raises(error, match=re.escape(needle)):
            evaluate(*args)
    for bf in (5, object()):  # was AttributeError: no attribute 'name'
        with pytest.raises(ConfigError, match=r"beamformer = .*: must be a registered name \(exact"):
            parallel_env("paper", beamformer=bf)


def test_overrides_leave_the_source_mapping_untouched() -> None:
    import tomllib

    data = tomllib.loads(PAPER_TEXT)
    before = json.dumps(data, sort_keys=True)
    load_scenario(data, {"uav.power_dbm": 37.0, "radio.rician_k": 3.0, "uav.0.antennas": 4})
    assert json.dumps(data, sort_keys=True) == before


# ---------------------------------------------------------------------------------------- family 3: bad TOML files
def _paper_with(old: str, new: str) -> str:
    assert old in PAPER_TEXT
    return PAPER_TEXT.replace(old, new, 1)


FILE_CASES: list[tuple[str, Callable[[], bytes], tuple[str, ...]]] = [
    ("empty", lambda: b"", ("scenario: missing required key",)),
    ("binary", lambda: bytes(range(256)) * 4, ("not a UTF-8 text file", "byte 0x80 at offset 128")),
    ("png_header", lambda: b"\x89PNG\r\n\x1a\n\x00\x00\x00\rIHDR", ("not a UTF-8 text file", "0x89")),
    ("latin1", lambda: _paper_with('name = "paper"', 'name = "caf\u00e9"').encode("latin-1"),
     ("not a UTF-8 text file", "0xe9")),
    ("utf16", lambda: PAPER_TEXT.encode("utf-16"), ("not a UTF-8 text file", "0xff at offset 0")),
    ("nul_byte", lambda: b"name = \"a\x00b\"\n", ("invalid TOML",)),
    ("syntax", lambda: b"name = \n[scenario\n", ("invalid TOML",)),
    ("duplicate_key", lambda: (PAPER_TEXT + "\n[radio]\nrician_k = 3.0\n").encode(), ("invalid TOML",)),
    ("deep_arrays", lambda: b"a = " + b"[" * 2000 + b"]" * 2000, ("invalid TOML", "nested too deeply")),
    ("deep_inline_tables", lambda: b"a = " + b"{b=" * 2000 + b"1" + b"}" * 2000, ("nested too deeply",)),
    ("deep_table_header", lambda: ("[" + ".".join(["x"] * 3000) + "]\n").encode(),
     ("x = {x: {x: {x: {...}}}}: unknown key",)),
    ("huge_array_value", lambda: _paper_with("dt_s = 1.0", "dt_s = [" + "0," * 100_000 + "0]").encode(),
     ("scenario.dt_s = [0, 0,", "...", "finite number")),
    ("rcs_1e300", lambda: _paper_with("rcs_m2 = 4.0", "rcs_m2 = 1e300").encode(), ("target[0].rcs_m2 = 1e+300",)),
    ("power_250", lambda: _paper_with("power_dbm = 40.0", "power_dbm = 250.0").encode(),
     ("uav[0].power_dbm = 250.0", "[-30, 50] dBm")),
    ("rician_1e308", lambda: _paper_with("rician_k = 9.0", "rician_k = 1e308").encode(), ("radio.rician_k = 1e+308",)),
    ("wavelength", lambda: _paper_with("wavelength_m = 0.125", "wavelength_m = 1e200").encode(),
     ("radio.wavelength_m = 1e+200",)),
    ("horizon_1e7", lambda: _paper_with("horizon_s = 60.0", "horizon_s = 1e7").encode(),
     ("scenario.horizon_s = 10000000.0", "resource bound")),
    ("antennas_1e8", lambda: _paper_with("antennas = 8\narray_axis = [1.0", "antennas = 100000000\narray_axis = [1.0"
                                         ).encode(), ("uav[0].antennas = 100000000", "resource bound")),
    ("int_5000_digits", lambda: _paper_with("power_dbm = 40.0", "power_dbm = " + "1" * 5000).encode(),
     ("invalid TOML", "cannot be read")),  # beyond what Python converts (was a ValueError naming no file)
    ("int_400_digits", lambda: _paper_with("power_dbm = 40.0", "power_dbm = 1" + "0" * 400).encode(),
     ("uav[0].power_dbm = ~1e400", "[-30, 50] dBm")),  # beyond the float range (was an OverflowError)
    ("nan_literal", lambda: _paper_with("beta0_db = -30.0", "beta0_db = nan").encode(), ("radio.beta0_db = nan",)),
    ("string_number", lambda: _paper_with("dt_s = 1.0", 'dt_s = "1.0"').encode(), ("scenario.dt_s = '1.0'",)),
    ("unknown_section", lambda: (PAPER_TEXT + "\n[extra]\nx = 1\n").encode(), ("extra = {x: 1}: unknown key",)),
    ("table_as_array", lambda: _paper_with("[[target]]", "[target]").encode(), ("target = {", "array of tables")),
    ("negative_rcs", lambda: _paper_with("rcs_m2 = 4.0", "rcs_m2 = -4.0").encode(), ("target[0].rcs_m2 = -4.0",)),
    # a UTF-8 byte order mark is skipped (test_a_utf8_bom_toml_file_is_read); what follows it is still checked
    ("bom_utf8_then_bad", lambda: b"\xef\xbb\xbf" + _paper_with("dt_s = 1.0", "dt_s = [").encode(), ("invalid TOML",)),
    ("bom_utf16", lambda: PAPER_TEXT.encode("utf-16"), ("not a UTF-8 text file",)),
]


@pytest.mark.parametrize(("make", "needles"), [(m, n) for _, m, n in FILE_CASES], ids=[i for i, _, _ in FILE_CASES])
def test_bad_toml_file(capsys: pytest.CaptureFixture[str], tmp_path: Path, make: Callable[[], bytes],
                       needles: tuple[str, ...]) -> None:
    path = tmp_path / "hostile.toml"
    path.write_bytes(make())
    line = one_error_line(capsys, ["evaluate", "--env", str(path)], str(path), *needles)
    assert len(line) < 1200


def test_bad_agent_spec_file(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    spec = tmp_path / "spec.toml"
    spec.write_bytes(b"\xff\xfe\x00binary")
    one_error_line(capsys, ["train", "--agent", f"uav={spec}", "--out", str(tmp_path / "run"), "--episodes", "1"],
                   str(spec), "not a UTF-8 text file")


# ---------------------------------------------------------------------------------------------- family 4: CLI misuse
CLI_CASES: list[tuple[str, list[str], tuple[str, ...]]] = [
    ("no_command", [], ("required: command",)),
    ("unknown_command", ["fly"], ("invalid choice: 'fly'",)),
    ("unknown_flag", ["evaluate", "--bogus"], ("unrecognized arguments: --bogus",)),
    ("episodes_zero", ["evaluate", "--episodes", "0"], ("--episodes", "'0': must be an integer in [1, 10000]")),
    ("episodes_negative", ["evaluate", "--episodes", "-3"], ("--episodes", "must be an integer in [1, 10000]")),
    # run sizes without an upper bound ran until killed (a 30-digit --episodes, 1e12 training episodes)
    ("episodes_huge", ["evaluate", "--episodes", "9" * 30], ("--episodes", "[1, 10000]", "resource bound")),
    ("train_episodes_huge", ["train", "--episodes", "1000000000000"], ("--episodes", "[1, 100000]")),
    ("train_eval_episodes_huge", ["train", "--eval-episodes", "100000000000"], ("--eval-episodes", "[1, 10000]")),
    ("oracle_episodes_huge", ["oracle", "--episodes", "100000000000"], ("--episodes", "[1, 10000]")),
    ("reproduce_seeds_huge", ["reproduce", "--smoke", "--seeds", "100000000"], ("--seeds", "[1, 100]")),
    ("reproduce_episodes_huge", ["reproduce", "--episodes", "10000000"], ("--episodes", "[1, 100000]")),
    # 100,000 torch threads crashed the process (SIGSEGV), 20,000 failed in libgomp
    ("threads_huge", ["train", "--threads", "100000"], ("--threads", "[1, 256]", "resource bound")),
    ("episodes_word", ["evaluate", "--episodes", "ten"], ("--episodes", "'ten'")),
    ("episodes_float", ["evaluate", "--episodes", "1.5"], ("--episodes", "'1.5'")),
    ("seed_negative", ["evaluate", "--seed", "-1"], ("--seed", "must be an integer >= 0")),
    ("beamformer_magic", ["evaluate", "--beamformer", "magic"], ("--beamformer", "invalid choice: 'magic'")),
    ("set_without_value", ["evaluate", "--set"], ("--set", "expected one argument")),
    ("bs_rho_word", ["evaluate", "--bs-rho", "x"], ("--bs-rho", "'x'")),
    ("policy_unknown", ["evaluate", "--policy", "teleport"], ("--policy 'teleport'",)),
    ("policy_bad_point", ["evaluate", "--policy", "hover_at x,y"], ("--policy 'hover_at x,y'",)),
    ("policy_far_point", ["evaluate", "--policy", "hover_at 1e300,0"], ("--policy 'hover_at 1e300,0'", "100000 m")),
    ("policy_nan_point", ["evaluate", "--policy", "hover_at nan,0"], ("--policy 'hover_at nan,0'", "finite")),
    # silently ignored or misread before: an empty directory (the working directory), --run or --policy that the
    # command did not use, a group given twice
    ("train_out_empty", ["train", "--out", ""], ("--out", "'': must be a non-empty path")),
    ("evaluate_checkpoint_empty", ["evaluate", "--checkpoint", ""], ("--checkpoint", "non-empty path")),
    ("sweep_out_empty", ["sweep", "x.toml", "--out", " "], ("--out", "non-empty path")),
    ("run_without_checkpoint", ["evaluate", "--run", "1"], ("--run 1", "give --checkpoint too")),
    ("policy_with_checkpoint", ["evaluate", "--checkpoint", "runs/x", "--policy", "straight_line"],
     ("--policy 'straight_line'", "give one of the two")),
    ("agent_twice", ["train", "--agent", "uav=sac", "--agent", "uav=straight_line"],
     ("--agent uav=straight_line", "was given already (uav=sac)")),
    ("runs_zero", ["train", "--runs", "0"], ("--runs", "[1, 256]")),
    ("runs_huge", ["train", "--runs", "100000000"], ("--runs", "[1, 256]", "resource bound")),
    ("threads_zero", ["train", "--threads", "0"], ("--threads", "must be an integer in [1, 256]")),
    ("eval_every_negative", ["train", "--eval-every", "-1"], ("--eval-every", "must be an integer >= 0")),
    ("checkpoint_every_word", ["train", "--checkpoint-every", "often"], ("--checkpoint-every", "'often'")),
    ("oracle_spacing_zero", ["oracle", "--spacing", "0"], ("spacing = 0.0",)),
    ("oracle_n_fading_zero", ["oracle", "--n-fading", "0"], ("--n-fading", "'0'", "[1, 4096]")),
    ("bs_rho_out_of_range", ["evaluate", "--bs-rho", "5"], ("--bs-rho", "'5'", "[0, 1]")),
    ("bs_rho_nan", ["evaluate", "--bs-rho", "nan"], ("--bs-rho", "[0, 1]")),
    ("reproduce_backend", ["reproduce", "--backend", "mpi"], ("--backend", "invalid choice: 'mpi'")),
    ("reproduce_workers", ["reproduce", "--workers", "0"], ("--workers", "'0'", "must be an integer in [1, ")),
    ("study_workers_huge", ["study", "multi", "--out", "x", "--workers", "100000"],
     ("--workers", "'100000'", "x the CPUs of this machine")),
    ("sweep_workers_word", ["sweep", "x.toml", "--workers", "many"], ("--workers", "'many'")),
    ("view_no_path", ["view"], ("required: PATH.rrd",)),
    ("port_too_big", ["view", "x.rrd", "--port", "70000"], ("--port", "70000", "[0, 65535]")),
    ("port_negative", ["view", "x.rrd", "--port", "-1"], ("--port", "[0, 65535]")),
    ("port_word", ["view", "x.rrd", "--port", "http"], ("--port", "'http'")),
    ("web_port_too_big", ["view", "x.rrd", "--web", "--web-port", "65536"], ("--web-port", "65536")),
    ("same_ports", ["view", "x.rrd", "--web", "--port", "40001", "--web-port", "40001", "--dry-run"],
     ("--web-port 40001", "same port")),
]


@pytest.mark.parametrize(("argv", "needles"), [(a, n) for _, a, n in CLI_CASES], ids=[i for i, _, _ in CLI_CASES])
def test_cli_misuse(capsys: pytest.CaptureFixture[str], argv: list[str], needles: tuple[str, ...]) -> None:
    one_error_line(capsys, argv, *needles)


def test_busy_port_is_refused(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    rrd = tmp_path / "x.rrd"
    rrd.write_bytes(b"")
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        one_error_line(capsys, ["view", str(rrd), "--web", "--port", str(port)], f"--port {port}",
                       "not available", "--port 0")


def test_port_zero_is_a_real_free_port(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["view", "x.rrd", "--web", "--port", "0", "--web-port", "0", "--dry-run"]) == 0
    printed = capsys.readouterr().out.split()
    grpc, http = int(printed[printed.index("--port") + 1]), int(printed[printed.index("--web-viewer-port") + 1])
    assert grpc != 0 and http != 0 and grpc != http and 9876 not in (grpc, http)
    for port in (grpc, http):
        with socket.socket() as s:
            s.bind(("127.0.0.1", port))  # free right now


# ---------------------------------------------------------------------------------------------- family 5: bad paths
def _readonly_dir() -> Path | None:
    for candidate in ("/proc/sys/kernel", "/sys/kernel", "/sys"):
        p = Path(candidate)
        try:
            if p.is_dir() and os.statvfs(p).f_flag & os.ST_RDONLY:
                return p
        except OSError:
            continue
    return None


def test_paths(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    env = tmp_path / "scenario.toml"
    env.write_text(PAPER_TEXT)
    one_error_line(capsys, ["evaluate", "--env", str(tmp_path / "missing.toml")], "missing.toml", "no such file")
    one_error_line(capsys, ["evaluate", "--env", str(tmp_path)], str(tmp_path), "is a directory")
    one_error_line(capsys, ["evaluate", "--env", "a\x00b"], "a\\x00b")
    one_error_line(capsys, ["evaluate", "--env", "x" * 5000])
    one_error_line(capsys, ["evaluate", "--env", "/proc/self/mem"], "/proc/self/mem", "cannot read")
    # --rerun never overwrites an input, never writes outside .rrd, and is checked before any work
    one_error_line(capsys, ["evaluate", "--env", str(env), "--rerun", str(env)], "--rerun", "must be a path ending "
                   "in .rrd")
    assert env.read_text() == PAPER_TEXT
    as_rrd = tmp_path / "scenario.rrd"
    as_rrd.write_text(PAPER_TEXT)
    one_error_line(capsys, ["evaluate", "--env", str(as_rrd), "--rerun", str(as_rrd)], "is the --env input file")
    assert as_rrd.read_text() == PAPER_TEXT
    (tmp_path / "d.rrd").mkdir()
    one_error_line(capsys, ["evaluate", "--rerun", str(tmp_path / "d.rrd")], "is a directory")
    one_error_line(capsys, ["evaluate", "--rerun", str(tmp_path / "nope" / "x.rrd")], "does not exist")
    one_error_line(capsys, ["train", "--rerun", "curves.toml", "--out", str(tmp_path / "run")], "ending in .rrd")
    one_error_line(capsys, ["reproduce", "--rerun", "results.csv"], "ending in .rrd")
    readonly = _readonly_dir()
    if readonly is not None:
        one_error_line(capsys, ["evaluate", "--rerun", str(readonly / "x.rrd")], "not writable")
    # other inputs
    one_error_line(capsys, ["view", str(tmp_path / "missing.rrd")], "missing.rrd", "no such recording")
    one_error_line(capsys, ["view", str(tmp_path)], "no such recording")
    one_error_line(capsys, ["evaluate", "--checkpoint", str(tmp_path / "norun")], "norun")
    one_error_line(capsys, ["train", "--agent", "uav=/no/such/spec.toml", "--out", str(tmp_path / "r2")],
                   "/no/such/spec.toml")


def test_full_disk_while_recording(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    if not Path("/dev/full").exists():
        pytest.skip("no /dev/full")
    full = tmp_path / "full.rrd"
    full.symlink_to("/dev/full")
    one_error_line(capsys, ["evaluate", "--episodes", "1", "--rerun", str(full)], "Rerun recording", "space")


@pytest.mark.parametrize(
    ("exc", "needles"),
    [
        (OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), "runs/x/metrics.csv"), ("runs/x/metrics.csv", "[ENOSPC]",
                                                                                  "disk is full")),
        (OSError(errno.EROFS, os.strerror(errno.EROFS), "runs/x"), ("runs/x", "[EROFS]")),
        (PermissionError(errno.EACCES, os.strerror(errno.EACCES), "/root/x"), ("/root/x", "[EACCES]")),
        (MemoryError(), ("out of memory", "docs/limits.md")),
        (RecursionError(), ("nested too deeply",)),
        (ValueError("line one\nline two"), ("line one line two",)),
    ],
    ids=["enospc", "erofs", "eacces", "memory", "recursion", "multiline"],
)
def test_errors_raised_inside_a_command(capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch,
                                        exc: BaseException, needles: tuple[str, ...]) -> None:
    """Whatever a command body raises from the I/O or resource families is one line (read-only / full disk...)."""

    def body(args: Any) -> int:
        raise exc

    monkeypatch.setattr(cli, "_cmd_evaluate", body)
    one_error_line(capsys, ["evaluate"], *needles)


def test_a_bug_keeps_its_traceback(monkeypatch: pytest.MonkeyPatch) -> None:
    """Only input / resource errors are one line: a programming error is not hidden."""

    def body(args: Any) -> int:
        raise RuntimeError("a bug")

    monkeypatch.setattr(cli, "_cmd_evaluate", body)
    with pytest.raises(RuntimeError, match="a bug"):
        main(["evaluate"])


# --------------------------------------------------------------------------------------------- family 6: bad actions
def _paper_env() -> UavIsacEnv:
    e = parallel_env("paper", beamformer="exact")
    e.reset(seed=0)
    return e


GOOD = np.zeros(2, dtype=np.float32)
ACTION_CASES: list[tuple[str, Any, tuple[str, ...]]] = [
    ("list", [GOOD, np.ones(1)], ("actions = [", "must be a dict")),
    ("tuple", (GOOD,), ("actions = (", "must be a dict")),
    ("scalar", 0.5, ("actions = 0.5", "must be a dict")),
    ("none", None, ("actions = None", "must be a dict")),
    ("array", GOOD, ("actions = array(", "must be a dict")),
    ("string", "uav_0", ("actions = 'uav_0'", "must be a dict")),
    ("extra_agent", {"uav_0": GOOD, "uav_7": GOOD}, ("unknown agent names 'uav_7'", "uav_0, bs_0")),
    ("extra_int_key", {"uav_0": GOOD, 5: GOOD}, ("unknown agent names 5",)),
    ("many_extra", {"uav_0": GOOD, **{f"x{i}": GOOD for i in range(20)}}, ("'x0'", "...")),
    ("missing", {"bs_0": np.ones(1)}, ("actions['uav_0'] is missing",)),
    ("short", {"uav_0": [0.1]}, ("actions['uav_0'] = [0.1] (shape (1,))", "shape (2,)")),
    ("scalar_action", {"uav_0": 0.5}, ("actions['uav_0'] = 0.5 (shape ())",)),
    ("column", {"uav_0": np.zeros((2, 1))}, ("(shape (2, 1))",)),
    ("text_action", {"uav_0": "ab"}, ("actions['uav_0'] = 'ab' (dtype <U2)",)),
    ("complex", {"uav_0": [1 + 2j, 0]}, ("actions['uav_0']", "dtype complex128")),
    ("bool", {"uav_0": [True, False]}, ("actions['uav_0']", "dtype bool")),
    ("none_action", {"uav_0": None}, ("actions['uav_0'] = None", "dtype object")),
    ("dict_action", {"uav_0": {"vx": 1}}, ("actions['uav_0'] = {'vx': 1}",)),
    ("ragged", {"uav_0": [[1.0, 2.0], [3.0]]}, ("actions['uav_0'] = [[1.0, 2.0], [3.0]]", "shape (2,)")),
    ("nan", {"uav_0": [math.nan, 0.0]}, ("actions['uav_0'] = [nan, 0.0]", "finite")),
    ("inf", {"uav_0": [0.0, -math.inf]}, ("actions['uav_0'] = [0.0, -inf]", "finite")),
    ("huge_list", {"uav_0": list(range(100_000))}, ("actions['uav_0'] = [0, 1, 2", "...", "(shape (100000,))")),
]


@pytest.mark.parametrize(("actions", "needles"), [(a, n) for _, a, n in ACTION_CASES],
                         ids=[i for i, _, _ in ACTION_CASES])
def test_bad_action(actions: Any, needles: tuple[str, ...]) -> None:
    e = _paper_env()
    with pytest.raises(ActionError) as info:
        e.step(actions)
    message = str(info.value)
    assert "\n" not in message and len(message) < 400, message
    for needle in needles:
        assert needle in message, (needle, message)
    assert e.step({"uav_0": GOOD})[0]  # the env is still usable after a refused action


def test_bad_action_multi_uav() -> None:
    e = parallel_env("two_uav", beamformer="exact")
    e.reset(seed=0)
    with pytest.raises(ActionError, match=re.escape("unknown agent names 'uav_2'")):
        e.step({"uav_0": GOOD, "uav_1": GOOD, "uav_2": GOOD})
    with pytest.raises(ActionError, match=re.escape("actions['uav_1'] is missing")):
        e.step({"uav_0": GOOD})


def test_the_families_hold_at_least_100_cases() -> None:
    n = len(DECLARED) + len(SET_CASES) + len(FILE_CASES) + len(CLI_CASES) + len(ACTION_CASES) + 8
    assert n >= 100


# --------------------------------------------------------------------------------------------- strict JSON results
def _strict_loads(text: str) -> Any:
    def refuse(name: str) -> None:
        raise AssertionError(f"non-JSON constant {name}")

    return json.loads(text, parse_constant=refuse)


def test_result_printer_is_strict(capsys: pytest.CaptureFixture[str]) -> None:
    cli._print_result({"a": np.float32(1.5), "b": np.int64(3), "c": np.arange(3), "d": [1.0, {"e": True}]}, True)
    assert _strict_loads(capsys.readouterr().out) == {"a": 1.5, "b": 3, "c": [0, 1, 2], "d": [1.0, {"e": True}]}
    for bad, where in [({"crb": math.inf}, "crb"), ({"x": [1.0, math.nan]}, "x[1]"),
                       ({"r": {"uav_0": -math.inf}}, "r.uav_0"), ({"v": np.array([np.nan])}, "v[0]")]:
        for as_json in (True, False):
            with pytest.raises(ValueError, match=re.escape(f"result {where} = ") + ".*not a finite number"):
                cli._print_result(bad, as_json)
    assert capsys.readouterr().out == ""  # nothing half-printed


def test_evaluate_json_is_strict(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["evaluate", "--episodes", "1", "--json", "--set", "target.0.rcs_m2=1e6"]) == 0
    result = _strict_loads(capsys.readouterr().out)
    assert result["episodes"] == 1 and math.isfinite(result["crb_time_avg"]) and result["crb_time_avg"] > 0


# ----------------------------------------------------------------------------------------- declarations and physics
def test_docs_limits_table_is_the_declarations() -> None:
    text = (REPO / "docs" / "limits.md").read_text()
    table = text.split("<!-- fields:begin -->\n", 1)[1].split("<!-- fields:end -->", 1)[0]
    assert table == limits_table()
    for fields in FIELDS.values():
        for key in fields:
            assert f"{key}`" in table


def _bound_values() -> list[tuple[str, float]]:
    out = []
    for section, fields in FIELDS.items():
        for key, f in fields.items():
            if f.kind not in ("number", "integer") or section in ("", "reward", "beamformer") or f.hi is None:
                continue
            lo = math.nextafter(f.lo, math.inf) if f.lo_open else f.lo
            out += [(f"{section}.{key}", v) for v in ((int(lo), int(f.hi)) if f.kind == "integer" else (lo, f.hi))]
    return out


BOUND_VALUES = _bound_values()


@pytest.mark.parametrize(("key", "value"), BOUND_VALUES, ids=[f"{k}={v:g}" for k, v in BOUND_VALUES])
def test_physics_is_finite_at_every_declared_bound(key: str, value: float) -> None:
    """A field at either end of its range loads (or fails a cross-field check) and then steps with finite numbers,
    and the exact beamformer keeps every CU's SINR constraint whenever the UAV transmits."""
    try:
        env = parallel_env("paper", beamformer="exact", overrides={key: value})
    except ConfigError as exc:
        assert any(why in str(exc) for why in ("unreachable", "slots", "dB above")), str(exc)  # cross-field checks
        return
    obs, infos = env.reset(seed=3)
    gamma_db = env.scenario.radio.sinr_threshold_db
    rng = np.random.default_rng(0)
    for _ in range(min(env.n_slots, 6)):
        obs, rewards, _, _, infos = env.step({"uav_0": rng.uniform(-1, 1, 2)})
        values = [*rewards.values(), *(x for o in obs.values() for x in o.tolist())]
        info = infos["bs_0"]
        values += [*info["crb"].tolist(), info["crb_mean"], *info["uav_power_w"].tolist()]
        assert all(math.isfinite(v) for v in values), (key, value, values)
        assert info["crb_mean"] > 0
        if np.any(info["uav_power_w"] > 0):
            assert np.all(info["sinr_db"] >= gamma_db - 1e-6), (key, value, info["sinr_db"])


def test_most_bounds_load_alone() -> None:
    loaded = 0
    for key, value in BOUND_VALUES:
        try:
            load_scenario("paper", {key: value})
            loaded += 1
        except ConfigError:
            pass
    assert loaded >= 30 and len(BOUND_VALUES) >= 30


def test_extreme_but_allowed_corners_are_finite() -> None:
    """Every SNR-raising field at its top (and every SNR-lowering one at its bottom), and the reverse corner."""
    loud = {"radio.wavelength_m": 10.0, "target.0.rcs_m2": 1e6, "radio.gain_tx_dbi": 50.0, "radio.gain_rx_dbi": 50.0,
            "bs.power_dbm": 60.0, "radio.noise_sensing_dbm": -180.0, "radio.beta0_db": 0.0, "uav.power_dbm": 50.0,
            "radio.noise_cu_dbm": -50.0, "uav.antennas": 1024, "bs.antennas": 1024, "radio.rician_k": 1e4}
    quiet = {"radio.wavelength_m": 1e-4, "target.0.rcs_m2": 1e-6, "radio.gain_tx_dbi": -30.0,
             "radio.gain_rx_dbi": -30.0, "bs.power_dbm": -30.0, "radio.noise_sensing_dbm": 0.0,
             "radio.beta0_db": -150.0, "uav.power_dbm": -30.0, "radio.noise_cu_dbm": 0.0, "radio.rician_k": 0.0}
    for corner in (loud, quiet):
        env = parallel_env("paper", beamformer="exact", overrides=corner)
        env.reset(seed=1)
        for _ in range(5):
            obs, rewards, _, _, infos = env.step({"uav_0": np.array([0.3, 1.0])})
            assert all(math.isfinite(r) for r in rewards.values())
            assert all(np.all(np.isfinite(o)) for o in obs.values())
            assert 0 < infos["bs_0"]["crb_mean"] < math.inf


# ------------------------------------------------------------------------------------------------------ subprocess
def _cli_subprocess(*argv: str, timeout: float = 120.0) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "PYTHONPATH": str(REPO), "RERUN_ANALYTICS": "0", "MPLBACKEND": "Agg"}
    return subprocess.run([sys.executable, "-m", "marl_isac.cli", *argv], capture_output=True, text=True,
                          env=env, timeout=timeout, cwd=REPO)


@pytest.mark.parametrize(
    ("argv", "needle"),
    [(["evaluate", "--set", "scenario=5"], "scenario = 5"), (["train", "--set", "source=1"], "source = 1"),
     (["view", "x.rrd", "--port", "70000"], "--port"), (["evaluate", "--env", "/proc/self/mem"], "/proc/self/mem")],
    ids=["set_scenario", "train_source", "port", "unreadable"],
)
def test_real_process_stderr(argv: list[str], needle: str) -> None:
    proc = _cli_subprocess(*argv)
    assert proc.returncode == 2
    lines = proc.stderr.splitlines()
    assert len(lines) == 1 and lines[0].startswith(PREFIX) and needle in lines[0], proc.stderr
    assert "Traceback" not in proc.stderr and proc.stdout == ""


# ----------------------------------------------------------------------------------------------- view --web lifetime
def _listening(pid: int) -> list[Any]:
    import psutil

    return [c for c in psutil.Process(pid).net_connections(kind="inet") if c.status == psutil.CONN_LISTEN]


def _gone(pid: int) -> bool:
    import psutil

    try:
        return psutil.Process(pid).status() == psutil.STATUS_ZOMBIE
    except psutil.NoSuchProcess:
        return True


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="PR_SET_PDEATHSIG is Linux-only")
def test_sigkilled_view_leaves_no_server(tmp_path: Path) -> None:
    """SIGKILL ``marl-isac view --web``: its rerun server (127.0.0.1 only while it ran) must go away, ports freed."""
    psutil = pytest.importorskip("psutil")
    rr = pytest.importorskip("rerun")
    path = tmp_path / "x.rrd"
    rec = rr.RecordingStream("hostile")
    rec.save(str(path))
    rec.log("x", rr.Scalars(1.0))
    rec.flush()
    rec.disconnect()
    env = {**os.environ, "PYTHONPATH": str(REPO), "RERUN_ANALYTICS": "0"}
    parent = subprocess.Popen([sys.executable, "-m", "marl_isac.cli", "view", str(path), "--web", "--port", "0",
                               "--web-port", "0"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    server = None
    try:
        line = parent.stdout.readline() if parent.stdout else ""
        match = re.search(r"\(pid (\d+)\); open http://127\.0\.0\.1:(\d+)/\?url=.*127\.0\.0\.1%3A(\d+)", line)
        assert match, (line, parent.stderr.read() if parent.poll() is not None and parent.stderr else "")
        server, http, grpc = (int(g) for g in match.groups())
        assert psutil.Process(server).ppid() == parent.pid
        deadline = time.monotonic() + 30
        while len(_listening(server)) < 2 and time.monotonic() < deadline:
            time.sleep(0.05)
        sockets = _listening(server)
        assert {c.laddr.port for c in sockets} >= {http, grpc}
        assert all(c.laddr.ip == "127.0.0.1" for c in sockets), sockets
        parent.send_signal(signal.SIGKILL)
        parent.wait(timeout=10)

        def still_listening() -> list[Any]:
            return [c for c in psutil.net_connections(kind="inet")
                    if c.status == psutil.CONN_LISTEN and c.laddr.port in (http, grpc)]

        deadline = time.monotonic() + 15  # a multi-threaded server may take a moment to shut down on SIGTERM
        while (not _gone(server) or still_listening()) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert _gone(server), "the rerun server outlived its SIGKILLed parent"
        assert not still_listening(), still_listening()
    finally:
        if parent.poll() is None:
            parent.kill()
            parent.wait()
        if server is not None and not _gone(server):
            os.kill(server, signal.SIGKILL)  # only the PID this test saw start


# ------------------------------------------------------------- network factories ([sac] actor / critic = "mod:fn")
_FACTORY_MODULE = '''
import torch
from torch import nn
def good_actor(obs_dim, act_dim, config):
    return nn.Sequential(nn.Linear(obs_dim, 8), nn.Tanh(), nn.Linear(8, 2 * act_dim))
def raises(obs_dim, act_dim, config):
    raise RuntimeError("factory failed\\non two lines")
def returns_int(obs_dim, act_dim, config):
    return 5
def one_argument(obs_dim):
    return nn.Linear(obs_dim, 4)
class NaNActor(nn.Module):
    def __init__(self, obs_dim, act_dim, config):
        super().__init__()
        self.lin = nn.Linear(obs_dim, 2 * act_dim)
    def forward(self, obs):
        return self.lin(obs) * float("nan")
class FailingForward(nn.Module):
    def __init__(self, obs_dim, act_dim, config):
        super().__init__()
    def forward(self, obs):
        raise ValueError("no forward")
class NotAModule:
    def __init__(self, obs_dim, act_dim, config):
        pass
_hidden = good_actor
pi = 3.14
'''
FACTORY_CASES = [  # (actor value, words the one-line error holds)
    ("os:system", ("built-in",)),
    ("builtins:eval", ("built-in",)),
    ("builtins:exec", ("built-in",)),
    ("subprocess:Popen", ("not a torch.nn.Module subclass",)),
    ("os:environ", ("not a Python function or class",)),
    ("h15_nets:pi", ("not a Python function or class",)),
    ("h15_nets:_hidden", ("public attribute",)),
    ("h15_nets:good_actor.__globals__", ("public attribute",)),
    ("h15_nets:NotAModule", ("not a torch.nn.Module subclass",)),
    ("h15_nets:one_argument", ("(obs_dim, act_dim, config)",)),
    ("h15_nets:returns_int", ("returned int", "nn.Module")),
    ("h15_nets:raises", ("raised RuntimeError", "factory failed on two lines")),
    ("h15_nets:NaNActor", ("not finite",)),
    ("h15_nets:FailingForward", ("forward pass raised ValueError",)),
    ("h15_nets:nope", ("no attribute",)),
    ("no_such_module_h15:f", ("cannot import",)),
    ("h15_broken:f", ("importing 'h15_broken' raised ZeroDivisionError",)),
]


@pytest.fixture()
def factory_modules(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """``h15_nets`` (factories good and bad) and ``h15_broken`` (raises on import) importable from tmp_path."""
    (tmp_path / "h15_nets.py").write_text(_FACTORY_MODULE)
    (tmp_path / "h15_broken.py").write_text("1 / 0\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    yield tmp_path
    for name in ("h15_nets", "h15_broken"):
        sys.modules.pop(name, None)


@pytest.mark.parametrize(("value", "needles"), FACTORY_CASES, ids=[v for v, _ in FACTORY_CASES])
def test_bad_network_factory_is_one_config_error(factory_modules: Path, value: str, needles: tuple[str, ...]
                                                 ) -> None:
    """A factory that is a built-in, not callable, takes other arguments, raises, returns no Module, or gives a
    network that fails or is NaN at the start: one ConfigError line naming the field and value, nothing trained."""
    from marl_isac.agents.sac import SACConfig
    from marl_isac.agents.sac_backends import make_sac

    cfg = SACConfig(backend="autograd", actor=value, hidden=8, layers=1, batch_size=4, buffer_size=8)
    with pytest.raises(ConfigError) as exc:
        make_sac(3, 2, 2, cfg, seed=0)
    text = str(exc.value)
    assert "\n" not in text and text.startswith(f"sac.actor = {value!r}"), text
    for needle in needles:
        assert needle in text, (needle, text)


def test_good_network_factory_still_trains(factory_modules: Path) -> None:
    from marl_isac.agents.sac import SACConfig
    from marl_isac.agents.sac_backends import make_sac

    cfg = SACConfig(backend="autograd", actor="h15_nets:good_actor", hidden=8, layers=1, batch_size=4, buffer_size=8)
    agent = make_sac(3, 2, 2, cfg, seed=0)
    act = agent.act(np.zeros((2, 3)))
    assert act.shape == (2, 2) and np.all(np.isfinite(act)) and np.all(np.abs(act) <= 1.0)


def test_a_bad_factory_in_a_spec_file_is_one_cli_line(capsys: pytest.CaptureFixture[str], factory_modules: Path
                                                      ) -> None:
    spec = factory_modules / "bad.toml"
    spec.write_text('kind = "sac"\n[sac]\nbackend = "autograd"\nactor = "os:system"\n')
    one_error_line(capsys, ["train", "--agent", f"uav={spec}", "--episodes", "1", "--out",
                            str(factory_modules / "run"), "--no-progress"], "sac.actor = 'os:system'", "built-in")
    assert not (factory_modules / "run" / "checkpoint.pt").exists()


_MARKER_MODULE = '''
import pathlib, os
pathlib.Path(os.environ["H15_MARKER"]).write_text("imported")
from torch import nn
def actor(obs_dim, act_dim, config):
    return nn.Sequential(nn.Linear(obs_dim, 8), nn.Tanh(), nn.Linear(8, 2 * act_dim))
'''


def test_a_run_directory_cannot_choose_the_code_it_runs(capsys: pytest.CaptureFixture[str], tmp_path: Path,
                                                        monkeypatch: pytest.MonkeyPatch) -> None:
    """A run whose specs name a factory (here planted by editing run.json and the checkpoint's identity of a
    plain run) is refused by ``evaluate --checkpoint`` and ``train --resume`` before anything is imported, unless
    ``--trust-factories`` (or, for resume, an ``--agent`` file naming it) says the user means that code."""
    from marl_isac import checkpoint as ckpt

    spec = tmp_path / "tiny.toml"
    spec.write_text('kind = "sac"\n[sac]\nhidden = 8\nlayers = 1\nbatch_size = 8\nwarmup_steps = 20\n'
                    'buffer_size = 200\n')
    run = tmp_path / "run"
    assert main(["train", "--agent", f"uav={spec}", "--episodes", "1", "--eval-every", "0", "--out", str(run),
                 "--no-progress"]) == 0
    capsys.readouterr()
    (tmp_path / "h15_marker.py").write_text(_MARKER_MODULE)
    marker = tmp_path / "imported.txt"
    monkeypatch.setenv("H15_MARKER", str(marker))
    monkeypatch.syspath_prepend(str(tmp_path))

    def plant(identity: dict[str, Any]) -> None:
        identity["specs"]["uav"]["sac"].update(backend="autograd", actor="h15_marker:actor")

    meta = json.loads((run / "run.json").read_text())
    plant(meta["identity"])
    (run / "run.json").write_text(json.dumps(meta))
    state = ckpt.read_checkpoint(run / "checkpoint.pt", "trainer")
    plant(state["identity"])
    ckpt.write_checkpoint(run / "checkpoint.pt", "trainer", state)
    try:
        # the same run planted among a study's learner runs: study --resume would resume / record it
        study_out = tmp_path / "study_out"
        shutil.copytree(run, study_out / "runs" / "one_target_k1_sac")
        (tmp_path / "mini.toml").write_text(_MINI_STUDY)
        for argv in (["evaluate", "--checkpoint", str(run), "--episodes", "1"],
                     ["train", "--resume", "--out", str(run), "--episodes", "2", "--no-progress"],
                     ["study", "multi", "--file", str(tmp_path / "mini.toml"), "--out", str(study_out), "--resume",
                      "--backend", "serial", "--no-progress"]):
            one_error_line(capsys, argv, "h15_marker:actor", "--trust-factories")
            assert not marker.exists(), "the planted module was imported"
        assert not (study_out / "summary.json").exists()
        # trusted: the factory is imported (and then the learner's state does not fit it: one clear line)
        rc = main(["evaluate", "--checkpoint", str(run), "--episodes", "1", "--trust-factories"])
        assert marker.exists()
        err = capsys.readouterr().err
        assert rc == 2 and len(err.splitlines()) == 1 and "Traceback" not in err, err
    finally:
        sys.modules.pop("h15_marker", None)


# ------------------------------------------------------------------ sweep files: agent action vs beamformer
@pytest.mark.parametrize("kind", ["sac", "masac"])
@pytest.mark.parametrize(("action", "beamformer", "fits"), [
    ("velocity_power", "exact", False), ("velocity", "mrt_power", False),
    ("velocity_power", "mrt_power", True), ("velocity", "exact", True)])
def test_sweep_checks_every_learner_kinds_action_at_load(tmp_path: Path, kind: str, action: str, beamformer: str,
                                                         fits: bool) -> None:
    """Every learner spec kind declaring an action length is checked against the beamformer's UAV action when the
    sweep file loads (a MASAC spec used to pass and fail trial by trial)."""
    from marl_isac.experiments.sweepfile import load_sweep

    (tmp_path / "agent.toml").write_text(f'kind = "{kind}"\naction = "{action}"\n')
    path = tmp_path / "s.toml"
    path.write_text(f'name = "t"\nenv = "two_uav"\nepisodes = 1\neval_episodes = 1\n[grid]\n'
                    f'agent = ["agent.toml"]\nbeamformer = ["{beamformer}"]\n')
    if fits:
        assert load_sweep(path).grid["beamformer"] == [beamformer]
        return
    with pytest.raises(ConfigError) as exc:
        load_sweep(path)
    text = str(exc.value)
    assert "\n" not in text and str(path) in text and "agent.toml" in text and repr(beamformer) in text
    assert repr(action) in text


# -------------------------------------------------------- checkpoints of MASAC, AutogradSAC, independent SAC
_TINY_SAC = 'hidden = 8\nlayers = 1\nbatch_size = 8\nwarmup_steps = 20\nbuffer_size = 200\n'
_LEARNER_SPECS = {"masac": 'kind = "masac"\n', "autograd": 'kind = "sac"\n[sac]\nbackend = "autograd"\n',
                  "independent": 'kind = "sac"\n[sac]\nsharing = "independent"\n'}


@pytest.fixture(scope="module")
def learner_runs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """One-episode two_uav runs of each newer learner kind."""
    base = tmp_path_factory.mktemp("learners")
    runs = {}
    for name, head in _LEARNER_SPECS.items():
        spec = base / f"{name}.toml"
        spec.write_text(head + ("" if "[sac]" in head else "[sac]\n") + _TINY_SAC)
        runs[name] = base / f"run_{name}"
        assert main(["train", "--env", "two_uav", "--agent", f"uav={spec}", "--episodes", "1", "--eval-every", "0",
                     "--out", str(runs[name]), "--no-progress"]) == 0
    return runs


def _learner_tensors(tree: Any, path: str = "") -> list[tuple[str, Any]]:
    import torch

    if isinstance(tree, dict):
        return [x for k, v in tree.items() for x in _learner_tensors(v, f"{path}.{k}")]
    if isinstance(tree, list):
        return [x for i, v in enumerate(tree) for x in _learner_tensors(v, f"{path}.{i}")]
    if isinstance(tree, torch.Tensor) and ".learner." in path and tree.is_floating_point():
        return [(path.lstrip("."), tree)]
    return []


@pytest.mark.parametrize("kind", list(_LEARNER_SPECS))
@pytest.mark.parametrize("damage", ["nan", "inf", "shape"])
def test_damaged_learner_checkpoint_is_one_line(capsys: pytest.CaptureFixture[str], tmp_path: Path,
                                                learner_runs: dict[str, Path], kind: str, damage: str) -> None:
    """Non-finite weights (which used to surface as "actions['uav_0'] must be finite", blaming the user) or a
    tensor of the wrong shape: evaluate and resume refuse with one line naming the checkpoint and the entry."""
    import shutil

    import torch

    from marl_isac import checkpoint as ckpt

    run = tmp_path / "run"
    shutil.copytree(learner_runs[kind], run)
    state = ckpt.read_checkpoint(run / "checkpoint.pt", "trainer")
    tensors = _learner_tensors(state)
    assert tensors
    name, first = tensors[0]
    if damage == "shape":
        parts = name.split(".")
        node: Any = state
        for p in parts[:-1]:
            node = node[int(p)] if isinstance(node, list) else node[p]
        node[int(parts[-1]) if isinstance(node, list) else parts[-1]] = torch.zeros(3)
    else:
        first.fill_(float(damage))
    ckpt.write_checkpoint(run / "checkpoint.pt", "trainer", state)
    for argv in (["evaluate", "--checkpoint", str(run), "--episodes", "1"],
                 ["train", "--resume", "--out", str(run), "--episodes", "2", "--no-progress"]):
        line = one_error_line(capsys, argv, str(run / "checkpoint.pt"), ".learner.", name.rsplit(".", 1)[-1])
        assert ("NaN or inf" in line) == (damage != "shape"), line
        assert "actions[" not in line


def test_intact_learner_checkpoints_evaluate(capsys: pytest.CaptureFixture[str], learner_runs: dict[str, Path]
                                             ) -> None:
    for run in learner_runs.values():
        assert main(["evaluate", "--checkpoint", str(run), "--episodes", "1", "--json"]) == 0
        out = _strict_loads(capsys.readouterr().out)
        assert math.isfinite(out["crb_time_avg"]) and out["crb_time_avg"] > 0


# ------------------------------------------------------------------ study --resume reads JSON results back
_MINI_STUDY = """
name = "mini"
uav_counts = [1, 2]
seeds = 1
episodes = 1
warmup_steps = 10
eval_episodes = 1
[oracle]
spacing = 1.0
n_fading = 2
max_sweeps = 1
""" + ONE_TARGET_STRAIGHT


@pytest.fixture(scope="module")
def mini_study(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, dict[str, Any]]:
    base = tmp_path_factory.mktemp("study")
    (base / "mini.toml").write_text(_MINI_STUDY)
    out = base / "out"
    assert main(["study", "multi", "--file", str(base / "mini.toml"), "--out", str(out), "--backend", "serial",
                 "--no-progress"]) == 0
    return base / "mini.toml", out, json.loads((out / "summary.json").read_text())


def _stored(out: Path) -> list[Path]:
    return sorted((out / "trials").glob("*.json"))


@pytest.mark.parametrize("damage", ["nan", "list", "no_value", "attempts", "other_trial"])
def test_study_resume_reruns_a_damaged_stored_result(capsys: pytest.CaptureFixture[str], tmp_path: Path,
                                                     mini_study: tuple[Path, Path, dict[str, Any]], damage: str
                                                     ) -> None:
    """A stored result that is not standard JSON (NaN), not a record, lacks fields, or belongs to another trial
    is run again, never read back: the summary keeps the numbers of an undamaged run (NaN used to reach it)."""
    import shutil

    study, out0, summary0 = mini_study
    out = tmp_path / "out"
    shutil.copytree(out0, out)
    first, second = _stored(out)
    rec = json.loads(first.read_text())
    text = {"nan": lambda: json.dumps({**rec, "value": {**rec["value"], "crb": [float("nan")]}}),
            "list": lambda: "[]",
            "no_value": lambda: json.dumps({k: v for k, v in rec.items() if k != "value"}),
            "attempts": lambda: json.dumps({**rec, "attempts": "x"}),
            "other_trial": lambda: second.read_text()}[damage]()
    first.write_text(text)
    assert main(["study", "multi", "--file", str(study), "--out", str(out), "--backend", "serial", "--resume",
                 "--no-progress"]) == 0
    capsys.readouterr()
    summary = _strict_loads((out / "summary.json").read_text())

    def numbers(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:  # the rerun task's own times differ
        return [{k: v for k, v in row.items() if k not in ("wall_s", "cpu_s")} for row in rows]

    assert numbers(summary["rows"]) == numbers(summary0["rows"])
    assert json.loads(first.read_text())["key"] == rec["key"]  # rerun and stored again


@pytest.mark.parametrize("value", [5, {"crb": ["a"]}, {"crb": [-1.0], "episodes": [[1.0]], "path": [[[0, 0]]],
                                                       "violations": 0}])
def test_study_resume_refuses_a_malformed_stored_value(capsys: pytest.CaptureFixture[str], tmp_path: Path,
                                                       mini_study: tuple[Path, Path, dict[str, Any]], value: Any
                                                       ) -> None:
    """Well-formed JSON records whose value is not a study result: one line naming the file (was a traceback or
    'could not convert string to float')."""
    import shutil

    study, out0, _ = mini_study
    out = tmp_path / "out"
    shutil.copytree(out0, out)
    first, *_, last = _stored(out)
    first.write_text(json.dumps({**json.loads(first.read_text()), "value": value}))
    last.unlink()  # a trial left to run: the damaged store must be refused before it runs
    one_error_line(capsys, ["study", "multi", "--file", str(study), "--out", str(out), "--backend", "serial",
                            "--resume", "--no-progress"], str(first), "not a study result")
    assert not last.exists()


# ------------------------------------------------------------------ one place starts Ray, and the study uses it
def test_ray_is_started_in_one_place() -> None:
    """Only the sweep engine's ray_session (local instance bound to 127.0.0.1, checked by tests/test_sweep.py's
    listening-socket test) calls ray.init; every other module goes through it."""
    callers = sorted(str(p.relative_to(REPO)) for p in (REPO / "marl_isac").rglob("*.py")
                     if re.search(r"\bray\.init\(|\bray_init\(|\binit\(\s*address", p.read_text()))
    assert callers == ["marl_isac/experiments/sweep.py"], callers


def test_study_ray_backend_goes_through_ray_session(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                    mini_study: tuple[Path, Path, dict[str, Any]]) -> None:
    from contextlib import contextmanager

    from marl_isac.experiments import sweep
    from marl_isac.experiments.study import load_study, run_study

    seen: list[Any] = []

    @contextmanager
    def fake_session(address: Any = None, temp_dir: Any = None, **kw: Any) -> Any:
        seen.append(address)
        raise sweep.SweepError("ray_session reached")
        yield  # pragma: no cover

    monkeypatch.setattr(sweep, "ray_session", fake_session)
    monkeypatch.delenv("RAY_ADDRESS", raising=False)
    with pytest.raises(sweep.SweepError, match="ray_session reached"):
        run_study(tmp_path / "out", load_study(mini_study[0]), backend="ray", progress=False)
    assert seen == [None]  # a local instance (127.0.0.1), not a cluster address


# ------------------------------------------------------------------ oracle CLI: resource bounds before any work
@pytest.mark.parametrize(("argv", "needles"), [
    (["--spacing", "1e-3"], ("--spacing 0.001", "50001 x 50001", "bound", "at least")),
    (["--spacing", "0.1"], ("--spacing 0.1", "501 x 501", "bound")),
    (["--spacing", "1e-160"], ("--spacing 1e-160", "more than 1e308 entries", "at least")),  # was an OverflowError
    (["--n-fading", "100000000"], ("--n-fading", "[1, 4096]")),
    (["--n-fading", "0"], ("--n-fading", "[1, 4096]")),
    (["--n-fading", "2.5"], ("--n-fading", "[1, 4096]")),
])
@pytest.mark.parametrize("env", ["paper", "two_uav"])
def test_oracle_resource_bounds(capsys: pytest.CaptureFixture[str], env: str, argv: list[str],
                                needles: tuple[str, ...]) -> None:
    """A lattice of 1.5e11 entries used to be attempted (out of memory after allocating), and 1e8 fading samples
    ran for minutes: both are refused at once with the bound and what to use instead."""
    one_error_line(capsys, ["oracle", "--env", env, *argv], *needles)


@pytest.mark.parametrize(("kwargs", "needle"), [
    ({"spacing": 1e-3}, "spacing = 0.001 m: the lattice has 50001 x 50001 cells"),
    ({"spacing": 1e-200}, "more than 1e308 entries"),
    ({"n_fading": 10**9}, "n_fading = 1000000000: must be an integer in [1, 4096]"),
    ({"n_fading": 2.5}, "n_fading = 2.5: must be an integer in [1, 4096]"),
])
def test_oracle_api_resource_bounds(kwargs: dict[str, Any], needle: str) -> None:
    """The Python oracles check the same bounds as the CLI before allocating (1 mm asked numpy for 142 GiB, 1e9
    fading samples for 119 GiB, 1e-200 m overflowed)."""
    from marl_isac.agents.oracle import optimal_trajectory
    from marl_isac.agents.oracle_multi import best_response_oracle

    with pytest.raises(ValueError, match=re.escape(needle)):
        optimal_trajectory(load_scenario("paper"), **kwargs)
    with pytest.raises(ValueError, match=re.escape(needle.split(":")[-1].strip()[:20])):
        best_response_oracle(load_scenario("two_uav"), **kwargs)


# ------------------------------------------------------------------ the BenchMARL task config (optional extra)
def _import_benchmarl() -> None:
    import multiprocessing

    multiprocessing.get_start_method()  # pinned first: importing torchrl would otherwise switch it to "spawn"
    pytest.importorskip("benchmarl")


@pytest.mark.parametrize(("config", "needles"), [
    ({"beamformer": 5}, ("beamformer = 5", "exact")),
    ({"beamformer": "xx"}, ("beamformer = 'xx'", "exact")),
    ([1, 2], ("task config = [1, 2]", "mapping")),
    ({"bs_rho": float("nan")}, ("bs_rho = nan", "[0, 1]")),
])
def test_benchmarl_task_config(config: Any, needles: tuple[str, ...]) -> None:
    """Bad task configs: one ConfigError line (a non-string beamformer used to be an AttributeError deep in the
    vector env, a list config a TypeError)."""
    _import_benchmarl()
    from marl_isac.integrations.benchmarl import UavIsacTask

    with pytest.raises(ConfigError) as exc:
        UavIsacTask.PAPER.get_task(config)
    text = str(exc.value)
    assert "\n" not in text and all(n in text for n in needles), text


def test_benchmarl_task_yaml_runs_nothing(tmp_path: Path) -> None:
    """A task YAML with a Python tag is refused (nothing runs) and broken YAML is one line naming the file."""
    _import_benchmarl()
    from marl_isac.integrations.benchmarl import UavIsacTask

    marker = tmp_path / "ran"
    evil = tmp_path / "evil.yaml"
    evil.write_text(f"!!python/object/apply:os.system ['touch {marker}']\n")
    broken = tmp_path / "broken.yaml"
    broken.write_text("bs_rho: [\n")
    for path in (evil, broken):
        with pytest.raises(ConfigError) as exc:
            UavIsacTask.PAPER.get_from_yaml(str(path))
        assert str(path) in str(exc.value) and "\n" not in str(exc.value)
    assert not marker.exists()
    good = tmp_path / "good.yaml"
    good.write_text("bs_rho: 0.5\n")
    assert UavIsacTask.PAPER.get_from_yaml(str(good)).config["bs_rho"] == 0.5


def test_a_bad_factory_fails_when_the_spec_file_loads(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    """A spec file naming a bad factory fails when a sweep or study file naming it loads (it used to fail in each
    trial, after the others had run), and train fails before its run directory is made."""
    from marl_isac.experiments.study import load_study
    from marl_isac.experiments.sweepfile import load_sweep

    spec = tmp_path / "evil_sac.toml"
    spec.write_text('kind = "sac"\n[sac]\nbackend = "autograd"\ncritic = "builtins:exec"\n')
    sweep = tmp_path / "s.toml"
    sweep.write_text(f'name = "t"\nenv = "paper"\nepisodes = 1\n[grid]\nagent = ["{spec.name}"]\n')
    study = tmp_path / "study.toml"
    study.write_text(_MINI_STUDY + f'\n[[method]]\nname = "sac"\nkind = "learn"\nuav = "{spec}"\n')
    for load, path in ((load_sweep, sweep), (load_study, study)):
        with pytest.raises(ConfigError) as exc:
            load(path)
        text = str(exc.value)
        assert "\n" not in text and str(path) in text and "sac.critic = 'builtins:exec'" in text, text
    one_error_line(capsys, ["train", "--agent", f"uav={spec}", "--out", str(tmp_path / "run"), "--episodes", "1"],
                   str(spec), "sac.critic = 'builtins:exec'")
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize("value", [5, {"crb_time_avg": "a"}, {"crb_time_avg": 1e-4, "crb_time_avg_std": 0.0,
                                                             "return_uav": 1.0, "return_bs": 1.0,
                                                             "sinr_violations": -2},
                                   {"crb_time_avg": 10**400}])  # an int beyond float range: was an OverflowError
def test_sweep_resume_refuses_a_malformed_stored_value(capsys: pytest.CaptureFixture[str], tmp_path: Path,
                                                       value: Any) -> None:
    """A stored sweep trial whose value is not a trial's metrics: one line naming the file (was an
    AttributeError traceback); an intact store resumes to the same results.csv."""
    sweep = tmp_path / "s.toml"
    sweep.write_text('name = "t"\nenv = "paper"\nepisodes = 1\neval_episodes = 1\n[grid]\n'
                     'agent = ["straight_line"]\n"uav.power_dbm" = [30, 33]\n')
    out = tmp_path / "out"
    argv = ["sweep", str(sweep), "--backend", "serial", "--out", str(out), "--no-progress"]
    assert main(argv) == 0
    capsys.readouterr()
    csv_before = (out / "results.csv").read_text()
    assert main([*argv, "--resume"]) == 0
    capsys.readouterr()
    strip = [re.sub(r",[0-9.]+,ok,", ",W,ok,", line) for line in csv_before.splitlines()]
    assert [re.sub(r",[0-9.]+,ok,", ",W,ok,", line) for line in (out / "results.csv").read_text().splitlines()] == strip
    stored, other = sorted((out / "trials").glob("*.json"))
    stored.write_text(json.dumps({**json.loads(stored.read_text()), "value": value}))
    other.unlink()  # a trial left to run: the damaged store must be refused before it runs
    one_error_line(capsys, [*argv, "--resume"], str(stored), "not a sweep result")
    assert not other.exists()


# ======================================================================== issue 23: security and data (items 1-8)
_TINY_SWEEP = 'env = "paper"\nepisodes = 1\neval_episodes = 1\n[grid]\nagent = ["straight_line"]\n'


# --------------------------------------------------------------- 1. names that become path components
@pytest.mark.parametrize("name", ["../../escaped", "ABSOLUTE", "a/b", "..", ".hidden", "-rf", "", "x" * 65, "caf\u00e9",
                                  "a\\\\b"])
def test_a_sweep_name_cannot_put_results_outside_sweeps(capsys: pytest.CaptureFixture[str], tmp_path: Path,
                                                        monkeypatch: pytest.MonkeyPatch, name: str) -> None:
    """A sweep's name becomes ``sweeps/NAME`` (without --out): a name that is a path (``../../x``, ``/tmp/x``,
    ``a/b``) wrote results.csv, sweep.png, sweep.toml and trials/ wherever it pointed. One rule for every name that
    becomes a path component; the refusal names the field, and nothing is written anywhere."""
    work = tmp_path / "work"
    work.mkdir()
    monkeypatch.chdir(work)
    if name == "ABSOLUTE":
        name = str(tmp_path / "absolute_target")
    sweep = tmp_path / "s.toml"
    sweep.write_text(f"name = {json.dumps(name)}\n" + _TINY_SWEEP)
    one_error_line(capsys, ["sweep", str(sweep), "--backend", "serial", "--no-progress"], f"{sweep}: name = ",
                   "letters, digits")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s.toml", "work"] and not any(work.iterdir())


def test_a_sweep_named_by_its_file_stem_follows_the_same_rule(capsys: pytest.CaptureFixture[str], tmp_path: Path,
                                                              monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)
    bad, good = tmp_path / "two words.toml", tmp_path / "power-1.5.toml"
    for p in (bad, good):
        p.write_text(_TINY_SWEEP)
    one_error_line(capsys, ["sweep", str(bad), "--backend", "serial", "--no-progress"], "name = 'two words'",
                   "the file's stem")
    assert main(["sweep", str(good), "--backend", "serial", "--no-progress"]) == 0
    capsys.readouterr()
    assert (tmp_path / "sweeps" / "power-1.5" / "results.csv").is_file()


@pytest.mark.parametrize(("where", "old", "new"), [
    ("setting[0].name", 'name = "one_target"', 'name = "../../../escaped"'),
    ("setting[0].name", 'name = "one_target"', 'name = "/tmp/escaped"'),
    ("method[0].name", 'name = "straight"', 'name = "a/b"'),
    ("name", 'name = "mini"', 'name = "../mini"'),
])
def test_study_names_that_become_paths_are_checked(tmp_path: Path, where: str, old: str, new: str) -> None:
    """A setting's name is part of its run directories ``OUT/runs/SETTING-kK-METHOD`` (``../../x`` put them
    outside --out); settings, methods and the study's own name follow the sweep names' rule."""
    from marl_isac.experiments.study import load_study

    path = tmp_path / "study.toml"
    assert old in _MINI_STUDY
    path.write_text(_MINI_STUDY.replace(old, new, 1))
    with pytest.raises(ConfigError) as exc:
        load_study(path)
    text = str(exc.value)
    assert "\n" not in text and f"{where} = " in text and "letters, digits" in text, text


# --------------------------------------------------------------- 2. validation never imports a user-named module
_IMPORT_MARKER = '''
import os, pathlib
pathlib.Path(os.environ["H23_MARKER"]).write_text("imported")
s = "not a factory"
'''


def test_validating_a_sweep_imports_no_factory_module(capsys: pytest.CaptureFixture[str], tmp_path: Path,
                                                      monkeypatch: pytest.MonkeyPatch) -> None:
    """``sac.actor = "MOD:s"`` in an agent file a sweep's grid names: loading (validating) the sweep imported MOD
    (its top-level code ran) before refusing the spec. Validation checks the reference's form only; the module is
    imported when the run starts (once, before any trial), and a bad one is then one line."""
    from marl_isac.experiments.sweepfile import load_sweep

    (tmp_path / "h23_marker.py").write_text(_IMPORT_MARKER)
    marker = tmp_path / "imported.txt"
    monkeypatch.setenv("H23_MARKER", str(marker))
    monkeypatch.syspath_prepend(str(tmp_path))
    (tmp_path / "agent.toml").write_text('kind = "sac"\n[sac]\nbackend = "autograd"\nactor = "h23_marker:s"\n')
    sweep = tmp_path / "s.toml"
    sweep.write_text('name = "t"\nenv = "paper"\nepisodes = 1\neval_episodes = 1\n[grid]\nagent = ["agent.toml"]\n')
    try:
        load_sweep(sweep)
        assert not marker.exists() and "h23_marker" not in sys.modules, "validation imported the module"
        for bad in ("h23_marker", "h23_marker:", "h23 marker:s", "h23_marker:_private", ".rel:f", "a..b:f"):
            (tmp_path / "agent.toml").write_text(f'kind = "sac"\n[sac]\nbackend = "autograd"\nactor = "{bad}"\n')
            with pytest.raises(ConfigError, match="sac.actor"):
                load_sweep(sweep)
        assert not marker.exists()
        (tmp_path / "agent.toml").write_text('kind = "sac"\n[sac]\nbackend = "autograd"\nactor = "h23_marker:s"\n')
        out = tmp_path / "out"
        one_error_line(capsys, ["sweep", str(sweep), "--backend", "serial", "--out", str(out), "--no-progress"],
                       "sac.actor = 'h23_marker:s'", "not a Python function or class")
        assert not list(out.glob("trials/*.json")) and not (out / "results.csv").exists()
    finally:
        sys.modules.pop("h23_marker", None)


# --------------------------------------------------------------- 3. a planted .lock link is never written through
@pytest.mark.parametrize("link", ["symbolic", "hard"])
def test_a_planted_lock_link_is_refused_and_its_target_untouched(capsys: pytest.CaptureFixture[str], tmp_path: Path,
                                                                 link: str) -> None:
    """``RUN/.lock`` a link to another file: ``train --resume`` overwrote that file with its pid (the lock was
    opened following symlinks). The lock file is opened with O_NOFOLLOW and must be a regular file of one link."""
    victim = tmp_path / "victim.txt"
    victim.write_text("precious\n")
    run = tmp_path / "run"
    run.mkdir()
    if link == "symbolic":
        (run / ".lock").symlink_to(victim)
    else:
        os.link(victim, run / ".lock")
    for argv in (["train", "--resume", "--out", str(run), "--episodes", "1", "--no-progress"],
                 ["train", "--out", str(run), "--episodes", "1", "--no-progress"]):
        one_error_line(capsys, argv, str(run / ".lock"), f"{link} link")
        assert victim.read_text() == "precious\n"


# --------------------------------------------------------------- 4. one sweep / study per output directory
_HOLD_LOCK = ("import sys\nfrom marl_isac.locks import DirectoryLock\nlock = DirectoryLock.acquire(sys.argv[1])\n"
              "print('held', flush=True)\nsys.stdin.read()\n")


def test_a_second_sweep_or_study_on_one_directory_is_refused_at_once(capsys: pytest.CaptureFixture[str],
                                                                     tmp_path: Path) -> None:
    """``sweep --out D`` started twice: both ran every trial and both wrote results.csv. A sweep (and a study) holds
    its output directory's lock for the whole run: the second is refused at once, naming D and the holder's pid."""
    sweep = tmp_path / "s.toml"
    sweep.write_text('name = "t"\n' + _TINY_SWEEP)
    (tmp_path / "mini.toml").write_text(_MINI_STUDY)
    for out, argv in (
            (tmp_path / "sweep_out", ["sweep", str(sweep), "--backend", "serial", "--no-progress", "--out"]),
            (tmp_path / "study_out", ["study", "multi", "--file", str(tmp_path / "mini.toml"), "--backend", "serial",
                                      "--no-progress", "--out"])):
        env = {**os.environ, "PYTHONPATH": str(REPO)}
        holder = subprocess.Popen([sys.executable, "-c", _HOLD_LOCK, str(out)], stdin=subprocess.PIPE,
                                  stdout=subprocess.PIPE, text=True, env=env)
        try:
            assert holder.stdout is not None and holder.stdout.readline().strip() == "held"
            t0 = time.monotonic()
            one_error_line(capsys, [*argv, str(out)], str(out), f"pid {holder.pid}", "in use")
            assert time.monotonic() - t0 < 10
            assert sorted(p.name for p in out.iterdir()) == [".lock"], list(out.iterdir())
        finally:
            assert holder.stdin is not None
            holder.stdin.close()
            holder.wait(timeout=30)
    # released: the directory is usable again
    assert main(["sweep", str(sweep), "--backend", "serial", "--no-progress", "--out", str(tmp_path / "sweep_out")]
                ) == 0
    capsys.readouterr()


# --------------------------------------------------------------- 5. a SIGKILLed Ray driver leaves no Ray process
def _proc_start(pid: int) -> int | None:
    try:
        return int(Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[19])
    except (OSError, IndexError, ValueError):
        return None


_FAKE_DRIVER = '''
import os, subprocess, sys, time
from marl_isac.experiments import sweep
# a stand-in for Ray: a server that spawns an agent which outlives it (as Ray's agents outlive the raylet)
agent_code = "import time\\ntime.sleep(300)"
server_code = ("import subprocess, sys, time\\n"
               "p = subprocess.Popen([sys.executable, '-c', %r])\\n"
               "print(p.pid, flush=True)\\ntime.sleep(300)" % agent_code)
watchdog = sweep.start_watchdog()
server = subprocess.Popen([sys.executable, "-c", server_code], stdout=subprocess.PIPE, text=True)
watchdog.watch([server.pid])
agent = int(server.stdout.readline())
print(server.pid, agent, watchdog.pid, flush=True)
time.sleep(300)
'''


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="the watchdog reads /proc")
def test_the_ray_watchdog_kills_what_a_sigkilled_driver_started(tmp_path: Path) -> None:
    """The mechanism behind the Ray backend's clean-up, on stand-in processes: a driver registers a server with the
    watchdog; the server starts an agent; SIGKILL of the driver must take down the server and the agent (which
    Ray's DashboardAgent and RuntimeEnvAgent outlived), by pid, within a few seconds, and the watchdog exits."""
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    driver = subprocess.Popen([sys.executable, "-c", _FAKE_DRIVER], stdout=subprocess.PIPE, text=True, env=env)
    pids: list[int] = []
    try:
        assert driver.stdout is not None
        pids = [int(x) for x in driver.stdout.readline().split()]
        assert len(pids) == 3, pids
        starts = {p: _proc_start(p) for p in pids}
        time.sleep(1.5)  # the watchdog has polled the server's descendants (the agent)
        assert all(_proc_start(p) == starts[p] for p in pids), "a process died too early"
        driver.kill()
        driver.wait(timeout=10)
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline and any(not _gone(p) and _proc_start(p) == starts[p] for p in pids):
            time.sleep(0.05)
        alive = [p for p in pids if not _gone(p) and _proc_start(p) == starts[p]]
        assert not alive, f"outlived the SIGKILLed driver: {alive}"
    finally:
        if driver.poll() is None:
            driver.kill()
            driver.wait()
        for p in pids:
            if not _gone(p):
                with contextlib.suppress(ProcessLookupError):
                    os.kill(p, signal.SIGKILL)  # only the pids this test saw start


@pytest.mark.slow
@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="the watchdog reads /proc")
@pytest.mark.parametrize("when", ["trials", "start"])
def test_a_sigkilled_ray_sweep_leaves_no_ray_process(tmp_path: Path, when: str) -> None:
    """SIGKILL of ``sweep --backend ray`` while trials run (or while Ray starts, as soon as its raylet runs): every
    process its local Ray instance started (GCS, raylet, DashboardAgent, RuntimeEnvAgent, workers) is gone shortly
    after (the agents used to stay alive)."""
    psutil = pytest.importorskip("psutil")
    pytest.importorskip("ray")
    sweep = tmp_path / "s.toml"
    sweep.write_text('name = "r"\nenv = "paper"\nepisodes = 200\neval_episodes = 1\n[grid]\nagent = ["sac"]\n'
                     '"uav.power_dbm" = [30, 31, 32, 33]\n')
    env = {**os.environ, "PYTHONPATH": str(REPO), "RAY_TMPDIR": "/tmp", "MPLBACKEND": "Agg"}
    driver = subprocess.Popen([sys.executable, "-m", "marl_isac.cli", "sweep", str(sweep), "--backend", "ray",
                               "--workers", "2", "--out", str(tmp_path / "out"), "--no-progress"],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env)
    seen: dict[int, float] = {}
    try:
        me = psutil.Process(driver.pid)
        deadline = time.monotonic() + 240
        while time.monotonic() < deadline and driver.poll() is None:
            with contextlib.suppress(psutil.Error):
                for c in me.children(recursive=True):
                    with contextlib.suppress(psutil.Error):
                        seen.setdefault(c.pid, c.create_time())
                names = [" ".join(c.cmdline()) for c in me.children(recursive=True)]
                if when == "start" and any("raylet" in n for n in names):
                    break
                if any("ray::trial" in n for n in names) and any("Agent" in n for n in names):
                    break
            time.sleep(0.2)
        assert driver.poll() is None, "the sweep ended before it could be killed"
        time.sleep(1.0 if when == "trials" else 0.3)
        with contextlib.suppress(psutil.Error):
            for c in me.children(recursive=True):
                seen.setdefault(c.pid, c.create_time())
        driver.kill()
        driver.wait(timeout=10)

        def alive() -> list[str]:
            out = []
            for pid, created in seen.items():
                with contextlib.suppress(psutil.Error):
                    p = psutil.Process(pid)
                    if p.create_time() == created and p.status() != psutil.STATUS_ZOMBIE:
                        out.append(f"{pid} {' '.join(p.cmdline())[:60]}")
            return out

        deadline = time.monotonic() + 15
        while alive() and time.monotonic() < deadline:
            time.sleep(0.2)
        assert len(seen) >= 4 and not alive(), alive()
    finally:
        if driver.poll() is None:
            driver.kill()
            driver.wait()
        for pid, created in seen.items():  # only the processes this test saw the sweep start
            with contextlib.suppress(psutil.Error):
                p = psutil.Process(pid)
                if p.create_time() == created:
                    p.kill()


# --------------------------------------------------------------- 7. unbounded work
def test_a_sweep_grid_beyond_the_trial_bound_is_refused_before_validation(tmp_path: Path) -> None:
    """A grid of 4e6 trials started validating them one by one (hours); more than limits.MAX_SWEEP_TRIALS is one
    ConfigError naming the grid, the count and the bound, before any combination is built."""
    from marl_isac.experiments.sweepfile import load_sweep
    from marl_isac.limits import MAX_SWEEP_TRIALS

    powers = ", ".join(f"{30 + i / 1000:.3f}" for i in range(2000))
    seeds = ", ".join(str(s) for s in range(2000))
    path = tmp_path / "s.toml"
    path.write_text(f'name = "t"\nenv = "paper"\n[grid]\nagent = ["straight_line"]\n"uav.power_dbm" = [{powers}]\n'
                    f"seed = [{seeds}]\n")
    t0 = time.monotonic()
    with pytest.raises(ConfigError) as exc:
        load_sweep(path)
    text = str(exc.value)
    assert time.monotonic() - t0 < 15
    assert "\n" not in text and "4000000 trials" in text and f"{MAX_SWEEP_TRIALS}" in text and "grid" in text, text


def test_num_envs_beyond_what_the_machine_can_step_is_refused() -> None:
    """``VectorUavIsacEnv("paper", num_envs=2**20)`` (the old bound) took minutes to reset and step; the bound is
    limits.MAX_VECTOR_ENVS (measured in docs/limits.md), checked before anything is allocated."""
    from marl_isac.envs.vector import VectorUavIsacEnv
    from marl_isac.limits import MAX_VECTOR_ENVS

    assert MAX_VECTOR_ENVS <= 2**16
    for n in (MAX_VECTOR_ENVS + 1, 2**20):
        t0 = time.monotonic()
        with pytest.raises(ValueError, match=rf"num_envs = {n}: must be an integer in \[1, {MAX_VECTOR_ENVS}\]"):
            VectorUavIsacEnv("paper", num_envs=n)
        assert time.monotonic() - t0 < 1.0


# --------------------------------------------------------------- 8. unclear or silent messages
@pytest.mark.skipif(not hasattr(os, "mkfifo"), reason="needs mkfifo")
def test_a_directory_fifo_or_device_as_an_input_file_says_what_it_is(capsys: pytest.CaptureFixture[str],
                                                                      tmp_path: Path) -> None:
    """A directory, FIFO or /dev/zero given as --env / --file / a sweep file said "no such file"; now it says what
    it is, at once (a FIFO is never opened, /dev/zero never read)."""
    fifo = tmp_path / "pipe.toml"
    os.mkfifo(fifo)
    cases = [(tmp_path, "is a directory"), (fifo, "is not a regular file (a FIFO)")]
    if Path("/dev/zero").exists():
        cases.append((Path("/dev/zero"), "is not a regular file (a character device)"))
    for path, what in cases:
        t0 = time.monotonic()
        one_error_line(capsys, ["evaluate", "--env", str(path)], str(path), what)
        one_error_line(capsys, ["study", "multi", "--file", str(path), "--out", str(tmp_path / "o")], str(path), what)
        one_error_line(capsys, ["sweep", str(path), "--out", str(tmp_path / "o")], str(path), what)
        one_error_line(capsys, ["train", "--agent", f"uav={path}", "--out", str(tmp_path / "r")], str(path), what)
        assert time.monotonic() - t0 < 20
    from marl_isac.config import read_toml

    with pytest.raises(ConfigError, match="is not a regular file"):
        read_toml(fifo)  # never blocks waiting for a writer


def test_a_utf8_bom_toml_file_is_read(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    """A TOML file starting with a UTF-8 byte order mark (Windows editors write one) said only "Invalid statement
    (line 1, col 1)"; the mark is skipped, and the file gives the same scenario as without it."""
    bom = tmp_path / "bom.toml"
    bom.write_bytes(b"\xef\xbb\xbf" + PAPER_TEXT.encode())
    plain = tmp_path / "bom_plain.toml"
    plain.write_text(PAPER_TEXT)
    assert 'name = "paper"' in PAPER_TEXT and load_scenario(bom) == load_scenario(plain)
    assert main(["evaluate", "--env", str(bom), "--episodes", "1", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["env"] == "paper"


def test_evaluate_a_checkpoint_file_says_it_wants_the_run_directory(capsys: pytest.CaptureFixture[str],
                                                                   tmp_path: Path) -> None:
    run = tmp_path / "run"
    run.mkdir()
    (run / "checkpoint.pt").write_bytes(b"")
    one_error_line(capsys, ["evaluate", "--checkpoint", str(run / "checkpoint.pt")], str(run / "checkpoint.pt"),
                   "is a file", f"the run directory ({run})")
    one_error_line(capsys, ["train", "--resume", "--out", str(run / "checkpoint.pt")], "is a file",
                   "run directory")


@pytest.mark.parametrize(("sets", "needles"), [
    (["uav.-1.power_dbm=3"], ("uav.-1.power_dbm", "index -1", "[0, 1]", "2 [[uav]] entries")),
    (["uav.-3.power_dbm=3"], ("index -3 out of range", "[0, 1]")),
    (["uav.2.power_dbm=3"], ("index 2 out of range", "[0, 1]")),
    (['uav.power_dbm=37\nname="x"'], ("--set", "one KEY=VALUE", "newline")),
    (['name="x"\r'], ("--set", "newline")),
])
def test_set_index_and_multi_line_values(capsys: pytest.CaptureFixture[str], sets: list[str],
                                         needles: tuple[str, ...]) -> None:
    """``--set uav.-1.power_dbm=3`` said "too many levels" (the index is what is wrong: it must be 0..K-1);
    ``--set $'uav.power_dbm=37\\nname="x"'`` applied the first line and dropped the second without a word."""
    argv = ["evaluate", "--env", "two_uav", "--episodes", "1"]
    for s in sets:
        argv += ["--set", s]
    one_error_line(capsys, argv, *needles)


def test_evaluate_refuses_an_empty_policy(capsys: pytest.CaptureFixture[str]) -> None:
    """``evaluate --policy ""`` silently flew the straight line (the default)."""
    one_error_line(capsys, ["evaluate", "--policy", "", "--episodes", "1"], "--policy ''", "straight_line")
    one_error_line(capsys, ["evaluate", "--policy", "  ", "--episodes", "1"], "--policy '", "must be 'straight_line'")


def test_a_malformed_or_unreachable_ray_address_is_one_line(capsys: pytest.CaptureFixture[str], tmp_path: Path,
                                                            monkeypatch: pytest.MonkeyPatch) -> None:
    """A malformed ``--address`` gave Ray's "Invalid address format", an unreachable one a token-authentication
    message; the form HOST:PORT is checked first, then that something listens there (one line naming it), before
    Ray is imported or anything is written."""
    monkeypatch.delenv("RAY_ADDRESS", raising=False)
    sweep = tmp_path / "s.toml"
    sweep.write_text('name = "t"\n' + _TINY_SWEEP)
    out = tmp_path / "out"
    for bad in ("nonsense", "host:port", "10.0.0.5:0", "10.0.0.5:70000", ":6379", "a b:1", "h:1:2"):
        one_error_line(capsys, ["sweep", str(sweep), "--address", bad, "--out", str(out), "--no-progress"],
                       "--address", repr(bad), "HOST:PORT")
    with socket.socket() as s:  # a port nothing listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    t0 = time.monotonic()
    one_error_line(capsys, ["sweep", str(sweep), "--address", f"127.0.0.1:{port}", "--out", str(out),
                            "--no-progress"], f"127.0.0.1:{port}", "cannot reach")
    assert time.monotonic() - t0 < 15
    monkeypatch.setenv("RAY_ADDRESS", "nonsense")
    one_error_line(capsys, ["sweep", str(sweep), "--backend", "ray", "--out", str(out), "--no-progress"],
                   "RAY_ADDRESS", "HOST:PORT")
    assert not (out / "results.csv").exists() and not list(out.glob("trials/*.json"))
