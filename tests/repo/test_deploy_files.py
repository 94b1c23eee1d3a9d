"""robots/deploy/: the systemd unit, the udev rules and the install script."""

from __future__ import annotations

import configparser
import fnmatch
import os
import re
import shutil
import subprocess
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
DEPLOY = REPO / "robots" / "deploy"


def _unit() -> configparser.ConfigParser:
    parser = configparser.ConfigParser(strict=False, interpolation=None)
    parser.optionxform = str  # systemd keys are case-sensitive
    parser.read_string((DEPLOY / "convoy-agent.service").read_text())
    return parser


def test_unit_file_keys() -> None:
    unit = _unit()
    assert set(unit.sections()) == {"Unit", "Service", "Install"}
    assert "network-online.target" in unit["Unit"]["After"]
    assert "network-online.target" in unit["Unit"]["Wants"]
    assert int(unit["Unit"]["StartLimitBurst"]) >= 1
    assert int(unit["Unit"]["StartLimitIntervalSec"]) > 0
    svc = unit["Service"]
    assert svc["Restart"] == "on-failure"
    assert svc["User"] == "convoy"
    assert "dialout" in svc["SupplementaryGroups"].split()
    exec_start = svc["ExecStart"].split()
    assert exec_start[0] == "/opt/convoy/venv/bin/convoy" and exec_start[1] == "agent"
    assert exec_start[exec_start.index("--config") + 1] == "/etc/convoy/robot.toml"
    assert svc["StandardOutput"] == "journal" and svc["StandardError"] == "journal"
    # A bad config (agent exit 2) is not retried; a fatal runtime error (3) is.
    assert svc["RestartPreventExitStatus"].split() == ["2"]
    assert unit["Install"]["WantedBy"] == "multi-user.target"


def test_unit_runs_what_install_sh_installs() -> None:
    text = (DEPLOY / "install.sh").read_text()
    assert 'VENV="/opt/convoy/venv"' in text and 'ETC="/etc/convoy"' in text
    assert "--no-index --find-links" in text
    assert 'STATE="/var/lib/convoy"' in text
    assert _unit()["Service"]["WorkingDirectory"] == "/var/lib/convoy"


_TOKEN = re.compile(
    r'\s*(?P<key>[A-Z_]+(?:\{[A-Za-z0-9_]+\})?)\s*(?P<op>==|!=|\+=|-=|:=|=)\s*"(?P<value>[^"]*)"\s*'
)
_MATCH_KEYS = {"SUBSYSTEM", "SUBSYSTEMS", "KERNEL", "KERNELS", "ACTION", "DRIVERS", "ENV"}
_ASSIGN_KEYS = {"SYMLINK", "GROUP", "MODE", "OWNER", "ENV", "TAG", "RUN"}


def _rules() -> list[list[tuple[str, str, str]]]:
    rules = []
    for number, line in enumerate((DEPLOY / "99-convoy.rules").read_text().splitlines(), 1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        tokens = []
        for part in line.split(","):
            m = _TOKEN.fullmatch(part)
            assert m, f"99-convoy.rules:{number}: cannot parse {part!r}"
            tokens.append((m["key"], m["op"], m["value"]))
        for key, op, _value in tokens:
            base = key.split("{")[0]
            if op in ("==", "!="):
                assert base in _MATCH_KEYS | {"ATTRS", "ATTR"}, f"line {number}: match on {key}"
            else:
                assert base in _ASSIGN_KEYS, f"line {number}: assignment to {key}"
        rules.append(tokens)
    return rules


def test_udev_rules_parse_and_name_the_devices() -> None:
    rules = _rules()
    assert len(rules) == 5
    links: dict[str, set[tuple[str, str]]] = {}
    for tokens in rules:
        d = {k: v for k, _op, v in tokens}
        assert d["SUBSYSTEM"] == "tty"
        assert re.fullmatch(r"[0-9a-f]{4}", d["ATTRS{idVendor}"])
        assert re.fullmatch(r"[0-9a-f]{4}", d["ATTRS{idProduct}"])
        assert ("SYMLINK", "+=") in {(k, op) for k, op, _v in tokens}
        assert d["GROUP"] == "dialout" and d["MODE"] == "0660"
        links.setdefault(d["SYMLINK"], set()).add((d["ATTRS{idVendor}"], d["ATTRS{idProduct}"]))
    assert links == {"convoy-arduino": {("2341", "0043"), ("2341", "0001"), ("1a86", "7523"),
                                        ("0403", "6001")},
                     "convoy-lidar": {("15d1", "0000")}}
    lines = (DEPLOY / "99-convoy.rules").read_text().splitlines()
    for index, line in enumerate(lines):
        if line.strip() and not line.startswith("#"):
            comments = []
            for previous in reversed(lines[:index]):
                if not previous.startswith("#"):
                    break
                comments.append(previous)
            assert any("PLACE FOR THE SERIAL" in c for c in comments), \
                f"rule on line {index + 1} has no documented place for the serial"
    assert any("ATTRS{serial}" in k for tokens in rules for k, _o, _v in tokens)


def _links_for(attrs: dict[str, str]) -> set[str]:
    """The SYMLINKs the rules give a tty whose USB parent has ``attrs`` (udev's glob match:
    an attribute the device lacks matches no pattern, not even "?*")."""
    links = set()
    for tokens in _rules():
        matched = True
        for key, op, value in tokens:
            if op not in ("==", "!=") or not key.startswith("ATTRS{"):
                continue
            name = key[len("ATTRS{"):-1]
            hit = name in attrs and fnmatch.fnmatchcase(attrs[name], value)
            matched = matched and (hit if op == "==" else not hit)
        if matched:
            links |= {v for k, op, v in tokens if k == "SYMLINK"}
    return links


@pytest.mark.parametrize(("board", "attrs", "link"), [
    ("genuine Uno R3", {"idVendor": "2341", "idProduct": "0043", "serial": "85736323838351F0A1C1"},
     "convoy-arduino"),
    ("CH340 clone (no serial number)", {"idVendor": "1a86", "idProduct": "7523"},
     "convoy-arduino"),
    ("FTDI FT232R board", {"idVendor": "0403", "idProduct": "6001", "serial": "A9M9DV3R"},
     "convoy-arduino"),
    ("URG-04LX", {"idVendor": "15d1", "idProduct": "0000"}, "convoy-lidar"),
    ("a CP2102 adapter", {"idVendor": "10c4", "idProduct": "ea60", "serial": "0001"}, None),
])
def test_udev_rules_name_each_board(board: str, attrs: dict[str, str], link: str | None) -> None:
    assert _links_for(attrs) == ({link} if link else set()), board


def test_udev_rules_pass_udevadm_verify_when_available() -> None:
    udevadm = shutil.which("udevadm")
    if udevadm is None:
        pytest.skip("udevadm is not installed")
    probe = subprocess.run([udevadm, "verify", "--help"], capture_output=True, timeout=10)
    if probe.returncode != 0:
        pytest.skip("this udevadm has no 'verify' (systemd < 254)")
    proc = subprocess.run([udevadm, "verify", str(DEPLOY / "99-convoy.rules")],
                          capture_output=True, text=True, timeout=10)
    assert proc.returncode == 0, proc.stdout + proc.stderr


def test_install_sh_syntax() -> None:
    proc = subprocess.run(["bash", "-n", str(DEPLOY / "install.sh")], capture_output=True,
                          text=True, timeout=10)
    assert proc.returncode == 0, proc.stderr
    assert os.access(DEPLOY / "install.sh", os.X_OK)


def _fake_bundle(tmp: Path) -> Path:
    bundle = tmp / "bundle"
    (bundle / "wheels").mkdir(parents=True)
    (bundle / "wheels" / "convoy_runtime-0.1.0-py3-none-any.whl").write_bytes(b"")
    (bundle / "robot.toml").write_text('robot_id = "r1"\n')
    shutil.copytree(DEPLOY, bundle / "deploy")
    return bundle


def _tree(path: Path) -> list[str]:
    return sorted(str(p.relative_to(path)) for p in path.rglob("*"))


def test_install_sh_dry_run_touches_nothing(tmp_path: Path) -> None:
    bundle = _fake_bundle(tmp_path)
    root = tmp_path / "root"
    root.mkdir()
    before = _tree(tmp_path)
    proc = subprocess.run(
        ["bash", str(bundle / "deploy" / "install.sh"), "--dry-run", "--root", str(root)],
        capture_output=True, text=True, timeout=30,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert _tree(tmp_path) == before, "a dry run created or removed files"
    out = proc.stdout
    for step in ("1/5", "2/5", "3/5", "4/5", "5/5"):
        assert step in out
    assert f"{root}/opt/convoy/venv" in out
    assert "--no-index --find-links" in out and str(bundle / "wheels") in out
    assert f"{root}/etc/systemd/system/convoy-agent.service" in out
    assert f"{root}/etc/udev/rules.d/99-convoy.rules" in out
    # Below --root nothing system-wide runs, not even as a dry-run step.
    for command in ("useradd", "systemctl", "udevadm"):
        assert f"would run: {command}" not in out


def test_install_sh_dry_run_on_the_real_root_plans_the_system_steps(tmp_path: Path) -> None:
    bundle = _fake_bundle(tmp_path)
    proc = subprocess.run(["bash", str(bundle / "deploy" / "install.sh"), "--dry-run"],
                          capture_output=True, text=True, timeout=30)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    out = proc.stdout
    assert "would run: systemctl enable convoy-agent.service" in out
    # udev is reloaded where it runs (tests/integration/test_install_sh.py stands in for both cases).
    assert ("would run: udevadm control --reload" in out) or ("udev is not running here" in out)
    assert ("would run: useradd" in out) or ("would run: usermod" in out)
    assert "dialout" in out
    assert "would run: systemctl restart" not in out  # only with --start


def test_install_sh_refuses_a_bundle_without_wheels(tmp_path: Path) -> None:
    bundle = _fake_bundle(tmp_path)
    for wheel in (bundle / "wheels").iterdir():
        wheel.unlink()
    proc = subprocess.run(["bash", str(bundle / "deploy" / "install.sh"), "--dry-run"],
                          capture_output=True, text=True, timeout=30)
    assert proc.returncode == 2
    assert "no convoy_runtime wheel" in proc.stderr
