"""The drivers' tests on a busy machine: start busy-loop processes (4 by default, one
pure-Python spin each, as other jobs sharing the cores would be), run ``pytest
tests/drivers`` several times (5 by default), report how many runs passed, and stop the
busy loops whatever happens (an error, ^C, a run that hangs past its limit).

    .venv/bin/python scripts/busy_drivers.py [--busy N] [--runs N] [--timeout S] [pytest args...]

Prints one line per run and the result (``passed K of N``); exits 0 only when every run
passed. Each run's output goes to ``<temp dir>/run-<k>.log`` (printed at the end).
"""

from __future__ import annotations

import argparse
import contextlib
import os
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator, Sequence
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
SPIN = "while True: pass"


@contextlib.contextmanager
def busy_loops(n: int) -> Iterator[list[subprocess.Popen[bytes]]]:
    """``n`` spinning processes while inside; each is ended (SIGTERM, then SIGKILL) on the
    way out however it is left."""
    procs: list[subprocess.Popen[bytes]] = []
    try:
        for _ in range(n):
            procs.append(
                subprocess.Popen(
                    [sys.executable, "-c", SPIN],
                    stdin=subprocess.DEVNULL,
                    stdout=subprocess.DEVNULL,
                    stderr=subprocess.DEVNULL,
                )
            )
        yield procs
    finally:
        for p in procs:
            if p.poll() is None:
                p.terminate()
        for p in procs:
            try:
                p.wait(timeout=5)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(timeout=5)


def run_once(log: Path, pytest_args: Sequence[str], timeout_s: float) -> tuple[bool, str]:
    """One ``pytest tests/drivers`` run: passed, and its summary line."""
    cmd = [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "tests/drivers"]
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    with log.open("wb") as out:
        proc = subprocess.Popen(
            [*cmd, *pytest_args], cwd=ROOT, env=env, stdout=out, stderr=subprocess.STDOUT,
            start_new_session=True,  # its own group: a run past its limit is ended whole
        )  # fmt: skip
        try:
            rc = proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
            return False, f"over {timeout_s:.0f} s, killed"
        except BaseException:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
            raise
    lines = [ln for ln in log.read_text(errors="replace").splitlines() if ln.strip()]
    return rc == 0, (lines[-1] if lines else f"exit {rc}")


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--busy", type=int, default=4, help="busy-loop processes (default 4)")
    ap.add_argument("--runs", type=int, default=5, help="pytest runs (default 5)")
    ap.add_argument("--timeout", type=float, default=1200.0, help="one run's limit, s")
    args, pytest_args = ap.parse_known_args(argv)
    if args.busy < 0 or args.runs < 1 or not args.timeout > 0:
        ap.error("--busy >= 0, --runs >= 1, --timeout > 0")
    logs = Path(tempfile.mkdtemp(prefix="grainctl-busy-drivers-"))
    passed = 0
    print(f"{args.busy} busy loops on {os.cpu_count()} cores; {args.runs} runs", flush=True)
    with busy_loops(args.busy):
        for k in range(1, args.runs + 1):
            t0 = time.monotonic()
            ok, summary = run_once(logs / f"run-{k}.log", pytest_args, args.timeout)
            passed += ok
            took = time.monotonic() - t0
            verdict = "pass" if ok else "FAIL"
            print(f"run {k}: {verdict} in {took:.0f} s: {summary}", flush=True)
    print(f"passed {passed} of {args.runs} (logs in {logs})", flush=True)
    return 0 if passed == args.runs else 1


if __name__ == "__main__":
    raise SystemExit(main())
