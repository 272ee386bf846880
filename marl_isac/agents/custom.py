"""``kind = "learner"``: an agent file that names a researcher's own :class:`~marl_isac.agents.learner.Learner`,
which ``marl-isac train`` then trains like the built-in ones (docs/extending.md).

The file names a factory by import path and gives its keyword arguments::

    kind = "learner"
    factory = "my_learner:make_learner"   # package.module:function, importable where the run runs
    [params]                              # optional: the factory's own keyword arguments (TOML values)
    step_size = 0.05

Loading the file checks the keys, the reference's form and that ``params`` are plain data (numbers, strings,
booleans, lists, tables: what ``run.json`` stores); it imports nothing. When a run starts the module is imported
(:mod:`marl_isac.agents.factories`) and the factory is called once per group as ::

    factory(obs_dim=..., act_dim=..., n_runs=..., n_agents=..., seed=..., state_dim=..., **params) -> Learner

(``n_agents`` agents share the learner, in each of ``n_runs`` runs; ``seed`` seeds its random streams, run r from
``(seed, r)``, :func:`~marl_isac.agents.replay.run_seed_sequence`). What it returns must satisfy the protocol and
the sizes asked for; a factory that raises, or returns something else, is one ConfigError naming ``factory``.
"""

from __future__ import annotations

import inspect
import json
import sys
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

from marl_isac.agents.factories import import_reference, parse_reference
from marl_isac.agents.learner import Learner
from marl_isac.config import Field, Table
from marl_isac.errors import ConfigError

__all__ = ["LEARNER_FIELDS", "LearnerSpec", "build_learner", "check_learner_factory"]

#: the declarations of a ``kind = "learner"`` agent file
LEARNER_FIELDS: dict[str, Field] = {
    "kind": Field("choice", "learner", choices=("learner",), why="the policy kind"),
    "factory": Field("string", hi=400, why="the learner factory 'package.module:function' (imported when a run "
                                           "starts)"),
    "params": Field("table", {}, why="the factory's keyword arguments"),
}
#: the keyword arguments every learner factory is called with (``params`` come on top)
FACTORY_ARGS = ("obs_dim", "act_dim", "n_runs", "n_agents", "seed", "state_dim")
_SIGNATURE = "(obs_dim=, act_dim=, n_runs=, n_agents=, seed=, state_dim=, **params) -> Learner"


@dataclass(frozen=True)
class LearnerSpec:
    """What a ``kind = "learner"`` agent file describes: the factory's import path and its keyword arguments."""

    factory: str
    params: dict[str, Any] = field(default_factory=dict)
    kind: str = "learner"

    @classmethod
    def from_mapping(cls, data: Any, path: str = "") -> LearnerSpec:
        """Read and check an agent file's content (at ``path`` in messages); nothing is imported.

        Raises:
            ConfigError: one line naming the field, the value and what is allowed.
        """
        table = Table(data, path, LEARNER_FIELDS)
        values = table.values()
        at = f"{path}." if path else ""
        parse_reference(f"{at}factory", values["factory"])
        params = dict(table.get("params"))
        bad = sorted(set(params) & set(FACTORY_ARGS))
        if bad:
            raise ConfigError(f"{at}params.{bad[0]}: the trainer passes it itself; the factory's own arguments "
                              f"may not be named {', '.join(FACTORY_ARGS)}")
        try:
            plain = json.loads(json.dumps(params, allow_nan=False)) == params
        except (TypeError, ValueError):
            plain = False
        if not plain:
            raise ConfigError(f"{at}params = {params!r}: must hold numbers, strings, booleans, lists and tables "
                              "only (no dates, NaN or infinity: a run stores its specs as JSON)")
        return cls(values["factory"], params)

    def to_dict(self) -> dict[str, Any]:
        """The file's content (what a run stores and rebuilds the spec from)."""
        return {"kind": self.kind, "factory": self.factory, "params": json.loads(json.dumps(self.params))}


def check_learner_factory(spec: LearnerSpec, import_modules: bool = True) -> None:
    """Resolve the factory ``spec`` names (its form always; with ``import_modules``, or when its module is already
    imported, the object: a Python function or class whose signature takes the trainer's arguments and
    ``params``), so that a bad one fails before any training.

    Raises:
        ConfigError: one line naming ``factory`` (or ``params`` for arguments the factory does not take).
    """
    module_name, _ = parse_reference("factory", spec.factory)
    if import_modules or module_name in sys.modules:
        _resolve(spec)


def _resolve(spec: LearnerSpec) -> Any:
    make = import_reference("factory", spec.factory, _SIGNATURE)
    try:
        inspect.signature(make).bind(**dict.fromkeys(FACTORY_ARGS, 1), **spec.params)
    except TypeError as exc:
        raise ConfigError(f"factory = {spec.factory!r}: does not take the trainer's arguments "
                          f"({', '.join(FACTORY_ARGS)}) and params {sorted(spec.params)}: {exc}") from None
    except ValueError:  # no signature to inspect (a C-implemented callable): left to the call
        pass
    return make


def build_learner(spec: Any, group: str, agents: Sequence[str], obs_dim: int, act_dim: int, n_runs: int,
                  seed: int, state_dim: int, device: str | None = None) -> Learner:
    """The learner ``spec`` (a :class:`LearnerSpec`) names for ``group`` (the entry of
    :data:`marl_isac.agents.spec.LEARNER_FACTORIES`), checked against the protocol and the sizes asked for.
    ``device`` (``train --device``) is for the built-in learners: a factory places its own tensors, so only
    ``None`` or ``"cpu"`` is accepted here.

    Raises:
        ConfigError: the factory cannot be resolved, raises, or returns something that is not such a learner; or
            ``device`` asks for a GPU.
    """
    assert isinstance(spec, LearnerSpec)
    if device not in (None, "cpu"):
        raise ConfigError(f"--agent {group}: --device {device} applies to the built-in learners (sac, masac); a "
                          f"kind = 'learner' factory ({spec.factory!r}) places its own tensors: leave --device out")
    make = _resolve(spec)
    where = f"--agent {group}: factory = {spec.factory!r}"
    args = dict(obs_dim=obs_dim, act_dim=act_dim, n_runs=n_runs, n_agents=len(agents), seed=seed,
                state_dim=state_dim)
    try:
        learner = make(**args, **spec.params)
    except ConfigError:
        raise
    except Exception as exc:
        raise ConfigError(f"{where}: the factory raised {type(exc).__name__}: {' '.join(str(exc).split())}"
                          ) from None
    if not isinstance(learner, Learner):
        missing = [m for m in _members() if not hasattr(learner, m)]
        raise ConfigError(f"{where}: returned {type(learner).__name__}, which is not a Learner (missing "
                          f"{', '.join(missing) or 'nothing named, but not a Learner'}; "
                          f"marl_isac.agents.learner.Learner)")
    got = {k: getattr(learner, k) for k in ("n_runs", "obs_dim", "act_dim")}
    want = {"n_runs": n_runs, "obs_dim": obs_dim, "act_dim": act_dim}
    if got != want:
        raise ConfigError(f"{where}: returned a learner with {got}, expected {want}")
    return learner


def _members() -> list[str]:
    """The members the :class:`Learner` protocol declares (attributes and methods)."""
    names: Mapping[str, Any] = {**getattr(Learner, "__annotations__", {}), **vars(Learner)}
    return sorted(n for n in names if not n.startswith("_"))
