"""A multi-host convoy in Linux network namespaces: a laptop and three robots on a switch.

Namespaces: ``<tag>sw`` holds a bridge (the switch); ``<tag>lp`` (laptop, 10.250.0.1) runs the
router, the world simulator (its virtual Arduinos listen on the laptop's address, as a real
Arduino is reached over the network here) and the topology authority; ``<tag>r0..r2``
(10.250.0.10..12) each run one agent. Each host is joined to the bridge by a veth pair. The
addresses exist only inside these namespaces, which the test creates and always deletes.

The test watches the fleet through the router's second listener, a Unix socket (filesystem
sockets cross network namespaces), so the host's own network is never touched.

Scenario: the convoy forms and moves; r1's switch port goes down (a pulled cable), its follower
r2 makes a controlled stop into HOLD; the port comes back, the operator resumes, and the
convoy moves again.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest

from convoy_runtime.engine.proc import ProcessGroup

pytestmark = [pytest.mark.netns, pytest.mark.integration]

REPO = Path(__file__).resolve().parents[2]
SUBNET = "10.250.0"
LAPTOP_IP = f"{SUBNET}.1"
ROBOTS = ("r0", "r1", "r2")
FLEET = "netns"
ROUTER_PORT = 7447
ARDUINO_PORT = {rid: 7101 + i for i, rid in enumerate(ROBOTS)}
SPACING_M = 0.45


def _ip(*args: str, check: bool = True) -> subprocess.CompletedProcess[str]:
    return subprocess.run(["ip", *args], capture_output=True, text=True, timeout=15, check=check)


def _unavailable() -> str | None:
    """Why this test cannot run here, or None."""
    if sys.platform != "linux":
        return "network namespaces are Linux only"
    if os.geteuid() != 0:
        return "needs root (creates network namespaces, veth pairs and a bridge)"
    if shutil.which("ip") is None:
        return "the 'ip' tool (iproute2) is not installed"
    probe = f"cvprobe{os.getpid()}"
    try:
        made = _ip("netns", "add", probe, check=False)
        if made.returncode != 0:
            return f"'ip netns add' fails here: {made.stderr.strip()}"
        bridge = _ip("-n", probe, "link", "add", "br0", "type", "bridge", check=False)
        if bridge.returncode != 0:
            return f"bridges cannot be created in a namespace: {bridge.stderr.strip()}"
    finally:
        _ip("netns", "del", probe, check=False)
    return None


@dataclass
class Lab:
    """The namespaces, the processes started in them, and what the test saw on the bus."""

    tag: str
    tmp: Path
    group: ProcessGroup
    namespaces: list[str] = field(default_factory=list)
    lock: threading.Lock = field(default_factory=threading.Lock)
    truth: dict[str, list[tuple[float, float, float, float]]] = field(default_factory=dict)
    status: dict[str, Any] = field(default_factory=dict)
    status_mono_s: dict[str, float] = field(default_factory=dict)

    def ns(self, host: str) -> str:
        return f"{self.tag}{host}"

    def start(self, host: str, name: str, *args: str) -> None:
        """Run ``convoy ARGS`` as child ``name`` inside host ``host``'s namespace."""
        argv = ["ip", "netns", "exec", self.ns(host), sys.executable, "-m",
                "convoy_runtime.cli", *args]
        self.group.start(name, argv, env={"PYTHONPATH": str(REPO)}, cwd=self.tmp)

    def on_truth(self, rec: Any) -> None:
        m = rec.msg
        with self.lock:
            self.truth.setdefault(m.robot_id, []).append(
                (time.monotonic(), m.pose.x_m, m.pose.y_m, m.twist.v_mps))

    def on_status(self, rec: Any) -> None:
        with self.lock:
            self.status[rec.msg.robot_id] = rec.msg
            self.status_mono_s[rec.msg.robot_id] = time.monotonic()

    def moved_since(self, robot: str, t0_mono_s: float, distance_m: float = 0.10) -> bool:
        """Whether ``robot``'s true position changed by ``distance_m`` after ``t0_mono_s``."""
        with self.lock:
            track = [p for p in self.truth.get(robot, ()) if p[0] >= t0_mono_s]
        return len(track) > 1 and max(abs(x - track[0][1]) + abs(y - track[0][2])
                                      for _t, x, y, _v in track) > distance_m

    def speed(self, robot: str) -> float | None:
        with self.lock:
            track = self.truth.get(robot)
            return abs(track[-1][3]) if track else None

    def state(self, robot: str, *, max_age_s: float = 2.0) -> str | None:
        with self.lock:
            st = self.status.get(robot)
            fresh = time.monotonic() - self.status_mono_s.get(robot, -1e9) < max_age_s
        return st.state.value if st is not None and fresh else None

    def assert_alive(self) -> None:
        dead = [c.name for c in self.group.children if not c.alive]
        assert not dead, f"{dead} exited; logs in {self.group.log_dir}"


def _teardown(lab: Lab) -> None:
    lab.group.stop_all(grace_s=5.0)
    for ns in reversed(lab.namespaces):
        # Anything still inside a namespace this test made was started by this test.
        pids = _ip("netns", "pids", ns, check=False).stdout.split()
        for pid in pids:
            with contextlib.suppress(ProcessLookupError, ValueError):
                os.kill(int(pid), signal.SIGKILL)
        _ip("netns", "del", ns, check=False)
    leftover = set(_ip("netns", "list", check=False).stdout.split()) & set(lab.namespaces)
    assert not leftover, f"namespaces left behind: {leftover}"


@pytest.fixture
def lab(tmp_path: Path) -> Iterator[Lab]:
    reason = _unavailable()
    if reason is not None:
        pytest.skip(reason)
    sock_dir = Path(tempfile.mkdtemp(prefix="cvns", dir="/tmp"))  # short: AF_UNIX path limit
    the_lab = Lab(tag=f"cv{os.getpid() % 100000}", tmp=tmp_path,
                  group=ProcessGroup(log_dir=tmp_path / "logs"))
    try:
        for host in ("sw", "lp", *ROBOTS):
            _ip("netns", "add", the_lab.ns(host))
            the_lab.namespaces.append(the_lab.ns(host))
            _ip("-n", the_lab.ns(host), "link", "set", "lo", "up")
        sw = the_lab.ns("sw")
        _ip("-n", sw, "link", "add", "br0", "type", "bridge")
        _ip("-n", sw, "link", "set", "br0", "up")
        addresses = {"lp": LAPTOP_IP} | {rid: f"{SUBNET}.{10 + i}" for i, rid in enumerate(ROBOTS)}
        for host, address in addresses.items():
            # The veth is made inside the switch namespace with its peer moved straight into
            # the host's namespace: no interface ever appears in the machine's own namespace.
            _ip("-n", sw, "link", "add", f"p-{host}", "type", "veth", "peer", "name", "eth0",
                "netns", the_lab.ns(host))
            _ip("-n", sw, "link", "set", f"p-{host}", "master", "br0")
            _ip("-n", sw, "link", "set", f"p-{host}", "up")
            _ip("-n", the_lab.ns(host), "addr", "add", f"{address}/24", "dev", "eth0")
            _ip("-n", the_lab.ns(host), "link", "set", "eth0", "up")
        the_lab.tmp = tmp_path
        (tmp_path / "sock").symlink_to(sock_dir)
        yield the_lab
    finally:
        _teardown(the_lab)
        shutil.rmtree(sock_dir, ignore_errors=True)


def _write_configs(tmp: Path) -> dict[str, Path]:
    files = {}
    world = [f'fleet = "{FLEET}"', 'map_file = "lab"', f'host = "{LAPTOP_IP}"',
             "", "[zenoh]", f'connect = ["tcp/{LAPTOP_IP}:{ROUTER_PORT}"]',
             "", "[geometry]", "radius_m = 0.08"]
    for i, rid in enumerate(ROBOTS):
        x = round(3.0 - SPACING_M * i, 3)
        world += ["", "[[robots]]", f'id = "{rid}"', f"x_m = {x}", "y_m = 1.0",
                  f"arduino_port = {ARDUINO_PORT[rid]}"]
        agent = [f'fleet = "{FLEET}"', f'robot_id = "{rid}"',
                 f'role = "{"leader" if i == 0 else "follower"}"',
                 "", "[zenoh]", f'connect = ["tcp/{LAPTOP_IP}:{ROUTER_PORT}"]',
                 "", "[serial]", f'port = "socket://{LAPTOP_IP}:{ARDUINO_PORT[rid]}"',
                 "", "[geometry]", "radius_m = 0.08",
                 "", "[control]", "delay_s = 3.0",
                 "", "[leader]", 'course = "lab"', "start_delay_s = 2.0",
                 "", "[initial_pose]", f"x_m = {x}", "y_m = 1.0"]
        files[rid] = tmp / f"{rid}.toml"
        files[rid].write_text("\n".join(agent) + "\n")
    files["world"] = tmp / "world.toml"
    files["world"].write_text("\n".join(world) + "\n")
    return files


def _wait(predicate: Any, timeout_s: float, what: str, lab: Lab) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        lab.assert_alive()
        if predicate():
            return
        time.sleep(0.2)
    raise AssertionError(f"timed out after {timeout_s} s waiting for {what}; "
                         f"states { {r: lab.state(r) for r in ROBOTS} }, "
                         f"logs in {lab.group.log_dir}")


@pytest.mark.timeout(300)
def test_convoy_across_hosts_survives_a_pulled_link(lab: Lab) -> None:
    from convoy_runtime.engine.bus.zenoh_bus import ZenohBus
    from convoy_runtime.engine.config import ZenohSettings
    from protocols.keys import fleet_key, robot_wildcard
    from protocols.messages import GroundTruth, OperatorAction, OperatorCommand, RobotStatus

    files = _write_configs(lab.tmp)
    sock = f"unixsock-stream/{(lab.tmp / 'sock').resolve()}/router.sock"
    lab.start("lp", "router", "router", "--listen", f"tcp/{LAPTOP_IP}:{ROUTER_PORT}",
              "--listen", sock)
    bus = ZenohBus(ZenohSettings(connect=[sock], connect_timeout_ms=20000,
                                 exit_on_connect_failure=True), node_id="netns-test")
    try:
        bus.subscribe(f"convoy/@v1/{FLEET}/sim/truth/*", GroundTruth, lab.on_truth)
        bus.subscribe(robot_wildcard(FLEET, "status"), RobotStatus, lab.on_status)
        lab.start("lp", "world", "world", "--config", str(files["world"]))
        _wait(lambda: bool(bus.present(fleet_key(FLEET, "world/alive"), timeout_s=0.5)),
              30.0, "the world", lab)
        env_topology = ["topology", "serve", "--robots", ",".join(ROBOTS)]
        lab.group.start("topology", ["ip", "netns", "exec", lab.ns("lp"), sys.executable, "-m",
                                     "convoy_runtime.cli", *env_topology],
                        env={"PYTHONPATH": str(REPO), "CONVOY_FLEET": FLEET,
                             "CONVOY_ZENOH__CONNECT": f'["tcp/{LAPTOP_IP}:{ROUTER_PORT}"]'},
                        cwd=lab.tmp)
        for rid in reversed(ROBOTS):
            lab.start(rid, rid, "agent", "--config", str(files[rid]))

        alive = {f"convoy/@v1/{FLEET}/{rid}/alive" for rid in ROBOTS}
        _wait(lambda: alive <= set(bus.present(f"convoy/@v1/{FLEET}/*/alive", timeout_s=0.5)),
              40.0, "every robot's liveliness token", lab)
        t_start = time.monotonic()
        _wait(lambda: all(lab.moved_since(r, t_start - 60) for r in ROBOTS), 60.0,
              "the convoy to move", lab)

        # r1's cable is pulled: its switch port goes down.
        _ip("-n", lab.ns("sw"), "link", "set", "p-r1", "down")
        _wait(lambda: lab.state("r2") == "HOLD", 15.0, "r2 to HOLD after losing r1", lab)
        _wait(lambda: all(v is not None and v < 0.02 for v in (lab.speed("r1"), lab.speed("r2"))),
              10.0, "r1 and r2 to stand still", lab)
        with lab.lock:
            st = lab.status["r2"]
        assert abs(st.v_mps) < 0.05, f"r2 reports {st.v_mps} m/s in HOLD"
        time.sleep(1.0)
        assert lab.state("r2") == "HOLD", "HOLD must stay latched until an operator resume"

        _ip("-n", lab.ns("sw"), "link", "set", "p-r1", "up")
        _wait(lambda: lab.state("r1") is not None, 30.0, "r1 back on the bus", lab)
        _wait(lambda: lab.state("r2") == "HOLD", 5.0, "r2 still latched in HOLD", lab)

        resume = OperatorCommand(action=OperatorAction.RESUME, reason="link restored",
                                 sender="operator")
        t_resume = time.monotonic()
        last_sent = 0.0

        def resumed() -> bool:
            nonlocal last_sent
            # An operator presses resume again if a robot was still catching up on fresh data
            # when the first one arrived (it then latches HOLD again at once).
            if time.monotonic() - last_sent > 4.0:
                bus.publish(fleet_key(FLEET, "operator"), resume)
                last_sent = time.monotonic()
            return (lab.state("r1") not in (None, "HOLD", "ESTOP", "FAULT")
                    and lab.state("r2") not in (None, "HOLD", "ESTOP", "FAULT"))

        _wait(resumed, 30.0, "r1 and r2 to leave HOLD after the resume", lab)
        _wait(lambda: lab.moved_since("r2", t_resume), 40.0, "the convoy to move again", lab)
    finally:
        bus.close()
