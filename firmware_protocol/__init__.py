"""Pure wire-protocol codecs for the rig's devices (standard library only).

- :mod:`firmware_protocol.grbl`: GRBL 1.1 line protocol of the gantry board.
- :mod:`firmware_protocol.cansimple`: ODrive CANSimple frames of the leg motors.
- :mod:`firmware_protocol.lawicel`: the LAWICEL (SLCAN) lines of serial USB-CAN adapters.

Every decoder raises a :class:`ProtocolError` subclass on malformed input and
nothing else.
"""

from firmware_protocol.errors import ProtocolError

__all__ = ["ProtocolError"]
