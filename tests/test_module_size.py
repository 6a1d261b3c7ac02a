"""No module in ``grainctl/`` is over :data:`MAX_LINES` lines (docs/ARCHITECTURE.md)."""

from __future__ import annotations

from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
MAX_LINES = 600
# Temporary allow-list: modules being split by responsibility in a parallel change; it is
# emptied when that change is merged.
# A module listed here that is within the limit fails the test, so the list only shrinks.
TEMPORARILY_OVER_LIMIT = frozenset(
    {
        "grainctl/collect.py",
        "grainctl/trials/runner.py",
        "grainctl/trials/evaluate.py",
        "grainctl/model/train.py",
        "grainctl/perception/calibration.py",
    }
)


def _lines() -> dict[str, int]:
    return {
        path.relative_to(ROOT).as_posix(): len(path.read_text(encoding="utf-8").splitlines())
        for path in sorted((ROOT / "grainctl").rglob("*.py"))
    }


def test_no_module_is_over_the_limit() -> None:
    lines = _lines()
    over = {p: n for p, n in lines.items() if n > MAX_LINES and p not in TEMPORARILY_OVER_LIMIT}
    assert not over, f"modules over {MAX_LINES} lines: {over}"


def test_the_modules_being_split_are_still_over_the_limit() -> None:
    lines = _lines()
    gone = sorted(TEMPORARILY_OVER_LIMIT - set(lines))
    assert not gone, f"no such module now: take them off the allow-list: {gone}"
    done = sorted(p for p in TEMPORARILY_OVER_LIMIT if lines[p] <= MAX_LINES)
    assert not done, f"within {MAX_LINES} lines now: take them off the allow-list: {done}"
