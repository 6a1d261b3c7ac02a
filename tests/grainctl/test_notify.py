"""Webhooks: signed deliveries to receivers on loopback, retries, drops, the daemon's hooks."""

from __future__ import annotations

import asyncio
import hashlib
import hmac
import json
import logging
import socket
from collections.abc import AsyncIterator, Iterable
from pathlib import Path
from typing import Any

import pytest

from firmware_protocol import cansimple as cs
from grainctl.config import NotifySettings, parse_settings
from grainctl.daemon import Daemon
from grainctl.errors import ConfigError
from grainctl.events import EventBus
from grainctl.notify import Notifier, sign, verify
from grainctl.requests import TrialRequest
from grainctl.rigstate import RigState
from grainctl.store import TrialStatus, TrialStore
from tests.grainctl.api.support import sim_settings

SECRET = "test-secret"
WAIT_S = 30.0  # generous: the machine may be loaded


class Request:
    def __init__(self, headers: dict[str, str], body: bytes, status: int) -> None:
        self.headers, self.body, self.status = headers, body, status

    @property
    def doc(self) -> dict[str, Any]:
        doc: dict[str, Any] = json.loads(self.body)
        return doc


class Receiver:
    """A webhook receiver on 127.0.0.1: answers ``statuses`` in turn, then 200; with
    ``hang``, takes the request and never answers."""

    def __init__(self, statuses: Iterable[int] = (), *, hang: bool = False) -> None:
        self.statuses = list(statuses)
        self.hang = hang
        self.requests: list[Request] = []
        self._arrived = asyncio.Event()
        self._stop = asyncio.Event()
        self._server: asyncio.Server | None = None

    @property
    def url(self) -> str:
        assert self._server is not None
        port = self._server.sockets[0].getsockname()[1]
        return f"http://127.0.0.1:{port}/hook"

    async def __aenter__(self) -> Receiver:
        self._server = await asyncio.start_server(self._handle, "127.0.0.1", 0)
        return self

    async def __aexit__(self, *exc: object) -> None:
        self._stop.set()
        assert self._server is not None
        self._server.close()
        await self._server.wait_closed()

    async def _handle(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        try:
            head = (await reader.readuntil(b"\r\n\r\n")).decode("latin-1").split("\r\n")
            headers = {}
            for line in head[1:]:
                name, _, value = line.partition(":")
                if name:
                    headers[name.strip().lower()] = value.strip()
            body = await reader.readexactly(int(headers.get("content-length", "0")))
            status = self.statuses.pop(0) if self.statuses else 200
            self.requests.append(Request(headers, body, status))
            self._arrived.set()
            if self.hang:
                await self._stop.wait()
                return
            writer.write(
                f"HTTP/1.1 {status} X\r\nContent-Length: 0\r\nConnection: close\r\n\r\n".encode()
            )
            await writer.drain()
        except (asyncio.IncompleteReadError, ConnectionError):
            pass
        finally:
            writer.close()

    async def wait(self, n: int = 1, event: str | None = None) -> list[Request]:
        """Once ``n`` requests (of ``event``) arrived, those requests."""

        def got() -> list[Request]:
            return [r for r in self.requests if event is None or r.doc["event"] == event]

        async with asyncio.timeout(WAIT_S):
            while len(got()) < n:
                self._arrived.clear()
                await self._arrived.wait()
        return got()


def refused_url() -> str:
    """A loopback URL where nothing listens (the port was just free)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    return f"http://127.0.0.1:{port}/hook"


def settings(*urls: str, **kw: Any) -> NotifySettings:
    return NotifySettings(urls=urls, secret=SECRET, **{"backoff_s": 0.05, **kw})


def verified(req: Request) -> dict[str, Any]:
    """The body, after checking its signature independently of grainctl.notify."""
    want = "sha256=" + hmac.new(SECRET.encode(), req.body, hashlib.sha256).hexdigest()
    assert hmac.compare_digest(req.headers["x-grainctl-signature"], want)
    doc = req.doc
    assert req.headers["x-grainctl-delivery"] == doc["id"]
    assert req.headers["x-grainctl-event"] == doc["event"]
    assert int(req.headers["x-grainctl-timestamp"]) == int(doc["time"])
    assert req.headers["content-type"] == "application/json"
    return doc


@pytest.fixture
async def bus_notifier() -> AsyncIterator[tuple[EventBus, list[Notifier]]]:
    """A bus, and the notifiers a test starts on it (closed at the end)."""
    bus = EventBus()
    started: list[Notifier] = []
    yield bus, started
    for n in started:
        await n.close()


async def start(bus: EventBus, started: list[Notifier], s: NotifySettings) -> Notifier:
    n = Notifier(s)
    await n.start(bus)
    started.append(n)
    return n


def trial_event(trial_id: int, status: str) -> dict[str, Any]:
    return {"id": trial_id, "kind": "manipulate", "status": status, "success": True}


# --- signing, config ---------------------------------------------------------------------


def test_signature_is_hmac_sha256_of_the_exact_body() -> None:
    body = b'{"event":"trial.completed"}'
    expected = hmac.new(b"k", body, hashlib.sha256).hexdigest()
    assert sign("k", body) == f"sha256={expected}"
    assert verify("k", body, sign("k", body))
    assert not verify("k", body + b" ", sign("k", body))
    assert not verify("other", body, sign("k", body))


@pytest.mark.parametrize(
    ("notify", "message"),
    [
        ({"urls": ["ftp://127.0.0.1/x"]}, "notify.urls"),
        ({"urls": ["127.0.0.1:8080/hook"]}, "notify.urls"),
        ({"urls": ["http:///hook"]}, "notify.urls"),
        ({"urls": ["http://127.0.0.1:99999/hook"]}, "notify.urls: .*port"),
        ({"events": ["trial.done"]}, "notify.events"),
        ({"tries": 0}, "notify.tries"),
        ({"hooks": []}, "notify.hooks: unknown key"),
    ],
)
def test_bad_notify_config_is_refused(notify: dict[str, Any], message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        parse_settings({"notify": notify})


def test_urls_need_a_secret_from_the_config_or_the_environment(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.delenv("GRAINCTL_NOTIFY_SECRET", raising=False)
    with pytest.raises(ConfigError, match="GRAINCTL_NOTIFY_SECRET"):
        Notifier(NotifySettings(urls=("http://127.0.0.1:9/x",)))
    Notifier(NotifySettings())  # no URLs: off, no secret needed
    monkeypatch.setenv("GRAINCTL_NOTIFY_SECRET", "from-env")
    n = Notifier(NotifySettings(urls=("http://127.0.0.1:9/x",), secret="from-file"))
    assert n.secret == "from-env"


# --- delivery ----------------------------------------------------------------------------


async def test_a_trial_end_is_sent_once_signed(
    bus_notifier: tuple[EventBus, list[Notifier]],
) -> None:
    bus, started = bus_notifier
    async with Receiver() as rx:
        n = await start(bus, started, settings(rx.url))
        bus.publish("trial", trial_event(7, "running"))  # not an end: not sent
        bus.publish("trial", trial_event(7, "completed"))
        bus.publish("trial", trial_event(7, "completed"))  # the same end published again
        bus.publish("trial", trial_event(8, "aborted"))
        got = await rx.wait(2)
        await n.close()
    docs = [verified(r) for r in got]
    assert [(d["event"], d["data"]["trial"]["id"]) for d in docs] == [
        ("trial.completed", 7),
        ("trial.aborted", 8),
    ]
    assert len(rx.requests) == 2 and docs[0]["id"] != docs[1]["id"]


async def test_a_receiver_failing_twice_gets_the_event_on_the_third_try(
    bus_notifier: tuple[EventBus, list[Notifier]],
) -> None:
    bus, started = bus_notifier
    async with Receiver([500, 503]) as rx:
        n = await start(bus, started, settings(rx.url, tries=3))
        bus.publish("trial", trial_event(1, "completed"))
        got = await rx.wait(3)
        await n.close()
    assert [r.status for r in got] == [500, 503, 200]
    assert len({r.body for r in got}) == 1  # the same delivery (id, time) on every try
    verified(got[2])
    assert (n.delivered, n.failed) == (1, 0)


async def test_tries_are_bounded_and_a_refusal_is_not_tried_again(
    bus_notifier: tuple[EventBus, list[Notifier]], caplog: pytest.LogCaptureFixture
) -> None:
    bus, started = bus_notifier
    caplog.set_level(logging.WARNING, logger="grainctl.notify")
    async with Receiver([500] * 10) as failing, Receiver([400]) as refusing:
        n = await start(bus, started, settings(failing.url, refusing.url, tries=3))
        bus.publish("trial", trial_event(1, "fault"))
        await failing.wait(3)
        await refusing.wait(1)
        async with asyncio.timeout(WAIT_S):
            while n.failed < 2:  # noqa: ASYNC110 (the counter is what is waited for)
                await asyncio.sleep(0.01)
        await n.close()
    assert len(failing.requests) == 3 and len(refusing.requests) == 1
    assert "HTTP 500" in caplog.text and "HTTP 400" in caplog.text
    assert "not delivered" in caplog.text


async def test_fault_and_estop_latches_are_sent_with_their_reasons(
    bus_notifier: tuple[EventBus, list[Notifier]],
) -> None:
    bus, started = bus_notifier
    async with Receiver() as rx:
        await start(bus, started, settings(rx.url, events=("fault", "estop")))
        bus.publish("state", {"state": "running", "reason": ""})
        bus.publish("fault", {"device": "leg0", "reason": "MOTOR_FAILED"})
        bus.publish("state", {"state": "fault", "reason": "leg0: MOTOR_FAILED"})
        bus.publish("trial", trial_event(3, "fault"))  # not among the events asked for
        bus.publish("state", {"state": "idle", "reason": ""})
        bus.publish("state", {"state": "estopped", "reason": "emergency stop requested"})
        got = await rx.wait(2)
    fault, estop = (verified(r) for r in got)
    assert fault["event"] == "fault"
    assert fault["data"] == {"reason": "leg0: MOTOR_FAILED", "devices": {"leg0": "MOTOR_FAILED"}}
    assert estop["event"] == "estop" and estop["data"]["reason"] == "emergency stop requested"


async def test_a_full_queue_drops_new_events_and_shutdown_drops_the_rest(
    bus_notifier: tuple[EventBus, list[Notifier]], caplog: pytest.LogCaptureFixture
) -> None:
    bus, started = bus_notifier
    caplog.set_level(logging.WARNING, logger="grainctl.notify")
    async with Receiver(hang=True) as rx:
        n = await start(bus, started, settings(rx.url, queue_size=2, shutdown_grace_s=0.1))
        bus.publish("trial", trial_event(1, "completed"))
        await rx.wait(1)  # under way, held by the receiver
        for i in range(2, 6):
            bus.publish("trial", trial_event(i, "completed"))
        await n.close()
    assert len(rx.requests) == 1
    # 2, 3 queued then dropped at shutdown with the one under way; 4, 5 found it full
    assert n.dropped == 5 and n.delivered == 0
    assert "queue is full" in caplog.text
    assert "shutdown: 3 notification(s) dropped" in caplog.text


# --- the daemon --------------------------------------------------------------------------


async def test_the_daemon_sends_a_signed_trial_completed_and_is_not_held_by_dead_urls(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    caplog.set_level(logging.WARNING, logger="grainctl.notify")
    async with Receiver() as rx, Receiver([500, 500]) as flaky, Receiver(hang=True) as dead:
        urls = [refused_url(), dead.url, rx.url, flaky.url]
        notify = {"urls": urls, "secret": SECRET, "backoff_s": 0.05, "shutdown_grace_s": 0.2}
        d = Daemon(sim_settings(notify=notify), data_dir=tmp_path, preload_model=False)
        await d.start()
        try:
            trial_id = await d.start_trial(
                TrialRequest(task="single", method="baseline", max_steps=2)
            )
            live = d.trial
            assert live is not None and live.task is not None
            await asyncio.wait_for(asyncio.shield(live.task), WAIT_S)
            trial = await d.dashboard.get_trial(trial_id)
            assert trial["status"] == "completed" and d.state is RigState.IDLE
            (got,) = await rx.wait(1, "trial.completed")
            doc = verified(got)
            assert doc["data"]["trial"]["id"] == trial_id
            assert doc["data"]["trial"]["status"] == "completed"
            assert doc["data"]["trial"]["method"] == "baseline"
            tries = await flaky.wait(3, "trial.completed")
            assert [r.status for r in tries] == [500, 500, 200] and tries[2].body == got.body
            assert dead.requests  # it took the request and never answered: still pending
            await d.estop()
            (stop,) = await rx.wait(1, "estop")
            assert verified(stop)["data"]["reason"] == "emergency stop requested"
        finally:
            await d.shutdown()
    assert "not delivered" in caplog.text  # the refused URL, logged
    assert "notification(s) dropped" in caplog.text  # the hanging one, at shutdown


async def test_the_daemon_sends_a_device_fault(tmp_path: Path) -> None:
    async with Receiver() as rx:
        notify = {"urls": [rx.url], "secret": SECRET, "events": ["fault", "trial.fault"]}
        # the emulators in this interpreter, to inject the fault
        settings = sim_settings(shared=False, notify=notify, rig={"backend": "sim-in-process"})
        d = Daemon(settings, data_dir=tmp_path, preload_model=False)
        await d.start()
        try:
            rig = d.rig
            assert rig is not None and rig.sim is not None and rig.sim.odrive is not None
            rig.sim.odrive.set_axis_error(0, cs.AxisError.MOTOR_FAILED)
            (got,) = await rx.wait(1, "fault")
        finally:
            await d.shutdown()
    doc = verified(got)
    assert "MOTOR_FAILED" in doc["data"]["reason"]
    assert "MOTOR_FAILED" in doc["data"]["devices"]["leg0"]


def test_serve_refuses_urls_without_a_secret_before_starting(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    from grainctl.serve import serve

    monkeypatch.delenv("GRAINCTL_NOTIFY_SECRET", raising=False)
    with pytest.raises(ConfigError, match="no secret"):
        serve(sim_settings(notify={"urls": [refused_url()]}))


async def test_trials_left_unfinished_are_sent_interrupted_at_start(tmp_path: Path) -> None:
    with TrialStore(tmp_path) as store:  # a trial a dead process left running
        left = store.create_trial("collect", "same_location", status=TrialStatus.RUNNING)
    async with Receiver() as rx:
        notify = {"urls": [rx.url], "secret": SECRET}
        d = Daemon(sim_settings(notify=notify), data_dir=tmp_path, preload_model=False)
        await d.start()
        try:
            (got,) = await rx.wait(1, "trial.interrupted")
        finally:
            await d.shutdown()
    trial = verified(got)["data"]["trial"]
    assert trial["id"] == left.id and trial["status"] == "interrupted"
