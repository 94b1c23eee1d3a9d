"""The agent's command line: one typer command for ``convoy agent`` and ``python -m robots.agent``."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
from typer.testing import CliRunner

import robots.agent
from convoy_runtime.cli.main import app
from tests.conftest import REPO_ROOT, subprocess_env

pytestmark = pytest.mark.timeout(60)

EXIT_CODES = (robots.agent.EXIT_OK, robots.agent.EXIT_CONFIG, robots.agent.EXIT_RUNTIME,
              robots.agent.EXIT_CRASH)


def _python(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, *args], capture_output=True, text=True, timeout=60,
                          env={**subprocess_env(), "COLUMNS": "100"}, cwd=REPO_ROOT,
                          stdin=subprocess.DEVNULL, check=False)


def _assert_full_help(text: str) -> None:
    assert "--config" in text and "--metrics-out" in text
    assert "Examples:" in text and "convoy agent --config /etc/convoy/r1.toml" in text
    assert "Exit codes:" in text
    for code in EXIT_CODES:
        # One line per exit code, as the agent returns them.
        assert any(line.strip().startswith(f"{code}  ") for line in text.splitlines()), code


def test_python_m_robots_agent_help_shows_examples_and_exit_codes() -> None:
    out = _python("-m", "robots.agent", "--help")
    assert out.returncode == 0, out.stderr
    assert "python -m robots.agent [OPTIONS]" in out.stdout
    _assert_full_help(out.stdout)


def test_convoy_agent_help_is_the_same_command() -> None:
    result = CliRunner().invoke(app, ["agent", "--help"], terminal_width=100)
    assert result.exit_code == 0, result.output
    assert "convoy agent [OPTIONS]" in result.output
    _assert_full_help(result.output)


def test_a_bad_option_exits_2_and_names_it() -> None:
    out = _python("-m", "robots.agent", "--bogus")
    assert out.returncode == 2
    assert "No such option: --bogus" in out.stderr
    result = CliRunner().invoke(app, ["agent", "--config"])
    assert result.exit_code == 2
    assert "--config" in result.output and "requires an argument" in result.output


def test_the_options_reach_the_agent(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    calls: list[tuple[Path | None, Path | None]] = []

    def fake_run(config: Path | None, metrics_out: Path | None = None) -> int:
        calls.append((config, metrics_out))
        return robots.agent.EXIT_RUNTIME

    monkeypatch.setattr(robots.agent, "run_agent", fake_run)
    cfg, metrics = tmp_path / "r1.toml", tmp_path / "m.json"
    result = CliRunner().invoke(app, ["agent", "--config", str(cfg), "--metrics-out",
                                      str(metrics)])
    assert result.exit_code == robots.agent.EXIT_RUNTIME, result.output
    assert robots.agent.main(["--config", str(cfg)]) == robots.agent.EXIT_RUNTIME
    assert robots.agent.main([]) == robots.agent.EXIT_RUNTIME
    assert calls == [(cfg, metrics), (cfg, None), (None, None)]


def test_the_robot_entry_point_loads_no_operator_command() -> None:
    code = ("import sys, robots.agent\n"
            "assert robots.agent.main(['--help']) == 0\n"
            "loaded = [m for m in sys.modules if m.startswith('convoy_runtime.cli')]\n"
            "assert not loaded, loaded\n"
            "import convoy_runtime.cli.main\n"
            "print('ok')\n")
    out = _python("-c", code)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip().endswith("ok")
    # And the operator's command line does not load the agent to list its commands.
    out = _python("-c", "import sys, convoy_runtime.cli.main\n"
                        "assert 'robots.agent' not in sys.modules\n"
                        "assert 'robots.agent_command' in sys.modules\n")
    assert out.returncode == 0, out.stderr
