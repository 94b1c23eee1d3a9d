"""Scenario files for the lockstep benchmark: a typed model and a loader.

A scenario is a TOML file (format in ``docs/scenarios.md``): the leader's velocity profile as
segments, the number of followers, the time gap T, robot limits, noise, seed, safety distance,
time step, and optionally a corridor whose walls are counted as contacts. Shipped scenarios live
in ``convoy_runtime/tools/sim/scenarios/`` and are loaded by name; any other file by path.
"""

from __future__ import annotations

import math
import tomllib
from pathlib import Path

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from convoy_runtime.engine.errors import ConfigError

__all__ = [
    "SCENARIO_DIR",
    "Corridor",
    "Limits",
    "Noise",
    "Scenario",
    "Segment",
    "load_scenario",
    "scenario_names",
]

SCENARIO_DIR = Path(__file__).with_name("scenarios")
"""Folder of the shipped scenario files."""


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class Segment(_Strict):
    """One piece of the leader's velocity profile."""

    v_mps: float = Field(ge=-10.0, le=50.0)
    omega_radps: float = Field(default=0.0, ge=-10.0, le=10.0)
    duration_s: float = Field(gt=0.0, le=3600.0)


class Limits(_Strict):
    """Limits of every robot's drive (leader and followers) and of the followers' guard."""

    v_max_mps: float = Field(gt=0.0)
    omega_max_radps: float = Field(gt=0.0)
    a_max_mps2: float = Field(gt=0.0)
    alpha_max_radps2: float = Field(gt=0.0)
    lag_s: float = Field(default=0.05, ge=0.0, le=2.0)
    """Time constant of the first-order response of speed and yaw rate to a command."""
    allow_reverse: bool = False


class Noise(_Strict):
    """1-σ noise levels; all default to zero (noise-free)."""

    odometry_v_frac: float = Field(default=0.0, ge=0.0)
    """Wheel-odometry speed error per sample, fraction of the speed."""
    odometry_omega_radps: float = Field(default=0.0, ge=0.0)
    """Wheel-odometry yaw-rate error per sample (rad/s)."""
    relative_range_m: float = Field(default=0.0, ge=0.0)
    relative_bearing_rad: float = Field(default=0.0, ge=0.0)
    relative_yaw_rad: float = Field(default=0.0, ge=0.0)
    """White noise of a follower's relative measurement of its predecessor."""
    relative_range_bias_m: float = Field(default=0.0, ge=0.0)
    relative_bearing_bias_rad: float = Field(default=0.0, ge=0.0)
    relative_yaw_bias_rad: float = Field(default=0.0, ge=0.0)
    """1-σ of each follower's *constant* relative-sensor bias (drawn once per robot): the
    offset of a laser's estimate of the robot ahead's centre, a mounting misalignment."""
    predecessor_xy_m: float = Field(default=0.0, ge=0.0)
    predecessor_yaw_rad: float = Field(default=0.0, ge=0.0)
    """Noise on each pose sample a robot broadcasts (per axis), as its follower receives it."""
    leader_pose_m: float = Field(default=0.02, ge=0.0)
    """Localisation bench: 1-σ error of the leader's own (map-based) pose, per axis."""
    actuation_v_mps: float = Field(default=0.0, ge=0.0)
    actuation_omega_radps: float = Field(default=0.0, ge=0.0)
    """Noise added to each commanded speed / yaw rate before the actuation lag, per time step."""


class Corridor(_Strict):
    """Walls parallel to the leader's nominal path (its profile integrated without lag)."""

    width_m: float = Field(gt=0.0)
    robot_radius_m: float | None = Field(default=None, ge=0.0)
    """Body radius for wall contacts; unset: the scenario's ``robot_radius_m``."""


class Scenario(_Strict):
    """A whole lockstep benchmark scenario."""

    name: str = Field(min_length=1)
    description: str = ""
    followers: int = Field(ge=1, le=100)
    delay_s: float = Field(gt=0.0, le=60.0)
    """The time gap T."""
    dt_s: float = Field(default=0.01, gt=0.0, le=0.1)
    control_rate_hz: float = Field(default=20.0, gt=0.0)
    """Follower control ticks; the agent ticks on each predecessor pose, at 20 Hz by default."""
    pose_rate_hz: float = Field(default=20.0, gt=0.0)
    """Rate at which every robot broadcasts its pose to its follower (the agent's
    ``publish.pose_rate_hz``)."""
    seed: int = 0
    safety_distance_m: float = Field(default=0.15, ge=0.0)
    """The distance between bodies the guard never undercuts (m)."""
    robot_radius_m: float = Field(default=0.0, ge=0.0, le=5.0)
    """Radius of every robot's body (m). The guard keeps ``safety_distance_m`` between bodies,
    so centres at least that plus two radii apart, as the agent does, and gaps are measured
    between bodies. 0: points (the paper's simulation)."""
    settle_s: float = Field(default=0.0, ge=0.0)
    """Extra simulated time after the leader's profile ends (lets the column finish)."""
    limits: Limits
    noise: Noise = Noise()
    leader: list[Segment] = Field(min_length=1)
    corridor: Corridor | None = None
    controllers: dict[str, dict[str, float | bool]] = Field(default_factory=dict)
    """Per-controller parameter overrides, e.g. ``[controllers.paper] k1 = 1.0``."""

    @model_validator(mode="after")
    def _fits(self) -> Scenario:
        if self.corridor is not None and 2.0 * self.body_radius_m >= self.corridor.width_m:
            raise ValueError("corridor: the corridor must be wider than a robot")
        return self

    @property
    def body_radius_m(self) -> float:
        """The radius wall contacts are counted with: the corridor's, else the scenario's."""
        if self.corridor is not None and self.corridor.robot_radius_m is not None:
            return self.corridor.robot_radius_m
        return self.robot_radius_m

    @property
    def guard_distance_m(self) -> float:
        """Centre-to-centre distance the guard keeps: safety distance plus two radii (m)."""
        return self.safety_distance_m + 2.0 * self.robot_radius_m

    @model_validator(mode="after")
    def _rates(self) -> Scenario:
        for key in ("control_rate_hz", "pose_rate_hz"):
            every = 1.0 / (getattr(self, key) * self.dt_s)
            if every < 1.0 - 1e-9 or abs(every - round(every)) > 1e-6:
                raise ValueError(f"{key}: 1/({key}·dt_s) must be a whole number of steps")
        return self

    @property
    def duration_s(self) -> float:
        """Simulated time: the leader's profile plus ``settle_s`` (s)."""
        return sum(seg.duration_s for seg in self.leader) + self.settle_s

    @property
    def initial_speed_mps(self) -> float:
        """The leader's speed in its first segment; the column starts moving at it (m/s)."""
        return self.leader[0].v_mps

    @property
    def spacing_m(self) -> float:
        """Initial centre-to-centre spacing: v·T on the straight pre-history, at least
        twice the safety distance plus 0.1 m between bodies (m)."""
        return max(abs(self.initial_speed_mps) * self.delay_s,
                   2.0 * (self.safety_distance_m + self.robot_radius_m) + 0.1)


def scenario_names() -> list[str]:
    """Names of the shipped scenarios."""
    return sorted(p.stem for p in SCENARIO_DIR.glob("*.toml"))


def _describe(exc: ValidationError) -> str:
    parts = []
    for err in exc.errors():
        key = ".".join(str(p) for p in err["loc"]) or "(root)"
        parts.append(f"{key}: {err['msg']}")
    return "; ".join(parts)


def load_scenario(name_or_path: str | Path) -> Scenario:
    """Load a shipped scenario by name (``figure8``) or any scenario file by path.

    Raises:
        ConfigError: no such scenario/file, not valid TOML, or invalid content; the message
            names the offending key and the file.
    """
    text_arg = str(name_or_path)
    path = Path(text_arg)
    if not (path.suffix == ".toml" or path.exists()):
        path = SCENARIO_DIR / f"{text_arg}.toml"
        if not path.is_file():
            raise ConfigError(
                f"unknown scenario {text_arg!r}: not a file, and not one of {scenario_names()}"
            )
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read scenario file: {exc}") from exc
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from exc
    try:
        scenario = Scenario.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(f"{path}: invalid scenario: {_describe(exc)}") from exc
    if not math.isfinite(scenario.duration_s):
        raise ConfigError(f"{path}: invalid scenario: leader: durations must be finite")
    return scenario
