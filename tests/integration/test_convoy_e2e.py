"""End to end over loopback: router + world + a leader and two followers as processes.

The followers must track the leader's path, keep the safety distance, and stop (motors
commanded to zero, the board's watchdog covering) when the leader's stream stops.
"""

from __future__ import annotations

import math
import signal
import time
from pathlib import Path

import pytest

from convoy_runtime.tools.launch import ROBOT_RADIUS_M, Fleet, FleetOptions, plan_fleet
from convoy_runtime.tools.report import build_report
from protocols.keys import robot_wildcard
from protocols.messages import PoseEstimate

pytestmark = [pytest.mark.integration, pytest.mark.timeout(240)]


@pytest.fixture(scope="module")
def convoy_run(tmp_path_factory: pytest.TempPathFactory):
    """One short run of leader + 2 followers; the leader is SIGSTOPped at the end."""
    out = tmp_path_factory.mktemp("e2e")
    plan = plan_fleet(FleetOptions(followers=2, delay_s=2.5, controller="default"), out)
    fleet = Fleet(plan)
    try:
        fleet.start()
        ids = plan.robot_ids
        poses: list[PoseEstimate] = []
        assert fleet.bus is not None
        fleet.bus.subscribe(robot_wildcard(plan.options.fleet, "pose"), PoseEstimate,
                            lambda rec: poses.append(rec.msg))
        assert fleet.wait_for(lambda: fleet.view.states().get("r0") == "RUNNING"
                              and len(fleet.view.states()) == 3, timeout_s=40.0), (
            f"convoy did not start: {fleet.view.states()}; logs in {out / 'logs'}")
        # Drive the course until the last follower is round the first 90° left turn and the
        # leader has driven the straight after it (2.3 m to the course's first stop).
        assert fleet.wait_for(lambda: _turned_and_driven(fleet, ids), timeout_s=60.0), (
            f"the column did not get round the first turn; logs in {out / 'logs'}")
        driving_poses = list(poses)
        moving = {rid: fleet.view.speed(rid) for rid in ids}
        tracks_before = fleet.view.snapshot()
        # The leader's stream stops: freeze its process (no pose, no liveliness change yet).
        leader = fleet.children["r0"]
        leader.popen.send_signal(signal.SIGSTOP)
        t_freeze = time.monotonic()
        stopped = fleet.wait_for(
            lambda: all(abs(fleet.view.speed(r) or 0.0) < 0.01 for r in ids[1:]),
            timeout_s=10.0)
        t_stop = time.monotonic() - t_freeze
        # Followers that already stood (behind a leader the course had stopped) stop at once;
        # r1's HOLD comes 1.5 s after the leader's last pose either way.
        fleet.wait_for(lambda: fleet.view.states().get("r1") == "HOLD", timeout_s=5.0)
        states_after = fleet.view.states()
        leader.popen.send_signal(signal.SIGCONT)
        yield {
            "plan": plan, "fleet": fleet, "tracks": tracks_before, "moving": moving,
            "stopped": stopped, "t_stop": t_stop, "states_after": states_after,
            "tracks_after": fleet.view.snapshot(), "collisions": len(fleet.view.collisions),
            "poses": driving_poses,
        }
    finally:
        fleet.close()


TURNED_RAD = 1.45
"""Heading past which a robot is round the course's first 90° left turn."""
LEADER_DRIVEN_M = 2.2
"""Distance the leader drives before the course's first stop is 2.3 m."""


def _turned_and_driven(fleet: Fleet, ids: list[str]) -> bool:
    tracks = fleet.view.snapshot()
    last, lead = tracks.get(ids[-1]), tracks.get(ids[0])
    if last is None or lead is None or not last.yaw_rad:
        return False
    driven = sum(math.hypot(x1 - x0, y1 - y0) for x0, y0, x1, y1 in
                 zip(lead.x_m, lead.y_m, lead.x_m[1:], lead.y_m[1:], strict=False))
    return last.yaw_rad[-1] >= TURNED_RAD and driven >= LEADER_DRIVEN_M


def test_followers_track_the_leaders_path(convoy_run) -> None:
    plan = convoy_run["plan"]
    report = build_report(convoy_run["tracks"], plan.robot_ids, radius_m=ROBOT_RADIUS_M,
                          collisions=convoy_run["collisions"])
    followers = [r for r in report["robots"] if r["index"] > 0]
    assert len(followers) == 2
    for r in followers:
        assert r["distance_m"] > 1.0, f"{r['id']} barely moved: {r}"
        assert r["cross_track_max_m"] < 0.10, f"{r['id']} left the leader's path: {r}"
    assert report["collisions"] == 0


def test_followers_hand_their_reference_down(convoy_run) -> None:
    """A running follower's poses carry the point of the path its law steered to, always near
    the robot; the leader's carry none. (At T = 2.5 s and 0.15 m/s the followers run close to
    the distance guard's limit: while it slows them they hand down their poses instead.)"""
    by_robot: dict[str, list[PoseEstimate]] = {}
    for msg in convoy_run["poses"]:
        by_robot.setdefault(msg.sender, []).append(msg)
    assert set(by_robot) == {"r0", "r1", "r2"}, sorted(by_robot)
    assert all(m.reference is None for m in by_robot["r0"])
    for rid in ("r1", "r2"):
        moving = [m for m in by_robot[rid] if m.twist.v_mps > 0.05]
        with_ref = [m for m in moving if m.reference is not None]
        assert len(moving) > 100, (rid, len(moving))
        assert len(with_ref) > 5, (rid, len(with_ref), len(moving))
        for m in with_ref:
            assert m.reference is not None
            off = math.hypot(m.reference.pose.x_m - m.pose.x_m, m.reference.pose.y_m - m.pose.y_m)
            assert off <= 0.1 + 1e-9, (rid, m)


def test_followers_keep_the_safety_distance(convoy_run) -> None:
    plan = convoy_run["plan"]
    report = build_report(convoy_run["tracks_after"], plan.robot_ids, radius_m=ROBOT_RADIUS_M)
    for r in report["robots"][1:]:
        assert r["min_gap_m"] is not None and r["min_gap_m"] >= 0.15, r


def test_followers_stop_when_the_leader_stream_stops(convoy_run) -> None:
    assert convoy_run["stopped"], f"followers still moving: {convoy_run['tracks_after']}"
    # Predecessor data older than 1.5 s → controlled stop; allow the ramp-down on top.
    assert convoy_run["t_stop"] < 4.0
    # r1 lost its predecessor: latched HOLD. r2 still hears r1 (standing): it stays
    # RUNNING and stands behind it, which the speed check above covers.
    assert convoy_run["states_after"].get("r1") == "HOLD", convoy_run["states_after"]


def test_the_leader_moved_along_the_course(convoy_run) -> None:
    lead = convoy_run["tracks"]["r0"]
    dist = sum(math.hypot(lead.x_m[i + 1] - lead.x_m[i], lead.y_m[i + 1] - lead.y_m[i])
               for i in range(len(lead.t_s) - 1))
    assert dist > 2.0
    # The course turns left 90°: the leader's heading ends well away from its start.
    assert abs(lead.yaw_rad[-1] - lead.yaw_rad[0]) > 1.0


def test_no_process_left_behind(tmp_path: Path) -> None:
    plan = plan_fleet(FleetOptions(followers=1), tmp_path)
    fleet = Fleet(plan)
    fleet.start()
    pids = [c.popen.pid for c in fleet.group.children]
    fleet.close()
    for pid in pids:
        with pytest.raises(ProcessLookupError):
            import os

            os.kill(pid, 0)
