"""Typed scenario configuration: TOML loading, validation, overrides, round trips.

A scenario file (``envs/*.toml``) holds dB / dBm values; the loaded :class:`Scenario` holds SI units only
(watts, metres, seconds, linear gains). Every field is declared once in :data:`FIELDS` (type, default, physically
plausible range, unit, reason; docs/limits.md is its rendering) and validated on load, together with the resource
bounds (slots, antennas, entries) and the cross-field checks; a bad file fails with one
:class:`~marl_isac.errors.ConfigError` whose message names the field by its dotted path (``uav[0].start_m``), the
offending value and what is allowed (and, for a resource bound, the expected cost).

Typical use::

    s = load_scenario("paper")                                  # envs/paper.toml
    s = load_scenario("paper", {"uav.power_dbm": 37.0})         # overrides: one mapping, dotted keys in TOML terms
    s = load_scenario("paper", {"radio__sinr_threshold_db": 5.0})  # "__" works as a separator too
    s2 = with_overrides(s, {"uav.0.antennas": 4, "beamformer.kind": "sdr"})

Overrides are always one mapping argument (never ``**kwargs``), so a key can never collide with a Python parameter
name (``scenario``, ``source``, ``beamformer``, ``render_mode``).
"""

from __future__ import annotations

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

from marl_isac.beamforming.base import CRB_OBJECTIVES
from marl_isac.beamforming.registry import beamformer_names
from marl_isac.beamforming.registry import entry as registry_entry
from marl_isac.errors import ConfigError
from marl_isac.physics.radar import REFLECTION_PHASES
from marl_isac.presets import available_presets, preset_dir, resolve_preset

__all__ = [
    "BEAMS",
    "BEAMFORMER_KINDS",
    "CU",
    "ENVS_DIR",
    "FIELDS",
    "MAX_ANTENNAS",
    "MAX_CUS",
    "MAX_INR_DB",
    "MAX_SDR_ANTENNAS",
    "MAX_SLOTS",
    "MAX_TARGETS",
    "MAX_UAVS",
    "POWER_VIOLATIONS",
    "SPEED_NORMS",
    "UAV",
    "BaseStation",
    "BeamformerConfig",
    "Field",
    "ObservationConfig",
    "Radio",
    "RewardConfig",
    "Scenario",
    "Target",
    "available_scenarios",
    "check_beamformer",
    "db_to_linear",
    "dbm_to_watt",
    "limits_table",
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
BEAMFORMER_KINDS: tuple[str, ...] = beamformer_names()  # the one list of names (the beamformer registry)
SPEED_NORMS: tuple[str, ...] = ("axis", "euclidean")
POWER_VIOLATIONS: tuple[str, ...] = ("penalize", "clip")

#: Minimum distance (m) between a target / CU / UAV waypoint and the BS or a UAV waypoint.
_COINCIDENCE_M = 0.1
#: Relative tolerance of float comparisons in ``==`` (absorbs dB <-> linear round-off).
_EQ_RTOL = 1e-12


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
    reflection_phase: str = "random"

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


#: the value of an observation switch that turns the component on exactly when the scenario has several UAVs
AUTO = "auto"


@dataclass(frozen=True, eq=False)
class ObservationConfig(_Record):
    """Optional extra UAV observation components (the paper's observation, K = 1, has none of them).

    Each switch is ``True``, ``False`` or :data:`AUTO` (on when the scenario has K > 1 UAVs); :meth:`enabled`
    resolves it. The components, in the order they are appended to the paper's four numbers, are: the time left
    (1), the other UAVs' positions relative to this one (2 (K - 1)), this UAV's AN power fraction (1) and the
    agent index as a one-hot vector over the K UAVs (K); see docs/environment.md.
    """

    time_left: bool | str = AUTO
    other_uavs: bool | str = AUTO
    own_power: bool = False
    agent_index: bool | str = AUTO

    def enabled(self, name: str, n_uavs: int) -> bool:
        """Whether component ``name`` is on in a scenario with ``n_uavs`` UAVs (:data:`AUTO`: ``n_uavs > 1``)."""
        value = getattr(self, name)
        return n_uavs > 1 if value == AUTO else bool(value)


@dataclass(frozen=True, eq=False)
class BeamformerConfig(_Record):
    """Which beamformer service the environment calls each slot."""

    kind: str = "exact"
    n_randomizations: int = 100
    objective: str = "mean"  # "mean" | "max" | "sum" over the targets' CRBs (identical for one target)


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
# field declarations: every TOML field's type, default and allowed range, stated once
# ----------------------------------------------------------------------------------------------------------------
class _Missing:
    def __repr__(self) -> str:
        return "<required>"


_REQUIRED: Any = _Missing()
#: Containers nested deeper than this are shown as ``[...]`` / ``{...}`` in messages.
_FMT_DEPTH = 3


def _fmt(value: Any, depth: int = 0) -> str:
    """Short human-readable rendering of a config value for error messages (bounded depth and length)."""
    if isinstance(value, np.ndarray):
        value = value.tolist() if value.size <= 64 else f"<array of shape {value.shape}>"
    if isinstance(value, (bool, np.bool_)):
        text = repr(bool(value))
    elif isinstance(value, numbers.Integral):
        text = repr(int(value)) if abs(int(value)) < 10**30 else f"{float(value):g}"
    elif isinstance(value, numbers.Real):
        text = repr(float(value))
    elif isinstance(value, (list, tuple)):
        if depth >= _FMT_DEPTH:
            return "[...]"
        text = "[" + ", ".join(_fmt(v, depth + 1) for v in value[:16]) + (", ..." if len(value) > 16 else "") + "]"
    elif isinstance(value, Mapping):
        if depth >= _FMT_DEPTH:
            return "{...}"
        items = list(value.items())
        text = "{" + ", ".join(f"{k}: {_fmt(v, depth + 1)}" for k, v in items[:16]) + (
            ", ..." if len(items) > 16 else "") + "}"
    elif isinstance(value, str):
        text = repr(value if len(value) <= 120 else value[:117] + "...")
    elif value is None:
        text = "None"
    else:
        text = f"<{type(value).__name__}>"
    return text if len(text) <= 120 else text[:117] + "..."


def _is_number(value: Any) -> bool:
    return isinstance(value, numbers.Real) and not isinstance(value, (bool, np.bool_))


def _is_integer(value: Any) -> bool:
    return isinstance(value, numbers.Integral) and not isinstance(value, (bool, np.bool_))


def _fail(path: str, value: Any, requirement: str) -> ConfigError:
    return ConfigError(f"{path} = {_fmt(value)}: {requirement}")


@dataclass(frozen=True)
class Field:
    """The declaration of one scenario field in TOML terms: kind, default, allowed range, unit and the reason.

    ``kind`` is one of ``number`` (finite, in [lo, hi], (lo, hi] if ``lo_open``), ``integer`` (in [lo, hi]),
    ``boolean``, ``switch`` (true, false or ``"auto"``), ``string`` (non-empty, at most ``hi`` characters),
    ``choice`` (one of ``choices``), ``vector`` (``size`` finite numbers with |x| <= hi), ``axis`` (3 numbers of
    non-zero length), ``interval`` ([low, high], low < high, |x| <= hi), ``table`` and ``tables`` (an array of
    ``lo`` to ``hi`` tables). ``cost`` (resource bounds only) is appended to the message of a value above ``hi``.
    The rendering of every declaration is the table of docs/limits.md (:func:`limits_table`).
    """

    kind: str
    default: Any = _REQUIRED
    lo: float | None = None
    hi: float | None = None
    lo_open: bool = False
    choices: tuple[str, ...] = ()
    size: int = 0
    unit: str = ""
    why: str = ""
    cost: str = ""

    def interval(self) -> str:
        """The allowed range as ``[lo, hi]`` / ``(lo, hi]`` / ``> lo`` (numbers and integers)."""
        if self.hi is None:
            return f"> {self.lo:g}" if self.lo_open else f">= {self.lo:g}"
        return f"{'(' if self.lo_open else '['}{self.lo:g}, {self.hi:g}]"

    def allowed(self) -> str:
        """What the field accepts, in words (the tail of every error message about it)."""
        unit = f" {self.unit}" if self.unit else ""
        if self.kind == "number":
            return f"a finite number {'in ' if self.hi is not None else ''}{self.interval()}{unit}"
        if self.kind == "integer":
            return f"an integer in {self.interval()}"
        if self.kind == "boolean":
            return "true or false"
        if self.kind == "switch":
            return f"true, false or {AUTO!r}"
        if self.kind == "string":
            return f"a non-empty string of at most {self.hi:g} characters"
        if self.kind == "choice":
            return "one of " + ", ".join(repr(c) for c in self.choices)
        if self.kind == "vector":
            return f"a list of {self.size} finite numbers with |x| <= {self.hi:g}{unit}"
        if self.kind == "axis":
            return "a list of 3 finite numbers with non-zero length"
        if self.kind == "interval":
            return f"[low, high] with low < high and |x| <= {self.hi:g}{unit}"
        if self.kind == "table":
            return "a table"
        return f"an array of {self.lo:g} to {self.hi:g} tables"

    def _over(self) -> str:
        return f" ({self.cost})" if self.cost else ""

    def read(self, path: str, value: Any) -> Any:
        """``value`` checked against this declaration (a ConfigError naming ``path``, the value and the range)."""
        kind = self.kind
        if kind == "number":
            if not _is_number(value) or not math.isfinite(float(value)):
                raise _fail(path, value, f"must be {self.allowed()}")
            x = float(value)
            below = self.lo is not None and (x <= self.lo if self.lo_open else x < self.lo)
            above = self.hi is not None and x > self.hi
            if below or above:
                unit = f" {self.unit}" if self.unit else ""
                where = f"in {self.interval()}{unit}" if self.hi is not None else self.interval()
                raise _fail(path, value, f"must be {where}{self._over() if above else ''}")
            return x
        if kind == "table":
            return value
        if kind == "integer":
            if not _is_integer(value) or (self.lo is not None and int(value) < self.lo):
                raise _fail(path, value, f"must be {self.allowed()}")
            if self.hi is not None and int(value) > self.hi:
                raise _fail(path, value, f"must be {self.allowed()}{self._over()}")
            return int(value)
        if kind == "boolean":
            if not isinstance(value, (bool, np.bool_)):
                raise _fail(path, value, "must be true or false")
            return bool(value)
        if kind == "switch":
            if isinstance(value, (bool, np.bool_)):
                return bool(value)
            if not (isinstance(value, str) and value == AUTO):
                raise _fail(path, value, f"must be {self.allowed()}")
            return AUTO
        if kind in ("string", "choice"):
            ok = isinstance(value, str) and bool(value)
            ok = ok and (value in self.choices if kind == "choice" else len(value) <= (self.hi or math.inf))
            if not ok:
                raise _fail(path, value, f"must be {self.allowed()}")
            return value
        if kind in ("vector", "axis", "interval"):
            size = {"axis": 3, "interval": 2}.get(kind, self.size)
            if isinstance(value, np.ndarray):
                items: list[Any] = value.tolist() if value.ndim == 1 else [value]
            elif isinstance(value, (list, tuple)):
                items = list(value)
            else:
                raise _fail(path, value, f"must be {self.allowed()}")
            if len(items) != size or not all(_is_number(v) and math.isfinite(float(v)) for v in items):
                raise _fail(path, value, f"must be {self.allowed()}")
            v = np.array([float(x) for x in items], dtype=float)
            if self.hi is not None and any(abs(x) > self.hi for x in v.tolist()):
                raise _fail(path, value, f"must be {self.allowed()}")
            if kind == "interval":
                if not v[0] < v[1]:
                    raise _fail(path, v, "must be [low, high] with low < high")
                return float(v[0]), float(v[1])
            if kind == "axis":
                u = _unit(v)
                if u is None:
                    raise _fail(path, v, f"must be {self.allowed()}")
                return u
            return v
        raise AssertionError(f"unknown field kind {kind!r}")  # pragma: no cover - declarations are static


#: Resource bounds (the measurements behind them are in docs/limits.md).
MAX_SLOTS = 10_000
MAX_ANTENNAS = 1024
MAX_SDR_ANTENNAS: int = registry_entry("sdr").max_antennas  # declared by the sdr registry entry
MAX_UAVS = 16
MAX_TARGETS = 64
MAX_CUS = 64
MAX_RANDOMIZATIONS = 10_000
#: Largest UAV-to-CU interference-to-noise ratio (dB) at the nearest point a UAV can reach (see _check_link_budget).
MAX_INR_DB = 150.0
#: Largest magnitude of a coordinate (m).
MAX_COORD_M = 1e5
#: Measured cost of one slot with the exact beamformer (paper scenario), for the horizon bound's message.
_SLOT_COST_S, _SLOT_COST_BYTES = 8e-5, 500.0

_ANTENNA_COST = (
    f"resource bound: per-slot arrays grow as K (T + C + 2) L complex numbers and the exact null-space beam as L; "
    f"a slot takes ~0.2 ms at L = {MAX_ANTENNAS} and ~8 ms at L = 4096, and L = 1e8 allocates GBs for a minute "
    f"before failing"
)


def _db(lo: float, hi: float, unit: str, why: str, default: Any = _REQUIRED) -> Field:
    return Field("number", default, lo=lo, hi=hi, unit=unit, why=why)


def _coord(size: int, why: str) -> Field:
    return Field("vector", size=size, hi=MAX_COORD_M, unit="m", why=why)


_SECTION = Field("table", why="section")
_OPTIONAL_SECTION = Field("table", {}, why="section; every key has a default")

#: Every field of a scenario file, by section ("" = top level); the list sections uav/target/cu are per entry.
FIELDS: dict[str, dict[str, Field]] = {
    "": {
        "name": Field("string", "custom", hi=200, why="label in results; defaults to the file's stem"),
        "scenario": _SECTION,
        "radio": _SECTION,
        "bs": _SECTION,
        "beamformer": _OPTIONAL_SECTION,
        "uav": Field("tables", lo=1, hi=MAX_UAVS, why="the UAV agents",
                     cost="resource bound: the safety filter couples every pair of UAVs and the beamformer solves "
                          "per UAV"),
        "target": Field("tables", lo=1, hi=MAX_TARGETS, why="sensing targets",
                        cost="resource bound: the Slepian-Bangs FIM and the per-slot arrays grow with T"),
        "cu": Field("tables", lo=1, hi=MAX_CUS, why="communication users",
                    cost="resource bound: one SINR constraint per CU in every beamformer call"),
        "reward": _OPTIONAL_SECTION,
        "observation": _OPTIONAL_SECTION,
    },
    "scenario": {
        "dt_s": Field("number", lo=0.0, lo_open=True, hi=3600.0, unit="s", why="slot length, at most an hour"),
        "horizon_s": Field("number", lo=0.0, lo_open=True, unit="s",
                           why=f"T_u: an integer multiple of dt_s giving 1 to {MAX_SLOTS} slots (resource bound)"),
        "v_max_mps": Field("number", lo=0.0, lo_open=True, hi=150.0, unit="m/s",
                           why="V_max; fixed-wing UAVs fly up to ~100 m/s"),
        "speed_norm": Field("choice", "axis", choices=SPEED_NORMS, why="per-axis bound (Sec. IV) or Euclidean (7f)"),
        "area_x_m": Field("interval", hi=MAX_COORD_M, unit="m", why="flight area, within 100 km of the origin"),
        "area_y_m": Field("interval", hi=MAX_COORD_M, unit="m", why="flight area, within 100 km of the origin"),
        "min_separation_m": Field("number", 0.0, lo=0.0, hi=1000.0, unit="m", why="horizontal UAV separation"),
    },
    "radio": {
        "wavelength_m": Field("number", lo=1e-4, hi=10.0, unit="m", why="carrier from 30 MHz to 3 THz"),
        "beta0_db": _db(-150.0, 0.0, "dB", "channel gain at 1 m; free space is -22 dB at 300 MHz, -102 dB at 3 THz"),
        "rician_k": Field("number", lo=0.0, hi=1e4, why="linear Rician factor, up to 40 dB"),
        "noise_sensing_dbm": _db(-180.0, 0.0, "dBm", "thermal noise is -174 dBm in 1 Hz"),
        "noise_cu_dbm": _db(-180.0, 0.0, "dBm", "thermal noise is -174 dBm in 1 Hz"),
        "gain_tx_dbi": _db(-30.0, 50.0, "dBi", "antenna gain, up to a large dish"),
        "gain_rx_dbi": _db(-30.0, 50.0, "dBi", "antenna gain, up to a large dish"),
        "sinr_threshold_db": _db(-30.0, 50.0, "dB", "gamma"),
        "reflection_phase": Field("choice", "random", choices=REFLECTION_PHASES,
                                  why="arg(alpha): i.i.d. per slot and target, path length, or real "
                                      "(no effect for one target)"),
    },
    "bs": {
        "position_m": _coord(3, "BS position"),
        "antennas": Field("integer", lo=2, hi=MAX_ANTENNAS, why="M (resource bound)", cost=_ANTENNA_COST),
        "array_axis": Field("axis", why="ULA direction, normalised on load"),
        "power_dbm": _db(-30.0, 60.0, "dBm", "P_bm; a macro BS transmits ~46 dBm"),
        "beam": Field("choice", "sensing", choices=BEAMS, why="the BS beam rule"),
        "beam_param": Field("number", 1.0, lo=0.0, hi=1.0, why="rho for beam = 'param'"),
        "isac_margin_db": _db(0.0, 30.0, "dB", "SNR margin over gamma for beam = 'isac'", 3.0),
    },
    "beamformer": {
        "kind": Field("choice", "exact", choices=BEAMFORMER_KINDS, why="the beamformer service"),
        "n_randomizations": Field("integer", 100, lo=1, hi=MAX_RANDOMIZATIONS, why="N_gr of the SDR",
                                  cost="resource bound: each candidate costs O(L^2) per UAV per slot"),
        "objective": Field("choice", "mean", choices=CRB_OBJECTIVES,
                           why="aggregate of the targets' CRBs that beamformers, rewards, infos and (7a) use"),
    },
    "uav": {
        "start_m": _coord(2, "q_I (x, y), inside the flight area"),
        "end_m": _coord(2, "q_F (x, y), inside the flight area"),
        "altitude_m": Field("number", lo=0.0, lo_open=True, hi=1e4, unit="m", why="flight altitude H"),
        "antennas": Field("integer", lo=2, hi=MAX_ANTENNAS, cost=_ANTENNA_COST,
                          why=f"L (resource bound; at most {MAX_SDR_ANTENNAS} with the sdr beamformer)"),
        "array_axis": Field("axis", why="ULA direction, normalised on load"),
        "power_dbm": _db(-30.0, 50.0, "dBm", "P_um; UAV radios transmit up to ~30 dBm"),
    },
    "target": {
        "position_m": _coord(3, "target position"),
        "rcs_m2": Field("number", lo=1e-6, hi=1e6, unit="m^2", why="radar cross section, -60 to +60 dBsm"),
    },
    "cu": {"position_m": _coord(3, "CU position")},
    "reward": {
        "iota_d": Field("number", RewardConfig.iota_d, lo=0.0, hi=1e4, why="weight of R_d (16)"),
        "iota_s": Field("number", RewardConfig.iota_s, lo=0.0, hi=1e4, why="weight of R_s (16)"),
        "iota_crb": Field("number", RewardConfig.iota_crb, lo=0.0, hi=1e4, why="weight of R_c"),
        "time_penalty": Field("number", RewardConfig.time_penalty, lo=-1e4, hi=0.0, why="per-slot penalty (<= 0)"),
        "terminal_reward": Field("number", RewardConfig.terminal_reward, lo=0.0, hi=1e4, why="bonus at q_F"),
        "terminal_tolerance_m": Field("number", RewardConfig.terminal_tolerance_m, lo=0.0, hi=1000.0, unit="m",
                                      why="distance to q_F that earns the bonus"),
        "sinr_violation_penalty": Field("number", RewardConfig.sinr_violation_penalty, lo=0.0, hi=1e4,
                                        why="benchmark 4's penalty"),
        "power_violation": Field("choice", RewardConfig.power_violation, choices=POWER_VIOLATIONS,
                                 why="benchmark 4: penalise or clip"),
        "team_reward": Field("boolean", RewardConfig.team_reward, why="one shared UAV reward"),
    },
    "observation": {
        "time_left": Field("switch", AUTO, why="extra UAV observation: time left; 'auto' = on when K > 1"),
        "other_uavs": Field("switch", AUTO, why="extra UAV observation: the other UAVs' relative positions; "
                                                "'auto' = on when K > 1"),
        "own_power": Field("boolean", False, why="extra UAV observation: own AN power fraction"),
        "agent_index": Field("switch", AUTO, why="extra UAV observation: one-hot agent index over the K UAVs; "
                                                 "'auto' = on when K > 1"),
    },
}
_LIST_SECTIONS = ("uav", "target", "cu")


def limits_table() -> str:
    """The markdown table of every field's declaration (the table in docs/limits.md is this text)."""
    rows = ["| field | allowed | default | why |", "|---|---|---|---|"]
    for section, fields in FIELDS.items():
        for key, f in fields.items():
            name = key if not section else (f"{section}[i].{key}" if section in _LIST_SECTIONS else f"{section}.{key}")
            if f.default is _REQUIRED:
                default = "required"
            else:
                default = "optional" if f.kind == "table" else f"`{_toml_value(f.default)}`"
            allowed = f.allowed().replace("|", "\\|")
            rows.append(f"| `{name}` | {allowed} | {default} | {f.why} |")
    return "\n".join(rows) + "\n"


class _Table:
    """A TOML table being read against its declarations: unknown keys first, then checked values by key."""

    def __init__(self, data: Any, path: str, section: str) -> None:
        if not isinstance(data, Mapping):
            raise _fail(path, data, "must be a table")
        self.data = data
        self.path = path
        self.fields = FIELDS[section]
        for key in data:
            if key not in self.fields:
                raise _fail(self.key_path(key), data[key], f"unknown key; allowed keys: {', '.join(self.fields)}")

    def key_path(self, key: Any) -> str:
        """The dotted path of ``key`` inside this table."""
        return f"{self.path}.{key}" if self.path else str(key)

    def get(self, key: str) -> Any:
        """The value of ``key`` checked against its declaration (its default when absent and optional)."""
        f = self.fields[key]
        if key not in self.data:
            if f.default is _REQUIRED:
                raise ConfigError(f"{self.key_path(key)}: missing required key (expected {f.allowed()})")
            return f.default
        return f.read(self.key_path(key), self.data[key])

    def table(self, key: str) -> _Table:
        """A sub-table (``{}`` when optional and absent)."""
        return _Table(self.get(key), self.key_path(key), key)

    def table_list(self, key: str) -> list[_Table]:
        """The array of tables ``[[key]]`` (entries addressed as ``key[i]``), lo to hi entries."""
        f = self.fields[key]
        path = self.key_path(key)
        if key not in self.data:
            raise ConfigError(f"{path}: missing required key (expected at least one [[{key}]] table)")
        value = self.data[key]
        if isinstance(value, Mapping) or not isinstance(value, (list, tuple)):
            raise _fail(path, value, f"must be an array of tables ([[{key}]])")
        if len(value) == 0:
            raise _fail(path, value, f"must have at least one [[{key}]] entry")
        if len(value) > (f.hi or math.inf):
            raise ConfigError(
                f"{path}: {len(value)} [[{key}]] entries; at most {f.hi:g} are allowed{f._over()}"
            )
        return [_Table(entry, f"{path}[{i}]", key) for i, entry in enumerate(value)]


def _read_uav(t: _Table, area_x: tuple[float, float], area_y: tuple[float, float]) -> UAV:
    altitude = t.get("altitude_m")
    points = {}
    for key in ("start_m", "end_m"):
        xy = t.get(key)
        if not (area_x[0] <= xy[0] <= area_x[1] and area_y[0] <= xy[1] <= area_y[1]):
            raise _fail(
                t.key_path(key),
                xy,
                f"must lie inside the flight area x in [{area_x[0]:g}, {area_x[1]:g}], "
                f"y in [{area_y[0]:g}, {area_y[1]:g}] (scenario.area_x_m, scenario.area_y_m)",
            )
        points[key] = np.array([xy[0], xy[1], altitude])
    antennas = t.get("antennas")
    axis = t.get("array_axis")
    power_w = dbm_to_watt(t.get("power_dbm"))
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


def _check_link_budget(s: Scenario) -> None:
    """The largest UAV-to-CU interference-to-noise ratio must stay within :data:`MAX_INR_DB`.

    A UAV at altitude H can fly anywhere in the area; its AN beam of power P_um reaches a CU at distance d with at
    most P_um beta0 L / d^2 (array gain L, channel (3)). The beamformers null the CUs in float64, whose residual
    leakage (relative ~1e-19 of that power) stays below the noise only up to a ratio of about 190 dB (measured on
    the paper scenario: the exact beamformer first breaks the SINR constraint at uav.power_dbm = 200).
    """
    r = s.radio
    (x0, x1), (y0, y1) = s.area_x_m, s.area_y_m
    for k, u in enumerate(s.uavs):
        for c, cu in enumerate(s.cus):
            x, y, z = cu.position_m.tolist()
            dx, dy = max(x0 - x, 0.0, x - x1), max(y0 - y, 0.0, y - y1)
            d = max(math.sqrt(dx * dx + dy * dy + (u.altitude_m - z) ** 2), _COINCIDENCE_M)
            inr_db = linear_to_db(u.power_w * r.beta0 * u.antennas / (r.noise_cu_w * d * d))
            if inr_db > MAX_INR_DB:
                raise _fail(
                    f"uav[{k}].power_dbm",
                    _nice_db(u.power_w, watt_to_dbm, dbm_to_watt),
                    f"the UAV's interference at cu[{c}] can reach {inr_db:.0f} dB above radio.noise_cu_dbm "
                    f"(P_um beta0 L / (sigma^2 d^2), d = {d:.3g} m the nearest the UAV can fly); at most "
                    f"{MAX_INR_DB:g} dB keeps the float64 nulls within the SINR constraint: lower uav.power_dbm or "
                    f"radio.beta0_db, or raise radio.noise_cu_dbm or uav.altitude_m",
                )


def check_beamformer(s: Scenario, kind: str, source: str = "beamformer.kind") -> None:
    """Resource bounds that the beamformer ``kind`` declares in the registry (``source`` names where the kind came
    from); for example the SDR (Algorithm 1) lifts each UAV's beam to an (L - 1) x (L - 1) Hermitian matrix, so it
    declares at most :data:`MAX_SDR_ANTENNAS` elements per UAV."""
    declared = registry_entry(kind)
    if declared is None or declared.max_antennas is None:
        return
    for k, u in enumerate(s.uavs):
        n = u.antennas
        if n > declared.max_antennas:
            raise _fail(
                f"uav[{k}].antennas",
                n,
                f"must be at most {declared.max_antennas} with {source} = {kind!r} (resource bound: {declared.cost}); "
                f"use the exact or mrt beamformer for larger arrays",
            )


def scenario_from_dict(data: Mapping[str, Any]) -> Scenario:
    """Validate a scenario mapping in TOML terms (dB / dBm) against :data:`FIELDS` and build the SI :class:`Scenario`.

    Raises a single :class:`ConfigError` naming the first bad field, its value, and what is allowed.
    """
    top = _Table(data, "", "")
    name = top.get("name")

    sc = top.table("scenario")
    dt = sc.get("dt_s")
    horizon = sc.get("horizon_s")
    ratio = horizon / dt
    if not (0.5 <= ratio <= MAX_SLOTS + 0.5) or abs(ratio - round(ratio)) > 1e-9 * ratio:
        cost = ""
        if ratio > MAX_SLOTS:
            cost = (
                f"; resource bound: {ratio:.3g} slots would take ~{ratio * _SLOT_COST_S:.3g} s and "
                f"~{ratio * _SLOT_COST_BYTES / 1e6:.3g} MB per episode with the exact beamformer"
            )
        raise _fail(
            sc.key_path("horizon_s"),
            horizon,
            f"must be a positive integer multiple of scenario.dt_s = {dt:g} giving 1 to {MAX_SLOTS} slots "
            f"(got {ratio:.6g}){cost}",
        )
    v_max = sc.get("v_max_mps")
    speed_norm = sc.get("speed_norm")
    area_x = sc.get("area_x_m")
    area_y = sc.get("area_y_m")
    min_sep = sc.get("min_separation_m")

    ra = top.table("radio")
    radio = Radio(
        wavelength_m=ra.get("wavelength_m"),
        beta0=db_to_linear(ra.get("beta0_db")),
        rician_k=ra.get("rician_k"),
        noise_sensing_w=dbm_to_watt(ra.get("noise_sensing_dbm")),
        noise_cu_w=dbm_to_watt(ra.get("noise_cu_dbm")),
        gain_tx=db_to_linear(ra.get("gain_tx_dbi")),
        gain_rx=db_to_linear(ra.get("gain_rx_dbi")),
        sinr_threshold=db_to_linear(ra.get("sinr_threshold_db")),
        reflection_phase=ra.get("reflection_phase"),
    )

    b = top.table("bs")
    bs = BaseStation(
        position_m=b.get("position_m"),
        antennas=b.get("antennas"),
        array_axis=b.get("array_axis"),
        power_w=dbm_to_watt(b.get("power_dbm")),
        beam=b.get("beam"),
        beam_param=b.get("beam_param"),
        isac_margin=db_to_linear(b.get("isac_margin_db")),
    )

    bf = top.table("beamformer")
    beamformer = BeamformerConfig(kind=bf.get("kind"), n_randomizations=bf.get("n_randomizations"),
                                  objective=bf.get("objective"))

    uavs = tuple(_read_uav(t, area_x, area_y) for t in top.table_list("uav"))
    targets = tuple(Target(position_m=t.get("position_m"), rcs_m2=t.get("rcs_m2")) for t in top.table_list("target"))
    cus = tuple(CU(position_m=t.get("position_m")) for t in top.table_list("cu"))

    rw = top.table("reward")
    reward = RewardConfig(**{key: rw.get(key) for key in FIELDS["reward"]})
    ob = top.table("observation")
    observation = ObservationConfig(**{key: ob.get(key) for key in FIELDS["observation"]})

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
    _check_link_budget(scenario)
    check_beamformer(scenario, scenario.beamformer.kind)
    if scenario.n_uavs > 1 and scenario.min_separation_m > 0.0:  # a separated plan to q_F must exist (safety.py)
        from marl_isac.envs.safety import check_separable  # deferred: marl_isac.envs imports this module

        check_separable(scenario)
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
            "reflection_phase": r.reflection_phase,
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
        "beamformer": {"kind": s.beamformer.kind, "n_randomizations": int(s.beamformer.n_randomizations),
                       "objective": s.beamformer.objective},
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
def _split_key(key: str) -> list[str]:
    """Split an override key: ``a.b``, ``a__b`` and ``uav[0].x`` are all accepted."""
    if not isinstance(key, str):
        raise ConfigError(f"override key {_fmt(key)}: must be a string like 'uav.power_dbm'")
    normalised = re.sub(r"\[(\d+)\]", r".\1", key).replace("__", ".")
    parts = normalised.split(".")
    if not parts or any(p == "" for p in parts):
        raise ConfigError(f"override key {_fmt(key)}: must be dotted keys like 'radio.sinr_threshold_db'")
    return parts


def _apply_override(d: dict[str, Any], key: str, value: Any) -> None:
    """Set ``key`` (dotted, TOML terms) to ``value`` in ``d``, copying (shallowly) every container it changes.

    Containers of ``d`` are never modified in place, so ``d`` may share them with the caller's data (no deep copy:
    a deeply nested value is neither copied nor walked).
    """
    parts = _split_key(key)
    head, rest = parts[0], parts[1:]
    if not rest:
        d[head] = value
        return
    if head in _LIST_SECTIONS:
        entries = d.get(head)
        if not isinstance(entries, (list, tuple)):
            raise ConfigError(f"override {key!r}: the scenario has no [[{head}]] entries")
        entries = list(entries)
        d[head] = entries
        if rest[0].isascii() and rest[0].isdigit():
            idx = int(rest[0])
            if idx >= len(entries):
                raise ConfigError(
                    f"override {key!r}: index {idx} out of range, the scenario has {len(entries)} [[{head}]] entries"
                )
            if len(rest) == 1:
                entries[idx] = value
                return
            indices, rest = [idx], rest[1:]
        else:
            indices = list(range(len(entries)))
    else:
        section = d.get(head, {})
        if not isinstance(section, Mapping):
            raise ConfigError(f"override {key!r}: {head} = {_fmt(section)} is not a table")
        entries = [section]
        indices = [0]
    if len(rest) != 1:
        raise ConfigError(f"override {key!r}: too many levels; expected 'section.key' or 'section.index.key'")
    for i in indices:
        if not isinstance(entries[i], Mapping):
            raise ConfigError(f"override {key!r}: {head} entries are not tables")
        entries[i] = {**entries[i], rest[0]: value}
    if head not in _LIST_SECTIONS:
        d[head] = entries[0]


def _overridden(data: Mapping[str, Any], overrides: Mapping[str, Any]) -> dict[str, Any]:
    """``data`` with ``overrides`` applied (``data`` itself is left untouched)."""
    if not isinstance(overrides, Mapping):
        raise ConfigError(f"overrides = {_fmt(overrides)}: must be a mapping like {{'uav.power_dbm': 37.0}}")
    d = dict(data)
    for key, value in overrides.items():
        _apply_override(d, key, value)
    return d


def with_overrides(s: Scenario, overrides: Mapping[str, Any]) -> Scenario:
    """A copy of ``s`` with overrides applied (keys in TOML terms, e.g. ``{"uav.0.antennas": 4}``), re-validated.

    ``"uav.power_dbm"`` sets the field of every UAV, ``"uav.0.power_dbm"`` (or ``"uav[0].power_dbm"``) of one,
    ``"uav"`` replaces the whole list. ``"__"`` may be used instead of ``"."``.
    """
    if not overrides:
        return s
    d = _overridden(scenario_to_dict(s), overrides)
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
    """Parse a TOML file; any failure (syntax, encoding, nesting, I/O) becomes one :class:`ConfigError` naming it."""
    p = Path(path)
    try:
        with p.open("rb") as fh:
            raw = fh.read()
    except OSError as exc:
        raise ConfigError(f"{p}: cannot read: {exc.strerror or exc}") from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ConfigError(
            f"{p}: not a UTF-8 text file (byte 0x{raw[exc.start]:02x} at offset {exc.start}); TOML files must be UTF-8"
        ) from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{p}: invalid TOML: {str(exc).splitlines()[0] if str(exc) else exc}") from None
    except RecursionError:
        raise ConfigError(f"{p}: invalid TOML: arrays or inline tables nested too deeply to parse") from None


def load_scenario(source: str | Path | Mapping[str, Any], overrides: Mapping[str, Any] | None = None) -> Scenario:
    """Load and validate a scenario from a TOML path, a bare name in ``envs/`` (``"paper"``) or a mapping.

    ``overrides`` (a mapping, keys in TOML terms) are applied as in :func:`with_overrides`, e.g.
    ``load_scenario("paper", {"uav.power_dbm": 37.0})``.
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
        data = _overridden(data, overrides)
    try:
        return scenario_from_dict(data)
    except ConfigError as exc:
        prefix = f"{origin}: " if origin is not None else ""
        suffix = f" (after overrides: {', '.join(map(str, overrides))})" if overrides else ""
        raise ConfigError(f"{prefix}{exc}{suffix}") from None
