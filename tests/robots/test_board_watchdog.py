"""The board's motor watchdog after a trip: a standing agent arms the board again, a moving one
goes on through READY after a short stall of its own loop (safety rules 3a and 6a; a repeat
latches HOLD, see test_safety.py), and the simulated board does not trip on commands that
reached its socket in time."""

from __future__ import annotations

import logging
import socket
import threading
import time

import pytest

from convoy_runtime.engine.bus.memory import MemoryBus, MemoryNetwork
from convoy_runtime.engine.config import AgentSettings
from convoy_runtime.tools.sim.virtual_arduino import VirtualArduino, VirtualArduinoServer
from protocols.arduino_link import Arm, SetWheels, encode_frame
from protocols.keys import robot_key
from protocols.messages import RobotState, RobotStatus, VelocityCommand
from tests.conftest import wait_until

pytestmark = pytest.mark.timeout(60)


def test_a_standing_agent_arms_a_board_whose_watchdog_tripped() -> None:
    from robots.agent import Agent

    arduino = VirtualArduino(ticks_per_rev=360, boot_delay_s=0.05)
    with VirtualArduinoServer(arduino, self_step_hz=200.0) as server:
        # A follower with no predecessor on the bus: READY, commanding zero.
        settings = AgentSettings.model_validate({
            "fleet": "lab", "robot_id": "r1", "role": "follower",
            "serial": {"port": server.url}})
        agent = Agent(settings, bus=MemoryBus("r1", MemoryNetwork()))
        stop = threading.Event()
        runner = threading.Thread(target=agent.run, args=(stop,))
        runner.start()
        try:
            assert wait_until(lambda: arduino.armed and agent.supervisor.state is RobotState.READY,
                              timeout_s=10.0)
            # The board's clock jumps ahead of the commands: its watchdog trips.
            arduino.step(time.monotonic() + 1.0)
            assert arduino.stats.watchdog_trips == 1
            assert wait_until(lambda: arduino.armed and not arduino.watchdog_tripped, timeout_s=5.0)
            assert agent.supervisor.state is RobotState.READY
            assert arduino.stats.watchdog_trips == 1
        finally:
            stop.set()
            runner.join(timeout=10.0)
        assert not runner.is_alive()


def test_poll_input_takes_waiting_commands_before_the_clock_moves() -> None:
    arduino = VirtualArduino(ticks_per_rev=360)
    server = VirtualArduinoServer(arduino)
    # The server thread never reads, as when the simulator process is too busy to run it.
    server._read_client = lambda client: None  # type: ignore[method-assign]
    with server:
        client = socket.create_connection(("127.0.0.1", server.port), timeout=5.0)
        try:
            assert wait_until(lambda: server.client_connected, timeout_s=5.0)
            arduino.step(0.0)  # boots: HELLO
            client.sendall(encode_frame(Arm(), 0))
            server.poll_input()
            assert arduino.armed
            for i in range(1, 5):
                # Every 0.2 s a command with a 0.3 s ttl lands in the socket; the board's clock
                # moves on only after the world polled it.
                client.sendall(encode_frame(SetWheels(1000, 1000, 300), i))
                time.sleep(0.05)
                server.poll_input()
                arduino.step(0.2 * i)
                assert arduino.wheel_setpoints_radps == (1.0, 1.0), i
            assert arduino.stats.watchdog_trips == 0
            arduino.step(0.8 + 0.31)  # no command since 0.8 s: now it trips
            assert arduino.stats.watchdog_trips == 1
        finally:
            client.close()


def test_a_short_stall_of_a_driving_agent_goes_on_without_an_operator(
    caplog: pytest.LogCaptureFixture,
) -> None:
    from robots.agent import Agent

    caplog.set_level(logging.WARNING, logger="convoy.agent")

    arduino = VirtualArduino(ticks_per_rev=360, boot_delay_s=0.05)
    net = MemoryNetwork()
    with VirtualArduinoServer(arduino, self_step_hz=200.0) as server:
        settings = AgentSettings.model_validate({
            "fleet": "lab", "robot_id": "r0", "role": "leader", "leader": {"source": "bus"},
            "serial": {"port": server.url}})
        agent = Agent(settings, bus=MemoryBus("r0", net))
        states: list[RobotState] = []
        step = agent.supervisor.step

        def recording_step(inputs):  # type: ignore[no-untyped-def]
            out = step(inputs)
            if not states or states[-1] is not out.state:
                states.append(out.state)
            return out

        agent.supervisor.step = recording_step  # type: ignore[method-assign]
        # One tick of the loop takes 0.45 s, as if the process were descheduled: the next tick
        # comes 0.4 s late, and the board's watchdog stops the motors meanwhile.
        stall = threading.Event()
        tick = agent._tick

        def stalling_tick(*args):  # type: ignore[no-untyped-def]
            out = tick(*args)
            if stall.is_set():
                stall.clear()
                time.sleep(0.45)
            return out

        agent._tick = stalling_tick  # type: ignore[method-assign]
        operator = MemoryBus("operator", net)
        statuses: list[RobotStatus] = []
        operator.subscribe(robot_key("lab", "r0", "status"), RobotStatus,
                           lambda rec: statuses.append(rec.msg))
        stop = threading.Event()

        def drive() -> None:
            while not stop.wait(0.05):
                operator.publish(robot_key("lab", "r0", "cmd"),
                                 VelocityCommand(v_mps=0.1, omega_radps=0.0, ttl_ms=300))

        threads = [threading.Thread(target=agent.run, args=(stop,)),
                   threading.Thread(target=drive)]
        for thread in threads:
            thread.start()
        try:
            assert wait_until(lambda: agent.supervisor.state is RobotState.RUNNING
                              and arduino.wheel_setpoints_radps[0] > 0, timeout_s=10.0)
            stall.set()
            assert wait_until(lambda: arduino.stats.watchdog_trips >= 1, timeout_s=5.0)
            assert wait_until(lambda: agent.supervisor.stall_recoveries == 1
                              and agent.supervisor.state is RobotState.RUNNING
                              and arduino.wheel_setpoints_radps[0] > 0, timeout_s=10.0), states
            # The count reaches the status (and `convoy status`); a bus-driven leader runs no
            # course, so it reports no course clock.
            assert wait_until(lambda: bool(statuses) and statuses[-1].recoveries == 1,
                              timeout_s=5.0)
            assert statuses[-1].course_s is None
        finally:
            stop.set()
            for thread in threads:
                thread.join(timeout=10.0)
        assert not any(thread.is_alive() for thread in threads)
        # FAULT (the late tick), READY (the board armed again), RUNNING: never HOLD.
        after = states[states.index(RobotState.FAULT):]
        assert after[:3] == [RobotState.FAULT, RobotState.READY, RobotState.RUNNING], states
        assert RobotState.HOLD not in states, states
        assert any("going on by itself (1 so far" in r.getMessage() for r in caplog.records)
