"""Tests of marl_isac.config: loading, SI conversion, round trips, overrides and validation."""

from __future__ import annotations

import copy
import dataclasses
import math
import re
import tomllib
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from marl_isac.config import (
    ENVS_DIR,
    UAV,
    BaseStation,
    Scenario,
    available_scenarios,
    load_scenario,
    scenario_from_dict,
    scenario_to_dict,
    scenario_to_toml,
    with_overrides,
)
from marl_isac.errors import ConfigError

ENV_FILES = sorted(ENVS_DIR.glob("*.toml"))


def paper_dict() -> dict[str, Any]:
    """A fresh, mutable copy of envs/paper.toml as parsed TOML."""
    with (ENVS_DIR / "paper.toml").open("rb") as fh:
        return tomllib.load(fh)


# ---------------------------------------------------------------------------------------------------------------
# the paper scenario
# ---------------------------------------------------------------------------------------------------------------
def test_paper_si_values() -> None:
    s = load_scenario("paper")
    assert s.name == "paper"
    # independent computations of the Table I conversions
    assert s.bs.power_w == pytest.approx(63.0957, rel=1e-5)
    assert s.bs.power_w == pytest.approx(10**4.8 / 1000.0, rel=1e-12)
    assert s.uavs[0].power_w == pytest.approx(10.0, rel=1e-12)  # 40 dBm
    assert s.radio.noise_sensing_w == pytest.approx(1e-7, rel=1e-12)
    assert s.radio.noise_cu_w == pytest.approx(1e-7, rel=1e-12)
    assert s.radio.beta0 == pytest.approx(1e-3, rel=1e-12)
    assert s.radio.gain_tx == pytest.approx(6.3096, rel=1e-4)
    assert s.radio.gain_rx == pytest.approx(6.3096, rel=1e-4)
    assert s.radio.sinr_threshold == pytest.approx(10.0, rel=1e-12)
    assert s.radio.sinr_threshold_db == pytest.approx(10.0)
    assert s.radio.wavelength_m == 0.125
    assert s.radio.rician_k == 9.0
    assert s.bs.isac_margin == pytest.approx(10**0.3, rel=1e-12)
    # geometry of Sec. IV
    np.testing.assert_array_equal(s.bs.position_m, [0.0, 25.0, 10.0])
    assert s.uavs[0].start_m == (25.0, 0.0) and s.uavs[0].end_m == (25.0, 50.0)  # as written
    np.testing.assert_array_equal(s.uavs[0].start_xyz_m, [25.0, 0.0, 30.0])
    np.testing.assert_array_equal(s.uavs[0].end_xyz_m, [25.0, 50.0, 30.0])
    np.testing.assert_array_equal(s.targets[0].position_m, [40.0, 30.0, 1.5])
    np.testing.assert_array_equal(s.cus[0].position_m, [10.0, 20.0, 1.5])
    assert s.targets[0].rcs_m2 == 4.0
    assert s.bs.antennas == 8 and s.uavs[0].antennas == 8
    # slots
    assert s.n_slots == 60
    assert s.n_positions == 61
    assert (s.n_uavs, s.n_targets, s.n_cus) == (1, 1, 1)
    assert s.speed_norm == "axis" and s.v_max_mps == 1.0
    assert s.area_x_m == (0.0, 50.0) and s.area_y_m == (0.0, 50.0)
    assert s.beamformer.kind == "exact" and s.beamformer.n_randomizations == 100
    assert s.bs.beam == "sensing"
    assert s.reward.iota_s == 10.0 and s.reward.power_violation == "penalize" and s.reward.team_reward is False


def test_types_are_tuples_and_frozen() -> None:
    s = load_scenario("paper")
    assert isinstance(s.uavs, tuple) and isinstance(s.targets, tuple) and isinstance(s.cus, tuple)
    assert isinstance(s.area_x_m, tuple)
    assert isinstance(s.bs.antennas, int) and isinstance(s.bs.power_w, float) and isinstance(s.bs.power_dbm, float)
    assert s.bs.position_m == (0.0, 25.0, 10.0) and all(type(x) is float for x in s.bs.position_m)
    with pytest.raises(dataclasses.FrozenInstanceError):
        s.dt_s = 2.0  # type: ignore[misc]
    with pytest.raises(dataclasses.FrozenInstanceError):
        s.uavs[0].power_dbm = 1.0  # type: ignore[misc]
    assert s.uavs[0].start_xyz_m.shape == (3,) and s.uavs[0].start_xyz_m.dtype == np.float64
    hash(s)  # frozen scenarios are hashable
    assert hash(load_scenario("paper")) == hash(s)


def test_integers_in_float_fields_are_stored_as_floats() -> None:
    d = paper_dict()
    d["uav"][0]["power_dbm"] = 40
    d["bs"]["position_m"] = [0, 25, 10]
    s = scenario_from_dict(d)
    assert type(s.uavs[0].power_dbm) is float and all(type(x) is float for x in s.bs.position_m)
    assert s == load_scenario("paper")


def test_axes_are_kept_as_written_and_only_their_direction_matters() -> None:
    from marl_isac.scene import Scene

    d = paper_dict()
    d["bs"]["array_axis"] = [0.0, 3.0, 0.0]
    d["uav"][0]["array_axis"] = [1, 1, 0]
    s = scenario_from_dict(d)
    assert s.bs.array_axis == (0.0, 3.0, 0.0) and s.uavs[0].array_axis == (1.0, 1.0, 0.0)
    assert scenario_to_dict(s)["bs"]["array_axis"] == [0.0, 3.0, 0.0]
    d["bs"]["array_axis"] = [0.0, 1.0, 0.0]
    d["uav"][0]["array_axis"] = [2**-0.5, 2**-0.5, 0.0]
    unit = scenario_from_dict(d)
    a, b = Scene(s), Scene(unit)
    np.testing.assert_allclose(a.u_bt, b.u_bt, rtol=1e-15, atol=1e-15)
    pos, h_bc, w_b = np.array([[20.0, 10.0, 30.0]]), np.zeros((1, 8), complex), np.zeros(8, complex)
    ca, cb = a.csi(pos, h_bc, w_b), b.csi(pos, h_bc, w_b)
    for name in ("a_target", "a_bs", "h_uc"):
        np.testing.assert_allclose(getattr(ca, name), getattr(cb, name), rtol=1e-14, atol=1e-14)
    assert np.abs(ca.a_target - Scene(load_scenario("paper")).csi(pos, h_bc, w_b).a_target).max() > 0.1


@pytest.mark.parametrize("path", ENV_FILES, ids=lambda p: p.stem)
def test_every_env_file_loads(path: Path) -> None:
    s = load_scenario(path)
    assert isinstance(s, Scenario)
    assert s.name == path.stem
    assert s.n_uavs >= 1 and s.n_targets >= 1 and s.n_cus >= 1
    assert load_scenario(path.stem) == s  # bare names resolve to envs/


def test_env_files_expected() -> None:
    assert {"paper", "two_uav", "two_uav_two_target", "three_uav"} <= set(available_scenarios())
    assert load_scenario("two_uav").n_uavs == 2
    three = load_scenario("three_uav.toml")
    assert (three.n_uavs, three.n_targets, three.n_cus) == (3, 1, 1)
    mt = load_scenario("two_uav_two_target")
    assert (mt.n_uavs, mt.n_targets, mt.n_cus) == (2, 2, 2)


# ---------------------------------------------------------------------------------------------------------------
# round trips and overrides
# ---------------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("path", ENV_FILES, ids=lambda p: p.stem)
def test_round_trip_dict_and_toml(path: Path) -> None:
    s = load_scenario(path)
    d = scenario_to_dict(s)
    assert scenario_from_dict(d) == s
    assert hash(scenario_from_dict(d)) == hash(s)
    assert load_scenario(tomllib.loads(scenario_to_toml(s))) == s
    # dB fields come back in dB, with the file's values
    with path.open("rb") as fh:
        raw = tomllib.load(fh)
    assert d["bs"]["power_dbm"] == raw["bs"]["power_dbm"]
    assert d["radio"] == raw["radio"]


def test_round_trip_is_exact_for_arbitrary_written_values() -> None:
    s = load_scenario("paper")
    uav = dataclasses.replace(s.uavs[0], power_dbm=36.98970004336019, altitude_m=31.123456789012345)
    s2 = dataclasses.replace(s, uavs=(uav,), radio=dataclasses.replace(s.radio, noise_cu_dbm=-71.23456789012345))
    back = scenario_from_dict(scenario_to_dict(s2))
    assert back == s2
    assert back.uavs[0].power_dbm == 36.98970004336019 and back.radio.noise_cu_dbm == -71.23456789012345
    assert load_scenario(tomllib.loads(scenario_to_toml(s2))) == s2
    assert scenario_to_toml(load_scenario(tomllib.loads(scenario_to_toml(s2)))) == scenario_to_toml(s2)
    # the SI values are derived with one formula each, from the written value
    assert back.uavs[0].power_w == 10 ** ((36.98970004336019 - 30.0) / 10.0)
    assert back.radio.noise_cu_w == 10 ** ((-71.23456789012345 - 30.0) / 10.0)
    np.testing.assert_array_equal(back.uavs[0].end_xyz_m, [25.0, 50.0, 31.123456789012345])


def test_inequality() -> None:
    s = load_scenario("paper")
    assert with_overrides(s, {"uav.0.power_dbm": 39.0}) != s
    assert with_overrides(s, {"target.0.position_m": [40.0, 31.0, 1.5]}) != s
    assert s != load_scenario("two_uav")


def test_with_overrides() -> None:
    s = load_scenario("two_uav")
    s2 = with_overrides(s, {"uav.power_dbm": 37.0})
    assert all(u.power_w == pytest.approx(10**0.7 / 1000 * 1000, rel=1e-12) for u in s2.uavs)
    s3 = with_overrides(s, {"uav.0.antennas": 4, "uav[1].altitude_m": 40.0})
    assert [u.antennas for u in s3.uavs] == [4, 8]
    assert [u.start_xyz_m[2] for u in s3.uavs] == [30.0, 40.0]
    s4 = with_overrides(s, {"radio.sinr_threshold_db": 5.0, "beamformer.kind": "sdr"})
    assert s4.radio.sinr_threshold == pytest.approx(10**0.5)
    assert s4.beamformer.kind == "sdr"
    assert s.uavs[0].power_w == pytest.approx(10.0)  # the original is untouched
    assert with_overrides(s, {}) is s


def test_load_scenario_overrides() -> None:
    s = load_scenario("paper", {"uav.power_dbm": 37.0, "radio__sinr_threshold_db": 5.0})
    assert s.uavs[0].power_w == pytest.approx(10**0.7)
    assert s.radio.sinr_threshold_db == pytest.approx(5.0)
    s2 = load_scenario(paper_dict(), overrides={"scenario__speed_norm": "euclidean"})
    assert s2.speed_norm == "euclidean"


@pytest.mark.parametrize(
    ("overrides", "match"),
    [
        ({"uav.0.antennas": 1}, "uav[0].antennas = 1"),
        ({"uav.power_dbm": float("nan")}, "uav[0].power_dbm = nan: must be a finite number"),
        ({"radio.sinr_threshold_db": "high"}, "radio.sinr_threshold_db = 'high'"),
        ({"beamformer.kind": "magic"}, "beamformer.kind = 'magic'"),
        ({"radio.foo": 1.0}, "radio.foo = 1.0: unknown key"),
        ({"uav.5.antennas": 4}, "index 5 out of range"),
        ({"uav.0.start_m.1": 4}, "too many levels"),
        ({"scenario.horizon_s": 30.0}, "uav[0].end_m = [25.0, 50.0]: unreachable"),
    ],
)
def test_invalid_override_raises(overrides: dict[str, Any], match: str) -> None:
    s = load_scenario("paper")
    with pytest.raises(ConfigError, match=re.escape(match)):
        with_overrides(s, overrides)
    with pytest.raises(ConfigError, match=re.escape(match)):
        load_scenario("paper", overrides)


# ---------------------------------------------------------------------------------------------------------------
# validation: hand-picked bad inputs
# ---------------------------------------------------------------------------------------------------------------
def _set(*path: Any, value: Any) -> Callable[[dict[str, Any]], None]:
    def mutate(d: dict[str, Any]) -> None:
        node: Any = d
        for p in path[:-1]:
            node = node[p]
        node[path[-1]] = value

    return mutate


def _delete(*path: Any) -> Callable[[dict[str, Any]], None]:
    def mutate(d: dict[str, Any]) -> None:
        node: Any = d
        for p in path[:-1]:
            node = node[p]
        del node[path[-1]]

    return mutate


def _add_uav(start: list[float], end: list[float]) -> Callable[[dict[str, Any]], None]:
    def mutate(d: dict[str, Any]) -> None:
        u = copy.deepcopy(d["uav"][0])
        u["start_m"], u["end_m"] = start, end
        d["uav"].append(u)

    return mutate


def _many(*mutators: Callable[[dict[str, Any]], None]) -> Callable[[dict[str, Any]], None]:
    def mutate(d: dict[str, Any]) -> None:
        for m in mutators:
            m(d)

    return mutate


NAN, INF = float("nan"), float("inf")

BAD_INPUTS: list[tuple[str, Callable[[dict[str, Any]], None], str]] = [
    ("uav_power_nan", _set("uav", 0, "power_dbm", value=NAN), "uav[0].power_dbm = nan: must be a finite number"),
    ("dt_zero", _set("scenario", "dt_s", value=0), "scenario.dt_s = 0: must be in (0, 3600] s"),
    ("horizon_negative", _set("scenario", "horizon_s", value=-60.0), "scenario.horizon_s = -60.0: must be > 0"),
    ("v_max_inf", _set("scenario", "v_max_mps", value=INF), "scenario.v_max_mps = inf: must be a finite number"),
    ("v_max_zero", _set("scenario", "v_max_mps", value=0.0), "scenario.v_max_mps = 0.0: must be in (0, 150] m/s"),
    ("wavelength_zero", _set("radio", "wavelength_m", value=0.0), "radio.wavelength_m = 0.0: must be in [0.0001, 10]"),
    ("rcs_negative", _set("target", 0, "rcs_m2", value=-4.0), "target[0].rcs_m2 = -4.0: must be in [1e-06, 1e+06]"),
    ("bs_antennas_1", _set("bs", "antennas", value=1), "bs.antennas = 1: must be an integer in [2, 1024]"),
    ("uav_antennas_1", _set("uav", 0, "antennas", value=1), "uav[0].antennas = 1: must be an integer in [2,"),
    ("uav_antennas_0", _set("uav", 0, "antennas", value=0), "uav[0].antennas = 0: must be an integer in [2,"),
    ("uav_antennas_float", _set("uav", 0, "antennas", value=8.0), "uav[0].antennas = 8.0: must be an integer"),
    ("bs_antennas_bool", _set("bs", "antennas", value=True), "bs.antennas = True: must be an integer"),
    ("bs_power_bool", _set("bs", "power_dbm", value=True), "bs.power_dbm = True: must be a finite number"),
    ("beta0_string", _set("radio", "beta0_db", value="-30"), "radio.beta0_db = '-30': must be a finite number"),
    ("bs_axis_zero", _set("bs", "array_axis", value=[0.0, 0.0, 0.0]), "bs.array_axis = [0.0, 0.0, 0.0]"),
    ("uav_axis_len2", _set("uav", 0, "array_axis", value=[1.0, 0.0]), "uav[0].array_axis = [1.0, 0.0]: must be"),
    ("uav_start_3d", _set("uav", 0, "start_m", value=[25.0, 0.0, 30.0]), "uav[0].start_m = [25.0, 0.0, 30.0]"),
    ("cu_position_2d", _set("cu", 0, "position_m", value=[10.0, 20.0]), "cu[0].position_m = [10.0, 20.0]: must"),
    ("bs_position_str", _set("bs", "position_m", value="0,25,10"), "bs.position_m = '0,25,10': must be a list"),
    ("target_pos_str_elem", _set("target", 0, "position_m", value=["a", 1, 2]), "target[0].position_m = ['a', 1, 2]"),
    ("start_nan_elem", _set("uav", 0, "start_m", value=[NAN, 0.0]), "uav[0].start_m = [nan, 0.0]: must be a list"),
    ("cu_z_inf", _set("cu", 0, "position_m", value=[1.0, 2.0, INF]), "cu[0].position_m = [1.0, 2.0, inf]"),
    ("horizon_not_multiple", _set("scenario", "horizon_s", value=60.5), "scenario.horizon_s = 60.5: must be a posi"),
    ("dt_above_horizon", _set("scenario", "dt_s", value=120.0), "scenario.horizon_s = 60.0: must be a positive int"),
    ("rician_negative", _set("radio", "rician_k", value=-1.0), "radio.rician_k = -1.0: must be in [0, 10000]"),
    ("beam_unknown", _set("bs", "beam", value="laser"), "bs.beam = 'laser': must be one of 'sensing'"),
    ("kind_unknown", _set("beamformer", "kind", value="magic"), "beamformer.kind = 'magic': must be one of 'exact'"),
    ("speed_norm_unknown", _set("scenario", "speed_norm", value="manhattan"), "scenario.speed_norm = 'manhattan'"),
    ("power_violation_bad", _set("reward", "power_violation", value="ignore"), "reward.power_violation = 'ignore'"),
    ("beam_param_above", _set("bs", "beam_param", value=1.5), "bs.beam_param = 1.5: must be in [0, 1]"),
    ("beam_param_below", _set("bs", "beam_param", value=-0.1), "bs.beam_param = -0.1: must be in [0, 1]"),
    ("start_outside", _set("uav", 0, "start_m", value=[60.0, 0.0]), "uav[0].start_m = [60.0, 0.0]: must lie inside"),
    ("end_outside", _set("uav", 0, "end_m", value=[25.0, -1.0]), "uav[0].end_m = [25.0, -1.0]: must lie inside"),
    ("target_at_bs", _set("target", 0, "position_m", value=[0.0, 25.0, 10.0]), "target[0].position_m = [0.0, 25.0"),
    ("cu_near_bs", _set("cu", 0, "position_m", value=[0.05, 25.0, 10.0]), "cu[0].position_m = [0.05, 25.0, 10.0]"),
    ("target_at_start", _set("target", 0, "position_m", value=[25.0, 0.0, 30.0]), "from uav[0].start_m"),
    ("target_at_end", _set("target", 0, "position_m", value=[25.0, 50.0, 30.0]), "from uav[0].end_m"),
    ("cu_at_end", _set("cu", 0, "position_m", value=[25.0, 50.0, 30.0]), "cu[0].position_m = [25.0, 50.0, 30.0]"),
    ("uav_start_at_bs", _many(
        _set("uav", 0, "start_m", value=[0.0, 25.0]), _set("uav", 0, "altitude_m", value=10.0),
        _set("uav", 0, "end_m", value=[25.0, 25.0]),
    ), "uav[0].start_m = [0.0, 25.0]"),  # fmt: skip
    ("unreachable_axis", _set("scenario", "horizon_s", value=30.0), "uav[0].end_m = [25.0, 50.0]: unreachable"),
    ("unreachable_euclid", _many(
        _set("scenario", "speed_norm", value="euclidean"), _set("scenario", "v_max_mps", value=0.9),
        _set("uav", 0, "end_m", value=[50.0, 50.0]),
    ), "uav[0].end_m = [50.0, 50.0]: unreachable"),  # fmt: skip
    ("starts_too_close", _add_uav([27.0, 0.0], [35.0, 50.0]), "uav[1].start_m = [27.0, 0.0]: must be at least"),
    ("ends_too_close", _add_uav([35.0, 0.0], [28.0, 50.0]), "uav[1].end_m = [28.0, 50.0]: must be at least"),
    ("no_uav", _set("uav", value=[]), "uav = []: must have at least one"),
    ("no_target", _delete("target"), "target: missing required key"),
    ("no_cu", _set("cu", value=[]), "cu = []: must have at least one"),
    ("n_random_zero", _set("beamformer", "n_randomizations", value=0), "beamformer.n_randomizations = 0: must be"),
    ("altitude_zero", _set("uav", 0, "altitude_m", value=0.0), "uav[0].altitude_m = 0.0: must be in (0, 10000]"),
    ("min_sep_negative", _set("scenario", "min_separation_m", value=-1.0), "scenario.min_separation_m = -1.0"),
    ("area_unordered", _set("scenario", "area_x_m", value=[50.0, 0.0]), "scenario.area_x_m = [50.0, 0.0]: must be"),
    ("area_equal", _set("scenario", "area_y_m", value=[5.0, 5.0]), "scenario.area_y_m = [5.0, 5.0]: must be"),
    ("unknown_top", _set("foo", value=1), "foo = 1: unknown key; allowed keys: name, scenario"),
    ("unknown_uav", _set("uav", 0, "powr_dbm", value=40.0), "uav[0].powr_dbm = 40.0: unknown key; allowed keys"),
    ("unknown_radio", _set("radio", "noise_dbm", value=-40.0), "radio.noise_dbm = -40.0: unknown key"),
    ("missing_beta0", _delete("radio", "beta0_db"), "radio.beta0_db: missing required key"),
    ("missing_power", _delete("uav", 0, "power_dbm"), "uav[0].power_dbm: missing required key"),
    ("missing_radio", _delete("radio"), "radio: missing required key"),
    ("radio_not_table", _set("radio", value=5), "radio = 5: must be a table"),
    ("uav_table_not_list", _set("uav", value={"start_m": [1.0, 2.0]}), "uav = {start_m: [1.0, 2.0]}: must be an arr"),
    ("uav_entry_not_table", _set("uav", value=[5]), "uav[0] = 5: must be a table"),
    ("team_reward_str", _set("reward", "team_reward", value="yes"), "reward.team_reward = 'yes': must be true or"),
    ("time_left_int", _set("observation", "time_left", value=1),
     "observation.time_left = 1: must be true, false or 'auto'"),
    ("agent_index_str", _set("observation", "agent_index", value="yes"),
     "observation.agent_index = 'yes': must be true, false or 'auto'"),
    ("name_int", _set("name", value=3), "name = 3: must be a non-empty string"),
    ("isac_margin_inf", _set("bs", "isac_margin_db", value=INF), "bs.isac_margin_db = inf"),
    ("tolerance_negative", _set("reward", "terminal_tolerance_m", value=-0.5), "reward.terminal_tolerance_m = -0.5"),
    ("power_huge", _set("uav", 0, "power_dbm", value=1e308), "uav[0].power_dbm = 1e+308: must be in [-30, 50]"),
    ("beta0_tiny", _set("radio", "beta0_db", value=-1e308), "radio.beta0_db = -1e+308: must be in [-150, 0]"),
    ("too_many_slots", _many(
        _set("scenario", "dt_s", value=1e-300), _set("scenario", "horizon_s", value=1e300),
    ), "scenario.horizon_s = 1e+300: must be a positive integer multiple"),  # fmt: skip
    ("noise_none", _set("radio", "noise_cu_dbm", value=None), "radio.noise_cu_dbm = None: must be a finite number"),
]


@pytest.mark.parametrize(("mutate", "match"), [(m, s) for _, m, s in BAD_INPUTS], ids=[i for i, _, _ in BAD_INPUTS])
def test_bad_input_raises_config_error(mutate: Callable[[dict[str, Any]], None], match: str) -> None:
    d = paper_dict()
    mutate(d)
    with pytest.raises(ConfigError, match=re.escape(match)):
        scenario_from_dict(d)


def test_bad_inputs_are_many() -> None:
    assert len(BAD_INPUTS) >= 20


def test_euclidean_norm_is_stricter_than_axis() -> None:
    d = paper_dict()
    d["scenario"]["v_max_mps"] = 0.9
    d["uav"][0]["end_m"] = [50.0, 50.0]
    scenario_from_dict(d)  # per axis: max(25, 50) = 50 <= 54
    d["scenario"]["speed_norm"] = "euclidean"
    with pytest.raises(ConfigError, match="unreachable"):
        scenario_from_dict(d)  # Euclidean: 55.9 > 54


def test_target_directly_below_uav_is_fine() -> None:
    d = paper_dict()
    d["target"][0]["position_m"] = [25.0, 0.0, 1.5]
    assert scenario_from_dict(d).targets[0].position_m[2] == 1.5


# ---------------------------------------------------------------------------------------------------------------
# validation: systematic sweeps over every leaf of the paper file
# ---------------------------------------------------------------------------------------------------------------
def _leaves(node: Any, path: tuple[Any, ...] = ()) -> Iterator[tuple[tuple[Any, ...], Any]]:
    if isinstance(node, dict):
        for k, v in node.items():
            yield from _leaves(v, (*path, k))
    elif isinstance(node, list) and node and isinstance(node[0], dict):
        for i, v in enumerate(node):
            yield from _leaves(v, (*path, i))
    else:
        yield path, node


def _dotted(path: tuple[Any, ...]) -> str:
    out = ""
    for p in path:
        out += f"[{p}]" if isinstance(p, int) else (f".{p}" if out else str(p))
    return out


PAPER_LEAVES = list(_leaves(paper_dict()))
NUMERIC_LEAVES = [
    (p, i) for p, v in PAPER_LEAVES for i in ([None] if not isinstance(v, list) else range(len(v)))
    if isinstance(v, (int, float, list)) and not isinstance(v, bool)
]  # fmt: skip


@pytest.mark.parametrize("bad", [NAN, INF, -INF], ids=["nan", "inf", "-inf"])
@pytest.mark.parametrize(("path", "index"), NUMERIC_LEAVES, ids=[f"{_dotted(p)}{i or ''}" for p, i in NUMERIC_LEAVES])
def test_non_finite_anywhere(path: tuple[Any, ...], index: int | None, bad: float) -> None:
    d = paper_dict()
    node: Any = d
    for p in path[:-1]:
        node = node[p]
    if index is None:
        node[path[-1]] = bad
    else:
        node[path[-1]][index] = bad
    with pytest.raises(ConfigError, match=re.escape(f"{_dotted(path)} = ") + ".*" + re.escape(repr(bad))):
        scenario_from_dict(d)


@pytest.mark.parametrize("bad", ["x", None, {}, [1.0, [2.0]], object()], ids=["str", "none", "table", "nested", "obj"])
@pytest.mark.parametrize("path", [p for p, _ in PAPER_LEAVES], ids=[_dotted(p) for p, _ in PAPER_LEAVES])
def test_wrong_type_anywhere(path: tuple[Any, ...], bad: Any) -> None:
    d = paper_dict()
    node: Any = d
    for p in path[:-1]:
        node = node[p]
    original = node[path[-1]]
    node[path[-1]] = bad
    if isinstance(original, str) and isinstance(bad, str) and path == ("name",):
        assert scenario_from_dict(d).name == "x"  # any non-empty string is a valid name
        return
    with pytest.raises(ConfigError, match=re.escape(f"{_dotted(path)} = ")):
        scenario_from_dict(d)


REQUIRED = {"scenario", "radio", "bs", "uav", "target", "cu"}
OPTIONAL_KEYS = {
    ("name",), ("scenario", "speed_norm"), ("scenario", "min_separation_m"), ("bs", "beam"), ("bs", "beam_param"),
    ("bs", "isac_margin_db"), ("radio", "reflection_phase"),
}  # fmt: skip


@pytest.mark.parametrize("path", [p for p, _ in PAPER_LEAVES], ids=[_dotted(p) for p, _ in PAPER_LEAVES])
def test_missing_key_anywhere(path: tuple[Any, ...]) -> None:
    d = paper_dict()
    node: Any = d
    for p in path[:-1]:
        node = node[p]
    del node[path[-1]]
    if path in OPTIONAL_KEYS or path[0] not in REQUIRED:
        scenario_from_dict(d)  # optional: falls back to the default
        return
    with pytest.raises(ConfigError, match=re.escape(f"{_dotted(path)}: missing required key")):
        scenario_from_dict(d)


def test_optional_sections_default_to_paper_values() -> None:
    d = paper_dict()
    for section in ("reward", "observation", "beamformer"):
        del d[section]
    assert scenario_from_dict(d) == load_scenario("paper")


# ---------------------------------------------------------------------------------------------------------------
# files and sources
# ---------------------------------------------------------------------------------------------------------------
def test_bad_file_message_names_file_and_field(tmp_path: Path) -> None:
    text = (ENVS_DIR / "paper.toml").read_text().replace("power_dbm = 40.0", "power_dbm = nan")
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(ConfigError, match=re.escape("uav[0].power_dbm = nan: must be a finite number")) as info:
        load_scenario(path)
    assert str(path) in str(info.value)


def test_invalid_toml_syntax(tmp_path: Path) -> None:
    path = tmp_path / "broken.toml"
    path.write_text("name = \n[scenario\n")
    with pytest.raises(ConfigError, match="invalid TOML"):
        load_scenario(path)


def test_unknown_scenario_name() -> None:
    with pytest.raises(ConfigError, match="available: .*paper"):
        load_scenario("no_such_scenario")


def test_bad_source_type() -> None:
    with pytest.raises(ConfigError, match="must be a path"):
        load_scenario(42)  # type: ignore[arg-type]


def test_direct_construction_validates_arrays() -> None:
    with pytest.raises(ConfigError, match=re.escape("uav.start_m = [0.0, 0.0, 30.0]: must be a list of 2")):
        UAV(30.0, [0.0, 0.0, 30.0], [1.0, 1.0], 8, [1.0, 0.0, 0.0], 10.0)
    with pytest.raises(ConfigError, match=re.escape("uav.power_dbm = 90.0: must be in [-30, 50] dBm")):
        UAV(30.0, [0.0, 0.0], [1.0, 1.0], 8, [1.0, 0.0, 0.0], 90.0)
    with pytest.raises(ConfigError, match="bs.array_axis"):
        BaseStation([0.0, 0.0, 10.0], 8, [0.0, 0.0, 0.0], 10.0)
    bs = BaseStation([0.0, 0.0, 10.0], 8, [0.0, 2.0, 0.0], 10.0)
    assert bs.array_axis == (0.0, 2.0, 0.0) and bs.position_m == (0.0, 0.0, 10.0)
    assert math.isclose(bs.isac_margin, 10**0.3) and bs.power_w == 10 ** ((10.0 - 30.0) / 10.0)


@pytest.mark.parametrize(
    "bad", [0, -1, 1e308, -1e308, 1e-308, 2**70], ids=["zero", "neg", "huge", "-huge", "tiny", "bigint"]
)
@pytest.mark.parametrize(("path", "index"), NUMERIC_LEAVES, ids=[f"{_dotted(p)}{i or ''}" for p, i in NUMERIC_LEAVES])
def test_extreme_numbers_never_crash(path: tuple[Any, ...], index: int | None, bad: float) -> None:
    """Extreme values either load or raise ConfigError naming the field, never another exception."""
    d = paper_dict()
    node: Any = d
    for p in path[:-1]:
        node = node[p]
    if index is None:
        node[path[-1]] = bad
    else:
        node[path[-1]][index] = bad
    with np.errstate(over="raise", invalid="raise", divide="raise", under="ignore"):
        try:
            scenario_from_dict(d)
        except ConfigError as exc:
            assert " = " in str(exc) or "missing" in str(exc)


# ---------------------------------------------------------------------------------------------------------------
# agent files: the same declarations and reader
# ---------------------------------------------------------------------------------------------------------------
def test_docs_agent_table_is_the_declarations() -> None:
    from marl_isac.agents.spec import AGENT_FIELDS
    from marl_isac.config import limits_table

    text = (Path(__file__).resolve().parents[1] / "docs" / "limits.md").read_text()
    table = text.split("<!-- agents:begin -->\n", 1)[1].split("<!-- agents:end -->", 1)[0]
    assert table == limits_table(AGENT_FIELDS)
    assert "`sac.gamma` | a finite number in (0, 1) |" in table


@pytest.mark.parametrize(
    ("data", "match"),
    [
        ({"kind": "ppo"}, "specs.uav.kind = 'ppo': must be one of 'sac', 'masac', 'straight_line'"),
        ({"kind": "sac", "action": "teleport"}, "specs.uav.action = 'teleport': must be one of 'velocity'"),
        ({"kind": "sac", "sac": {"gamma": 1.0}}, "specs.uav.sac.gamma = 1.0: must be in (0, 1)"),
        ({"kind": "sac", "sac": {"tau": 0.0}}, "specs.uav.sac.tau = 0.0: must be in (0, 1]"),
        ({"kind": "sac", "sac": {"hidden": 0}}, "specs.uav.sac.hidden = 0: must be an integer in [1, 4096]"),
        # unbounded sizes and rates allocated terabytes or trained on NaN (buffer 1e12, alpha 1e300, log-std 1e308)
        ({"kind": "sac", "sac": {"buffer_size": 10**12}}, "specs.uav.sac.buffer_size = 1000000000000: must be an "
                                                          "integer in [1, 1e+07] (resource bound"),
        ({"kind": "sac", "sac": {"init_alpha": 1e300}}, "specs.uav.sac.init_alpha = 1e+300: must be in (0, 1000]"),
        ({"kind": "sac", "sac": {"log_std_min": -1e308}}, "specs.uav.sac.log_std_min = -1e+308: must be in [-50, 10]"),
        ({"kind": "sac", "sac": {"lr_critic": 1e300}}, "specs.uav.sac.lr_critic = 1e+300: must be in (0, 1]"),
        ({"kind": "sac", "sac": 3}, "specs.uav.sac = 3: must be a table"),
        ({"kind": "sac", "policy": "x"}, "specs.uav.policy = 'x': unknown key; allowed keys: kind, action, sac"),
        ({"kind": "hover_at"}, "specs.uav.point: missing required key (expected a list of 2 finite numbers"),
        ({"kind": "hover_at", "point": [1.0, float("nan")]}, "specs.uav.point = [1.0, nan]: must be a list of 2"),
        ({"kind": "straight_line", "power_fraction": 1.5}, "specs.uav.power_fraction = 1.5: must be in [0, 1]"),
        ({"kind": "bs_fixed", "rho": "high"}, "specs.uav.rho = 'high': must be a finite number in [0, 1]"),
        ({"kind": "bs_fixed", "power_fraction": 1}, "specs.uav.power_fraction = 1: unknown key; allowed keys: kind"),
    ],
)
def test_agent_spec_errors_name_field_value_and_range(data: dict[str, Any], match: str) -> None:
    from marl_isac.agents.spec import spec_from_mapping

    with pytest.raises(ConfigError, match=re.escape(match)) as info:
        spec_from_mapping(data, "specs.uav")
    assert "\n" not in str(info.value)


def test_agent_specs_read_back_what_they_hold() -> None:
    from marl_isac.agents.sac import AgentConfig, SACConfig
    from marl_isac.agents.spec import ScriptedSpec, spec_from_mapping

    sac = spec_from_mapping({"kind": "sac", "action": "velocity_power", "sac": {"gamma": 0.9, "hidden": 16}})
    assert isinstance(sac, AgentConfig) and sac.action_dim == 3
    assert sac.sac == SACConfig(gamma=0.9, hidden=16) and type(sac.sac.lr_actor) is float
    assert spec_from_mapping({"kind": "sac", "action": sac.action, "sac": sac.sac.to_dict()}) == sac
    hover = spec_from_mapping({"kind": "hover_at", "point": [35, 25]})
    assert hover == ScriptedSpec("hover_at", {"point": (35.0, 25.0)})  # only the keys given, checked
    np.testing.assert_array_equal(hover.build().point, [35.0, 25.0])
    assert SACConfig(tau=1.0).tau == 1.0 and SACConfig(target_entropy=None).target_entropy is None
