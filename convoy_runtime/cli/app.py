"""The ``convoy`` application object and what every command module shares.

Command modules import :data:`app` (or :data:`bench_app`, :data:`config_app`) from here and add
their commands to it; :mod:`convoy_runtime.cli.main` imports every command module once, so the
command line is whole. Nothing here imports a command module, so there is no import circle.
"""

from __future__ import annotations

import logging
import sys
from typing import Annotated, NoReturn

import typer

from convoy_runtime import __version__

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


