"""Topology commands: ``convoy join / leave / split / merge / topology show|serve`` and
``convoy bench topology``.

An operation is checked locally first, on the topology the command reads from the bus, with
the manager's own state machine (:class:`convoy_runtime.engine.topology.TopologyCore`): an operation
that does not apply fails at once with the reason. Otherwise the command publishes a
:class:`TopologyRequest` to ``topology/request`` and waits until the authority publishes the
columns it predicted (exit 1 if it does not within ``--timeout``).
"""

from __future__ import annotations

import threading
import time
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer

from convoy_runtime.cli.app import OPERATE, RUN, app, bench_app, fail, setup_logging
from convoy_runtime.engine.errors import ConvoyError

if TYPE_CHECKING:
    from protocols.messages import ConvoyTopology, TopologyRequest

topology_app = typer.Typer(help="Show the convoy topology, or serve as its authority.",
                           no_args_is_help=True)
app.add_typer(topology_app, name="topology", rich_help_panel=OPERATE)

ConnectOpt = Annotated[
    str | None, typer.Option("--connect", help="Router endpoint (default tcp/127.0.0.1:7447).")
]
ConfigOpt = Annotated[
    Path | None, typer.Option("--config", help="A ProcessSettings TOML (fleet, [zenoh]).")
]
FleetOpt = Annotated[
    str | None, typer.Option("--fleet", help="Fleet id (default: the config's, else 'demo').")
]
TimeoutOpt = Annotated[
    float, typer.Option("--timeout", help="Seconds to wait for the authority's new topology.")
]


def _bus(config: Path | None, connect: str | None, fleet: str | None) -> tuple[str, Any]:
    from convoy_runtime.tools.operator import load_operator_settings, open_operator_bus

    setup_logging("WARNING")
    try:
        settings = load_operator_settings(config, connect, fleet)
        return settings.fleet, open_operator_bus(settings, node_id="convoy-topology")
    except ConvoyError as exc:
        fail(str(exc), code=3)


def read_topology(bus: Any, fleet: str, *, timeout_s: float) -> ConvoyTopology | None:
    """The newest topology published within ``timeout_s`` (the authority sends it at 1 Hz)."""
    from protocols.keys import fleet_key
    from protocols.messages import ConvoyTopology

    channel = bus.subscribe_latest(fleet_key(fleet, "topology"), ConvoyTopology)
    try:
        channel.wait(timeout_s)
        got = channel.get()
        return None if got is None else got.msg
    finally:
        channel.close()


def request_and_wait(bus: Any, fleet: str, req: TopologyRequest, *, timeout_s: float
                     ) -> ConvoyTopology:
    """Check ``req`` on the current topology, send it, wait for the predicted columns.

    Raises:
        TopologyError: no topology on the bus, the operation does not apply, or the authority
            did not publish the result within ``timeout_s``.
    """
    from convoy_runtime.engine.topology import TopologyCore, TopologyError
    from protocols.keys import fleet_key
    from protocols.messages import ConvoyTopology

    current = read_topology(bus, fleet, timeout_s=min(timeout_s, 3.0))
    if current is None:
        raise TopologyError("no topology on the bus: is an authority running "
                            "(convoy topology serve, convoy demo)?")
    core = TopologyCore.from_topology(current)
    core.apply(req)  # raises with the reason when it does not apply
    expected = {c.convoy_id: c.robots for c in core.snapshot().columns}
    channel = bus.subscribe_latest(fleet_key(fleet, "topology"), ConvoyTopology)
    try:
        bus.publish(fleet_key(fleet, "topology/request"), req)
        deadline = time.monotonic() + timeout_s
        since = None
        while time.monotonic() < deadline:
            since = channel.wait(max(0.0, deadline - time.monotonic()), since=since)
            got = channel.get()
            if got is None or got.msg.version <= current.version:
                continue
            if {c.convoy_id: c.robots for c in got.msg.columns} == expected:
                return got.msg
        raise TopologyError(f"the authority did not publish the {req.op.value} within "
                            f"{timeout_s:g} s (see its log)")
    finally:
        channel.close()


def _columns_text(topo: ConvoyTopology) -> str:
    parts = []
    for column in topo.columns:
        robots = " → ".join(
            f"{r}({m.value})" if (m := topo.mode_of(r)) is not None else r for r in column.robots
        )
        parts.append(f"{column.convoy_id}: {robots}")
    return f"v{topo.version}  " + "  |  ".join(parts)


def _run(req_fn: Any, config: Path | None, connect: str | None, fleet: str | None,
         timeout_s: float) -> None:
    from convoy_runtime.engine.topology import TopologyError

    fleet_id, bus = _bus(config, connect, fleet)
    try:
        req = req_fn()
        topo = request_and_wait(bus, fleet_id, req, timeout_s=timeout_s)
    except TopologyError as exc:
        fail(str(exc), code=1)
    finally:
        bus.close()
    typer.echo(_columns_text(topo))


def _req(**kwargs: Any) -> TopologyRequest:
    from protocols.messages import TopologyRequest

    return TopologyRequest(sender="convoy-topology", **kwargs)


@app.command(rich_help_panel=OPERATE)
def join(
    robot: Annotated[str, typer.Argument(help="The robot that joins (already in the world).")],
    after: Annotated[
        str | None, typer.Option("--after", help="Join behind this robot (default: the tail).")
    ] = None,
    fleet: FleetOpt = None, connect: ConnectOpt = None, config: ConfigOpt = None,
    timeout: TimeoutOpt = 5.0,
) -> None:
    """A robot drives onto the path behind the tail (or --after ROBOT) and follows.

    Example: convoy join r2   |   convoy join r5 --after r1
    """
    from protocols.messages import TopologyOp

    _run(lambda: _req(op=TopologyOp.JOIN, robot=robot, after=after), config, connect, fleet,
         timeout)


@app.command(rich_help_panel=OPERATE)
def leave(
    robot: Annotated[str, typer.Argument(help="The robot that leaves.")],
    clear: Annotated[
        bool, typer.Option("--clear", help="Pull out of the lane (else stop in it: tail only).")
    ] = False,
    fleet: FleetOpt = None, connect: ConnectOpt = None, config: ConfigOpt = None,
    timeout: TimeoutOpt = 5.0,
) -> None:
    """A robot leaves its convoy; the robot behind it closes the gap to its predecessor.

    Example: convoy leave r2 --clear
    """
    from protocols.messages import TopologyOp

    _run(lambda: _req(op=TopologyOp.LEAVE, robot=robot, clear=clear), config, connect, fleet,
         timeout)


@app.command(rich_help_panel=OPERATE)
def split(
    robot: Annotated[str, typer.Argument(help="The column breaks in front of this robot.")],
    fleet: FleetOpt = None, connect: ConnectOpt = None, config: ConfigOpt = None,
    timeout: TimeoutOpt = 5.0,
) -> None:
    """Break the column in front of ROBOT, which leads a new convoy (id printed).

    Example: convoy split r3
    """
    from protocols.messages import TopologyOp

    _run(lambda: _req(op=TopologyOp.SPLIT, robot=robot), config, connect, fleet, timeout)


@app.command(rich_help_panel=OPERATE)
def merge(
    convoy_b: Annotated[str, typer.Argument(help="The convoy that goes behind.")],
    behind: Annotated[str, typer.Option("--behind", help="The convoy it goes behind.")],
    fleet: FleetOpt = None, connect: ConnectOpt = None, config: ConfigOpt = None,
    timeout: TimeoutOpt = 5.0,
) -> None:
    """CONVOY_B's leader catches up with the tail of the --behind convoy and follows it.

    Example: convoy merge main-2 --behind main
    """
    from protocols.messages import TopologyOp

    _run(lambda: _req(op=TopologyOp.MERGE, convoy=convoy_b, behind=behind), config, connect,
         fleet, timeout)


@topology_app.command("confirm")
def topology_confirm(
    robot: Annotated[str, typer.Argument(help="The lost robot whose re-targeting to apply.")],
    fleet: FleetOpt = None, connect: ConnectOpt = None, config: ConfigOpt = None,
    timeout: TimeoutOpt = 5.0,
) -> None:
    """Confirm the re-targeting the authority proposed around a lost (HOLD) robot.

    Example: convoy topology confirm r2
    """
    from protocols.messages import TopologyOp

    _run(lambda: _req(op=TopologyOp.CONFIRM, robot=robot), config, connect, fleet, timeout)


@topology_app.command("show")
def topology_show(
    fleet: FleetOpt = None, connect: ConnectOpt = None, config: ConfigOpt = None,
    wait: Annotated[float, typer.Option("--wait", help="Seconds to wait for a topology.")] = 2.5,
    as_json: Annotated[bool, typer.Option("--json", help="Print the topology as JSON.")] = False,
) -> None:
    """Print the current topology: version, columns, each robot's state.

    Example: convoy topology show --json
    """
    fleet_id, bus = _bus(config, connect, fleet)
    try:
        topo = read_topology(bus, fleet_id, timeout_s=wait)
    finally:
        bus.close()
    if topo is None:
        fail(f"no topology on fleet {fleet_id!r} within {wait:g} s "
             "(robots keep their last one; start an authority: convoy topology serve)", code=1)
    typer.echo(topo.model_dump_json(indent=2) if as_json else _columns_text(topo))


@topology_app.command("serve", rich_help_panel=RUN)
def topology_serve(
    robots: Annotated[
        str, typer.Option("--robots", help="The initial column, leader first: r0,r1,r2.")
    ] = "",
    convoy: Annotated[str, typer.Option(help="Convoy id of the initial column.")] = "main",
    auto_confirm: Annotated[
        bool, typer.Option(help="Re-target around a lost robot without the operator.")
    ] = False,
    fleet: FleetOpt = None, connect: ConnectOpt = None, config: ConfigOpt = None,
) -> None:
    """Be the fleet's topology authority until Ctrl-C (a newer topology on the bus is adopted).

    Example: convoy topology serve --robots r0,r1,r2,r3 --connect tcp/192.168.1.10:7447
    """
    from convoy_runtime.engine.proc import install_stop_signals
    from convoy_runtime.engine.topology import TopologyManager

    fleet_id, bus = _bus(config, connect, fleet)
    setup_logging("INFO")
    ids = [r.strip() for r in robots.split(",") if r.strip()]
    stop = threading.Event()
    install_stop_signals(stop)
    manager = TopologyManager(bus, fleet_id, columns={convoy: ids} if ids else {},
                              auto_confirm=auto_confirm)
    try:
        manager.start()
        typer.echo(_columns_text(manager.topology()))
        while not stop.wait(0.5):
            pass
    finally:
        manager.close()
        bus.close()


@bench_app.command("topology")
def bench_topology(
    scenario: Annotated[
        str, typer.Option(help="join-tail, leave-middle, split, merge, or all.")
    ] = "all",
    as_json: Annotated[bool, typer.Option("--json", help="Print JSON.")] = False,
) -> None:
    """Topology changes in lockstep: re-form time, cross-track, gaps, acceleration.

    Example: convoy bench topology --scenario leave-middle --json
    """
    from convoy_runtime.tools.bench.topology import main as topology_main

    try:
        results = topology_main(scenario, as_json=as_json)
    except ConvoyError as exc:
        fail(str(exc))
    if not all(c["pass"] for r in results for c in r["checks"]):
        raise typer.Exit(1)


__all__ = ["read_topology", "request_and_wait"]
