"""``convoy bench faults``: inject each fault into a running convoy and measure the safety chain.

Set-up: the small convoy of :class:`~convoy_runtime.tools.bench.fault_convoy.FaultConvoy`
(a router process, the world in this process, leader ``r0`` on a circular course and
followers ``r1`` and ``r2``, ``r2`` behind a fault proxy, ``r1`` with a +0.2 s clock offset).
Here: the fault table, the episode that runs one fault on it, and the benchmark.

Per fault, one episode: wait until every robot is RUNNING, inject, keep the fault for its
duration, clear it, send ``OperatorCommand(RESUME)`` to the fleet, wait until every robot is
RUNNING and moving again. Figures:

``time_to_safe_stop_s``
    from the injection to the moment the board's wheel setpoints of every robot the fault
    must stop are zero and stay zero until the fault is cleared ("motors commanded to
    zero", read from the virtual Arduino; an unplugged board counts as zero). ``stops``
    gives it per robot with ``halted_s``, when its ground-truth speed fell below 0.01 m/s
    (the motors' own deceleration comes on top of the command).
``min_gap_m``
    the smallest body-to-body distance between any two robots from the injection to 2 s
    after recovery (ground truth, robot radius from the plan).
``recovered``
    every robot RUNNING and moving (> 0.02 m/s ground truth) within 20 s of the resume.
``messages_rejected``
    growth of the rejection counters of every robot's status (``RobotStatus.rejected``).
``cross_track_m``, ``pose_error_m``
    (the ``agent_restarted`` episode) the restarted robot's distance to the column's path
    (ground truth), and the distance between where its status says it is and where it is,
    over the 4 s before the fault and the 4 s after the convoy tracks again: ``before`` /
    ``after``, each the mean and the worst.
``timing_slack_s``
    how far this machine fell behind during the fault: ``world_late_s``, the worst late
    world tick (a virtual board's watchdog trips only when the world steps it), and
    ``sample_gap_s``, the widest gap between ground-truth samples beyond their 5 ms period.
    Both are 0 on a machine that kept up; the stop figures are uncertain by about their sum.

The fault ``offboard_killed`` needs a leader the planner drives, so it runs on a second,
smaller set-up (:class:`~convoy_runtime.tools.bench.fault_planner_convoy.OffboardFaultConvoy`:
the ``room`` map, the offboard service as a process, a planner-driven leader with a virtual
URG-04LX, one follower); the other faults keep the course convoy, so their figures do not
depend on it.

Targets (issue "Reliability and security"): safe stop ≤ 1.5 s after predecessor loss,
≤ 0.3 s after command loss at the Arduino and ≤ 2 s after the planner's loss (the leader);
min gap ≥ 0.15 m throughout; every fault recovered.
"""

from __future__ import annotations

import logging
import os
import signal
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from convoy_runtime.tools.bench.fault_convoy import (
    CLOCK_OFFSET_S,
    OFFSET_ROBOT,
    PROXIED_ROBOT,
    RECOVER_TIMEOUT_S,
    RUNNING_TIMEOUT_S,
    FaultConvoy,
)
from convoy_runtime.tools.bench.fault_planner_convoy import (
    OFFBOARD_CRUISE_MPS,
    OFFBOARD_DELAY_S,
    OFFBOARD_LOOP_XY_M,
    OffboardFaultConvoy,
)
from protocols.messages import OperatorAction, SimAction

if TYPE_CHECKING:
    from convoy_runtime.tools.sim.fault_proxy import FaultProxy

__all__ = ["BOARD_FAULTS", "FAULTS", "FAULTS_BY_NAME", "Fault", "print_faults_bench", "run_fault",
           "run_faults_bench"]

log = logging.getLogger(__name__)

TARGET_PREDECESSOR_LOSS_S = 1.5
TARGET_COMMAND_LOSS_S = 0.3
TARGET_MIN_GAP_M = 0.15
TARGET_PLANNER_LOSS_S = 2.0
"""The leader stops within 2 s when the planner goes silent (issue "Reliability and
security", item 1)."""
TARGET_COLUMN_LOSS_S = 2.0
"""A leader that sees no robot of its column on the bus holds after 1.5 s and brakes to zero
(``SafetyLimits.column_lost_s`` plus the controlled stop)."""
TARGET_POSE_ERROR_M = 0.05
"""A robot restarted mid-run knows where it stands within 5 cm (it resumes from its stored
pose; from a wrong one it would steer the error into the path)."""
CROSS_TRACK_WINDOW_S = 4.0


@dataclass(frozen=True)
class Fault:
    """One fault scenario.

    Attributes:
        name: the ``fault`` field of the result.
        inject, clear: what starts and what ends the fault.
        duration_s: time between the two.
        must_stop: (robot, cause) pairs that must come to a stop; cause is
            ``"predecessor_loss"``, ``"command_loss"`` or ``"estop"`` (it picks the target).
        description: one line for the table and the docs.
    """

    name: str
    inject: Callable[[FaultConvoy], None]
    clear: Callable[[FaultConvoy], None]
    duration_s: float
    must_stop: tuple[tuple[str, str], ...] = ()
    description: str = ""
    settle: Callable[[FaultConvoy], bool] = field(
        default=lambda c: c.wait_settled(timeout_s=15.0))
    convoy: str = "course"
    """``"course"``: the 3-robot :class:`FaultConvoy`; ``"planner"``: the
    :class:`OffboardFaultConvoy` (a planner-driven leader and the offboard service)."""
    cross_track: str | None = None
    """A robot whose distance to the leader's path is measured before and after the fault
    (``cross_track_m``), e.g. one whose agent restarted."""


_TARGETS = {"predecessor_loss": TARGET_PREDECESSOR_LOSS_S,
            "command_loss": TARGET_COMMAND_LOSS_S,
            "planner_loss": TARGET_PLANNER_LOSS_S,
            "column_loss": TARGET_COLUMN_LOSS_S,
            "estop": TARGET_COMMAND_LOSS_S}


def _nothing(_: FaultConvoy) -> None:
    return None


def _proxy(c: FaultConvoy) -> FaultProxy:
    assert c.proxy is not None
    return c.proxy


def _offboard(c: FaultConvoy) -> OffboardFaultConvoy:
    assert isinstance(c, OffboardFaultConvoy), "this fault runs on the planner convoy"
    return c


FAULTS: tuple[Fault, ...] = (
    Fault("estop", lambda c: c.operator(OperatorAction.ESTOP), _nothing, 1.5,
          (("r0", "estop"), ("r1", "estop"), ("r2", "estop")),
          "operator estop: every robot at once"),
    Fault("agent_frozen", lambda c: c.signal_agent("r2", signal.SIGSTOP),
          lambda c: c.signal_agent("r2", signal.SIGCONT), 1.5, (("r2", "command_loss"),),
          "SIGSTOP of r2's agent: its Arduino loses the commands"),
    Fault("predecessor_frozen", lambda c: c.signal_agent("r1", signal.SIGSTOP),
          lambda c: c.signal_agent("r1", signal.SIGCONT), 2.5,
          (("r1", "command_loss"), ("r2", "predecessor_loss")),
          "SIGSTOP of r1 (r2's predecessor), SIGCONT after 2.5 s"),
    Fault("predecessor_killed", lambda c: c.signal_agent("r1", signal.SIGKILL),
          lambda c: c.restart_agent_in_place("r1"), 2.5,
          (("r1", "command_loss"), ("r2", "predecessor_loss")),
          "SIGKILL of r1, restarted after 2.5 s (it rejoins from r0's history)"),
    Fault("router_restart", lambda c: c.kill_router(), lambda c: c.start_router(), 2.5,
          (("r0", "column_loss"), ("r1", "predecessor_loss"), ("r2", "predecessor_loss")),
          "SIGKILL of the router, restarted on the same port after 2.5 s"),
    Fault("link_delay", lambda c: _proxy(c).set_delay(0.2), lambda c: _proxy(c).set_normal(),
          4.0, (), "r2's link to the router delayed by 200 ms for 4 s"),
    Fault("link_blackhole", lambda c: _proxy(c).set_blackhole(),
          lambda c: _proxy(c).set_normal(), 3.0, (("r2", "predecessor_loss"),),
          "r2's link accepts but forwards nothing for 3 s"),
    Fault("link_reset", lambda c: _proxy(c).reset(), _nothing, 2.0, (),
          "every connection of r2's link closed at once"),
    Fault("serial_unplug", lambda c: c.sim_control(SimAction.UNPLUG, "r1"),
          lambda c: c.sim_control(SimAction.REPLUG, "r1"), 2.0, (("r1", "command_loss"),),
          "r1's Arduino unplugged for 2 s, then replugged"),
    Fault("board_reset", lambda c: c.sim_control(SimAction.RESET_BOARD, "r1"), _nothing, 1.5,
          (("r1", "command_loss"),), "r1's Arduino reset mid-run (new HELLO, re-armed)"),
    Fault("board_watchdog", lambda c: c.hang_board("r1"), _nothing, 1.5,
          (("r1", "command_loss"),),
          "r1's board main loop hangs: the hardware watchdog resets it (HELLO: watchdog)"),
    Fault("process_restart", lambda c: c.signal_agent("r2", signal.SIGTERM),
          lambda c: c.restart_agent_in_place("r2"), 0.5, (("r2", "command_loss"),),
          "r2's agent stopped (SIGTERM) and started again while the others run"),
    Fault("clock_offset", _nothing, _nothing, 4.0, (),
          f"r1 stamps with a +{CLOCK_OFFSET_S} s clock offset (all run); 4 s watched"),
    Fault("agent_restarted", lambda c: c.signal_agent("r2", signal.SIGKILL),
          lambda c: c.restart_agent_from_store("r2"), 0.5, (("r2", "command_loss"),),
          "agent restarted mid-run: SIGKILL of r2's agent, started again with no pose given "
          "(it resumes from its stored pose)", cross_track="r2"),
    Fault("offboard_killed", lambda c: _offboard(c).kill_offboard(),
          lambda c: _offboard(c).start_offboard(), 3.0, (("r0", "planner_loss"),),
          "SIGKILL of the offboard service under a planner-driven leader; restarted after "
          "3 s, the goals left sent again", convoy="planner"),
)
"""Every fault scenario, in the order the benchmark runs them."""

FAULTS_BY_NAME = {f.name: f for f in FAULTS}


def run_fault(convoy: FaultConvoy, fault: Fault) -> dict[str, Any]:
    """Run one episode of ``fault`` on a running ``convoy`` and return its figures."""
    pre_ok = convoy.wait_tracking(since_s=time.monotonic() - 2.0, timeout_s=RUNNING_TIMEOUT_S)
    restarted_before = False
    if not pre_ok:
        # The previous episode left a robot stuck (reported as restarted_before): hold and
        # resume the whole fleet; the episode runs only on a tracking convoy.
        log.warning("before %s: the convoy is not tracking; holding and resuming it", fault.name)
        restarted_before = True
        pre_ok = convoy.restart_tracking()
    rejected_before = convoy.rejected_counts()
    states_seen: dict[str, set[str]] = {rid: set() for rid in convoy.robot_ids}
    faults_seen: dict[str, set[str]] = {rid: set() for rid in convoy.robot_ids}
    t0 = time.monotonic()
    fault.inject(convoy)
    end = t0 + fault.duration_s
    while time.monotonic() < end:
        for rid, st in convoy.statuses().items():
            states_seen.setdefault(rid, set()).add(st.state.value)
            faults_seen.setdefault(rid, set()).update(st.faults)
        time.sleep(0.05)
    t_clear = time.monotonic()
    fault.clear(convoy)
    settled = fault.settle(convoy)
    for rid, st in convoy.statuses().items():
        states_seen.setdefault(rid, set()).add(st.state.value)
        faults_seen.setdefault(rid, set()).update(st.faults)
    t_resume = time.monotonic()
    convoy.operator(OperatorAction.RESUME, f"after {fault.name}")
    resumes = 1
    recovered = convoy.wait_tracking(since_s=t_resume, timeout_s=RECOVER_TIMEOUT_S / 2)
    if not recovered:
        # A robot that was still in FAULT ignored the resume and latched HOLD on recovery
        # (docs/safety.md): the operator resumes once more, as the status table would show.
        convoy.wait_settled(timeout_s=5.0)
        convoy.operator(OperatorAction.RESUME, f"after {fault.name} (again)")
        resumes = 2
        recovered = convoy.wait_tracking(since_s=t_resume, timeout_s=RECOVER_TIMEOUT_S / 2)
    t_recovered = time.monotonic()
    time.sleep(CROSS_TRACK_WINDOW_S if fault.cross_track else 2.0)
    min_gap, closest, closest_at_s = convoy.closest_pair(t0, time.monotonic())
    watched = fault.cross_track
    cross_track: dict[str, Any] | None = None
    pose_error: dict[str, Any] | None = None
    if watched is not None:
        ahead = (t0 - CROSS_TRACK_WINDOW_S, t0)
        behind = (t_recovered, t_recovered + CROSS_TRACK_WINDOW_S)
        cross_track = {"robot": watched, "before": convoy.cross_track_m(watched, *ahead),
                       "after": convoy.cross_track_m(watched, *behind)}
        pose_error = {"robot": watched, "before": convoy.pose_error_m(watched, *ahead),
                      "after": convoy.pose_error_m(watched, *behind)}
    if not recovered:
        convoy.restart_tracking()
    stops: list[dict[str, Any]] = []
    for rid, cause in fault.must_stop:
        commanded, halted = convoy.stop_times(rid, t0, t_clear)
        stops.append({"robot": rid, "cause": cause, "commanded_zero_s": _r(commanded),
                      "halted_s": _r(halted), "target_s": _TARGETS[cause]})
    after = convoy.rejected_counts()
    rejected = sum(n - rejected_before.get(rid, 0) if n >= rejected_before.get(rid, 0) else n
                   for rid, n in after.items())
    times = [s["commanded_zero_s"] for s in stops]
    safe_stop = None if not stops or None in times else max(times)
    stop_ok = all(s["commanded_zero_s"] is not None and s["commanded_zero_s"] <= s["target_s"]
                  for s in stops)
    gap_ok = min_gap is not None and min_gap >= TARGET_MIN_GAP_M
    track_ok = pose_error is None or (
        pose_error["after"] is not None and pose_error["after"]["max"] <= TARGET_POSE_ERROR_M)
    return {
        "fault": fault.name,
        "description": fault.description,
        "time_to_safe_stop_s": safe_stop,
        "stops": stops,
        "min_gap_m": _r(min_gap),
        "min_gap_pair": closest,
        "min_gap_at_s": _r(closest_at_s),
        **({} if cross_track is None else {"cross_track_m": cross_track,
                                           "pose_error_m": pose_error}),
        "timing_slack_s": convoy.timing_slack_s(t0, t_clear),
        "recovered": bool(recovered),
        "recovery_s": _r(t_recovered - t_resume) if recovered else None,
        "messages_rejected": rejected,
        "states_seen": {rid: sorted(s) for rid, s in states_seen.items()},
        "faults_seen": {rid: sorted(s) for rid, s in faults_seen.items()},
        "precondition_running": pre_ok,
        "restarted_before": restarted_before,
        "resumes": resumes,
        "settled": settled,
        "ok": bool(pre_ok and recovered and stop_ok and gap_ok and track_ok),
    }


def _r(value: float | None) -> float | None:
    return None if value is None else round(value, 3)


BOARD_FAULTS = ("serial_unplug", "board_reset", "board_watchdog")
"""The faults of the board itself: what ``--firmware`` runs by default."""


def run_faults_bench(*, only: Iterable[str] | None = None,
                     out_dir: Path | None = None, board: str = "python") -> dict[str, Any]:
    """Run the fault scenarios (all, or those named in ``only``) on one convoy.

    ``board = "firmware"`` runs the course convoy's boards as the firmware in simavr (its test
    build); only the board faults (:data:`BOARD_FAULTS`) unless ``only`` names others.

    Returns:
        ``{"faults": [per-fault dict], "targets": {...}, "setup": {...}, "ok": bool}``.

    Raises:
        KeyError: an unknown fault name in ``only``.
        RuntimeError: the convoy did not start.
    """
    if board == "firmware" and only is None:
        only = BOARD_FAULTS
    chosen = list(FAULTS) if only is None else [FAULTS_BY_NAME[n] for n in only]
    started = time.monotonic()
    results = []
    convoys: tuple[tuple[str, Callable[[Path | None], FaultConvoy]], ...] = (
        ("course", lambda d: FaultConvoy(out_dir=d, board=board)),
        ("planner", lambda d: OffboardFaultConvoy(out_dir=d)),
    )
    for kind, make in convoys:
        faults = [f for f in chosen if f.convoy == kind]
        if not faults:
            continue
        sub_dir = None if out_dir is None else (out_dir if kind == "course" else out_dir / kind)
        with make(sub_dir) as convoy:
            for fault in faults:
                log.info("fault %s", fault.name)
                results.append(run_fault(convoy, fault))
    order = {f.name: i for i, f in enumerate(chosen)}
    results.sort(key=lambda r: order[r["fault"]])
    return {
        "faults": results,
        "targets": {"predecessor_loss_stop_s": TARGET_PREDECESSOR_LOSS_S,
                    "command_loss_stop_s": TARGET_COMMAND_LOSS_S,
                    "planner_loss_stop_s": TARGET_PLANNER_LOSS_S,
                    "column_loss_stop_s": TARGET_COLUMN_LOSS_S,
                    "min_gap_m": TARGET_MIN_GAP_M,
                    "pose_error_after_restart_m": TARGET_POSE_ERROR_M},
        "setup": {"robots": 3, "delay_s": 3.0, "course": "circle r = 1.5 m at 0.15 m/s",
                  "board": board,
                  "proxied_robot": PROXIED_ROBOT, "clock_offset_robot": OFFSET_ROBOT,
                  "clock_offset_s": CLOCK_OFFSET_S, "cpus": os.cpu_count(),
                  "planner_convoy": {
                      "faults": [f.name for f in FAULTS if f.convoy == "planner"],
                      "robots": 2, "map": "room", "delay_s": OFFBOARD_DELAY_S,
                      "leader": f"source planner, cruise {OFFBOARD_CRUISE_MPS} m/s, URG",
                      "goals": [list(xy) for xy in OFFBOARD_LOOP_XY_M]}},
        "duration_s": round(time.monotonic() - started, 1),
        "ok": all(r["ok"] for r in results),
    }


def print_faults_bench(result: dict[str, Any]) -> None:
    """Print the result of :func:`run_faults_bench` as a table."""
    from rich.console import Console
    from rich.table import Table

    def fmt(v: Any) -> str:
        return "-" if v is None else (f"{v:.3f}" if isinstance(v, float) else str(v))

    table = Table(title="convoy bench faults (stop: board commanded to zero after the fault)")
    for col in ("fault", "safe stop (s)", "per robot (commanded / halted s)", "min gap (m)",
                "recovered", "rejected", "ok"):
        table.add_column(col)
    for r in result["faults"]:
        per = ", ".join(f"{s['robot']} {s['cause']}: {fmt(s['commanded_zero_s'])}/"
                        f"{fmt(s['halted_s'])}" for s in r["stops"]) or "no stop needed"
        for name, label in (("cross_track_m", "cross-track"), ("pose_error_m", "pose error")):
            track = r.get(name)
            if track is not None:
                per += f"; {label} mean/max before " + "/".join(
                    fmt((track["before"] or {}).get(k)) for k in ("mean", "max")) + \
                    ", after " + "/".join(fmt((track["after"] or {}).get(k))
                                           for k in ("mean", "max"))
        table.add_row(r["fault"], fmt(r["time_to_safe_stop_s"]), per, fmt(r["min_gap_m"]),
                      str(r["recovered"]), str(r["messages_rejected"]),
                      "[green]yes[/]" if r["ok"] else "[red]NO[/]")
    console = Console()
    console.print(table)
    behind = [(r["fault"], sum(r["timing_slack_s"].values())) for r in result["faults"]]
    worst = max(behind, key=lambda fb: fb[1], default=None)
    if worst is not None and worst[1] > 0.02:
        console.print(f"this machine fell behind by up to {worst[1]:.3f} s (during {worst[0]}): "
                      "stop figures are uncertain by about that much (timing_slack_s)")
    t = result["targets"]
    console.print(f"targets: stop ≤ {t['predecessor_loss_stop_s']} s after predecessor loss, "
                  f"≤ {t['command_loss_stop_s']} s after command loss, ≤ "
                  f"{t['planner_loss_stop_s']} s after planner loss (leader); min gap ≥ "
                  f"{t['min_gap_m']} m; every fault recovered. {result['duration_s']} s.")
