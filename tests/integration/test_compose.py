"""docker/docker-compose.yml proven without a Docker engine.

The compose file is parsed with PyYAML and every service is run as a local process on
loopback, with its command, its environment, its mounted config files and its healthcheck as
the file gives them. Docker's service-name resolution and port mapping are replaced by
rewrites: ``tcp/router:7447`` → ``tcp/127.0.0.1:<free port>``, ``socket://world:7101`` →
``socket://127.0.0.1:<free port>``, in the command, the environment and (copied) mounted files.
The fleet must form: every robot's liveliness token appears and every follower moves; the
offboard service's token appears and it publishes a map built from the leader's scans.
"""

from __future__ import annotations

import contextlib
import os
import re
import shlex
import signal
import subprocess
import sys
import time
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest

yaml = pytest.importorskip("yaml", reason="PyYAML (test extra) parses the compose file")

from convoy_runtime.engine.proc import ProcessGroup, free_tcp_port  # noqa: E402

REPO = Path(__file__).resolve().parents[2]
COMPOSE = REPO / "docker" / "docker-compose.yml"
CONTAINER_IP = "0.0.0.0"


def load_compose() -> dict[str, Any]:
    """The compose file with YAML anchors and merge keys resolved."""
    data = yaml.safe_load(COMPOSE.read_text())
    assert isinstance(data, dict) and "services" in data
    return data


def _entrypoint(service: dict[str, Any]) -> list[str]:
    """The ENTRYPOINT of the image the service builds (exec form)."""
    build = service["build"]
    dockerfile = (COMPOSE.parent / build["context"] / build["dockerfile"]).resolve()
    entry: list[str] = []
    for line in dockerfile.read_text().splitlines():
        if line.strip().upper().startswith("ENTRYPOINT"):
            entry = yaml.safe_load(line.strip()[len("ENTRYPOINT"):])
    assert entry, f"{dockerfile} has no ENTRYPOINT"
    return entry


def _as_list(command: Any) -> list[str]:
    return list(command) if isinstance(command, list) else shlex.split(str(command))


def _env(service: dict[str, Any]) -> dict[str, str]:
    env = service.get("environment") or {}
    if isinstance(env, list):
        env = dict(item.split("=", 1) for item in env)
    return {str(k): str(v) for k, v in env.items()}


def _container_ports(service: dict[str, Any]) -> list[int]:
    ports = []
    for spec in service.get("ports") or []:
        ports.append(int(str(spec).rsplit(":", 1)[-1].split("/")[0]))
    return ports


@dataclass
class LocalFleet:
    """How each service maps onto this machine: ports, mounted files, rewrites."""

    compose: dict[str, Any]
    tmp: Path
    host_port: dict[tuple[str, int], int] = field(default_factory=dict)
    mounts: dict[str, dict[str, Path]] = field(default_factory=dict)

    def __post_init__(self) -> None:
        for name, svc in self.compose["services"].items():
            for port in _container_ports(svc):
                self.host_port[(name, port)] = free_tcp_port()
        for name, svc in self.compose["services"].items():
            self.mounts[name] = self._mount(name, svc)

    def rewrite(self, text: str, *, own: str | None = None) -> str:
        """Service names → 127.0.0.1 and container ports → their free host ports."""
        for (svc, cport), hport in self.host_port.items():
            text = re.sub(rf"\b{re.escape(svc)}:{cport}\b", f"127.0.0.1:{hport}", text)
            if svc == own:
                text = re.sub(rf"\b(?:0\.0\.0\.0|127\.0\.0\.1|localhost):{cport}\b",
                              f"127.0.0.1:{hport}", text)
        return text

    def _rewrite_file(self, text: str) -> str:
        text = self.rewrite(text)
        # The world binds its devices on the container's every interface at fixed ports; here
        # they bind loopback at the free ports the other services were told.
        world_ports = {c: h for (s, c), h in self.host_port.items() if s == "world"}

        def port(match: re.Match[str]) -> str:
            return f"{match.group(1)} = {world_ports.get(int(match.group(2)), match.group(2))}"

        text = re.sub(r"\b(arduino_port|lidar_port)\s*=\s*(\d+)", port, text)
        return re.sub(r'\bhost\s*=\s*"0\.0\.0\.0"', 'host = "127.0.0.1"', text)

    def _mount(self, name: str, svc: dict[str, Any]) -> dict[str, Path]:
        out: dict[str, Path] = {}
        for spec in svc.get("volumes") or []:
            parts = str(spec).split(":")
            source, target = parts[0], parts[1]
            local = self.tmp / name / target.strip("/").replace("/", "_")
            if source.startswith((".", "/")):
                src = (COMPOSE.parent / source).resolve()
                assert src.exists(), f"service {name} mounts {src}, which does not exist"
                files = [src] if src.is_file() else sorted(p for p in src.rglob("*")
                                                           if p.is_file())
                for f in files:
                    dest = local if src.is_file() else local / f.relative_to(src)
                    dest.parent.mkdir(parents=True, exist_ok=True)
                    dest.write_text(self._rewrite_file(f.read_text()))
            else:
                assert source in (self.compose.get("volumes") or {}), \
                    f"service {name} mounts undeclared volume {source}"
                local.mkdir(parents=True, exist_ok=True)
            out[target] = local
        return out

    def argv(self, name: str, args: list[str]) -> list[str]:
        """``args`` of service ``name`` with its container paths and addresses made local."""
        own_ports = {str(c): str(h) for (s, c), h in self.host_port.items() if s == name}
        result = []
        for arg in args:
            for target, local in sorted(self.mounts[name].items(), key=lambda kv: -len(kv[0])):
                if arg == target or arg.startswith(target + "/"):
                    arg = str(local) + arg[len(target):]
                    break
            arg = own_ports.get(arg, arg)  # a bare port number of its own (--listening 7101)
            result.append(self.rewrite(arg, own=name))
        return result

    def command(self, name: str) -> list[str]:
        svc = self.compose["services"][name]
        entry = _entrypoint(svc)
        assert entry == ["convoy"], f"{name}: entrypoint {entry}"
        return [sys.executable, "-m", "convoy_runtime.cli",
                *self.argv(name, _as_list(svc["command"]))]

    def healthcheck(self, name: str) -> list[str] | None:
        test = (self.compose["services"][name].get("healthcheck") or {}).get("test")
        if not test:
            return None
        assert test[0] == "CMD" and test[1] == "convoy", f"{name}: healthcheck {test}"
        return [sys.executable, "-m", "convoy_runtime.cli", *self.argv(name, test[2:])]

    def env(self, name: str) -> dict[str, str]:
        env = {k: self.rewrite(v, own=name) for k, v in _env(self.compose["services"][name]).items()}
        env["PYTHONPATH"] = str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", "")
        return env

    @property
    def router_endpoint(self) -> str:
        return f"tcp/127.0.0.1:{self.host_port[('router', 7447)]}"


def start_order(services: dict[str, Any]) -> list[str]:
    """Services ordered so that each comes after what it depends on."""
    order: list[str] = []

    def visit(name: str, path: tuple[str, ...]) -> None:
        assert name not in path, f"dependency cycle {(*path, name)}"
        if name in order:
            return
        for dep in services[name].get("depends_on") or {}:
            assert dep in services, f"{name} depends on unknown service {dep}"
            visit(dep, (*path, name))
        order.append(name)

    for name in services:
        visit(name, ())
    return order


def _agents(compose: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """Agent services → their robot config (parsed from the mounted file)."""
    out = {}
    for name, svc in compose["services"].items():
        if _as_list(svc["command"])[0] != "agent":
            continue
        cfg_target = _as_list(svc["command"])[_as_list(svc["command"]).index("--config") + 1]
        for spec in svc["volumes"]:
            source, target = str(spec).split(":")[:2]
            if target == cfg_target:
                out[name] = tomllib.loads((COMPOSE.parent / source).read_text())
    return out


def _offboard_services(compose: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """Offboard services → their settings (parsed from the file in the config mount)."""
    out = {}
    for name, svc in compose["services"].items():
        command = _as_list(svc["command"])
        if command[0] != "offboard":
            continue
        path = command[command.index("--config") + 1]
        for spec in svc["volumes"]:
            source, target = str(spec).split(":")[:2]
            if path.startswith(target.rstrip("/") + "/"):
                local = COMPOSE.parent / source / path[len(target.rstrip("/")) + 1:]
                out[name] = tomllib.loads(local.read_text())
    return out


def _occupied(grid: Any) -> int:
    """Cells of an OccupancyGrid more likely occupied than not (int8: -1 unknown, 0..100)."""
    return sum(1 for b in grid.cells if 50 < b <= 100)


def _wait_healthy(fleet: LocalFleet, name: str, group: ProcessGroup, timeout_s: float) -> None:
    argv = fleet.healthcheck(name)
    assert argv is not None, f"{name} is a dependency with condition service_healthy: no check"
    deadline = time.monotonic() + timeout_s
    last = ""
    env = dict(os.environ)
    env.update(fleet.env(name))
    while time.monotonic() < deadline:
        dead = [c.name for c in group.children if not c.alive]
        assert not dead, f"{dead} exited before {name} became healthy; logs in {group.log_dir}"
        proc = subprocess.run(argv, env=env, capture_output=True, text=True, timeout=30)
        if proc.returncode == 0:
            return
        last = proc.stdout + proc.stderr
        time.sleep(0.5)
    raise AssertionError(f"{name} not healthy within {timeout_s} s: {last[-400:]}")


def _stop_like_compose_down(group: ProcessGroup, *, grace_s: float) -> None:
    """One SIGTERM to each service (as ``docker compose down``), then SIGKILL after the grace.

    A second SIGTERM could land while a cleanly stopping interpreter has already restored the
    default handlers, which would turn a clean exit into -15; so only one is sent.
    """
    for child in reversed(group.children):
        if child.alive:
            with contextlib.suppress(ProcessLookupError):
                child.popen.send_signal(signal.SIGTERM)
    deadline = time.monotonic() + grace_s
    for child in group.children:
        with contextlib.suppress(subprocess.TimeoutExpired):
            child.popen.wait(timeout=max(0.1, deadline - time.monotonic()))
    group.stop_all(grace_s=1.0)  # kills what ignored SIGTERM, closes the log files


def test_compose_file_is_consistent() -> None:
    """Every agent's robot is in the world and in the topology; its ports are the world's."""
    compose = load_compose()
    services = compose["services"]
    for name, svc in services.items():
        assert svc.get("init") is True, f"{name}: init: true"
        assert svc.get("restart") in ("unless-stopped", "on-failure", "always"), name
        assert "build" in svc and "image" in svc, name
    world_cfg = tomllib.loads((COMPOSE.parent / "config" / "world.toml").read_text())
    world_robots = {r["id"]: r for r in world_cfg["robots"]}
    world_ports = set(_container_ports(services["world"]))
    topo = _as_list(services["topology"]["command"])
    column = topo[topo.index("--robots") + 1].split(",")
    agents = _agents(compose)
    assert sorted(agents) == sorted(column) == sorted(world_robots), \
        "agent services, topology --robots and world [[robots]] must list the same robots"
    for name, cfg in agents.items():
        assert cfg["robot_id"] == name
        assert "CONVOY_ZENOH__CONNECT" in _env(services[name])
        assert "tcp/router:7447" in _env(services[name])["CONVOY_ZENOH__CONNECT"]
        port = int(cfg["serial"]["port"].rsplit(":", 1)[1])
        assert cfg["serial"]["port"] == f"socket://world:{port}"
        assert port == world_robots[name]["arduino_port"] and port in world_ports
        assert (cfg["role"] == "leader") == (name == column[0])
    # The offboard service maps the leader's scans: the leader streams them from the world's
    # virtual URG, and the service is told which robot that is.
    offboard = _offboard_services(compose)
    assert list(offboard) == ["offboard"], "exactly one offboard service, with its config"
    assert offboard["offboard"]["leader"] == column[0]
    assert "tcp/router:7447" in _env(services["offboard"])["CONVOY_ZENOH__CONNECT"]
    lidar = int(agents[column[0]]["lidar"]["port"].rsplit(":", 1)[1])
    assert agents[column[0]]["lidar"]["port"] == f"socket://world:{lidar}"
    assert world_robots[column[0]]["lidar"] is True
    assert lidar == world_robots[column[0]]["lidar_port"] and lidar in world_ports
    assert start_order(services)[0] == "router"


@pytest.mark.integration
@pytest.mark.timeout(240)
def test_compose_fleet_forms_and_moves(tmp_path: Path) -> None:
    from convoy_runtime.engine.bus.zenoh_bus import ZenohBus
    from convoy_runtime.engine.config import ZenohSettings
    from protocols.keys import fleet_key
    from protocols.messages import GroundTruth, OccupancyGrid

    compose = load_compose()
    services = compose["services"]
    fleet = LocalFleet(compose, tmp_path)
    agents = _agents(compose)
    fleet_id = _env(services["router"])["CONVOY_FLEET"]
    offboard = _offboard_services(compose)
    truth: dict[str, list[tuple[float, float]]] = {}
    grids: list[OccupancyGrid] = []

    def on_truth(rec: Any) -> None:
        truth.setdefault(rec.msg.robot_id, []).append((rec.msg.pose.x_m, rec.msg.pose.y_m))

    def on_map(rec: Any) -> None:
        grids.append(rec.msg)

    group = ProcessGroup(log_dir=tmp_path / "logs")
    bus = None
    try:
        for name in start_order(services):
            for dep, cond in (services[name].get("depends_on") or {}).items():
                if (cond or {}).get("condition") == "service_healthy":
                    _wait_healthy(fleet, dep, group, timeout_s=60.0)
            group.start(name, fleet.command(name), env=fleet.env(name))
        bus = ZenohBus(ZenohSettings(connect=[fleet.router_endpoint]), node_id="compose-test")
        bus.subscribe(f"convoy/@v1/{fleet_id}/sim/truth/*", GroundTruth, on_truth)
        bus.subscribe(fleet_key(fleet_id, "map"), OccupancyGrid, on_map)

        expected = {f"convoy/@v1/{fleet_id}/{rid}/alive" for rid in agents}
        expected |= {fleet_key(fleet_id, "offboard/alive")} if offboard else set()
        deadline = time.monotonic() + 60.0
        present: set[str] = set()
        while time.monotonic() < deadline and not expected <= present:
            present = set(bus.present(f"convoy/@v1/{fleet_id}/*/alive", timeout_s=1.0))
            dead = [c.name for c in group.children if not c.alive]
            assert not dead, f"{dead} exited; logs in {group.log_dir}"
            time.sleep(0.5)
        assert expected <= present, f"missing liveliness tokens: {sorted(expected - present)}"

        followers = [rid for rid, cfg in agents.items() if cfg["role"] == "follower"]
        deadline = time.monotonic() + 120.0
        moved: set[str] = set()
        while time.monotonic() < deadline and set(followers) - moved:
            for rid in followers:
                track = list(truth.get(rid, ()))
                if len(track) > 1 and max(abs(x - track[0][0]) + abs(y - track[0][1])
                                          for x, y in track) > 0.10:
                    moved.add(rid)
            dead = [c.name for c in group.children if not c.alive]
            assert not dead, f"{dead} exited; logs in {group.log_dir}"
            time.sleep(0.5)
        assert moved == set(followers), f"followers that did not move: {set(followers) - moved}"

        # The offboard service maps the leader's scans: a grid with walls in it.
        deadline = time.monotonic() + 20.0
        while time.monotonic() < deadline and not any(_occupied(g) >= 20 for g in list(grids)):
            time.sleep(0.5)
        assert grids, f"no map published; logs in {group.log_dir}"
        assert max(_occupied(g) for g in list(grids)) >= 20, "the maps have no walls in them"

        for name in [*agents, *offboard]:  # their own healthchecks pass on the running fleet
            _wait_healthy(fleet, name, group, timeout_s=20.0)
    finally:
        if bus is not None:
            bus.close()
        _stop_like_compose_down(group, grace_s=10.0)
    codes = {c.name: c.popen.returncode for c in group.children}
    assert all(code == 0 for code in codes.values()), f"exit codes after SIGTERM: {codes}"


def test_healthcheck_fails_when_nothing_is_there() -> None:
    """The healthcheck command can fail: a closed port, an absent robot on a dead router."""
    port = free_tcp_port()
    cli = [sys.executable, "-m", "convoy_runtime.cli", "health"]
    env = dict(os.environ, PYTHONPATH=str(REPO),
               CONVOY_ZENOH__CONNECT=f'["tcp/127.0.0.1:{port}"]')
    closed = subprocess.run([*cli, "--listening", str(port)], capture_output=True, text=True,
                            timeout=30, env=env)
    assert closed.returncode == 1 and f"port {port} not listening" in closed.stderr
    absent = subprocess.run([*cli, "--alive", "r1", "--timeout-s", "1"], capture_output=True,
                            text=True, timeout=30, env=env)
    assert absent.returncode == 1, absent.stdout + absent.stderr
