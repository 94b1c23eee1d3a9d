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
import threading
import time
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path
from typing import Any

from convoy_runtime.engine.errors import ConvoyError
from convoy_runtime.tools.launch import (
    ROBOT_RADIUS_M,
    ConvoyOptions,
    Fleet,
    FleetOptions,
    FleetPlan,
    FleetView,
    plan_fleet,
)
from convoy_runtime.tools.operator import DEFAULT_ENDPOINT
from convoy_runtime.tools.report import build_report, plot_speed, plot_trajectories, write_report

log = logging.getLogger(__name__)

DEMO_ROUTER_PORT = int(DEFAULT_ENDPOINT.rsplit(":", 1)[1])
"""7447: the port ``convoy status``, ``record`` and ``viz`` connect to by default: a demo's router
takes it when it is free, so those work from a second terminal without ``--connect``."""


def endpoint_line(plan: FleetPlan, what: str = "convoy demo") -> str:
    """The first line a demo prints: its router's endpoint and how to watch it.

    Printed unwrapped (a script can take the endpoint from it); names ``--connect`` when the
    router is not on the operator tools' default port.
    """
    fleet = plan.options.fleet
    fleet_opt = "" if fleet == "demo" else f" --fleet {fleet}"
    if plan.certs_dir is not None:
        endpoint = plan.router_endpoint.replace("tcp/", "tls/", 1)
        return (f"{what}: router on {endpoint} (mutual TLS), fleet '{fleet}'; watch it from "
                f"another terminal with the operator's certificate in {plan.certs_dir} "
                "(docs/security.md)")
    if plan.router_endpoint == DEFAULT_ENDPOINT:
        watch = "convoy status / convoy record run.mcap / convoy viz"
    else:
        watch = (f"convoy status --connect {plan.router_endpoint} "
                 f"({DEFAULT_ENDPOINT} is taken)")
    return (f"{what}: router on {plan.router_endpoint}, fleet '{fleet}'; "
            f"watch it from another terminal: {watch}{fleet_opt}")


class DemoRecording:
    """``convoy demo --record``: the whole run's traffic into ``<out>/run.mcap``, and the same
    run as a ROS 2 bag in ``<out>/run_bag`` (when the ``ros2`` extra is installed).

    :meth:`attach` is given to :class:`~convoy_runtime.tools.launch.Fleet` as ``on_bus``, so the
    recording starts before the world does; :meth:`close` runs after the fleet has stopped
    and returns what was written. Every file a run is recorded into is made here (another
    format's writer attaches beside the MCAP recorder and adds its output to :meth:`close`).
    """

    def __init__(self, out_dir: Path, fleet: str) -> None:
        from convoy_runtime.tools.operator.record import McapRecorder

        self.mcap_path = out_dir / "run.mcap"
        self.fleet = fleet
        self.recorder = McapRecorder(self.mcap_path, fleet=fleet)

    def attach(self, bus: Any) -> None:
        """Feed the recorder from ``bus`` (every key and presence change of the fleet)."""
        from convoy_runtime.tools.operator.record import attach

        attach(bus, self.recorder, self.fleet)

    def close(self) -> dict[str, Path]:
        """Finish every file; returns label → path of what was written."""
        from convoy_runtime.tools.operator.record import format_bytes

        stats = self.recorder.close()
        log.info("recorded %d messages (%s) to %s", stats.messages, format_bytes(stats.bytes),
                 self.mcap_path)
        written = {"recording (MCAP)": self.mcap_path}
        bag = self.mcap_path.with_name("run_bag")
        try:
            from convoy_runtime.tools.operator.ros2.bag import export_ros2
        except ImportError as exc:  # the ros2 extra is not installed: the MCAP is still there
            log.warning("no ROS 2 bag written (%s); install convoy-runtime[ros2]", exc)
            return written
        try:
            bag_stats = export_ros2(self.mcap_path, bag)
        except ConvoyError as exc:
            log.warning("no ROS 2 bag written: %s", exc)
            return written
        log.info("wrote the ROS 2 bag %s (%d messages)", bag, bag_stats.messages)
        written["ROS 2 bag (rosbag2)"] = bag
        return written


@dataclass(kw_only=True)
class DemoOptions(ConvoyOptions):
    """What ``convoy demo`` runs."""

    duration_s: float | None = None
    """None: until the course is done and every robot has stopped (capped)."""
    headless: bool = False
    out_dir: Path | None = None
    secure: bool = False
    topology: bool = False
    """Run the topology script: index 2 leaves and re-joins at the tail, split, merge."""
    board: str = "python"
    """Every robot's board in the world: ``"python"`` or ``"firmware"`` (simavr)."""
    router_port: int | None = DEMO_ROUTER_PORT
    """The router's port when free, else a free one (see :func:`endpoint_line`)."""
    record: bool = False
    """Record the whole run into ``<out>/run.mcap`` (:class:`DemoRecording`)."""

    def fleet_options(self) -> FleetOptions:
        """The fleet this demo starts."""
        return FleetOptions(**self.convoy_options(), secure=self.secure,
                            world_overrides={"board": self.board},
                            router_port=self.router_port)


def plan_demo(opts: DemoOptions) -> FleetPlan:
    """Choose ports and positions and write every process's config file."""
    out_dir = opts.out_dir or Path.cwd() / f"convoy-run-{datetime.now():%Y%m%d-%H%M%S}"
    return plan_fleet(opts.fleet_options(), out_dir)


_POSITION_MIN_WIDTH = 96
"""Below this many terminal columns the live table leaves out x and y, so that robot, role,
state, speed, gap, the predecessor's data age and the faults stay whole."""


def _table(live: FleetView, ids: list[str], elapsed_s: float, phase: str,
           width: int | None = None) -> Any:
    from rich.table import Table

    position = width is None or width >= _POSITION_MIN_WIDTH
    table = Table(title=f"convoy demo — {phase} — {elapsed_s:5.1f} s", expand=False)
    columns = ["robot", "role", "state", *(("x\n(m)", "y\n(m)") if position else ()),
               "v\n(m/s)", "gap\n(m)", "pred age\n(s)"]
    for col in columns:
        table.add_column(col, no_wrap=True)
    table.add_column("faults", overflow="fold", min_width=6)
    now = time.monotonic()
    with live.lock:
        for rid in ids:
            st = live.status.get(rid)
            tr = live.tracks.get(rid)
            if st is None:
                table.add_row(rid, "", "[dim]starting[/]", *[""] * (len(columns) - 2))
                continue
            age = now - live.status_mono_s.get(rid, now)
            state = st.state.value if age < 2.0 else f"[red]silent {age:.0f}s[/]"
            x = f"{tr.x_m[-1]:.2f}" if tr and tr.x_m else ""
            y = f"{tr.y_m[-1]:.2f}" if tr and tr.y_m else ""
            v = f"{tr.v_mps[-1]:.2f}" if tr and tr.v_mps else ""
            gap = "" if st.gap_m is None else f"{st.gap_m:.2f}"
            pred = st.link_ages_s.get("predecessor")
            table.add_row(rid, st.role.value, state, *((x, y) if position else ()), v, gap,
                          "" if pred is None else f"{pred:.2f}",
                          ", ".join(f for f in st.faults if not f.startswith("latched")))
    return table


def run_demo(opts: DemoOptions, *, stop: threading.Event) -> dict[str, Any]:
    """Run the demo until it ends or ``stop`` is set; returns the report (also written)."""
    from rich.console import Console
    from rich.live import Live

    console = Console()
    plan = plan_demo(opts)
    ids = plan.robot_ids
    console.print(endpoint_line(plan), highlight=False, markup=False, soft_wrap=True)
    console.print(f"[bold]convoy demo[/]: leader + {opts.followers} followers, controller "
                  f"'{opts.controller}', T = {opts.delay_s} s, course '{opts.course}' "
                  f"({plan.course_duration_s:.0f} s)"
                  f"{', secure mode (mTLS + ACL)' if opts.secure else ''}; output in {plan.out_dir}")
    recording = DemoRecording(plan.out_dir, opts.fleet) if opts.record else None
    fleet = Fleet(plan, on_bus=recording.attach if recording is not None else None)
    live = fleet.view
    started = time.monotonic()
    script = None
    try:
        fleet.start(stop=stop)
        # The time limits count from here, the world up and the agents launched: starting the
        # processes takes seconds more on a loaded machine, and that is no time on the course.
        up_at = time.monotonic()
        if opts.topology:
            script = _TopologyScript(fleet, stop)
        hard_cap_s = (opts.duration_s if opts.duration_s is not None
                      else plan.course_duration_s + 30.0 + 4.0 * opts.delay_s * len(ids))
        last_topology = 0.0
        still_since: float | None = None
        last_print = 0.0
        display = None if opts.headless else Live(console=console, refresh_per_second=4)
        if display is not None:
            display.start()
        try:
            while not stop.is_set():
                now = time.monotonic()
                elapsed = now - started
                if script is None and now - last_topology >= 1.0:
                    fleet.publish_topology()
                    last_topology = now
                dead = fleet.dead()
                if dead:
                    log.error("process(es) %s exited; see %s", ", ".join(dead),
                              fleet.group.log_dir)
                    break
                phase, done = _phase(live, ids, plan.course_duration_s)
                if script is not None:
                    phase = f"{phase}; topology: {script.phase}"
                    done = done or script.finished_for_s() > 15.0
                if done and opts.duration_s is None:
                    still_since = still_since or now
                    if now - still_since > 3.0:
                        break
                else:
                    still_since = None
                if now - up_at >= hard_cap_s:
                    break
                if display is not None:
                    display.update(_table(live, ids, elapsed, phase, console.width))
                elif now - last_print >= 5.0:
                    console.print(_progress_line(live, ids, elapsed, phase), highlight=False)
                    last_print = now
                stop.wait(0.25)
        finally:
            if display is not None:
                display.update(_table(live, ids, time.monotonic() - started, "stopping",
                                      console.width))
                display.stop()
    finally:
        events = script.close() if script is not None else []
        fleet.close()
        recorded = recording.close() if recording is not None else {}
    duration = time.monotonic() - started
    return _finish(opts, plan, live, duration, console, events=events, recorded=recorded)


class _TopologyScript:
    """``--topology``: the fleet's topology manager and the leave/join/split/merge script."""

    def __init__(self, fleet: Fleet, stop: threading.Event) -> None:
        from convoy_runtime.engine.topology import TopologyManager, run_topology_script

        ids = fleet.plan.robot_ids
        self.manager = TopologyManager(fleet.bus, fleet.plan.options.fleet,
                                       columns={"main": ids}, adopt_s=0.0)
        self.manager.start()
        self.events: list[Any] = []
        self.phase = "waiting"
        self._done_at: float | None = None
        self._fleet = fleet

        def script() -> None:
            self.phase = "running"
            try:
                self.events = run_topology_script(self.manager, ids, stop)
                self.phase = "done"
            except Exception as exc:  # a refused operation ends the script, not the demo
                log.error("topology script stopped: %s", exc)
                self.events = self.manager.events()
                self.phase = f"stopped: {exc}"
            self._done_at = time.monotonic()

        self._thread = threading.Thread(target=script, name="topology-script", daemon=True)
        self._thread.start()

    def finished_for_s(self) -> float:
        """Seconds since the script ended (0 while it runs)."""
        return 0.0 if self._done_at is None else time.monotonic() - self._done_at

    def close(self) -> list[dict[str, Any]]:
        """Stop the manager; the events with where they happened, for the report."""
        self._thread.join(timeout=5.0)
        self.manager.close()
        out = []
        for ev in self.events or self.manager.events():
            where = self._fleet.view.position_at(ev.robot, ev.t_s) if ev.robot else None
            out.append({"version": ev.version, "event": ev.event, "robot": ev.robot,
                        "from_state": ev.from_state, "to_state": ev.to_state,
                        "detail": ev.detail,
                        "x_m": None if where is None else round(where[0], 3),
                        "y_m": None if where is None else round(where[1], 3)})
        return out


def _phase(live: FleetView, ids: list[str], course_s: float) -> tuple[str, bool]:
    with live.lock:
        lead = live.tracks.get(ids[0])
        if lead is None or len(lead.t_s) < 2:
            return "starting", False
        moving = [i for i, v in enumerate(lead.v_mps) if v > 0.02]
        if not moving:
            return "waiting for the convoy", False
        # The leader's own course clock when its status carries one: it stands while the
        # leader is held, so the course is not taken for done while the leader still owes part
        # of it. Else the time since the leader first moved.
        status = live.status.get(ids[0])
        if status is not None and status.course_s is not None:
            t_course = status.course_s
        else:
            t_course = lead.t_s[-1] - lead.t_s[moving[0]]
        if t_course < course_s:
            return f"course {t_course:4.0f}/{course_s:.0f} s", False
        all_still = all(live.tracks.get(r) is not None and abs(live.tracks[r].v_mps[-1]) < 0.01
                        for r in ids)
        return "course done, convoy settling", all_still


def _progress_line(live: FleetView, ids: list[str], elapsed: float, phase: str) -> str:
    parts = []
    with live.lock:
        for rid in ids:
            st = live.status.get(rid)
            parts.append(f"{rid}:{st.state.value if st else '-'}")
    return f"[{elapsed:5.1f} s] {phase}: " + " ".join(parts)


def _finish(opts: DemoOptions, plan: FleetPlan, live: FleetView, duration_s: float,
            console: Any, *, events: list[dict[str, Any]] | None = None,
            recorded: dict[str, Path] | None = None) -> dict[str, Any]:
    from rich.table import Table

    tracks = live.snapshot()
    with live.lock:
        collisions = len(live.collisions)
    report = build_report(
        tracks, plan.robot_ids, radius_m=ROBOT_RADIUS_M, collisions=collisions,
        duration_s=duration_s,
        extra={"controller": opts.controller, "delay_s": opts.delay_s, "course": opts.course,
               "fleet": opts.fleet, **({"topology_events": events} if opts.topology else {})},
    )
    write_report(report, plan.out_dir)
    figures: list[Path] = []
    try:
        markers = [(e["x_m"], e["y_m"], f"{e['event']} {e['robot']}") for e in events or []
                   if e["x_m"] is not None]
        figures.append(plot_trajectories(
            tracks, plan.robot_ids, plan.out_dir / "trajectories.png",
            title=f"Convoy paths — controller '{opts.controller}', T = {opts.delay_s} s",
            events=markers))
        last = tracks.get(plan.robot_ids[-1])
        if last is not None and last.t_s:
            figures.append(plot_speed(last, plan.out_dir / "last_robot_speed.png"))
    except ImportError:
        console.print("[yellow]matplotlib is not installed: no plots "
                      "(pip install 'convoy-runtime[report]')[/]")
    page = write_demo_page(report, plan, figures, recorded or {},
                           title=f"convoy demo{' --topology' if opts.topology else ''} — "
                                 f"{plan.out_dir.name}",
                           settings=_settings(opts))
    table = Table(title=f"convoy demo result ({duration_s:.0f} s, collisions: {collisions})")
    for col in ("robot", "role", "index", "cross-track\nRMS (m)", "cross-track\nmax (m)",
                "min gap\n(m)", "distance\n(m)"):
        table.add_column(col, no_wrap=True)

    def fmt(v: Any) -> str:
        return "-" if v is None else (f"{v:.3f}" if isinstance(v, float) else str(v))

    for r in report["robots"]:
        table.add_row(r["id"], r["role"], str(r["index"]), fmt(r["cross_track_rms_m"]),
                      fmt(r["cross_track_max_m"]), fmt(r["min_gap_m"]), fmt(r["distance_m"]))
    console.print(table)
    console.print(f"report: {page} ({plan.out_dir / 'report.json'})", soft_wrap=True)
    return report


def _settings(opts: Any) -> dict[str, Any]:
    """A demo's options as the report page lists them."""
    from dataclasses import asdict

    return {k: (str(v) if isinstance(v, Path) else v) for k, v in asdict(opts).items()
            if k not in ("headless", "out_dir")}


def write_demo_page(report: dict[str, Any], plan: FleetPlan, figures: list[Path],
                    recorded: dict[str, Path], *, title: str,
                    settings: dict[str, Any]) -> Path:
    """``<out>/report.html`` of a demo run: the report, its figures, the options, every
    process's config file and links to the run's recordings."""
    from convoy_runtime.tools.report import write_report_html

    return write_report_html(
        report, plan.out_dir / "report.html", title=title, figures=figures, settings=settings,
        config_files=sorted(plan.config_files.values()),
        links={**recorded, "report (JSON)": plan.out_dir / "report.json"})


def demo_ok(report: dict[str, Any], *, max_cross_track_m: float = 0.15,
            min_gap_m: float = 0.15) -> bool:
    """Whether a demo run met the convoy's targets (every follower tracked, no collision)."""
    followers = [r for r in report["robots"] if r["index"] > 0]
    return bool(followers) and report["collisions"] == 0 and all(
        r["cross_track_max_m"] is not None and r["cross_track_max_m"] <= max_cross_track_m
        and r["min_gap_m"] is not None and r["min_gap_m"] >= min_gap_m
        and r["distance_m"] > 0.5 for r in followers
    ) and math.isfinite(report["duration_s"])


__all__ = ["DemoOptions", "demo_ok", "plan_demo", "run_demo"]
