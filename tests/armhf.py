"""An emulated Raspberry Pi userland for the tests: an armhf Debian bookworm root filesystem
(the base of Raspberry Pi OS 12: Python 3.11, glibc 2.36) run through qemu-user-static.

The root filesystem is made once with ``debootstrap --arch=armhf --variant=minbase`` from
Debian's packages and kept under a stable path (``~/.cache/convoy-armhf-rootfs``, or
``$CONVOY_ARMHF_ROOTFS``); each test runs in a throw-away overlay of it. ARM binaries run
through a binfmt_misc entry that the caller registers and removes (:func:`arm_binfmt`).

``python -m tests.armhf build`` makes the cache ahead of the tests (``.ci/run`` starts it in
the background, since it takes minutes; a test that needs it waits on the same lock).
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import shutil
import subprocess
import sys
import time
from collections.abc import Iterator, Sequence
from pathlib import Path

SUITE = "bookworm"
PACKAGES = ("python3-venv",)
"""On top of minbase: what ``install.sh`` needs (python3, venv, ensurepip's wheels)."""
MIRROR = os.environ.get("CONVOY_DEBIAN_MIRROR", "http://deb.debian.org/debian")
STAMP = ".convoy-rootfs"
"""Written last into a finished root filesystem: suite and packages it was made with."""

BINFMT_DIR = Path("/proc/sys/fs/binfmt_misc")
BINFMT_PREFIX = "convoy-test-qemu-arm"
# The ELF header of a 32-bit little-endian ARM executable, as Debian's qemu-user-static
# registers it (/usr/share/binfmts/qemu-arm).
_ARM_MAGIC = r"\x7f\x45\x4c\x46\x01\x01\x01\x00\x00\x00\x00\x00\x00\x00\x00\x00\x02\x00\x28\x00"
_ARM_MASK = r"\xff\xff\xff\xff\xff\xff\xff\x00\xff\xff\xff\xff\xff\xff\xff\xff\xfe\xff\xff\xff"
_QEMU = (Path("/usr/libexec/qemu-binfmt/arm-binfmt-P"), Path("/usr/bin/qemu-arm-static"))


def rootfs_path() -> Path:
    """Where the cached root filesystem lives."""
    env = os.environ.get("CONVOY_ARMHF_ROOTFS")
    return Path(env) if env else Path.home() / ".cache" / "convoy-armhf-rootfs"


def _stamp_text() -> str:
    return f"{SUITE} minbase {' '.join(PACKAGES)}\n"


def rootfs_ready(path: Path | None = None) -> bool:
    """The cache holds a finished root filesystem made with today's package list."""
    stamp = (path or rootfs_path()) / STAMP
    return stamp.is_file() and stamp.read_text() == _stamp_text()


def why_not_available() -> str | None:
    """Why ARM binaries cannot run here (None: they can, once :func:`arm_binfmt` is entered)."""
    if sys.platform != "linux":
        return "binfmt_misc is Linux only"
    if os.geteuid() != 0:
        return "registering a binfmt_misc entry, chroot and mount need root"
    if not any(q.exists() for q in _QEMU):
        return "qemu-user-static is not installed (apt-get install qemu-user-static)"
    if shutil.which("debootstrap") is None and not rootfs_ready():
        return "debootstrap is not installed (apt-get install debootstrap)"
    if not (BINFMT_DIR / "register").exists():
        subprocess.run(["mount", "-t", "binfmt_misc", "binfmt_misc", str(BINFMT_DIR)],
                       capture_output=True, timeout=30, check=False)
    if not (BINFMT_DIR / "register").exists():
        return f"binfmt_misc is not mounted at {BINFMT_DIR} and cannot be mounted here"
    if not os.access(BINFMT_DIR / "register", os.W_OK):
        return f"{BINFMT_DIR}/register is not writable (a container without the privilege?)"
    return None


@contextlib.contextmanager
def arm_binfmt() -> Iterator[str]:
    """Register qemu-arm for ARM ELF binaries (flag F: the interpreter is opened now, so it
    works inside a chroot), and remove the entry afterwards. The entry is this process's own
    (named with its pid): entries of other processes or of binfmt-support are left alone, and
    removing this one does not disturb them. Yields the entry's name."""
    qemu = next(q for q in _QEMU if q.exists())
    # P (preserve argv[0]) only with the interpreter that expects it.
    flags = "PF" if qemu.name.endswith("-binfmt-P") else "F"
    name = f"{BINFMT_PREFIX}-{os.getpid()}"
    entry = BINFMT_DIR / name
    if not entry.exists():
        (BINFMT_DIR / "register").write_text(
            f":{name}:M::{_ARM_MAGIC}:{_ARM_MASK}:{qemu}:{flags}")
    try:
        yield name
    finally:
        if entry.exists():
            entry.write_text("-1")


@contextlib.contextmanager
def _lock(path: Path) -> Iterator[None]:
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(f"{path}.lock", "w") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)


def ensure_rootfs(*, timeout_s: float = 1800.0, log: Path | None = None) -> tuple[Path, float]:
    """Make the cached root filesystem unless it is there; returns it and the seconds spent
    (waiting for another process building it included). Needs :func:`arm_binfmt` entered.

    Raises:
        RuntimeError: debootstrap failed (the message has its last lines).
    """
    path = rootfs_path()
    started = time.monotonic()
    with _lock(path):
        if rootfs_ready(path):
            return path, time.monotonic() - started
        staging = path.with_name(path.name + ".tmp")
        if staging.exists():
            shutil.rmtree(staging)
        argv = ["debootstrap", "--arch=armhf", "--variant=minbase",
                f"--include={','.join(PACKAGES)}", SUITE, str(staging), MIRROR]
        proc = subprocess.run(argv, capture_output=True, text=True, timeout=timeout_s,
                              check=False)
        if log is not None:
            log.write_text(proc.stdout + proc.stderr)
        if proc.returncode != 0:
            tail = "\n".join((proc.stdout + proc.stderr).strip().splitlines()[-15:])
            raise RuntimeError(f"{' '.join(argv)} failed ({proc.returncode}):\n{tail}")
        # Lean: the downloaded .debs are not needed once installed.
        for deb in (staging / "var/cache/apt/archives").glob("*.deb"):
            deb.unlink()
        (staging / STAMP).write_text(_stamp_text())
        if path.exists():
            shutil.rmtree(path)
        staging.rename(path)
    return path, time.monotonic() - started


class Overlay:
    """A writable copy of the cached root filesystem for one test (overlayfs; a plain copy
    where overlayfs cannot be mounted), with /proc, /dev and /dev/shm of the host."""

    def __init__(self, lower: Path, work: Path) -> None:
        self.lower = lower
        self.work = work
        self.root = work / "root"
        self._mounts: list[Path] = []

    def __enter__(self) -> Overlay:
        for name in ("upper", "work", "root"):
            (self.work / name).mkdir(parents=True, exist_ok=True)
        opts = f"lowerdir={self.lower},upperdir={self.work / 'upper'},workdir={self.work / 'work'}"
        proc = subprocess.run(["mount", "-t", "overlay", "overlay", "-o", opts, str(self.root)],
                              capture_output=True, text=True, timeout=30, check=False)
        if proc.returncode == 0:
            self._mounts.append(self.root)
        else:
            subprocess.run(["cp", "-a", f"{self.lower}/.", str(self.root)], check=True,
                           timeout=600)
        try:
            for source, target, extra in (("proc", "proc", ["-t", "proc"]),
                                          ("/dev", "dev", ["--bind"]),
                                          ("tmpfs", "dev/shm", ["-t", "tmpfs"])):
                dest = self.root / target
                dest.mkdir(parents=True, exist_ok=True)
                subprocess.run(["mount", *extra, source, str(dest)], check=True, timeout=30)
                self._mounts.append(dest)
        except BaseException:
            self.__exit__()
            raise
        return self

    def __exit__(self, *exc: object) -> None:
        for mount in reversed(self._mounts):
            subprocess.run(["umount", "-l", str(mount)], capture_output=True, timeout=30,
                           check=False)
        self._mounts.clear()

    def command(self, argv: Sequence[str], *, env: dict[str, str] | None = None,
                user: str | None = None) -> list[str]:
        """``argv`` to run inside, with a clean environment (and as ``user``)."""
        base = {"PATH": "/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin",
                "HOME": "/root", "LANG": "C.UTF-8", **(env or {})}
        prefix = ["chroot", str(self.root), "/usr/bin/env", "-i",
                  *(f"{k}={v}" for k, v in base.items())]
        if user is not None:
            prefix += ["setpriv", f"--reuid={user}", f"--regid={user}", "--init-groups"]
        return [*prefix, *argv]


def main(argv: list[str] | None = None) -> int:
    args = argv if argv is not None else sys.argv[1:]
    if args != ["build"]:
        print("usage: python -m tests.armhf build   (makes the cached armhf root filesystem)",
              file=sys.stderr)
        return 2
    reason = why_not_available()
    if reason is not None:
        print(f"armhf root filesystem not made: {reason}", file=sys.stderr)
        return 0
    with arm_binfmt():
        path, spent = ensure_rootfs()
    print(f"armhf root filesystem ready at {path} ({spent:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
