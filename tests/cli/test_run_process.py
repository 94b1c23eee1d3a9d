"""run_process: how ``convoy world`` and ``convoy offboard`` load, run and fail."""

from __future__ import annotations

import signal
import threading
from collections.abc import Iterator
from pathlib import Path

import pytest
import typer

from convoy_runtime.cli.app import run_process
from convoy_runtime.engine.errors import ConvoyError
from convoy_runtime.tools.sim.world_config import WorldSettings


@pytest.fixture(autouse=True)
def _keep_signal_handlers() -> Iterator[None]:
    """run_process installs SIGINT/SIGTERM handlers: give pytest its own back."""
    saved = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}
    yield
    for sig, handler in saved.items():
        signal.signal(sig, handler)


def test_the_runner_gets_the_settings_and_a_stop_event_and_its_result_is_returned(
        tmp_path: Path) -> None:
    config = tmp_path / "world.toml"
    config.write_text('fleet = "lab7"\n')
    seen: list[object] = []

    def run(settings: WorldSettings, *, stop: threading.Event) -> str:
        seen.extend((settings.fleet, stop.is_set()))
        signal.raise_signal(signal.SIGTERM)
        seen.append(stop.is_set())
        return "done"

    assert run_process(WorldSettings, config, run) == "done"
    assert seen == ["lab7", False, True]


def test_a_bad_config_exits_2_before_the_runner_starts(tmp_path: Path) -> None:
    config = tmp_path / "world.toml"
    config.write_text("robots = [\n")
    ran: list[bool] = []
    with pytest.raises(typer.Exit) as exited:
        run_process(WorldSettings, config, lambda settings, *, stop: ran.append(True))
    assert exited.value.exit_code == 2
    assert ran == []


def test_a_convoy_error_while_running_exits_3_with_its_message(
        capsys: pytest.CaptureFixture[str]) -> None:
    def run(settings: WorldSettings, *, stop: threading.Event) -> None:
        raise ConvoyError("port 7447 is taken")

    with pytest.raises(typer.Exit) as exited:
        run_process(WorldSettings, None, run)
    assert exited.value.exit_code == 3
    assert "port 7447 is taken" in capsys.readouterr().err
