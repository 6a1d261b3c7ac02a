"""CANSimple codec: golden bytes, round trips, the official DBC, and garbage in."""

from __future__ import annotations

import ast
import contextlib
import dataclasses
import math
import struct
import sys
from pathlib import Path
from typing import Any

import pytest
from hypothesis import given
from hypothesis import strategies as st

from firmware_protocol import ProtocolError
from firmware_protocol import cansimple as cs

DBC = Path(__file__).resolve().parents[3] / "shared/reference/odrive-cansimple.dbc"


# --- ids ----------------------------------------------------------------------------


def test_arbitration_id_is_node_shifted_by_five_or_command() -> None:
    assert cs.arbitration_id(0, cs.CmdId.HEARTBEAT) == 0x001
    assert cs.arbitration_id(1, cs.CmdId.SET_INPUT_VEL) == 0x02D
    assert cs.arbitration_id(63, cs.CmdId.GET_CONTROLLER_ERROR) == 0x7FD
    assert cs.split_id(0x7FD) == (63, cs.CmdId.GET_CONTROLLER_ERROR)


@pytest.mark.parametrize("node", [-1, 64, 1000])
def test_node_outside_six_bits_is_rejected(node: int) -> None:
    with pytest.raises(cs.CanSimpleError):
        cs.arbitration_id(node, cs.CmdId.ESTOP)


@pytest.mark.parametrize("arb_id", [0x01E, 0x01F, 0x7FF])
def test_unknown_command_ids_are_protocol_errors(arb_id: int) -> None:
    with pytest.raises(cs.CanSimpleError, match="unknown command"):
        cs.split_id(arb_id)


def test_frames_outside_classic_can_are_rejected() -> None:
    with pytest.raises(cs.CanSimpleError):
        cs.CanFrame(0x800, b"")
    with pytest.raises(cs.CanSimpleError):
        cs.CanFrame(0x001, bytes(9))
    with pytest.raises(cs.CanSimpleError):
        cs.CanFrame(0x009, b"\x00", is_remote=True)


# --- golden vectors -----------------------------------------------------------------

GOLDEN: list[tuple[int, cs.Message, int, str]] = [
    (
        0,
        cs.Heartbeat(
            cs.AxisError.WATCHDOG_TIMER_EXPIRED,
            cs.AxisState.CLOSED_LOOP_CONTROL,
            motor_error_flag=True,
            controller_error_flag=True,
            trajectory_done=True,
        ),
        0x001,
        "0008000008010081",
    ),
    (0, cs.Heartbeat(cs.AxisError.NONE, cs.AxisState.IDLE), 0x001, "0000000001000000"),
    (3, cs.Estop(), 0x062, ""),
    (1, cs.SetAxisState(cs.AxisState.CLOSED_LOOP_CONTROL), 0x027, "0800000000000000"),
    (0, cs.SetAxisState(cs.AxisState.IDLE), 0x007, "0100000000000000"),
    (0, cs.GetEncoderEstimates(1.5, -0.25), 0x009, "0000c03f000080be"),
    (
        2,
        cs.SetControllerMode(cs.ControlMode.VELOCITY_CONTROL, cs.InputMode.VEL_RAMP),
        0x04B,
        "0200000002000000",
    ),
    (0, cs.SetInputPos(1.0, 0.33, -0.2), 0x00C, "0000803f4a0138ff"),
    (1, cs.SetInputVel(0.33, 0.0), 0x02D, "c3f5a83e00000000"),
    (0, cs.SetLimits(2.0, 10.0), 0x00F, "0000004000002041"),
    (0, cs.GetBusVoltageCurrent(24.0, 0.5), 0x017, "0000c0410000003f"),
    (5, cs.ClearErrors(), 0x0B8, ""),
    (0, cs.SetLinearCount(-1), 0x019, "ffffffff00000000"),
    (0, cs.GetMotorError(cs.MotorError.UNKNOWN_VOLTAGE_COMMAND), 0x003, "0000000001000000"),
    (0, cs.GetEncoderCount(-8192, 0), 0x00A, "00e0ffff00000000"),
    (0, cs.GetAdcVoltageRequest(5), 0x01C, "05"),
]


@pytest.mark.parametrize(("node", "message", "arb_id", "hexdata"), GOLDEN)
def test_golden_bytes(node: int, message: cs.Message, arb_id: int, hexdata: str) -> None:
    frame = cs.encode(node, message)
    assert frame.arbitration_id == arb_id
    assert frame.data.hex() == hexdata
    assert not frame.is_remote
    decoded = cs.decode(frame)
    assert decoded.node_id == node
    assert _close(decoded.message, message)


def test_rtr_request_frame() -> None:
    frame = cs.request(2, cs.CmdId.GET_BUS_VOLTAGE_CURRENT)
    assert frame == cs.CanFrame(0x057, b"", is_remote=True)
    assert frame.dlc == 8
    assert cs.decode(frame) == cs.Decoded(2, cs.Request(cs.CmdId.GET_BUS_VOLTAGE_CURRENT))
    assert cs.encode(2, cs.Request(cs.CmdId.GET_BUS_VOLTAGE_CURRENT)) == frame


def test_zero_length_data_frame_is_a_request_as_in_0_5_6() -> None:
    frame = cs.CanFrame(cs.arbitration_id(0, cs.CmdId.GET_ENCODER_ESTIMATES), b"")
    assert cs.decode(frame).message == cs.Request(cs.CmdId.GET_ENCODER_ESTIMATES)


@pytest.mark.parametrize(
    "cmd", [cs.CmdId.HEARTBEAT, cs.CmdId.SET_INPUT_VEL, cs.CmdId.ESTOP, cs.CmdId.GET_ADC_VOLTAGE]
)
def test_only_get_messages_can_be_requested(cmd: cs.CmdId) -> None:
    with pytest.raises(cs.CanSimpleError):
        cs.request(0, cmd)
    with pytest.raises(cs.CanSimpleError):
        cs.decode(cs.CanFrame(cs.arbitration_id(0, cmd), b"", is_remote=True))


@pytest.mark.parametrize(
    ("cmd", "data"),
    [
        (cs.CmdId.HEARTBEAT, bytes(7)),
        (cs.CmdId.HEARTBEAT, bytes(8)[:0]),
        (cs.CmdId.SET_INPUT_VEL, bytes(4)),
        (cs.CmdId.ESTOP, b"\x00"),
        (cs.CmdId.CLEAR_ERRORS, bytes(8)),
        (cs.CmdId.GET_ADC_VOLTAGE, bytes(4)),
    ],
)
def test_wrong_length_is_a_protocol_error(cmd: cs.CmdId, data: bytes) -> None:
    with pytest.raises(cs.CanSimpleError):
        cs.decode(cs.CanFrame(cs.arbitration_id(0, cmd), data))


def test_unimplemented_and_bad_enum_values_are_protocol_errors() -> None:
    with pytest.raises(cs.CanSimpleError, match="not implemented"):
        cs.decode(cs.CanFrame(cs.arbitration_id(0, cs.CmdId.SET_AXIS_STARTUP_CONFIG), bytes(8)))
    bad_state = struct.pack("<IBBBB", 0, 5, 0, 0, 0)  # state 5 does not exist in 0.5.6
    with pytest.raises(cs.CanSimpleError, match="AxisState"):
        cs.decode(cs.CanFrame(0x001, bad_state))
    with pytest.raises(cs.CanSimpleError, match="InputMode"):
        cs.decode(cs.CanFrame(0x00B, struct.pack("<ii", 2, 99)))


@pytest.mark.parametrize(
    "message",
    [
        cs.SetInputVel(math.nan),
        cs.SetInputPos(math.inf),
        cs.SetInputPos(0.0, vel_ff_rev_s=40.0),
        cs.SetInputVel(1e39),
        cs.SetLinearCount(2**31),
        cs.GetMotorError(cs.MotorError(2**64)),
        cs.SetAxisNodeId(64),
    ],
)
def test_unencodable_values_are_rejected_before_sending(message: cs.Message) -> None:
    with pytest.raises(cs.CanSimpleError):
        cs.encode(0, message)


# --- round trips ----------------------------------------------------------------------

finite32 = st.floats(width=32, allow_nan=False, allow_infinity=False)
i16_scaled = st.integers(-32768, 32767).map(lambda c: c * 0.001)
u32 = st.integers(0, 2**32 - 1)
i32 = st.integers(-(2**31), 2**31 - 1)

MESSAGES = st.one_of(
    st.builds(
        cs.Heartbeat,
        u32.map(cs.AxisError),
        st.sampled_from(cs.AxisState),
        st.booleans(),
        st.booleans(),
        st.booleans(),
        st.booleans(),
    ),
    st.just(cs.Estop()),
    st.builds(cs.GetMotorError, st.integers(0, 2**64 - 1).map(cs.MotorError)),
    st.builds(cs.GetEncoderError, u32.map(cs.EncoderError)),
    st.builds(cs.GetSensorlessError, u32.map(cs.SensorlessError)),
    st.builds(cs.SetAxisNodeId, st.integers(0, 63)),
    st.builds(cs.SetAxisState, st.sampled_from(cs.AxisState)),
    st.builds(cs.GetEncoderEstimates, finite32, finite32),
    st.builds(cs.GetEncoderCount, i32, i32),
    st.builds(cs.SetControllerMode, st.sampled_from(cs.ControlMode), st.sampled_from(cs.InputMode)),
    st.builds(cs.SetInputPos, finite32, i16_scaled, i16_scaled),
    st.builds(cs.SetInputVel, finite32, finite32),
    st.builds(cs.SetInputTorque, finite32),
    st.builds(cs.SetLimits, finite32, finite32),
    st.just(cs.StartAnticogging()),
    st.builds(cs.SetTrajVelLimit, finite32),
    st.builds(cs.SetTrajAccelLimits, finite32, finite32),
    st.builds(cs.SetTrajInertia, finite32),
    st.builds(cs.GetIq, finite32, finite32),
    st.builds(cs.GetSensorlessEstimates, finite32, finite32),
    st.just(cs.Reboot()),
    st.builds(cs.GetBusVoltageCurrent, finite32, finite32),
    st.just(cs.ClearErrors()),
    st.builds(cs.SetLinearCount, i32),
    st.builds(cs.SetPosGain, finite32),
    st.builds(cs.SetVelGains, finite32, finite32),
    st.builds(cs.GetAdcVoltageRequest, st.integers(0, 255)),
    st.builds(cs.GetAdcVoltage, finite32),
    st.builds(cs.GetControllerError, u32.map(cs.ControllerError)),
    st.builds(cs.Request, st.sampled_from(sorted(cs.REQUESTABLE))),
)


def _close(a: cs.Message, b: cs.Message) -> bool:
    if type(a) is not type(b):
        return False
    for f in dataclasses.fields(a):
        x, y = getattr(a, f.name), getattr(b, f.name)
        if isinstance(x, float):
            if not math.isclose(x, y, rel_tol=1e-6, abs_tol=6e-4):
                return False
        elif x != y:
            return False
    return True


@given(st.integers(0, 63), MESSAGES)
def test_round_trip(node: int, message: cs.Message) -> None:
    frame = cs.encode(node, message)
    decoded = cs.decode(frame)
    assert decoded.node_id == node
    assert decoded.message == message
    assert cs.encode(node, decoded.message) == frame


def test_every_command_has_a_payload_or_is_reserved() -> None:
    reserved = {cs.CmdId.CANOPEN_NMT, cs.CmdId.SET_AXIS_STARTUP_CONFIG}
    assert set(cs.MESSAGE_TYPES) == set(cs.CmdId) - reserved


# --- garbage in -------------------------------------------------------------------------


@given(
    st.integers(-10, 0x900),
    st.binary(max_size=10),
    st.booleans(),
)
def test_random_frames_raise_only_protocol_errors(arb_id: int, data: bytes, remote: bool) -> None:
    try:
        frame = cs.CanFrame(arb_id, b"" if remote else data, remote)
        decoded = cs.decode(frame)
    except ProtocolError:
        return
    assert 0 <= decoded.node_id <= cs.MAX_NODE_ID
    values = [getattr(decoded.message, f.name) for f in dataclasses.fields(decoded.message)]
    if all(math.isfinite(v) for v in values if isinstance(v, float)):
        # What decodes re-encodes to a frame with the same meaning (padding and unused
        # flag bits are not kept; non-finite floats are never sent).
        again = cs.encode(decoded.node_id, decoded.message)
        assert again.arbitration_id == frame.arbitration_id
        assert cs.decode(again) == decoded


@given(st.integers(0, 63), st.sampled_from(sorted(cs.MESSAGE_TYPES)), st.data())
def test_random_payloads_of_the_right_length(node: int, cmd: cs.CmdId, data: st.DataObject) -> None:
    length = cs.MESSAGE_TYPES[cmd].LENGTH
    payload = data.draw(st.binary(min_size=length, max_size=length))
    frame = cs.CanFrame(cs.arbitration_id(node, cmd), payload)
    try:
        decoded = cs.decode(frame)
    except cs.CanSimpleError:
        return  # e.g. an axis state the firmware does not have
    assert decoded.node_id == node
    values = [getattr(decoded.message, f.name) for f in dataclasses.fields(decoded.message)]
    if all(math.isfinite(v) for v in values if isinstance(v, float)):
        assert cs.decode(cs.encode(node, decoded.message)) == decoded


@given(st.integers(0, 0x7FF), st.binary(min_size=0, max_size=8))
def test_valid_ids_with_random_payloads_never_crash(arb_id: int, data: bytes) -> None:
    with contextlib.suppress(cs.CanSimpleError):
        cs.decode(cs.CanFrame(arb_id, data))


def test_decode_of_non_frames_is_a_protocol_error() -> None:
    with pytest.raises(ProtocolError):
        cs.decode(b"\x01\x02")  # type: ignore[arg-type]
    with pytest.raises(ProtocolError):
        cs.CanFrame(0x001, "text")  # type: ignore[arg-type]


# --- purity -----------------------------------------------------------------------------


def test_codec_imports_only_the_standard_library() -> None:
    source = Path(cs.__file__).read_text()
    for node in ast.walk(ast.parse(source)):
        names: list[str] = []
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names = [node.module]
        for name in names:
            top = name.split(".")[0]
            assert top in sys.stdlib_module_names or top == "firmware_protocol", name


# --- the official DBC -------------------------------------------------------------------


@pytest.fixture(scope="module")
def dbc() -> Any:
    if not DBC.is_file():
        pytest.skip(f"{DBC} is absent")
    cantools = pytest.importorskip("cantools")
    return cantools.database.load_file(str(DBC))


def _sample(cmd: cs.CmdId) -> cs.Message:
    samples: dict[cs.CmdId, cs.Message] = {
        cs.CmdId.HEARTBEAT: cs.Heartbeat(
            cs.AxisError.MOTOR_FAILED | cs.AxisError.WATCHDOG_TIMER_EXPIRED,
            cs.AxisState.CLOSED_LOOP_CONTROL,
            True,
            True,
            False,
            True,
        ),
        cs.CmdId.ESTOP: cs.Estop(),
        cs.CmdId.GET_MOTOR_ERROR: cs.GetMotorError(
            cs.MotorError.DRV_FAULT | cs.MotorError.UNKNOWN_VBUS_VOLTAGE
        ),
        cs.CmdId.GET_ENCODER_ERROR: cs.GetEncoderError(cs.EncoderError.NO_RESPONSE),
        cs.CmdId.GET_SENSORLESS_ERROR: cs.GetSensorlessError(cs.SensorlessError.UNSTABLE_GAIN),
        cs.CmdId.SET_AXIS_NODE_ID: cs.SetAxisNodeId(17),
        cs.CmdId.SET_AXIS_STATE: cs.SetAxisState(cs.AxisState.CLOSED_LOOP_CONTROL),
        cs.CmdId.GET_ENCODER_ESTIMATES: cs.GetEncoderEstimates(-12.375, 0.33),
        cs.CmdId.GET_ENCODER_COUNT: cs.GetEncoderCount(-20000, 4096),
        cs.CmdId.SET_CONTROLLER_MODE: cs.SetControllerMode(
            cs.ControlMode.POSITION_CONTROL, cs.InputMode.TRAP_TRAJ
        ),
        cs.CmdId.SET_INPUT_POS: cs.SetInputPos(3.25, -1.5, 0.75),
        cs.CmdId.SET_INPUT_VEL: cs.SetInputVel(-0.33, 0.125),
        cs.CmdId.SET_INPUT_TORQUE: cs.SetInputTorque(-0.5),
        cs.CmdId.SET_LIMITS: cs.SetLimits(2.5, 12.0),
        cs.CmdId.START_ANTICOGGING: cs.StartAnticogging(),
        cs.CmdId.SET_TRAJ_VEL_LIMIT: cs.SetTrajVelLimit(1.5),
        cs.CmdId.SET_TRAJ_ACCEL_LIMITS: cs.SetTrajAccelLimits(3.0, 4.0),
        cs.CmdId.SET_TRAJ_INERTIA: cs.SetTrajInertia(0.01),
        cs.CmdId.GET_IQ: cs.GetIq(1.25, 1.0),
        cs.CmdId.GET_SENSORLESS_ESTIMATES: cs.GetSensorlessEstimates(2.0, -3.0),
        cs.CmdId.REBOOT: cs.Reboot(),
        cs.CmdId.GET_BUS_VOLTAGE_CURRENT: cs.GetBusVoltageCurrent(24.25, 0.75),
        cs.CmdId.CLEAR_ERRORS: cs.ClearErrors(),
        cs.CmdId.SET_LINEAR_COUNT: cs.SetLinearCount(-123456),
        cs.CmdId.SET_POS_GAIN: cs.SetPosGain(20.0),
        cs.CmdId.SET_VEL_GAINS: cs.SetVelGains(0.16, 0.32),
        cs.CmdId.GET_ADC_VOLTAGE: cs.GetAdcVoltage(1.65),
        cs.CmdId.GET_CONTROLLER_ERROR: cs.GetControllerError(cs.ControllerError.OVERSPEED),
    }
    return samples[cmd]


def _expected_signals(message: cs.Message) -> dict[str, float]:
    """What the DBC should decode from our bytes (raw integers as the DBC types them)."""
    m = message
    match m:
        case cs.Heartbeat():
            return {
                "Axis_Error": int(m.axis_error),
                "Axis_State": int(m.axis_state),
                "Motor_Error_Flag": int(m.motor_error_flag),
                "Encoder_Error_Flag": int(m.encoder_error_flag),
                "Controller_Error_Flag": int(m.controller_error_flag),
                "Trajectory_Done_Flag": int(m.trajectory_done),
            }
        case cs.GetMotorError():
            # The DBC declares 32 bits; the firmware sends the whole u64.
            return {"Motor_Error": int(m.motor_error) & 0xFFFFFFFF}
        case cs.GetEncoderError():
            return {"Encoder_Error": int(m.encoder_error)}
        case cs.GetSensorlessError():
            return {"Sensorless_Error": int(m.sensorless_error)}
        case cs.SetAxisNodeId():
            return {"Axis_Node_ID": m.node_id}
        case cs.SetAxisState():
            return {"Axis_Requested_State": int(m.requested_state)}
        case cs.GetEncoderEstimates():
            return {"Pos_Estimate": m.pos_rev, "Vel_Estimate": m.vel_rev_s}
        case cs.GetEncoderCount():
            # int32 in the firmware, unsigned in the DBC: same bits.
            return {
                "Shadow_Count": m.shadow_count & 0xFFFFFFFF,
                "Count_in_CPR": m.count_in_cpr & 0xFFFFFFFF,
            }
        case cs.SetControllerMode():
            return {"Control_Mode": int(m.control_mode), "Input_Mode": int(m.input_mode)}
        case cs.SetInputPos():
            return {
                "Input_Pos": m.input_pos_rev,
                "Vel_FF": m.vel_ff_rev_s,
                "Torque_FF": m.torque_ff_nm,
            }
        case cs.SetInputVel():
            return {"Input_Vel": m.input_vel_rev_s, "Input_Torque_FF": m.torque_ff_nm}
        case cs.SetInputTorque():
            return {"Input_Torque": m.input_torque_nm}
        case cs.SetLimits():
            return {"Velocity_Limit": m.vel_limit_rev_s, "Current_Limit": m.current_limit_a}
        case cs.SetTrajVelLimit():
            return {"Traj_Vel_Limit": m.traj_vel_limit_rev_s}
        case cs.SetTrajAccelLimits():
            return {
                "Traj_Accel_Limit": m.accel_limit_rev_s2,
                "Traj_Decel_Limit": m.decel_limit_rev_s2,
            }
        case cs.SetTrajInertia():
            return {"Traj_Inertia": m.inertia_nm_s2_per_rev}
        case cs.GetIq():
            return {"Iq_Setpoint": m.iq_setpoint_a, "Iq_Measured": m.iq_measured_a}
        case cs.GetSensorlessEstimates():
            return {"Sensorless_Pos_Estimate": m.pos_rev, "Sensorless_Vel_Estimate": m.vel_rev_s}
        case cs.GetBusVoltageCurrent():
            return {"Bus_Voltage": m.bus_voltage_v, "Bus_Current": m.bus_current_a}
        case cs.SetLinearCount():
            return {"Position": m.count}
        case cs.SetPosGain():
            return {"Pos_Gain": m.pos_gain}
        case cs.SetVelGains():
            return {"Vel_Gain": m.vel_gain, "Vel_Integrator_Gain": m.vel_integrator_gain}
        case cs.GetAdcVoltage():
            return {"ADC_Voltage": m.voltage_v}
        case cs.GetControllerError():
            return {"Controller_Error": int(m.controller_error)}
    return {}


def test_dbc_is_the_0_5_6_layout_we_speak(dbc: Any) -> None:
    assert len(dbc.messages) == 216
    for message in dbc.messages:
        node, cmd = cs.split_id(message.frame_id)
        assert message.name.lower() == f"axis{node}_{cmd.name}".lower()
        assert cmd in cs.MESSAGE_TYPES


def test_every_dbc_message_matches_our_encoding(dbc: Any) -> None:
    for message in dbc.messages:
        node, cmd = cs.split_id(message.frame_id)
        sample = _sample(cmd)
        frame = cs.encode(node, sample)
        assert frame.arbitration_id == message.frame_id
        assert frame.dlc == message.length, message.name
        if message.length == 0:
            assert not message.signals
            continue
        expected = _expected_signals(sample)
        assert set(expected) == {s.name for s in message.signals}, message.name
        got = dbc.decode_message(message.frame_id, frame.data, decode_choices=False, scaling=True)
        for name, value in expected.items():
            assert got[name] == pytest.approx(value, rel=1e-6, abs=1e-9), (message.name, name)
        # And the DBC's own encoding of the same signals gives our bytes back.
        if cmd is not cs.CmdId.GET_MOTOR_ERROR:  # DBC knows only the low 32 bits
            theirs = message.encode(expected, scaling=True, padding=False, strict=False)
            assert bytes(theirs) == frame.data, message.name


def test_estop_is_the_only_command_absent_from_the_dbc(dbc: Any) -> None:
    in_dbc = {cs.split_id(m.frame_id)[1] for m in dbc.messages}
    assert set(cs.MESSAGE_TYPES) - in_dbc == {cs.CmdId.ESTOP}


@pytest.mark.parametrize(
    ("signal", "enum"),
    [
        ("Axis0_Heartbeat.Axis_State", cs.AxisState),
        ("Axis0_Heartbeat.Axis_Error", cs.AxisError),
        ("Axis0_Get_Motor_Error.Motor_Error", cs.MotorError),
        ("Axis0_Get_Encoder_Error.Encoder_Error", cs.EncoderError),
        ("Axis0_Get_Sensorless_Error.Sensorless_Error", cs.SensorlessError),
        ("Axis0_Get_Controller_Error.Controller_Error", cs.ControllerError),
        ("Axis0_Set_Controller_Mode.Control_Mode", cs.ControlMode),
        ("Axis0_Set_Controller_Mode.Input_Mode", cs.InputMode),
        ("Axis0_Set_Axis_State.Axis_Requested_State", cs.AxisState),
    ],
)
def test_enums_match_dbc_value_tables(dbc: Any, signal: str, enum: Any) -> None:
    message, name = signal.split(".")
    choices = dbc.get_message_by_name(message).get_signal_by_name(name).choices
    assert {int(v): str(n) for v, n in choices.items()} == {
        int(m): m.name for m in enum.__members__.values()
    }


def test_the_0_6_version_probe_and_its_reply() -> None:
    probe = cs.version_request(3)
    assert probe.arbitration_id == (3 << 5) | 0x00
    assert probe.is_remote and probe.dlc == 8
    reply = cs.CanFrame((3 << 5) | 0x00, bytes([2, 3, 6, 56, 0, 6, 8, 0]))
    version = cs.decode_version(reply)
    assert version is not None
    assert version.firmware == "0.6.8"
    assert version.hardware == "3.6-56"
    assert version.pack() == reply.data
    assert cs.decode_version(probe) is None  # the request itself
    assert cs.decode_version(cs.CanFrame((3 << 5) | 0x00, b"\x01")) is None
    assert cs.decode_version(cs.encode(3, cs.Estop())) is None
    # the bits 0.6 reuses: 0x800 is a bus fault there, not the watchdog
    assert cs.OdriveError06(0x800).name == "DC_BUS_OVER_REGEN_CURRENT"
    assert cs.OdriveError06.ESTOP_REQUESTED == 0x2000000
