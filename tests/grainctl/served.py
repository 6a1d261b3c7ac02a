"""One ``grainctl serve`` process on a free loopback port, for the tests that need the
real process (killed, restarted, replaying a recording)."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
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
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
        try:
            self.proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(timeout=10)
        self.http.close()
        self._log.close()
