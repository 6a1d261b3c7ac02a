"""LAWICEL (SLCAN) ASCII protocol of serial USB-CAN adapters (CANUSB, CANable, ...).

The host writes one command per line, each ended by ``\\r`` (CR); the adapter answers
each with CR for success or ``\\a`` (BEL) for an error, some with a value first
(``V1013\\r``). Frames the adapter receives from the bus arrive unsolicited, in the
same syntax as a transmit command:

- ``tiiildd..``: standard data frame, ``iii`` the 11-bit id in 3 hex digits, ``l``
  the length 0-8, then ``l`` bytes as 2 hex digits each;
- ``Tiiiiiiiildd..``: extended data frame, 29-bit id in 8 hex digits;
- ``riiil`` / ``Riiiiiiiil``: remote (RTR) frames, a length but no data;
- with timestamps on (``Z1``), a received frame ends with 4 hex digits of
  milliseconds that wrap at 60000 (0xEA5F).

The adapter's commands kept here: ``Sn`` (bit rate 0-8: 10k ... 1M), ``sxxyy`` (the
SJA1000's BTR0/BTR1), ``O`` (open), ``L`` (open listen-only), ``C`` (close), ``V``
(hardware and software version), ``N`` (serial number), ``F`` (status flags), ``Zn``
(timestamps off/on), ``Mxxxxxxxx``/``mxxxxxxxx`` (acceptance code/mask, accepted and
not applied), and the four frame commands. A transmit command is answered ``z\\r``
(standard, also remote) or ``Z\\r`` (extended). Bit rate, timestamps and acceptance
filter are set only while the channel is closed; frames only while it is open (not
listen-only). Anything else is BEL.

python-can's ``slcan`` interface (4.6) sends ``C``, ``S<n>``, an empty line (no CAN FD
data rate) and ``O`` twice when it opens a bus, ``C`` when it shuts it down, frames
without waiting for their ``z``; it ignores every answer that is not a frame, and
reads no timestamp (it stamps a frame with the host's ``time.time()``).

:func:`encode_frame` / :func:`decode_frame` are the frame syntax; :class:`Adapter` is
the adapter's side of the command set as a pure state machine (no I/O): feed it the
host's bytes, it returns the answer bytes and the frames to put on the bus.
Malformed input raises :class:`LawicelError` and nothing else.
"""

from __future__ import annotations

from dataclasses import dataclass

from firmware_protocol.errors import ProtocolError

CR = b"\r"
BEL = b"\a"
MAX_STANDARD_ID = 0x7FF
MAX_EXTENDED_ID = 0x1FFFFFFF
MAX_LENGTH = 8
TIMESTAMP_WRAP_MS = 60000  # a received frame's timestamp counts ms modulo this
MAX_LINE = 32  # the longest valid line: "T" + 8 + 1 + 16 + 4 timestamp digits = 30

# ``Sn``: the standard bit rates, bit/s (LAWICEL's table: S7 is 800k; python-can maps
# 750k to S7, and 83.3k to S9, which this adapter answers BEL as a CANUSB does)
BITRATES = {
    0: 10_000,
    1: 20_000,
    2: 50_000,
    3: 100_000,
    4: 125_000,
    5: 250_000,
    6: 500_000,
    7: 800_000,
    8: 1_000_000,
}

_HEX = frozenset("0123456789abcdefABCDEF")


class LawicelError(ProtocolError):
    """A line that is no valid LAWICEL frame or command."""


@dataclass(frozen=True)
class Frame:
    """One classic CAN frame. ``length`` is the DLC (0-8); a remote frame has a
    length and no data, a data frame ``len(data) == length``."""

    arbitration_id: int
    data: bytes = b""
    extended: bool = False
    remote: bool = False
    length: int = -1  # -1: len(data)

    def __post_init__(self) -> None:
        limit = MAX_EXTENDED_ID if self.extended else MAX_STANDARD_ID
        if not 0 <= self.arbitration_id <= limit:
            raise LawicelError(f"id 0x{self.arbitration_id:X} out of range 0..0x{limit:X}")
        if self.length < 0:
            object.__setattr__(self, "length", len(self.data))
        if not 0 <= self.length <= MAX_LENGTH:
            raise LawicelError(f"length {self.length} out of range 0..{MAX_LENGTH}")
        if self.remote and self.data:
            raise LawicelError("a remote frame carries no data")
        if not self.remote and len(self.data) != self.length:
            raise LawicelError(f"length {self.length} but {len(self.data)} data bytes")


def encode_frame(frame: Frame, timestamp_ms: int | None = None) -> bytes:
    """The frame's line with its CR; ``timestamp_ms`` (taken modulo 60000) appended
    when given, as an adapter with timestamps on sends a received frame."""
    letter = ("R" if frame.extended else "r") if frame.remote else "T" if frame.extended else "t"
    ident = f"{frame.arbitration_id:08X}" if frame.extended else f"{frame.arbitration_id:03X}"
    text = f"{letter}{ident}{frame.length:d}{frame.data.hex().upper()}"
    if timestamp_ms is not None:
        text += f"{timestamp_ms % TIMESTAMP_WRAP_MS:04X}"
    return text.encode("ascii") + CR


def decode_frame(line: bytes | str) -> tuple[Frame, int | None]:
    """A frame line (with or without its CR) -> ``(frame, timestamp_ms or None)``."""
    text = line.decode("ascii", "replace") if isinstance(line, bytes) else line
    text = text.removesuffix("\r")
    if not text or text[0] not in "tTrR":
        raise LawicelError(f"not a frame: {text[:MAX_LINE]!r}")
    extended = text[0] in "TR"
    remote = text[0] in "rR"
    n_id = 8 if extended else 3
    head = text[1 : 2 + n_id]
    if len(head) != n_id + 1 or not set(head) <= _HEX or not head[-1].isdigit():
        raise LawicelError(f"bad id or length in {text[:MAX_LINE]!r}")
    ident = int(head[:-1], 16)
    length = int(head[-1])
    rest = text[2 + n_id :]
    n_data = 0 if remote else 2 * length
    if len(rest) not in (n_data, n_data + 4) or not set(rest) <= _HEX:
        raise LawicelError(f"bad data or timestamp in {text[:MAX_LINE]!r}")
    data = bytes.fromhex(rest[:n_data])
    stamp = int(rest[n_data:], 16) if len(rest) == n_data + 4 else None
    if stamp is not None and stamp >= TIMESTAMP_WRAP_MS:
        raise LawicelError(f"timestamp {stamp} >= {TIMESTAMP_WRAP_MS}")
    frame = Frame(ident, data, extended=extended, remote=remote, length=length)
    return frame, stamp


class LineSplitter:
    """Bytes from the wire -> whole lines without their CR. LF is dropped (terminals
    send CR LF); a line longer than :data:`MAX_LINE` is kept as garbage up to its CR
    (it then fails to parse, as on an adapter whose buffer overran)."""

    def __init__(self) -> None:
        self._buf = bytearray()
        self._overran = False

    def feed(self, data: bytes) -> list[bytes]:
        lines: list[bytes] = []
        for b in data:
            if b == 0x0D:  # CR
                lines.append(b"\xff" if self._overran else bytes(self._buf))
                self._buf.clear()
                self._overran = False
            elif b == 0x0A:  # LF
                continue
            elif len(self._buf) < MAX_LINE:
                self._buf.append(b)
            else:
                self._overran = True
        return lines


@dataclass
class Adapter:
    """The adapter's side: ``answer, frames = adapter.handle(line)`` per host line.

    ``frames`` are what the host asked to transmit (at most one per line). The channel
    starts closed at 125 kbit/s, timestamps off, as a CANUSB from the factory.
    """

    hardware_version: str = "10"  # two digits each, as ``V`` prints them
    software_version: str = "13"
    serial: str = "SIM1"  # four characters
    is_open: bool = False
    listen_only: bool = False
    bitrate: int = BITRATES[4]  # bit/s of the last ``Sn``
    btr: str = ""  # BTR0 BTR1 in hex after ``sxxyy`` (then ``bitrate`` is not in force)
    timestamps: bool = False
    commands: int = 0
    errors: int = 0

    def handle(self, line: bytes) -> tuple[bytes, list[Frame]]:
        self.commands += 1
        try:
            answer, frames = self._handle(line.decode("ascii"))
        except (UnicodeDecodeError, LawicelError, ValueError):
            answer, frames = BEL, []
        if answer == BEL:
            self.errors += 1
        return answer, frames

    def receive(self, frame: Frame, now_ms: int) -> bytes | None:
        """The line for a frame from the bus (None while the channel is closed)."""
        if not self.is_open:
            return None
        return encode_frame(frame, now_ms if self.timestamps else None)

    def _handle(self, text: str) -> tuple[bytes, list[Frame]]:
        if not text:
            return BEL, []
        cmd, arg = text[0], text[1:]
        if cmd in "tTrR":
            if not self.is_open or self.listen_only:
                return BEL, []
            frame, stamp = decode_frame(text)
            if stamp is not None:
                raise LawicelError("a transmit command has no timestamp")
            return (b"Z" if frame.extended else b"z") + CR, [frame]
        if cmd == "S" and len(arg) == 1 and arg.isdigit() and int(arg) in BITRATES:
            if self.is_open:
                return BEL, []
            self.bitrate, self.btr = BITRATES[int(arg)], ""
            return CR, []
        if cmd == "s" and len(arg) == 4 and set(arg) <= _HEX:
            if self.is_open:
                return BEL, []
            self.btr = arg.upper()
            return CR, []
        if cmd in "OL" and not arg:
            if self.is_open:
                return BEL, []
            self.is_open, self.listen_only = True, cmd == "L"
            return CR, []
        if cmd == "C" and not arg:
            if not self.is_open:
                return BEL, []
            self.is_open = self.listen_only = False
            return CR, []
        if cmd == "V" and not arg:
            return f"V{self.hardware_version}{self.software_version}".encode("ascii") + CR, []
        if cmd == "N" and not arg:
            return f"N{self.serial}".encode("ascii") + CR, []
        if cmd == "F" and not arg:
            if not self.is_open:
                return BEL, []
            return b"F00" + CR, []  # no error flags: buffers never overrun here
        if cmd == "Z" and arg in ("0", "1"):
            if self.is_open:
                return BEL, []
            self.timestamps = arg == "1"
            return CR, []
        if cmd in "Mm" and len(arg) == 8 and set(arg) <= _HEX:
            return (BEL if self.is_open else CR), []
        return BEL, []
