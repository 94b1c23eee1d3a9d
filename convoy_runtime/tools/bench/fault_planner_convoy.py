"""The fault benchmark's second set-up, for the faults of the offboard service:
:class:`OffboardFaultConvoy`.

The fault ``offboard_killed`` needs a leader the planner drives, so it runs on a second, smaller
set-up (:class:`OffboardFaultConvoy`: the ``room`` map, the offboard service as a process,
leader ``r0`` on ``source = "planner"`` with a virtual URG-04LX, follower ``r1``); the other
faults keep the course convoy, so their figures do not depend on it.
"""

from __future__ import annotations

import math
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

from convoy_runtime.tools.bench.fault_convoy import FLEET, RUNNING_TIMEOUT_S, FaultConvoy
from protocols.keys import fleet_key

if TYPE_CHECKING:
    from convoy_runtime.engine.proc import Child

__all__ = ["OffboardFaultConvoy"]

OFFBOARD_START_XY_M = (2.4, 0.6)
"""The planner convoy's leader in the ``room`` map, heading +x along the bottom wall."""
OFFBOARD_SPACING_M = 0.45
OFFBOARD_DELAY_S = 2.0
OFFBOARD_CRUISE_MPS = 0.2
OFFBOARD_LOOP_XY_M = ((5.0, 1.0), (5.0, 3.8), (1.0, 4.0), (1.0, 1.0))
"""Goals around the room's free middle (clear of the shelf, table, pillar and cabinet even
on an empty map, where the planner takes unknown cells as free); a lap is about 14 m."""
CRUISING_FRACTION = 0.75
"""The planner convoy is warmed up once its leader drove 0.5 m and goes this fraction of its
cruise speed."""
OFFBOARD_LAPS = 8
"""Laps of goals sent: far more than any run drives (a lap takes over a minute)."""


class OffboardFaultConvoy(FaultConvoy):
    """A leader driven by the offboard planner, and one follower, in the ``room`` map.

    Router process, world in this process (the unknown ``room`` map; the leader carries a
    virtual URG-04LX and streams its scans), the offboard service (mapper + planner) as a
    process, leader ``r0`` on ``[leader] source = "planner"`` and follower ``r1`` as processes.
    The benchmark, as the operator, sends a loop of goals around the room once the service is
    up, and sends the rest of the loop again after the service was restarted (a new service
    starts with no goals and an empty map, as after a laptop crash). As in the course convoy,
    ``r1`` stamps with the +0.2 s clock offset and every agent runs with ``cmd_ttl_ms`` 250.

    Args:
        out_dir: where configs and process logs go (a temporary directory if None).
    """

    MIN_FOLLOWERS = 1

    def __init__(self, *, out_dir: Path | None = None) -> None:
        super().__init__(out_dir=out_dir, followers=1, delay_s=OFFBOARD_DELAY_S)
        self.offboard: Child | None = None
        self._offboard_starts = 0
        self._goal_names = [f"L{lap}{corner}" for lap in range(OFFBOARD_LAPS)
                            for corner in "abcd"]
        self._active_goal: str | None = None

    def start(self) -> None:
        """Start everything; returns once the leader drives at cruise speed on the planner's
        path (the service has then mapped for a few seconds), not at its first metre.

        Raises:
            RuntimeError: a process did not come up, or the leader never reached cruise speed.
        """
        super().start()
        leader = self.robot_ids[0]
        since_s = time.monotonic()
        deadline = since_s + RUNNING_TIMEOUT_S
        while time.monotonic() < deadline:
            window = self.samples(since_s, time.monotonic())
            if window and math.hypot(window[-1].x_m[leader] - window[0].x_m[leader],
                                     window[-1].y_m[leader] - window[0].y_m[leader]) >= 0.5 \
                    and window[-1].v_mps[leader] >= CRUISING_FRACTION * OFFBOARD_CRUISE_MPS:
                return
            time.sleep(0.1)
        raise RuntimeError(f"the planner's leader never cruised ({self.describe_robots()}); "
                           f"see the logs in {self.out_dir / 'logs'}{self.log_warnings()}")

    def _write_configs(self) -> tuple[list[str], str, dict[str, Path]]:
        from convoy_runtime.engine.config import to_toml
        from convoy_runtime.engine.proc import free_tcp_port
        from convoy_runtime.tools.demo import ROBOT_RADIUS_M

        self.radius_m = ROBOT_RADIUS_M
        cfg = self.out_dir / "config"
        cfg.mkdir(parents=True, exist_ok=True)
        endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
        zenoh = {"connect": [endpoint]}
        geometry = {"radius_m": ROBOT_RADIUS_M}
        ids = [f"r{i}" for i in range(self.followers + 1)]
        lidar_port = free_tcp_port()
        x0, y0 = OFFBOARD_START_XY_M
        robots: list[dict[str, Any]] = []
        files: dict[str, Path] = {}
        for i, rid in enumerate(ids):
            port = free_tcp_port()
            x = round(x0 - i * OFFBOARD_SPACING_M, 4)
            robot: dict[str, Any] = {"id": rid, "x_m": x, "y_m": y0, "yaw_rad": 0.0,
                                     "arduino_port": port}
            agent: dict[str, Any] = {
                "fleet": FLEET, "robot_id": rid, "role": "leader" if i == 0 else "follower",
                "log_level": "INFO", "zenoh": zenoh,
                "serial": {"port": f"socket://127.0.0.1:{port}"}, "geometry": geometry,
                "control": {"controller": "default", "delay_s": self.delay_s},
                "initial_pose": {"x_m": x, "y_m": y0, "yaw_rad": 0.0},
            }
            if i == 0:
                robot.update({"lidar": True, "lidar_port": lidar_port})
                agent["lidar"] = {"port": f"socket://127.0.0.1:{lidar_port}"}
                agent["leader"] = {"source": "planner", "cruise_mps": OFFBOARD_CRUISE_MPS}
            robots.append(robot)
            files[rid] = cfg / f"{rid}.toml"
            files[rid].write_text(to_toml(agent))
        files["offboard"] = cfg / "offboard.toml"
        files["offboard"].write_text(to_toml({
            "fleet": FLEET, "leader": ids[0], "log_level": "INFO", "zenoh": zenoh,
            "planner": {"robot_radius_m": ROBOT_RADIUS_M + 0.02}}))
        files["world"] = cfg / "world.toml"
        files["world"].write_text(to_toml({
            "fleet": FLEET, "map_file": "room", "seed": 0, "zenoh": zenoh,
            "geometry": geometry, "robots": robots}))
        return ids, endpoint, files

    def _start_services(self) -> None:
        """The offboard service (its token on the bus) and the loop of goals sent to it."""
        from protocols.messages import GoalStatus

        assert self.bus is not None
        self.bus.subscribe(fleet_key(FLEET, "goal_status"), GoalStatus, self._on_goal_status)
        self.start_offboard()

    def _on_goal_status(self, rec: Any) -> None:
        from protocols.messages import GoalState

        if rec.msg.state is GoalState.ACTIVE:
            with self._lock:
                self._active_goal = rec.msg.goal_name

    def start_offboard(self) -> None:
        """Start (or restart) the offboard service, wait for its token, send the goals left.

        Raises:
            RuntimeError: its token did not appear within 30 s, or it refused the goals.
        """
        from convoy_runtime.engine.proc import python_command
        from convoy_runtime.tools.operator.commands import send_goals
        from protocols.messages import Goal, GoalList

        assert self.group is not None and self.bus is not None
        self._offboard_starts += 1
        name = "offboard" if self._offboard_starts == 1 else f"offboard-{self._offboard_starts}"
        self.offboard = self.group.start(name, python_command(
            "convoy_runtime.cli", "offboard", "--config", str(self._config_files["offboard"])))
        key = fleet_key(FLEET, "offboard/alive")
        deadline = time.monotonic() + 30.0
        while not self.bus.present(key, timeout_s=0.5):
            if time.monotonic() > deadline or not self.offboard.alive:
                raise RuntimeError(f"the offboard service did not come up; see "
                                   f"{self.group.log_dir}/{name}.log")
            time.sleep(0.1)
        with self._lock:
            active = self._active_goal
        first = self._goal_names.index(active) if active in self._goal_names else 0
        goals = GoalList(goals=tuple(
            Goal(name=n, x_m=OFFBOARD_LOOP_XY_M[i % 4][0], y_m=OFFBOARD_LOOP_XY_M[i % 4][1])
            for i, n in enumerate(self._goal_names) if i >= first), sender="bench")
        result = send_goals(self.bus, FLEET, goals, timeout_s=5.0)
        if not result.accepted:
            raise RuntimeError(f"the offboard service did not take the goals: {result}")

    def kill_offboard(self) -> None:
        """SIGKILL the offboard service."""
        if self.offboard is not None and self.offboard.alive:
            self.offboard.popen.kill()
            self.offboard.popen.wait(timeout=5.0)
