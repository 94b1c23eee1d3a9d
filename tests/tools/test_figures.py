"""The run's figures: every follower's path stays visible where the paths coincide, start and
end are marked, and a panel shows each follower's cross-track error over its distance."""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np
import pytest

from convoy_runtime.tools.report import (
    Track,
    cross_track_series,
    plot_map,
    plot_trajectories,
    robot_colour,
    trajectory_figure,
)
from protocols.messages import Goal, OccupancyGrid

IDS = ["r0", "r1", "r2", "r3", "r4"]


def _same_path(offset_m: float = 0.0) -> dict[str, Track]:
    """Five robots on one L-shaped path (a perfect convoy); followers ``offset_m`` to the left."""
    tracks = {}
    for i, rid in enumerate(IDS):
        track = Track(rid)
        shift = 0.0 if i == 0 else offset_m
        for k in range(400):
            if k < 200:
                x, y = 0.01 * k, shift
            else:
                x, y = 2.0 - shift, 0.01 * (k - 200)
            track.add(0.05 * k, x, y, 0.0, 0.2)
        tracks[rid] = track
    return tracks


def _pixels_of(png: bytes, colours: list[str]) -> list[int]:
    """How many pixels of ``png`` are nearer to each of ``colours`` than to any other of them,
    to white or to the grid's grey (antialiased edges go to their nearest colour)."""
    from matplotlib.colors import to_rgb
    from PIL import Image

    image = np.asarray(Image.open(io.BytesIO(png)).convert("RGB")).astype(float)
    palette = np.array([to_rgb(c) for c in [*colours, "white", "0.9", "0.8"]]) * 255
    nearest = np.argmin(((image[:, :, None, :] - palette) ** 2).sum(axis=-1), axis=-1)
    return [int(np.sum(nearest == i)) for i in range(len(colours))]


@pytest.mark.parametrize("kind", ["trajectories", "map"])
def test_every_follower_shows_where_all_paths_coincide(tmp_path: Path, kind: str) -> None:
    tracks = _same_path()
    out = tmp_path / f"{kind}.png"
    if kind == "trajectories":
        plot_trajectories(tracks, IDS, out)
    else:
        grid = OccupancyGrid(resolution_m=0.1, width=30, height=30, origin_x_m=-0.5,
                             origin_y_m=-0.5, cells=bytes([0] * 900))
        plot_map(grid, tracks, IDS, out, goals=[Goal(name="A", x_m=2.0, y_m=2.0)])
    counts = _pixels_of(out.read_bytes(), [robot_colour(i) for i in range(len(IDS))])
    # Each follower shows as a band along the ~4 m of path, not just as a marker.
    assert min(counts[1:]) > 2000, counts
    assert counts[0] > 1000, counts  # the leader's thin line on top


def test_start_and_end_are_marked_and_the_leader_is_thinnest() -> None:
    import matplotlib.pyplot as plt

    tracks = _same_path()
    for i, rid in enumerate(IDS):  # followers stand behind the leader at start
        tracks[rid].x_m[0] = -0.3 * i
    fig = trajectory_figure(tracks, IDS)
    try:
        ax = fig.axes[0]
        paths = {line.get_label(): line for line in ax.lines if line.get_label()[:1] == "r"}
        widths = {label.split()[0]: line.get_linewidth() for label, line in paths.items()}
        assert widths["r0"] < min(widths[r] for r in IDS[1:])
        assert [widths[r] for r in IDS[1:]] == sorted((widths[r] for r in IDS[1:]), reverse=True)
        for rid in IDS:
            t = tracks[rid]
            starts = [ln for ln in ax.lines if ln.get_marker() == "o"
                      and list(ln.get_xdata()) == [t.x_m[0]]]
            ends = [ln for ln in ax.lines if ln.get_marker() == "s"
                    and list(ln.get_xdata()) == [t.x_m[-1]] and list(ln.get_ydata()) == [t.y_m[-1]]]
            assert starts and ends, rid
    finally:
        plt.close(fig)


def test_the_cross_track_panel_shows_each_follower_over_distance() -> None:
    import matplotlib.pyplot as plt

    tracks = _same_path(offset_m=0.05)
    series = cross_track_series(tracks, IDS)
    assert sorted(series) == IDS[1:]
    distance, error = series["r2"]
    assert distance[0] == 0.0 and distance[-1] == pytest.approx(3.99 + 0.05, abs=0.02)
    # 5 cm to the left of the leader on the straight parts (+ = left).
    assert np.median(error) == pytest.approx(0.05, abs=1e-3)
    fig = trajectory_figure(tracks, IDS)
    try:
        panel = fig.axes[1]
        assert panel.get_xlabel() == "distance travelled (m)"
        lines = {ln.get_label(): ln for ln in panel.lines}
        for index, rid in enumerate(IDS[1:], start=1):
            line = lines[f"{rid} (follower {index})"]
            assert np.median(line.get_ydata()) == pytest.approx(5.0, abs=0.1)  # cm
            assert line.get_xdata()[-1] == pytest.approx(distance[-1])
    finally:
        plt.close(fig)
