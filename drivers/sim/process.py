"""The simulated rig as its own process: every device on a transport that crosses
processes, as a real rig's do.

:class:`SimHost` starts a :class:`drivers.sim.rig.SimRig` (the world and its
emulators) and puts each device where a daemon in another process reaches it:

- the GRBL board: the emulator's pty, as in the embedded rig;
- the ODrive boards: a simulated LAWICEL USB-CAN adapter on a second pty
  (:class:`drivers.sim.slcan_pty.SlcanPty`) bridged to the emulator's ``virtual`` bus,
  for python-can's ``slcan`` interface;
- the depth camera: the twin's frames written into a shared-memory ring
  (:mod:`drivers.sim.shm_frames`), for the daemon's own ``software_device`` twin;
- the world's commands (:mod:`drivers.sim.control`): JSON lines on a unix socket.

:meth:`SimHost.gantry_config` and :meth:`SimHost.legs_config` are the driver configs a
daemon uses to reach it. When this process ends, however it ends, the ptys hang up
and the ring stops: the daemon's drivers see a lost transport or a silent camera.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import logging
import os
import socket
import socketserver
import threading
from pathlib import Path
from types import TracebackType
from typing import Any

import can

from drivers.grbl import GrblConfig
from drivers.odrive import OdriveConfig
from drivers.realsense import CameraConfig
from drivers.sim.control import WorldOps
from drivers.sim.rig import SimConfig, SimRig
from drivers.sim.shm_frames import FrameRingWriter, RingFeeder
from drivers.sim.slcan_pty import SlcanPty
from drivers.sim.world import World

logger = logging.getLogger(__name__)

MAX_REQUEST = 1 << 20  # bytes of one control line
SLCAN_SEND_TIMEOUT_S = 0.1  # legs.send_timeout_s at least this over slcan (see legs_config)
SLCAN_CHECK_MARGIN_S = 0.1  # added to legs.watchdog_check_s over slcan (see legs_config)


class _ControlServer(socketserver.ThreadingMixIn, socketserver.UnixStreamServer):
    daemon_threads = True
    host: SimHost

    def __init__(self, path: str) -> None:
        super().__init__(path, _ControlHandler)
        self.connections: set[socket.socket] = set()
        self.connections_lock = threading.Lock()

    def hang_up(self) -> None:
        """End every open connection (their clients read EOF)."""
        with self.connections_lock:
            for conn in self.connections:
                with contextlib.suppress(OSError):
                    conn.shutdown(socket.SHUT_RDWR)


class _ControlHandler(socketserver.StreamRequestHandler):
    server: _ControlServer

    def handle(self) -> None:
        threading.current_thread().name = "sim-control-conn"
        server = self.server
        with server.connections_lock:
            server.connections.add(self.request)
        try:
            self._serve()
        finally:
            with server.connections_lock:
                server.connections.discard(self.request)

    def _serve(self) -> None:
        host = self.server.host
        while True:
            line = self.rfile.readline(MAX_REQUEST)
            if not line:
                return
            try:
                request = json.loads(line)
                if not isinstance(request, dict):
                    raise ValueError("a request is a JSON object")
            except ValueError as exc:
                answer: dict[str, Any] = {"ok": False, "error": f"bad request: {exc}"}
            else:
                with host.ops_lock:  # one world operation at a time, whoever asks
                    answer = host.ops.handle(request, host.hello())
            try:
                self.wfile.write(json.dumps(answer).encode() + b"\n")
                self.wfile.flush()
            except OSError:
                return


class SimHost:
    """``with SimHost(sim, gantry=..., legs=..., camera=..., world=..., control=path)``."""

    def __init__(
        self,
        sim: SimConfig,
        *,
        gantry: GrblConfig | None,
        legs: OdriveConfig,
        camera: CameraConfig,
        world: World | None,
        control: Path,
    ) -> None:
        self.rig = SimRig(sim, gantry=gantry, legs=legs, camera=camera, world=world)
        self.control_path = control
        self.ops = WorldOps(self.rig)
        self.ops_lock = threading.Lock()
        self.slcan: SlcanPty | None = None
        self.ring: FrameRingWriter | None = None
        self.feeder: RingFeeder | None = None
        self._server: _ControlServer | None = None
        self._server_thread: threading.Thread | None = None
        self._closed = False

    def __enter__(self) -> SimHost:
        self.start()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def start(self) -> None:
        """Start the rig, the adapter, the ring and the control socket; on failure,
        whatever started is closed again."""
        try:
            self.rig.start()
            self.slcan = SlcanPty(can.Bus(interface="virtual", channel=self.rig.can_channel))
            self.slcan.start()
            camera = self.rig.camera
            assert camera is not None
            self.ring = FrameRingWriter(camera.camera)
            self.feeder = RingFeeder(camera, self.ring)
            self.feeder.start()
            with contextlib.suppress(FileNotFoundError):
                self.control_path.unlink()  # a socket left by a simulator that was killed
            self._server = _ControlServer(str(self.control_path))
            self._server.host = self
            self._server_thread = threading.Thread(
                target=self._server.serve_forever,
                kwargs={"poll_interval": 0.5},
                name="sim-control",
                daemon=True,
            )
            self._server_thread.start()
        except BaseException:
            self.close()
            raise
        logger.info(
            "simulator process %d up: gantry %s, CAN adapter %s, depth ring %s, control %s",
            os.getpid(),
            self.rig.gantry_config.port if self.rig.gantry_config else "none",
            self.slcan.path,
            self.ring.name,
            self.control_path,
        )

    def close(self) -> None:
        """Everything down, in reverse order; safe to call twice."""
        if self._closed:
            return
        self._closed = True
        if self._server is not None:
            self._server.shutdown()
            self._server.server_close()
            self._server.hang_up()
            with contextlib.suppress(FileNotFoundError):
                self.control_path.unlink()
        for part in (self.feeder, self.slcan):
            if part is not None:
                try:
                    part.close()
                except Exception:
                    logger.exception("closing %s failed", type(part).__name__)
        if self.slcan is not None:
            with contextlib.suppress(Exception):
                self.slcan.bus.shutdown()
        self.rig.close()
        if self.ring is not None:
            self.ring.close()

    def hello(self) -> dict[str, Any]:
        assert self.slcan is not None and self.ring is not None
        gantry = self.rig.gantry_config
        return {
            "speedup": self.rig.config.speedup,
            "granular": self.ops.granular,
            "gantry_port": gantry.port if gantry is not None else None,
            "can_port": self.slcan.path,
            "depth_ring": self.ring.name,
            "pid": os.getpid(),
        }

    # --- driver configs pointing at this process -----------------------------------------

    @property
    def gantry_config(self) -> GrblConfig | None:
        return self.rig.gantry_config

    @property
    def legs_config(self) -> OdriveConfig:
        assert self.slcan is not None
        legs = self.rig.legs_config
        return dataclasses.replace(
            legs,
            interface="slcan",
            channel=self.slcan.path,
            # python-can's slcan send timeout is pyserial's write timeout, which fails a
            # write that went through when the host was held up for longer between the
            # call and the write's return (pyserial 3.5 Serial.write): 10 ms is a false
            # LegTransportLost on a busy machine, for a USB adapter as for this one
            send_timeout_s=max(legs.send_timeout_s, SLCAN_SEND_TIMEOUT_S),
            adapter_boot_s=0.0,  # the adapter's pty does not reset when it is opened
            # the open's watchdog check judges the board's expiry by when the host's last
            # frame left and the first heartbeat came back: here both cross the adapter's
            # thread in another process, each way a scheduling delay on a busy machine
            watchdog_check_s=legs.check_silence_s + SLCAN_CHECK_MARGIN_S,
        )
