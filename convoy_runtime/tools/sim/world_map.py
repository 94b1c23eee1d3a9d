"""Maps of the simulated world: walls, obstacles, measurement segments and named goals.

A map is a TOML file (format in ``docs/world.md``; shipped maps in
``convoy_runtime/tools/sim/maps/``)::

    name = "room"
    description = "An unknown room with a few obstacles"

    [[polyline]]                 # a chain of wall segments
    points_m = [[0, 0], [6, 0], [6, 5], [0, 5]]
    closed = true

    [[wall]]                     # one wall segment
    x1_m = 2.0
    y1_m = 0.0
    x2_m = 2.0
    y2_m = 1.0

    [[box]]                      # an axis-aligned rectangular obstacle (its four sides)
    name = "table"
    x_min_m = 1.6
    y_min_m = 2.4
    x_max_m = 2.4
    y_max_m = 3.0

    [[circle]]                   # a round obstacle (pillar)
    x_m = 4.2
    y_m = 2.5
    radius_m = 0.2

    [[measure]]                  # a wall-to-wall distance the mapper benchmark checks
    name = "L1"
    x1_m = 0.0
    y1_m = 1.2
    x2_m = 6.0
    y2_m = 1.2
    true_length_m = 6.0          # optional; must match the segment's length if given

    [[goal]]                     # an operator goal for the explore demo
    name = "A"
    x_m = 5.0
    y_m = 1.0

    [start]                      # the explore demo's leader, heading +x (followers behind)
    x_m = 2.4
    y_m = 0.6

Pure data, no numpy: the mapper benchmark and the planner's goal lookup read maps too.
"""

from __future__ import annotations

import itertools
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from convoy_runtime.engine.errors import ConfigError
from protocols.messages import Goal

__all__ = [
    "CircleObstacle",
    "MeasureSegment",
    "Segment",
    "WorldMap",
    "load_map",
    "open_floor",
    "shipped_maps",
]

MAPS_DIR = Path(__file__).parent / "maps"
"""Where the shipped maps live."""

_LENGTH_TOLERANCE_M = 1e-3


@dataclass(frozen=True, slots=True)
class Segment:
    """A wall segment from (x1_m, y1_m) to (x2_m, y2_m), map frame."""

    x1_m: float
    y1_m: float
    x2_m: float
    y2_m: float

    @property
    def length_m(self) -> float:
        """Length of the segment."""
        return math.hypot(self.x2_m - self.x1_m, self.y2_m - self.y1_m)

    def as_tuple(self) -> tuple[float, float, float, float]:
        """(x1, y1, x2, y2) in metres, the form the ray caster takes."""
        return (self.x1_m, self.y1_m, self.x2_m, self.y2_m)


@dataclass(frozen=True, slots=True)
class CircleObstacle:
    """A round obstacle of ``radius_m`` centred on (x_m, y_m)."""

    x_m: float
    y_m: float
    radius_m: float

    def as_tuple(self) -> tuple[float, float, float]:
        """(cx, cy, r) in metres, the form the ray caster takes."""
        return (self.x_m, self.y_m, self.radius_m)


@dataclass(frozen=True, slots=True)
class MeasureSegment:
    """A named wall-to-wall distance whose true length the mapper benchmark compares."""

    name: str
    x1_m: float
    y1_m: float
    x2_m: float
    y2_m: float
    true_length_m: float


@dataclass(frozen=True)
class WorldMap:
    """Everything static in the world. ``walls`` holds the sides of boxes too."""

    name: str = "open"
    description: str = "an open floor without walls"
    walls: tuple[Segment, ...] = ()
    circles: tuple[CircleObstacle, ...] = ()
    measures: tuple[MeasureSegment, ...] = ()
    goals: tuple[Goal, ...] = ()
    start_xy_m: tuple[float, float] | None = None
    """The ``[start]`` table: where the explore demo's leader starts, heading +x."""
    source: Path | None = field(default=None, compare=False)

    def goal(self, name: str) -> Goal:
        """The goal called ``name``.

        Raises:
            KeyError: no goal of that name (the message lists the known ones).
        """
        for goal in self.goals:
            if goal.name == name:
                return goal
        raise KeyError(f"no goal {name!r} in map {self.name!r}; known: "
                       f"{[g.name for g in self.goals]}")

    def measure(self, name: str) -> MeasureSegment:
        """The measurement segment called ``name`` (``KeyError`` if absent)."""
        for measure in self.measures:
            if measure.name == name:
                return measure
        raise KeyError(f"no measure {name!r} in map {self.name!r}; known: "
                       f"{[m.name for m in self.measures]}")

    def bounds_m(self) -> tuple[float, float, float, float] | None:
        """(x_min, y_min, x_max, y_max) of every wall and obstacle, or ``None`` if empty."""
        xs: list[float] = []
        ys: list[float] = []
        for wall in self.walls:
            xs += [wall.x1_m, wall.x2_m]
            ys += [wall.y1_m, wall.y2_m]
        for circle in self.circles:
            xs += [circle.x_m - circle.radius_m, circle.x_m + circle.radius_m]
            ys += [circle.y_m - circle.radius_m, circle.y_m + circle.radius_m]
        if not xs:
            return None
        return (min(xs), min(ys), max(xs), max(ys))


def open_floor() -> WorldMap:
    """A map without walls."""
    return WorldMap()


def shipped_maps() -> dict[str, Path]:
    """Name → path of every map shipped with the project."""
    return {p.stem: p for p in sorted(MAPS_DIR.glob("*.toml"))}


# -- file schema ---------------------------------------------------------------------------------

Finite = Annotated[float, Field(allow_inf_nan=False)]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class _Wall(_Strict):
    x1_m: Finite
    y1_m: Finite
    x2_m: Finite
    y2_m: Finite

    @model_validator(mode="after")
    def _not_a_point(self) -> _Wall:
        if self.x1_m == self.x2_m and self.y1_m == self.y2_m:
            raise ValueError("a wall needs two distinct end points")
        return self


class _Polyline(_Strict):
    points_m: list[tuple[Finite, Finite]] = Field(min_length=2)
    closed: bool = False


class _Box(_Strict):
    name: str = ""
    x_min_m: Finite
    y_min_m: Finite
    x_max_m: Finite
    y_max_m: Finite

    @model_validator(mode="after")
    def _ordered(self) -> _Box:
        if not (self.x_min_m < self.x_max_m and self.y_min_m < self.y_max_m):
            raise ValueError("a box needs x_min_m < x_max_m and y_min_m < y_max_m")
        return self


class _Circle(_Strict):
    name: str = ""
    x_m: Finite
    y_m: Finite
    radius_m: Finite = Field(gt=0)


class _Measure(_Strict):
    name: str = Field(min_length=1, max_length=64)
    x1_m: Finite
    y1_m: Finite
    x2_m: Finite
    y2_m: Finite
    true_length_m: Finite | None = Field(None, gt=0)

    @model_validator(mode="after")
    def _length(self) -> _Measure:
        length = math.hypot(self.x2_m - self.x1_m, self.y2_m - self.y1_m)
        if length <= 0:
            raise ValueError("a measure needs two distinct end points")
        if self.true_length_m is not None and abs(length - self.true_length_m) > _LENGTH_TOLERANCE_M:
            raise ValueError(
                f"true_length_m = {self.true_length_m} but the end points are {length:.4f} m apart"
            )
        return self


class _Goal(_Strict):
    name: str = Field(min_length=1, max_length=64)
    x_m: Finite
    y_m: Finite
    tolerance_m: Finite = Field(0.2, gt=0)


class _Start(_Strict):
    x_m: Finite
    y_m: Finite


class _MapFile(_Strict):
    name: str = ""
    description: str = ""
    wall: list[_Wall] = Field(default_factory=list)
    polyline: list[_Polyline] = Field(default_factory=list)
    box: list[_Box] = Field(default_factory=list)
    circle: list[_Circle] = Field(default_factory=list)
    measure: list[_Measure] = Field(default_factory=list)
    goal: list[_Goal] = Field(default_factory=list)
    start: _Start | None = None

    @model_validator(mode="after")
    def _unique_names(self) -> _MapFile:
        for what, items in (("measure", self.measure), ("goal", self.goal)):
            names = [item.name for item in items]
            duplicates = sorted({n for n in names if names.count(n) > 1})
            if duplicates:
                raise ValueError(f"{what} names appear more than once: {duplicates}")
        return self


def _key(loc: tuple[object, ...]) -> str:
    out = ""
    for part in loc:
        out += f"[{part}]" if isinstance(part, int) else (f".{part}" if out else str(part))
    return out or "(root)"


def _describe(exc: ValidationError, path: Path) -> str:
    lines = []
    for err in exc.errors():
        key = _key(tuple(err.get("loc", ())))
        if err["type"] == "extra_forbidden":
            lines.append(f"unknown key '{key}'")
        elif err["type"] == "missing":
            lines.append(f"'{key}': missing")
        else:
            lines.append(f"'{key}' = {err.get('input')!r}: {err['msg']}")
    return f"invalid map file {path}:\n  " + "\n  ".join(lines)


def _box_sides(box: _Box) -> list[Segment]:
    x0, y0, x1, y1 = box.x_min_m, box.y_min_m, box.x_max_m, box.y_max_m
    return [Segment(x0, y0, x1, y0), Segment(x1, y0, x1, y1),
            Segment(x1, y1, x0, y1), Segment(x0, y1, x0, y0)]


def _polyline_segments(line: _Polyline) -> list[Segment]:
    points = list(line.points_m)
    if line.closed:
        points.append(points[0])
    return [Segment(a[0], a[1], b[0], b[1]) for a, b in itertools.pairwise(points)
            if a != b]


def load_map(path: Path | str) -> WorldMap:
    """Read and check a map file.

    Raises:
        ConfigError: the file is missing, not TOML, or has an unknown key or a bad value; the
            message names the file and each offending key (e.g. ``'wall[2].x1_m': missing``).
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        known = ", ".join(shipped_maps()) or "(none)"
        raise ConfigError(f"map file {path} does not exist (shipped maps: {known})") from None
    except OSError as exc:
        raise ConfigError(f"map file {path} cannot be read: {exc.strerror}") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"map file {path} is not valid TOML: {exc}") from None
    try:
        parsed = _MapFile.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(_describe(exc, path)) from None
    walls = [Segment(w.x1_m, w.y1_m, w.x2_m, w.y2_m) for w in parsed.wall]
    for line in parsed.polyline:
        walls += _polyline_segments(line)
    for box in parsed.box:
        walls += _box_sides(box)
    measures = tuple(
        MeasureSegment(
            m.name, m.x1_m, m.y1_m, m.x2_m, m.y2_m,
            m.true_length_m if m.true_length_m is not None
            else math.hypot(m.x2_m - m.x1_m, m.y2_m - m.y1_m),
        )
        for m in parsed.measure
    )
    return WorldMap(
        name=parsed.name or path.stem,
        description=parsed.description,
        walls=tuple(walls),
        circles=tuple(CircleObstacle(c.x_m, c.y_m, c.radius_m) for c in parsed.circle),
        measures=measures,
        goals=tuple(Goal(name=g.name, x_m=g.x_m, y_m=g.y_m, tolerance_m=g.tolerance_m)
                    for g in parsed.goal),
        start_xy_m=(parsed.start.x_m, parsed.start.y_m) if parsed.start is not None else None,
        source=path,
    )
