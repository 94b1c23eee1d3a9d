"""``convoy report``: figures and summary from a recording (a recorded demo, and a synthetic
recording with a map and goals)."""

from __future__ import annotations

import math
import re
import subprocess
import sys
from pathlib import Path

import pytest

from convoy_runtime.tools.operator import RecordingError
from convoy_runtime.tools.operator.record import McapRecorder
from convoy_runtime.tools.report import localization_errors, report_recording
from protocols.codec import encode
from protocols.keys import fleet_key, robot_key, sim_truth_key
from protocols.messages import (
    Column,
    ConvoyTopology,
    Goal,
    GoalList,
    GoalState,
    GoalStatus,
    GroundTruth,
    OccupancyGrid,
    Pose2D,
    PoseEstimate,
    Twist2D,
)
from tests.conftest import REPO_ROOT, subprocess_env
from tests.operator_run import ROBOTS, shared_live_run

PNG = b"\x89PNG\r\n\x1a\n"


def _check_png(path: Path, *, min_bytes: int = 10_000, max_bytes: int = 2_000_000) -> None:
    assert path.exists(), path
    data = path.read_bytes()
    assert data.startswith(PNG), path
    assert min_bytes < len(data) < max_bytes, (path, len(data))


def _synthetic(path: Path) -> None:
    """Three robots on a circle, estimates 2 cm off the truth, a map and two goals."""
    rec = McapRecorder(path, fleet="lab")
    t0 = 1_700_000_000_000_000_000
    ids = ("a", "b", "c")
    rec.add(fleet_key("lab", "topology"),
            encode(ConvoyTopology(version=1, columns=(Column(robots=ids),))), t0)
    cells = bytes([0] * 40 * 30)
    cells = bytes([100] * 40) + cells[40:-40] + bytes([100] * 40)
    rec.add(fleet_key("lab", "map"), encode(OccupancyGrid(
        resolution_m=0.1, width=40, height=30, origin_x_m=-2.0, origin_y_m=-1.5, cells=cells,
        stamp_ns=t0)), t0)
    rec.add(fleet_key("lab", "goals"), encode(GoalList(goals=(
        Goal(name="A", x_m=1.0, y_m=0.0), Goal(name="B", x_m=-1.0, y_m=0.0)), stamp_ns=t0)), t0)
    rec.add(fleet_key("lab", "goal_status"), encode(GoalStatus(
        goal_name="A", state=GoalState.REACHED, stamp_ns=t0)), t0)
    for step in range(200):
        t = t0 + step * 50_000_000
        for i, rid in enumerate(ids):
            angle = step * 0.02 - i * 0.3
            truth = Pose2D(x_m=math.cos(angle), y_m=math.sin(angle), yaw_rad=angle + math.pi / 2)
            rec.add(sim_truth_key("lab", rid), encode(GroundTruth(
                robot_id=rid, pose=truth, twist=Twist2D(v_mps=0.4), stamp_ns=t)), t)
            est = Pose2D(x_m=truth.x_m + 0.02, y_m=truth.y_m, yaw_rad=truth.yaw_rad)
            rec.add(robot_key("lab", rid, "pose"),
                    encode(PoseEstimate(pose=est, twist=Twist2D(v_mps=0.4), stamp_ns=t)), t)
    rec.close()


def test_synthetic_recording_gives_every_figure(tmp_path: Path) -> None:
    mcap = tmp_path / "synthetic.mcap"
    _synthetic(mcap)
    out = tmp_path / "report"
    result = report_recording(mcap, out)
    names = sorted(p.name for p in result.figures)
    assert names == ["last_robot_speed.png", "localization_error.png", "map.png", "paths.png"]
    for fig in result.figures:
        _check_png(fig)
    assert result.order == ["a", "b", "c"]
    summary = (out / "summary.md").read_text()
    for rid in ("a", "b", "c"):
        assert f"| {rid} |" in summary
    assert result.report["localization_rms_m"]["b"] == pytest.approx(0.02, abs=1e-3)
    assert (out / "report.json").exists()


def test_localization_error_is_zero_for_a_perfect_estimate() -> None:
    from convoy_runtime.tools.report import Track

    truth = Track("r", [0.0, 1.0, 2.0], [0.0, 1.0, 2.0], [0.0, 0.0, 0.0], [0.0] * 3, [1.0] * 3)
    est = Track("r", [0.5, 1.5, 3.0], [0.5, 1.5, 9.0], [0.0, 0.0, 0.0], [0.0] * 3, [1.0] * 3)
    t_s, err = localization_errors({"r": truth}, {"r": est})["r"]
    assert t_s == [0.5, 1.5]  # the sample outside the truth's span is left out
    assert err == pytest.approx([0.0, 0.0])


def test_report_of_an_empty_recording_says_why(tmp_path: Path) -> None:
    mcap = tmp_path / "empty.mcap"
    rec = McapRecorder(mcap, fleet="lab")
    rec.add(fleet_key("lab", "goals"), encode(GoalList()), 1)
    rec.close()
    with pytest.raises(RecordingError, match="nothing to report"):
        report_recording(mcap, tmp_path / "out")


@pytest.mark.integration
@pytest.mark.timeout(150)
def test_report_of_the_recorded_demo(tmp_path_factory: pytest.TempPathFactory,
                                     tmp_path: Path) -> None:
    run = shared_live_run(Path(tmp_path_factory.getbasetemp()) / "operator-run")
    out = tmp_path / "report"
    done = subprocess.run([sys.executable, "-m", "convoy_runtime.cli", "report", str(run.mcap),
                           "--out", str(out)], capture_output=True, text=True, timeout=60,
                          env=subprocess_env(), cwd=REPO_ROOT, check=False)
    assert done.returncode == 0, done.stderr
    assert "3 figure(s)" in done.stdout
    for name in ("paths.png", "last_robot_speed.png", "localization_error.png"):
        _check_png(out / name)
    assert not (out / "map.png").exists()  # the demo runs no mapper
    summary = (out / "summary.md").read_text()
    rows = [line for line in summary.splitlines() if re.match(r"\| r\d+ \|", line)]
    assert [row.split("|")[1].strip() for row in rows] == ROBOTS
    assert "loc. error RMS" in summary
