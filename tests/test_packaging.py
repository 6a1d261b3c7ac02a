"""The installed package runs outside a checkout: the wheel carries the shipped models
and the dashboard (package data, found through importlib.resources), and the defaults
need no config file.

Offline: the wheel is built from a copy of the sources with the build backend already
installed (``--no-build-isolation --no-index``) and installed without dependencies
into a folder of its own (``--target``); the interpreter running the tests supplies
the dependencies. The daemon then runs from an empty folder on a free loopback port.
"""

from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import httpx
import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("grainctl", "drivers", "firmware_protocol", "rigspec", "bench")
TOKEN = "packaging-test-token"
TERMINAL = ("completed", "aborted", "fault", "estopped", "interrupted")

pytestmark = [pytest.mark.slow, pytest.mark.timeout(420)]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _pip(*args: str | Path) -> None:
    subprocess.run(
        [sys.executable, "-m", "pip", *map(str, args)],
        check=True,
        timeout=300,
        capture_output=True,
        env={**os.environ, "PIP_NO_INPUT": "1", "PIP_DISABLE_PIP_VERSION_CHECK": "1"},
    )


def _install(tmp: Path) -> Path:
    """Build the wheel from a copy of the sources (the checkout stays clean) and install
    it into ``tmp/site``; returns that folder."""
    src = tmp / "src"
    src.mkdir()
    for name in ("pyproject.toml", "README.md"):
        shutil.copy2(ROOT / name, src / name)
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc", "*.egg-info", "*.members", "*.last.pt")
    for pkg in PACKAGES:
        shutil.copytree(ROOT / pkg, src / pkg, ignore=ignore)
    wheels = tmp / "wheels"
    _pip("wheel", "--no-deps", "--no-build-isolation", "--no-index", "-q", "-w", wheels, src)
    (wheel,) = wheels.glob("grainctl-*.whl")
    site = tmp / "site"
    _pip("install", "--no-deps", "--no-index", "-q", "--target", site, wheel)
    return site


def _wait(
    http: httpx.Client, proc: subprocess.Popen[bytes], path: str, pred: Any, timeout: float
) -> Any:
    deadline = time.monotonic() + timeout
    doc: Any = None
    while time.monotonic() < deadline:
        assert proc.poll() is None, "grainctl serve exited"
        try:
            doc = http.get(path).json()
            if pred(doc):
                return doc
        except (httpx.HTTPError, ValueError, KeyError):
            pass
        time.sleep(0.2)
    raise AssertionError(f"{path}: not met in {timeout} s; last {doc}")


def test_the_installed_wheel_serves_the_dashboard_and_runs_a_trial(tmp_path: Path) -> None:
    site = _install(tmp_path)
    run = tmp_path / "run"  # an empty folder, far from the checkout
    run.mkdir()
    env = {k: v for k, v in os.environ.items() if not k.startswith(("PYTHON", "GRAINCTL_"))}
    env.update(PYTHONPATH=str(site), PYTHONNOUSERSITE="1", GRAINCTL_API_TOKEN=TOKEN)

    where = subprocess.run(
        [sys.executable, "-c",
         "import grainctl, rigspec, drivers, firmware_protocol as f; "
         "print(grainctl.__file__, rigspec.__file__, drivers.__file__, f.__file__)"],
        cwd=run, env=env, check=True, capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    for module_file in where.stdout.split():
        assert Path(module_file).is_relative_to(site), where.stdout

    port = _free_port()
    log = (tmp_path / "serve.log").open("wb")
    proc = subprocess.Popen(
        [str(site / "bin" / "grainctl"), "serve", "--host", "127.0.0.1", "--port", str(port)],
        cwd=run, env=env, stdout=log, stderr=subprocess.STDOUT,
    )  # fmt: skip
    http = httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=10.0)
    try:
        _wait(http, proc, "/api/status", lambda d: d["state"] == "idle", 180.0)
        page = http.get("/")
        assert page.status_code == 200 and "text/html" in page.headers["content-type"]
        assert "<html" in page.text.lower()
        assert http.get("/static/app.js").status_code == 200

        body = {"kind": "manipulate", "task": "single", "method": "grain", "max_steps": 1}
        r = http.post("/api/trials", json=body, headers={"Authorization": f"Bearer {TOKEN}"})
        assert r.status_code == 201, r.text
        trial = _wait(
            http, proc, f"/api/trials/{r.json()['id']}", lambda t: t["status"] in TERMINAL, 180.0
        )
        assert trial["status"] == "completed", trial["status"]
        scores = trial["steps"][0]["predictions"]["decision"]["scores"]
        assert len(scores) == 15  # the shipped model scored every grid location
        assert (run / "data").is_dir()  # rig.data_dir, relative to where it runs
    finally:
        http.close()
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=10)
        log.close()
        if proc.returncode not in (0, -signal.SIGTERM):
            print((tmp_path / "serve.log").read_text(errors="replace")[-4000:])
