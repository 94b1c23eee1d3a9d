"""Scripted leader courses: a velocity profile as segments of (v, ω, duration).

A course file is TOML::

    name = "lab"
    description = "..."
    [[segment]]
    v_mps = 0.15
    omega_radps = 0.0
    duration_s = 8.0

Courses shipped with the project live in ``convoy_runtime/engine/courses/``; ``load_course`` takes a
name from there or a path. A lockstep scenario file (``convoy bench control``) is accepted too:
its ``leader`` segments are the course. Pure Python, used on the robot.
"""

from __future__ import annotations

import bisect
import tomllib
from dataclasses import dataclass
from pathlib import Path

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from convoy_runtime.engine.errors import ConfigError

COURSE_DIR = Path(__file__).with_name("courses")


class CourseSegment(BaseModel):
    """Drive at ``v_mps`` and ``omega_radps`` for ``duration_s``."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    v_mps: float = Field(ge=0.0, le=10.0)
    omega_radps: float = Field(default=0.0, ge=-10.0, le=10.0)
    duration_s: float = Field(gt=0.0, le=3600.0)


class CourseFile(BaseModel):
    """The content of a course file."""

    model_config = ConfigDict(extra="forbid")

    name: str = ""
    description: str = ""
    segment: list[CourseSegment] = Field(min_length=1)


@dataclass(frozen=True)
class Course:
    """A loaded course: look up the commanded (v, ω) at a time since the start."""

    name: str
    segments: tuple[CourseSegment, ...]

    def __post_init__(self) -> None:
        ends = []
        t = 0.0
        for seg in self.segments:
            t += seg.duration_s
            ends.append(t)
        object.__setattr__(self, "_ends", tuple(ends))

    @property
    def duration_s(self) -> float:
        """Total duration of the course."""
        return self._ends[-1] if self._ends else 0.0  # type: ignore[attr-defined]

    def command_at(self, t_s: float) -> tuple[float, float]:
        """``(v_mps, omega_radps)`` at ``t_s`` seconds after the start; (0, 0) outside."""
        if t_s < 0.0 or t_s >= self.duration_s:
            return 0.0, 0.0
        seg = self.segments[bisect.bisect_right(self._ends, t_s)]  # type: ignore[attr-defined]
        return seg.v_mps, seg.omega_radps


def course_names() -> list[str]:
    """Names of the courses shipped with the project."""
    return sorted(p.stem for p in COURSE_DIR.glob("*.toml"))


def load_course(name_or_path: str | Path) -> Course:
    """Load a shipped course by name, or a course/scenario TOML file by path.

    Raises:
        ConfigError: unknown name, unreadable file, or invalid content (naming the key).
    """
    path = Path(name_or_path)
    if not path.suffix and not path.exists():
        path = COURSE_DIR / f"{name_or_path}.toml"
        if not path.exists():
            raise ConfigError(
                f"unknown course {name_or_path!r}; shipped: {', '.join(course_names())}"
            )
    try:
        data = tomllib.loads(path.read_text())
    except OSError as exc:
        raise ConfigError(f"course file {path}: {exc.strerror or exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"course file {path} is not valid TOML: {exc}") from None
    if "leader" in data and "segment" not in data:  # a lockstep scenario file
        data = {"name": data.get("name", path.stem), "segment": data["leader"]}
    try:
        course = CourseFile.model_validate(data)
    except ValidationError as exc:
        err = exc.errors()[0]
        key = ".".join(str(p) for p in err["loc"])
        raise ConfigError(f"course file {path}: '{key}': {err['msg']}") from None
    return Course(course.name or path.stem, tuple(course.segment))
