"""The offboard service with kept maps, on the in-memory bus: ``convoy map save``'s request
writes the folder; a service started with ``map = PATH`` publishes the kept grid before any
scan, localises the leader in it and corrects its pose into the map's frame; the config
refuses what cannot work."""

from __future__ import annotations

import math
import subprocess
import sys
import time
from pathlib import Path

import pytest

from convoy_runtime.engine.bus import Bus
from convoy_runtime.engine.bus.memory import MemoryBus, MemoryNetwork
from convoy_runtime.engine.config import ConfigError, load_settings
from convoy_runtime.engine.errors import ConvoyError
from convoy_runtime.tools.bench.relocalise import room_scans, route_poses
from offboard.saved_map import load_saved_map
from offboard.service import OffboardService, request_map_save
from offboard.settings import OffboardSettings
from protocols.geometry import compose, inverse
from protocols.keys import fleet_key, robot_key
from protocols.messages import (
    Goal,
    GoalList,
    MapCorrection,
    MapSaveReply,
    OccupancyGrid,
    Pose2D,
    PoseEstimate,
)
from protocols.messages import Path as PlanPath
from tests.conftest import RouterProcess, subprocess_env, wait_until, zenoh_settings

pytest.importorskip("kiss_icp")
pytest.importorskip("gtsam")
pytestmark = pytest.mark.timeout(120)

FLEET = "t"


def _feed(bus: Bus, service: OffboardService, scans: list, *, timeout_s: float = 60.0
          ) -> None:
    """Publish the scans one at a time, each once the mapper has taken the previous one."""
    key = robot_key(FLEET, "r0", "scan")

    def taken() -> int:
        st = service.stats
        return st.scans_processed + st.scans_unlocalised + st.scans_rejected

    for scan in scans:
        seen = taken()
        bus.publish(key, scan)
        assert wait_until(lambda: taken() > seen, timeout_s=timeout_s)  # noqa: B023


@pytest.fixture(scope="module")
def kept_folder(tmp_path_factory: pytest.TempPathFactory) -> Path:
    net = MemoryNetwork()
    operator = MemoryBus("operator", net)
    service = OffboardService(OffboardSettings(fleet=FLEET), bus=MemoryBus("offboard", net))
    folder = tmp_path_factory.mktemp("kept") / "room"
    with service:
        with pytest.raises(ConvoyError, match="nothing mapped yet"):
            request_map_save(operator, FLEET, folder, timeout_s=5.0)
        _feed(operator, service, room_scans(route_poses(
            [(2.4, 0.6), (5.0, 1.0), (5.0, 3.8), (1.0, 4.0)], step_m=0.08)))
        assert request_map_save(operator, FLEET, folder, timeout_s=10.0) == str(folder)
        with pytest.raises(ConvoyError, match="exists and is not an empty folder"):
            request_map_save(operator, FLEET, folder, timeout_s=10.0)
        assert request_map_save(operator, FLEET, folder, overwrite=True, timeout_s=10.0)
        assert service.stats.maps_saved == 2
    return folder


def test_the_service_saves_its_graph_and_grid(kept_folder: Path) -> None:
    saved = load_saved_map(kept_folder)
    assert saved.keyframe_count > 10 and len(saved.edges) >= 2 * (saved.keyframe_count - 1)
    assert (saved.grid.data == 100).sum() > 200  # the room's walls


def test_a_relative_folder_is_refused(memory_network: MemoryNetwork) -> None:
    service = OffboardService(OffboardSettings(fleet=FLEET),
                              bus=MemoryBus("offboard", memory_network))
    with service:
        reply = MemoryBus("operator", memory_network).query(
            fleet_key(FLEET, "offboard/map_save") + "?path=maps/lab", MapSaveReply,
            timeout_s=5.0)
    assert reply and not reply[0].ok and reply[0].folder == "maps/lab"
    assert "absolute path" in reply[0].reason


def test_a_loaded_service_localises_the_leader_in_the_kept_map(
        kept_folder: Path, memory_network: MemoryNetwork) -> None:
    operator = MemoryBus("operator", memory_network)
    corrections: list[MapCorrection] = []
    operator.subscribe(robot_key(FLEET, "r0", "correction"), MapCorrection,
                       lambda rec: corrections.append(rec.msg))
    settings = OffboardSettings(fleet=FLEET, map=kept_folder, mode="localize")
    service = OffboardService(settings, bus=MemoryBus("offboard", memory_network))
    truth = route_poses([(4.0, 3.0), (1.5, 3.6)], step_m=0.05)
    odom_origin = (0.0, 0.0, 0.0)
    scans = room_scans(truth, odom_origin=odom_origin, seed=2)
    with service:
        # The kept grid is served before the leader has sent a scan.
        grids = operator.query(fleet_key(FLEET, "map"), OccupancyGrid, timeout_s=5.0)
        assert grids and grids[0].width > 50
        _feed(operator, service, scans)
        stats = service.stats
    assert stats.scans_processed == len(scans) and stats.scans_unlocalised == 0
    assert stats.localisation["hypotheses"] > 50 and stats.localisation["score"] >= 0.6
    # The correction takes the odometry's frame (origin where the robot started) into the
    # map's: map_from_odom ≈ truth[0] ∘ odom_origin⁻¹.
    assert wait_until(lambda: len(corrections) >= len(scans), timeout_s=5.0)
    want = compose(truth[0], inverse(odom_origin))
    last = corrections[-1].map_from_odom
    assert math.hypot(last.x_m - want[0], last.y_m - want[1]) < 0.03
    assert abs(last.yaw_rad - want[2]) < 0.02


def test_the_leader_is_held_on_an_empty_path_until_it_is_localised(
        kept_folder: Path, memory_network: MemoryNetwork) -> None:
    # The search for the leader in the kept map can take longer than the leader's planner
    # silence limit (a first ambiguous attempt and the next, 2 s apart): meanwhile the service
    # sends empty paths, so the leader stands still but does not latch a HOLD.
    operator = MemoryBus("operator", memory_network)
    plans: list[PlanPath] = []
    operator.subscribe(fleet_key(FLEET, "plan"), PlanPath, lambda rec: plans.append(rec.msg))
    settings = OffboardSettings(fleet=FLEET, map=kept_folder, mode="localize")
    service = OffboardService(settings, bus=MemoryBus("offboard", memory_network))
    with service:
        operator.publish(fleet_key(FLEET, "goals"), GoalList(
            goals=(Goal(name="A", x_m=5.0, y_m=1.0),), sender="operator"))
        pose_key = robot_key(FLEET, "r0", "pose")

        def planned() -> bool:
            # The leader's pose in its odometry frame, fresh; no scan, so no localisation.
            operator.publish(pose_key, PoseEstimate(pose=Pose2D(), frame="odom", sender="r0"))
            return sum(p.goal_name == "A" for p in plans) >= 3

        assert wait_until(planned, timeout_s=10.0)
        assert not service.stats.localisation
    assert all(p.poses == () for p in plans), plans


def test_the_config_names_what_cannot_work(tmp_path: Path) -> None:
    path = tmp_path / "offboard.toml"
    path.write_text('map = "maps/lab"\n[mapper]\nloop_closure = false\n')
    with pytest.raises(ConfigError, match="loop_closure"):
        load_settings(OffboardSettings, path)
    path.write_text('map = "maps/lab"\nmode = "replay"\n')
    with pytest.raises(ConfigError, match="mode"):
        load_settings(OffboardSettings, path)
    path.write_text('map = "maps/lab"\nstart_pose = [1.0, 2.0]\n')
    with pytest.raises(ConfigError, match="start_pose"):
        load_settings(OffboardSettings, path)


def test_a_missing_map_stops_the_service_with_its_name(tmp_path: Path,
                                                        memory_network: MemoryNetwork) -> None:
    settings = OffboardSettings(fleet=FLEET, map=tmp_path / "nowhere", mode="localize")
    t0 = time.monotonic()
    with pytest.raises(ConvoyError, match="nowhere: no such map folder"):
        OffboardService(settings, bus=MemoryBus("offboard", memory_network))
    assert time.monotonic() - t0 < 5.0


@pytest.mark.integration
def test_convoy_map_save_asks_the_running_service(router: RouterProcess,
                                                  tmp_path: Path) -> None:
    from convoy_runtime.engine.bus.zenoh_bus import ZenohBus

    service_bus = ZenohBus(zenoh_settings(router), node_id="offboard")
    leader = ZenohBus(zenoh_settings(router), node_id="r0")
    service = OffboardService(OffboardSettings(fleet=FLEET), bus=service_bus)
    out = tmp_path / "maps" / "room"
    try:
        with service:
            _feed(leader, service, room_scans(route_poses([(2.4, 0.6), (5.0, 1.0)], step_m=0.1)))

            def convoy(*args: str) -> subprocess.CompletedProcess[str]:
                return subprocess.run(
                    [sys.executable, "-m", "convoy_runtime.cli.main", "map", "save", *args,
                     "--connect", router.endpoint], capture_output=True, text=True,
                    timeout=60, env=subprocess_env(), check=False, stdin=subprocess.DEVNULL)

            done = convoy(str(out), "--fleet", FLEET)
            assert done.returncode == 0, done.stderr
            assert f"map saved to {out}" in done.stdout
            assert load_saved_map(out).keyframe_count > 3
            again = convoy(str(out), "--fleet", FLEET)
            assert again.returncode == 3 and "--overwrite" not in again.stdout
            assert "exists and is not an empty folder" in again.stderr, again.stderr
            # Nobody serves fleet "other": the error names the key and what to start.
            none = convoy(str(out), "--fleet", "other", "--timeout", "0.5")
            assert none.returncode == 3 and "convoy offboard" in none.stderr, none.stderr
    finally:
        leader.close()
        service_bus.close()


def test_convoy_offboard_names_a_broken_kept_map(tmp_path: Path) -> None:
    (tmp_path / "lab").mkdir()
    (tmp_path / "lab" / "manifest.json").write_text('{"format": "convoy-map", "version": 7}')
    config = tmp_path / "offboard.toml"
    config.write_text(f'map = "{tmp_path / "lab"}"\nmode = "localize"\n')
    done = subprocess.run(
        [sys.executable, "-m", "convoy_runtime.cli.main", "offboard", "--config", str(config)],
        capture_output=True, text=True, timeout=60, env=subprocess_env(), check=False,
        stdin=subprocess.DEVNULL)
    assert done.returncode == 3, done.stderr
    assert "manifest.json: version 7" in done.stderr, done.stderr


def test_the_demo_names_a_missing_kept_map_before_starting_anything(tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from convoy_runtime.cli.main import app

    runner = CliRunner()
    alone = runner.invoke(app, ["demo", "--map", str(tmp_path)])
    assert alone.exit_code == 2 and "--map is a kept map for --explore" in alone.output
    out = tmp_path / "run"
    missing = runner.invoke(app, ["demo", "--explore", "--headless", "--out", str(out),
                                  "--map", str(tmp_path / "nowhere")])
    assert missing.exit_code == 3, missing.output
    assert "nowhere: no such map folder" in missing.output
    assert not out.exists()  # no process was started, no folder written
