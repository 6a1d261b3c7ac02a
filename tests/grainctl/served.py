"""One ``grainctl serve`` process on a free loopback port, for the tests that need the
real process (killed, restarted, replaying a recording)."""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import httpx

ROOT = Path(__file__).resolve().parents[2]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class Served:
    def __init__(self, config: Path, data_dir: Path, log: Path, token: str) -> None:
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        env = dict(os.environ, GRAINCTL_DATA_DIR=str(data_dir), GRAINCTL_API_TOKEN=token)
        self._log = log.open("ab")
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "grainctl.cli", "serve", "--config", str(config),
             "--host", "127.0.0.1", "--port", str(self.port)],
            cwd=ROOT, env=env, stdout=self._log, stderr=subprocess.STDOUT,
        )  # fmt: skip
        self.http = httpx.Client(base_url=self.url, timeout=10.0)

    def wait(self, path: str, pred: Callable[[Any], bool], timeout: float = 90.0) -> Any:
        """The first answer of ``GET path`` that ``pred`` accepts (a server still coming
        up, or an answer without the key looked at, is asked again)."""
        deadline = time.monotonic() + timeout
        doc: Any = None
        while time.monotonic() < deadline:
            assert self.proc.poll() is None, "grainctl serve exited"
            try:
                doc = self.http.get(path).json()
                if pred(doc):
                    return doc
            except (httpx.HTTPError, ValueError, KeyError):
                pass
            time.sleep(0.05)
        raise AssertionError(f"{path}: not met; last {doc}")

    def wait_up(self, timeout: float = 90.0) -> None:
        self.wait("/api/status", lambda d: d["state"] == "idle", timeout)

    def stop(self, sig: int = signal.SIGTERM) -> None:
        _end(self.proc, sig)
        self.http.close()
        self._log.close()


class SimProcess:
    """One ``grainctl sim`` process: ``config_out`` is the hardware-backend config it
    writes once it is up (``serve --config`` of it reaches it)."""

    def __init__(self, config: Path, workdir: Path, log: Path) -> None:
        # a unix socket's path is at most 107 bytes: a short folder of its own
        self._sock_dir = Path(tempfile.mkdtemp(prefix="gsim-"))
        self.control = self._sock_dir / "sim.sock"
        self.config_out = workdir / "sim-hardware.toml"
        self._log = log.open("ab")
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "grainctl.cli", "sim", "--config", str(config),
             "--control", str(self.control), "--config-out", str(self.config_out)],
            cwd=ROOT, stdout=self._log, stderr=subprocess.STDOUT,
        )  # fmt: skip

    def wait_up(self, timeout: float = 60.0) -> None:
        deadline = time.monotonic() + timeout
        while not (self.config_out.exists() and self.control.exists()):
            assert self.proc.poll() is None, "grainctl sim exited"
            assert time.monotonic() < deadline, "grainctl sim did not come up"
            time.sleep(0.05)

    def stop(self, sig: int = signal.SIGTERM) -> None:
        _end(self.proc, sig)
        self._log.close()
        shutil.rmtree(self._sock_dir, ignore_errors=True)


def _end(proc: subprocess.Popen[bytes], sig: int) -> None:
    """Signal ``proc`` and wait for it; killed if it has not ended within 20 s."""
    if proc.poll() is None:
        proc.send_signal(sig)
    try:
        proc.wait(timeout=20)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(timeout=10)


def sim_children_of(pid: int) -> list[int]:
    """The process's children that run ``grainctl sim`` (Linux /proc)."""
    out: list[int] = []
    for task in Path(f"/proc/{pid}/task").glob("*"):
        with contextlib.suppress(OSError):
            for child in (task / "children").read_text().split():
                argv = Path(f"/proc/{child}/cmdline").read_bytes().split(b"\0")
                if b"grainctl.cli" in argv and b"sim" in argv:
                    out.append(int(child))
    return out
