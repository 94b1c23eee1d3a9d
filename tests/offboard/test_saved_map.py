"""Kept maps: the folder format (round trip, clear errors), localisation in a loaded map
(from a start pose, and by global search when the start is unknown), localise-only and
extending modes. Scans are ray-cast in the shipped room
(convoy_runtime/tools/bench/relocalise.py)."""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest

from convoy_runtime.tools.bench.relocalise import room_scans, route_poses
from offboard.mapper import MapperError
from offboard.mapping_core import LocalisationError, MappingCore
from offboard.pose_graph import PoseGraphMapper
from offboard.saved_map import (
    FORMAT_VERSION,
    SavedMap,
    SavedMapError,
    load_saved_map,
    save_map,
)

pytest.importorskip("kiss_icp")
pytest.importorskip("gtsam")

BUILD_ROUTE = [(2.4, 0.6), (5.0, 1.0), (5.0, 3.8), (1.0, 4.0), (1.0, 2.0), (3.0, 1.5)]
"""The explore demo's way through goals A, B, C (around the table) and D."""
LATER_ROUTE = [(4.0, 3.0), (1.5, 3.6), (1.0, 1.5)]
"""A second run elsewhere in the room, starting where the first run never stopped."""

POSE_ERROR_RMS_M = 0.03
"""Bound on the leader's position error in the loaded map: the scans' range noise is 1 cm
and the kept map's own error a few mm (its end drift here); 3 cm is a seventh of a goal's
tolerance (0.2 m) and a third of the planner's inflation margin (0.1 m)."""


@pytest.fixture(scope="module")
def kept(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, MappingCore]:
    core = MappingCore(loop_closure=True)
    for scan in room_scans(route_poses(BUILD_ROUTE, step_m=0.06)):
        core.process(scan)
    folder = save_map(core.saved_map(source="test"), tmp_path_factory.mktemp("maps") / "room")
    return folder, core


def _later_scans() -> tuple[list, list]:
    truth = route_poses(LATER_ROUTE, step_m=0.05)
    # The odometry of the second run starts at (0, 0, 0): nothing of the map's frame.
    return room_scans(truth, odom_origin=(0.0, 0.0, 0.0), seed=1), truth


def _run(core: MappingCore, scans: list, truth: list) -> list[float]:
    errors = []
    for scan, (x, y, _) in zip(scans, truth, strict=True):
        r = core.process(scan)
        errors.append(math.hypot(r.pose_xyyaw[0] - x, r.pose_xyyaw[1] - y))
    return errors


def test_the_folder_round_trips(kept: tuple[Path, MappingCore]) -> None:
    folder, core = kept
    assert sorted(p.name for p in folder.iterdir()) == [
        "graph.npz", "keyframes.npz", "manifest.json", "map.pgm", "map.yaml"]
    manifest = json.loads((folder / "manifest.json").read_text())
    assert manifest["format"] == "convoy-map" and manifest["version"] == FORMAT_VERSION
    assert manifest["units"] == {"length": "m", "angle": "rad"} and manifest["frame"] == "map"
    m = load_saved_map(folder)
    mapper = core.mapper
    assert isinstance(mapper, PoseGraphMapper)
    assert m.keyframe_count == len(mapper.keyframes) == manifest["keyframes"] > 10
    np.testing.assert_allclose(m.poses, mapper.keyframe_poses())
    assert len(m.edges) == len(mapper.edges) == manifest["edges"]
    assert [(e.i, e.j, e.kind) for e in m.edges] == [(e.i, e.j, e.kind) for e in mapper.edges]
    for a, b in zip(m.points_xy, (k.points_xy for k in mapper.keyframes), strict=True):
        np.testing.assert_array_equal(a, b)
    grid = core.grid.export()
    assert m.grid.shape == grid.shape and m.grid.origin_xy_m == pytest.approx(grid.origin_xy_m)
    assert np.array_equal(m.grid.data == 100, grid.data >= 65)
    assert m.info["source"] == "test"


def test_saving_over_a_map_needs_overwrite(kept: tuple[Path, MappingCore]) -> None:
    folder, core = kept
    with pytest.raises(SavedMapError, match="exists and is not an empty folder"):
        save_map(core.saved_map(), folder)
    assert load_saved_map(folder).keyframe_count == core.saved_map().keyframe_count


def _broken(kept_folder: Path, tmp_path: Path) -> Path:
    folder = tmp_path / "broken"
    shutil.copytree(kept_folder, folder)
    return folder


@pytest.mark.parametrize(("damage", "file", "problem"), [
    (lambda f: shutil.rmtree(f), "broken", "no such map folder"),
    (lambda f: (f / "manifest.json").unlink(), "manifest.json", "missing"),
    (lambda f: (f / "manifest.json").write_text("{not json"), "manifest.json", "not readable"),
    (lambda f: _edit_manifest(f, version=FORMAT_VERSION + 1), "manifest.json", "version 2"),
    (lambda f: _edit_manifest(f, format="other"), "manifest.json", "format 'other'"),
    (lambda f: _edit_manifest(f, keyframes=3), "graph.npz", "the manifest says 3"),
    (lambda f: (f / "graph.npz").unlink(), "graph.npz", "missing"),
    (lambda f: (f / "graph.npz").write_bytes(b"garbage"), "graph.npz", "not a readable"),
    (lambda f: _edit_npz(f / "graph.npz", drop="edge_kind"), "graph.npz", "'edge_kind' missing"),
    (lambda f: _edit_npz(f / "graph.npz", edge_ij=np.array([[0, 10**6]])), "graph.npz",
     "outside"),
    (lambda f: _edit_npz(f / "keyframes.npz", point_offsets=np.array([0, 1])),
     "keyframes.npz", "offsets"),
    (lambda f: (f / "map.yaml").unlink(), "map.yaml", "cannot read"),
])
def test_a_broken_folder_is_named_with_its_problem(
        kept: tuple[Path, MappingCore], tmp_path: Path, damage: object, file: str,
        problem: str) -> None:
    folder = _broken(kept[0], tmp_path)
    damage(folder)  # type: ignore[operator]
    with pytest.raises(SavedMapError) as info:
        load_saved_map(folder)
    assert file in str(info.value) and problem in str(info.value), str(info.value)


def _edit_manifest(folder: Path, **fields: object) -> None:
    path = folder / "manifest.json"
    path.write_text(json.dumps({**json.loads(path.read_text()), **fields}))


def _edit_npz(path: Path, drop: str = "", **arrays: np.ndarray) -> None:
    with np.load(path) as npz:
        data = {k: npz[k] for k in npz.files if k != drop}
    data.update(arrays)
    if "edge_ij" in arrays:
        n = len(arrays["edge_ij"])
        for k, cols in (("edge_rel", 3), ("edge_sigma", 3)):
            data[k] = np.ones((n, cols))
        data["edge_kind"] = np.zeros(n, dtype=np.int8)
    np.savez(path, **data)


def test_localise_only_from_an_unknown_start(kept: tuple[Path, MappingCore]) -> None:
    saved = load_saved_map(kept[0])
    core = MappingCore(loop_closure=True, saved=saved, mode="localize")
    scans, truth = _later_scans()
    errors = _run(core, scans, truth)
    loc = core.localisation
    assert loc is not None and loc.ok and loc.hypotheses > 50
    assert loc.score >= 0.6 and loc.runner_up < loc.score - 0.1
    rms = math.sqrt(float(np.mean(np.square(errors))))
    assert rms <= POSE_ERROR_RMS_M, (rms, max(errors))
    # Nothing of the kept map changed: a save writes it as it was loaded.
    again = core.saved_map()
    assert again.keyframe_count == saved.keyframe_count and again.edges == saved.edges
    np.testing.assert_array_equal(again.poses, saved.poses)
    np.testing.assert_array_equal(again.grid.data, saved.grid.data)


def test_the_planners_grid_sees_what_is_not_in_the_kept_map(
        kept: tuple[Path, MappingCore]) -> None:
    # A robot body (a follower) stands at (2.0, 3.6), on free floor of the kept map.
    saved = load_saved_map(kept[0])
    core = MappingCore(loop_closure=True, saved=saved, mode="localize")
    body = (2.0, 3.6)
    r, c = core.grid.world_to_cell(np.array(body))
    window = np.s_[r - 3:r + 4, c - 3:c + 4]  # the body's cells, ± 0.15 m
    assert np.all((core.grid.export().data[window] >= 0)
                  & (core.grid.export().data[window] <= 25))  # known free
    truth = [(3.2, 3.6, math.pi)] * 10
    scans = room_scans(truth, seed=3, circles=[(*body, 0.12)])
    for scan in scans:
        core.process(scan)
    assert core.grid.export().data[window].max() >= 65
    # ... while the kept map is still as it was.
    kr, kc = (np.floor((np.array(body) - saved.grid.origin_xy_m) / saved.grid.resolution_m)
              .astype(int)[::-1])
    assert np.all(core.saved_map().grid.data[kr - 3:kr + 4, kc - 3:kc + 4] == 0)


def test_a_start_pose_is_refined_not_searched(kept: tuple[Path, MappingCore]) -> None:
    scans, truth = _later_scans()
    x, y, yaw = truth[0]
    core = MappingCore(loop_closure=True, saved=load_saved_map(kept[0]), mode="localize",
                       start_pose=(x + 0.1, y - 0.1, yaw + 0.05))
    errors = _run(core, scans[:20], truth[:20])
    assert core.localisation is not None and core.localisation.hypotheses == 1
    assert max(errors) <= 0.05


def test_a_scan_of_another_place_is_not_localised(kept: tuple[Path, MappingCore]) -> None:
    core = MappingCore(loop_closure=True, saved=load_saved_map(kept[0]), mode="localize",
                       relocalise_period_s=1.0)
    # The lab is another building. Its corner at (1, 1) looks like several of the room's
    # (most of the scan lands on the room's walls somewhere): the search must refuse to
    # choose, rather than guess.
    lab = room_scans(route_poses([(1.0, 1.0), (2.0, 1.0)], step_m=0.1), map_name="lab")
    with pytest.raises(LocalisationError,
                       match=r"not localised in the kept map: (no pose found|ambiguous)"):
        core.process(lab[0])
    with pytest.raises(LocalisationError, match="next attempt in"):
        core.process(lab[1])
    assert not core.localised and core.localisation_attempts == 1
    with pytest.raises(MapperError, match="not localised"):
        core.saved_map()


def test_map_mode_extends_the_kept_map(kept: tuple[Path, MappingCore], tmp_path: Path) -> None:
    saved = load_saved_map(kept[0])
    core = MappingCore(loop_closure=True, saved=saved, mode="map")
    scans, truth = _later_scans()
    errors = _run(core, scans, truth)
    assert math.sqrt(float(np.mean(np.square(errors)))) <= POSE_ERROR_RMS_M
    more: SavedMap = core.saved_map()
    assert more.keyframe_count > saved.keyframe_count
    # The new keyframes are tied into the kept graph: the anchor edge, and loop closures
    # with kept keyframes found on the way.
    mapper = core.mapper
    assert isinstance(mapper, PoseGraphMapper) and mapper.loaded_keyframes == saved.keyframe_count
    ties = [e for e in more.edges if e.i < saved.keyframe_count <= e.j]
    assert len(ties) >= 2 and mapper.closures().accepted >= 1, (ties, mapper.closures())
    # The kept keyframes are still where they were (the graph only grew around them).
    np.testing.assert_allclose(more.poses[: saved.keyframe_count, :2], saved.poses[:, :2],
                               atol=0.02)
    again = load_saved_map(save_map(more, tmp_path / "room2"))
    assert again.keyframe_count == more.keyframe_count


def test_map_mode_needs_the_pose_graph(kept: tuple[Path, MappingCore]) -> None:
    with pytest.raises(MapperError, match="loop_closure"):
        MappingCore(loop_closure=False, saved=load_saved_map(kept[0]), mode="map")


def test_a_symmetric_hall_is_refused_not_guessed() -> None:
    # The lab hall is an empty 8 m x 6 m rectangle: every scan fits at two poses, mirrored
    # through the centre. The global search must say so instead of picking one.
    from convoy_runtime.tools.bench.relocalise import MOUNT_X_M, ROUTES
    from offboard.localize import MapMatcher
    from offboard.mapping_core import scan_points_xy

    core = MappingCore(loop_closure=True)
    for scan in room_scans(route_poses(ROUTES["lab"], step_m=0.1), map_name="lab"):
        core.process(scan)
    saved = core.saved_map()
    matcher = MapMatcher(saved.map_points_xy(), saved.poses)
    poses = [(1.319, 3.887, 1.946), (2.0, 1.5, 0.3), (6.5, 4.2, -2.0)]
    for truth, scan in zip(poses, room_scans(poses, map_name="lab", seed=4), strict=True):
        loc = matcher.relocalise(scan_points_xy(scan, MOUNT_X_M))
        assert not loc.ok and loc.reason.startswith("ambiguous"), (truth, loc)
        # ... and both poses it hesitated between fit the scan.
        assert loc.score >= 0.6 and loc.runner_up >= loc.score - 0.1


def test_a_kidnapped_leader_is_declared_lost_and_found_again(
        kept: tuple[Path, MappingCore]) -> None:
    core = MappingCore(loop_closure=True, saved=load_saved_map(kept[0]), mode="localize",
                       relocalise_period_s=0.5)
    here = route_poses([(4.0, 3.0), (3.0, 3.5)], step_m=0.05)
    _run(core, room_scans(here, seed=5), here)
    assert core.track_score is not None and core.track_score >= 0.6
    # Carried 2.5 m away while the odometry saw nothing (it reads on from where it was).
    there = [(1.5, 1.2, 0.5)] * 60
    last = here[-1]
    scans = room_scans(there, odom_origin=last, true_origin=there[0], seed=6)
    outcomes: list[float | str] = []
    for scan in scans:
        try:
            r = core.process(scan)
            outcomes.append(math.hypot(r.pose_xyyaw[0] - 1.5, r.pose_xyyaw[1] - 1.2))
        except LocalisationError as exc:
            outcomes.append(str(exc))
    lost = [o for o in outcomes if isinstance(o, str) and o.startswith("lost in the kept map")]
    assert core.times_lost == 1 and len(lost) == 1, outcomes
    # Found again by the global search, and tracked at the new place from then on.
    assert core.localised and core.localisation is not None
    assert isinstance(outcomes[-1], float) and outcomes[-1] < 0.05, outcomes[-5:]
