"""``convoy offboard``, ``convoy bench mapper`` and ``convoy bench planner``.

Registered on import (see ``_COMMAND_MODULES`` in :mod:`convoy_runtime.cli.main`); numpy,
scipy and kiss-icp are imported inside the commands only.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Annotated, Any

import typer

from convoy_runtime.cli.app import RUN, app, bench_app, fail, print_result, run_process
from convoy_runtime.engine.errors import ConvoyError


def _run_offboard(settings: Any, *, stop: Any) -> Any:
    from offboard.service import run_offboard  # numpy, kiss-icp: once the settings are good

    return run_offboard(settings, stop=stop)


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
    from offboard.settings import OffboardSettings

    stats = run_process(OffboardSettings, config, _run_offboard)
    if stats_out is not None:
        stats_out.write_text(json.dumps(dataclasses.asdict(stats), indent=2) + "\n")


@bench_app.command("mapper")
def bench_mapper(
    log: Annotated[
        Path | None, typer.Option(help="Replay this CARMEN log (FLASER lines, plain or .gz).")
    ] = None,
    all_dir: Annotated[
        Path | None,
        typer.Option("--all", help="Replay every CARMEN log (*.log, *.log.gz) of this folder "
                                   "and print one table."),
    ] = None,
    sim: Annotated[bool, typer.Option(help="Drive the simulated room instead.")] = False,
    loops: Annotated[
        bool, typer.Option(help="--log/--all: pose graph with loop closures (--no-loops: the "
                                "registration front end alone).")
    ] = True,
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
    """Mapper accuracy: a CARMEN log with noisy odometry, every log of a folder, or the
    simulated room.

    Per log: RPE at 1 m and 5 m, ATE (RMSE after SE(2) alignment) and end drift against the
    log's reference poses, the same for the noisy odometry alone, loop closures found /
    accepted / rejected, and scans/s.

    Examples:

      convoy bench mapper --log ../shared/datasets/intel-corrected.log.gz --json

      convoy bench mapper --all ../shared/datasets

      convoy bench mapper --all ../shared/datasets --no-loops

      convoy bench mapper --sim --json
    """
    if sum((log is not None, all_dir is not None, sim)) != 1:
        fail("give exactly one of --log FILE, --all DIR or --sim")
    from convoy_runtime.tools.bench.mapper import OdometryNoise

    noise: dict[str, Any] = {"seed": seed, "noise": OdometryNoise(
        forward_scale_sigma=forward_scale_sigma, lateral_sigma_frac=lateral_sigma_frac,
        lateral_sigma_m=lateral_sigma_m, heading_scale_sigma=heading_scale_sigma,
        heading_sigma_rad=heading_sigma_rad)}
    if all_dir is not None:
        from convoy_runtime.tools.bench.mapper import run_mapper_bench_all

        if not all_dir.is_dir():
            fail(f"--all {all_dir}: not a folder")
        try:
            rows = run_mapper_bench_all(all_dir, loop_closure=loops, max_scans=max_scans,
                                        **noise)
        except ConvoyError as exc:
            fail(str(exc), code=3)
        print_result(rows, as_json, _print_log_table)
        return
    try:
        if sim:
            from convoy_runtime.tools.bench.mapper_sim import run_mapper_bench_sim

            figures = run_mapper_bench_sim(seed=seed)
        else:
            from convoy_runtime.tools.bench.mapper import run_mapper_bench_log

            assert log is not None
            figures = run_mapper_bench_log(log, max_scans=max_scans, loop_closure=loops,
                                           **noise)
    except ConvoyError as exc:
        fail(str(exc), code=3)
    _print(figures, as_json, "mapper")


@bench_app.command("planner")
def bench_planner(
    seed: Annotated[int, typer.Option(help="Seed of the map and the start/goal pairs.")] = 0,
    plans: Annotated[int, typer.Option(min=1, help="Start/goal pairs to plan.")] = 20,
    as_json: Annotated[bool, typer.Option("--json", help="Print one JSON object.")] = False,
) -> None:
    """Plan time on a 40 m × 40 m map at 5 cm with obstacles (target ≤ 50 ms a cold plan).

    Example: convoy bench planner --json
    """
    from convoy_runtime.tools.bench.planner import run_planner_bench

    _print(dict(run_planner_bench(seed=seed, n_plans=plans)), as_json, "planner")


def _print_log_table(rows: list[dict[str, object]]) -> None:
    from rich.console import Console
    from rich.table import Table

    table = Table(title="convoy bench mapper --all (odometry alone in brackets)")
    for name in ("log", "scans", "travel m", "RPE@1 m cm", "RPE@5 m cm", "ATE m", "drift m",
                 "loops f/a/r", "scans/s"):
        table.add_column(name, justify="left" if name == "log" else "right")
    def pair(r: dict[str, object], key: str, scale: float = 1.0, digits: int = 2) -> str:
        ours, odom = float(str(r[key])), float(str(r["odom_" + key]))
        return f"{ours * scale:.{digits}f} ({odom * scale:.{digits}f})"

    for r in rows:

        loops = (f"{r['loops_found']}/{r['loops_accepted']}/{r['loops_rejected']}"
                 if "loops_found" in r else "-")
        table.add_row(Path(str(r["log"])).name.split(".")[0], str(r["scans"]), str(r["travel_m"]),
                      pair(r, "rpe_trans_1m_m", 100.0), pair(r, "rpe_trans_5m_m", 100.0),
                      pair(r, "ate_m", 1.0, 3), pair(r, "drift_m", 1.0, 2), loops,
                      str(r["scans_per_s"]))
    Console().print(table)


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
