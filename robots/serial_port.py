"""What the serial drivers (the Arduino's and the URG's) share about a pyserial port."""

from __future__ import annotations

import serial
from serial.urlhandler.protocol_socket import Serial as SocketPort

RAW_PORT_TYPES = (serial.Serial, SocketPort)
"""Ports whose descriptor carries the line's bytes unchanged."""


def raw_descriptor(port: serial.SerialBase) -> int | None:
    """The descriptor a driver may wait on and read and write itself (``select``, ``os.read``):
    that of a tty (``/dev/ttyACM0``) or of a ``socket://`` port, whose bytes are the line's;
    None for any other port (``loop://``, or ``spy://`` and the like, whose own ``read`` and
    ``write`` must see every byte)."""
    if type(port) not in RAW_PORT_TYPES:
        return None
    try:
        fd = port.fileno()
    except (serial.SerialException, OSError, ValueError):
        return None
    return fd if isinstance(fd, int) and fd >= 0 else None
