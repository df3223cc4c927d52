"""The package's folders are its architecture: imports flow one way, and there is no cycle.

The imports of every module of ``usoctl`` (module level, inside functions and under
``TYPE_CHECKING`` alike) are read with :mod:`ast`, resolved to modules of the package, and held
against the intended direction::

    cli -> runtime (assembly) -> engine (the tick) -> safety, estimation, records
    engine, safety, estimation -> control -> virtual fixtures / model -> base
    records -> safety, analysis;  runtime, engine -> plan, motion, drivers
    sim -> drivers;  calibration -> plan, model
    fixtures, plan, motion, analysis, sim -> geometry (curved paths) -> base
    api (the package root and usoctl.api: the public names) -> runtime, analysis, ...
    slicer (markups, image registration) -> calibration, plan, analysis, model
    live (OpenIGTLink stream) -> base only: the command line hands it the loop's rows
    testbed (the bench cell's elastic robot and its estimates, the simulated identification:
        usoctl run --robot elastic, usoctl identify and bench/) -> runtime, sim, calibration
    render (offscreen MuJoCo video of a run log) -> model
    study (Monte-Carlo studies) -> api and what it imports, sim (the elastic plant), geometry

Drivers, sim and analysis never import control; the virtual fixtures never import the plan file
model or a kinematics library (only the blade state). The last tests plant a bad import and a
cycle in the real graph and check that both are caught.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

import usoctl

PACKAGE_DIR = Path(usoctl.__file__).resolve().parent

#: Modules whose layer is their own, not their prefix's: the package root re-exports the
#: public API (lazily, from usoctl.api).
LAYER_OF_MODULE = {"usoctl": "api"}

#: Module prefixes -> layer, most specific first.
LAYER_OF_PREFIX = (
    ("usoctl.api", "api"),
    ("usoctl.__main__", "cli"),
    ("usoctl.cli", "cli"),
    ("usoctl.study", "study"),
    ("usoctl.runtime", "runtime"),
    ("usoctl.engine", "engine"),
    ("usoctl.safety", "safety"),
    ("usoctl.estimation", "estimation"),
    ("usoctl.records", "records"),
    ("usoctl.control.virtual_fixtures", "fixtures"),
    ("usoctl.control", "control"),
    ("usoctl.plan", "procedure"),
    ("usoctl.motion", "procedure"),
    ("usoctl.drivers", "drivers"),
    ("usoctl.sim", "sim"),
    ("usoctl.testbed", "testbed"),
    ("usoctl.analysis", "analysis"),
    ("usoctl.calibration", "calibration"),
    ("usoctl.slicer", "slicer"),
    ("usoctl.live", "live"),
    ("usoctl.render", "render"),
    ("usoctl.model", "model"),
    ("usoctl.geometry", "geometry"),
    ("usoctl", "base"),
)

#: Which layers a layer may import (itself included).
ALLOWED = {
    # The public API: what a lab's own code embeds (not the command line, not the simulator).
    "api": {
        "api",
        "runtime",
        "engine",
        "safety",
        "estimation",
        "records",
        "control",
        "fixtures",
        "procedure",
        "drivers",
        "analysis",
        "model",
        "base",
    },
    "cli": {
        "api",
        "cli",
        "testbed",
        "study",
        "runtime",
        "engine",
        "safety",
        "estimation",
        "records",
        "control",
        "fixtures",
        "procedure",
        "drivers",
        "sim",
        "analysis",
        "calibration",
        "slicer",
        "live",
        "render",
        "model",
        "geometry",
        "base",
    },
    # The assembly of a cut: plan, cell and controller put together, the rehearsal, the run.
    "runtime": {
        "runtime",
        "engine",
        "safety",
        "estimation",
        "records",
        "control",
        "fixtures",
        "procedure",
        "drivers",
        "analysis",
        "slicer",
        "live",
        "model",
        "geometry",
        "base",
    },
    # The tick: one owner of the per-tick sequence, and the loop around it.
    "engine": {
        "engine",
        "safety",
        "estimation",
        "records",
        "control",
        "fixtures",
        "procedure",
        "drivers",
        "model",
        "geometry",
        "base",
    },
    # The supervisor and its guards: what every tick checks before a command leaves.
    "safety": {
        "safety",
        "control",
        "fixtures",
        "procedure",
        "drivers",
        "model",
        "geometry",
        "base",
    },
    # Deflection estimates (torques, tracker) and the compensation they drive.
    "estimation": {
        "estimation",
        "safety",
        "control",
        "fixtures",
        "procedure",
        "drivers",
        "model",
        "geometry",
        "base",
    },
    # The run's records: tick log, result, summary.
    "records": {"records", "safety", "procedure", "analysis", "model", "geometry", "base"},
    # The bench's assemblies: what usoctl run --robot elastic and bench/ share (not the CLI).
    "testbed": {
        "testbed",
        "runtime",
        "engine",
        "safety",
        "estimation",
        "records",
        "control",
        "fixtures",
        "procedure",
        "drivers",
        "sim",
        "analysis",
        "calibration",
        "model",
        "geometry",
        "base",
    },
    # A study runs every case through the public API and the simulator's plants: what the
    # API may import, plus sim (and geometry, which sim uses).
    "study": {
        "study",
        "api",
        "runtime",
        "engine",
        "safety",
        "estimation",
        "records",
        "control",
        "fixtures",
        "procedure",
        "drivers",
        "sim",
        "analysis",
        "model",
        "geometry",
        "base",
    },
    "control": {"control", "fixtures", "model", "geometry", "base"},
    "fixtures": {"fixtures", "model", "geometry", "base"},
    "procedure": {"procedure", "model", "geometry", "base"},
    "drivers": {"drivers", "model", "base"},
    "sim": {"sim", "drivers", "model", "geometry", "base"},
    "analysis": {"analysis", "geometry", "base"},
    "geometry": {"geometry", "base"},
    "calibration": {"calibration", "procedure", "model", "base"},
    "slicer": {"slicer", "calibration", "procedure", "analysis", "model", "base"},
    "live": {"live", "base"},
    "render": {"render", "model", "base"},
    "model": {"model", "base"},
    "base": {"base"},
}

#: Of the model, the fixtures may import the blade state only (no kinematics library).
FIXTURES_MAY_IMPORT_FROM_MODEL = {"usoctl.model.blade"}

#: Third-party libraries a layer must not import.
FORBIDDEN_LIBRARIES = {
    "fixtures": {"pinocchio", "mujoco", "mink", "daqp", "qpsolvers", "ruckig"},
    "analysis": {"pinocchio", "mujoco", "mink", "daqp", "qpsolvers", "ruckig"},
    "slicer": {"pinocchio", "mujoco", "mink", "daqp", "qpsolvers", "ruckig"},
    "live": {"pinocchio", "mujoco", "mink", "daqp", "qpsolvers", "ruckig"},
    "render": {"pinocchio", "mink", "daqp", "qpsolvers", "ruckig"},
    "drivers": {"mink", "daqp", "qpsolvers", "ruckig"},
    "sim": {"mink", "daqp", "qpsolvers", "ruckig"},
    "model": {"mink", "daqp", "qpsolvers", "ruckig"},
    "base": {"pinocchio", "mujoco", "mink", "daqp", "qpsolvers", "ruckig"},
    "geometry": {"pinocchio", "mujoco", "mink", "daqp", "qpsolvers", "ruckig"},
    "api": {"mink", "daqp", "qpsolvers", "ruckig", "pinocchio", "mujoco"},
}

#: The only modules directly in ``usoctl/``: shared basics and the procedure.
TOP_LEVEL_MODULES = {
    "__init__",
    "__main__",
    "api",
    "errors",
    "config",
    "resources",
    "transforms",
    "realtime",
    "plan",
    "motion",
}


def layer_of(module: str) -> str:
    if module in LAYER_OF_MODULE:
        return LAYER_OF_MODULE[module]
    for prefix, layer in LAYER_OF_PREFIX:
        if module == prefix or module.startswith(prefix + "."):
            return layer
    raise AssertionError(f"{module} is in no layer")


def package_modules(root: Path = PACKAGE_DIR) -> dict[str, Path]:
    """Dotted module name -> file, for every module of the package."""
    modules = {}
    for path in sorted(root.rglob("*.py")):
        parts = list(path.relative_to(root.parent).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts.pop()
        modules[".".join(parts)] = path
    return modules


def _resolve(importer: str, is_package: bool, node: ast.ImportFrom) -> str:
    if node.level == 0:
        return node.module or ""
    base = importer.split(".")
    if not is_package:
        base = base[:-1]
    base = base[: len(base) - (node.level - 1)]
    return ".".join(base + ([node.module] if node.module else []))


def imports_of(module: str, path: Path, modules: dict[str, Path]) -> set[str]:
    """Every module this one imports: package modules by name, other libraries by top name."""
    tree = ast.parse(path.read_text(), str(path))
    is_package = path.name == "__init__.py"
    found: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                name = alias.name
                found.add(name if name.startswith("usoctl") else name.split(".")[0])
        elif isinstance(node, ast.ImportFrom):
            target = _resolve(module, is_package, node)
            if not target.startswith("usoctl"):
                found.add(target.split(".")[0])
                continue
            names = [f"{target}.{a.name}" for a in node.names]
            submodules = [n for n in names if n in modules]
            found.update(submodules or [target])
            if len(submodules) < len(names):
                found.add(target)
    found.discard(module)
    return found


def import_graph() -> dict[str, set[str]]:
    modules = package_modules()
    return {m: imports_of(m, p, modules) for m, p in modules.items()}


def violations(graph: dict[str, set[str]]) -> list[str]:
    """Every import against the intended direction, as 'importer -> imported: why'."""
    out = []
    for importer, imported in sorted(graph.items()):
        layer = layer_of(importer)
        for target in sorted(imported):
            if target.startswith("usoctl"):
                other = layer_of(target)
                if other not in ALLOWED[layer]:
                    out.append(f"{importer} -> {target}: {layer} may not import {other}")
                elif (
                    layer == "fixtures"
                    and other == "model"
                    and target not in FIXTURES_MAY_IMPORT_FROM_MODEL
                ):
                    out.append(f"{importer} -> {target}: fixtures only use the blade state")
            elif target in FORBIDDEN_LIBRARIES.get(layer, ()):
                out.append(f"{importer} -> {target}: {layer} may not use {target}")
    return out


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Import cycles among the package's modules (each as a closed path), by depth-first search."""
    found: list[list[str]] = []
    state: dict[str, int] = {}  # 1 on the stack, 2 done
    stack: list[str] = []

    def visit(node: str) -> None:
        state[node] = 1
        stack.append(node)
        for nxt in sorted(graph.get(node, ())):
            if nxt not in graph:
                continue
            if state.get(nxt) == 1:
                found.append([*stack[stack.index(nxt) :], nxt])
            elif nxt not in state:
                visit(nxt)
        stack.pop()
        state[node] = 2

    for node in sorted(graph):
        if node not in state:
            visit(node)
    return found


@pytest.fixture(scope="module")
def graph() -> dict[str, set[str]]:
    return import_graph()


def test_every_module_lives_in_the_folder_of_its_layer():
    top = {p.stem for p in PACKAGE_DIR.glob("*.py")}
    assert top == TOP_LEVEL_MODULES, (
        f"modules directly in usoctl/: {sorted(top - TOP_LEVEL_MODULES)} belong in a layer's "
        "folder (model, control, runtime, drivers, sim, analysis, calibration, cli)"
    )
    for module in package_modules():
        layer_of(module)  # every module is in a layer


def test_imports_follow_the_layers(graph):
    assert violations(graph) == []


def test_no_import_cycle(graph):
    assert cycles(graph) == []


def test_a_planted_bad_import_is_caught(graph):
    planted = {m: set(t) for m, t in graph.items()}
    planted["usoctl.control.virtual_fixtures.floor"].add("usoctl.plan")
    planted["usoctl.control.virtual_fixtures.floor"].add("usoctl.model.kinematics")
    planted["usoctl.control.virtual_fixtures.floor"].add("pinocchio")
    planted["usoctl.drivers.kinematic"].add("usoctl.control.controller")
    planted["usoctl.analysis.metrics"].add("usoctl.runtime.cut")
    planted["usoctl.safety.supervisor"].add("usoctl.engine.loop")
    planted["usoctl.records.runlog"].add("usoctl.engine.tick")
    assert violations(planted) == [
        "usoctl.analysis.metrics -> usoctl.runtime.cut: analysis may not import runtime",
        "usoctl.control.virtual_fixtures.floor -> pinocchio: fixtures may not use pinocchio",
        "usoctl.control.virtual_fixtures.floor -> usoctl.model.kinematics: fixtures only use "
        "the blade state",
        "usoctl.control.virtual_fixtures.floor -> usoctl.plan: fixtures may not import procedure",
        "usoctl.drivers.kinematic -> usoctl.control.controller: drivers may not import control",
        "usoctl.records.runlog -> usoctl.engine.tick: records may not import engine",
        "usoctl.safety.supervisor -> usoctl.engine.loop: safety may not import engine",
    ]


def test_a_planted_cycle_is_caught(graph):
    planted = {m: set(t) for m, t in graph.items()}
    planted["usoctl.model.blade"].add("usoctl.model.kinematics")  # kinematics imports blade
    found = cycles(planted)
    assert [set(c) for c in found] == [{"usoctl.model.blade", "usoctl.model.kinematics"}]
    assert found[0][0] == found[0][-1]  # a closed path


def test_relative_imports_resolve_to_modules(graph):
    # A few known edges, so that a resolver bug cannot make the checks above vacuous.
    assert "usoctl.model.blade" in graph["usoctl.control.virtual_fixtures.points"]
    assert "usoctl.control.backends.base" in graph["usoctl.control.backends.daqp_backend"]
    assert "usoctl.safety.supervisor" in graph["usoctl.engine.loop"]
    assert "usoctl.analysis.plots" in graph["usoctl.cli.analyze"]
    assert "pinocchio" in graph["usoctl.model.kinematics"]


def test_the_public_api_sits_on_top(graph):
    # The root re-exports from usoctl.api; nothing below the command line imports either.
    assert "usoctl.api" in graph["usoctl"]
    users = sorted(m for m, t in graph.items() if t & {"usoctl", "usoctl.api"} and m != "usoctl")
    assert all(layer_of(m) in ("api", "cli", "study") for m in users), users


def foreign_private_reads(root: Path = PACKAGE_DIR) -> list[str]:
    """Reads of a private attribute (``x._name``) that the reading module does not define.

    ``self._x`` and ``cls._x`` are a class's own; a name the module itself assigns or defines
    is its own business; an imported library module's private name (``argparse._...``) is the
    library's. Anything else reaches into another module's internals.
    """
    found = []
    # MuJoCo's struct pointer (``MjModel._address``, ``MjData._address``): the bindings' only
    # handle on the C structs, which the plant's compiled substeps pass to MuJoCo's C API.
    library_private = {"_address"}
    for path in sorted(root.rglob("*.py")):
        tree = ast.parse(path.read_text(), str(path))
        own: set[str] = set()
        libraries: set[str] = set()
        for node in ast.walk(tree):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
                own.add(node.name)
            elif isinstance(node, ast.Attribute) and isinstance(node.ctx, ast.Store):
                own.add(node.attr)
            elif isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name):
                own.add(node.target.id)
            elif isinstance(node, ast.Import):
                libraries.update((a.asname or a.name).split(".")[0] for a in node.names)
        for node in ast.walk(tree):
            if not isinstance(node, ast.Attribute) or not node.attr.startswith("_"):
                continue
            if node.attr.startswith("__") and node.attr.endswith("__"):
                continue
            base = node.value
            if isinstance(base, ast.Name) and base.id in ("self", "cls", *libraries):
                continue
            if node.attr not in own and node.attr not in library_private:
                found.append(f"{path.relative_to(root.parent)}:{node.lineno}: {ast.unparse(node)}")
    return found


def test_no_module_reads_another_modules_private_attributes():
    # The public names are enough for every caller, the loop included.
    assert foreign_private_reads() == []


def test_a_planted_private_read_is_caught(tmp_path):
    package = tmp_path / "usoctl"
    package.mkdir()
    (package / "a.py").write_text("class A:\n    def __init__(self):\n        self._x = 1\n")
    (package / "b.py").write_text("def f(a):\n    return a._x + a.controller._slices\n")
    assert foreign_private_reads(package) == [
        "usoctl/b.py:2: a._x",  # A's, in another module
        "usoctl/b.py:2: a.controller._slices",
    ]


def test_the_benches_import_no_command_line():
    # bench/ uses the library (the test bed, the runtime), never usoctl.cli: what a bench
    # needs of the command line's assembly lives in the library.
    bench = Path(__file__).resolve().parent.parent / "bench"
    offenders = []
    for path in sorted(bench.glob("*.py")):
        tree = ast.parse(path.read_text(), str(path))
        for node in ast.walk(tree):
            names = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0:
                names = [node.module or ""]
            offenders += [f"{path.name}: {n}" for n in names if n.startswith("usoctl.cli")]
    assert offenders == []


def usage_errors_below_the_command_line(root: Path = PACKAGE_DIR) -> list[str]:
    """Modules outside ``usoctl/cli`` that name :class:`~usoctl.errors.UsageError` (a
    command-line argument's error): the library raises in its own words, the CLI maps them."""
    found = []
    for path in sorted(root.rglob("*.py")):
        relative = path.relative_to(root)
        if relative.parts[0] in ("cli", "errors.py", "__main__.py"):
            continue
        tree = ast.parse(path.read_text(), str(path))
        if any(isinstance(n, ast.Name | ast.alias) and "UsageError" in ast.unparse(n)
               for n in ast.walk(tree)):  # fmt: skip
            found.append(str(relative))
    return found


def test_only_the_command_line_raises_usage_errors(tmp_path):
    assert usage_errors_below_the_command_line() == []
    planted = tmp_path / "usoctl" / "study"
    planted.mkdir(parents=True)
    (planted / "engine.py").write_text("from ..errors import UsageError\nraise UsageError('x')\n")
    assert usage_errors_below_the_command_line(tmp_path / "usoctl") == ["study/engine.py"]
