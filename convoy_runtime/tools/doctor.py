"""``convoy doctor``: what a robot or laptop has, and whether it reaches the router.

On a robot (a robot config at ``/etc/convoy/robot.toml``, where ``install.sh`` puts it, or
``--config FILE``) the config must load and the serial devices it names must exist: the
Arduino's, and the URG's on a leader with a lidar. A missing device fails the check (exit 1),
because the agent cannot run without it. Elsewhere (a laptop) the devices are only listed.
"""

from __future__ import annotations

import importlib.metadata
import platform
import socket
import sys
from pathlib import Path
from typing import Any

from convoy_runtime import __version__

_PACKAGES = ("eclipse-zenoh", "pydantic", "pyserial", "typer", "rich",
             "numpy", "kiss-icp", "mcap", "foxglove-sdk", "matplotlib")
_DEVICES = ("/dev/convoy-arduino", "/dev/convoy-lidar")
ROBOT_CONFIG = Path("/etc/convoy/robot.toml")
BUNDLE_MANIFEST = Path("/opt/convoy/MANIFEST.json")
"""The manifest of the bundle ``install.sh`` installed last (which build runs here)."""
"""Where ``robots/deploy/install.sh`` installs the robot's config; its presence makes a robot."""


def _robot_check(config: Path) -> dict[str, Any]:
    """The robot's config loads, and every serial device it names (not a URL) exists."""
    import os

    from convoy_runtime.engine.config import AgentSettings, load_settings
    from convoy_runtime.engine.errors import ConvoyError

    result: dict[str, Any] = {"config": str(config), "ok": False, "error": "", "needs": {}}
    try:
        settings = load_settings(AgentSettings, config)
    except ConvoyError as exc:
        result["error"] = str(exc)
        return result
    result.update(robot_id=settings.robot_id, role=settings.role)
    ports = {"serial": settings.serial.port}
    if settings.role == "leader" and settings.lidar.port:
        ports["lidar"] = settings.lidar.port
    for what, port in ports.items():
        # pyserial URLs (socket://, rfc2217://, loop://) are not device files.
        present = None if "://" in port else os.path.exists(port)
        result["needs"][what] = {"port": port, "present": present}
    missing = [f"{what} {n['port']}" for what, n in result["needs"].items()
               if n["present"] is False]
    if missing:
        result["error"] = (f"missing: {', '.join(missing)} (plugged in? see the udev rules, "
                           "/etc/udev/rules.d/99-convoy.rules)")
    result["ok"] = not missing
    return result


def _version_of(dist: str) -> str | None:
    try:
        return importlib.metadata.version(dist)
    except importlib.metadata.PackageNotFoundError:
        return None


def _serial_ports() -> list[str]:
    try:
        from serial.tools import list_ports
    except ImportError:
        return []
    return sorted(p.device for p in list_ports.comports())


def _reach(endpoint: str, timeout_s: float) -> dict[str, Any]:
    proto, _, address = endpoint.partition("/")
    host, _, port_text = address.rpartition(":")
    result: dict[str, Any] = {"endpoint": endpoint, "tcp": False, "zenoh": False, "error": ""}
    if proto not in ("tcp", "tls") or not port_text.isdigit():
        result["error"] = "only tcp/HOST:PORT and tls/HOST:PORT endpoints can be checked"
        return result
    try:
        with socket.create_connection((host.strip("[]"), int(port_text)), timeout=timeout_s):
            result["tcp"] = True
    except OSError as exc:
        result["error"] = f"TCP connect failed: {exc.strerror or exc}"
        return result
    if proto == "tls":
        result["error"] = "TCP reachable; a TLS session needs this node's certificates"
        return result
    from convoy_runtime.engine.bus.zenoh_bus import ZenohBus
    from convoy_runtime.engine.config import ZenohSettings
    from convoy_runtime.engine.errors import BusError

    settings = ZenohSettings(connect=[endpoint], connect_timeout_ms=int(timeout_s * 1000))
    try:
        bus = ZenohBus(settings, node_id="doctor")
    except BusError as exc:
        result["error"] = str(exc)
        return result
    try:
        info = bus.session.info
        result["zenoh"] = True
        result["routers"] = [str(z) for z in info.routers_zid()]
    finally:
        bus.close()
    return result


def run_doctor(*, endpoint: str | None, timeout_s: float = 3.0,
               config: Path | None = None) -> dict[str, Any]:
    """Collect the doctor's report as a dict (``ok`` is False if something needed fails).

    ``config``: the robot's config to check (default: :data:`ROBOT_CONFIG` if it exists; none
    on a machine without it).
    """
    import os

    packages = {name: _version_of(name) for name in _PACKAGES}
    report: dict[str, Any] = {
        "convoy_runtime": __version__,
        "python": sys.version.split()[0],
        "platform": f"{platform.system()} {platform.machine()}",
        "packages": packages,
        "serial_ports": _serial_ports(),
        "devices": {d: os.path.exists(d) for d in _DEVICES},
        "ok": sys.version_info >= (3, 11) and packages["eclipse-zenoh"] is not None,
    }
    if BUNDLE_MANIFEST.is_file():
        import json

        try:
            manifest = json.loads(BUNDLE_MANIFEST.read_text())
            report["bundle"] = {k: manifest.get(k, "") for k in (
                "convoy_runtime", "built_utc", "source_revision", "project_wheel_sha256")}
        except (OSError, ValueError) as exc:
            report["bundle"] = {"error": f"{BUNDLE_MANIFEST}: {exc}"}
    robot_config = config if config is not None else (
        ROBOT_CONFIG if ROBOT_CONFIG.is_file() else None)
    if robot_config is not None:
        report["robot"] = _robot_check(robot_config)
        report["ok"] = report["ok"] and report["robot"]["ok"]
    if endpoint:
        reach = _reach(endpoint, timeout_s)
        report["router"] = reach
        report["ok"] = report["ok"] and bool(reach["zenoh"] or (reach["tcp"] and
                                             endpoint.startswith("tls/")))
    return report


def print_doctor(report: dict[str, Any]) -> None:
    """Print the report as rich tables."""
    from rich.console import Console
    from rich.table import Table

    console = Console()
    table = Table(title=f"convoy-runtime {report['convoy_runtime']} on {report['platform']}",
                  show_header=True)
    table.add_column("check")
    table.add_column("result")
    table.add_row("python", report["python"])
    for name, version in report["packages"].items():
        table.add_row(name, version or "[dim]not installed[/]")
    table.add_row("serial ports", ", ".join(report["serial_ports"]) or "[dim]none[/]")
    for dev, present in report["devices"].items():
        table.add_row(dev, "[green]present[/]" if present else "[dim]absent[/]")
    if "bundle" in report:
        b = report["bundle"]
        table.add_row("installed bundle", b.get("error") or (
            f"{b['convoy_runtime']} built {b['built_utc']} from {b['source_revision'] or '?'}, "
            f"wheel sha256 {str(b['project_wheel_sha256'])[:12]}"))
    if "robot" in report:
        robot = report["robot"]
        who = f"{robot.get('robot_id', '?')} ({robot.get('role', '?')})"
        table.add_row(f"robot config {robot['config']}",
                      f"[green]{who}[/]" if "role" in robot else f"[red]{robot['error']}[/]")
        for what, need in robot["needs"].items():
            state = {True: "[green]present[/]", False: "[red]MISSING[/]",
                     None: "[dim]a URL, not checked[/]"}[need["present"]]
            table.add_row(f"{what} port {need['port']}", state)
    if "router" in report:
        r = report["router"]
        state = "[green]zenoh session ok[/]" if r["zenoh"] else (
            "[yellow]TCP only[/]" if r["tcp"] else "[red]unreachable[/]")
        table.add_row(f"router {r['endpoint']}", f"{state} {r['error']}".strip())
    console.print(table)
    console.print("[green]ok[/]" if report["ok"] else "[red]problems found[/]")
    if report["ok"]:
        console.print("[green]ok[/]")
    else:
        console.print("[red]problems found[/]")
        robot = report.get("robot", {})
        if robot.get("error"):
            console.print(f"  robot: {robot['error']}", markup=False)
