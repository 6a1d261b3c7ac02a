"""The GRBL emulator, spoken to byte by byte over its pty with the codec alone."""

from __future__ import annotations

import os
import select
import termios
import threading
import time
from collections.abc import Callable, Iterator

import pytest

from drivers.sim.grbl_emulator import GrblBuild, GrblEmulator
from drivers.sim.world import FlatWorld
from firmware_protocol import grbl
from firmware_protocol.grbl import Alarm, Banner, Error, Msg, Ok, Setting, Status


class Client:
    """A bare host on the pty: raw bytes out, parsed messages in."""

    def __init__(self, path: str) -> None:
        self.fd = os.open(path, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
        termios.tcflush(self.fd, termios.TCIFLUSH)  # power-up output, as pyserial does
        self.parser = grbl.GrblLineParser()
        self.inbox: list[grbl.Message] = []

    def close(self) -> None:
        os.close(self.fd)

    def send(self, data: bytes) -> None:
        os.write(self.fd, data)

    def pump(self, seconds: float) -> list[grbl.Message]:
        end = time.monotonic() + seconds
        while (left := end - time.monotonic()) > 0:
            r, _, _ = select.select([self.fd], [], [], min(left, 0.01))
            if r:
                self.inbox += self.parser.feed(os.read(self.fd, 4096))
        return self.take()

    def take(self) -> list[grbl.Message]:
        out, self.inbox = self.inbox, []
        return out

    def until(
        self, pred: Callable[[list[grbl.Message]], bool], within_s: float = 2.0
    ) -> list[grbl.Message]:
        got: list[grbl.Message] = []
        end = time.monotonic() + within_s
        while not pred(got):
            assert time.monotonic() < end, f"not reached; got {got}"
            got += self.pump(0.01)
        return got

    def ask(self, data: bytes, count: int = 1, within_s: float = 2.0) -> list[grbl.Message]:
        """Send and wait for ``count`` answers (ok/error), returning everything read."""
        self.send(data)
        return self.until(lambda ms: sum(isinstance(m, Ok | Error) for m in ms) >= count, within_s)

    def wait_status(self, pred: Callable[[Status], bool], within_s: float = 2.0) -> Status:
        end = time.monotonic() + within_s
        while not pred(st := self.status()):
            assert time.monotonic() < end, f"not reached; last {st}"
            time.sleep(0.01)
        return st

    def status(self) -> Status:
        self.send(b"?")
        got = self.until(lambda ms: any(isinstance(m, Status) for m in ms))
        return [m for m in got if isinstance(m, Status)][-1]


@pytest.fixture
def emu() -> Iterator[GrblEmulator]:
    with GrblEmulator(speedup=10.0, homing_time_s=1.0, alarm_pause_s=0.2) as e:
        yield e


@pytest.fixture
def host(emu: GrblEmulator) -> Iterator[Client]:
    c = Client(emu.path)
    yield c
    c.close()


def _unlocked(host: Client) -> None:
    host.send(b"\x18")
    host.until(lambda ms: any(isinstance(m, Msg) and m.alarm_lock for m in ms))
    assert host.ask(b"$X\n")[-1] == Ok()


def test_boot_alarm_lock_refuses_gcode_until_unlock(emu: GrblEmulator, host: Client) -> None:
    assert host.pump(0.1) == []  # opening the port prints nothing
    host.send(b"\x18")
    got = host.until(lambda ms: len(ms) >= 2)
    assert got == [Banner("1.1h"), Msg("'$H'|'$X' to unlock")]
    assert host.status().state == "Alarm"
    assert host.ask(b"G1 X10 F100\n") == [Error(9)]
    assert host.ask(b"$X\n") == [Msg("Caution: Unlocked"), Ok()]
    assert host.status().state == "Idle"
    assert host.ask(b"\n") == [Ok()]  # an empty line is a line
    assert emu.received_lines()[-3:] == ["G1 X10 F100", "$X", ""]


def test_homing_gives_no_status_replies_then_ok_at_the_origin(
    emu: GrblEmulator, host: Client
) -> None:
    world = emu.world
    assert isinstance(world, FlatWorld)
    host.send(b"\x18")
    host.pump(0.1)
    t0 = time.monotonic()
    host.send(b"$H\n")
    time.sleep(0.02)
    host.send(b"?")
    assert host.pump(0.05) == []  # no report while homing
    got = host.until(lambda ms: Ok() in ms)
    assert time.monotonic() - t0 >= 0.09  # 1.0 s at speedup 10
    # The '?' held during homing is answered as homing ends, before the "ok".
    assert len(got) == 2 and got[1] == Ok()
    st = got[0]
    assert isinstance(st, Status) and st.state == "Home" and st.mpos == (0.0, 0.0, 0.0)
    assert host.status().state == "Idle"
    assert emu.homed and world.gantry_mm == (0.0, 0.0)


def test_motion_lines_are_acknowledged_when_planned(emu: GrblEmulator, host: Client) -> None:
    _unlocked(host)
    flow = grbl.CharacterCounter()
    lines = [grbl.linear(x=i + 1, feed_mm_min=6) for i in range(20)]  # 1 mm at 0.1 mm/s
    sent = 0
    acks = 0
    end = time.monotonic() + 0.5
    while time.monotonic() < end:
        while sent < len(lines) and flow.can_send(lines[sent]):
            host.send(grbl.encode_line(lines[sent]))
            flow.sent(lines[sent])
            sent += 1
        for m in host.pump(0.02):
            if isinstance(m, Ok):
                flow.acked()
                acks += 1
    # 15 planner blocks (the running one included): the rest wait unanswered.
    assert acks == 15 and sent > 15
    st = host.status()
    assert st.state == "Run" and st.buffer is not None and st.buffer[0] == 0
    assert st.feed is not None and 0 < st.feed <= 6
    host.send(b"\x18")
    assert host.until(lambda ms: Banner("1.1h") in ms)[0] == Alarm(3)


def test_rx_buffer_overflow_is_dropped_and_counted(emu: GrblEmulator, host: Client) -> None:
    _unlocked(host)
    host.send(b"G4 P0.5\n" + b"G1X1F10" * 40 + b"\n")  # the dwell holds the parser
    host.pump(0.1)
    assert emu.rx_overflows > 0


def test_line_of_80_significant_characters_is_error_11(host: Client) -> None:
    _unlocked(host)
    ok = "G1X" + "0" * 70 + "1F6000"
    assert grbl.significant_length(ok) == 79
    assert host.ask(ok.encode() + b"\n") == [Ok()]
    too_long = "G1X" + "0" * 71 + "1F6000"
    assert host.ask(too_long.encode() + b"\n") == [Error(11)]
    assert host.ask(b"G1 X  1 (comment) F6000 ; more\n") == [Ok()]


def test_soft_limit_alarm_locks_until_reset_then_ok_before_banner(
    emu: GrblEmulator, host: Client
) -> None:
    _unlocked(host)
    host.send(b"G0 X700\n")
    got = host.until(lambda ms: len(ms) >= 2)
    assert got == [Alarm(2), Msg("Reset to continue")]
    host.send(b"?$X\n")
    assert host.pump(0.4) == []  # the lock answers nothing
    host.send(b"\x18")
    got = host.until(lambda ms: len(ms) >= 3)
    assert got == [Ok(), Banner("1.1h"), Msg("'$H'|'$X' to unlock")]


def test_soft_limits_need_homing(host: Client) -> None:
    host.send(b"\x18")
    host.pump(0.1)
    assert host.ask(b"$22=0\n") == [Ok()]
    got = host.ask(b"$$\n")
    settings = {m.number: m.value for m in got if isinstance(m, Setting)}
    assert settings[22] == "0" and settings[20] == "0"  # $22=0 forces soft limits off
    assert host.ask(b"$20=1\n") == [Error(10)]
    assert host.ask(b"$999=1\n") == [Error(3)]
    assert host.ask(b"$1=-5\n") == [Error(4)]
    assert host.ask(b"$H\n") == [Error(5)]


def test_feed_hold_and_resume(emu: GrblEmulator, host: Client) -> None:
    _unlocked(host)
    # a slow $120 (mm/s^2): at speedup 10 the hold's deceleration from 20 mm/s lasts 0.5 s,
    # longer than a pause of this machine between "!" and "?" (at the default 500 mm/s^2
    # and 100 mm/s it lasted 20 ms)
    assert host.ask(b"$120=4\n") == [Ok()]
    assert host.ask(b"G1 X300 F1200\n") == [Ok()]
    time.sleep(0.5)
    host.send(b"!")
    st = host.status()
    assert (st.state, st.substate) == ("Hold", 1)
    host.wait_status(lambda st: st.substate == 0)
    held = emu.position_mm
    time.sleep(0.1)
    assert emu.position_mm == held and 0 < held[0] < 300
    host.send(b"~")
    time.sleep(0.02)
    assert host.status().state == "Run"
    host.wait_status(lambda st: st.state == "Idle", within_s=5.0)
    assert emu.position_mm == pytest.approx((300.0, 0.0))


def test_jog_and_jog_cancel(emu: GrblEmulator, host: Client) -> None:
    _unlocked(host)
    assert host.ask(b"$J=G21G91X400F6000\n") == [Ok()]
    time.sleep(0.05)
    assert host.status().state == "Jog"
    assert host.ask(b"G1 X1 F100\n") == [Error(9)]  # G-code locked while jogging
    host.send(b"\x85")
    host.wait_status(lambda st: st.state == "Idle")
    assert 0 < emu.position_mm[0] < 400
    assert host.ask(b"$J=G90X700F100\n") == [Error(15)]
    assert host.ask(b"$J=G1X10F100\n") == [Error(16)]


def test_status_report_fields_and_refresh(host: Client) -> None:
    _unlocked(host)
    # After a reset WCO comes in the first report and Ov in the second (GRBL report.c).
    first, second, third = host.status(), host.status(), host.status()
    assert first.wco == (0.0, 0.0, 0.0) and first.overrides is None
    assert second.wco is None and second.overrides == (100, 100, 100)
    assert third.wco is None and third.overrides is None
    assert third.buffer == (15, 128) and third.mpos is not None
    assert (third.feed, third.spindle) == (0.0, 0.0)


def test_faults_board_reset_garbage_silence(emu: GrblEmulator, host: Client) -> None:
    _unlocked(host)
    emu.board_reset()
    assert host.until(lambda ms: len(ms) >= 2) == [Banner("1.1h"), Msg("'$H'|'$X' to unlock")]
    assert not emu.homed
    emu.send_garbage(b"\xffjunk\r\n")
    with pytest.raises(grbl.GrblProtocolError):
        host.pump(0.1)
    emu.truncate_next_reply()
    host.send(b"?")
    with pytest.raises(grbl.GrblBadLine):
        host.pump(0.1)
    emu.go_silent()
    host.send(b"?")
    assert host.pump(0.1) == []
    emu.restore()
    emu.delay_replies(0.3)
    t0 = time.monotonic()
    host.status()
    assert time.monotonic() - t0 >= 0.29
    emu.restore()
    emu.fail_next_line(33)
    assert host.ask(b"$X\n") == [Error(33)]
    emu.raise_alarm(1)
    assert host.until(lambda ms: len(ms) >= 2) == [Alarm(1), Msg("Reset to continue")]


def test_unplug_gives_the_host_eof(emu: GrblEmulator, host: Client) -> None:
    emu.unplug()
    r, _, _ = select.select([host.fd], [], [], 1.0)
    assert r
    try:
        data = os.read(host.fd, 100)
    except OSError:
        data = b""
    assert data == b""


def test_wire_log_times_realtime_bytes(emu: GrblEmulator, host: Client) -> None:
    t0 = time.monotonic()
    host.send(b"\x18")
    t = emu.wait_wire(0x18, after=t0, timeout=1.0)
    assert t is not None and 0 <= t - t0 < 0.05
    assert emu.wait_wire(0x85, after=t0, timeout=0.05) is None


def test_thread_is_named_and_joined_and_close_twice() -> None:
    emu = GrblEmulator()
    path = emu.start()
    assert path.startswith("/dev/")
    assert any(t.name == "sim-grbl" for t in threading.enumerate())
    emu.close()
    emu.close()
    assert not any(t.name == "sim-grbl" for t in threading.enumerate())


def test_constructor_validates() -> None:
    with pytest.raises(ValueError, match="speedup"):
        GrblEmulator(speedup=0)
    with pytest.raises(ValueError, match="soft_limits"):
        GrblEmulator(soft_limits=((0, 0), (0, 10)))


@pytest.mark.parametrize(
    ("line", "code"),
    [
        (b"123", 1),
        (b"G1 X", 2),
        (b"$Q", 3),
        (b"G2 X1 Y1 I1", 20),
        (b"G0 G1 X1", 21),
        (b"G1 X1", 22),  # no feed rate since the reset
        (b"G1 X1 X2 F100", 25),
        (b"G4", 28),
        (b"G1 X1 F100 P1", 36),
    ],
)
def test_gcode_errors(host: Client, line: bytes, code: int) -> None:
    _unlocked(host)
    assert host.ask(line + b"\n") == [Error(code)]


# --- stock GRBL 1.1h builds (config.h options) --------------------------------------------


@pytest.mark.parametrize(("force_origin", "mpos"), [(False, (-599.0, -599.0)), (True, (0.0, 0.0))])
def test_homing_sets_machine_space_as_limits_c(
    force_origin: bool, mpos: tuple[float, float]
) -> None:
    build = GrblBuild.stock(
        homing_force_set_origin=force_origin, homing_cycles=("XY",), reset_on_open=False
    )
    with GrblEmulator(speedup=10.0, homing_time_s=0.2, build=build) as emu:
        host = Client(emu.path)
        try:
            host.send(b"\x18")
            host.pump(0.1)
            assert Ok() in host.ask(b"$H\n")
            assert host.status().mpos[:2] == mpos
            assert emu.position_mm == (0.0, 0.0)  # the physical corner homed to
            # soft limits are in the machine frame: X+1 past the far end is ALARM:2
            far = mpos[0] + 600.0 + 1.0
            host.send(f"G1 X{far:g} F6000\n".encode())
            assert Alarm(2) in host.until(lambda ms: Alarm(2) in ms)
        finally:
            host.close()


def test_z_first_homing_without_a_z_switch_is_alarm_9_then_a_reset() -> None:
    build = GrblBuild.stock(reset_on_open=False)
    with GrblEmulator(speedup=50.0, alarm_pause_s=0.2, build=build) as emu:
        host = Client(emu.path)
        try:
            host.send(b"\x18")
            host.pump(0.1)
            host.send(b"$H\n")
            got = host.until(lambda ms: any(isinstance(m, Banner) for m in ms), 3.0)
            kinds = [m for m in got if isinstance(m, Alarm | Ok | Banner)]
            assert kinds == [Alarm(9), Ok(), Banner("1.1h")]
            assert not emu.homed and emu.machine_z_mm == pytest.approx(150.0)
        finally:
            host.close()


def test_a_reset_in_the_pause_after_alarm_2_is_dropped() -> None:
    with GrblEmulator(speedup=10.0, alarm_pause_s=0.3) as emu:
        host = Client(emu.path)
        try:
            _unlocked(host)
            emu.raise_alarm(2)
            host.send(b"\x18")  # inside the pause: dropped
            got = host.pump(0.6)
            assert Msg("Reset to continue") in got
            assert not any(isinstance(m, Banner) for m in got)
            host.send(b"\x18")
            got = host.until(lambda ms: any(isinstance(m, Banner) for m in ms))
        finally:
            host.close()


def test_a_board_that_resets_when_the_port_opens_prints_its_banner_after_boot() -> None:
    build = GrblBuild(reset_on_open=True, boot_delay_s=0.3)
    with GrblEmulator(build=build) as emu:
        t0 = time.monotonic()
        host = Client(emu.path)
        try:
            host.send(b"?")  # kept by the bridge, answered once GRBL runs
            got = host.until(lambda ms: any(isinstance(m, Status) for m in ms), 2.0)
            assert time.monotonic() - t0 >= 0.3
            assert isinstance(got[0], Banner) and emu.boots == 1
        finally:
            host.close()


def test_byte_time_at_115200_baud() -> None:
    with GrblEmulator(build=GrblBuild(baudrate=115200)) as emu:
        host = Client(emu.path)
        try:
            host.send(b"\x18")
            host.pump(0.1)
            t0 = time.monotonic()
            host.send(b"$$\n")
            host.until(lambda ms: Ok() in ms)
            # about 35 lines of ~10 bytes: >= 300 bytes at 87 us each
            assert time.monotonic() - t0 >= 300 * 10 / 115200
        finally:
            host.close()


def test_a_held_clock_stops_the_carriage_while_the_board_answers() -> None:
    from drivers.sim.clock import SimClock

    clock = SimClock(10.0)
    with GrblEmulator(clock=clock, homing=False) as emu:
        host = Client(emu.path)
        try:
            host.send(b"\x18")
            host.until(lambda ms: Banner("1.1h") in ms)
            assert host.ask(b"G1 X20 F600\n") == [Ok()]  # 10 mm/s: 0.2 s wall at 10x
            host.wait_status(lambda st: st.state == "Run" and st.mpos[0] > 0.0)
            clock.hold()
            host.status()  # the board steps up to the moment the clock stood still
            held = emu.position_mm[0]
            for _ in range(5):  # status replies keep coming, the carriage stays put
                st = host.status()
                assert st.state == "Run" and emu.position_mm[0] == held
            host.pump(0.1)
            assert emu.position_mm[0] == held < 20.0
            clock.release()
            assert host.wait_status(lambda st: st.state == "Idle").mpos[0] == pytest.approx(20.0)
        finally:
            host.close()


def test_the_emulator_splits_input_as_the_host_parser_does(emu: GrblEmulator, host: Client) -> None:
    # realtime bytes mid-line, a byte above 0x7f, CR LF (two lines), a line left open
    stream = b"$I?\n$G\x85\xfe\r\n?$$"
    _unlocked(host)
    t0 = time.monotonic()
    host.send(stream + b"\n")
    assert emu.wait_wire(0x85, after=t0, timeout=2.0) is not None
    deadline = time.monotonic() + 2.0
    expected = grbl.GrblHostParser().feed(stream + b"\n")
    seen: list[object] = []
    while time.monotonic() < deadline:
        seen = [
            grbl.Realtime(e.data[0]) if e.kind == "realtime" else e.data.decode("ascii")
            for e in emu.wire_log()
            if e.direction == "rx" and e.t >= t0
        ]
        if len(seen) >= len(expected):
            break
        time.sleep(0.01)
    assert seen == expected
