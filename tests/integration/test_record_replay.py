"""``convoy record`` / ``convoy replay``: a recorded demo replayed into a fresh router matches."""

from __future__ import annotations

import io
import itertools
import json
import threading
import time
from pathlib import Path

import pytest
import zenoh

from convoy_runtime.engine.bus import MemoryBus, Subscription
from convoy_runtime.engine.bus.zenoh_bus import ZenohBus
from convoy_runtime.engine.config import ZenohSettings
from convoy_runtime.tools.operator import OperatorError, RecordingError
from convoy_runtime.tools.operator.record import (
    BINARY_ENCODING,
    McapRecorder,
    attach,
    read_recording,
    recording_info,
    sender_header,
)
from convoy_runtime.tools.operator.replay import replay
from convoy_runtime.tools.operator.status import StatusBoard
from protocols.codec import encode
from protocols.keys import robot_key
from protocols.messages import LaserScan, Pose2D, PoseEstimate
from tests.conftest import start_router, stop_router, wait_until
from tests.operator_run import ROBOTS, shared_live_run

RATE = 4.0
#: Not in the recording, under the listener's subscription: proves the route before the replay.
PROBE_KEY = "convoy/@v1/demo/test/route-probe"


class _BlockingPlayer:
    """The player's bus, with puts that wait when the router falls behind instead of dropping.

    ``ZenohBus.put_raw`` drops a put when its queue is full (Zenoh's default congestion
    control): with the router or the listener descheduled for a few hundred ms on a loaded
    machine, a ~250 kB/s replay then loses messages, the transport's choice, not the replay's.
    The pacing checks allow for the wait, as for any stall.
    """

    def __init__(self, bus: ZenohBus) -> None:
        self._bus = bus

    def put_raw(self, key: str, payload: bytes) -> None:
        self._bus.session.put(key, payload, congestion_control=zenoh.CongestionControl.BLOCK)

    def declare_token(self, key: str) -> Subscription:
        return self._bus.declare_token(key)


def test_a_looped_replay_is_delivered_in_every_pass(tmp_path: Path) -> None:
    # Subscribers drop a publisher's samples older than those they have seen; each later pass
    # is sent as a later boot, so a viewer that stays up sees every pass.
    robots = MemoryBus("r0")
    path = tmp_path / "loop.mcap"
    rec = McapRecorder(path, fleet="lab")
    subs = attach(robots, rec, "lab")
    for i in range(3):
        robots.publish(robot_key("lab", "r0", "pose"), PoseEstimate(pose=Pose2D(x_m=float(i))))
        robots.publish(robot_key("lab", "r0", "scan"), LaserScan(
            angle_min_rad=0.0, angle_increment_rad=0.1, ranges_m=(float(i + 1),)))
    for sub in subs:
        sub.close()
    rec.close()
    viewer = MemoryBus("viz")
    poses: list[float] = []
    scans: list[float] = []
    viewer.subscribe(robot_key("lab", "r0", "pose"), PoseEstimate,
                     lambda r: poses.append(r.msg.pose.x_m))
    viewer.subscribe(robot_key("lab", "r0", "scan"), LaserScan,
                     lambda r: scans.append(r.msg.ranges_m[0]))
    stop = threading.Event()
    stats = replay(viewer, path, stop=stop, rate=50.0, loop=True,
                   on_progress=lambda _t, st: stop.set() if st.passes >= 2 else None)
    assert stats.messages == 12  # two passes of 6 (a third was stopped before its first)
    assert poses == [0.0, 1.0, 2.0] * 2
    assert scans == [1.0, 2.0, 3.0] * 2
    assert viewer.stats.snapshot() == {}
    # The bytes themselves are a replay for a subscriber that saw them: dropped and counted.
    for msg in read_recording(path):
        if msg.key.endswith("/pose"):
            viewer.put_raw(msg.key, msg.payload)
    assert len(poses) == 6 and viewer.stats.snapshot() == {"pose:replay": 3}


def test_sender_header_reads_json_and_binary_stamps() -> None:
    pose = PoseEstimate(pose=Pose2D(x_m=1.0), stamp_ns=123_456_789_012, seq=42, sender="r1")
    assert sender_header(encode(pose), "pose") == (123_456_789_012, 42)
    scan = LaserScan(angle_min_rad=-1.0, angle_increment_rad=0.01, ranges_m=(1.0, 2.0),
                     stamp_ns=987, seq=7, sender="r0")
    assert sender_header(encode(scan), "scan") == (987, 7)
    assert sender_header(b"garbage", "pose") == (None, 0)
    assert sender_header(b"garbage", "scan") == (None, 0)


def test_recorder_writes_schemas_channels_and_times(tmp_path: Path) -> None:
    net_bus = MemoryBus("robots")
    path = tmp_path / "unit.mcap"
    rec = McapRecorder(path, fleet="lab")
    subs = attach(net_bus, rec, "lab")
    token = net_bus.declare_token(robot_key("lab", "r0", "alive"))
    # The bytes a robot sent (the bus stamps seq 3 on its fourth pose): the recording keeps
    # the envelope as it was on the wire.
    pose = PoseEstimate(pose=Pose2D(x_m=2.0), stamp_ns=1_000, seq=3, sender="r0", session=7)
    net_bus.put_raw(robot_key("lab", "r0", "pose"), encode(pose))
    scan = LaserScan(angle_min_rad=0.0, angle_increment_rad=0.1, ranges_m=(0.5,), stamp_ns=2_000,
                     sender="r0", session=7)
    net_bus.put_raw(robot_key("lab", "r0", "scan"), encode(scan))
    net_bus.put_raw("convoy/@v1/lab/r0/pose", b"{not json")
    token.close()
    for sub in subs:
        sub.close()
    stats = rec.close()
    assert (stats.messages, stats.presence_events, stats.unstamped) == (3, 2, 1)

    from mcap.reader import make_reader

    with path.open("rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None
        schemas = {s.name: s for s in summary.schemas.values()}
        messages = list(reader.iter_messages(log_time_order=True))
    assert schemas["convoy.v1.PoseEstimate"].encoding == "jsonschema"
    assert json.loads(schemas["convoy.v1.PoseEstimate"].data)["title"] == "PoseEstimate"
    assert schemas["convoy.v1.LaserScan"].encoding == BINARY_ENCODING
    assert b"millimetres" in schemas["convoy.v1.LaserScan"].data
    by_topic = [(c.topic, c.message_encoding, m.publish_time, m.sequence, bytes(m.data))
                for _, c, m in messages]
    assert ("convoy/@v1/lab/r0/pose", "json", 1_000, 3, encode(pose)) in by_topic
    assert ("convoy/@v1/lab/r0/scan", BINARY_ENCODING, 2_000, 0, encode(scan)) in by_topic
    bad = next(m for _, c, m in messages if bytes(m.data) == b"{not json")
    assert bad.publish_time == bad.log_time
    assert [bytes(m.data) for _, c, m in messages if c.topic.endswith("alive")] == [b"+", b"-"]


def test_unreadable_recordings_raise_recording_error(tmp_path: Path) -> None:
    with pytest.raises(RecordingError, match="does not exist"):
        recording_info(tmp_path / "missing.mcap")
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"this is not mcap at all" * 10)
    with pytest.raises(RecordingError, match="not a readable MCAP"):
        list(read_recording(junk))
    with pytest.raises(RecordingError):
        replay(MemoryBus(), junk, stop=threading.Event(), rate=1.0)
    with pytest.raises(OperatorError, match="rate must be > 0"):
        replay(MemoryBus(), junk, stop=threading.Event(), rate=0.0)


def test_recorder_accepts_an_open_stream() -> None:
    buf = io.BytesIO()
    rec = McapRecorder(buf, fleet="lab")
    rec.add("convoy/@v1/lab/r0/pose", encode(PoseEstimate(pose=Pose2D())), time.time_ns())
    assert rec.close().messages == 1
    assert buf.getvalue().startswith(b"\x89MCAP")


@pytest.mark.integration
@pytest.mark.timeout(150)
def test_recorded_demo_replays_byte_for_byte(tmp_path_factory: pytest.TempPathFactory,
                                             tmp_path: Path) -> None:
    run = shared_live_run(Path(tmp_path_factory.getbasetemp()) / "operator-run")
    assert run.record_rc == 0, run.record_stdout
    assert "recorded" in run.record_stdout and str(run.mcap) in run.record_stdout.replace("\n", "")
    info = recording_info(run.mcap)
    assert info.fleet == "demo" and info.duration_s > 8.0
    recorded = [m for m in read_recording(run.mcap) if m.encoding != "convoy-presence"]
    keys = {m.key for m in recorded}
    for rid in ROBOTS:
        assert {robot_key("demo", rid, s) for s in ("pose", "odom", "status")} <= keys
        assert f"convoy/@v1/demo/sim/truth/{rid}" in keys
    assert all(m.publish_time_ns <= m.log_time_ns + 10**9 for m in recorded)

    router = start_router(tmp_path)
    got: list[tuple[str, bytes, int]] = []
    lock = threading.Lock()
    try:
        listener = ZenohBus(ZenohSettings(connect=[router.endpoint]), node_id="listener")
        player = ZenohBus(ZenohSettings(connect=[router.endpoint]), node_id="player")
        try:
            def on_sample(key: str, payload: bytes) -> None:
                with lock:
                    got.append((key, payload, time.monotonic_ns()))

            # The board first, so its subscriptions are declared before the probe below finds
            # the route of the raw one.
            board = StatusBoard(listener, "demo")
            listener.subscribe_raw("convoy/@v1/demo/**", on_sample)
            seen_present: set[str] = set()

            def watch() -> None:
                while not done.is_set():
                    seen_present.update(r.robot_id for r in board.snapshot().robots)
                    done.wait(0.1)

            def probe_arrived() -> bool:
                player.put_raw(PROBE_KEY, b"probe")
                with lock:
                    return any(k == PROBE_KEY for k, _, _ in got)

            def replayed_count() -> int:
                with lock:
                    return sum(1 for k, _, _ in got if k != PROBE_KEY)

            done = threading.Event()
            watcher = threading.Thread(target=watch, daemon=True)
            watcher.start()
            try:
                # Until the router routes the player's puts to the listener, they are dropped.
                assert wait_until(probe_arrived, timeout_s=20.0, poll_s=0.05), "no route"
                called_ns = time.monotonic_ns()
                stats = replay(_BlockingPlayer(player), run.mcap, stop=threading.Event(),
                               rate=RATE)
                assert wait_until(lambda: replayed_count() >= len(recorded), timeout_s=20.0), (
                    f"{replayed_count()} of {len(recorded)} replayed messages arrived")
            finally:
                done.set()
                watcher.join(timeout=5)
                board.close()
        finally:
            player.close()
            listener.close()
    finally:
        stop_router(router)

    replayed = [g for g in got if g[0] != PROBE_KEY]
    assert stats.messages == len(recorded)
    assert sorted(seen_present) == ROBOTS, "replayed liveliness tokens were not seen"
    # Same keys, same bytes, same order on every key.
    for key in keys:
        sent = [m.payload for m in recorded if m.key == key]
        received = [p for k, p, _ in replayed if k == key]
        assert received == sent, key
    # Pair the i-th payload received on a key with the i-th recorded on it (some payloads
    # repeat byte for byte, e.g. the demo's topology).
    rx_times: dict[str, list[int]] = {}
    rx_index: dict[str, list[int]] = {}
    for i, (k, _, t) in enumerate(replayed):
        rx_times.setdefault(k, []).append(t)
        rx_index.setdefault(k, []).append(i)
    nth: dict[str, int] = {}
    order, rx = [], []
    for m in recorded:
        n = nth.get(m.key, 0)
        nth[m.key] = n + 1
        order.append(rx_index[m.key][n])
        rx.append(rx_times[m.key][n])
    # The interleaving of keys is kept too (nearly: two keys put within microseconds may swap).
    swaps = sum(1 for a, b in itertools.pairwise(order) if b < a)
    assert swaps <= len(order) * 0.02, swaps
    # Paced by log time / rate: each message is put at start + (log time - first log time) / RATE.
    # A stall of the player, the router or the listener delays messages and never advances
    # them, so the checks are: exact where a stall cannot matter, robust where it can.
    due_s = [(m.log_time_ns - info.start_ns) * 1e-9 / RATE for m in recorded]
    late_s = [(t - called_ns) * 1e-9 - d for d, t in zip(due_s, rx, strict=True)]
    # Never early: nothing arrives before its schedule, counted from the call to replay().
    assert min(late_s) > -1e-3, min(late_s)
    # No drift: the least delayed message of the last third of the schedule is as late as that
    # of the first third (a stall delays a stretch of messages, never a whole third), within
    # 5 % of the time between them: the replay keeps the pace of log time / RATE.
    third = len(due_s) // 3
    first = min(zip(late_s[:third], due_s[:third], strict=True))
    last = min(zip(late_s[-third:], due_s[-third:], strict=True))
    drift = (last[0] - first[0]) / (last[1] - first[1])
    assert abs(drift) < 0.05, (drift, first, last)
    # Prompt, counted from the least delayed message: a quarter of the messages arrive within
    # 50 ms of their schedule. Puts bunched every P seconds make that quartile P / 4 late (so
    # P >= 0.2 s fails; the old max < 0.3 s let P < 0.3 s through), while stalls have to delay
    # three quarters of the replay to move it. Nothing is held back for long either: a stall
    # delays a message by at most its own length.
    lateness = sorted(late - min(late_s) for late in late_s)
    assert lateness[len(lateness) // 4] < 0.05, lateness[len(lateness) // 4]
    assert lateness[-1] < 2.0, lateness[-1]
    # The replay lasts the recording's span / RATE: never less, and not much more.
    span_s = info.duration_s / RATE
    assert span_s - 1e-3 <= stats.wall_s < span_s + 1.5, (stats.wall_s, span_s)


def test_cli_replay_puts_a_recording_on_a_router_and_says_how_much(tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from convoy_runtime.cli.main import app

    robots = MemoryBus("r0")
    path = tmp_path / "small.mcap"
    rec = McapRecorder(path, fleet="lab")
    subs = attach(robots, rec, "lab")
    for i in range(4):
        robots.publish(robot_key("lab", "r0", "pose"), PoseEstimate(pose=Pose2D(x_m=float(i))))
    for sub in subs:
        sub.close()
    rec.close()
    router = start_router(tmp_path)
    try:
        result = CliRunner().invoke(app, ["replay", str(path), "--rate", "20",
                                          "--connect", router.endpoint])
    finally:
        stop_router(router)
    assert result.exit_code == 0, result.output
    assert "replayed 4 messages" in result.output and "1 pass(es)" in result.output
