"""BoardStats: the counters both simulated boards keep, declared once."""

from __future__ import annotations

import dataclasses

from convoy_runtime.tools.sim.board_host import BoardStats
from convoy_runtime.tools.sim.firmware_board import FirmwareBoardStats
from convoy_runtime.tools.sim.virtual_arduino import VirtualArduino, VirtualArduinoStats

SHARED = ["boots", "acks_sent", "nacks_sent", "telemetry_sent", "watchdog_trips", "rejected"]


def test_both_boards_stats_start_with_the_shared_counters() -> None:
    for cls in (VirtualArduinoStats, FirmwareBoardStats):
        assert issubclass(cls, BoardStats)
        assert [f.name for f in dataclasses.fields(cls)][:len(SHARED)] == SHARED


def test_a_snapshot_is_a_copy_the_board_does_not_change_afterwards() -> None:
    board = VirtualArduino(ticks_per_rev=360)
    before = board.stats
    board.step(0.0)  # boots
    after = board.stats
    assert (before.boots, after.boots) == (0, 1)
    after.rejected["probe"] = 1
    assert board.stats.rejected == {}
