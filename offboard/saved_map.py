"""A kept map: the pose graph, its keyframes and the occupancy grid, as files in one folder.

``convoy map save NAME`` asks the offboard service to write one; ``[offboard] map = PATH``
loads it (docs/mapping.md, "Maps that are kept"). The folder holds::

    manifest.json    format "convoy-map", version, frame, units, counts, what wrote it
    graph.npz        keyframe poses (optimised, map frame), travel, edges (Pose2 factors)
    keyframes.npz    each keyframe's points (robot frame) and its raw scan (for rebuilds)
    map.pgm          the occupancy grid, ROS map_server trinary image (offboard.ros_map)
    map.yaml         its map_server description (resolution, origin)

Every length is in metres and every angle in radians; poses are ``(x, y, yaw)`` of the
robot's wheel axle in the map frame (the frame the mapper's first scan defined: the leader's
odometry frame of the run that built the map). Arrays are stored little-endian with
``numpy.savez_compressed``, no pickled objects. :func:`load_saved_map` checks everything it
reads and raises :class:`SavedMapError` naming the file and the problem.

The module is pure I/O on numpy arrays; :class:`offboard.service.MappingCore` makes a
:class:`SavedMap` from its mapper and loads one into it.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import tempfile
import zipfile
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from offboard.grid import GridExport
from offboard.pose_graph import Edge, EdgeKind
from offboard.ros_map import RosMapError, read_ros_map, write_ros_map
from protocols.errors import ConvoyError

__all__ = [
    "FORMAT",
    "FORMAT_VERSION",
    "KeyframeScan",
    "SavedMap",
    "SavedMapError",
    "load_saved_map",
    "save_map",
]

FORMAT = "convoy-map"
FORMAT_VERSION = 1
MANIFEST = "manifest.json"
GRAPH = "graph.npz"
KEYFRAMES = "keyframes.npz"
GRID_YAML = "map.yaml"

FloatArray = NDArray[np.float64]


class SavedMapError(ConvoyError):
    """A kept map cannot be written or read: the message names the file and the problem."""


@dataclass(frozen=True, slots=True)
class KeyframeScan:
    """A keyframe's raw scan, as the grid is rebuilt from it (ranges ≤ 0: no return)."""

    ranges_m: NDArray[np.float32]
    angle_min_rad: float
    angle_increment_rad: float
    range_min_m: float
    range_max_m: float
    mount_x_m: float
    """The scanner ahead of the axle: the grid traces from there."""

    def angles_rad(self) -> FloatArray:
        """The beams' angles in the scanner's frame."""
        return np.asarray(self.angle_min_rad + self.angle_increment_rad
                          * np.arange(len(self.ranges_m)), dtype=np.float64)


@dataclass(frozen=True)
class SavedMap:
    """Everything a kept map holds (see the module docstring for the files).

    Attributes:
        poses: ``(K, 3)`` optimised keyframe poses, map frame.
        travel_m: ``(K,)`` distance travelled when each keyframe was taken.
        points_xy: K arrays ``(n_k, 2)`` float32, each keyframe's scan points, its own frame
            (the axle's; the scanner's mount already added).
        edges: the graph's Pose2 factors between keyframes.
        scans: the K raw scans (the grid is rebuilt from them after a loop closure).
        grid: the occupancy grid (int8: -1 unknown, 0 free, 100 occupied after a reload).
        info: the manifest's free-form fields (``created``, ``mapper``, ``source``).
    """

    poses: FloatArray
    travel_m: FloatArray
    points_xy: list[NDArray[np.float32]]
    edges: list[Edge]
    scans: list[KeyframeScan]
    grid: GridExport
    info: dict[str, Any]

    @property
    def keyframe_count(self) -> int:
        """K."""
        return len(self.poses)

    def map_points_xy(self) -> FloatArray:
        """Every keyframe's points on its pose, ``(N, 2)`` map frame."""
        chunks = []
        for pose, pts in zip(self.poses, self.points_xy, strict=True):
            if not len(pts):
                continue
            p = pts.astype(np.float64)
            c, s = math.cos(pose[2]), math.sin(pose[2])
            chunks.append(np.column_stack([pose[0] + c * p[:, 0] - s * p[:, 1],
                                           pose[1] + s * p[:, 0] + c * p[:, 1]]))
        return np.vstack(chunks) if chunks else np.zeros((0, 2))


def _offsets(lengths: list[int]) -> NDArray[np.int64]:
    return np.concatenate([[0], np.cumsum(np.asarray(lengths, dtype=np.int64))]).astype(np.int64)


def save_map(saved: SavedMap, folder: str | Path, *, overwrite: bool = False) -> Path:
    """Write ``saved`` into ``folder`` (created; written beside it, then moved into place, so
    a failed save leaves no half-written map). Returns the folder.

    Raises:
        SavedMapError: ``folder`` exists and is not empty (without ``overwrite``), the map
            is empty or inconsistent, or a file cannot be written.
    """
    folder = Path(folder)
    k = saved.keyframe_count
    if k == 0:
        raise SavedMapError(f"{folder}: nothing to save, the map has no keyframes yet")
    if not (len(saved.travel_m) == len(saved.points_xy) == len(saved.scans) == k):
        raise SavedMapError(f"{folder}: {k} poses but {len(saved.travel_m)} travels, "
                            f"{len(saved.points_xy)} point sets, {len(saved.scans)} scans")
    if folder.exists() and (not folder.is_dir() or any(folder.iterdir())) and not overwrite:
        raise SavedMapError(f"{folder} exists and is not an empty folder (overwrite it "
                            "explicitly, or choose another name)")
    edges = saved.edges
    manifest = {
        "format": FORMAT,
        "version": FORMAT_VERSION,
        "created": datetime.now(UTC).isoformat(timespec="seconds"),
        "frame": "map",
        "units": {"length": "m", "angle": "rad"},
        "keyframes": k,
        "edges": len(edges),
        "points": int(sum(len(p) for p in saved.points_xy)),
        "resolution_m": float(saved.grid.resolution_m),
        "files": {"graph": GRAPH, "keyframes": KEYFRAMES, "grid": GRID_YAML},
        **{key: value for key, value in saved.info.items() if key not in ("format", "version")},
    }
    try:
        folder.parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{folder.name}-", dir=folder.parent))
    except OSError as exc:
        raise SavedMapError(f"cannot create {folder}: {exc}") from exc
    try:
        np.savez_compressed(
            tmp / GRAPH,
            poses=np.asarray(saved.poses, dtype="<f8").reshape(k, 3),
            travel_m=np.asarray(saved.travel_m, dtype="<f8"),
            edge_ij=np.asarray([(e.i, e.j) for e in edges], dtype="<i8").reshape(-1, 2),
            edge_rel=np.asarray([e.rel for e in edges], dtype="<f8").reshape(-1, 3),
            edge_sigma=np.asarray([e.sigmas for e in edges], dtype="<f8").reshape(-1, 3),
            edge_kind=np.asarray([int(e.kind) for e in edges], dtype="<i1"),
        )
        scans = saved.scans
        np.savez_compressed(
            tmp / KEYFRAMES,
            points_xy=(np.vstack(saved.points_xy).astype("<f4") if saved.points_xy
                       else np.zeros((0, 2), "<f4")).reshape(-1, 2),
            point_offsets=_offsets([len(p) for p in saved.points_xy]),
            scan_ranges_m=np.concatenate([s.ranges_m for s in scans]).astype("<f4"),
            scan_offsets=_offsets([len(s.ranges_m) for s in scans]),
            scan_geometry=np.asarray([(s.angle_min_rad, s.angle_increment_rad, s.range_min_m,
                                       s.range_max_m, s.mount_x_m) for s in scans],
                                     dtype="<f8").reshape(-1, 5),
        )
        write_ros_map(saved.grid, tmp / GRID_YAML)
        (tmp / MANIFEST).write_text(json.dumps(manifest, indent=2) + "\n")
        if folder.exists():
            shutil.rmtree(folder) if folder.is_dir() else folder.unlink()
        os.replace(tmp, folder)
    except (OSError, RosMapError) as exc:
        shutil.rmtree(tmp, ignore_errors=True)
        raise SavedMapError(f"cannot write the map to {folder}: {exc}") from exc
    return folder


def _read_npz(path: Path, wanted: dict[str, tuple[str, int | None]]) -> dict[str, np.ndarray]:
    """The arrays ``wanted`` (name → (dtype kind, columns or None for 1-D)) of ``path``."""
    if not path.is_file():
        raise SavedMapError(f"{path}: missing")
    try:
        with np.load(path, allow_pickle=False) as npz:
            arrays = {name: npz[name] for name in npz.files}
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as exc:
        raise SavedMapError(f"{path}: not a readable .npz file ({exc})") from exc
    out: dict[str, np.ndarray] = {}
    for name, (kind, cols) in wanted.items():
        if name not in arrays:
            raise SavedMapError(f"{path}: array {name!r} missing (has {sorted(arrays)})")
        a = arrays[name]
        shape_ok = a.ndim == 1 if cols is None else (a.ndim == 2 and a.shape[1] == cols)
        if a.dtype.kind != kind or not shape_ok:
            want = "(N,)" if cols is None else f"(N, {cols})"
            raise SavedMapError(f"{path}: array {name!r} is {a.dtype} {a.shape}, want "
                                f"{'float' if kind == 'f' else 'integer'} {want}")
        if kind == "f" and not np.all(np.isfinite(a)):
            raise SavedMapError(f"{path}: array {name!r} holds non-finite values")
        out[name] = a
    return out


def _split(path: Path, name: str, flat: np.ndarray, offsets: np.ndarray, k: int
           ) -> list[np.ndarray]:
    if (len(offsets) != k + 1 or offsets[0] != 0 or offsets[-1] != len(flat)
            or np.any(np.diff(offsets) < 0)):
        raise SavedMapError(f"{path}: {name} offsets do not cut {len(flat)} rows into {k} "
                            "keyframes")
    return [flat[offsets[i]:offsets[i + 1]] for i in range(k)]


def load_saved_map(folder: str | Path) -> SavedMap:
    """Read a kept map written by :func:`save_map`.

    Raises:
        SavedMapError: the folder or a file is missing, unreadable, of another format or
            version, or inconsistent (counts, shapes, non-finite numbers, edges naming
            keyframes that do not exist); the message names the file.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise SavedMapError(f"{folder}: no such map folder")
    manifest_path = folder / MANIFEST
    if not manifest_path.is_file():
        raise SavedMapError(f"{manifest_path}: missing (not a map folder written by "
                            "`convoy map save`)")
    try:
        manifest = json.loads(manifest_path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise SavedMapError(f"{manifest_path}: not readable JSON ({exc})") from exc
    if not isinstance(manifest, dict) or manifest.get("format") != FORMAT:
        got = manifest.get("format") if isinstance(manifest, dict) else manifest
        raise SavedMapError(f"{manifest_path}: format {got!r}, want {FORMAT!r}")
    version = manifest.get("version")
    if version != FORMAT_VERSION:
        raise SavedMapError(f"{manifest_path}: version {version!r}; this convoy-runtime reads "
                            f"version {FORMAT_VERSION} only")
    k = manifest.get("keyframes")
    if not isinstance(k, int) or k < 1:
        raise SavedMapError(f"{manifest_path}: 'keyframes' must be a positive integer, "
                            f"got {k!r}")
    gpath, kpath = folder / GRAPH, folder / KEYFRAMES
    g = _read_npz(gpath, {"poses": ("f", 3), "travel_m": ("f", None), "edge_ij": ("i", 2),
                          "edge_rel": ("f", 3), "edge_sigma": ("f", 3),
                          "edge_kind": ("i", None)})
    if len(g["poses"]) != k or len(g["travel_m"]) != k:
        raise SavedMapError(f"{gpath}: {len(g['poses'])} poses and {len(g['travel_m'])} "
                            f"travels; the manifest says {k} keyframes")
    e = len(g["edge_ij"])
    if not len(g["edge_rel"]) == len(g["edge_sigma"]) == len(g["edge_kind"]) == e:
        raise SavedMapError(f"{gpath}: edge arrays of different lengths")
    if e and (g["edge_ij"].min() < 0 or g["edge_ij"].max() >= k):
        raise SavedMapError(f"{gpath}: an edge names a keyframe outside 0..{k - 1}")
    if np.any(g["edge_sigma"] <= 0.0):
        raise SavedMapError(f"{gpath}: edge sigmas must be positive")
    kinds = {int(v) for v in EdgeKind}
    if any(int(v) not in kinds for v in g["edge_kind"]):
        raise SavedMapError(f"{gpath}: unknown edge kind (known: {sorted(kinds)})")
    kf = _read_npz(kpath, {"points_xy": ("f", 2), "point_offsets": ("i", None),
                           "scan_ranges_m": ("f", None), "scan_offsets": ("i", None),
                           "scan_geometry": ("f", 5)})
    points = _split(kpath, "point", kf["points_xy"].astype(np.float32), kf["point_offsets"], k)
    ranges = _split(kpath, "scan", kf["scan_ranges_m"].astype(np.float32), kf["scan_offsets"],
                    k)
    if len(kf["scan_geometry"]) != k:
        raise SavedMapError(f"{kpath}: {len(kf['scan_geometry'])} scan geometries for {k} "
                            "keyframes")
    scans = [KeyframeScan(r, *(float(v) for v in geo))
             for r, geo in zip(ranges, kf["scan_geometry"], strict=True)]
    try:
        grid = read_ros_map(folder / GRID_YAML)
    except RosMapError as exc:
        raise SavedMapError(f"{folder / GRID_YAML}: {exc}") from exc
    edges = [Edge(int(ij[0]), int(ij[1]), rel.astype(np.float64), sig.astype(np.float64),
                  EdgeKind(int(kind)))
             for ij, rel, sig, kind in zip(g["edge_ij"], g["edge_rel"], g["edge_sigma"],
                                           g["edge_kind"], strict=True)]
    info = {key: manifest[key] for key in ("created", "mapper", "source") if key in manifest}
    return SavedMap(poses=g["poses"].astype(np.float64), travel_m=g["travel_m"].astype(
        np.float64), points_xy=points, edges=edges, scans=scans, grid=grid, info=info)
