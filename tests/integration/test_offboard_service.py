"""The offboard service over a real router on loopback: scans → mapper → grid and corrections,
late joiners, goals → plans → goal status, and the leader's stop when the service dies."""

from __future__ import annotations

import math
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator

import pytest

from convoy_runtime.engine.bus import Received
from convoy_runtime.engine.bus.zenoh_bus import ZenohBus
from convoy_runtime.engine.config import AgentSettings
from convoy_runtime.tools.sim.raycast import cast_rays
from convoy_runtime.tools.sim.world_map import load_map, shipped_maps
from offboard.service import OffboardService
from offboard.settings import OffboardSettings
from protocols import scip
from protocols.keys import fleet_key, robot_key
from protocols.messages import (
    Goal,
    GoalList,
    GoalState,
    GoalStatus,
    LaserScan,
    MapCorrection,
    OccupancyGrid,
    Pose2D,
    PoseEstimate,
)
from protocols.messages import Path as PlanPath
from robots.leader import LeaderRole
from tests.conftest import ProcessGroup, RouterProcess, wait_until, zenoh_settings

pytestmark = [pytest.mark.integration, pytest.mark.timeout(90)]

FLEET = "t"
ROOM = load_map(shipped_maps()["room"])
SENSOR = scip.DEFAULT_PARAMETERS
BEAMS = [SENSOR.step_angle_rad(s) for s in range(SENSOR.first_step, SENSOR.last_step + 1)]


def _scan(x: float, y: float, yaw: float, seq: int) -> LaserScan:
    ranges = cast_rays(x + 0.05 * math.cos(yaw), y + 0.05 * math.sin(yaw), yaw, BEAMS,
                       [w.as_tuple() for w in ROOM.walls], [c.as_tuple() for c in ROOM.circles],
                       5.6)
    return LaserScan(
        angle_min_rad=BEAMS[0], angle_increment_rad=SENSOR.angle_increment_rad,
        ranges_m=tuple(r if math.isfinite(r) else 0.0 for r in ranges),
        odom_pose=Pose2D(x_m=x, y_m=y, yaw_rad=yaw), seq=seq, sender="r0",
    )


class _Leader:
    """A stand-in leader on its own session: streams scans and its pose from a thread."""

    def __init__(self, bus: ZenohBus) -> None:
        self.bus = bus
        self.pose = (2.4, 0.6, 0.0)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def __enter__(self) -> _Leader:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(timeout=5.0)

    def _run(self) -> None:
        seq = 0
        while not self._stop.wait(0.1):
            seq += 1
            x, y, yaw = self.pose
            self.bus.publish(robot_key(FLEET, "r0", "scan"), _scan(x, y, yaw, seq))
            self.bus.publish(robot_key(FLEET, "r0", "pose"), PoseEstimate(
                pose=Pose2D(x_m=x, y_m=y, yaw_rad=yaw), seq=seq, sender="r0"))


def _offboard_settings(router: RouterProcess) -> OffboardSettings:
    return OffboardSettings.model_validate({
        "fleet": FLEET, "leader": "r0", "zenoh": zenoh_settings(router).model_dump(),
        "planner": {"unreachable_after_s": 0.6},
    })


@pytest.fixture
def service(router: RouterProcess) -> Iterator[OffboardService]:
    bus = ZenohBus(zenoh_settings(router), node_id="offboard")
    svc = OffboardService(_offboard_settings(router), bus=bus)
    svc.start()
    try:
        yield svc
    finally:
        svc.close()
        bus.close()


def test_scans_become_a_grid_corrections_and_plans(router: RouterProcess,
                                                   service: OffboardService) -> None:
    bus = ZenohBus(zenoh_settings(router), node_id="r0")
    corrections: list[MapCorrection] = []
    grids: list[OccupancyGrid] = []
    plans: list[PlanPath] = []
    statuses: list[GoalStatus] = []
    bus.subscribe(robot_key(FLEET, "r0", "correction"), MapCorrection,
                  lambda r: corrections.append(r.msg))
    bus.subscribe(fleet_key(FLEET, "map"), OccupancyGrid, lambda r: grids.append(r.msg))
    bus.subscribe(fleet_key(FLEET, "plan"), PlanPath, lambda r: plans.append(r.msg))
    bus.subscribe(fleet_key(FLEET, "goal_status"), GoalStatus, lambda r: statuses.append(r.msg))
    try:
        with _Leader(bus) as leader:
            assert wait_until(lambda: len(corrections) >= 5 and grids, timeout_s=20.0)
            # The leader stands still and odometry is exact: the correction stays ~identity.
            last = corrections[-1].map_from_odom
            assert math.hypot(last.x_m, last.y_m) < 0.05 and abs(last.yaw_rad) < 0.02
            grid = grids[-1]
            assert grid.width * grid.height == len(grid.cells) > 0
            cells = [c - 256 if c > 127 else c for c in grid.cells]  # signed: -1 unknown
            assert any(c >= 65 for c in cells) and any(0 <= c < 50 for c in cells)

            # A late joiner asks for the map and gets it at once.
            late = ZenohBus(zenoh_settings(router), node_id="viz")
            try:
                answer = late.query(fleet_key(FLEET, "map"), OccupancyGrid, timeout_s=3.0)
            finally:
                late.close()
            assert answer and answer[0].width > 0 and answer[0].resolution_m == pytest.approx(0.05)

            # Goals: a reachable one, then one against the bottom wall (inside the inflation).
            bus.publish(fleet_key(FLEET, "goals"), GoalList(goals=(
                Goal(name="A", x_m=4.0, y_m=1.0), Goal(name="W", x_m=3.0, y_m=0.05))))
            assert wait_until(lambda: any(p.goal_name == "A" and len(p.poses) >= 2
                                          for p in plans), timeout_s=10.0)
            path = next(p for p in plans if p.goal_name == "A" and p.poses)
            assert math.hypot(path.poses[-1].x_m - 4.0, path.poses[-1].y_m - 1.0) < 1e-6
            assert math.hypot(path.poses[0].x_m - 2.4, path.poses[0].y_m - 0.6) < 1e-6
            leader.pose = (3.95, 1.0, 0.0)
            assert wait_until(lambda: any(s.goal_name == "A" and s.state is GoalState.REACHED
                                          for s in statuses), timeout_s=10.0)
            assert wait_until(lambda: any(s.goal_name == "W"
                                          and s.state is GoalState.UNREACHABLE
                                          for s in statuses), timeout_s=10.0)
            reason = next(s.reason for s in statuses if s.state is GoalState.UNREACHABLE)
            assert "obstacle" in reason
            # No goal left: the plan is an empty path (stand still, stay supervised).
            n = len(plans)
            assert wait_until(lambda: len(plans) > n + 1 and not plans[-1].poses, timeout_s=5.0)
    finally:
        bus.close()
    stats = service.stats
    assert stats.scans_processed >= 5 and stats.scans_rejected == 0


def _start_offboard(router: RouterProcess, processes: ProcessGroup) -> subprocess.Popen[bytes]:
    cfg = processes.log_dir / "offboard.toml"
    cfg.write_text(f'fleet = "{FLEET}"\nleader = "r0"\n\n[zenoh]\nconnect = ["{router.endpoint}"]\n')
    return processes.start(
        [sys.executable, "-m", "convoy_runtime.cli.main", "offboard", "--config", str(cfg)],
        log_path=processes.log_dir / "offboard.log")


def test_leader_stops_within_2_s_when_the_planner_dies(router: RouterProcess,
                                                       processes: ProcessGroup) -> None:
    proc = _start_offboard(router, processes)
    bus = ZenohBus(zenoh_settings(router), node_id="r0")
    try:
        settings = AgentSettings.model_validate({
            "fleet": FLEET, "robot_id": "r0", "role": "leader",
            "leader": {"source": "planner"}})
        leader = LeaderRole(settings, bus)
        assert wait_until(lambda: bool(bus.present(fleet_key(FLEET, "offboard/alive"),
                                                   timeout_s=0.5)), timeout_s=30.0)
        pose = Pose2D(x_m=0.0, y_m=0.0)
        plans: list[Received[PlanPath]] = []
        bus.subscribe(fleet_key(FLEET, "plan"), PlanPath, plans.append)

        def moving() -> bool:
            bus.publish(robot_key(FLEET, "r0", "pose"), PoseEstimate(pose=pose, sender="r0"))
            bus.publish(fleet_key(FLEET, "goals"), GoalList(goals=(
                Goal(name="far", x_m=5.0, y_m=0.0),)))
            return leader.command(pose, now_mono_ns=time.monotonic_ns())[0] > 0.05

        assert wait_until(moving, timeout_s=20.0, poll_s=0.2)
        proc.send_signal(signal.SIGKILL)  # the laptop's process dies without a word
        killed_ns = time.monotonic_ns()
        proc.wait(timeout=5.0)

        def stopped() -> bool:
            bus.publish(robot_key(FLEET, "r0", "pose"), PoseEstimate(pose=pose, sender="r0"))
            return leader.command(pose, now_mono_ns=time.monotonic_ns()) == (0.0, 0.0)

        assert wait_until(stopped, timeout_s=10.0, poll_s=0.05)
        # The plan was fresh when the planner died, so the stop comes from the silence; and a
        # leader's tick 2 s after the kill stops it (judged at that instant of the leader's
        # clock, not at when this thread got round to looking).
        age = leader.command_age_s(killed_ns)
        assert age is not None and age < 1.0, age
        assert leader.command(pose, now_mono_ns=killed_ns + 2_000_000_000) == (0.0, 0.0)
    finally:
        bus.close()


def test_service_shuts_down_cleanly_on_sigterm(router: RouterProcess,
                                               processes: ProcessGroup) -> None:
    proc = _start_offboard(router, processes)
    bus = ZenohBus(zenoh_settings(router), node_id="probe")
    try:
        assert wait_until(lambda: bool(bus.present(fleet_key(FLEET, "offboard/alive"),
                                                   timeout_s=0.5)), timeout_s=30.0)
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=10.0) == 0
        assert wait_until(lambda: not bus.present(fleet_key(FLEET, "offboard/alive"),
                                                  timeout_s=0.5), timeout_s=5.0)
    finally:
        bus.close()
