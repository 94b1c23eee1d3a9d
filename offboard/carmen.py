"""Reader for CARMEN text logs (plain or gzip): ``FLASER`` scans with their reference poses.

One message a line, fields separated by spaces::

    PARAM name value host timestamp
    ODOM x y theta tv rv accel ipc_timestamp ipc_hostname logger_timestamp
    FLASER n r_1 ... r_n x y theta odom_x odom_y odom_theta ipc_timestamp ipc_hostname logger_ts

Beams are spread evenly over 180°, the first at -90° (right); see :func:`beam_angles_rad` for
the spacing. Readings at or above
``no_return_range_m`` (~80 m in CARMEN logs) mean "no return": they are flagged, not obstacles.
Other message types (``NEFF``, ``SYNC``, ``RLASER``, ``TRUEPOS``, ...) are skipped silently.
"""

from __future__ import annotations

import gzip
import math
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO

from protocols.errors import ConvoyError

__all__ = [
    "CarmenFormatError",
    "CarmenOdom",
    "CarmenReader",
    "CarmenScan",
    "read_scans",
]

#: CARMEN's laser drivers report a missing echo as a reading of about 80 m (81.91, 80.99, ...).
DEFAULT_NO_RETURN_RANGE_M = 79.0

# FLASER fields after the n ranges: x y theta odom_x odom_y odom_theta ipc_ts host logger_ts.
_FLASER_TRAILER_FIELDS = 9
_ODOM_FIELDS = 9
_MAX_BEAMS = 100_000


class CarmenFormatError(ConvoyError):
    """A line of a CARMEN log is malformed.

    Attributes:
        line_no: 1-based line number in the log.
        path: the log's path (or ``"<stream>"``).
    """

    def __init__(self, message: str, *, path: str, line_no: int) -> None:
        super().__init__(f"{path}:{line_no}: {message}")
        self.path = path
        self.line_no = line_no


@dataclass(frozen=True, slots=True)
class CarmenScan:
    """One ``FLASER`` message.

    Attributes:
        stamp_s: the logger timestamp (seconds; falls back to the IPC timestamp).
        ranges_m: one range per beam, metres, as logged.
        angles_rad: beam bearings in the laser frame, -π/2 .. +π/2 evenly.
        no_return: per beam, True where the reading means "no echo" (at or above the cut-off).
        pose_xyyaw: the laser pose logged with the scan (x_m, y_m, yaw_rad).
        odom_xyyaw: the odometry pose logged with the scan (x_m, y_m, yaw_rad).
        line_no: 1-based line number of the message in the log.
    """

    stamp_s: float
    ranges_m: tuple[float, ...]
    angles_rad: tuple[float, ...]
    no_return: tuple[bool, ...]
    pose_xyyaw: tuple[float, float, float]
    odom_xyyaw: tuple[float, float, float]
    line_no: int


@dataclass(frozen=True, slots=True)
class CarmenOdom:
    """One ``ODOM`` message: pose (x_m, y_m, yaw_rad), velocities (m/s, rad/s), stamp (s)."""

    stamp_s: float
    pose_xyyaw: tuple[float, float, float]
    v_mps: float
    w_radps: float
    line_no: int


def beam_angles_rad(
    n_beams: int, *, fov_rad: float = math.pi, endpoints: bool | None = None
) -> tuple[float, ...]:
    """Bearings (radians) of ``n_beams`` beams over ``fov_rad``, the first at ``-fov_rad / 2``.

    With ``endpoints`` the step is ``fov_rad / (n_beams - 1)`` and the last beam is at
    ``+fov_rad / 2``; without, the beams are ``fov_rad / n_beams`` apart and the last is one
    step short of ``+fov_rad / 2``. ``None`` (the default) decides by the count: an odd count
    has a beam at each end and one straight ahead (a SICK LMS over 180°: 181 beams at 1°,
    361 at 0.5°), an even count is one of those with its last beam dropped (180 at 1°, 360 at
    0.5°). Registered against their neighbours on the reference poses, the shared logs' scans
    fit better so (orebro, 181 beams: median correction 1.93 → 1.58 cm and 0.0035 → 0.0024
    rad; on the Intel log, 180 beams, the endpoint spacing leaves the mapper with 2.2 m of
    final drift against 0.12 m).
    """
    if n_beams == 1:
        return (0.0,)
    if endpoints is None:
        endpoints = n_beams % 2 == 1
    step = fov_rad / (n_beams - 1) if endpoints else fov_rad / n_beams
    return tuple(-fov_rad / 2 + i * step for i in range(n_beams))


@dataclass
class CarmenReader:
    """Iterates the messages of a CARMEN log.

    Args:
        path: a ``.log`` or ``.log.gz`` file.
        skip_malformed: if True, malformed lines are counted in :attr:`malformed_lines` (and
            their numbers kept in :attr:`malformed_line_nos`, first 100) and skipped; if False,
            the first malformed line raises :class:`CarmenFormatError`.
        no_return_range_m: readings at or above this range are flagged as no-return.
        fov_rad: the field of view the beams span, radians.
        endpoints: beam spacing convention, see :func:`beam_angles_rad`.
    """

    path: Path | str
    skip_malformed: bool = False
    no_return_range_m: float = DEFAULT_NO_RETURN_RANGE_M
    fov_rad: float = math.pi
    endpoints: bool | None = None
    malformed_lines: int = 0
    malformed_line_nos: list[int] = field(default_factory=list)
    params: dict[str, str] = field(default_factory=dict)
    _angle_cache: dict[int, tuple[float, ...]] = field(default_factory=dict, repr=False)

    def _open(self) -> IO[str]:
        path = Path(self.path)
        try:
            with path.open("rb") as probe:
                magic = probe.read(2)
            if magic == b"\x1f\x8b":
                return gzip.open(path, "rt", encoding="utf-8", errors="replace")
            return path.open("rt", encoding="utf-8", errors="replace")
        except OSError as exc:
            raise CarmenFormatError(f"cannot open log: {exc}", path=str(path), line_no=0) from exc

    def messages(self) -> Iterator[CarmenScan | CarmenOdom]:
        """Yield every ``FLASER`` and ``ODOM`` message in file order (``PARAM`` fills params)."""
        line_no = 0
        with self._open() as stream:
            try:
                for line_no, line in enumerate(stream, start=1):
                    try:
                        msg = self._parse_line(line, line_no)
                    except CarmenFormatError:
                        if not self.skip_malformed:
                            raise
                        self.malformed_lines += 1
                        if len(self.malformed_line_nos) < 100:
                            self.malformed_line_nos.append(line_no)
                        continue
                    if msg is not None:
                        yield msg
            except (OSError, EOFError) as exc:
                # A truncated gzip member surfaces here, not at open time.
                raise CarmenFormatError(
                    f"read failed: {exc}", path=str(self.path), line_no=line_no + 1
                ) from exc

    def scans(self) -> Iterator[CarmenScan]:
        """Yield only the ``FLASER`` scans, in file order."""
        for msg in self.messages():
            if isinstance(msg, CarmenScan):
                yield msg

    def _fail(self, message: str, line_no: int) -> CarmenFormatError:
        return CarmenFormatError(message, path=str(self.path), line_no=line_no)

    def _parse_line(self, line: str, line_no: int) -> CarmenScan | CarmenOdom | None:
        fields = line.split()
        if not fields or fields[0].startswith("#"):
            return None
        kind = fields[0]
        if kind == "FLASER":
            return self._parse_flaser(fields, line_no)
        if kind == "ODOM":
            return self._parse_odom(fields, line_no)
        if kind == "PARAM":
            if len(fields) < 3:
                raise self._fail("PARAM needs a name and a value", line_no)
            self.params[fields[1]] = fields[2]
        return None

    def _floats(self, fields: list[str], line_no: int, what: str) -> list[float]:
        try:
            values = [float(f) for f in fields]
        except ValueError as exc:
            raise self._fail(f"{what}: not a number ({exc})", line_no) from exc
        if not all(math.isfinite(v) for v in values):
            raise self._fail(f"{what}: non-finite value", line_no)
        return values

    def _parse_flaser(self, fields: list[str], line_no: int) -> CarmenScan:
        if len(fields) < 2:
            raise self._fail("FLASER without a beam count", line_no)
        try:
            n_beams = int(fields[1])
        except ValueError as exc:
            raise self._fail(f"FLASER beam count {fields[1]!r} is not an integer", line_no) from exc
        if not 1 <= n_beams <= _MAX_BEAMS:
            raise self._fail(f"FLASER beam count {n_beams} out of range", line_no)
        expected = 2 + n_beams + _FLASER_TRAILER_FIELDS
        if len(fields) != expected:
            raise self._fail(
                f"FLASER with {n_beams} beams needs {expected} fields, got {len(fields)}", line_no
            )
        ranges = self._floats(fields[2 : 2 + n_beams], line_no, "FLASER range")
        if any(r < 0.0 for r in ranges):
            raise self._fail("FLASER has a negative range", line_no)
        trailer = fields[2 + n_beams :]
        pose = self._floats(trailer[0:6], line_no, "FLASER pose")
        ipc_stamp, logger_stamp = self._floats([trailer[6], trailer[8]], line_no, "FLASER stamp")
        angles = self._angle_cache.get(n_beams)
        if angles is None:
            angles = beam_angles_rad(n_beams, fov_rad=self.fov_rad, endpoints=self.endpoints)
            self._angle_cache[n_beams] = angles
        return CarmenScan(
            stamp_s=logger_stamp if logger_stamp > 0.0 else ipc_stamp,
            ranges_m=tuple(ranges),
            angles_rad=angles,
            no_return=tuple(r >= self.no_return_range_m for r in ranges),
            pose_xyyaw=(pose[0], pose[1], pose[2]),
            odom_xyyaw=(pose[3], pose[4], pose[5]),
            line_no=line_no,
        )

    def _parse_odom(self, fields: list[str], line_no: int) -> CarmenOdom:
        if len(fields) != 1 + _ODOM_FIELDS:
            raise self._fail(f"ODOM needs {1 + _ODOM_FIELDS} fields, got {len(fields)}", line_no)
        x, y, th, tv, rv, _accel, ipc_stamp = self._floats(fields[1:8], line_no, "ODOM")
        (logger_stamp,) = self._floats([fields[9]], line_no, "ODOM stamp")
        return CarmenOdom(
            stamp_s=logger_stamp if logger_stamp > 0.0 else ipc_stamp,
            pose_xyyaw=(x, y, th),
            v_mps=tv,
            w_radps=rv,
            line_no=line_no,
        )


def read_scans(
    path: Path | str,
    *,
    skip_malformed: bool = False,
    max_scans: int | None = None,
    no_return_range_m: float = DEFAULT_NO_RETURN_RANGE_M,
) -> tuple[list[CarmenScan], CarmenReader]:
    """Read the ``FLASER`` scans of a log into a list.

    Returns the scans and the reader (for :attr:`CarmenReader.malformed_lines` and params).
    Raises :class:`CarmenFormatError` on the first malformed line unless ``skip_malformed``.
    """
    reader = CarmenReader(path, skip_malformed=skip_malformed, no_return_range_m=no_return_range_m)
    scans: list[CarmenScan] = []
    for scan in reader.scans():
        scans.append(scan)
        if max_scans is not None and len(scans) >= max_scans:
            break
    return scans, reader
