"""The package's layers and the rules between them: imports point down (the protocol and the design
at the bottom, the command line at the top), never sideways where a package has no business (the
controllers never import the plant, the simulation studies never open a board). Read from the
sources (every import statement, also those inside functions), so a future wrong-way import fails
here."""

from __future__ import annotations

import ast
from collections.abc import Iterator
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
PACKAGE = REPO / "ecp_rt"


def _module_name(path: Path) -> str:
    parts = path.relative_to(REPO).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _imports(path: Path, *, top_level_only: bool = False) -> set[str]:
    """Modules ``path`` imports (absolute names; ``from a import b`` counts as ``a`` and
    ``a.b``)."""
    tree = ast.parse(path.read_text(), str(path))
    nodes: Iterator[ast.AST] = iter(tree.body) if top_level_only else ast.walk(tree)
    me = _module_name(path)
    package = me if path.name == "__init__.py" else me.rpartition(".")[0]
    found: set[str] = set()
    for node in nodes:
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.rsplit(".", node.level - 1)[0] if node.level > 1 else package
                base = f"{anchor}.{base}" if base else anchor
            found.add(base)
            found.update(f"{base}.{alias.name}" for alias in node.names)
    return found


def _internal(names: set[str], modules: set[str]) -> set[str]:
    return {n for n in names if n in modules}


MODULES = {_module_name(p): p for p in PACKAGE.rglob("*.py")}


def deps(module: str, *, top_level_only: bool = False) -> set[str]:
    """The ecp_rt modules that ``module`` imports."""
    return _internal(_imports(MODULES[module], top_level_only=top_level_only), set(MODULES)) - {
        module
    }


def test_the_layout_is_read_correctly() -> None:
    assert "ecp_rt.hal.link" in deps("ecp_rt.hal.serial")
    assert "ecp_rt.errors" in deps("ecp_rt.config")


def test_the_package_never_imports_the_rig_tests_or_benchmarks() -> None:
    for module, path in MODULES.items():
        outside = {n for n in _imports(path) if n.split(".")[0] in ("hil", "tests", "bench")}
        assert not outside, f"{module} imports {sorted(outside)}"


def test_the_protocol_stands_on_its_own() -> None:
    for module in (m for m in MODULES if m.startswith("ecp_rt.protocol")):
        wrong = {d for d in deps(module) if not d.startswith("ecp_rt.protocol")} - {"ecp_rt.errors"}
        assert not wrong, f"{module} imports {sorted(wrong)}"


def layer(module: str) -> str:
    """The package a module belongs to (``ecp_rt.hal.serial`` -> ``hal``); a top-level module
    (``errors``, ``config``, ``jsonable``) is its own."""
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else ""


LAYERS = ("protocol", "design", "control", "plant", "hal", "runtime", "log", "ident", "sweep")
LAYERS += ("studies", "service", "cli")
# What each package must never import: the floors above it, and its neighbours that are not its
# business (the controllers never see the plant they control; the simulation studies never open a
# board). The top-level modules (errors, config, jsonable) are the ground floor.
FORBIDDEN: dict[str, set[str]] = {
    "protocol": set(LAYERS) - {"protocol"},
    "design": set(LAYERS) - {"design"},
    "control": set(LAYERS) - {"control", "design"},
    "plant": set(LAYERS) - {"plant", "design"},
    "hal": {"control", "runtime", "log", "ident", "sweep", "studies", "service", "cli"},
    "runtime": {"ident", "sweep", "studies", "service", "cli"},
    "log": {"ident", "sweep", "studies", "service", "cli"},
    "ident": {"sweep", "service", "cli"},
    "sweep": {"hal", "runtime", "log", "ident", "service", "cli"},
    "studies": {"hal", "runtime", "log", "ident", "service", "cli"},
    "service": {"ident", "sweep", "studies", "cli"},
    "cli": set(),
}
GROUND = {"ecp_rt.errors", "ecp_rt.config", "ecp_rt.jsonable", "ecp_rt.progress"}


def test_every_package_has_its_rule() -> None:
    packages = {layer(m) for m in MODULES if m.count(".") >= 1} - {"data"}
    assert packages == set(FORBIDDEN) | {m.split(".")[1] for m in GROUND}


@pytest.mark.parametrize("module", sorted(m for m in MODULES if m.count(".") >= 2))
def test_imports_point_down_the_layers(module: str) -> None:
    wrong = {d for d in deps(module) if d.count(".") and layer(d) in FORBIDDEN[layer(module)]}
    assert not wrong, f"{module} imports {sorted(wrong)}"


@pytest.mark.parametrize("module", sorted(GROUND))
def test_the_ground_floor_imports_only_the_ground_floor(module: str) -> None:
    assert deps(module) <= GROUND, sorted(deps(module) - GROUND)


def test_the_real_time_core_knows_neither_the_log_format_nor_the_assembly() -> None:
    """The loop, its stops, commands and records are below the log; only the run's assembly
    (``runtime.run``) puts a loop and a log writer together."""
    for module in (m for m in MODULES if layer(m) == "runtime" and m != "ecp_rt.runtime.run"):
        wrong = {d for d in deps(module) if layer(d) == "log" or d == "ecp_rt.runtime.run"}
        assert not wrong, f"{module} imports {sorted(wrong)}"
    for module in (m for m in MODULES if layer(m) == "log"):
        assert "ecp_rt.runtime.run" not in deps(module), module


def test_serial_and_can_share_link_not_each_other() -> None:
    assert "ecp_rt.hal.serial" not in deps("ecp_rt.hal.can")
    assert "ecp_rt.hal.can" not in deps("ecp_rt.hal.serial")
    assert "ecp_rt.hal.link" in deps("ecp_rt.hal.can")


def test_the_loop_knows_the_sample_record_not_the_log_format() -> None:
    assert "ecp_rt.runtime.sample" in deps("ecp_rt.runtime.loop")


def test_controllers_are_built_in_one_place() -> None:
    """Only the registry constructs a controller by name; the run, the service, replay, sweeps
    and studies ask it."""
    for module, path in MODULES.items():
        if module == "ecp_rt.control.registry":
            continue
        text = path.read_text()
        for cls in ("HinfController(", "PIDController(", "PIController("):
            assert f"= {cls}" not in text and f"return {cls}" not in text, (module, cls)


def test_no_import_cycles_at_module_level() -> None:
    graph = {m: deps(m, top_level_only=True) for m in MODULES}
    state: dict[str, int] = {}  # 1: on the current path, 2: done

    def visit(module: str, path: list[str]) -> None:
        state[module] = 1
        for dep in sorted(graph[module]):
            if dep.startswith(module + "."):  # a package importing its own submodules
                continue
            if state.get(dep) == 1:
                cycle = [*path[path.index(dep) :], dep] if dep in path else [module, dep]
                raise AssertionError("import cycle: " + " -> ".join(cycle))
            if dep not in state:
                visit(dep, [*path, dep])
        state[module] = 2

    for module in sorted(graph):
        if module not in state:
            visit(module, [module])
