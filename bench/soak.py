"""A bounded soak of the daemon on loopback.

``grainctl bench soak --json [--seconds N]`` (or ``python -m bench.soak``) serves the
simulated rig in this process while a load process runs pollers (``/api/status`` and
``/api/trials`` at ``POLL_HZ`` each) and event-stream subscribers, and simulated
manipulation trials (method ``baseline``) run back to back for the given time. Prints:

- ``dropped_steps``: steps recorded in the store that a subscriber was not told of (as a
  ``step`` event), plus announced steps the store lacks, summed over subscribers; must be 0
- ``missed_heartbeats``: legs faults seen (trials ended ``fault`` with a legs fault in
  ``/api/status`` ``last_fault``, and distinct legs faults the pollers saw)
- ``rss_mb_start``, ``rss_mb_end``, ``rss_growth_mb``: the server process's resident
  memory (VmRSS) after ``WARMUP_TRIALS`` trials and at the end, MB (and per trial after
  the warm-up)
- ``rss_growth_mb_per_trial_first_half``, ``..._second_half``: the growth per trial over
  the first and the second half of the trials after the warm-up (None with fewer than 2
  such trials); a plateau shows as a second half near 0
- ``rss_mb_after_each_trial``: VmRSS after each trial, MB
- ``trial_wall_s``: each trial's wall time from its start to the daemon letting go of it,
  s (a daemon that slows down over the hours shows here)
- ``camera_max_gap_s``: the longest time without a depth frame reaching the daemon, s
  (a gap over the camera's 2 s timeout is a ``CameraSilent`` fault during a trial)
- ``control_loop_stalls``: supervision ticks of the legs' bus late by more than a
  watchdog feed period (``OdriveBus.late_ticks``)
- ``status_p99_ms``: the 99th percentile of ``GET /api/status`` latency under the load
- ``trials_run``, ``trials_faulted``, ``steps_recorded``, ``poll_errors``, ``seconds``
"""

from __future__ import annotations

import argparse
import asyncio
import json
import logging
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from bench.api import AUTH, TOKEN, Countdown, ServerThread, spawn_load

logger = logging.getLogger(__name__)

SECONDS = 60.0
QUICK_SECONDS = 10.0
POLLERS = 16
POLL_HZ = 10.0
SUBSCRIBERS = 4
SPEEDUP = 100.0
MAX_STEPS = 6  # per trial
WARMUP_TRIALS = 3  # memory growth is counted from the end of these (caches fill)
_TERMINAL = ("completed", "aborted", "fault", "estopped", "interrupted")


def vm_rss_mb() -> float:
    """This process's resident memory, MB (from /proc/self/status)."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0  # kB
    raise RuntimeError("VmRSS not in /proc/self/status")


def rss_growth_halves(
    samples: list[float], warmup: int = WARMUP_TRIALS
) -> tuple[float | None, float | None]:
    """MB per trial over the first and the second half of the trials after the first
    ``warmup``, from ``samples`` (the RSS after each trial); None for a half without a
    trial."""
    points = samples[max(0, warmup - 1) :]
    n = len(points) - 1  # trials after the warm-up (the first point ends the warm-up)
    mid = n // 2
    first = (points[mid] - points[0]) / mid if mid > 0 else None
    second = (points[-1] - points[mid]) / (n - mid) if n - mid > 0 else None
    return first, second


def _settings() -> Any:
    from grainctl.config import load_settings
    from grainctl.trials.profiles import sim_settings

    return sim_settings(load_settings(), SPEEDUP)


def _pct(values: list[float], q: float) -> float:
    if not values:
        return float("nan")
    ordered = sorted(values)
    k = min(len(ordered) - 1, max(0, round(q / 100.0 * (len(ordered) - 1))))
    return ordered[k]


async def _load(url: str, pollers: int, hz: float, subscribers: int) -> dict[str, Any]:
    """The load process: pollers and subscribers until a line arrives on stdin."""
    import httpx

    stop = asyncio.Event()
    latencies: list[float] = []
    errors = 0
    leg_faults: set[str] = set()
    announced: list[set[tuple[int, int]]] = [set() for _ in range(subscribers)]
    connected = Countdown(pollers + subscribers)

    async def poller(client: httpx.AsyncClient) -> None:
        nonlocal errors
        connected.one()
        period = 1.0 / hz
        while not stop.is_set():
            t0 = time.perf_counter()
            try:
                r = await client.get("/api/status")
                latencies.append(time.perf_counter() - t0)
                r.raise_for_status()
                for device, reason in r.json().get("last_fault", {}).items():
                    if "leg" in device:
                        leg_faults.add(f"{device}: {reason}")
                (await client.get("/api/trials")).raise_for_status()
            except httpx.HTTPError:
                errors += 1
            await asyncio.sleep(max(0.0, period - (time.perf_counter() - t0)))

    async def subscriber(client: httpx.AsyncClient, seen: set[tuple[int, int]]) -> None:
        nonlocal errors
        try:
            async with client.stream("GET", "/api/events") as r:
                connected.one()
                kind = ""
                async for line in r.aiter_lines():
                    if line.startswith("event: "):
                        kind = line[7:]
                    elif line.startswith("data: ") and kind == "step":
                        data = json.loads(line[6:])
                        seen.add((int(data["trial_id"]), int(data["index"])))
        except httpx.HTTPError:
            if not stop.is_set():
                errors += 1

    async def wait_stdin() -> None:
        await asyncio.to_thread(sys.stdin.readline)
        await asyncio.sleep(1.0)  # the last trial's events reach every subscriber
        stop.set()

    timeout = httpx.Timeout(30.0)
    async with httpx.AsyncClient(base_url=url, timeout=timeout) as client:
        subs = [asyncio.create_task(subscriber(client, s)) for s in announced]
        polls = [asyncio.create_task(poller(client)) for _ in range(pollers)]
        await connected.done.wait()
        print("ready", flush=True)
        await wait_stdin()
        await asyncio.gather(*polls)
        for task in subs:
            task.cancel()
        await asyncio.gather(*subs, return_exceptions=True)
    return {
        "latencies": latencies,
        "errors": errors,
        "leg_faults": sorted(leg_faults),
        "announced": [sorted(s) for s in announced],
    }


def _start_load(url: str, pollers: int, subscribers: int) -> subprocess.Popen[str]:
    return spawn_load("bench.soak", f"_load({url!r}, {pollers}, {POLL_HZ!r}, {subscribers})")


def _start(client: Any, body: dict[str, Any]) -> int:
    """Start a trial; while the daemon refuses (409: a fault latched again), reset it
    and retry, for at most 30 s."""
    deadline = time.monotonic() + 30.0
    while True:
        r = client.post("/api/trials", json=body, headers=AUTH)
        if r.status_code != 409 or time.monotonic() > deadline:
            r.raise_for_status()
            return int(r.json()["id"])
        logger.warning("trial refused (%s); resetting", r.json().get("detail"))
        client.post("/api/reset", headers=AUTH)
        time.sleep(0.2)


def _run_trial(client: Any, seed: int) -> dict[str, Any]:
    """One simulated trial to its end, until the daemon has let go of it (so that the
    memory sample follows the trial's clean-up); after a fault, the daemon is reset."""
    body = {"kind": "manipulate", "task": "single", "method": "baseline", "seed": seed}
    trial_id = _start(client, {**body, "max_steps": MAX_STEPS})
    deadline = time.monotonic() + 120.0
    while True:
        trial: dict[str, Any] = client.get(f"/api/trials/{trial_id}").json()
        if trial["status"] in _TERMINAL:
            break
        if time.monotonic() > deadline:
            raise RuntimeError(f"trial {trial_id} did not end in 120 s")
        time.sleep(0.05)
    deadline = time.monotonic() + 10.0
    while client.get("/api/status").json()["trial"] is not None:
        if time.monotonic() > deadline:
            raise RuntimeError(f"trial {trial_id} did not leave the daemon")
        time.sleep(0.05)
    if trial["status"] != "completed":
        client.post("/api/reset", headers=AUTH)  # a refusal is retried by _start
    return trial


def run(
    quick: bool = False,
    seconds: float | None = None,
    pollers: int = POLLERS,
    subscribers: int = SUBSCRIBERS,
) -> dict[str, Any]:
    import httpx

    from grainctl.api import create_app

    logging.getLogger("httpx").setLevel(logging.WARNING)  # one line per poll otherwise
    duration = float(seconds if seconds is not None else QUICK_SECONDS if quick else SECONDS)
    with tempfile.TemporaryDirectory(prefix="grainctl-soak-") as tmp:
        app = create_app(_settings(), token=TOKEN, data_dir=tmp, preload_model=False)
        trials: list[dict[str, Any]] = []
        legs_faulted = 0
        with (
            ServerThread(app, name="soak-api-server") as server,
            httpx.Client(base_url=server.url, timeout=30.0) as client,
        ):
            load = _start_load(server.url, pollers, subscribers)
            try:
                t_end = time.monotonic() + duration
                seed = 0
                rss_start = 0.0
                rss_samples: list[float] = []
                trial_wall_s: list[float] = []
                while len(trials) < WARMUP_TRIALS + 1 or time.monotonic() < t_end:
                    t0 = time.monotonic()
                    trial = _run_trial(client, seed)
                    trial_wall_s.append(round(time.monotonic() - t0, 2))
                    # only what the summary needs: this process's memory is measured
                    trials.append({"id": trial["id"], "status": trial["status"]})
                    if trial["status"] == "fault":
                        faults = client.get("/api/status").json().get("last_fault", {})
                        legs_faulted += any("leg" in d for d in faults)
                    if seed == WARMUP_TRIALS - 1:
                        rss_start = vm_rss_mb()
                    rss_samples.append(round(vm_rss_mb(), 1))
                    seed += 1
                rss_end = vm_rss_mb()
                rig = app.state.daemon.rig
                camera_gap = rig.camera.stats.max_gap_s if rig.camera is not None else None
                stalls = rig.legs.late_ticks if rig.legs is not None else None
                recorded: set[tuple[int, int]] = set()
                for t in trials:
                    full = client.get(f"/api/trials/{t['id']}").json()
                    recorded |= {(int(t["id"]), int(s["index"])) for s in full["steps"]}
            finally:
                out, _ = load.communicate("stop\n", timeout=60.0)
        result = json.loads(out.strip().splitlines()[-1])
    dropped = sum(len(recorded ^ {tuple(p) for p in seen}) for seen in result["announced"])
    first_half, second_half = rss_growth_halves(rss_samples)
    return {
        "seconds": duration,
        "pollers": pollers,
        "poll_hz": POLL_HZ,
        "subscribers": subscribers,
        "trials_run": len(trials),
        "trials_faulted": sum(t["status"] != "completed" for t in trials),
        "steps_recorded": len(recorded),
        "dropped_steps": dropped,
        "missed_heartbeats": legs_faulted + len(result["leg_faults"]),
        "camera_max_gap_s": _round(camera_gap, 3),
        "control_loop_stalls": stalls,
        "leg_faults": result["leg_faults"],
        "poll_errors": result["errors"],
        "status_requests": len(result["latencies"]),
        "status_p99_ms": round(_pct(result["latencies"], 99.0) * 1e3, 2),
        "rss_mb_start": round(rss_start, 1),
        "rss_mb_end": round(rss_end, 1),
        "rss_growth_mb": round(rss_end - rss_start, 1),
        "rss_growth_mb_per_trial": round(
            (rss_end - rss_start) / max(1, len(trials) - WARMUP_TRIALS), 2
        ),
        "rss_growth_mb_per_trial_first_half": _round(first_half),
        "rss_growth_mb_per_trial_second_half": _round(second_half),
        "rss_mb_after_each_trial": rss_samples,
        "trial_wall_s": trial_wall_s,
    }


def _round(value: float | None, digits: int = 2) -> float | None:
    return None if value is None else round(value, digits)


def parse_options(argv: list[str]) -> dict[str, Any]:
    p = argparse.ArgumentParser(prog="grainctl bench soak")
    p.add_argument("--seconds", type=float, default=SECONDS, help="how long trials run")
    p.add_argument("--pollers", type=int, default=POLLERS)
    p.add_argument("--subscribers", type=int, default=SUBSCRIBERS)
    return vars(p.parse_args(argv))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench.soak")
    p.add_argument("--json", action="store_true")
    p.add_argument("--quick", action="store_true")
    args, rest = p.parse_known_args(argv)
    out = run(quick=args.quick, **parse_options(rest))
    print(json.dumps(out, indent=None if args.json else 2, sort_keys=True))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
