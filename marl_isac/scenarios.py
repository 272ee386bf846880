"""Seeded random scenarios: problems nobody tuned a learner on (``benchmarks/learning.py``, docs/training.md).

:func:`random_scenario` draws one valid :class:`~marl_isac.config.Scenario` from a documented distribution, the
same one for a given ``(seed, n_uavs, n_targets, n_cus)`` on every machine (a numpy ``SeedSequence`` of those
numbers, rejection sampling in a fixed order). Everything not drawn is the paper's (``envs/paper.toml``: radio,
Table I hardware, rewards, observation switches), so a generated scenario differs from the paper only in its
geometry and its horizon. The family (all distances in metres, ``U[a, b]`` uniform, ``U{a..b}`` uniform integers):

- **area**: the square [0, L] x [0, L], L ~ U{40..70}; dt = 1 s, V_max = 1 m/s per axis (the paper's), so a slot
  moves at most 1 m per axis and every integer point is on the oracles' 1 m lattice.
- **BS**: on one of the four edges (equally likely), at U[0.2, 0.8] L along it, 10 m high, its array along that
  edge; paper hardware (8 antennas, 48 dBm) and its fixed sensing beam (``bs.beam = "sensing"``).
- **targets** (T, default 1): uniform in [0.1 L, 0.9 L]^2 at 1.5 m, RCS 4 m^2, redrawn unless the BS sees each at
  ``|cos theta| >= ANGLE_MARGIN * config.MIN_TARGET_ANGLE_GAP`` and any two with sin theta apart by at least that
  (the loader refuses less than ``MIN_TARGET_ANGLE_GAP``; the margin keeps the CRBs well conditioned).
- **CUs** (C, default 1): uniform in [0.1 L, 0.9 L]^2 at 1.5 m, redrawn unless the BS's fixed beam alone leaves every
  CU at or above gamma in at least :data:`MIN_FEASIBLE_SHARE` of :data:`FEASIBILITY_DRAWS` fading draws (in the
  other slots the UAVs must stay silent, which leaves a trajectory little to decide).
- **UAVs** (K = ``n_uavs``, 1 or 2 in the benchmark): start q_I and end q_F at integer points of the area, each
  trip at least 0.4 L long (per-axis distance ``max(|dx|, |dy|)``, the paper's speed norm), starts and ends at least
  ``min_separation_m`` + 2 m apart; paper hardware (30 m altitude, 8 antennas, 40 dBm, array along x).
- **horizon**: N = ceil(D / (1 - s)) slots for the longest trip D, slack s ~ U[0.15, 0.4]: every UAV can reach q_F
  at V_max with 15-40 % of the episode to spare for detours (at least 2 slots).

Every drawn scenario also passes :func:`~marl_isac.config.scenario_from_dict` (the loader's checks: area,
reachability, separation and a separated plan to q_F for K > 1, target angles, link budget); a draw that fails any
rule is replaced by the next one (at most :data:`MAX_TRIES`, never reached for K <= 3, T, C <= 3; tested on 200
seeds). The beamformer is ``exact`` for one target and one CU (the oracles' and the study's choice), else
``crb_fast``; ``beamformer=`` chooses another.
"""

from __future__ import annotations

import copy
import functools
import math
from collections.abc import Iterable
from typing import Any

import numpy as np

from marl_isac.config import (
    MIN_TARGET_ANGLE_GAP,
    Scenario,
    read_toml,
    scenario_from_dict,
)
from marl_isac.errors import ConfigError
from marl_isac.physics.geometry import direction_cosine
from marl_isac.presets import resolve_preset

__all__ = ["AREA_M", "MAX_TRIES", "MIN_FEASIBLE_SHARE", "SLACK", "feasible_share", "random_scenario",
           "random_scenarios"]

#: side L of the square flight area, m: U{lo..hi}
AREA_M = (40, 70)
#: share of the horizon left after the longest trip at V_max: U[lo, hi]
SLACK = (0.15, 0.4)
#: the shortest trip, as a share of L (per-axis distance)
MIN_TRIP = 0.4
#: targets and CUs are drawn in [MARGIN L, (1 - MARGIN) L]^2
MARGIN = 0.1
#: the BS along its edge, as a share of L
BS_SPAN = (0.2, 0.8)
BS_HEIGHT_M = 10.0
GROUND_HEIGHT_M = 1.5
#: starts / ends of different UAVs at least min_separation_m plus this apart, m
SEPARATION_MARGIN_M = 2.0
#: the targets' angle rules with this factor on config.MIN_TARGET_ANGLE_GAP
ANGLE_MARGIN = 10.0
#: fading draws of the CU feasibility check, and the share of them in which the BS beam alone must serve every CU
FEASIBILITY_DRAWS = 256
MIN_FEASIBLE_SHARE = 0.9
#: draws tried before giving up (a RuntimeError)
MAX_TRIES = 200
#: tags the family in the seed sequence (another family would use another tag)
_FAMILY_TAG = 22


@functools.cache
def _paper_data() -> dict[str, Any]:
    return read_toml(resolve_preset("envs", "paper"))


def _base(n_uavs: int) -> dict[str, Any]:
    """The paper preset's data (radio, hardware, rewards, observation), to be given a geometry (a fresh copy)."""
    data = copy.deepcopy(_paper_data())
    uav = data["uav"][0]
    data["uav"] = [dict(uav) for _ in range(n_uavs)]
    return data


def _bs(rng: np.random.Generator, side: float) -> tuple[list[float], list[float]]:
    """The BS position (x, y, z) on a random edge and its array axis (along that edge)."""
    edge = int(rng.integers(4))
    along = float(rng.uniform(*BS_SPAN)) * side
    if edge in (0, 1):  # west / east edge, the array along y (the paper: x = 0, y = L / 2)
        return [0.0 if edge == 0 else side, round(along, 3), BS_HEIGHT_M], [0.0, 1.0, 0.0]
    return [round(along, 3), 0.0 if edge == 2 else side, BS_HEIGHT_M], [1.0, 0.0, 0.0]


def _ground_points(rng: np.random.Generator, side: float, n: int) -> np.ndarray:
    """n points (x, y, 1.5 m) uniform in the inner square, rounded to mm."""
    xy = rng.uniform(MARGIN * side, (1.0 - MARGIN) * side, size=(n, 2))
    return np.round(np.concatenate([xy, np.full((n, 1), GROUND_HEIGHT_M)], axis=1), 3)


def _angles_ok(bs: list[float], axis: list[float], targets: np.ndarray) -> bool:
    """Each target off the BS array axis, and every two apart in sin theta, by ANGLE_MARGIN x the loader's gap."""
    gap = ANGLE_MARGIN * MIN_TARGET_ANGLE_GAP
    sin = direction_cosine(np.asarray(bs), targets, np.asarray(axis))
    if np.any(np.sqrt(np.maximum(0.0, 1.0 - sin * sin)) < gap):
        return False
    return all(abs(sin[i] - sin[j]) >= gap for i in range(len(sin)) for j in range(i))


def _trips(rng: np.random.Generator, side: int, n_uavs: int, d_sep: float) -> tuple[np.ndarray, np.ndarray] | None:
    """Integer starts and ends (K, 2) with every trip >= MIN_TRIP L and starts / ends separated, or None."""
    starts = rng.integers(0, side + 1, size=(n_uavs, 2)).astype(float)
    ends = rng.integers(0, side + 1, size=(n_uavs, 2)).astype(float)
    if np.any(np.max(np.abs(ends - starts), axis=1) < MIN_TRIP * side):
        return None
    for pts in (starts, ends):
        for i in range(n_uavs):
            for j in range(i):
                if math.hypot(*(pts[i] - pts[j])) < d_sep + SEPARATION_MARGIN_M:
                    return None
    return starts, ends


def feasible_share(scenario: Scenario, draws: int = FEASIBILITY_DRAWS, seed: int = 0) -> float:
    """The share of ``draws`` BS-CU fading draws (``np.random.default_rng(seed)``) in which the BS's beam alone
    leaves every CU at or above gamma (:attr:`~marl_isac.scene.SlotOutcome.feasible`: the UAVs silent; the BS beam
    does not depend on where they are)."""
    from marl_isac.beamforming import make_beamformer
    from marl_isac.scene import Scene

    scene = Scene(scenario)
    scatter = scene.draw_scatter_slots([np.random.default_rng(seed)], draws)[0]  # (draws, C, M)
    pos = np.array([u.start_xyz_m for u in scenario.uavs])[None]  # (1, K, 3)
    out = scene.slot(np.broadcast_to(pos, (draws, *pos.shape[1:])), scatter, make_beamformer("off"))
    return float(np.mean(out.feasible))


def _draw(rng: np.random.Generator, n_uavs: int, n_targets: int, n_cus: int, beamformer: str,
          name: str) -> Scenario | None:
    """One attempt: a scenario that passes every rule of the module docstring, or None."""
    side = int(rng.integers(AREA_M[0], AREA_M[1] + 1))
    bs, axis = _bs(rng, float(side))
    targets = _ground_points(rng, side, n_targets)
    if not _angles_ok(bs, axis, targets):
        return None
    cus = _ground_points(rng, side, n_cus)
    data = _base(n_uavs)
    trips = _trips(rng, side, n_uavs, float(data["scenario"]["min_separation_m"]))
    if trips is None:
        return None
    starts, ends = trips
    slack = float(rng.uniform(*SLACK))
    scen = data["scenario"]
    reach = float(scen["v_max_mps"]) * float(scen["dt_s"])  # m per slot and axis
    longest = float(np.max(np.abs(ends - starts))) / reach
    n_slots = max(int(math.ceil(longest / (1.0 - slack) - 1e-9)), int(longest) + 2)
    scen.update(area_x_m=[0.0, float(side)], area_y_m=[0.0, float(side)], horizon_s=n_slots * float(scen["dt_s"]))
    data["name"] = name
    data["bs"].update(position_m=bs, array_axis=axis, beam="sensing")
    data["target"] = [{**data["target"][0], "position_m": t.tolist()} for t in targets]
    data["cu"] = [{"position_m": c.tolist()} for c in cus]
    for u, q0, q1 in zip(data["uav"], starts, ends, strict=True):
        u.update(start_m=q0.tolist(), end_m=q1.tolist())
    data.setdefault("beamformer", {})["kind"] = beamformer
    try:
        scenario = scenario_from_dict(data)
    except ConfigError:
        return None
    return scenario if feasible_share(scenario) >= MIN_FEASIBLE_SHARE else None


def random_scenario(seed: int, n_uavs: int = 1, n_targets: int = 1, n_cus: int = 1,
                    beamformer: str | None = None) -> Scenario:
    """The generated scenario of ``seed`` (module docstring), named ``random_k{K}_t{T}_c{C}_s{seed}``.

    Args:
        seed: an integer >= 0; the same seed (and counts) gives the same scenario.
        n_uavs, n_targets, n_cus: K, T, C (1 to 3 each).
        beamformer: the scenario's ``beamformer.kind``; None: ``exact`` for T = C = 1, else ``crb_fast``.

    Raises:
        ValueError: an argument out of range. RuntimeError: no valid draw in :data:`MAX_TRIES` (not seen).
    """
    for name, value, lo, hi in (("seed", seed, 0, 2**63 - 1), ("n_uavs", n_uavs, 1, 3), ("n_targets", n_targets, 1, 3),
                                ("n_cus", n_cus, 1, 3)):
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or not lo <= value <= hi:
            raise ValueError(f"{name} = {value!r}: must be an integer in [{lo}, {hi}]")
    kind = beamformer if beamformer is not None else ("exact" if n_targets == n_cus == 1 else "crb_fast")
    rng = np.random.default_rng(np.random.SeedSequence([_FAMILY_TAG, int(seed), n_uavs, n_targets, n_cus]))
    name = f"random_k{n_uavs}_t{n_targets}_c{n_cus}_s{seed}"
    for _ in range(MAX_TRIES):
        scenario = _draw(rng, int(n_uavs), int(n_targets), int(n_cus), kind, name)
        if scenario is not None:
            return scenario
    raise RuntimeError(f"random_scenario(seed={seed}): no valid scenario in {MAX_TRIES} draws")


def random_scenarios(seeds: Iterable[int], **kwargs: Any) -> list[Scenario]:
    """:func:`random_scenario` of every seed (same keyword arguments)."""
    return [random_scenario(s, **kwargs) for s in seeds]
