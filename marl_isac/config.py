"""Typed scenario configuration: TOML loading, validation, overrides, round trips.

A scenario file (``envs/*.toml``) holds dB / dBm values; the loaded :class:`Scenario` holds SI units only
(watts, metres, seconds, linear gains). Every field is validated on load, and a bad file fails with one
:class:`~marl_isac.errors.ConfigError` whose message names the field by its dotted path (``uav[0].start_m``), the
offending value and what is allowed.

Typical use::

    s = load_scenario("paper")                                  # envs/paper.toml
    s = load_scenario("paper", **{"uav.power_dbm": 37.0})       # dotted keys in TOML terms
    s = load_scenario("paper", radio__sinr_threshold_db=5.0)    # "__" works as a separator too
    s2 = with_overrides(s, {"uav.0.antennas": 4, "beamformer.kind": "sdr"})
"""

from __future__ import annotations

import copy
import dataclasses
import json
import math
import numbers
import re
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from marl_isac.errors import ConfigError
from marl_isac.presets import available_presets, preset_dir, resolve_preset

__all__ = [
    "BEAMS",
    "BEAMFORMER_KINDS",
    "CU",
    "ENVS_DIR",
    "POWER_VIOLATIONS",
    "SPEED_NORMS",
    "UAV",
    "BaseStation",
    "BeamformerConfig",
    "ObservationConfig",
    "Radio",
    "RewardConfig",
    "Scenario",
    "Target",
    "available_scenarios",
    "db_to_linear",
    "dbm_to_watt",
    "linear_to_db",
    "load_scenario",
    "key_value_pairs",
    "read_toml",
    "scenario_from_dict",
    "scenario_to_dict",
    "scenario_to_toml",
    "watt_to_dbm",
    "with_overrides",
]

#: Directory holding the ready scenarios inside the package (the repository's ``envs/`` links to it).
ENVS_DIR: Path = preset_dir("envs")

#: Allowed values of the string-valued options.
BEAMS: tuple[str, ...] = ("sensing", "mrt_cu", "isac", "param")
BEAMFORMER_KINDS: tuple[str, ...] = ("exact", "sdr", "mrt", "mrt_power", "off")
SPEED_NORMS: tuple[str, ...] = ("axis", "euclidean")
POWER_VIOLATIONS: tuple[str, ...] = ("penalize", "clip")

#: Minimum distance (m) between a target / CU / UAV waypoint and the BS or a UAV waypoint.
_COINCIDENCE_M = 0.1
#: Relative tolerance of float comparisons in ``==`` (absorbs dB <-> linear round-off).
_EQ_RTOL = 1e-12
#: Allowed range of every dB / dBm / dBi field (keeps the linear values finite and non-zero).
_DB_MIN, _DB_MAX = -300.0, 300.0
#: Largest number of slots per episode.
_MAX_SLOTS = 10_000_000
#: Largest magnitude of a coordinate (m).
_MAX_COORD = 1e6


# ----------------------------------------------------------------------------------------------------------------
# unit helpers
# ----------------------------------------------------------------------------------------------------------------
def db_to_linear(db: float) -> float:
    """Convert a power ratio in dB (or dBi) to linear scale."""
    return float(10.0 ** (db / 10.0))


def linear_to_db(x: float) -> float:
    """Convert a positive linear power ratio to dB."""
    return float(10.0 * math.log10(x))


def dbm_to_watt(dbm: float) -> float:
    """Convert a power in dBm to watts."""
    return float(10.0 ** ((dbm - 30.0) / 10.0))


def watt_to_dbm(w: float) -> float:
    """Convert a positive power in watts to dBm."""
    return float(10.0 * math.log10(w) + 30.0)


def _nice_db(x: float, to_db: Any, from_db: Any) -> float:
    """The shortest decimal dB value that maps back to exactly ``x`` (full precision if none does)."""
    full = to_db(x)
    for digits in range(0, 16):
        candidate = round(full, digits)
        if from_db(candidate) == x:
            return float(candidate)
    return float(full)


# ----------------------------------------------------------------------------------------------------------------
# dataclasses
# ----------------------------------------------------------------------------------------------------------------
def _unit(v: np.ndarray) -> np.ndarray | None:
    """``v`` scaled to unit length without overflow, or None if its largest entry is below 1e-12."""
    scale = float(np.max(np.abs(v)))
    if not scale > 1e-12:
        return None
    u = v / scale
    return u / float(np.linalg.norm(u))


def _as_array(value: Any, n: int, name: str, *, unit: bool = False) -> np.ndarray:
    """A read-only float64 copy of ``value`` with shape (n,); normalised to unit length if ``unit``."""
    try:
        arr = np.array(value, dtype=float).reshape(-1)
    except (TypeError, ValueError):
        raise ConfigError(f"{name} = {_fmt(value)}: must be a list of {n} finite numbers") from None
    if arr.shape != (n,) or not np.all(np.isfinite(arr)):
        raise ConfigError(f"{name} = {_fmt(value)}: must be a list of {n} finite numbers")
    if unit:
        unit_arr = _unit(arr)
        if unit_arr is None:
            raise ConfigError(f"{name} = {_fmt(value)}: must have non-zero length")
        arr = unit_arr
    arr.setflags(write=False)
    return arr


def _values_equal(a: Any, b: Any) -> bool:
    """Structural equality with a relative float tolerance of ``_EQ_RTOL``."""
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        a_arr, b_arr = np.asarray(a), np.asarray(b)
        return a_arr.shape == b_arr.shape and bool(np.allclose(a_arr, b_arr, rtol=_EQ_RTOL, atol=0.0))
    if isinstance(a, tuple) and isinstance(b, tuple):
        return len(a) == len(b) and all(_values_equal(x, y) for x, y in zip(a, b, strict=True))
    if isinstance(a, float) or isinstance(b, float):
        if isinstance(a, bool) or isinstance(b, bool):
            return a is b
        if not isinstance(a, numbers.Real) or not isinstance(b, numbers.Real):
            return False
        return math.isclose(float(a), float(b), rel_tol=_EQ_RTOL, abs_tol=0.0)
    return bool(a == b)


class _Record:
    """Mixin for the frozen config dataclasses: tolerant ``==`` (arrays, dB round-off) and a consistent hash."""

    def __eq__(self, other: object) -> bool:
        if type(other) is not type(self):
            return NotImplemented
        return all(
            _values_equal(getattr(self, f.name), getattr(other, f.name)) for f in dataclasses.fields(self)  # type: ignore[arg-type]
        )

    def __hash__(self) -> int:
        # Only exactly-compared fields (str, int, bool, nested records) enter the hash.
        parts: list[Any] = [type(self).__name__]
        for f in dataclasses.fields(self):  # type: ignore[arg-type]
            v = getattr(self, f.name)
            if isinstance(v, (str, bool, int, _Record)) and not isinstance(v, float):
                parts.append(v)
            elif isinstance(v, tuple):
                parts.append(len(v))
        return hash(tuple(parts))


@dataclass(frozen=True, eq=False)
class Radio(_Record):
    """Radio parameters in linear / SI units (Table I)."""

    wavelength_m: float
    beta0: float
    rician_k: float
    noise_sensing_w: float
    noise_cu_w: float
    gain_tx: float
    gain_rx: float
    sinr_threshold: float
    sinr_threshold_db: float | None = None

    def __post_init__(self) -> None:
        """Fill ``sinr_threshold_db`` from ``sinr_threshold``, or check that both agree."""
        if not (isinstance(self.sinr_threshold, numbers.Real) and self.sinr_threshold > 0):
            raise ConfigError(f"radio.sinr_threshold = {_fmt(self.sinr_threshold)}: must be a positive number")
        derived = linear_to_db(float(self.sinr_threshold))
        if self.sinr_threshold_db is None:
            object.__setattr__(self, "sinr_threshold_db", derived)
        elif not math.isclose(float(self.sinr_threshold_db), derived, rel_tol=1e-9, abs_tol=1e-9):
            raise ConfigError(
                f"radio.sinr_threshold_db = {_fmt(self.sinr_threshold_db)}: inconsistent with "
                f"radio.sinr_threshold = {_fmt(self.sinr_threshold)} (= {derived!r} dB)"
            )


@dataclass(frozen=True, eq=False)
class BaseStation(_Record):
    """The ISAC base station: position (m), ULA of ``antennas`` elements along ``array_axis``, power (W), beam."""

    position_m: np.ndarray
    antennas: int
    array_axis: np.ndarray
    power_w: float
    beam: str = "sensing"
    beam_param: float = 1.0
    isac_margin: float = db_to_linear(3.0)

    def __post_init__(self) -> None:
        """Store positions / axes as read-only float arrays (axis normalised to unit length)."""
        object.__setattr__(self, "position_m", _as_array(self.position_m, 3, "bs.position_m"))
        object.__setattr__(self, "array_axis", _as_array(self.array_axis, 3, "bs.array_axis", unit=True))


@dataclass(frozen=True, eq=False)
class UAV(_Record):
    """One UAV: 3-D start / end points (z = altitude), ULA along ``array_axis``, maximum power ``power_w``."""

    start_m: np.ndarray
    end_m: np.ndarray
    altitude_m: float
    antennas: int
    array_axis: np.ndarray
    power_w: float

    def __post_init__(self) -> None:
        """Store positions / axes as read-only float arrays (axis normalised to unit length)."""
        object.__setattr__(self, "start_m", _as_array(self.start_m, 3, "uav.start_m"))
        object.__setattr__(self, "end_m", _as_array(self.end_m, 3, "uav.end_m"))
        object.__setattr__(self, "array_axis", _as_array(self.array_axis, 3, "uav.array_axis", unit=True))


@dataclass(frozen=True, eq=False)
class Target(_Record):
    """A point sensing target with radar cross section ``rcs_m2``."""

    position_m: np.ndarray
    rcs_m2: float

    def __post_init__(self) -> None:
        """Store the position as a read-only float array."""
        object.__setattr__(self, "position_m", _as_array(self.position_m, 3, "target.position_m"))


@dataclass(frozen=True, eq=False)
class CU(_Record):
    """A single-antenna communication user."""

    position_m: np.ndarray

    def __post_init__(self) -> None:
        """Store the position as a read-only float array."""
        object.__setattr__(self, "position_m", _as_array(self.position_m, 3, "cu.position_m"))


@dataclass(frozen=True, eq=False)
class RewardConfig(_Record):
    """Reward (16) weights and penalties."""

    iota_d: float = 1.0
    iota_s: float = 10.0
    iota_crb: float = 1.0
    time_penalty: float = -0.1
    terminal_reward: float = 10.0
    terminal_tolerance_m: float = 0.5
    sinr_violation_penalty: float = 1.0
    power_violation: str = "penalize"
    team_reward: bool = False


@dataclass(frozen=True, eq=False)
class ObservationConfig(_Record):
    """Optional extra UAV observation components (the paper's observation has none of them)."""

    time_left: bool = False
    other_uavs: bool = False
    own_power: bool = False


@dataclass(frozen=True, eq=False)
class BeamformerConfig(_Record):
    """Which beamformer service the environment calls each slot."""

    kind: str = "exact"
    n_randomizations: int = 100


@dataclass(frozen=True, eq=False)
class Scenario(_Record):
    """A complete, validated scenario in SI units. Build it with :func:`load_scenario`."""

    name: str
    dt_s: float
    horizon_s: float
    v_max_mps: float
    speed_norm: str
    area_x_m: tuple[float, float]
    area_y_m: tuple[float, float]
    min_separation_m: float
    radio: Radio
    bs: BaseStation
    uavs: tuple[UAV, ...]
    targets: tuple[Target, ...]
    cus: tuple[CU, ...]
    reward: RewardConfig = dataclasses.field(default_factory=RewardConfig)
    observation: ObservationConfig = dataclasses.field(default_factory=ObservationConfig)
    beamformer: BeamformerConfig = dataclasses.field(default_factory=BeamformerConfig)

    @property
    def n_slots(self) -> int:
        """Number of moves (slots) in an episode: ``round(horizon_s / dt_s)``."""
        return int(round(self.horizon_s / self.dt_s))

    @property
    def n_positions(self) -> int:
        """Number of UAV positions per episode, start and end included: ``n_slots + 1``."""
        return self.n_slots + 1

    @property
    def n_uavs(self) -> int:
        """Number of UAVs."""
        return len(self.uavs)

    @property
    def n_targets(self) -> int:
        """Number of sensing targets."""
        return len(self.targets)

    @property
    def n_cus(self) -> int:
        """Number of communication users."""
        return len(self.cus)


# ----------------------------------------------------------------------------------------------------------------
# validation
# ----------------------------------------------------------------------------------------------------------------
class _Missing:
    def __repr__(self) -> str:
        return "<required>"


_REQUIRED: Any = _Missing()


def _fmt(value: Any) -> str:
    """Short human-readable rendering of a config value for error messages."""
    if isinstance(value, np.ndarray):
        value = value.tolist()
    if isinstance(value, (bool, np.bool_)):
        text = repr(bool(value))
    elif isinstance(value, numbers.Integral):
        text = repr(int(value))
    elif isinstance(value, numbers.Real):
        text = repr(float(value))
    elif isinstance(value, (list, tuple)):
        text = "[" + ", ".join(_fmt(v) for v in value) + "]"
    elif isinstance(value, Mapping):
        text = "{" + ", ".join(f"{k}: {_fmt(v)}" for k, v in value.items()) + "}"
    else:
        text = repr(value)
    return text if len(text) <= 120 else text[:117] + "..."


def _is_number(value: Any) -> bool:
    return isinstance(value, numbers.Real) and not isinstance(value, (bool, np.bool_))


def _is_integer(value: Any) -> bool:
    return isinstance(value, numbers.Integral) and not isinstance(value, (bool, np.bool_))


def _fail(path: str, value: Any, requirement: str) -> ConfigError:
    return ConfigError(f"{path} = {_fmt(value)}: {requirement}")


def _interval(gt: float | None, ge: float | None, le: float | None) -> str:
    low = f"> {gt:g}" if gt is not None else (f">= {ge:g}" if ge is not None else "")
    if le is not None and ge is not None:
        return f"in [{ge:g}, {le:g}]"
    if le is not None and gt is not None:
        return f"in ({gt:g}, {le:g}]"
    if le is not None:
        return f"<= {le:g}"
    return low


class _Table:
    """A TOML table being read: checks unknown keys up front, then typed getters with dotted paths."""

    def __init__(self, data: Any, path: str, allowed: Sequence[str]) -> None:
        if not isinstance(data, Mapping):
            raise _fail(path, data, "must be a table")
        self.data = data
        self.path = path
        self.allowed = tuple(allowed)
        for key in data:
            if key not in self.allowed:
                raise _fail(self.key_path(key), data[key], f"unknown key; allowed keys: {', '.join(self.allowed)}")

    def key_path(self, key: Any) -> str:
        """The dotted path of ``key`` inside this table."""
        return f"{self.path}.{key}" if self.path else str(key)

    def raw(self, key: str, default: Any, what: str) -> Any:
        """The raw value of ``key``, or ``default``; missing and required raises."""
        if key in self.data:
            return self.data[key]
        if default is _REQUIRED:
            raise ConfigError(f"{self.key_path(key)}: missing required key (expected {what})")
        return default

    def number(
        self,
        key: str,
        default: Any = _REQUIRED,
        *,
        gt: float | None = None,
        ge: float | None = None,
        le: float | None = None,
    ) -> float:
        """A finite real number (int accepted, bool rejected), optionally bounded."""
        bound = _interval(gt, ge, le)
        what = "a finite number" + (f" {bound}" if bound else "")
        value = self.raw(key, default, what)
        path = self.key_path(key)
        if not _is_number(value):
            raise _fail(path, value, f"must be {what}")
        x = float(value)
        if not math.isfinite(x):
            raise _fail(path, value, "must be a finite number")
        if (gt is not None and not x > gt) or (ge is not None and not x >= ge) or (le is not None and not x <= le):
            raise _fail(path, value, f"must be {bound}")
        return x

    def db(self, key: str, default: Any = _REQUIRED) -> float:
        """A finite dB / dBm / dBi value in [_DB_MIN, _DB_MAX]."""
        return self.number(key, default, ge=_DB_MIN, le=_DB_MAX)

    def integer(self, key: str, default: Any = _REQUIRED, *, ge: int | None = None) -> int:
        """An integer (bool and float rejected), optionally bounded below."""
        what = "an integer" + (f" >= {ge}" if ge is not None else "")
        value = self.raw(key, default, what)
        path = self.key_path(key)
        if not _is_integer(value):
            raise _fail(path, value, f"must be {what}")
        if ge is not None and int(value) < ge:
            raise _fail(path, value, f"must be {what}")
        return int(value)

    def boolean(self, key: str, default: Any = _REQUIRED) -> bool:
        """A boolean (``true`` / ``false``)."""
        value = self.raw(key, default, "true or false")
        if not isinstance(value, (bool, np.bool_)):
            raise _fail(self.key_path(key), value, "must be true or false")
        return bool(value)

    def string(self, key: str, default: Any = _REQUIRED, *, choices: Sequence[str] | None = None) -> str:
        """A string, optionally one of ``choices``."""
        what = "one of " + ", ".join(repr(c) for c in choices) if choices else "a non-empty string"
        value = self.raw(key, default, what)
        path = self.key_path(key)
        if not isinstance(value, str) or (choices is not None and value not in choices) or not value:
            raise _fail(path, value, f"must be {what}")
        return value

    def vector(self, key: str, n: int, default: Any = _REQUIRED, *, limit: float | None = None) -> np.ndarray:
        """A list of exactly ``n`` finite numbers (each of magnitude at most ``limit`` if given)."""
        what = f"a list of {n} finite numbers" + (f" with |x| <= {limit:g}" if limit is not None else "")
        value = self.raw(key, default, what)
        path = self.key_path(key)
        if isinstance(value, np.ndarray):
            items: list[Any] = value.tolist() if value.ndim == 1 else [value]
        elif isinstance(value, (list, tuple)):
            items = list(value)
        else:
            raise _fail(path, value, f"must be {what}")
        if len(items) != n or not all(_is_number(v) and math.isfinite(float(v)) for v in items):
            raise _fail(path, value, f"must be {what}")
        if limit is not None and any(abs(float(v)) > limit for v in items):
            raise _fail(path, value, f"must be {what}")
        return np.array([float(v) for v in items], dtype=float)

    def axis(self, key: str, default: Any = _REQUIRED) -> np.ndarray:
        """A 3-vector of non-zero length, normalised to unit length."""
        v = self.vector(key, 3, default)
        u = _unit(v)
        if u is None:
            raise _fail(self.key_path(key), v, "must be a list of 3 finite numbers with non-zero length")
        return u

    def interval(self, key: str, default: Any = _REQUIRED) -> tuple[float, float]:
        """An ordered pair ``[low, high]`` with ``low < high``."""
        v = self.vector(key, 2, default, limit=_MAX_COORD)
        if not v[0] < v[1]:
            raise _fail(self.key_path(key), v, "must be [low, high] with low < high")
        return float(v[0]), float(v[1])

    def table(self, key: str, allowed: Sequence[str], *, required: bool) -> _Table:
        """A sub-table (``{}`` when optional and absent)."""
        value = self.raw(key, _REQUIRED if required else {}, "a table")
        return _Table(value, self.key_path(key), allowed)

    def table_list(self, key: str, allowed: Sequence[str]) -> list[_Table]:
        """A non-empty array of tables (``[[key]]``), entries addressed as ``key[i]``."""
        value = self.raw(key, _REQUIRED, f"at least one [[{key}]] table")
        path = self.key_path(key)
        if isinstance(value, Mapping) or not isinstance(value, (list, tuple)):
            raise _fail(path, value, f"must be an array of tables ([[{key}]])")
        if len(value) == 0:
            raise _fail(path, value, f"must have at least one [[{key}]] entry")
        return [_Table(entry, f"{path}[{i}]", allowed) for i, entry in enumerate(value)]


_TOP_KEYS = ("name", "scenario", "radio", "bs", "beamformer", "uav", "target", "cu", "reward", "observation")
_SCENARIO_KEYS = (
    "dt_s", "horizon_s", "v_max_mps", "speed_norm", "area_x_m", "area_y_m", "min_separation_m",
)  # fmt: skip
_RADIO_KEYS = (
    "wavelength_m", "beta0_db", "rician_k", "noise_sensing_dbm", "noise_cu_dbm", "gain_tx_dbi", "gain_rx_dbi",
    "sinr_threshold_db",
)  # fmt: skip
_BS_KEYS = ("position_m", "antennas", "array_axis", "power_dbm", "beam", "beam_param", "isac_margin_db")
_BEAMFORMER_KEYS = ("kind", "n_randomizations")
_UAV_KEYS = ("start_m", "end_m", "altitude_m", "antennas", "array_axis", "power_dbm")
_TARGET_KEYS = ("position_m", "rcs_m2")
_CU_KEYS = ("position_m",)
_REWARD_KEYS = (
    "iota_d", "iota_s", "iota_crb", "time_penalty", "terminal_reward", "terminal_tolerance_m", "sinr_violation_penalty",
    "power_violation", "team_reward",
)  # fmt: skip
_OBSERVATION_KEYS = ("time_left", "other_uavs", "own_power")


def _read_uav(t: _Table, area_x: tuple[float, float], area_y: tuple[float, float]) -> UAV:
    altitude = t.number("altitude_m", gt=0.0, le=_MAX_COORD)
    points = {}
    for key in ("start_m", "end_m"):
        xy = t.vector(key, 2, limit=_MAX_COORD)
        if not (area_x[0] <= xy[0] <= area_x[1] and area_y[0] <= xy[1] <= area_y[1]):
            raise _fail(
                t.key_path(key),
                xy,
                f"must lie inside the flight area x in [{area_x[0]:g}, {area_x[1]:g}], "
                f"y in [{area_y[0]:g}, {area_y[1]:g}] (scenario.area_x_m, scenario.area_y_m)",
            )
        points[key] = np.array([xy[0], xy[1], altitude])
    antennas = t.integer("antennas", ge=2)
    axis = t.axis("array_axis")
    power_w = dbm_to_watt(t.db("power_dbm"))
    return UAV(points["start_m"], points["end_m"], altitude, antennas, axis, power_w)


def _check_cross(s: Scenario) -> None:
    """Checks that involve several sections (reachability, separation, coincidences)."""
    reach = s.v_max_mps * s.horizon_s
    tol = 1e-9 * max(1.0, reach)
    for k, u in enumerate(s.uavs):
        d = u.end_m[:2] - u.start_m[:2]
        if s.speed_norm == "axis":
            dist, rule = float(np.max(np.abs(d))), "max(|dx|, |dy|)"
        else:
            dist, rule = float(np.linalg.norm(d)), "sqrt(dx^2 + dy^2)"
        if dist > reach + tol:
            raise _fail(
                f"uav[{k}].end_m",
                u.end_m[:2],
                f"unreachable from uav[{k}].start_m = {_fmt(u.start_m[:2])} within scenario.horizon_s = "
                f"{s.horizon_s:g} s at scenario.v_max_mps = {s.v_max_mps:g} ({s.speed_norm} norm: {rule} = "
                f"{dist:g} m > {reach:g} m)",
            )
    for key in ("start_m", "end_m"):
        for j in range(s.n_uavs):
            for k in range(j):
                pj, pk = getattr(s.uavs[j], key), getattr(s.uavs[k], key)
                dist = float(np.linalg.norm(pj[:2] - pk[:2]))
                if dist < s.min_separation_m:
                    raise _fail(
                        f"uav[{j}].{key}",
                        pj[:2],
                        f"must be at least scenario.min_separation_m = {s.min_separation_m:g} m (horizontally) "
                        f"from uav[{k}].{key} = {_fmt(pk[:2])}; distance is {dist:g} m",
                    )
    waypoints = [
        (f"uav[{k}].{key}", getattr(u, key)) for k, u in enumerate(s.uavs) for key in ("start_m", "end_m")
    ]
    for name, p in waypoints:
        if float(np.linalg.norm(p - s.bs.position_m)) < _COINCIDENCE_M:
            raise _fail(
                name, p[:2], f"3-D point {_fmt(p)} is within {_COINCIDENCE_M} m of bs.position_m; move it away"
            )
    points = [(f"target[{i}].position_m", t.position_m) for i, t in enumerate(s.targets)]
    points += [(f"cu[{i}].position_m", c.position_m) for i, c in enumerate(s.cus)]
    for name, p in points:
        if float(np.linalg.norm(p - s.bs.position_m)) < _COINCIDENCE_M:
            raise _fail(
                name, p, f"must be at least {_COINCIDENCE_M} m from bs.position_m = {_fmt(s.bs.position_m)}"
            )
        for wname, w in waypoints:
            if float(np.linalg.norm(p - w)) < _COINCIDENCE_M:
                raise _fail(
                    name, p, f"must be at least {_COINCIDENCE_M} m from {wname} (3-D point {_fmt(w)})"
                )


def scenario_from_dict(data: Mapping[str, Any]) -> Scenario:
    """Validate a scenario mapping in TOML terms (dB / dBm) and build the SI :class:`Scenario`.

    Raises a single :class:`ConfigError` naming the first bad field, its value, and what is allowed.
    """
    top = _Table(data, "", _TOP_KEYS)
    name = top.string("name", "custom")

    sc = top.table("scenario", _SCENARIO_KEYS, required=True)
    dt = sc.number("dt_s", gt=0.0)
    horizon = sc.number("horizon_s", gt=0.0)
    ratio = horizon / dt
    if not (0.5 <= ratio <= _MAX_SLOTS) or abs(ratio - round(ratio)) > 1e-9 * ratio:
        raise _fail(
            sc.key_path("horizon_s"),
            horizon,
            f"must be a positive integer multiple of scenario.dt_s = {dt:g} (at most {_MAX_SLOTS} slots)",
        )
    v_max = sc.number("v_max_mps", gt=0.0)
    speed_norm = sc.string("speed_norm", "axis", choices=SPEED_NORMS)
    area_x = sc.interval("area_x_m")
    area_y = sc.interval("area_y_m")
    min_sep = sc.number("min_separation_m", 0.0, ge=0.0)

    ra = top.table("radio", _RADIO_KEYS, required=True)
    radio = Radio(
        wavelength_m=ra.number("wavelength_m", gt=0.0),
        beta0=db_to_linear(ra.db("beta0_db")),
        rician_k=ra.number("rician_k", ge=0.0),
        noise_sensing_w=dbm_to_watt(ra.db("noise_sensing_dbm")),
        noise_cu_w=dbm_to_watt(ra.db("noise_cu_dbm")),
        gain_tx=db_to_linear(ra.db("gain_tx_dbi")),
        gain_rx=db_to_linear(ra.db("gain_rx_dbi")),
        sinr_threshold=db_to_linear(ra.db("sinr_threshold_db")),
    )

    b = top.table("bs", _BS_KEYS, required=True)
    bs = BaseStation(
        position_m=b.vector("position_m", 3, limit=_MAX_COORD),
        antennas=b.integer("antennas", ge=2),
        array_axis=b.axis("array_axis"),
        power_w=dbm_to_watt(b.db("power_dbm")),
        beam=b.string("beam", "sensing", choices=BEAMS),
        beam_param=b.number("beam_param", 1.0, ge=0.0, le=1.0),
        isac_margin=db_to_linear(b.db("isac_margin_db", 3.0)),
    )

    bf = top.table("beamformer", _BEAMFORMER_KEYS, required=False)
    beamformer = BeamformerConfig(
        kind=bf.string("kind", "exact", choices=BEAMFORMER_KINDS),
        n_randomizations=bf.integer("n_randomizations", 100, ge=1),
    )

    uavs = tuple(_read_uav(t, area_x, area_y) for t in top.table_list("uav", _UAV_KEYS))
    targets = tuple(
        Target(position_m=t.vector("position_m", 3, limit=_MAX_COORD), rcs_m2=t.number("rcs_m2", gt=0.0))
        for t in top.table_list("target", _TARGET_KEYS)
    )
    cus = tuple(CU(position_m=t.vector("position_m", 3, limit=_MAX_COORD)) for t in top.table_list("cu", _CU_KEYS))

    rw = top.table("reward", _REWARD_KEYS, required=False)
    defaults = RewardConfig()
    reward = RewardConfig(
        iota_d=rw.number("iota_d", defaults.iota_d, ge=0.0),
        iota_s=rw.number("iota_s", defaults.iota_s, ge=0.0),
        iota_crb=rw.number("iota_crb", defaults.iota_crb, ge=0.0),
        time_penalty=rw.number("time_penalty", defaults.time_penalty),
        terminal_reward=rw.number("terminal_reward", defaults.terminal_reward),
        terminal_tolerance_m=rw.number("terminal_tolerance_m", defaults.terminal_tolerance_m, ge=0.0),
        sinr_violation_penalty=rw.number("sinr_violation_penalty", defaults.sinr_violation_penalty, ge=0.0),
        power_violation=rw.string("power_violation", defaults.power_violation, choices=POWER_VIOLATIONS),
        team_reward=rw.boolean("team_reward", defaults.team_reward),
    )

    ob = top.table("observation", _OBSERVATION_KEYS, required=False)
    observation = ObservationConfig(
        time_left=ob.boolean("time_left", False),
        other_uavs=ob.boolean("other_uavs", False),
        own_power=ob.boolean("own_power", False),
    )

    scenario = Scenario(
        name=name,
        dt_s=dt,
        horizon_s=horizon,
        v_max_mps=v_max,
        speed_norm=speed_norm,
        area_x_m=area_x,
        area_y_m=area_y,
        min_separation_m=min_sep,
        radio=radio,
        bs=bs,
        uavs=uavs,
        targets=targets,
        cus=cus,
        reward=reward,
        observation=observation,
        beamformer=beamformer,
    )
    _check_cross(scenario)
    return scenario


# ----------------------------------------------------------------------------------------------------------------
# serialisation
# ----------------------------------------------------------------------------------------------------------------
def _list(v: np.ndarray | Sequence[float]) -> list[float]:
    return [float(x) for x in v]


def scenario_to_dict(s: Scenario) -> dict[str, Any]:
    """The scenario as a TOML-style mapping (dB / dBm fields back in dB); inverse of :func:`scenario_from_dict`."""
    r = s.radio
    return {
        "name": s.name,
        "scenario": {
            "dt_s": float(s.dt_s),
            "horizon_s": float(s.horizon_s),
            "v_max_mps": float(s.v_max_mps),
            "speed_norm": s.speed_norm,
            "area_x_m": _list(s.area_x_m),
            "area_y_m": _list(s.area_y_m),
            "min_separation_m": float(s.min_separation_m),
        },
        "radio": {
            "wavelength_m": float(r.wavelength_m),
            "beta0_db": _nice_db(r.beta0, linear_to_db, db_to_linear),
            "rician_k": float(r.rician_k),
            "noise_sensing_dbm": _nice_db(r.noise_sensing_w, watt_to_dbm, dbm_to_watt),
            "noise_cu_dbm": _nice_db(r.noise_cu_w, watt_to_dbm, dbm_to_watt),
            "gain_tx_dbi": _nice_db(r.gain_tx, linear_to_db, db_to_linear),
            "gain_rx_dbi": _nice_db(r.gain_rx, linear_to_db, db_to_linear),
            "sinr_threshold_db": _nice_db(r.sinr_threshold, linear_to_db, db_to_linear),
        },
        "bs": {
            "position_m": _list(s.bs.position_m),
            "antennas": int(s.bs.antennas),
            "array_axis": _list(s.bs.array_axis),
            "power_dbm": _nice_db(s.bs.power_w, watt_to_dbm, dbm_to_watt),
            "beam": s.bs.beam,
            "beam_param": float(s.bs.beam_param),
            "isac_margin_db": _nice_db(s.bs.isac_margin, linear_to_db, db_to_linear),
        },
        "beamformer": {"kind": s.beamformer.kind, "n_randomizations": int(s.beamformer.n_randomizations)},
        "uav": [
            {
                "start_m": _list(u.start_m[:2]),
                "end_m": _list(u.end_m[:2]),
                "altitude_m": float(u.altitude_m),
                "antennas": int(u.antennas),
                "array_axis": _list(u.array_axis),
                "power_dbm": _nice_db(u.power_w, watt_to_dbm, dbm_to_watt),
            }
            for u in s.uavs
        ],
        "target": [{"position_m": _list(t.position_m), "rcs_m2": float(t.rcs_m2)} for t in s.targets],
        "cu": [{"position_m": _list(c.position_m)} for c in s.cus],
        "reward": dataclasses.asdict(s.reward),
        "observation": dataclasses.asdict(s.observation),
    }


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


def scenario_to_toml(s: Scenario) -> str:
    """The scenario as TOML text that :func:`load_scenario` reads back to an equal scenario."""
    d = scenario_to_dict(s)
    lines = [f"name = {_toml_value(d['name'])}"]
    for section in ("scenario", "radio", "bs", "beamformer"):
        lines += ["", f"[{section}]"] + [f"{k} = {_toml_value(v)}" for k, v in d[section].items()]
    for section in ("uav", "target", "cu"):
        for entry in d[section]:
            lines += ["", f"[[{section}]]"] + [f"{k} = {_toml_value(v)}" for k, v in entry.items()]
    for section in ("reward", "observation"):
        lines += ["", f"[{section}]"] + [f"{k} = {_toml_value(v)}" for k, v in d[section].items()]
    return "\n".join(lines) + "\n"


# ----------------------------------------------------------------------------------------------------------------
# overrides and loading
# ----------------------------------------------------------------------------------------------------------------
_LIST_SECTIONS = ("uav", "target", "cu")


def _split_key(key: str) -> list[str]:
    """Split an override key: ``a.b``, ``a__b`` and ``uav[0].x`` are all accepted."""
    if not isinstance(key, str):
        raise ConfigError(f"override key {key!r}: must be a string like 'uav.power_dbm'")
    normalised = re.sub(r"\[(\d+)\]", r".\1", key).replace("__", ".")
    parts = normalised.split(".")
    if not parts or any(p == "" for p in parts):
        raise ConfigError(f"override key {key!r}: must be dotted keys like 'radio.sinr_threshold_db'")
    return parts


def _apply_override(d: dict[str, Any], key: str, value: Any) -> None:
    parts = _split_key(key)
    head, rest = parts[0], parts[1:]
    if not rest:
        d[head] = value
        return
    if head in _LIST_SECTIONS:
        entries = d.get(head)
        if not isinstance(entries, list):
            raise ConfigError(f"override {key!r}: the scenario has no [[{head}]] entries")
        if rest[0].isdigit():
            idx = int(rest[0])
            if idx >= len(entries):
                raise ConfigError(
                    f"override {key!r}: index {idx} out of range, the scenario has {len(entries)} [[{head}]] entries"
                )
            if len(rest) == 1:
                entries[idx] = value
                return
            targets, rest = [entries[idx]], rest[1:]
        else:
            targets = entries
    else:
        section = d.setdefault(head, {})
        if not isinstance(section, dict):
            raise ConfigError(f"override {key!r}: {head} is not a table")
        targets = [section]
    if len(rest) != 1:
        raise ConfigError(f"override {key!r}: too many levels; expected 'section.key' or 'section.index.key'")
    for t in targets:
        if not isinstance(t, dict):
            raise ConfigError(f"override {key!r}: {head} entries are not tables")
        t[rest[0]] = value


def with_overrides(s: Scenario, overrides: Mapping[str, Any]) -> Scenario:
    """A copy of ``s`` with overrides applied (keys in TOML terms, e.g. ``{"uav.0.antennas": 4}``), re-validated.

    ``"uav.power_dbm"`` sets the field of every UAV, ``"uav.0.power_dbm"`` (or ``"uav[0].power_dbm"``) of one,
    ``"uav"`` replaces the whole list. ``"__"`` may be used instead of ``"."`` (for keyword arguments).
    """
    if not overrides:
        return s
    d = copy.deepcopy(scenario_to_dict(s))
    for key, value in overrides.items():
        _apply_override(d, key, value)
    try:
        return scenario_from_dict(d)
    except ConfigError as exc:
        raise ConfigError(f"{exc} (after overrides: {', '.join(map(str, overrides))})") from None


def available_scenarios() -> list[str]:
    """Names of the ready scenarios in :data:`ENVS_DIR`."""
    return available_presets("envs")


def key_value_pairs(items: Sequence[str], flag: str, example: str) -> list[tuple[str, str]]:
    """Split command-line ``KEY=VALUE`` items (``--set``, ``--agent``); a missing ``=`` is a ConfigError."""
    pairs = []
    for item in items:
        if "=" not in item:
            raise ConfigError(f"{flag} {item!r}: must be {example}")
        key, value = item.split("=", 1)
        pairs.append((key.strip(), value.strip()))
    return pairs


def read_toml(path: str | Path) -> dict[str, Any]:
    """Parse a TOML file; a syntax error becomes a :class:`ConfigError` naming the file."""
    p = Path(path)
    try:
        with p.open("rb") as fh:
            return tomllib.load(fh)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{p}: invalid TOML: {exc}") from None


def load_scenario(source: str | Path | Mapping[str, Any], **overrides: Any) -> Scenario:
    """Load and validate a scenario from a TOML path, a bare name in ``envs/`` (``"paper"``) or a mapping.

    Keyword ``overrides`` are applied as in :func:`with_overrides`; use ``**{"uav.power_dbm": 37.0}`` or
    ``uav__power_dbm=37.0``.
    """
    if isinstance(source, Mapping):
        data: dict[str, Any] = dict(source)
        origin = None
    elif isinstance(source, (str, Path)):
        path = resolve_preset("envs", source)
        data = read_toml(path)
        data.setdefault("name", path.stem)
        origin = path
    else:
        raise ConfigError(f"scenario = {_fmt(source)}: must be a path, a scenario name, or a mapping")
    if overrides:
        d = copy.deepcopy(data)
        for key, value in overrides.items():
            _apply_override(d, key, value)
        data = d
    try:
        return scenario_from_dict(data)
    except ConfigError as exc:
        prefix = f"{origin}: " if origin is not None else ""
        suffix = f" (after overrides: {', '.join(overrides)})" if overrides else ""
        raise ConfigError(f"{prefix}{exc}{suffix}") from None
