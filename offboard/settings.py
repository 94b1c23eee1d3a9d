"""Configuration of the offboard service (``convoy offboard --config offboard.toml``).

One :class:`OffboardSettings` tree, loaded like every process's settings with
:func:`convoy_runtime.engine.config.load_settings` (TOML file, ``CONVOY_`` environment overrides,
unknown keys are errors naming the key and the file)::

    fleet = "demo"
    leader = "r0"               # whose scans are mapped and who gets the plan

    [mapper]
    resolution_m = 0.05
    sensor_mount_x_m = 0.05     # as the leader's [lidar] mount_x_m

    [planner]
    robot_radius_m = 0.1
    replan_rate_hz = 2.0
"""

from __future__ import annotations

from pydantic import Field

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
    mapper: MapperSettings = Field(default_factory=MapperSettings)
    planner: PlannerSettings = Field(default_factory=PlannerSettings)
