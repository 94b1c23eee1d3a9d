"""Run reports: per-robot metrics from ground-truth trajectories, ``report.json`` and plots.

The demo collects the world's ground truth while it runs and calls :func:`build_report` and
:func:`plot_trajectories`; a recorded run is reported the same way from its recording. Laptop
side: numpy (and matplotlib for the figures).
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

PRE_HISTORY_M = 5.0
"""Followers start on the leader's straight pre-history: the leader's path is extended this far
backwards from its start, so a follower still behind the start is measured against it."""


@dataclass
class Track:
    """One robot's ground-truth samples: time (s), x, y (m), yaw (rad), v (m/s)."""

    robot_id: str
    t_s: list[float] = field(default_factory=list)
    x_m: list[float] = field(default_factory=list)
    y_m: list[float] = field(default_factory=list)
    yaw_rad: list[float] = field(default_factory=list)
    v_mps: list[float] = field(default_factory=list)

    def add(self, t_s: float, x_m: float, y_m: float, yaw_rad: float, v_mps: float) -> None:
        """Append one sample (samples arrive in time order)."""
        self.t_s.append(t_s)
        self.x_m.append(x_m)
        self.y_m.append(y_m)
        self.yaw_rad.append(yaw_rad)
        self.v_mps.append(v_mps)

    @property
    def distance_m(self) -> float:
        """Path length travelled."""
        return sum(math.hypot(self.x_m[i + 1] - self.x_m[i], self.y_m[i + 1] - self.y_m[i])
                   for i in range(len(self.t_s) - 1))


def _leader_reference(leader: Track) -> Any:
    import numpy as np

    from convoy_runtime.sim.metrics import PathReference

    x = np.asarray(leader.x_m)
    y = np.asarray(leader.y_m)
    yaw0 = leader.yaw_rad[0]
    back_x = x[0] - PRE_HISTORY_M * math.cos(yaw0)
    back_y = y[0] - PRE_HISTORY_M * math.sin(yaw0)
    return PathReference(np.concatenate([[back_x], x]), np.concatenate([[back_y], y]))


def _resample(track: Track, times: Any) -> tuple[Any, Any]:
    import numpy as np

    return (np.interp(times, track.t_s, track.x_m), np.interp(times, track.t_s, track.y_m))


def build_report(
    tracks: Mapping[str, Track],
    order: Sequence[str],
    *,
    roles: Mapping[str, str] | None = None,
    radius_m: float = 0.1,
    collisions: int = 0,
    duration_s: float = 0.0,
    extra: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """The run's report as a JSON-able dict.

    Args:
        tracks: ground truth per robot id.
        order: the convoy order, leader first.
        radius_m: body radius; ``min_gap_m`` is body to body (centre distance − 2·radius).
        collisions: collision events the world reported.
    """
    import numpy as np

    robots: list[dict[str, Any]] = []
    leader = tracks.get(order[0]) if order else None
    ref = _leader_reference(leader) if leader is not None and len(leader.t_s) > 1 else None
    for index, robot_id in enumerate(order):
        track = tracks.get(robot_id)
        entry: dict[str, Any] = {
            "id": robot_id,
            "role": (roles or {}).get(robot_id, "leader" if index == 0 else "follower"),
            "index": index,
        }
        if track is None or len(track.t_s) < 2:
            entry.update(cross_track_rms_m=None, cross_track_max_m=None, min_gap_m=None,
                         distance_m=0.0, samples=0)
            robots.append(entry)
            continue
        if index == 0 or ref is None:
            entry.update(cross_track_rms_m=0.0, cross_track_max_m=0.0, min_gap_m=None)
        else:
            ct = ref.cross_track(np.asarray(track.x_m), np.asarray(track.y_m))
            ahead = tracks.get(order[index - 1])
            min_gap = None
            if ahead is not None and len(ahead.t_s) > 1:
                t0 = max(track.t_s[0], ahead.t_s[0])
                t1 = min(track.t_s[-1], ahead.t_s[-1])
                if t1 > t0:
                    times = np.linspace(t0, t1, max(2, int((t1 - t0) * 50)))
                    xa, ya = _resample(ahead, times)
                    xb, yb = _resample(track, times)
                    min_gap = float(np.min(np.hypot(xa - xb, ya - yb)) - 2.0 * radius_m)
            entry.update(cross_track_rms_m=round(ct.rms_m, 4),
                         cross_track_max_m=round(ct.max_m, 4),
                         signed_mean_m=round(ct.signed_mean_m, 4),
                         min_gap_m=None if min_gap is None else round(min_gap, 4))
        entry["distance_m"] = round(track.distance_m, 3)
        entry["samples"] = len(track.t_s)
        robots.append(entry)
    report: dict[str, Any] = {
        "robots": robots,
        "collisions": collisions,
        "duration_s": round(duration_s, 2),
    }
    report.update(extra or {})
    return report


def write_report(report: Mapping[str, Any], out_dir: Path) -> Path:
    """Write ``report.json`` into ``out_dir``; returns its path."""
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / "report.json"
    path.write_text(json.dumps(report, indent=2) + "\n")
    return path


def plot_trajectories(tracks: Mapping[str, Track], order: Sequence[str], path: Path, *,
                      title: str = "Convoy paths (ground truth)",
                      walls: Sequence[tuple[float, float, float, float]] = ()) -> Path:
    """All robots' paths over the leader's, like the paper's Fig. 9; returns ``path``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 6), dpi=110)
    for x1, y1, x2, y2 in walls:
        ax.plot([x1, x2], [y1, y2], color="0.3", lw=2)
    for index, robot_id in enumerate(order):
        track = tracks.get(robot_id)
        if track is None or not track.t_s:
            continue
        style = {"lw": 2.5, "color": "black", "zorder": 3} if index == 0 else {"lw": 1.2}
        label = f"{robot_id} ({'leader' if index == 0 else f'follower {index}'})"
        ax.plot(track.x_m, track.y_m, label=label, **style)
        ax.plot(track.x_m[0], track.y_m[0], "o", ms=4, color=ax.lines[-1].get_color())
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(title)
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return path


def plot_speed(track: Track, path: Path, *, title: str = "") -> Path:
    """The speed of one robot over time (the paper's Fig. 4b); returns ``path``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 3), dpi=110)
    t0 = track.t_s[0] if track.t_s else 0.0
    ax.plot([t - t0 for t in track.t_s], track.v_mps)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("speed (m/s)")
    ax.set_title(title or f"Speed of {track.robot_id}")
    ax.grid(True, alpha=0.3)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path
