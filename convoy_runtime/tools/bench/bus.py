"""``convoy bench bus``: what the project's Bus costs on top of raw Zenoh, and codec figures.

Set-up, as the deployment has it: a ``convoy router`` in its own process on a free loopback
port, and two client sessions in this process (a publisher and a subscriber) connected to it,
so every sample goes publisher → router → subscriber over TCP. Both measurements use the same
two sessions, the same QoS (the pose key's: reliable, interactive-high priority, drop, express)
and a payload of the same size, and they alternate in batches, so machine noise hits both alike:

- *raw*: ``bytes`` put on a raw ``zenoh`` publisher → the raw subscriber callback runs
  (no codec, no Bus code).
- *bus*: a :class:`PoseEstimate` through :meth:`Publisher.put` (JSON encode + transport) →
  the Bus subscription's callback receives the decoded message.

Latency is ``time.perf_counter_ns()`` taken just before the put and again in the callback; both
ends are in this process, so the clocks agree. One sample is in flight at a time, paced at
``rate_hz``, so queueing never inflates the figures.

Targets: bus p50 ≤ 1.15 × raw p50 in the same run and pose encode + decode ≤ 5 µs (issue #16,
the robot-side work); bus p99 ≤ 2 ms and a 682-beam scan ≤ 1600 bytes on the wire (the first
release's).
"""

from __future__ import annotations

import gc
import math
import os
import tempfile
import threading
import time
from collections.abc import Callable
from functools import partial
from pathlib import Path
from typing import TYPE_CHECKING, Any

from protocols import keys
from protocols import messages as m
from protocols.codec import decode, encode

if TYPE_CHECKING:
    from convoy_runtime.engine.bus.zenoh_bus import ZenohBus

__all__ = ["codec_figures", "paced_pose_codec_us", "print_bus_bench", "run_bus_bench",
           "sample_messages"]

FLEET = "bench"
BATCH = 10
"""Samples per batch; raw and bus batches alternate."""
WARMUP_SAMPLES = 50
"""Samples of each kind sent and thrown away first (routes, caches, allocator)."""
SAMPLE_TIMEOUT_S = 1.0
"""A sample not delivered within this is counted as lost."""
ROUTER_START_TIMEOUT_S = 15.0
CODEC_BUDGET_S = 0.25
"""Time spent timing the codec of each message type (at least ``CODEC_MIN_ITERATIONS``)."""
CODEC_MIN_ITERATIONS = 200

TARGET_RATIO_P50 = 1.15
TARGET_P99_US = 2000.0
TARGET_SCAN_BYTES = 1600
TARGET_POSE_CODEC_US = 5.0


def sample_messages() -> dict[str, m.Message]:
    """One realistic message of every type, keyed by ``KIND`` (the codec figures' inputs).

    The scan is a URG-04LX sweep (682 beams, 20 mm..5.6 m), the grid 200 × 200 cells of a
    mostly unknown map, the path 200 poses, the camera frame 4.5 kB (a 160 × 120 JPEG's size).
    """
    pose = m.Pose2D(x_m=3.1416, y_m=-1.4142, yaw_rad=0.7071)
    twist = m.Twist2D(v_mps=0.25, omega_radps=-0.12)
    header: dict[str, Any] = {"seq": 123456, "sender": "r1"}
    ranges = tuple(round(0.02 + 5.58 * abs(math.sin(i * 0.05)), 3) for i in range(682))
    cells = bytes(
        0xFF if (r * 200 + c) % 7 else (r * c) % 101 for r in range(200) for c in range(200)
    )
    samples: list[m.Message] = [
        m.PoseEstimate(pose=pose, twist=twist,
                       covariance=(1e-3, 1e-5, 0.0, 1e-5, 1e-3, 0.0, 0.0, 0.0, 2e-3), **header),
        m.Odometry(pose=pose, twist=twist, left_m=12.345, right_m=12.456, **header),
        m.LaserScan(angle_min_rad=-2.0944, angle_increment_rad=0.0061359, ranges_m=ranges,
                    odom_pose=pose, **header),
        # A 160 x 120 frame of the simulated camera is 3-6 kB of JPEG; the codec copies the
        # stream without looking inside, so its bytes need not be a decodable picture.
        m.CameraFrame(width=160, height=120,
                      data=m.JPEG_SOI + bytes((i * 37) % 251 for i in range(4500)), **header),
        m.VelocityCommand(v_mps=0.2, omega_radps=0.1, ttl_ms=300, **header),
        m.Path(poses=tuple(m.Pose2D(x_m=i * 0.05, y_m=math.sin(i * 0.05),
                                    yaw_rad=m.wrap_angle(0.1 * i))
                           for i in range(200)), goal_name="B", **header),
        m.GoalList(goals=tuple(m.Goal(name=n, x_m=float(i), y_m=-float(i))
                               for i, n in enumerate("ABCD")), **header),
        m.GoalStatus(goal_name="B", state=m.GoalState.REACHED, **header),
        m.MapSaveReply(ok=True, folder="/home/lab/maps/office", **header),
        m.MapCorrection(map_from_odom=pose, odom_stamp_ns=1_700_000_000_000_000_000, **header),
        m.RobotStatus(robot_id="r1", role=m.Role.FOLLOWER, state=m.RobotState.RUNNING, index=1,
                      predecessor="r0", convoy_id="main", topology_version=3,
                      link_ages_s={"predecessor": 0.05, "arduino": 0.02, "router": 0.1},
                      rejected={"serial:crc": 2}, pose=pose, v_mps=0.25, gap_m=0.6,
                      controller="default", **header),
        m.ConvoyTopology(version=3, columns=(m.Column(robots=("r0", "r1", "r2", "r3", "r4")),),
                         **header),
        m.TopologyRequest(op=m.TopologyOp.JOIN, robot="r5", after="r2", **header),
        m.OccupancyGrid(resolution_m=0.05, width=200, height=200, origin_x_m=-5.0,
                        origin_y_m=-5.0, cells=cells, **header),
        m.OperatorCommand(action=m.OperatorAction.HOLD, targets=("r1", "r2"), reason="test",
                          **header),
        m.GroundTruth(robot_id="r1", pose=pose, twist=twist, sim_time_s=12.5, **header),
        m.SimEvent(kind=m.SimEventKind.COLLISION_ROBOT, robots=("r1", "r2"), x_m=1.0, y_m=2.0,
                   sim_time_s=3.0, **header),
        m.SimControl(action=m.SimAction.UNPLUG, robot_id="r2", **header),
    ]
    by_kind = {msg.KIND: msg for msg in samples}
    missing = {t.KIND for t in m.MESSAGE_TYPES} - set(by_kind)
    if missing:
        raise RuntimeError(f"bench has no sample for message kinds {sorted(missing)}")
    return by_kind


def _time_per_call_us(fn: Callable[[], object]) -> float:
    """Mean wall time of ``fn()`` in µs over ``CODEC_BUDGET_S`` (at least a minimum count)."""
    for _ in range(10):
        fn()
    count = 0
    started = time.perf_counter_ns()
    deadline = started + int(CODEC_BUDGET_S * 1e9)
    while count < CODEC_MIN_ITERATIONS or time.perf_counter_ns() < deadline:
        fn()
        count += 1
    return (time.perf_counter_ns() - started) / count / 1000.0


def codec_figures() -> dict[str, dict[str, Any]]:
    """``encode_us``, ``decode_us`` (means, µs) and ``wire_bytes`` of every message type."""
    encode_us: dict[str, float] = {}
    decode_us: dict[str, float] = {}
    wire_bytes: dict[str, int] = {}
    for kind, msg in sample_messages().items():
        wire = encode(msg)
        encode_us[kind] = round(_time_per_call_us(partial(encode, msg)), 2)
        decode_us[kind] = round(_time_per_call_us(partial(decode, wire, type(msg))), 2)
        wire_bytes[kind] = len(wire)
    return {"encode_us": encode_us, "decode_us": decode_us, "wire_bytes": wire_bytes}


def paced_pose_codec_us(*, samples: int, rate_hz: float) -> dict[str, float]:
    """p50 of one pose encode and one decode when called once per ``1 / rate_hz`` (µs).

    This is the cost a publisher at ``rate_hz`` actually pays: between two calls the caches
    and branch predictors go cold, which a tight loop (:func:`codec_figures`) never sees.
    """
    msg = sample_messages()["pose"]
    wire = encode(msg)
    period_s = 1.0 / rate_hz
    encode_us: list[float] = []
    decode_us: list[float] = []
    for _ in range(samples):
        time.sleep(period_s)
        start = time.perf_counter_ns()
        encode(msg)
        encode_us.append((time.perf_counter_ns() - start) / 1000.0)
        time.sleep(period_s)
        start = time.perf_counter_ns()
        decode(wire, type(msg))
        decode_us.append((time.perf_counter_ns() - start) / 1000.0)
    encode_us.sort()
    decode_us.sort()
    return {"encode_us_p50": round(_percentile(encode_us, 50), 2),
            "decode_us_p50": round(_percentile(decode_us, 50), 2)}


def _percentile(sorted_values: list[float], q: float) -> float:
    """Nearest-rank percentile (``q`` in 0..100) of an ascending list."""
    if not sorted_values:
        return math.nan
    rank = max(1, math.ceil(q / 100.0 * len(sorted_values)))
    return sorted_values[min(rank, len(sorted_values)) - 1]


class _Probe:
    """One sample in flight: the callback stamps the arrival time and wakes the sender."""

    def __init__(self) -> None:
        self.arrived = threading.Event()
        self.recv_ns = 0

    def hit(self) -> None:
        self.recv_ns = time.perf_counter_ns()
        self.arrived.set()


def _start_router(log_dir: Path) -> tuple[Any, Any, str]:
    """A ``convoy router`` subprocess on a free loopback port: (group, child, endpoint)."""
    import convoy_runtime
    from convoy_runtime.engine.proc import (
        ProcessGroup,
        free_tcp_port,
        python_command,
        wait_for_port,
    )

    group = ProcessGroup(log_dir=log_dir)
    # The child imports this very checkout, installed or not.
    root = str(Path(convoy_runtime.__file__).resolve().parent.parent)
    pythonpath = os.pathsep.join(p for p in (root, os.environ.get("PYTHONPATH", "")) if p)
    for _attempt in range(3):
        port = free_tcp_port()
        endpoint = f"tcp/127.0.0.1:{port}"
        child = group.start(
            f"router-{port}",
            python_command("convoy_runtime.cli.main", "router", "--listen", endpoint),
            env={"PYTHONPATH": pythonpath},
        )
        if wait_for_port("127.0.0.1", port, timeout_s=ROUTER_START_TIMEOUT_S) and child.alive:
            return group, child, endpoint
        group.stop(child)
    group.stop_all()
    raise RuntimeError(f"the bench router did not start; see the logs in {log_dir}")


def run_bus_bench(*, samples: int = 2000, rate_hz: float = 500.0) -> dict[str, Any]:
    """Measure raw Zenoh vs Bus latency through a router subprocess, and the codecs.

    Args:
        samples: latency samples of each kind (raw and bus), after a warm-up.
        rate_hz: how often a sample is sent (one in flight at a time).

    Returns:
        One JSON-able dict: the router's endpoint and exit code (0: clean SIGTERM shutdown),
        latencies in µs (``raw_zenoh_latency_us_p50/_p99``,
        ``latency_us_p50/_p99``), ``ratio_p50``, lost samples, per-KIND ``encode_us`` /
        ``decode_us`` (means, µs) and ``wire_bytes``, ``scan_bytes`` (682-beam scan),
        ``pose_codec_paced_us`` (p50 of single calls paced at ``rate_hz``, µs), and
        ``targets``: name → {value, limit, pass}.
    """
    if samples < 1 or rate_hz <= 0:
        raise ValueError("samples must be >= 1 and rate_hz > 0")
    from convoy_runtime.engine.bus.zenoh_bus import ZenohBus
    from convoy_runtime.engine.config import ZenohSettings

    codec = codec_figures()
    paced = paced_pose_codec_us(samples=min(samples, 500), rate_hz=rate_hz)
    with tempfile.TemporaryDirectory(prefix="convoy-bench-bus-") as tmp:
        group, child, endpoint = _start_router(Path(tmp))
        router_exit_code: int | None = None
        try:
            settings = ZenohSettings(connect=[endpoint], connect_timeout_ms=5000,
                                     exit_on_connect_failure=True)
            pub_bus = ZenohBus(settings, node_id="bench-pub")
            try:
                sub_bus = ZenohBus(settings, node_id="bench-sub")
                try:
                    latency = _measure_latency(pub_bus, sub_bus, samples=samples,
                                               rate_hz=rate_hz)
                finally:
                    sub_bus.close()
            finally:
                pub_bus.close()
            # SIGTERM, then SIGKILL after a grace: 0 means the router shut down cleanly.
            router_exit_code = group.stop(child)
        finally:
            group.stop_all()

    pose_codec_us = codec["encode_us"]["pose"] + codec["decode_us"]["pose"]
    scan_bytes = codec["wire_bytes"]["scan"]
    ratio = latency["latency_us_p50"] / latency["raw_zenoh_latency_us_p50"]
    targets = {
        "bus_p50_vs_raw_p50": {"value": round(ratio, 3), "limit": TARGET_RATIO_P50,
                               "pass": ratio <= TARGET_RATIO_P50},
        "bus_p99_us": {"value": latency["latency_us_p99"], "limit": TARGET_P99_US,
                       "pass": latency["latency_us_p99"] <= TARGET_P99_US},
        "scan_bytes": {"value": scan_bytes, "limit": TARGET_SCAN_BYTES,
                       "pass": scan_bytes <= TARGET_SCAN_BYTES},
        "pose_encode_decode_us": {"value": round(pose_codec_us, 2),
                                  "limit": TARGET_POSE_CODEC_US,
                                  "pass": pose_codec_us <= TARGET_POSE_CODEC_US},
    }
    return {
        "samples": samples,
        "rate_hz": rate_hz,
        "router": endpoint,
        "router_exit_code": router_exit_code,
        **latency,
        "ratio_p50": round(ratio, 3),
        "encode_us": codec["encode_us"],
        "decode_us": codec["decode_us"],
        "wire_bytes": codec["wire_bytes"],
        "scan_bytes": scan_bytes,
        "pose_encode_decode_us": round(pose_codec_us, 2),
        "pose_codec_paced_us": paced,
        "targets": targets,
        "all_pass": all(t["pass"] for t in targets.values()),
    }


def _measure_latency(pub_bus: ZenohBus, sub_bus: ZenohBus, *, samples: int,
                     rate_hz: float) -> dict[str, Any]:
    """Alternate batches of raw and Bus samples over the same two sessions; µs figures."""
    import zenoh

    from convoy_runtime.engine.bus import Received

    bus_key = keys.robot_key(FLEET, "r1", "pose")
    raw_key = keys.robot_key(FLEET, "r2", "pose")
    qos = keys.qos_for(bus_key)
    bus_pub = pub_bus.publisher(bus_key, qos)
    # The raw path is a plain zenoh publisher with the same QoS as the Bus's, and bypasses
    # every line of Bus code: bytes in, callback out.
    raw_zpub = pub_bus.session.declare_publisher(
        raw_key,
        congestion_control=getattr(zenoh.CongestionControl, qos.congestion.name),
        priority=getattr(zenoh.Priority, qos.priority.name),
        express=qos.express,
        reliability=getattr(zenoh.Reliability, qos.reliability.name),
    )
    template = sample_messages()["pose"]
    # The bytes the Bus sends for this message (stamped with its session, a 19-digit number),
    # so both paths carry payloads of the same size to within the digits of ``seq``.
    raw_payload = bus_pub.payload(template)

    probe = _Probe()

    def on_bus(_item: Received[m.PoseEstimate]) -> None:
        probe.hit()

    def on_raw(_sample: zenoh.Sample) -> None:
        probe.hit()

    bus_sub = sub_bus.subscribe(bus_key, m.PoseEstimate, on_bus)
    raw_sub = sub_bus.session.declare_subscriber(raw_key, on_raw)
    period_ns = int(1e9 / rate_hz)
    seq = [0]
    sent_ns = [0]

    def send_bus() -> None:
        seq[0] += 1
        msg = template.model_copy(update={"seq": seq[0] % 2**32, "stamp_ns": time.time_ns()})
        start = time.perf_counter_ns()
        bus_pub.put(msg)
        sent_ns[0] = start

    def send_raw() -> None:
        start = time.perf_counter_ns()
        raw_zpub.put(raw_payload)
        sent_ns[0] = start

    def one(send: Callable[[], None], out: list[float] | None) -> bool:
        probe.arrived.clear()
        send()
        if not probe.arrived.wait(SAMPLE_TIMEOUT_S):
            return False
        if out is not None:
            out.append((probe.recv_ns - sent_ns[0]) / 1000.0)
        return True

    try:
        _await_route(one, send_bus)
        _await_route(one, send_raw)
        for send in (send_bus, send_raw):
            for _ in range(WARMUP_SAMPLES):
                one(send, None)
        raw_us: list[float] = []
        bus_us: list[float] = []
        lost = {"raw": 0, "bus": 0}
        gc.collect()
        next_ns = time.perf_counter_ns()
        while len(raw_us) + lost["raw"] < samples or len(bus_us) + lost["bus"] < samples:
            for name, send, out in (("raw", send_raw, raw_us), ("bus", send_bus, bus_us)):
                for _ in range(min(BATCH, samples - len(out) - lost[name])):
                    delay_s = (next_ns - time.perf_counter_ns()) / 1e9
                    if delay_s > 0:
                        time.sleep(delay_s)
                    next_ns = max(next_ns + period_ns, time.perf_counter_ns())
                    if not one(send, out):
                        lost[name] += 1
    finally:
        raw_sub.undeclare()
        raw_zpub.undeclare()
        bus_sub.close()
    raw_us.sort()
    bus_us.sort()
    return {
        "raw_zenoh_latency_us_p50": round(_percentile(raw_us, 50), 1),
        "raw_zenoh_latency_us_p99": round(_percentile(raw_us, 99), 1),
        "latency_us_p50": round(_percentile(bus_us, 50), 1),
        "latency_us_p99": round(_percentile(bus_us, 99), 1),
        "lost": lost,
        "payload_bytes": len(raw_payload),
    }


def _await_route(one: Callable[[Callable[[], None], list[float] | None], bool],
                 send: Callable[[], None], *, timeout_s: float = 10.0) -> None:
    """Send until the first sample arrives: the subscriber's interest reaches the publisher
    through the router asynchronously after it is declared."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if one(send, None):
            return
    raise RuntimeError(f"no sample crossed the router within {timeout_s} s")


def print_bus_bench(result: dict[str, Any]) -> None:
    """Print :func:`run_bus_bench`'s result as rich tables."""
    from rich.console import Console
    from rich.table import Table

    console = Console()
    lat = Table(title=f"Latency through a router on loopback ({result['samples']} samples each, "
                      f"{result['rate_hz']:g} Hz, {result['payload_bytes']} B payload)")
    lat.add_column("path")
    lat.add_column("p50 µs", justify="right")
    lat.add_column("p99 µs", justify="right")
    lat.add_column("lost", justify="right")
    lat.add_row("raw zenoh (bytes → callback)", f"{result['raw_zenoh_latency_us_p50']:.1f}",
                f"{result['raw_zenoh_latency_us_p99']:.1f}", str(result["lost"]["raw"]))
    lat.add_row("Bus (PoseEstimate, encode + decode)", f"{result['latency_us_p50']:.1f}",
                f"{result['latency_us_p99']:.1f}", str(result["lost"]["bus"]))
    console.print(lat)

    codec = Table(title="Codecs (mean per message)")
    codec.add_column("kind")
    codec.add_column("encode µs", justify="right")
    codec.add_column("decode µs", justify="right")
    codec.add_column("wire bytes", justify="right")
    for kind, enc in result["encode_us"].items():
        codec.add_row(kind, f"{enc:.2f}", f"{result['decode_us'][kind]:.2f}",
                      str(result["wire_bytes"][kind]))
    console.print(codec)
    paced = result["pose_codec_paced_us"]
    console.print(f"pose codec paced at {result['rate_hz']:g} Hz (cold caches): encode "
                  f"{paced['encode_us_p50']:.1f} µs, decode {paced['decode_us_p50']:.1f} µs (p50)")

    targets = Table(title="Targets")
    targets.add_column("target")
    targets.add_column("value", justify="right")
    targets.add_column("limit", justify="right")
    targets.add_column("result")
    for name, t in result["targets"].items():
        targets.add_row(name, f"{t['value']:g}", f"{t['limit']:g}",
                        "[green]pass[/]" if t["pass"] else "[red]FAIL[/]")
    console.print(targets)
