"""The convoy the fault benchmark (:mod:`convoy_runtime.tools.bench.faults`) injects its faults
into: :class:`FaultConvoy`, with the ground truth, statuses and stop times it measures.

Set-up: a ``convoy router`` process on a free loopback port, the world simulator (virtual
Arduinos, ground truth) in this process on its own Zenoh session, and three agent processes
(leader ``r0`` on a circular course, followers ``r1`` and ``r2``), configured by
:func:`convoy_runtime.tools.demo.plan_demo`. ``r2`` reaches the router through a
:class:`~convoy_runtime.tools.sim.fault_proxy.FaultProxy`; ``r1`` stamps its messages with a +0.2 s
clock offset (``CONVOY_TEST_CLOCK_OFFSET_S``) for the whole run, so every episode also runs
with disagreeing clocks. The world runs in this process so that the benchmark reads the
*commanded* wheel speeds of every virtual Arduino directly (sampled at 200 Hz), not only the
robots' motion.

The planner-driven set-up for ``offboard_killed`` extends it
(:mod:`convoy_runtime.tools.bench.fault_planner_convoy`).
"""

from __future__ import annotations

import contextlib
import itertools
import json
import logging
import math
import shutil
import signal
import tempfile
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from convoy_runtime.engine.proc import Lifecycle
from convoy_runtime.engine.topology import fixed_topology
from protocols.keys import fleet_key, robot_wildcard, sim_control_key
from protocols.messages import (
    OperatorAction,
    OperatorCommand,
    RobotState,
    RobotStatus,
    SimAction,
    SimControl,
)

if TYPE_CHECKING:
    from convoy_runtime.engine.bus.zenoh_bus import ZenohBus
    from convoy_runtime.engine.proc import Child, ProcessGroup
    from convoy_runtime.tools.sim.fault_proxy import FaultProxy
    from convoy_runtime.tools.sim.world_runner import WorldRunner

__all__ = ["FLEET", "FaultConvoy"]

log = logging.getLogger(__name__)

FLEET = "faults"
PROXIED_ROBOT = "r2"
OFFSET_ROBOT = "r1"
CLOCK_OFFSET_S = 0.2
SAMPLE_HZ = 200.0
STOPPED_MPS = 0.01
MOVING_MPS = 0.02
CMD_TTL_MS = 250
"""The agents' SET_WHEELS ttl here: the board's watchdog then trips 250 ms after the last
command; with the default 300 ms the stop lands at 0.30-0.31 s (the simulator's 10 ms physics
step and the 5 ms sampling come on top), on the bound rather than inside it."""
RUNNING_TIMEOUT_S = 20.0
RECOVER_TIMEOUT_S = 20.0
COURSE_TOML = """name = "circle"
description = "Faults benchmark: one slow circle, radius 1.5 m, for as long as it takes."

[[segment]]
v_mps = 0.15
omega_radps = 0.1
duration_s = 3600.0
"""


@dataclass
class _Sample:
    t_s: float
    x_m: dict[str, float]
    y_m: dict[str, float]
    v_mps: dict[str, float]
    cmd_zero: dict[str, bool]


class FaultConvoy(Lifecycle):
    """A small convoy on loopback that faults can be injected into (a context manager).

    Args:
        out_dir: where configs and process logs go (a temporary directory if None).
        followers: followers behind the leader (at least 2: the faults need a predecessor
            that has a follower).
        delay_s: the followers' time gap T.
    """

    MIN_FOLLOWERS = 2
    """The faults need a predecessor that has a follower."""

    def __init__(self, *, out_dir: Path | None = None, followers: int = 2,
                 delay_s: float = 3.0, board: str = "python") -> None:
        if followers < self.MIN_FOLLOWERS:
            raise ValueError(f"this convoy needs at least {self.MIN_FOLLOWERS} followers")
        self._tmp: tempfile.TemporaryDirectory[str] | None = None
        if out_dir is None:
            self._tmp = tempfile.TemporaryDirectory(prefix="convoy-faults-")
            out_dir = Path(self._tmp.name)
        self.out_dir = out_dir
        self.followers = followers
        self.delay_s = delay_s
        self.board = board
        """The robots' boards: "python" or "firmware" (the test build, which can hang)."""
        self.robot_ids: list[str] = []
        self.radius_m = 0.0
        self.group: ProcessGroup | None = None
        self.bus: ZenohBus | None = None
        self.runner: WorldRunner | None = None
        self.proxy: FaultProxy | None = None
        self.agents: dict[str, Child] = {}
        self._router_port = 0
        self._router_endpoint = ""
        self._router_starts = 0
        self._config_files: dict[str, Path] = {}
        self._lock = threading.Lock()
        self._samples: deque[_Sample] = deque(maxlen=int(SAMPLE_HZ * 900))
        self._status: dict[str, tuple[RobotStatus, float]] = {}
        self._status_poses: deque[tuple[float, str, float, float]] = deque(maxlen=20000)
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._restarts: dict[str, int] = {}

    # -- lifecycle --------------------------------------------------------------------------

    def start(self) -> None:
        """Start router, world, proxy and agents; returns once every robot reports RUNNING.

        Raises:
            RuntimeError: a process did not come up, or the convoy never ran.
        """
        from convoy_runtime.engine.bus.zenoh_bus import ZenohBus
        from convoy_runtime.engine.config import ZenohSettings, load_settings
        from convoy_runtime.engine.proc import ProcessGroup
        from convoy_runtime.tools.sim.world_config import WorldSettings
        from convoy_runtime.tools.sim.world_runner import WorldRunner

        self.out_dir.mkdir(parents=True, exist_ok=True)
        # A fresh run: no robot resumes from the poses a previous run stored here.
        shutil.rmtree(self.state_dir, ignore_errors=True)
        self.robot_ids, self._router_endpoint, self._config_files = self._write_configs()
        self._router_port = int(self._router_endpoint.rsplit(":", 1)[1])
        self.group = ProcessGroup(log_dir=self.out_dir / "logs")
        self.start_router()
        self.bus = ZenohBus(ZenohSettings(connect=[self._router_endpoint]), node_id="bench")
        self.bus.subscribe(robot_wildcard(FLEET, "status"), RobotStatus, self._on_status)
        world_settings = load_settings(WorldSettings, self._config_files["world"])
        self.runner = WorldRunner(world_settings, bus=self.bus)
        self.runner.start()
        self._start_services()
        for rid in reversed(self.robot_ids):
            self.start_agent(rid)
        for target, name in ((self._sample_loop, "faults-sampler"),
                             (self._topology_loop, "faults-topology")):
            thread = threading.Thread(target=target, name=name, daemon=True)
            thread.start()
            self._threads.append(thread)
        if not self.wait_tracking(since_s=time.monotonic(), timeout_s=RUNNING_TIMEOUT_S + 15):
            raise RuntimeError(f"the convoy never ran ({self.describe_robots()}); "
                               f"see the logs in {self.group.log_dir}{self.log_warnings()}")

    @property
    def state_dir(self) -> Path:
        """The agents' ``[state] dir``: where each stores its last pose."""
        return self.out_dir / "state"

    def _write_configs(self) -> tuple[list[str], str, dict[str, Path]]:
        """Write every process's config; (robot ids leader first, router endpoint, files)."""
        from convoy_runtime.tools.demo import ROBOT_RADIUS_M, DemoOptions
        from convoy_runtime.tools.launch import plan_fleet

        course = self.out_dir / "circle.toml"
        course.write_text(COURSE_TOML)
        opts = DemoOptions(followers=self.followers, out_dir=self.out_dir, fleet=FLEET,
                           delay_s=self.delay_s, course=str(course), board=self.board)
        fleet = opts.fleet_options()
        if self.board == "firmware":
            from convoy_runtime.tools.sim.firmware_board import build_firmware

            elf, _ = build_firmware(test_hooks=True)
            fleet.world_overrides["firmware"] = {"elf": str(elf)}
        plan = plan_fleet(fleet, self.out_dir)
        self.radius_m = ROBOT_RADIUS_M
        return plan.robot_ids, plan.router_endpoint, plan.config_files

    def _start_services(self) -> None:
        """What runs before the agents: here the fault proxy in front of r2's link."""
        from convoy_runtime.tools.sim.fault_proxy import FaultProxy

        self.proxy = FaultProxy(upstream_host="127.0.0.1", upstream_port=self._router_port)
        self.proxy.start()

    def close(self) -> None:
        """Stop every thread and process and close the sockets (idempotent)."""
        self._stop.set()
        for thread in self._threads:
            thread.join(timeout=5.0)
        self._threads.clear()
        if self.group is not None:
            for child in self.group.children:
                # A frozen agent cannot handle SIGTERM.
                with contextlib.suppress(ProcessLookupError):
                    child.popen.send_signal(signal.SIGCONT)
            self.group.stop_all(grace_s=5.0)
        if self.runner is not None:
            self.runner.close()
            self.runner = None
        if self.proxy is not None:
            self.proxy.close()
            self.proxy = None
        if self.bus is not None:
            self.bus.close()
            self.bus = None
        if self._tmp is not None:
            self._tmp.cleanup()
            self._tmp = None

    # -- processes --------------------------------------------------------------------------

    def start_router(self) -> None:
        """Start (or restart) the router on its fixed port.

        Raises:
            RuntimeError: it did not listen within 15 s.
        """
        from convoy_runtime.engine.proc import python_command, wait_for_port

        assert self.group is not None
        self._router_starts += 1
        name = "router" if self._router_starts == 1 else f"router-{self._router_starts}"
        self.group.start(name, python_command("convoy_runtime.cli", "router", "--listen",
                                              self._router_endpoint))
        if not wait_for_port("127.0.0.1", self._router_port, timeout_s=15.0):
            raise RuntimeError(f"the router did not come up; see {self.group.log_dir}/{name}.log")

    def kill_router(self) -> None:
        """SIGKILL the running router."""
        assert self.group is not None
        for child in self.group.children:
            if child.name.startswith("router") and child.alive:
                child.popen.kill()
                child.popen.wait(timeout=5.0)

    def start_agent(self, rid: str, *, env: dict[str, str] | None = None) -> None:
        """Start the agent of ``rid`` (again), with the proxy and clock-offset settings."""
        from convoy_runtime.engine.proc import python_command

        assert self.group is not None
        full_env = dict(env or {})
        if rid == PROXIED_ROBOT and self.proxy is not None:
            full_env["CONVOY_ZENOH__CONNECT"] = json.dumps([self.proxy.endpoint])
        if rid == OFFSET_ROBOT:
            full_env["CONVOY_TEST_CLOCK_OFFSET_S"] = str(CLOCK_OFFSET_S)
        full_env["CONVOY_SAFETY__CMD_TTL_MS"] = str(CMD_TTL_MS)
        full_env.setdefault("CONVOY_STATE__DIR", str(self.state_dir))
        n = self._restarts.get(rid, 0)
        self._restarts[rid] = n + 1
        name = rid if n == 0 else f"{rid}-{n + 1}"
        self.agents[rid] = self.group.start(
            name, python_command("robots.agent", "--config", str(self._config_files[rid])),
            env=full_env)

    def signal_agent(self, rid: str, signum: int) -> None:
        """Send ``signum`` to the agent process of ``rid``."""
        with contextlib.suppress(ProcessLookupError):
            self.agents[rid].popen.send_signal(signum)

    def restart_agent_in_place(self, rid: str) -> None:
        """Start ``rid``'s agent again (after it died) where its robot now stands.

        A fresh agent dead-reckons from ``initial_pose``; the robot's true pose is handed to
        it through ``CONVOY_INITIAL_POSE__*``, as an operator (or the offboard localizer)
        would tell a restarted robot where it is; its stored pose is removed first, so that it
        starts from that one (:meth:`restart_agent_from_store` is the restart told nothing).
        """
        assert self.runner is not None
        child = self.agents[rid]
        with contextlib.suppress(Exception):
            child.popen.wait(timeout=10.0)
        (self.state_dir / f"{rid}.pose.json").unlink(missing_ok=True)
        truth = self.runner.truth(rid)
        self.start_agent(rid, env={
            "CONVOY_INITIAL_POSE__X_M": repr(truth.pose.x_m),
            "CONVOY_INITIAL_POSE__Y_M": repr(truth.pose.y_m),
            "CONVOY_INITIAL_POSE__YAW_RAD": repr(truth.pose.yaw_rad),
        })

    def restart_agent_from_store(self, rid: str) -> None:
        """Start ``rid``'s agent again (after it died) with nothing told: it finds its pose in
        its state directory, as on a robot that systemd restarts."""
        child = self.agents[rid]
        with contextlib.suppress(Exception):
            child.popen.wait(timeout=10.0)
        self.start_agent(rid)

    def cross_track_m(self, rid: str, t0_s: float, t1_s: float) -> dict[str, float] | None:
        """Mean and worst distance of ``rid`` to the column's path in [t0_s, t1_s] (ground
        truth): the leader's positions of the two minutes before, after the start line (the
        column stands on it, behind the leader, when it starts)."""
        leader, tail = self.robot_ids[0], self.robot_ids[-1]
        with self._lock:
            first = self._samples[0] if self._samples else None
        path: list[tuple[float, float]] = []
        if first is not None:
            (x0, y0), (x1, y1) = ((first.x_m[tail], first.y_m[tail]),
                                  (first.x_m[leader], first.y_m[leader]))
            n = max(1, int(math.hypot(x1 - x0, y1 - y0) / 0.005))
            path += [(x0 + (x1 - x0) * k / n, y0 + (y1 - y0) * k / n) for k in range(n + 1)]
        path += [(s.x_m[leader], s.y_m[leader]) for s in self.samples(t0_s - 120.0, t1_s)][::4]
        window = self.samples(t0_s, t1_s)
        if not path or not window:
            return None
        dists = [min(math.hypot(s.x_m[rid] - x, s.y_m[rid] - y) for x, y in path)
                 for s in window[::20]]
        return {"mean": round(sum(dists) / len(dists), 3), "max": round(max(dists), 3)}

    def pose_error_m(self, rid: str, t0_s: float, t1_s: float) -> dict[str, float] | None:
        """Mean and worst distance between the pose ``rid``'s statuses report and its true
        pose when they arrived, in [t0_s, t1_s] (a status carries the pose of its tick)."""
        with self._lock:
            reported = [(t, x, y) for t, r, x, y in self._status_poses
                        if r == rid and t0_s <= t <= t1_s]
        window = self.samples(t0_s - 0.1, t1_s)
        if not reported or not window:
            return None
        errors = []
        for t, x, y in reported:
            s = min(window, key=lambda s: abs(s.t_s - t))
            errors.append(math.hypot(x - s.x_m[rid], y - s.y_m[rid]))
        return {"mean": round(sum(errors) / len(errors), 3), "max": round(max(errors), 3)}

    # -- bus --------------------------------------------------------------------------------

    def operator(self, action: OperatorAction, reason: str = "faults benchmark") -> None:
        """Publish an operator command to the whole fleet."""
        assert self.bus is not None
        self.bus.publish(fleet_key(FLEET, "operator"),
                         OperatorCommand(action=action, reason=reason, sender="bench"))

    def sim_control(self, action: SimAction, rid: str) -> None:
        """Send a fault-injection order to the world."""
        assert self.bus is not None
        self.bus.publish(sim_control_key(FLEET), SimControl(action=action, robot_id=rid,
                                                            sender="bench"))

    def _on_status(self, rec: Any) -> None:
        now = time.monotonic()
        with self._lock:
            self._status[rec.msg.robot_id] = (rec.msg, now)
            self._status_poses.append((now, rec.msg.robot_id, rec.msg.pose.x_m,
                                       rec.msg.pose.y_m))

    def statuses(self, *, max_age_s: float = 1.5) -> dict[str, RobotStatus]:
        """The latest status of each robot heard from within ``max_age_s``."""
        now = time.monotonic()
        with self._lock:
            return {rid: st for rid, (st, t) in self._status.items() if now - t <= max_age_s}

    def describe_robots(self) -> str:
        """One line per robot from its latest status (state, faults, link ages), or "silent",
        for error messages."""
        now = time.monotonic()
        with self._lock:
            heard = dict(self._status)
        parts = []
        for rid in self.robot_ids:
            if rid not in heard:
                parts.append(f"{rid}: silent")
                continue
            st, t = heard[rid]
            ages = ", ".join(f"{k} {v:.1f} s" for k, v in sorted(st.link_ages_s.items()))
            parts.append(f"{rid}: {st.state.value} {now - t:.1f} s ago, faults "
                         f"{list(st.faults)}, v {st.v_mps:.2f} m/s, ages [{ages}]")
        return "; ".join(parts)

    def hang_board(self, robot_id: str) -> None:
        """The board's main loop hangs: a firmware board (test build) really hangs and its
        hardware watchdog resets it; a Python board is reset with the watchdog cause."""
        from convoy_runtime.tools.sim.firmware_board import FirmwareBoard

        assert self.runner is not None
        board = self.runner.arduino(robot_id)
        if isinstance(board, FirmwareBoard):
            board.hang_main_loop()
        else:
            self.runner.reset_board(robot_id, "watchdog")

    def log_warnings(self, *, per_log: int = 6) -> str:
        """The last warnings and errors of every process log, for an error message (CI keeps
        the message, not the temporary directory)."""
        if self.group is None or self.group.log_dir is None:
            return ""
        lines = []
        for path in sorted(self.group.log_dir.glob("*.log")):
            text = path.read_text(errors="replace").splitlines()
            bad = [ln for ln in text if "WARNING" in ln or "ERROR" in ln or "Traceback" in ln]
            lines += [f"  {path.stem}: {ln[:200]}" for ln in bad[-per_log:]]
        return "\n" + "\n".join(lines) if lines else ""

    def rejected_counts(self) -> dict[str, int]:
        """Total rejections in each robot's latest status."""
        with self._lock:
            return {rid: sum(st.rejected.values()) for rid, (st, _) in self._status.items()}

    def _topology_loop(self) -> None:
        topology = fixed_topology([self.robot_ids], version=1, sender="bench")
        while not self._stop.wait(0.5):
            bus = self.bus
            if bus is None:
                return
            try:
                bus.publish(fleet_key(FLEET, "topology"), topology)
            except Exception as exc:  # the router may be down: keep trying
                log.debug("topology not published: %s", exc)

    # -- ground truth -----------------------------------------------------------------------

    def _sample_loop(self) -> None:
        period_s = 1.0 / SAMPLE_HZ
        next_s = time.monotonic()
        while not self._stop.is_set():
            runner = self.runner
            if runner is None:
                return
            sample = _Sample(time.monotonic(), {}, {}, {}, {})
            for rid in self.robot_ids:
                truth = runner.truth(rid)
                sample.x_m[rid] = truth.pose.x_m
                sample.y_m[rid] = truth.pose.y_m
                sample.v_mps[rid] = truth.twist.v_mps
                left, right = (runner.arduino(rid).wheel_setpoints_radps
                               if runner.plugged(rid) else (0.0, 0.0))
                sample.cmd_zero[rid] = left == 0.0 and right == 0.0
            with self._lock:
                self._samples.append(sample)
            next_s += period_s
            self._stop.wait(max(0.0, next_s - time.monotonic()))

    def samples(self, t0_s: float, t1_s: float) -> list[_Sample]:
        """Ground-truth samples taken in [t0_s, t1_s] (monotonic seconds)."""
        with self._lock:
            return [s for s in self._samples if t0_s <= s.t_s <= t1_s]

    def min_gap_m(self, t0_s: float, t1_s: float) -> float | None:
        """Smallest body-to-body distance between any two robots in [t0_s, t1_s]."""
        return self.closest_pair(t0_s, t1_s)[0]

    def closest_pair(self, t0_s: float, t1_s: float) -> tuple[float | None, str, float]:
        """(smallest body-to-body distance, the pair "a-b", when, s after ``t0_s``)."""
        best, pair, when = math.inf, "", 0.0
        ids = self.robot_ids
        for s in self.samples(t0_s, t1_s):
            for i, a in enumerate(ids):
                for b in ids[i + 1:]:
                    d = math.hypot(s.x_m[a] - s.x_m[b], s.y_m[a] - s.y_m[b]) - 2 * self.radius_m
                    if d < best:
                        best, pair, when = d, f"{a}-{b}", s.t_s - t0_s
        return (None if math.isinf(best) else best), pair, when

    def timing_slack_s(self, t0_s: float, t1_s: float) -> dict[str, float]:
        """How uncertain the stop times of [t0_s, t1_s] are on this machine, in seconds.

        ``world_late_s``: the worst late world tick (a board's watchdog trips when the world
        steps it); ``sample_gap_s``: the widest gap between ground-truth samples, beyond the
        sampling period. Both are 0 on a machine that kept up.
        """
        window = self.samples(t0_s, t1_s)
        gap = max((b.t_s - a.t_s for a, b in itertools.pairwise(window)), default=0.0)
        runner = self.runner
        late = runner.late_between(t0_s, t1_s) if runner is not None else 0.0
        return {"world_late_s": round(late, 3),
                "sample_gap_s": round(max(0.0, gap - 1.0 / SAMPLE_HZ), 3)}

    def stop_times(self, rid: str, t0_s: float, t1_s: float) -> tuple[float | None, float | None]:
        """(commanded zero, halted) of ``rid``, seconds after ``t0_s``, if it stayed so to t1_s.

        Commanded zero: the board's setpoints are zero from then until ``t1_s``; halted: its
        ground-truth speed is below 0.01 m/s from then until ``t1_s``. None: it was not.
        """
        window = self.samples(t0_s, t1_s)
        if not window:
            return None, None

        def settled(pred: Callable[[_Sample], bool]) -> float | None:
            if not pred(window[-1]):
                return None
            first = window[-1].t_s
            for s in reversed(window):
                if not pred(s):
                    break
                first = s.t_s
            return first - t0_s

        return (settled(lambda s: s.cmd_zero[rid]),
                settled(lambda s: abs(s.v_mps[rid]) < STOPPED_MPS))

    # -- waiting ----------------------------------------------------------------------------

    def wait_tracking(self, *, since_s: float, timeout_s: float) -> bool:
        """Wait until every robot is RUNNING and has moved (> 0.02 m/s) after ``since_s``."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline and not self._stop.is_set():
            states = self.statuses()
            if len(states) == len(self.robot_ids) and all(
                    st.state is RobotState.RUNNING for st in states.values()):
                window = self.samples(since_s, time.monotonic())
                if window and all(any(abs(s.v_mps[r]) > MOVING_MPS for s in window)
                                  for r in self.robot_ids):
                    return True
            time.sleep(0.1)
        return False

    def wait_settled(self, *, timeout_s: float) -> bool:
        """Wait until every robot reports, and none is in BOOT or FAULT (a resume sent
        before its link is back would be ignored, and the robot would then latch HOLD)."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            states = self.statuses(max_age_s=0.8)
            if len(states) == len(self.robot_ids) and not any(
                    st.state in (RobotState.BOOT, RobotState.FAULT) for st in states.values()):
                return True
            time.sleep(0.1)
        return False

    def restart_tracking(self) -> bool:
        """Hold the whole fleet, then resume it: every robot back through READY (used when a
        robot is stuck, so that the leader never laps a stopped tail on the circle)."""
        self.operator(OperatorAction.HOLD, "faults benchmark: restarting the convoy")
        time.sleep(0.5)
        self.wait_settled(timeout_s=10.0)
        t_resume = time.monotonic()
        self.operator(OperatorAction.RESUME, "faults benchmark: restarting the convoy")
        return self.wait_tracking(since_s=t_resume, timeout_s=RECOVER_TIMEOUT_S)

    def wait_statuses(self, *, timeout_s: float, robots: Iterable[str] | None = None) -> bool:
        """Wait until fresh statuses of ``robots`` (default: all) are heard."""
        wanted = set(robots if robots is not None else self.robot_ids)
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if wanted <= set(self.statuses(max_age_s=0.8)):
                return True
            time.sleep(0.1)
        return False
