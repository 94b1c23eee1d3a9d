"""Errors raised by the engine; the full tree is documented in :mod:`protocols.errors`."""

from __future__ import annotations

from protocols.errors import ConvoyError, DecodeError, KeySpaceError, ProtocolError

__all__ = [
    "BusError",
    "ConfigError",
    "ConvoyError",
    "DecodeError",
    "DeviceError",
    "KeySpaceError",
    "ProtocolError",
]


class ConfigError(ConvoyError):
    """A config file, or a ``CONVOY_`` environment value, is missing, unreadable or invalid.

    The message names the key, the offending value and the file (or ``environment``).
    """


class BusError(ConvoyError):
    """The Zenoh session could not be opened or an operation on it failed."""


class DeviceError(ConvoyError):
    """A serial device (Arduino, laser scanner) is missing, closed, or does not answer."""
