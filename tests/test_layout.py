"""The package's dependencies point one way: drivers below the loop, the loop below the log format's
writer and the daemon, offline tools beside the daemon rather than on top of it. Read from the
sources (every import statement, also those inside functions)."""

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
    assert "ecp_rt.backends.link" in deps("ecp_rt.backends.serial")
    assert "ecp_rt.errors" in deps("ecp_rt.config")


def test_the_package_never_imports_the_rig_tests_or_benchmarks() -> None:
    for module, path in MODULES.items():
        outside = {n for n in _imports(path) if n.split(".")[0] in ("hil", "tests", "bench")}
        assert not outside, f"{module} imports {sorted(outside)}"


def test_the_protocol_stands_on_its_own() -> None:
    for module in (m for m in MODULES if m.startswith("ecp_rt.protocol")):
        wrong = {d for d in deps(module) if not d.startswith("ecp_rt.protocol")} - {"ecp_rt.errors"}
        assert not wrong, f"{module} imports {sorted(wrong)}"


ABOVE_THE_DRIVERS = {
    "ecp_rt.loop",
    "ecp_rt.daemon",
    "ecp_rt.mcaplog",
    "ecp_rt.logread",
    "ecp_rt.replay",
    "ecp_rt.runlog",
    "ecp_rt.scenarios",
    "ecp_rt.cli",
    "ecp_rt.cli_daemon",
}


@pytest.mark.parametrize("module", sorted(m for m in MODULES if m.startswith("ecp_rt.backends.")))
def test_drivers_sit_below_the_loop_and_the_log(module: str) -> None:
    assert not deps(module) & ABOVE_THE_DRIVERS, sorted(deps(module) & ABOVE_THE_DRIVERS)


def test_serial_and_can_share_link_not_each_other() -> None:
    assert "ecp_rt.backends.serial" not in deps("ecp_rt.backends.can")
    assert "ecp_rt.backends.can" not in deps("ecp_rt.backends.serial")
    assert "ecp_rt.backends.link" in deps("ecp_rt.backends.can")


def test_the_loop_knows_the_sample_record_not_the_log_format() -> None:
    assert "ecp_rt.sample" in deps("ecp_rt.loop")
    banned = {"ecp_rt.mcaplog", "ecp_rt.logread", "ecp_rt.daemon", "ecp_rt.cli"}
    assert not deps("ecp_rt.loop") & banned


@pytest.mark.parametrize("module", ["ecp_rt.replay", "ecp_rt.runlog", "ecp_rt.logread"])
def test_offline_tools_do_not_import_the_live_daemon(module: str) -> None:
    assert not deps(module) & {"ecp_rt.daemon", "ecp_rt.cli", "ecp_rt.cli_daemon"}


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
