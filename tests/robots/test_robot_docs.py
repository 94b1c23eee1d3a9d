"""What a new user of the robot side reads and runs: the README's deploy lines, the robot
config template, ``convoy config check --help`` and ``convoy doctor`` on a robot."""

from __future__ import annotations

import json
import re
import shlex
import tomllib
from pathlib import Path

import pytest
from typer.testing import CliRunner

from convoy_runtime.cli.main import app
from convoy_runtime.tools.bundle import _robot_config_template

REPO = Path(__file__).resolve().parents[2]
README = (REPO / "README.md").read_text()
runner = CliRunner()


def _flatten(data: dict[str, object], prefix: str = "") -> dict[str, object]:
    out: dict[str, object] = {}
    for key, value in data.items():
        if isinstance(value, dict):
            out.update(_flatten(value, f"{prefix}{key}."))
        else:
            out[f"{prefix}{key}"] = value
    return out


def test_readme_robot_keys_are_the_templates() -> None:
    """The README's "keys that matter first" hold the values the bundle's robot.toml has."""
    block = README.split("The keys that matter first:", 1)[1].split("```toml", 1)[1]
    shown = _flatten(tomllib.loads(block.split("```", 1)[0]))
    template = _flatten(tomllib.loads(_robot_config_template()))
    assert "fleet" in shown
    for key, value in shown.items():
        assert template.get(key) == value, f"README says {key} = {value!r}, " \
                                           f"the template {template.get(key)!r}"


def test_readme_deploy_runs_what_the_bundle_has() -> None:
    deploy = README.split("## Deploy", 1)[1].split("\n## ", 1)[0]
    assert "sudo ./deploy/install.sh" in deploy
    assert "./install.sh" not in deploy.replace("./deploy/install.sh", "")
    assert "/usr/local/bin/convoy" in deploy and "/opt/convoy/venv/bin/convoy" in deploy
    install = (REPO / "robots/deploy/install.sh").read_text()
    assert 'LINK="$ROOT/usr/local/bin/convoy"' in install


def test_config_check_help_examples_name_files_that_exist() -> None:
    result = runner.invoke(app, ["config", "check", "--help"], terminal_width=200)
    assert result.exit_code == 0
    examples = [line.strip().strip("│").strip() for line in result.output.splitlines()
                if "convoy config check" in line]
    assert examples, result.output
    for line in examples:
        words = shlex.split(line.split("#", 1)[0])
        written = {words[i + 1] for i, w in enumerate(words[:-1]) if w == ">"}
        for word in words:
            if word.endswith(".toml") and word not in written:
                # Either a file of this checkout or where install.sh puts the robot's config.
                assert (REPO / word).is_file() or word == "/etc/convoy/robot.toml", line


def _robot_toml(tmp: Path, *, role: str = "follower", port: str, lidar: str = "") -> Path:
    path = tmp / "robot.toml"
    lines = ['robot_id = "r1"', f'role = "{role}"', "[serial]", f'port = "{port}"']
    if lidar:
        lines += ["[lidar]", f'port = "{lidar}"']
    path.write_text("\n".join(lines) + "\n")
    return path


def test_doctor_on_a_robot_without_its_arduino_exits_1(tmp_path: Path) -> None:
    """docs/deploy.md step 8: "it exits 1 if something needed is missing"."""
    missing = tmp_path / "convoy-arduino"
    cfg = _robot_toml(tmp_path, port=str(missing))
    result = runner.invoke(app, ["doctor", "--json", "--config", str(cfg)])
    assert result.exit_code == 1, result.output
    report = json.loads(result.output)
    assert report["ok"] is False
    assert report["robot"]["needs"]["serial"] == {"port": str(missing), "present": False}
    assert str(missing) in report["robot"]["error"]
    table = runner.invoke(app, ["doctor", "--config", str(cfg)], terminal_width=200)
    assert table.exit_code == 1 and "MISSING" in table.output
    missing.write_text("")  # the device appears
    assert runner.invoke(app, ["doctor", "--json", "--config", str(cfg)]).exit_code == 0


def test_doctor_checks_a_leaders_lidar_and_not_urls(tmp_path: Path) -> None:
    arduino = tmp_path / "arduino"
    arduino.write_text("")
    cfg = _robot_toml(tmp_path, role="leader", port=str(arduino),
                      lidar=str(tmp_path / "convoy-lidar"))
    report = json.loads(runner.invoke(app, ["doctor", "--json", "--config", str(cfg)]).output)
    assert report["ok"] is False and report["robot"]["needs"]["lidar"]["present"] is False
    cfg = _robot_toml(tmp_path, port="socket://127.0.0.1:7101")
    result = runner.invoke(app, ["doctor", "--json", "--config", str(cfg)])
    assert result.exit_code == 0, result.output
    assert json.loads(result.output)["robot"]["needs"]["serial"]["present"] is None


def test_doctor_names_a_bad_robot_config(tmp_path: Path) -> None:
    cfg = tmp_path / "robot.toml"
    cfg.write_text('robot_id = "r1"\nwheelz = 3\n')
    result = runner.invoke(app, ["doctor", "--json", "--config", str(cfg)])
    assert result.exit_code == 1
    assert re.search(r"wheelz", json.loads(result.output)["robot"]["error"])


def test_doctor_on_a_laptop_only_lists_devices(monkeypatch: pytest.MonkeyPatch,
                                               tmp_path: Path) -> None:
    import convoy_runtime.tools.doctor as doctor

    monkeypatch.setattr(doctor, "ROBOT_CONFIG", tmp_path / "none.toml")
    result = runner.invoke(app, ["doctor", "--json"])
    assert result.exit_code == 0, result.output
    report = json.loads(result.output)
    assert "robot" not in report and "/dev/convoy-arduino" in report["devices"]
