"""``convoy map``: the offboard mapper's map as files other tools open.

Registered on import (see ``_COMMAND_MODULES`` in :mod:`convoy_runtime.cli.main`); numpy is
imported inside the commands only.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer

from convoy_runtime.cli.app import app, bench_app, fail
from convoy_runtime.cli.operate import ConfigOpt, ConnectOpt, FleetOpt, _connect
from convoy_runtime.engine.errors import ConvoyError

if TYPE_CHECKING:
    from protocols.messages import OccupancyGrid

map_app = typer.Typer(help="Keep the offboard mapper's map (save) or export it (ROS "
                           "map_server files).", no_args_is_help=True)
app.add_typer(map_app, name="map", rich_help_panel="Operate")

_FORMATS = ("ros",)


def grid_from_recording(path: Path) -> OccupancyGrid:
    """The last occupancy grid (``map`` key) of an MCAP recording.

    Raises:
        ConvoyError: the file is not a recording, or holds no grid.
    """
    from convoy_runtime.tools.operator.record import read_recording
    from protocols.codec import decode
    from protocols.messages import OccupancyGrid

    last: bytes | None = None
    for msg in read_recording(path):
        if msg.kind == "map":
            last = msg.payload
    if last is None:
        raise ConvoyError(f"{path} holds no occupancy grid (no message on a 'map' key)")
    return decode(last, OccupancyGrid)


@map_app.command("export")
def export(
    name: Annotated[Path, typer.Argument(help="Output: writes NAME.pgm and NAME.yaml.")],
    fmt: Annotated[str, typer.Option("--format", help="File format: ros (map_server).")] = "ros",
    source: Annotated[
        Path | None,
        typer.Option("--from", help="Take the last grid of this MCAP recording instead of "
                                    "asking the running offboard service."),
    ] = None,
    timeout: Annotated[float, typer.Option(min=0.1, help="Seconds to wait for the map.")] = 3.0,
    connect: ConnectOpt = None,
    fleet: FleetOpt = None,
    config: ConfigOpt = None,
) -> None:
    """Write the map as a ROS map_server pair (PGM + YAML) that Nav2 loads unchanged.

    The grid comes from the running offboard service (its ``map`` queryable) or, with
    --from, from a recording. Occupied cells (≥ 65 %) are black, free ones (≤ 25 %) white,
    the rest unknown grey (205); origin is the lower-left corner of the image.

    Examples:

      convoy map export lab --format ros

      convoy map export maps/lab --from run.mcap

      ros2 run nav2_map_server map_server --ros-args -p yaml_filename:=lab.yaml
    """
    if fmt not in _FORMATS:
        fail(f"unknown --format {fmt!r}; choose one of: {', '.join(_FORMATS)}")
    from offboard.ros_map import write_ros_map
    from protocols.keys import fleet_key
    from protocols.messages import OccupancyGrid

    try:
        if source is not None:
            grid = grid_from_recording(source)
        else:
            settings, bus = _connect(config, connect, fleet, "operator-map")
            try:
                key = fleet_key(settings.fleet, "map")
                grids = bus.query(key, OccupancyGrid, timeout_s=timeout)
            finally:
                bus.close()
            if not grids:
                fail(f"no map on {key} within {timeout:g} s: is `convoy offboard` running "
                     f"for fleet {settings.fleet!r} and has it mapped a scan?", code=3)
            grid = grids[-1]
        pgm, yaml_path = write_ros_map(grid, name)
    except ConvoyError as exc:
        fail(str(exc), code=3)
    typer.echo(f"wrote {pgm} and {yaml_path} ({grid.width}x{grid.height} cells at "
               f"{grid.resolution_m:g} m)")


@map_app.command("save")
def save(
    name: Annotated[Path, typer.Argument(help="The folder to write (on the offboard "
                                              "service's machine; relative to here).")],
    overwrite: Annotated[bool, typer.Option(help="Replace a map already in NAME.")] = False,
    timeout: Annotated[float, typer.Option(min=0.1, help="Seconds to wait for the service "
                                                          "to write it.")] = 30.0,
    connect: ConnectOpt = None,
    fleet: FleetOpt = None,
    config: ConfigOpt = None,
) -> None:
    """Keep the running offboard service's map: its pose graph, keyframes and grid.

    The service writes the folder NAME (manifest.json, graph.npz, keyframes.npz, map.pgm,
    map.yaml; docs/mapping.md); a later `convoy offboard` started with `map = "NAME"` in its
    config localises the leader in it (mode = "localize") or keeps extending it
    (mode = "map"). NAME is resolved here and written by the service: on another machine,
    give a path that exists there.

    Examples:

      convoy map save maps/lab

      convoy map save maps/lab --overwrite

      convoy demo --explore --map maps/lab      # plan on the kept map at once
    """
    from offboard.service import request_map_save

    try:
        settings, bus = _connect(config, connect, fleet, "operator-map")
        try:
            written = request_map_save(bus, settings.fleet, name, overwrite=overwrite,
                                       timeout_s=timeout)
        finally:
            bus.close()
    except ConvoyError as exc:
        fail(str(exc), code=3)
    typer.echo(f"map saved to {written}")


@bench_app.command("relocalise")
def bench_relocalise(
    maps: Annotated[str, typer.Option(help="Shipped maps, comma separated.")] = "room,lab",
    samples: Annotated[int, typer.Option(min=1, max=1000, help="Poses tried per map.")] = 40,
    seed: Annotated[int, typer.Option(help="Seed of the poses and the range noise.")] = 0,
    as_json: Annotated[bool, typer.Option("--json", help="Print JSON.")] = False,
) -> None:
    """Global relocalisation in kept maps of the shipped worlds: correct, wrong, refused.

    Builds each map's kept map from ray-cast scans along a route, then relocalises one scan
    at each of SAMPLES random poses near it by the global search, and by registration from
    a start pose 0.2 m and 0.1 rad off (docs/mapping.md, "Maps that are kept").

    Examples:

      convoy bench relocalise

      convoy bench relocalise --maps room --samples 100 --json
    """
    from convoy_runtime.tools.bench.relocalise import (
        ROUTES,
        print_relocalise_bench,
        run_relocalise_bench,
    )

    names = [m.strip() for m in maps.split(",") if m.strip()]
    unknown = [m for m in names if m not in ROUTES]
    if not names or unknown:
        fail(f"--maps: unknown {', '.join(unknown) or '(none given)'}; choose from "
             f"{', '.join(ROUTES)}")
    try:
        rows = run_relocalise_bench(maps=names, samples=samples, seed=seed)
    except ConvoyError as exc:
        fail(str(exc), code=3)
    if as_json:
        import json

        typer.echo(json.dumps(rows, indent=2))
    else:
        print_relocalise_bench(rows)
