"""The idle daemon's CPU: start ``grainctl serve`` (simulated rig, a fresh data folder),
wait for /api/health and a settling period, then read the process's utime + stime (all
threads, /proc/<pid>/stat) over a window. Prints percent of one core.

    .venv/bin/python scripts/idle_cpu.py [PORT [WINDOW_S [grainctl serve options...]]]
"""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import time
import urllib.request

SETTLE_S = 10.0


def _ticks(pid: int) -> int:
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return int(fields[11]) + int(fields[12])  # utime, stime (clock ticks)


def main() -> None:
    port = int(sys.argv[1]) if len(sys.argv) > 1 else 8765
    window = float(sys.argv[2]) if len(sys.argv) > 2 else 30.0
    env = {**os.environ, "GRAINCTL_DATA_DIR": tempfile.mkdtemp(), "GRAINCTL_API_TOKEN": "x" * 32}
    cmd = [".venv/bin/grainctl", "serve", "--port", str(port), *sys.argv[3:]]
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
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
        hz = os.sysconf("SC_CLK_TCK")
        a, ta = _ticks(proc.pid), time.monotonic()
        time.sleep(window)
        b, tb = _ticks(proc.pid), time.monotonic()
        pct = 100.0 * (b - a) / hz / (tb - ta)
        print(f"idle CPU: {pct:.1f} % of one core over {tb - ta:.0f} s")
    finally:
        proc.terminate()
        proc.wait(20)


if __name__ == "__main__":
    main()
