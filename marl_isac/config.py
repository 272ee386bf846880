"""Typed scenario configuration: declarations, TOML loading, validation, overrides, round trips.

Every field is declared once, on the record that holds it (``x: float = declare("number", lo=..., hi=...,
unit=..., why=...)``): its kind, default, allowed range, unit and the reason for the range. :data:`FIELDS` collects
the declarations by TOML section (docs/limits.md is its rendering, :func:`limits_table`), and one reader
(:class:`Table`) checks any TOML table against them; the SAC hyperparameters (:class:`marl_isac.agents.sac.SACConfig`)
and the agent specs (:mod:`marl_isac.agents.spec`) are declared and read the same way.

Records hold the values *as written* in the file (dB, dBm, dBi, the array axis as given, a UAV's ``(x, y)`` points
and its altitude); the SI values the physics reads are derived properties computed with one formula each
(``radio.noise_sensing_w = 10 ** ((noise_sensing_dbm - 30) / 10)``, ``uav.start_xyz_m = (x, y, altitude_m)``), so
records compare with plain dataclass equality and TOML -> :class:`Scenario` -> TOML is exact. A bad file fails
with one :class:`~marl_isac.errors.ConfigError` whose message names the field by its dotted path
(``uav[0].start_m``), the offending value and what is allowed (and, for a resource bound, the expected cost).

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
import os
import re
import tomllib
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

import numpy as np

from marl_isac.beamforming.base import CRB_OBJECTIVES, WARM_STARTS
from marl_isac.beamforming.registry import MAX_RANDOMIZATIONS, beamformer_names
from marl_isac.beamforming.registry import entry as registry_entry
from marl_isac.errors import ConfigError, is_finite_number, not_a_regular_file
from marl_isac.physics.geometry import direction_cosine
from marl_isac.physics.radar import REFLECTION_PHASES
from marl_isac.presets import available_presets, preset_dir, resolve_preset

__all__ = [
    "AUTO", "BEAMS", "BEAMFORMER_KINDS", "CU", "ENVS_DIR", "FIELDS", "LEAK_BEAMS", "MAX_ANTENNAS", "MAX_CUS",
    "MAX_INR_DB",
    "MAX_SDR_ANTENNAS", "MAX_SLOTS", "MAX_TARGETS", "MAX_UAVS", "POWER_VIOLATIONS", "SPEED_NORMS", "UAV",
    "BaseStation", "BeamformerConfig", "Field", "ObservationConfig", "Radio", "Record", "RewardConfig", "Scenario",
    "Table", "Target", "available_scenarios", "check_beamformer", "db_to_linear", "declare", "declared",
    "dbm_to_watt", "key_value_pairs", "limits_table", "linear_to_db", "load_scenario", "read_toml",
    "scenario_from_dict", "scenario_to_dict", "scenario_to_toml", "with_overrides", "written",
]  # fmt: skip

#: Directory holding the ready scenarios inside the package (the repository's ``envs/`` links to it).
ENVS_DIR: Path = preset_dir("envs")

#: Allowed values of the string-valued options.
BEAMS: tuple[str, ...] = ("sensing", "mrt_cu", "isac", "param", "leak", "oracle")
#: the BS beam rules whose action is the leak / split of :mod:`marl_isac.bs_action` (the agent's, or the oracle's)
LEAK_BEAMS: tuple[str, ...] = ("leak", "oracle")
BEAMFORMER_KINDS: tuple[str, ...] = beamformer_names()  # the one list of names (the beamformer registry)
SPEED_NORMS: tuple[str, ...] = ("axis", "euclidean")
POWER_VIOLATIONS: tuple[str, ...] = ("penalize", "clip")

#: Resource bounds (the measurements behind them are in docs/limits.md).
MAX_SLOTS = 10_000
MAX_ANTENNAS = 1024
MAX_SDR_ANTENNAS: int = registry_entry("sdr").max_antennas  # declared by the sdr registry entry
MAX_UAVS = 16
MAX_TARGETS = 64
MAX_CUS = 64
#: Largest UAV-to-CU interference-to-noise ratio (dB) at the nearest point a UAV can reach (see _check_link_budget).
MAX_INR_DB = 150.0
#: Largest magnitude of a coordinate (m) or of an array-axis component.
MAX_COORD_M = 1e5
#: The value of an observation switch that turns the component on exactly when the scenario has several UAVs.
AUTO = "auto"
#: Minimum distance (m) between a target / CU / UAV waypoint and the BS or a UAV waypoint.
_COINCIDENCE_M = 0.1
#: The BS must see each target at |cos theta| >= this (theta from broadside: at least 0.057 deg off its array axis)
#: and any two targets with sin theta apart by >= this: there the float64 FIM inverts to ~1e-5 relative of a
#: 60-digit inverse (M = 8); on the axis the angle is unobservable (CRB infinite), and at a sin theta difference of
#: 1e-5 the float64 FIM is indefinite (the CRBs came out negative).
MIN_TARGET_ANGLE_GAP = 1e-3
#: Measured cost of one slot with the exact beamformer (paper scenario), for the horizon bound's message.
_SLOT_COST_S, _SLOT_COST_BYTES = 8e-5, 500.0
_ANTENNA_COST = (
    f"resource bound: per-slot arrays grow as K (T + C + 2) L complex numbers and the exact null-space beam as L; "
    f"a slot takes ~0.2 ms at L = {MAX_ANTENNAS} and ~8 ms at L = 4096, and L = 1e8 allocates GBs for a minute "
    f"before failing"
)


# ----------------------------------------------------------------------------------------------------------------
# unit conversions (the one place each formula lives)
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


# ----------------------------------------------------------------------------------------------------------------
# declarations and the one reader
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
        text = repr(int(value)) if abs(int(value)) < 10**30 else _huge(int(value))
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


def _huge(value: int) -> str:
    """An int of 30 or more digits, short: ``1e+30`` (``~1e400`` beyond the float range)."""
    try:
        return f"{float(value):g}"
    except OverflowError:
        return f"{'-' if value < 0 else ''}~1e{int(math.log10(abs(value)))}"


def _fail(path: str, value: Any, requirement: str) -> ConfigError:
    return ConfigError(f"{path} = {_fmt(value)}: {requirement}")


@dataclass(frozen=True)
class Field:
    """The declaration of one field in TOML terms: kind, default, allowed range, unit and the reason.

    ``kind`` is one of ``number`` (finite, in [lo, hi]; ``lo_open`` / ``hi_open`` exclude an end; a missing bound
    is no bound), ``integer`` (in [lo, hi]), ``boolean``, ``switch`` (true, false or :data:`AUTO`), ``string``
    (non-empty, at most ``hi`` characters), ``choice`` (one of ``choices``, or a string matching ``pattern``,
    described by ``pattern_text``), ``vector`` (``size`` finite numbers with |x| <= hi), ``axis`` (3 numbers with
    |x| <= hi and non-zero length), ``interval`` ([low, high], low < high, |x| <= hi), ``table`` and ``tables``
    (an array of ``lo`` to ``hi`` tables). A field whose default is None also accepts None (absent). ``cost``
    (resource bounds only) is appended to the message of a value above ``hi``.
    """

    kind: str
    default: Any = _REQUIRED
    lo: float | None = None
    hi: float | None = None
    lo_open: bool = False
    hi_open: bool = False
    choices: tuple[str, ...] = ()
    pattern: str = ""
    pattern_text: str = ""
    size: int = 0
    unit: str = ""
    why: str = ""
    cost: str = ""

    def interval(self) -> str:
        """The allowed range as ``[lo, hi]`` / ``(lo, hi)`` / ``> lo`` / ``>= lo`` (numbers and integers)."""
        if self.hi is None:
            return f"> {self.lo:g}" if self.lo_open else f">= {self.lo:g}"
        return f"{'(' if self.lo_open else '['}{self.lo:g}, {self.hi:g}{')' if self.hi_open else ']'}"

    def allowed(self) -> str:
        """What the field accepts, in words (the tail of every error message about it)."""
        unit = f" {self.unit}" if self.unit else ""
        bounded = "" if self.lo is None else (" in " if self.hi is not None else " ") + self.interval()
        if self.kind == "number":
            text = f"a finite number{bounded}{unit}"
        elif self.kind == "integer":
            text = f"an integer{bounded}"
        elif self.kind in ("boolean", "switch"):
            text = "true or false" if self.kind == "boolean" else f"true, false or {AUTO!r}"
        elif self.kind == "string":
            text = ("a non-empty string" + (f" of at most {self.hi:g} characters" if self.hi else "")
                    + " (printable: no newlines or other control characters)")
        elif self.kind == "choice":
            text = ", ".join(repr(c) for c in self.choices)
            text = f"{text} or {self.pattern_text}" if self.pattern else f"one of {text}"
        elif self.kind == "vector":
            text = f"a list of {self.size} finite numbers with |x| <= {self.hi:g}{unit}"
        elif self.kind == "axis":
            text = f"a list of 3 finite numbers with |x| <= {self.hi:g} and non-zero length"
        elif self.kind == "interval":
            text = f"[low, high] with low < high and |x| <= {self.hi:g}{unit}"
        else:
            text = "a table" if self.kind == "table" else f"an array of {self.lo:g} to {self.hi:g} tables"
        return text + (" (or absent)" if self.default is None else "")

    def _over(self) -> str:
        return f" ({self.cost})" if self.cost else ""

    def read(self, path: str, value: Any) -> Any:
        """``value`` checked against this declaration, in its canonical type (float, int, tuple of floats, ...).

        Raises:
            ConfigError: one line naming ``path``, the value and what is allowed.
        """
        kind = self.kind
        if value is None and self.default is None:
            return None
        if kind in ("number", "integer"):
            ok = is_finite_number(value) if kind == "number" else (
                isinstance(value, numbers.Integral) and not isinstance(value, (bool, np.bool_)))
            if not ok:
                raise _fail(path, value, f"must be {self.allowed()}")
            x = float(value) if kind == "number" else int(value)
            below = self.lo is not None and (x <= self.lo if self.lo_open else x < self.lo)
            above = self.hi is not None and (x >= self.hi if self.hi_open else x > self.hi)
            if kind == "integer" and (below or above):
                raise _fail(path, value, f"must be {self.allowed()}{self._over() if above else ''}")
            if below or above:
                unit = f" {self.unit}" if self.unit else ""
                where = f"in {self.interval()}{unit}" if self.hi is not None else self.interval()
                raise _fail(path, value, f"must be {where}{self._over() if above else ''}")
            return x
        if kind == "table":
            if not isinstance(value, Mapping):
                raise _fail(path, value, "must be a table")
            return value
        if kind in ("boolean", "switch"):
            if kind == "switch" and isinstance(value, str) and value == AUTO:
                return AUTO
            if not isinstance(value, (bool, np.bool_)):
                raise _fail(path, value, f"must be {self.allowed()}")
            return bool(value)
        if kind in ("string", "choice"):
            ok = isinstance(value, str) and bool(value)
            ok = ok and (value in self.choices or bool(self.pattern and re.fullmatch(self.pattern, value))
                         if kind == "choice" else len(value) <= (self.hi or math.inf) and value.isprintable())
            if not ok:
                raise _fail(path, value, f"must be {self.allowed()}")
            return value
        if kind in ("vector", "axis", "interval"):
            size = {"axis": 3, "interval": 2}.get(kind, self.size)
            items = value.tolist() if isinstance(value, np.ndarray) and value.ndim == 1 else value
            if not isinstance(items, (list, tuple)) or len(items) != size or not all(
                    is_finite_number(v) and abs(float(v)) <= (self.hi or math.inf)
                    for v in items):
                raise _fail(path, value, f"must be {self.allowed()}")
            v = tuple(float(x) for x in items)
            if kind == "interval" and not v[0] < v[1]:
                raise _fail(path, v, "must be [low, high] with low < high")
            if kind == "axis" and not max(map(abs, v)) > 1e-12:  # zero length (the physics normalises the rest)
                raise _fail(path, v, f"must be {self.allowed()}")
            return v
        raise AssertionError(f"unknown field kind {kind!r}")  # pragma: no cover - declarations are static


def declare(kind: str, default: Any = _REQUIRED, **rule: Any) -> Any:
    """A dataclass field carrying its :class:`Field` declaration (``x: float = declare("number", lo=0.0)``)."""
    plain = dataclasses.MISSING if default is _REQUIRED else default
    return dataclasses.field(default=plain, metadata={"field": Field(kind, default, **rule)})


def declared(cls: type) -> dict[str, Field]:
    """The declarations of a record class's fields, in order (fields declared without :func:`declare` left out)."""
    return {f.name: f.metadata["field"] for f in dataclasses.fields(cls) if "field" in f.metadata}


R = TypeVar("R", bound="Record")


class Record:
    """Mixin of the frozen records: ``__post_init__`` checks every declared field (the message names
    ``SECTION.field``) and stores it in its canonical type, so plain dataclass equality and hashing hold."""

    SECTION = ""

    def __post_init__(self) -> None:
        """Check and canonicalise every declared field."""
        for name, f in declared(type(self)).items():
            path = f"{self.SECTION}.{name}" if self.SECTION else name
            object.__setattr__(self, name, f.read(path, getattr(self, name)))


class Table:
    """A TOML table read against declarations: unknown keys first, then checked values by key.

    ``path`` is the table's dotted path in messages (``""`` at the top of a file, ``uav[0]``, ``sac``).
    """

    def __init__(self, data: Any, path: str, fields: Mapping[str, Field]) -> None:
        if not isinstance(data, Mapping):
            raise _fail(path, data, "must be a table")
        self.data, self.path, self.fields = data, path, fields
        for key in data:
            if key not in fields:
                raise _fail(self.key_path(key), data[key],
                            f"unknown key; allowed keys: {', '.join(fields)} (got {key!r})")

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

    def values(self) -> dict[str, Any]:
        """Every declared key's checked value, in declaration order."""
        return {key: self.get(key) for key in self.fields if self.fields[key].kind not in ("table", "tables")}

    def table(self, key: str, fields: Mapping[str, Field]) -> Table:
        """A sub-table (``{}`` when optional and absent) read against ``fields``."""
        return Table(self.get(key), self.key_path(key), fields)

    def record(self, key: str, cls: type[R]) -> R:
        """The sub-table ``key`` as a record of class ``cls``."""
        return cls(**self.table(key, declared(cls)).values())

    def records(self, key: str, cls: type[R]) -> tuple[R, ...]:
        """The array of tables ``[[key]]`` (entries addressed as ``key[i]``, lo to hi of them) as records."""
        f, path = self.fields[key], self.key_path(key)
        if key not in self.data:
            raise ConfigError(f"{path}: missing required key (expected at least one [[{key}]] table)")
        value = self.data[key]
        if isinstance(value, Mapping) or not isinstance(value, (list, tuple)):
            raise _fail(path, value, f"must be an array of tables ([[{key}]])")
        if len(value) == 0:
            raise _fail(path, value, f"must have at least one [[{key}]] entry")
        if len(value) > (f.hi or math.inf):
            raise ConfigError(f"{path}: {len(value)} [[{key}]] entries; at most {f.hi:g} are allowed{f._over()}")
        return tuple(cls(**Table(entry, f"{path}[{i}]", declared(cls)).values()) for i, entry in enumerate(value))


def written(record: Any, names: Iterable[str] | None = None) -> dict[str, Any]:
    """A record's declared fields (or ``names``) as TOML data: tuples as lists, None (absent) left out."""
    values = {k: getattr(record, k) for k in (declared(type(record)) if names is None else names)}
    return {k: list(v) if isinstance(v, tuple) else v for k, v in values.items() if v is not None}


# ----------------------------------------------------------------------------------------------------------------
# the records: values as written, SI values as properties
# ----------------------------------------------------------------------------------------------------------------
def _db(lo: float, hi: float, unit: str, why: str, default: Any = _REQUIRED) -> Any:
    return declare("number", default, lo=lo, hi=hi, unit=unit, why=why)


def _coord(size: int, why: str) -> Any:
    return declare("vector", size=size, hi=MAX_COORD_M, unit="m", why=why)


def _si(name: str, formula: Callable[[float], float], doc: str) -> Any:
    """A read-only property: ``formula`` of the written field ``name`` (the one place that SI value is derived)."""
    return property(lambda self: formula(getattr(self, name)), doc=doc)


def _axis() -> Any:
    return declare("axis", hi=MAX_COORD_M, why="ULA direction; any non-zero length (the physics normalises it)")


@dataclass(frozen=True)
class Radio(Record):
    """Radio parameters (Table I) as written; the linear / SI values are properties."""

    SECTION = "radio"
    wavelength_m: float = declare("number", lo=1e-4, hi=10.0, unit="m", why="carrier from 30 MHz to 3 THz")
    beta0_db: float = _db(-150.0, 0.0, "dB", "channel gain at 1 m; free space is -22 dB at 300 MHz, -102 dB at 3 THz")
    rician_k: float = declare("number", lo=0.0, hi=1e4, why="linear Rician factor, up to 40 dB")
    noise_sensing_dbm: float = _db(-180.0, 0.0, "dBm", "thermal noise is -174 dBm in 1 Hz")
    noise_cu_dbm: float = _db(-180.0, 0.0, "dBm", "thermal noise is -174 dBm in 1 Hz")
    gain_tx_dbi: float = _db(-30.0, 50.0, "dBi", "antenna gain, up to a large dish")
    gain_rx_dbi: float = _db(-30.0, 50.0, "dBi", "antenna gain, up to a large dish")
    sinr_threshold_db: float = _db(-30.0, 50.0, "dB", "gamma")
    reflection_phase: str = declare("choice", "random", choices=REFLECTION_PHASES,
                                    why="arg(alpha): i.i.d. per slot and target, path length, or real "
                                        "(no effect for one target)")

    beta0 = _si("beta0_db", db_to_linear, "Channel power gain at 1 m, linear.")
    noise_sensing_w = _si("noise_sensing_dbm", dbm_to_watt, "Sensing receiver noise power sigma_s^2 (W).")
    noise_cu_w = _si("noise_cu_dbm", dbm_to_watt, "CU receiver noise power sigma_c^2 (W).")
    gain_tx = _si("gain_tx_dbi", db_to_linear, "Transmit antenna gain, linear.")
    gain_rx = _si("gain_rx_dbi", db_to_linear, "Receive antenna gain, linear.")
    sinr_threshold = _si("sinr_threshold_db", db_to_linear, "The CUs' SINR threshold gamma, linear.")


@dataclass(frozen=True)
class BaseStation(Record):
    """The ISAC base station: position (m), ULA of ``antennas`` elements along ``array_axis``, power, beam rule."""

    SECTION = "bs"
    position_m: tuple[float, float, float] = _coord(3, "BS position")
    antennas: int = declare("integer", lo=2, hi=MAX_ANTENNAS, why="M (resource bound)", cost=_ANTENNA_COST)
    array_axis: tuple[float, float, float] = _axis()
    power_dbm: float = _db(-30.0, 60.0, "dBm", "P_bm; a macro BS transmits ~46 dBm")
    beam: str = declare("choice", "sensing", choices=BEAMS, why="the BS beam rule")
    beam_param: float = declare("number", 1.0, lo=0.0, hi=1.0, why="rho for beam = 'param'")
    isac_margin_db: float = _db(0.0, 30.0, "dB", "SNR margin over gamma for beam = 'isac'", 3.0)
    leak_min_db: float = _db(-120.0, -10.0, "dB", "smallest non-zero leak of beam = 'leak' / 'oracle' (action 0+; "
                             "the leak axis is linear in dB from here to 0 dB)", -60.0)
    split_range_db: float = _db(0.0, 60.0, "dB", "each target's sensing weight vs target 1 spans +-this "
                                "(beam = 'leak' / 'oracle', T >= 2; 0: equal weights)", 20.0)
    oracle_points: int = declare("integer", 33, lo=3, hi=1025, why="grid points per action coordinate of the "
                                 "per-slot BS oracle (beam = 'oracle'); each costs a beamformer call per slot")

    power_w = _si("power_dbm", dbm_to_watt, "Maximum BS power P_bm (W).")
    isac_margin = _si("isac_margin_db", db_to_linear, "SNR margin over gamma for beam = 'isac', linear.")


@dataclass(frozen=True)
class UAV(Record):
    """One UAV: altitude H, start / end points q_I, q_F (x, y), a ULA along ``array_axis``, maximum power."""

    SECTION = "uav"
    altitude_m: float = declare("number", lo=0.0, lo_open=True, hi=1e4, unit="m", why="flight altitude H")
    start_m: tuple[float, float] = _coord(2, "q_I (x, y), inside the flight area")
    end_m: tuple[float, float] = _coord(2, "q_F (x, y), inside the flight area")
    antennas: int = declare("integer", lo=2, hi=MAX_ANTENNAS, cost=_ANTENNA_COST,
                            why=f"L (resource bound; at most {MAX_SDR_ANTENNAS} with the sdr beamformer)")
    array_axis: tuple[float, float, float] = _axis()
    power_dbm: float = _db(-30.0, 50.0, "dBm", "P_um; UAV radios transmit up to ~30 dBm")

    power_w = _si("power_dbm", dbm_to_watt, "Maximum UAV power P_um (W).")

    @property
    def start_xyz_m(self) -> np.ndarray:
        """q_I as a 3-D point (x, y, H) in metres, shape (3,)."""
        return np.array([*self.start_m, self.altitude_m])

    @property
    def end_xyz_m(self) -> np.ndarray:
        """q_F as a 3-D point (x, y, H) in metres, shape (3,)."""
        return np.array([*self.end_m, self.altitude_m])


@dataclass(frozen=True)
class Target(Record):
    """A point sensing target with radar cross section ``rcs_m2``."""

    SECTION = "target"
    position_m: tuple[float, float, float] = _coord(3, "target position")
    rcs_m2: float = declare("number", lo=1e-6, hi=1e6, unit="m^2", why="radar cross section, -60 to +60 dBsm")


@dataclass(frozen=True)
class CU(Record):
    """A single-antenna communication user."""

    SECTION = "cu"
    position_m: tuple[float, float, float] = _coord(3, "CU position")


@dataclass(frozen=True)
class RewardConfig(Record):
    """Reward (16) weights and penalties."""

    SECTION = "reward"
    iota_d: float = declare("number", 1.0, lo=0.0, hi=1e4, why="weight of R_d (16)")
    iota_s: float = declare("number", 10.0, lo=0.0, hi=1e4, why="weight of R_s (16)")
    iota_crb: float = declare("number", 1.0, lo=0.0, hi=1e4, why="weight of R_c")
    time_penalty: float = declare("number", -0.1, lo=-1e4, hi=0.0, why="per-slot penalty (<= 0)")
    terminal_reward: float = declare("number", 10.0, lo=0.0, hi=1e4, why="bonus at q_F")
    terminal_tolerance_m: float = declare("number", 0.5, lo=0.0, hi=1000.0, unit="m",
                                          why="distance to q_F that earns the bonus")
    sinr_violation_penalty: float = declare("number", 1.0, lo=0.0, hi=1e4, why="benchmark 4's penalty")
    power_violation: str = declare("choice", "penalize", choices=POWER_VIOLATIONS, why="benchmark 4: penalise or clip")
    team_reward: bool = declare("boolean", False, why="one shared UAV reward")


@dataclass(frozen=True)
class ObservationConfig(Record):
    """Optional extra UAV observation components (the paper's observation, K = 1, has none of them).

    Each switch is ``True``, ``False`` or :data:`AUTO` (on when the scenario has K > 1 UAVs); :meth:`enabled`
    resolves it. The components, in the order they are appended to the paper's four numbers, are: the time left
    (1), the other UAVs' positions relative to this one (2 (K - 1)), this UAV's AN power fraction (1) and the
    agent index as a one-hot vector over the K UAVs (K); see docs/environment.md.
    """

    SECTION = "observation"
    time_left: bool | str = declare("switch", AUTO, why="extra UAV observation: time left; 'auto' = on when K > 1")
    other_uavs: bool | str = declare("switch", AUTO, why="extra UAV observation: the other UAVs' relative positions; "
                                                         "'auto' = on when K > 1")
    own_power: bool = declare("boolean", False, why="extra UAV observation: own AN power fraction")
    agent_index: bool | str = declare("switch", AUTO, why="extra UAV observation: one-hot agent index over the K "
                                                          "UAVs; 'auto' = on when K > 1")

    def enabled(self, name: str, n_uavs: int) -> bool:
        """Whether component ``name`` is on in a scenario with ``n_uavs`` UAVs (:data:`AUTO`: ``n_uavs > 1``)."""
        value = getattr(self, name)
        return n_uavs > 1 if value == AUTO else bool(value)


@dataclass(frozen=True)
class BeamformerConfig(Record):
    """Which beamformer service the environment calls each slot."""

    SECTION = "beamformer"
    kind: str = declare("choice", "exact", choices=BEAMFORMER_KINDS, why="the beamformer service")
    n_randomizations: int = declare("integer", 100, lo=1, hi=MAX_RANDOMIZATIONS, why="N_gr of the SDR",
                                    cost="resource bound: each candidate costs O(L^2) per UAV per slot")
    objective: str = declare("choice", "mean", choices=CRB_OBJECTIVES,
                             why="aggregate of the targets' CRBs that beamformers, rewards, infos and (7a) use")
    warm_start: bool = declare("boolean", True, why="crb_fast starts each slot's solve (T >= 2) from the copy's "
                               "previous beams; false: every slot from every start (a cold solve)")
    warm_starts: str = declare("choice", "structured", choices=WARM_STARTS,
                               why="the starts a warm-started crb_fast solve adds to the previous beams")


@dataclass(frozen=True, kw_only=True)
class Scenario:
    """A complete, validated scenario (values as written). Build it with :func:`load_scenario`.

    ``name`` is the file's top-level key; ``dt_s`` to ``min_separation_m`` are the ``[scenario]`` table.
    """

    name: str = declare("string", "custom", hi=200, why="label in results; defaults to the file's stem")
    dt_s: float = declare("number", lo=0.0, lo_open=True, hi=3600.0, unit="s", why="slot length, at most an hour")
    horizon_s: float = declare("number", lo=0.0, lo_open=True, unit="s",
                               why=f"T_u: an integer multiple of dt_s giving 1 to {MAX_SLOTS} slots (resource bound)")
    v_max_mps: float = declare("number", lo=0.0, lo_open=True, hi=150.0, unit="m/s",
                               why="V_max; fixed-wing UAVs fly up to ~100 m/s")
    speed_norm: str = declare("choice", "axis", choices=SPEED_NORMS, why="per-axis bound (Sec. IV) or Euclidean (7f)")
    area_x_m: tuple[float, float] = declare("interval", hi=MAX_COORD_M, unit="m",
                                            why="flight area, within 100 km of the origin")
    area_y_m: tuple[float, float] = declare("interval", hi=MAX_COORD_M, unit="m",
                                            why="flight area, within 100 km of the origin")
    min_separation_m: float = declare("number", 0.0, lo=0.0, hi=1000.0, unit="m", why="horizontal UAV separation")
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


_SECTION = Field("table", why="section")
_OPTIONAL_SECTION = Field("table", {}, why="section; every key has a default")
_SCENARIO_FIELDS = declared(Scenario)  # the top-level name and the [scenario] table
_NAME = _SCENARIO_FIELDS.pop("name")
#: Every field of a scenario file, by section ("" = top level); the list sections uav/target/cu are per entry.
FIELDS: dict[str, dict[str, Field]] = {
    "": {
        "name": _NAME,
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
    "scenario": _SCENARIO_FIELDS,
}
#: The record sections of a scenario file, in file order: TOML section -> (:class:`Scenario` attribute, record);
#: the uav, target and cu sections are arrays of tables (:data:`_LIST_SECTIONS`).
_RECORDS: dict[str, tuple[str, type[Record]]] = {
    "radio": ("radio", Radio), "bs": ("bs", BaseStation), "beamformer": ("beamformer", BeamformerConfig),
    "uav": ("uavs", UAV), "target": ("targets", Target), "cu": ("cus", CU), "reward": ("reward", RewardConfig),
    "observation": ("observation", ObservationConfig),
}
FIELDS.update({section: declared(cls) for section, (_, cls) in _RECORDS.items()})
_LIST_SECTIONS = ("uav", "target", "cu")


def limits_table(fields: Mapping[str, Mapping[str, Field]] | None = None) -> str:
    """The markdown table of every declaration (the table in docs/limits.md is this text for :data:`FIELDS`)."""
    rows = ["| field | allowed | default | why |", "|---|---|---|---|"]
    for section, table in (FIELDS if fields is None else fields).items():
        for key, f in table.items():
            name = key if not section else (f"{section}[i].{key}" if section in _LIST_SECTIONS else f"{section}.{key}")
            if f.default is _REQUIRED:
                default = "required"
            else:
                default = "optional" if f.kind == "table" or f.default is None else f"`{_toml_value(f.default)}`"
            allowed = f.allowed().replace("|", "\\|")
            rows.append(f"| `{name}` | {allowed} | {default} | {f.why} |")
    return "\n".join(rows) + "\n"


# ----------------------------------------------------------------------------------------------------------------
# cross-field checks
# ----------------------------------------------------------------------------------------------------------------
def _check_slots(path: str, dt: float, horizon: float) -> None:
    """The horizon must be 1 to :data:`MAX_SLOTS` whole slots."""
    ratio = horizon / dt
    if not (0.5 <= ratio <= MAX_SLOTS + 0.5) or abs(ratio - round(ratio)) > 1e-9 * ratio:
        cost = ""
        if ratio > MAX_SLOTS:
            cost = (f"; resource bound: {ratio:.3g} slots would take ~{ratio * _SLOT_COST_S:.3g} s and "
                    f"~{ratio * _SLOT_COST_BYTES / 1e6:.3g} MB per episode with the exact beamformer")
        raise _fail(path, horizon, f"must be a positive integer multiple of scenario.dt_s = {dt:g} giving 1 to "
                                   f"{MAX_SLOTS} slots (got {ratio:.6g}){cost}")


def _check_cross(s: Scenario) -> None:
    """Checks that involve several sections (flight area, reachability, separation, coincidences)."""
    (x0, x1), (y0, y1) = s.area_x_m, s.area_y_m
    for k, u in enumerate(s.uavs):
        for key in ("start_m", "end_m"):
            x, y = getattr(u, key)
            if not (x0 <= x <= x1 and y0 <= y <= y1):
                raise _fail(f"uav[{k}].{key}", (x, y), f"must lie inside the flight area x in [{x0:g}, {x1:g}], "
                            f"y in [{y0:g}, {y1:g}] (scenario.area_x_m, scenario.area_y_m)")
    reach = s.v_max_mps * s.horizon_s
    tol = 1e-9 * max(1.0, reach)
    for k, u in enumerate(s.uavs):
        d = np.subtract(u.end_m, u.start_m)
        if s.speed_norm == "axis":
            dist, rule = float(np.max(np.abs(d))), "max(|dx|, |dy|)"
        else:
            dist, rule = float(np.linalg.norm(d)), "sqrt(dx^2 + dy^2)"
        if dist > reach + tol:
            raise _fail(
                f"uav[{k}].end_m", u.end_m,
                f"unreachable from uav[{k}].start_m = {_fmt(u.start_m)} within scenario.horizon_s = "
                f"{s.horizon_s:g} s at scenario.v_max_mps = {s.v_max_mps:g} ({s.speed_norm} norm: {rule} = "
                f"{dist:g} m > {reach:g} m)",
            )
    for key in ("start_m", "end_m"):
        for j in range(s.n_uavs):
            for k in range(j):
                pj, pk = getattr(s.uavs[j], key), getattr(s.uavs[k], key)
                dist = float(np.linalg.norm(np.subtract(pj, pk)))
                if dist < s.min_separation_m:
                    raise _fail(
                        f"uav[{j}].{key}", pj,
                        f"must be at least scenario.min_separation_m = {s.min_separation_m:g} m (horizontally) "
                        f"from uav[{k}].{key} = {_fmt(pk)}; distance is {dist:g} m",
                    )
    bs = np.array(s.bs.position_m)
    waypoints = [(f"uav[{k}].{key}", getattr(u, key), getattr(u, key.replace("_m", "_xyz_m")))
                 for k, u in enumerate(s.uavs) for key in ("start_m", "end_m")]
    for name, xy, p in waypoints:
        if float(np.linalg.norm(p - bs)) < _COINCIDENCE_M:
            raise _fail(name, xy, f"3-D point {_fmt(p)} is within {_COINCIDENCE_M} m of bs.position_m; move it away")
    points = [(f"target[{i}].position_m", t.position_m) for i, t in enumerate(s.targets)]
    points += [(f"cu[{i}].position_m", c.position_m) for i, c in enumerate(s.cus)]
    for name, p in points:
        if float(np.linalg.norm(np.subtract(p, bs))) < _COINCIDENCE_M:
            raise _fail(name, p, f"must be at least {_COINCIDENCE_M} m from bs.position_m = {_fmt(bs)}")
        for wname, _, w in waypoints:
            if float(np.linalg.norm(np.subtract(p, w))) < _COINCIDENCE_M:
                raise _fail(name, p, f"must be at least {_COINCIDENCE_M} m from {wname} (3-D point {_fmt(w)})")


def _check_target_angles(s: Scenario) -> None:
    """Every target's angle at the BS must be estimable (:data:`MIN_TARGET_ANGLE_GAP`): off the array axis, and
    apart from every other target's (same direction cosine as :func:`marl_isac.physics.geometry.direction_cosine`)."""
    sin = direction_cosine(s.bs.position_m, np.array([t.position_m for t in s.targets]), s.bs.array_axis)
    for i, u in enumerate(sin.tolist()):
        cos = math.sqrt(max(0.0, 1.0 - u * u))
        if cos < MIN_TARGET_ANGLE_GAP:
            raise _fail(f"target[{i}].position_m", s.targets[i].position_m,
                        f"lies on the BS array axis (|cos theta| = {cos:.2g} < {MIN_TARGET_ANGLE_GAP:g}, theta from "
                        f"broadside): the BS cannot estimate its angle there (infinite CRB); move it off bs.array_axis")
        for j in range(i):
            gap = abs(u - sin[j])
            if gap < MIN_TARGET_ANGLE_GAP:
                raise _fail(f"target[{i}].position_m", s.targets[i].position_m,
                            f"is seen by the BS in almost the direction of target[{j}] (sin theta {u:.6g} vs "
                            f"{sin[j]:.6g}, apart by {gap:.2g} < {MIN_TARGET_ANGLE_GAP:g}): their angles cannot be "
                            f"told apart in float64 (the CRB is not computable); move them apart in angle")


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
            x, y, z = cu.position_m
            dx, dy = max(x0 - x, 0.0, x - x1), max(y0 - y, 0.0, y - y1)
            d = max(math.sqrt(dx * dx + dy * dy + (u.altitude_m - z) ** 2), _COINCIDENCE_M)
            inr_db = linear_to_db(u.power_w * r.beta0 * u.antennas / (r.noise_cu_w * d * d))
            if inr_db > MAX_INR_DB:
                raise _fail(
                    f"uav[{k}].power_dbm", u.power_dbm,
                    f"the UAV's interference at cu[{c}] can reach {inr_db:.0f} dB above radio.noise_cu_dbm "
                    f"(P_um beta0 L / (sigma^2 d^2), d = {d:.3g} m the nearest the UAV can fly); at most "
                    f"{MAX_INR_DB:g} dB keeps the float64 nulls within the SINR constraint: lower uav.power_dbm or "
                    f"radio.beta0_db, or raise radio.noise_cu_dbm or uav.altitude_m",
                )


def check_beamformer(s: Scenario, kind: str, source: str = "beamformer.kind") -> None:
    """Resource bounds that the beamformer ``kind`` declares in the registry (``source`` names where the kind came
    from); for example the SDR (Algorithm 1) lifts each UAV's beam to an (L - 1) x (L - 1) Hermitian matrix, so it
    declares at most :data:`MAX_SDR_ANTENNAS` elements per UAV."""
    declared_kind = registry_entry(kind)
    if declared_kind is None or declared_kind.max_antennas is None:
        return
    for k, u in enumerate(s.uavs):
        if u.antennas > declared_kind.max_antennas:
            raise _fail(
                f"uav[{k}].antennas", u.antennas,
                f"must be at most {declared_kind.max_antennas} with {source} = {kind!r} (resource bound: "
                f"{declared_kind.cost}); use the exact or mrt beamformer for larger arrays",
            )


# ----------------------------------------------------------------------------------------------------------------
# reading and writing
# ----------------------------------------------------------------------------------------------------------------
def scenario_from_dict(data: Mapping[str, Any]) -> Scenario:
    """Validate a scenario mapping in TOML terms against :data:`FIELDS` and build the :class:`Scenario`.

    Raises a single :class:`ConfigError` naming the first bad field, its value, and what is allowed.
    """
    top = Table(data, "", FIELDS[""])
    name = top.get("name")
    sc = top.table("scenario", FIELDS["scenario"])
    _check_slots(sc.key_path("horizon_s"), sc.get("dt_s"), sc.get("horizon_s"))
    values = {"name": name, **sc.values()}
    for section, (attr, cls) in _RECORDS.items():  # in file order: the first bad section is the one named
        values[attr] = top.records(section, cls) if section in _LIST_SECTIONS else top.record(section, cls)
    scenario = Scenario(**values)
    _check_cross(scenario)
    _check_target_angles(scenario)
    _check_link_budget(scenario)
    check_beamformer(scenario, scenario.beamformer.kind)
    if scenario.n_uavs > 1 and scenario.min_separation_m > 0.0:  # a separated plan to q_F must exist (safety.py)
        from marl_isac.safety import check_separable  # deferred: osqp and scipy.sparse take ~0.5 s to import

        check_separable(scenario)
    return scenario


def scenario_to_dict(s: Scenario) -> dict[str, Any]:
    """The scenario as a TOML-style mapping, every value as written; inverse of :func:`scenario_from_dict`."""
    d: dict[str, Any] = {"name": s.name, "scenario": written(s, FIELDS["scenario"])}
    for section, (attr, _) in _RECORDS.items():
        value = getattr(s, attr)
        d[section] = [written(r) for r in value] if section in _LIST_SECTIONS else written(value)
    return d


def _toml_value(v: Any) -> str:
    """A TOML value: the JSON text of a bool, number, string or list is TOML too (no NaN or infinity here)."""
    return json.dumps(v, allow_nan=False)


def scenario_to_toml(s: Scenario) -> str:
    """The scenario as TOML text that :func:`load_scenario` reads back to an equal scenario."""
    d = scenario_to_dict(s)
    lines = [f"name = {_toml_value(d.pop('name'))}"]
    for section, value in d.items():
        listed = section in _LIST_SECTIONS
        for entry in value if listed else [value]:
            lines += ["", f"[[{section}]]" if listed else f"[{section}]"]
            lines += [f"{k} = {_toml_value(v)}" for k, v in entry.items()]
    return "\n".join(lines) + "\n"


# ----------------------------------------------------------------------------------------------------------------
# overrides and loading
# ----------------------------------------------------------------------------------------------------------------
def _split_key(key: str) -> list[str]:
    """Split an override key: ``a.b``, ``a__b`` and ``uav[0].x`` are all accepted."""
    if not isinstance(key, str):
        raise ConfigError(f"override key {_fmt(key)}: must be a string like 'uav.power_dbm'")
    parts = re.sub(r"\[(\d+)\]", r".\1", key).replace("__", ".").split(".")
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
        entries = d[head] = list(entries)
        indices = list(range(len(entries)))
        if re.fullmatch(r"[+-]?[0-9]+", rest[0]):  # an index: 0 .. K-1 only (no negative indices from the end)
            idx = int(rest[0])
            if not 0 <= idx < len(entries):
                raise ConfigError(f"override {key!r}: index {rest[0]} out of range: must be an integer in "
                                  f"[0, {len(entries) - 1}] (the scenario has {len(entries)} [[{head}]] entries)")
            if len(rest) == 1:
                entries[idx] = value
                return
            indices, rest = [idx], rest[1:]
    else:
        section = d.get(head, {})
        if not isinstance(section, Mapping):
            raise ConfigError(f"override {key!r}: {head} = {_fmt(section)} is not a table")
        entries, indices = [section], [0]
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
    return load_scenario(scenario_to_dict(s), overrides)


def available_scenarios() -> list[str]:
    """Names of the ready scenarios in :data:`ENVS_DIR`."""
    return available_presets("envs")


def key_value_pairs(items: Sequence[str], flag: str, example: str) -> list[tuple[str, str]]:
    """Split command-line ``KEY=VALUE`` items (``--set``, ``--agent``); a missing ``=`` is a ConfigError."""
    pairs = []
    for item in items:
        if "\n" in item or "\r" in item:  # a second line would be a second, silently dropped, assignment
            raise ConfigError(f"{flag} {item!r}: must be one KEY=VALUE on one line (it holds a newline); give each "
                              f"assignment its own {flag}")
        if "=" not in item:
            raise ConfigError(f"{flag} {item!r}: must be {example}")
        key, value = item.split("=", 1)
        pairs.append((key.strip(), value.strip()))
    return pairs


def read_toml(path: str | Path) -> dict[str, Any]:
    """Parse a TOML file; any failure (syntax, encoding, nesting, I/O) becomes one :class:`ConfigError` naming it."""
    p = Path(path)
    try:  # non-blocking: a FIFO is refused below, never waited on
        with os.fdopen(os.open(p, os.O_RDONLY | os.O_NONBLOCK | os.O_CLOEXEC), "rb") as fh:
            what = not_a_regular_file(fh.fileno())
            if what is not None:
                raise ConfigError(f"{p}: {what}; a TOML file is expected")
            raw = fh.read()
    except OSError as exc:
        raise ConfigError(f"{p}: cannot read: {exc.strerror or exc}") from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ConfigError(
            f"{p}: not a UTF-8 text file (byte 0x{raw[exc.start]:02x} at offset {exc.start}); TOML files must be UTF-8"
        ) from None
    text = text.removeprefix("\ufeff")  # a UTF-8 byte order mark (Windows editors write one) is not content
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{p}: invalid TOML: {str(exc).splitlines()[0] if str(exc) else exc}") from None
    except RecursionError:
        raise ConfigError(f"{p}: invalid TOML: arrays or inline tables nested too deeply to parse") from None
    except ValueError as exc:  # a value tomllib cannot convert: an integer of more digits than Python converts
        raise ConfigError(f"{p}: invalid TOML: a value cannot be read ({str(exc).split(';')[0]})") from None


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
