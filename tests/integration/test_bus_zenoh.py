"""ZenohBus through a real ``convoy router`` subprocess on a free loopback port."""

from __future__ import annotations

import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

from convoy_runtime.engine.bus import Received
from convoy_runtime.engine.bus.zenoh_bus import ZenohBus
from convoy_runtime.engine.config import ZenohSettings
from convoy_runtime.engine.errors import BusError
from protocols import keys
from protocols.messages import LaserScan, Pose2D, PoseEstimate, VelocityCommand
from tests.conftest import (
    ProcessGroup,
    RouterProcess,
    free_port,
    start_router,
    stop_router,
    wait_until,
    zenoh_settings,
)

pytestmark = [pytest.mark.integration, pytest.mark.timeout(60)]

FLEET = "itest"
DELIVERY_TIMEOUT_S = 5.0
"""Generous: the first sample waits for the router to propagate the subscriber's interest."""


@pytest.fixture
def pair(router: RouterProcess) -> Iterator[tuple[ZenohBus, ZenohBus]]:
    """Two client buses connected to the router fixture."""
    a = ZenohBus(zenoh_settings(router), node_id="a")
    try:
        b = ZenohBus(zenoh_settings(router), node_id="b")
    except BaseException:
        a.close()
        raise
    try:
        yield a, b
    finally:
        b.close()
        a.close()


def _publish_until(bus: ZenohBus, key: str, msg: PoseEstimate | LaserScan | VelocityCommand,
                   done: threading.Event, *, timeout_s: float = DELIVERY_TIMEOUT_S) -> bool:
    """Publish ``msg`` every 50 ms until ``done`` is set (subscriptions take a moment to
    reach the publisher through the router)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        bus.publish(key, msg)
        if done.wait(0.05):
            return True
    return False


def test_typed_pub_sub_between_two_clients(pair: tuple[ZenohBus, ZenohBus]) -> None:
    a, b = pair
    key = keys.robot_key(FLEET, "r1", "pose")
    got: list[Received[PoseEstimate]] = []
    arrived = threading.Event()

    def on_pose(item: Received[PoseEstimate]) -> None:
        got.append(item)
        arrived.set()

    b.subscribe(keys.robot_wildcard(FLEET, "pose"), PoseEstimate, on_pose)
    sent = PoseEstimate(pose=Pose2D(x_m=1.5, y_m=-2.0, yaw_rad=0.25), seq=7, sender="r1")
    assert _publish_until(a, key, sent, arrived)
    first = got[0]
    assert first.key == key
    # The publishing bus stamps the envelope (its session, the publisher's own seq).
    assert first.msg.session == a.session_id
    assert first.msg.model_copy(update={"seq": 7, "session": 0}) == sent
    assert first.size > 0
    assert b.stats.received >= 1
    assert a.stats.published >= 1


def test_binary_scan_crosses_the_router(pair: tuple[ZenohBus, ZenohBus]) -> None:
    a, b = pair
    key = keys.robot_key(FLEET, "r0", "scan")
    ring = b.subscribe_ring(key, LaserScan, capacity=4)
    scan = LaserScan(angle_min_rad=-2.0, angle_increment_rad=0.006, ranges_m=(1.234,) * 682)
    deadline = time.monotonic() + DELIVERY_TIMEOUT_S
    received = None
    while received is None and time.monotonic() < deadline:
        a.publish(key, scan)
        received = ring.recv(timeout_s=0.1)
    assert received is not None
    assert received.key == key
    assert received.msg.ranges_m == scan.ranges_m
    ring.close()


def test_a_key_and_a_wildcard_subscription_report_the_samples_key(
        pair: tuple[ZenohBus, ZenohBus]) -> None:
    """A subscription on one key hands out that key without reading it off each sample; one
    on a wildcard hands out each sample's own key."""
    a, b = pair
    key = keys.robot_key(FLEET, "r3", "pose")
    exact: list[str] = []
    wild: list[str] = []
    both = threading.Event()

    def on_raw(into: list[str]) -> Callable[[str, bytes], None]:
        def on_sample(sample_key: str, _payload: bytes) -> None:
            into.append(sample_key)
            if exact and wild:
                both.set()
        return on_sample

    b.subscribe_raw(key, on_raw(exact))
    b.subscribe_raw(keys.robot_wildcard(FLEET, "pose"), on_raw(wild))
    assert _publish_until(a, key, PoseEstimate(pose=Pose2D()), both)
    assert set(exact) == set(wild) == {key}


def test_garbage_is_counted_not_crashing(pair: tuple[ZenohBus, ZenohBus]) -> None:
    a, b = pair
    key = keys.robot_key(FLEET, "r2", "cmd")
    good = threading.Event()
    b.subscribe(key, VelocityCommand, lambda _item: good.set())
    # Wait until the subscription is routed, so that the garbage below is delivered.
    assert _publish_until(a, key, VelocityCommand(v_mps=0.1, omega_radps=0.0), good)
    for payload in (b"", b"\xff\xfe not json", b'{"v_mps": "fast"}', b"[]" * 100):
        a.put_raw(key, payload)
    assert wait_until(lambda: b.stats.rejected_total >= 4, timeout_s=DELIVERY_TIMEOUT_S)
    rejected = b.stats.snapshot()
    assert set(rejected) <= {"cmd:malformed", "cmd:invalid"}
    # The subscriber still works after the garbage.
    good.clear()
    assert _publish_until(a, key, VelocityCommand(v_mps=0.2, omega_radps=0.1), good)


def test_liveliness_join_and_leave_on_close(pair: tuple[ZenohBus, ZenohBus]) -> None:
    a, b = pair
    key = keys.robot_key(FLEET, "r3", "alive")
    events: list[tuple[str, bool]] = []
    b.watch_presence(f"{keys.ROOT}/{FLEET}/*/alive", lambda k, alive: events.append((k, alive)))
    token = a.declare_token(key)
    assert wait_until(lambda: (key, True) in events, timeout_s=DELIVERY_TIMEOUT_S)
    alive_expr = f"{keys.ROOT}/{FLEET}/*/alive"
    # A liveliness query is answered through the router, whose view may lag the event.
    assert wait_until(lambda: b.present(alive_expr, timeout_s=1.0) == [key],
                      timeout_s=DELIVERY_TIMEOUT_S)
    token.close()
    assert wait_until(lambda: (key, False) in events, timeout_s=DELIVERY_TIMEOUT_S)
    assert wait_until(lambda: b.present(alive_expr, timeout_s=1.0) == [],
                      timeout_s=DELIVERY_TIMEOUT_S)
    # Zenoh may report the join twice (the history query races the live declaration), so
    # only the order is checked: the last event about the key is its leave.
    assert events[-1] == (key, False)


def test_presence_history_reports_tokens_already_there(pair: tuple[ZenohBus, ZenohBus]) -> None:
    a, b = pair
    key = keys.robot_key(FLEET, "r4", "alive")
    a.declare_token(key)
    assert wait_until(lambda: b.present(key, timeout_s=0.5) == [key], timeout_s=5.0)
    events: list[tuple[str, bool]] = []
    b.watch_presence(key, lambda k, alive: events.append((k, alive)), history=True)
    assert wait_until(lambda: events == [(key, True)], timeout_s=DELIVERY_TIMEOUT_S)


_TOKEN_CLIENT = """
import sys, time
from convoy_runtime.engine.bus.zenoh_bus import ZenohBus
from convoy_runtime.engine.config import ZenohSettings
bus = ZenohBus(ZenohSettings(connect=[sys.argv[1]], lease_ms=1000), node_id="victim")
bus.declare_token(sys.argv[2])
print("ready", flush=True)
time.sleep(60)
"""


def test_liveliness_leave_when_the_process_is_killed(router: RouterProcess,
                                                     processes: ProcessGroup) -> None:
    key = keys.robot_key(FLEET, "victim", "alive")
    lease_s = 1.0
    watcher = ZenohBus(zenoh_settings(router), node_id="watcher")
    child = processes.start([sys.executable, "-c", _TOKEN_CLIENT, router.endpoint, key],
                            log_path=processes.log_dir / "victim.log")
    try:
        events: list[tuple[str, bool]] = []
        watcher.watch_presence(key, lambda k, alive: events.append((k, alive)))
        assert wait_until(lambda: (key, True) in events, timeout_s=15.0), "token never seen"
        child.kill()
        child.wait(timeout=5.0)
        killed_at = time.monotonic()
        assert wait_until(lambda: (key, False) in events, timeout_s=lease_s + 3.0), (
            "no leave event within lease + 3 s of SIGKILL"
        )
        assert time.monotonic() - killed_at <= lease_s + 3.0
    finally:
        watcher.close()


def test_query_and_serve_through_the_router(pair: tuple[ZenohBus, ZenohBus]) -> None:
    a, b = pair
    key = keys.robot_key(FLEET, "r5", "history")
    history = [PoseEstimate(pose=Pose2D(x_m=float(i)), seq=i, sender="r5") for i in range(5)]
    seen_params: list[dict[str, str]] = []

    def answer(_key: str, params: dict[str, str]) -> list[tuple[str, PoseEstimate]]:
        seen_params.append(params)
        last = int(params.get("last", "5"))
        return [(key, m) for m in history[-last:]]

    a.serve(key, answer)
    replies: list[PoseEstimate] = []

    def answered() -> bool:
        replies[:] = b.query(f"{key}?last=2", PoseEstimate, timeout_s=1.0)
        return bool(replies)

    # The queryable's declaration reaches the router asynchronously.
    assert wait_until(answered, timeout_s=DELIVERY_TIMEOUT_S)
    assert [m.seq for m in replies] == [3, 4]
    assert {"last": "2"} in seen_params


def test_a_failing_query_handler_gives_no_reply(pair: tuple[ZenohBus, ZenohBus]) -> None:
    a, b = pair
    key = keys.robot_key(FLEET, "r6", "history")
    calls: list[str] = []

    def broken(query_key: str, _params: dict[str, str]) -> list[tuple[str, PoseEstimate]]:
        calls.append(query_key)
        raise RuntimeError("handler bug")

    a.serve(key, broken)
    assert wait_until(lambda: b.query(key, PoseEstimate, timeout_s=0.5) == [] and bool(calls),
                      timeout_s=DELIVERY_TIMEOUT_S)


def test_unreachable_router_fails_fast_with_bus_error() -> None:
    settings = ZenohSettings(connect=[f"tcp/127.0.0.1:{free_port()}"], connect_timeout_ms=300,
                             exit_on_connect_failure=True)
    started = time.monotonic()
    with pytest.raises(BusError, match="cannot open a Zenoh client session"):
        ZenohBus(settings, node_id="lonely")
    assert time.monotonic() - started < 10.0


def test_router_sigterm_exits_zero_quickly(tmp_path: Path) -> None:
    proc = start_router(tmp_path)
    try:
        started = time.monotonic()
        code = stop_router(proc, grace_s=5.0)
        elapsed_s = time.monotonic() - started
    finally:
        stop_router(proc)
    assert code == 0, proc.log_text()
    assert elapsed_s < 3.0, f"router took {elapsed_s:.1f} s to stop on SIGTERM"
