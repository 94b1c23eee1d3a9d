"""The board's own faults with firmware boards: ``convoy bench faults --firmware``'s rows
(unplug/replug, board reset, a hung main loop reset by the hardware watchdog) on a convoy
whose three boards run the firmware's test build in simavr."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from convoy_runtime.tools.bench.fault_convoy import FaultConvoy
from convoy_runtime.tools.bench.faults import BOARD_FAULTS, FAULTS_BY_NAME, run_fault
from convoy_runtime.tools.sim.firmware_board import FirmwareBoard
from protocols.arduino_link import ResetCause

pytestmark = [
    pytest.mark.integration,
    pytest.mark.slow,
    pytest.mark.skipif(
        shutil.which("avr-gcc") is None or not Path("/usr/include/simavr/sim_avr.h").exists(),
        reason="needs gcc-avr, avr-libc and libsimavr-dev",
    ),
]


@pytest.mark.timeout(150)
def test_board_faults_with_firmware_boards(tmp_path: Path) -> None:
    with FaultConvoy(out_dir=tmp_path, board="firmware") as convoy:
        assert convoy.runner is not None
        board = convoy.runner.arduino("r1")
        assert isinstance(board, FirmwareBoard)
        for name in BOARD_FAULTS:
            watchdog_resets = board.stats.watchdog_resets
            result = run_fault(convoy, FAULTS_BY_NAME[name])
            assert result["precondition_running"] and result["recovered"], result
            assert result["min_gap_m"] is not None and result["min_gap_m"] >= 0.15, result
            (stop,) = result["stops"]
            assert stop["commanded_zero_s"] is not None, result
            if name == "board_watchdog":
                # the hang resets the AVR 128 ms later (WDTO_120MS at simavr's 128 kHz), and
                # the pins going back to inputs stop the motors; the host saw the cause
                assert stop["commanded_zero_s"] <= 0.3 + result["timing_slack_s"]["sample_gap_s"]
                assert board.stats.watchdog_resets == watchdog_resets + 1
                assert board.reset_flags & ResetCause.WATCHDOG
            assert result["ok"], result
        assert convoy.runner.stats.board_faults == 0
