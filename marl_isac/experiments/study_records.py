"""The records of a study: a validated study file (:class:`Study`, its :class:`Setting` s, :class:`Method` s and
:class:`Budget`) and the numbers of a finished one (:class:`StudyResult`).

:mod:`marl_isac.experiments.study` reads study files into these records and runs them;
:mod:`marl_isac.experiments.study_report` writes the report from a :class:`StudyResult`. Both import this module,
neither imports the other's internals through it, so the runner can import the report without a cycle.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

#: K = 0: the UAVs of the K = 1 fleet fly but send nothing (no AN), the BS senses alone.
SILENT_BEAMFORMER = "off"

class BsVariant(NamedTuple):
    """How the BS acts in a learned method's variant: the suffixes of the variant's name and label, the scenario
    overrides it needs, the BS's agent spec (None: the study's ``bs_spec``, which learns) and, for a variant that
    trains nothing of its own, the variant whose trained UAVs it flies (None: it trains its own)."""

    suffix: str
    label: str
    overrides: dict[str, Any]
    spec: str | None
    flies: str | None = None

    @property
    def learns(self) -> bool:
        """Whether the BS learns in this variant (it then uses the study's ``bs_spec``)."""
        return self.spec is None


#: BS variant -> how the BS acts: its fixed beam; learned (the residual leak toward the CUs and, with several
#: targets, the split of its sensing beam, bs.beam = "leak", 0 = the fixed beam, UAVs and BS trained together);
#: learned after the UAVs (the same BS learner, trained beside the "fixed" row's trained UAV policies, which fly
#: frozen: a best response of the BS to them, as one round of the best-response DP); the per-slot BS oracle (the
#: best leak / split of every slot, searched, bs.beam = "oracle") beside the UAVs trained with the fixed beam. The
#: last two fly the same UAV policies as the "fixed" row, so their rows differ from it by the BS beam alone; the
#: oracle is the reference for what learning the BS can gain (and no training run searches the beam in every slot)
BS_VARIANTS: dict[str, BsVariant] = {
    "fixed": BsVariant("", "", {}, "bs_fixed"),
    "learned": BsVariant("+bs", ", learned BS", {"bs.beam": "leak"}, None),
    "learned_after": BsVariant("+bs_after", ", BS learned after the UAVs", {"bs.beam": "leak"}, None, flies="fixed"),
    "oracle": BsVariant("+bs_oracle", ", per-slot BS oracle", {"bs.beam": "oracle"}, "bs_oracle", flies="fixed"),
}


@dataclass(frozen=True)
class Setting:
    """A base scenario (TOML-terms dict, ``set`` applied) and the UAVs' (start, end) points per K (m)."""

    name: str
    title: str
    base: dict[str, Any]
    fleets: dict[int, tuple[tuple[tuple[float, float], tuple[float, float]], ...]]
    episodes: int | None = None  # the learners' training episodes here (None: the study's)
    oracle: dict[str, Any] = field(default_factory=dict)  # the oracle budget keys that differ here
    warmup_steps: int | None = None  # the learners' warm-up here (None: the study's)

    def scenario(self, k: int) -> dict[str, Any]:
        """The scenario of K UAVs as data: uav[0]'s hardware at each declared start/end; K = 0 is the K = 1 fleet
        with the beamformer ``off`` (the BS alone)."""
        fleet = self.fleets[max(k, 1)]
        template = self.base["uav"][0]
        d = dict(self.base)
        d["uav"] = [{**template, "start_m": list(s), "end_m": list(e)} for s, e in fleet]
        if k == 0:
            d["beamformer"] = {**d["beamformer"], "kind": SILENT_BEAMFORMER}
        d["name"] = f"{self.base['name']}_k{k}"
        return d


@dataclass(frozen=True)
class Method:
    """A declared method: its name, label, kind and (learned kinds) the UAV spec, grouping, BS variants, or (other
    kinds) the values of the kind's own keys."""

    name: str
    label: str
    kind: str
    uav: str | None = None
    grouping: str | None = None
    bs: tuple[str, ...] = ("fixed",)
    uavs: dict[str, tuple[int, ...]] = field(default_factory=dict)
    #: a non-learning kind's own keys (``MethodKind.keys``) as the file gives them
    params: dict[str, Any] = field(default_factory=dict)

    def runs_at(self, k: int, setting: str) -> bool:
        """Whether the method runs with K UAVs in ``setting`` (K >= 1; ``uavs`` restricts it to the K given for that
        setting, or for every setting under the key ``"*"``; default every K)."""
        allowed = self.uavs.get(setting, self.uavs.get("*"))
        return k >= 1 and (allowed is None or k in allowed)

    def variants(self) -> list[Variant]:
        """One variant per BS variant (a scripted method has the fixed BS only)."""
        return [Variant(self, b) for b in self.bs]


@dataclass(frozen=True)
class Variant:
    """A method with one BS variant: the unit of a row of the results."""

    method: Method
    bs: str

    @property
    def name(self) -> str:
        return self.method.name + BS_VARIANTS[self.bs].suffix

    @property
    def label(self) -> str:
        return self.method.label + BS_VARIANTS[self.bs].label


@dataclass(frozen=True)
class Budget:
    """Training and evaluation budget (``--quick`` replaces any of it)."""

    seeds: int
    episodes: int
    warmup_steps: int
    eval_episodes: int
    spacing: float
    n_fading: int
    max_sweeps: int
    #: the hover points' search lattice (m): every point of the oracle lattice at a multiple of it from q_I
    #: (None: the oracle lattice itself)
    hover_spacing: float | None = None
    #: the best-response DP searches within this distance (m, per axis) of each UAV's current path (None: every
    #: reachable cell; ``oracle_multi.best_response_oracle``)
    window_m: float | None = None


@dataclass(frozen=True)
class Study:
    """A validated study file."""

    name: str
    source: Path
    uav_counts: tuple[int, ...]
    seed: int
    bs_spec: str
    record: tuple[str, int] | None
    budget: Budget
    settings: tuple[Setting, ...]
    methods: tuple[Method, ...]

    def variants(self) -> list[Variant]:
        return [v for m in self.methods for v in m.variants()]


#: the K = 0 row: the BS alone (silent UAVs on their straight lines)
BS_ONLY = "bs_only"
BS_ONLY_VARIANT = Variant(Method(BS_ONLY, "BS alone (K = 0)", "straight_line"), "fixed")


@dataclass
class StudyResult:
    """The numbers of a finished study: per (setting, K, variant) the task's value (see the task functions)."""

    study: Study
    values: dict[tuple[str, int, str], dict[str, Any]]
    wall_s: dict[tuple[str, int, str], float] = field(default_factory=dict)

    def crb(self, setting: str, k: int, variant: str) -> list[float] | None:
        """Per-seed objective (rad^2) of a row, None where the study has no such row."""
        v = self.values.get((setting, k, variant))
        return None if v is None else list(v["crb"])


def best_learned(res: StudyResult, setting: str, k: int, own_run: bool = False, fixed_bs: bool = False
                 ) -> str | None:
    """The learned variant with the lowest mean objective at (setting, K), None if none ran there; with
    ``own_run``, among the variants that train in a run directory of their own (not a BS variant that ``flies``
    another variant's UAVs); with ``fixed_bs``, among those with the BS on its fixed beam (the beam the
    best-response DP plans with)."""
    variants = {v.name: v for v in res.study.variants()}

    def allowed(name: str) -> bool:
        v = variants.get(name)
        return v is None or ((not own_run or BS_VARIANTS[v.bs].flies is None) and (not fixed_bs or v.bs == "fixed"))

    cands = [(float(np.mean(v["crb"])), key[2]) for key, v in res.values.items()
             if key[0] == setting and key[1] == k and "curves" in v and allowed(key[2])]
    return min(cands)[1] if cands else None


__all__: Sequence[str] = ["BS_ONLY", "BS_ONLY_VARIANT", "BS_VARIANTS", "SILENT_BEAMFORMER", "Budget", "BsVariant",
                          "Method", "Setting", "Study", "StudyResult", "Variant", "best_learned"]
