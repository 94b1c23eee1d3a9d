"""Optional smoke test (make sim): boot the firmware in simavr and look at its UART output.

simavr prints the UART's bytes on stderr inside ANSI colour escapes and shows bytes below 0x20
as '.', so frames cannot be decoded exactly; the type bytes (0x81 HELLO, 0x82 TELEMETRY) survive. The
firmware starts with a 0x00 delimiter, then HELLO: its COBS code byte, then its type.
Passes if the first frame is a HELLO and telemetry keeps flowing (no hardware-watchdog
reset loop, which would repeat the HELLO and stall telemetry).
"""

from __future__ import annotations

import re
import shutil
import subprocess
import sys

RUN_S = 3.0
MIN_TELEMETRY_FRAMES = 20


def main(elf: str) -> int:
    if shutil.which("simavr") is None:
        print("simavr not installed: skipping the smoke test")
        return 0
    # simavr runs until killed; its UART output goes to the unbuffered stderr.
    command = ["simavr", "-m", "atmega328p", "-f", "16000000", elf]
    try:
        completed = subprocess.run(command, capture_output=True, timeout=RUN_S)
        output = completed.stderr
    except subprocess.TimeoutExpired as expired:
        output = expired.stderr or b""
    uart = re.sub(rb"\x1b\[[0-9;]*m|\n", b"", output)
    telemetry = uart.count(b"\x82")
    print(f"simavr: {len(uart)} UART bytes, first frame type 0x{uart[2:3].hex()}, "
          f"{telemetry} telemetry type bytes")
    if uart[2:3] != b"\x81":
        print("FAIL: the first frame is not HELLO")
        return 1
    if telemetry < MIN_TELEMETRY_FRAMES:
        print("FAIL: too little telemetry")
        return 1
    return 0


if __name__ == "__main__":
    if len(sys.argv) != 2:
        sys.exit("usage: sim_smoke.py FIRMWARE.elf")
    sys.exit(main(sys.argv[1]))
