"""Config: TOML file + CONVOY_ environment, errors that name key/value/source, the dump."""

from __future__ import annotations

import os
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest
from typer.testing import CliRunner

from convoy_runtime.cli.main import app
from convoy_runtime.engine.config import (
    AgentSettings,
    ProcessSettings,
    RouterSettings,
    dump_default_toml,
    load_settings,
    to_toml,
)
from convoy_runtime.engine.errors import ConfigError
from tests.conftest import subprocess_env

pytestmark = pytest.mark.timeout(60)

AGENT_TOML = """\
fleet = "lab"
robot_id = "r2"
role = "follower"

[zenoh]
connect = ["tcp/10.0.0.1:7447"]
lease_ms = 2000

[control]
k1 = 0.5
delay_s = 1.5
"""


@pytest.fixture(autouse=True)
def clean_environment(monkeypatch: pytest.MonkeyPatch) -> None:
    """No CONVOY_ variable of the developer's shell leaks into these tests."""
    for name in list(os.environ):
        if name.upper().startswith("CONVOY_"):
            monkeypatch.delenv(name)


def _write(tmp_path: Path, text: str, name: str = "node.toml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


# ------------------------------------------------------------------------------ loading


def test_defaults_without_a_file() -> None:
    settings = load_settings(AgentSettings)
    assert settings.fleet == "demo"
    assert settings.zenoh.mode == "client"
    assert settings.zenoh.multicast_scouting is False
    assert settings.zenoh.lease_ms == 1000


def test_the_file_sets_values(tmp_path: Path) -> None:
    settings = load_settings(AgentSettings, _write(tmp_path, AGENT_TOML))
    assert (settings.fleet, settings.robot_id, settings.role) == ("lab", "r2", "follower")
    assert settings.zenoh.connect == ["tcp/10.0.0.1:7447"]
    assert settings.zenoh.lease_ms == 2000
    assert settings.control.k1 == 0.5
    assert settings.control.k2 == 1.0  # untouched keys keep their default


def test_environment_beats_file_with_nesting(tmp_path: Path,
                                              monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("CONVOY_CONTROL__K1", "0.8")
    monkeypatch.setenv("CONVOY_FLEET", "field")
    monkeypatch.setenv("CONVOY_ZENOH__LEASE_MS", "3000")
    settings = load_settings(AgentSettings, _write(tmp_path, AGENT_TOML))
    assert settings.control.k1 == 0.8
    assert settings.fleet == "field"
    assert settings.zenoh.lease_ms == 3000
    # Keys of the same section that the environment does not name still come from the file.
    assert settings.control.delay_s == 1.5
    assert settings.zenoh.connect == ["tcp/10.0.0.1:7447"]


def test_environment_names_are_case_insensitive(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("convoy_control__k2", "0.25")
    assert load_settings(AgentSettings).control.k2 == 0.25


def test_json_lists_in_the_environment(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("CONVOY_ZENOH__CONNECT", '["tcp/192.168.1.10:7447", "tcp/10.0.0.2:7447"]')
    settings = load_settings(AgentSettings, _write(tmp_path, AGENT_TOML))
    assert settings.zenoh.connect == ["tcp/192.168.1.10:7447", "tcp/10.0.0.2:7447"]


def test_json_tables_in_the_environment(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("CONVOY_ZENOH__EXTRA", '{"transport/unicast/max_links": 2}')
    assert load_settings(AgentSettings).zenoh.extra == {"transport/unicast/max_links": 2}


def test_variables_that_name_no_setting_are_left_alone(monkeypatch: pytest.MonkeyPatch) -> None:
    # CONVOY_TEST_CLOCK_OFFSET_S is read by the agent itself; CONVOY_ARMHF_ROOTFS by a test.
    monkeypatch.setenv("CONVOY_TEST_CLOCK_OFFSET_S", "0.2")
    monkeypatch.setenv("CONVOY_NOT_A_SECTION__KEY", "x")
    assert load_settings(AgentSettings) == AgentSettings()


def test_a_json_section_is_refined_by_its_nested_variables(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setenv("CONVOY_ZENOH", '{"lease_ms": 5000, "keep_alive": 2}')
    monkeypatch.setenv("CONVOY_ZENOH__KEEP_ALIVE", "3")
    monkeypatch.setenv("CONVOY_ZENOH__TLS__ENABLED", "true")
    settings = load_settings(AgentSettings, _write(tmp_path, AGENT_TOML))
    assert (settings.zenoh.lease_ms, settings.zenoh.keep_alive) == (5000, 3)
    assert settings.zenoh.tls.enabled is True
    assert settings.zenoh.connect == ["tcp/10.0.0.1:7447"]  # from the file


def test_settings_built_from_values_do_not_read_the_environment(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setenv("CONVOY_FLEET", "field")
    assert AgentSettings().fleet == "demo"
    assert load_settings(AgentSettings).fleet == "field"


def test_reading_a_robot_config_loads_no_settings_framework(tmp_path: Path) -> None:
    # About 5 MB of resident memory on the robot (docs/performance.md).
    path = _write(tmp_path, AGENT_TOML)
    code = ("import sys; import robots.agent; "
            "from convoy_runtime.engine.config import AgentSettings, load_settings; "
            f"s = load_settings(AgentSettings, {str(path)!r}); assert s.robot_id == 'r2'; "
            "print(sorted(m for m in sys.modules if m.split('.')[0] in "
            "('pydantic_settings', 'dotenv', 'tomlkit')))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=60, env=subprocess_env())
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]"


# ------------------------------------------------------------------------------ errors


def test_unknown_key_in_the_file_names_key_and_file(tmp_path: Path) -> None:
    path = _write(tmp_path, "speed_limit = 3\n" + AGENT_TOML)
    with pytest.raises(ConfigError) as info:
        load_settings(AgentSettings, path)
    assert "unknown key 'speed_limit'" in str(info.value)
    assert str(path) in str(info.value)


def test_unknown_nested_key_in_the_file(tmp_path: Path) -> None:
    path = _write(tmp_path, AGENT_TOML.replace("k1 = 0.5", "k1 = 0.5\nk9 = 1.0"))
    with pytest.raises(ConfigError, match=r"unknown key 'control\.k9' in file"):
        load_settings(AgentSettings, path)


def test_bad_value_in_the_file_names_key_value_and_file(tmp_path: Path) -> None:
    path = _write(tmp_path, AGENT_TOML.replace("k1 = 0.5", "k1 = -2.5"))
    with pytest.raises(ConfigError) as info:
        load_settings(AgentSettings, path)
    text = str(info.value)
    assert "'control.k1' = -2.5" in text
    assert f"file {path}" in text
    assert "greater than 0" in text


def test_every_problem_is_reported_at_once(tmp_path: Path) -> None:
    bad = "bogus = 1\n" + AGENT_TOML.replace('fleet = "lab"', 'fleet = "l*b"').replace(
        'connect = ["tcp/10.0.0.1:7447"]', 'connect = ["http/x:1"]')
    with pytest.raises(ConfigError) as info:
        load_settings(AgentSettings, _write(tmp_path, bad))
    text = str(info.value)
    assert "'fleet' = 'l*b'" in text
    assert "'zenoh.connect' = ['http/x:1']" in text and "not a Zenoh endpoint" in text
    assert "unknown key 'bogus'" in text


def test_bad_value_in_the_environment_names_the_variable(tmp_path: Path,
                                                         monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("CONVOY_CONTROL__K1", "fast")
    with pytest.raises(ConfigError) as info:
        load_settings(AgentSettings, _write(tmp_path, AGENT_TOML))
    text = str(info.value)
    assert "'control.k1' = 'fast'" in text
    assert "environment variable CONVOY_CONTROL__K1" in text


def test_unknown_nested_key_in_the_environment(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("CONVOY_CONTROL__K9", "1")
    with pytest.raises(ConfigError, match=r"unknown key 'control\.k9' in environment variable "
                                          r"CONVOY_CONTROL__K9"):
        load_settings(AgentSettings)


def test_invalid_json_in_the_environment_is_a_config_error(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setenv("CONVOY_ZENOH__CONNECT", "tcp/10.0.0.1:7447")  # not a JSON list
    with pytest.raises(ConfigError, match="CONVOY_ZENOH__CONNECT"):
        load_settings(AgentSettings)


def test_bad_ids_are_config_errors(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="robot_id"):
        load_settings(AgentSettings, _write(tmp_path, AGENT_TOML.replace('"r2"', '"r/2"')))
    with pytest.raises(ConfigError, match="reserved"):
        load_settings(AgentSettings, _write(tmp_path, AGENT_TOML.replace('"r2"', '"topology"')))


def test_missing_file(tmp_path: Path) -> None:
    missing = tmp_path / "absent.toml"
    with pytest.raises(ConfigError, match=f"config file {missing} does not exist"):
        load_settings(AgentSettings, missing)


def test_a_directory_is_not_readable(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="cannot be read"):
        load_settings(AgentSettings, tmp_path)


def test_invalid_toml_names_file_and_position(tmp_path: Path) -> None:
    path = _write(tmp_path, 'fleet = "lab\n')
    with pytest.raises(ConfigError) as info:
        load_settings(AgentSettings, path)
    assert f"config file {path} is not valid TOML" in str(info.value)
    assert "line 1" in str(info.value)


def test_router_defaults() -> None:
    settings = load_settings(RouterSettings)
    assert settings.zenoh.mode == "router"
    assert settings.zenoh.connect == []
    assert settings.zenoh.listen == ["tcp/127.0.0.1:7447"]


# ------------------------------------------------------------------------------ dump


@pytest.mark.parametrize(("cls", "overrides"), [
    (AgentSettings, {"role": "leader", "robot_id": "r0"}),
    (AgentSettings, {"role": "follower", "robot_id": "r1"}),
    (RouterSettings, {}),
])
def test_the_dump_parses_back_and_loads(tmp_path: Path, cls: type[ProcessSettings],
                                        overrides: dict[str, str]) -> None:
    text = dump_default_toml(cls, header="a header\nof two lines", overrides=overrides)
    assert text.startswith("# a header\n# of two lines\n")
    data = tomllib.loads(text)
    for key, value in overrides.items():
        assert data[key] == value
    loaded = load_settings(cls, _write(tmp_path, text))
    assert loaded == cls.model_validate(overrides)


def test_the_dump_is_commented() -> None:
    text = dump_default_toml(AgentSettings)
    assert "# Gain on the along-track error" in text
    assert "[control]" in text and "[zenoh.tls]" in text
    assert "# access_control_file =" in text  # None: shown, commented out


def test_the_dump_ignores_the_environment(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("CONVOY_FLEET", "field")
    assert 'fleet = "demo"' in dump_default_toml(AgentSettings)


# ------------------------------------------------------------------------------ CLI

runner = CliRunner()


def _flat(text: str) -> str:
    """CLI output with rich's line wrapping undone."""
    return " ".join(text.split())


def test_cli_config_check_accepts_a_valid_file(tmp_path: Path) -> None:
    path = _write(tmp_path, AGENT_TOML)
    result = runner.invoke(app, ["config", "check", str(path)])
    assert result.exit_code == 0, result.output
    assert "valid follower config (fleet 'lab')" in result.output


def test_cli_config_check_reports_the_key(tmp_path: Path) -> None:
    path = _write(tmp_path, AGENT_TOML.replace("k1 = 0.5", "k1 = 0"))
    result = runner.invoke(app, ["config", "check", str(path)])
    assert result.exit_code == 2
    assert "control.k1" in _flat(result.output)
    assert "Traceback" not in result.output


def test_cli_config_check_shows_a_bracketed_value_as_written(tmp_path: Path) -> None:
    # The error names the value the file holds: text in square brackets is not taken for
    # console markup (it was dropped, and the message named a value the file does not hold).
    path = _write(tmp_path, AGENT_TOML.replace('fleet = "lab"', 'fleet = "[bold]lab"'))
    result = runner.invoke(app, ["config", "check", str(path)])
    assert result.exit_code == 2
    assert "invalid fleet id '[bold]lab'" in _flat(result.output)


def test_cli_config_check_honours_the_environment(tmp_path: Path) -> None:
    path = _write(tmp_path, AGENT_TOML)
    result = runner.invoke(app, ["config", "check", str(path)], env={"CONVOY_FLEET": "f2"})
    assert result.exit_code == 0, result.output
    assert "fleet 'f2'" in result.output


def test_cli_config_check_missing_file(tmp_path: Path) -> None:
    result = runner.invoke(app, ["config", "check", str(tmp_path / "nope.toml")])
    assert result.exit_code == 2
    assert "does not exist" in _flat(result.output)


@pytest.mark.parametrize("role", ["leader", "follower", "router"])
def test_cli_config_dump_round_trips_through_check(tmp_path: Path, role: str) -> None:
    dumped = runner.invoke(app, ["config", "dump", "--role", role])
    assert dumped.exit_code == 0, dumped.output
    data = tomllib.loads(dumped.output)
    if role != "router":
        assert data["role"] == role
    path = _write(tmp_path, dumped.output)
    checked = runner.invoke(app, ["config", "check", str(path), "--role", role])
    assert checked.exit_code == 0, checked.output
    assert f"valid {role} config" in checked.output


def test_cli_config_dump_unknown_role() -> None:
    result = runner.invoke(app, ["config", "dump", "--role", "pilot"])
    assert result.exit_code == 2
    assert "unknown role" in _flat(result.output)


def test_generated_files_escape_every_string() -> None:
    # A newline, a quote, a backslash and a tab in a value: the old hand-written writer left
    # the newline raw and produced a file TOML cannot parse.
    data = {"name": 'two\nlines "quoted" \\ and\ttab', "robots": [{"id": "r0", "x_m": 1.5}]}
    text = to_toml(data)
    assert tomllib.loads(text) == data
