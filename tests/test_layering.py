"""Dependencies flow one way: an import-graph check over every module of the four packages.

Each module belongs to a unit, each unit to a layer. A module may import its own unit and any
unit of a lower layer, never a unit of its own layer or above. Imports inside functions count
(they are how a cycle hides). docs/architecture.md draws the same picture.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("robotctl", "brain", "teleop", "hil_sim")

# (unit prefix, layer), most specific prefix first. Layer 0: the exception hierarchy and the
# one source of defaults; 1: shared robot facts (joint names, control tables, configs,
# kinematics) and small utilities; 2: the bus, the buffer and (beside them, the device side
# of the same wire) the simulator; 3: the controller; 4: the brain; 5: teleop (it writes the
# brain's training-sequence format); 6: the command line and the demo, the composition root.
UNITS: tuple[tuple[str, int], ...] = (
    ("robotctl.cli", 6),
    ("teleop", 5),
    ("brain", 4),
    ("robotctl.control", 3),
    ("robotctl.bus", 2),
    ("robotctl.buffer", 2),
    ("hil_sim", 2),
    ("robotctl.robot", 1),
    ("robotctl.fileio", 1),
    ("robotctl.ports", 1),
    ("robotctl.procs", 1),
    ("robotctl.progress", 1),
    ("robotctl.plotting", 1),
    ("robotctl.errors", 0),
    ("robotctl.defaults", 0),
    ("robotctl", 1),  # the package's __init__
)

# Units that only the listed units may import, whatever their layer: the simulator is chosen
# by the composition root alone (nothing below it knows whether a port is simulated).
ONLY_FROM = {"hil_sim": ("robotctl.cli",)}


def unit_of(module: str) -> tuple[str, int] | None:
    for prefix, layer in UNITS:
        if module == prefix or module.startswith(prefix + "."):
            return prefix, layer
    return None


def module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def imports_of(me: str, source: str, is_pkg: bool = False) -> list[tuple[int, str]]:
    """(line, imported module) for every import statement of module `me`, nested ones too."""
    tree = ast.parse(source, me)
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out.extend((node.lineno, a.name) for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:  # relative: resolve against this module's package
                base = me.split(".")
                base = base[: len(base) - node.level + (1 if is_pkg else 0)]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            # `from pkg import sub` may name a submodule: check the longer name too
            out.append((node.lineno, mod))
            out.extend((node.lineno, f"{mod}.{a.name}") for a in node.names)
    return out


def violations(where: str, source: str) -> list[str]:
    """Upward or sideways imports in the source of the file at `where` (relative to ROOT)."""
    path = ROOT / where
    me = module_name(path)
    src = unit_of(me)
    assert src is not None, f"{where}: module belongs to no unit in UNITS"
    bad = []
    seen = set()
    for line, mod in imports_of(me, source, path.name == "__init__.py"):
        dst = unit_of(mod)
        if dst is None or dst[0] == src[0] or (line, dst[0]) in seen:
            continue  # third-party, its own unit, or already reported for this statement
        seen.add((line, dst[0]))
        if dst[0] in ONLY_FROM and src[0] not in ONLY_FROM[dst[0]]:
            bad.append(
                f"{where}:{line}: {src[0]} imports {mod}: only "
                f"{', '.join(ONLY_FROM[dst[0]])} may import {dst[0]}"
            )
        elif dst[1] >= src[1]:
            bad.append(
                f"{where}:{line}: {src[0]} (layer {src[1]}) imports {mod} "
                f"({dst[0]}, layer {dst[1]})"
            )
    return bad


def package_files() -> list[Path]:
    return sorted(p for pkg in PACKAGES for p in (ROOT / pkg).rglob("*.py"))


def test_dependencies_flow_one_way():
    files = package_files()
    assert len(files) > 60  # the walk found the packages
    bad = [b for f in files for b in violations(str(f.relative_to(ROOT)), f.read_text())]
    assert not bad, "upward or sideways imports:\n" + "\n".join(bad)


@pytest.mark.parametrize(
    "where,code",
    [
        ("robotctl/robot/fake_up.py", "from robotctl.bus.op2_bus import Op2Bus\n"),
        ("robotctl/bus/fake_side.py", "def f():\n    import hil_sim.world\n"),
        ("hil_sim/fake_up.py", "from robotctl.control.safety import EStop\n"),
        ("brain/fake_up.py", "import teleop.dataset\n"),
        ("robotctl/control/fake_up.py", "from robotctl.cli import main\n"),
        ("teleop/fake_up.py", "from hil_sim import Simulator\n"),
        ("brain/sub/fake_up.py", "from ...teleop import dataset\n"),
    ],
)
def test_check_catches_an_upward_import(where, code):
    """The check is not vacuous: a planted upward (or sideways) import is reported."""
    bad = violations(where, code)
    assert len(bad) == 1 and bad[0].startswith(where), bad


def test_a_downward_import_is_allowed():
    code = "from robotctl.control.controller import Controller\nimport numpy\n"
    assert violations("teleop/fake_down.py", code) == []
