"""Opening a Zenoh session: what is waited for, what is reported, and how it reads."""

from __future__ import annotations

import logging
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path
from typing import Any

import pytest
import zenoh

import convoy_runtime.engine.bus.zenoh_bus as zb
from convoy_runtime.engine.bus.zenoh_bus import (
    NoRouterError,
    ZenohBus,
    describe_zenoh_error,
    router_absent,
)
from convoy_runtime.engine.config import ZenohSettings
from convoy_runtime.engine.errors import BusError
from tests.conftest import (
    REPO_ROOT,
    ProcessGroup,
    free_port,
    stop_process,
    subprocess_env,
    wait_until,
)

NO_ROUTER = ("Unable to connect to any of [Single(tcp/127.0.0.1:9)]. Timeout! at "
             "/root/.cargo/git/checkouts/zenoh-9c599d5ef3e0480e/cc83980/zenoh/src/net/runtime/"
             "orchestrator.rs:388.")
SHM = ("Unable to create POSIX shm segment: OS error 13 at "
       "/root/.cargo/registry/src/zenoh-shm-1.0/src/posix_shm/segment.rs:77.")


class _FakeOpen:
    """Stands in for ``zenoh.open``: raises ``errors`` in turn (the last one forever)."""

    def __init__(self, *errors: str, succeed_after: int | None = None) -> None:
        self.errors = errors
        self.succeed_after = succeed_after
        self.calls = 0

    def __call__(self, _config: Any) -> Any:
        self.calls += 1
        if self.succeed_after is not None and self.calls > self.succeed_after:
            return object()
        raise zenoh.ZError(self.errors[min(self.calls, len(self.errors)) - 1])


def _waiting_client() -> ZenohSettings:
    return ZenohSettings(connect=["tcp/127.0.0.1:9"], connect_timeout_ms=-1)


def test_an_error_other_than_no_router_is_raised_at_once(monkeypatch: pytest.MonkeyPatch) -> None:
    """A client waiting for its router does not wait out (nor hide) a shared-memory error."""
    fake = _FakeOpen(SHM, succeed_after=50)
    monkeypatch.setattr(zb.zenoh, "open", fake)
    with pytest.raises(BusError, match="Unable to create POSIX shm segment: OS error 13") as err:
        ZenohBus(_waiting_client(), node_id="r1")
    assert fake.calls == 1
    assert not isinstance(err.value, NoRouterError)
    assert ".rs:" not in str(err.value)


def test_waiting_for_the_router_pauses_and_logs_once(monkeypatch: pytest.MonkeyPatch,
                                                     caplog: pytest.LogCaptureFixture) -> None:
    """An attempt that fails at once is not retried in a busy loop, and not logged each time."""
    fake = _FakeOpen(NO_ROUTER.replace(". Timeout!", "!"))
    monkeypatch.setattr(zb.zenoh, "open", fake)
    stop = threading.Event()
    timer = threading.Timer(1.2, stop.set)
    timer.start()
    started = time.monotonic()
    try:
        with caplog.at_level(logging.DEBUG, logger=zb.__name__), \
                pytest.raises(NoRouterError, match="stopped while waiting"):
            ZenohBus(_waiting_client(), node_id="r1", stop=stop)
    finally:
        timer.cancel()
    elapsed_s = time.monotonic() - started
    # 0.25 s, 0.5 s, 1 s apart: three or four attempts in 1.2 s, not thousands.
    assert 2 <= fake.calls <= 5, fake.calls
    assert elapsed_s < 2.0, "a stop must end the pause at once"
    shown = [r for r in caplog.records if r.levelno >= logging.INFO]
    assert len(shown) == 1 and "no Zenoh router answers at tcp/127.0.0.1:9" in shown[0].message
    # Zenoh's full text, source location included, is in the debug log.
    assert any("orchestrator.rs:388" in r.message and "Unable to connect" in r.message
               for r in caplog.records if r.levelno == logging.DEBUG)


def test_waiting_ends_when_the_router_answers(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(zb, "_RETRY_MIN_S", 0.01)
    monkeypatch.setattr(zb, "_RETRY_MAX_S", 0.02)
    fake = _FakeOpen(NO_ROUTER, succeed_after=3)
    monkeypatch.setattr(zb.zenoh, "open", fake)
    bus = ZenohBus(_waiting_client(), node_id="r1")
    assert fake.calls == 4
    bus._closed = True  # the fake session has nothing to close


def test_a_tool_fails_after_one_attempt_naming_endpoint_and_cause() -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    settings = ZenohSettings(connect=[endpoint], connect_timeout_ms=300,
                             exit_on_connect_failure=True)
    with pytest.raises(NoRouterError) as err:
        ZenohBus(settings, node_id="tool")
    text = str(err.value)
    assert text == f"cannot open a Zenoh client session: no router at {endpoint} " \
                   "(timed out)"


@pytest.mark.parametrize(("raw", "shown"), [
    (NO_ROUTER, "no router at tcp/127.0.0.1:9 (timed out)"),
    ("Unable to connect to any of [Single(tcp/a:1), Single(tcp/b:2)]!  at /x/orchestrator.rs:447.",
     "no router at tcp/a:1, tcp/b:2 (refused or unreachable)"),
    (SHM, "Unable to create POSIX shm segment: OS error 13"),
    ("Can not create a new TCP listener bound to tcp/1.2.3.4:7000: [1.2.3.4:7000: Cannot assign "
     "requested address (os error 99) at /r/zenoh-link-commons/src/tcp.rs:61.] at "
     "/r/zenoh-links/zenoh-link-tcp/src/unicast.rs:338.",
     "Can not create a new TCP listener bound to tcp/1.2.3.4:7000: 1.2.3.4:7000: Cannot assign "
     "requested address (os error 99)"),
])
def test_describe_zenoh_error_is_one_line_without_rust_paths(raw: str, shown: str) -> None:
    assert describe_zenoh_error(raw) == shown
    assert router_absent(zenoh.ZError(raw)) == raw.startswith("Unable to connect")


@pytest.mark.integration
@pytest.mark.timeout(90)
def test_convoy_status_without_router_says_endpoint_and_cause_in_one_line() -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    proc = subprocess.run(
        [sys.executable, "-m", "convoy_runtime.cli", "status", "--connect", endpoint],
        capture_output=True, text=True, timeout=60, cwd=REPO_ROOT,
        env={**subprocess_env(), "COLUMNS": "60"},
    )
    assert proc.returncode != 0
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert len(lines) == 1, proc.stderr
    assert endpoint in lines[0] and "no router at" in lines[0]
    assert ".rs:" not in proc.stderr and "cargo" not in proc.stderr


@pytest.mark.integration
@pytest.mark.timeout(90)
def test_agent_waiting_for_its_router_exits_0_on_sigterm(tmp_path: Path,
                                                         processes: ProcessGroup) -> None:
    """The robot's service stops cleanly (exit 0) while it still waits for the laptop."""
    from convoy_runtime.tools.sim.virtual_arduino import VirtualArduino, VirtualArduinoServer

    board = VirtualArduinoServer(VirtualArduino(ticks_per_rev=1440), self_step_hz=100.0)
    board.start()
    cfg = tmp_path / "r1.toml"
    cfg.write_text(textwrap.dedent(f"""
        robot_id = "r1"
        [zenoh]
        connect = ["tcp/127.0.0.1:{free_port()}"]
        [serial]
        port = "{board.url}"
        hello_timeout_s = 20.0
    """))
    log_path = tmp_path / "agent.log"
    agent = processes.start([sys.executable, "-m", "robots.agent", "--config", str(cfg)],
                            log_path=log_path)
    try:
        assert wait_until(lambda: "no Zenoh router" in log_path.read_text()
                          or agent.poll() is not None, timeout_s=40), log_path.read_text()
        time.sleep(2.5)  # time for a few attempts, which log nothing more
        code = stop_process(agent, grace_s=15.0)
    finally:
        board.close()
    text = log_path.read_text()
    assert code == 0, text
    assert text.count("no Zenoh router") == 1, text


@pytest.mark.integration
@pytest.mark.timeout(90)
@pytest.mark.parametrize("command", ["world", "offboard"])
def test_a_laptop_service_waiting_for_its_router_exits_0_on_sigterm(
        command: str, tmp_path: Path, processes: ProcessGroup) -> None:
    """`convoy world` and `convoy offboard` stop cleanly (exit 0) while no router answers yet:
    the signal ends the wait instead of being held until a router comes."""
    cfg = tmp_path / f"{command}.toml"
    cfg.write_text(textwrap.dedent(f"""
        fleet = "waiting"
        [zenoh]
        connect = ["tcp/127.0.0.1:{free_port()}"]
    """))
    log_path = tmp_path / f"{command}.log"
    service = processes.start([sys.executable, "-m", "convoy_runtime.cli", command,
                               "--config", str(cfg)], log_path=log_path)
    assert wait_until(lambda: "no Zenoh router" in log_path.read_text()
                      or service.poll() is not None, timeout_s=40), log_path.read_text()
    time.sleep(0.5)  # inside the retry loop, between or during attempts
    stopped_at = time.monotonic()
    code = stop_process(service, grace_s=10.0)
    text = log_path.read_text()
    assert code == 0, text
    assert time.monotonic() - stopped_at < 5.0, text
    assert text.count("no Zenoh router") == 1, text
