"""Configuration: one TOML file per process, overridden by ``CONVOY_`` environment variables.

Precedence (highest first): environment, file, defaults. Nested keys use ``__`` in the
environment: ``CONVOY_ZENOH__CONNECT='["tcp/10.0.0.1:7447"]'`` overrides ``[zenoh] connect``,
``CONVOY_CONTROL__K1=0.8`` overrides ``[control] k1``. Lists and tables in the environment are
JSON.

Unknown keys and bad values are errors: :class:`ConfigError` names the key, the value and
where it came from (the file, or the environment variable). ``CONVOY_`` variables whose first
part names no setting (``CONVOY_TEST_CLOCK_OFFSET_S``) are not settings and are left alone.

The environment is read here, with the standard library and plain pydantic models: a robot
that reads its config loads no settings framework (about 5 MB of resident memory on the Pi).

::

    settings = load_settings(AgentSettings, Path("r1.toml"))
"""

from __future__ import annotations

import json
import os
import tomllib
import types
import typing
from collections.abc import Mapping
from pathlib import Path
from typing import Annotated, Any, Literal, TypeVar

from pydantic import (
    AfterValidator,
    BaseModel,
    ConfigDict,
    Field,
    ValidationError,
    field_validator,
)

from convoy_runtime.engine.errors import ConfigError
from protocols.errors import KeySpaceError
from protocols.keys import validate_id

ENV_PREFIX = "CONVOY_"
ENV_DELIMITER = "__"


def _id_validator(what: str) -> AfterValidator:
    def check(value: str) -> str:
        try:
            return validate_id(value, what=what)
        except KeySpaceError as exc:
            raise ValueError(str(exc)) from None

    return AfterValidator(check)


FleetId = Annotated[str, _id_validator("fleet id")]
"""A fleet id as the key space allows it (``protocols.keys.validate_id``)."""
RobotId = Annotated[str, _id_validator("robot id")]
"""A robot id as the key space allows it (not a reserved fleet-level name)."""


class Section(BaseModel):
    """Base of every config section: unknown keys are errors."""

    model_config = ConfigDict(extra="forbid", validate_default=True)


def _endpoint(value: str) -> str:
    proto, sep, rest = value.partition("/")
    if not sep or proto not in {"tcp", "udp", "tls", "quic", "ws", "unixsock-stream"} or not rest:
        raise ValueError(
            f"{value!r} is not a Zenoh endpoint such as 'tcp/127.0.0.1:7447' or "
            "'tls/router.local:7447'"
        )
    return value


Endpoint = Annotated[str, Field(min_length=5)]


class TlsSettings(Section):
    """Mutual TLS with the fleet CA (``convoy certs init`` / ``convoy certs issue NAME``)."""

    enabled: bool = Field(False, description="Use mutual TLS on every link (secure mode).")
    ca_file: Path = Field(Path("certs/ca.pem"), description="The fleet CA certificate.")
    cert_file: Path = Field(Path("certs/node.pem"), description="This node's certificate.")
    key_file: Path = Field(Path("certs/node.key"), description="This node's private key.")
    verify_name_on_connect: bool = Field(
        False, description="Check the router certificate's name against the endpoint host."
    )


class ZenohSettings(Section):
    """How this process joins the Zenoh network."""

    mode: Literal["client", "peer", "router"] = Field(
        "client", description="Robots and tools are clients of the router."
    )
    connect: list[Endpoint] = Field(
        default_factory=lambda: ["tcp/127.0.0.1:7447"],
        description="Router endpoints to connect to, e.g. 'tcp/192.168.1.10:7447'.",
    )
    listen: list[Endpoint] = Field(
        default_factory=list, description="Endpoints to listen on (routers: 'tcp/0.0.0.0:7447')."
    )
    multicast_scouting: bool = Field(
        False, description="Find peers by UDP multicast (off: explicit endpoints only)."
    )
    lease_ms: int = Field(1000, ge=100, le=60000, description="Link lease: a silent peer is "
                          "declared gone after this long.")
    keep_alive: int = Field(4, ge=1, le=20, description="Keep-alive messages per lease.")
    connect_timeout_ms: int = Field(
        -1, ge=-1,
        description="How long a client waits for the router at start (-1: until it answers, "
        "retrying every 2 s; SIGTERM still stops the wait).",
    )
    exit_on_connect_failure: bool = Field(
        False, description="Tools: fail at start (after one attempt) instead of waiting "
        "for an unreachable router.",
    )
    tls: TlsSettings = Field(default_factory=TlsSettings)
    access_control_file: Path | None = Field(
        None, description="Routers only: JSON access-control rules (see 'convoy certs acl')."
    )
    extra: dict[str, Any] = Field(
        default_factory=dict,
        description="Raw Zenoh config entries, path → value, for what the other keys lack.",
    )

    @field_validator("connect", "listen")
    @classmethod
    def _endpoints(cls, values: list[str]) -> list[str]:
        return [_endpoint(v) for v in values]


class GeometrySettings(Section):
    """The robot's body, wheels and limits."""

    wheel_radius_m: float = Field(0.033, gt=0, description="Driven wheel radius.")
    wheel_base_m: float = Field(0.16, gt=0, description="Distance between the driven wheels.")
    ticks_per_rev: int = Field(1440, gt=0, description="Encoder counts per wheel revolution.")
    radius_m: float = Field(0.1, gt=0, description="Radius of the circle enclosing the body.")
    max_v_mps: float = Field(0.3, gt=0, le=1.0, description="Forward speed limit.")
    max_omega_radps: float = Field(2.0, gt=0, le=6.0, description="Yaw-rate limit.")
    max_accel_mps2: float = Field(0.5, gt=0, description="Forward acceleration limit.")
    max_alpha_radps2: float = Field(6.0, gt=0, description="Yaw acceleration limit.")


class SerialSettings(Section):
    """The Arduino's serial link (any pyserial URL)."""

    port: str = Field(
        "socket://127.0.0.1:7101",
        description="'/dev/convoy-arduino' on a robot, 'socket://HOST:PORT' in simulation.",
    )
    baudrate: int = Field(115200, gt=0, description="Serial speed (ignored for socket://).")
    hello_timeout_s: float = Field(5.0, gt=0, description="How long to wait for the boot HELLO.")


class LidarSettings(Section):
    """The leader's Hokuyo URG-04LX (leave ``port`` empty on robots without one)."""

    port: str = Field("", description="'/dev/convoy-lidar', 'socket://HOST:PORT', or '' (none).")
    baudrate: int = Field(115200, gt=0, description="Serial speed (ignored for socket://).")
    mount_x_m: float = Field(0.05, description="Scanner position ahead of the wheel axle.")
    scan_latency_s: float = Field(
        0.1, ge=0, le=1.0,
        description="From a scan's measurement to its arrival (one scan period on a URG-04LX), "
        "used only for a scanner without the time-stamp mode (the driver otherwise dates each "
        "scan from the scanner's own timer); the odometry pose sent with the scan is taken "
        "this far back.",
    )


class ControlSettings(Section):
    """The follower's control law (see ``convoy bench control``)."""

    controller: str = Field(
        "default", description="'default' (tracking law), 'paper' (law (5)) or 'direct'."
    )
    follows: Literal["path", "pose"] | None = Field(
        None, description="What the law tracks: 'path' (the reference points the robot ahead "
        "hands down, the leader's path) or 'pose' (its poses); unset: the law's own choice "
        "(path for 'default', pose for 'paper' and 'direct').",
    )
    k1: float = Field(1.0, gt=0, description="Gain on the along-track error (paper's k1).")
    k2: float = Field(1.0, gt=0, description="Gain on the heading error (paper's k2).")
    delay_s: float = Field(2.0, gt=0, le=60, description="The time delay T behind the robot ahead.")
    safety_distance_m: float = Field(
        0.15, ge=0, description="Never closer than this to the robot ahead (body to body)."
    )
    rate_hz: float = Field(20.0, gt=0, le=200, description="Control loop rate.")
    history_s: float = Field(30.0, gt=0, description="How much predecessor history to keep.")


class SafetySettings(Section):
    """Bounds of the safety chain (README, "Safety and security")."""

    cmd_ttl_ms: int = Field(
        250, ge=20, le=300,
        description="TTL of each SET_WHEELS frame: the board stops this long after the last "
        "(≤ 300 ms with the board's 10 ms step).",
    )
    loop_stall_s: float = Field(0.2, gt=0, description="A control loop late by this stops.")
    stall_recover_s: float = Field(
        1.0, ge=0,
        description="A stall of the loop at most this late, or a trip of the board's watchdog, "
        "with no other fault and none in the last 10 s, goes on by itself through READY; "
        "anything else latches HOLD (below loop_stall_s, e.g. 0: every stall and trip latches).",
    )
    predecessor_degraded_s: float = Field(
        0.5, gt=0, description="Predecessor data this old: widen the gap and slow down."
    )
    predecessor_hold_s: float = Field(
        1.5, gt=0, description="Predecessor data this old: controlled stop, HOLD (latched)."
    )
    planner_silent_s: float = Field(2.0, gt=0, description="Leader: no plan/commands → HOLD.")
    scan_stale_s: float = Field(2.0, gt=0, description="Leader: latest scan this old → stop.")
    decel_mps2: float = Field(0.5, gt=0, description="Deceleration of a controlled stop.")


class LeaderSettings(Section):
    """Where the leader's motion comes from."""

    source: Literal["course", "bus", "planner"] = Field(
        "course",
        description="'course': a scripted velocity profile; 'bus': velocity commands on its "
        "cmd key; 'planner': track the offboard planner's path.",
    )
    course: str = Field(
        "lab", description="A course name shipped with the project, or a path to a TOML file."
    )
    start_delay_s: float = Field(
        3.0, ge=0, description="Wait this long after the convoy is ready before moving."
    )
    cruise_mps: float = Field(0.2, gt=0, description="'planner': speed along the path.")
    lookahead_m: float = Field(
        0.35, gt=0, description="'planner': pure-pursuit lookahead distance along the path."
    )
    plan_slow_s: float = Field(
        0.8, gt=0, description="'planner': a plan this old makes the leader slow down..."
    )
    plan_stop_s: float = Field(
        1.5, gt=0, description="...and this old, stop (before the supervisor's HOLD)."
    )
    correction_blend_s: float = Field(
        1.0, ge=0, description="A new map correction is blended into the pose over this long."
    )
    obstacle_margin_m: float = Field(
        0.1, ge=0, description="Stop when a scan return ahead is within v²/(2a) + this."
    )
    corridor_margin_m: float = Field(
        0.03, ge=0, description="Half-width of the checked corridor: body radius + this."
    )


class InitialPoseSettings(Section):
    """Where the robot stands at start, in the shared map frame (the leader's start is 0,0,0
    by convention). Followers dead-reckon from here."""

    x_m: float = Field(0.0, description="Start position x.")
    y_m: float = Field(0.0, description="Start position y.")
    yaw_rad: float = Field(0.0, description="Start heading (counter-clockwise from +x).")


class StateSettings(Section):
    """Where the agent keeps its last pose, so that a restart mid-run resumes from it
    (``robots/pose_store.py``, ``docs/safety.md``)."""

    dir: Path | None = Field(
        None, description="Directory of the state file <robot>.pose.json; unset: no file, and "
        "every start is a fresh start from initial_pose (simulations, tests)."
    )
    resume_window_s: float = Field(
        60.0, gt=0, le=3600, description="A moving robot's stored pose is resumed from only "
        "when saved this recently (by the same boot); an older one leaves the pose unknown."
    )


class PublishSettings(Section):
    """Rates of what the agent publishes."""

    pose_rate_hz: float = Field(20.0, ge=1, le=100, description="PoseEstimate and Odometry.")
    status_rate_hz: float = Field(2.0, ge=0.1, le=20, description="RobotStatus.")


CAMERA_SOURCE_PREFIXES = ("picamera2", "v4l2:", "tcp://")
"""What a ``[camera] source`` may start with (``robots/camera.py`` opens it)."""


class CameraSettings(Section):
    """The on-board camera (the paper's ``raspicam_node`` on the last follower); extra
    ``camera`` for picamera2 / OpenCV."""

    source: str = Field(
        "",
        description="'' (no camera), 'picamera2' (Pi camera), 'v4l2:/dev/video0' (or a V4L2 "
        "index or any URL OpenCV opens), 'tcp://HOST:PORT' (the world's simulated camera).",
    )
    rate_hz: float = Field(2.0, gt=0, le=30, description="Frames published per second.")
    width: int = Field(320, ge=16, le=4096, description="Image width in pixels.")
    height: int = Field(240, ge=16, le=4096, description="Image height in pixels.")
    quality: int = Field(70, ge=1, le=95, description="JPEG quality (re-encoded sources).")
    timeout_s: float = Field(
        2.0, gt=0, le=30, description="A grab that takes longer than this is an error."
    )
    reconnect_s: float = Field(
        2.0, gt=0, le=60, description="Wait this long before reopening a failed camera."
    )

    @field_validator("source")
    @classmethod
    def _source(cls, value: str) -> str:
        if value and not value.startswith(CAMERA_SOURCE_PREFIXES):
            raise ValueError(
                f"{value!r} is not a camera source: use '', 'picamera2', 'v4l2:/dev/video0' "
                "or 'tcp://HOST:PORT'"
            )
        return value


class ProcessSettings(BaseModel):
    """Settings every process shares: the fleet it belongs to, its Zenoh link, logging.

    Built from values only; :func:`load_settings` adds the file and the environment."""

    model_config = ConfigDict(extra="forbid", validate_default=True)

    fleet: FleetId = Field("demo", description="Fleet id: the <fleet> chunk of every key.")
    zenoh: ZenohSettings = Field(default_factory=ZenohSettings)
    log_level: Literal["DEBUG", "INFO", "WARNING", "ERROR"] = Field(
        "INFO", description="Logging threshold (logs go to stderr, one line per event)."
    )


class AgentSettings(ProcessSettings):
    """A robot agent (``convoy agent --config r1.toml``)."""

    robot_id: RobotId = Field("r0", description="This robot's id: the <robot> chunk of its keys.")
    role: Literal["leader", "follower"] = Field(
        "follower", description="Leads the convoy, or follows the robot ahead."
    )
    serial: SerialSettings = Field(default_factory=SerialSettings)
    lidar: LidarSettings = Field(default_factory=LidarSettings)
    geometry: GeometrySettings = Field(default_factory=GeometrySettings)
    control: ControlSettings = Field(default_factory=ControlSettings)
    safety: SafetySettings = Field(default_factory=SafetySettings)
    leader: LeaderSettings = Field(default_factory=LeaderSettings)
    publish: PublishSettings = Field(default_factory=PublishSettings)
    initial_pose: InitialPoseSettings = Field(default_factory=InitialPoseSettings)
    state: StateSettings = Field(default_factory=StateSettings)
    camera: CameraSettings = Field(default_factory=CameraSettings)


class RouterSettings(ProcessSettings):
    """The Zenoh router (``convoy router``)."""

    zenoh: ZenohSettings = Field(
        default_factory=lambda: ZenohSettings(
            mode="router", connect=[], listen=["tcp/127.0.0.1:7447"]
        )
    )


S = TypeVar("S", bound=ProcessSettings)


def _read_toml(path: Path) -> dict[str, Any]:
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(f"config file {path} does not exist") from None
    except OSError as exc:
        raise ConfigError(f"config file {path} cannot be read: {exc.strerror}") from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"config file {path} is not valid TOML: {exc}") from None


def _env_name(loc: tuple[Any, ...]) -> str:
    return ENV_PREFIX + ENV_DELIMITER.join(str(p).upper() for p in loc)


def _describe(exc: ValidationError, path: Path | None, environ: Mapping[str, str]) -> str:
    lines = []
    for err in exc.errors():
        loc = tuple(err.get("loc", ()))
        key = ".".join(str(p) for p in loc) or "(root)"
        env_names = [_env_name(loc[:n]) for n in range(len(loc), 0, -1)]
        source = next((f"environment variable {n}" for n in env_names
                       if n in environ or n.lower() in environ), None)
        if source is None:
            source = f"file {path}" if path is not None else "defaults"
        value = err.get("input")
        shown = "" if err["type"] == "missing" else f" = {value!r}"
        if err["type"] == "extra_forbidden":
            lines.append(f"unknown key '{key}' in {source}")
        else:
            lines.append(f"'{key}'{shown} in {source}: {err['msg']}")
    return "invalid configuration:\n  " + "\n  ".join(lines)


class _EnvironmentError(Exception):
    """A ``CONVOY_`` variable of a list or table setting is not JSON."""


def _is_complex(annotation: Any) -> bool:
    """A list, tuple, set, table or section: its environment value is JSON."""
    origin = typing.get_origin(annotation)
    if origin is Annotated:
        return _is_complex(typing.get_args(annotation)[0])
    if origin is typing.Union or origin is types.UnionType:
        return any(_is_complex(arg) for arg in typing.get_args(annotation))
    target = origin or annotation
    return isinstance(target, type) and (
        issubclass(target, BaseModel | Mapping) or target in (list, tuple, set, frozenset))


def _section_of(annotation: Any) -> type[BaseModel] | None:
    """The section (model) type of a field, if it is one (``X`` or ``X | None``)."""
    origin = typing.get_origin(annotation)
    if origin is Annotated:
        return _section_of(typing.get_args(annotation)[0])
    if origin is typing.Union or origin is types.UnionType:
        found = [t for t in map(_section_of, typing.get_args(annotation)) if t is not None]
        return found[0] if len(found) == 1 else None
    return annotation if isinstance(annotation, type) and issubclass(annotation, BaseModel) else None


def _environment(cls: type[BaseModel], environ: Mapping[str, str]) -> dict[str, Any]:
    """The values the ``CONVOY_`` variables give ``cls``, nested as the file's are.

    Names are case-insensitive; ``__`` descends into a section; the value of a list, table or
    section is JSON, any other is the string itself (pydantic converts it). A variable whose
    first part names no field of ``cls`` is not a setting and is ignored; an unknown key
    inside a section is kept, so validation reports it.

    Raises:
        _EnvironmentError: a list, table or section value is not JSON.
    """
    prefix = ENV_PREFIX.lower()
    named = []
    for name, raw in environ.items():
        if not name.lower().startswith(prefix):
            continue
        path = name.lower()[len(prefix):].split(ENV_DELIMITER)
        if all(path) and path[0] in cls.model_fields:
            named.append((path, name, raw))
    values: dict[str, Any] = {}
    # Shorter paths first, so CONVOY_ZENOH__LEASE_MS refines a CONVOY_ZENOH table.
    for path, name, raw in sorted(named, key=lambda item: len(item[0])):
        table = values
        section: type[BaseModel] | None = cls
        for part in path[:-1]:
            info = section.model_fields.get(part) if section is not None else None
            section = _section_of(info.annotation) if info is not None else None
            inner = table.get(part)
            if not isinstance(inner, dict):
                inner = table[part] = {}
            table = inner
        info = section.model_fields.get(path[-1]) if section is not None else None
        value: Any = raw
        if info is not None and raw and _is_complex(info.annotation):
            try:
                value = json.loads(raw)
            except json.JSONDecodeError as exc:
                raise _EnvironmentError(f"{name} is not JSON ({exc})") from None
        table[path[-1]] = _merged(table.get(path[-1]), value)
    return values


def _merged(base: Any, update: Any) -> Any:
    """``update`` over ``base``; tables are merged key by key, at every depth."""
    if isinstance(base, dict) and isinstance(update, dict):
        merged = dict(base)
        for key, value in update.items():
            merged[key] = _merged(merged.get(key), value)
        return merged
    return update


def load_settings(cls: type[S], path: Path | str | None = None) -> S:
    """Load ``cls`` from the TOML file ``path`` (optional) and the ``CONVOY_`` environment.

    Raises:
        ConfigError: the file is missing or not TOML, a key is unknown, or a value is invalid;
            the message names each offending key, its value and its source.
    """
    file_path = Path(path) if path is not None else None
    data = _read_toml(file_path) if file_path is not None else {}
    try:
        data = _merged(data, _environment(cls, os.environ))
    except _EnvironmentError as exc:
        names = sorted(n for n in os.environ if n.upper().startswith(ENV_PREFIX))
        raise ConfigError(
            f"invalid configuration in the environment ({', '.join(names) or 'none set'}): "
            f"{exc}; lists and tables must be JSON, e.g. "
            "CONVOY_ZENOH__CONNECT='[\"tcp/192.168.1.10:7447\"]'"
        ) from None
    try:
        return cls.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(_describe(exc, file_path, os.environ)) from None


def dump_default_toml(
    cls: type[BaseModel], *, header: str = "", overrides: Mapping[str, Any] | None = None
) -> str:
    """A commented TOML file of the defaults of ``cls`` (``convoy config dump``).

    ``overrides`` (nested dict) changes some defaults, e.g. ``{"role": "leader"}``. The
    environment is not read: the dump shows what a file would hold. Written with tomlkit,
    which keeps the comments and escapes every string; the result is parsed back as a check.
    """
    import tomlkit  # only where a file is written: a robot that reads its config never loads it

    doc = tomlkit.document()
    if header:
        for line in header.splitlines():
            doc.add(tomlkit.comment(line))
        doc.add(tomlkit.nl())
    instance = cls.model_validate(dict(overrides or {}))
    _dump_section(instance, doc)
    text = tomlkit.dumps(doc).rstrip() + "\n"
    tomllib.loads(text)
    return text


def _dump_section(model: BaseModel, container: Any) -> None:
    """Add ``model``'s fields to a tomlkit document or table: scalars, then tables, arrays."""
    import tomlkit

    fields = type(model).model_fields

    def kind(name: str) -> str:
        value = getattr(model, name)
        if isinstance(value, BaseModel):
            return "table"
        if isinstance(value, list) and value and all(isinstance(v, BaseModel) for v in value):
            return "array"
        return "scalar"

    for name, info in fields.items():
        if kind(name) != "scalar":
            continue
        value = getattr(model, name)
        if info.description:
            container.add(tomlkit.comment(info.description))
        if value is None:
            container.add(tomlkit.comment(f"{name} ="))
        else:
            container.add(name, _plain(value))
    for name in fields:
        if kind(name) == "table":
            container.add(name, _section_table(getattr(model, name)))
        elif kind(name) == "array":
            tables = tomlkit.aot()
            for item in getattr(model, name):
                tables.append(_section_table(item))
            container.add(name, tables)


def _section_table(model: BaseModel) -> Any:
    import tomlkit

    table = tomlkit.table()
    doc = (type(model).__doc__ or "").strip().splitlines()
    if doc:
        table.add(tomlkit.comment(doc[0]))
    _dump_section(model, table)
    return table


def to_toml(data: Mapping[str, Any]) -> str:
    """Write a plain nested dict as TOML: dicts become tables, lists of dicts arrays of tables.

    Used to write the config files a launcher generates (demo, tests); the result is checked
    by parsing it back.
    """
    import tomlkit

    text = tomlkit.dumps(_plain(data)).strip() + "\n"
    tomllib.loads(text)
    return text


def _plain(value: Any) -> Any:
    """``value`` in the types TOML has: paths as strings, tuples as lists, nested alike."""
    if isinstance(value, bool | int | float | str):
        return value
    if isinstance(value, Path):
        return str(value)
    if isinstance(value, Mapping):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_plain(v) for v in value]
    raise TypeError(f"cannot write {type(value).__name__} as TOML")
