"""The folder tree is the architecture: imports point one way, no module cycles, small files.

Every ``import`` in ``sr_mav/``, ``sim/`` and ``companion/`` is read from the source (module level and
inside functions alike) and checked against the layer map below, which is the one the subpackages'
``__init__`` docstrings state.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
SOURCES = ("sr_mav", "sim", "companion")

BASE = {"errors", "config", "root"}
"""Importable from every subpackage: the errors, the one config, and the top package (``__version__``).
Among themselves they import only what :data:`ALLOWED` lists."""
ALLOWED: dict[str, set[str]] = {
    "root": set(),
    "errors": set(),
    "config": {"errors"},
    "vehicle": set(),
    "backends": set(),
    "progress_file": set(),  # a child of `sr-mav fly` tells the launcher how far its clock has come
    "control": {"vehicle"},
    "sr": {"control", "vehicle"},
    "mavlink": {"sr", "control", "vehicle"},
    "logs": {"mavlink", "sr", "control", "vehicle"},
    "rl": {"backends", "sr", "control", "vehicle"},
    "campaign": {"backends", "logs", "rl", "sr", "control", "vehicle"},
    "autopilots": {"mavlink", "sr", "control", "vehicle"},
    "process": {"progress_file", "mavlink", "logs", "rl", "sr", "control", "vehicle"},
    "cli": {"process", "progress_file", "campaign", "backends", "autopilots", "mavlink", "logs", "rl", "sr", "control",
            "vehicle"},
}
"""What each layer may import besides :data:`BASE` (and itself)."""

MAX_LINES = 400
DATA_FILES = {"sr_mav/logs/foxglove_schemas.py"}
"""Files that are data (upstream schema texts), exempt from the size limit."""


def module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def layer(module: str) -> str:
    parts = module.split(".")
    if parts[0] in ("sim", "companion"):
        return "process"
    if len(parts) == 1:
        return "root"
    return parts[1]


def is_module(name: str) -> bool:
    path = ROOT.joinpath(*name.split("."))
    return path.with_suffix(".py").exists() or (path / "__init__.py").exists()


def imports_of(path: Path, source: str | None = None) -> list[tuple[int, str]]:
    """``(line, module)`` of every sr-mav module the file imports."""
    tree = ast.parse(source if source is not None else path.read_text(), filename=str(path))
    package = module_name(path) if path.name == "__init__.py" else module_name(path).rpartition(".")[0]
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found += [(node.lineno, alias.name) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join(anchor + ([base] if base else []))
            for alias in node.names:  # ``from pkg import mod`` imports the module, else the package
                full = f"{base}.{alias.name}"
                found.append((node.lineno, full if is_module(full) else base))
    return [(line, name) for line, name in found if name.split(".")[0] in SOURCES]


def violations(path: Path, source: str | None = None) -> list[str]:
    """The imports of one file that go against :data:`ALLOWED`."""
    here = module_name(path)
    if path.name == "__main__.py":
        return []  # an entry point: nothing imports it
    mine = layer(here)
    allowed = ALLOWED[mine] | {mine} | (BASE if mine not in BASE else set())  # (config is a package)
    bad = []
    for line, target in imports_of(path, source):
        theirs = layer(target)
        if theirs in allowed:
            continue
        bad.append(f"{path.relative_to(ROOT)}:{line}: {mine} may not import {target} ({theirs})")
    return bad


def python_files() -> list[Path]:
    return sorted(p for d in SOURCES for p in (ROOT / d).rglob("*.py"))


def test_every_module_is_in_a_known_layer():
    assert {layer(module_name(p)) for p in python_files()} <= set(ALLOWED)


def test_imports_point_one_way():
    bad = [v for p in python_files() for v in violations(p)]
    assert not bad, "\n".join(bad)


def test_the_check_catches_an_upward_import():
    plant = ROOT / "sr_mav/vehicle/plant.py"
    assert violations(plant, "from sr_mav.sr.governors import make_governor\n")
    assert violations(ROOT / "sr_mav/sr/mission.py", "def f():\n    from sr_mav.mavlink import protocol\n")
    assert violations(ROOT / "sr_mav/logs/replay.py", "from sr_mav.rl.policy import RLGovernor\n")
    assert violations(ROOT / "sr_mav/__init__.py", "from sr_mav.errors import UsageError\n")
    assert not violations(ROOT / "sr_mav/sr/mission.py", "from sr_mav.control.design import build_design\n")


def test_no_import_cycles():
    graph = {module_name(p): {t for _, t in imports_of(p)} - {module_name(p)} for p in python_files()}
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    cycles: list[list[str]] = []

    def visit(node: str) -> None:  # Tarjan's strongly connected components
        index[node] = low[node] = len(index)
        stack.append(node)
        for nxt in graph.get(node, ()):
            if nxt not in index:
                visit(nxt)
                low[node] = min(low[node], low[nxt])
            elif nxt in stack:
                low[node] = min(low[node], index[nxt])
        if low[node] == index[node]:
            component = []
            while True:
                member = stack.pop()
                component.append(member)
                if member == node:
                    break
            if len(component) > 1:
                cycles.append(sorted(component))

    for node in sorted(graph):
        if node not in index:
            visit(node)
    assert not cycles, cycles


@pytest.mark.parametrize("package", sorted(p.parent.name for p in (ROOT / "sr_mav").glob("*/__init__.py")
                                           if (p.parent / "__init__.py").exists()))
def test_every_subpackage_says_what_it_may_import(package):
    doc = ast.get_docstring(ast.parse((ROOT / "sr_mav" / package / "__init__.py").read_text()))
    if package == "cli":
        assert doc
        return
    assert doc and "May import" in doc, f"sr_mav/{package}/__init__.py needs a docstring with 'May import'"



def test_no_file_is_too_long():
    long = {str(p.relative_to(ROOT)): n for p in python_files()
            if (n := len(p.read_text().splitlines())) > MAX_LINES and str(p.relative_to(ROOT)) not in DATA_FILES}
    assert not long, f"files over {MAX_LINES} lines: {long}"


def test_the_log_report_imports_nothing_heavy():
    """``sr-mav report`` reads a log in about a second: importing gymnasium, scipy.signal, numba, torch or
    matplotlib (0.2-1 s each) on its path would be most of it; matplotlib comes only in the figure child."""
    import subprocess
    import sys

    heavy = ("gymnasium", "scipy.signal", "numba", "torch", "matplotlib", "stable_baselines3")
    code = ("import sys, sr_mav.cli.commands, sr_mav.logs.report, sr_mav.logs.report_output, "
            f"sr_mav.logs.companion_report; print(','.join(m for m in {heavy!r} if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == ""
