"""The robot's safety state machine: a pure class, stepped by the agent (and by benchmarks).

States (``protocols.messages.RobotState``)::

    BOOT      no Arduino HELLO yet, or the bus is not up          motors stopped
    READY     armed and healthy, waiting (no reference / start)   motors stopped
    RUNNING   tracking / driving                                  full speed
    DEGRADED  predecessor data older than 0.5 s                   speed scaled, gap widened
    HOLD      latched stop: predecessor data older than 1.5 s,    controlled stop, stays
              leader's planner/operator silent > 2 s, latest      stopped until an operator
              scan older than 2 s, operator "hold", or the        resume
              Arduino came back after a loss
    ESTOP     latched: operator emergency stop                    ESTOP to the board at once
    FAULT     the Arduino link is down or the control loop        motors stopped (the board's
              stalled > 200 ms                                    own watchdog also stops them)

Transitions (event → guard → next state); the README's "Safety and security" table is this:

    BOOT     --arduino up-->                         READY
    READY    --reference fresh (and start allowed)--> RUNNING
    RUNNING  --predecessor age > degraded_s-->        DEGRADED
    DEGRADED --predecessor age <= degraded_s-->       RUNNING
    RUNNING/DEGRADED/READY --age > hold_s, planner silent, scan stale, operator hold--> HOLD
    any      --operator estop-->                      ESTOP
    HOLD/ESTOP --operator resume-->                   READY
    any but ESTOP --arduino down or loop stall-->     FAULT
    FAULT    --arduino up again, loop on time-->      HOLD (latched: an operator resumes)

A follower starts from READY only when it has fresh predecessor data, so a robot whose
predecessor is gone never drives off on its own.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from protocols.messages import RobotState


@dataclass(frozen=True, slots=True)
class SafetyLimits:
    """The numbers of the safety chain (seconds)."""

    predecessor_degraded_s: float = 0.5
    predecessor_hold_s: float = 1.5
    planner_silent_s: float = 2.0
    scan_stale_s: float = 2.0
    loop_stall_s: float = 0.2
    degraded_speed_scale: float = 0.5
    degraded_extra_gap_m: float = 0.10


@dataclass(frozen=True, slots=True)
class SafetyInputs:
    """What the supervisor looks at each tick. ``None`` ages mean "not applicable"."""

    arduino_ok: bool
    loop_late_s: float = 0.0
    predecessor_age_s: float | None = None
    """Followers: age of the newest predecessor pose (receiver's clock); inf if none yet."""
    planner_age_s: float | None = None
    """Leaders driven from the bus: age of the newest plan or command."""
    scan_age_s: float | None = None
    """Leaders with a scanner: age of the newest scan."""
    start_allowed: bool = True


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
    """The state machine of one robot. Call :meth:`step` every control tick."""

    limits: SafetyLimits = field(default_factory=SafetyLimits)
    state: RobotState = RobotState.BOOT
    latched_reason: str = ""
    transitions: int = 0

    def _go(self, state: RobotState, reason: str = "") -> None:
        if state is not self.state:
            self.state = state
            self.transitions += 1
        if state in (RobotState.HOLD, RobotState.ESTOP):
            self.latched_reason = reason or self.latched_reason

    def estop(self, reason: str = "operator estop") -> None:
        """Operator emergency stop: latched until :meth:`resume`."""
        self._go(RobotState.ESTOP, reason)

    def hold(self, reason: str = "operator hold") -> None:
        """Operator hold (or an unplanned-leave hold): latched until :meth:`resume`."""
        if self.state is not RobotState.ESTOP:
            self._go(RobotState.HOLD, reason)

    def resume(self) -> bool:
        """Clear a latched HOLD or ESTOP (back to READY). Returns whether anything changed."""
        if self.state in (RobotState.HOLD, RobotState.ESTOP):
            self.latched_reason = ""
            self._go(RobotState.READY)
            return True
        return False

    def step(self, inputs: SafetyInputs) -> SafetyOutput:
        """Advance the state machine with this tick's inputs."""
        lim = self.limits
        faults: list[str] = []
        if not inputs.arduino_ok:
            faults.append("arduino:down")
        if inputs.loop_late_s > lim.loop_stall_s:
            faults.append("control:loop_stall")
        pred = inputs.predecessor_age_s
        if pred is not None and pred > lim.predecessor_degraded_s:
            faults.append("predecessor:stale")
        if inputs.planner_age_s is not None and inputs.planner_age_s > lim.planner_silent_s:
            faults.append("planner:silent")
        if inputs.scan_age_s is not None and inputs.scan_age_s > lim.scan_stale_s:
            faults.append("scan:stale")

        state = self.state
        if state is RobotState.ESTOP:
            pass
        elif faults and faults[0] in ("arduino:down", "control:loop_stall"):
            self._go(RobotState.FAULT)
        elif state is RobotState.FAULT:
            # Back from a fault, stay stopped until an operator looks at it.
            self._go(RobotState.HOLD, "recovered from fault")
        elif state is RobotState.BOOT:
            self._go(RobotState.READY)
        elif state is RobotState.HOLD:
            pass
        else:
            hold_reason = ""
            if pred is not None and pred > lim.predecessor_hold_s:
                hold_reason = f"predecessor data older than {lim.predecessor_hold_s} s"
            elif "planner:silent" in faults:
                hold_reason = f"planner silent for more than {lim.planner_silent_s} s"
            elif "scan:stale" in faults:
                hold_reason = f"latest scan older than {lim.scan_stale_s} s"
            if hold_reason and state is not RobotState.READY:
                self._go(RobotState.HOLD, hold_reason)
            elif hold_reason:
                pass  # READY never moved: nothing to stop, wait for fresh data
            elif state is RobotState.READY:
                fresh = pred is None or pred <= lim.predecessor_degraded_s
                if fresh and inputs.start_allowed:
                    self._go(RobotState.RUNNING)
            elif pred is not None and pred > lim.predecessor_degraded_s:
                self._go(RobotState.DEGRADED)
            else:
                self._go(RobotState.RUNNING)

        state = self.state
        scale = {RobotState.RUNNING: 1.0, RobotState.DEGRADED: lim.degraded_speed_scale}.get(
            state, 0.0
        )
        extra = lim.degraded_extra_gap_m if state is RobotState.DEGRADED else 0.0
        if self.latched_reason and state in (RobotState.HOLD, RobotState.ESTOP):
            faults.append(f"latched:{self.latched_reason}")
        return SafetyOutput(state, scale, extra, state is RobotState.ESTOP, tuple(faults))
