"""ROS map_server export: the PGM + YAML pair read back with Pillow and PyYAML."""

from __future__ import annotations

import math
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml
from PIL import Image
from typer.testing import CliRunner

from convoy_runtime.cli.main import app
from offboard.grid import GridExport, GridMap
from offboard.ros_map import RosMapError, read_ros_map, write_ros_map
from offboard.service import grid_message
from protocols.codec import encode
from protocols.keys import fleet_key
from tests.conftest import RouterProcess, subprocess_env, zenoh_settings

pytestmark = pytest.mark.timeout(60)

RES = 0.05
ORIGIN = (-1.25, 3.5)


def _grid() -> GridExport:
    # Asymmetric on purpose (7 rows x 11 cols), so a transposed or unflipped image fails.
    data = np.full((7, 11), -1, dtype=np.int8)
    data[0, :] = 0  # the lowest row (smallest y): free
    data[0, 0] = 100  # the lower-left cell: occupied
    data[6, 10] = 100  # the upper-right cell: occupied
    data[3, 4] = 30  # seen, but neither free nor occupied enough: unknown
    data[2, 7] = 65  # exactly the occupied threshold
    data[5, 1] = 25  # exactly the free threshold
    return GridExport(data=data, origin_xy_m=ORIGIN, resolution_m=RES)


def _trinary(data: np.ndarray) -> np.ndarray:
    want = np.full(data.shape, -1, dtype=np.int8)
    want[(data >= 0) & (data <= 25)] = 0
    want[data >= 65] = 100
    return want


def _map_server_load(pixels: np.ndarray, meta: dict[str, object]) -> np.ndarray:
    """What map_server does with the image (trinary mode), as an independent oracle."""
    shade = pixels.astype(np.float64) / 255.0
    occ = shade if meta["negate"] else 1.0 - shade
    out = np.full(pixels.shape, -1, dtype=np.int8)
    out[occ > float(meta["occupied_thresh"])] = 100  # type: ignore[arg-type]
    out[occ < float(meta["free_thresh"])] = 0  # type: ignore[arg-type]
    return out


def test_pillow_reads_the_image_and_map_server_rules_give_back_the_grid(tmp_path: Path) -> None:
    grid = _grid()
    pgm, yml = write_ros_map(grid, tmp_path / "lab")
    assert (pgm.name, yml.name) == ("lab.pgm", "lab.yaml")
    meta = yaml.safe_load(yml.read_text())
    assert meta["image"] == "lab.pgm" and (yml.parent / meta["image"]).exists()
    assert meta["mode"] == "trinary" and meta["negate"] == 0
    assert meta["resolution"] == pytest.approx(RES)
    assert meta["origin"] == pytest.approx([ORIGIN[0], ORIGIN[1], 0.0])
    assert 0.0 < meta["free_thresh"] < meta["occupied_thresh"] <= 1.0
    with Image.open(pgm) as img:
        assert img.format == "PPM" and img.mode == "L"  # Pillow's name for the PGM family
        assert img.size == (11, 7)  # width, height
        pixels = np.asarray(img)
    # PGM rows run top to bottom: the image's first row is the grid's last (highest y).
    loaded = _map_server_load(pixels, meta)[::-1]
    np.testing.assert_array_equal(loaded, _trinary(grid.data))
    assert pixels[6, 0] == 0 and pixels[0, 10] == 0  # lower-left and upper-right: black
    assert pixels[3, 4] == 205  # unknown grey


def test_origin_is_the_lower_left_corner_of_the_lower_left_pixel(tmp_path: Path) -> None:
    # A grid built from a scan: a wall at x = 2.025 m (mid-cell) seen from the origin.
    grid = GridMap(resolution_m=RES, initial_size_m=6.0, center_xy_m=(0.7, -0.3))
    angles = np.linspace(-0.3, 0.3, 61)
    ranges = 2.025 / np.cos(angles)
    for _ in range(5):
        grid.integrate_ranges((0.0, 0.0, 0.0), ranges, angles, max_range_m=5.0)
    _, yml = write_ros_map(grid.export(), tmp_path / "wall.yaml")
    meta = yaml.safe_load(yml.read_text())
    with Image.open(yml.parent / meta["image"]) as img:
        pixels = np.asarray(img)
    height = pixels.shape[0]
    ox, oy, _ = meta["origin"]
    res = meta["resolution"]

    def pixel_at(x: float, y: float) -> int:
        col = math.floor((x - ox) / res)
        row = height - 1 - math.floor((y - oy) / res)  # map_server: row 0 is the top
        return int(pixels[row, col])

    assert pixel_at(2.025, 0.0) == 0  # the wall
    assert pixel_at(2.025, 0.5) == 0
    assert pixel_at(2.025 + RES, 0.0) == 205  # behind it: never seen
    assert pixel_at(1.0, 0.0) == 254  # the free space in front of it
    assert pixel_at(-1.5, 1.5) == 205  # never seen


def test_own_reader_round_trip_and_wire_message(tmp_path: Path) -> None:
    grid = _grid()
    _, yml = write_ros_map(grid_message(grid), tmp_path / "m.yml")
    back = read_ros_map(yml)
    np.testing.assert_array_equal(back.data, _trinary(grid.data))
    assert back.origin_xy_m == pytest.approx(ORIGIN) and back.resolution_m == pytest.approx(RES)


def test_bad_input_is_named(tmp_path: Path) -> None:
    empty = GridExport(data=np.zeros((0, 3), np.int8), origin_xy_m=(0, 0), resolution_m=RES)
    with pytest.raises(RosMapError, match="non-empty"):
        write_ros_map(empty, tmp_path / "e")
    with pytest.raises(RosMapError, match="free_percent"):
        write_ros_map(_grid(), tmp_path / "t", free_percent=70)
    nan = GridExport(data=np.zeros((2, 2), np.int8), origin_xy_m=(math.nan, 0.0),
                     resolution_m=RES)
    with pytest.raises(RosMapError, match="finite"):
        write_ros_map(nan, tmp_path / "n")
    (tmp_path / "p.pgm").write_bytes(b"P2\n2 2\n255\n0 0 0 0\n")
    (tmp_path / "p.yaml").write_text("image: p.pgm\nresolution: 0.05\norigin: [0, 0, 0]\n")
    with pytest.raises(RosMapError, match="binary PGM"):
        read_ros_map(tmp_path / "p.yaml")
    (tmp_path / "q.yaml").write_text("image: p.pgm\nresolution: 0.05\n")
    with pytest.raises(RosMapError, match="missing origin"):
        read_ros_map(tmp_path / "q.yaml")


def test_cli_exports_the_last_grid_of_a_recording(tmp_path: Path) -> None:
    from convoy_runtime.tools.operator.record import McapRecorder

    first = GridExport(data=np.zeros((4, 4), np.int8), origin_xy_m=(0.0, 0.0), resolution_m=RES)
    last = _grid()
    rec = McapRecorder(tmp_path / "run.mcap", fleet="lab")
    now = time.time_ns()
    rec.add(fleet_key("lab", "map"), encode(grid_message(first)), now)
    rec.add(fleet_key("lab", "map"), encode(grid_message(last, seq=1)), now + 1)
    rec.close()
    runner = CliRunner()
    out = tmp_path / "maps" / "lab"
    result = runner.invoke(app, ["map", "export", str(out), "--format", "ros",
                                 "--from", str(tmp_path / "run.mcap")])
    assert result.exit_code == 0, result.output
    assert "11x7 cells" in result.output
    np.testing.assert_array_equal(read_ros_map(out.with_suffix(".yaml")).data,
                                  _trinary(last.data))
    bad = runner.invoke(app, ["map", "export", str(out), "--format", "nav9"])
    assert bad.exit_code == 2 and "unknown --format 'nav9'" in bad.output
    empty = McapRecorder(tmp_path / "empty.mcap", fleet="lab")
    empty.close()
    none = runner.invoke(app, ["map", "export", str(out), "--from",
                               str(tmp_path / "empty.mcap")])
    assert none.exit_code == 3 and "holds no occupancy grid" in none.output


@pytest.mark.integration
def test_cli_exports_the_grid_the_offboard_service_serves(
    router: RouterProcess, tmp_path: Path
) -> None:
    from convoy_runtime.engine.bus.zenoh_bus import ZenohBus

    grid = _grid()
    bus = ZenohBus(zenoh_settings(router), node_id="offboard")
    served = bus.serve(fleet_key("lab", "map"),
                       lambda key, params: [(fleet_key("lab", "map"), grid_message(grid))])
    try:
        out = tmp_path / "live"
        proc = subprocess.run(
            [sys.executable, "-m", "convoy_runtime.cli.main", "map", "export", str(out),
             "--format", "ros", "--connect", router.endpoint, "--fleet", "lab"],
            capture_output=True, text=True, timeout=60, env=subprocess_env(), check=False,
            stdin=subprocess.DEVNULL,
        )
        assert proc.returncode == 0, proc.stderr
        np.testing.assert_array_equal(read_ros_map(out.with_suffix(".yaml")).data,
                                      _trinary(grid.data))
        # Nobody serves fleet "other": the error names the key and what to start.
        none = subprocess.run(
            [sys.executable, "-m", "convoy_runtime.cli.main", "map", "export", str(out),
             "--connect", router.endpoint, "--fleet", "other", "--timeout", "0.5"],
            capture_output=True, text=True, timeout=60, env=subprocess_env(), check=False,
            stdin=subprocess.DEVNULL,
        )
        assert none.returncode == 3 and "convoy offboard" in none.stderr, none.stderr
    finally:
        served.close()
        bus.close()
