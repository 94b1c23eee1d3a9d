"""The ``convoy`` command line: the setup and run commands, and the entry point.

Each command imports what it needs inside its body, so ``convoy --help`` and the robot-side
commands start fast and never load numpy. The other commands live in one module per topic and
are put on the application by the imports at the end of this module.
"""

from __future__ import annotations

import json
import threading
from pathlib import Path
from typing import Annotated, Any

import typer

from convoy_runtime import __version__
from convoy_runtime.cli.app import RUN, SETUP, app, config_app, fail, setup_logging
from convoy_runtime.engine.errors import ConvoyError

# ------------------------------------------------------------------------------------------
# Setup
# ------------------------------------------------------------------------------------------

_ROLES = ("leader", "follower", "router", "world", "offboard")


def _settings_class(role: str) -> type[Any]:
    from convoy_runtime.engine import config

    if role in ("leader", "follower"):
        return config.AgentSettings
    if role == "router":
        return config.RouterSettings
    if role == "world":
        from convoy_runtime.tools.sim.world_config import WorldSettings

        return WorldSettings
    if role == "offboard":
        from offboard.settings import OffboardSettings

        return OffboardSettings
    fail(f"unknown role {role!r}; choose one of {', '.join(_ROLES)}")


def _guess_role(path: Path) -> str:
    import tomllib

    try:
        data = tomllib.loads(path.read_text())
    except (OSError, tomllib.TOMLDecodeError):
        return "follower"  # load_settings reports the real problem
    if "robot_id" in data or "role" in data:
        return str(data.get("role", "follower"))
    if "robots" in data or "map_file" in data:
        return "world"
    if "mapper" in data or "planner" in data:
        return "offboard"
    return "router" if data.get("zenoh", {}).get("mode") == "router" else "follower"


@config_app.command("check")
def config_check(
    file: Annotated[Path, typer.Argument(help="The TOML file to check.")],
    role: Annotated[
        str | None, typer.Option(help=f"Which process reads it: {', '.join(_ROLES)} (default: guessed).")
    ] = None,
) -> None:
    """Validate a config file (and the CONVOY_ environment) as the process would.

    Examples:

      convoy config dump --role follower > r1.toml && convoy config check r1.toml

      convoy config check /etc/convoy/robot.toml   # on a robot, after install.sh
    """
    from convoy_runtime.engine.config import load_settings

    chosen = role or _guess_role(file)
    try:
        settings = load_settings(_settings_class(chosen), file)
    except ConvoyError as exc:
        fail(str(exc))
    typer.echo(f"{file}: valid {chosen} config (fleet {settings.fleet!r})")


@config_app.command("dump")
def config_dump(
    role: Annotated[str, typer.Option(help=f"One of: {', '.join(_ROLES)}.")] = "follower",
) -> None:
    """Print a commented default config file for a role.

    Example: convoy config dump --role leader > r0.toml
    """
    from convoy_runtime.engine.config import dump_default_toml

    overrides: dict[str, object] = {}
    if role == "leader":
        overrides = {"role": "leader", "robot_id": "r0"}
    elif role == "follower":
        overrides = {"role": "follower", "robot_id": "r1"}
    elif role == "world":
        overrides = {"map_file": "lab", "robots": [
            {"id": "r0", "x_m": 3.0, "y_m": 1.0, "arduino_port": 7101},
            {"id": "r1", "x_m": 2.55, "y_m": 1.0, "arduino_port": 7102},
        ]}
    cls = _settings_class(role)
    header = (
        f"convoy-runtime {__version__}: {role} configuration.\n"
        "Every key can be overridden by an environment variable: CONVOY_<SECTION>__<KEY>,\n"
        "e.g. CONVOY_ZENOH__CONNECT='[\"tcp/192.168.1.10:7447\"]'."
    )
    typer.echo(dump_default_toml(cls, header=header, overrides=overrides), nl=False)


@app.command(rich_help_panel=SETUP)
def doctor(
    endpoint: Annotated[
        str | None, typer.Option(help="A Zenoh endpoint to try, e.g. tcp/192.168.1.10:7447.")
    ] = None,
    timeout_s: Annotated[float, typer.Option(help="How long to wait for the endpoint.")] = 3.0,
    as_json: Annotated[bool, typer.Option("--json", help="Print one JSON object.")] = False,
    config: Annotated[
        Path | None, typer.Option(help="A robot config to check (default: /etc/convoy/robot.toml "
                                       "if it exists).")
    ] = None,
) -> None:
    """Check this machine: versions, Python, serial ports, and a router's reachability.

    On a robot (/etc/convoy/robot.toml, or --config) the config must load and its serial
    devices must exist; it exits 1 if something needed is missing.

    Example: convoy doctor --endpoint tcp/192.168.1.10:7447
    """
    from convoy_runtime.tools.doctor import run_doctor

    report = run_doctor(endpoint=endpoint, timeout_s=timeout_s, config=config)
    if as_json:
        typer.echo(json.dumps(report, indent=2))
    else:
        from convoy_runtime.tools.doctor import print_doctor

        print_doctor(report)
    if not report["ok"]:
        raise typer.Exit(1)


# ------------------------------------------------------------------------------------------
# Run
# ------------------------------------------------------------------------------------------


@app.command(rich_help_panel=RUN)
def router(
    listen: Annotated[
        list[str] | None,
        typer.Option(help="Endpoint to listen on (repeatable). Default: tcp/127.0.0.1:7447."),
    ] = None,
    config: Annotated[Path | None, typer.Option(help="A router TOML file.")] = None,
) -> None:
    """Run a Zenoh router from the Python package (no separate zenohd needed).

    Example: convoy router --listen tcp/0.0.0.0:7447
    """
    from convoy_runtime.engine.config import RouterSettings, load_settings
    from convoy_runtime.tools.router import run_router

    try:
        settings = load_settings(RouterSettings, config)
        if listen:
            settings = settings.model_copy(
                update={"zenoh": settings.zenoh.model_copy(update={"listen": list(listen)})}
            )
        setup_logging(settings.log_level)
        stop = threading.Event()
        from convoy_runtime.engine.proc import install_stop_signals

        install_stop_signals(stop)
        run_router(settings, stop=stop)
    except ConvoyError as exc:
        fail(str(exc))


# One module per topic; importing it puts its commands on the application.
from convoy_runtime.cli import (  # noqa: E402
    commands,
    deploy,
    faults,
    firmware,
    mapping,
    offboard,
    operate,
    ros2,
    security,
    topology,
)

_COMMAND_MODULES = (
    commands, security, deploy, operate, faults, firmware, mapping, offboard, topology, ros2,
)


def main() -> None:
    """Console-script entry point."""
    app()


if __name__ == "__main__":
    main()
