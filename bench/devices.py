"""Device-layer benchmark on the simulated rig: wire round trips, excavation timing,
and e-stop latency to the wire.

``grainctl bench devices --json`` prints one JSON object:

- ``gantry_status_rtt_ms_p50``: ``?`` to parsed status report, through the pty;
- ``can_rtt_ms_p50``: RTR request to decoded reply on the CAN bus;
- ``excavation_period_s``, ``excavation_end_error_deg``: one revolution at speed-up 1,
  measured by the driver on the encoder estimates;
- ``estop_to_wire_ms_p99``: from the ``emergency_stop()`` call until the soft-reset
  byte has been read off the pty *and* the estop frame of every node has been read
  off the bus by the emulators, while a gantry move, status polling and an
  excavation are in flight;
- ``arm_refused_ms_p50``/``_max``: a leg asked to excavate from IDLE whose board raises
  an axis error on entering closed loop, from the call to the driver's ``LegAxisError``
  (the arm timeout is ``legs.arm_timeout_s``, 1 s);
- ``clear_refused_ms_p50``/``_max``: ``reset()`` of the legs while the board raises the
  error again after every Clear_Errors, from the call to ``LegAxisError`` (the reset
  waits at most a heartbeat timeout and a period, 0.4 s).
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import random
import statistics
import sys
import time
from collections.abc import Awaitable
from typing import Any

from drivers.faults import DeviceFault, LegAxisError
from firmware_protocol import cansimple as cs
from grainctl.config import parse_settings
from grainctl.rig import Rig


def _pct(values: list[float], q: float) -> float:
    ordered = sorted(values)
    k = min(len(ordered) - 1, max(0, round(q / 100.0 * (len(ordered) - 1))))
    return ordered[k]


async def _round_trips(rig: Rig, n: int) -> tuple[list[float], list[float]]:
    assert rig.gantry is not None
    gantry_ms, can_ms = [], []
    leg = rig.leg()
    for _ in range(n):
        t = time.perf_counter()
        await rig.gantry.query_status()
        gantry_ms.append((time.perf_counter() - t) * 1000.0)
        t = time.perf_counter()
        await leg.request(cs.CmdId.GET_BUS_VOLTAGE_CURRENT)
        can_ms.append((time.perf_counter() - t) * 1000.0)
        # The driver polls '?' at <= 5 Hz on its own; keep this load below that.
        await asyncio.sleep(0.05)
    return gantry_ms, can_ms


async def _estop_latencies(rig: Rig, n: int) -> list[float]:
    assert rig.gantry is not None and rig.sim is not None and rig.legs is not None
    assert rig.sim.grbl is not None and rig.sim.odrive is not None
    rng = random.Random(0)
    nodes = set(rig.settings.legs.node_ids)
    estop_id = int(cs.CmdId.ESTOP)
    latencies = []
    for i in range(n):
        target = (500.0, 500.0) if i % 2 == 0 else (50.0, 50.0)
        # move_to returns once the last segment is queued (about 1 s before the end),
        # so both motions run as tasks and the e-stop lands mid-move.
        move = asyncio.ensure_future(rig.gantry.move_to(*target))
        dig = asyncio.ensure_future(rig.leg().excavate())
        await asyncio.sleep(rng.uniform(0.05, 0.3))  # mid-move, status polls in flight
        t0 = time.monotonic()
        await rig.emergency_stop()
        t_grbl = t_can = None
        deadline = time.monotonic() + 1.0
        while (t_grbl is None or t_can is None) and time.monotonic() < deadline:
            await asyncio.sleep(0.002)
            if t_grbl is None:
                t_grbl = next(
                    (
                        e.t
                        for e in rig.sim.grbl.wire_log()
                        if e.t >= t0 and e.direction == "rx" and e.data == b"\x18"
                    ),
                    None,
                )
            if t_can is None:
                seen: dict[int, float] = {}
                for f in rig.sim.odrive.received(since=t0):
                    if f.arbitration_id & 0x1F == estop_id:
                        seen.setdefault(f.node_id, f.t)
                if set(seen) >= nodes:
                    t_can = max(seen.values())
        if t_grbl is None or t_can is None:
            raise RuntimeError("e-stop did not reach the wire within 1 s")
        latencies.append((max(t_grbl, t_can) - t0) * 1000.0)
        for task in (move, dig):
            with contextlib.suppress(DeviceFault, asyncio.CancelledError):
                await task
        await rig.gantry.reset()
        if not rig.gantry.homed:
            await rig.gantry.home()
        await rig.legs.reset()
    return latencies


async def _ms_until_axis_error(call: Awaitable[Any]) -> float:
    t0 = time.monotonic()
    try:
        await call
    except LegAxisError:
        return (time.monotonic() - t0) * 1000.0
    raise RuntimeError("the injected axis error was not reported")


async def _arm_faults(rig: Rig, n: int) -> tuple[list[float], list[float]]:
    """Milliseconds until an axis error raised while a leg arms, and one that comes back
    after every Clear_Errors, are faults."""
    assert rig.sim is not None and rig.sim.odrive is not None and rig.legs is not None
    emu, legs, leg = rig.sim.odrive, rig.legs, rig.leg()
    refused_ms, not_cleared_ms = [], []
    for _ in range(n):
        await leg.stop()
        emu.fail_closed_loop(leg.node_id, cs.AxisError.MOTOR_FAILED)
        refused_ms.append(await _ms_until_axis_error(leg.excavate()))
        emu.restore()
        await legs.reset()
        emu.set_axis_error(leg.node_id, cs.AxisError.MOTOR_FAILED, persists=True)
        not_cleared_ms.append(await _ms_until_axis_error(legs.reset()))
        emu.restore()
        await legs.reset()
    return refused_ms, not_cleared_ms


async def _run(quick: bool) -> dict[str, Any]:
    flat = {"world": "flat"}
    # the emulators in this interpreter: the figures read their wire logs
    inproc = {"backend": "sim-in-process"}
    result: dict[str, Any] = {}
    async with Rig(parse_settings({"rig": inproc, "sim": {**flat, "speedup": 1.0}})) as rig:
        gantry_ms, can_ms = await _round_trips(rig, 20 if quick else 100)
        digs = [await rig.leg().excavate() for _ in range(1 if quick else 3)]
        refused_ms, not_cleared_ms = await _arm_faults(rig, 3 if quick else 10)
    result["gantry_status_rtt_ms_p50"] = statistics.median(gantry_ms)
    result["gantry_status_rtt_ms_p99"] = _pct(gantry_ms, 99)
    result["can_rtt_ms_p50"] = statistics.median(can_ms)
    result["can_rtt_ms_p99"] = _pct(can_ms, 99)
    result["excavation_period_s"] = statistics.median(d.period_s for d in digs)
    result["excavation_end_error_deg"] = max(abs(d.end_error_deg) for d in digs)
    result["excavations"] = len(digs)
    result["arm_refused_ms_p50"] = statistics.median(refused_ms)
    result["arm_refused_ms_max"] = max(refused_ms)
    result["clear_refused_ms_p50"] = statistics.median(not_cleared_ms)
    result["clear_refused_ms_max"] = max(not_cleared_ms)
    # Fast simulated motion so that re-homing between e-stops takes little time.
    async with Rig(parse_settings({"rig": inproc, "sim": {**flat, "speedup": 20.0}})) as rig:
        estop_ms = await _estop_latencies(rig, 10 if quick else 60)
    result["estop_to_wire_ms_p50"] = statistics.median(estop_ms)
    result["estop_to_wire_ms_p99"] = _pct(estop_ms, 99)
    result["estop_samples"] = len(estop_ms)
    return result


def run(quick: bool = False) -> dict[str, Any]:
    return asyncio.run(_run(quick))


def main() -> None:
    print(json.dumps(run(quick="--quick" in sys.argv), sort_keys=True))


if __name__ == "__main__":
    main()
