"""GRBL 1.1 codec: golden replies, status reports, builders, flow control, splits, fuzz."""

from __future__ import annotations

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_protocol import ProtocolError, grbl
from firmware_protocol.grbl import (
    Alarm,
    Banner,
    CharacterCounter,
    Echo,
    Error,
    Feedback,
    GrblBadLine,
    GrblCommandError,
    GrblFlowError,
    GrblHostParser,
    GrblLineParser,
    GrblLineTooLong,
    GrblProtocolError,
    Msg,
    Ok,
    Options,
    Parameter,
    ParserState,
    Realtime,
    Setting,
    StartupLine,
    StartupResult,
    Status,
    Version,
)

# --- golden reply lines --------------------------------------------------------------------

GOLDEN: list[tuple[bytes, grbl.Message]] = [
    (b"ok", Ok()),
    (b"error:9", Error(9)),
    (b"error:38", Error(38)),
    (b"ALARM:1", Alarm(1)),
    (b"ALARM:10", Alarm(10)),
    (b"Grbl 1.1h ['$' for help]", Banner("1.1h", "Grbl 1.1h ['$' for help]")),
    (b"Grbl 1.1f ['$' for help]", Banner("1.1f", "Grbl 1.1f ['$' for help]")),
    (b"[MSG:'$H'|'$X' to unlock]", Msg("'$H'|'$X' to unlock")),
    (b"[MSG:Reset to continue]", Msg("Reset to continue")),
    (b"[MSG:Caution: Unlocked]", Msg("Caution: Unlocked")),
    (b"[MSG:Pgm End]", Msg("Pgm End")),
    (
        b"[GC:G0 G54 G17 G21 G90 G94 M5 M9 T0 F0 S0]",
        ParserState(("G0", "G54", "G17", "G21", "G90", "G94", "M5", "M9", "T0", "F0", "S0")),
    ),
    (
        b"[HLP:$$ $# $G $I $N $x=val $Nx=line $J=line $SLP $C $X $H ~ ! ? ctrl-x]",
        Feedback("HLP", "$$ $# $G $I $N $x=val $Nx=line $J=line $SLP $C $X $H ~ ! ? ctrl-x"),
    ),
    (b"[G54:0.000,0.000,0.000]", Parameter("G54", (0.0, 0.0, 0.0))),
    (b"[G92:1.500,-2.000,0.000]", Parameter("G92", (1.5, -2.0, 0.0))),
    (b"[TLO:0.000]", Parameter("TLO", (0.0,))),
    (b"[PRB:0.000,0.000,0.000:0]", Parameter("PRB", (0.0, 0.0, 0.0), False)),
    (b"[PRB:1.000,2.000,-3.250:1]", Parameter("PRB", (1.0, 2.0, -3.25), True)),
    (b"[VER:1.1h.20190830:]", Version("1.1h.20190830", "")),
    (b"[VER:1.1h.20190830:rig A]", Version("1.1h.20190830", "rig A")),
    (b"[OPT:V,15,128]", Options("V", 15, 128)),
    (b"[OPT:VL]", Options("VL")),
    (b"[echo:G1X0.540Y10.4F100]", Echo("G1X0.540Y10.4F100")),
    (b"[XYZ:whatever]", Feedback("XYZ", "whatever")),
    (b"$0=10", Setting(0, "10")),
    (b"$11=0.010", Setting(11, "0.010")),
    (b"$132=200.000", Setting(132, "200.000")),
    (b"$N0=G54", StartupLine(0, "G54")),
    (b"$N1=", StartupLine(1, "")),
    (b">G54G20:ok", StartupResult("G54G20")),
    (b">G54G20:error:20", StartupResult("G54G20", 20)),
    (b">:error:7", StartupResult("", 7)),
    (
        b"<Idle|MPos:0.000,0.000,0.000|FS:0,0|WCO:0.000,0.000,0.000>",
        Status("Idle", mpos=(0.0, 0.0, 0.0), feed=0.0, spindle=0.0, wco=(0.0, 0.0, 0.0)),
    ),
]


@pytest.mark.parametrize(("raw", "expected"), GOLDEN, ids=[g[0].decode() for g in GOLDEN])
def test_golden_reply_lines(raw: bytes, expected: grbl.Message) -> None:
    assert grbl.parse_line(raw) == expected
    assert GrblLineParser().feed(raw + b"\r\n") == [expected]


def test_error_and_alarm_messages_come_from_grbl_tables() -> None:
    assert set(grbl.ERROR_MESSAGES) == set(range(1, 18)) | set(range(20, 39))
    assert set(grbl.ALARM_MESSAGES) == set(range(1, 11))
    assert Error(9).message == "G-code locked out during alarm or jog state."
    assert Error(11).message.startswith("Max characters per line exceeded")
    assert Alarm(1).message.startswith("Hard limit triggered")
    assert Alarm(2).message.startswith("G-code motion target exceeds machine travel")
    assert "Unknown" in Error(99).message and "Unknown" in Alarm(42).message
    assert Alarm(1).critical and Alarm(2).critical and not Alarm(3).critical
    assert Alarm(3).position_lost and not Alarm(2).position_lost
    assert all(Alarm(c).position_lost for c in (6, 7, 8, 9))


# --- status reports --------------------------------------------------------------------------

FULL_STATUS = (
    b"<Run|MPos:12.500,-3.000,0.250|Bf:14,120|Ln:42|FS:1500,8000|Pn:XYP"
    b"|WCO:1.000,2.000,3.000|Ov:100,50,120|A:SFM>"
)


def test_status_report_with_every_field() -> None:
    st_ = grbl.parse_line(FULL_STATUS)
    assert st_ == Status(
        state="Run",
        mpos=(12.5, -3.0, 0.25),
        buffer=(14, 120),
        line_number=42,
        feed=1500.0,
        spindle=8000.0,
        pins="XYP",
        wco=(1.0, 2.0, 3.0),
        overrides=(100, 50, 120),
        accessories="SFM",
    )
    assert isinstance(st_, Status)
    assert st_.machine_position() == (12.5, -3.0, 0.25)


def test_status_report_wpos_feed_only_and_four_axes() -> None:
    st_ = grbl.parse_line(b"<Jog|WPos:-2.500,0.000,11.000,90.000|F:500|Ov:100,100,100>")
    assert isinstance(st_, Status)
    assert st_.wpos == (-2.5, 0.0, 11.0, 90.0)
    assert st_.mpos is None and st_.spindle is None and st_.feed == 500.0
    # WPos = MPos - WCO, so MPos = WPos + WCO (the last WCO seen if this report has none).
    assert st_.machine_position((1.0, 1.0, 1.0, 0.0)) == (-1.5, 1.0, 12.0, 90.0)
    assert st_.machine_position() is None


@pytest.mark.parametrize(
    ("text", "state", "sub"),
    [
        ("Idle", "Idle", None),
        ("Run", "Run", None),
        ("Hold:0", "Hold", 0),
        ("Hold:1", "Hold", 1),
        ("Jog", "Jog", None),
        ("Alarm", "Alarm", None),
        ("Door:0", "Door", 0),
        ("Door:1", "Door", 1),
        ("Door:2", "Door", 2),
        ("Door:3", "Door", 3),
        ("Check", "Check", None),
        ("Home", "Home", None),
        ("Sleep", "Sleep", None),
    ],
)
def test_every_machine_state(text: str, state: str, sub: int | None) -> None:
    st_ = grbl.parse_line(f"<{text}|MPos:1.000,2.000,3.000|FS:0,0>".encode())
    assert isinstance(st_, Status)
    assert (st_.state, st_.substate, st_.state_text) == (state, sub, text)


@pytest.mark.parametrize(
    "raw",
    [
        b"<Idle>",  # no position
        b"<Idle|FS:0,0|MPos:0,0,0>",  # position not second
        b"<Walk|MPos:0,0,0>",
        b"<Hold:2|MPos:0,0,0>",
        b"<Door:4|MPos:0,0,0>",
        b"<Idle:0|MPos:0,0,0>",
        b"<Idle|MPos:0,0,0|MPos:1,1,1>",
        b"<Idle|MPos:0,x,0>",
        b"<Idle|MPos:nan,0,0>",
        b"<Idle|MPos:1_0,0,0>",
        b"<Idle|MPos:>",
        b"<Idle|MPos:0,0,0|Bf:15>",
        b"<Idle|MPos:0,0,0|Bf:15,-1>",
        b"<Idle|MPos:0,0,0|F:1|FS:1,2>",
        b"<Idle|MPos:0,0,0|Pn:Q>",
        b"<Idle|MPos:0,0,0|Pn:>",
        b"<Idle|MPos:0,0,0|A:SS>",
        b"<Idle|MPos:0,0,0|Ov:100,100>",
        b"<Idle|MPos:0,0,0|Ln:x>",
        b"<Idle|MPos:0,0,0|junk>",
        b"<Idle|MPos:0,0,0",
        b"OK",
        b"error:",
        b"error:x",
        b"ALARM:1a",
        b"[MSG:unterminated",
        b"[:empty kind]",
        b"[PRB:0,0,0:2]",
        b"[OPT:V,15]",
        b"[GC:]",
        b"$x=1",
        b"$1=abc",
        b">G54",
        b"Grbl 1.1h",
        b"hello",
        b"\x00ok",
        b"ok\xff",
    ],
)
def test_bad_lines_raise_protocol_error(raw: bytes) -> None:
    with pytest.raises(GrblBadLine) as info:
        grbl.parse_line(raw)
    assert isinstance(info.value, ProtocolError)
    assert info.value.line == raw


# --- incremental parsing ---------------------------------------------------------------------

STREAM = (
    b"Grbl 1.1h ['$' for help]\r\n"
    b"[MSG:'$H'|'$X' to unlock]\r\n"
    b"ok\r\n"
    b"error:9\n"
    b"<Hold:1|MPos:1.000,2.000,0.000|Bf:15,128|FS:500,0|Ov:100,100,100>\r\n"
    b"\r\n"
    b"ALARM:2\r\n"
    b"$110=6000.000\r\n"
    b"[GC:G0 G54 G17 G21 G90 G94 M5 M9 T0 F0 S0]\r\n"
    b">G54:ok\r\n"
    b"ok\r\n"
)
STREAM_MESSAGES = GrblLineParser().feed(STREAM)


def test_stream_decodes_every_line() -> None:
    kinds = [type(m).__name__ for m in STREAM_MESSAGES]
    assert kinds == [
        "Banner",
        "Msg",
        "Ok",
        "Error",
        "Status",
        "Alarm",
        "Setting",
        "ParserState",
        "StartupResult",
        "Ok",
    ]


def test_stream_split_at_every_byte_boundary_gives_the_same_messages() -> None:
    for cut in range(len(STREAM) + 1):
        parser = GrblLineParser()
        got = parser.feed(STREAM[:cut]) + parser.feed(STREAM[cut:])
        assert got == STREAM_MESSAGES, f"split at {cut}"
        assert parser.buffered == 0


def test_stream_fed_byte_by_byte_and_cr_lf_in_separate_reads() -> None:
    parser = GrblLineParser()
    got: list[grbl.Message] = []
    for b in STREAM:
        got += parser.feed(bytes((b,)))
    assert got == STREAM_MESSAGES
    parser = GrblLineParser()
    assert parser.feed(b"ok\r") == [Ok()]
    assert parser.feed(b"\nok\r") == [Ok()]
    assert parser.feed(b"\n") == []


def test_bad_line_keeps_earlier_messages_and_the_rest_stays_buffered() -> None:
    parser = GrblLineParser()
    with pytest.raises(GrblBadLine) as info:
        parser.feed(b"ok\r\nbogus line\r\nerror:2\r\nok")
    assert info.value.messages == [Ok()]
    assert parser.feed(b"") == [Error(2)]
    assert parser.feed(b"\r\n") == [Ok()]


def test_over_long_garbage_raises_once_then_resyncs_at_every_split() -> None:
    garbage = b"x" * 1000
    data = b"ok\r\n" + garbage + b"\r\nerror:3\r\nALARM:1\r\n"
    for cut in range(0, len(data) + 1, 7):
        parser = GrblLineParser(max_line=256)
        messages: list[grbl.Message] = []
        errors = 0
        for chunk in (data[:cut], data[cut:]):
            while True:
                try:
                    messages += parser.feed(chunk)
                    break
                except GrblLineTooLong as exc:
                    errors += 1
                    messages += exc.messages
                    chunk = b""
        assert errors == 1, f"split at {cut}"
        assert messages == [Ok(), Error(3), Alarm(1)], f"split at {cut}"
        assert parser.buffered <= 256


def test_parse_stream_counts_bad_lines() -> None:
    messages, bad = grbl.parse_stream(b"ok\r\n\xff\xfe\r\n<Idle|MPos:1.0\r\nok\r\n")
    assert messages == [Ok(), Ok()]
    assert bad == 2


@settings(max_examples=400, deadline=None)
@given(st.lists(st.binary(max_size=300), max_size=8))
def test_random_bytes_only_ever_raise_grbl_protocol_error(chunks: list[bytes]) -> None:
    parser = GrblLineParser(max_line=64)
    for chunk in chunks:
        data = chunk
        for _ in range(len(chunk) + 2):
            try:
                for m in parser.feed(data):
                    assert isinstance(m, grbl.Message)
                break
            except GrblProtocolError:
                data = b""
        assert parser.buffered <= 64


_ALPHABET = st.sampled_from(list(b"<>|:,.-0123456789[]$=okerrorALARMIdleRunHoldMPosFS\r\n"))


@settings(max_examples=400, deadline=None)
@given(st.lists(_ALPHABET, max_size=200).map(bytes))
def test_near_valid_bytes_only_ever_raise_grbl_protocol_error(data: bytes) -> None:
    messages, bad = grbl.parse_stream(data)
    assert bad >= 0 and all(isinstance(m, grbl.Message) for m in messages)


# --- builders --------------------------------------------------------------------------------


def test_builders_golden() -> None:
    assert grbl.mm_absolute() == "G21 G90"
    assert grbl.linear(x=10, y=20.5, feed_mm_min=3000) == "G1 X10 Y20.5 F3000"
    assert grbl.linear(x=0.0001, y=-0.0004) == "G1 X0 Y0"
    assert grbl.linear(y=-12.34567) == "G1 Y-12.346"
    assert grbl.rapid(x=1.5, z=2) == "G0 X1.5 Z2"
    assert grbl.home() == "$H"
    assert grbl.unlock() == "$X"
    assert grbl.settings_dump() == "$$"
    assert grbl.parser_state() == "$G"
    assert grbl.build_info() == "$I"
    assert grbl.parameters() == "$#"
    assert grbl.check_mode() == "$C"
    assert grbl.jog(x=10, y=-5, feed_mm_min=1000) == "$J=G21G90X10Y-5F1000"
    assert grbl.jog(x=1, feed_mm_min=250.5, incremental=True) == "$J=G21G91X1F250.5"
    assert grbl.setting_write(20, True) == "$20=1"
    assert grbl.setting_write(110, 6000.0) == "$110=6000"
    assert grbl.setting_write(11, 0.01) == "$11=0.01"
    assert grbl.dwell(0.25) == "G4 P0.25"
    assert grbl.encode_line("G21 G90") == b"G21 G90\n"


@pytest.mark.parametrize(
    ("value", "text"),
    [
        (100.0, "100"),
        (12.5, "12.5"),
        (-0.0, "0"),
        (-0.0004, "0"),
        (1e-7, "0"),
        (123456.7891, "123456.789"),
    ],
)
def test_number_formatting(value: float, text: str) -> None:
    assert grbl.format_number(value) == text
    assert "e" not in grbl.format_number(value)


@pytest.mark.parametrize(
    "call",
    [
        lambda: grbl.linear(x=float("nan")),
        lambda: grbl.linear(x=float("inf")),
        lambda: grbl.linear(x=1, feed_mm_min=0),
        lambda: grbl.linear(x=1, feed_mm_min=-5),
        lambda: grbl.linear(),
        lambda: grbl.rapid(),
        lambda: grbl.jog(feed_mm_min=100),
        lambda: grbl.setting_write(256, 1),
        lambda: grbl.setting_write(-1, 1),
        lambda: grbl.dwell(-1),
        lambda: grbl.format_number(1e12),
        lambda: grbl.encode_line("G1 X1\nG1 X2"),
        lambda: grbl.encode_line("G1 X1 ?"),
        lambda: grbl.encode_line("G1 X1 \x18"),
        lambda: grbl.encode_line("G1 X1 é"),
    ],
)
def test_builders_refuse_what_grbl_would_refuse(call: object) -> None:
    with pytest.raises(GrblCommandError):
        call()  # type: ignore[operator]


def test_line_length_limit_counts_significant_characters() -> None:
    # GRBL keeps 79 significant characters; 80 or more is error:11.
    ok = "G1" + "X" * 77
    assert grbl.significant_length(ok) == 79
    assert grbl.encode_line(ok) == ok.encode() + b"\n"
    with pytest.raises(GrblCommandError, match="error:11"):
        grbl.encode_line(ok + "1")
    spaced = " ".join(ok) + "   (a comment) ; trailing comment"
    assert grbl.significant_length(spaced) == 79
    grbl.check_line(spaced)


def test_realtime_bytes() -> None:
    assert Realtime.STATUS_REPORT.byte == b"?"
    assert Realtime.FEED_HOLD.byte == b"!"
    assert Realtime.CYCLE_START.byte == b"~"
    assert Realtime.SOFT_RESET.byte == b"\x18"
    assert Realtime.JOG_CANCEL.byte == b"\x85"
    assert Realtime.SAFETY_DOOR == 0x84
    assert Realtime.FEED_OVR_RESET == 0x90 and Realtime.RAPID_OVR_LOW == 0x97
    assert Realtime.SPINDLE_OVR_STOP == 0x9E and Realtime.COOLANT_MIST_TOGGLE == 0xA1
    assert grbl.is_realtime(0x18) and not grbl.is_realtime(ord("G"))


# --- flow control ----------------------------------------------------------------------------


def test_character_counting_fills_to_the_buffer_and_acks_in_order() -> None:
    flow = CharacterCounter(128)
    line = "G1 X100 Y100 F3000"  # 19 bytes with "\n"
    sent: list[str] = []
    while flow.can_send(line + str(len(sent) % 10)):
        sent.append(line + str(len(sent) % 10))
        flow.sent(sent[-1])
    assert flow.pending == 6 and flow.in_flight == 6 * 20
    assert flow.in_flight + 20 >= 128 > flow.in_flight
    with pytest.raises(GrblFlowError):
        flow.sent("G1 X1 Y1 F1")
    assert flow.acked() == sent[0]
    assert flow.can_send("G1 X1 Y1 F1")
    assert flow.pending_lines == sent[1:]
    flow.reset()
    assert (flow.pending, flow.in_flight) == (0, 0)
    with pytest.raises(GrblFlowError):
        flow.acked()


def test_character_counting_boundary_keeps_one_byte_spare() -> None:
    flow = CharacterCounter(128)
    flow.sent("A" * 50)  # 51 bytes
    flow.sent("B" * 50)  # 102
    assert flow.can_send("C" * 24)  # 127 < 128
    assert not flow.can_send("C" * 25)  # 128 would fill it
    assert flow.fits("X" * 79) and not CharacterCounter(64).fits("X" * 79)


# --- host side -------------------------------------------------------------------------------


def test_host_parser_takes_realtime_bytes_out_mid_line() -> None:
    parser = GrblHostParser()
    out = parser.feed(b"G1 X1?0\x85 F1\x18\n\r\n!\xfe$$")
    assert out == [
        Realtime.STATUS_REPORT,
        Realtime.JOG_CANCEL,
        Realtime.SOFT_RESET,
        "G1 X10 F1",
        "",
        "",
        Realtime.FEED_HOLD,
    ]
    assert parser.feed(b"\n") == ["$$"]
