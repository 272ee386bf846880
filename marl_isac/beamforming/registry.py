"""The beamformer registry: one list of names for the configuration, the CLI and the environment.

Each entry maps a name to a factory; what a beamformer needs from the environment (an agent-chosen AN power, the
largest numbers of targets and CUs it solves, random state reseeded per episode) is declared on the beamformer
itself (see :class:`~marl_isac.beamforming.base.Beamformer`), so nothing outside this module tests a name.
A researcher adds a beamformer with :func:`register` (before building environments that name it).
"""

from __future__ import annotations

import numbers
from collections.abc import Callable
from dataclasses import dataclass

from marl_isac.beamforming.base import WARM_STARTS, Beamformer, takes_warm_start

#: factory(n_randomizations, seed, objective) -> Beamformer
Factory = Callable[[int, int, str], Beamformer]


@dataclass(frozen=True)
class Entry:
    """A registered beamformer: its name, a one-line summary (CLI help), its factory, and the resource bound that
    configurations are checked against before anything is built (``max_antennas``: the largest L per UAV, with the
    reason as ``cost``; None for no bound beyond the general one)."""

    name: str
    summary: str
    build: Factory
    max_antennas: int | None = None
    cost: str = ""


_REGISTRY: dict[str, Entry] = {}


def register(name: str, summary: str, build: Factory, max_antennas: int | None = None, cost: str = "") -> None:
    """Add (or replace) the beamformer ``name``; ``build(n_randomizations, seed, objective)`` makes one instance."""
    if not name.isidentifier():
        raise ValueError(f"beamformer name {name!r}: must be an identifier (letters, digits, underscores)")
    _REGISTRY[name] = Entry(name, summary, build, max_antennas, cost)


def entry(name: str) -> Entry | None:
    """The registry entry of ``name`` (None if unknown)."""
    return _REGISTRY.get(name)


def beamformer_names() -> tuple[str, ...]:
    """The registered names, in registration order."""
    return tuple(_REGISTRY)


def describe() -> dict[str, str]:
    """Name -> one-line summary of every registered beamformer."""
    return {e.name: e.summary for e in _REGISTRY.values()}


#: N_gr of Algorithm 1 at most (resource bound: each Gaussian-randomisation candidate costs O(L^2) per UAV per slot);
#: the scenario field beamformer.n_randomizations has the same bound.
MAX_RANDOMIZATIONS = 10_000


def make_beamformer(
    kind: str,
    *,
    n_randomizations: int = 100,
    seed: int = 0,
    objective: str = "mean",
    warm_start: bool = True,
    warm_starts: str = "structured",
) -> Beamformer:
    """The beamformer named ``kind`` (see :func:`describe`); ``n_randomizations`` is N_gr of Algorithm 1 (1 ..
    :data:`MAX_RANDOMIZATIONS`), ``seed`` (an integer >= 0) seeds a stateful beamformer's generator,
    ``objective`` ("mean" | "max" | "sum" over the targets' CRBs) is what the CRB-aware ones (sdr, crb_fast)
    minimise, ``warm_start`` whether a warm-starting one (crb_fast) declares it and ``warm_starts``
    (:data:`~marl_isac.beamforming.base.WARM_STARTS`) what its warm solves add to the previous beams (each ignored
    by beamformers that do not use it).

    Raises:
        ValueError: an unknown kind, or ``n_randomizations`` / ``seed`` outside their ranges (named).
    """
    entry = _REGISTRY.get(kind)
    if entry is None:
        raise ValueError(f"beamformer = {kind!r}: unknown kind, must be one of {', '.join(_REGISTRY)}")
    if isinstance(n_randomizations, bool) or not isinstance(n_randomizations, numbers.Integral) or not (
            1 <= n_randomizations <= MAX_RANDOMIZATIONS):
        raise ValueError(f"n_randomizations = {n_randomizations!r}: must be an integer in [1, {MAX_RANDOMIZATIONS}] "
                         "(resource bound)")
    if isinstance(seed, bool) or not isinstance(seed, numbers.Integral) or seed < 0:
        raise ValueError(f"seed = {seed!r}: must be an integer >= 0")
    beamformer = entry.build(int(n_randomizations), int(seed), objective)
    if takes_warm_start(beamformer):
        if warm_starts not in WARM_STARTS:
            raise ValueError(f"warm_starts = {warm_starts!r}: unknown, must be one of {', '.join(WARM_STARTS)}")
        beamformer.warm_start, beamformer.warm_starts = bool(warm_start), warm_starts
    return beamformer


def _exact(n_randomizations: int, seed: int, objective: str) -> Beamformer:
    from marl_isac.beamforming.exact import ExactBeamformer

    return ExactBeamformer()


def _sdr(n_randomizations: int, seed: int, objective: str) -> Beamformer:
    from marl_isac.beamforming.sdr import SDRBeamformer  # lazy: cvxpy is slow to import

    return SDRBeamformer(n_randomizations=n_randomizations, seed=seed, objective=objective)


def _crb_fast(n_randomizations: int, seed: int, objective: str) -> Beamformer:
    from marl_isac.beamforming.crb_fast import CRBFastBeamformer

    return CRBFastBeamformer(objective=objective, seed=seed)


def _mrt(n_randomizations: int, seed: int, objective: str) -> Beamformer:
    from marl_isac.beamforming.mrt import MRTBeamformer

    return MRTBeamformer(agent_power=False)


def _mrt_power(n_randomizations: int, seed: int, objective: str) -> Beamformer:
    from marl_isac.beamforming.mrt import MRTBeamformer

    return MRTBeamformer(agent_power=True)


def _off(n_randomizations: int, seed: int, objective: str) -> Beamformer:
    from marl_isac.beamforming.mrt import OffBeamformer

    return OffBeamformer()


register("exact", "closed-form optimum of (12): one target, one CU, any number of UAVs", _exact)
register("sdr", "Algorithm 1: SDR (14) + Gaussian randomisation, any K, T, C (cvxpy/Clarabel)", _sdr,
         max_antennas=32, cost="the SDP has (L - 1)^2 real variables per UAV per slot and its solve grows ~L^5: "
                                "measured 8 ms, 71 ms and 2.6 s per slot at L = 8, 16, 32")
register("mrt", "benchmark 3: null-space MRT at the largest SINR-safe power", _mrt)
register("mrt_power", "benchmark 4: null-space MRT at the power the UAV agent chooses", _mrt_power)
register("off", "benchmark 1: the UAVs send no AN", _off)
register("crb_fast", "minimises the CRB objective in the reduced basis span{P a, P h}, batched numpy (any K, T, C)",
         _crb_fast)
