"""The ``convoy`` application object and what every command module shares.

Command modules import :data:`app` (or :data:`bench_app`, :data:`config_app`) from here and add
their commands to it; :mod:`convoy_runtime.cli.main` imports every command module once, so the
command line is whole. Nothing here imports a command module, so there is no import circle.
"""

from __future__ import annotations

import json
import logging
import sys
import threading
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, NoReturn, TypeVar

import typer

from convoy_runtime import __version__
from convoy_runtime.engine.errors import BusError, ConvoyError

if TYPE_CHECKING:
    from convoy_runtime.engine.bus.zenoh_bus import ZenohBus
    from convoy_runtime.engine.config import ProcessSettings

app = typer.Typer(
    name="convoy",
    help=(
        "Run a convoy of small robots over Zenoh: agents on the robots, a router and the "
        "offboard mapper on a laptop, or the whole fleet simulated on one machine.\n\n"
        "Start here:\n\n"
        "  convoy demo                      # router + world + leader + 4 followers, live\n\n"
        "  convoy router --listen tcp/0.0.0.0:7447\n\n"
        "  convoy agent --config r1.toml    # on a robot\n\n"
        "  convoy config dump --role follower > r1.toml\n\n"
        "  convoy export ros2 run.mcap run_bag   # a recording as a ROS 2 bag\n\n"
        "  convoy ros2-bridge               # the live fleet as ROS 2 (rmw_zenoh) topics"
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
    from rich.markup import escape

    # soft_wrap: one line however narrow the terminal (it wraps it, the text has no breaks).
    # The message is text, not markup: a value in square brackets is shown as it is.
    Console(stderr=True).print(f"[bold red]error:[/] {escape(message)}", highlight=False,
                               soft_wrap=True)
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




# -- what the operator commands share ---------------------------------------------------------

ConnectOpt = Annotated[
    str | None, typer.Option("--connect", help="Router endpoint (default tcp/127.0.0.1:7447).")
]
ConfigOpt = Annotated[
    Path | None, typer.Option("--config", help="A ProcessSettings TOML (fleet, [zenoh]).")
]
FleetOpt = Annotated[
    str | None, typer.Option("--fleet", help="Fleet id (default: the config's, else 'demo').")
]


def connect_operator(config: Path | None, connect: str | None, fleet: str | None,
                     node_id: str) -> tuple[ProcessSettings, ZenohBus]:
    """An operator tool's settings and bus session; a one-line error and exit 3 if it fails."""
    from convoy_runtime.tools.operator import load_operator_settings, open_operator_bus

    setup_logging("WARNING")
    try:
        settings = load_operator_settings(config, connect, fleet)
        return settings, open_operator_bus(settings, node_id=node_id)
    except ConvoyError as exc:
        fail(str(exc), code=3)


def console(stderr: bool = False) -> Any:
    """A rich console whose summary lines stay whole (scripts grep them)."""
    from rich.console import Console

    return Console(stderr=stderr, highlight=False, soft_wrap=True)


def load_process_settings(cls: type[Any], config: Path | None) -> Any:
    """A long-running process's settings from ``config``; a one-line error if they are bad.

    Logging is set up at the file's level, as every process does before it starts.
    """
    from convoy_runtime.engine.config import load_settings

    try:
        settings = load_settings(cls, config)
    except ConvoyError as exc:
        fail(str(exc))
    setup_logging(settings.log_level)
    return settings


def print_result(result: Any, as_json: bool, show: Callable[[Any], object]) -> None:
    """A command's result: one JSON object with ``--json``, else ``show(result)`` (its table)."""
    if as_json:
        typer.echo(json.dumps(result, indent=2))
    else:
        show(result)


_T = TypeVar("_T")


def with_progress(label: str, total: float, run: Callable[[Callable[[float, float], None]], _T],
                  *, hidden: bool = False) -> _T:
    """What ``run(progress)`` returns, with a transient progress bar ``label`` meanwhile:
    ``progress(done, total)`` moves it to ``done`` of ``total``. ``hidden``: no bar (the
    output is JSON)."""
    from rich.progress import Progress

    with Progress(transient=True, disable=hidden) as bar:
        task = bar.add_task(label, total=total)
        return run(lambda done, _total: bar.update(task, completed=done))


def stop_on_signals() -> threading.Event:
    """An event set by SIGINT or SIGTERM."""
    from convoy_runtime.engine.proc import install_stop_signals

    stop = threading.Event()
    install_stop_signals(stop)
    return stop


def run_process(cls: type[Any], config: Path | None, run: Callable[..., _T]) -> _T:
    """What ``run(settings, stop=stop)`` returns, for a long-running process: its settings from
    ``config`` (:func:`load_process_settings`), ``stop`` set by SIGINT or SIGTERM. A
    :class:`ConvoyError` while it runs is a one-line error and exit 3, except a bus that a
    signal stopped while it waited for its router: that is a clean stop, exit 0."""
    settings = load_process_settings(cls, config)
    stop = stop_on_signals()
    try:
        return run(settings, stop=stop)
    except BusError as exc:
        if stop.is_set():  # a signal ended the wait for its router: a clean stop
            logging.getLogger(__name__).info("%s", exc)
            raise typer.Exit(0) from None
        fail(str(exc), code=3)
    except ConvoyError as exc:
        fail(str(exc), code=3)
