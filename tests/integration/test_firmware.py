"""Build the Uno firmware and run its host test of the link protocol against the golden file."""

from __future__ import annotations

import re
import shutil
import subprocess
from pathlib import Path

import pytest

FIRMWARE_DIR = Path(__file__).resolve().parents[2] / "robots" / "firmware"

pytestmark = pytest.mark.timeout(180)


def run_make(target: str | None, build_dir: Path) -> subprocess.CompletedProcess[str]:
    command = ["make", "-C", str(FIRMWARE_DIR), f"BUILD={build_dir}"]
    if target:
        command.append(target)
    return subprocess.run(command, capture_output=True, text=True, timeout=170, check=False)


@pytest.mark.skipif(shutil.which("avr-gcc") is None, reason="avr-gcc (gcc-avr) is not installed")
def test_firmware_builds_within_budget(tmp_path: Path) -> None:
    result = run_make(None, tmp_path)
    assert result.returncode == 0, result.stdout + result.stderr
    flash = re.search(r"flash: (\d+) of 32768 bytes \(([\d.]+) %", result.stdout)
    ram = re.search(r"ram:\s+(\d+) of 2048 bytes \(([\d.]+) %", result.stdout)
    assert flash and ram, result.stdout
    assert float(flash.group(2)) <= 75.0 and float(ram.group(2)) <= 60.0
    assert (tmp_path / "convoy_firmware.hex").stat().st_size > 0


@pytest.mark.skipif(shutil.which("cc") is None, reason="no host C compiler")
def test_firmware_link_code_passes_golden_vectors(tmp_path: Path) -> None:
    result = run_make("test", tmp_path)
    assert result.returncode == 0, result.stdout + result.stderr
    assert re.search(r"\d+ valid and \d+ invalid golden vectors: ok", result.stdout)
