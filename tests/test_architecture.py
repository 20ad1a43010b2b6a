"""The layers as a contract the code keeps (docs/ARCHITECTURE.md).

1. import-linter's layers contract in pyproject.toml: no module imports a
   layer above its own (imports inside functions count too);
2. no new circle of imports between modules: the circles that are still
   there are listed in KNOWN_CYCLES with what they are, and a circle that is
   not in that list fails (a ratchet: the list may only shrink; issue 13).
"""

from __future__ import annotations

import os
from pathlib import Path

import grimp
from importlinter.cli import lint_imports

ROOT = Path(__file__).resolve().parents[1]

#: the import circles between modules that are still there, and what each is
KNOWN_CYCLES: dict[frozenset, str] = {
    frozenset({"pservo.fractional.expr", "pservo.fractional.fotf"}):
        "the parser builds FOTFs; FOTF.__init__ accepts an expression string through the parser",
    frozenset({"pservo.controllers.realisation", "pservo.controllers.redesign", "pservo.controllers.sumofpowers"}):
        "the realisation designs through the controller it realises (imports inside functions)",
    frozenset({"pservo.devices.can.cia401", "pservo.devices.can.dbc", "pservo.devices.can.layout"}):
        "the layout table names both layouts, each layout subclasses the table's base",
    frozenset({"pservo.devices.sim.aot", "pservo.devices.sim.kernel", "pservo.devices.sim.kernel_jit"}):
        "the kernel picks the ahead-of-time build or numba at first use; the build compiles the kernel",
    frozenset({"pservo.devices", "pservo.devices.can", "pservo.devices.can.emulator", "pservo.devices.model",
               "pservo.devices.sim", "pservo.devices.sim.device"}):
        "open_device in the package imports the back ends, which import WallClockPacer from the package",
    frozenset({"pservo.cli.app", "pservo.cli.main"}):
        "main's entry point imports the app inside its handler; the app imports main's exit code and warning printer",
}


def test_layers_contract_is_kept(capsys):
    cwd = os.getcwd()
    os.chdir(ROOT)  # lint-imports reads pyproject.toml from the current folder
    try:
        status = lint_imports(config_filename=str(ROOT / "pyproject.toml"), no_cache=True, no_logo=True)
    finally:
        os.chdir(cwd)
    out = capsys.readouterr().out
    assert status == 0, out[out.find("Broken contracts"):]


def _cycles(graph: grimp.ImportGraph) -> list[frozenset]:
    """Strongly connected components of more than one module (Tarjan, iterative)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[frozenset] = []
    counter = 0
    for root in sorted(graph.modules):
        if root in index:
            continue
        work = [(root, iter(sorted(graph.find_modules_directly_imported_by(root))))]
        index[root] = low[root] = counter
        counter += 1
        stack.append(root)
        on_stack.add(root)
        while work:
            node, children = work[-1]
            child = next(children, None)
            if child is not None:
                if child not in index:
                    index[child] = low[child] = counter
                    counter += 1
                    stack.append(child)
                    on_stack.add(child)
                    work.append((child, iter(sorted(graph.find_modules_directly_imported_by(child)))))
                elif child in on_stack:
                    low[node] = min(low[node], index[child])
                continue
            work.pop()
            if work:
                parent = work[-1][0]
                low[parent] = min(low[parent], low[node])
            if low[node] == index[node]:
                component = set()
                while True:
                    member = stack.pop()
                    on_stack.discard(member)
                    component.add(member)
                    if member == node:
                        break
                if len(component) > 1:
                    found.append(frozenset(component))
    return found


def test_the_cycle_finder_finds_a_known_circle():
    graph = grimp.ImportGraph()
    for name in ("p", "p.a", "p.b", "p.c"):
        graph.add_module(name)
    graph.add_import(importer="p.a", imported="p.b")
    graph.add_import(importer="p.b", imported="p.a")
    graph.add_import(importer="p.c", imported="p.a")
    assert _cycles(graph) == [frozenset({"p.a", "p.b"})]


def test_no_new_import_circles_between_modules():
    graph = grimp.build_graph("pservo", cache_dir=None)
    unexpected = [sorted(c) for c in _cycles(graph) if c not in KNOWN_CYCLES]
    assert not unexpected, f"new import circles: {unexpected}"
