"""The dependency direction of DESIGN.md, checked on the source (imports parsed, not run)."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent

# package -> top-level project packages it must never import
FORBIDDEN = {
    "flightsw": {"envsim", "devices", "hil"},
    "devices": {"hil", "flightsw"},
    "envsim": {"devices", "flightsw", "hil"},
}
# devices may use envsim's wire module only, never physics or rendering internals
DEVICES_MAY_USE_FROM_ENVSIM = {"envsim.wire", "envsim"}
# The render benchmark times the world's renderer and the device's on-board processing in
# one process, as the sensor issue asks: the one envsim module allowed to reach devices
# (and the bench's sensor checks in hil, which pair the two the same way).
EXEMPT = {("envsim", "envsim/bench.py", "devices"), ("envsim", "envsim/bench.py", "hil")}


def _imports(path: Path) -> list[str]:
    tree = ast.parse(path.read_text(), filename=str(path))
    names: list[str] = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names += [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names.append(node.module)
    return names


@pytest.mark.parametrize("package", sorted(FORBIDDEN))
def test_package_imports_point_one_way(package: str) -> None:
    bad = []
    for path in sorted((ROOT / package).rglob("*.py")):
        for name in _imports(path):
            top = name.split(".")[0]
            if (package, str(path.relative_to(ROOT)), top) in EXEMPT:
                continue
            if top in FORBIDDEN[package]:
                bad.append(f"{path.relative_to(ROOT)} imports {name}")
            if package == "devices" and top == "envsim" and name not in DEVICES_MAY_USE_FROM_ENVSIM:
                bad.append(f"{path.relative_to(ROOT)} imports {name} (only envsim.wire allowed)")
    assert not bad, "\n".join(bad)
