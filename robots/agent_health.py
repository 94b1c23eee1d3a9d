"""The control loop's health: the safety supervisor stepped each tick, its changes of state
in the log, stall recoveries, board resets, the operator's orders, the one ESTOP frame, the
re-arm of a tripped board, and the braking ramp of a controlled stop.

The supervisor (:mod:`convoy_runtime.engine.safety`) decides; this is the agent's side of it,
with the lock that the loop and the bus threads share around it.
"""

from __future__ import annotations

import logging
import math
import threading
from typing import TYPE_CHECKING

from convoy_runtime.engine.config import AgentSettings
from convoy_runtime.engine.errors import ConvoyError
from convoy_runtime.engine.safety import (
    STALL_REPEAT_S,
    STALL_SETTLE_S,
    SafetyInputs,
    SafetyLimits,
    SafetyOutput,
    SafetySupervisor,
)
from protocols.messages import OperatorAction, OperatorCommand, RobotState

if TYPE_CHECKING:
    from robots.arduino import ArduinoLink

log = logging.getLogger("convoy.agent")

REARM_STATES = frozenset({RobotState.READY, RobotState.HOLD})
"""States in which a board whose motor watchdog tripped is armed again by the agent (the
robot stands; a trip while RUNNING leads to READY (safety rule 6a) or HOLD first)."""
STOP_STATES = frozenset({RobotState.HOLD, RobotState.ESTOP, RobotState.FAULT})
"""Entering one of these is logged as a warning."""
REARM_EVERY_NS = 500_000_000
"""A tripped board is armed again at most this often."""


def supervisor_for(settings: AgentSettings) -> SafetySupervisor:
    """The safety supervisor of ``settings``; it counts its windows in ticks of this agent's
    loop rate (``pose_rate_hz``)."""
    rate_hz = settings.publish.pose_rate_hz
    safety = settings.safety
    return SafetySupervisor(SafetyLimits(
        stall_settle_ticks=max(1, math.ceil(STALL_SETTLE_S * rate_hz)),
        stall_repeat_ticks=math.ceil(STALL_REPEAT_S * rate_hz),
        predecessor_degraded_s=safety.predecessor_degraded_s,
        predecessor_hold_s=safety.predecessor_hold_s,
        planner_silent_s=safety.planner_silent_s,
        scan_stale_s=safety.scan_stale_s,
        loop_stall_s=safety.loop_stall_s,
        stall_recover_s=safety.stall_recover_s,
    ))


class Health:
    """The agent's side of the safety supervisor.

    Args:
        settings: the robot's configuration (``[safety]``, the loop rate).
    """

    def __init__(self, settings: AgentSettings) -> None:
        self.supervisor = supervisor_for(settings)
        self.lock = threading.Lock()
        """Held around every use of :attr:`supervisor` (the loop and the bus threads)."""
        self._decel_mps2 = settings.safety.decel_mps2
        self._logged_state: RobotState | None = None
        self._stall_recoveries_logged = 0
        self._recovered_mono_ns = 0
        self._board_resets_seen = 0
        self._rearm_after_ns = 0
        self._estop_sent = False
        self.last_cmd = (0.0, 0.0)
        """The (v, ω) the last tick commanded (a controlled stop ramps it down)."""

    @property
    def state(self) -> RobotState:
        with self.lock:
            return self.supervisor.state

    def board_reset(self, resets: int) -> bool:
        """Whether the driver's count of board resets changed since the last tick: a reset
        board (new HELLO, or its clock going back) is re-armed by the driver, but it dropped
        its motors and its state, so the supervisor treats it as a fault."""
        seen, self._board_resets_seen = self._board_resets_seen, resets
        return resets != seen

    def fresh_after_recovery(self, telemetry_age_s: float | None, now_mono_ns: int) -> bool:
        """Back from a stall or a trip, start only on a board state reported since then."""
        if not self.supervisor.recovering:
            return True
        return telemetry_age_s is not None and (
            telemetry_age_s < (now_mono_ns - self._recovered_mono_ns) * 1e-9)

    def step(self, inputs: SafetyInputs, now_mono_ns: int) -> SafetyOutput:
        """Step the supervisor; log a change of state (with what is wrong: a HOLD or FAULT in
        a run's log then says why, long after the status stream is gone) and a stall
        recovery."""
        with self.lock:
            out = self.supervisor.step(inputs)
            recoveries = self.supervisor.stall_recoveries
        if out.state is not self._logged_state:
            was = "" if self._logged_state is None else f"{self._logged_state.value} -> "
            log.log(logging.WARNING if out.state in STOP_STATES else logging.INFO,
                    "state %s%s%s", was, out.state.value,
                    f" ({', '.join(out.faults)})" if out.faults else "")
            self._logged_state = out.state
            if recoveries != self._stall_recoveries_logged:
                self._stall_recoveries_logged = recoveries
                self._recovered_mono_ns = now_mono_ns
                log.warning("commands reached the board late (a stall of this process or of the "
                            "serial link): stopped, going on by itself (%d so far; another "
                            "within %.0f s latches HOLD)", recoveries, STALL_REPEAT_S)
        return out

    def operator(self, cmd: OperatorCommand) -> bool:
        """Apply an operator's ESTOP, HOLD, RESUME or RESUME_INPUTS; False when it does not
        apply (a topology resume of an operator's HOLD or ESTOP, or with no HOLD at all)."""
        with self.lock:
            if cmd.action is OperatorAction.ESTOP:
                self.supervisor.estop(cmd.reason or "operator estop")
            elif cmd.action is OperatorAction.HOLD:
                self.supervisor.hold(cmd.reason or "operator hold")
            elif cmd.action is OperatorAction.RESUME and self.supervisor.resume():
                self._estop_sent = False
            elif (cmd.action is OperatorAction.RESUME_INPUTS
                  and not self.supervisor.resume_inputs()):
                # Not the authority's to lift.
                log.info("topology resume ignored in %s", self.supervisor.state.value)
                return False
        return True

    def estop_once(self, link: ArduinoLink) -> None:
        """Send ESTOP to the board on the first tick of an ESTOP (until the next resume)."""
        if not self._estop_sent:
            link.estop()
            self._estop_sent = True

    def stopping(self, dt_s: float) -> tuple[float, float]:
        """A controlled stop: ramp the last command down at the configured deceleration."""
        v, w = self.last_cmd
        if v <= 0.0:
            return 0.0, 0.0
        v_new = max(0.0, v - self._decel_mps2 * dt_s)
        return v_new, w * (v_new / v)

    def rearm(self, link: ArduinoLink, now_mono_ns: int, state: RobotState) -> None:
        """Arm a board whose motor watchdog tripped while the robot stands (READY, or HOLD;
        a trip while driving leads to one of them first): its setpoints are zero, so arming
        never restarts motion by itself; out of HOLD only the operator's resume does. At most
        every :data:`REARM_EVERY_NS`; the telemetry shows when it took."""
        if now_mono_ns < self._rearm_after_ns:
            return
        self._rearm_after_ns = now_mono_ns + REARM_EVERY_NS
        log.warning("the board's motor watchdog tripped (commands arrived late); arming it "
                    "again in %s", state.value)
        try:
            link.request_arm()
        except ConvoyError as exc:
            log.warning("re-arm failed: %s", exc)
