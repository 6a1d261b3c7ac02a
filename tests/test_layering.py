"""The package layering (docs/ARCHITECTURE.md), checked on the import graph.

The graph is built with ``ast`` over the first-party packages: one node per module, an
edge for every import that runs (module level or inside a function; imports under
``if TYPE_CHECKING:`` only for the layering rules, never for cycles, since they do not
run). ``from package import name`` is an edge to ``package.name`` when that is a
module, else to ``package``. Importing a module also runs its packages' ``__init__``:
an import of ``a.b.c`` is an edge to ``a.b`` and ``a`` too, except from inside them
(a module's own packages are initialised before it runs).
"""

from __future__ import annotations

import ast
import sys
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("firmware_protocol", "rigspec", "drivers", "grainctl", "bench")


@dataclass(frozen=True)
class Edge:
    source: str
    target: str
    line: int
    runs: bool  # False: under ``if TYPE_CHECKING:``


def _modules() -> dict[str, Path]:
    mods: dict[str, Path] = {}
    for pkg in PACKAGES:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            parts = list(path.relative_to(ROOT).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts.pop()
            mods[".".join(parts)] = path
    return mods


MODULES = _modules()


def _owner(name: str) -> str | None:
    """The first-party module that ``name`` (dotted) lives in, or None."""
    while name and name not in MODULES:
        name = name.rpartition(".")[0]
    return name or None


class _Imports(ast.NodeVisitor):
    def __init__(self, module: str, is_package: bool) -> None:
        self.module = module
        self.package = module if is_package else module.rpartition(".")[0]
        self.typing_only = 0
        self.edges: list[Edge] = []
        self.external: set[str] = set()  # top-level names of other distributions

    def visit_If(self, node: ast.If) -> None:
        if "TYPE_CHECKING" in ast.unparse(node.test):
            self.typing_only += 1
            for child in node.body:
                self.visit(child)
            self.typing_only -= 1
            for child in node.orelse:
                self.visit(child)
            return
        self.generic_visit(node)

    def _add(self, name: str, line: int) -> None:
        owner = _owner(name)
        if owner is None:
            self.external.add(name.split(".")[0])
        elif owner != self.module:
            self.edges.append(Edge(self.module, owner, line, not self.typing_only))
            package = owner.rpartition(".")[0]
            while package:
                inside = self.module == package or self.module.startswith(package + ".")
                if package in MODULES and not inside:
                    self.edges.append(Edge(self.module, package, line, not self.typing_only))
                package = package.rpartition(".")[0]

    def visit_Import(self, node: ast.Import) -> None:
        for alias in node.names:
            self._add(alias.name, node.lineno)

    def visit_ImportFrom(self, node: ast.ImportFrom) -> None:
        if node.level:
            base = self.package.split(".")
            base = base[: len(base) - (node.level - 1)]
            module = ".".join(base + ([node.module] if node.module else []))
        else:
            module = node.module or ""
        for alias in node.names:
            full = f"{module}.{alias.name}"
            self._add(full if full in MODULES else module, node.lineno)


def _graph() -> tuple[list[Edge], dict[str, set[str]]]:
    edges: list[Edge] = []
    external: dict[str, set[str]] = {}
    for module, path in MODULES.items():
        visitor = _Imports(module, path.name == "__init__.py")
        visitor.visit(ast.parse(path.read_text(encoding="utf-8"), str(path)))
        edges += visitor.edges
        external[module] = visitor.external
    return edges, external


EDGES, EXTERNAL = _graph()


def _package(module: str) -> str:
    return module.split(".")[0]


def _where(e: Edge) -> str:
    return f"{MODULES[e.source].relative_to(ROOT)}:{e.line} imports {e.target}"


def _cycles(edges: list[Edge]) -> list[list[str]]:
    """Strongly connected components of more than one module (Tarjan, iterative)."""
    succ: dict[str, list[str]] = {m: [] for m in MODULES}
    for e in edges:
        succ[e.source].append(e.target)
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []
    for root in MODULES:
        if root in index:
            continue
        work = [(root, iter(succ[root]))]
        index[root] = low[root] = len(index)
        stack.append(root)
        on_stack.add(root)
        while work:
            node, it = work[-1]
            nxt = next(it, None)
            if nxt is not None:
                if nxt not in index:
                    index[nxt] = low[nxt] = len(index)
                    stack.append(nxt)
                    on_stack.add(nxt)
                    work.append((nxt, iter(succ[nxt])))
                elif nxt in on_stack:
                    low[node] = min(low[node], index[nxt])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[node])
            if low[node] == index[node]:
                comp = []
                while True:
                    m = stack.pop()
                    on_stack.discard(m)
                    comp.append(m)
                    if m == node:
                        break
                if len(comp) > 1:
                    found.append(sorted(comp))
    return found


def test_the_graph_sees_every_package() -> None:
    for pkg in PACKAGES:
        assert any(_package(m) == pkg for m in MODULES), pkg
    # function-level imports are edges too (a known one: the daemon's model loader)
    assert any(
        e.source == "grainctl.predictors" and e.target == "grainctl.policy.predictor" for e in EDGES
    )


def test_no_import_cycle() -> None:
    cycles = _cycles([e for e in EDGES if e.runs])
    detail = {
        " <-> ".join(c): [_where(e) for e in EDGES if e.runs and e.source in c and e.target in c]
        for c in cycles
    }
    assert not cycles, f"first-party import cycles: {detail}"


def test_cycle_finder_finds_a_cycle() -> None:
    a, b = "grainctl.trials.collect", "grainctl.trials.runner"
    assert _cycles([Edge(a, b, 1, True), Edge(b, a, 1, True)]) == [sorted([a, b])]


def _bad(allowed: dict[str, set[str]]) -> list[str]:
    return [
        _where(e)
        for e in EDGES
        if _package(e.source) in allowed and _package(e.target) not in allowed[_package(e.source)]
    ]


def test_packages_import_only_the_layers_below() -> None:
    bad = _bad(
        {
            "firmware_protocol": {"firmware_protocol"},
            "rigspec": {"rigspec"},
            "drivers": {"drivers", "firmware_protocol", "rigspec"},
            "grainctl": {"grainctl", "drivers", "firmware_protocol", "rigspec"},
        }
    )
    assert not bad, f"imports against the layering: {bad}"


def test_real_drivers_never_import_the_simulator() -> None:
    bad = [
        _where(e)
        for e in EDGES
        if _package(e.source) == "drivers"
        and not e.source.startswith("drivers.sim")
        and e.target.startswith("drivers.sim")
    ]
    assert not bad, f"drivers outside drivers/sim import it: {bad}"


def test_firmware_protocol_imports_only_the_standard_library() -> None:
    allowed = set(sys.stdlib_module_names) | {"__future__"}
    bad = {m: sorted(n - allowed) for m, n in EXTERNAL.items() if m.startswith("firmware_protocol")}
    bad = {m: n for m, n in bad.items() if n}
    assert not bad, f"non-stdlib imports in firmware_protocol: {bad}"


def test_rigspec_imports_only_the_standard_library_and_numpy() -> None:
    allowed = set(sys.stdlib_module_names) | {"__future__", "numpy"}
    bad = {m: sorted(n - allowed) for m, n in EXTERNAL.items() if m.startswith("rigspec")}
    bad = {m: n for m, n in bad.items() if n}
    assert not bad, f"rigspec imports beyond the standard library and numpy: {bad}"
