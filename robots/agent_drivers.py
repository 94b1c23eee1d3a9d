"""The agent's devices and sessions, built from its settings: the Arduino driver, the Zenoh
session, the monitoring camera, and the latency log the driver's sent frames feed.

Each is imported when it is built, so a robot without a camera never loads OpenCV's side and
tests that pass their own bus never load Zenoh.
"""

from __future__ import annotations

import collections
import threading
from collections.abc import Callable
from typing import TYPE_CHECKING

from convoy_runtime.engine.bus import Bus
from convoy_runtime.engine.config import AgentSettings

if TYPE_CHECKING:
    from robots.arduino import ArduinoLink, FrameSentCallback
    from robots.camera import CameraStreamer


class LatencyLog:
    """Pose-arrival → SET_WHEELS-sent latencies (ms), for ``convoy bench agent``."""

    def __init__(self, capacity: int = 20000) -> None:
        self.pose_to_wheels_ms: collections.deque[float] = collections.deque(maxlen=capacity)
        self.arrival_to_wheels_ms: collections.deque[float] = collections.deque(maxlen=capacity)
        self.pending: tuple[int, int] | None = None  # (pose stamp wall ns, arrival wall ns)

    def frame_sent(self, t_wall_ns: int) -> None:
        if self.pending is not None:
            stamp_ns, arrival_ns = self.pending
            self.pose_to_wheels_ms.append((t_wall_ns - stamp_ns) * 1e-6)
            self.arrival_to_wheels_ms.append((t_wall_ns - arrival_ns) * 1e-6)
            self.pending = None


def arduino_link(settings: AgentSettings, on_frame_sent: FrameSentCallback) -> ArduinoLink:
    """The Arduino driver of ``settings`` (``[serial]``, ``[geometry]``, the command ttl as
    the board's watchdog), not opened yet."""
    from robots.arduino import ArduinoLink

    return ArduinoLink(
        settings.serial.port,
        wheel_radius_m=settings.geometry.wheel_radius_m,
        wheel_base_m=settings.geometry.wheel_base_m,
        ticks_per_rev=settings.geometry.ticks_per_rev,
        baudrate=settings.serial.baudrate,
        hello_timeout_s=settings.serial.hello_timeout_s,
        watchdog_ms=settings.safety.cmd_ttl_ms,
        on_frame_sent=on_frame_sent,
    )


def zenoh_bus(settings: AgentSettings, stop: threading.Event) -> Bus:
    """The robot's Zenoh session (``[zenoh]``); it waits for an absent router until ``stop``."""
    from convoy_runtime.engine.bus.zenoh_bus import ZenohBus

    return ZenohBus(settings.zenoh, node_id=settings.robot_id, stop=stop)


def camera(settings: AgentSettings, bus: Bus,
           stamp_ns: Callable[[], int]) -> CameraStreamer | None:
    """The monitoring camera's streamer when ``[camera] source`` is set, else None.

    Monitoring only: the streamer opens the camera on its own thread and retries, so a missing
    camera never delays or stops the robot."""
    if not settings.camera.source:
        return None
    from robots.camera import start_camera

    return start_camera(settings.camera, bus, fleet=settings.fleet, robot_id=settings.robot_id,
                        stamp_ns=stamp_ns)
