"""robots/deploy/install.sh run for real below ``--root`` (a venv, pip, the project wheel) and
planned on the real root with systemd and udev stood in for by stubs on PATH."""

from __future__ import annotations

import base64
import hashlib
import os
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
DEPLOY = REPO / "robots" / "deploy"

pytestmark = pytest.mark.timeout(180)


def make_wheel(wheels: Path, *, version: str, marker: str) -> Path:
    """A minimal valid ``convoy_runtime`` wheel whose module ``convoy_marker`` holds ``marker``."""
    wheels.mkdir(parents=True, exist_ok=True)
    info = f"convoy_runtime-{version}.dist-info"
    files = {
        "convoy_marker.py": f"MARKER = {marker!r}\n",
        f"{info}/METADATA": f"Metadata-Version: 2.1\nName: convoy-runtime\nVersion: {version}\n",
        f"{info}/WHEEL": "Wheel-Version: 1.0\nGenerator: test\nRoot-Is-Purelib: true\n"
                         "Tag: py3-none-any\n",
    }
    record = []
    for name, text in files.items():
        digest = base64.urlsafe_b64encode(hashlib.sha256(text.encode()).digest()).rstrip(b"=")
        record.append(f"{name},sha256={digest.decode()},{len(text.encode())}")
    record.append(f"{info}/RECORD,,")
    files[f"{info}/RECORD"] = "\n".join(record) + "\n"
    path = wheels / f"convoy_runtime-{version}-py3-none-any.whl"
    with zipfile.ZipFile(path, "w") as zf:
        for name, text in files.items():
            zf.writestr(name, text)
    return path


def make_bundle(tmp: Path, *, version: str = "0.1.0", marker: str = "one") -> Path:
    bundle = tmp / "bundle"
    if (bundle / "wheels").exists():
        shutil.rmtree(bundle / "wheels")
    make_wheel(bundle / "wheels", version=version, marker=marker)
    (bundle / "robot.toml").write_text('robot_id = "r1"\n')
    if not (bundle / "deploy").exists():
        shutil.copytree(DEPLOY, bundle / "deploy")
    return bundle


def install(bundle: Path, *args: str, env: dict[str, str] | None = None,
            ) -> subprocess.CompletedProcess[str]:
    return subprocess.run(["bash", str(bundle / "deploy" / "install.sh"), *args],
                          capture_output=True, text=True, timeout=150,
                          env={**os.environ, **(env or {})})


def marker_in(root: Path) -> str:
    proc = subprocess.run([str(root / "opt/convoy/venv/bin/python"), "-c",
                           "import convoy_marker; print(convoy_marker.MARKER)"],
                          capture_output=True, text=True, timeout=30)
    assert proc.returncode == 0, proc.stderr
    return proc.stdout.strip()


def _host_python_makes_venvs() -> bool:
    return subprocess.run([sys.executable, "-c", "import ensurepip, venv"],
                          capture_output=True, timeout=30).returncode == 0


needs_venv = pytest.mark.skipif(not _host_python_makes_venvs(),
                                reason="this Python cannot make venvs (no ensurepip)")


@pytest.mark.slow
@needs_venv
def test_the_robot_gets_exactly_the_bundle_rebuilt_or_rolled_back(tmp_path: Path) -> None:
    root = tmp_path / "root"
    bundle = make_bundle(tmp_path, marker="first build")
    first = install(bundle, "--root", str(root), "--python", sys.executable)
    assert first.returncode == 0, first.stdout + first.stderr
    assert marker_in(root) == "first build"
    bundle = make_bundle(tmp_path, marker="second build")  # same version number
    second = install(bundle, "--root", str(root), "--python", sys.executable)
    assert second.returncode == 0, second.stdout + second.stderr
    assert marker_in(root) == "second build"
    bundle = make_bundle(tmp_path, version="0.0.9", marker="older release")
    back = install(bundle, "--root", str(root), "--python", sys.executable)
    assert back.returncode == 0, back.stdout + back.stderr
    assert marker_in(root) == "older release"
    # convoy on PATH: a link into the venv.
    link = root / "usr/local/bin/convoy"
    assert link.is_symlink() and os.readlink(link) == "/opt/convoy/venv/bin/convoy"


@pytest.mark.slow
@needs_venv
def test_a_half_made_venv_is_made_anew(tmp_path: Path) -> None:
    """A venv without pip (left by a run that lacked python3-venv) does not break re-runs."""
    root = tmp_path / "root"
    venv = root / "opt/convoy/venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True,
                   timeout=60)
    proc = install(make_bundle(tmp_path), "--root", str(root), "--python", sys.executable)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "making it anew" in proc.stdout
    assert marker_in(root) == "one"


def test_missing_python3_venv_is_named_before_anything_changes(tmp_path: Path) -> None:
    # A python3 without ensurepip, as Debian's is without the python3-venv package.
    fake = tmp_path / "python3"
    fake.write_text(f"#!/bin/sh\ncase \"$*\" in *ensurepip*) echo 'No module named ensurepip' >&2;"
                    f" exit 1 ;; esac\nexec {sys.executable} \"$@\"\n")
    fake.chmod(0o755)
    root = tmp_path / "root"
    proc = install(make_bundle(tmp_path), "--root", str(root), "--python", str(fake))
    assert proc.returncode == 2, proc.stdout + proc.stderr
    assert "python3-venv" in proc.stderr and "apt-get" in proc.stderr
    assert not (root / "opt/convoy/venv").exists()


def _stubs(tmp: Path, *, systemd_state: str, udev_running: bool) -> dict[str, str]:
    """``systemctl`` and ``udevadm`` stand-ins answering as a booted system or a chroot."""
    bin_dir = tmp / "stubs"
    bin_dir.mkdir(exist_ok=True)
    (bin_dir / "systemctl").write_text(
        "#!/bin/sh\nif [ \"$1\" = is-system-running ]; then echo "
        f"{systemd_state}; [ {systemd_state} = running ]; exit $?; fi\nexit 0\n")
    (bin_dir / "udevadm").write_text(
        "#!/bin/sh\nif [ \"$1 $2\" = 'control --ping' ]; then exit "
        f"{0 if udev_running else 1}; fi\nexit 0\n")
    for stub in bin_dir.iterdir():
        stub.chmod(0o755)
    return {"PATH": f"{bin_dir}:{os.environ['PATH']}"}


def test_on_a_booted_robot_the_unit_is_reloaded_enabled_and_udev_reloaded(tmp_path: Path) -> None:
    env = _stubs(tmp_path, systemd_state="running", udev_running=True)
    proc = install(make_bundle(tmp_path), "--dry-run", "--start", env=env)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    out = proc.stdout
    for step in ("systemctl daemon-reload", "systemctl enable convoy-agent.service",
                 "systemctl restart convoy-agent.service", "udevadm control --reload",
                 "udevadm trigger"):
        assert f"would run: {step}" in out, step


def test_in_a_chroot_without_running_systemd_the_unit_is_only_enabled(tmp_path: Path) -> None:
    """Building an SD-card image: no daemon-reload (it fails there), no udev reload."""
    env = _stubs(tmp_path, systemd_state="offline", udev_running=False)
    proc = install(make_bundle(tmp_path), "--dry-run", "--start", env=env)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    out = proc.stdout
    assert "would run: systemctl enable convoy-agent.service" in out
    for step in ("systemctl daemon-reload", "systemctl restart", "udevadm"):
        assert f"would run: {step}" not in out, step
    assert "systemd is not running here" in out and "udev is not running here" in out
    assert "--start ignored" in out
