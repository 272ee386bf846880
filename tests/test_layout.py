"""The package's two layers (docs/design.md §1): the library never imports the applications, no two modules import
each other (directly or around a longer loop), and the old module paths of the applications still import.

The import graph is read from the source with ``ast``: every ``import`` statement of every module under
``marl_isac/``, at the top or inside a function (a deferred import is still a dependency). Importing
``a.b.c`` runs the ``__init__`` of ``a`` and ``a.b`` first, so an import is also an edge to each package above the
module it names (except the importer's own packages, which are already imported).
"""

from __future__ import annotations

import ast
import functools
import importlib
import subprocess
import sys
from collections.abc import Mapping, Set
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PACKAGE = REPO / "marl_isac"

#: the application layer: the command line and the experiments package (Sec. IV, the study, sweep files, the sweep
#: engine), and the old module paths of the applications, which are the new modules under their former names
APPLICATIONS = ("marl_isac.cli", "marl_isac.experiments")
OLD_PATHS = {"marl_isac.study": "marl_isac.experiments.study",
             "marl_isac.study_report": "marl_isac.experiments.study_report",
             "marl_isac.sweep": "marl_isac.experiments.sweep",
             "marl_isac.sweepfile": "marl_isac.experiments.sweepfile"}
#: old paths inside the library (the safety filter moved out of envs/, below config)
LIBRARY_OLD_PATHS = {"marl_isac.envs.safety": "marl_isac.safety"}


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(REPO).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _modules() -> dict[str, Path]:
    return {_module_name(p): p for p in sorted(PACKAGE.rglob("*.py"))}


def _named(module: str, node: ast.Import | ast.ImportFrom, is_package: bool) -> list[str]:
    """The dotted names an import statement of ``module`` may load (``from X import y``: X and X.y)."""
    if isinstance(node, ast.Import):
        return [a.name for a in node.names]
    if node.level:  # relative: resolved against the importer's package
        base = module.split(".") if is_package else module.split(".")[:-1]
        base = base[: len(base) - node.level + 1]
        prefix = ".".join(base + ([node.module] if node.module else []))
    else:
        prefix = node.module or ""
    return [prefix] + [f"{prefix}.{a.name}" for a in node.names]


@functools.cache
def import_graph() -> dict[str, frozenset[str]]:
    """Module -> the package modules its import statements load (with the packages above them); read once."""
    mods = _modules()
    graph: dict[str, frozenset[str]] = {}
    for name, path in mods.items():
        deps: set[str] = set()
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if not isinstance(node, (ast.Import, ast.ImportFrom)):
                continue
            for target in _named(name, node, path.name == "__init__.py"):
                parts = target.split(".")
                for i in range(1, len(parts) + 1):
                    dep = ".".join(parts[:i])
                    if dep in mods and dep != name and not name.startswith(dep + "."):
                        deps.add(dep)
        graph[name] = frozenset(deps)
    return graph


def _is_application(module: str) -> bool:
    return module in OLD_PATHS or any(module == a or module.startswith(a + ".") for a in APPLICATIONS)


def _cycles(graph: Mapping[str, Set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan), each sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                found.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return found


def test_the_graph_sees_deferred_and_package_imports() -> None:
    """The reader finds what the tests below rely on: an import inside a function, and the package a submodule
    import runs (the CLI imports the Trainer only inside its commands)."""
    graph = import_graph()
    assert "marl_isac.train" in graph["marl_isac.cli"]
    assert {"marl_isac.envs", "marl_isac.envs.vector"} <= graph["marl_isac.train"]
    assert "marl_isac.beamforming" in graph["marl_isac.scene"]  # from marl_isac.beamforming.base import ...


def test_library_never_imports_the_applications() -> None:
    graph = import_graph()
    bad = sorted(f"{m} -> {d}" for m, deps in graph.items() if not _is_application(m)
                 for d in deps if _is_application(d))
    assert not bad, bad


def test_no_import_cycles() -> None:
    cycles = _cycles(import_graph())
    assert not cycles, cycles


def test_cycle_finder_finds_a_loop() -> None:
    """The check above can fail: a loop of three and a pair are found, a chain is not."""
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"e"}, "e": {"d"}, "f": {"a"}}
    assert _cycles(graph) == [["a", "b", "c"], ["d", "e"]]


@pytest.mark.parametrize("old", sorted(OLD_PATHS | LIBRARY_OLD_PATHS))
def test_old_module_paths_are_the_new_modules(old: str) -> None:
    """``import marl_isac.study`` (and the rest) gives the moved module itself: every name, private ones too."""
    new = importlib.import_module((OLD_PATHS | LIBRARY_OLD_PATHS)[old])
    assert importlib.import_module(old) is new


def test_old_experiments_module_names() -> None:
    """``marl_isac.experiments`` was the Sec. IV module: its names are still there, the reproduction's own."""
    import marl_isac.experiments as old
    from marl_isac.experiments import reproduction

    public = [n for n in vars(reproduction) if not n.startswith("_")
              and getattr(vars(reproduction)[n], "__module__", None) == reproduction.__name__]
    assert {"reproduce", "ReproduceConfig", "scripted_task", "record_reproduction"} <= set(public)
    for name in [*public, "METHOD_ORDER", "EVAL_SEED"]:
        assert getattr(old, name) is getattr(reproduction, name), name


@pytest.mark.slow  # a fresh interpreter importing torch, cvxpy, rerun and matplotlib: 6-17 s
def test_importing_the_library_loads_no_application() -> None:
    """At run time too (an import the source does not spell out, ``importlib.import_module``, would show here): a
    fresh interpreter that imports every library module has no application module loaded."""
    library = sorted(m for m in _modules() if not _is_application(m) and not m.endswith(".benchmarl"))
    code = ("import importlib, sys\n"
            f"for m in {library!r}:\n"
            "    importlib.import_module(m)\n"
            "print(sorted(m for m in sys.modules if m.startswith(('marl_isac.experiments', 'marl_isac.cli'))))\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=REPO)
    assert out.stdout.strip() == "[]", out.stdout


def test_stored_trial_results_keep_their_keys() -> None:
    """A sweep store written before the move still resumes: a task's key (the file name of its stored result) is
    the one the old module path gave (these hashes were computed by the code before the move)."""
    from marl_isac.experiments.reproduction import scripted_task
    from marl_isac.experiments.study import straight_task
    from marl_isac.experiments.sweep import Task
    from marl_isac.experiments.sweepfile import run_trial

    kw = {"scenario": {"name": "x"}, "seeds": 1, "eval_episodes": 2}
    assert Task(straight_task, kw).key() == "d8fce2da0287f7e7408e"
    assert Task(scripted_task, {"a": 1}).key() == "e99e9b8a803df08bd527"
    assert Task(run_trial, {"a": 1}).key() == "1f07f56bfd2d1fad9b92"
    assert Task(run_trial, {"a": 2}).key() != "1f07f56bfd2d1fad9b92"


def test_the_sweep_engine_imports_light() -> None:
    """The Ray watchdog process imports the sweep engine alone: the package above it must not pull in the
    reproduction (config, physics, numpy), as the engine did not before it moved."""
    code = ("import sys, marl_isac.experiments.sweep\n"
            "print(sorted(m for m in sys.modules if m.startswith('marl_isac') or m == 'numpy'))\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=REPO)
    assert out.stdout.split() == ["['marl_isac',", "'marl_isac.experiments',", "'marl_isac.experiments.sweep',",
                                  "'marl_isac.limits']"], out.stdout
