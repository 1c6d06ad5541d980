"""The layers of crispdrive point one way (docs/architecture.md "Layers"): a module imports only from its own
package or a package below it, and no packages import each other in a cycle. The test reads every module with `ast`
— module-level imports and the imports inside functions alike — so an import moved into a function to dodge a cycle
still counts."""

from __future__ import annotations

import ast
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PKG = ROOT / "crispdrive"

# Lowest first. A module of LAYERS[i] may import from LAYERS[j] only for j <= i. `agents` is crispdrive/agents.py
# (it registers the learned agent kinds with eval: it imports policy, baselines and deploy); `crispdrive` is the
# package's own __init__.py, the top (it imports sim to register the environments and agents to register the kinds).
LAYERS = ("core", "utils", "sim", "data", "world_model", "eval", "policy", "baselines", "deploy", "agents", "report",
          "experiments", "integrations", "cli", "crispdrive")
RANK = {name: i for i, name in enumerate(LAYERS)}
# Edges from a lower package to a higher one that are known and tolerated, each with its reason: none left.
ALLOWED_UPWARD: dict[tuple[str, str], str] = {}
# What core may import besides the standard library (it is the foundation: nothing of crispdrive, no torch at module
# level, so the ONNX runtime can use the style validator without torch).
CORE_THIRD_PARTY = {"numpy"}


def _module_name(path: Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _is_module(name: str) -> bool:
    p = ROOT.joinpath(*name.split("."))
    return p.with_suffix(".py").is_file() or (p / "__init__.py").is_file()


def _imports(path: Path):
    """(imported module, line, module level?) for every import in the file, relative imports resolved."""
    mod = _module_name(path)
    package = mod if path.name == "__init__.py" else mod.rpartition(".")[0]
    tree = ast.parse(path.read_text(), str(path))
    top_level = {id(n) for n in tree.body}
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                yield a.name, node.lineno, id(node) in top_level
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[:len(package.split(".")) - (node.level - 1)]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module
            for a in node.names:  # `from . import x` imports the module x when there is one
                sub = f"{target}.{a.name}"
                yield (sub if _is_module(sub) else target), node.lineno, id(node) in top_level


def _layer(module: str) -> str:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else "crispdrive"


def _files():
    return sorted(PKG.rglob("*.py"))


def _package_edges() -> dict[tuple[str, str], list[str]]:
    edges: dict[tuple[str, str], list[str]] = {}
    for f in _files():
        src = _layer(_module_name(f))
        for target, line, _ in _imports(f):
            if target == "crispdrive" or target.startswith("crispdrive."):
                dst = _layer(target)
                if dst != src:
                    edges.setdefault((src, dst), []).append(f"{f.relative_to(ROOT)}:{line} imports {target}")
    return edges


def test_every_package_has_a_layer():
    found = {_layer(_module_name(f)) for f in _files()}
    assert found - set(LAYERS) == set(), "place the new package in LAYERS (and docs/architecture.md)"
    assert set(LAYERS) - found == set(), "LAYERS names a package that no longer exists"


def test_no_import_points_up():
    bad = [f"{where} ({src} is below {dst})" for (src, dst), wheres in _package_edges().items()
           if RANK[dst] > RANK[src] and (src, dst) not in ALLOWED_UPWARD for where in wheres]
    assert not bad, "imports from a lower package to a higher one:\n" + "\n".join(bad)


def test_no_import_cycles_between_packages():
    graph: dict[str, set[str]] = {}
    for src, dst in _package_edges():
        graph.setdefault(src, set()).add(dst)
    state: dict[str, int] = {}  # 1 on the DFS stack, 2 done
    stack: list[str] = []

    def visit(n: str) -> list[str] | None:
        state[n] = 1
        stack.append(n)
        for m in sorted(graph.get(n, ())):
            if state.get(m) == 1:
                return stack[stack.index(m):] + [m]
            if m not in state and (cycle := visit(m)):
                return cycle
        stack.pop()
        state[n] = 2
        return None

    for n in sorted(graph):
        if n not in state and (cycle := visit(n)):
            pytest.fail("import cycle between packages: " + " -> ".join(cycle))


def _typing_only_lines(path: Path) -> set[int]:
    """Lines of the imports under `if TYPE_CHECKING:` (annotations only: never run)."""
    lines: set[int] = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
            lines |= {n.lineno for stmt in node.body for n in ast.walk(stmt)
                      if isinstance(n, (ast.Import, ast.ImportFrom))}
    return lines


def _module_graph() -> dict[str, dict[str, int]]:
    """module -> {imported crispdrive module: line}, module- and function-level imports alike, typing-only ones left
    out."""
    graph: dict[str, dict[str, int]] = {}
    for f in _files():
        src, skip = _module_name(f), _typing_only_lines(f)
        edges = graph.setdefault(src, {})
        for target, line, _ in _imports(f):
            if (target == "crispdrive" or target.startswith("crispdrive.")) and target != src and line not in skip:
                edges.setdefault(target, line)
    return graph


def test_no_import_cycles_between_modules():
    """Not even inside a package: two modules that need each other are one concept in two files, or a third module
    is missing below both (an import moved into a function still counts)."""
    graph = _module_graph()
    state: dict[str, int] = {}
    stack: list[str] = []
    cycles: list[str] = []

    def visit(n: str) -> None:
        state[n] = 1
        stack.append(n)
        for m in sorted(graph.get(n, {})):
            if m not in graph:
                continue
            if state.get(m) == 1:
                loop = stack[stack.index(m):] + [m]
                cycles.append(" -> ".join(f"{a} (line {graph[a][b]})" for a, b in zip(loop, loop[1:])) + f" -> {m}")
            elif m not in state:
                visit(m)
        stack.pop()
        state[n] = 2

    for n in sorted(graph):
        if n not in state:
            visit(n)
    assert not cycles, "import cycles between modules:\n" + "\n".join(cycles)


def test_the_module_check_sees_a_cycle(tmp_path):
    """The cycle check could pass by seeing nothing: two modules importing each other (one inside a function)."""
    pkg = tmp_path / "crispdrive" / "toy"
    pkg.mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "a.py").write_text("from . import b\n")
    (pkg / "b.py").write_text("from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from . import c\n"
                              "def f():\n    from .a import x\n")
    (pkg / "c.py").write_text("from .b import f\n")
    global ROOT
    saved, ROOT = ROOT, tmp_path
    try:
        found = {(_module_name(f), t) for f in sorted(pkg.glob("*.py")) for t, line, _ in _imports(f)
                 if line not in _typing_only_lines(f)}
    finally:
        ROOT = saved
    assert ("crispdrive.toy.a", "crispdrive.toy.b") in found and ("crispdrive.toy.b", "crispdrive.toy.a") in found
    assert ("crispdrive.toy.b", "crispdrive.toy.c") not in found  # typing-only: not an edge
    assert ("crispdrive.toy.c", "crispdrive.toy.b") in found


def test_core_imports_only_the_standard_library_and_numpy():
    bad = []
    for f in sorted((PKG / "core").rglob("*.py")):
        for target, line, module_level in _imports(f):
            top = target.split(".")[0]
            if target.startswith("crispdrive.core") or top in sys.stdlib_module_names or top in CORE_THIRD_PARTY:
                continue
            if top == "torch" and not module_level:
                continue  # torch only inside a function: importing core never loads it
            bad.append(f"{f.relative_to(ROOT)}:{line} imports {target}")
    assert not bad, "crispdrive.core is the foundation:\n" + "\n".join(bad)


def test_the_walker_sees_function_level_and_relative_imports(tmp_path, monkeypatch):
    """The checks above could pass by seeing nothing: the walker resolves a relative import inside a function."""
    src = PKG / "eval" / "agents.py"
    found = {(t, top) for t, _, top in _imports(src)}
    assert ("crispdrive.core.agent", True) in found  # from ..core.agent import ... at module level
    assert any(t == "crispdrive.sim.expert" and not top for t, top in found)  # inside ExpertAgent.__init__
    edges = _package_edges()
    assert ("policy", "eval") in edges and ("agents", "policy") in edges
