"""GRBL 1.1 line protocol: command builders, realtime bytes, reply parser, flow control.

Host -> GRBL: G-code and ``$`` lines ending ``\\n``, plus single realtime bytes that
GRBL picks out of the stream wherever they appear (they never enter the RX buffer).
GRBL -> host: lines ending ``\\r\\n``: ``ok`` / ``error:N`` answers (one per line sent,
used for streaming), and pushes (``ALARM:N``, ``[...]`` feedback, ``$N=V`` settings,
``<...>`` status reports, the ``Grbl 1.1h ['$' for help]`` banner).

Everything here is pure: no I/O, no clocks. Decoders raise a :class:`GrblProtocolError`
subclass on malformed input and nothing else.
"""

from __future__ import annotations

import math
import re
from collections import deque
from dataclasses import dataclass
from enum import IntEnum

from firmware_protocol.errors import ProtocolError

# GRBL's serial RX ring buffer (bytes) and planner size (blocks) on an ATmega328p.
RX_BUFFER_SIZE = 128
PLANNER_BLOCKS = 15
# GRBL's LINE_BUFFER_SIZE: a line of this many significant characters or more is
# refused with error:11 (whitespace, control characters and comments do not count).
LINE_BUFFER_SIZE = 80
MAX_SIGNIFICANT_CHARS = LINE_BUFFER_SIZE - 1
# Longest line the parser buffers before it declares garbage and resynchronises.
MAX_REPLY_LINE = 256
BANNER_EXAMPLE = "Grbl 1.1h ['$' for help]"
# Decimal places GRBL reports positions with in mm mode.
POSITION_DECIMALS = 3


class GrblProtocolError(ProtocolError):
    """Bytes or fields that do not form a valid GRBL message.

    ``messages`` holds what :meth:`GrblLineParser.feed` decoded before the bad line.
    """

    def __init__(self, *args: object) -> None:
        super().__init__(*args)
        self.messages: list[Message] = []


class GrblLineTooLong(GrblProtocolError):
    """A reply line exceeded :data:`MAX_REPLY_LINE` bytes without a terminator."""


class GrblBadLine(GrblProtocolError):
    """A complete reply line that is not any GRBL message (bad bytes, fields or numbers)."""

    def __init__(self, message: str, line: bytes = b"") -> None:
        super().__init__(message)
        self.line = line


class GrblCommandError(GrblProtocolError):
    """A command the builders refuse to produce (GRBL would refuse it too)."""


class GrblFlowError(GrblProtocolError):
    """Character-counting misuse: a line that does not fit, or an answer with nothing sent."""


# --- realtime commands ------------------------------------------------------------------


class Realtime(IntEnum):
    """GRBL 1.1 realtime command bytes: executed on receipt, never buffered, never answered."""

    SOFT_RESET = 0x18
    STATUS_REPORT = 0x3F  # '?'
    CYCLE_START = 0x7E  # '~'
    FEED_HOLD = 0x21  # '!'
    SAFETY_DOOR = 0x84
    JOG_CANCEL = 0x85
    DEBUG_REPORT = 0x86  # only with DEBUG builds
    FEED_OVR_RESET = 0x90
    FEED_OVR_COARSE_PLUS = 0x91
    FEED_OVR_COARSE_MINUS = 0x92
    FEED_OVR_FINE_PLUS = 0x93
    FEED_OVR_FINE_MINUS = 0x94
    RAPID_OVR_RESET = 0x95
    RAPID_OVR_MEDIUM = 0x96
    RAPID_OVR_LOW = 0x97
    SPINDLE_OVR_RESET = 0x99
    SPINDLE_OVR_COARSE_PLUS = 0x9A
    SPINDLE_OVR_COARSE_MINUS = 0x9B
    SPINDLE_OVR_FINE_PLUS = 0x9C
    SPINDLE_OVR_FINE_MINUS = 0x9D
    SPINDLE_OVR_STOP = 0x9E
    COOLANT_FLOOD_TOGGLE = 0xA0
    COOLANT_MIST_TOGGLE = 0xA1

    @property
    def byte(self) -> bytes:
        return bytes((self.value,))


_REALTIME_VALUES = frozenset(int(r) for r in Realtime)


def is_realtime(b: int) -> bool:
    """True for the bytes GRBL's serial interrupt intercepts as realtime commands."""
    return b in _REALTIME_VALUES


# --- error and alarm tables ---------------------------------------------------------------

ERROR_MESSAGES: dict[int, str] = {
    1: "G-code words consist of a letter and a value. Letter was not found.",
    2: "Numeric value format is not valid or missing an expected value.",
    3: "Grbl '$' system command was not recognized or supported.",
    4: "Negative value received for an expected positive value.",
    5: "Homing cycle is not enabled via settings.",
    6: "Minimum step pulse time must be greater than 3usec.",
    7: "EEPROM read failed. Reset and restored to default values.",
    8: "Grbl '$' command cannot be used unless Grbl is IDLE. Ensures smooth operation "
    "during a job.",
    9: "G-code locked out during alarm or jog state.",
    10: "Soft limits cannot be enabled without homing also enabled.",
    11: "Max characters per line exceeded. Line was not processed and executed.",
    12: "Grbl '$' setting value exceeds the maximum step rate supported.",
    13: "Safety door detected as opened and door state initiated.",
    14: "Build info or startup line exceeded EEPROM line length limit.",
    15: "Jog target exceeds machine travel. Command ignored.",
    16: "Jog command with no '=' or contains prohibited g-code.",
    17: "Laser mode requires PWM output.",
    20: "Unsupported or invalid g-code command found in block.",
    21: "More than one g-code command from same modal group found in block.",
    22: "Feed rate has not yet been set or is undefined.",
    23: "G-code command in block requires an integer value.",
    24: "Two G-code commands that both require the use of the XYZ axis words were "
    "detected in the block.",
    25: "A G-code word was repeated in the block.",
    26: "A G-code command implicitly or explicitly requires XYZ axis words in the block, "
    "but none were detected.",
    27: "N line number value is not within the valid range of 1 - 9,999,999.",
    28: "A G-code command was sent, but is missing some required P or L value words in the line.",
    29: "Grbl supports six work coordinate systems G54-G59. G59.1, G59.2, and G59.3 are "
    "not supported.",
    30: "The G53 G-code command requires either a G0 seek or G1 feed motion mode to be "
    "active. A different motion was active.",
    31: "There are unused axis words in the block and G80 motion mode cancel is active.",
    32: "A G2 or G3 arc was commanded but there are no XYZ axis words in the selected "
    "plane to trace the arc.",
    33: "The motion command has an invalid target. G2, G3, and G38.2 generates this "
    "error, if the arc is impossible to generate or if the probe target is the current "
    "position.",
    34: "A G2 or G3 arc, traced with the radius definition, had a mathematical error when "
    "computing the arc geometry.",
    35: "A G2 or G3 arc, traced with the offset definition, is missing the IJK offset word "
    "in the selected plane to trace the arc.",
    36: "There are unused, leftover G-code words that aren't used by any command in the block.",
    37: "The G43.1 dynamic tool length offset command cannot apply an offset to an axis "
    "other than its configured axis.",
    38: "Tool number greater than max supported value.",
}

ALARM_MESSAGES: dict[int, str] = {
    1: "Hard limit triggered. Machine position is likely lost due to sudden and immediate "
    "halt. Re-homing is highly recommended.",
    2: "G-code motion target exceeds machine travel. Machine position safely retained. "
    "Alarm may be unlocked.",
    3: "Reset while in motion. Grbl cannot guarantee position. Lost steps are likely. "
    "Re-homing is highly recommended.",
    4: "Probe fail. The probe is not in the expected initial state before starting probe "
    "cycle, where G38.2 and G38.3 is not triggered and G38.4 and G38.5 is triggered.",
    5: "Probe fail. Probe did not contact the workpiece within the programmed travel for "
    "G38.2 and G38.4.",
    6: "Homing fail. Reset during active homing cycle.",
    7: "Homing fail. Safety door was opened during active homing cycle.",
    8: "Homing fail. Cycle failed to clear limit switch when pulling off. Try increasing "
    "pull-off setting or check wiring.",
    9: "Homing fail. Could not find limit switch within search distance. Defined as "
    "1.5 * max_travel on search and 5 * pulloff on locate phases.",
    10: "Homing fail. On dual axis machines, could not find the second limit switch for "
    "self-squaring.",
}

# Alarms after which the machine position cannot be trusted (re-home).
POSITION_LOST_ALARMS = frozenset({1, 3, 6, 7, 8, 9, 10})
# Alarms that lock GRBL until a soft reset ("[MSG:Reset to continue]"); no status replies.
CRITICAL_ALARMS = frozenset({1, 2})


def error_message(code: int) -> str:
    return ERROR_MESSAGES.get(code, f"Unknown error code {code}.")


def alarm_message(code: int) -> str:
    return ALARM_MESSAGES.get(code, f"Unknown alarm code {code}.")


# --- messages -----------------------------------------------------------------------------


@dataclass(frozen=True)
class Ok:
    """``ok``: the line was parsed and planned (not executed)."""


@dataclass(frozen=True)
class Error:
    """``error:N``: the line was refused and nothing of it executed."""

    code: int

    @property
    def message(self) -> str:
        return error_message(self.code)


@dataclass(frozen=True)
class Alarm:
    """``ALARM:N``: pushed when GRBL enters the alarm state."""

    code: int

    @property
    def message(self) -> str:
        return alarm_message(self.code)

    @property
    def position_lost(self) -> bool:
        return self.code in POSITION_LOST_ALARMS

    @property
    def critical(self) -> bool:
        return self.code in CRITICAL_ALARMS


@dataclass(frozen=True)
class Banner:
    """The welcome line printed at power-up and after every reset."""

    version: str
    text: str = BANNER_EXAMPLE


@dataclass(frozen=True)
class Msg:
    """``[MSG:text]``: a non-queried feedback message."""

    text: str

    @property
    def alarm_lock(self) -> bool:
        return "to unlock" in self.text

    @property
    def reset_to_continue(self) -> bool:
        return self.text == "Reset to continue"


@dataclass(frozen=True)
class Feedback:
    """Any other ``[KIND:text]`` push (``GC``, ``HLP``, ``echo``, or one not known here)."""

    kind: str
    text: str


@dataclass(frozen=True)
class ParserState:
    """``[GC:...]``: the g-code parser's modal state, one word per item."""

    words: tuple[str, ...]


@dataclass(frozen=True)
class Parameter:
    """``[G54:x,y,z]`` ... ``[TLO:z]``, ``[PRB:x,y,z:ok]`` from ``$#``."""

    name: str
    values: tuple[float, ...]
    probe_success: bool | None = None


@dataclass(frozen=True)
class Version:
    """``[VER:1.1h.20190830:info]`` from ``$I``."""

    version: str
    info: str


@dataclass(frozen=True)
class Options:
    """``[OPT:codes,blocks,rx]`` from ``$I`` (the numbers appear from 1.1f on)."""

    codes: str
    planner_blocks: int | None = None
    rx_buffer_bytes: int | None = None


@dataclass(frozen=True)
class Echo:
    """``[echo:LINE]``: the pre-parsed line, if echo is compiled in."""

    line: str


@dataclass(frozen=True)
class Setting:
    """``$N=V`` from ``$$``; the value is kept as GRBL printed it."""

    number: int
    value: str

    @property
    def float_value(self) -> float:
        return float(self.value)


@dataclass(frozen=True)
class StartupLine:
    """``$Nk=line`` from ``$N``."""

    index: int
    line: str


@dataclass(frozen=True)
class StartupResult:
    """``>LINE:ok`` or ``>LINE:error:N``: a startup line GRBL executed by itself."""

    line: str
    error_code: int | None = None


MACHINE_STATES = ("Idle", "Run", "Hold", "Jog", "Alarm", "Door", "Check", "Home", "Sleep")
_SUBSTATES: dict[str, range] = {"Hold": range(2), "Door": range(4)}
PIN_LETTERS = frozenset("XYZABCPDHRS")
ACCESSORY_LETTERS = frozenset("SCFM")


@dataclass(frozen=True)
class Status:
    """``<State|MPos:..|...>``: a realtime status report, every GRBL 1.1 field parsed.

    Positions are in the report units (mm unless ``$13=1``), ``(x, y, z[, a...])``.
    ``buffer`` is ``(planner blocks free, RX bytes free)``. Fields GRBL left out are None.
    """

    state: str
    substate: int | None = None
    mpos: tuple[float, ...] | None = None
    wpos: tuple[float, ...] | None = None
    wco: tuple[float, ...] | None = None
    buffer: tuple[int, int] | None = None
    line_number: int | None = None
    feed: float | None = None
    spindle: float | None = None
    pins: str = ""
    overrides: tuple[int, int, int] | None = None
    accessories: str | None = None
    extra: tuple[tuple[str, str], ...] = ()

    @property
    def state_text(self) -> str:
        return self.state if self.substate is None else f"{self.state}:{self.substate}"

    def machine_position(self, wco: tuple[float, ...] | None = None) -> tuple[float, ...] | None:
        """MPos, or WPos + WCO (this report's WCO, else the last one the caller saw)."""
        if self.mpos is not None:
            return self.mpos
        offset = self.wco or wco
        if self.wpos is None or offset is None:
            return None
        return tuple(w + o for w, o in zip(self.wpos, offset, strict=False))


Message = (
    Ok
    | Error
    | Alarm
    | Banner
    | Msg
    | Feedback
    | ParserState
    | Parameter
    | Version
    | Options
    | Echo
    | Setting
    | StartupLine
    | StartupResult
    | Status
)


# --- decoding -----------------------------------------------------------------------------

_NUM = r"[-+]?(?:\d+\.?\d*|\.\d+)"
_RE_NUM = re.compile(_NUM + r"\Z", re.ASCII)
_RE_INT = re.compile(r"\d{1,9}\Z", re.ASCII)
_RE_CODE = re.compile(r"(error|ALARM):(\d{1,3})\Z", re.ASCII)
_RE_BANNER = re.compile(r"Grbl (\d+\.\d+[a-z]?) \[(.*)\]\Z", re.ASCII)
_RE_SETTING = re.compile(r"\$(\d{1,3})=(" + _NUM + r")\Z", re.ASCII)
_RE_STARTUP_LINE = re.compile(r"\$N(\d)=(.*)\Z", re.ASCII)
_RE_STARTUP_RESULT = re.compile(r">(.*):(?:ok|error:(\d{1,3}))\Z", re.ASCII)
_RE_BRACKET = re.compile(r"\[([A-Za-z][A-Za-z0-9]*):(.*)\]\Z", re.ASCII)
_RE_EOL = re.compile(rb"[\r\n]")
_PARAM_NAMES = frozenset({"G54", "G55", "G56", "G57", "G58", "G59", "G28", "G30", "G92", "TLO"})


def _bad(reason: str, raw: bytes) -> GrblBadLine:
    return GrblBadLine(f"{reason}: {raw[:80]!r}", raw)


def _num(text: str, raw: bytes) -> float:
    if not _RE_NUM.match(text):
        raise _bad(f"bad number {text[:20]!r}", raw)
    return float(text)


def _int(text: str, raw: bytes) -> int:
    if not _RE_INT.match(text):
        raise _bad(f"bad integer {text[:20]!r}", raw)
    return int(text)


def _nums(text: str, raw: bytes, count: range) -> tuple[float, ...]:
    parts = text.split(",")
    if len(parts) not in count:
        raise _bad(f"expected {count.start}..{count.stop - 1} values", raw)
    return tuple(_num(p, raw) for p in parts)


def _ints(text: str, raw: bytes, count: int) -> tuple[int, ...]:
    parts = text.split(",")
    if len(parts) != count:
        raise _bad(f"expected {count} integers", raw)
    return tuple(_int(p, raw) for p in parts)


def _letters(text: str, allowed: frozenset[str], raw: bytes) -> str:
    if not text or any(c not in allowed for c in text) or len(set(text)) != len(text):
        raise _bad(f"bad letter set {text[:20]!r}", raw)
    return text


def _parse_status(body: str, raw: bytes) -> Status:
    fields = body.split("|")
    head = fields[0]
    name, sep, sub = head.partition(":")
    if name not in MACHINE_STATES:
        raise _bad(f"unknown state {head[:20]!r}", raw)
    substate: int | None = None
    if sep:
        allowed = _SUBSTATES.get(name)
        code = _int(sub, raw)
        if allowed is None or code not in allowed:
            raise _bad(f"bad substate {head[:20]!r}", raw)
        substate = code
    values: dict[str, object] = {}
    extra: list[tuple[str, str]] = []
    seen: set[str] = set()
    axes = range(1, 7)
    for field in fields[1:]:
        key, sep, val = field.partition(":")
        if not sep or not key:
            raise _bad(f"bad status field {field[:20]!r}", raw)
        if key in seen:
            raise _bad(f"repeated status field {key[:20]!r}", raw)
        seen.add(key)
        if key == "MPos":
            values["mpos"] = _nums(val, raw, axes)
        elif key == "WPos":
            values["wpos"] = _nums(val, raw, axes)
        elif key == "WCO":
            values["wco"] = _nums(val, raw, axes)
        elif key == "Bf":
            blocks, rx = _ints(val, raw, 2)
            values["buffer"] = (blocks, rx)
        elif key == "Ln":
            values["line_number"] = _int(val, raw)
        elif key == "F":
            if "FS" in seen:
                raise _bad("both F and FS", raw)
            values["feed"] = _nums(val, raw, range(1, 2))[0]
        elif key == "FS":
            if "F" in seen:
                raise _bad("both F and FS", raw)
            feed, spindle = _nums(val, raw, range(2, 3))
            values["feed"], values["spindle"] = feed, spindle
        elif key == "Pn":
            values["pins"] = _letters(val, PIN_LETTERS, raw)
        elif key == "Ov":
            f, r, s = _ints(val, raw, 3)
            values["overrides"] = (f, r, s)
        elif key == "A":
            values["accessories"] = _letters(val, ACCESSORY_LETTERS, raw)
        elif key.isalpha():
            extra.append((key, val))
        else:
            raise _bad(f"bad status field {field[:20]!r}", raw)
    if "mpos" not in values and "wpos" not in values:
        raise _bad("status report without a position", raw)
    if len(fields) < 2 or fields[1].partition(":")[0] not in ("MPos", "WPos"):
        raise _bad("position is not the second status field", raw)
    return Status(state=name, substate=substate, extra=tuple(extra), **values)  # type: ignore[arg-type]


def _parse_bracket(kind: str, text: str, raw: bytes) -> Message:
    if kind == "MSG":
        return Msg(text)
    if kind == "GC":
        words = tuple(text.split())
        if not words:
            raise _bad("empty parser state", raw)
        return ParserState(words)
    if kind == "echo":
        return Echo(text)
    if kind == "VER":
        version, _, info = text.partition(":")
        if not version:
            raise _bad("empty version", raw)
        return Version(version, info)
    if kind == "OPT":
        parts = text.split(",")
        if len(parts) == 1:
            return Options(parts[0])
        if len(parts) == 3:
            return Options(parts[0], _int(parts[1], raw), _int(parts[2], raw))
        raise _bad("bad build options", raw)
    if kind == "PRB":
        coords, sep, flag = text.rpartition(":")
        if not sep or flag not in ("0", "1"):
            raise _bad("bad probe result", raw)
        return Parameter("PRB", _nums(coords, raw, range(1, 7)), flag == "1")
    if kind in _PARAM_NAMES:
        return Parameter(kind, _nums(text, raw, range(1, 7)))
    return Feedback(kind, text)


def parse_line(raw: bytes) -> Message:
    """One reply line without its terminator -> its message; GrblBadLine if it is none."""
    if any(b < 0x20 or b > 0x7E for b in raw if b != 0x09):
        raise _bad("non-printable bytes", raw)
    line = raw.decode("ascii").strip()
    if not line:
        raise _bad("empty line", raw)
    if line == "ok":
        return Ok()
    m = _RE_CODE.match(line)
    if m:
        code = int(m.group(2))
        return Error(code) if m.group(1) == "error" else Alarm(code)
    if line[0] == "<":
        if line[-1] != ">":
            raise _bad("unterminated status report", raw)
        return _parse_status(line[1:-1], raw)
    if line[0] == "[":
        m = _RE_BRACKET.match(line)
        if not m:
            raise _bad("bad feedback message", raw)
        return _parse_bracket(m.group(1), m.group(2), raw)
    if line[0] == "$":
        m = _RE_SETTING.match(line)
        if m:
            return Setting(int(m.group(1)), m.group(2))
        m = _RE_STARTUP_LINE.match(line)
        if m:
            return StartupLine(int(m.group(1)), m.group(2))
        raise _bad("bad setting line", raw)
    if line[0] == ">":
        m = _RE_STARTUP_RESULT.match(line)
        if not m:
            raise _bad("bad startup line result", raw)
        err = m.group(2)
        return StartupResult(m.group(1), None if err is None else int(err))
    m = _RE_BANNER.match(line)
    if m:
        return Banner(m.group(1), line)
    raise _bad("unknown line", raw)


class GrblLineParser:
    """Incremental reply parser: ``feed(bytes) -> list[Message]``.

    Lines end at ``\\r`` or ``\\n`` (so ``\\r\\n``, ``\\n`` and a ``\\r`` and ``\\n`` split
    across reads all work); empty lines are skipped. A bad line raises a
    :class:`GrblProtocolError` whose ``messages`` holds the good messages decoded before
    it in the same call; the bytes after it stay buffered, so call ``feed(b"")`` until it
    returns to drain them. A line longer than ``max_line`` raises :class:`GrblLineTooLong`
    once and is skipped up to its terminator (resync).
    """

    def __init__(self, max_line: int = MAX_REPLY_LINE) -> None:
        if max_line < 8:
            raise ValueError("max_line must be >= 8")
        self.max_line = max_line
        self._buf = bytearray()
        self._discarding = False

    @property
    def buffered(self) -> int:
        return len(self._buf)

    def reset(self) -> None:
        self._buf.clear()
        self._discarding = False

    def feed(self, data: bytes) -> list[Message]:
        self._buf += data
        out: list[Message] = []
        while True:
            m = _RE_EOL.search(self._buf)
            if m is None:
                if len(self._buf) > self.max_line:
                    dropped = len(self._buf)
                    self._buf.clear()
                    if not self._discarding:
                        self._discarding = True
                        err = GrblLineTooLong(f"reply line over {self.max_line} bytes ({dropped})")
                        err.messages = out
                        raise err
                return out
            end = m.start()
            raw = bytes(self._buf[:end])
            del self._buf[: end + 1]
            if self._discarding:
                self._discarding = False
                continue
            if not raw:
                continue
            if len(raw) > self.max_line:
                err = GrblLineTooLong(f"reply line over {self.max_line} bytes ({len(raw)})")
                err.messages = out
                raise err
            try:
                out.append(parse_line(raw))
            except GrblProtocolError as exc:
                exc.messages = out
                raise


def parse_stream(data: bytes) -> tuple[list[Message], int]:
    """Decode a whole byte string: (messages, number of bad lines). For tests and tools."""
    parser = GrblLineParser()
    messages: list[Message] = []
    bad = 0
    chunk = data
    while True:
        try:
            messages += parser.feed(chunk)
            return messages, bad
        except GrblProtocolError as exc:
            messages += exc.messages
            bad += 1
            chunk = b""


# --- host side: splitting the host's byte stream (what GRBL's serial ISR does) -----------


class GrblHostParser:
    """Splits bytes a host sends into realtime commands and lines, as GRBL's serial ISR does.

    Realtime bytes are taken out wherever they appear, even mid-line. Other bytes of
    0x80 and above are dropped. A line ends at ``\\r`` or ``\\n``; GRBL answers an empty
    line with ``ok`` too, so ``\\r\\n`` gives two lines.

    The rule stated as one function, for reading a host's byte stream whole (a capture,
    a test). The emulator (:mod:`drivers.sim.grbl_emulator`) applies the same rule byte
    by byte as each byte arrives, because it also keeps GRBL's receive buffer
    (:data:`RX_BUFFER_SIZE` bytes, overflow dropped) between the split and the line
    reader; its wire log agrees with this parser (tests/drivers/sim).
    """

    def __init__(self, max_line: int = 1024) -> None:
        self.max_line = max_line
        self._line = bytearray()
        self.overflowed = False

    def feed(self, data: bytes) -> list[Realtime | str]:
        out: list[Realtime | str] = []
        for b in data:
            if b in _REALTIME_VALUES:
                out.append(Realtime(b))
            elif b >= 0x80:
                continue
            elif b in (0x0A, 0x0D):
                out.append(self._line.decode("ascii"))
                self._line.clear()
                self.overflowed = False
            elif len(self._line) < self.max_line:
                self._line.append(b)
            else:
                self.overflowed = True
        return out


# --- commands -----------------------------------------------------------------------------


def significant_length(line: str) -> int:
    """Characters GRBL keeps of a line: no whitespace, control characters or comments."""
    count = 0
    in_paren = False
    for ch in line:
        if in_paren:
            in_paren = ch != ")"
        elif ch == "(":
            in_paren = True
        elif ch == ";":
            break
        elif ch > " " and ch != "\x7f":
            count += 1
    return count


def check_line(line: str) -> str:
    """Return ``line`` if GRBL would accept it as one line, else raise GrblCommandError."""
    if not line.isascii():
        raise GrblCommandError(f"non-ASCII command {line[:40]!r}")
    if any(ch in "\r\n" or ord(ch) in _REALTIME_VALUES for ch in line):
        raise GrblCommandError(f"line contains a terminator or realtime byte: {line[:40]!r}")
    n = significant_length(line)
    if n > MAX_SIGNIFICANT_CHARS:
        raise GrblCommandError(
            f"line has {n} significant characters; GRBL refuses {LINE_BUFFER_SIZE} or more "
            "with error:11"
        )
    return line


def encode_line(line: str) -> bytes:
    """The bytes to send for one line (checked, ``\\n``-terminated, as GRBL senders do)."""
    return check_line(line).encode("ascii") + b"\n"


def format_number(value: float, decimals: int = POSITION_DECIMALS) -> str:
    """``12.5`` -> ``"12.5"``, ``100.0`` -> ``"100"``, ``-0.0001`` -> ``"0"``; no exponent."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise GrblCommandError(f"not a number: {value!r}")
    if not math.isfinite(value):
        raise GrblCommandError(f"not a finite number: {value!r}")
    if abs(value) >= 1e9:
        raise GrblCommandError(f"number out of range: {value!r}")
    text = f"{value:.{decimals}f}"
    if "." in text:
        text = text.rstrip("0").rstrip(".")
    if text in ("-0", ""):
        text = "0"
    return text


def _axes(x: float | None, y: float | None, z: float | None) -> str:
    words = [f"{k}{format_number(v)}" for k, v in (("X", x), ("Y", y), ("Z", z)) if v is not None]
    return " ".join(words)


def _feed(feed_mm_min: float) -> str:
    if not isinstance(feed_mm_min, int | float) or not feed_mm_min > 0:
        raise GrblCommandError(f"feed must be > 0, got {feed_mm_min!r}")
    return f"F{format_number(feed_mm_min, 1)}"


def mm_absolute() -> str:
    """``G21 G90``: millimetres, absolute distances."""
    return "G21 G90"


def rapid(x: float | None = None, y: float | None = None, z: float | None = None) -> str:
    """``G0 X.. Y..``: move at the machine's maximum rates."""
    axes = _axes(x, y, z)
    if not axes:
        raise GrblCommandError("G0 needs at least one axis word")
    return check_line(f"G0 {axes}")


def linear(
    x: float | None = None,
    y: float | None = None,
    z: float | None = None,
    feed_mm_min: float | None = None,
) -> str:
    """``G1 X.. Y.. F..``: straight move at ``feed_mm_min`` (mm/min)."""
    axes = _axes(x, y, z)
    if not axes:
        raise GrblCommandError("G1 needs at least one axis word")
    words = ["G1", axes]
    if feed_mm_min is not None:
        words.append(_feed(feed_mm_min))
    return check_line(" ".join(words))


def jog(
    x: float | None = None,
    y: float | None = None,
    z: float | None = None,
    *,
    feed_mm_min: float,
    incremental: bool = False,
) -> str:
    """``$J=G21G90X..Y..F..``: a jog (cancellable with :attr:`Realtime.JOG_CANCEL`)."""
    axes = _axes(x, y, z).replace(" ", "")
    if not axes:
        raise GrblCommandError("a jog needs at least one axis word")
    mode = "G91" if incremental else "G90"
    return check_line(f"$J=G21{mode}{axes}{_feed(feed_mm_min)}")


def dwell(seconds: float) -> str:
    """``G4 P..``: wait until the planner is empty plus ``seconds`` (a sync point)."""
    if not isinstance(seconds, int | float) or not seconds >= 0:
        raise GrblCommandError(f"dwell must be >= 0 s, got {seconds!r}")
    return f"G4 P{format_number(seconds)}"


def home() -> str:
    return "$H"


def unlock() -> str:
    return "$X"


def settings_dump() -> str:
    return "$$"


def parser_state() -> str:
    return "$G"


def parameters() -> str:
    return "$#"


def build_info() -> str:
    return "$I"


def check_mode() -> str:
    return "$C"


def setting_write(number: int, value: float) -> str:
    """``$N=V``: store a setting in GRBL's EEPROM."""
    if isinstance(number, bool) or not isinstance(number, int) or not 0 <= number <= 255:
        raise GrblCommandError(f"setting number must be 0..255, got {number!r}")
    if isinstance(value, bool):
        value = int(value)
    return check_line(f"${number}={format_number(value)}")


# --- character-counting flow control -------------------------------------------------------


class CharacterCounter:
    """Streaming by character counting into GRBL's RX buffer.

    Every line sent occupies its bytes (terminator included) in GRBL's RX buffer until
    GRBL answers it (``ok`` or ``error``), answers arrive in order. A line may be sent
    while the bytes in flight plus its own stay below ``rx_buffer_size`` (one byte kept
    spare, as GRBL's reference streamer does). Realtime bytes never count.
    """

    def __init__(self, rx_buffer_size: int = RX_BUFFER_SIZE) -> None:
        if rx_buffer_size < 2:
            raise ValueError("rx_buffer_size must be >= 2")
        self.rx_buffer_size = rx_buffer_size
        self._lines: deque[tuple[str, int]] = deque()
        self._in_flight = 0

    @property
    def in_flight(self) -> int:
        """Bytes sent and not yet answered."""
        return self._in_flight

    @property
    def pending(self) -> int:
        """Lines sent and not yet answered."""
        return len(self._lines)

    @property
    def pending_lines(self) -> list[str]:
        return [line for line, _ in self._lines]

    @staticmethod
    def cost(line: str) -> int:
        return len(encode_line(line))

    def fits(self, line: str) -> bool:
        """Whether the line could ever be sent (fits an empty buffer)."""
        return self.cost(line) < self.rx_buffer_size

    def can_send(self, line: str) -> bool:
        return self._in_flight + self.cost(line) < self.rx_buffer_size

    def sent(self, line: str) -> None:
        n = self.cost(line)
        if self._in_flight + n >= self.rx_buffer_size:
            raise GrblFlowError(
                f"{n} bytes do not fit: {self._in_flight} of {self.rx_buffer_size} in flight"
            )
        self._lines.append((line, n))
        self._in_flight += n

    def acked(self) -> str:
        """An ``ok`` or ``error`` arrived: the oldest line left the buffer; return it."""
        if not self._lines:
            raise GrblFlowError("an answer arrived with no line in flight")
        line, n = self._lines.popleft()
        self._in_flight -= n
        return line

    def reset(self) -> None:
        """GRBL reset (banner): its RX buffer is empty and no answer will come."""
        self._lines.clear()
        self._in_flight = 0
