"""``convoy bundle``: an offline wheelhouse for the robots (Raspberry Pi, armv7l or aarch64).

The laptop (any architecture) asks pip for the *target's* wheels of the robot-side dependency
set — the project's base dependencies, never its extras — and builds the project's own wheel,
so that a robot with no network installs everything with
``pip install --no-index --find-links wheels convoy-runtime`` (``robots/deploy/install.sh``).

Every wheel in the set is checked against the target from its file name (PEP 427 tags: python,
abi, platform), and the set must not contain numpy (or anything else of the laptop side): PyPI
has no armv7l numpy wheel, and the robot code does not need one. A package with no wheel for
the target fails the bundle with a message naming the package.

Layout of ``--out DIR``::

    wheels/*.whl              the wheelhouse (project wheel + dependencies)
    MANIFEST.json             what is in it: name, version, tags, size, sha256 of each wheel,
                              and the build's time and source revision (git describe)
    robot.toml                a robot config template (edit robot_id, role, router address)
    deploy/                   convoy-agent.service, 99-convoy.rules, install.sh
"""

from __future__ import annotations

import hashlib
import json
import re
import shutil
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

from convoy_runtime import __version__
from convoy_runtime.engine.errors import ConvoyError

__all__ = [
    "FORBIDDEN",
    "TARGETS",
    "BundleError",
    "BundleResult",
    "Target",
    "WheelTags",
    "build_bundle",
    "incompatibility",
    "parse_wheel_filename",
]

FORBIDDEN: tuple[str, ...] = ("numpy", "scipy", "kiss-icp", "gtsam", "matplotlib")
"""Laptop-side packages that must never reach a robot (no armv7l wheels, not needed there)."""

_GLIBC_MAX_MINOR = 36
"""Highest manylinux glibc accepted: Raspberry Pi OS 12 (bookworm) ships glibc 2.36."""

_DEPLOY_FILES = ("convoy-agent.service", "99-convoy.rules", "install.sh")


class BundleError(ConvoyError):
    """The wheelhouse cannot be built: no wheel for the target, a forbidden package, pip failed."""


@dataclass(frozen=True)
class Target:
    """A robot platform: its machine name and the wheel platform tags it accepts."""

    name: str
    machine: str
    platform_tags: tuple[str, ...]


def _target(machine: str, legacy: tuple[str, ...]) -> Target:
    manylinux = tuple(f"manylinux_2_{minor}_{machine}" for minor in range(_GLIBC_MAX_MINOR, 16, -1))
    return Target(f"linux_{machine}", machine, (*manylinux, *legacy, f"linux_{machine}"))


TARGETS: dict[str, Target] = {
    "linux_armv7l": _target("armv7l", ("manylinux2014_armv7l",)),
    "linux_aarch64": _target("aarch64", ("manylinux2014_aarch64",)),
}
"""The platforms ``convoy bundle --platform`` knows (Raspberry Pi 2B: armv7l; Pi 3/4/5: aarch64)."""


@dataclass(frozen=True)
class WheelTags:
    """The parts of a wheel file name (PEP 427): ``name-version[-build]-py-abi-platform.whl``."""

    filename: str
    name: str
    version: str
    python_tags: tuple[str, ...]
    abi_tags: tuple[str, ...]
    platform_tags: tuple[str, ...]

    @property
    def pure(self) -> bool:
        """Pure Python: runs anywhere (``py3-none-any``)."""
        return self.platform_tags == ("any",) and self.abi_tags == ("none",)


def normalize_name(name: str) -> str:
    """PEP 503 name: lower case, runs of ``-_.`` as one ``-``."""
    return re.sub(r"[-_.]+", "-", name).lower()


def parse_wheel_filename(filename: str) -> WheelTags:
    """Split a wheel's file name into its name, version and tag sets.

    Raises:
        BundleError: the name is not ``name-version[-build]-python-abi-platform.whl``.
    """
    if not filename.endswith(".whl"):
        raise BundleError(f"{filename!r} is not a wheel file name")
    parts = filename[: -len(".whl")].split("-")
    if len(parts) not in (5, 6):
        raise BundleError(f"{filename!r} is not name-version[-build]-python-abi-platform.whl")
    name, version = parts[0], parts[1]
    py, abi, plat = parts[-3:]
    return WheelTags(filename, normalize_name(name), version, tuple(py.split(".")),
                     tuple(abi.split(".")), tuple(plat.split(".")))


def _python_fits(tags: WheelTags, python_minor: int) -> bool:
    cp = f"cp3{python_minor}"
    for py in tags.python_tags:
        for abi in tags.abi_tags:
            if abi == "none" and (py in ("py3", f"py3{python_minor}", cp)):
                return True
            if abi == "abi3" and py.startswith("cp3") and py[3:].isdigit() \
                    and int(py[3:]) <= python_minor:
                return True
            if abi == cp and py == cp:
                return True
    return False


def incompatibility(tags: WheelTags, target: Target, *, python_minor: int = 11) -> str | None:
    """Why ``tags`` does not install on ``target`` with CPython 3.``python_minor``, or None."""
    if not _python_fits(tags, python_minor):
        return (f"python/abi tags {'.'.join(tags.python_tags)}-{'.'.join(tags.abi_tags)} "
                f"do not fit CPython 3.{python_minor}")
    if tags.platform_tags == ("any",):
        return None
    if not set(tags.platform_tags) & set(target.platform_tags):
        return f"platform {'.'.join(tags.platform_tags)} is not {target.name}"
    return None


@dataclass
class BundleResult:
    """What :func:`build_bundle` produced."""

    out_dir: Path
    target: str
    python: str
    wheels: list[dict[str, object]] = field(default_factory=list)
    copied: list[str] = field(default_factory=list)

    def summary(self) -> str:
        """A few lines for the terminal: where, for what, and every wheel."""
        pure = sum(1 for w in self.wheels if w["pure"])
        lines = [f"wheelhouse for {self.target} / CPython {self.python}: {self.out_dir}",
                 f"  {len(self.wheels)} wheels ({pure} pure Python, "
                 f"{len(self.wheels) - pure} built for {self.target}); no numpy"]
        lines += [f"    {w['filename']}" for w in self.wheels]
        lines += [f"  + {name}" for name in self.copied]
        lines.append("  install on the robot: sudo ./deploy/install.sh   (from the bundle folder)")
        return "\n".join(lines)


def project_root() -> Path | None:
    """The source tree this package runs from (has ``pyproject.toml``), or None if installed."""
    root = Path(__file__).resolve().parents[2]
    return root if (root / "pyproject.toml").is_file() else None


def _robot_requirements(source: Path) -> list[str]:
    import tomllib

    data = tomllib.loads((source / "pyproject.toml").read_text(encoding="utf-8"))
    return [str(r) for r in data["project"]["dependencies"]]


_NO_MATCH = re.compile(r"No matching distribution found for ([A-Za-z0-9_.\-]+)")
_NO_VERSION = re.compile(r"Could not find a version that satisfies the requirement "
                         r"([A-Za-z0-9_.\-]+)")


def _run(argv: Sequence[str], *, timeout_s: float, what: str) -> subprocess.CompletedProcess[str]:
    try:
        return subprocess.run(list(argv), capture_output=True, text=True, timeout=timeout_s,
                              check=False)
    except subprocess.TimeoutExpired:
        raise BundleError(f"{what} took longer than {timeout_s:.0f} s (is PyPI reachable?)") \
            from None
    except OSError as exc:
        raise BundleError(f"{what} could not start: {exc}") from None


def _download(requirements: list[str], target: Target, python_minor: int, dest: Path,
              timeout_s: float) -> None:
    argv = [sys.executable, "-m", "pip", "download", "--disable-pip-version-check",
            "--only-binary=:all:", "--dest", str(dest),
            "--python-version", f"3{python_minor}", "--implementation", "cp",
            "--abi", f"cp3{python_minor}", "--abi", "abi3", "--abi", "none"]
    for tag in target.platform_tags:
        argv += ["--platform", tag]
    proc = _run([*argv, *requirements], timeout_s=timeout_s, what="pip download")
    if proc.returncode != 0:
        output = proc.stdout + proc.stderr
        missing = _NO_MATCH.findall(output) or _NO_VERSION.findall(output)
        if missing:
            names = ", ".join(sorted(set(missing)))
            raise BundleError(f"no {target.name} wheel for CPython 3.{python_minor} on the "
                              f"package index for: {names} (the robot cannot install it "
                              "without a compiler; pin a version that has one)")
        tail = "\n".join(output.strip().splitlines()[-8:])
        raise BundleError(f"pip download failed for {target.name}:\n{tail}")


def _build_project_wheel(source: Path, dest: Path, timeout_s: float) -> Path:
    before = set(dest.glob("*.whl"))
    argv = [sys.executable, "-m", "pip", "wheel", "--disable-pip-version-check", "--no-deps",
            "--wheel-dir", str(dest), str(source)]
    proc = _run(argv, timeout_s=timeout_s, what="pip wheel")
    if proc.returncode != 0:
        tail = "\n".join((proc.stdout + proc.stderr).strip().splitlines()[-8:])
        raise BundleError(f"building the project wheel from {source} failed:\n{tail}")
    built = sorted(set(dest.glob("*.whl")) - before) or sorted(dest.glob("convoy_runtime-*.whl"))
    if not built:
        raise BundleError(f"pip wheel left no convoy_runtime wheel in {dest}")
    return built[-1]


def _source_revision(source: Path) -> str:
    """``git describe --always --dirty`` of the source tree, or "" outside a git checkout."""
    try:
        proc = subprocess.run(["git", "-C", str(source), "describe", "--always", "--dirty"],
                              capture_output=True, text=True, timeout=10, check=False)
    except (OSError, subprocess.TimeoutExpired):
        return ""
    return proc.stdout.strip() if proc.returncode == 0 else ""


def _sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with path.open("rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 16), b""):
            digest.update(chunk)
    return digest.hexdigest()


def _robot_config_template() -> str:
    from convoy_runtime.engine.config import AgentSettings, dump_default_toml

    header = (
        f"convoy-runtime {__version__}: robot agent configuration (/etc/convoy/robot.toml).\n"
        "Set robot_id (r0 for the leader, r1, r2, ... behind it), role, and the laptop's\n"
        "router address in [zenoh] connect. Check it with: convoy config check robot.toml\n"
        "Every key can be overridden by an environment variable CONVOY_<SECTION>__<KEY>."
    )
    return dump_default_toml(AgentSettings, header=header, overrides={
        "role": "follower", "robot_id": "r1",
        "zenoh": {"connect": ["tcp/192.168.1.10:7447"]},
        "serial": {"port": "/dev/convoy-arduino"},
        # The unit's only writable directory: a restarted agent resumes from its last pose.
        "state": {"dir": "/var/lib/convoy"},
    })


def build_bundle(
    out_dir: Path,
    *,
    platform: str,
    python: str = "3.11",
    source: Path | None = None,
    timeout_s: float = 240.0,
    echo: Callable[[str], None] | None = None,
) -> BundleResult:
    """Build the robot wheelhouse for ``platform`` into ``out_dir``.

    Args:
        out_dir: the bundle folder (created; an old ``wheels/`` inside is replaced).
        platform: a key of :data:`TARGETS` (``linux_armv7l`` or ``linux_aarch64``).
        python: the robot's CPython version, ``3.N``.
        source: the project's source tree (default: the tree this module runs from).
        timeout_s: limit of each pip run.
        echo: called with a line per step (progress on the terminal).

    Raises:
        BundleError: unknown platform, no wheel for the target (the message names the
            packages), a forbidden package in the set, or pip failing.
    """
    say = echo or (lambda _line: None)
    if platform not in TARGETS:
        raise BundleError(f"unknown platform {platform!r}; choose one of {', '.join(TARGETS)}")
    target = TARGETS[platform]
    match = re.fullmatch(r"3\.(\d{1,2})", python)
    if match is None:
        raise BundleError(f"--python {python!r} is not 3.N (e.g. 3.11)")
    python_minor = int(match.group(1))
    src = source or project_root()
    if src is None or not (src / "pyproject.toml").is_file():
        raise BundleError("convoy bundle needs the project's source tree (pyproject.toml); "
                          "run it from a checkout or pass --source DIR")
    requirements = _robot_requirements(src)
    out_dir.mkdir(parents=True, exist_ok=True)
    wheels_dir = out_dir / "wheels"
    if wheels_dir.exists():
        shutil.rmtree(wheels_dir)
    wheels_dir.mkdir()
    with tempfile.TemporaryDirectory(prefix="convoy-bundle-") as tmp:
        say(f"building the project wheel from {src}")
        project_wheel = _build_project_wheel(src, Path(tmp), timeout_s)
        shutil.copy2(project_wheel, wheels_dir / project_wheel.name)
    say(f"downloading {target.name} wheels for CPython {python}: {', '.join(requirements)}")
    _download(requirements, target, python_minor, wheels_dir, timeout_s)

    result = BundleResult(out_dir, target.name, python)
    problems: list[str] = []
    for path in sorted(wheels_dir.iterdir()):
        if path.suffix != ".whl":
            problems.append(f"{path.name}: not a wheel (a source distribution slipped in)")
            continue
        tags = parse_wheel_filename(path.name)
        if tags.name in FORBIDDEN:
            problems.append(f"{path.name}: {tags.name} must not be on a robot")
        why = incompatibility(tags, target, python_minor=python_minor)
        if why is not None:
            problems.append(f"{path.name}: {why}")
        entry = asdict(tags)
        entry.update(pure=tags.pure, size_bytes=path.stat().st_size, sha256=_sha256(path))
        result.wheels.append(entry)
    if problems:
        raise BundleError("the wheelhouse does not fit the robot:\n  " + "\n  ".join(problems))

    (out_dir / "robot.toml").write_text(_robot_config_template(), encoding="utf-8")
    result.copied.append("robot.toml")
    deploy_src = src / "robots" / "deploy"
    deploy_out = out_dir / "deploy"
    deploy_out.mkdir(exist_ok=True)
    for name in _DEPLOY_FILES:
        if not (deploy_src / name).is_file():
            raise BundleError(f"deploy file {deploy_src / name} is missing from the source tree")
        shutil.copy2(deploy_src / name, deploy_out / name)
        result.copied.append(f"deploy/{name}")
    project = next(w for w in result.wheels if w["name"] == "convoy-runtime")
    manifest = {
        "convoy_runtime": __version__,
        # Which build this is (the version number alone does not change between rebuilds;
        # install.sh reinstalls the project wheel whatever its version, and `convoy doctor`
        # on the robot shows these two).
        "built_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "source_revision": _source_revision(src),
        "project_wheel_sha256": project["sha256"],
        "platform": target.name,
        "python": python,
        "requirements": requirements,
        "wheels": result.wheels,
    }
    (out_dir / "MANIFEST.json").write_text(json.dumps(manifest, indent=2) + "\n",
                                           encoding="utf-8")
    result.copied.append("MANIFEST.json")
    return result
