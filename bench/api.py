"""API benchmark: the daemon on the simulated rig, run as ``grainctl serve`` runs it (its own
process, the simulator its child), under dashboard-like load.

``grainctl bench api --json`` prints one JSON object:

- ``status_p99_ms`` (and ``_p50``): ``GET /api/status`` round trips seen by 8 clients, each
  polling every ``poll_interval_s`` (its own connection, the clients' phases spread over
  the period, as independent dashboards would be), while 4 clients follow
  ``GET /api/events`` and manipulation trials run; the load runs in a separate process
  for at least 10 s (the whole loaded phase), its clients minimal HTTP/1.1 keep-alive
  connections on asyncio streams (as a browser's requests cost little on the client
  side; a Python HTTP library's own time and CPU would count in the figures);
- ``status_p99_floor_ms`` (and ``_p50``): the same load, for as long, against a minimal
  app served the same way (its own process, uvicorn with the daemon's server settings)
  that answers ``/api/status`` with a stored copy of the daemon's last status document
  and streams it to the subscribers: what this machine, uvicorn and FastAPI give with no
  daemon and no simulator behind them;
- ``step_time_ratio_under_load``: the median step wall time of the trials run under that
  load over the median of the same trials (same seeds) run without it. A step's wall
  time is the time between two consecutive recorded excavations of a trial (perception,
  decision, motion at the simulator's speedup, settling, the store's write).

The trials are started and watched from this process, the load comes from a third: the
server's interpreter holds only what ``grainctl serve`` holds (a client in it would take
the interpreter from the server thread, which the floor's server does not pay for).

The trials: ``task single``, ``method grain`` (the shipped model), seeds 1, 2, ... until
the unloaded phase has lasted ``min_load_s``, after one warm-up trial, on the simulated
rig at ``SPEEDUP``. A trial that ends in a device fault (on a busy machine the
emulators or the legs' watchdog feed can be starved) is run again after a reset; the
count is ``trial_faults``.
"""

from __future__ import annotations

import asyncio
import itertools
import json
import os
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

TOKEN = "bench-token"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
POLLERS = 8
SUBSCRIBERS = 4
MIN_LOAD_S = 10.0
POLL_INTERVAL_S = 0.05  # each poller: 20 requests/s (160/s in all)
SPEEDUP = 20.0
ROOT = Path(__file__).resolve().parent.parent
_TERMINAL = ("completed", "aborted", "fault", "estopped", "interrupted")


class ServerThread:
    """uvicorn serving ``app`` on a free loopback port, in a thread with its own event
    loop (the lifespan opens the daemon there); a context manager."""

    def __init__(self, app: Any, *, name: str = "api-server") -> None:
        import uvicorn

        from grainctl.serve import server_config

        # IPPROTO_TCP named: asyncio sets TCP_NODELAY only on sockets whose proto says TCP,
        # and without it each response waits ~40 ms for the client's delayed ACK (Nagle)
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM, socket.IPPROTO_TCP)
        self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self._sock.bind(("127.0.0.1", 0))
        self.port = int(self._sock.getsockname()[1])
        self.url = f"http://127.0.0.1:{self.port}"
        # open event streams would hold a graceful shutdown forever
        config = server_config(
            app,
            log_level="warning",
            access_log=False,
            timeout_graceful_shutdown=1,
        )
        self.server = uvicorn.Server(config)
        self._thread = threading.Thread(
            target=self.server.run, kwargs={"sockets": [self._sock]}, name=name
        )

    def __enter__(self) -> ServerThread:
        self._thread.start()
        deadline = time.monotonic() + 60.0
        while not self.server.started:
            if not self._thread.is_alive():
                raise RuntimeError("the API server did not start")
            if time.monotonic() > deadline:
                self.close()
                raise RuntimeError("the API server did not start within 60 s")
            time.sleep(0.02)
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        self.server.should_exit = True
        if self._thread.is_alive():
            self._thread.join(timeout=30.0)
        self._sock.close()


def _pct(values: list[float], q: float) -> float:
    ordered = sorted(values)
    k = min(len(ordered) - 1, max(0, round(q / 100.0 * (len(ordered) - 1))))
    return ordered[k]


def _settings() -> Any:
    from grainctl.config import load_settings
    from grainctl.trials.profiles import sim_settings

    # the default backend: the simulator as the daemon's child process
    return sim_settings(load_settings(), SPEEDUP)


class _Faulted(Exception):
    pass


def _trial(client: Any, seed: int) -> list[float]:
    """One trial; the wall time of each of its steps after the first, s. The trial is
    watched through ``GET /api/status`` (small) and read in full once it has ended."""
    body = {"kind": "manipulate", "task": "single", "method": "grain", "seed": seed}
    r = client.post("/api/trials", json=body, headers=AUTH)
    r.raise_for_status()
    trial_id = r.json()["id"]
    deadline = time.monotonic() + 300.0
    while True:
        st = client.get("/api/status").json()
        seen = [t for t in (st["trial"], st["last_trial"]) if t and t["id"] == trial_id]
        if seen and seen[0]["status"] in _TERMINAL:
            break
        if time.monotonic() > deadline:
            raise RuntimeError(f"trial {trial_id} did not end")
        time.sleep(0.1)
    trial = client.get(f"/api/trials/{trial_id}").json()
    if trial["status"] == "fault":
        raise _Faulted(trial["reason"])
    if trial["status"] != "completed":
        raise RuntimeError(f"trial {trial_id} ended {trial['status']}: {trial['reason']}")
    done = [s["recorded_at"] for s in trial["steps"] if s["action"] is not None]
    return [b - a for a, b in itertools.pairwise(done)]


def _trial_retried(client: Any, seed: int, faults: list[str]) -> list[float]:
    """:func:`_trial`, run again after a device fault (reset first), at most 3 times."""
    for _ in range(3):
        try:
            return _trial(client, seed)
        except _Faulted as err:
            faults.append(str(err))
            deadline = time.monotonic() + 10.0
            while client.get("/api/status").json()["trial"] is not None:
                if time.monotonic() > deadline:
                    raise RuntimeError("the faulted trial did not end") from None
                time.sleep(0.05)
            client.post("/api/reset", headers=AUTH).raise_for_status()
    raise RuntimeError(f"seed {seed}: three device faults in a row: {faults[-3:]}")


def spawn_load(module: str, call: str) -> subprocess.Popen[str]:
    """Run ``asyncio.run(<module>.<call>)`` in a child process (the load must not share
    the server's interpreter); returns once it prints "ready" (every client connected).
    Writing "stop" to its stdin ends it; its last stdout line is the result's JSON."""
    code = (
        f"import asyncio, json, {module} as b; print(json.dumps(asyncio.run(b.{call})), flush=True)"
    )
    proc = subprocess.Popen(
        [sys.executable, "-c", code],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
        cwd=str(ROOT),
    )
    assert proc.stdout is not None
    line = proc.stdout.readline()
    if line.strip() != "ready":
        proc.kill()
        proc.wait()
        raise RuntimeError(f"the load process did not start: {line!r}")
    return proc


def _start_load(url: str, interval_s: float) -> subprocess.Popen[str]:
    return spawn_load("bench.api", f"_load({url!r}, {interval_s!r})")


def _stop_load(proc: subprocess.Popen[str]) -> dict[str, Any]:
    out, _ = proc.communicate("stop\n", timeout=60.0)
    result: dict[str, Any] = json.loads(out.strip().splitlines()[-1])
    return result


class Countdown:
    """Set once ``count`` clients have called :meth:`one` (every load client connected)."""

    def __init__(self, count: int) -> None:
        self.left = count
        self.done = asyncio.Event()

    def one(self) -> None:
        self.left -= 1
        if self.left <= 0:
            self.done.set()


class _Conn:
    """A minimal HTTP/1.1 keep-alive client on asyncio streams: the load measures the
    server, not a Python HTTP library (httpx spent more CPU per request than the handler
    on this 2-core machine, and its latency counted in the figures). Responses must carry
    a ``Content-Length`` (the API's JSON responses do)."""

    def __init__(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        self.reader, self.writer = reader, writer

    @classmethod
    async def open(cls, url: str) -> _Conn:
        host, port = url.removeprefix("http://").split(":")
        return cls(*await asyncio.open_connection(host, int(port), limit=1 << 22))

    async def head(self, path: str) -> tuple[int, dict[str, str]]:
        """Send ``GET path``; read the status line and the headers."""
        self.writer.write(f"GET {path} HTTP/1.1\r\nHost: bench\r\n\r\n".encode())
        raw = await self.reader.readuntil(b"\r\n\r\n")
        lines = raw.decode("latin-1").split("\r\n")
        headers = dict(h.lower().split(": ", 1) for h in lines[1:] if ": " in h)
        return int(lines[0].split(" ", 2)[1]), headers

    async def get(self, path: str) -> int:
        """``GET path``; the status code (the body is read and dropped)."""
        code, headers = await self.head(path)
        if "content-length" not in headers:
            raise ConnectionError(f"GET {path}: no Content-Length")
        await self.reader.readexactly(int(headers["content-length"]))
        return code

    def close(self) -> None:
        self.writer.close()


async def _load(url: str, interval_s: float) -> dict[str, Any]:
    """The load process: pollers and subscribers until a line arrives on stdin."""
    stop = asyncio.Event()
    latencies: list[float] = []
    errors = 0
    events = [0] * SUBSCRIBERS
    connected = Countdown(POLLERS + SUBSCRIBERS)

    async def poller(i: int) -> None:
        nonlocal errors
        c = await _Conn.open(url)
        try:
            await c.get("/api/health")
            connected.one()
            await connected.done.wait()
            # independent clients: each polls at its own phase of the period
            nxt = time.perf_counter() + interval_s * i / POLLERS
            await asyncio.sleep(interval_s * i / POLLERS)
            while not stop.is_set():
                t = time.perf_counter()
                try:
                    code = await asyncio.wait_for(c.get("/api/status"), 10.0)
                except (OSError, asyncio.IncompleteReadError, TimeoutError):
                    errors += 1
                    c.close()
                    c = await _Conn.open(url)
                else:
                    if code == 200:
                        latencies.append((time.perf_counter() - t) * 1000.0)
                    else:
                        errors += 1
                nxt += interval_s
                await asyncio.sleep(max(0.0, nxt - time.perf_counter()))
        finally:
            c.close()

    async def subscriber(i: int) -> None:
        c = await _Conn.open(url)
        try:
            code, _ = await c.head("/api/events")
            if code != 200:
                raise ConnectionError(f"GET /api/events answered {code}")
            connected.one()
            while not stop.is_set():
                get = asyncio.ensure_future(c.reader.readline())
                halt = asyncio.ensure_future(stop.wait())
                done, _ = await asyncio.wait({get, halt}, return_when=asyncio.FIRST_COMPLETED)
                if get not in done:
                    get.cancel()
                    break
                halt.cancel()
                # the stream is chunked: an event's lines arrive inside chunks
                if b"event:" in get.result():
                    events[i] += 1
        finally:
            c.close()

    async def stopper() -> None:
        await connected.done.wait()
        print("ready", flush=True)
        await asyncio.to_thread(sys.stdin.readline)
        stop.set()

    t0 = time.perf_counter()
    await asyncio.gather(
        *(poller(i) for i in range(POLLERS)),
        *(subscriber(i) for i in range(SUBSCRIBERS)),
        stopper(),
    )
    return {
        "latencies_ms": latencies,
        "errors": errors,
        "events": events,
        "duration_s": time.perf_counter() - t0,
    }


def _floor_app(doc: dict[str, Any]) -> Any:
    """A minimal app with the routes the load uses; ``/api/status`` answers ``doc``."""
    from fastapi import FastAPI
    from fastapi.responses import JSONResponse, StreamingResponse

    app = FastAPI()
    body = json.dumps(doc)

    @app.get("/api/health")
    async def health() -> dict[str, str]:
        return {"status": "ok"}

    @app.get("/api/status")
    async def status() -> JSONResponse:
        return JSONResponse(doc)

    @app.get("/api/events")
    async def events() -> StreamingResponse:
        async def stream() -> Any:
            while True:
                yield f"event: status\ndata: {body}\n\n"
                await asyncio.sleep(0.5)

        return StreamingResponse(stream(), media_type="text/event-stream")

    return app


class ServerProcess:
    """A server in its own process on a free loopback port, up once ``/api/health``
    answers; a context manager (SIGINT on exit: uvicorn's graceful shutdown, the
    lifespan's included). Its output goes to ``log`` (a pipe nobody reads would fill
    and stop the server at a log line)."""

    def __init__(
        self, argv: list[str], env: dict[str, str], port: int, log: Path, *, name: str
    ) -> None:
        self.port = port
        self.url = f"http://127.0.0.1:{port}"
        self._name = name
        self._log = log
        with log.open("wb") as out:
            self._proc = subprocess.Popen(
                argv, env={**os.environ, **env}, cwd=str(ROOT), stdout=out, stderr=out
            )

    def __enter__(self) -> ServerProcess:
        import httpx

        deadline = time.monotonic() + 180.0
        while True:
            if self._proc.poll() is not None:
                tail = self._log.read_text(errors="replace")[-2000:].strip()
                raise RuntimeError(f"{self._name} exited {self._proc.returncode}: {tail}")
            try:
                if httpx.get(f"{self.url}/api/health", timeout=1.0).status_code == 200:
                    return self
            except httpx.HTTPError:
                pass
            if time.monotonic() > deadline:
                self.close()
                raise RuntimeError(f"{self._name} did not answer /api/health within 180 s")
            time.sleep(0.2)

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        if self._proc.poll() is None:
            self._proc.send_signal(signal.SIGINT)
            try:
                self._proc.wait(timeout=30.0)
            except subprocess.TimeoutExpired:
                self._proc.kill()
                self._proc.wait()


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def serve_floor(port: int, doc_path: str) -> None:
    """The floor's process: :func:`_floor_app` served as ``grainctl serve`` serves the
    daemon (:func:`grainctl.serve.server_config`, :class:`InterpreterTuning`)."""
    import uvicorn

    from grainctl.runtime import InterpreterTuning
    from grainctl.serve import server_config

    doc = json.loads(Path(doc_path).read_text())
    config = server_config(
        _floor_app(doc),
        host="127.0.0.1",
        port=port,
        log_level="warning",
        access_log=False,
        timeout_graceful_shutdown=1,
    )
    with InterpreterTuning():
        uvicorn.Server(config).run()


def _floor(doc: dict[str, Any], seconds: float, interval_s: float, tmp: Path) -> list[float]:
    """Status latencies (ms) of the load against :func:`_floor_app` for ``seconds``."""
    doc_path = tmp / "floor-status.json"
    doc_path.write_text(json.dumps(doc))
    port = _free_port()
    code = f"import bench.api as b; b.serve_floor({port}, {str(doc_path)!r})"
    argv = [sys.executable, "-c", code]
    with ServerProcess(argv, {}, port, tmp / "floor.log", name="the floor's server") as server:
        proc = _start_load(server.url, interval_s)
        try:
            time.sleep(seconds)
        finally:
            load = _stop_load(proc)
    latencies: list[float] = load["latencies_ms"]
    return latencies


def measure(
    *, min_load_s: float = MIN_LOAD_S, poll_interval_s: float = POLL_INTERVAL_S
) -> dict[str, Any]:
    import httpx

    from grainctl.config import dump_settings

    settings = _settings()
    with tempfile.TemporaryDirectory(prefix="grainctl-bench-api-") as name:
        tmp = Path(name)
        config = tmp / "bench.toml"
        config.write_text(dump_settings(settings))
        port = _free_port()
        argv = [sys.executable, "-m", "grainctl.cli", "serve", "--config", str(config)]
        env = {"GRAINCTL_DATA_DIR": str(tmp / "data"), "GRAINCTL_API_TOKEN": TOKEN}
        with (
            ServerProcess(
                [*argv, "--port", str(port)], env, port, tmp / "serve.log", name="grainctl serve"
            ) as server,
            httpx.Client(base_url=server.url, timeout=30.0) as client,
        ):
            faults: list[str] = []
            _trial_retried(client, 0, faults)  # warm-up: the model is loaded on first use
            base: list[float] = []
            seeds: list[int] = []
            t0 = time.monotonic()
            while time.monotonic() - t0 < min_load_s:
                seeds.append(len(seeds) + 1)
                base.extend(_trial_retried(client, seeds[-1], faults))
            base_s = time.monotonic() - t0
            proc = _start_load(server.url, poll_interval_s)
            try:
                t1 = time.monotonic()
                loaded: list[float] = []
                for seed in seeds:
                    loaded.extend(_trial_retried(client, seed, faults))
                while time.monotonic() - t1 < min_load_s:  # the load lasts min_load_s
                    time.sleep(0.1)
                loaded_s = time.monotonic() - t1
            finally:
                load = _stop_load(proc)
            doc = client.get("/api/status").json()
        floor = _floor(doc, load["duration_s"], poll_interval_s, tmp)
    lat = load["latencies_ms"]
    med_base, med_loaded = statistics.median(base), statistics.median(loaded)
    return {
        "status_p99_ms": _pct(lat, 99),
        "status_p50_ms": _pct(lat, 50),
        "status_max_ms": max(lat),
        "status_requests": len(lat),
        "status_p99_floor_ms": _pct(floor, 99),
        "status_p50_floor_ms": _pct(floor, 50),
        "status_errors": load["errors"],
        "status_requests_per_s": len(lat) / load["duration_s"],
        "sse_events_min": min(load["events"]),
        "load_s": round(load["duration_s"], 2),
        "pollers": POLLERS,
        "subscribers": SUBSCRIBERS,
        "poll_interval_s": poll_interval_s,
        "step_time_ratio_under_load": med_loaded / med_base,
        "step_ms_median": round(1000.0 * med_base, 2),
        "step_ms_median_under_load": round(1000.0 * med_loaded, 2),
        "steps": len(base),
        "steps_under_load": len(loaded),
        "trials": len(seeds),
        "unloaded_s": round(base_s, 2),
        "loaded_s": round(loaded_s, 2),
        "speedup": SPEEDUP,
        "backend": settings.rig.backend,
        "method": "grain",
        # trials run again after a device fault of the simulated rig (a starved emulator
        # or watchdog feed on a busy machine); their steps are not counted
        "trial_faults": len(faults),
    }


def run(quick: bool = False) -> dict[str, Any]:
    result = measure(min_load_s=3.0 if quick else MIN_LOAD_S)
    result["quick"] = quick
    return result


if __name__ == "__main__":
    print(json.dumps(run(quick="--quick" in sys.argv), sort_keys=True))
