"""The topology manager: one authority per fleet owns the ordered columns of robots.

Three layers, the same code in the lockstep benchmark and on the bus:

- :data:`TRANSITIONS` is the per-robot state machine (JOINING, FOLLOWING, LEAVING, LEADING,
  HOLD, plus OUT for a robot in no column) as a table of (state, event) → guard, next state,
  action. :class:`TopologyCore` changes a robot's state only through this table; the tables in
  ``docs/topology.md`` are this table, row for row (a test compares them).
- :class:`TopologyCore` is pure (no I/O, no clock of its own): the operations ``join``,
  ``leave``, ``split``, ``merge``, ``confirm``, ``settled``, ``lost``, each bumping the version
  by one, and :meth:`TopologyCore.snapshot` giving the :class:`ConvoyTopology` to publish.
- :class:`TopologyManager` is the bus shell: it publishes the topology at 1 Hz and on change,
  takes :class:`TopologyRequest` s from ``topology/request``, watches liveliness (a lost robot
  is an unplanned leave), and resumes the robots an operation restarts. It takes requests
  only from operator tools (a robot's request is refused and counted) and SETTLED reports
  only from each robot's own ``<robot>/settled`` key, and it never lifts an operator's hold,
  an emergency stop or a fault latch.

:class:`~convoy_runtime.engine.manoeuvre.Manoeuvre` and :func:`~convoy_runtime.engine.manoeuvre.measure_on_path` (:mod:`convoy_runtime.engine.manoeuvre`) are the follower's side of a change (pure, no
numpy, used by :mod:`robots.follower` and :mod:`convoy_runtime.tools.sim.topology_lockstep`): the
time gap a follower keeps moves at a bounded rate from the gap it has to the one it must keep,
and a joiner or leaver tracks its predecessor's path at a lateral offset that moves at a
bounded lateral speed.

Fallback when no authority runs: robots keep the last topology version they received (they
act only on newer versions), so the convoy keeps its order; ``convoy demo`` publishes a fixed
version 1, ``convoy topology serve`` is the authority for a real fleet, and a manager that
starts adopts the newest version on the bus before it publishes, so versions never go back.

Size: Long because it holds the authority's pure core (:class:`TopologyCore`) and its bus
shell (:class:`TopologyManager`), which share the transition and event types. The seam if it
grows: the manager in its own module.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

from convoy_runtime.engine.errors import ConvoyError
from protocols.keys import robot_of
from protocols.messages import (
    Column,
    ConvoyTopology,
    OperatorAction,
    OperatorCommand,
    RobotState,
    RobotStatus,
    TopologyMode,
    TopologyOp,
    TopologyRequest,
)

log = logging.getLogger("convoy.topology")

__all__ = [
    "OUT",
    "TRANSITIONS",
    "TopologyCore",
    "TopologyError",
    "TopologyEvent",
    "TopologyManager",
    "Transition",
    "fixed_topology",
    "run_topology_script",
]

OUT = "OUT"
"""The state of a robot that is in no column (before a join, after a leave)."""


def fixed_topology(columns: Sequence[Sequence[str]], *, version: int,
                   sender: str) -> ConvoyTopology:
    """The topology a launcher that is its own authority publishes: ``columns`` in order, the
    first called ``main`` and the others ``c1``, ``c2``, ... (every robot in its default mode)."""
    return ConvoyTopology(version=version, sender=sender, columns=tuple(
        Column(convoy_id="main" if i == 0 else f"c{i}", robots=tuple(robots))
        for i, robots in enumerate(columns)))


class TopologyError(ConvoyError):
    """An operation that does not apply (unknown robot, wrong state, guard failed)."""


# ------------------------------------------------------------------------------------------
# The state machine
# ------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Transition:
    """One row of the state table: on ``event`` in a state, if ``guard`` holds, run
    ``action`` and go to ``next_state``. Guards and actions are :class:`TopologyCore` methods
    named ``_guard_<guard>`` and ``_act_<action>``."""

    next_state: str
    guard: str
    action: str


_J, _F, _L, _LD, _H = (TopologyMode.JOINING.value, TopologyMode.FOLLOWING.value,
                       TopologyMode.LEAVING.value, TopologyMode.LEADING.value,
                       TopologyMode.HOLD.value)

TRANSITIONS: dict[tuple[str, str], Transition] = {
    (OUT, "join"): Transition(_J, "present_and_place", "insert"),
    (_J, "settled"): Transition(_F, "current_version", "none"),
    (_J, "leave"): Transition(_L, "lane_free_or_clear", "pull_out"),
    (_F, "leave"): Transition(_L, "lane_free_or_clear", "pull_out"),
    (_LD, "leave"): Transition(_L, "alone", "pull_out"),
    (_L, "settled"): Transition(OUT, "current_version", "remove"),
    (_F, "split"): Transition(_LD, "none", "split_column"),
    (_F, "promoted"): Transition(_LD, "none", "none"),
    (_LD, "merge"): Transition(_J, "other_column", "append_column"),
    (_J, "lost"): Transition(_H, "none", "propose"),
    (_F, "lost"): Transition(_H, "none", "propose"),
    (_LD, "lost"): Transition(_H, "none", "propose"),
    (_L, "lost"): Transition(OUT, "none", "remove"),
    (_H, "confirm"): Transition(OUT, "none", "remove_and_resume"),
}
"""The per-robot state machine, ``(state, event) → Transition``; ``docs/topology.md``."""


@dataclass(frozen=True, slots=True)
class TopologyEvent:
    """What happened to the topology: for logs, the demo's report and the benchmark."""

    version: int
    event: str
    robot: str
    from_state: str
    to_state: str
    detail: str
    t_s: float
    """The core's clock (the caller's time line: simulated or monotonic seconds)."""


@dataclass
class _Ctx:
    """Arguments of one event, for its guard and action."""

    after: str | None = None
    convoy: str | None = None
    clear: bool = False
    behind: str | None = None
    version: int = 0
    new_convoy: str = ""


class TopologyCore:
    """The ordered columns, each robot's state and the version. Pure; time is passed in.

    Args:
        columns: initial columns as ``{convoy_id: [robot, ...]}`` (index 0 leads).
        version: the version of the initial columns (a manager that adopted a topology from
            the bus passes its version; the first change publishes ``version + 1``).
        pull_out_m: the lateral offset a ``clear`` leaver pulls out to (m, + = left).
        require_presence: a join needs the robot's liveliness token (``present``).
    """

    def __init__(self, columns: dict[str, list[str]] | None = None, *, version: int = 0,
                 pull_out_m: float = 0.45, require_presence: bool = False) -> None:
        self.columns: dict[str, list[str]] = {k: list(v) for k, v in (columns or {}).items()}
        self.version = version
        self.pull_out_m = float(pull_out_m)
        self.require_presence = require_presence
        self.present: set[str] = set()
        self.state: dict[str, str] = {}
        self.offsets_m: dict[str, float] = {}
        self.since_version: dict[str, int] = {}
        self.proposals: dict[str, tuple[str, ...]] = {}
        """Lost robot → the robots whose re-targeting waits for the operator's confirmation."""
        self.to_resume: list[str] = []
        """Robots an operation restarts (the shell sends them an operator resume)."""
        self.events: list[TopologyEvent] = []
        self.now_s = 0.0
        self._derive_states()

    # -- reading ----------------------------------------------------------------------------

    @classmethod
    def from_topology(cls, topo: ConvoyTopology, **kwargs: Any) -> TopologyCore:
        """A core holding ``topo``'s columns and modes at ``topo.version``."""
        core = cls({c.convoy_id: list(c.robots) for c in topo.columns}, version=topo.version,
                   **kwargs)
        for robot, mode in topo.modes.items():
            if robot in core.state:
                core.state[robot] = mode.value
        core.offsets_m.update({r: v for r, v in topo.pull_out_m.items() if r in core.state})
        return core

    def _derive_states(self) -> None:
        for column in self.columns.values():
            for i, robot in enumerate(column):
                self.state.setdefault(robot, _LD if i == 0 else _F)

    def targets(self) -> dict[str, str | None]:
        """Every listed robot's target (``ConvoyTopology.target_of``; None: it leads)."""
        topo = self.snapshot()
        return {r: topo.target_of(r)[0] for c in topo.columns for r in c.robots}

    def column_of(self, robot: str) -> str | None:
        """The convoy id of the column holding ``robot`` (None: none)."""
        for convoy, robots in self.columns.items():
            if robot in robots:
                return convoy
        return None

    def state_of(self, robot: str) -> str:
        """The robot's state (``OUT`` when it is in no column)."""
        return self.state.get(robot, OUT)

    def snapshot(self, *, sender: str = "topology") -> ConvoyTopology:
        """The topology to publish (every listed robot's mode explicit)."""
        cols = tuple(Column(convoy_id=c, robots=tuple(r)) for c, r in self.columns.items() if r)
        listed = {r for c in cols for r in c.robots}
        return ConvoyTopology(
            version=self.version, columns=cols, sender=sender,
            modes={r: TopologyMode(s) for r, s in self.state.items() if r in listed},
            pull_out_m={r: v for r, v in self.offsets_m.items() if r in listed},
        )

    # -- the machine ------------------------------------------------------------------------

    def fire(self, robot: str, event: str, ctx: _Ctx | None = None) -> TopologyEvent:
        """Apply ``event`` to ``robot`` through :data:`TRANSITIONS`; bump the version.

        Raises:
            TopologyError: no row for (state, event), or its guard refuses (with the reason).
        """
        ctx = ctx or _Ctx()
        state = self.state_of(robot)
        row = TRANSITIONS.get((state, event))
        if row is None:
            raise TopologyError(f"{robot} is {state}: '{event}' does not apply")
        refusal = getattr(self, f"_guard_{row.guard}")(robot, ctx)
        if refusal:
            raise TopologyError(f"{event} {robot}: {refusal}")
        getattr(self, f"_act_{row.action}")(robot, ctx)
        if row.next_state == OUT:
            self.state.pop(robot, None)
            self.offsets_m.pop(robot, None)
        else:
            self.state[robot] = row.next_state
        self.version += 1
        self.since_version[robot] = self.version
        detail = ", ".join(f"{k}={v}" for k, v in vars(ctx).items() if v not in (None, "", 0,
                                                                                  False))
        ev = TopologyEvent(self.version, event, robot, state, row.next_state, detail, self.now_s)
        self.events.append(ev)
        log.info("v%d %s %s: %s -> %s %s", ev.version, event, robot, state, row.next_state,
                 detail)
        self._promote()
        return ev

    def _promote(self) -> None:
        # A follower that a change leaves at the head of its column leads it.
        for robots in self.columns.values():
            head = next((r for r in robots if self.state.get(r) not in (_J, _L)), None)
            if head is not None and self.state.get(head) == _F and robots.index(head) == 0:
                self.fire(head, "promoted")

    # guards: None when the event may happen, else the reason it may not

    def _guard_none(self, robot: str, ctx: _Ctx) -> str | None:
        return None

    def _guard_present_and_place(self, robot: str, ctx: _Ctx) -> str | None:
        if self.require_presence and robot not in self.present:
            return "the robot is not on the bus (no liveliness token)"
        if ctx.after is not None:
            if ctx.after == robot or self.column_of(ctx.after) is None:
                return f"{ctx.after!r} is in no column"
            return None
        convoy = ctx.convoy or next(iter(self.columns), None)
        if convoy is None or not self.columns.get(convoy):
            return "there is no column to join (start the manager with its robots)"
        return None

    def _guard_current_version(self, robot: str, ctx: _Ctx) -> str | None:
        since = self.since_version.get(robot, 0)
        if ctx.version < since:
            return f"report for version {ctx.version} is older than the manoeuvre's ({since})"
        return None

    def _guard_lane_free_or_clear(self, robot: str, ctx: _Ctx) -> str | None:
        convoy = self.column_of(robot)
        assert convoy is not None
        if ctx.clear or self.columns[convoy][-1] == robot:
            return None
        return "a robot that stops in its lane must be the tail: leave it with --clear"

    def _guard_alone(self, robot: str, ctx: _Ctx) -> str | None:
        convoy = self.column_of(robot)
        assert convoy is not None
        if len(self.columns[convoy]) == 1:
            return None
        return "a leader with followers cannot leave: split behind it first"

    def _guard_other_column(self, robot: str, ctx: _Ctx) -> str | None:
        mine = self.column_of(robot)
        if ctx.behind is None or ctx.behind not in self.columns or ctx.behind == mine:
            return f"no other convoy {ctx.behind!r} to merge behind"
        if not self.columns[ctx.behind]:
            return f"convoy {ctx.behind!r} is empty"
        return None

    # actions

    def _act_none(self, robot: str, ctx: _Ctx) -> None:
        self.offsets_m.pop(robot, None)

    def _act_insert(self, robot: str, ctx: _Ctx) -> None:
        if ctx.after is not None:
            convoy = self.column_of(ctx.after)
            assert convoy is not None
            robots = self.columns[convoy]
            robots.insert(robots.index(ctx.after) + 1, robot)
        else:
            convoy = ctx.convoy or next(iter(self.columns))
            self.columns[convoy].append(robot)
        self.to_resume.append(robot)

    def _act_pull_out(self, robot: str, ctx: _Ctx) -> None:
        self.offsets_m[robot] = self.pull_out_m if ctx.clear else 0.0

    def _act_remove(self, robot: str, ctx: _Ctx) -> None:
        convoy = self.column_of(robot)
        if convoy is not None:
            self.columns[convoy].remove(robot)
            if not self.columns[convoy]:
                del self.columns[convoy]

    def _act_remove_and_resume(self, robot: str, ctx: _Ctx) -> None:
        self.to_resume.extend(self.proposals.pop(robot, ()))
        self._act_remove(robot, ctx)

    def _act_split_column(self, robot: str, ctx: _Ctx) -> None:
        convoy = self.column_of(robot)
        assert convoy is not None
        robots = self.columns[convoy]
        at = robots.index(robot)
        n = 2
        while f"{convoy}-{n}" in self.columns:
            n += 1
        ctx.new_convoy = f"{convoy}-{n}"
        self.columns[ctx.new_convoy] = robots[at:]
        del robots[at:]

    def _act_append_column(self, robot: str, ctx: _Ctx) -> None:
        mine = self.column_of(robot)
        assert mine is not None and ctx.behind is not None
        self.columns[ctx.behind].extend(self.columns.pop(mine))
        self.to_resume.append(robot)

    def _act_propose(self, robot: str, ctx: _Ctx) -> None:
        convoy = self.column_of(robot)
        assert convoy is not None
        robots = self.columns[convoy]
        self.proposals[robot] = tuple(robots[robots.index(robot) + 1:])

    # -- operations -------------------------------------------------------------------------

    def join(self, robot: str, after: str | None = None, *, convoy: str | None = None
             ) -> TopologyEvent:
        """Put ``robot`` behind ``after`` (default: the tail of ``convoy`` or the first
        column); it is JOINING until it reports SETTLED, and the robot behind skips it."""
        return self.fire(robot, "join", _Ctx(after=after, convoy=convoy))

    def leave(self, robot: str, mode: str = "stop") -> TopologyEvent:
        """``robot`` leaves: ``"stop"`` (in its lane, tail only) or ``"clear"`` (pulls out to
        :attr:`pull_out_m`); the robot behind re-targets to its predecessor at once."""
        if mode not in ("stop", "clear"):
            raise TopologyError(f"leave mode must be 'stop' or 'clear', not {mode!r}")
        return self.fire(robot, "leave", _Ctx(clear=mode == "clear"))

    def split(self, robot: str) -> str:
        """Break the column in front of ``robot``, which leads a new convoy; its id."""
        ctx = _Ctx()
        self.fire(robot, "split", ctx)
        return ctx.new_convoy

    def merge(self, convoy_b: str, *, behind: str) -> TopologyEvent:
        """Convoy ``convoy_b`` goes behind convoy ``behind``; B's leader JOINs A's tail."""
        robots = self.columns.get(convoy_b)
        if not robots:
            raise TopologyError(f"no convoy {convoy_b!r}")
        return self.fire(robots[0], "merge", _Ctx(behind=behind))

    def settled(self, robot: str, version: int) -> TopologyEvent:
        """``robot`` reports its JOINING / LEAVING manoeuvre done (for topology ``version``)."""
        return self.fire(robot, "settled", _Ctx(version=version))

    def lost(self, robot: str) -> TopologyEvent | None:
        """``robot``'s liveliness is gone: an unplanned leave (None if it is in no column)."""
        self.present.discard(robot)
        if self.state_of(robot) in (OUT, _H):
            return None
        return self.fire(robot, "lost")

    def confirm(self, robot: str) -> TopologyEvent:
        """The operator confirms the re-targeting proposed around the lost ``robot``."""
        return self.fire(robot, "confirm")

    def apply(self, req: TopologyRequest) -> TopologyEvent | str:
        """Apply a bus request; returns the event (or the new convoy id of a split)."""
        op = req.op
        if op is TopologyOp.JOIN:
            return self.join(req.robot, req.after, convoy=req.convoy or None)
        if op is TopologyOp.LEAVE:
            return self.leave(req.robot, "clear" if req.clear else "stop")
        if op is TopologyOp.SPLIT:
            return self.split(req.robot)
        if op is TopologyOp.MERGE:
            return self.merge(req.convoy, behind=req.behind)
        if op is TopologyOp.CONFIRM:
            return self.confirm(req.robot)
        return self.settled(req.robot, req.version)


@dataclass
class _Pending:
    robots: list[str]
    due_mono_s: float
    stale_only: bool = False
    """Resume only a robot whose HOLD latched on stale predecessor data (a re-targeted one:
    the change may have caused that; a fault latch is the operator's to clear)."""


@dataclass
class TopologyManager:
    """The fleet's topology authority on a bus. ``start()`` then operations; ``close()``.

    Args:
        bus: an open bus.
        fleet: the fleet id.
        columns: the initial columns (``{convoy_id: [robots]}``); ignored when a newer
            topology is already on the bus (it is adopted, see ``adopt_s``).
        rate_hz: publication rate of the topology when nothing changes.
        auto_confirm: apply the re-targeting around a lost robot without the operator,
            ``auto_confirm_s`` after the loss (longer than the safety chain's hold time, so
            the robots behind have held first).
        adopt_s: how long :meth:`start` listens for an existing topology.
        resume_after_s: delay between a change and the operator resume of the robots it
            restarts (time for them to receive their new predecessor's poses).
    """

    bus: Any
    fleet: str
    columns: dict[str, list[str]] = field(default_factory=dict)
    rate_hz: float = 1.0
    auto_confirm: bool = False
    auto_confirm_s: float = 2.0
    adopt_s: float = 1.5
    resume_after_s: float = 1.0
    pull_out_m: float = 0.45
    node_id: str = "topology"
    core: TopologyCore = field(init=False)
    rejected: int = 0
    """Bus requests that did not apply (logged and counted, never raised)."""

    def __post_init__(self) -> None:
        self.core = TopologyCore(self.columns, pull_out_m=self.pull_out_m,
                                 require_presence=True)
        self._lock = threading.RLock()
        self._changed = threading.Condition(self._lock)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._status: dict[str, RobotStatus] = {}
        self._lost_mono_s: dict[str, float] = {}
        self._pending: list[_Pending] = []
        self._retargeted: list[str] = []
        self._published_version = -1
        self._subs: list[Any] = []

    # -- keys -------------------------------------------------------------------------------

    def _key(self, subject: str) -> str:
        from protocols.keys import fleet_key

        return fleet_key(self.fleet, subject)

    # -- lifecycle --------------------------------------------------------------------------

    def start(self) -> None:
        """Adopt the newest topology on the bus, subscribe, start the publishing thread."""
        from convoy_runtime.engine.presence import watch_robots
        from protocols.keys import robot_wildcard

        bus = self.bus
        self._subs.append(bus.subscribe(self._key("topology"), ConvoyTopology,
                                        self._on_topology))
        deadline = time.monotonic() + self.adopt_s
        while time.monotonic() < deadline and not self._stop.is_set():
            self._stop.wait(0.05)
        self._subs.append(bus.subscribe(self._key("topology/request"), TopologyRequest,
                                        self._on_request))
        self._subs.append(bus.subscribe(robot_wildcard(self.fleet, "settled"), TopologyRequest,
                                        self._on_settled))
        self._subs.append(bus.subscribe(robot_wildcard(self.fleet, "status"), RobotStatus,
                                        self._on_status))
        self._subs.append(watch_robots(bus, self.fleet, self._on_presence))
        with self._lock:
            if self.core.version == 0:
                self.core.version = 1
        self._thread = threading.Thread(target=self._run, name="topology", daemon=True)
        self._thread.start()

    def close(self) -> None:
        """Stop the thread (joined) and undeclare the subscriptions."""
        self._stop.set()
        with self._changed:
            self._changed.notify_all()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None
        for sub in self._subs:
            sub.close()
        self._subs.clear()

    def __enter__(self) -> TopologyManager:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- callbacks (transport threads) ------------------------------------------------------

    def _on_topology(self, rec: Any) -> None:
        topo: ConvoyTopology = rec.msg
        if topo.sender == self.node_id:
            return
        with self._lock:
            if topo.version <= self.core.version:
                return  # stale or duplicated: the authority's own order stands
            log.warning("adopting topology v%d from %r (another authority?)", topo.version,
                        topo.sender)
            present = self.core.present
            self.core = TopologyCore.from_topology(topo, pull_out_m=self.pull_out_m,
                                                   require_presence=True)
            self.core.present = present
            self._published_version = topo.version

    def _is_robot(self, name: str) -> bool:
        """Whether ``name`` is a robot of the fleet as far as the authority has seen."""
        with self._lock:
            core = self.core
            return (name in core.state or name in core.present or name in self._status
                    or any(name in robots for robots in core.columns.values()))

    def _on_request(self, rec: Any) -> None:
        req: TopologyRequest = rec.msg
        # Only operator tools change the topology. With TLS the router's ACL already keeps
        # robots off this key; without it this check is what stops a robot (or a robot's
        # bug) from splitting the column it drives in. Robots report SETTLED on their own key.
        refusal = None
        if not req.sender:
            refusal = "the request names no sender"
        elif req.sender == req.robot or self._is_robot(req.sender):
            refusal = f"{req.sender!r} is a robot; only an operator changes the topology"
        elif req.op is TopologyOp.SETTLED:
            refusal = "SETTLED is reported by the robot on its own 'settled' key"
        if refusal is not None:
            self.rejected += 1
            log.warning("topology request %s %s from %r refused: %s", req.op.value, req.robot,
                        req.sender, refusal)
            return
        try:
            self.request(req)
        except TopologyError as exc:
            self.rejected += 1
            log.warning("request from %r refused: %s", req.sender, exc)

    def _on_settled(self, rec: Any) -> None:
        req: TopologyRequest = rec.msg
        robot = robot_of(rec.key)
        if req.op is not TopologyOp.SETTLED or req.robot != robot:
            self.rejected += 1
            log.warning("%s's settled key carried %s %s: refused (a robot reports only its "
                        "own SETTLED)", robot, req.op.value, req.robot)
            return
        try:
            self.request(req)
        except TopologyError as exc:
            self.rejected += 1
            # A robot repeats its SETTLED report until its mode changes: a late repeat is
            # expected.
            log.debug("settled report of %s refused: %s", robot, exc)

    def _on_status(self, rec: Any) -> None:
        with self._lock:
            self._status[rec.msg.robot_id] = rec.msg

    def _on_presence(self, robot: str, alive: bool) -> None:
        with self._lock:
            if alive:
                self.core.present.add(robot)
                self._lost_mono_s.pop(robot, None)
                return
            if self.core.lost(robot) is not None:
                self._lost_mono_s[robot] = time.monotonic()
                log.warning("%s lost: the robots behind hold; proposed re-targeting of %s "
                            "(convoy topology confirm %s)", robot,
                            ", ".join(self.core.proposals.get(robot, ())) or "nobody", robot)
            self._changed.notify_all()

    # -- operations -------------------------------------------------------------------------

    def _after_change(self) -> None:
        due = time.monotonic() + self.resume_after_s
        if self.core.to_resume:
            self._pending.append(_Pending(list(self.core.to_resume), due))
            self.core.to_resume.clear()
        if self._retargeted:
            self._pending.append(_Pending(list(self._retargeted), due, stale_only=True))
            self._retargeted.clear()
        self._changed.notify_all()

    def _do(self, fn: Callable[[], Any]) -> Any:
        with self._lock:
            self.core.now_s = time.monotonic()
            before = self.core.targets()
            out = fn()
            self._resume_retargeted(before)
            self._after_change()
            return out

    def _resume_retargeted(self, before: dict[str, str | None]) -> None:
        # A robot whose target the change replaced (or removed: it now leads) may have latched
        # HOLD while it switched streams; it is restarted like a joiner. A robot whose target
        # stays (behind a lost robot, say) keeps its hold.
        for robot, target in self.core.targets().items():
            if robot in before and before[robot] != target and robot not in self.core.to_resume:
                self._retargeted.append(robot)

    def request(self, req: TopologyRequest) -> TopologyEvent | str:
        """Apply a :class:`TopologyRequest` (raises :class:`TopologyError` if it does not)."""
        return self._do(lambda: self.core.apply(req))

    def join(self, robot: str, after: str | None = None) -> TopologyEvent:
        """See :meth:`TopologyCore.join`."""
        return self._do(lambda: self.core.join(robot, after))

    def leave(self, robot: str, mode: str = "stop") -> TopologyEvent:
        """See :meth:`TopologyCore.leave`."""
        return self._do(lambda: self.core.leave(robot, mode))

    def split(self, robot: str) -> str:
        """See :meth:`TopologyCore.split`; returns the new convoy id."""
        return self._do(lambda: self.core.split(robot))

    def merge(self, convoy_b: str, *, behind: str) -> TopologyEvent:
        """See :meth:`TopologyCore.merge`."""
        return self._do(lambda: self.core.merge(convoy_b, behind=behind))

    def confirm(self, robot: str) -> TopologyEvent:
        """See :meth:`TopologyCore.confirm`."""
        return self._do(lambda: self.core.confirm(robot))

    def topology(self) -> ConvoyTopology:
        """The current topology."""
        with self._lock:
            return self.core.snapshot(sender=self.node_id)

    def state_of(self, robot: str) -> str:
        """A robot's state in the machine (``OUT`` when in no column)."""
        with self._lock:
            return self.core.state_of(robot)

    def events(self) -> list[TopologyEvent]:
        """Every event so far."""
        with self._lock:
            return list(self.core.events)

    def wait_state(self, robot: str, states: set[str], *, timeout_s: float,
                   stop: threading.Event | None = None) -> bool:
        """Block until ``robot`` is in one of ``states`` (True) or ``timeout_s`` passes."""
        deadline = time.monotonic() + timeout_s
        with self._changed:
            while self.core.state_of(robot) not in states:
                remaining = deadline - time.monotonic()
                if remaining <= 0 or self._stop.is_set() or (stop is not None and stop.is_set()):
                    return False
                self._changed.wait(min(remaining, 0.2))
            return True

    # -- the publishing loop ----------------------------------------------------------------

    def _run(self) -> None:
        period_s = 1.0 / self.rate_hz
        next_s = 0.0
        while not self._stop.is_set():
            now = time.monotonic()
            with self._changed:
                self._auto_confirm(now)
                changed = self.core.version != self._published_version
                topo = self.core.snapshot(sender=self.node_id) if changed or now >= next_s \
                    else None
                due = [p for p in self._pending if p.due_mono_s <= now]
                self._pending = [p for p in self._pending if p.due_mono_s > now]
                held = {r for p in due for r in p.robots
                        if _held_by_the_change(self._status.get(r), stale_only=p.stale_only)}
            if topo is not None:
                self.bus.publish(self._key("topology"), topo)
                self._published_version = topo.version
                next_s = now + period_s
            if held:
                # Only robots a change left held: an operator's hold or emergency stop, a fault
                # latch, or a robot whose status is unknown is the operator's to clear.
                self.bus.publish(self._key("operator"), OperatorCommand(
                    action=OperatorAction.RESUME_INPUTS, targets=tuple(sorted(held)),
                    reason="topology change", sender=self.node_id))
            with self._changed:
                if self.core.version == self._published_version and not self._stop.is_set():
                    self._changed.wait(min(0.1, max(0.0, next_s - time.monotonic())))

    def _auto_confirm(self, now: float) -> None:
        if not self.auto_confirm:
            return
        for robot, t_lost in list(self._lost_mono_s.items()):
            if now - t_lost >= self.auto_confirm_s and self.core.state_of(robot) == _H:
                del self._lost_mono_s[robot]
                self.core.now_s = now
                before = self.core.targets()
                self.core.confirm(robot)
                self._resume_retargeted(before)
                self._after_change()


_STALE_LATCH = "latched:predecessor data older than"
"""The HOLD latch of a robot whose predecessor's stream went stale (safety rule 6)."""
_CHANGE_LATCHES = (_STALE_LATCH, "latched:planner silent", "latched:no robot of the column")
"""HOLD latches a topology change causes: a re-targeted or joining robot loses its stream, a
split-off leader has no plan and no column. Any other latch (an operator's hold, a fault, the
board's watchdog) stays for the operator."""


def _held_by_the_change(status: RobotStatus | None, *, stale_only: bool) -> bool:
    """Whether the authority may resume a robot after a change: it is in HOLD, latched on
    stale predecessor data (``stale_only``, a re-targeted robot) or on any input a change
    interrupts (a joiner, a merged leader). Never an ESTOP, an operator's hold, a fault latch
    or a robot whose status it has not seen."""
    if status is None or status.state is not RobotState.HOLD:
        return False
    latches = (_STALE_LATCH,) if stale_only else _CHANGE_LATCHES
    return any(f.startswith(latches) for f in status.faults)


# ------------------------------------------------------------------------------------------
# The demo's script
# ------------------------------------------------------------------------------------------


def run_topology_script(manager: TopologyManager, ids: list[str], stop: threading.Event, *,
                        settle_s: float = 12.0, merge_after_s: float = 6.0,
                        step_timeout_s: float = 60.0) -> list[TopologyEvent]:
    """``convoy demo --topology``: leave, re-join, split and merge on a running convoy.

    With ``ids`` the column's robots (leader first, at least 4): the robot at index 2 leaves
    (pulling out of the lane), joins again at the tail, the column splits in front of the
    robot now in its middle, and the rear convoy merges behind the front one again. Each step
    waits for the previous manoeuvre to settle (at most ``step_timeout_s``) and then
    ``settle_s`` more; the split-off convoy holds only ``merge_after_s`` before the merge.
    That keeps the merge short: its leader catches up along the front tail's path from the
    point nearest to it, which must still be in the tail's history (``history_s``), and on a
    loop the held convoy must be moving again long before the front leader comes round to
    where it stands. Returns the manager's events (their ``t_s`` is ``time.monotonic()``).

    Raises:
        TopologyError: fewer than 4 robots, or an operation the manager refused.
    """
    if len(ids) < 4:
        raise TopologyError("the topology script needs a leader and at least 3 followers")

    def pause() -> bool:
        return not stop.wait(settle_s)

    mover = ids[2]
    if not pause():
        return manager.events()
    manager.leave(mover, "clear")
    manager.wait_state(mover, {OUT}, timeout_s=step_timeout_s, stop=stop)
    if not pause():
        return manager.events()
    manager.join(mover)
    manager.wait_state(mover, {_F}, timeout_s=step_timeout_s, stop=stop)
    if not pause():
        return manager.events()
    column = manager.topology().columns[0].robots
    rear = column[len(column) // 2]
    convoy_a = manager.topology().columns[0].convoy_id
    convoy_b = manager.split(rear)
    if stop.wait(merge_after_s):
        return manager.events()
    manager.merge(convoy_b, behind=convoy_a)
    manager.wait_state(rear, {_F}, timeout_s=step_timeout_s, stop=stop)
    return manager.events()
