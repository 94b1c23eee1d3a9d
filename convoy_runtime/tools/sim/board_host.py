"""What the host sees of a simulated board, the same for the Python model of the firmware
(:class:`~convoy_runtime.tools.sim.virtual_arduino.VirtualArduino`) and the firmware in simavr
(:class:`~convoy_runtime.tools.sim.firmware_board.FirmwareBoard`): the output bytes and the
state properties the world, the servers and the tests read.
"""

from __future__ import annotations

import copy
import threading
from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Generic, TypeVar

from protocols.arduino_link import TelemetryFlags

__all__ = ["BoardHostSide", "BoardStats"]


@dataclass
class BoardStats:
    """The counters every simulated board keeps (the world logs them when it stops)."""

    boots: int = 0
    """Times the board started (power-on and every reset)."""
    acks_sent: int = 0
    nacks_sent: int = 0
    telemetry_sent: int = 0
    watchdog_trips: int = 0
    """Motor watchdog trips."""
    rejected: dict[str, int] = field(default_factory=dict)
    """Frames refused by the board's link decoder, by reason: the host's frames on the Python
    model, the board's own output (read back by the host side) on the firmware board, where it
    should stay empty."""


StatsT = TypeVar("StatsT", bound=BoardStats)


class BoardHostSide(ABC, Generic[StatsT]):
    """What the host sees of a simulated board, shared by :class:`VirtualArduino` and
    :class:`~convoy_runtime.tools.sim.firmware_board.FirmwareBoard`: the output bytes (kept
    for ``step`` or given to a sink) and the state properties, each read under the board's
    lock.

    A board sets ``_lock``, ``_out``, ``_sink``, ``_now_s``, ``_booted`` (HELLO sent since the
    last reset) and ``_stats`` (its :class:`BoardStats`), and says in
    :meth:`_host_flags` which of ARMED, WATCHDOG_TRIPPED and ESTOP_LATCHED hold.
    """

    _lock: threading.RLock
    _out: bytearray
    _sink: Callable[[bytes], None] | None
    _now_s: float | None
    _booted: bool
    _stats: StatsT

    @abstractmethod
    def _host_flags(self) -> TelemetryFlags:
        """The board's ARMED / WATCHDOG_TRIPPED / ESTOP_LATCHED flags now (lock held)."""

    def _flush_to_sink(self) -> None:
        if self._sink is not None and self._out:
            self._sink(bytes(self._out))
            self._out.clear()

    def inject_line_noise(self, data: bytes) -> None:
        """Put ``data`` on the board→host line between frames, as electrical noise would."""
        with self._lock:
            self._out += data
            self._flush_to_sink()

    def set_output_sink(self, sink: Callable[[bytes], None] | None) -> None:
        """Deliver output bytes to ``sink`` as they are produced (None: buffer for ``step``).

        The sink is called with the board's lock held and must not block.
        """
        with self._lock:
            self._sink = sink
            self._flush_to_sink()

    def _has(self, flag: TelemetryFlags) -> bool:
        with self._lock:
            return bool(self._host_flags() & flag)

    @property
    def now_s(self) -> float | None:
        """The latest time the board has seen, seconds (None before the first call)."""
        with self._lock:
            return self._now_s

    @property
    def booted(self) -> bool:
        """HELLO has been sent since the last reset."""
        with self._lock:
            return self._booted

    @property
    def armed(self) -> bool:
        """The board accepts SET_WHEELS."""
        return self._has(TelemetryFlags.ARMED)

    @property
    def watchdog_tripped(self) -> bool:
        """The motor watchdog stopped the motors; latched until ARM."""
        return self._has(TelemetryFlags.WATCHDOG_TRIPPED)

    @property
    def estop_latched(self) -> bool:
        """An ESTOP stopped the motors; latched until ARM."""
        return self._has(TelemetryFlags.ESTOP_LATCHED)

    @property
    def stats(self) -> StatsT:
        """A copy of the board's counters."""
        with self._lock:
            stats = copy.copy(self._stats)
            stats.rejected = dict(self._stats.rejected)
            return stats
