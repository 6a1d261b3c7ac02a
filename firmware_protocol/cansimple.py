"""ODrive CANSimple frames (firmware 0.5.6 layout).

Every frame uses an 11-bit standard identifier ``node_id << 5 | cmd_id`` (node
0-63, command 0-31); payloads are little-endian, floats IEEE-754 single
precision. ``Get_*`` values are requested with a remote (RTR) frame of the same
identifier; 0.5.6 also answers a data frame of length 0. Cyclic traffic from
each axis: the heartbeat (``heartbeat_rate_ms``, 100 ms by default) and the
encoder estimates (``encoder_rate_ms``, 10 ms by default).

Firmware 0.6 keeps the identifier scheme and the motion commands (0x07, 0x09,
0x0B-0x0F, 0x11-0x14, 0x17, 0x1A, 0x1B) but reassigns 0x00, 0x03-0x06, 0x15,
0x19, 0x1C and 0x1D, drops 0x0A and 0x10, adds 0x1F, gives Reboot and
Clear_Errors a payload byte and changes heartbeat bytes 5-7; :class:`CmdId` and
the message classes say where. This module speaks 0.5.6 only, but for the one
frame that tells a 0.6 board apart (:func:`version_request`, :func:`decode_version`).

:func:`encode` turns a message into a :class:`CanFrame`, :func:`decode` turns a
frame back into ``(node_id, message)``; :func:`request` builds the RTR frame
that asks for a ``Get_*`` message. Malformed frames raise
:class:`CanSimpleError` (a :class:`~firmware_protocol.errors.ProtocolError`)
and nothing else.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass
from enum import IntEnum, IntFlag
from typing import ClassVar, Self, TypeAlias, TypeVar

from firmware_protocol.errors import ProtocolError

NODE_ID_BITS = 6
CMD_ID_BITS = 5
MAX_NODE_ID = (1 << NODE_ID_BITS) - 1  # 63
MAX_STANDARD_ID = 0x7FF
MAX_DATA_LENGTH = 8
ENCODER_CPR = 8192  # counts/rev of the leg encoders (CUI AMT102 default)


class CanSimpleError(ProtocolError):
    """A frame or field that is not valid CANSimple."""


class CmdId(IntEnum):
    """Command ids of firmware 0.5.6 (low 5 bits of the arbitration id)."""

    CANOPEN_NMT = 0x00  # reserved; ignored by 0.5.6. 0.6: Get_Version
    HEARTBEAT = 0x01
    ESTOP = 0x02
    GET_MOTOR_ERROR = 0x03  # 0.6: Get_Error (active_errors u32, disarm_reason u32)
    GET_ENCODER_ERROR = 0x04  # 0.6: RxSdo
    GET_SENSORLESS_ERROR = 0x05  # 0.6: TxSdo
    SET_AXIS_NODE_ID = 0x06  # 0.6: Address (node id u8, serial 6 bytes, connection id u8)
    SET_AXIS_STATE = 0x07
    SET_AXIS_STARTUP_CONFIG = 0x08  # reserved; not implemented by 0.5.6
    GET_ENCODER_ESTIMATES = 0x09
    GET_ENCODER_COUNT = 0x0A  # removed in 0.6
    SET_CONTROLLER_MODE = 0x0B
    SET_INPUT_POS = 0x0C
    SET_INPUT_VEL = 0x0D
    SET_INPUT_TORQUE = 0x0E
    SET_LIMITS = 0x0F
    START_ANTICOGGING = 0x10  # removed in 0.6
    SET_TRAJ_VEL_LIMIT = 0x11
    SET_TRAJ_ACCEL_LIMITS = 0x12
    SET_TRAJ_INERTIA = 0x13
    GET_IQ = 0x14
    GET_SENSORLESS_ESTIMATES = 0x15  # 0.6: Get_Temperature
    REBOOT = 0x16  # 0.6: one action byte (reboot, save configuration, erase)
    GET_BUS_VOLTAGE_CURRENT = 0x17
    CLEAR_ERRORS = 0x18  # 0.6: one "identify" byte
    SET_LINEAR_COUNT = 0x19  # 0.6: Set_Absolute_Position (pos f32, rev)
    SET_POS_GAIN = 0x1A
    SET_VEL_GAINS = 0x1B
    GET_ADC_VOLTAGE = 0x1C  # 0.6: Get_Torques
    GET_CONTROLLER_ERROR = 0x1D  # 0.6: Get_Powers


class AxisState(IntEnum):
    UNDEFINED = 0
    IDLE = 1
    STARTUP_SEQUENCE = 2
    FULL_CALIBRATION_SEQUENCE = 3
    MOTOR_CALIBRATION = 4
    ENCODER_INDEX_SEARCH = 6
    ENCODER_OFFSET_CALIBRATION = 7
    CLOSED_LOOP_CONTROL = 8
    LOCKIN_SPIN = 9
    ENCODER_DIR_FIND = 10
    HOMING = 11
    ENCODER_HALL_POLARITY_CALIBRATION = 12
    ENCODER_HALL_PHASE_CALIBRATION = 13


class AxisError(IntFlag):
    """``axis.error`` of 0.5.6 (0.6 reports ``ODriveError`` bits in the heartbeat instead)."""

    NONE = 0
    INVALID_STATE = 0x1
    MOTOR_FAILED = 0x40
    SENSORLESS_ESTIMATOR_FAILED = 0x80
    ENCODER_FAILED = 0x100
    CONTROLLER_FAILED = 0x200
    WATCHDOG_TIMER_EXPIRED = 0x800
    MIN_ENDSTOP_PRESSED = 0x1000
    MAX_ENDSTOP_PRESSED = 0x2000
    ESTOP_REQUESTED = 0x4000
    HOMING_WITHOUT_ENDSTOP = 0x20000
    OVER_TEMP = 0x40000
    UNKNOWN_POSITION = 0x80000


class MotorError(IntFlag):
    NONE = 0
    PHASE_RESISTANCE_OUT_OF_RANGE = 1 << 0
    PHASE_INDUCTANCE_OUT_OF_RANGE = 1 << 1
    DRV_FAULT = 1 << 3
    CONTROL_DEADLINE_MISSED = 1 << 4
    MODULATION_MAGNITUDE = 1 << 7
    CURRENT_SENSE_SATURATION = 1 << 10
    CURRENT_LIMIT_VIOLATION = 1 << 12
    MODULATION_IS_NAN = 1 << 16
    MOTOR_THERMISTOR_OVER_TEMP = 1 << 17
    FET_THERMISTOR_OVER_TEMP = 1 << 18
    TIMER_UPDATE_MISSED = 1 << 19
    CURRENT_MEASUREMENT_UNAVAILABLE = 1 << 20
    CONTROLLER_FAILED = 1 << 21
    I_BUS_OUT_OF_RANGE = 1 << 22
    BRAKE_RESISTOR_DISARMED = 1 << 23
    SYSTEM_LEVEL = 1 << 24
    BAD_TIMING = 1 << 25
    UNKNOWN_PHASE_ESTIMATE = 1 << 26
    UNKNOWN_PHASE_VEL = 1 << 27
    UNKNOWN_TORQUE = 1 << 28
    UNKNOWN_CURRENT_COMMAND = 1 << 29
    UNKNOWN_CURRENT_MEASUREMENT = 1 << 30
    UNKNOWN_VBUS_VOLTAGE = 1 << 31
    UNKNOWN_VOLTAGE_COMMAND = 1 << 32
    UNKNOWN_GAINS = 1 << 33
    CONTROLLER_INITIALIZING = 1 << 34
    UNBALANCED_PHASES = 1 << 35


class EncoderError(IntFlag):
    NONE = 0
    UNSTABLE_GAIN = 0x1
    CPR_POLEPAIRS_MISMATCH = 0x2
    NO_RESPONSE = 0x4
    UNSUPPORTED_ENCODER_MODE = 0x8
    ILLEGAL_HALL_STATE = 0x10
    INDEX_NOT_FOUND_YET = 0x20
    ABS_SPI_TIMEOUT = 0x40
    ABS_SPI_COM_FAIL = 0x80
    ABS_SPI_NOT_READY = 0x100
    HALL_NOT_CALIBRATED_YET = 0x200


class SensorlessError(IntFlag):
    NONE = 0
    UNSTABLE_GAIN = 0x1
    UNKNOWN_CURRENT_MEASUREMENT = 0x2


class ControllerError(IntFlag):
    NONE = 0
    OVERSPEED = 0x1
    INVALID_INPUT_MODE = 0x2
    UNSTABLE_GAIN = 0x4
    INVALID_MIRROR_AXIS = 0x8
    INVALID_LOAD_ENCODER = 0x10
    INVALID_ESTIMATE = 0x20
    INVALID_CIRCULAR_RANGE = 0x40
    SPINOUT_DETECTED = 0x80


class ControlMode(IntEnum):
    VOLTAGE_CONTROL = 0
    TORQUE_CONTROL = 1
    VELOCITY_CONTROL = 2
    POSITION_CONTROL = 3


class InputMode(IntEnum):
    INACTIVE = 0
    PASSTHROUGH = 1
    VEL_RAMP = 2
    POS_FILTER = 3
    MIX_CHANNELS = 4
    TRAP_TRAJ = 5
    TORQUE_RAMP = 6
    MIRROR = 7
    TUNING = 8


@dataclass(frozen=True)
class CanFrame:
    """One classic CAN frame with a standard (11-bit) identifier.

    Remote frames carry no data; :attr:`dlc` is then the length of the reply
    they ask for (8 for every ``Get_*`` message).
    """

    arbitration_id: int
    data: bytes = b""
    is_remote: bool = False

    def __post_init__(self) -> None:
        if not isinstance(self.arbitration_id, int) or not (
            0 <= self.arbitration_id <= MAX_STANDARD_ID
        ):
            raise CanSimpleError(f"arbitration id {self.arbitration_id!r} is not an 11-bit id")
        data = self.data
        if not isinstance(data, bytes):
            try:
                data = bytes(data)
            except (TypeError, ValueError) as exc:
                raise CanSimpleError(f"frame data {self.data!r} is not bytes") from exc
            object.__setattr__(self, "data", data)
        if len(data) > MAX_DATA_LENGTH:
            raise CanSimpleError(f"{len(data)} data bytes exceed the CAN limit of 8")
        if self.is_remote and data:
            raise CanSimpleError("a remote frame carries no data")

    @property
    def node_id(self) -> int:
        return self.arbitration_id >> CMD_ID_BITS

    @property
    def cmd_id(self) -> int:
        return self.arbitration_id & ((1 << CMD_ID_BITS) - 1)

    @property
    def dlc(self) -> int:
        return MAX_DATA_LENGTH if self.is_remote else len(self.data)


def arbitration_id(node_id: int, cmd: CmdId | int) -> int:
    """``node_id << 5 | cmd``; raises :class:`CanSimpleError` for a bad node or command."""
    if not isinstance(node_id, int) or not (0 <= node_id <= MAX_NODE_ID):
        raise CanSimpleError(f"node id {node_id!r} is outside 0..{MAX_NODE_ID}")
    if not isinstance(cmd, int) or not (0 <= cmd < (1 << CMD_ID_BITS)):
        raise CanSimpleError(f"command id {cmd!r} is outside 0..31")
    return (node_id << CMD_ID_BITS) | int(cmd)


def split_id(arb_id: int) -> tuple[int, CmdId]:
    """``(node_id, cmd)`` of an arbitration id; unknown commands raise :class:`CanSimpleError`."""
    if not isinstance(arb_id, int) or not (0 <= arb_id <= MAX_STANDARD_ID):
        raise CanSimpleError(f"arbitration id {arb_id!r} is not an 11-bit id")
    raw = arb_id & ((1 << CMD_ID_BITS) - 1)
    try:
        cmd = CmdId(raw)
    except ValueError:
        raise CanSimpleError(f"unknown command id 0x{raw:02X}") from None
    return arb_id >> CMD_ID_BITS, cmd


# --- field helpers ------------------------------------------------------------------

_F32 = struct.Struct("<f")
_F32X2 = struct.Struct("<ff")
_U32 = struct.Struct("<I")
_I32 = struct.Struct("<i")
_I32X2 = struct.Struct("<ii")
_U64 = struct.Struct("<Q")
_HEARTBEAT = struct.Struct("<IBBBB")
_INPUT_POS = struct.Struct("<fhh")
_U32_PAD = struct.Struct("<I4x")
_I32_PAD = struct.Struct("<i4x")
_F32_PAD = struct.Struct("<f4x")

_E = TypeVar("_E", bound=IntEnum)

_I16_SCALE = 0.001  # Set_Input_Pos vel_ff (rev/s) and torque_ff (Nm) per count
_I16_MAX = 32767


def _finite(name: str, value: float) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError) as exc:
        raise CanSimpleError(f"{name} {value!r} is not a number") from exc
    if not math.isfinite(v):
        raise CanSimpleError(f"{name} {value!r} is not finite")
    if abs(v) > 3.4028234663852886e38:
        raise CanSimpleError(f"{name} {value!r} does not fit a float32")
    return v


def _uint(name: str, value: int, bits: int) -> int:
    if not isinstance(value, int) or not (0 <= int(value) < (1 << bits)):
        raise CanSimpleError(f"{name} {value!r} does not fit u{bits}")
    return int(value)


def _int(name: str, value: int, bits: int) -> int:
    lim = 1 << (bits - 1)
    if not isinstance(value, int) or not (-lim <= int(value) < lim):
        raise CanSimpleError(f"{name} {value!r} does not fit i{bits}")
    return int(value)


def _scaled_i16(name: str, value: float) -> int:
    counts = round(_finite(name, value) / _I16_SCALE)
    if not (-_I16_MAX - 1 <= counts <= _I16_MAX):
        raise CanSimpleError(f"{name} {value!r} is outside ±32.767 (int16 × 0.001)")
    return counts


def _enum(kind: type[_E], name: str, raw: int) -> _E:
    try:
        return kind(raw)
    except ValueError:
        raise CanSimpleError(f"{name} {raw} is not a {kind.__name__}") from None


def _as_enum(kind: type[_E], name: str, value: int) -> _E:
    if isinstance(value, kind):
        return value
    if not isinstance(value, int):
        raise CanSimpleError(f"{name} {value!r} is not a {kind.__name__}")
    return _enum(kind, name, value)


# --- messages -----------------------------------------------------------------------


class _Message:
    """Base of every CANSimple payload; ``CMD`` is its command id, ``LENGTH`` its DLC."""

    CMD: ClassVar[CmdId]
    LENGTH: ClassVar[int] = 8

    def pack(self) -> bytes:
        raise NotImplementedError

    @classmethod
    def unpack(cls, data: bytes) -> Self:
        raise NotImplementedError


class _Empty(_Message):
    LENGTH: ClassVar[int] = 0

    def pack(self) -> bytes:
        return b""

    @classmethod
    def unpack(cls, data: bytes) -> Self:
        return cls()


@dataclass(frozen=True)
class Heartbeat(_Message):
    """ODrive -> host, cyclic.

    0.5.6: bytes 0-3 axis error, 4 state, bit 0 of bytes 5/6/7 the motor/encoder/
    controller error flags, bit 7 of byte 7 trajectory done. 0.6: byte 5 is
    ``procedure_result``, byte 6 ``trajectory_done``, byte 7 reserved.
    """

    CMD: ClassVar[CmdId] = CmdId.HEARTBEAT
    axis_error: AxisError = AxisError.NONE
    axis_state: AxisState = AxisState.IDLE
    motor_error_flag: bool = False
    encoder_error_flag: bool = False
    controller_error_flag: bool = False
    trajectory_done: bool = False

    def pack(self) -> bytes:
        state = _as_enum(AxisState, "axis_state", self.axis_state)
        flags7 = (int(bool(self.controller_error_flag))) | (int(bool(self.trajectory_done)) << 7)
        return _HEARTBEAT.pack(
            _uint("axis_error", self.axis_error, 32),
            int(state),
            int(bool(self.motor_error_flag)),
            int(bool(self.encoder_error_flag)),
            flags7,
        )

    @classmethod
    def unpack(cls, data: bytes) -> Self:
        err, state, motor, encoder, flags7 = _HEARTBEAT.unpack(data)
        return cls(
            AxisError(err),
            _enum(AxisState, "axis_state", state),
            bool(motor & 1),
            bool(encoder & 1),
            bool(flags7 & 1),
            bool(flags7 & 0x80),
        )


@dataclass(frozen=True)
class Estop(_Empty):
    """Host -> ODrive: sets ``ESTOP_REQUESTED``, the axis disarms (absent from the DBC)."""

    CMD: ClassVar[CmdId] = CmdId.ESTOP


@dataclass(frozen=True)
class GetMotorError(_Message):
    """Reply: 0.5.6 sends the whole u64 ``motor.error``; the DBC declares only the low 32 bits."""

    CMD: ClassVar[CmdId] = CmdId.GET_MOTOR_ERROR
    motor_error: MotorError = MotorError.NONE

    def pack(self) -> bytes:
        return _U64.pack(_uint("motor_error", self.motor_error, 64))

    @classmethod
    def unpack(cls, data: bytes) -> Self:
        return cls(MotorError(_U64.unpack(data)[0]))


@dataclass(frozen=True)
class GetEncoderError(_Message):
    CMD: ClassVar[CmdId] = CmdId.GET_ENCODER_ERROR
    encoder_error: EncoderError = EncoderError.NONE

    def pack(self) -> bytes:
        return _U32_PAD.pack(_uint("encoder_error", self.encoder_error, 32))

    @classmethod
    def unpack(cls, data: bytes) -> Self:
        return cls(EncoderError(_U32_PAD.unpack(data)[0]))


@dataclass(frozen=True)
class GetSensorlessError(_Message):
    CMD: ClassVar[CmdId] = CmdId.GET_SENSORLESS_ERROR
    sensorless_error: SensorlessError = SensorlessError.NONE

    def pack(self) -> bytes:
        return _U32_PAD.pack(_uint("sensorless_error", self.sensorless_error, 32))

    @classmethod
    def unpack(cls, data: bytes) -> Self:
        return cls(SensorlessError(_U32_PAD.unpack(data)[0]))


@dataclass(frozen=True)
class SetAxisNodeId(_Message):
    """Takes effect at once in 0.5.6 (not saved until ``save_configuration``)."""

    CMD: ClassVar[CmdId] = CmdId.SET_AXIS_NODE_ID
    node_id: int = 0

    def pack(self) -> bytes:
        if not isinstance(self.node_id, int) or not (0 <= self.node_id <= MAX_NODE_ID):
            raise CanSimpleError(f"node_id {self.node_id!r} is outside 0..{MAX_NODE_ID}")
        return _U32_PAD.pack(self.node_id)

    @classmethod
    def unpack(cls, data: bytes) -> Self:
        node = _U32_PAD.unpack(data)[0]
        if node > MAX_NODE_ID:
            raise CanSimpleError(f"node_id {node} is outside 0..{MAX_NODE_ID}")
        return cls(node)


@dataclass(frozen=True)
class SetAxisState(_Message):
    CMD: ClassVar[CmdId] = CmdId.SET_AXIS_STATE
    requested_state: AxisState = AxisState.IDLE

    def pack(self) -> bytes:
        return _U32_PAD.pack(int(_as_enum(AxisState, "requested_state", self.requested_state)))

    @classmethod
    def unpack(cls, data: bytes) -> Self:
        return cls(_enum(AxisState, "requested_state", _U32_PAD.unpack(data)[0]))


@dataclass(frozen=True)
class GetEncoderEstimates(_Message):
    """ODrive -> host, cyclic: position (rev) and velocity (rev/s) estimates."""

    CMD: ClassVar[CmdId] = CmdId.GET_ENCODER_ESTIMATES
    pos_rev: float = 0.0
    vel_rev_s: float = 0.0

    def pack(self) -> bytes:
        return _F32X2.pack(_finite("pos_rev", self.pos_rev), _finite("vel_rev_s", self.vel_rev_s))

    @classmethod
    def unpack(cls, data: bytes) -> Self:
        return cls(*_F32X2.unpack(data))


@dataclass(frozen=True)
class GetEncoderCount(_Message):
    """Both counts are int32 in the firmware; the DBC declares them unsigned (same bits)."""

    CMD: ClassVar[CmdId] = CmdId.GET_ENCODER_COUNT
    shadow_count: int = 0
    count_in_cpr: int = 0

    def pack(self) -> bytes:
        return _I32X2.pack(
            _int("shadow_count", self.shadow_count, 32),
            _int("count_in_cpr", self.count_in_cpr, 32),
        )

    @classmethod
    def unpack(cls, data: bytes) -> Self:
        return cls(*_I32X2.unpack(data))


@dataclass(frozen=True)
class SetControllerMode(_Message):
    CMD: ClassVar[CmdId] = CmdId.SET_CONTROLLER_MODE
    control_mode: ControlMode = ControlMode.VELOCITY_CONTROL
    input_mode: InputMode = InputMode.VEL_RAMP

    def pack(self) -> bytes:
        return _I32X2.pack(
            int(_as_enum(ControlMode, "control_mode", self.control_mode)),
            int(_as_enum(InputMode, "input_mode", self.input_mode)),
        )

    @classmethod
    def unpack(cls, data: bytes) -> Self:
        control, inp = _I32X2.unpack(data)
        return cls(_enum(ControlMode, "control_mode", control), _enum(InputMode, "input_mode", inp))


@dataclass(frozen=True)
class SetInputPos(_Message):
    """Position (rev, f32) with feed-forwards as int16 × 0.001 (rev/s, Nm).

    Also sets ``input_vel`` and ``input_torque`` to the feed-forwards. 0.6 keeps
    the layout but makes the two scales configurable (default 0.001).
    """

    CMD: ClassVar[CmdId] = CmdId.SET_INPUT_POS
    input_pos_rev: float = 0.0
    vel_ff_rev_s: float = 0.0
    torque_ff_nm: float = 0.0

    def pack(self) -> bytes:
        return _INPUT_POS.pack(
            _finite("input_pos_rev", self.input_pos_rev),
            _scaled_i16("vel_ff_rev_s", self.vel_ff_rev_s),
            _scaled_i16("torque_ff_nm", self.torque_ff_nm),
        )

    @classmethod
    def unpack(cls, data: bytes) -> Self:
        pos, vel, torque = _INPUT_POS.unpack(data)
        return cls(pos, vel * _I16_SCALE, torque * _I16_SCALE)


@dataclass(frozen=True)
class SetInputVel(_Message):
    """Velocity (rev/s, f32) and torque feed-forward (Nm, f32)."""

    CMD: ClassVar[CmdId] = CmdId.SET_INPUT_VEL
    input_vel_rev_s: float = 0.0
    torque_ff_nm: float = 0.0

    def pack(self) -> bytes:
        return _F32X2.pack(
            _finite("input_vel_rev_s", self.input_vel_rev_s),
            _finite("torque_ff_nm", self.torque_ff_nm),
        )

    @classmethod
    def unpack(cls, data: bytes) -> Self:
        return cls(*_F32X2.unpack(data))


@dataclass(frozen=True)
class SetInputTorque(_Message):
    CMD: ClassVar[CmdId] = CmdId.SET_INPUT_TORQUE
    input_torque_nm: float = 0.0

    def pack(self) -> bytes:
        return _F32_PAD.pack(_finite("input_torque_nm", self.input_torque_nm))

    @classmethod
    def unpack(cls, data: bytes) -> Self:
        return cls(_F32_PAD.unpack(data)[0])


@dataclass(frozen=True)
class SetLimits(_Message):
    """``controller.config.vel_limit`` (rev/s) and ``motor.config.current_lim`` (A)."""

    CMD: ClassVar[CmdId] = CmdId.SET_LIMITS
    vel_limit_rev_s: float = 2.0
    current_limit_a: float = 10.0

    def pack(self) -> bytes:
        return _F32X2.pack(
            _finite("vel_limit_rev_s", self.vel_limit_rev_s),
            _finite("current_limit_a", self.current_limit_a),
        )

    @classmethod
    def unpack(cls, data: bytes) -> Self:
        return cls(*_F32X2.unpack(data))


@dataclass(frozen=True)
class StartAnticogging(_Empty):
    CMD: ClassVar[CmdId] = CmdId.START_ANTICOGGING


@dataclass(frozen=True)
class SetTrajVelLimit(_Message):
    CMD: ClassVar[CmdId] = CmdId.SET_TRAJ_VEL_LIMIT
    traj_vel_limit_rev_s: float = 2.0

    def pack(self) -> bytes:
        return _F32_PAD.pack(_finite("traj_vel_limit_rev_s", self.traj_vel_limit_rev_s))

    @classmethod
    def unpack(cls, data: bytes) -> Self:
        return cls(_F32_PAD.unpack(data)[0])


@dataclass(frozen=True)
class SetTrajAccelLimits(_Message):
    """Accel then decel limit (rev/s^2) of the trapezoidal planner."""

    CMD: ClassVar[CmdId] = CmdId.SET_TRAJ_ACCEL_LIMITS
    accel_limit_rev_s2: float = 0.5
    decel_limit_rev_s2: float = 0.5

    def pack(self) -> bytes:
        return _F32X2.pack(
            _finite("accel_limit_rev_s2", self.accel_limit_rev_s2),
            _finite("decel_limit_rev_s2", self.decel_limit_rev_s2),
        )

    @classmethod
    def unpack(cls, data: bytes) -> Self:
        return cls(*_F32X2.unpack(data))


@dataclass(frozen=True)
class SetTrajInertia(_Message):
    CMD: ClassVar[CmdId] = CmdId.SET_TRAJ_INERTIA
    inertia_nm_s2_per_rev: float = 0.0

    def pack(self) -> bytes:
        return _F32_PAD.pack(_finite("inertia_nm_s2_per_rev", self.inertia_nm_s2_per_rev))

    @classmethod
    def unpack(cls, data: bytes) -> Self:
        return cls(_F32_PAD.unpack(data)[0])


@dataclass(frozen=True)
class GetIq(_Message):
    """Reply: Iq setpoint then Iq measured (A)."""

    CMD: ClassVar[CmdId] = CmdId.GET_IQ
    iq_setpoint_a: float = 0.0
    iq_measured_a: float = 0.0

    def pack(self) -> bytes:
        return _F32X2.pack(
            _finite("iq_setpoint_a", self.iq_setpoint_a),
            _finite("iq_measured_a", self.iq_measured_a),
        )

    @classmethod
    def unpack(cls, data: bytes) -> Self:
        return cls(*_F32X2.unpack(data))


@dataclass(frozen=True)
class GetSensorlessEstimates(_Message):
    CMD: ClassVar[CmdId] = CmdId.GET_SENSORLESS_ESTIMATES
    pos_rev: float = 0.0
    vel_rev_s: float = 0.0

    def pack(self) -> bytes:
        return _F32X2.pack(_finite("pos_rev", self.pos_rev), _finite("vel_rev_s", self.vel_rev_s))

    @classmethod
    def unpack(cls, data: bytes) -> Self:
        return cls(*_F32X2.unpack(data))


@dataclass(frozen=True)
class Reboot(_Empty):
    CMD: ClassVar[CmdId] = CmdId.REBOOT


@dataclass(frozen=True)
class GetBusVoltageCurrent(_Message):
    """Reply: DC bus voltage (V) then current (A)."""

    CMD: ClassVar[CmdId] = CmdId.GET_BUS_VOLTAGE_CURRENT
    bus_voltage_v: float = 0.0
    bus_current_a: float = 0.0

    def pack(self) -> bytes:
        return _F32X2.pack(
            _finite("bus_voltage_v", self.bus_voltage_v),
            _finite("bus_current_a", self.bus_current_a),
        )

    @classmethod
    def unpack(cls, data: bytes) -> Self:
        return cls(*_F32X2.unpack(data))


@dataclass(frozen=True)
class ClearErrors(_Empty):
    """Clears every error of the board (all its axes) in 0.5.6; the state is unchanged."""

    CMD: ClassVar[CmdId] = CmdId.CLEAR_ERRORS


@dataclass(frozen=True)
class SetLinearCount(_Message):
    """Sets the encoder's linear count (counts, int32)."""

    CMD: ClassVar[CmdId] = CmdId.SET_LINEAR_COUNT
    count: int = 0

    def pack(self) -> bytes:
        return _I32_PAD.pack(_int("count", self.count, 32))

    @classmethod
    def unpack(cls, data: bytes) -> Self:
        return cls(_I32_PAD.unpack(data)[0])


@dataclass(frozen=True)
class SetPosGain(_Message):
    """Position loop gain ((rev/s)/rev)."""

    CMD: ClassVar[CmdId] = CmdId.SET_POS_GAIN
    pos_gain: float = 20.0

    def pack(self) -> bytes:
        return _F32_PAD.pack(_finite("pos_gain", self.pos_gain))

    @classmethod
    def unpack(cls, data: bytes) -> Self:
        return cls(_F32_PAD.unpack(data)[0])


@dataclass(frozen=True)
class SetVelGains(_Message):
    """Velocity gain (Nm/(rev/s)) then integrator gain ((Nm/(rev/s))/s)."""

    CMD: ClassVar[CmdId] = CmdId.SET_VEL_GAINS
    vel_gain: float = 0.16
    vel_integrator_gain: float = 0.32

    def pack(self) -> bytes:
        return _F32X2.pack(
            _finite("vel_gain", self.vel_gain),
            _finite("vel_integrator_gain", self.vel_integrator_gain),
        )

    @classmethod
    def unpack(cls, data: bytes) -> Self:
        return cls(*_F32X2.unpack(data))


@dataclass(frozen=True)
class GetAdcVoltageRequest(_Message):
    """Host -> ODrive: a data frame (not RTR) naming the GPIO to sample."""

    CMD: ClassVar[CmdId] = CmdId.GET_ADC_VOLTAGE
    LENGTH: ClassVar[int] = 1
    gpio: int = 0

    def pack(self) -> bytes:
        return bytes([_uint("gpio", self.gpio, 8)])

    @classmethod
    def unpack(cls, data: bytes) -> Self:
        return cls(data[0])


@dataclass(frozen=True)
class GetAdcVoltage(_Message):
    """Reply: the sampled voltage (V)."""

    CMD: ClassVar[CmdId] = CmdId.GET_ADC_VOLTAGE
    voltage_v: float = 0.0

    def pack(self) -> bytes:
        return _F32_PAD.pack(_finite("voltage_v", self.voltage_v))

    @classmethod
    def unpack(cls, data: bytes) -> Self:
        return cls(_F32_PAD.unpack(data)[0])


@dataclass(frozen=True)
class GetControllerError(_Message):
    CMD: ClassVar[CmdId] = CmdId.GET_CONTROLLER_ERROR
    controller_error: ControllerError = ControllerError.NONE

    def pack(self) -> bytes:
        return _U32_PAD.pack(_uint("controller_error", self.controller_error, 32))

    @classmethod
    def unpack(cls, data: bytes) -> Self:
        return cls(ControllerError(_U32_PAD.unpack(data)[0]))


@dataclass(frozen=True)
class Request(_Message):
    """A remote frame asking the axis for the ``Get_*`` message ``cmd``."""

    cmd: CmdId = CmdId.GET_ENCODER_ESTIMATES
    LENGTH: ClassVar[int] = 0


Message: TypeAlias = (
    Heartbeat
    | Estop
    | GetMotorError
    | GetEncoderError
    | GetSensorlessError
    | SetAxisNodeId
    | SetAxisState
    | GetEncoderEstimates
    | GetEncoderCount
    | SetControllerMode
    | SetInputPos
    | SetInputVel
    | SetInputTorque
    | SetLimits
    | StartAnticogging
    | SetTrajVelLimit
    | SetTrajAccelLimits
    | SetTrajInertia
    | GetIq
    | GetSensorlessEstimates
    | Reboot
    | GetBusVoltageCurrent
    | ClearErrors
    | SetLinearCount
    | SetPosGain
    | SetVelGains
    | GetAdcVoltageRequest
    | GetAdcVoltage
    | GetControllerError
    | Request
)

# Data-frame payload of each command as seen on the bus (replies for Get_*).
MESSAGE_TYPES: dict[CmdId, type[_Message]] = {
    cls.CMD: cls
    for cls in (
        Heartbeat,
        Estop,
        GetMotorError,
        GetEncoderError,
        GetSensorlessError,
        SetAxisNodeId,
        SetAxisState,
        GetEncoderEstimates,
        GetEncoderCount,
        SetControllerMode,
        SetInputPos,
        SetInputVel,
        SetInputTorque,
        SetLimits,
        StartAnticogging,
        SetTrajVelLimit,
        SetTrajAccelLimits,
        SetTrajInertia,
        GetIq,
        GetSensorlessEstimates,
        Reboot,
        GetBusVoltageCurrent,
        ClearErrors,
        SetLinearCount,
        SetPosGain,
        SetVelGains,
        GetAdcVoltage,
        GetControllerError,
    )
}

# Answered when asked with an RTR frame (or, in 0.5.6, a data frame of length 0).
# The heartbeat is not: 0.5.6 ignores heartbeat requests.
REQUESTABLE: frozenset[CmdId] = frozenset(
    {
        CmdId.GET_MOTOR_ERROR,
        CmdId.GET_ENCODER_ERROR,
        CmdId.GET_SENSORLESS_ERROR,
        CmdId.GET_ENCODER_ESTIMATES,
        CmdId.GET_ENCODER_COUNT,
        CmdId.GET_IQ,
        CmdId.GET_SENSORLESS_ESTIMATES,
        CmdId.GET_BUS_VOLTAGE_CURRENT,
        CmdId.GET_CONTROLLER_ERROR,
    }
)


# --- telling 0.6 from 0.5.6 -----------------------------------------------------------
# 0.6 answers an RTR on command 0x00 with Get_Version; 0.5.6 reserves 0x00 (CANopen NMT)
# and ignores it (the frame still feeds the node's watchdog). These stay outside the
# 0.5.6 tables above: nothing else of 0.6 is spoken here.

GET_VERSION_06 = 0x00


class OdriveError06(IntFlag):
    """``ODriveError`` of firmware 0.6 (its heartbeat's error word), the bits that
    collide with 0.5.6's :class:`AxisError` or that an operator will see first."""

    NONE = 0
    INITIALIZING = 0x1
    SYSTEM_LEVEL = 0x2
    TIMING_ERROR = 0x4
    MISSING_ESTIMATE = 0x8
    BAD_CONFIG = 0x10
    DRV_FAULT = 0x20
    MISSING_INPUT = 0x40
    DC_BUS_OVER_VOLTAGE = 0x100
    DC_BUS_UNDER_VOLTAGE = 0x200
    DC_BUS_OVER_CURRENT = 0x400
    DC_BUS_OVER_REGEN_CURRENT = 0x800  # 0.5.6: WATCHDOG_TIMER_EXPIRED
    CURRENT_LIMIT_VIOLATION = 0x1000
    MOTOR_OVER_TEMP = 0x2000
    INVERTER_OVER_TEMP = 0x4000  # 0.5.6: ESTOP_REQUESTED
    VELOCITY_LIMIT_VIOLATION = 0x8000
    POSITION_LIMIT_VIOLATION = 0x10000
    WATCHDOG_TIMER_EXPIRED = 0x1000000
    ESTOP_REQUESTED = 0x2000000
    SPINOUT_DETECTED = 0x4000000
    BRAKE_RESISTOR_DISARMED = 0x8000000
    THERMISTOR_DISCONNECTED = 0x10000000
    CALIBRATION_ERROR = 0x40000000


@dataclass(frozen=True)
class Version06:
    """0.6's Get_Version reply (8 bytes, one u8 each)."""

    protocol_version: int
    hw_major: int
    hw_minor: int
    hw_variant: int
    fw_major: int
    fw_minor: int
    fw_revision: int
    fw_unreleased: int

    LENGTH: ClassVar[int] = 8

    @property
    def firmware(self) -> str:
        dev = "-dev" if self.fw_unreleased else ""
        return f"{self.fw_major}.{self.fw_minor}.{self.fw_revision}{dev}"

    @property
    def hardware(self) -> str:
        return f"{self.hw_major}.{self.hw_minor}-{self.hw_variant}"

    def pack(self) -> bytes:
        return bytes(
            (
                self.protocol_version,
                self.hw_major,
                self.hw_minor,
                self.hw_variant,
                self.fw_major,
                self.fw_minor,
                self.fw_revision,
                self.fw_unreleased,
            )
        )


def version_request(node_id: int) -> CanFrame:
    """The RTR frame on command 0x00 that a 0.6 board answers with :class:`Version06`."""
    return CanFrame(arbitration_id(node_id, GET_VERSION_06), b"", is_remote=True)


def decode_version(frame: CanFrame) -> Version06 | None:
    """The 0.6 Get_Version reply ``frame`` carries, or None when it is not one (an RTR,
    another command, another length)."""
    if not isinstance(frame, CanFrame) or frame.is_remote or frame.cmd_id != GET_VERSION_06:
        return None
    if len(frame.data) != Version06.LENGTH:
        return None
    return Version06(*frame.data)


@dataclass(frozen=True)
class Decoded:
    node_id: int
    message: Message


def encode(node_id: int, message: Message) -> CanFrame:
    """The frame that carries ``message`` to or from axis ``node_id``."""
    if isinstance(message, Request):
        return request(node_id, message.cmd)
    if not isinstance(message, _Message):
        raise CanSimpleError(f"{message!r} is not a CANSimple message")
    data = message.pack()
    if len(data) != message.LENGTH:  # pragma: no cover - guards the tables above
        raise CanSimpleError(f"{type(message).__name__} packed to {len(data)} bytes")
    return CanFrame(arbitration_id(node_id, message.CMD), data)


def request(node_id: int, cmd: CmdId | int) -> CanFrame:
    """The RTR frame asking axis ``node_id`` for the ``Get_*`` message ``cmd``."""
    try:
        cmd = CmdId(cmd)
    except ValueError:
        raise CanSimpleError(f"unknown command id {cmd!r}") from None
    if cmd not in REQUESTABLE:
        raise CanSimpleError(f"{cmd.name} cannot be requested with an RTR frame")
    return CanFrame(arbitration_id(node_id, cmd), b"", is_remote=True)


def decode(frame: CanFrame) -> Decoded:
    """``(node_id, message)`` of a frame; anything malformed raises :class:`CanSimpleError`."""
    if not isinstance(frame, CanFrame):
        raise CanSimpleError(f"{frame!r} is not a CanFrame")
    node_id, cmd = split_id(frame.arbitration_id)
    if frame.is_remote or (not frame.data and cmd in REQUESTABLE):
        if cmd not in REQUESTABLE:
            raise CanSimpleError(f"{cmd.name} cannot be requested")
        return Decoded(node_id, Request(cmd))
    kind: type[_Message] | None
    if cmd is CmdId.GET_ADC_VOLTAGE and len(frame.data) == GetAdcVoltageRequest.LENGTH:
        kind = GetAdcVoltageRequest
    else:
        kind = MESSAGE_TYPES.get(cmd)
    if kind is None:
        raise CanSimpleError(f"{cmd.name} is not implemented by firmware 0.5.6")
    if len(frame.data) != kind.LENGTH:
        raise CanSimpleError(f"{cmd.name} needs {kind.LENGTH} data bytes, got {len(frame.data)}")
    try:
        message = kind.unpack(frame.data)
    except struct.error as exc:  # pragma: no cover - lengths are checked above
        raise CanSimpleError(f"{cmd.name}: {exc}") from exc
    return Decoded(node_id, message)  # type: ignore[arg-type]


__all__ = [
    "CMD_ID_BITS",
    "ENCODER_CPR",
    "GET_VERSION_06",
    "MAX_NODE_ID",
    "MESSAGE_TYPES",
    "NODE_ID_BITS",
    "REQUESTABLE",
    "AxisError",
    "AxisState",
    "CanFrame",
    "CanSimpleError",
    "ClearErrors",
    "CmdId",
    "ControlMode",
    "ControllerError",
    "Decoded",
    "EncoderError",
    "Estop",
    "GetAdcVoltage",
    "GetAdcVoltageRequest",
    "GetBusVoltageCurrent",
    "GetControllerError",
    "GetEncoderCount",
    "GetEncoderError",
    "GetEncoderEstimates",
    "GetIq",
    "GetMotorError",
    "GetSensorlessError",
    "GetSensorlessEstimates",
    "Heartbeat",
    "InputMode",
    "Message",
    "MotorError",
    "OdriveError06",
    "Reboot",
    "Request",
    "SensorlessError",
    "SetAxisNodeId",
    "SetAxisState",
    "SetControllerMode",
    "SetInputPos",
    "SetInputTorque",
    "SetInputVel",
    "SetLimits",
    "SetLinearCount",
    "SetPosGain",
    "SetTrajAccelLimits",
    "SetTrajInertia",
    "SetTrajVelLimit",
    "SetVelGains",
    "StartAnticogging",
    "Version06",
    "arbitration_id",
    "decode",
    "decode_version",
    "encode",
    "request",
    "split_id",
    "version_request",
]
