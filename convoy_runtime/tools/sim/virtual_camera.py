"""The world's simulated camera: a rendered first-person view, JPEG frames on TCP.

:class:`CameraRenderer` is the pure core. For every image column it casts one ray with the
simulator's ray caster (:mod:`convoy_runtime.tools.sim.raycast`) against the walls (and round map
obstacles), and one against the other robots, then draws, like a 1990s ray-casting game:

- a flat ceiling above the horizon and a flat floor below it;
- a vertical wall slice from the floor to ``wall_height_m``, whose height in pixels is
  ``focal_px * wall_height_m / distance`` (so a nearer wall is taller), grey shaded darker
  with distance;
- over it, where a robot is nearer than the wall, a red slice ``robot_height_m`` tall.

Distances are taken along the optical axis (``range * cos(column angle)``), so a flat wall
in front of the camera is drawn flat, not bulging. :class:`VirtualCameraServer` is the shell:
it renders a frame at ``rate_hz`` while at least one client is connected and sends it to
every client in the framing of :mod:`protocols.camera_link` (4-byte big-endian length + JPEG);
a client that cannot take a frame within :data:`SEND_TIMEOUT_S` is disconnected.

Laptop side (numpy, Pillow: the ``sim`` extra). One 160 × 120 frame costs about a millisecond
of CPU (``docs/world.md``), so 2 Hz is far below 1 % of a core.
"""

from __future__ import annotations

import io
import logging
import math
import selectors
import socket
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from convoy_runtime.engine.counters import LockedCounters
from convoy_runtime.engine.errors import DeviceError
from convoy_runtime.tools.sim.net import TcpServer
from convoy_runtime.tools.sim.raycast import Circle, Segment, cast_rays
from protocols import camera_link

if TYPE_CHECKING:
    from convoy_runtime.tools.sim.world_config import CameraSimSettings

__all__ = [
    "CEILING_RGB",
    "FLOOR_RGB",
    "ROBOT_RGB",
    "WALL_RGB",
    "CameraRenderer",
    "CameraServerStats",
    "VirtualCameraServer",
]

log = logging.getLogger(__name__)

CEILING_RGB = (30, 32, 48)
"""Above the horizon: dark blue-grey."""
FLOOR_RGB = (70, 105, 70)
"""Below the horizon: dull green."""
WALL_RGB = (235, 235, 225)
"""A wall at zero distance; farther walls are darker (down to :data:`_MIN_SHADE` of it)."""
ROBOT_RGB = (225, 55, 40)
"""Another robot at zero distance, shaded like the walls."""
_MIN_SHADE = 0.35
SEND_TIMEOUT_S = 0.5
"""A client that cannot take one frame within this long is disconnected."""
MAX_CLIENTS = 4
"""Connections beyond this many are refused (closed at once)."""


def _require_numpy() -> Any:
    try:
        import numpy
    except ImportError:
        raise DeviceError("the simulated camera needs numpy: pip install 'convoy-runtime[sim]'"
                          ) from None
    return numpy


class CameraRenderer:
    """Renders a robot camera's view of the map and the other robots (pure: no I/O).

    Args:
        width, height: image size in pixels.
        fov_deg: horizontal field of view.
        mount_z_m: camera height above the floor (the horizon row).
        wall_height_m, robot_height_m: heights the walls and the robots are drawn with.
        max_range_m: nothing farther is drawn; shading fades out towards it.
        quality: JPEG quality of :meth:`render_jpeg`.
    """

    def __init__(self, *, width: int = 160, height: int = 120, fov_deg: float = 62.0,
                 mount_z_m: float = 0.12, wall_height_m: float = 0.5,
                 robot_height_m: float = 0.15, max_range_m: float = 10.0,
                 quality: int = 70) -> None:
        np = _require_numpy()
        if width < 1 or height < 1 or not 0 < fov_deg < 180 or max_range_m <= 0:
            raise ValueError("width, height, max_range_m must be positive, 0 < fov_deg < 180")
        self.width = width
        self.height = height
        self.mount_z_m = mount_z_m
        self.wall_height_m = wall_height_m
        self.robot_height_m = robot_height_m
        self.max_range_m = max_range_m
        self.quality = quality
        self.focal_px = (width / 2.0) / math.tan(math.radians(fov_deg) / 2.0)
        centre = width / 2.0
        # Column i looks through its pixel centre; positive angles are to the left (column 0).
        self.angles_rad = [math.atan2(centre - (i + 0.5), self.focal_px) for i in range(width)]
        self._cos = np.cos(np.asarray(self.angles_rad))
        self._rows = np.arange(height, dtype=np.float64)[:, None] + 0.5
        self._horizon_px = height / 2.0
        background = np.empty((height, width, 3), dtype=np.uint8)
        background[: height // 2] = CEILING_RGB
        background[height // 2:] = FLOOR_RGB
        self._background = background
        self._np = np

    @classmethod
    def from_settings(cls, cam: CameraSimSettings) -> CameraRenderer:
        """The renderer of the world's ``[camera]`` settings."""
        return cls(width=cam.width, height=cam.height, fov_deg=cam.fov_deg,
                   mount_z_m=cam.mount_z_m, wall_height_m=cam.wall_height_m,
                   robot_height_m=cam.robot_height_m, max_range_m=cam.max_range_m,
                   quality=cam.quality)
    def cast(self, x_m: float, y_m: float, yaw_rad: float, *, walls: Sequence[Segment],
             obstacles: Sequence[Circle], robots: Sequence[Circle]) -> tuple[list[float],
                                                                            list[float]]:
        """Per image column, the range to the nearest wall (segments and round obstacles) and
        to the nearest robot, from the camera at ``(x_m, y_m)`` looking along ``yaw_rad``;
        ``math.inf`` where nothing is within ``max_range_m``."""
        wall_m = cast_rays(x_m, y_m, yaw_rad, self.angles_rad, walls, obstacles,
                           self.max_range_m)
        robot_m = (cast_rays(x_m, y_m, yaw_rad, self.angles_rad, (), robots, self.max_range_m)
                   if robots else [math.inf] * self.width)
        return wall_m, robot_m

    def render(self, wall_ranges_m: Sequence[float], robot_ranges_m: Sequence[float]) -> Any:
        """The RGB image (``height × width × 3`` uint8 array) for per-column ranges (m)."""
        np = self._np
        image = self._background.copy()
        for ranges, height_m, rgb, nearer in (
            (wall_ranges_m, self.wall_height_m, WALL_RGB, None),
            (robot_ranges_m, self.robot_height_m, ROBOT_RGB, wall_ranges_m),
        ):
            along = np.asarray(ranges, dtype=np.float64)
            visible = np.isfinite(along)
            if nearer is not None:
                visible &= along < np.asarray(nearer, dtype=np.float64)
            if not visible.any():
                continue
            depth = np.where(visible, along * self._cos, 1.0)
            depth = np.maximum(depth, 1e-3)
            top = self._horizon_px - self.focal_px * (height_m - self.mount_z_m) / depth
            bottom = self._horizon_px + self.focal_px * self.mount_z_m / depth
            mask = (self._rows >= top[None, :]) & (self._rows < bottom[None, :]) & visible
            shade = 1.0 - (1.0 - _MIN_SHADE) * np.clip(depth / self.max_range_m, 0.0, 1.0)
            colour = (shade[:, None] * np.asarray(rgb, dtype=np.float64)).astype(np.uint8)
            image = np.where(mask[:, :, None], colour[None, :, :], image)
        return image

    def render_jpeg(self, x_m: float, y_m: float, yaw_rad: float, *,
                    walls: Sequence[Segment], obstacles: Sequence[Circle],
                    robots: Sequence[Circle]) -> bytes:
        """Cast, render and JPEG-encode the view from ``(x_m, y_m, yaw_rad)``."""
        wall_m, robot_m = self.cast(x_m, y_m, yaw_rad, walls=walls, obstacles=obstacles,
                                    robots=robots)
        return encode_jpeg(self.render(wall_m, robot_m), quality=self.quality)


def encode_jpeg(rgb: Any, *, quality: int = 70) -> bytes:
    """A ``height × width × 3`` uint8 RGB array as a baseline JPEG stream (Pillow)."""
    try:
        from PIL import Image
    except ImportError:
        raise DeviceError("the simulated camera needs Pillow: pip install 'convoy-runtime[sim]'"
                          ) from None
    buffer = io.BytesIO()
    Image.fromarray(rgb, "RGB").save(buffer, format="JPEG", quality=quality)
    return buffer.getvalue()


@dataclass(frozen=True, slots=True)
class CameraServerStats:
    """What a :class:`VirtualCameraServer` did (a snapshot)."""

    frames: int = 0
    """Frames rendered (only while a client is connected)."""
    sent: int = 0
    """Frames sent, summed over clients."""
    connections: int = 0
    """Clients accepted so far."""
    dropped_clients: int = 0
    """Clients disconnected because they could not keep up or their socket failed."""
    render_errors: int = 0
    render_cpu_s: float = 0.0
    """CPU time spent rendering and encoding (thread time, s)."""


class VirtualCameraServer(TcpServer):
    """Serves a rendered camera on TCP: every connected client gets each frame.

    Args:
        render: returns one JPEG stream (called on the server thread at ``rate_hz``).
        host, port: where to listen (``port=0``: a free port, see :attr:`port`).
        rate_hz: frames per second.
    """

    def __init__(self, render: Callable[[], bytes], *, host: str = "127.0.0.1", port: int = 0,
                 rate_hz: float = 2.0) -> None:
        if rate_hz <= 0:
            raise ValueError("rate_hz must be positive")
        super().__init__(host=host, port=port)
        self._render = render
        self.rate_hz = rate_hz
        self._clients: list[socket.socket] = []
        self._counters = LockedCounters(CameraServerStats())

    @property
    def url(self) -> str:
        """The agent's ``[camera] source`` for this server, ``tcp://HOST:PORT``."""
        return f"tcp://{self._host}:{self.port}"

    @property
    def stats(self) -> CameraServerStats:
        """The counters so far."""
        return self._counters.snapshot()

    what = "virtual camera"
    backlog = MAX_CLIENTS

    def _on_close(self) -> None:
        for client in self._clients:
            client.close()
        self._clients.clear()

    def _serve(self, selector: selectors.BaseSelector) -> None:
        period_s = 1.0 / self.rate_hz
        next_s = time.monotonic()
        while not self._stop.is_set():
            wait_s = max(0.0, min(0.1, next_s - time.monotonic()))
            self._dispatch(selector, wait_s, lambda: self._accept(selector),
                           lambda key, _mask: self._read(selector, key.fileobj))  # type: ignore[arg-type]
            now_s = time.monotonic()
            if now_s < next_s:
                continue
            next_s = max(next_s + period_s, now_s)
            if self._clients:
                self._broadcast(selector)
        for client in self._clients:
            selector.unregister(client)

    def _accept(self, selector: selectors.BaseSelector) -> None:
        client = self._accept_client()
        if client is None:
            return
        if len(self._clients) >= MAX_CLIENTS:
            client.close()
            return
        client.setblocking(True)
        client.settimeout(SEND_TIMEOUT_S)
        self._clients.append(client)
        selector.register(client, selectors.EVENT_READ, "client")
        self._counters.add(connections=1)

    def _read(self, selector: selectors.BaseSelector, client: socket.socket) -> None:
        # Nothing is expected from a client; reading only notices that it has gone.
        try:
            data = client.recv(4096)
        except OSError:
            data = b""
        if not data:
            self._drop(selector, client, dropped=False)

    def _drop(self, selector: selectors.BaseSelector, client: socket.socket, *,
              dropped: bool) -> None:
        selector.unregister(client)
        self._clients.remove(client)
        client.close()
        if dropped:
            self._counters.add(dropped_clients=1)

    def _broadcast(self, selector: selectors.BaseSelector) -> None:
        started_s = time.thread_time()
        try:
            payload = camera_link.frame(self._render())
        except Exception:  # a rendering bug must not kill the server thread: count it
            log.exception("virtual camera: rendering failed")
            self._counters.add(render_errors=1)
            return
        finally:
            self._counters.add(render_cpu_s=time.thread_time() - started_s)
        self._counters.add(frames=1)
        for client in list(self._clients):
            try:
                client.sendall(payload)
            except OSError:  # includes the send timeout: a client that cannot keep up
                self._drop(selector, client, dropped=True)
                continue
            self._counters.add(sent=1)
