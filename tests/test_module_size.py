"""No module in ``grainctl/`` is over :data:`MAX_LINES` lines (docs/ARCHITECTURE.md)."""

from __future__ import annotations

from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
MAX_LINES = 600


def test_no_module_is_over_the_limit() -> None:
    lines = {
        path.relative_to(ROOT).as_posix(): len(path.read_text(encoding="utf-8").splitlines())
        for path in sorted((ROOT / "grainctl").rglob("*.py"))
    }
    assert len(lines) > 50  # the package's modules were found
    over = {p: n for p, n in lines.items() if n > MAX_LINES}
    assert not over, f"modules over {MAX_LINES} lines: {over}"
