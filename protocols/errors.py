"""The root of the project's error tree, here because every layer imports ``protocols``.

The whole tree, with where each class lives, is written down once, in ``docs/architecture.md``
("Errors"); ``tests/repo/test_error_tree.py`` keeps that page equal to the code.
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
