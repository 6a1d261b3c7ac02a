"""Faults injected into the simulated rig under a running daemon, end to end.

Each case starts a daemon behind its API on the simulated rig, starts a trial through
``POST /api/trials``, injects one fault into an emulator (or the trial store) once a
step is recorded, and checks the whole reaction: the daemon latches ``fault`` within
the fault's deadline (DESIGN.md section 8; the emulated boards at their real
deadlines), every actuator was commanded to stop, the
trial is recorded ``fault`` with the reason, its steps are intact and readable, the API
keeps answering, and after ``POST /api/reset`` a new trial runs in the same daemon.
"""

from __future__ import annotations

import asyncio
import errno
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest

from drivers.sim.odrive_emulator import FaultyBus
from firmware_protocol import cansimple as cs
from grainctl.daemon import Daemon
from tests.grainctl.reliability_helpers import Lab, lab

TERMINAL = ("completed", "aborted", "fault", "estopped", "interrupted")
# the status poll, the event loop's and the test thread's scheduling on a loaded machine
MARGIN_S = 0.35
GANTRY_TRIAL = {"kind": "collect", "method": "vary_both", "max_steps": 40, "seed": 1}
QUADRUPED_TRIAL = {
    "kind": "manipulate",
    "task": "quadruped",
    "method": "baseline",
    "max_steps": 40,
    "seed": 1,
}


def _motor_fails(lab: Lab, node: int) -> None:
    lab.odrive.set_axis_error(node, cs.AxisError.MOTOR_FAILED, persists=True)


def _fail_sends(code: int) -> Callable[[Lab], None]:
    def inject(lab: Lab) -> None:
        legs = lab.daemon.rig.legs  # type: ignore[union-attr]
        faulty = FaultyBus(legs._bus)  # type: ignore[union-attr, arg-type]
        legs._bus = faulty  # type: ignore[union-attr]
        faulty.fail_sends(code)
        lab.faulty_bus = faulty  # type: ignore[attr-defined]

    return inject


def _restore_sends(lab: Lab) -> None:
    lab.faulty_bus.restore()  # type: ignore[attr-defined]


@dataclass(frozen=True)
class Fault:
    """One injected fault and the reaction expected of the daemon."""

    id: str
    inject: Callable[[Lab], None]
    reason: str  # in the trial's reason and the daemon's
    deadline_s: float  # from the injection to the latched fault
    restore: Callable[[Lab], None] | None = None  # the fault goes away (None: it already did)
    recoverable: bool = True  # a reset clears it (else: 409, "still active")
    gantry_reaches: bool = True  # the gantry's wire still works (a stop can be seen on it)
    legs_hear: bool = True  # the CAN bus still carries the host's frames
    quadruped: bool = False
    settings: dict[str, dict[str, Any]] = field(default_factory=dict)


# fmt: off
FAULTS = [
    # --- gantry (GRBL on a pty) --------------------------------------------------------
    Fault("gantry-serial-eio", lambda lab: lab.grbl.unplug(), "gantry", 1.0,
          recoverable=False, gantry_reaches=False),
    Fault("gantry-alarm-1-hard-limit", lambda lab: lab.grbl.raise_alarm(1), "ALARM:1", 1.0),
    Fault("gantry-alarm-2-soft-limit", lambda lab: lab.grbl.raise_alarm(2), "ALARM:2", 1.0),
    Fault("gantry-alarm-3-reset-in-motion", lambda lab: lab.grbl.raise_alarm(3), "ALARM:3", 1.0),
    Fault("gantry-unexpected-reset-banner", lambda lab: lab.grbl.board_reset(), "gantry", 1.0),
    Fault("gantry-replies-delayed", lambda lab: lab.grbl.delay_replies(1.5), "gantry", 1.0,
          restore=lambda lab: lab.grbl.restore()),
    Fault("gantry-silent", lambda lab: lab.grbl.go_silent(), "gantry", 1.0,
          restore=lambda lab: lab.grbl.restore()),
    Fault("gantry-error-reply", lambda lab: lab.grbl.fail_next_line(9), "error:9", 1.0),
    # --- legs (ODrive CANSimple on a virtual bus) ----------------------------------------
    Fault("leg-heartbeats-stop", lambda lab: lab.odrive.stop_heartbeats(0), "leg0", 0.3,
          restore=lambda lab: lab.odrive.restore()),
    Fault("leg-leaves-closed-loop", lambda lab: lab.odrive.drop_closed_loop(0), "leg0", 0.3),
    # a motor failure persists (a one-shot error may be wiped by a Clear_Errors of the
    # arming leg, as on the board); the restore mends it
    Fault("leg-axis-error", lambda lab: _motor_fails(lab, 0), "MOTOR_FAILED", 0.3,
          restore=lambda lab: lab.odrive.restore()),
    Fault("leg-send-enobufs", _fail_sends(errno.ENOBUFS), "leg", 0.3,
          restore=_restore_sends, legs_hear=False),
    Fault("leg-send-bus-off", _fail_sends(errno.ENETDOWN), "leg", 0.3,
          restore=_restore_sends, legs_hear=False),
    Fault("quadruped-leg1-axis-error", lambda lab: _motor_fails(lab, 1), "leg1", 0.3,
          restore=lambda lab: lab.odrive.restore(), quadruped=True),
    Fault("quadruped-leg1-heartbeats-stop", lambda lab: lab.odrive.stop_heartbeats(1), "leg1",
          0.3, restore=lambda lab: lab.odrive.restore(), quadruped=True),
    # --- camera (RealSense software device) ----------------------------------------------
    Fault("camera-timeout", lambda lab: lab.camera.pause(), "camera", 2.0,
          restore=lambda lab: lab.camera.resume()),
    Fault("camera-all-zero-frames", lambda lab: lab.camera.send_zero_frames(True), "camera", 1.0,
          restore=lambda lab: lab.camera.send_zero_frames(False)),
    Fault("camera-all-invalid-frames", lambda lab: lab.camera.send_invalid_frames(True),
          "camera", 1.0, restore=lambda lab: lab.camera.send_invalid_frames(False)),
    Fault("camera-unplugged", lambda lab: lab.camera.unplug(), "camera", 2.0,
          recoverable=False),
]
# fmt: on


def _steps_intact(lab: Lab, trial_id: int) -> int:
    trial = lab.get(f"/api/trials/{trial_id}")
    indices = [s["index"] for s in trial["steps"]]
    assert indices == list(range(len(indices))), indices
    steps = lab.store.steps(trial_id)
    for s in steps:
        assert lab.store.load_frame(s).ndim == 2
    report = lab.store.check_integrity()
    assert report.ok, report.problems
    return len(steps)


PARAMS = [pytest.param(f, id=f.id) for f in FAULTS]


@pytest.mark.timeout(90)
@pytest.mark.parametrize("fault", PARAMS)
def test_fault_stops_everything_and_the_daemon_recovers(tmp_path: Path, fault: Fault) -> None:
    with lab(tmp_path, quadruped=fault.quadruped, **fault.settings) as rig:
        body = QUADRUPED_TRIAL if fault.quadruped else GANTRY_TRIAL
        trial_id = rig.start_trial(body)
        rig.wait(f"/api/trials/{trial_id}", lambda t: t["n_steps"] >= 1)
        assert rig.get("/api/status")["state"] == "running"

        t0 = time.monotonic()
        fault.inject(rig)
        status, t_detect = rig.wait("/api/status", lambda s: s["state"] == "fault", 10.0)
        latency = t_detect - t0
        assert latency <= fault.deadline_s + MARGIN_S, f"detected after {latency:.3f} s"
        assert any(fault.reason in f"{k}: {v}" for k, v in status["last_fault"].items()), status

        trial, _ = rig.wait(f"/api/trials/{trial_id}", lambda t: t["status"] in TERMINAL)
        assert trial["status"] == "fault" and trial["success"] is None, trial
        # the first fault, the cause, not what stopping everything made fail after it
        assert fault.reason in status["reason"], status["reason"]
        assert fault.reason in trial["reason"], trial["reason"]

        # every actuator was commanded to stop (or stopped itself, its commands lost)
        time.sleep(0.3)  # the board's own watchdog, where the host's frames are lost
        legs = rig.legs_stopped_since(t0)
        assert all(legs.values()), legs
        if fault.legs_hear:
            assert set(legs.values()) <= {"estop", "idle"}, legs
        if not fault.quadruped and fault.gantry_reaches:
            assert rig.gantry_stopped_since(t0), "no reset or feed hold reached the gantry"

        # the recorded steps are intact; the API answers
        if fault.restore is not None:
            fault.restore(rig)
        n = _steps_intact(rig, trial_id)
        assert 1 <= n < 42
        assert rig.get("/api/health") == {"status": "ok"}
        assert rig.get("/api/trials")["total"] == 1
        assert rig.post("/api/trials", body).status_code == 409  # latched

        if not fault.recoverable:
            r = rig.post("/api/reset")
            assert r.status_code == 409 and "still active" in r.json()["detail"], r.text
            assert rig.get("/api/status")["state"] == "fault"
        else:
            # refused while the board still reports the fault, granted once it is gone
            deadline = time.monotonic() + 3.0
            while (r := rig.post("/api/reset")).status_code == 409:
                assert time.monotonic() < deadline, r.text
                time.sleep(0.05)
            assert r.status_code == 200, r.text
            st = r.json()
            assert st["state"] == "idle"
            # a gantry that lost its position homes again when the next trial starts
            again = rig.start_trial({**body, "max_steps": 1})
            trial, _ = rig.wait(f"/api/trials/{again}", lambda t: t["status"] in TERMINAL, 30.0)
            assert trial["status"] == "completed", trial
            _steps_intact(rig, again)


@pytest.mark.timeout(60)
@pytest.mark.parametrize("kind", ["full", "readonly"])
def test_store_fault_ends_the_trial_keeps_its_steps_and_the_daemon_serves(
    tmp_path: Path, kind: str
) -> None:
    with lab(tmp_path) as rig:
        trial_id = rig.start_trial(GANTRY_TRIAL)
        rig.wait(f"/api/trials/{trial_id}", lambda t: t["n_steps"] >= 1)
        n_before = len(rig.store.steps(trial_id))
        t0 = time.monotonic()
        rig.store.inject_fault(kind)  # type: ignore[arg-type]
        status, t_end = rig.wait("/api/status", lambda s: s["trial"] is None, 10.0)
        assert t_end - t0 <= 2.0 + MARGIN_S, f"the trial went on for {t_end - t0:.3f} s"
        assert status["state"] == "fault" and "trial store" in status["reason"], status
        time.sleep(0.3)
        legs = rig.legs_stopped_since(t0)
        assert set(legs.values()) <= {"estop", "idle"} and all(legs.values()), legs
        at = rig.grbl.position_mm
        time.sleep(0.2)
        assert rig.grbl.position_mm == at and rig.grbl.planner_depth == 0
        assert rig.get("/api/health") == {"status": "ok"}
        rig.store.inject_fault(None)
        n = _steps_intact(rig, trial_id)
        assert n_before <= n < 42  # nothing committed was lost
        r = rig.post("/api/reset")
        assert r.status_code == 200, r.text
        again = rig.start_trial({**GANTRY_TRIAL, "max_steps": 1})
        trial, _ = rig.wait(f"/api/trials/{again}", lambda t: t["status"] in TERMINAL, 30.0)
        assert trial["status"] == "completed", trial
        _steps_intact(rig, again)


# --- faults that must not stop anything ----------------------------------------------------

TOLERATED: dict[str, Callable[[Lab], None]] = {
    "gantry-garbled-line": lambda lab: lab.grbl.send_garbage(b"<Idle|MPos:\xff\xfe,zz>\r\n"),
    "gantry-binary-noise": lambda lab: lab.grbl.send_garbage(b"\x00\x13\x80ok?\r\n"),
    "gantry-truncated-status": lambda lab: lab.grbl.truncate_next_reply(),
}


@pytest.mark.timeout(60)
@pytest.mark.parametrize("fault", list(TOLERATED))
def test_bad_gantry_lines_are_counted_and_the_trial_goes_on(tmp_path: Path, fault: str) -> None:
    with lab(tmp_path) as rig:
        gantry = rig.daemon.rig.gantry  # type: ignore[union-attr]
        assert gantry is not None
        before = gantry.counters.garbled_lines
        trial_id = rig.start_trial({**GANTRY_TRIAL, "max_steps": 3})
        rig.wait(f"/api/trials/{trial_id}", lambda t: t["n_steps"] >= 1)
        TOLERATED[fault](rig)
        trial, _ = rig.wait(f"/api/trials/{trial_id}", lambda t: t["status"] in TERMINAL, 30.0)
        assert trial["status"] == "completed", trial
        assert gantry.counters.garbled_lines > before
        assert rig.get("/api/status")["state"] == "idle"
        _steps_intact(rig, trial_id)


# --- a corrupt model checkpoint ---------------------------------------------------------------


@pytest.mark.timeout(60)
def test_corrupt_checkpoint_refuses_the_trial_and_nothing_moves(tmp_path: Path) -> None:
    bad = tmp_path / "corrupt.pt"
    bad.write_bytes(b"PK\x03\x04" + b"\x00garbage" * 64)
    with lab(tmp_path / "data") as rig:
        rig.daemon.predictors.checkpoint = bad
        lines = len(rig.grbl.received_lines())
        at = rig.grbl.position_mm
        r = rig.post(
            "/api/trials",
            {"kind": "manipulate", "task": "single", "method": "grain", "max_steps": 2},
        )
        assert r.status_code in (409, 422), (r.status_code, r.text)
        assert "checkpoint" in r.json()["detail"] and str(bad) in r.json()["detail"]
        motion = ("G0", "G1", "$H", "$J")
        gcode = [ln for ln in rig.grbl.received_lines()[lines:] if ln.startswith(motion)]
        assert gcode == [] and rig.grbl.position_mm == at
        assert rig.get("/api/trials")["total"] == 0
        st = rig.get("/api/status")
        assert st["state"] == "idle", st
        # the baseline needs no model: it still runs
        ok = rig.start_trial(
            {"kind": "manipulate", "task": "single", "method": "baseline", "max_steps": 1}
        )
        trial, _ = rig.wait(f"/api/trials/{ok}", lambda t: t["status"] in TERMINAL, 30.0)
        assert trial["status"] == "completed", trial


# --- the control path frozen, the process alive -----------------------------------------------

FREEZE_S = 1.0  # wall seconds the daemon's event loop is held


async def _running_loop() -> asyncio.AbstractEventLoop:
    return asyncio.get_running_loop()


def _freeze_loop_when(rig: Lab, cond: Callable[[], bool], timeout: float = 20.0) -> float:
    """Hold the daemon's event loop for FREEZE_S (a blocking sleep on it) as soon as
    ``cond`` holds; the monotonic time the freeze was scheduled."""
    loop = rig.client.portal.call(_running_loop)  # type: ignore[union-attr]
    deadline = time.monotonic() + timeout
    while not cond():
        assert time.monotonic() < deadline, "the condition to freeze on never held"
        time.sleep(0.001)
    t0 = time.monotonic()
    loop.call_soon_threadsafe(time.sleep, FREEZE_S)
    return t0


@pytest.mark.timeout(60)
@pytest.mark.parametrize("late_s", [0.0, 0.5], ids=["prompt", "late-release"])
def test_frozen_control_loop_trips_the_legs_watchdog(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, late_s: float
) -> None:
    if late_s:
        # the daemon takes the ended trial back late, as on a loaded host: its record
        # reads "fault" before the daemon has let it go, and a reset must wait for that
        settle = Daemon._settle_record

        async def late(self: Daemon, live: Any) -> None:
            await asyncio.sleep(late_s)
            await settle(self, live)

        monkeypatch.setattr(Daemon, "_settle_record", late)
    with lab(tmp_path) as rig:
        trial_id = rig.start_trial(GANTRY_TRIAL)
        odrive = rig.odrive
        watchdog_s = odrive.watchdog_timeout_s
        assert 0 < watchdog_s <= 0.2  # armed, at the board's real deadline
        trips = odrive.axis(0).watchdog_trips

        def digging() -> bool:
            a = odrive.axis(0)
            return a.state == cs.AxisState.CLOSED_LOOP_CONTROL and abs(a.vel_rev_s) > 0.05

        t0 = _freeze_loop_when(rig, digging)
        while odrive.axis(0).watchdog_trips == trips:
            assert time.monotonic() - t0 < FREEZE_S, "the watchdog did not trip while frozen"
            time.sleep(0.002)
        t_trip = time.monotonic()
        assert t_trip - t0 <= watchdog_s + 0.15, f"tripped after {t_trip - t0:.3f} s"
        a = odrive.axis(0)
        assert a.state == cs.AxisState.IDLE and a.vel_rev_s == 0.0
        # the loop runs again: the daemon sees the leg out of closed loop and faults
        trial, _ = rig.wait(f"/api/trials/{trial_id}", lambda t: t["status"] in TERMINAL)
        assert trial["status"] == "fault" and "leg0" in trial["reason"], trial
        _steps_intact(rig, trial_id)
        r = rig.post("/api/reset")
        assert r.status_code == 200, r.text
        assert rig.get("/api/status")["trial"] is None


@pytest.mark.timeout(60)
def test_frozen_control_loop_lets_the_gantry_run_at_most_its_short_queue(tmp_path: Path) -> None:
    with lab(tmp_path) as rig:
        grbl = rig.grbl
        feed_mm_s = rig.daemon.settings.gantry.feed_mm_min / 60.0
        queue_s = rig.daemon.settings.gantry.max_queued_motion_s
        rig.start_trial(GANTRY_TRIAL)
        t0 = _freeze_loop_when(rig, lambda: grbl.planner_depth > 0 and grbl.state == "Run")
        start = grbl.position_mm
        path = 0.0
        prev = start
        # the host streams nothing while frozen: the board runs out what it holds
        while time.monotonic() - t0 < FREEZE_S * 0.9:
            now = grbl.position_mm
            path += math.dist(prev, now)
            prev = now
            time.sleep(0.002)
        assert grbl.planner_depth == 0 and grbl.state == "Idle", grbl.state
        # about 1 s of machine time at the feed (the acceleration makes it less)
        assert path <= feed_mm_s * queue_s * 1.1 + 1.0, f"ran {path:.1f} mm while frozen"
        assert path > 0.0
