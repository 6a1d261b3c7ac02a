"""One fault hierarchy for every device.

``DeviceFault`` is the root; each device has its own branch, and two mixins say
*how* a fault was detected so that supervisors can react by kind:

- :class:`TransportLost`: the port, bus or camera is gone (EIO, bus-off, unplugged);
- :class:`DeviceSilent`: nothing arrived within a liveness deadline.

``CommandRejected`` is raised *before* anything is sent (a target outside the soft
limits, motion before homing); it leaves the device untouched and need not latch.
"""

from __future__ import annotations


class DeviceFault(Exception):
    """A device failed or refused; ``device`` names it (``gantry``, ``leg0``, ``camera``)."""

    def __init__(self, device: str, message: str) -> None:
        super().__init__(f"{device}: {message}")
        self.device = device
        self.reason = message


class TransportLost(DeviceFault):
    """The transport to the device is gone."""


class DeviceSilent(DeviceFault):
    """A liveness deadline passed with nothing received."""


class CommandRejected(DeviceFault):
    """A command was refused before anything was sent; the device is unchanged."""


# --- gantry (GRBL) ---------------------------------------------------------------


class GantryFault(DeviceFault):
    """The gantry controller failed."""


class GantryAlarm(GantryFault):
    """GRBL pushed ``ALARM:N``; the controller is locked until reset or homing."""

    def __init__(self, device: str, code: int, message: str) -> None:
        super().__init__(device, f"ALARM:{code} {message}")
        self.code = code


class GantryHomingFailed(GantryAlarm):
    """``$H`` did not home the gantry (ALARM:8/9, no answer, or an axis left unhomed);
    the message names the firmware option and the settings to check. ``code`` is the
    alarm (0 when none came)."""


class GantryReset(GantryFault):
    """A banner arrived mid-session: the board reset and its position is lost."""


class GantryError(GantryFault):
    """GRBL answered a line with ``error:N``."""

    def __init__(self, device: str, code: int, message: str, line: str = "") -> None:
        super().__init__(device, f"error:{code} {message}" + (f" (line {line!r})" if line else ""))
        self.code = code
        self.line = line


class GantryTransportLost(GantryFault, TransportLost):
    """The serial port failed (unplugged, EIO)."""


class GantrySilent(GantryFault, DeviceSilent):
    """No status reply within the deadline."""


class GantryRejected(GantryFault, CommandRejected):
    """A motion command was refused before sending (soft limits, not homed)."""


# --- legs (ODrive CANSimple) -------------------------------------------------------


class LegFault(DeviceFault):
    """A leg motor controller failed."""


class LegAxisError(LegFault):
    """The axis reported a non-zero error word."""

    def __init__(self, device: str, axis_error: int, message: str) -> None:
        super().__init__(device, f"axis error 0x{axis_error:08X} {message}")
        self.axis_error = axis_error


class LegStateLost(LegFault):
    """The axis left closed-loop control while it should have been in it."""


class LegTransportLost(LegFault, TransportLost):
    """Sending on the CAN bus failed (bus-off, ENOBUFS, interface down)."""


class LegSilent(LegFault, DeviceSilent):
    """Heartbeats or encoder estimates stopped arriving."""


class LegRejected(LegFault, CommandRejected):
    """A leg command was refused before sending."""


class LegMisconfigured(LegFault):
    """The board is not set up as the driver needs (firmware version, watchdog, ramp);
    the message names the board setting and how to set it (docs/HARDWARE.md)."""


# --- camera (RealSense) -----------------------------------------------------------


class CameraFault(DeviceFault):
    """The depth camera failed."""


class CameraTransportLost(CameraFault, TransportLost):
    """The camera or its stream is gone."""


class CameraSilent(CameraFault, DeviceSilent):
    """No depth frame within the deadline."""


class CameraBadFrame(CameraFault):
    """A frame arrived but carries no usable depth (all zero, wrong size)."""


class CameraStreamMismatch(CameraFault):
    """At open: the device (or recording) offers no depth stream of the configured size,
    rate and format; the message names what it offers."""


class CameraPlaybackEnded(CameraFault):
    """A recording played without looping reached its end: no more frames will come.

    An event, not a failure: it does not latch as the camera's ``fault``; every
    ``next_frame`` after the end raises it at once (never :class:`CameraSilent`)."""
