"""The agent's command line, declared once for ``convoy agent`` and ``python -m robots.agent``.

Both put :func:`agent_command` on their typer application, each with the function that runs
the agent (:func:`robots.agent.run_agent`): the ``convoy`` application in
:mod:`convoy_runtime.cli.commands`, and :func:`agent_app` for ``python -m robots.agent``, which
loads none of the operator's commands. This module imports typer and nothing of the project,
so ``convoy --help`` does not load the agent, and the layers stay as they are (the command
line may import ``robots``; ``robots`` never imports the command line).

The exit codes are those of :mod:`robots.agent` (``EXIT_*``), as ``docs/architecture.md``
(errors) gives them; a bad option exits 2, as a bad configuration does.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Annotated

import typer

AgentRunner = Callable[[Path | None, Path | None], int]
"""Runs the agent with ``(config, metrics_out)`` until a signal or a fatal error; returns the
exit code."""

ConfigOpt = Annotated[
    Path | None,
    typer.Option("--config", help="The robot's TOML file (default: the built-in defaults and "
                 "the CONVOY_ environment)."),
]
MetricsOutOpt = Annotated[
    Path | None,
    typer.Option("--metrics-out", help="Write the latency samples as JSON here on exit "
                 "(benchmarks)."),
]

HELP = """Run one robot's agent (Arduino link, Zenoh, leader or follower control).

Examples:

  convoy agent --config /etc/convoy/r1.toml

  CONVOY_ZENOH__CONNECT='["tcp/10.0.0.1:7447"]' convoy agent --config r1.toml

  python -m robots.agent --config r1.toml   # without the operator's commands

  convoy config dump --role follower > r1.toml   # a commented starting point

Exit codes:

  0  stopped by a signal

  2  a bad option or configuration

  3  a fatal runtime error (the Arduino cannot be opened, for one)

  4  the control loop or a bus callback raised (ESTOP sent, FAULT published)
"""


def agent_command(run: AgentRunner) -> Callable[..., None]:
    """The typer command (its options and help) that runs the agent with ``run``."""

    def agent(config: ConfigOpt = None, metrics_out: MetricsOutOpt = None) -> None:
        raise typer.Exit(run(config, metrics_out))

    agent.__doc__ = HELP
    return agent


def agent_app(run: AgentRunner) -> typer.Typer:
    """A typer application of the one agent command (``python -m robots.agent``)."""
    app = typer.Typer(
        add_completion=False,
        rich_markup_mode="rich",
        pretty_exceptions_enable=False,
        context_settings={"help_option_names": ["-h", "--help"]},
    )
    app.command()(agent_command(run))
    return app
