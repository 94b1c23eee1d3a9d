"""``convoy bench faults``: the safety chain under injected faults (see ``docs/safety.md``)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from convoy_runtime.cli.app import bench_app, fail, print_result, setup_logging


@bench_app.command("faults")
def bench_faults(
    fault: Annotated[
        list[str] | None,
        typer.Option(help="Run only this fault (repeatable); default: every fault."),
    ] = None,
    out: Annotated[
        Path | None, typer.Option(help="Keep configs and process logs in this directory.")
    ] = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print one JSON object.")] = False,
    check: Annotated[
        bool, typer.Option("--check", help="Exit 1 when a fault misses a target.")
    ] = False,
    firmware: Annotated[
        bool, typer.Option("--firmware", help="The course convoy's boards run the firmware in "
                           "simavr; default faults: the board's own (unplug, reset, watchdog).")
    ] = False,
) -> None:
    """Inject each fault into a small convoy (router, world, leader + 2 followers on
    loopback) and print time to safe stop, min gap, recovery and rejected messages.

    offboard_killed runs on its own set-up: the offboard service and a leader that the
    planner drives (room map), with one follower.

    Examples:

      convoy bench faults --json

      convoy bench faults --fault offboard_killed --json

      convoy bench faults --fault router_restart --fault link_blackhole --out /tmp/faults

      convoy bench faults --firmware --json
    """
    from convoy_runtime.tools.bench.faults import (
        FAULTS_BY_NAME,
        print_faults_bench,
        run_faults_bench,
    )

    unknown = [name for name in fault or () if name not in FAULTS_BY_NAME]
    if unknown:
        fail(f"unknown fault(s) {', '.join(unknown)}; known: {', '.join(FAULTS_BY_NAME)}")
    setup_logging("WARNING")
    try:
        result = run_faults_bench(only=fault or None, out_dir=out,
                                  board="firmware" if firmware else "python")
    except RuntimeError as exc:
        fail(str(exc), code=3)
    print_result(result, as_json, print_faults_bench)
    if check and not result["ok"]:
        raise typer.Exit(1)
