"""The board's motor watchdog after a trip: a standing agent arms the board again (a moving one
latches HOLD, see test_safety.py), and the simulated board does not trip on commands that
reached its socket in time."""

from __future__ import annotations

import socket
import threading
import time

import pytest

from convoy_runtime.bus.memory import MemoryBus, MemoryNetwork
from convoy_runtime.config import AgentSettings
from convoy_runtime.sim.virtual_arduino import VirtualArduino, VirtualArduinoServer
from protocols.arduino_link import Arm, SetWheels, encode_frame
from protocols.messages import RobotState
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
