"""The ``convoy`` command line: version, grouped help, doctor."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest
from typer.testing import CliRunner

from convoy_runtime import __version__
from convoy_runtime.cli.main import app
from tests.conftest import REPO_ROOT, RouterProcess, free_port, subprocess_env

pytestmark = pytest.mark.timeout(60)

runner = CliRunner()


def _convoy(*args: str, timeout_s: float = 30.0) -> subprocess.CompletedProcess[str]:
    """Run ``convoy ARGS`` the way a user does, in a subprocess."""
    return subprocess.run(
        [sys.executable, "-m", "convoy_runtime.cli.main", *args],
        capture_output=True, text=True, timeout=timeout_s, env=subprocess_env(), cwd=REPO_ROOT,
        stdin=subprocess.DEVNULL, check=False,
    )


def test_version() -> None:
    result = runner.invoke(app, ["--version"])
    assert result.exit_code == 0
    assert result.output.strip() == f"convoy-runtime {__version__}"


def test_help_lists_the_groups_and_commands() -> None:
    result = _convoy("--help")
    assert result.returncode == 0, result.stderr
    for word in ("Setup", "Run", "Benchmarks", "config", "doctor", "router", "bench"):
        assert word in result.stdout, word
    assert "convoy demo" in result.stdout  # the worked examples


def test_no_arguments_shows_help() -> None:
    result = runner.invoke(app, [])
    assert "Usage" in result.output


def test_doctor_json_parses() -> None:
    result = runner.invoke(app, ["doctor", "--json"])
    assert result.exit_code == 0, result.output
    report = json.loads(result.output)
    assert report["ok"] is True
    assert report["convoy_runtime"] == __version__
    assert report["python"].startswith("3.")
    assert report["packages"]["eclipse-zenoh"]
    assert isinstance(report["serial_ports"], list)
    assert "router" not in report


def test_doctor_without_json_prints_a_table() -> None:
    result = runner.invoke(app, ["doctor"])
    assert result.exit_code == 0, result.output
    assert "eclipse-zenoh" in result.output


@pytest.mark.integration
def test_doctor_reaches_the_router(router: RouterProcess) -> None:
    result = runner.invoke(app, ["doctor", "--json", "--endpoint", router.endpoint,
                                 "--timeout-s", "5"])
    assert result.exit_code == 0, result.output
    report = json.loads(result.output)
    assert report["router"]["endpoint"] == router.endpoint
    assert report["router"]["tcp"] is True
    assert report["router"]["zenoh"] is True, report["router"]["error"]
    assert len(report["router"]["routers"]) == 1


def test_doctor_on_a_closed_port_exits_1_with_a_reason() -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    result = runner.invoke(app, ["doctor", "--json", "--endpoint", endpoint, "--timeout-s", "1"])
    assert result.exit_code == 1
    report = json.loads(result.output)
    assert report["ok"] is False
    assert report["router"]["tcp"] is False and report["router"]["zenoh"] is False
    assert "TCP connect failed" in report["router"]["error"]
    assert "refused" in report["router"]["error"].lower()


def test_doctor_refuses_endpoints_it_cannot_check() -> None:
    result = runner.invoke(app, ["doctor", "--json", "--endpoint", "udp/127.0.0.1:7447"])
    assert result.exit_code == 1
    assert "can be checked" in json.loads(result.output)["router"]["error"]


def test_router_with_a_bad_endpoint_fails_readably() -> None:
    result = _convoy("router", "--listen", "tcp/256.1.1.1:1", timeout_s=30.0)
    assert result.returncode != 0
    assert "Traceback" not in result.stderr
    assert "error" in result.stderr.lower()
