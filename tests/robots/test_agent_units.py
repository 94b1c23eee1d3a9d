"""Unit tests of the agent's pure pieces: clock mapping, courses, the no-numpy rule."""

from __future__ import annotations

import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
from hypothesis import given
from hypothesis import strategies as st

from convoy_runtime.engine.clock import ClockMap
from convoy_runtime.engine.course import course_names, load_course
from convoy_runtime.engine.errors import ConfigError

REPO = Path(__file__).resolve().parents[2]


@given(offset_ns=st.integers(min_value=-10**12, max_value=10**12),
       latencies=st.lists(st.integers(min_value=200_000, max_value=20_000_000), min_size=5,
                          max_size=50))
def test_clock_map_is_blind_to_a_constant_offset(offset_ns: int, latencies: list[int]) -> None:
    """The remote time line seen through ClockMap is the same whatever the clock offset."""
    base = ClockMap()
    shifted = ClockMap()
    for i, lat in enumerate(latencies):
        stamp = 10**18 + i * 50_000_000
        base.observe(stamp, stamp + lat)
        shifted.observe(stamp, stamp + lat + offset_ns)
    local = 10**18 + len(latencies) * 50_000_000
    a = base.to_remote_s(local)
    b = shifted.to_remote_s(local + offset_ns)
    assert a is not None and b is not None
    assert abs(a - b) < 1e-6
    # The estimate is late by the smallest latency seen, never more.
    assert abs(a - (local - min(latencies)) * 1e-9) < 1e-6


def test_clock_map_follows_a_new_minimum_after_the_window() -> None:
    clock = ClockMap(window=3)
    for i in range(3):
        clock.observe(i * 10, i * 10 + 5)   # delta 5
    for i in range(3, 6):
        clock.observe(i * 10, i * 10 + 9)   # delta 9: the old minimum leaves the window
    assert clock.offset_ns == 9
    clock.reset()
    assert clock.to_remote_s(123) is None


def test_courses_ship_and_answer() -> None:
    assert "lab" in course_names()
    lab = load_course("lab")
    assert 30.0 < lab.duration_s < 60.0
    assert lab.command_at(-1.0) == (0.0, 0.0)
    assert lab.command_at(lab.duration_s + 1.0) == (0.0, 0.0)
    v, w = lab.command_at(0.5)
    assert v > 0 and w == 0.0
    # The lab course has a stop longer than T = 3 s and stays within the demo's limits.
    stops = [s for s in lab.segments if s.v_mps == 0.0]
    assert stops and max(s.duration_s for s in stops) > 3.0
    assert all(0.0 <= s.v_mps <= 0.2 and abs(s.omega_radps) <= 1.5 for s in lab.segments)


def test_course_errors_name_the_problem(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="unknown course 'nowhere'"):
        load_course("nowhere")
    bad = tmp_path / "bad.toml"
    bad.write_text("[[segment]]\nv_mps = 0.1\n")
    with pytest.raises(ConfigError, match=r"segment\.0\.duration_s"):
        load_course(bad)
    broken = tmp_path / "broken.toml"
    broken.write_text("[[segment]\n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_course(broken)


def test_a_lockstep_scenario_file_is_a_course() -> None:
    course = load_course(REPO / "convoy_runtime" / "tools" / "sim" / "scenarios" / "corner.toml")
    assert course.duration_s > 0


def test_a_robot_reading_its_config_loads_no_toml_writer(tmp_path: Path) -> None:
    """tomlkit (about 1 MB of a robot's memory) is for writing config files on the laptop."""
    cfg = tmp_path / "robot.toml"
    cfg.write_text('robot_id = "r1"\n[control]\ndelay_s = 2.5\n')
    code = textwrap.dedent(f"""
        import sys
        import robots.agent
        from convoy_runtime.engine.config import AgentSettings, load_settings
        assert load_settings(AgentSettings, {str(cfg)!r}).control.delay_s == 2.5
        assert "tomlkit" not in sys.modules, "tomlkit loaded"
        print("ok")
    """)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         cwd=REPO, timeout=60, check=False)
    assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr


def test_agent_runs_without_numpy() -> None:
    """The robot side must import and run with numpy absent (no armv7 wheel on PyPI)."""
    code = textwrap.dedent("""
        import sys
        sys.modules["numpy"] = None          # any import of numpy now raises ImportError
        sys.argv = ["convoy agent", "--help"]
        import robots.agent, robots.arduino, robots.urg, robots.follower, robots.leader
        import protocols.codec, protocols.arduino_link, protocols.scip
        import convoy_runtime.engine.control, convoy_runtime.engine.safety, convoy_runtime.engine.bus
        try:
            robots.agent.main(["--help"])
        except SystemExit as exc:
            assert exc.code == 0, exc.code
        assert "numpy" not in [m for m in sys.modules if sys.modules[m] is not None]
        print("ok")
    """)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=60, cwd=REPO)
    assert out.returncode == 0, out.stderr
    assert "convoy agent" in out.stdout and "ok" in out.stdout


def test_agent_bad_config_exits_2(tmp_path: Path) -> None:
    cfg = tmp_path / "r1.toml"
    cfg.write_text('robot_id = "r/1"\n[control]\nk1 = -1\n')
    out = subprocess.run([sys.executable, "-m", "robots.agent", "--config", str(cfg)],
                         capture_output=True, text=True, timeout=60, cwd=REPO)
    assert out.returncode == 2
    assert "robot_id" in out.stderr and "control.k1" in out.stderr and str(cfg) in out.stderr


def test_agent_missing_device_exits_3(tmp_path: Path) -> None:
    from convoy_runtime.engine.proc import free_tcp_port

    cfg = tmp_path / "r1.toml"
    port = free_tcp_port()
    cfg.write_text(textwrap.dedent(f"""
        robot_id = "r1"
        [zenoh]
        connect = ["tcp/127.0.0.1:{free_tcp_port()}"]
        [serial]
        port = "socket://127.0.0.1:{port}"
        hello_timeout_s = 1.0
    """))
    out = subprocess.run([sys.executable, "-m", "robots.agent", "--config", str(cfg)],
                         capture_output=True, text=True, timeout=60, cwd=REPO)
    assert out.returncode == 3, out.stderr
    assert f"127.0.0.1:{port}" in out.stderr


def test_the_agent_is_split_into_modules_under_600_lines() -> None:
    """The loop and its parts (drivers, bus, health, pose, reports, command line) are modules
    of their own, each short enough to read whole; robots.agent still has the Agent."""
    import robots.agent

    parts = sorted((REPO / "robots").glob("agent*.py"))
    names = {p.stem for p in parts}
    assert {"agent", "agent_bus", "agent_command", "agent_drivers", "agent_health",
            "agent_pose", "agent_reports"} <= names
    too_long = {p.name: n for p in parts if (n := len(p.read_text().splitlines())) >= 600}
    assert not too_long, too_long
    assert robots.agent.Agent.__module__ == "robots.agent"
