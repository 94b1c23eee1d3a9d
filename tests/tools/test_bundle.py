"""``convoy bundle``: wheel-tag checks (offline) and a real armv7l wheelhouse from PyPI."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from convoy_runtime.tools.bundle import (
    FORBIDDEN,
    TARGETS,
    BundleError,
    build_bundle,
    incompatibility,
    parse_wheel_filename,
)

REPO = Path(__file__).resolve().parents[2]
ARMV7 = TARGETS["linux_armv7l"]


def test_parse_wheel_filename() -> None:
    tags = parse_wheel_filename(
        "eclipse_zenoh-1.10.2-cp39-abi3-manylinux_2_17_armv7l.manylinux2014_armv7l.whl")
    assert tags.name == "eclipse-zenoh" and tags.version == "1.10.2"
    assert tags.python_tags == ("cp39",) and tags.abi_tags == ("abi3",)
    assert tags.platform_tags == ("manylinux_2_17_armv7l", "manylinux2014_armv7l")
    assert not tags.pure
    assert parse_wheel_filename("pyserial-3.5-py2.py3-none-any.whl").pure
    assert parse_wheel_filename("foo-1.0-1build-py3-none-any.whl").version == "1.0"
    with pytest.raises(BundleError):
        parse_wheel_filename("foo-1.0.tar.gz")
    with pytest.raises(BundleError):
        parse_wheel_filename("foo-py3-none-any.whl")


@pytest.mark.parametrize(("filename", "fits"), [
    ("pyserial-3.5-py2.py3-none-any.whl", True),
    ("eclipse_zenoh-1.10.2-cp39-abi3-manylinux_2_17_armv7l.manylinux2014_armv7l.whl", True),
    ("pydantic_core-2.50.5-cp311-cp311-manylinux2014_armv7l.manylinux_2_17_armv7l.whl", True),
    ("pydantic_core-2.50.5-cp311-cp311-manylinux_2_17_x86_64.whl", False),
    ("pydantic_core-2.50.5-cp312-cp312-manylinux2014_armv7l.whl", False),
    ("eclipse_zenoh-1.10.2-cp312-abi3-manylinux2014_armv7l.whl", False),
    ("thing-1.0-cp311-cp311-manylinux_2_39_armv7l.whl", False),  # newer glibc than bookworm
    ("thing-1.0-cp311-cp311-linux_armv7l.whl", True),
    ("thing-1.0-py2-none-any.whl", False),
])
def test_incompatibility(filename: str, fits: bool) -> None:
    assert (incompatibility(parse_wheel_filename(filename), ARMV7) is None) is fits


def test_aarch64_target_rejects_armv7l() -> None:
    tags = parse_wheel_filename("x-1-cp311-cp311-manylinux2014_armv7l.whl")
    assert incompatibility(tags, TARGETS["linux_aarch64"]) is not None


def test_unknown_platform_fails(tmp_path: Path) -> None:
    with pytest.raises(BundleError, match="unknown platform"):
        build_bundle(tmp_path, platform="linux_mips")


@pytest.mark.slow
@pytest.mark.integration
@pytest.mark.timeout(300)
def test_bundle_armv7l_from_pypi(tmp_path: Path) -> None:
    """The real thing: needs PyPI, and fails (does not skip) without it."""
    out = tmp_path / "bundle"
    proc = subprocess.run(
        [sys.executable, "-m", "convoy_runtime.cli", "bundle", "--platform", "linux_armv7l",
         "--out", str(out), "--python", "3.11"],
        capture_output=True, text=True, timeout=280, cwd=REPO,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "no numpy" in proc.stdout
    manifest = json.loads((out / "MANIFEST.json").read_text())
    assert manifest["platform"] == "linux_armv7l"
    wheels = sorted(p.name for p in (out / "wheels").iterdir())
    assert wheels == sorted(w["filename"] for w in manifest["wheels"])
    names = {parse_wheel_filename(w).name for w in wheels}
    assert not names & set(FORBIDDEN), f"laptop-side packages in the robot set: {names}"
    for required in ("convoy-runtime", "eclipse-zenoh", "pydantic", "pydantic-core",
                     "pyserial", "typer", "rich"):
        assert required in names, f"{required} missing from the wheelhouse"
    # The robot reads its config with pydantic alone (engine/config.py): nothing it never
    # imports is installed on it.
    assert "pydantic-settings" not in names, names
    for wheel in wheels:
        tags = parse_wheel_filename(wheel)
        assert tags.pure or incompatibility(tags, ARMV7) is None, wheel
        assert incompatibility(tags, ARMV7) is None, wheel
    native = {parse_wheel_filename(w).name for w in wheels if not parse_wheel_filename(w).pure}
    assert {"eclipse-zenoh", "pydantic-core"} <= native
    for name in ("robot.toml", "deploy/convoy-agent.service", "deploy/99-convoy.rules",
                 "deploy/install.sh"):
        assert (out / name).is_file(), name
    check = subprocess.run(
        [sys.executable, "-m", "convoy_runtime.cli", "config", "check", "--role", "follower",
         str(out / "robot.toml")], capture_output=True, text=True, timeout=60, cwd=REPO)
    assert check.returncode == 0, check.stdout + check.stderr


def test_missing_wheel_names_the_package(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    """pip finding no armv7l wheel becomes a BundleError naming the package."""
    import convoy_runtime.tools.bundle as bundle_mod

    def fake_run(argv: list[str], *, timeout_s: float, what: str) -> object:
        return subprocess.CompletedProcess(argv, 1, "", (
            "ERROR: Could not find a version that satisfies the requirement numpy>=1.26 "
            "(from versions: none)\nERROR: No matching distribution found for numpy>=1.26\n"))

    monkeypatch.setattr(bundle_mod, "_run", fake_run)
    with pytest.raises(BundleError, match=r"no linux_armv7l wheel .* for: numpy"):
        bundle_mod._download(["numpy>=1.26"], ARMV7, 11, tmp_path, 10.0)
