"""The package's layers as its imports show them: no import cycle between the modules of
``flamecli`` and ``flamecli_plugins`` (issue 12).  Every import counts, wherever it stands:
at the top, inside a function (a lazy import), under ``if TYPE_CHECKING:``.  The files are
read with :mod:`ast`, never imported, so a cycle that only a late import would close is
still seen."""
from __future__ import annotations

import ast
from functools import cache
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
#: import name -> the folder it is installed from (pyproject.toml's package-dir)
PACKAGES = {"flamecli": ROOT / "flamecli", "flamecli_plugins": ROOT / "plugins"}
#: the serve layer runs ``flame`` commands as processes and never imports the command line
LOWER_THAN_CLI = ("flamecli.serve", "flamecli.runs", "flamecli.lab", "flamecli.render", "flamecli.config",
                  "flamecli.sph", "flamecli.export", "flamecli.solver", "flamecli.metrics", "flamecli.io",
                  "flamecli.interfaces", "flamecli.plugins", "flamecli.recording", "flamecli_plugins")


def module_files() -> dict[str, Path]:
    """Every module of the two packages by its dotted name (a package by its own name)."""
    found = {}
    for package, folder in PACKAGES.items():
        for path in sorted(folder.rglob("*.py")):
            parts = [package, *path.relative_to(folder).with_suffix("").parts]
            if parts[-1] == "__init__":
                parts.pop()
            found[".".join(parts)] = path
    return found


def imports_of(name: str, path: Path, modules: dict[str, Path]) -> set[str]:
    """The package modules ``name`` imports anywhere in its file.  ``from A import b`` is an
    import of ``A.b`` where that is a module, else of ``A``."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    targets: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"), filename=str(path))):
        if isinstance(node, ast.Import):
            targets.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[:len(package.split(".")) - (node.level - 1)]
                source = ".".join(base + ([node.module] if node.module else []))
            else:
                source = node.module or ""
            for alias in node.names:
                sub = f"{source}.{alias.name}"
                targets.add(sub if sub in modules else source)
    return {t for t in targets if t in modules and t != name}


@cache
def import_graph() -> dict[str, set[str]]:
    modules = module_files()
    return {name: imports_of(name, path, modules) for name, path in modules.items()}


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One cycle of ``graph`` as ``[a, b, ..., a]``, or None (depth-first, three colours)."""
    state: dict[str, int] = {}  # 1: on the current path, 2: finished
    path: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = 1
        path.append(node)
        for nxt in sorted(graph[node]):
            if state.get(nxt) == 1:
                return path[path.index(nxt):] + [nxt]
            if nxt not in state:
                cycle = visit(nxt)
                if cycle:
                    return cycle
        path.pop()
        state[node] = 2
        return None

    for start in sorted(graph):
        if start not in state:
            cycle = visit(start)
            if cycle:
                return cycle
    return None


def test_the_reader_sees_function_local_and_relative_imports(tmp_path):
    """The graph's own check, on a made-up package: a lazy import closes the cycle."""
    (tmp_path / "a.py").write_text("from . import b\n")
    (tmp_path / "b.py").write_text("def f():\n    from .a import g\n")
    modules = {"p.a": tmp_path / "a.py", "p.b": tmp_path / "b.py"}
    graph = {name: imports_of(name, path, modules) for name, path in modules.items()}
    assert graph == {"p.a": {"p.b"}, "p.b": {"p.a"}}
    assert find_cycle(graph) == ["p.a", "p.b", "p.a"]


def test_the_graph_knows_the_modules():
    graph = import_graph()
    assert "flamecli.cli.flame" in graph and "flamecli.serve.worker" in graph
    assert "flamecli_plugins.neighbours.grid" in graph
    assert "flamecli.serve.app" in graph["flamecli.cli.serve"]  # `flame serve` starts the service


def test_no_import_cycle_between_the_package_modules():
    cycle = find_cycle(import_graph())
    assert cycle is None, "import cycle: " + " -> ".join(cycle)


@pytest.mark.parametrize("lower", LOWER_THAN_CLI)
def test_no_layer_below_the_cli_imports_it(lower):
    graph = import_graph()
    offenders = {f"{name} -> {target}" for name, targets in graph.items()
                 if name == lower or name.startswith(lower + ".")
                 for target in targets if target.startswith("flamecli.cli")}
    assert not offenders, sorted(offenders)
