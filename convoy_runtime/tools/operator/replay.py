"""``convoy replay``: a recording back onto the bus, raw, paced by its log times.

Every recorded payload is put on its own key with its exact bytes, at
``start + (log_time − first log_time) / rate``; presence channels re-declare (and undeclare)
the liveliness tokens, so the status table, the Foxglove view or a follower work on a replay as
on a live fleet. With ``loop`` the recording starts over when it ends (tokens are released at
the end of each pass, as the fleet left at the end of the recording).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

from convoy_runtime.engine.bus import Subscription
from convoy_runtime.tools.operator import OperatorError
from convoy_runtime.tools.operator.record import PRESENCE_ENCODING, read_recording, recording_info


class RawBus(Protocol):
    """What replay needs of a bus: raw puts and liveliness tokens (ZenohBus and MemoryBus)."""

    def put_raw(self, key: str, payload: bytes) -> None:
        """Send ``payload`` on ``key`` unchanged."""

    def declare_token(self, key: str) -> Subscription:
        """Declare a liveliness token on ``key``."""


@dataclass
class ReplayStats:
    """What a replay sent."""

    messages: int = 0
    bytes: int = 0
    presence_events: int = 0
    passes: int = 0
    late_max_s: float = 0.0
    """The largest lateness of a put against its schedule (a measure of pacing)."""
    wall_s: float = 0.0


def replay(
    bus: RawBus,
    path: Path,
    *,
    stop: threading.Event,
    rate: float = 1.0,
    loop: bool = False,
    on_progress: Callable[[float, ReplayStats], None] | None = None,
) -> ReplayStats:
    """Put the recording at ``path`` back on ``bus`` until it ends (or ``stop`` is set).

    Args:
        rate: speed factor (2.0 plays twice as fast); must be > 0.
        loop: start over at the end, until ``stop``.
        on_progress: called with (recording seconds played in this pass, stats) about 4 times
            a second.

    Raises:
        OperatorError: ``rate`` is not positive.
        RecordingError: the file is missing or not a readable MCAP recording.
    """
    if not rate > 0:
        raise OperatorError(f"--rate must be > 0 (got {rate})")
    info = recording_info(path)
    stats = ReplayStats()
    started = time.monotonic()
    tokens: dict[str, Subscription] = {}
    try:
        while not stop.is_set():
            _one_pass(bus, path, info.start_ns, rate, stop, stats, tokens, on_progress)
            stats.passes += 1
            for token in tokens.values():
                token.close()
            tokens.clear()
            if not loop:
                break
    finally:
        for token in tokens.values():
            token.close()
        stats.wall_s = time.monotonic() - started
    return stats


def _one_pass(bus: RawBus, path: Path, start_ns: int, rate: float, stop: threading.Event,
              stats: ReplayStats, tokens: dict[str, Subscription],
              on_progress: Callable[[float, ReplayStats], None] | None) -> None:
    t0 = time.monotonic()
    last_progress = 0.0
    for msg in read_recording(path):
        offset_s = (msg.log_time_ns - start_ns) * 1e-9
        due = t0 + offset_s / rate
        while True:
            now = time.monotonic()
            if on_progress is not None and now - last_progress >= 0.25:
                on_progress(offset_s if now >= due else (now - t0) * rate, stats)
                last_progress = now
            remaining = due - now
            if remaining <= 0 or stop.is_set():
                break
            stop.wait(min(remaining, 0.25))
        if stop.is_set():
            return
        stats.late_max_s = max(stats.late_max_s, time.monotonic() - due)
        if msg.encoding == PRESENCE_ENCODING:
            stats.presence_events += 1
            if msg.payload == b"+" and msg.key not in tokens:
                tokens[msg.key] = bus.declare_token(msg.key)
            elif msg.payload == b"-" and msg.key in tokens:
                tokens.pop(msg.key).close()
            continue
        bus.put_raw(msg.key, msg.payload)
        stats.messages += 1
        stats.bytes += len(msg.payload)
    if on_progress is not None:
        on_progress((time.monotonic() - t0) * rate, stats)
