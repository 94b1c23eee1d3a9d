"""``convoy demo``: a whole convoy on one machine, as separate OS processes over loopback.

It writes the config files of every process into ``<out>/config/``, starts a Zenoh router, the
world simulator (robots with virtual Arduinos) and one agent per robot, acts as the fleet's
topology authority, shows live progress, and at the end writes ``report.json`` and
``trajectories.png`` computed from the world's ground truth. Ctrl-C stops everything; no
process outlives the demo (every child dies with its parent).
"""

from __future__ import annotations

import logging
import math
import sys
import threading
import time
import tomllib
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path
from typing import Any

from convoy_runtime.config import dump_default_toml
from convoy_runtime.proc import ProcessGroup, free_tcp_port, python_command, wait_for_port
from convoy_runtime.report import Track, build_report, plot_speed, plot_trajectories, write_report
from protocols.keys import fleet_key, robot_wildcard, sim_events_key
from protocols.messages import (
    Column,
    ConvoyTopology,
    GroundTruth,
    RobotStatus,
    SimEvent,
    SimEventKind,
)

log = logging.getLogger(__name__)

ROBOT_RADIUS_M = 0.08
"""Demo robots are 16 cm across (small two-wheel robots with a caster, as in the paper)."""


@dataclass
class DemoOptions:
    """What ``convoy demo`` runs."""

    followers: int = 4
    duration_s: float | None = None
    """None: until the course is done and every robot has stopped (capped)."""
    headless: bool = False
    out_dir: Path | None = None
    controller: str = "default"
    delay_s: float = 3.0
    course: str = "lab"
    fleet: str = "demo"
    k1: float = 1.0
    k2: float = 1.0
    seed: int = 0


@dataclass
class _Live:
    """What the demo has seen on the bus (updated from transport threads)."""

    lock: threading.Lock = field(default_factory=threading.Lock)
    tracks: dict[str, Track] = field(default_factory=dict)
    status: dict[str, RobotStatus] = field(default_factory=dict)
    status_mono_s: dict[str, float] = field(default_factory=dict)
    collisions: list[SimEvent] = field(default_factory=list)
    t0_s: float | None = None

    def on_truth(self, rec: Any) -> None:
        msg: GroundTruth = rec.msg
        with self.lock:
            if self.t0_s is None:
                self.t0_s = msg.sim_time_s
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


def _toml(data: dict[str, Any]) -> str:
    from convoy_runtime.config import _toml_value

    lines: list[str] = []
    tables: list[tuple[str, Any]] = []
    for key, value in data.items():
        if isinstance(value, dict) or (isinstance(value, list) and value and isinstance(value[0], dict)):
            tables.append((key, value))
        else:
            lines.append(f"{key} = {_toml_value(value)}")
    for key, value in tables:
        items = value if isinstance(value, list) else [value]
        for item in items:
            lines.append("")
            lines.append(f"[[{key}]]" if isinstance(value, list) else f"[{key}]")
            for k, v in item.items():
                if isinstance(v, dict):
                    continue
                lines.append(f"{k} = {_toml_value(v)}")
            for k, v in item.items():
                if isinstance(v, dict):
                    lines.append("")
                    lines.append(f"[{key}.{k}]")
                    lines.extend(f"{kk} = {_toml_value(vv)}" for kk, vv in v.items())
    return "\n".join(lines) + "\n"


@dataclass
class DemoPlan:
    """Ports, positions and config files of one demo run."""

    out_dir: Path
    robot_ids: list[str]
    router_endpoint: str
    config_files: dict[str, Path]
    course_duration_s: float


def plan_demo(opts: DemoOptions) -> DemoPlan:
    """Choose ports and positions and write every process's config file."""
    from convoy_runtime.course import load_course

    out_dir = opts.out_dir or Path.cwd() / f"convoy-run-{datetime.now():%Y%m%d-%H%M%S}"
    cfg_dir = out_dir / "config"
    cfg_dir.mkdir(parents=True, exist_ok=True)
    course = load_course(opts.course)
    v0 = next((s.v_mps for s in course.segments if s.v_mps > 0), 0.15)
    spacing_m = max(v0 * opts.delay_s, 0.15 + 2 * ROBOT_RADIUS_M + 0.1)
    router_port = free_tcp_port()
    endpoint = f"tcp/127.0.0.1:{router_port}"
    ids = [f"r{i}" for i in range(opts.followers + 1)]
    x0, y0 = 3.0, 1.0
    geometry = {"radius_m": ROBOT_RADIUS_M}
    robots = []
    files: dict[str, Path] = {}
    for i, rid in enumerate(ids):
        port = free_tcp_port()
        x = x0 - i * spacing_m
        robots.append({"id": rid, "x_m": round(x, 4), "y_m": y0, "yaw_rad": 0.0,
                       "arduino_port": port})
        agent = {
            "fleet": opts.fleet, "robot_id": rid, "role": "leader" if i == 0 else "follower",
            "log_level": "INFO",
            "zenoh": {"connect": [endpoint]},
            "serial": {"port": f"socket://127.0.0.1:{port}"},
            "geometry": geometry,
            "control": {"controller": opts.controller, "delay_s": opts.delay_s,
                        "k1": opts.k1, "k2": opts.k2},
            "leader": {"source": "course", "course": opts.course, "start_delay_s": 2.0},
            "initial_pose": {"x_m": round(x, 4), "y_m": y0, "yaw_rad": 0.0},
        }
        path = cfg_dir / f"{rid}.toml"
        path.write_text(_agent_toml(agent))
        files[rid] = path
    world = {"fleet": opts.fleet, "map_file": "lab", "seed": opts.seed,
             "zenoh": {"connect": [endpoint]}, "geometry": geometry, "robots": robots}
    files["world"] = cfg_dir / "world.toml"
    files["world"].write_text(_world_toml(world))
    return DemoPlan(out_dir, ids, endpoint, files, course.duration_s)


def _agent_toml(agent: dict[str, Any]) -> str:
    scalars = {k: v for k, v in agent.items() if not isinstance(v, dict)}
    out = [_toml(scalars).rstrip()]
    from convoy_runtime.config import _toml_value

    for section, values in agent.items():
        if isinstance(values, dict):
            out.append(f"\n[{section}]")
            out.extend(f"{k} = {_toml_value(v)}" for k, v in values.items())
    text = "\n".join(out) + "\n"
    tomllib.loads(text)
    return text


def _world_toml(world: dict[str, Any]) -> str:
    from convoy_runtime.config import _toml_value

    out = [f"{k} = {_toml_value(v)}" for k, v in world.items()
           if not isinstance(v, dict | list) or (isinstance(v, list) and not
                                                  (v and isinstance(v[0], dict)))]
    for section in ("zenoh", "geometry"):
        out.append(f"\n[{section}]")
        out.extend(f"{k} = {_toml_value(v)}" for k, v in world[section].items())
    for robot in world["robots"]:
        out.append("\n[[robots]]")
        out.extend(f"{k} = {_toml_value(v)}" for k, v in robot.items())
    text = "\n".join(out) + "\n"
    tomllib.loads(text)
    return text


def _table(live: _Live, ids: list[str], elapsed_s: float, phase: str) -> Any:
    from rich.table import Table

    table = Table(title=f"convoy demo — {phase} — {elapsed_s:5.1f} s", expand=False)
    for col in ("robot", "role", "state", "x (m)", "y (m)", "v (m/s)", "gap (m)",
                "pred age (s)", "faults"):
        table.add_column(col)
    now = time.monotonic()
    with live.lock:
        for rid in ids:
            st = live.status.get(rid)
            tr = live.tracks.get(rid)
            if st is None:
                table.add_row(rid, "", "[dim]starting[/]", "", "", "", "", "", "")
                continue
            age = now - live.status_mono_s.get(rid, now)
            state = st.state.value if age < 2.0 else f"[red]silent {age:.0f}s[/]"
            x = f"{tr.x_m[-1]:.2f}" if tr and tr.x_m else ""
            y = f"{tr.y_m[-1]:.2f}" if tr and tr.y_m else ""
            v = f"{tr.v_mps[-1]:.2f}" if tr and tr.v_mps else ""
            gap = "" if st.gap_m is None else f"{st.gap_m:.2f}"
            pred = st.link_ages_s.get("predecessor")
            table.add_row(rid, st.role.value, state, x, y, v, gap,
                          "" if pred is None else f"{pred:.2f}",
                          ", ".join(f for f in st.faults if not f.startswith("latched"))[:40])
    return table


def run_demo(opts: DemoOptions, *, stop: threading.Event) -> dict[str, Any]:
    """Run the demo until it ends or ``stop`` is set; returns the report (also written)."""
    from rich.console import Console
    from rich.live import Live

    from convoy_runtime.bus.zenoh_bus import ZenohBus
    from convoy_runtime.config import ZenohSettings

    console = Console(stderr=False)
    plan = plan_demo(opts)
    ids = plan.robot_ids
    console.print(f"[bold]convoy demo[/]: leader + {opts.followers} followers, controller "
                  f"'{opts.controller}', T = {opts.delay_s} s, course '{opts.course}' "
                  f"({plan.course_duration_s:.0f} s); output in {plan.out_dir}")
    live = _Live()
    group = ProcessGroup(log_dir=plan.out_dir / "logs")
    bus = None
    started = time.monotonic()
    try:
        port = int(plan.router_endpoint.rsplit(":", 1)[1])
        group.start("router", python_command("convoy_runtime.cli", "router", "--listen",
                                             plan.router_endpoint))
        if not wait_for_port("127.0.0.1", port, timeout_s=15.0):
            raise RuntimeError(f"the router did not come up; see {group.log_dir}/router.log")
        bus = ZenohBus(ZenohSettings(connect=[plan.router_endpoint]), node_id="demo")
        bus.subscribe(f"convoy/@v1/{opts.fleet}/sim/truth/*", GroundTruth, live.on_truth)
        bus.subscribe(robot_wildcard(opts.fleet, "status"), RobotStatus, live.on_status)
        bus.subscribe(sim_events_key(opts.fleet), SimEvent, live.on_event)
        group.start("world", python_command("convoy_runtime.cli", "world", "--config",
                                            str(plan.config_files["world"])))
        world_alive = fleet_key(opts.fleet, "world/alive")
        deadline = time.monotonic() + 30.0
        while not bus.present(world_alive, timeout_s=0.5):
            if time.monotonic() > deadline or not group.children[-1].alive or stop.is_set():
                raise RuntimeError(f"the world did not come up; see {group.log_dir}/world.log")
            time.sleep(0.2)
        for rid in reversed(ids):
            group.start(rid, python_command("robots.agent", "--config",
                                            str(plan.config_files[rid])))
        topology = ConvoyTopology(version=1, columns=(Column(convoy_id="main", robots=tuple(ids)),),
                                  sender="demo")
        hard_cap_s = (opts.duration_s if opts.duration_s is not None
                      else plan.course_duration_s + 30.0 + 4.0 * opts.delay_s * len(ids))
        last_topology = 0.0
        still_since: float | None = None
        last_print = 0.0
        display = None if opts.headless else Live(console=console, refresh_per_second=4,
                                                  transient=False)
        if display is not None:
            display.start()
        try:
            while not stop.is_set():
                now = time.monotonic()
                elapsed = now - started
                if now - last_topology >= 1.0:
                    bus.publish(fleet_key(opts.fleet, "topology"), topology)
                    last_topology = now
                dead = [c.name for c in group.children if not c.alive]
                if dead:
                    log.error("process(es) %s exited; see %s", ", ".join(dead), group.log_dir)
                    break
                phase, done = _phase(live, ids, plan.course_duration_s)
                if done and opts.duration_s is None:
                    still_since = still_since or now
                    if now - still_since > 3.0:
                        break
                else:
                    still_since = None
                if elapsed >= hard_cap_s:
                    break
                if display is not None:
                    display.update(_table(live, ids, elapsed, phase))
                elif now - last_print >= 5.0:
                    console.print(_progress_line(live, ids, elapsed, phase), highlight=False)
                    last_print = now
                stop.wait(0.25)
        finally:
            if display is not None:
                display.update(_table(live, ids, time.monotonic() - started, "stopping"))
                display.stop()
    finally:
        group.stop_all(grace_s=5.0)
        if bus is not None:
            bus.close()
    duration = time.monotonic() - started
    return _finish(opts, plan, live, duration, console)


def _phase(live: _Live, ids: list[str], course_s: float) -> tuple[str, bool]:
    with live.lock:
        lead = live.tracks.get(ids[0])
        if lead is None or len(lead.t_s) < 2:
            return "starting", False
        moving = [i for i, v in enumerate(lead.v_mps) if v > 0.02]
        if not moving:
            return "waiting for the convoy", False
        t_start = lead.t_s[moving[0]]
        t_now = lead.t_s[-1]
        if t_now - t_start < course_s:
            return f"course {t_now - t_start:4.0f}/{course_s:.0f} s", False
        all_still = all(live.tracks.get(r) is not None and abs(live.tracks[r].v_mps[-1]) < 0.01
                        for r in ids)
        return "course done, convoy settling", all_still


def _progress_line(live: _Live, ids: list[str], elapsed: float, phase: str) -> str:
    parts = []
    with live.lock:
        for rid in ids:
            st = live.status.get(rid)
            parts.append(f"{rid}:{st.state.value if st else '-'}")
    return f"[{elapsed:5.1f} s] {phase}: " + " ".join(parts)


def _finish(opts: DemoOptions, plan: DemoPlan, live: _Live, duration_s: float,
            console: Any) -> dict[str, Any]:
    from rich.table import Table

    with live.lock:
        tracks = {k: v for k, v in live.tracks.items()}
        collisions = len(live.collisions)
    report = build_report(
        tracks, plan.robot_ids, radius_m=ROBOT_RADIUS_M, collisions=collisions,
        duration_s=duration_s,
        extra={"controller": opts.controller, "delay_s": opts.delay_s, "course": opts.course,
               "fleet": opts.fleet},
    )
    write_report(report, plan.out_dir)
    try:
        plot_trajectories(tracks, plan.robot_ids, plan.out_dir / "trajectories.png",
                          title=f"Convoy paths — controller '{opts.controller}', "
                                f"T = {opts.delay_s} s")
        last = tracks.get(plan.robot_ids[-1])
        if last is not None and last.t_s:
            plot_speed(last, plan.out_dir / "last_robot_speed.png")
    except ImportError:
        console.print("[yellow]matplotlib is not installed: no plots "
                      "(pip install 'convoy-runtime[report]')[/]")
    table = Table(title=f"convoy demo result ({duration_s:.0f} s, collisions: {collisions})")
    for col in ("robot", "role", "index", "cross-track RMS (m)", "cross-track max (m)",
                "min gap (m)", "distance (m)"):
        table.add_column(col)

    def fmt(v: Any) -> str:
        return "-" if v is None else (f"{v:.3f}" if isinstance(v, float) else str(v))

    for r in report["robots"]:
        table.add_row(r["id"], r["role"], str(r["index"]), fmt(r["cross_track_rms_m"]),
                      fmt(r["cross_track_max_m"]), fmt(r["min_gap_m"]), fmt(r["distance_m"]))
    console.print(table)
    console.print(f"report: {plan.out_dir / 'report.json'}")
    return report


def demo_ok(report: dict[str, Any], *, max_cross_track_m: float = 0.15,
            min_gap_m: float = 0.15) -> bool:
    """Whether a demo run met the convoy's targets (every follower tracked, no collision)."""
    followers = [r for r in report["robots"] if r["index"] > 0]
    return bool(followers) and report["collisions"] == 0 and all(
        r["cross_track_max_m"] is not None and r["cross_track_max_m"] <= max_cross_track_m
        and r["min_gap_m"] is not None and r["min_gap_m"] >= min_gap_m
        and r["distance_m"] > 0.5 for r in followers
    ) and math.isfinite(report["duration_s"])


__all__ = ["DemoOptions", "DemoPlan", "demo_ok", "dump_default_toml", "plan_demo", "run_demo",
           "sys"]
