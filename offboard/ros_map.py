"""ROS map_server files: an occupancy grid as a PGM image plus its YAML description.

The pair is what ROS 1 ``map_server`` and ROS 2 Nav2's ``nav2_map_server`` load unchanged::

    image: map.pgm           # relative to the YAML file
    mode: trinary
    resolution: 0.05         # metres per pixel
    origin: [x, y, 0.0]      # pose of the lower-left pixel's lower-left corner, map frame
    negate: 0
    occupied_thresh: 0.65
    free_thresh: 0.196

The image is binary PGM (``P5``, 8 bit), rows from top (highest y) to bottom, so the
grid's row 0 (lowest y) is the image's last row. Pixels are the three greys ROS's
``map_saver`` writes in trinary mode: 0 (black) occupied, 254 (white) free, 205 unknown.
A loader turns a pixel ``p`` into the occupancy ``occ = (255 - p) / 255`` (with ``negate: 0``)
and calls a cell occupied when ``occ > occupied_thresh``, free when ``occ < free_thresh``,
else unknown. 205 gives ``occ = 0.19608``, so ``free_thresh`` is written as 0.196 (as
``map_saver`` does): unknown cells read back unknown, not free.

Which of this project's cells are free or occupied is decided when writing, from the
grid's int8 occupancy (0..100, -1 unknown): at or above ``occupied_percent`` occupied, at or
below ``free_percent`` free, anything between (seen, but not often enough to be sure) unknown.
"""

from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from offboard.grid import GridExport
from protocols.errors import ConvoyError
from protocols.messages import OccupancyGrid

__all__ = [
    "FREE_PIXEL",
    "OCCUPIED_PIXEL",
    "UNKNOWN_PIXEL",
    "RosMapError",
    "as_grid_export",
    "grid_to_pixels",
    "read_ros_map",
    "write_ros_map",
]

OCCUPIED_PIXEL = 0
FREE_PIXEL = 254
UNKNOWN_PIXEL = 205

#: Thresholds written into the YAML: they read the three greys back exactly.
YAML_OCCUPIED_THRESH = 0.65
YAML_FREE_THRESH = 0.196


class RosMapError(ConvoyError):
    """A map_server file pair cannot be written or read (bad grid, bad YAML, bad PGM)."""


def as_grid_export(grid: GridExport | OccupancyGrid) -> GridExport:
    """The grid export of a wire :class:`~protocols.messages.OccupancyGrid` (or ``grid``)."""
    if isinstance(grid, GridExport):
        return grid
    cells = np.frombuffer(grid.cells, dtype=np.int8)
    if cells.size != grid.width * grid.height:
        raise RosMapError(
            f"grid message has {cells.size} cells for {grid.width}x{grid.height}"
        )
    return GridExport(
        data=cells.reshape(grid.height, grid.width).copy(),
        origin_xy_m=(grid.origin_x_m, grid.origin_y_m),
        resolution_m=grid.resolution_m,
    )


def grid_to_pixels(
    export: GridExport, *, occupied_percent: int = 65, free_percent: int = 25
) -> NDArray[np.uint8]:
    """The trinary map_server image of ``export``: ``(rows, cols)`` uint8, row 0 at the top."""
    if not 0 <= free_percent < occupied_percent <= 100:
        raise RosMapError(
            f"need 0 <= free_percent < occupied_percent <= 100, got {free_percent} and "
            f"{occupied_percent}"
        )
    data = np.asarray(export.data)
    if data.ndim != 2 or data.size == 0:
        raise RosMapError(f"the grid must be a non-empty 2-D array, got shape {data.shape}")
    pixels = np.full(data.shape, UNKNOWN_PIXEL, dtype=np.uint8)
    known = data >= 0
    pixels[known & (data <= free_percent)] = FREE_PIXEL
    pixels[known & (data >= occupied_percent)] = OCCUPIED_PIXEL
    return np.ascontiguousarray(pixels[::-1])


def write_ros_map(
    grid: GridExport | OccupancyGrid,
    yaml_path: str | Path,
    *,
    occupied_percent: int = 65,
    free_percent: int = 25,
) -> tuple[Path, Path]:
    """Write ``export`` as ``<stem>.pgm`` and ``<stem>.yaml`` (map_server format).

    Args:
        grid: the grid (int8 occupancy, origin, resolution), or its wire message.
        yaml_path: the YAML file to write; the image goes next to it with the suffix ``.pgm``
            (a path without a ``.yaml``/``.yml`` suffix gets ``.yaml`` added).
        occupied_percent, free_percent: how the grid's 0..100 cells are classified.

    Returns ``(pgm_path, yaml_path)``.

    Raises:
        RosMapError: empty grid, non-finite origin or resolution, bad thresholds, or a file
            that cannot be written.
    """
    export = as_grid_export(grid)
    yaml_path = Path(yaml_path)
    if yaml_path.suffix not in (".yaml", ".yml"):
        yaml_path = yaml_path.with_name(yaml_path.name + ".yaml")
    pgm_path = yaml_path.with_suffix(".pgm")
    ox, oy = (float(v) for v in export.origin_xy_m)
    res = float(export.resolution_m)
    if not (math.isfinite(ox) and math.isfinite(oy) and math.isfinite(res) and res > 0.0):
        raise RosMapError(f"origin {export.origin_xy_m} and resolution {res} must be finite")
    pixels = grid_to_pixels(export, occupied_percent=occupied_percent, free_percent=free_percent)
    rows, cols = pixels.shape
    header = f"P5\n# convoy-runtime occupancy grid, {res} m/pixel\n{cols} {rows}\n255\n"
    text = (
        f"image: {pgm_path.name}\n"
        "mode: trinary\n"
        # Rounded to 1e-9 m: a float32 0.05 off the wire is written as 0.05.
        f"resolution: {round(res, 9)!r}\n"
        f"origin: [{round(ox, 9)!r}, {round(oy, 9)!r}, 0.0]\n"
        "negate: 0\n"
        f"occupied_thresh: {YAML_OCCUPIED_THRESH}\n"
        f"free_thresh: {YAML_FREE_THRESH}\n"
    )
    try:
        yaml_path.parent.mkdir(parents=True, exist_ok=True)
        pgm_path.write_bytes(header.encode("ascii") + pixels.tobytes())
        yaml_path.write_text(text)
    except OSError as exc:
        raise RosMapError(f"cannot write the map to {yaml_path.parent}: {exc}") from exc
    return pgm_path, yaml_path


def _read_pgm(path: Path) -> NDArray[np.uint8]:
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise RosMapError(f"cannot read {path}: {exc}") from exc
    # Header: magic, width, height, maxval, separated by whitespace; '#' comments allowed.
    tokens: list[bytes] = []
    pos = 0
    token_re = re.compile(rb"\s*(?:#[^\n]*\n\s*)*(\S+)")
    while len(tokens) < 4:
        m = token_re.match(raw, pos)
        if m is None:
            raise RosMapError(f"{path}: truncated PGM header")
        tokens.append(m.group(1))
        pos = m.end()
    if tokens[0] != b"P5":
        raise RosMapError(f"{path}: not a binary PGM (magic {tokens[0]!r}, want b'P5')")
    try:
        cols, rows, maxval = (int(t) for t in tokens[1:])
    except ValueError as exc:
        raise RosMapError(f"{path}: bad PGM header {tokens!r}") from exc
    if maxval != 255 or rows <= 0 or cols <= 0:
        raise RosMapError(f"{path}: need an 8-bit PGM, got {cols}x{rows} maxval {maxval}")
    body = raw[pos + 1 : pos + 1 + rows * cols]
    if len(body) != rows * cols:
        raise RosMapError(f"{path}: {len(body)} pixel bytes, want {rows * cols}")
    return np.frombuffer(body, dtype=np.uint8).reshape(rows, cols)


def _parse_yaml(path: Path) -> dict[str, str]:
    try:
        lines = path.read_text().splitlines()
    except OSError as exc:
        raise RosMapError(f"cannot read {path}: {exc}") from exc
    out: dict[str, str] = {}
    for line in lines:
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        key, sep, value = line.partition(":")
        if not sep:
            raise RosMapError(f"{path}: not a 'key: value' line: {line!r}")
        out[key.strip()] = value.strip()
    return out


def read_ros_map(yaml_path: str | Path) -> GridExport:
    """Load a trinary map_server pair back into a grid: -1 unknown, 0 free, 100 occupied.

    Honours ``negate`` and the file's thresholds (as map_server does). A rotated origin
    (yaw not 0) is refused: this project's grids are axis aligned.

    Raises:
        RosMapError: missing fields, a mode other than trinary, or an unreadable image.
    """
    yaml_path = Path(yaml_path)
    fields = _parse_yaml(yaml_path)
    missing = [k for k in ("image", "resolution", "origin") if k not in fields]
    if missing:
        raise RosMapError(f"{yaml_path}: missing {', '.join(missing)}")
    mode = fields.get("mode", "trinary")
    if mode != "trinary":
        raise RosMapError(f"{yaml_path}: mode {mode!r} is not supported (only trinary)")
    try:
        res = float(fields["resolution"])
        origin = [float(v) for v in fields["origin"].strip("[]").split(",")]
        negate = int(fields.get("negate", "0"))
        occ_th = float(fields.get("occupied_thresh", "0.65"))
        free_th = float(fields.get("free_thresh", "0.196"))
    except ValueError as exc:
        raise RosMapError(f"{yaml_path}: bad number: {exc}") from exc
    if len(origin) != 3 or abs(origin[2]) > 1e-9:
        raise RosMapError(f"{yaml_path}: origin must be [x, y, 0], got {origin}")
    image = fields["image"].strip("'\"")
    pixels = _read_pgm(yaml_path.parent / image)
    shade = pixels.astype(np.float64) / 255.0
    occ = shade if negate else 1.0 - shade
    data = np.full(pixels.shape, -1, dtype=np.int8)
    data[occ > occ_th] = 100
    data[occ < free_th] = 0
    return GridExport(
        data=np.ascontiguousarray(data[::-1]), origin_xy_m=(origin[0], origin[1]),
        resolution_m=res,
    )
