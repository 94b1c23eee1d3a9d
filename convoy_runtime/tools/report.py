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

PRE_HISTORY_STEP_M = 0.01
"""Vertex spacing of the pre-history line. :class:`~convoy_runtime.tools.sim.metrics.PathReference`
measures a point against the segments next to its nearest vertex, so one long segment would
lose to any vertex of the leader's later path that passes closer than the pre-history's end
(a follower on the line read ~1.2 m off when the explore leader came back near the start);
vertices this close bound that error by half the step."""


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

    from convoy_runtime.tools.sim.metrics import PathReference

    x = np.asarray(leader.x_m)
    y = np.asarray(leader.y_m)
    yaw0 = leader.yaw_rad[0]
    back_m = np.arange(-PRE_HISTORY_M, 0.0, PRE_HISTORY_STEP_M)
    return PathReference(np.concatenate([x[0] + back_m * math.cos(yaw0), x]),
                         np.concatenate([y[0] + back_m * math.sin(yaw0), y]))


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
                      walls: Sequence[tuple[float, float, float, float]] = (),
                      events: Sequence[tuple[float, float, str]] = ()) -> Path:
    """All robots' paths over the leader's, like the paper's Fig. 9; returns ``path``.

    ``events``: (x_m, y_m, label) markers drawn on the paths (topology changes).
    """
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
    for number, (x, y, text) in enumerate(events, start=1):
        ax.plot(x, y, marker="D", ms=7, color="tab:red", zorder=5)
        ax.annotate(f"{number}: {text}", (x, y), xytext=(6, 4), textcoords="offset points",
                    fontsize=7, color="tab:red", zorder=6)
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


# -- reports of recordings (``convoy report run.mcap``) ------------------------------------------


@dataclass
class RecordingData:
    """What a recording holds for a report: tracks on one time base (s from the first stamp).

    ``truth`` are the world's ground truth (simulation only), ``estimates`` the robots' own
    ``pose`` streams; both use the senders' ``stamp_ns`` (one machine's clock in simulation).
    """

    truth: dict[str, Track] = field(default_factory=dict)
    estimates: dict[str, Track] = field(default_factory=dict)
    order: list[str] = field(default_factory=list)
    roles: dict[str, str] = field(default_factory=dict)
    grid: Any = None
    """The last ``OccupancyGrid``, or ``None``."""
    goals: list[Any] = field(default_factory=list)
    goal_states: dict[str, str] = field(default_factory=dict)
    collisions: int = 0
    duration_s: float = 0.0
    rejected: int = 0
    """Payloads that did not decode (skipped)."""


def read_recording_data(path: Path) -> RecordingData:
    """Decode the parts of a ``convoy record`` file a report needs.

    Raises:
        RecordingError: the file is missing, not MCAP, or holds no pose and no ground truth.
    """
    from convoy_runtime.tools.operator import RecordingError
    from convoy_runtime.tools.operator.record import read_recording
    from protocols.codec import decode
    from protocols.errors import DecodeError
    from protocols.messages import MESSAGE_BY_KIND, SimEventKind

    data = RecordingData()
    t0_ns: int | None = None
    first_log: int | None = None
    last_log = 0
    topology: Any = None
    indices: dict[str, int] = {}
    wanted = {"truth", "pose", "status", "topology", "map", "goals", "goal_status", "sim_event"}
    for rec in read_recording(path):
        first_log = rec.log_time_ns if first_log is None else first_log
        last_log = rec.log_time_ns
        if rec.kind not in wanted:
            continue
        try:
            msg: Any = decode(rec.payload, MESSAGE_BY_KIND[rec.kind])
        except DecodeError:
            data.rejected += 1
            continue
        if rec.kind in ("truth", "pose"):
            t0_ns = msg.stamp_ns if t0_ns is None else t0_ns
            t_s = (msg.stamp_ns - t0_ns) * 1e-9
            robot = msg.robot_id if rec.kind == "truth" else rec.key.split("/")[3]
            table = data.truth if rec.kind == "truth" else data.estimates
            track = table.setdefault(robot, Track(robot))
            if track.t_s and t_s <= track.t_s[-1]:
                continue
            track.add(t_s, msg.pose.x_m, msg.pose.y_m, msg.pose.yaw_rad, msg.twist.v_mps)
        elif rec.kind == "status":
            data.roles[msg.robot_id] = msg.role.value
            if msg.index >= 0:
                indices[msg.robot_id] = msg.index
        elif rec.kind == "topology":
            if topology is None or msg.version >= topology.version:
                topology = msg
        elif rec.kind == "map":
            data.grid = msg
        elif rec.kind == "goals":
            data.goals = list(msg.goals)
            data.goal_states = {}
        elif rec.kind == "goal_status":
            data.goal_states[msg.goal_name] = msg.state.value
        elif rec.kind == "sim_event" and msg.kind in (SimEventKind.COLLISION_ROBOT,
                                                      SimEventKind.COLLISION_WALL):
            data.collisions += 1
    if not data.truth and not data.estimates:
        raise RecordingError(f"{path} holds neither poses nor ground truth: nothing to report")
    robots = set(data.truth) | set(data.estimates)
    if topology is not None and topology.columns:
        data.order = [r for r in topology.columns[0].robots if r in robots]
    if not data.order:
        data.order = sorted(robots, key=lambda r: (indices.get(r, 1 << 30), r))
    data.order += sorted(robots - set(data.order))
    data.duration_s = (last_log - (first_log or last_log)) * 1e-9
    return data


def localization_errors(truth: Mapping[str, Track],
                        estimates: Mapping[str, Track]) -> dict[str, tuple[list[float], list[float]]]:
    """Position error (m) of each robot's estimate against ground truth, at the estimate's
    times within the truth's span: robot id → (t_s, error_m)."""
    import numpy as np

    out: dict[str, tuple[list[float], list[float]]] = {}
    for rid, est in estimates.items():
        gt = truth.get(rid)
        if gt is None or len(gt.t_s) < 2 or not est.t_s:
            continue
        t = np.asarray(est.t_s)
        inside = (t >= gt.t_s[0]) & (t <= gt.t_s[-1])
        if not inside.any():
            continue
        t = t[inside]
        xt, yt = _resample(gt, t)
        err = np.hypot(np.asarray(est.x_m)[inside] - xt, np.asarray(est.y_m)[inside] - yt)
        out[rid] = (t.tolist(), err.tolist())
    return out


def plot_localization_error(errors: Mapping[str, tuple[list[float], list[float]]],
                            order: Sequence[str], path: Path) -> Path:
    """Position error over time per robot (left) and its RMS / max per convoy index (right),
    like the paper's Fig. 4; returns ``path``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    fig, (ax_t, ax_i) = plt.subplots(1, 2, figsize=(10, 3.6), dpi=110,
                                     gridspec_kw={"width_ratios": [2, 1]})
    indices, rms, peak = [], [], []
    for index, rid in enumerate(order):
        if rid not in errors:
            continue
        t_s, err = errors[rid]
        ax_t.plot(t_s, err, lw=1.0, label=f"{rid} (index {index})")
        indices.append(index)
        rms.append(float(np.sqrt(np.mean(np.square(err)))))
        peak.append(float(np.max(err)))
    ax_t.set_xlabel("time (s)")
    ax_t.set_ylabel("position error (m)")
    ax_t.set_title("Localisation error (estimate vs ground truth)")
    ax_t.grid(True, alpha=0.3)
    if indices:
        ax_t.legend(loc="best", fontsize=8)
    ax_i.bar([i - 0.2 for i in indices], rms, width=0.4, label="RMS")
    ax_i.bar([i + 0.2 for i in indices], peak, width=0.4, label="max")
    ax_i.set_xlabel("robot index in the convoy")
    ax_i.set_ylabel("error (m)")
    ax_i.set_title("Error per robot index")
    ax_i.set_xticks(indices)
    ax_i.grid(True, axis="y", alpha=0.3)
    ax_i.legend(loc="best", fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return path


def plot_map(grid: Any, tracks: Mapping[str, Track], order: Sequence[str], path: Path, *,
             goals: Sequence[Any] = (), goal_states: Mapping[str, str] | None = None) -> Path:
    """The occupancy grid with every robot's path and the goals (the paper's Fig. 8).

    ``grid`` is an ``OccupancyGrid``; unknown cells are drawn light grey, occupancy from white
    (free) to black (occupied). Goals are marked by state: reached green, unreachable red,
    others orange. Returns ``path``.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    cells = np.frombuffer(grid.cells, dtype=np.int8).reshape(grid.height, grid.width)
    shade = np.where(cells < 0, 0.8, 1.0 - np.clip(cells, 0, 100) / 100.0)
    extent = (grid.origin_x_m, grid.origin_x_m + grid.width * grid.resolution_m,
              grid.origin_y_m, grid.origin_y_m + grid.height * grid.resolution_m)
    fig, ax = plt.subplots(figsize=(7, 6), dpi=110)
    ax.imshow(shade, cmap="gray", vmin=0.0, vmax=1.0, origin="lower", extent=extent,
              interpolation="nearest")
    for index, rid in enumerate(order):
        track = tracks.get(rid)
        if track is None or not track.t_s:
            continue
        style = {"lw": 2.0, "color": "tab:red", "zorder": 3} if index == 0 else {"lw": 1.0}
        ax.plot(track.x_m, track.y_m, label=rid, **style)
    colours = {"reached": "tab:green", "unreachable": "tab:red"}
    for g in goals:
        state = (goal_states or {}).get(g.name, "")
        ax.plot(g.x_m, g.y_m, marker="*", ms=14, color=colours.get(state, "tab:orange"),
                markeredgecolor="black", zorder=4)
        ax.annotate(g.name, (g.x_m, g.y_m), textcoords="offset points", xytext=(6, 6))
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(f"Map ({grid.width}×{grid.height} cells of {grid.resolution_m:.2f} m), "
                 "paths and goals")
    ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return path


def write_summary_md(report: Mapping[str, Any], path: Path, *,
                     errors: Mapping[str, tuple[list[float], list[float]]] | None = None,
                     figures: Sequence[Path] = (), source: str = "") -> Path:
    """A short markdown summary: one row of metrics per robot, then the figures."""
    import numpy as np

    def fmt(value: Any) -> str:
        return "–" if value is None else (f"{value:.3f}" if isinstance(value, float)
                                          else str(value))

    lines = [f"# Convoy run report{f' — {source}' if source else ''}", "",
             f"Duration {report.get('duration_s', 0.0):.1f} s, collisions "
             f"{report.get('collisions', 0)}.", "",
             "| robot | role | index | cross-track RMS (m) | cross-track max (m) | "
             "min gap (m) | distance (m) | loc. error RMS (m) | loc. error max (m) |",
             "|---|---|---|---|---|---|---|---|---|"]
    for r in report["robots"]:
        err = (errors or {}).get(r["id"])
        rms = peak = None
        if err is not None and err[1]:
            rms = float(np.sqrt(np.mean(np.square(err[1]))))
            peak = float(np.max(err[1]))
        lines.append(f"| {r['id']} | {r['role']} | {r['index']} | "
                     f"{fmt(r['cross_track_rms_m'])} | {fmt(r['cross_track_max_m'])} | "
                     f"{fmt(r['min_gap_m'])} | {fmt(r['distance_m'])} | {fmt(rms)} | "
                     f"{fmt(peak)} |")
    if figures:
        lines += ["", "## Figures", ""]
        lines += [f"![{fig.stem}]({fig.name})" for fig in figures]
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines) + "\n")
    return path


@dataclass
class RecordingReport:
    """What :func:`report_recording` wrote."""

    order: list[str]
    figures: list[Path]
    summary_path: Path
    report: dict[str, Any]


def report_recording(path: Path, out_dir: Path, *, radius_m: float = 0.08) -> RecordingReport:
    """The report of a recording: ``report.json``, ``summary.md`` and the figures in ``out_dir``.

    Figures: ``paths.png`` (every robot's path, ground truth if recorded, else the estimates;
    Fig. 9 / 4a), ``last_robot_speed.png`` (Fig. 4b), ``localization_error.png`` when both
    ground truth and estimates are present (Fig. 4), ``map.png`` when a map was recorded
    (Fig. 8). ``radius_m`` is the robots' body radius for the body-to-body gap.

    Raises:
        RecordingError: the file is missing, unreadable or holds nothing to report.
    """
    data = read_recording_data(path)
    tracks = data.truth or data.estimates
    source = "ground truth" if data.truth else "pose estimates"
    rep = build_report(tracks, data.order, roles=data.roles, radius_m=radius_m,
                       collisions=data.collisions, duration_s=data.duration_s,
                       extra={"recording": str(path), "tracks": source})
    errors = localization_errors(data.truth, data.estimates) if data.truth else {}
    out_dir.mkdir(parents=True, exist_ok=True)
    figures = [plot_trajectories(tracks, data.order, out_dir / "paths.png",
                                 title=f"Convoy paths ({source})")]
    last = tracks.get(data.order[-1]) if data.order else None
    if last is not None and last.t_s:
        figures.append(plot_speed(last, out_dir / "last_robot_speed.png",
                                  title=f"Speed of the last robot, {last.robot_id} ({source})"))
    if errors:
        figures.append(plot_localization_error(errors, data.order,
                                               out_dir / "localization_error.png"))
        rep["localization_rms_m"] = {
            rid: round(math.sqrt(sum(e * e for e in err) / len(err)), 4)
            for rid, (_, err) in errors.items() if err}
    if data.grid is not None:
        figures.append(plot_map(data.grid, tracks, data.order, out_dir / "map.png",
                                goals=data.goals, goal_states=data.goal_states))
    write_report(rep, out_dir)
    summary = write_summary_md(rep, out_dir / "summary.md", errors=errors, figures=figures,
                               source=path.name)
    return RecordingReport(data.order, figures, summary, rep)
