"""``convoy bench firmware``: the Uno firmware measured in simavr (see ``robots/firmware``)."""

from __future__ import annotations

from typing import Annotated

import typer

from convoy_runtime.cli.app import bench_app, fail, print_result, setup_logging
from convoy_runtime.engine.errors import ConvoyError


@bench_app.command("firmware")
def bench_firmware(
    step: Annotated[
        float, typer.Option(min=0.5, max=10.0, help="Wheel-speed step of the PID test (rad/s).")
    ] = 6.0,
    hold: Annotated[
        float, typer.Option(min=1.0, max=30.0, help="How long the step is held (s).")
    ] = 2.0,
    as_json: Annotated[bool, typer.Option("--json", help="Print one JSON object.")] = False,
) -> None:
    """Run the firmware ELF in simavr on one simulated robot's motors and print its main-loop
    period and jitter, the PID's step response, the TTL stop time, the UART's throughput
    margin at 115200 baud and its flash and RAM use. Needs gcc-avr, avr-libc, libsimavr-dev.

    Examples:

      convoy bench firmware

      convoy bench firmware --step 3 --hold 4 --json
    """
    from convoy_runtime.tools.bench.firmware import print_firmware_bench, run_firmware_bench

    setup_logging("WARNING")
    try:
        result = run_firmware_bench(step_radps=step, hold_s=hold)
    except ConvoyError as exc:
        fail(str(exc), code=3)
    print_result(result, as_json, print_firmware_bench)
