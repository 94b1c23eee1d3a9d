"""The project's error tree, rooted here because every layer imports ``protocols``.

::

    ConvoyError                 root of every error this project raises on purpose
    ├── ProtocolError           bytes on a wire did not make a valid message
    │   └── DecodeError         malformed, truncated, oversized or wrong-version payload
    ├── KeySpaceError           a robot/fleet id or key expression is not valid
    ├── ConfigError             (convoy_runtime.engine.errors) a config file or env value is wrong
    ├── BusError                (convoy_runtime.engine.errors) the Zenoh session failed
    └── DeviceError             (convoy_runtime.engine.errors) a serial device is missing or misbehaves

Foreign exceptions (pydantic's ValidationError, zenoh.ZError, serial.SerialException) are
mapped to these where they enter the project, so callers catch one family.
"""

from __future__ import annotations


class ConvoyError(Exception):
    """Root of every error convoy-runtime raises on purpose."""


class ProtocolError(ConvoyError):
    """Bytes received from a wire could not be turned into a valid message."""


class DecodeError(ProtocolError):
    """A payload or frame is malformed, truncated, oversized or of an unknown schema version.

    Attributes:
        reason: a short machine-friendly cause (``"truncated"``, ``"oversized"``, ``"version"``,
            ``"malformed"``, ``"crc"``, ``"checksum"``, ...), used as the rejection counter's label.
    """

    def __init__(self, message: str, *, reason: str = "malformed") -> None:
        super().__init__(message)
        self.reason = reason


class KeySpaceError(ConvoyError, ValueError):
    """A fleet id, robot id, subject or key expression is outside the documented key space."""
