"""A dead loop ends the process (``docs/safety.md``, a dead loop): an exception in the control
tick or in any bus callback of the agent sends ESTOP to the board, logs the traceback,
publishes FAULT once and makes the agent exit non-zero, so that systemd restarts it."""

from __future__ import annotations

import subprocess
import sys
import textwrap
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from convoy_runtime.engine.bus.memory import MemoryBus, MemoryNetwork
from convoy_runtime.engine.config import AgentSettings
from convoy_runtime.tools.sim.virtual_arduino import VirtualArduino, VirtualArduinoServer
from protocols.keys import fleet_key, robot_key
from protocols.messages import (
    Column,
    ConvoyTopology,
    MapCorrection,
    OperatorAction,
    OperatorCommand,
    Pose2D,
    PoseEstimate,
    RobotState,
    RobotStatus,
    VelocityCommand,
)
from tests.conftest import REPO_ROOT, RouterProcess, subprocess_env, wait_until

pytestmark = pytest.mark.timeout(60)


class Injected(RuntimeError):
    """The exception a test plants in the agent."""


def _raise(*_args: Any, **_kwargs: Any) -> Any:
    raise Injected("injected fault")


def _topology(net: MemoryNetwork) -> None:
    MemoryBus("operator", net).publish(fleet_key("lab", "topology"), ConvoyTopology(
        version=1, columns=(Column(robots=("r0", "r1")),)))


def _operator(net: MemoryNetwork) -> None:
    MemoryBus("operator", net).publish(fleet_key("lab", "operator"), OperatorCommand(
        action=OperatorAction.HOLD, reason="test"))


def _correction(net: MemoryNetwork) -> None:
    MemoryBus("offboard", net).publish(robot_key("lab", "r1", "correction"),
                                       MapCorrection(map_from_odom=Pose2D()))


def _history(net: MemoryNetwork) -> None:
    MemoryBus("r2", net).query(robot_key("lab", "r1", "history"), PoseEstimate, timeout_s=0.5)


def _presence(net: MemoryNetwork) -> None:
    MemoryBus("r2", net).declare_token(robot_key("lab", "r2", "alive"))


def _predecessor_pose(net: MemoryNetwork) -> None:
    _topology(net)
    MemoryBus("r0", net).publish(robot_key("lab", "r0", "pose"), PoseEstimate(
        pose=Pose2D(x_m=0.5), sender="r0"))


def _velocity_command(net: MemoryNetwork) -> None:
    MemoryBus("operator", net).publish(robot_key("lab", "r1", "cmd"),
                                       VelocityCommand(v_mps=0.0, omega_radps=0.0))


# (name, role, what to patch, how to make it run)
CALLBACKS: list[tuple[str, str, tuple[str, str], Callable[[MemoryNetwork], None]]] = [
    ("topology", "follower", ("agent", "_on_topology"), _topology),
    ("operator", "follower", ("agent", "_on_operator"), _operator),
    ("correction", "follower", ("agent", "_on_correction"), _correction),
    ("history query", "follower", ("reports", "history"), _history),
    ("presence", "follower", ("agent", "_on_presence"), _presence),
    ("predecessor pose", "follower", ("follower", "_on_pred_pose"), _predecessor_pose),
    ("velocity command", "leader", ("leader", "_on_cmd"), _velocity_command),
]


def _run_agent(role: str, net: MemoryNetwork, server: VirtualArduinoServer,
               prepare: Callable[[Any], None]) -> tuple[Any, threading.Thread, list[Any]]:
    from robots.agent import Agent

    settings = AgentSettings.model_validate({
        "fleet": "lab", "robot_id": "r1", "role": role, "leader": {"source": "bus"},
        "serial": {"port": server.url}})
    agent = Agent(settings, bus=MemoryBus("r1", net))
    prepare(agent)
    result: list[Any] = []
    runner = threading.Thread(target=lambda: result.append(agent.run(threading.Event())))
    runner.start()
    return agent, runner, result


def _faults(statuses: list[RobotStatus]) -> list[RobotStatus]:
    return [s for s in statuses if s.state is RobotState.FAULT]


@pytest.mark.parametrize(("name", "role", "target", "trigger"), CALLBACKS,
                         ids=[c[0] for c in CALLBACKS])
def test_an_exception_in_a_callback_stops_the_board_and_ends_the_agent(
        name: str, role: str, target: tuple[str, str],
        trigger: Callable[[MemoryNetwork], None], monkeypatch: pytest.MonkeyPatch,
        caplog: pytest.LogCaptureFixture) -> None:
    from robots.agent import EXIT_CRASH, Agent
    from robots.agent_reports import Reports
    from robots.follower import FollowerRole
    from robots.leader import LeaderRole

    owner, method = target
    cls = {"agent": Agent, "reports": Reports, "follower": FollowerRole,
           "leader": LeaderRole}[owner]
    monkeypatch.setattr(cls, method, _raise)
    net = MemoryNetwork()
    statuses: list[RobotStatus] = []
    MemoryBus("operator", net).subscribe(robot_key("lab", "r1", "status"), RobotStatus,
                                         lambda rec: statuses.append(rec.msg))
    arduino = VirtualArduino(ticks_per_rev=360, boot_delay_s=0.05)
    with VirtualArduinoServer(arduino, self_step_hz=200.0) as server:
        # The presence watcher runs on declaration (the agent's own token): nothing to wait for.
        agent, runner, result = _run_agent(role, net, server, lambda agent: None)
        try:
            if name != "presence":
                assert wait_until(lambda: arduino.armed and bool(statuses), timeout_s=10.0)
                assert arduino.stats.estops == 0
                trigger(net)
            runner.join(timeout=10.0)
            assert not runner.is_alive(), f"the agent survived an exception in its {name}"
        finally:
            agent._crashed("test teardown", RuntimeError("teardown"))
            runner.join(timeout=10.0)
        assert result == [EXIT_CRASH]
        assert arduino.stats.estops >= 1 and arduino.estop_latched
    faults = _faults(statuses)
    assert len(faults) == 1, statuses
    assert "crashed:Injected" in faults[0].faults
    assert any(r.exc_info is not None and r.exc_info[0] is Injected for r in caplog.records)


def test_an_exception_in_the_tick_of_a_driving_robot_stops_its_wheels() -> None:
    from robots.agent import EXIT_CRASH

    net = MemoryNetwork()
    statuses: list[RobotStatus] = []
    operator = MemoryBus("operator", net)
    operator.subscribe(robot_key("lab", "r1", "status"), RobotStatus,
                       lambda rec: statuses.append(rec.msg))
    arduino = VirtualArduino(ticks_per_rev=360, boot_delay_s=0.05)
    crash = threading.Event()

    def prepare(agent: Any) -> None:
        tick = agent._tick

        def crashing_tick(*args: Any) -> Any:
            if crash.is_set():
                raise Injected("injected fault in the tick")
            return tick(*args)

        agent._tick = crashing_tick

    stop = threading.Event()

    def drive() -> None:
        while not stop.wait(0.05):
            operator.publish(robot_key("lab", "r1", "cmd"),
                             VelocityCommand(v_mps=0.1, omega_radps=0.0, ttl_ms=300))

    driver = threading.Thread(target=drive)
    with VirtualArduinoServer(arduino, self_step_hz=200.0) as server:
        agent, runner, result = _run_agent("leader", net, server, prepare)
        driver.start()
        try:
            assert wait_until(lambda: agent.supervisor.state is RobotState.RUNNING
                              and arduino.wheel_setpoints_radps[0] > 0, timeout_s=10.0)
            crash.set()
            runner.join(timeout=10.0)
            assert not runner.is_alive()
        finally:
            stop.set()
            driver.join(timeout=5.0)
            agent._crashed("test teardown", RuntimeError("teardown"))
            runner.join(timeout=10.0)
        assert result == [EXIT_CRASH]
        assert arduino.estop_latched
        assert arduino.wheel_setpoints_radps == (0.0, 0.0)
    assert len(_faults(statuses)) == 1, statuses


CRASHING_AGENT = textwrap.dedent("""
    import sys, threading
    import robots.agent as agent_module

    tick = agent_module.Agent._tick
    calls = [0]

    def crashing_tick(self, *args):
        calls[0] += 1
        if calls[0] == 40:
            raise OverflowError("injected: 1e308 squared")
        return tick(self, *args)

    agent_module.Agent._tick = crashing_tick
    # A non-daemon thread the crash leaves behind must not keep the process alive.
    threading.Thread(target=threading.Event().wait).start()
    sys.exit(agent_module.main(["--config", sys.argv[1]]))
""")


@pytest.mark.integration
def test_a_crashing_agent_process_exits_4_with_its_board_stopped(
        router: RouterProcess, tmp_path: Path) -> None:
    arduino = VirtualArduino(ticks_per_rev=360, boot_delay_s=0.05)
    with VirtualArduinoServer(arduino, self_step_hz=200.0) as server:
        config = tmp_path / "r1.toml"
        config.write_text(textwrap.dedent(f"""
            fleet = "lab"
            robot_id = "r1"
            role = "follower"
            [serial]
            port = "{server.url}"
            [zenoh]
            connect = ["{router.endpoint}"]
        """))
        script = tmp_path / "crashing_agent.py"
        script.write_text(CRASHING_AGENT)
        started = time.monotonic()
        proc = subprocess.run([sys.executable, str(script), str(config)], cwd=REPO_ROOT,
                              env=subprocess_env(), capture_output=True, text=True,
                              timeout=40.0)
        assert proc.returncode == 4, proc.stderr
        assert "OverflowError: injected" in proc.stderr  # the traceback is in the log
        assert arduino.estop_latched
        assert time.monotonic() - started < 40.0
