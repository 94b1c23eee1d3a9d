"""Shared fixtures for the whole suite.

What is here, and how to use it:

- :func:`free_port` — a TCP port on 127.0.0.1 that was free a moment ago (bind to port 0).
- ``router`` fixture — a real ``convoy router`` in a *subprocess* on a free loopback port, as
  the deployment runs it. Yields a :class:`RouterProcess` (``.endpoint`` such as
  ``"tcp/127.0.0.1:40123"``, ``.port``, ``.popen``). Torn down with SIGTERM, then SIGKILL after
  a grace; it never outlives the test (and dies with the test process, ``PR_SET_PDEATHSIG``).
  Function-scoped: each test gets its own router, so tests never see each other's traffic.
- :func:`start_router` / :func:`stop_router` — the same as plain functions, for a test that
  must stop the router itself (e.g. to check its exit code).
- ``processes`` fixture (:class:`ProcessGroup`) — how a test starts any other child process
  (an agent, the offboard service, a router with its own config): ``processes.start(argv,
  log_path=...)`` runs it with this checkout's environment, dying with the test process;
  every one still running is stopped at teardown (SIGTERM, SIGKILL after a grace).
  :func:`start_process` / :func:`stop_process` are the same as plain functions, for
  module-scoped runs; every child process of the suite is started and stopped by these two.
- :func:`zenoh_settings` — ``ZenohSettings`` of a client connected to a router; the
  ``zenoh_client_settings`` fixture is the same for the ``router`` fixture.
- ``memory_network`` fixture — a fresh :class:`MemoryNetwork`; make several ``MemoryBus`` on it
  to have nodes that see each other without any network.
- :func:`wait_until` — poll a predicate with a timeout (every wait in a test is bounded).

Hypothesis runs under the ``ci`` profile registered here: no deadline (2 shared cores make
timings noisy), a moderate number of examples, derandomized so a failure reproduces. Select
another with ``--hypothesis-profile=dev`` (more examples, random).
"""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Any

import pytest
from hypothesis import HealthCheck, settings

from convoy_runtime.engine.bus.memory import MemoryNetwork
from convoy_runtime.engine.config import ZenohSettings
from convoy_runtime.engine.proc import die_with_parent

REPO_ROOT = Path(__file__).resolve().parent.parent
"""The repository root (so subprocesses import this checkout, installed or not)."""

settings.register_profile(
    "ci",
    deadline=None,
    max_examples=60,
    derandomize=True,
    print_blob=True,
    suppress_health_check=[HealthCheck.too_slow],
)
settings.register_profile("dev", deadline=None, max_examples=300)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))

ROUTER_START_TIMEOUT_S = 15.0
"""How long a router subprocess may take to accept TCP (Python + zenoh import on a busy box)."""
ROUTER_STOP_GRACE_S = 5.0
"""How long a router has to exit on SIGTERM before it is killed."""


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port on ``host`` that was free a moment ago (bound to port 0, then released)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind((host, 0))
        return int(sock.getsockname()[1])


def subprocess_env() -> dict[str, str]:
    """The environment for a project subprocess: this checkout first on ``PYTHONPATH``.

    ``CONVOY_*`` variables of the caller are dropped so that a developer's shell settings
    cannot change what a test's child process does.
    """
    env = {k: v for k, v in os.environ.items() if not k.startswith("CONVOY_")}
    env["PYTHONPATH"] = os.pathsep.join(
        p for p in (str(REPO_ROOT), env.get("PYTHONPATH", "")) if p
    )
    env["PYTHONUNBUFFERED"] = "1"
    return env


def wait_until(predicate: Callable[[], bool], *, timeout_s: float, poll_s: float = 0.02) -> bool:
    """Poll ``predicate`` until it is true or ``timeout_s`` passes; return its last value."""
    deadline = time.monotonic() + timeout_s
    while True:
        if predicate():
            return True
        if time.monotonic() >= deadline:
            return False
        time.sleep(poll_s)


def _port_accepts(port: int) -> bool:
    try:
        with socket.create_connection(("127.0.0.1", port), timeout=0.2):
            return True
    except OSError:
        return False


@dataclass
class RouterProcess:
    """A ``convoy router`` subprocess listening on ``endpoint``."""

    port: int
    endpoint: str
    popen: subprocess.Popen[bytes]
    log_path: Path

    def log_text(self) -> str:
        """What the router printed so far (for assertion messages)."""
        try:
            return self.log_path.read_text(errors="replace")
        except OSError:
            return ""


def start_process(argv: list[str], *, log_path: Path | None = None,
                  env: dict[str, str] | None = None, cwd: Path = REPO_ROOT,
                  **popen_kw: Any) -> subprocess.Popen[Any]:
    """Start a child process of a test: stdin closed, stdout and stderr to ``log_path`` (or
    as ``popen_kw`` say), :func:`subprocess_env` unless ``env`` is given, and killed if the
    test process dies (``PR_SET_PDEATHSIG``)."""
    popen_kw.setdefault("stdin", subprocess.DEVNULL)
    popen_kw.setdefault("preexec_fn", die_with_parent)
    if log_path is None:
        return subprocess.Popen(argv, env=subprocess_env() if env is None else env, cwd=cwd,
                                **popen_kw)
    with log_path.open("ab") as log_file:
        return subprocess.Popen(argv, stdout=log_file, stderr=subprocess.STDOUT,
                                env=subprocess_env() if env is None else env, cwd=cwd,
                                **popen_kw)


def stop_process(popen: subprocess.Popen[Any], *, grace_s: float = ROUTER_STOP_GRACE_S,
                 sig: int = signal.SIGTERM) -> int:
    """Send ``sig`` (SIGTERM), SIGKILL after ``grace_s``; return the exit code."""
    if popen.poll() is None:
        with contextlib.suppress(ProcessLookupError):
            popen.send_signal(sig)
        try:
            popen.wait(timeout=grace_s)
        except subprocess.TimeoutExpired:
            with contextlib.suppress(ProcessLookupError):
                popen.kill()
            popen.wait(timeout=5.0)
    return int(popen.returncode)


class ProcessGroup:
    """The child processes one test started; :meth:`close` stops those still running."""

    def __init__(self, log_dir: Path) -> None:
        self.log_dir = log_dir
        self._children: list[subprocess.Popen[Any]] = []

    def start(self, argv: list[str], *, log_path: Path | None = None,
              **kw: Any) -> subprocess.Popen[Any]:
        """:func:`start_process`, remembered for the teardown."""
        popen = start_process(argv, log_path=log_path, **kw)
        self._children.append(popen)
        return popen

    def close(self) -> None:
        """Stop every child still running (in reverse start order)."""
        for popen in reversed(self._children):
            stop_process(popen)


@pytest.fixture
def processes(tmp_path: Path) -> Iterator[ProcessGroup]:
    """Start child processes with ``processes.start(argv, log_path=...)``; all are stopped
    after the test."""
    group = ProcessGroup(tmp_path)
    try:
        yield group
    finally:
        group.close()


def _up_or_exited(proc: RouterProcess) -> bool:
    return _port_accepts(proc.port) or proc.popen.poll() is not None


def start_router(log_dir: Path, *, timeout_s: float = ROUTER_START_TIMEOUT_S) -> RouterProcess:
    """Start ``convoy router`` on a free loopback port and wait until it accepts TCP.

    Retries on a new port if the chosen one was taken in between (the port is released before
    the router binds it). Raises ``RuntimeError`` with the router's output if it never comes up.
    """
    last_log = ""
    for attempt in range(3):
        port = free_port()
        endpoint = f"tcp/127.0.0.1:{port}"
        log_path = log_dir / f"router-{port}-{attempt}.log"
        popen = start_process(
            [sys.executable, "-m", "convoy_runtime.cli.main", "router", "--listen", endpoint],
            log_path=log_path)
        proc = RouterProcess(port=port, endpoint=endpoint, popen=popen, log_path=log_path)
        up = wait_until(partial(_up_or_exited, proc), timeout_s=timeout_s, poll_s=0.05)
        if up and popen.poll() is None:
            return proc
        last_log = proc.log_text()
        stop_router(proc)
    raise RuntimeError(f"convoy router did not come up within {timeout_s} s:\n{last_log}")


def stop_router(proc: RouterProcess, *, grace_s: float = ROUTER_STOP_GRACE_S) -> int:
    """SIGTERM the router, SIGKILL it after ``grace_s``; return its exit code."""
    return stop_process(proc.popen, grace_s=grace_s)


@pytest.fixture
def router(tmp_path: Path) -> Iterator[RouterProcess]:
    """A ``convoy router`` subprocess on a free 127.0.0.1 port, stopped after the test."""
    proc = start_router(tmp_path)
    try:
        yield proc
    finally:
        stop_router(proc)


def zenoh_settings(router: RouterProcess, **overrides: object) -> ZenohSettings:
    """Client settings connected to ``router`` (multicast scouting off, the default lease).

    ``overrides`` are other ``ZenohSettings`` fields, e.g. ``lease_ms=500``.
    """
    return ZenohSettings(connect=[router.endpoint], **overrides)  # type: ignore[arg-type]


@pytest.fixture
def zenoh_client_settings(router: RouterProcess) -> ZenohSettings:
    """:func:`zenoh_settings` for the ``router`` fixture."""
    return zenoh_settings(router)


@pytest.fixture
def memory_network() -> MemoryNetwork:
    """A fresh in-memory network: ``MemoryBus(node_id, memory_network)`` nodes see each other."""
    return MemoryNetwork()


INTEGRATION_DIR = Path(__file__).resolve().parent / "integration"


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """Every test of ``tests/integration/`` carries the ``integration`` marker."""
    for item in items:
        if INTEGRATION_DIR in Path(item.path).parents:
            item.add_marker(pytest.mark.integration)
