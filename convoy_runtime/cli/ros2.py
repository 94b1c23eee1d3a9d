"""ROS 2 commands: ``convoy export ros2`` (a recording as a rosbag2 folder) and
``convoy ros2-bridge`` (the live fleet on rmw_zenoh's key space); ``convoy record --ros2``
(:mod:`convoy_runtime.cli.operate`) uses :class:`RecordBag` from here. Implementations:
:mod:`convoy_runtime.tools.operator.ros2`; the user's guide is ``docs/ros2.md``."""

from __future__ import annotations

import shutil
import tempfile
from pathlib import Path
from typing import Annotated, Any

import typer

from convoy_runtime.cli.app import OPERATE, app, fail
from convoy_runtime.engine.errors import ConvoyError

export_app = typer.Typer(help="Convert a recording for other tools.", no_args_is_help=True)
app.add_typer(export_app, name="export", rich_help_panel=OPERATE)

ROS2_MISSING = "the ROS 2 tools need the ros2 extra: pip install 'convoy-runtime[ros2]'"

DistroOpt = Annotated[str, typer.Option(
    "--distro", help="ROS 2 distribution of the message definitions: humble or jazzy.")]
StampsOpt = Annotated[str, typer.Option(
    "--stamps", help="mapped: each robot's stamps on this machine's clock; robot: as sent.")]


def print_bag(console: Any, stats: Any, source: Path | None = None) -> None:
    """The topics of a written bag, then one summary line."""
    for topic, count in sorted(stats.per_topic.items()):
        console.print(f"  {topic:<40} {count:>7,}")
    origin = f" from {source}" if source is not None else ""
    console.print(f"wrote {stats.messages:,} ROS 2 messages on {len(stats.per_topic)} topics"
                  f"{origin} to {stats.path}/ (metadata.yaml + MCAP, cdr)"
                  + (f"; {stats.skipped} undecodable payload(s) left out" if stats.skipped
                     else ""))


def export_bag(recording: Path, out: Path, distro: str, stamps: str) -> Any:
    """Run the export with the CLI's error handling (exit 2 on bad input)."""
    try:
        from convoy_runtime.tools.operator.ros2.bag import export_ros2
    except ImportError:
        fail(ROS2_MISSING)
    if stamps not in ("mapped", "robot"):
        fail(f"--stamps must be mapped or robot, not {stamps!r}")
    try:
        return export_ros2(recording, out, distro=distro, stamps=stamps)  # type: ignore[arg-type]
    except ImportError:
        fail(ROS2_MISSING)
    except (ConvoyError, ValueError) as exc:
        fail(str(exc))


class RecordBag:
    """``convoy record``'s ``--ros2``: checked before recording, the bag written after it.

    Without an MCAP path the recording goes to a temporary file, removed once the bag is
    written (kept next to the bag, as ``<bag>.mcap``, when the bag cannot be written).
    """

    def __init__(self, mcap: Path | None, bag: Path | None) -> None:
        if mcap is None and bag is None:
            fail("give the MCAP file to write, or --ros2 FOLDER for a ROS 2 bag")
        self.bag = bag
        if bag is not None:
            if bag.exists():
                fail(f"{bag} exists already: a bag is written into a new folder")
            try:  # before recording, not after it
                import numpy  # noqa: F401
                import rosbags  # noqa: F401

                import convoy_runtime.tools.operator.ros2.bag  # noqa: F401
            except ImportError:
                fail(ROS2_MISSING)
        self._scratch: tempfile.TemporaryDirectory[str] | None = None
        if mcap is None:
            self._scratch = tempfile.TemporaryDirectory(prefix="convoy-record-")
            mcap = Path(self._scratch.name) / "run.mcap"
        self.mcap: Path = mcap

    @property
    def to_mcap(self) -> str:
        """`` to <mcap>`` for the summary line, empty for a temporary file."""
        return "" if self._scratch is not None else f" to {self.mcap}"

    def finish(self, console: Any) -> None:
        """Write the bag (if asked for) from the finished recording."""
        if self.bag is None:
            return
        try:
            print_bag(console, export_bag(self.mcap, self.bag, "jazzy", "mapped"))
        except typer.Exit:
            if self._scratch is not None:  # keep what was recorded
                kept = self.bag.with_name(self.bag.name + ".mcap")
                if not kept.exists():
                    shutil.move(self.mcap, kept)
                    console.print(f"the recording is kept in {kept}")
            raise
        finally:
            if self._scratch is not None:
                self._scratch.cleanup()


@export_app.command("ros2")
def export_ros2_command(
    recording: Annotated[Path, typer.Argument(help="An MCAP file written by convoy record.")],
    out: Annotated[Path, typer.Argument(help="The rosbag2 folder to create (must not exist).")],
    distro: DistroOpt = "jazzy",
    stamps: StampsOpt = "mapped",
) -> None:
    """Write a recording as a ROS 2 bag: tf, odometry, pose, path, scans, camera and
    diagnostics per robot, the map and the plan (docs/ros2.md).

    Examples:

      convoy export ros2 run.mcap run_bag

      convoy export ros2 run.mcap run_bag --distro humble --stamps robot

      ros2 bag info run_bag    (on a ROS 2 machine)
    """
    from rich.console import Console

    console = Console(highlight=False, soft_wrap=True)
    stats = export_bag(recording, out, distro, stamps)
    print_bag(console, stats, recording)


@app.command("ros2-bridge", rich_help_panel=OPERATE)
def ros2_bridge(
    domain: Annotated[int, typer.Option(
        "--domain", help="ROS_DOMAIN_ID of the ROS 2 side (0..232).")] = 0,
    ros_connect: Annotated[str | None, typer.Option(
        "--ros-connect", help="The rmw_zenoh router (default: the fleet's router).")] = None,
    node: Annotated[str, typer.Option("--node", help="ROS 2 node name of the bridge.")] = (
        "convoy_bridge"),
    fleet: Annotated[str | None, typer.Option(
        "--fleet", help="Fleet id (default: the config's, else 'demo').")] = None,
    connect: Annotated[str | None, typer.Option(
        "--connect", help="Router endpoint (default tcp/127.0.0.1:7447).")] = None,
    config: Annotated[Path | None, typer.Option(
        "--config", help="A ProcessSettings TOML (fleet, [zenoh]).")] = None,
) -> None:
    """Publish the live fleet to ROS 2 over rmw_zenoh: the topics of `convoy export ros2`,
    with rmw_zenoh's key expressions, liveliness tokens and attachments (docs/ros2.md says
    what is verified without a ROS 2 install).

    Examples:

      convoy ros2-bridge

      convoy ros2-bridge --domain 3 --ros-connect tcp/127.0.0.1:7448 --fleet lab

      ros2 topic echo /r1/odom    (on the ROS 2 machine, RMW_IMPLEMENTATION=rmw_zenoh_cpp)
    """
    from rich.console import Console

    from convoy_runtime.cli.app import connect_operator as _connect
    from convoy_runtime.cli.app import stop_on_signals as _stop_on_signals

    try:
        from convoy_runtime.tools.operator.ros2.bridge import Ros2Bridge
    except ImportError:
        fail(ROS2_MISSING)
    from convoy_runtime.tools.operator.ros2.bridge import check_node_name
    from convoy_runtime.tools.operator.ros2.rmw_zenoh import check_domain

    try:
        check_domain(domain)
        check_node_name(node)
    except ValueError as exc:
        fail(str(exc))
    console = Console(highlight=False, soft_wrap=True)
    settings, bus = _connect(config, connect, fleet, "operator-ros2-bridge")
    ros_bus = None
    try:
        if ros_connect is not None:
            # A second client session, on the ROS side's router (same settings otherwise).
            from convoy_runtime.tools.operator import open_operator_bus

            ros_zenoh = settings.zenoh.model_copy(update={"connect": [ros_connect]})
            try:
                ros_bus = open_operator_bus(settings.model_copy(update={"zenoh": ros_zenoh}),
                                            node_id="operator-ros2-bridge-ros")
            except ConvoyError:
                raise ConvoyError(
                    f"no ROS 2 router at {ros_connect}: start one there (`ros2 run "
                    "rmw_zenoh_cpp rmw_zenohd`) or correct --ros-connect") from None
        bridge = Ros2Bridge(bus, settings.fleet,
                            session=(ros_bus or bus).session, domain=domain, node=node)
    except (ConvoyError, ValueError) as exc:
        if ros_bus is not None:
            ros_bus.close()
        bus.close()
        fail(str(exc), code=3 if isinstance(exc, ConvoyError) else 2)
    stop = _stop_on_signals()
    console.print(f"bridging fleet {settings.fleet!r} to ROS 2 domain {domain} as node /{node} "
                  f"(rmw_zenoh keys, zid {bridge.zid}); Ctrl-C to stop")
    try:
        bridge.start()
        with console.status("waiting for the fleet") as spinner:
            while not stop.wait(0.5):
                spinner.update(f"{len(bridge.publishers)} topic(s), "
                               f"{sum(bridge.sent.values()):,} messages published")
    finally:
        bridge.close()
        if ros_bus is not None:
            ros_bus.close()
        bus.close()
    console.print(f"bridge stopped: {sum(bridge.sent.values()):,} messages on "
                  f"{len(bridge.sent)} topic(s)")
