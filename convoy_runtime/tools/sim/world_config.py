"""Configuration of the world simulator (``convoy world --config world.toml``).

One :class:`WorldSettings` tree, loaded like every other process's settings with
:func:`convoy_runtime.engine.config.load_settings` (TOML file, ``CONVOY_`` environment overrides,
unknown keys are errors naming the key and the file)::

    fleet = "demo"
    map_file = "lab"            # a shipped map name, a path to a map TOML file, or "" (open floor)
    ports_file = "ports.json"   # where the bound TCP ports are written

    [dynamics]                  # shared by every robot unless a robot overrides it
    motor_time_constant_s = 0.05

    [[robots]]
    id = "r1"
    x_m = 1.0
    y_m = 3.0
    lidar = true                # carries a virtual URG-04LX
    lidar_port = 0              # 0 = pick a free port (see ports_file)
    camera = true               # carries a simulated camera (first-person view, JPEG on TCP)
    camera_port = 0             # 0 = pick a free port (see ports_file)

    [[robots]]
    id = "r2"
    x_m = 0.5
    y_m = 3.0

The map format is documented in ``docs/world.md``; shipped maps live in
``convoy_runtime/tools/sim/maps/``.
"""

from __future__ import annotations

from pathlib import Path

from pydantic import Field, model_validator

from convoy_runtime.engine.config import GeometrySettings, ProcessSettings, RobotId, Section

__all__ = [
    "ArduinoSimSettings",
    "CameraSimSettings",
    "DynamicsSettings",
    "LidarSimSettings",
    "SimRobot",
    "WorldSettings",
]

class DynamicsSettings(Section):
    """Drive train and odometry errors of a simulated robot."""

    motor_time_constant_s: float = Field(
        0.05, ge=0, description="First-order lag of each wheel's speed behind its setpoint."
    )
    max_wheel_speed_radps: float = Field(
        12.0, gt=0, description="Wheel speed limit of the motors (both directions)."
    )
    max_wheel_accel_radps2: float = Field(
        40.0, gt=0, description="Wheel angular acceleration limit of the motors."
    )
    slip_sigma: float = Field(
        0.0, ge=0, le=0.5,
        description="Wheel slip: std. dev. of the fraction by which ground travel differs from "
        "the wheel's roll (0.01 = 1 %), drawn per wheel every slip_correlation_s.",
    )
    slip_correlation_s: float = Field(
        0.1, gt=0, description="How long one slip draw lasts (ground patches, not per step)."
    )
    radius_error_left: float = Field(
        0.0, gt=-0.5, lt=0.5,
        description="Odometry bias: true left wheel radius = nominal * (1 + this).",
    )
    radius_error_right: float = Field(
        0.0, gt=-0.5, lt=0.5,
        description="Odometry bias: true right wheel radius = nominal * (1 + this).",
    )


class ArduinoSimSettings(Section):
    """The virtual Arduino each robot gets."""

    telemetry_hz: float = Field(50.0, gt=0, le=500, description="TELEMETRY frame rate.")
    watchdog_ms: int = Field(
        300, ge=1, le=300, description="Motor watchdog the board boots with (latched until ARM)."
    )


class LidarSimSettings(Section):
    """The virtual Hokuyo URG-04LX of the robots that have one."""

    noise_sigma_m: float = Field(0.01, ge=0, description="Std. dev. of the range noise.")
    dropout_probability: float = Field(
        0.0, ge=0, le=1, description="Chance per beam per scan of an error code instead of a range."
    )
    mount_x_m: float = Field(
        0.05, description="Scanner position ahead of the wheel axle (as the agent's lidar.mount_x_m)."
    )


class CameraSimSettings(Section):
    """The simulated camera of the robots that have one: a rendered first-person view."""

    width: int = Field(160, ge=16, le=1280, description="Image width in pixels.")
    height: int = Field(120, ge=16, le=960, description="Image height in pixels.")
    rate_hz: float = Field(2.0, gt=0, le=30, description="Frames rendered and sent per second.")
    quality: int = Field(70, ge=1, le=95, description="JPEG quality.")
    fov_deg: float = Field(
        62.0, gt=1, lt=179, description="Horizontal field of view (Pi camera v2: 62°)."
    )
    mount_x_m: float = Field(0.05, description="Camera position ahead of the wheel axle.")
    mount_z_m: float = Field(0.12, gt=0, description="Camera height above the floor.")
    wall_height_m: float = Field(0.5, gt=0, description="Height the walls are drawn with.")
    robot_height_m: float = Field(0.15, gt=0, description="Height other robots are drawn with.")
    max_range_m: float = Field(
        10.0, gt=0, description="Nothing farther is drawn (and shading fades out to it)."
    )


class SimRobot(Section):
    """One simulated robot: where it starts, its ports, and optional own geometry/dynamics."""

    id: RobotId = Field(description="Robot id, as the agent's robot_id.")
    x_m: float = Field(0.0, description="Initial x of the wheel axle centre in the map frame.")
    y_m: float = Field(0.0, description="Initial y of the wheel axle centre in the map frame.")
    yaw_rad: float = Field(0.0, description="Initial heading, counter-clockwise from +x.")
    arduino_port: int = Field(
        0, ge=0, le=65535, description="TCP port of its virtual Arduino (0: a free port)."
    )
    lidar: bool = Field(False, description="Carries a virtual Hokuyo URG-04LX.")
    lidar_port: int = Field(
        0, ge=0, le=65535, description="TCP port of its virtual URG if it has one (0: a free port)."
    )
    camera: bool = Field(False, description="Carries a simulated camera.")
    camera_port: int = Field(
        0, ge=0, le=65535,
        description="TCP port of its simulated camera if it has one (0: a free port).",
    )
    geometry: GeometrySettings | None = Field(
        None, description="This robot's own geometry (default: the world's [geometry])."
    )
    dynamics: DynamicsSettings | None = Field(
        None, description="This robot's own dynamics (default: the world's [dynamics])."
    )


class WorldSettings(ProcessSettings):
    """The world simulator (``convoy world``): physics, map, robots and their virtual devices."""

    dt_s: float = Field(
        0.005, ge=0.0005, le=0.05, description="Physics step (the loop's tick period)."
    )
    realtime: bool = Field(
        True, description="Tick on the wall clock; false steps as fast as possible (tests)."
    )
    max_step_s: float = Field(
        0.05, gt=0, le=0.5,
        description="A late tick steps at most this long; the rest of the delay is lost "
        "(and counted as an overrun).",
    )
    truth_rate_hz: float = Field(
        50.0, gt=0, le=1000, description="Ground truth publication rate per robot."
    )
    map_file: str = Field(
        "",
        description="Walls: a shipped map name ('lab', 'room'), a path to a map TOML file, or "
        "'' for an open floor.",
    )
    ports_file: str = Field(
        "",
        description="After binding, write {robot: {arduino: port, lidar: port, camera: port}} "
        "as JSON here ('' = do not write).",
    )
    host: str = Field("127.0.0.1", description="Address the virtual devices listen on.")
    seed: int = Field(0, description="Seed of every random draw (slip, range noise).")
    geometry: GeometrySettings = Field(
        default_factory=GeometrySettings,
        description="Geometry shared by robots that do not set their own.",
    )
    dynamics: DynamicsSettings = Field(
        default_factory=DynamicsSettings,
        description="Dynamics shared by robots that do not set their own.",
    )
    arduino: ArduinoSimSettings = Field(
        default_factory=ArduinoSimSettings, description="Every robot's virtual Arduino."
    )
    lidar: LidarSimSettings = Field(
        default_factory=LidarSimSettings, description="The virtual scanner of lidar robots."
    )
    camera: CameraSimSettings = Field(
        default_factory=CameraSimSettings, description="The simulated camera of camera robots."
    )
    robots: list[SimRobot] = Field(
        default_factory=list, description="The robots, as [[robots]] tables."
    )

    @model_validator(mode="after")
    def _unique(self) -> WorldSettings:
        ids = [robot.id for robot in self.robots]
        duplicates = sorted({i for i in ids if ids.count(i) > 1})
        if duplicates:
            raise ValueError(f"robot ids appear more than once: {duplicates}")
        ports = [r.arduino_port for r in self.robots if r.arduino_port]
        ports += [r.lidar_port for r in self.robots if r.lidar and r.lidar_port]
        ports += [r.camera_port for r in self.robots if r.camera and r.camera_port]
        clashes = sorted({p for p in ports if ports.count(p) > 1})
        if clashes:
            raise ValueError(f"TCP ports used twice: {clashes}")
        return self

    def geometry_of(self, robot: SimRobot) -> GeometrySettings:
        """The geometry that applies to ``robot``."""
        return robot.geometry if robot.geometry is not None else self.geometry

    def dynamics_of(self, robot: SimRobot) -> DynamicsSettings:
        """The dynamics that apply to ``robot``."""
        return robot.dynamics if robot.dynamics is not None else self.dynamics

    def map_path(self) -> Path | None:
        """The map file ``map_file`` names, or ``None`` for an open floor."""
        if not self.map_file:
            return None
        shipped = Path(__file__).parent / "maps" / f"{self.map_file}.toml"
        if "/" not in self.map_file and not self.map_file.endswith(".toml") and shipped.exists():
            return shipped
        return Path(self.map_file)
