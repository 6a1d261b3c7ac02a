"""The idle daemon's CPU: start ``grainctl serve`` (simulated rig, a fresh data folder),
wait for /api/health and a settling period, then read the processes' utime + stime (all
threads, /proc/<pid>/stat) over a window. Prints percent of one core.

    .venv/bin/python scripts/idle_cpu.py [--in-process] [PORT [WINDOW_S [serve options...]]]

On the default backend (``rig.backend = "sim"``) the simulator is the daemon's child: the
daemon and the simulator process are reported separately, and their sum. The machine's
load average (1, 5, 15 min) at the window's start and end is printed with them: on a
shared machine a figure means little without it.
``--in-process``: the emulators in the daemon's interpreter (``rig.backend =
"sim-in-process"``, through a config written for the run), one process.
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
    in_process = "--in-process" in argv
    argv = [a for a in argv if a != "--in-process"]
    port = int(argv[0]) if argv else 8765
    window = float(argv[1]) if len(argv) > 1 else 30.0
    data = tempfile.mkdtemp()
    env = {**os.environ, "GRAINCTL_DATA_DIR": data, "GRAINCTL_API_TOKEN": "x" * 32}
    extra = argv[2:]
    if in_process:
        config = Path(data) / "sim-in-process.toml"
        text = (ROOT / "config.toml").read_text()
        if 'backend = "sim"' not in text:
            raise SystemExit("config.toml: no 'backend = \"sim\"' line to replace")
        config.write_text(text.replace('backend = "sim"', 'backend = "sim-in-process"', 1))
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
        sim = None if in_process else _sim_child(proc.pid)
        if not in_process and sim is None:
            raise SystemExit("the daemon has no simulator child (is rig.backend 'sim'?)")
        hz = os.sysconf("SC_CLK_TCK")
        load_a = os.getloadavg()
        a, ta = _ticks(proc.pid), time.monotonic()
        sa = _ticks(sim) if sim is not None else 0
        time.sleep(window)
        b, tb = _ticks(proc.pid), time.monotonic()
        sb = _ticks(sim) if sim is not None else 0
        span = tb - ta
        load = " -> ".join(" ".join(f"{x:.2f}" for x in la) for la in (load_a, os.getloadavg()))
        pct = 100.0 * (b - a) / hz / span
        if sim is None:
            print(
                f"idle CPU (emulators in the daemon): {pct:.1f} % of one core over {span:.0f} s"
                f" (load average {load})"
            )
        else:
            spct = 100.0 * (sb - sa) / hz / span
            print(
                f"idle CPU over {span:.0f} s, percent of one core: daemon {pct:.1f} %, "
                f"simulator process {spct:.1f} %, together {pct + spct:.1f} % "
                f"(load average {load})"
            )
    finally:
        proc.terminate()
        proc.wait(20)


if __name__ == "__main__":
    main()
