"""``convoy doctor``: what a robot or laptop has, and whether it reaches the router."""

from __future__ import annotations

import importlib.metadata
import platform
import socket
import sys
from typing import Any

from convoy_runtime import __version__

_PACKAGES = ("eclipse-zenoh", "pydantic", "pydantic-settings", "pyserial", "typer", "rich",
             "numpy", "kiss-icp", "mcap", "foxglove-sdk", "matplotlib")
_DEVICES = ("/dev/convoy-arduino", "/dev/convoy-lidar")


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


def run_doctor(*, endpoint: str | None, timeout_s: float = 3.0) -> dict[str, Any]:
    """Collect the doctor's report as a dict (``ok`` is False if something needed fails)."""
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
    if "router" in report:
        r = report["router"]
        state = "[green]zenoh session ok[/]" if r["zenoh"] else (
            "[yellow]TCP only[/]" if r["tcp"] else "[red]unreachable[/]")
        table.add_row(f"router {r['endpoint']}", f"{state} {r['error']}".strip())
    console.print(table)
    console.print("[green]ok[/]" if report["ok"] else "[red]problems found[/]")
