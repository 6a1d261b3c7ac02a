"""Headless Chromium for the dashboard's tests: Debian's ``/usr/bin/chromium`` driven by
Playwright (never a browser of Playwright's own). A test module imports ``sync_api``
(which skips the module where Playwright is missing) and sets ``pytestmark =
needs_chromium``."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

CHROMIUM = Path("/usr/bin/chromium")

sync_api = pytest.importorskip(
    "playwright.sync_api",
    reason="playwright is not installed: .venv/bin/pip install -e '.[dev]'",
)
needs_chromium = pytest.mark.skipif(
    not CHROMIUM.exists(),
    reason=f"{CHROMIUM} is missing: apt-get install chromium (scripts/test-setup.sh does)",
)


def launch(pw: Any, tmp_path: Path) -> Any:
    """Debian's Chromium, headless, at a lower CPU priority than the daemon (whose legs'
    watchdog feed must not be starved on a small machine)."""
    wrapper = tmp_path / "chromium"
    wrapper.write_text(f'#!/bin/sh\nexec nice -n 10 {CHROMIUM} "$@"\n')
    wrapper.chmod(0o755)
    return pw.chromium.launch(executable_path=str(wrapper), headless=True)
