"""The idle daemon's CPU: start ``grainctl serve`` (simulated rig, a fresh data folder),
wait for /api/health and a settling period, then read the process's utime + stime (all
threads, /proc/<pid>/stat) over a window. Prints percent of one core.

    .venv/bin/python scripts/idle_cpu.py [--sim-process] [PORT [WINDOW_S [serve options...]]]

``--sim-process``: the daemon with the simulator as its child (``rig.backend =
"sim-process"``, through a config written for the run); the daemon and the simulator
process are reported separately, and their sum.
"""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

SETTLE_S = 10.0
ROOT = Path(__file__).resolve().parent.parent


def _ticks(pid: int) -> int:
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return int(fields[11]) + int(fields[12])  # utime, stime (clock ticks)


def _sim_child(pid: int) -> int | None:
    """The daemon's child that runs ``grainctl sim``."""
    for task in Path(f"/proc/{pid}/task").glob("*"):
        try:
            children = (task / "children").read_text().split()
        except OSError:
            continue
        for child in children:
            argv = Path(f"/proc/{child}/cmdline").read_bytes().split(b"\0")
            if b"grainctl.cli" in argv and b"sim" in argv:
                return int(child)
    return None


def main() -> None:
    argv = sys.argv[1:]
    sim_process = "--sim-process" in argv
    argv = [a for a in argv if a != "--sim-process"]
    port = int(argv[0]) if argv else 8765
    window = float(argv[1]) if len(argv) > 1 else 30.0
    data = tempfile.mkdtemp()
    env = {**os.environ, "GRAINCTL_DATA_DIR": data, "GRAINCTL_API_TOKEN": "x" * 32}
    extra = argv[2:]
    if sim_process:
        config = Path(data) / "sim-process.toml"
        config.write_text(
            (ROOT / "config.toml")
            .read_text()
            .replace('backend = "sim"', 'backend = "sim-process"', 1)
        )
        extra = ["--config", str(config), *extra]
    cmd = [sys.executable, "-m", "grainctl.cli", "serve", "--port", str(port), *extra]
    proc = subprocess.Popen(
        cmd, env=env, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
    )
    try:
        t0 = time.monotonic()
        while True:
            try:
                urllib.request.urlopen(f"http://127.0.0.1:{port}/api/health", timeout=1)
                break
            except OSError:
                if time.monotonic() - t0 > 180:
                    raise SystemExit("the daemon did not start") from None
                time.sleep(0.5)
        time.sleep(SETTLE_S)
        sim = _sim_child(proc.pid) if sim_process else None
        if sim_process and sim is None:
            raise SystemExit("the daemon has no simulator child")
        hz = os.sysconf("SC_CLK_TCK")
        a, ta = _ticks(proc.pid), time.monotonic()
        sa = _ticks(sim) if sim is not None else 0
        time.sleep(window)
        b, tb = _ticks(proc.pid), time.monotonic()
        sb = _ticks(sim) if sim is not None else 0
        span = tb - ta
        pct = 100.0 * (b - a) / hz / span
        if sim is None:
            print(f"idle CPU: {pct:.1f} % of one core over {span:.0f} s")
        else:
            spct = 100.0 * (sb - sa) / hz / span
            print(
                f"idle CPU over {span:.0f} s, percent of one core: daemon {pct:.1f} %, "
                f"simulator process {spct:.1f} %, together {pct + spct:.1f} %"
            )
    finally:
        proc.terminate()
        proc.wait(20)


if __name__ == "__main__":
    main()
