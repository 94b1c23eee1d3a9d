"""``convoy offboard``, ``convoy bench mapper`` and ``convoy bench planner``.

Registered on import (see ``_COMMAND_MODULES`` in :mod:`convoy_runtime.cli.main`); numpy,
scipy and kiss-icp are imported inside the commands only.
"""

from __future__ import annotations

import dataclasses
import json
import threading
from pathlib import Path
from typing import Annotated

import typer

from convoy_runtime.cli.app import RUN, app, bench_app, fail, setup_logging
from convoy_runtime.engine.errors import ConvoyError


@app.command(rich_help_panel=RUN)
def offboard(
    config: Annotated[Path | None, typer.Option(help="The service's TOML file.")] = None,
    stats_out: Annotated[
        Path | None, typer.Option(help="Write the service's final counters as JSON here.")
    ] = None,
) -> None:
    """Run the offboard mapper and planner for the fleet's leader (on the laptop).

    Maps the leader's scans (kiss-icp + occupancy grid), publishes the map and the map
    corrections, plans to the operator's goals and publishes the leader's path.

    Example: convoy offboard --config offboard.toml   (convoy config dump --role offboard)
    """
    from convoy_runtime.engine.config import load_settings
    from convoy_runtime.engine.proc import install_stop_signals
    from offboard.settings import OffboardSettings

    try:
        settings = load_settings(OffboardSettings, config)
    except ConvoyError as exc:
        fail(str(exc))
    setup_logging(settings.log_level)
    stop = threading.Event()
    install_stop_signals(stop)
    try:
        from offboard.service import run_offboard

        stats = run_offboard(settings, stop=stop)
        if stats_out is not None:
            stats_out.write_text(json.dumps(dataclasses.asdict(stats), indent=2) + "\n")
    except ConvoyError as exc:
        fail(str(exc), code=3)


@bench_app.command("mapper")
def bench_mapper(
    log: Annotated[
        Path | None, typer.Option(help="Replay this CARMEN log (FLASER lines, plain or .gz).")
    ] = None,
    sim: Annotated[bool, typer.Option(help="Drive the simulated room instead.")] = False,
    seed: Annotated[int, typer.Option(help="Seed of the odometry / sensor noise.")] = 0,
    forward_scale_sigma: Annotated[float, typer.Option(help="--log: forward scale σ.")] = 0.05,
    lateral_sigma_frac: Annotated[
        float, typer.Option(help="--log: lateral σ as a fraction of the step.")
    ] = 0.02,
    lateral_sigma_m: Annotated[float, typer.Option(help="--log: lateral σ floor (m).")] = 0.005,
    heading_scale_sigma: Annotated[float, typer.Option(help="--log: heading scale σ.")] = 0.05,
    heading_sigma_rad: Annotated[float, typer.Option(help="--log: heading σ (rad).")] = 0.01,
    max_scans: Annotated[int | None, typer.Option(help="--log: stop after this many.")] = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print one JSON object.")] = False,
) -> None:
    """Mapper accuracy: a CARMEN log with noisy odometry, or the simulated room.

    Examples:

      convoy bench mapper --log ../shared/datasets/intel-corrected.log.gz --json

      convoy bench mapper --sim --json
    """
    if (log is None) == (not sim):
        fail("give exactly one of --log FILE or --sim")
    try:
        if sim:
            from convoy_runtime.tools.bench.mapper_sim import run_mapper_bench_sim

            figures = run_mapper_bench_sim(seed=seed)
        else:
            from convoy_runtime.tools.bench.mapper import run_mapper_bench_log

            assert log is not None
            figures = run_mapper_bench_log(
                log, seed=seed, forward_scale_sigma=forward_scale_sigma,
                lateral_sigma_frac=lateral_sigma_frac, lateral_sigma_m=lateral_sigma_m,
                heading_scale_sigma=heading_scale_sigma, heading_sigma_rad=heading_sigma_rad,
                max_scans=max_scans,
            )
    except ConvoyError as exc:
        fail(str(exc), code=3)
    _print(figures, as_json, "mapper")


@bench_app.command("planner")
def bench_planner(
    seed: Annotated[int, typer.Option(help="Seed of the map and the start/goal pairs.")] = 0,
    plans: Annotated[int, typer.Option(min=1, help="Start/goal pairs to plan.")] = 20,
    as_json: Annotated[bool, typer.Option("--json", help="Print one JSON object.")] = False,
) -> None:
    """Plan time on a 40 m × 40 m map at 5 cm with obstacles (target ≤ 100 ms a plan).

    Example: convoy bench planner --json
    """
    from convoy_runtime.tools.bench.planner import run_planner_bench

    _print(dict(run_planner_bench(seed=seed, n_plans=plans)), as_json, "planner")


def _print(figures: dict[str, object], as_json: bool, title: str) -> None:
    if as_json:
        typer.echo(json.dumps(figures, indent=2))
        return
    from rich.console import Console
    from rich.table import Table

    table = Table(title=f"convoy bench {title}")
    table.add_column("figure")
    table.add_column("value")
    for key, value in figures.items():
        table.add_row(key, json.dumps(value) if isinstance(value, dict | list) else str(value))
    Console().print(table)
