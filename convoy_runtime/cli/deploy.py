"""Deployment commands: ``convoy bundle`` and ``convoy health``.

``bundle`` builds the offline wheelhouse for the robots (:mod:`convoy_runtime.tools.bundle`).
``health`` is the container healthcheck: it looks for liveliness tokens through the router and
for listening TCP ports without ever connecting to them (a connection to a virtual Arduino's
port would take it over and reset it).
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from convoy_runtime.cli.app import SETUP, app, fail
from convoy_runtime.engine.errors import ConvoyError


@app.command(rich_help_panel=SETUP)
def bundle(
    platform: Annotated[
        str, typer.Option(help="The robot's platform: linux_armv7l (Pi 2B) or linux_aarch64.")
    ],
    out: Annotated[Path, typer.Option(help="The bundle folder to write.")],
    python: Annotated[str, typer.Option(help="The robot's CPython version.")] = "3.11",
    source: Annotated[
        Path | None, typer.Option(help="The project's source tree (default: this checkout).")
    ] = None,
) -> None:
    """Build an offline wheelhouse for the robots: wheels, config template, deploy files.

    Needs PyPI (pip download for the target platform). Copy the folder to the robot and run
    ``sudo ./deploy/install.sh`` there.

    Example: convoy bundle --platform linux_armv7l --out convoy-pi
    """
    from convoy_runtime.tools.bundle import build_bundle

    try:
        result = build_bundle(out, platform=platform, python=python, source=source,
                              echo=typer.echo)
    except ConvoyError as exc:
        fail(str(exc), code=1)
    typer.echo(result.summary())


def _listening_ports() -> set[int]:
    """TCP ports in LISTEN state in this network namespace (from /proc, no connection)."""
    ports: set[int] = set()
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        try:
            lines = Path(table).read_text().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            fields = line.split()
            if len(fields) > 3 and fields[3] == "0A":  # 0A: TCP_LISTEN
                ports.add(int(fields[1].rsplit(":", 1)[1], 16))
    return ports


@app.command(rich_help_panel=SETUP)
def health(
    alive: Annotated[
        list[str] | None,
        typer.Option(help="A robot id, or 'world' / 'offboard', whose liveliness token must be "
                     "present (repeatable; asks the router of CONVOY_ZENOH__CONNECT / --config)."),
    ] = None,
    listening: Annotated[
        list[int] | None,
        typer.Option(help="A TCP port that must be listening here (repeatable; never connects)."),
    ] = None,
    config: Annotated[
        Path | None, typer.Option(help="A TOML file with fleet and [zenoh] (or use CONVOY_ env).")
    ] = None,
    timeout_s: Annotated[float, typer.Option(help="How long to wait for the router.")] = 3.0,
) -> None:
    """Healthcheck for containers and scripts: exit 0 if everything asked for is there, else 1.

    Examples:

      convoy health --alive r1

      convoy health --alive world --listening 7101

      convoy health --alive offboard
    """
    missing: list[str] = []
    if listening:
        open_ports = _listening_ports()
        missing += [f"port {p} not listening" for p in listening if p not in open_ports]
    if alive:
        from convoy_runtime.engine.bus.zenoh_bus import ZenohBus
        from convoy_runtime.engine.config import ProcessSettings, load_settings
        from protocols.keys import fleet_key, fleet_wildcard, robot_key

        try:
            settings = load_settings(ProcessSettings, config)
            # The world and the offboard service are fleet-wide nodes: their tokens are fleet
            # keys (their names are reserved, never robot ids).
            keys = [fleet_key(settings.fleet, f"{name}/alive") if name in ("world", "offboard")
                    else robot_key(settings.fleet, name, "alive") for name in alive]
            zenoh_settings = settings.zenoh.model_copy(update={
                "connect_timeout_ms": int(timeout_s * 1000), "exit_on_connect_failure": True})
            bus = ZenohBus(zenoh_settings, node_id="health")
        except ConvoyError as exc:
            fail(str(exc), code=1)
        try:
            present = set(bus.present(fleet_wildcard(settings.fleet), timeout_s=timeout_s))
        finally:
            bus.close()
        missing += [f"{key} absent" for key in keys if key not in present]
    if missing:
        fail("; ".join(missing), code=1)
    typer.echo("healthy")
