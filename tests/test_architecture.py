"""The import graph of ``offboard/`` and ``mock_fcu/`` (docs/ARCHITECTURE.md, issue 17).

The graph is read statically, with :mod:`ast`, from the sources (nothing is imported): an
``import`` at module level (also inside ``try`` / ``if``, but not under ``if TYPE_CHECKING:``) is a
*module-level* edge; one inside a function or method is *lazy* (paid only when the function runs).
The nodes are modules; a *unit* is what the architecture cuts by: a subpackage of ``offboard``
(``offboard.flight``, ``offboard.control``, ...), a loose module at the package root
(``offboard.cli``), the root package itself (``offboard``) or ``mock_fcu`` as a whole.

1. No cycle between units at module level, nor counting the lazy imports too, nor between
   modules at module level.
2. No library module imports ``offboard.cli`` or ``offboard.commands`` (commands import libraries,
   never the other way); ``offboard.__main__`` is the entry point.
3. The package root holds subpackages by role, each with a docstring, and the entry point
   (``cli``, ``__main__``) only (issue 17's layout).
4. ``offboard fly``'s path up to the start of the flight (the ``run_event_loop(runner.run())`` of
   :func:`offboard.commands.fly.run`) loads neither python-control, ``scipy.signal`` nor matplotlib:
   checked in a subprocess flying the real command line, stopped at that call.
"""

from __future__ import annotations

import ast
import json
import os
import subprocess
import sys
import textwrap
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("offboard", "mock_fcu")
#: the modules that may import ``offboard.cli`` / ``offboard.commands``: the entry points
ENTRY_POINTS = {"offboard.__main__"}
#: what ``offboard fly`` must not load before the flight (issue 16: start-up time)
HEAVY = ("control", "scipy.signal", "matplotlib")


@dataclass(frozen=True)
class Edge:
    """``source`` imports ``target`` (a module of the tree) at ``source``'s line ``line``."""

    source: str
    target: str
    line: int
    lazy: bool


def module_files(root: Path = ROOT) -> dict[str, tuple[Path, bool]]:
    """Module name -> (file, is a package ``__init__``) for every ``.py`` under :data:`PACKAGES`."""
    out: dict[str, tuple[Path, bool]] = {}
    for pkg in PACKAGES:
        for path in sorted((root / pkg).rglob("*.py")):
            parts = list(path.relative_to(root).with_suffix("").parts)
            is_pkg = parts[-1] == "__init__"
            if is_pkg:
                parts = parts[:-1]
            out[".".join(parts)] = (path, is_pkg)
    return out


def _resolve(name: str, modules: dict) -> str | None:
    """The longest prefix of dotted ``name`` that is a module of the tree (None: outside it)."""
    while name and name not in modules:
        name = name.rpartition(".")[0]
    return name or None


def module_imports(name: str, modules: dict) -> list[Edge]:
    """The edges out of module ``name`` to modules of the tree (imports under ``TYPE_CHECKING`` left out)."""
    path, is_pkg = modules[name]
    package = name if is_pkg else name.rpartition(".")[0]
    edges: list[Edge] = []

    def add(target: str, line: int, lazy: bool) -> None:
        r = _resolve(target, modules)
        if r is not None and r != name:
            edges.append(Edge(name, r, line, lazy))

    def visit(node: ast.AST, lazy: bool) -> None:
        for child in ast.iter_child_nodes(node):
            inner = lazy or isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda))
            if isinstance(child, ast.If) and "TYPE_CHECKING" in ast.unparse(child.test):
                for stmt in child.orelse:
                    visit_one(stmt, inner)
                continue
            visit_one(child, inner)

    def visit_one(node: ast.AST, lazy: bool) -> None:
        if isinstance(node, ast.Import):
            for alias in node.names:
                add(alias.name, node.lineno, lazy)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - (node.level - 1)]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            for alias in node.names:  # ``from pkg import module`` names the module itself
                full = f"{mod}.{alias.name}"
                add(full if full in modules else mod, node.lineno, lazy)
        visit(node, lazy)

    visit(ast.parse(path.read_text(encoding="utf-8"), filename=str(path)), False)
    return edges


def import_graph(root: Path = ROOT) -> list[Edge]:
    """Every edge of the tree (module-level and lazy)."""
    modules = module_files(root)
    return [e for name in modules for e in module_imports(name, modules)]


def unit_of(module: str, modules: dict) -> str:
    """The architectural unit of ``module`` (module docstring)."""
    parts = module.split(".")
    if parts[0] != "offboard":
        return parts[0]
    if len(parts) == 1:
        return "offboard"
    return ".".join(parts[:2])  # a subpackage or a loose root module


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one node (Tarjan), each sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []

    def strong(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph.get(v, ())):
            if w not in index:
                strong(w)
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
            strong(v)
    return sorted(found)


def unit_graph(edges: list[Edge], modules: dict, lazy: bool) -> dict[str, set[str]]:
    g: dict[str, set[str]] = defaultdict(set)
    for e in edges:
        if e.lazy and not lazy:
            continue
        a, b = unit_of(e.source, modules), unit_of(e.target, modules)
        if a != b:
            g[a].add(b)
    return g


def _explain(edges: list[Edge], modules: dict, comps: list[list[str]], lazy: bool) -> list[str]:
    """The module edges that make the unit cycles ``comps`` (for the failure message)."""
    out = []
    for e in edges:
        if e.lazy and not lazy:
            continue
        a, b = unit_of(e.source, modules), unit_of(e.target, modules)
        if a != b and any(a in c and b in c for c in comps):
            out.append(f"{e.source}:{e.line} -> {e.target}{' (lazy)' if e.lazy else ''}")
    return out


@pytest.fixture(scope="module")
def graph() -> tuple[list[Edge], dict]:
    return import_graph(), module_files()


def test_cycle_finder_sees_a_cycle():
    # the checker itself: a 3-cycle and a self-contained pair are found, a chain is not
    g = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"e"}, "e": {"d"}, "f": {"a"}}
    assert cycles(g) == [["a", "b", "c"], ["d", "e"]]
    assert cycles({"a": {"b"}, "b": {"c"}}) == []


def test_graph_reader_on_known_imports(graph):
    edges, modules = graph
    # sanity: the reader sees the edges the architecture page names
    assert len(modules) > 100 and len(edges) > 300
    out = {(e.source, e.target, e.lazy) for e in edges}
    assert any(e.source == "mock_fcu.server" and e.target == "offboard.link.netem" for e in edges)
    assert ("offboard.flight.controller", "offboard.control.outer_loop", False) in out
    assert ("offboard.commands.fly", "offboard.cli", False) in out
    # a relative import (``from .base import``) resolves
    assert ("offboard.flight.transport", "offboard.flight.transport.base", False) in out


def test_no_cycles_between_subpackages_at_module_level(graph):
    edges, modules = graph
    comps = cycles(unit_graph(edges, modules, lazy=False))
    assert comps == [], "\n".join(_explain(edges, modules, comps, lazy=False))


def test_no_cycles_between_subpackages_counting_lazy_imports(graph):
    edges, modules = graph
    comps = cycles(unit_graph(edges, modules, lazy=True))
    assert comps == [], "\n".join(_explain(edges, modules, comps, lazy=True))


def test_no_cycles_between_modules_at_module_level(graph):
    edges, _ = graph
    g: dict[str, set[str]] = defaultdict(set)
    for e in edges:
        if not e.lazy:
            g[e.source].add(e.target)
    assert cycles(g) == []


#: module cycles through a lazy import that remain (none: log.py and export.py both import flight.columns)
KNOWN_LAZY_CYCLES: list[list[str]] = []


def test_no_cycles_between_modules_counting_lazy_imports(graph):
    edges, _ = graph
    g: dict[str, set[str]] = defaultdict(set)
    for e in edges:
        g[e.source].add(e.target)
    assert cycles(g) == []


def test_the_known_lazy_module_cycles_are_the_only_ones(graph):
    edges, _ = graph
    g: dict[str, set[str]] = defaultdict(set)
    for e in edges:
        g[e.source].add(e.target)
    assert [c for c in cycles(g) if c not in KNOWN_LAZY_CYCLES] == []


#: docs/ARCHITECTURE.md "Layers", bottom first: a unit imports only units of earlier layers
LAYERS = [
    {"files", "runtime"}, {"control", "native"}, {"vehicles", "link"}, {"ident", "sim"}, {"flight"}, {"tuning"},
    {"mock_fcu"}, {"sitl", "campaign"}, {"analysis", "tools"}, {"commands", "cli", "__main__"},
]
#: (importer, imported) units allowed within one layer
SAME_LAYER = {("commands", "cli"), ("__main__", "cli")}


def layer_unit(module: str) -> str | None:
    """The layer unit of ``module`` (None: the root package ``offboard``, whose ``__version__`` all may read)."""
    parts = module.split(".")
    if parts[0] == "mock_fcu":
        return "mock_fcu"
    if len(parts) == 1:
        return None
    return parts[1]


def test_layers_import_only_downward(graph):
    edges, _ = graph
    layer = {u: i for i, units in enumerate(LAYERS) for u in units}
    unplaced = sorted({u for e in edges for u in (layer_unit(e.source), layer_unit(e.target))
                       if u is not None and u not in layer})
    assert unplaced == [], "a package without a layer: add it to LAYERS and to docs/ARCHITECTURE.md"
    bad = []
    for e in edges:
        a, b = layer_unit(e.source), layer_unit(e.target)
        if a is None or b is None or a == b or (a, b) in SAME_LAYER:
            continue
        if layer[b] >= layer[a]:
            bad.append(f"{e.source}:{e.line} -> {e.target}{' (lazy)' if e.lazy else ''}")
    assert bad == []


def test_libraries_do_not_import_the_commands(graph):
    edges, _ = graph
    bad = [f"{e.source}:{e.line} -> {e.target}{' (lazy)' if e.lazy else ''}" for e in edges
           if (e.target == "offboard.cli" or e.target.startswith("offboard.commands"))
           and not (e.source == "offboard.cli" or e.source.startswith("offboard.commands."))
           and e.source not in ENTRY_POINTS]
    assert bad == []


# the real `offboard fly` command line, stopped where the flight starts: the mock's process is
# not started (MockFCU's launch records the command line only), so no socket or vehicle is needed
_PROBE = textwrap.dedent("""
    import json, sys, types
    import offboard.commands.fly as fly
    import offboard.flight.runner as runner

    def at_flight_start(coro):
        coro.close()
        print("MODULES " + json.dumps(sorted(sys.modules)))
        raise SystemExit(0)

    runner.run_event_loop = at_flight_start
    fly.MockFCU.launch = lambda self: (setattr(self, "argv", self.command()),
                                       setattr(self, "proc", types.SimpleNamespace(pid=0)))
    fly.MockFCU.wait_ready = lambda self, timeout=0.0: {}
    fly.MockFCU.terminate = lambda self: None
    fly.MockFCU.stop = lambda self, timeout=0.0: 0
    from offboard.cli import main
    sys.exit(main(sys.argv[1:]))
""")


@pytest.mark.parametrize("transport", ["pymavlink", "mavsdk"])
@pytest.mark.parametrize("mock", [True, False], ids=["mock", "vehicle"])
def test_fly_path_loads_no_heavy_library(tmp_path, transport, mock):
    argv = ["fly", str(ROOT / "flights" / "yaw30.toml"), "--transport", transport, "--logs", str(tmp_path),
            "--gains", str(ROOT / "campaigns" / "gains" / "tune_antx.toml"), "--law", "geodesic"]
    if mock:
        argv += ["--mock", "--lockstep"]
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    p = subprocess.run([sys.executable, "-c", _PROBE, *argv], capture_output=True, text=True, env=env,
                       cwd=tmp_path, timeout=120)
    assert p.returncode == 0, p.stderr
    line = next(ln for ln in p.stdout.splitlines() if ln.startswith("MODULES "))
    loaded = set(json.loads(line.removeprefix("MODULES ")))
    # the probe got to the flight: the flight's modules and the link are there
    assert {"offboard.flight.runner", "offboard.flight.controller", "offboard.flight.config"} <= loaded
    assert f"offboard.flight.transport.{transport}_link" in loaded
    heavy = sorted(m for m in loaded if any(m == h or m.startswith(h + ".") for h in HEAVY))
    assert heavy == []


#: the modules the package root may hold beside its subpackages: the entry point
ROOT_MODULES = {"__init__", "__main__", "cli"}


def test_package_root_holds_subpackages_by_role():
    root = ROOT / "offboard"
    loose = sorted(p.stem for p in root.glob("*.py") if p.stem not in ROOT_MODULES)
    undocumented = sorted(p.name for p in root.iterdir() if (p / "__init__.py").is_file()
                          and not ast.get_docstring(ast.parse((p / "__init__.py").read_text(encoding="utf-8"))))
    assert (loose, undocumented) == ([], [])
