"""Operator commands: ``status``, ``record``, ``replay``, ``viz``, ``report``, ``estop``,
``hold``, ``resume``, ``pose``, ``goal``.

Every command connects to the local router ``tcp/127.0.0.1:7447`` unless given ``--connect
ENDPOINT`` or ``--config FILE`` (a ProcessSettings TOML), shows progress while it runs and
ends with one summary line. Implementations live in :mod:`convoy_runtime.tools.operator`, imported
inside each command.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer

from convoy_runtime.cli.app import (
    OPERATE,
    ConfigOpt,
    ConnectOpt,
    FleetOpt,
    app,
    connect_operator,
    console,
    fail,
    stop_on_signals,
)
from convoy_runtime.engine.errors import ConvoyError

if TYPE_CHECKING:
    pass

# The operator commands' shared options and helpers live in cli.app (cli.topology and
# cli.ros2 use them too).
_connect = connect_operator
_console = console
_stop_on_signals = stop_on_signals


# -- status ------------------------------------------------------------------------------------


@app.command(rich_help_panel=OPERATE)
def status(
    fleet: FleetOpt = None,
    watch: Annotated[bool, typer.Option("--watch", help="Keep the table live until Ctrl-C.")] = False,
    robot: Annotated[
        list[str] | None,
        typer.Option("--robot", help="A robot that must be present (repeatable); exit 1 if not."),
    ] = None,
    wait_s: Annotated[float, typer.Option("--wait", help="Seconds to collect before printing.")] = 1.5,
    as_json: Annotated[bool, typer.Option("--json", help="Print one JSON object.")] = False,
    connect: ConnectOpt = None,
    config: ConfigOpt = None,
) -> None:
    """Every robot present: role, index, state, pose, speed, gap, data ages, faults.

    Presence is the robots' liveliness tokens; the caption shows the offboard service's health.

    Examples:

      convoy status

      convoy status --watch --fleet lab

      convoy status --robot r0 --robot r1 --json     # exit 1 if r0 or r1 is absent
    """
    from convoy_runtime.tools.operator.status import (
        StatusBoard,
        render_table,
        snapshot_json,
        summary_line,
    )

    settings, bus = _connect(config, connect, fleet, "operator-status")
    wanted = list(robot or [])
    console = _console()
    stop = _stop_on_signals()
    try:
        with StatusBoard(bus, settings.fleet) as board:
            if wanted:
                board.wait_for(wanted, timeout_s=wait_s)
            stop.wait(wait_s if not wanted else 0.6)
            if watch and not as_json:
                from rich.live import Live

                with Live(render_table(board.snapshot(), width=console.width),
                          console=console, refresh_per_second=4) as live:
                    while not stop.wait(0.25):
                        live.update(render_table(board.snapshot(), width=console.width,
                                                 title_suffix=" (Ctrl-C to quit)"))
            snap = board.snapshot(include_absent=bool(wanted))
    finally:
        bus.close()
    absent = snap.absent(wanted)
    if as_json:
        out = snapshot_json(snap)
        out["absent"] = absent
        typer.echo(json.dumps(out, indent=2))
    else:
        if not watch:
            console.print(render_table(snap, width=console.width))
        console.print(summary_line(snap))
    if absent:
        fail(f"robot(s) {', '.join(absent)} not present in fleet {settings.fleet!r} "
             f"(no liveliness token): is the agent running and connected to this router?",
             code=1)


# -- record / replay ---------------------------------------------------------------------------


def _with_progress(bus: Any, progress: Any, *, total: float | None, describe: Callable[[Any], str],
                   run: Callable[[Callable[[float, Any], None]], Any], first: str = "") -> Any:
    """What ``run(tick)`` returns, shown on ``progress`` (a transient rich Progress) meanwhile.

    ``tick(done_s, stats)`` moves the bar to ``done_s`` of ``total`` (None: no end) and shows
    ``describe(stats)``; ``first`` is shown until the first tick. The bus is closed at the end,
    and a ConvoyError ends the command (exit code 3).
    """
    try:
        with progress:
            task = progress.add_task(first, total=total)

            def tick(done_s: float, stats: Any) -> None:
                progress.update(task, completed=done_s if total is None else min(done_s, total),
                                description=describe(stats))

            return run(tick)
    except ConvoyError as exc:
        fail(str(exc), code=3)
    finally:
        bus.close()


@app.command(rich_help_panel=OPERATE)
def record(
    path: Annotated[Path | None, typer.Argument(
        help="The MCAP file to write (overwritten); optional with --ros2.")] = None,
    duration: Annotated[
        float | None, typer.Option("--duration", help="Stop after this many seconds.")
    ] = None,
    ros2: Annotated[Path | None, typer.Option(
        "--ros2", help="Also write a ROS 2 bag folder here when the recording stops.")] = None,
    fleet: FleetOpt = None,
    connect: ConnectOpt = None,
    config: ConfigOpt = None,
) -> None:
    """Record every key of the fleet into MCAP (one channel per key, exact payload bytes).

    Ctrl-C stops and closes the file properly. With --ros2 the recording is then written as
    a rosbag2 folder too (as `convoy export ros2`; docs/ros2.md).

    Examples:

      convoy record run.mcap

      convoy record run.mcap --duration 60 --fleet lab --connect tcp/192.168.1.10:7447

      convoy record --ros2 run_bag --duration 60
    """
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    from convoy_runtime.cli.ros2 import RecordBag
    from convoy_runtime.tools.operator.record import format_bytes
    from convoy_runtime.tools.operator.record import record as run_record

    bag = RecordBag(path, ros2)
    path = bag.mcap
    settings, bus = _connect(config, connect, fleet, "operator-record")
    stop = _stop_on_signals()
    console = _console()
    columns: list[Any] = [TextColumn("[bold]recording[/]"), TimeElapsedColumn()]
    if duration is not None:
        columns.append(BarColumn())
    columns.append(TextColumn("{task.description}"))
    stats = _with_progress(
        bus, Progress(*columns, console=console, transient=True), total=duration,
        first="waiting for data",
        describe=lambda stats: (f"{stats.messages:,} messages on {stats.channels} channels, "
                                f"{format_bytes(stats.bytes)}"),
        run=lambda tick: run_record(bus, path, fleet=settings.fleet, stop=stop,
                                    duration_s=duration, on_tick=tick))
    console.print(f"recorded {stats.messages:,} messages on {stats.channels} channels "
                  f"({format_bytes(stats.bytes)}, {stats.duration_s:.1f} s of data, "
                  f"{stats.presence_events} presence events)" + bag.to_mcap)
    if stats.messages == 0:
        fail(f"nothing was published on fleet {settings.fleet!r}: is the fleet running, and "
             "is --fleet right?", code=1)
    bag.finish(console)


@app.command(rich_help_panel=OPERATE)
def replay(
    path: Annotated[Path, typer.Argument(help="An MCAP file written by convoy record.")],
    rate: Annotated[float, typer.Option("--rate", help="Speed factor (2 = twice as fast).")] = 1.0,
    loop: Annotated[bool, typer.Option("--loop", help="Start over at the end, until Ctrl-C.")] = False,
    connect: ConnectOpt = None,
    config: ConfigOpt = None,
) -> None:
    """Put a recording back on the bus (same keys, same bytes, paced by its log times).

    Examples:

      convoy replay run.mcap

      convoy replay run.mcap --rate 2 --loop --connect tcp/127.0.0.1:7448
    """
    from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn

    from convoy_runtime.tools.operator.record import format_bytes, recording_info
    from convoy_runtime.tools.operator.replay import replay as run_replay

    try:
        info = recording_info(path)
    except ConvoyError as exc:
        fail(str(exc))
    _settings, bus = _connect(config, connect, info.fleet, "operator-replay")
    stop = _stop_on_signals()
    console = _console()
    stats = _with_progress(
        bus, Progress(TextColumn("[bold]replaying[/]"), BarColumn(), TimeRemainingColumn(),
                      TextColumn("{task.description}"), console=console, transient=True),
        total=max(info.duration_s, 1e-3),
        describe=lambda stats: f"pass {stats.passes + 1}, {stats.messages:,} messages",
        run=lambda tick: run_replay(bus, path, stop=stop, rate=rate, loop=loop,
                                    on_progress=tick))
    console.print(f"replayed {stats.messages:,} messages ({format_bytes(stats.bytes)}) of "
                  f"{path} in {stats.wall_s:.1f} s at x{rate:g}, {stats.passes} pass(es), "
                  f"pacing within {stats.late_max_s * 1000:.0f} ms")


# -- viz ---------------------------------------------------------------------------------------


@app.command(rich_help_panel=OPERATE)
def viz(
    port: Annotated[int, typer.Option("--port", help="WebSocket port of the viewer.")] = 8765,
    mcap: Annotated[
        Path | None, typer.Option("--mcap", help="Also write the viewer's channels here.")
    ] = None,
    fleet: FleetOpt = None,
    connect: ConnectOpt = None,
    config: ConfigOpt = None,
) -> None:
    """Serve the convoy to Foxglove: robots with trails, gaps, scans, grid, plan and goals.

    In Foxglove: Open connection → Foxglove WebSocket → ws://127.0.0.1:8765, add a 3D panel.

    Examples:

      convoy viz

      convoy viz --port 8766 --mcap view.mcap --fleet lab
    """
    from convoy_runtime.tools.operator.viz import start_viz

    settings, bus = _connect(config, connect, fleet, "operator-viz")
    stop = _stop_on_signals()
    console = _console()
    try:
        served = start_viz(bus, settings.fleet, port=port, mcap_path=mcap)
    except ConvoyError as exc:
        bus.close()
        fail(str(exc), code=3)
    console.print(f"Foxglove WebSocket on ws://127.0.0.1:{served.port} (fleet "
                  f"{settings.fleet!r}); open it in Foxglove, Ctrl-C to stop")
    try:
        with console.status("waiting for the fleet") as spinner:
            while not stop.wait(0.5):
                sent = sum(served.bridge.sent.values())
                spinner.update(f"{served.bridge.robots_seen} robot(s), {sent:,} messages sent")
    finally:
        served.close()
        bus.close()
    console.print(f"viewer stopped: {served.bridge.robots_seen} robot(s) shown, "
                  f"{sum(served.bridge.sent.values()):,} messages sent"
                  + (f", written to {mcap}" if mcap else ""))


# -- report ------------------------------------------------------------------------------------


@app.command(rich_help_panel=OPERATE)
def report(
    path: Annotated[Path, typer.Argument(help="An MCAP file written by convoy record.")],
    out: Annotated[Path, typer.Option("--out", help="Folder for the figures, summary.md and report.html.")],
) -> None:
    """Draw the paper's figures from a recording; write summary.md with per-robot metrics and
    report.html (one self-contained page of figures, tables and links, readable offline).

    Example: convoy report run.mcap --out report/
    """
    from convoy_runtime.tools.report import report_recording

    console = _console()
    try:
        with console.status(f"reading {path}"):
            result = report_recording(path, out)
    except ConvoyError as exc:
        fail(str(exc))
    except ImportError as exc:
        fail(f"{exc.name} is missing: pip install 'convoy-runtime[report,record]'")
    for fig in result.figures:
        console.print(f"  {fig}")
    console.print(f"report of {len(result.order)} robot(s) from {path}: "
                  f"{len(result.figures)} figure(s), {result.summary_path} and "
                  f"{result.html_path} in {out}")


# -- orders ------------------------------------------------------------------------------------


def _order(action_name: str, robots: list[str] | None, fleet: str | None, connect: str | None,
           config: Path | None, reason: str, timeout_s: float) -> None:
    from convoy_runtime.tools.operator.commands import send_order
    from protocols.messages import OperatorAction

    action = OperatorAction(action_name)
    settings, bus = _connect(config, connect, fleet, "operator")
    console = _console()
    try:
        with console.status(f"{action.value}: waiting for the robots to confirm"):
            result = send_order(bus, settings.fleet, action, targets=tuple(robots or ()),
                                reason=reason, timeout_s=timeout_s)
    finally:
        bus.close()
    who = ", ".join(result.confirmed) or "nobody"
    console.print(f"{action.value} sent {result.sends}x on fleet {settings.fleet!r}: "
                  f"confirmed by {who} in {result.elapsed_s:.1f} s")
    if result.absent:
        fail(f"not present: {', '.join(result.absent)} (no liveliness token)", code=1)
    if result.unconfirmed:
        fail(f"no confirmation from {', '.join(result.unconfirmed)} within {timeout_s:g} s: "
             "check `convoy status`", code=1)
    if not result.confirmed:
        fail(f"no robot of fleet {settings.fleet!r} is present: is --fleet right?", code=1)


ReasonOpt = Annotated[str, typer.Option("--reason", help="Why (shown in the robots' logs).")]
TimeoutOpt = Annotated[float, typer.Option("--timeout", help="Seconds to wait for confirmation.")]


@app.command(rich_help_panel=OPERATE)
def estop(
    fleet: FleetOpt = None,
    robot: Annotated[
        list[str] | None, typer.Option("--robot", help="Only this robot (repeatable).")
    ] = None,
    reason: ReasonOpt = "",
    timeout: TimeoutOpt = 3.0,
    connect: ConnectOpt = None,
    config: ConfigOpt = None,
) -> None:
    """Emergency stop: every robot (or --robot) stops at once and stays latched until resume.

    Example: convoy estop --fleet lab
    """
    _order("estop", robot, fleet, connect, config, reason, timeout)


@app.command(rich_help_panel=OPERATE)
def hold(
    robots: Annotated[list[str] | None, typer.Argument(help="Robots to hold (default: all).")] = None,
    fleet: FleetOpt = None,
    reason: ReasonOpt = "",
    timeout: TimeoutOpt = 3.0,
    connect: ConnectOpt = None,
    config: ConfigOpt = None,
) -> None:
    """Controlled stop into HOLD (latched until resume).

    Example: convoy hold r2 r3
    """
    _order("hold", robots, fleet, connect, config, reason, timeout)


@app.command(rich_help_panel=OPERATE)
def resume(
    robots: Annotated[list[str] | None, typer.Argument(help="Robots to resume.")] = None,
    all_robots: Annotated[bool, typer.Option("--all", help="Resume every robot.")] = False,
    fleet: FleetOpt = None,
    reason: ReasonOpt = "",
    timeout: TimeoutOpt = 3.0,
    connect: ConnectOpt = None,
    config: ConfigOpt = None,
) -> None:
    """Clear a latched HOLD or ESTOP.

    Examples:

      convoy resume --all

      convoy resume r2
    """
    if not robots and not all_robots:
        fail("name the robots to resume (convoy resume r1 r2) or pass --all")
    if robots and all_robots:
        fail("give robot ids or --all, not both")
    _order("resume", robots, fleet, connect, config, reason, timeout)


@app.command(rich_help_panel=OPERATE)
def pose(
    robot: Annotated[str, typer.Argument(help="The robot whose pose is set.")],
    xy: Annotated[
        str | None, typer.Option("--xy", help="Where it stands: X,Y in metres (map frame).")
    ] = None,
    yaw: Annotated[
        float | None, typer.Option("--yaw", help="Its heading (rad, counter-clockwise from +x).")
    ] = None,
    start: Annotated[
        bool, typer.Option("--start", help="It stands at its configured initial pose.")
    ] = False,
    fleet: FleetOpt = None,
    reason: ReasonOpt = "",
    timeout: TimeoutOpt = 3.0,
    connect: ConnectOpt = None,
    config: ConfigOpt = None,
) -> None:
    """Tell a standing robot where it is (clears its pose:unknown; a moving robot ignores it).

    A restarted agent that cannot trust its last stored pose waits in READY with the fault
    pose:unknown until this is done (docs/safety.md).

    Examples:

      convoy pose r2 --xy 1.25,-0.4 --yaw 1.5708

      convoy pose r2 --start
    """
    import math

    from convoy_runtime.tools.operator.commands import send_pose
    from protocols.geometry import wrap_angle
    from protocols.messages import POSITION_LIMIT_M, Pose2D

    if start == (xy is not None):
        fail("give --xy X,Y and --yaw YAW, or --start (not both)")
    given = None
    if xy is not None:
        if yaw is None:
            fail("--xy needs --yaw (the heading in radians)")
        try:
            x_text, y_text = xy.split(",")
            x_m, y_m = float(x_text), float(y_text)
        except ValueError:
            fail(f"--xy {xy!r} is not X,Y in metres (e.g. --xy 1.25,-0.4)")
        if not all(math.isfinite(v) for v in (x_m, y_m, yaw)):
            fail("--xy and --yaw must be finite numbers")
        if max(abs(x_m), abs(y_m)) > POSITION_LIMIT_M:
            fail(f"--xy {xy!r} is more than {POSITION_LIMIT_M:g} m from the map's origin")
        given = Pose2D(x_m=x_m, y_m=y_m, yaw_rad=wrap_angle(yaw))
    elif yaw is not None:
        fail("--yaw goes with --xy")
    settings, bus = _connect(config, connect, fleet, "operator")
    console = _console()
    try:
        with console.status(f"pose: waiting for {robot} to confirm"):
            result = send_pose(bus, settings.fleet, robot, given, reason=reason,
                               timeout_s=timeout)
    finally:
        bus.close()
    where = "its configured initial pose" if given is None else (
        f"({given.x_m:g}, {given.y_m:g}, {given.yaw_rad:.4g} rad)")
    if result.confirmed:
        console.print(f"pose of {robot} set to {where} on fleet {settings.fleet!r} "
                      f"(sent {result.sends}x, {result.elapsed_s:.1f} s)")
        return
    if not result.present:
        fail(f"{robot} is not present on fleet {settings.fleet!r} (no liveliness token)", code=1)
    fail(f"{robot} did not confirm its pose within {timeout:g} s (state {result.state}, faults "
         f"{list(result.faults)}): a moving robot ignores it; hold it first", code=1)


@app.command(rich_help_panel=OPERATE)
def goal(
    names: Annotated[list[str] | None, typer.Argument(help="Goal names, in order.")] = None,
    goals_file: Annotated[
        str, typer.Option("--goals-file", help="A goals TOML or world map with [[goal]] tables, "
                          "or a shipped map name.")
    ] = "room",
    xy: Annotated[
        list[str] | None, typer.Option("--xy", help="A goal as X,Y in metres (repeatable).")
    ] = None,
    tolerance: Annotated[float, typer.Option(help="Tolerance of --xy goals (m).")] = 0.2,
    timeout: TimeoutOpt = 3.0,
    fleet: FleetOpt = None,
    connect: ConnectOpt = None,
    config: ConfigOpt = None,
) -> None:
    """Send the leader's goals to the offboard planner (a new list replaces the old one).

    Examples:

      convoy goal A B C D                      # names from the shipped 'room' map

      convoy goal A B --goals-file lab-goals.toml

      convoy goal --xy 1.0,2.0 --xy 3.5,0.5
    """
    from convoy_runtime.tools.operator.commands import goals_by_name, goals_from_xy, send_goals

    if bool(names) == bool(xy):
        fail("give goal names (convoy goal A B) or --xy X,Y points, one of the two")
    try:
        goals = goals_by_name(list(names or []), goals_file) if names else goals_from_xy(
            list(xy or []), tolerance_m=tolerance)
    except ConvoyError as exc:
        fail(str(exc))
    settings, bus = _connect(config, connect, fleet, "operator")
    console = _console()
    listed = ", ".join(f"{g.name} ({g.x_m:.2f}, {g.y_m:.2f})" for g in goals.goals)
    try:
        with console.status("waiting for the planner"):
            result = send_goals(bus, settings.fleet, goals, timeout_s=timeout)
    finally:
        bus.close()
    if result.accepted:
        console.print(f"goals {listed} taken by the planner (first goal {result.state})")
        return
    if result.state is not None:
        fail(f"the planner reports goal {goals.goals[0].name} {result.state}: "
             f"{result.reason or 'no reason given'}", code=1)
    if not result.offboard_present:
        fail(f"no offboard service is present in fleet {settings.fleet!r} (offboard/alive): "
             "start `convoy offboard` and send the goals again", code=1)
    fail(f"the planner did not answer within {timeout:g} s (sent {result.sends}x)", code=1)
