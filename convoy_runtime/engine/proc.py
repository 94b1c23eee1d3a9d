"""Process plumbing: clean shutdown on signals, child processes that never outlive us, and the
start / close life cycle of what runs them."""

from __future__ import annotations

import abc
import contextlib
import ctypes
import logging
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Self

log = logging.getLogger(__name__)

_PR_SET_PDEATHSIG = 1


def install_stop_signals(stop: threading.Event) -> None:
    """Make SIGINT and SIGTERM set ``stop`` (a second SIGINT raises KeyboardInterrupt).

    Must be called from the main thread.
    """
    hits = {"n": 0}

    def handler(signum: int, _frame: object) -> None:
        hits["n"] += 1
        stop.set()
        if signum == signal.SIGINT and hits["n"] > 1:
            raise KeyboardInterrupt

    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)


class Lifecycle(abc.ABC):
    """Something brought up by :meth:`start` and taken down by :meth:`close`, and a context
    manager: entering starts it, and a start that fails half-way closes what it brought up
    before the error goes on; leaving closes it. ``close`` must be idempotent and safe after a
    failed ``start``."""

    @abc.abstractmethod
    def start(self) -> None:
        """Bring everything up."""

    @abc.abstractmethod
    def close(self) -> None:
        """Take everything down (idempotent)."""

    def __enter__(self) -> Self:
        try:
            self.start()
        except BaseException:
            self.close()
            raise
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def die_with_parent() -> None:  # pragma: no cover - runs in the child before exec
    """``preexec_fn`` for children that must not outlive this process (Linux)."""
    # If the launcher is killed (even by SIGKILL) the kernel sends SIGTERM to the child, so a
    # crashed demo or test never leaves orphan robots driving.
    with contextlib.suppress(OSError, AttributeError):
        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        libc.prctl(_PR_SET_PDEATHSIG, signal.SIGTERM)


def python_command(module: str, *args: str) -> list[str]:
    """``[sys.executable, "-m", module, *args]``: run a project module in this interpreter."""
    return [sys.executable, "-m", module, *args]


@dataclass
class Child:
    """A started child process and where its output goes."""

    name: str
    popen: subprocess.Popen[bytes]
    log_path: Path | None
    _log_file: IO[bytes] | None = field(default=None, repr=False)

    @property
    def alive(self) -> bool:
        """True while the process runs."""
        return self.popen.poll() is None


class ProcessGroup:
    """Children started together and stopped together: SIGTERM, then SIGKILL after a grace.

    Every child dies with its parent (``PR_SET_PDEATHSIG`` on Linux), so nothing is left
    behind even if the parent is killed. Use it as a context manager.
    """

    def __init__(self, *, log_dir: Path | None = None) -> None:
        self.children: list[Child] = []
        self.log_dir = log_dir
        if log_dir is not None:
            log_dir.mkdir(parents=True, exist_ok=True)

    def start(
        self,
        name: str,
        argv: Sequence[str],
        *,
        env: Mapping[str, str] | None = None,
        cwd: Path | None = None,
    ) -> Child:
        """Start ``argv`` as child ``name``; its stdout/stderr go to ``<log_dir>/<name>.log``."""
        log_file: IO[bytes] | None = None
        log_path = None
        if self.log_dir is not None:
            log_path = self.log_dir / f"{name}.log"
            log_file = log_path.open("wb")
        full_env = dict(os.environ)
        full_env.update(env or {})
        full_env.setdefault("PYTHONUNBUFFERED", "1")
        popen = subprocess.Popen(
            list(argv),
            stdout=log_file if log_file is not None else subprocess.DEVNULL,
            stderr=subprocess.STDOUT if log_file is not None else subprocess.DEVNULL,
            stdin=subprocess.DEVNULL,
            env=full_env,
            cwd=cwd,
            preexec_fn=die_with_parent,
        )
        child = Child(name, popen, log_path, log_file)
        self.children.append(child)
        return child

    def stop(self, child: Child, *, grace_s: float = 5.0, signalled: bool = False) -> int | None:
        """Stop one child: SIGTERM, wait ``grace_s``, then SIGKILL. Returns its exit code.

        ``signalled``: SIGTERM was already sent (a second one could land while the child's
        interpreter is shutting down and turn a clean exit into -15).
        """
        if child.alive:
            if not signalled:
                with contextlib.suppress(ProcessLookupError):
                    child.popen.send_signal(signal.SIGTERM)
            try:
                child.popen.wait(timeout=grace_s)
            except subprocess.TimeoutExpired:
                log.warning("%s ignored SIGTERM for %.1f s; killing it", child.name, grace_s)
                with contextlib.suppress(ProcessLookupError):
                    child.popen.kill()
                child.popen.wait(timeout=5.0)
        if child._log_file is not None:
            child._log_file.close()
            child._log_file = None
        return child.popen.returncode

    def stop_all(self, *, grace_s: float = 5.0) -> None:
        """Stop every child, newest first (agents before the world, the router last)."""
        for child in reversed(self.children):
            if child.alive:
                with contextlib.suppress(ProcessLookupError):
                    child.popen.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + grace_s
        for child in reversed(self.children):
            self.stop(child, grace_s=max(0.1, deadline - time.monotonic()), signalled=True)

    def __enter__(self) -> ProcessGroup:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop_all()


def free_tcp_port(host: str = "127.0.0.1") -> int:
    """A TCP port that was free a moment ago on ``host`` (bind to port 0 and release)."""
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind((host, 0))
        return int(sock.getsockname()[1])


def tcp_port_or_free(preferred: int, host: str = "127.0.0.1") -> int:
    """``preferred`` if nothing listens on it on ``host`` now, else a free port.

    A socket in TIME_WAIT (a router that just stopped) does not count as taken: the check binds
    with ``SO_REUSEADDR``, as a listening server does.
    """
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            sock.bind((host, preferred))
        except OSError:
            return free_tcp_port(host)
        return preferred


def wait_for_port(host: str, port: int, *, timeout_s: float) -> bool:
    """Whether a TCP connect to (host, port) succeeds within ``timeout_s``."""
    import socket

    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            with socket.create_connection((host, port), timeout=0.5):
                return True
        except OSError:
            time.sleep(0.05)
    return False
