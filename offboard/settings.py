"""Configuration of the offboard service (``convoy offboard --config offboard.toml``).

One :class:`OffboardSettings` tree, loaded like every process's settings with
:func:`convoy_runtime.engine.config.load_settings` (TOML file, ``CONVOY_`` environment overrides,
unknown keys are errors naming the key and the file)::

    fleet = "demo"
    leader = "r0"               # whose scans are mapped and who gets the plan

    [mapper]
    resolution_m = 0.05
    sensor_mount_x_m = 0.05     # as the leader's [lidar] mount_x_m
    loop_closure = true         # pose graph + loop closures (docs/mapping.md)

    [planner]
    robot_radius_m = 0.1
    replan_rate_hz = 2.0

A kept map (``convoy map save NAME``, docs/mapping.md) is loaded with::

    map = "maps/lab"            # the folder; relative paths from the working directory
    mode = "localize"           # or "map": keep mapping, extending it
    start_pose = [2.4, 0.6, 0.0]  # the leader's map pose at its first scan; unset: search
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import Field, field_validator, model_validator

from convoy_runtime.engine.config import ProcessSettings, RobotId, Section

__all__ = ["MapperSettings", "OffboardSettings", "PlannerSettings"]


class MapperSettings(Section):
    """Scan registration and the occupancy grid."""

    resolution_m: float = Field(0.05, gt=0, le=1.0, description="Occupancy grid cell edge.")
    sensor_mount_x_m: float = Field(
        0.05, description="The leader's scanner ahead of its wheel axle (its [lidar] mount_x_m)."
    )
    ring_capacity: int = Field(
        4, ge=1, le=64,
        description="Scans queued for the mapper; when it falls behind the oldest are dropped.",
    )
    map_rate_hz: float = Field(1.0, gt=0, le=10, description="OccupancyGrid publication rate.")
    snapshot_period_s: float = Field(
        0.25, gt=0, le=5, description="How often the planner's copy of the grid is refreshed."
    )
    voxel_size_m: float = Field(0.05, gt=0, description="kiss-icp fine map voxel edge.")
    loop_closure: bool = Field(
        True, description="Keep a keyframe pose graph (gtsam) and close loops; the grid is "
        "rebuilt from the optimised poses after a closure.",
    )
    rebuild_period_s: float = Field(
        2.0, gt=0, description="Least time between two grid rebuilds after loop closures."
    )
    correction_max_speed_mps: float = Field(
        0.1, gt=0, description="The published map correction follows a loop closure at most "
        "this fast (translation).",
    )
    correction_max_yaw_rate_radps: float = Field(
        0.1, gt=0, description="... and at most this fast in heading."
    )


class PlannerSettings(Section):
    """Path planning towards the operator's goals."""

    robot_radius_m: float = Field(0.1, gt=0, description="The leader's body radius.")
    inflation_margin_m: float = Field(
        0.1, ge=0, description="Obstacles are inflated by robot radius + this."
    )
    replan_rate_hz: float = Field(
        2.0, ge=1, le=20, description="Replan and republish the path this often (≥ 1 Hz)."
    )
    blocked_lookahead_m: float = Field(
        2.0, gt=0, description="A new obstacle this far along the path ahead replans at once."
    )
    unreachable_after_s: float = Field(
        3.0, gt=0, description="A goal with no path for this long is reported unreachable."
    )
    pose_stale_s: float = Field(
        1.0, gt=0, description="The leader's pose older than this: no plan is published."
    )


class OffboardSettings(ProcessSettings):
    """The offboard mapper and planner for the fleet's leader (``convoy offboard``)."""

    leader: RobotId = Field("r0", description="Robot id of the leader whose scans are mapped.")
    map: Path | None = Field(
        None, description="A kept map's folder (convoy map save) to start in; unset: start "
        "with an empty map.",
    )
    mode: Literal["map", "localize"] = Field(
        "map", description="With a kept map: 'map' keeps mapping, extending it (needs "
        "[mapper] loop_closure); 'localize' only localises the leader in it, unchanged.",
    )
    start_pose: tuple[float, float, float] | None = Field(
        None, description="With a kept map: the leader's map pose [x_m, y_m, yaw_rad] at its "
        "first scan, refined by registration; unset: searched for in the whole map.",
    )
    relocalise_period_s: float = Field(
        2.0, gt=0, le=60, description="Until the leader is localised in the kept map, a "
        "new attempt this often (scan time).",
    )
    mapper: MapperSettings = Field(default_factory=MapperSettings)
    planner: PlannerSettings = Field(default_factory=PlannerSettings)

    @field_validator("start_pose")
    @classmethod
    def _finite_start(cls, value: tuple[float, float, float] | None
                      ) -> tuple[float, float, float] | None:
        if value is not None and not all(abs(v) < 1e6 for v in value):
            raise ValueError("start_pose must be three finite numbers [x_m, y_m, yaw_rad]")
        return value

    @model_validator(mode="after")
    def _map_mode_needs_the_graph(self) -> OffboardSettings:
        if self.map is not None and self.mode == "map" and not self.mapper.loop_closure:
            raise ValueError("mode = 'map' extends the kept map's pose graph: it needs "
                             "[mapper] loop_closure = true (or mode = 'localize')")
        return self
