"""The package layout is the architecture (docs/architecture.md): imports point one way, from the entry points
down to the maths, with no circle between modules; pdr_learn imports pdr_core, never the other way; and nothing
outside the commands (pdr_learn, benchmarks, scripts, examples) imports the command module pdr_core.cli: they call
the pipeline."""

from __future__ import annotations

import ast
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]

# lower layers first; a module may import its own layer and those below it
LAYERS = [
    {"errors", "config", "strict_json", "about"},
    {"filter"},
    {"model"},
    {"evaluation"},
    {"io", "sim"},
    {"pipeline"},
    {"cli", "clikit", "demo"},
]

# the code beside pdr_core that uses it as a library
USERS = ("pdr_learn", "benchmarks", "scripts", "examples")


def _module_name(path: Path) -> str:
    name = ".".join(path.relative_to(REPO).with_suffix("").parts)
    return name[: -len(".__init__")] if name.endswith(".__init__") else name


def _imports(path: Path) -> set[str]:
    """Every pdr_core / pdr_learn module named by an import anywhere in the file (function-level ones too)."""
    out: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module and node.module.split(".")[0] in ("pdr_core", "pdr_learn"):
            out.add(node.module)
            out.update(f"{node.module}.{a.name}" for a in node.names)
        elif isinstance(node, ast.Import):
            out.update(a.name for a in node.names if a.name.split(".")[0] in ("pdr_core", "pdr_learn"))
    return out


def _graph(package: str) -> dict[str, set[str]]:
    files = sorted((REPO / package).rglob("*.py"))
    mods = {_module_name(f): f for f in files}
    return {m: {d for d in _imports(f) if d in mods and d != m} for m, f in mods.items()}


def _layer(mod: str) -> int:
    part = mod.split(".")[1] if "." in mod else ""
    for i, names in enumerate(LAYERS):
        if part in names:
            return i
    raise AssertionError(f"{mod} belongs to no layer of tests/test_layers.py: add its package there and to docs/architecture.md")


def _find_circle(graph: dict[str, set[str]]) -> list[str] | None:
    """One import circle of ``graph`` (as a path that ends where it starts), or None."""
    state: dict[str, int] = {}

    def visit(m: str, path: list[str]) -> list[str] | None:
        state[m] = 1
        for d in sorted(graph.get(m, ())):
            if state.get(d) == 1:
                return path[path.index(d):] + [d]
            if d not in state:
                found = visit(d, path + [d])
                if found:
                    return found
        state[m] = 2
        return None

    for m in sorted(graph):
        if m not in state:
            found = visit(m, [m])
            if found:
                return found
    return None


def _upward(graph: dict[str, set[str]]) -> list[str]:
    return [f"{m} imports {d}" for m, deps in graph.items() if m != "pdr_core" for d in deps if d != "pdr_core" and _layer(d) > _layer(m)]


def test_pdr_core_has_no_import_circle():
    assert _find_circle(_graph("pdr_core")) is None, " -> ".join(_find_circle(_graph("pdr_core")))


def test_imports_point_down_the_layers():
    bad = _upward(_graph("pdr_core"))
    assert not bad, bad


def test_pdr_core_never_imports_pdr_learn():
    for f in sorted((REPO / "pdr_core").rglob("*.py")):
        assert not any(d.startswith("pdr_learn") for d in _imports(f)), f


def _reaches_the_commands(path: Path) -> list[str]:
    return sorted(d for d in _imports(path) if d == "pdr_core.cli" or d.startswith("pdr_core.cli."))


def test_no_user_of_the_package_imports_the_command_module():
    files = [f for pkg in USERS for f in sorted((REPO / pkg).rglob("*.py"))]
    assert any(f.parts[-2] == "benchmarks" for f in files) and any(f.parts[-2] == "scripts" for f in files)
    bad = {str(f.relative_to(REPO)): d for f in files if (d := _reaches_the_commands(f))}
    assert not bad, bad


# what the research scripts may take from the trainer module: its configuration and its entry point (the training
# examples and what is measured on them are pdr_learn.examples)
TRAINER_PUBLIC = {"pdr_learn.velocity_train.VelocityTrainConfig", "pdr_learn.velocity_train.train_velocity"}


def _private_names(path: Path) -> list[str]:
    """The package's private names (``_x``) a file imports, and the trainer's internals (beyond TRAINER_PUBLIC)."""
    bad = []
    for d in sorted(_imports(path)):
        if any(part.startswith("_") and part != "__init__" for part in d.split(".")):
            bad.append(d)
        elif d.startswith("pdr_learn.velocity_train.") and d not in TRAINER_PUBLIC:
            bad.append(d)
    return bad


def test_the_research_scripts_use_the_public_surface():
    files = sorted((REPO / "scripts").rglob("*.py"))
    assert len(files) >= 5
    bad = {str(f.relative_to(REPO)): d for f in files if (d := _private_names(f))}
    assert not bad, bad


def test_pdr_learn_imports_pdr_core_and_has_no_import_circle():
    graph = _graph("pdr_learn")
    assert _find_circle(graph) is None, " -> ".join(_find_circle(graph))
    assert any(d.startswith("pdr_core.") for f in sorted((REPO / "pdr_learn").rglob("*.py")) for d in _imports(f))


def test_the_checks_see_a_circle_and_an_upward_import(tmp_path):
    """The checks above would fail on a real circle or an upward import (they are not vacuous)."""
    circle = {"pdr_core.filter.a": {"pdr_core.filter.b"}, "pdr_core.filter.b": {"pdr_core.filter.c"}, "pdr_core.filter.c": {"pdr_core.filter.a"}}
    assert _find_circle(circle) == ["pdr_core.filter.a", "pdr_core.filter.b", "pdr_core.filter.c", "pdr_core.filter.a"]
    assert _find_circle({"pdr_core.filter.a": {"pdr_core.filter.b"}, "pdr_core.filter.b": set()}) is None
    assert _upward({"pdr_core.filter.loop": {"pdr_core.model.velocity"}}) == ["pdr_core.filter.loop imports pdr_core.model.velocity"]
    assert _upward({"pdr_core.pipeline.run": {"pdr_core.filter.loop"}}) == []
    f = tmp_path / "m.py"
    f.write_text("def g():\n    from pdr_core.pipeline.run import run_sequences\n")
    assert "pdr_core.pipeline.run" in _imports(f)
    f.write_text("from pdr_core import cli\nfrom pdr_core.clikit import Command\n")
    assert _reaches_the_commands(f) == ["pdr_core.cli"]
