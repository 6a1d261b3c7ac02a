"""The package boundaries of DESIGN.md §2, enforced on the source."""

from __future__ import annotations

import ast
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _imports(package: str) -> dict[str, set[str]]:
    found: dict[str, set[str]] = {}
    for path in sorted((ROOT / package).rglob("*.py")):
        names: set[str] = set()
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.Import):
                names.update(alias.name.split(".")[0] for alias in node.names)
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names.add(node.module.split(".")[0])
        found[str(path.relative_to(ROOT))] = names
    return found


def test_firmware_protocol_imports_only_the_standard_library() -> None:
    allowed = set(sys.stdlib_module_names) | {"firmware_protocol", "__future__"}
    files = _imports("firmware_protocol")
    assert files, "firmware_protocol has no modules"
    bad = {f: sorted(n - allowed) for f, n in files.items() if n - allowed}
    assert not bad, f"non-stdlib imports in firmware_protocol: {bad}"


def test_drivers_never_import_the_application() -> None:
    bad = {f: "grainctl" for f, n in _imports("drivers").items() if "grainctl" in n}
    assert not bad, f"drivers import grainctl: {bad}"


def test_codecs_never_import_drivers() -> None:
    bad = [f for f, n in _imports("firmware_protocol").items() if n & {"drivers", "grainctl"}]
    assert not bad
