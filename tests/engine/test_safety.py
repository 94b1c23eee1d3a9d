"""The safety state machine, transition by transition (the table of convoy_runtime/engine/safety.py)."""

from __future__ import annotations

import math

import pytest

from convoy_runtime.engine.safety import SafetyInputs, SafetyLimits, SafetySupervisor
from protocols.messages import RobotState as S

OK = SafetyInputs(arduino_ok=True, predecessor_age_s=0.05)
STALL = SafetyInputs(arduino_ok=True, predecessor_age_s=0.05, loop_late_s=0.4)
TRIPPED = SafetyInputs(arduino_ok=True, predecessor_age_s=0.05, board_tripped=True)


def _settle(sup: SafetySupervisor, inputs: SafetyInputs = OK) -> list[S]:
    return [sup.step(inputs).state for _ in range(sup.limits.stall_settle_ticks)]


def in_state(state: S) -> SafetySupervisor:
    sup = SafetySupervisor()
    sup.state = state
    return sup


def test_rule4_boot_to_ready_when_arduino_up() -> None:
    sup = SafetySupervisor()
    assert sup.step(OK).state is S.READY


def test_boot_stays_in_fault_without_arduino() -> None:
    sup = SafetySupervisor()
    out = sup.step(SafetyInputs(arduino_ok=False))
    assert out.state is S.FAULT and out.speed_scale == 0.0 and "arduino:down" in out.faults


def test_rule8_ready_to_running_with_fresh_predecessor() -> None:
    sup = in_state(S.READY)
    out = sup.step(OK)
    assert out.state is S.RUNNING and out.speed_scale == 1.0 and out.extra_gap_m == 0.0


@pytest.mark.parametrize("age_s", [0.6, 1.0, 1.6, math.inf])
def test_rule7_ready_waits_without_fresh_predecessor(age_s: float) -> None:
    sup = in_state(S.READY)
    out = sup.step(SafetyInputs(arduino_ok=True, predecessor_age_s=age_s))
    assert out.state is S.READY and out.speed_scale == 0.0


def test_rule8_ready_waits_until_start_allowed() -> None:
    sup = in_state(S.READY)
    assert sup.step(SafetyInputs(arduino_ok=True, start_allowed=False)).state is S.READY
    assert sup.step(SafetyInputs(arduino_ok=True, start_allowed=True)).state is S.RUNNING


def test_rule9_running_to_degraded_after_half_a_second() -> None:
    sup = in_state(S.RUNNING)
    out = sup.step(SafetyInputs(arduino_ok=True, predecessor_age_s=0.51))
    assert out.state is S.DEGRADED
    assert out.extra_gap_m == pytest.approx(0.10)
    assert 0.0 < out.speed_scale <= 0.5
    assert "predecessor:stale" in out.faults


def test_degraded_speed_ramps_to_zero_at_hold() -> None:
    lim = SafetyLimits()
    scales = []
    for age_s in (0.5001, 0.75, 1.0, 1.25, 1.3, 1.5):
        sup = in_state(S.DEGRADED)
        scales.append(sup.step(SafetyInputs(arduino_ok=True, predecessor_age_s=age_s))
                      .speed_scale)
    assert scales[0] == pytest.approx(lim.degraded_speed_scale, abs=1e-3)
    assert scales == sorted(scales, reverse=True)
    assert scales[-2] == pytest.approx(0.0)  # zero a margin before HOLD latches
    assert scales[-1] == 0.0


def test_rule10_degraded_back_to_running() -> None:
    sup = in_state(S.DEGRADED)
    assert sup.step(OK).state is S.RUNNING


@pytest.mark.parametrize("state", [S.RUNNING, S.DEGRADED])
@pytest.mark.parametrize("inputs, reason", [
    (SafetyInputs(arduino_ok=True, predecessor_age_s=1.51), "predecessor"),
    (SafetyInputs(arduino_ok=True, planner_age_s=2.01), "planner"),
    (SafetyInputs(arduino_ok=True, scan_age_s=2.01), "scan"),
    (SafetyInputs(arduino_ok=True, predecessor_age_s=1.51, board_tripped=True), "predecessor"),
    (SafetyInputs(arduino_ok=True, column_age_s=1.51), "column"),
])
def test_rule6_moving_to_hold_on_stale_input(state: S, inputs: SafetyInputs,
                                             reason: str) -> None:
    sup = in_state(state)
    out = sup.step(inputs)
    assert out.state is S.HOLD and out.speed_scale == 0.0
    assert reason in sup.latched_reason
    assert any(f.startswith("latched:") for f in out.faults)


def test_rule6a_a_board_trip_alone_goes_on_through_ready() -> None:
    sup = in_state(S.RUNNING)
    out = sup.step(TRIPPED)
    assert out.state is S.READY and out.speed_scale == 0.0 and "arduino:watchdog" in out.faults
    assert sup.stall_recoveries == 1 and not sup.latched_reason
    assert sup.step(TRIPPED).state is S.READY  # rule 7: waits for the board to be armed
    assert sup.step(OK).state is S.RUNNING


def test_rule6_a_second_trip_or_a_stall_soon_after_latches() -> None:
    sup = in_state(S.RUNNING)
    sup.step(TRIPPED)
    assert sup.step(OK).state is S.RUNNING
    out = sup.step(TRIPPED)
    assert out.state is S.HOLD and "watchdog" in sup.latched_reason
    # A trip, then a stall: the stall latches (the window is shared).
    sup = in_state(S.RUNNING)
    sup.step(TRIPPED)
    sup.step(OK)
    sup.step(STALL)
    assert _settle(sup)[0] is S.HOLD
    # Switched off (any bound below loop_stall_s): every trip latches.
    for bound in (0.0, 0.1):
        sup = SafetySupervisor(SafetyLimits(stall_recover_s=bound))
        sup.state = S.RUNNING
        assert sup.step(TRIPPED).state is S.HOLD
    # The window is counted from the recovery: just past it, a trip goes on again.
    sup = in_state(S.RUNNING)
    sup.step(TRIPPED)
    for _ in range(sup.limits.stall_repeat_ticks):
        sup.step(OK)
    assert sup.step(TRIPPED).state is S.READY and sup.stall_recoveries == 2


def test_rule6_a_degraded_robot_whose_board_trips_latches() -> None:
    # Its predecessor data is already old: the trip is not alone.
    sup = in_state(S.DEGRADED)
    out = sup.step(SafetyInputs(arduino_ok=True, predecessor_age_s=1.4, board_tripped=True))
    assert out.state is S.HOLD and "watchdog" in sup.latched_reason


def test_a_leader_keeps_driving_while_its_column_is_on_the_bus() -> None:
    sup = in_state(S.RUNNING)
    for age in (0.0, 1.0, 1.5):
        out = sup.step(SafetyInputs(arduino_ok=True, column_age_s=age))
        assert out.state is S.RUNNING and "column:lost" not in out.faults
    out = sup.step(SafetyInputs(arduino_ok=True, column_age_s=1.6))
    assert out.state is S.HOLD and "column:lost" in out.faults
    # A leader whose column never showed up waits in READY (rule 7), without latching.
    ready = in_state(S.READY)
    out = ready.step(SafetyInputs(arduino_ok=True, column_age_s=math.inf))
    assert out.state is S.READY and "column:lost" in out.faults
    assert ready.step(SafetyInputs(arduino_ok=True, column_age_s=0.0)).state is S.RUNNING


def test_rule7_ready_waits_for_a_tripped_board_to_be_armed() -> None:
    sup = in_state(S.READY)
    out = sup.step(SafetyInputs(arduino_ok=True, predecessor_age_s=0.05, board_tripped=True))
    assert out.state is S.READY and out.speed_scale == 0.0
    assert "arduino:watchdog" in out.faults
    assert sup.step(OK).state is S.RUNNING


def test_rule5_hold_is_latched_until_resume() -> None:
    sup = in_state(S.RUNNING)
    sup.step(SafetyInputs(arduino_ok=True, predecessor_age_s=2.0))
    for _ in range(50):  # fresh data again: still held
        assert sup.step(OK).state is S.HOLD
    assert sup.resume() is True
    assert sup.state is S.READY
    assert sup.step(OK).state is S.RUNNING


def test_event_e_estop_from_every_state_is_latched() -> None:
    for state in S:
        sup = in_state(state)
        sup.estop()
        for inputs in (OK, SafetyInputs(arduino_ok=False), SafetyInputs(arduino_ok=True,
                                                                        loop_late_s=1.0)):
            out = sup.step(inputs)  # rule 1: nothing leaves ESTOP but a resume
            assert out.state is S.ESTOP and out.estop and out.speed_scale == 0.0
        sup.hold()
        assert sup.state is S.ESTOP  # hold does not downgrade an estop
        assert sup.resume() and sup.state is S.READY


def test_event_h_operator_hold() -> None:
    sup = in_state(S.RUNNING)
    sup.hold("checking r3")
    out = sup.step(OK)
    assert out.state is S.HOLD and "latched:checking r3" in out.faults


def test_event_r_resume_outside_latched_states_does_nothing() -> None:
    for state in (S.BOOT, S.READY, S.RUNNING, S.DEGRADED, S.FAULT):
        sup = in_state(state)
        assert sup.resume() is False
        assert sup.state is state


@pytest.mark.parametrize("state", [S.BOOT, S.READY, S.RUNNING, S.DEGRADED, S.HOLD])
@pytest.mark.parametrize("inputs, fault", [
    (SafetyInputs(arduino_ok=False), "arduino:down"),
    (SafetyInputs(arduino_ok=True, arduino_reset=True), "arduino:reset"),
    (SafetyInputs(arduino_ok=True, loop_late_s=0.21), "control:loop_stall"),
])
def test_rule2_hard_faults(state: S, inputs: SafetyInputs, fault: str) -> None:
    sup = in_state(state)
    out = sup.step(inputs)
    assert out.state is S.FAULT and out.speed_scale == 0.0 and fault in out.faults


def test_loop_late_within_bound_is_no_fault() -> None:
    sup = in_state(S.RUNNING)
    assert sup.step(SafetyInputs(arduino_ok=True, loop_late_s=0.19)).state is S.RUNNING


def test_rule3_fault_recovers_into_latched_hold() -> None:
    sup = in_state(S.RUNNING)
    sup.step(SafetyInputs(arduino_ok=False))
    assert sup.state is S.FAULT
    assert sup.step(SafetyInputs(arduino_ok=False)).state is S.FAULT  # still down
    out = sup.step(OK)
    assert out.state is S.HOLD and "fault" in sup.latched_reason
    assert sup.step(OK).state is S.HOLD
    assert sup.resume() and sup.step(OK).state is S.RUNNING


@pytest.mark.parametrize("state", [S.READY, S.RUNNING, S.DEGRADED])
def test_rule3a_a_short_stall_goes_on_through_ready(state: S) -> None:
    sup = in_state(state)
    assert sup.step(STALL).state is S.FAULT
    # Stopped for the settle ticks (the board's telemetry reports its trip meanwhile) ...
    states = _settle(sup, TRIPPED)
    assert states[:-1] == [S.FAULT] * (len(states) - 1) and states[-1] is S.READY
    assert sup.stall_recoveries == 1 and not sup.latched_reason
    # ... then READY waits for the board to be armed again, and starts on fresh data.
    assert sup.step(TRIPPED).state is S.READY
    assert sup.step(OK).state is S.RUNNING


def test_rule3_a_second_late_tick_in_one_episode_latches() -> None:
    sup = in_state(S.RUNNING)
    sup.step(STALL)
    for _ in range(sup.limits.stall_settle_ticks - 1):
        assert sup.step(OK).state is S.FAULT
    assert sup.step(STALL).state is S.FAULT  # late again: the process keeps stalling
    assert sup.step(OK).state is S.HOLD and sup.stall_recoveries == 0


def test_rule3a_holds_at_the_bound_and_latches_past_it() -> None:
    limits = SafetyLimits()
    at = in_state(S.RUNNING)
    at.step(SafetyInputs(arduino_ok=True, loop_late_s=limits.stall_recover_s))
    assert _settle(at)[-1] is S.READY
    past = in_state(S.RUNNING)
    past.step(SafetyInputs(arduino_ok=True, loop_late_s=limits.stall_recover_s + 0.01))
    assert past.step(OK).state is S.HOLD


@pytest.mark.parametrize("stale", [
    SafetyInputs(arduino_ok=True, predecessor_age_s=1.6),
    SafetyInputs(arduino_ok=True, column_age_s=2.0),
])
def test_rule3_an_input_gone_stale_during_the_settle_latches(stale: SafetyInputs) -> None:
    sup = in_state(S.RUNNING)
    sup.step(STALL)
    assert sup.step(OK).state is S.FAULT
    assert sup.step(stale).state is S.HOLD and sup.stall_recoveries == 0
    assert _settle(sup)[-1] is S.HOLD


def test_rule7a_a_recovered_robot_latches_a_stale_input_until_it_runs() -> None:
    sup = in_state(S.RUNNING)
    sup.step(STALL)
    _settle(sup, TRIPPED)
    assert sup.state is S.READY and sup.recovering
    # Still READY behind a tripped board, the predecessor goes: HOLD, as it would have driving.
    sup.step(SafetyInputs(arduino_ok=True, predecessor_age_s=1.0, board_tripped=True))
    assert sup.state is S.READY  # old, but not yet past the hold bound: waits
    out = sup.step(SafetyInputs(arduino_ok=True, predecessor_age_s=1.6))
    assert out.state is S.HOLD and "predecessor" in sup.latched_reason
    assert not sup.recovering
    # Once RUNNING again it is an ordinary robot, and a READY that never moved just waits.
    sup = in_state(S.RUNNING)
    sup.step(TRIPPED)
    assert sup.step(OK).state is S.RUNNING and not sup.recovering
    assert in_state(S.READY).step(SafetyInputs(arduino_ok=True, predecessor_age_s=1.6)).state \
        is S.READY


def test_an_operator_hold_or_estop_during_the_settle_wins() -> None:
    sup = in_state(S.RUNNING)
    sup.step(STALL)
    sup.hold()
    assert _settle(sup)[-1] is S.HOLD
    sup = in_state(S.RUNNING)
    sup.step(STALL)
    sup.estop()
    assert _settle(sup)[-1] is S.ESTOP


@pytest.mark.parametrize("episode", [
    [SafetyInputs(arduino_ok=True, loop_late_s=1.2)],  # a frozen process, not a stall
    [STALL, SafetyInputs(arduino_ok=False)],  # the link went down too
    [SafetyInputs(arduino_ok=True, loop_late_s=0.4, arduino_reset=True)],
])
def test_rule3_anything_more_than_a_short_stall_latches(episode: list[SafetyInputs]) -> None:
    sup = in_state(S.RUNNING)
    for inputs in episode:
        assert sup.step(inputs).state is S.FAULT
    assert sup.step(OK).state is S.HOLD and "fault" in sup.latched_reason
    assert sup.stall_recoveries == 0


def test_rule3a_can_be_switched_off() -> None:
    sup = SafetySupervisor(SafetyLimits(stall_recover_s=0.0))
    sup.state = S.RUNNING
    sup.step(STALL)
    assert sup.step(OK).state is S.HOLD


@pytest.mark.parametrize("state", [S.HOLD, S.BOOT])
def test_rule3_a_stall_never_unlatches_a_hold(state: S) -> None:
    sup = in_state(state)
    sup.step(STALL)
    assert _settle(sup)[-1] is S.HOLD


def test_rule3_a_second_stall_soon_after_the_first_latches() -> None:
    sup = in_state(S.RUNNING)
    sup.step(STALL)
    _settle(sup)
    assert sup.step(OK).state is S.RUNNING
    for _ in range(sup.limits.stall_repeat_ticks - 2):
        sup.step(OK)
    sup.step(STALL)
    assert _settle(sup)[0] is S.HOLD
    # Long enough after a recovery, a stall is short again.
    sup = in_state(S.RUNNING)
    sup.step(STALL)
    _settle(sup)
    for _ in range(sup.limits.stall_repeat_ticks + 1):
        sup.step(OK)
    sup.step(STALL)
    assert _settle(sup)[-1] is S.READY and sup.stall_recoveries == 2


def test_transitions_are_counted() -> None:
    sup = SafetySupervisor()
    sup.step(OK)  # BOOT → READY
    sup.step(OK)  # READY → RUNNING
    sup.step(OK)  # stays
    assert sup.transitions == 2


def test_limits_are_checked() -> None:
    with pytest.raises(ValueError):
        SafetyLimits(predecessor_degraded_s=2.0, predecessor_hold_s=1.5)
    with pytest.raises(ValueError):
        SafetyLimits(degraded_speed_scale=1.5)
    with pytest.raises(ValueError):
        SafetyLimits(degraded_stop_margin_s=1.0)
    with pytest.raises(ValueError):
        SafetyLimits(stall_recover_s=-1.0)
    with pytest.raises(ValueError):
        SafetyLimits(stall_settle_ticks=0)



def test_a_topology_resume_never_lifts_an_operator_latch() -> None:
    """Rule RI: the authority's resume_inputs clears a HOLD a stale input latched, and nothing
    an operator latched, even when the operator's order came last (the race of a status that
    still said 'stale HOLD' when the authority decided)."""
    sup = SafetySupervisor()
    sup.state = S.HOLD  # latched by rule 6 on stale predecessor data
    assert sup.resume_inputs() and sup.state is S.READY
    for order in (sup.estop, sup.hold):
        sup.state = S.HOLD  # stale HOLD, then the operator's order arrives
        order("operator")
        assert not sup.resume_inputs()
        assert sup.state in (S.HOLD, S.ESTOP)
        assert sup.resume() and sup.state is S.READY  # only the operator's own resume
    sup.state = S.ESTOP
    assert not sup.resume_inputs()
