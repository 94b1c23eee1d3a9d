"""A restarted agent (``docs/safety.md``, a restarted agent; ``robots/pose_store.py``): it
resumes from the pose it stored, or, when it cannot trust it, stays READY with the fault
``pose:unknown`` — publishing no pose — until an operator sets its pose (``convoy pose``)."""

from __future__ import annotations

import json
import math
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import pytest
from typer.testing import CliRunner

from convoy_runtime.engine.bus.memory import MemoryBus, MemoryNetwork
from convoy_runtime.engine.config import AgentSettings
from convoy_runtime.tools.sim.virtual_arduino import VirtualArduino, VirtualArduinoServer
from protocols.keys import robot_key
from protocols.messages import Pose2D, PoseEstimate, RobotState, RobotStatus, VelocityCommand
from robots.pose_store import (
    PoseStore,
    StartKind,
    StoredPose,
    UnreadableStore,
    decide_start,
)
from tests.conftest import wait_until

pytestmark = pytest.mark.timeout(60)

NOW_NS = 1_800_000_000 * 10**9
CONFIGURED = (0.5, -0.2, 0.3)


def _stored(*, age_s: float, boot: str = "b1", moved: bool = True) -> StoredPose:
    return StoredPose(2.0, 1.0, -0.5, NOW_NS - int(age_s * 1e9), boot, moved)


@pytest.mark.parametrize(("stored", "unreadable", "kind", "pose"), [
    (None, "", StartKind.FRESH, CONFIGURED),
    (_stored(age_s=3.0), "", StartKind.RESUMED, (2.0, 1.0, -0.5)),
    (_stored(age_s=600.0, moved=False), "", StartKind.STANDING, (2.0, 1.0, -0.5)),
    (_stored(age_s=3.0, boot="b0", moved=False), "", StartKind.STANDING, (2.0, 1.0, -0.5)),
    (_stored(age_s=61.0), "", StartKind.UNKNOWN, None),
    (_stored(age_s=3.0, boot="b0"), "", StartKind.UNKNOWN, None),
    (_stored(age_s=-5.0), "", StartKind.UNKNOWN, None),
    (None, "not JSON", StartKind.UNKNOWN, None),
], ids=["no-file", "restart-mid-run", "standing", "standing-other-boot", "stale",
        "other-boot", "saved-in-the-future", "unreadable"])
def test_a_fresh_start_is_told_apart_from_a_restart_mid_run(
        stored: StoredPose | None, unreadable: str, kind: StartKind,
        pose: tuple[float, float, float] | None) -> None:
    decision = decide_start(stored, configured=CONFIGURED, now_ns=NOW_NS, boot="b1",
                            resume_window_s=60.0, unreadable=unreadable)
    assert (decision.kind, decision.pose) == (kind, pose)
    assert decision.reason


def test_a_resumed_pose_moves_on_by_the_boards_coast() -> None:
    # The board drove the last command until its watchdog cut it: a straight line, an arc.
    straight = StoredPose(1.0, 2.0, 0.0, NOW_NS, "b1", True, v_mps=0.2, coast_s=0.25)
    assert straight.coasted() == pytest.approx((1.05, 2.0, 0.0))
    quarter = StoredPose(0.0, 0.0, 0.0, NOW_NS, "b1", True, v_mps=math.pi / 2,
                         omega_radps=math.pi / 2, coast_s=1.0)
    assert quarter.coasted() == pytest.approx((1.0, 1.0, math.pi / 2))
    decision = decide_start(straight, configured=CONFIGURED, now_ns=NOW_NS + 10**9, boot="b1",
                            resume_window_s=60.0)
    assert decision.kind is StartKind.RESUMED
    assert decision.pose == pytest.approx((1.05, 2.0, 0.0))


def test_the_store_writes_atomically_and_refuses_a_broken_file(tmp_path: Path) -> None:
    store = PoseStore(tmp_path / "state" / "r1.pose.json")
    assert store.load() is None
    store.save(1.0, 2.0, 0.5, moved=True)
    got = store.load()
    assert got is not None and (got.x_m, got.y_m, got.yaw_rad, got.moved) == (1.0, 2.0, 0.5, True)
    assert got.boot_id == store.boot
    store.start()
    for i in range(20):
        store.offer(1.0 + i, 2.0, 0.5, moved=True)
    store.stop()
    got = store.load()
    assert got is not None and got.x_m == 20.0
    assert not list(store.path.parent.glob("*.tmp"))
    store.path.write_text('{"x_m": 1.0')
    with pytest.raises(UnreadableStore):
        store.load()
    store.path.write_text(json.dumps({"x_m": float("nan"), "y_m": 0, "yaw_rad": 0,
                                      "saved_ns": 0, "boot_id": "", "moved": False}))
    with pytest.raises(UnreadableStore):
        store.load()


# ----------------------------------------------------------------------------- the agent


class Robot:
    """A bus-driven leader on a virtual Arduino, with its state directory, run in a thread."""

    def __init__(self, net: MemoryNetwork, server: VirtualArduinoServer, state_dir: Path,
                 *, prepare: Callable[[Any], None] = lambda agent: None) -> None:
        from robots.agent import Agent

        settings = AgentSettings.model_validate({
            "fleet": "lab", "robot_id": "r1", "role": "leader", "leader": {"source": "bus"},
            "serial": {"port": server.url}, "state": {"dir": str(state_dir)},
            "initial_pose": dict(zip(("x_m", "y_m", "yaw_rad"), CONFIGURED, strict=True))})
        self.agent = Agent(settings, bus=MemoryBus("r1", net))
        prepare(self.agent)
        self.stop = threading.Event()
        self.result: list[int] = []
        self.thread = threading.Thread(target=lambda: self.result.append(
            self.agent.run(self.stop)))
        self.thread.start()
        assert wait_until(lambda: self.agent.start_decision is not None, timeout_s=5.0)

    def close(self) -> None:
        self.stop.set()
        self.thread.join(timeout=10.0)
        assert not self.thread.is_alive()


@contextmanager
def fleet(tmp_path: Path) -> Iterator[tuple[MemoryNetwork, VirtualArduinoServer, Any]]:
    """A memory network, a virtual board that keeps its wheels' state across agents, and the
    statuses and poses r1 publishes."""
    net = MemoryNetwork()
    seen: dict[str, list[Any]] = {"status": [], "pose": []}
    operator = MemoryBus("operator", net)
    operator.subscribe(robot_key("lab", "r1", "status"), RobotStatus,
                       lambda rec: seen["status"].append(rec.msg))
    operator.subscribe(robot_key("lab", "r1", "pose"), PoseEstimate,
                       lambda rec: seen["pose"].append(rec.msg))
    arduino = VirtualArduino(ticks_per_rev=360, boot_delay_s=0.05)
    stop = threading.Event()

    def wheels() -> None:
        # The world's part: the wheels turn at their setpoints, the encoders count.
        counts = [0.0, 0.0]
        while not stop.wait(0.01):
            per_rad = arduino.ticks_per_rev / math.tau
            for i, speed in enumerate(arduino.wheel_setpoints_radps):
                counts[i] += speed * 0.01 * per_rad
            arduino.set_encoder_counts(round(counts[0]), round(counts[1]))

    physics = threading.Thread(target=wheels)
    physics.start()
    try:
        with VirtualArduinoServer(arduino, self_step_hz=200.0) as server:
            seen["arduino"] = [arduino]
            yield net, server, seen
    finally:
        stop.set()
        physics.join(timeout=5.0)


def _drive(net: MemoryNetwork, stop: threading.Event) -> threading.Thread:
    operator = MemoryBus("driver", net)

    def loop() -> None:
        while not stop.wait(0.05):
            operator.publish(robot_key("lab", "r1", "cmd"),
                             VelocityCommand(v_mps=0.2, omega_radps=0.3, ttl_ms=300))

    thread = threading.Thread(target=loop)
    thread.start()
    return thread


def _close(a: Pose2D, b: Pose2D, *, tol_m: float) -> bool:
    return math.hypot(a.x_m - b.x_m, a.y_m - b.y_m) <= tol_m and abs(
        math.remainder(a.yaw_rad - b.yaw_rad, math.tau)) <= 0.05


def test_an_agent_restarted_after_a_crash_resumes_from_its_last_pose(tmp_path: Path) -> None:
    with fleet(tmp_path) as (net, server, seen):
        crash = threading.Event()

        def crashing(agent: Any) -> None:
            tick = agent._tick

            def tick_or_crash(*args: Any) -> Any:
                if crash.is_set():
                    raise RuntimeError("injected crash")
                return tick(*args)

            agent._tick = tick_or_crash

        first = Robot(net, server, tmp_path / "state", prepare=crashing)
        stop_driving = threading.Event()
        driver = _drive(net, stop_driving)
        try:
            assert first.agent.start_decision.kind is StartKind.FRESH
            # It drove off its configured pose: more than 0.2 m along a curve.
            assert wait_until(lambda: bool(seen["pose"]) and math.hypot(
                seen["pose"][-1].pose.x_m - CONFIGURED[0],
                seen["pose"][-1].pose.y_m - CONFIGURED[1]) > 0.2, timeout_s=15.0)
            stop_driving.set()
            driver.join(timeout=5.0)
            # Standing (its last command expired), it crashes.
            assert wait_until(lambda: abs(first.agent._link.odometry.v_mps) < 1e-3,
                              timeout_s=5.0)
            time.sleep(0.3)
            last = seen["pose"][-1].pose
            crash.set()
            first.thread.join(timeout=10.0)
            assert first.result == [4]
        finally:
            stop_driving.set()
            driver.join(timeout=5.0)
            first.close()
        n_before = len(seen["pose"])
        second = Robot(net, server, tmp_path / "state")
        try:
            assert second.agent.start_decision.kind is StartKind.RESUMED
            assert wait_until(lambda: len(seen["pose"]) > n_before, timeout_s=10.0)
            resumed = seen["pose"][n_before].pose
            assert _close(resumed, last, tol_m=0.01), (resumed, last)
            assert not _close(resumed, Pose2D(x_m=CONFIGURED[0], y_m=CONFIGURED[1],
                                              yaw_rad=CONFIGURED[2]), tol_m=0.1)
        finally:
            second.close()


def test_a_stale_stored_pose_leaves_the_robot_ready_until_the_operator_sets_it(
        tmp_path: Path) -> None:
    from convoy_runtime.tools.operator.commands import send_pose

    state = tmp_path / "state"
    PoseStore(state / "r1.pose.json")._write(StoredPose(
        3.0, 4.0, 1.0, time.time_ns() - 3600 * 10**9, "some boot", moved=True))
    with fleet(tmp_path) as (net, server, seen):
        robot = Robot(net, server, state)
        stop_driving = threading.Event()
        driver = _drive(net, stop_driving)
        try:
            assert robot.agent.start_decision.kind is StartKind.UNKNOWN
            # Commanded to drive, it does not: READY, pose:unknown, no pose on the bus.
            assert wait_until(lambda: len(seen["status"]) >= 4, timeout_s=10.0)
            assert all(s.state is RobotState.READY and "pose:unknown" in s.faults
                       for s in seen["status"][1:])
            assert seen["pose"] == []
            assert seen["arduino"][0].wheel_setpoints_radps == (0.0, 0.0)
            stop_driving.set()
            driver.join(timeout=5.0)
            time.sleep(0.5)  # the last command expired
            given = Pose2D(x_m=-1.5, y_m=2.25, yaw_rad=-2.0)
            result = send_pose(MemoryBus("operator-cli", net), "lab", "r1", given,
                               timeout_s=5.0)
            assert result.confirmed, result
            assert wait_until(lambda: bool(seen["pose"]), timeout_s=5.0)
            assert _close(seen["pose"][0].pose, given, tol_m=0.01)
            # Now it drives, from there.
            stop_driving.clear()
            driver = _drive(net, stop_driving)
            assert wait_until(lambda: seen["status"][-1].state is RobotState.RUNNING
                              and math.hypot(seen["pose"][-1].pose.x_m - given.x_m,
                                             seen["pose"][-1].pose.y_m - given.y_m) > 0.05,
                              timeout_s=10.0)
        finally:
            stop_driving.set()
            driver.join(timeout=5.0)
            robot.close()
        stored = PoseStore(state / "r1.pose.json").load()
        assert stored is not None and stored.moved


def test_a_pose_order_to_a_moving_robot_or_to_all_is_ignored(tmp_path: Path) -> None:
    from convoy_runtime.tools.operator.commands import send_pose
    from protocols.keys import fleet_key
    from protocols.messages import OperatorAction, OperatorCommand

    with fleet(tmp_path) as (net, server, seen):
        robot = Robot(net, server, tmp_path / "state")
        stop_driving = threading.Event()
        driver = _drive(net, stop_driving)
        try:
            assert wait_until(lambda: bool(seen["status"])
                              and seen["status"][-1].state is RobotState.RUNNING,
                              timeout_s=10.0)
            MemoryBus("operator", net).publish(fleet_key("lab", "operator"), OperatorCommand(
                action=OperatorAction.POSE, pose=Pose2D(x_m=9.0)))
            result = send_pose(MemoryBus("operator-cli", net), "lab", "r1",
                               Pose2D(x_m=9.0), timeout_s=1.5)
            assert not result.confirmed and result.present
            assert all(abs(p.pose.x_m - 9.0) > 1.0 for p in seen["pose"])
        finally:
            stop_driving.set()
            driver.join(timeout=5.0)
            robot.close()


@pytest.mark.parametrize(("args", "message"), [
    (["pose", "r2"], "--xy X,Y and --yaw YAW, or --start"),
    (["pose", "r2", "--xy", "1,2"], "--xy needs --yaw"),
    (["pose", "r2", "--xy", "1;2", "--yaw", "0"], "is not X,Y in metres"),
    (["pose", "r2", "--xy", "1,nan", "--yaw", "0"], "finite"),
    (["pose", "r2", "--xy", "20000,0", "--yaw", "0"], "from the map's origin"),
    (["pose", "r2", "--start", "--xy", "1,2", "--yaw", "0"], "not both"),
    (["pose", "r2", "--yaw", "1"], "--xy X,Y and --yaw YAW, or --start"),
])
def test_convoy_pose_names_what_is_wrong(args: list[str], message: str) -> None:
    import convoy_runtime.cli.operate  # noqa: F401  (registers the operator commands)
    from convoy_runtime.cli.main import app

    result = CliRunner().invoke(app, args)
    assert result.exit_code == 2
    assert message in result.output
