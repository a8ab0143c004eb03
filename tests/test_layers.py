"""The import layers of gfmav and sim_stub, written once: no module imports one of a higher
layer, and no modules import each other in a circle — deferred imports (inside functions)
count; imports under ``if TYPE_CHECKING:`` do not (they never run: an annotation may name
the class a module is handed, e.g. a flavour's rules the :class:`sim_stub.vehicle.StubVehicle`
they act on)."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

LAYERS: tuple[tuple[str, ...], ...] = (
    ("gfmav", "gfmav.errors", "gfmav.argtypes"),
    ("gfmav.core", "gfmav.mavlink", "gfmav.strict_toml"),
    ("gfmav.vehicle", "gfmav.mission", "gfmav.run"),
    ("gfmav.sim", "gfmav.sim_pairs", "gfmav.sim_dop853", "gfmav.sampled_sim", "gfmav.metrics",
     "gfmav.plots", "gfmav.mcap_blocks", "gfmav.record", "gfmav.record_schema", "gfmav.record_read",
     "gfmav.bus", "gfmav.cli_common"),
    ("gfmav.runtime",),
    ("sim_stub", "gfmav.identify", "gfmav.identify_excitation", "gfmav.identify_flight",
     "gfmav.identify_fit", "gfmav.sitl", "gfmav.sitl_host", "gfmav.sitl_plan", "gfmav.sitl_fleet",
     "gfmav.report", "gfmav.monitor", "gfmav.monitor_snapshot", "gfmav.monitor_render",
     "gfmav.monitor_record"),
    ("gfmav.runtime.cli", "sim_stub.cli", "gfmav.cli", "gfmav.__main__", "sim_stub.__main__"),
)
"""Lowest first: the mathematics and the wire formats; the input files; offline simulation,
observation and the bus; the live runtime; the vehicle simulator and the tools that fly
vehicles or read runs; the command line."""


def _modules() -> dict[str, Path]:
    out = {}
    for pkg in ("gfmav", "sim_stub"):
        for p in (ROOT / pkg).rglob("*.py"):
            name = ".".join(p.relative_to(ROOT).with_suffix("").parts)
            out[name.removesuffix(".__init__")] = p
    return out


class _Imports(ast.NodeVisitor):
    def __init__(self) -> None:
        self.names: list[str] = []

    def visit_If(self, node: ast.If) -> None:
        t = node.test
        if getattr(t, "id", None) == "TYPE_CHECKING" or getattr(t, "attr", None) == "TYPE_CHECKING":
            for n in node.orelse:
                self.visit(n)
            return
        self.generic_visit(node)

    def visit_Import(self, node: ast.Import) -> None:
        self.names += [a.name for a in node.names]

    def visit_ImportFrom(self, node: ast.ImportFrom) -> None:
        assert node.level == 0, "relative import"
        self.names += [node.module] + [f"{node.module}.{a.name}" for a in node.names]


def _graph() -> dict[str, set[str]]:
    mods = _modules()

    def resolve(name: str) -> str | None:
        while name and name not in mods:
            name = name.rpartition(".")[0]
        return name or None

    edges: dict[str, set[str]] = {m: set() for m in mods}
    for m, path in mods.items():
        v = _Imports()
        v.visit(ast.parse(path.read_text(), str(path)))
        for name in v.names:
            r = resolve(name)
            if r is not None and r != m and not m.startswith(r + "."):
                edges[m].add(r)
    return edges


def _layer(module: str) -> int:
    """The layer of the longest prefix of ``module`` that has one."""
    best, depth = None, -1
    for k, names in enumerate(LAYERS):
        for n in names:
            if (module == n or module.startswith(n + ".")) and n.count(".") > depth:
                best, depth = k, n.count(".")
    assert best is not None, f"{module} has no layer in tests/test_layers.py"
    return best


def _cycles(edges: dict[str, set[str]]) -> list[list[str]]:
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in edges[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(edges):
        if v not in index:
            visit(v)
    return out


def test_no_module_imports_a_higher_layer():
    edges = _graph()
    up = sorted(f"{a} (layer {_layer(a)}) imports {b} (layer {_layer(b)})"
                for a, bs in edges.items() for b in bs if _layer(b) > _layer(a))
    assert not up, "\n".join(up)


def test_no_import_circle():
    assert _cycles(_graph()) == []


def test_the_checks_can_fail():
    """A circle and an upward import, made up, are found."""
    edges = {"gfmav.core.a": {"gfmav.core.b"}, "gfmav.core.b": {"gfmav.core.a", "gfmav.cli"},
             "gfmav.cli": set()}
    assert _cycles(edges) == [["gfmav.core.a", "gfmav.core.b"]]
    assert _layer("gfmav.core.b") < _layer("gfmav.cli")
    assert _layer("gfmav.runtime.cli") > _layer("gfmav.runtime.agent")
