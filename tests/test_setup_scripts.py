"""`make serve` sets up what the daemon needs; only `make test` installs the browser."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _run(script: str, tmp_path: Path, **env: str) -> list[str]:
    """The script in a copy of the tree's layout, with apt-get, sudo and ldconfig faked
    (they log their arguments); what was asked of apt-get install."""
    tree = tmp_path / "tree"
    (tree / "scripts").mkdir(parents=True)
    shutil.copy(ROOT / "scripts" / script, tree / "scripts" / script)
    (tree / "pyproject.toml").write_text("")
    (tree / ".venv").mkdir()
    (tree / ".venv" / ".installed").touch()  # newer than pyproject.toml: no pip
    os.utime(tree / "pyproject.toml", (0, 0))
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    log = tmp_path / "apt.log"
    (bin_dir / "apt-get").write_text(f'#!/bin/sh\necho "$@" >> {log}\n')
    (bin_dir / "ldconfig").write_text("#!/bin/sh\n")  # no libusb known
    (bin_dir / "sudo").write_text('#!/bin/sh\nexec "$@"\n')
    for f in bin_dir.iterdir():
        f.chmod(0o755)
    path = f"{bin_dir}:{os.environ['PATH']}"
    subprocess.run(
        ["bash", str(tree / "scripts" / script)],
        check=True,
        env={**os.environ, "PATH": path, **env},
    )
    lines = log.read_text().splitlines() if log.exists() else []
    return [line for line in lines if line.split()[:1] != ["update"]]


def test_setup_installs_no_browser(tmp_path: Path) -> None:
    installs = _run("setup.sh", tmp_path, CHROMIUM=str(tmp_path / "absent"))
    assert installs and all("chromium" not in line for line in installs), installs
    assert any("libusb-1.0-0" in line for line in installs)


def test_the_test_setup_installs_the_browser(tmp_path: Path) -> None:
    installs = _run("test-setup.sh", tmp_path, CHROMIUM=str(tmp_path / "absent"))
    assert any(re.search(r"\bchromium\b", line) for line in installs), installs


def test_make_test_runs_the_test_setup_and_serve_does_not() -> None:
    make = (ROOT / "Makefile").read_text()
    targets = dict(re.findall(r"^(\w+):([^\n]*(?:\n\t[^\n]*)*)", make, re.M))
    assert "test-setup.sh" in targets["test"] and "lint" in targets["test"]
    assert "setup" in targets["lint"]
    assert "test-setup" not in targets["serve"] + targets["setup"]
    assert "make test" in (ROOT / ".ci" / "run").read_text()
