"""``convoy bench camera``: what one simulated camera frame costs the world process.

The world renders a camera robot's first-person view on its camera server's thread (ray cast
of the map and the robots ahead, then a JPEG encode) at ``[camera] rate_hz``. This bench
renders the shipped ``lab`` map from the start of the column, turning a little each frame so
that walls and robots move through the picture, and measures each frame in the rendering
thread's CPU time (``time.thread_time``), which other threads and processes do not inflate the
way they inflate a wall clock.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from typing import Any

__all__ = ["print_camera_bench", "run_camera_bench"]


def run_camera_bench(
    *,
    frames: int = 200,
    width: int | None = None,
    height: int | None = None,
    rate_hz: float | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> dict[str, Any]:
    """Render ``frames`` views of the lab map with three robots ahead of the camera.

    ``width``, ``height`` and ``rate_hz`` default to the world's ``[camera]`` defaults. Returns
    the first frame's CPU time, that of the others (mean, p50, p95, max, in ms), the mean JPEG
    size, and the share of one core the camera takes at ``rate_hz``.
    """
    from convoy_runtime.tools.sim.virtual_camera import CameraRenderer
    from convoy_runtime.tools.sim.world_config import CameraSimSettings
    from convoy_runtime.tools.sim.world_map import load_map, shipped_maps

    if frames < 1:
        raise ValueError("frames must be at least 1")
    cam = CameraSimSettings()
    overrides = {k: v for k, v in (("width", width), ("height", height)) if v is not None}
    cam = cam.model_copy(update=overrides)
    width, height = cam.width, cam.height
    rate_hz = cam.rate_hz if rate_hz is None else rate_hz
    world_map = load_map(shipped_maps()["lab"])
    walls = [w.as_tuple() for w in world_map.walls]
    obstacles = [c.as_tuple() for c in world_map.circles]
    renderer = CameraRenderer.from_settings(cam)
    # The demo's column in the lab: the camera robot last, three robots 0.5 m apart ahead.
    x0, y0 = 2.0, 3.0
    robots = [(x0 + 0.5 * k, y0, 0.1) for k in (1, 2, 3)]
    # The first frame pays for one-time set-up (the JPEG encoder's import and tables); it is
    # reported on its own and left out of the per-frame figures.
    started = time.thread_time()
    renderer.render_jpeg(x0, y0, 0.0, walls=walls, obstacles=obstacles, robots=robots)
    first_ms = (time.thread_time() - started) * 1e3
    cpu_ms: list[float] = []
    jpeg_bytes = 0
    for i in range(frames):
        yaw = 0.4 * math.sin(2.0 * math.pi * i / 50.0)
        started = time.thread_time()
        jpeg = renderer.render_jpeg(x0, y0, yaw, walls=walls, obstacles=obstacles,
                                    robots=robots)
        cpu_ms.append((time.thread_time() - started) * 1e3)
        jpeg_bytes += len(jpeg)
        if progress is not None:
            progress(i + 1, frames)
    ordered = sorted(cpu_ms)

    def pct(q: float) -> float:
        return ordered[min(len(ordered) - 1, round(q * (len(ordered) - 1)))]

    mean_ms = sum(cpu_ms) / len(cpu_ms)
    return {
        "frames": frames,
        "width": width,
        "height": height,
        "rate_hz": rate_hz,
        "first_frame_cpu_ms": round(first_ms, 3),
        "render_cpu_ms_mean": round(mean_ms, 3),
        "render_cpu_ms_p50": round(pct(0.5), 3),
        "render_cpu_ms_p95": round(pct(0.95), 3),
        "render_cpu_ms_max": round(ordered[-1], 3),
        "jpeg_bytes_mean": round(jpeg_bytes / frames),
        "core_percent_at_rate": round(mean_ms * 1e-3 * rate_hz * 100.0, 3),
    }


def print_camera_bench(result: dict[str, Any]) -> None:
    """The figures as a rich table."""
    from rich.console import Console
    from rich.table import Table

    table = Table(title=f"convoy bench camera: {result['width']}×{result['height']}, "
                        f"{result['frames']} frames")
    table.add_column("figure")
    table.add_column("value", justify="right")
    for key in ("first_frame_cpu_ms", "render_cpu_ms_mean", "render_cpu_ms_p50", "render_cpu_ms_p95",
                "render_cpu_ms_max", "jpeg_bytes_mean"):
        table.add_row(key, str(result[key]))
    table.add_row(f"core_percent_at_rate ({result['rate_hz']} Hz)",
                  str(result["core_percent_at_rate"]))
    Console().print(table)
