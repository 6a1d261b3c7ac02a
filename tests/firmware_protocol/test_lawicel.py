"""LAWICEL codec: golden lines, round trips, the adapter's command set, garbage in."""

from __future__ import annotations

import contextlib

import pytest
from hypothesis import given
from hypothesis import strategies as st

from firmware_protocol import ProtocolError
from firmware_protocol import lawicel as lw

# --- frames ---------------------------------------------------------------------------


def test_golden_frame_lines() -> None:
    assert lw.encode_frame(lw.Frame(0x123, b"\x11\x22")) == b"t12321122\r"
    assert lw.encode_frame(lw.Frame(0x1ABCDEF0, b"", extended=True)) == b"T1ABCDEF00\r"
    assert lw.encode_frame(lw.Frame(0x007, remote=True, length=8)) == b"r0078\r"
    assert lw.encode_frame(lw.Frame(0x10, remote=True, extended=True, length=0)) == b"R000000100\r"
    # a received frame with timestamps on: ms modulo 60000, 4 hex digits
    assert lw.encode_frame(lw.Frame(0x001, b"\xaa"), timestamp_ms=60001) == b"t0011AA0001\r"


def test_decode_reads_what_python_can_slcan_writes() -> None:
    # can/interfaces/slcan.py send(): upper-case hex, length as one decimal digit
    frame, stamp = lw.decode_frame(b"t00C8000000000000803F\r")
    assert frame == lw.Frame(0x00C, bytes.fromhex("000000000000803F"))
    assert stamp is None
    frame, stamp = lw.decode_frame("r0098")
    assert frame.remote and frame.length == 8 and frame.data == b""
    frame, stamp = lw.decode_frame("t0012abcdEA5F")  # lower-case hex is accepted too
    assert frame.data == b"\xab\xcd" and stamp == 59999


frames = st.builds(
    lambda ext, rtr, ident, data, n: lw.Frame(
        ident & (lw.MAX_EXTENDED_ID if ext else lw.MAX_STANDARD_ID),
        b"" if rtr else data,
        extended=ext,
        remote=rtr,
        length=n if rtr else -1,
    ),
    st.booleans(),
    st.booleans(),
    st.integers(0, lw.MAX_EXTENDED_ID),
    st.binary(max_size=8),
    st.integers(0, 8),
)


@given(frames, st.one_of(st.none(), st.integers(0, 10**9)))
def test_round_trip(frame: lw.Frame, stamp: int | None) -> None:
    line = lw.encode_frame(frame, stamp)
    assert len(line) <= lw.MAX_LINE
    assert lw.decode_frame(line) == (frame, None if stamp is None else stamp % 60000)


@pytest.mark.parametrize(
    "line",
    [
        "",
        "x123",
        "t12",  # no length
        "t1234112",  # odd data digits
        "t12321",  # length 2, one byte
        "t1239" + "00" * 9,  # length 9
        "t8001" + "00",  # id above 0x7FF
        "T2000000000",  # id above 29 bits
        "t12G100",
        "t1230FFFF",  # timestamp 65535 >= 60000
        "r1231FF",  # a remote frame with data
    ],
)
def test_malformed_frames_raise_lawicel_error(line: str) -> None:
    with pytest.raises(lw.LawicelError):
        lw.decode_frame(line)
    assert issubclass(lw.LawicelError, ProtocolError)


@given(st.binary(max_size=40))
def test_garbage_raises_only_lawicel_error(data: bytes) -> None:
    with contextlib.suppress(lw.LawicelError):
        lw.decode_frame(data)


def test_line_splitter_takes_cr_drops_lf_and_marks_overruns() -> None:
    split = lw.LineSplitter()
    assert split.feed(b"O\rt12") == [b"O"]
    assert split.feed(b"30\r\n") == [b"t1230"]
    assert split.feed(b"x" * 100 + b"\rV\r") == [b"\xff", b"V"]


# --- the adapter ------------------------------------------------------------------------


def test_python_can_open_sequence_opens_at_250k() -> None:
    """What slcanBus(channel, bitrate=250000) writes at open (python-can 4.6.1)."""
    a = lw.Adapter()
    answers = [a.handle(line)[0] for line in (b"C", b"S5", b"", b"O", b"O")]
    # C on a closed channel and the empty line are errors, the second O too: python-can
    # reads past every answer that is not a frame
    assert answers == [lw.BEL, lw.CR, lw.BEL, lw.CR, lw.BEL]
    assert a.is_open and a.bitrate == 250_000 and not a.listen_only


def test_transmit_only_while_open_and_not_listen_only() -> None:
    a = lw.Adapter()
    assert a.handle(b"t0011AA") == (lw.BEL, [])
    a.handle(b"L")
    assert a.handle(b"t0011AA") == (lw.BEL, [])
    a.handle(b"C")
    a.handle(b"O")
    assert a.handle(b"t0011AA") == (b"z\r", [lw.Frame(0x001, b"\xaa")])
    assert a.handle(b"T000000010") == (b"Z\r", [lw.Frame(1, extended=True)])
    assert a.handle(b"r0018") == (b"z\r", [lw.Frame(1, remote=True, length=8)])
    assert a.handle(b"t0011AA0001")[0] == lw.BEL  # a transmit carries no timestamp


def test_settings_only_while_closed() -> None:
    a = lw.Adapter()
    assert a.handle(b"Z1")[0] == lw.CR and a.timestamps
    assert a.handle(b"s031C")[0] == lw.CR and a.btr == "031C"
    assert a.handle(b"S9")[0] == lw.BEL  # not in LAWICEL's table
    assert a.handle(b"M00000000")[0] == lw.CR
    a.handle(b"O")
    for line in (b"S5", b"Z0", b"s031C", b"m FFFFFFF", b"M00000000"):
        assert a.handle(line)[0] == lw.BEL, line
    assert a.timestamps


def test_version_serial_and_flags() -> None:
    a = lw.Adapter(serial="AB12")
    assert a.handle(b"V") == (b"V1013\r", [])
    assert a.handle(b"N") == (b"NAB12\r", [])
    assert a.handle(b"F")[0] == lw.BEL  # closed
    a.handle(b"O")
    assert a.handle(b"F") == (b"F00\r", [])
    assert a.handle(b"\xff\xfe")[0] == lw.BEL
    assert a.errors == 2 and a.commands == 6


def test_received_frames_go_to_the_host_only_while_open() -> None:
    a = lw.Adapter()
    f = lw.Frame(0x021, b"\x01\x02")
    assert a.receive(f, 5) is None
    a.handle(b"Z1")
    a.handle(b"O")
    assert a.receive(f, 61000) == b"t02120102" + b"03E8" + b"\r"
