"""``convoy status``: a live table of every robot present, and the offboard service's health.

Presence comes from the liveliness tokens (``<robot>/alive``, ``offboard/alive``): a robot is
listed while its token exists, whatever it publishes. The rest of a row comes from the robot's
latest ``status`` (role, index, state, gap, faults, its predecessor-data age as the robot
measured it) and its latest ``pose`` (position, speed, and the age of that pose on *this*
machine's monotonic clock, so clock offsets between machines never show up as ages).

:class:`StatusBoard` is the pure core: feed it a bus (a ``ZenohBus``, or a ``MemoryBus`` in
tests) and ask it for a :class:`BoardSnapshot`; :func:`render_table` and
:func:`snapshot_json` turn a snapshot into what the user sees.
"""

from __future__ import annotations

import threading
import time
from dataclasses import asdict, dataclass
from typing import Any

from convoy_runtime.engine.bus import Bus, Received, Subscription
from protocols.errors import KeySpaceError
from protocols.keys import fleet_key, parse_key, robot_wildcard
from protocols.messages import ConvoyTopology, PoseEstimate, RobotStatus

STALE_AFTER_S = 2.0
"""A pose or status older than this is shown as stale (agents publish poses at 20 Hz and
statuses at 2 Hz, so a healthy robot is never near it)."""


@dataclass(frozen=True)
class RobotRow:
    """What the table shows about one robot. Ages are seconds on this machine's clock."""

    robot_id: str
    present: bool
    role: str | None = None
    index: int | None = None
    state: str | None = None
    x_m: float | None = None
    y_m: float | None = None
    yaw_rad: float | None = None
    v_mps: float | None = None
    gap_m: float | None = None
    pose_age_s: float | None = None
    status_age_s: float | None = None
    predecessor: str | None = None
    predecessor_age_s: float | None = None
    """The age of the predecessor's data as the robot itself measured it (from its status)."""
    faults: tuple[str, ...] = ()
    recoveries: int = 0
    """Short stalls and lone board trips the robot went on from by itself (safety rules 3a and
    6a); a count that keeps growing points at a loaded computer or a slow serial link."""


@dataclass(frozen=True)
class BoardSnapshot:
    """The board at one instant: robots in convoy order, and the offboard service's health."""

    fleet: str
    robots: tuple[RobotRow, ...]
    offboard_present: bool
    topology_version: int | None

    def row(self, robot_id: str) -> RobotRow | None:
        """The row of ``robot_id`` (present or not), or ``None`` if never seen."""
        return next((r for r in self.robots if r.robot_id == robot_id), None)

    def absent(self, robot_ids: list[str]) -> list[str]:
        """Which of ``robot_ids`` are not present now."""
        return [rid for rid in robot_ids if (r := self.row(rid)) is None or not r.present]


class StatusBoard:
    """Collects presence, statuses, poses and the topology of one fleet from a bus.

    Callbacks run on the transport's threads and only store the latest values under a lock;
    :meth:`snapshot` builds the rows. Close it (or use it as a context manager) to undeclare.
    """

    def __init__(self, bus: Bus, fleet: str) -> None:
        self.fleet = fleet
        self._lock = threading.Lock()
        self._present: set[str] = set()
        self._seen: set[str] = set()
        self._offboard = False
        self._status: dict[str, tuple[RobotStatus, int]] = {}
        self._pose: dict[str, tuple[PoseEstimate, int]] = {}
        self._topology: ConvoyTopology | None = None
        self._subs: list[Subscription] = [
            bus.subscribe(robot_wildcard(fleet, "status"), RobotStatus, self._on_status),
            bus.subscribe(robot_wildcard(fleet, "pose"), PoseEstimate, self._on_pose),
            bus.subscribe(fleet_key(fleet, "topology"), ConvoyTopology, self._on_topology),
            bus.watch_presence(robot_wildcard(fleet, "alive"), self._on_presence),
            bus.watch_presence(fleet_key(fleet, "offboard/alive"), self._on_presence),
        ]

    # -- transport callbacks ---------------------------------------------------------------

    def _on_presence(self, key: str, alive: bool) -> None:
        try:
            parsed = parse_key(key)
        except KeySpaceError:
            return
        with self._lock:
            if parsed.robot is None:
                if parsed.subject == "offboard/alive":
                    self._offboard = alive
                return
            self._seen.add(parsed.robot)
            if alive:
                self._present.add(parsed.robot)
            else:
                self._present.discard(parsed.robot)

    def _on_status(self, rec: Received[RobotStatus]) -> None:
        with self._lock:
            self._status[rec.msg.robot_id] = (rec.msg, rec.recv_mono_ns)
            self._seen.add(rec.msg.robot_id)

    def _on_pose(self, rec: Received[PoseEstimate]) -> None:
        robot = parse_key(rec.key).robot
        if robot is None:
            return
        with self._lock:
            self._pose[robot] = (rec.msg, rec.recv_mono_ns)

    def _on_topology(self, rec: Received[ConvoyTopology]) -> None:
        with self._lock:
            if self._topology is None or rec.msg.version >= self._topology.version:
                self._topology = rec.msg

    # -- queries -----------------------------------------------------------------------------

    def snapshot(self, *, include_absent: bool = False) -> BoardSnapshot:
        """The rows of every present robot (and of robots seen before, if asked), in convoy
        order: topology order first, then by index, then by id."""
        now_ns = time.monotonic_ns()
        with self._lock:
            ids = set(self._present) | (set(self._seen) if include_absent else set())
            topo = self._topology
            rows = [self._row(rid, now_ns) for rid in ids]
            offboard = self._offboard
        ranked = {rid: i for i, rid in enumerate(
            [r for c in topo.columns for r in c.robots] if topo is not None else [])}
        rows.sort(key=lambda r: (ranked.get(r.robot_id, len(ranked)),
                                 r.index if r.index is not None and r.index >= 0 else 1 << 30,
                                 r.robot_id))
        return BoardSnapshot(self.fleet, tuple(rows), offboard,
                             topo.version if topo is not None else None)

    def _row(self, rid: str, now_ns: int) -> RobotRow:
        status = self._status.get(rid)
        pose = self._pose.get(rid)
        fields: dict[str, Any] = {"robot_id": rid, "present": rid in self._present}
        if status is not None:
            st, t_ns = status
            fields.update(role=st.role.value, index=st.index, state=st.state.value,
                          gap_m=st.gap_m, status_age_s=(now_ns - t_ns) * 1e-9,
                          predecessor=st.predecessor,
                          predecessor_age_s=st.link_ages_s.get("predecessor"),
                          faults=st.faults, x_m=st.pose.x_m, y_m=st.pose.y_m,
                          yaw_rad=st.pose.yaw_rad, v_mps=st.v_mps, recoveries=st.recoveries)
        if pose is not None:
            msg, t_ns = pose
            # The pose stream is 10x fresher than the status, so it wins for position and speed.
            fields.update(x_m=msg.pose.x_m, y_m=msg.pose.y_m, yaw_rad=msg.pose.yaw_rad,
                          v_mps=msg.twist.v_mps, pose_age_s=(now_ns - t_ns) * 1e-9)
        return RobotRow(**fields)

    def wait_for(self, robot_ids: list[str], *, timeout_s: float) -> bool:
        """Wait until every robot of ``robot_ids`` is present with a status (or time out)."""
        deadline = time.monotonic() + timeout_s
        while True:
            with self._lock:
                ready = all(r in self._present and r in self._status for r in robot_ids)
            if ready or time.monotonic() >= deadline:
                return ready
            time.sleep(0.05)

    def close(self) -> None:
        """Undeclare every subscription of the board."""
        for sub in self._subs:
            sub.close()
        self._subs.clear()

    def __enter__(self) -> StatusBoard:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# -- presentation ---------------------------------------------------------------------------

_STATE_STYLE = {"RUNNING": "green", "READY": "cyan", "BOOT": "dim", "DEGRADED": "yellow",
                "HOLD": "yellow", "ESTOP": "bold red", "FAULT": "bold red"}


def _num(value: float | None, fmt: str = ".2f") -> str:
    return "-" if value is None else format(value, fmt)


def _age(value: float | None) -> str:
    if value is None:
        return "-"
    text = f"{value:.2f}"
    return f"[red]{text}[/]" if value > STALE_AFTER_S else text


@dataclass(frozen=True)
class _Column:
    header: str
    justify: str
    cells: Any
    """RobotRow → cell markup."""
    rank: int | None = None
    """None: always shown; else the order in which optional columns get room (0 first)."""


def _state_cell(r: RobotRow) -> str:
    if not r.present:
        return "[red]absent[/]"
    if r.state is None:
        return "[dim]no status yet[/]"
    return f"[{_STATE_STYLE.get(r.state, 'white')}]{r.state}[/]"


def _faults_cell(r: RobotRow) -> str:
    from rich.markup import escape

    return escape(", ".join(r.faults)) or "-"


_COLUMNS: tuple[_Column, ...] = (
    _Column("robot", "left", lambda r: r.robot_id),
    _Column("role", "left", lambda r: r.role or "-"),
    _Column("index", "right",
            lambda r: "-" if r.index is None or r.index < 0 else str(r.index), rank=0),
    _Column("state", "left", _state_cell),
    _Column("x\n(m)", "right", lambda r: _num(r.x_m), rank=1),
    _Column("y\n(m)", "right", lambda r: _num(r.y_m), rank=1),
    _Column("yaw\n(rad)", "right", lambda r: _num(r.yaw_rad), rank=4),
    _Column("v\n(m/s)", "right", lambda r: _num(r.v_mps)),
    _Column("gap\n(m)", "right", lambda r: _num(r.gap_m)),
    _Column("ages (s)\npose/pred", "right",
            lambda r: f"{_age(r.pose_age_s)}/{_age(r.predecessor_age_s)}"),
    _Column("ahead", "left", lambda r: r.predecessor or "-", rank=2),
    _Column("recoveries", "right", lambda r: str(r.recoveries) if r.recoveries else "-",
            rank=3),
    _Column("faults", "left", _faults_cell),
)
"""The table's columns in display order. Robot, role, state, speed, gap, the two data ages
and the faults always show; the others join by rank (index; x and y; the robot ahead;
recoveries; yaw) until the next one does not fit."""

_FAULTS_MIN = 18
"""The faults column is never narrower than this (the longest fault name, so one wraps
between faults, not inside one)."""


def _cell_len(markup: str) -> int:
    from rich.text import Text

    return max((Text.from_markup(line).cell_len for line in markup.split("\n")), default=0)


def render_table(snap: BoardSnapshot, *, width: int | None = None,
                 title_suffix: str = "") -> Any:
    """A rich ``Table`` of ``snap``: one row per robot, the offboard health in the caption.

    ``width``: the terminal's columns. The always-shown columns keep their full width (robot,
    role, state, speed, gap, pose / predecessor data age, faults; faults wrap between fault
    names); index, x and y, the robot ahead, recoveries and yaw are added in that order while
    they fit, and the caption names those left out. ``None``: every column.
    """
    from rich.table import Table

    rows = [[c.cells(r) for c in _COLUMNS] for r in snap.robots]
    natural = [max([_cell_len(c.header)] + [_cell_len(row[i]) for row in rows])
               for i, c in enumerate(_COLUMNS)]
    faults_i = len(_COLUMNS) - 1
    longest_fault = max((len(f) for r in snap.robots for f in r.faults), default=1)
    natural[faults_i] = max(_cell_len(_COLUMNS[faults_i].header), min(longest_fault,
                                                                       _FAULTS_MIN))
    shown = [c.rank is None for c in _COLUMNS]
    if width is None:
        shown = [True] * len(_COLUMNS)
    else:
        # A heavy-headed table costs 3 columns per column (padding, separator) plus one.
        used = 1 + sum(natural[i] + 3 for i, keep in enumerate(shown) if keep)
        for rank in sorted({c.rank for c in _COLUMNS if c.rank is not None}):
            group = [i for i, c in enumerate(_COLUMNS) if c.rank == rank]
            extra = sum(natural[i] + 3 for i in group)
            if used + extra > width:
                break
            used += extra
            for i in group:
                shown[i] = True
    title = f"convoy status — fleet {snap.fleet!r}"
    if snap.topology_version is not None:
        title += f", topology v{snap.topology_version}"
    table = Table(title=title + title_suffix, expand=False)
    for i, c in enumerate(_COLUMNS):
        if not shown[i]:
            continue
        if i == faults_i:
            table.add_column(c.header, justify="left", min_width=natural[i], overflow="fold")
        else:
            table.add_column(c.header, justify=c.justify,  # type: ignore[arg-type]
                             min_width=natural[i], no_wrap=True)
    for row in rows:
        table.add_row(*(cell for i, cell in enumerate(row) if shown[i]))
    offboard = "[green]present[/]" if snap.offboard_present else "[yellow]absent[/]"
    table.caption = f"{len(snap.robots)} robot(s) present; offboard service: {offboard}"
    hidden = [c.header.split("\n")[0]
              for i, c in enumerate(_COLUMNS) if not shown[i]]
    if hidden:
        table.caption += f"; not shown at {width} columns: {', '.join(hidden)} (--json has all)"
    return table


def snapshot_json(snap: BoardSnapshot) -> dict[str, Any]:
    """``snap`` as a JSON-able dict (``convoy status --json``)."""
    return {
        "fleet": snap.fleet,
        "topology_version": snap.topology_version,
        "offboard_present": snap.offboard_present,
        "robots": [{**asdict(r), "faults": list(r.faults)} for r in snap.robots],
    }


def summary_line(snap: BoardSnapshot) -> str:
    """One line: how many robots, in which states, and whether the offboard service is up."""
    states: dict[str, int] = {}
    for r in snap.robots:
        label = (r.state or "no status") if r.present else "absent"
        states[label] = states.get(label, 0) + 1
    parts = ", ".join(f"{n} {s}" for s, n in sorted(states.items())) or "none"
    offboard = "present" if snap.offboard_present else "absent"
    return (f"fleet {snap.fleet}: {len(snap.robots)} robot(s) ({parts}); "
            f"offboard service {offboard}")
