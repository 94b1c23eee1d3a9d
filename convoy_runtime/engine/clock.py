"""Mapping this robot's clock onto another robot's time line.

A follower's reference is its predecessor's pose at ``t - T``. Both clocks are needed: the
predecessor stamps its poses with *its* wall clock, the follower measures ages with *its*
monotonic clock, and the two may differ by any offset (NTP-less Raspberry Pis commonly drift by
seconds). :class:`ClockMap` estimates ``offset = local - remote`` as the *smallest*
``recv_local - stamp_remote`` seen over a sliding window: that is the true offset plus the
smallest transport latency, so it is exact up to about a millisecond on a LAN, follows slow
drift, and is blind to any constant offset. Then ``now on the predecessor's time line =
local_now - offset`` and ``t - T`` is taken on that line, so a 200 ms (or 200 s) clock offset
changes nothing the follower does.
"""

from __future__ import annotations

import collections


class ClockMap:
    """Estimates a remote clock from (remote stamp, local receive time) pairs.

    Args:
        window: how many recent pairs the minimum is taken over (at 20 Hz, 200 ≈ 10 s).
    """

    def __init__(self, *, window: int = 200) -> None:
        self._deltas: collections.deque[int] = collections.deque(maxlen=window)
        self._offset_ns: int | None = None

    def observe(self, remote_stamp_ns: int, local_recv_ns: int) -> None:
        """Record one message: its sender stamp and the local time it arrived."""
        delta = local_recv_ns - remote_stamp_ns
        full = len(self._deltas) == self._deltas.maxlen
        evicted = self._deltas[0] if full else None
        self._deltas.append(delta)
        if self._offset_ns is None or delta < self._offset_ns:
            self._offset_ns = delta
        elif evicted is not None and evicted == self._offset_ns:
            self._offset_ns = min(self._deltas)

    def reset(self) -> None:
        """Forget everything (a new remote: another robot, or a restarted one)."""
        self._deltas.clear()
        self._offset_ns = None

    @property
    def offset_ns(self) -> int | None:
        """``local - remote`` (ns), including the smallest latency seen; None before data."""
        return self._offset_ns

    def to_remote_s(self, local_ns: int) -> float | None:
        """A local time expressed on the remote time line, in seconds; None before data."""
        if self._offset_ns is None:
            return None
        return (local_ns - self._offset_ns) * 1e-9
