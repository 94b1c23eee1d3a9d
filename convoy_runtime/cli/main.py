"""The ``convoy`` command line.

Each command imports what it needs inside its body, so ``convoy --help`` and the robot-side
commands start fast and never load numpy.
"""

from __future__ import annotations

import json
import logging
import sys
import threading
from pathlib import Path
from typing import Annotated, Any, NoReturn

import typer

from convoy_runtime import __version__
from convoy_runtime.engine.errors import ConvoyError

app = typer.Typer(
    name="convoy",
    help=(
        "Run a convoy of small robots over Zenoh: agents on the robots, a router and the "
        "offboard mapper on a laptop, or the whole fleet simulated on one machine.\n\n"
        "Start here:\n\n"
        "  convoy demo                      # router + world + leader + 4 followers, live\n\n"
        "  convoy router --listen tcp/0.0.0.0:7447\n\n"
        "  convoy agent --config r1.toml    # on a robot\n\n"
        "  convoy config dump --role follower > r1.toml"
    ),
    no_args_is_help=True,
    rich_markup_mode="rich",
    pretty_exceptions_enable=False,
    context_settings={"help_option_names": ["-h", "--help"]},
)
config_app = typer.Typer(help="Check and write config files.", no_args_is_help=True)
bench_app = typer.Typer(help="Benchmarks that print figures (JSON with --json).",
                        no_args_is_help=True)
app.add_typer(config_app, name="config", rich_help_panel="Setup")
app.add_typer(bench_app, name="bench", rich_help_panel="Benchmarks")

RUN = "Run"
SETUP = "Setup"
OPERATE = "Operate"


def fail(message: str, *, code: int = 2) -> NoReturn:
    """Print ``message`` as an error on stderr and exit with ``code``."""
    from rich.console import Console

    Console(stderr=True).print(f"[bold red]error:[/] {message}", highlight=False)
    raise typer.Exit(code)


def setup_logging(level: str = "INFO") -> None:
    """One line per event on stderr, journal-friendly (no colour codes, no timestamps twice)."""
    logging.basicConfig(
        level=getattr(logging, level.upper(), logging.INFO),
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
        stream=sys.stderr,
    )


def _version(value: bool) -> None:
    if value:
        typer.echo(f"convoy-runtime {__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    version: Annotated[
        bool, typer.Option("--version", callback=_version, is_eager=True, help="Print the version.")
    ] = False,
) -> None:
    """Root options."""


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

    Example: convoy config check robots/examples/r1.toml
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
) -> None:
    """Check this machine: versions, Python, serial ports, and a router's reachability.

    Example: convoy doctor --endpoint tcp/192.168.1.10:7447
    """
    from convoy_runtime.tools.doctor import run_doctor

    report = run_doctor(endpoint=endpoint, timeout_s=timeout_s)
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


def main() -> None:
    """Console-script entry point."""
    _register_optional_commands()
    app()


_COMMAND_MODULES: tuple[str, ...] = (
    "convoy_runtime.cli.commands",
    "convoy_runtime.cli.security",
    "convoy_runtime.cli.deploy",
    "convoy_runtime.cli.operate",
    "convoy_runtime.cli.faults",
    "convoy_runtime.cli.offboard",
    "convoy_runtime.cli.topology",
)
"""Modules whose import registers more commands on :data:`app` (one per topic)."""


def _register_optional_commands() -> None:
    # Commands defined in other modules register themselves on import; importing them here
    # (not at module top) keeps the command modules free to import this one.
    import importlib

    for name in _COMMAND_MODULES:
        importlib.import_module(name)


if __name__ == "__main__":
    # Run the importable module's app (not this __main__ copy), so that the commands
    # registered by convoy_runtime.cli.commands are on it.
    from convoy_runtime.cli.app import main as _main

    _main()
