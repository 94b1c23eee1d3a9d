"""Faults survived: each fault injected into one shared convoy (processes on loopback).

One :class:`FaultConvoy` per module (router process, world, leader + 2 follower processes);
each test runs one episode of ``convoy bench faults`` and checks the bounds of
``docs/safety.md``. The episodes run in the benchmark's order, so a robot's position depends
on the ones before, as it would in a long field session. ``offboard_killed`` runs first, on
its own :class:`OffboardFaultConvoy` (planner-driven leader, offboard service), before the
shared convoy exists, so that the two never load the machine at once.
"""

from __future__ import annotations

import socket
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from convoy_runtime.tools.bench.fault_convoy import FaultConvoy
from convoy_runtime.tools.bench.fault_planner_convoy import OffboardFaultConvoy
from convoy_runtime.tools.bench.faults import (
    FAULTS_BY_NAME,
    TARGET_MIN_GAP_M,
    TARGET_PLANNER_LOSS_S,
    TARGET_POSE_ERROR_M,
    run_fault,
)
from convoy_runtime.tools.sim.fault_proxy import FaultProxy, ProxyMode

pytestmark = pytest.mark.integration

SIM_JITTER_S = 0.06
"""Tolerance on the command-loss stop here: the virtual board's watchdog trips when the world
thread steps it, and on a loaded 2-core machine a step can come one overrun late. On top of it
the test allows what the episode measured of the machine falling behind (``timing_slack_s``:
late world ticks, gaps in the ground-truth sampling). The bench reports the raw figure against
the strict 0.3 s target."""


@pytest.fixture(scope="module")
def convoy(tmp_path_factory: pytest.TempPathFactory) -> Iterator[FaultConvoy]:
    with FaultConvoy(out_dir=tmp_path_factory.mktemp("faults")) as running:
        yield running


def _episode(convoy: FaultConvoy, name: str, *, gap_allowance_m: float = 0.0) -> dict[str, Any]:
    result = run_fault(convoy, FAULTS_BY_NAME[name])
    assert result["precondition_running"], result
    assert result["recovered"], f"{name} not recovered: {result}"
    assert result["min_gap_m"] is not None, result
    assert result["min_gap_m"] >= TARGET_MIN_GAP_M - gap_allowance_m, (
        result["min_gap_pair"], result["min_gap_at_s"], result)
    behind_s = result["timing_slack_s"]["sample_gap_s"]
    for stop in result["stops"]:
        assert stop["commanded_zero_s"] is not None, f"{stop['robot']} never stopped: {result}"
        slack = behind_s
        if stop["cause"] != "predecessor_loss":
            slack += SIM_JITTER_S + result["timing_slack_s"]["world_late_s"]
        assert stop["commanded_zero_s"] <= stop["target_s"] + slack, result
    return result


@pytest.mark.timeout(90)
def test_offboard_killed_stops_the_planner_leader(tmp_path: Path) -> None:
    with OffboardFaultConvoy(out_dir=tmp_path) as planner_convoy:
        result = _episode(planner_convoy, "offboard_killed")
        # The leader stopped within 2 s of the SIGKILL, then latched HOLD (planner silent);
        # the restarted service took the goals and the resumed leader drives again.
        assert result["stops"][0]["commanded_zero_s"] <= TARGET_PLANNER_LOSS_S
        assert "HOLD" in result["states_seen"]["r0"], result
        assert "latched:planner silent for more than 2.0 s" in result["faults_seen"]["r0"]
        assert planner_convoy.offboard is not None and planner_convoy.offboard.alive
        assert planner_convoy.offboard.name == "offboard-2"


@pytest.mark.timeout(40)
def test_estop_stops_every_robot_at_once(convoy: FaultConvoy) -> None:
    result = _episode(convoy, "estop")
    assert {s["robot"] for s in result["stops"]} == set(convoy.robot_ids)
    assert all("ESTOP" in states for states in result["states_seen"].values())


@pytest.mark.timeout(40)
def test_frozen_agent_is_stopped_by_its_board(convoy: FaultConvoy) -> None:
    result = _episode(convoy, "agent_frozen")
    # The stalled loop noticed itself: FAULT, then HOLD latched "recovered from a fault".
    # FAULT lasts one tick right after SIGCONT, so its status may be gone by the next look.
    assert ("FAULT" in result["states_seen"]["r2"]
            or "latched:recovered from a fault" in result["faults_seen"]["r2"]), result


@pytest.mark.timeout(40)
def test_frozen_predecessor(convoy: FaultConvoy) -> None:
    result = _episode(convoy, "predecessor_frozen")
    assert "HOLD" in result["states_seen"]["r2"]


@pytest.mark.timeout(50)
def test_killed_predecessor_restarts_and_rejoins(convoy: FaultConvoy) -> None:
    result = _episode(convoy, "predecessor_killed")
    assert "HOLD" in result["states_seen"]["r2"]


@pytest.mark.timeout(50)
def test_router_killed_and_restarted(convoy: FaultConvoy) -> None:
    result = _episode(convoy, "router_restart")
    assert "HOLD" in result["states_seen"]["r1"] and "HOLD" in result["states_seen"]["r2"]
    # The leader saw its whole column vanish with the router: it held too.
    assert "HOLD" in result["states_seen"]["r0"], result["states_seen"]
    assert any("column" in f for f in result["faults_seen"]["r0"]), result["faults_seen"]


def _states_the_fault_explains(result: dict[str, Any], rid: str) -> set[str]:
    """``rid``'s states in the episode, less a FAULT → HOLD of its own stalled loop.

    On a loaded machine an agent process can be descheduled past the SET_WHEELS ttl: its board
    stops and the loop sees its own stall. A stall of up to 1 s goes on by itself (rule 3a of
    docs/safety.md); a longer one latches HOLD "recovered from a fault" (rule 3). That is the
    machine, not the fault under test, and the fault's reasons (predecessor data, the link)
    never appear in that latch.
    """
    states = set(result["states_seen"][rid])
    if "latched:recovered from a fault" in result["faults_seen"][rid]:
        states -= {"FAULT", "HOLD"}
    return states


@pytest.mark.timeout(40)
def test_delayed_link_keeps_running(convoy: FaultConvoy) -> None:
    result = _episode(convoy, "link_delay")
    assert "HOLD" not in _states_the_fault_explains(result, "r2"), result
    assert not any("predecessor" in f for f in result["faults_seen"]["r2"]
                   if f.startswith("latched:")), result


@pytest.mark.timeout(40)
def test_blackholed_link_holds_then_recovers(convoy: FaultConvoy) -> None:
    result = _episode(convoy, "link_blackhole")
    assert "HOLD" in result["states_seen"]["r2"]


@pytest.mark.timeout(40)
def test_reset_link_reconnects(convoy: FaultConvoy) -> None:
    _episode(convoy, "link_reset")
    assert convoy.proxy is not None and convoy.proxy.stats.resets >= 1


@pytest.mark.timeout(40)
def test_serial_unplug_and_replug(convoy: FaultConvoy) -> None:
    result = _episode(convoy, "serial_unplug")
    assert "FAULT" in result["states_seen"]["r1"]


@pytest.mark.timeout(40)
def test_board_reset_mid_run(convoy: FaultConvoy) -> None:
    assert convoy.runner is not None
    boots = convoy.runner.arduino("r1").stats.boots
    _episode(convoy, "board_reset")
    assert convoy.runner.arduino("r1").stats.boots == boots + 1
    assert convoy.runner.arduino("r1").armed  # re-armed by the driver and the resume


@pytest.mark.timeout(40)
def test_board_watchdog_reset_mid_run(convoy: FaultConvoy) -> None:
    # Right after the board reset, so that every episode after it drives on its odometry:
    # r1 once came within 0.11 m of r0 in those, its pose 2 cm off for good, because the first
    # frame of the new boot was dropped with what the wheels rolled since the reset.
    assert convoy.runner is not None
    boots = convoy.runner.arduino("r1").stats.boots
    _episode(convoy, "board_watchdog")
    board = convoy.runner.arduino("r1")
    assert board.stats.boots == boots + 1 and board.armed


@pytest.mark.timeout(50)
def test_process_restart_rejoins(convoy: FaultConvoy) -> None:
    _episode(convoy, "process_restart")
    assert convoy.agents["r2"].alive


@pytest.mark.timeout(40)
def test_clock_offset_changes_nothing(convoy: FaultConvoy) -> None:
    result = _episode(convoy, "clock_offset")
    # r1 stamps 0.2 s ahead for the whole run; its follower never notices.
    assert _states_the_fault_explains(result, "r2") == {"RUNNING"}, result


@pytest.mark.timeout(60)
def test_an_agent_restarted_mid_run_resumes_from_its_stored_pose(convoy: FaultConvoy) -> None:
    # Run last of the course episodes: the restarted robot's pose stays a prediction until an
    # operator sets it, so nothing after it would start from a known state. It reports
    # pose:predicted, and the robot behind it keeps the prediction's margin more gap to it
    # (it once came within 0.117 m, steering by a pose 7 cm off).
    result = _episode(convoy, "agent_restarted")
    assert convoy.agents["r2"].alive
    # Until an operator sets its pose, r2 says its pose is a prediction.
    assert "pose:predicted" in convoy.statuses()["r2"].faults, convoy.describe_robots()
    log = (convoy.out_dir / "logs" / f"r2-{convoy._restarts['r2']}.log").read_text()
    assert "a restart mid-run: resuming from the pose stored" in log
    assert "pose:unknown" not in result["faults_seen"]["r2"]
    # It knows where it stands: its statuses' poses are its true ones, within the distance at
    # which a follower still hands its reference down the column (the controller's
    # reference_tolerance_m, 0.1 m). The bench's own target is stricter (TARGET_POSE_ERROR_M,
    # 5 cm) and reports the figure; a restart from the configured pose is off by metres.
    after = result["pose_error_m"]["after"]
    assert after is not None and after["max"] <= 2 * TARGET_POSE_ERROR_M, result
    assert result["cross_track_m"]["after"] is not None


# -- the proxy on its own -------------------------------------------------------------------


class _Echo:
    """A loopback echo server (the proxy's upstream in the unit tests)."""

    def __init__(self) -> None:
        self.sock = socket.socket()
        self.sock.bind(("127.0.0.1", 0))
        self.sock.listen(4)
        self.sock.settimeout(0.2)
        self.port = self.sock.getsockname()[1]
        self._stop = threading.Event()
        self._conns: list[socket.socket] = []
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                conn, _ = self.sock.accept()
            except OSError:
                continue
            self._conns.append(conn)
            threading.Thread(target=self._echo, args=(conn,), daemon=True).start()

    def _echo(self, conn: socket.socket) -> None:
        # close() may close the connection at any point of this thread, even before it starts.
        try:
            conn.settimeout(0.2)
            while not self._stop.is_set():
                try:
                    data = conn.recv(4096)
                except TimeoutError:
                    continue
                if not data:
                    return
                conn.sendall(data)
        except OSError:
            return

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        for conn in self._conns:
            conn.close()
        self.sock.close()


def _roundtrip(client: socket.socket, payload: bytes, timeout_s: float = 2.0) -> float:
    start = time.monotonic()
    client.sendall(payload)
    got = b""
    client.settimeout(timeout_s)
    while len(got) < len(payload):
        got += client.recv(4096)
    assert got == payload
    return time.monotonic() - start


@pytest.mark.timeout(20)
def test_proxy_modes(tmp_path: Path) -> None:
    echo = _Echo()
    try:
        with FaultProxy(upstream_host="127.0.0.1", upstream_port=echo.port) as proxy:
            client = socket.create_connection(("127.0.0.1", proxy.port), timeout=2.0)
            # Normal mode is well under a millisecond; DELAY's 2 × 0.6 s stands out of any
            # stall a loaded machine puts on the three threads involved.
            assert _roundtrip(client, b"hello") < 0.5
            proxy.set_delay(0.6)
            assert proxy.mode is ProxyMode.DELAY
            # Both directions are delayed.
            assert _roundtrip(client, b"slow", timeout_s=5.0) >= 1.19
            proxy.set_blackhole()
            client.sendall(b"lost")
            client.settimeout(0.3)
            with pytest.raises(TimeoutError):
                client.recv(16)
            proxy.set_normal()  # the lossy connection is closed
            client.settimeout(2.0)
            assert client.recv(16) == b""
            client.close()
            client = socket.create_connection(("127.0.0.1", proxy.port), timeout=2.0)
            assert _roundtrip(client, b"again") < 0.5
            proxy.reset()
            client.settimeout(2.0)
            assert client.recv(16) == b""
            client.close()
            assert proxy.stats.resets == 1 and proxy.stats.accepted == 2
    finally:
        echo.close()


@pytest.mark.timeout(20)
def test_proxy_bounds_its_buffers() -> None:
    echo = _Echo()
    try:
        with FaultProxy(upstream_host="127.0.0.1", upstream_port=echo.port,
                        max_buffer_bytes=1000) as proxy:
            proxy.set_delay(5.0)
            client = socket.create_connection(("127.0.0.1", proxy.port), timeout=2.0)
            client.sendall(b"x" * 5000)
            client.settimeout(2.0)
            assert client.recv(16) == b""  # closed, not buffered without bound
            assert proxy.stats.overflows == 1
            client.close()
    finally:
        echo.close()
