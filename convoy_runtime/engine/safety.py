"""The robot's safety state machine: a pure class, stepped by the agent (and by benchmarks).

States (``protocols.messages.RobotState``)::

    BOOT      no Arduino HELLO yet, or the bus is not up          motors stopped
    READY     armed and healthy, waiting (no reference / start)   motors stopped
    RUNNING   tracking / driving                                  full speed
    DEGRADED  predecessor data older than 0.5 s                   speed ramped down to 0 at
                                                                  1.3 s, gap widened
    HOLD      latched stop: predecessor data older than 1.5 s,    controlled stop, stays
              leader's planner/operator silent > 2 s, latest      stopped until an operator
              scan older than 2 s, a leader's column gone from    resume
              the bus > 1.5 s, the board's motor watchdog
              tripped, operator "hold", or back from a FAULT
              (but a short stall of the loop, below)
    ESTOP     latched: operator emergency stop                    ESTOP to the board at once
    FAULT     the Arduino link is down, the board reset, or the   motors stopped (the board's
              control loop stalled > 200 ms                       own watchdog also stops them)

Transitions, in the order :meth:`SafetySupervisor.step` checks them (the first that matches
wins; ``docs/safety.md`` has the same table with the actions)::

    #  from                      event / guard                                   to
    1  ESTOP                     any tick                                        ESTOP
    2  any but ESTOP             arduino down, board reset, or loop late > 0.2 s FAULT
    3a FAULT                     a short stall only, loop on time for 0.5 s of   READY
                                 ticks (nothing else stale, no second late tick)
    3  FAULT                     arduino up and loop on time (any other fault)   HOLD (latched)
    4  BOOT                      arduino up                                      READY
    5  HOLD                      any tick                                        HOLD
    6a RUNNING, DEGRADED         the board's motor watchdog tripped, predecessor READY
                                 fresh, nothing else stale, no recovery (3a, 6a)
                                 in the last 10 s of ticks
    6  RUNNING, DEGRADED         predecessor age > 1.5 s, planner silent > 2 s,  HOLD (latched)
                                 latest scan older than 2 s, no other robot of
                                 a leader's column on the bus for 1.5 s, or the
                                 board's motor watchdog tripped
    7a READY after 3a or 6a      the same stale input, other than the trip       HOLD (latched)
    7  READY                     the same stale input                            READY (waits)
    8  READY                     predecessor fresh (<= 0.5 s) and start allowed  RUNNING
    9  RUNNING, DEGRADED         predecessor age > 0.5 s                         DEGRADED
    10 RUNNING, DEGRADED         otherwise                                       RUNNING
    operator events (any time, between ticks):
    E  any                       operator estop                                  ESTOP
    H  any but ESTOP             operator hold                                   HOLD
    R  HOLD, ESTOP               operator resume                                 READY

A follower starts from READY only when it has fresh predecessor data, so a robot whose
predecessor is gone never drives off on its own, and nothing but an operator's resume ever
leaves HOLD or ESTOP.

A *short stall* (rule 3a) is a FAULT episode whose only cause was the control loop running
late, once, by at most ``stall_recover_s`` (1 s), entered from READY, RUNNING or DEGRADED, and
not within ``stall_repeat_ticks`` (the agent: 10 s of ticks) of the previous recovery. The
process was descheduled: nothing about the robot or its inputs is wrong, the board's watchdog
stopped the motors meanwhile, and the robot goes on by itself through READY instead of
latching HOLD for an operator. It waits ``stall_settle_ticks`` (the agent: 0.5 s of ticks) on
time in FAULT first, so that the board's telemetry has reported its watchdog trip. A trip of
the board's motor watchdog while driving with fresh predecessor data and nothing else stale
(rule 6a) is the same event seen from the board: commands reached it late, from a loop stalled
just under the 0.2 s bound or a serial link that held them up. Either way the robot was moving
when it stopped, so until it is RUNNING again a stale input latches HOLD (rule 7a) as in
RUNNING, and the agent starts it (rule 8) only once the board's telemetry is newer than the
recovery. Any other cause in the episode, a second late tick in it, a longer stall (a frozen
process), an input gone stale, or a second stall or trip soon after a recovery latches HOLD as
every other fault does. ``stall_recover_s`` below ``loop_stall_s`` (0, say) turns off both.

Speed in DEGRADED: ``degraded_speed_scale`` at ``predecessor_degraded_s``, falling linearly to
0 at ``predecessor_hold_s - degraded_stop_margin_s`` (1.3 s), so the robot is already commanded
to zero when HOLD latches — the stop after a predecessor loss is complete within 1.5 s of the
loss, not 1.5 s plus a braking ramp.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from protocols.messages import RobotState

__all__ = ["MOVING_STATES", "STALL_REPEAT_S", "STALL_SETTLE_S", "SafetyInputs", "SafetyLimits",
           "SafetyOutput", "SafetySupervisor"]

MOVING_STATES = frozenset({RobotState.RUNNING, RobotState.DEGRADED})
"""States in which the robot may be commanded a non-zero speed."""

_FAULT_CAUSES = ("arduino:down", "arduino:reset", "control:loop_stall")
_TRIP_REASON = "the board's motor watchdog tripped (commands arrived late)"
STALL_SETTLE_S = 0.5
"""How long a short stall's FAULT waits, on time, before READY (rule 3a)."""
STALL_REPEAT_S = 10.0
"""A second stall or trip this soon after a recovery latches HOLD (rules 3a, 6a)."""
_STALL_RECOVERABLE = frozenset({RobotState.READY, RobotState.RUNNING, RobotState.DEGRADED})
"""States from which a short stall's FAULT may end in READY (never a latched one)."""


@dataclass(frozen=True, slots=True)
class SafetyLimits:
    """The numbers of the safety chain (seconds, except the scale and the extra gap)."""

    predecessor_degraded_s: float = 0.5
    predecessor_hold_s: float = 1.5
    planner_silent_s: float = 2.0
    scan_stale_s: float = 2.0
    column_lost_s: float = 1.5
    """A leader that has seen no other robot of its column on the bus this long holds."""
    loop_stall_s: float = 0.2
    stall_recover_s: float = 1.0
    """A FAULT whose only cause was the loop running at most this late recovers into READY
    (rule 3a) rather than the latched HOLD; below ``loop_stall_s``, every stall latches."""
    stall_settle_ticks: int = 10
    """On-time ticks a short stall's FAULT waits before READY (the board's telemetry reports
    a watchdog trip meanwhile). The agent sets it to ``STALL_SETTLE_S`` of its ticks."""
    stall_repeat_ticks: int = 200
    """A stall or trip this few ticks after the previous recovery latches HOLD. The agent sets
    it to ``STALL_REPEAT_S`` of its ticks."""
    degraded_speed_scale: float = 0.5
    """Speed scale on entering DEGRADED (it ramps to 0 at ``predecessor_hold_s``)."""
    degraded_extra_gap_m: float = 0.10
    """Added to the safety distance in DEGRADED (m)."""
    degraded_stop_margin_s: float = 0.2
    """The DEGRADED ramp reaches 0 this long before ``predecessor_hold_s``: four 20 Hz
    control periods, so that the board is commanded to zero by the hold bound even when the
    loop only ticks on its fallback period."""

    def __post_init__(self) -> None:
        if not 0.0 < self.predecessor_degraded_s < self.predecessor_hold_s:
            raise ValueError("need 0 < predecessor_degraded_s < predecessor_hold_s")
        if not 0.0 <= self.degraded_stop_margin_s < (
                self.predecessor_hold_s - self.predecessor_degraded_s):
            raise ValueError("degraded_stop_margin_s must be shorter than the DEGRADED window")
        if not 0.0 <= self.degraded_speed_scale <= 1.0:
            raise ValueError("degraded_speed_scale must be in [0, 1]")
        if self.stall_recover_s < 0.0:
            raise ValueError("stall_recover_s must be >= 0 (below loop_stall_s: every stall "
                             "latches)")
        if self.stall_settle_ticks < 1 or self.stall_repeat_ticks < 0:
            raise ValueError("stall_settle_ticks must be >= 1, stall_repeat_ticks >= 0")


@dataclass(frozen=True, slots=True)
class SafetyInputs:
    """What the supervisor looks at each tick. ``None`` ages mean "not applicable"."""

    arduino_ok: bool
    """The Arduino link is connected (HELLO seen, parameters sent, armed)."""
    loop_late_s: float = 0.0
    """How much later than its period this control tick came (s)."""
    arduino_reset: bool = False
    """The board reset since the previous tick (a new HELLO or its clock went back)."""
    predecessor_age_s: float | None = None
    """Followers: age of the newest predecessor pose (receiver's clock); inf if none yet."""
    planner_age_s: float | None = None
    """Leaders driven from the bus: age of the newest plan or command."""
    scan_age_s: float | None = None
    """Leaders with a scanner: age of the newest scan."""
    start_allowed: bool = True
    """A course leader waits for its whole column to be present before it starts."""
    board_tripped: bool = False
    """The board's motor watchdog stopped the motors (commands arrived late) and it ignores
    SET_WHEELS until it is armed again."""
    column_age_s: float | None = None
    """Leaders of a column of more than one robot: time since another robot of the column was
    last present on the bus (its liveliness token); inf if none was ever seen. A leader that
    sees none has lost the bus (router gone, its own link down) or its whole column: nobody
    follows it, and no operator command can reach it either."""


@dataclass(frozen=True, slots=True)
class SafetyOutput:
    """What the control loop must do this tick."""

    state: RobotState
    speed_scale: float
    """Multiply the commanded forward speed by this (0 in every stopping state)."""
    extra_gap_m: float
    """Add this to the safety distance (DEGRADED widens the gap)."""
    estop: bool
    """Send ESTOP to the board (ESTOP state)."""
    faults: tuple[str, ...]


@dataclass
class SafetySupervisor:
    """The state machine of one robot. Call :meth:`step` every control tick.

    Not thread-safe: the agent calls it under its own lock.
    """

    limits: SafetyLimits = field(default_factory=SafetyLimits)
    state: RobotState = RobotState.BOOT
    latched_reason: str = ""
    operator_latched: bool = False
    """The latch is an operator's (ESTOP or HOLD order), which only :meth:`resume` clears."""
    transitions: int = 0
    stall_recoveries: int = 0
    """Short stalls and lone board trips that went on by themselves (rules 3a and 6a)."""
    recovering: bool = False
    """READY after such a recovery, not yet RUNNING again: the robot was moving, so a stale
    input latches HOLD (rule 7a) rather than waiting, and the agent starts only once the
    board's telemetry is newer than the recovery."""
    _fault_latches: bool = field(default=True, repr=False)  # a FAULT not entered by rule 2
    _on_time_ticks: int = field(default=0, repr=False)
    _ticks_since_recovery: int | None = field(default=None, repr=False)

    def _go(self, state: RobotState, reason: str = "") -> None:
        if state is not RobotState.READY:
            self.recovering = False
        if state is not self.state:
            self.state = state
            self.transitions += 1
        if state in (RobotState.HOLD, RobotState.ESTOP) and reason:
            self.latched_reason = reason

    def estop(self, reason: str = "operator estop") -> None:
        """Operator emergency stop (event E): latched until :meth:`resume`."""
        self._go(RobotState.ESTOP, reason)
        self.operator_latched = True

    def hold(self, reason: str = "operator hold") -> None:
        """Operator hold (event H): latched until :meth:`resume`; ignored in ESTOP."""
        if self.state is not RobotState.ESTOP:
            self._go(RobotState.HOLD, reason)
            self.operator_latched = True

    def resume(self) -> bool:
        """Clear a latched HOLD or ESTOP (event R, back to READY). Returns whether it did."""
        if self.state in (RobotState.HOLD, RobotState.ESTOP):
            self.latched_reason = ""
            self.operator_latched = False
            self._go(RobotState.READY)
            return True
        return False

    def resume_inputs(self) -> bool:
        """Clear a HOLD that only an input gone stale latched (event RI, back to READY).

        The topology authority sends this after a change re-targeted the robot: an operator's
        HOLD or ESTOP, even one that reached the robot a moment before, stays latched.
        """
        if self.state is RobotState.HOLD and not self.operator_latched:
            return self.resume()
        return False

    def _stale_reason(self, inputs: SafetyInputs) -> str:
        lim = self.limits
        pred = inputs.predecessor_age_s
        if pred is not None and pred > lim.predecessor_hold_s:
            return f"predecessor data older than {lim.predecessor_hold_s} s"
        if inputs.planner_age_s is not None and inputs.planner_age_s > lim.planner_silent_s:
            return f"planner silent for more than {lim.planner_silent_s} s"
        if inputs.scan_age_s is not None and inputs.scan_age_s > lim.scan_stale_s:
            return f"latest scan older than {lim.scan_stale_s} s"
        if inputs.column_age_s is not None and inputs.column_age_s > lim.column_lost_s:
            return f"no robot of the column on the bus for {lim.column_lost_s} s"
        if inputs.board_tripped:
            return _TRIP_REASON
        return ""

    def _may_recover(self) -> bool:
        """Whether a stall or trip may go on by itself: no recovery in the repeat window."""
        since = self._ticks_since_recovery
        return since is None or since > self.limits.stall_repeat_ticks

    def _recover(self) -> None:
        self.stall_recoveries += 1
        self._ticks_since_recovery = 0
        self._go(RobotState.READY)
        self.recovering = True

    def _degraded_scale(self, pred_age_s: float | None) -> float:
        lim = self.limits
        if pred_age_s is None or pred_age_s <= lim.predecessor_degraded_s:
            return lim.degraded_speed_scale
        zero_at_s = lim.predecessor_hold_s - lim.degraded_stop_margin_s
        left = (zero_at_s - pred_age_s) / (zero_at_s - lim.predecessor_degraded_s)
        return lim.degraded_speed_scale * min(1.0, max(0.0, left))

    def step(self, inputs: SafetyInputs) -> SafetyOutput:
        """Advance the state machine with this tick's inputs (rules 1-10 of the module doc)."""
        lim = self.limits
        faults: list[str] = []
        if not inputs.arduino_ok:
            faults.append("arduino:down")
        if inputs.arduino_reset:
            faults.append("arduino:reset")
        if inputs.loop_late_s > lim.loop_stall_s:
            faults.append("control:loop_stall")
        pred = inputs.predecessor_age_s
        if pred is not None and pred > lim.predecessor_degraded_s:
            faults.append("predecessor:stale")
        if inputs.planner_age_s is not None and inputs.planner_age_s > lim.planner_silent_s:
            faults.append("planner:silent")
        if inputs.scan_age_s is not None and inputs.scan_age_s > lim.scan_stale_s:
            faults.append("scan:stale")
        if inputs.column_age_s is not None and inputs.column_age_s > lim.column_lost_s:
            faults.append("column:lost")
        if inputs.board_tripped:
            faults.append("arduino:watchdog")
        causes = {f for f in faults if f in _FAULT_CAUSES}
        stale = self._stale_reason(inputs)
        # A stale input other than the board's trip (the last reason _stale_reason checks):
        # what a moving robot latches HOLD for.
        lost = stale if stale and stale != _TRIP_REASON else ""
        if self._ticks_since_recovery is not None:
            self._ticks_since_recovery += 1

        state = self.state
        if state is RobotState.ESTOP:  # 1
            pass
        elif causes:  # 2
            if state is not RobotState.FAULT:
                # A new episode: only a short stall of a robot that was not latched may end in
                # READY (rule 3a); anything else in it, now or on a later tick, latches.
                self._fault_latches = (not self._may_recover()
                                       or state not in _STALL_RECOVERABLE)
            else:  # a second late tick (or any cause again) in one episode: latch
                self._fault_latches = True
            if (causes != {"control:loop_stall"} or inputs.loop_late_s > lim.stall_recover_s
                    or lost):
                self._fault_latches = True
            self._on_time_ticks = 0
            self._go(RobotState.FAULT)
        elif state is RobotState.FAULT:
            if self._fault_latches:  # 3: back, but stay stopped until an operator looks
                self._go(RobotState.HOLD, "recovered from a fault")
            elif lost:  # 3: an input went stale meanwhile, which a moving robot latches for
                self._go(RobotState.HOLD, lost)
            else:  # 3a: the process was late, nothing else: go on once the board has reported
                self._on_time_ticks += 1
                if self._on_time_ticks >= lim.stall_settle_ticks:
                    self._recover()
        elif state is RobotState.BOOT:  # 4
            self._go(RobotState.READY)
        elif state is RobotState.HOLD:  # 5
            pass
        else:
            pred_fresh = pred is None or pred <= lim.predecessor_degraded_s
            if (state in MOVING_STATES and stale == _TRIP_REASON and pred_fresh
                    and lim.stall_recover_s >= lim.loop_stall_s
                    and self._may_recover()):  # 6a: commands reached the board late, once
                self._recover()
            elif stale and state in MOVING_STATES:  # 6
                self._go(RobotState.HOLD, stale)
            elif lost and self.recovering:  # 7a: it was moving: latch as rule 6 would
                self._go(RobotState.HOLD, lost)
            elif stale:  # 7: READY never moved: nothing to stop, wait for fresh data
                pass
            elif state is RobotState.READY:  # 8
                if pred_fresh and inputs.start_allowed:
                    self._go(RobotState.RUNNING)
            elif pred is not None and pred > lim.predecessor_degraded_s:  # 9
                self._go(RobotState.DEGRADED)
            else:  # 10
                self._go(RobotState.RUNNING)

        state = self.state
        if state is RobotState.RUNNING:
            scale = 1.0
        elif state is RobotState.DEGRADED:
            scale = self._degraded_scale(pred)
        else:
            scale = 0.0
        extra = lim.degraded_extra_gap_m if state is RobotState.DEGRADED else 0.0
        if self.latched_reason and state in (RobotState.HOLD, RobotState.ESTOP):
            faults.append(f"latched:{self.latched_reason}")
        return SafetyOutput(state, scale, extra, state is RobotState.ESTOP, tuple(faults))
