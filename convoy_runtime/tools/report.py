"""Run reports: per-robot metrics from ground-truth trajectories, ``report.json`` and plots.

The demo collects the world's ground truth while it runs and calls :func:`build_report` and
:func:`plot_trajectories`; a recorded run is reported the same way from its recording. Laptop
side: numpy (and matplotlib for the figures).

Size: One module for the run's report: metrics, the figures and the page are made from the same
tracks. The seam if it grows: the figures in a module of their own.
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
"""Vertex spacing of the pre-history line. :class:`~convoy_runtime.tools.sim.metrics.CentreLine`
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

    from convoy_runtime.tools.sim.metrics import CentreLine

    x = np.asarray(leader.x_m)
    y = np.asarray(leader.y_m)
    yaw0 = leader.yaw_rad[0]
    back_m = np.arange(-PRE_HISTORY_M, 0.0, PRE_HISTORY_STEP_M)
    return CentreLine(np.concatenate([x[0] + back_m * math.cos(yaw0), x]),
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


LEADER_COLOUR = "black"
LEADER_LW = 0.8
"""The leader's path is a thin black line drawn over the followers' (it is the reference)."""


def robot_colour(index: int) -> str:
    """The colour of the robot at convoy ``index`` in every figure (leader black)."""
    return LEADER_COLOUR if index == 0 else f"C{(index - 1) % 10}"


def _follower_lw(index: int, count: int) -> float:
    """Line width of follower ``index`` of ``count``: the first follower widest, drawn first,
    each next one narrower on top, so paths that coincide still show every colour as a band."""
    step = min(1.8, 12.0 / max(1, count))
    return 2.4 + step * (count - index)


def draw_paths(ax: Any, tracks: Mapping[str, Track], order: Sequence[str]) -> None:
    """Every robot's path on ``ax``: followers as nested bands (widest first), the leader as a
    thin black line on top; a hollow circle at each start, a filled square at each end."""
    from matplotlib.lines import Line2D

    followers = len(order) - 1
    drawn = [(i, rid, tracks[rid]) for i, rid in enumerate(order)
             if rid in tracks and tracks[rid].t_s]
    for index, rid, track in sorted(drawn, key=lambda d: (d[0] == 0, d[0])):
        colour = robot_colour(index)
        style: dict[str, Any]
        if index == 0:
            style = {"lw": LEADER_LW, "zorder": 4}
            label = f"{rid} (leader)"
        else:
            style = {"lw": _follower_lw(index, followers), "zorder": 3,
                     "solid_capstyle": "round"}
            label = f"{rid} (follower {index})"
        ax.plot(track.x_m, track.y_m, color=colour, label=label, **style)
    for index, _rid, track in drawn:
        colour = robot_colour(index)
        ax.plot(track.x_m[0], track.y_m[0], "o", ms=6, mfc="white", mec=colour, mew=1.5,
                zorder=6)
        ax.plot(track.x_m[-1], track.y_m[-1], "s", ms=5, color=colour, mec="white", mew=0.6,
                zorder=6)
    handles, _ = ax.get_legend_handles_labels()
    handles = handles[-1:] + handles[:-1] if drawn and drawn[0][0] == 0 else handles
    handles += [Line2D([], [], ls="", marker="o", ms=6, mfc="white", mec="0.3", mew=1.5,
                       label="start"),
                Line2D([], [], ls="", marker="s", ms=5, color="0.3", label="end")]
    ax.legend(handles=handles, loc="best", fontsize=8, framealpha=0.85)


def cross_track_series(tracks: Mapping[str, Track],
                       order: Sequence[str]) -> dict[str, tuple[Any, Any]]:
    """Each follower's signed cross-track error against the leader's path (with its straight
    pre-history), over the distance the follower has travelled: robot id →
    (distance_m, error_m), + = left of the leader's direction of travel."""
    import numpy as np

    leader = tracks.get(order[0]) if order else None
    if leader is None or len(leader.t_s) < 2:
        return {}
    ref = _leader_reference(leader)
    out: dict[str, tuple[Any, Any]] = {}
    for rid in order[1:]:
        track = tracks.get(rid)
        if track is None or len(track.t_s) < 2:
            continue
        x, y = np.asarray(track.x_m), np.asarray(track.y_m)
        distance = np.concatenate([[0.0], np.cumsum(np.hypot(np.diff(x), np.diff(y)))])
        out[rid] = (distance, ref.cross_track(x, y).signed_m)
    return out


def draw_cross_track(ax: Any, tracks: Mapping[str, Track], order: Sequence[str]) -> None:
    """Each follower's cross-track error (cm) over its distance travelled, on ``ax``."""
    series = cross_track_series(tracks, order)
    for index, rid in enumerate(order):
        if rid not in series:
            continue
        distance, error = series[rid]
        ax.plot(distance, error * 100.0, color=robot_colour(index), lw=1.1,
                label=f"{rid} (follower {index})")
    ax.axhline(0.0, color=LEADER_COLOUR, lw=LEADER_LW)
    ax.set_xlabel("distance travelled (m)")
    ax.set_ylabel("cross-track error (cm)")
    ax.set_title("Cross-track error against the leader's path (+ = left of it)", fontsize=10)
    ax.grid(True, alpha=0.3)
    if series:
        ax.legend(loc="best", fontsize=7, ncol=min(5, len(series)))


def pyplot() -> Any:
    """``matplotlib.pyplot``, drawing off screen (the Agg backend).

    Raises:
        ConfigError: matplotlib is not installed (the ``report`` extra).
    """
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError as exc:
        from convoy_runtime.engine.errors import ConfigError

        raise ConfigError("plotting needs matplotlib: pip install 'convoy-runtime[report]'") from exc
    return plt


def save_figure(fig: Any, path: str | Path, *, dpi: float | None = None,
                layout: bool = True) -> Path:
    """Write ``fig`` to ``path`` (its folder made if missing) and close it; returns the path.

    ``layout``: tighten the figure's layout first; ``dpi``: None keeps the figure's own.
    """
    import matplotlib.pyplot as plt

    out = Path(path)
    if layout:
        fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=dpi)
    plt.close(fig)
    return out


def trajectory_figure(tracks: Mapping[str, Track], order: Sequence[str], *,
                      title: str = "Convoy paths (ground truth)",
                      walls: Sequence[tuple[float, float, float, float]] = (),
                      events: Sequence[tuple[float, float, str]] = ()) -> Any:
    """The figure of :func:`plot_trajectories` (a matplotlib ``Figure``: paths above, the
    followers' cross-track error below)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax, ax_ct) = plt.subplots(2, 1, figsize=(7.5, 9), dpi=110,
                                    gridspec_kw={"height_ratios": [3, 1.25]})
    for x1, y1, x2, y2 in walls:
        ax.plot([x1, x2], [y1, y2], color="0.3", lw=2)
    draw_paths(ax, tracks, order)
    for number, (x, y, text) in enumerate(events, start=1):
        ax.plot(x, y, marker="D", ms=7, color="tab:red", zorder=7)
        ax.annotate(f"{number}: {text}", (x, y), xytext=(6, 4), textcoords="offset points",
                    fontsize=7, color="tab:red", zorder=8)
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(title)
    ax.grid(True, alpha=0.3)
    draw_cross_track(ax_ct, tracks, order)
    fig.tight_layout()
    return fig


def plot_trajectories(tracks: Mapping[str, Track], order: Sequence[str], path: Path, *,
                      title: str = "Convoy paths (ground truth)",
                      walls: Sequence[tuple[float, float, float, float]] = (),
                      events: Sequence[tuple[float, float, str]] = ()) -> Path:
    """All robots' paths and the followers' cross-track error, like the paper's Fig. 9;
    returns ``path``.

    The leader's path is thin and on top, the followers' nested bands below it (see
    :func:`draw_paths`), so on a good run, where every path coincides, each one still shows.
    ``events``: (x_m, y_m, label) markers drawn on the paths (topology changes).
    """
    fig = trajectory_figure(tracks, order, title=title, walls=walls, events=events)
    return save_figure(fig, path, layout=False)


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
    return save_figure(fig, path)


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
    from protocols.keys import robot_of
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
            robot = msg.robot_id if rec.kind == "truth" else robot_of(rec.key)
            if robot is None:
                continue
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
    return save_figure(fig, path)


def plot_map(grid: Any, tracks: Mapping[str, Track], order: Sequence[str], path: Path, *,
             goals: Sequence[Any] = (), goal_states: Mapping[str, str] | None = None,
             bounds_m: tuple[float, float, float, float] | None = None,
             title: str = "") -> Path:
    """The occupancy grid with every robot's path and the goals (the paper's Fig. 8), and the
    followers' cross-track error below it.

    ``grid`` is an ``OccupancyGrid`` (or ``None``: paths only); unknown cells are drawn light
    grey, occupancy from white (free) to black (occupied). Paths are drawn as in
    :func:`draw_paths`. Goals are marked by state: reached green, unreachable red, others
    orange. ``bounds_m`` (x_min, y_min, x_max, y_max) frames the map. Returns ``path``.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    fig, (ax, ax_ct) = plt.subplots(2, 1, figsize=(7.5, 9), dpi=110,
                                    gridspec_kw={"height_ratios": [3, 1.25]})
    if grid is not None and grid.width and grid.height:
        cells = np.frombuffer(grid.cells, dtype=np.int8).reshape(grid.height, grid.width)
        shade = np.where(cells < 0, 0.8, 1.0 - np.clip(cells, 0, 100) / 100.0)
        extent = (grid.origin_x_m, grid.origin_x_m + grid.width * grid.resolution_m,
                  grid.origin_y_m, grid.origin_y_m + grid.height * grid.resolution_m)
        ax.imshow(shade, cmap="gray", vmin=0.0, vmax=1.0, origin="lower", extent=extent,
                  interpolation="nearest")
        title = title or (f"Map ({grid.width}×{grid.height} cells of "
                          f"{grid.resolution_m:.2f} m), paths and goals")
    draw_paths(ax, tracks, order)
    colours = {"reached": "tab:green", "unreachable": "tab:red"}
    for g in goals:
        state = (goal_states or {}).get(g.name, "")
        ax.plot(g.x_m, g.y_m, marker="*", ms=14, color=colours.get(state, "tab:orange"),
                markeredgecolor="black", zorder=5)
        ax.annotate(g.name, (g.x_m, g.y_m), textcoords="offset points", xytext=(6, 6),
                    fontsize=12, weight="bold")
    if bounds_m is not None:
        ax.set_xlim(bounds_m[0] - 0.5, bounds_m[2] + 0.5)
        ax.set_ylim(bounds_m[1] - 0.5, bounds_m[3] + 0.5)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(title or "Paths and goals")
    draw_cross_track(ax_ct, tracks, order)
    return save_figure(fig, path)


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


# -- the report page (``report.html``) -----------------------------------------------------------

_HTML_STYLE = """
body { font: 15px/1.45 system-ui, -apple-system, "Segoe UI", sans-serif; color: #1b1b1b;
       max-width: 1100px; margin: 1.5em auto; padding: 0 1em; }
h1 { font-size: 1.5em; margin-bottom: 0.2em; } h2 { font-size: 1.15em; margin-top: 1.6em; }
.lead { color: #444; margin-top: 0; }
table { border-collapse: collapse; margin: 0.5em 0; font-variant-numeric: tabular-nums; }
th, td { border: 1px solid #ccc; padding: 0.25em 0.6em; text-align: left; vertical-align: top; }
th { background: #f2f2f2; } td.num { text-align: right; }
figure { margin: 1em 0; } figure img { max-width: 100%; height: auto; border: 1px solid #ddd; }
figcaption { color: #555; font-size: 0.9em; }
pre { background: #f7f7f7; border: 1px solid #e2e2e2; padding: 0.6em; overflow-x: auto;
      font-size: 0.85em; }
details { margin: 0.3em 0; } summary { cursor: pointer; }
"""

_COLUMNS = (
    ("id", "robot"), ("role", "role"), ("index", "index"),
    ("cross_track_rms_m", "cross-track RMS (m)"), ("cross_track_max_m", "cross-track max (m)"),
    ("signed_mean_m", "cross-track mean (m, + left)"), ("min_gap_m", "min gap (m)"),
    ("distance_m", "distance (m)"), ("samples", "samples"),
)


def _cell(value: Any) -> str:
    import html

    if value is None:
        return '<td class="num">–</td>'
    if isinstance(value, bool):
        return f"<td>{'yes' if value else 'no'}</td>"
    if isinstance(value, int | float):
        text = f"{value:.4g}" if isinstance(value, float) else str(value)
        return f'<td class="num">{text}</td>'
    if isinstance(value, list | tuple):
        return f"<td>{html.escape(', '.join(str(v) for v in value))}</td>"
    return f"<td>{html.escape(str(value))}</td>"


def _html_table(header: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    import html

    head = "".join(f"<th>{html.escape(h)}</th>" for h in header)
    body = "".join("<tr>" + "".join(_cell(v) for v in row) + "</tr>" for row in rows)
    return f"<table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"


def _extra_sections(report: Mapping[str, Any], skip: set[str]) -> list[str]:
    """Every other field of a report as a table: scalars together, then each list of records
    and each mapping on its own."""
    import html

    scalars: list[tuple[str, Any]] = []
    parts: list[str] = []
    for key, value in report.items():
        if key in skip:
            continue
        title = html.escape(key.replace("_", " "))
        if isinstance(value, list) and value and all(isinstance(v, dict) for v in value):
            header = list(dict.fromkeys(k for v in value for k in v))
            parts.append(f"<h2>{title}</h2>" + _html_table(
                header, [[v.get(k) for k in header] for v in value]))
        elif isinstance(value, dict) and value and all(isinstance(v, dict)
                                                       for v in value.values()):
            header = list(dict.fromkeys(k for v in value.values() for k in v))
            parts.append(f"<h2>{title}</h2>" + _html_table(
                ["", *header], [[name, *(v.get(k) for k in header)]
                                for name, v in value.items()]))
        elif isinstance(value, dict):
            if value:
                parts.append(f"<h2>{title}</h2>" + _html_table(
                    ["", "value"], list(value.items())))
        else:
            scalars.append((key.replace("_", " "), value))
    if scalars:
        parts.insert(0, "<h2>Run</h2>" + _html_table(["", "value"], scalars))
    return parts


def _href(target: Path, base: Path) -> str:
    """A link from a page in ``base`` to ``target``: relative when it lies below ``base`` (the
    folder can be moved), else an absolute ``file:`` URI."""
    from urllib.parse import quote

    try:
        return quote(target.resolve().relative_to(base.resolve()).as_posix())
    except ValueError:
        return target.resolve().as_uri()


def write_report_html(report: Mapping[str, Any], path: Path, *, title: str,
                      figures: Sequence[Path] = (), settings: Mapping[str, Any] | None = None,
                      config_files: Sequence[Path] = (),
                      links: Mapping[str, Path] | None = None) -> Path:
    """One self-contained page of a run: the per-robot table, every other report field as a
    table, the figures embedded as ``data:`` URIs, the run's settings and config files, and
    links to its recordings (``links``: label → file; missing files are left out).

    Nothing is fetched when it is opened (no script, no external style or font), so the file
    reads the same offline and anywhere it is copied. Returns ``path``.
    """
    import base64
    import html

    base = path.parent
    parts = [f"<h1>{html.escape(title)}</h1>",
             f'<p class="lead">Duration {float(report.get("duration_s", 0.0)):.1f} s, '
             f'collisions {int(report.get("collisions", 0))}, '
             f'{len(report.get("robots", []))} robot(s).</p>']
    files = [(label, target) for label, target in (links or {}).items() if target.exists()]
    if files:
        items = "".join(
            f'<li>{html.escape(label)}: <a href="{html.escape(_href(target, base))}">'
            f"{html.escape(target.name)}</a> ({_size(target)})</li>" for label, target in files)
        parts.append(f"<h2>Files</h2><ul>{items}</ul>")
    robots = list(report.get("robots", []))
    columns = [(key, name) for key, name in _COLUMNS if any(key in r for r in robots)]
    loc = report.get("localization_rms_m") or {}
    rows = [[r.get(key) for key, _ in columns] + ([loc.get(r["id"])] if loc else [])
            for r in robots]
    parts.append("<h2>Robots</h2>" + _html_table(
        [name for _, name in columns] + (["loc. error RMS (m)"] if loc else []), rows))
    for fig in figures:
        data = base64.b64encode(fig.read_bytes()).decode("ascii")
        parts.append(f'<figure><img src="data:image/png;base64,{data}" '
                     f'alt="{html.escape(fig.stem)}"><figcaption>{html.escape(fig.name)}'
                     f"</figcaption></figure>")
    parts += _extra_sections(report, skip={"robots", "duration_s", "collisions",
                                           "localization_rms_m"})
    if settings:
        parts.append("<h2>Settings</h2>" + _html_table(["", "value"], list(settings.items())))
    if config_files:
        parts.append("<h2>Config files</h2>" + "".join(
            f"<details><summary>{html.escape(f.name)}</summary>"
            f"<pre>{html.escape(f.read_text())}</pre></details>"
            for f in config_files if f.exists()))
    page = ("<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
            "<meta name=\"viewport\" content=\"width=device-width, initial-scale=1\">"
            f"<title>{html.escape(title)}</title><style>{_HTML_STYLE}</style></head>"
            "<body>\n" + "\n".join(parts) + "\n</body></html>\n")
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(page, encoding="utf-8")
    return path


def _size(path: Path) -> str:
    from convoy_runtime.tools.operator.record import format_bytes

    if path.is_dir():
        return format_bytes(sum(f.stat().st_size for f in path.rglob("*") if f.is_file()))
    return format_bytes(path.stat().st_size)


@dataclass
class RecordingReport:
    """What :func:`report_recording` wrote."""

    order: list[str]
    figures: list[Path]
    summary_path: Path
    report: dict[str, Any]
    html_path: Path


def report_recording(path: Path, out_dir: Path, *, radius_m: float = 0.08,
                     links: Mapping[str, Path] | None = None) -> RecordingReport:
    """The report of a recording: ``report.json``, ``summary.md``, ``report.html`` and the
    figures in ``out_dir``.

    Figures: ``paths.png`` (every robot's path, ground truth if recorded, else the estimates;
    Fig. 9 / 4a), ``last_robot_speed.png`` (Fig. 4b), ``localization_error.png`` when both
    ground truth and estimates are present (Fig. 4), ``map.png`` when a map was recorded
    (Fig. 8). ``radius_m`` is the robots' body radius for the body-to-body gap.
    ``report.html`` (:func:`write_report_html`) embeds the figures and links to the recording
    and to ``links`` (label → file, e.g. a bag of the same run).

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
    page = write_report_html(rep, out_dir / "report.html", title=f"Convoy run — {path.name}",
                             figures=figures,
                             links={"recording (MCAP)": path, **(links or {}),
                                    "report (JSON)": out_dir / "report.json"})
    return RecordingReport(data.order, figures, summary, rep, page)
