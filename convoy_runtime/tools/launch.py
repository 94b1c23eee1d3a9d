"""Launch a simulated fleet on this machine: router, world and agents as separate processes.

Used by ``convoy demo``, the integration tests and the process benchmarks, so that each of
them starts the fleet the same way::

    plan = plan_fleet(FleetOptions(followers=2), out_dir)
    with Fleet(plan) as fleet:          # router, world, agents; a bus client for the caller
        fleet.publish_topology()
        ...

With ``FleetOptions(offboard=True)`` the offboard service (mapper + planner) runs too, started
after the world; ``lidar=True`` gives the leader a virtual URG-04LX (``convoy demo --explore``).

Every child dies with its parent (``PR_SET_PDEATHSIG``) and :meth:`Fleet.close` stops them
agents first, so nothing is left behind.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

from convoy_runtime.engine.config import to_toml
from convoy_runtime.engine.proc import (
    Child,
    Lifecycle,
    ProcessGroup,
    free_tcp_port,
    python_command,
    tcp_port_or_free,
    wait_for_port,
)
from convoy_runtime.engine.topology import fixed_topology
from convoy_runtime.tools.report import Track
from protocols.keys import fleet_key, robot_wildcard, sim_events_key, sim_truth_wildcard
from protocols.messages import (
    ConvoyTopology,
    GroundTruth,
    RobotStatus,
    SimEvent,
    SimEventKind,
)

log = logging.getLogger(__name__)

ROBOT_RADIUS_M = 0.08
"""Simulated robots are 16 cm across (small two-wheel robots with a caster, as in the paper)."""


@dataclass(kw_only=True)
class ConvoyOptions:
    """What every convoy run chooses: how many followers, their control law and its gains,
    the time gap T, the leader's course, the fleet's name and the seed."""

    followers: int = 4
    controller: str = "default"
    delay_s: float = 3.0
    course: str = "lab"
    fleet: str = "demo"
    k1: float = 1.0
    k2: float = 1.0
    seed: int = 0

    def convoy_options(self) -> dict[str, Any]:
        """These fields as keyword arguments (for the options of another run)."""
        return {f.name: getattr(self, f.name) for f in fields(ConvoyOptions)}


@dataclass(kw_only=True)
class FleetOptions(ConvoyOptions):
    """What fleet to start."""

    map_file: str = "lab"
    start_x_m: float = 3.0
    start_y_m: float = 1.0
    """The leader's start; the followers stand behind it along -x, all heading +x."""
    spacing_m: float | None = None
    """Centre distance between neighbours at start (None: ``v₀·T`` of the course, never
    closer than the safety distance plus a margin)."""
    start_delay_s: float = 2.0
    leader_source: str = "course"
    camera: bool = True
    """The last follower carries a (simulated) camera streaming JPEG frames, as in the paper."""
    secure: bool = False
    """Mutual TLS with per-node certificates and the default-deny router ACL
    (:mod:`convoy_runtime.tools.security`); certificates are made in ``<out>/certs``."""
    agent_overrides: dict[str, Any] = field(default_factory=dict)
    """Extra agent config, section → {key: value}, merged into every agent's file."""
    world_overrides: dict[str, Any] = field(default_factory=dict)
    robot_overrides: dict[str, dict[str, Any]] = field(default_factory=dict)
    """Per-robot agent config, robot id → section → {key: value}, merged after
    ``agent_overrides`` (e.g. only the leader tracks the planner)."""
    lidar: bool = False
    """The leader carries a virtual URG-04LX: the world serves it on a free port and the
    leader's ``[lidar] port`` points there."""
    offboard: bool = False
    """Run the offboard service (``convoy offboard``) for the leader, after the world."""
    offboard_overrides: dict[str, Any] = field(default_factory=dict)
    """Extra offboard service config, section → {key: value}."""
    router_port: int | None = None
    """The router's port on 127.0.0.1 if it is free when the fleet is planned, else a free
    one (None: always a free one). ``convoy demo`` asks for 7447, the operator tools' default."""


@dataclass
class FleetPlan:
    """Ports, positions and config files of one fleet."""

    options: FleetOptions
    out_dir: Path
    robot_ids: list[str]
    router_endpoint: str
    config_files: dict[str, Path]
    arduino_ports: dict[str, int]
    course_duration_s: float
    certs_dir: Path | None = None
    """Secure mode: the fleet's certificates (None: plain TCP)."""
    lidar_port: int | None = None
    """The leader's virtual URG-04LX port (None: no scanner)."""
    offboard_stats_file: Path | None = None
    """Where the offboard service writes its final counters (None: no offboard service)."""

    @property
    def router_port(self) -> int:
        """The router's TCP port."""
        return int(self.router_endpoint.rsplit(":", 1)[1])


def _merge(base: dict[str, Any], extra: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for key, value in extra.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = _merge(out[key], value)
        else:
            out[key] = value
    return out


def plan_fleet(opts: FleetOptions, out_dir: Path) -> FleetPlan:
    """Choose ports and start positions and write every process's config file.

    Followers start on the leader's straight pre-history, ``opts.spacing_m`` apart (default
    ``v₀·T``, never closer than the safety distance plus a margin).
    """
    from convoy_runtime.engine.course import load_course

    cfg_dir = out_dir / "config"
    cfg_dir.mkdir(parents=True, exist_ok=True)
    course = load_course(opts.course)
    v0 = next((s.v_mps for s in course.segments if s.v_mps > 0), 0.15)
    spacing_m = (opts.spacing_m if opts.spacing_m is not None
                 else max(v0 * opts.delay_s, 0.15 + 2 * ROBOT_RADIUS_M + 0.1))
    router_port = (free_tcp_port() if opts.router_port is None
                   else tcp_port_or_free(opts.router_port))
    endpoint = f"tcp/127.0.0.1:{router_port}"
    ids = [f"r{i}" for i in range(opts.followers + 1)]
    geometry = {"radius_m": ROBOT_RADIUS_M}
    robots: list[dict[str, Any]] = []
    files: dict[str, Path] = {}
    ports: dict[str, int] = {}
    lidar_port = free_tcp_port() if opts.lidar else None
    camera_port = free_tcp_port() if opts.camera and len(ids) > 1 else None
    for i, rid in enumerate(ids):
        port = free_tcp_port()
        ports[rid] = port
        x = round(opts.start_x_m - i * spacing_m, 4)
        robot: dict[str, Any] = {"id": rid, "x_m": x, "y_m": opts.start_y_m, "yaw_rad": 0.0,
                                 "arduino_port": port}
        if i == 0 and lidar_port is not None:
            robot.update(lidar=True, lidar_port=lidar_port)
        last = i == len(ids) - 1 and camera_port is not None
        if last:
            robot.update(camera=True, camera_port=camera_port)
        robots.append(robot)
        agent = {
            "fleet": opts.fleet, "robot_id": rid, "role": "leader" if i == 0 else "follower",
            "log_level": "INFO",
            "zenoh": {"connect": [endpoint]},
            "serial": {"port": f"socket://127.0.0.1:{port}"},
            "geometry": geometry,
            "control": {"controller": opts.controller, "delay_s": opts.delay_s,
                        "k1": opts.k1, "k2": opts.k2},
            "leader": {"source": opts.leader_source, "course": opts.course,
                       "start_delay_s": opts.start_delay_s},
            "initial_pose": {"x_m": x, "y_m": opts.start_y_m, "yaw_rad": 0.0},
        }
        if i == 0 and lidar_port is not None:
            agent["lidar"] = {"port": f"socket://127.0.0.1:{lidar_port}"}
        if last:
            agent["camera"] = {"source": f"tcp://127.0.0.1:{camera_port}"}
        agent = _merge(_merge(agent, opts.agent_overrides), opts.robot_overrides.get(rid, {}))
        files[rid] = cfg_dir / f"{rid}.toml"
        files[rid].write_text(to_toml(agent))
    world = {"fleet": opts.fleet, "map_file": opts.map_file, "seed": opts.seed,
             "zenoh": {"connect": [endpoint]}, "geometry": geometry, "robots": robots}
    files["world"] = cfg_dir / "world.toml"
    files["world"].write_text(to_toml(_merge(world, opts.world_overrides)))
    stats_file = None
    if opts.offboard:
        # The planner keeps the leader's whole body (plus a little) off the inflated walls.
        offboard = {"fleet": opts.fleet, "leader": ids[0], "zenoh": {"connect": [endpoint]},
                    "planner": {"robot_radius_m": ROBOT_RADIUS_M + 0.02}}
        files["offboard"] = cfg_dir / "offboard.toml"
        files["offboard"].write_text(to_toml(_merge(offboard, opts.offboard_overrides)))
        stats_file = out_dir / "offboard-stats.json"
    plan = FleetPlan(opts, out_dir, ids, endpoint, files, ports, course.duration_s,
                     lidar_port=lidar_port, offboard_stats_file=stats_file)
    if opts.secure:
        _secure(plan)
    return plan


def _secure(plan: FleetPlan) -> None:
    """Certificates for every node, a router config with mTLS + ACL, tls/ endpoints."""
    from convoy_runtime.tools.security import (
        issue_fleet,
        secure_config_file,
        secure_router_settings,
        write_router_config,
    )

    certs = plan.out_dir / "certs"
    fleet = plan.options.fleet
    issue_fleet(certs, fleet=fleet, robots=plan.robot_ids, world=["world"])
    router = secure_router_settings(certs, fleet, plan.robot_ids, [plan.router_endpoint],
                                    world=["world"])
    plan.config_files["router"] = write_router_config(
        router, plan.out_dir / "config" / "router.toml")
    for name, path in plan.config_files.items():
        if name != "router":
            secure_config_file(path, certs, name)
    plan.certs_dir = certs


@dataclass
class FleetView:
    """What a bus client has seen of the fleet (updated from transport threads)."""

    lock: threading.Lock = field(default_factory=threading.Lock)
    tracks: dict[str, Track] = field(default_factory=dict)
    status: dict[str, RobotStatus] = field(default_factory=dict)
    status_mono_s: dict[str, float] = field(default_factory=dict)
    collisions: list[SimEvent] = field(default_factory=list)
    sim_offset_s: float | None = None
    """``time.monotonic()`` minus the world's simulated time, taken at the first ground truth
    (maps a launcher-side event time onto the tracks' time line)."""

    def on_truth(self, rec: Any) -> None:
        msg: GroundTruth = rec.msg
        with self.lock:
            if self.sim_offset_s is None:
                self.sim_offset_s = time.monotonic() - msg.sim_time_s
            track = self.tracks.setdefault(msg.robot_id, Track(msg.robot_id))
            if track.t_s and msg.sim_time_s <= track.t_s[-1]:
                return
            track.add(msg.sim_time_s, msg.pose.x_m, msg.pose.y_m, msg.pose.yaw_rad,
                      msg.twist.v_mps)

    def on_status(self, rec: Any) -> None:
        with self.lock:
            self.status[rec.msg.robot_id] = rec.msg
            self.status_mono_s[rec.msg.robot_id] = time.monotonic()

    def on_event(self, rec: Any) -> None:
        if rec.msg.kind in (SimEventKind.COLLISION_ROBOT, SimEventKind.COLLISION_WALL):
            with self.lock:
                self.collisions.append(rec.msg)

    def states(self) -> dict[str, str]:
        """Each robot's latest reported state."""
        with self.lock:
            return {rid: st.state.value for rid, st in self.status.items()}

    def position_at(self, robot_id: str, mono_s: float) -> tuple[float, float] | None:
        """Where ``robot_id`` was (ground truth) at monotonic time ``mono_s``."""
        import bisect

        with self.lock:
            track = self.tracks.get(robot_id)
            if track is None or not track.t_s or self.sim_offset_s is None:
                return None
            i = min(bisect.bisect_left(track.t_s, mono_s - self.sim_offset_s), len(track.t_s) - 1)
            return track.x_m[i], track.y_m[i]

    def speed(self, robot_id: str) -> float | None:
        """A robot's latest true speed (m/s), None before any ground truth."""
        with self.lock:
            track = self.tracks.get(robot_id)
            return track.v_mps[-1] if track and track.v_mps else None

    def snapshot(self) -> dict[str, Track]:
        """A copy of every track."""
        with self.lock:
            return {
                k: Track(v.robot_id, list(v.t_s), list(v.x_m), list(v.y_m), list(v.yaw_rad),
                         list(v.v_mps))
                for k, v in self.tracks.items()
            }


class Fleet(Lifecycle):
    """The processes of a :class:`FleetPlan`, and a bus client watching them.

    Args:
        plan: from :func:`plan_fleet`.
        agents: which robots to start (default: all); others can be started later with
            :meth:`start_agent`.
        agent_env: extra environment for agent processes, robot id → {name: value}.
        agent_args: extra command-line arguments for agent processes, robot id → [args].
        on_bus: called with the launcher's bus client as soon as it is connected, before the
            world starts (a recorder that must see the whole run attaches here).
    """

    def __init__(self, plan: FleetPlan, *, agents: list[str] | None = None,
                 agent_env: dict[str, dict[str, str]] | None = None,
                 agent_args: dict[str, list[str]] | None = None,
                 on_bus: Callable[[Any], object] | None = None) -> None:
        self.plan = plan
        self.group = ProcessGroup(log_dir=plan.out_dir / "logs")
        self.view = FleetView()
        self.bus: Any = None
        self.topology_version = 0
        self._agents = list(plan.robot_ids if agents is None else agents)
        self._agent_env = agent_env or {}
        self._agent_args = agent_args or {}
        self._on_bus = on_bus
        self.children: dict[str, Child] = {}

    def start(self, *, timeout_s: float = 30.0, stop: threading.Event | None = None) -> None:
        """Start router, world, the offboard service (if planned) and agents; return once the
        world and the offboard service are up (agents may still boot).

        Raises:
            RuntimeError: a process did not come up; the message names its log file.
        """
        from convoy_runtime.engine.bus.zenoh_bus import ZenohBus
        from convoy_runtime.engine.config import ZenohSettings

        plan = self.plan
        if plan.certs_dir is not None:
            router_args = ["router", "--config", str(plan.config_files["router"])]
        else:
            router_args = ["router", "--listen", plan.router_endpoint]
        # On a preferred port the router's "listening" log line tells it from another
        # process that took the port meanwhile (see _wait_router_listening).
        self.children["router"] = self.group.start(
            "router", python_command("convoy_runtime.cli", *router_args),
            env={"CONVOY_LOG_LEVEL": "INFO"} if plan.options.router_port is not None else None)
        if not wait_for_port("127.0.0.1", plan.router_port, timeout_s=timeout_s):
            raise RuntimeError(f"the router did not come up; see {self.group.log_dir}/router.log")
        if plan.options.router_port is not None:
            self._wait_router_listening(timeout_s=timeout_s)
        fleet = plan.options.fleet
        client = ZenohSettings(connect=[plan.router_endpoint])
        if plan.certs_dir is not None:
            from convoy_runtime.tools.security import secure_settings

            # The launcher publishes the topology: it needs the operator's identity.
            client = secure_settings(plan.certs_dir, "operator", client)
        self.bus = ZenohBus(client, node_id="launcher")
        self.bus.subscribe(sim_truth_wildcard(fleet), GroundTruth, self.view.on_truth)
        self.bus.subscribe(robot_wildcard(fleet, "status"), RobotStatus, self.view.on_status)
        self.bus.subscribe(sim_events_key(fleet), SimEvent, self.view.on_event)
        if self._on_bus is not None:
            self._on_bus(self.bus)
        self.children["world"] = self.group.start(
            "world", python_command("convoy_runtime.cli", "world", "--config",
                                    str(plan.config_files["world"])))
        self._wait_alive("world", timeout_s=timeout_s, stop=stop)
        if "offboard" in plan.config_files:
            stats = ([] if plan.offboard_stats_file is None
                     else ["--stats-out", str(plan.offboard_stats_file)])
            self.children["offboard"] = self.group.start(
                "offboard", python_command("convoy_runtime.cli", "offboard", "--config",
                                           str(plan.config_files["offboard"]), *stats))
            self._wait_alive("offboard", timeout_s=timeout_s, stop=stop)
        for rid in reversed(self._agents):
            self.start_agent(rid)

    def _wait_router_listening(self, *, timeout_s: float) -> None:
        """Make sure the router answering on a preferred port is ours: it says so in its log
        once it listens, and exits if another process took the port since it was checked (the
        port then answers too, for that other process)."""
        router = self.children["router"]
        deadline = time.monotonic() + timeout_s
        while True:
            text = router.log_path.read_text() if router.log_path is not None else ""
            if "router listening on" in text or router.log_path is None:
                return
            if not router.alive:
                raise RuntimeError(
                    f"the router could not listen on {self.plan.router_endpoint}: another "
                    f"process took the port; see {router.log_path}")
            if time.monotonic() > deadline:
                raise RuntimeError(f"the router did not come up; see {router.log_path}")
            time.sleep(0.1)

    def _wait_alive(self, name: str, *, timeout_s: float, stop: threading.Event | None) -> None:
        """Wait for the ``<name>/alive`` token of a process just started."""
        alive = fleet_key(self.plan.options.fleet, f"{name}/alive")
        deadline = time.monotonic() + timeout_s
        while not self.bus.present(alive, timeout_s=0.5):
            if (time.monotonic() > deadline or not self.children[name].alive
                    or (stop is not None and stop.is_set())):
                raise RuntimeError(f"the {name} did not come up; see "
                                   f"{self.group.log_dir}/{name}.log")
            time.sleep(0.2)

    def start_agent(self, robot_id: str) -> Child:
        """Start (or restart) one robot's agent process."""
        child = self.group.start(
            robot_id, python_command("robots.agent", "--config",
                                     str(self.plan.config_files[robot_id]),
                                     *self._agent_args.get(robot_id, [])),
            env=self._agent_env.get(robot_id))
        self.children[robot_id] = child
        return child

    def publish_topology(self, columns: list[list[str]] | None = None) -> ConvoyTopology:
        """Publish a topology (default: one column of every robot, r0 leading).

        Each call with new columns bumps the version; with the same columns it republishes
        the current version (what an authority does at 1 Hz).
        """
        cols = columns or [self.plan.robot_ids]
        topo = getattr(self, "_topology", None)
        if topo is None or [list(c.robots) for c in topo.columns] != cols:
            self.topology_version += 1
            topo = fixed_topology(cols, version=self.topology_version, sender="launcher")
            self._topology = topo
        self.bus.publish(fleet_key(self.plan.options.fleet, "topology"), topo)
        return topo

    def dead(self) -> list[str]:
        """Names of the processes that have exited."""
        return [c.name for c in self.group.children if not c.alive and
                self.children.get(c.name) is c]

    def wait_for(self, predicate: Any, *, timeout_s: float, period_s: float = 0.1,
                 republish_topology: bool = True) -> bool:
        """Poll ``predicate()`` until true or ``timeout_s``; keeps the topology published."""
        deadline = time.monotonic() + timeout_s
        last = 0.0
        while time.monotonic() < deadline:
            if republish_topology and time.monotonic() - last >= 1.0:
                self.publish_topology(
                    [list(c.robots) for c in self._topology.columns]
                    if getattr(self, "_topology", None) else None)
                last = time.monotonic()
            if predicate():
                return True
            time.sleep(period_s)
        return False

    def close(self) -> None:
        """Stop every process (agents first) and close the bus client."""
        self.group.stop_all(grace_s=5.0)
        if self.bus is not None:
            self.bus.close()
            self.bus = None
