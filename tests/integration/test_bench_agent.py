"""``convoy bench agent``: the follower, the camera follower and the leader report figures."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from convoy_runtime.tools.bench.agent import TARGETS, run_agent_bench
from tests.conftest import REPO_ROOT, subprocess_env


@pytest.mark.parametrize(("args", "said"), [
    (["--role", "driver"], "role 'driver': choose one of follower, leader"),
    (["--role", "leader", "--camera"], "--camera is for the follower"),
])
def test_bad_role_options_are_named(args: list[str], said: str) -> None:
    proc = subprocess.run([sys.executable, "-m", "convoy_runtime.cli", "bench", "agent", *args],
                          capture_output=True, text=True, timeout=60, cwd=REPO_ROOT,
                          env=subprocess_env())
    assert proc.returncode == 2
    assert said in proc.stderr


@pytest.mark.slow
@pytest.mark.integration
@pytest.mark.timeout(240)
@pytest.mark.parametrize(("role", "camera", "robot"), [
    ("leader", False, "r0 (leader)"),
    ("follower", True, "r1 (camera follower)"),
])
def test_bench_agent_measures_the_leader_and_the_camera_follower(
        role: str, camera: bool, robot: str, tmp_path: Path) -> None:
    result = run_agent_bench(duration_s=4.0, out_dir=tmp_path, role=role, camera=camera)
    assert result["robot"] == robot
    assert result["cpu_percent"] > 0 and result["rss_mb"] > 10
    assert set(result["targets"]) == set(TARGETS[robot.split(" (")[1].rstrip(")")])
    if role == "leader":
        assert result["pose_to_wheels_ms_p50"] is None and result["latency_samples"] == 0
        logs = (tmp_path / "logs" / "r0.log").read_text()
        assert "scanner up" in logs, logs[-2000:]
    else:
        assert result["latency_samples"] > 0 and result["pose_to_wheels_ms_p50"] > 0
        logs = (tmp_path / "logs" / "r1.log").read_text()
        assert "streaming at" in logs, logs[-2000:]
