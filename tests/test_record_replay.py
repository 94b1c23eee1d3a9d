"""``convoy record`` / ``convoy replay``: a recorded demo replayed into a fresh router matches."""

from __future__ import annotations

import io
import itertools
import json
import threading
import time
from pathlib import Path

import pytest

from convoy_runtime.bus import MemoryBus
from convoy_runtime.bus.zenoh_bus import ZenohBus
from convoy_runtime.config import ZenohSettings
from convoy_runtime.operator import OperatorError, RecordingError
from convoy_runtime.operator.record import (
    BINARY_ENCODING,
    McapRecorder,
    attach,
    read_recording,
    recording_info,
    sender_header,
)
from convoy_runtime.operator.replay import replay
from convoy_runtime.operator.status import StatusBoard
from protocols.codec import encode
from protocols.keys import robot_key
from protocols.messages import LaserScan, Pose2D, PoseEstimate
from tests.conftest import start_router, stop_router, wait_until
from tests.operator_run import ROBOTS, shared_live_run

RATE = 4.0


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
    pose = PoseEstimate(pose=Pose2D(x_m=2.0), stamp_ns=1_000, seq=3, sender="r0")
    net_bus.publish(robot_key("lab", "r0", "pose"), pose)
    scan = LaserScan(angle_min_rad=0.0, angle_increment_rad=0.1, ranges_m=(0.5,), stamp_ns=2_000)
    net_bus.publish(robot_key("lab", "r0", "scan"), scan)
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

            listener.subscribe_raw("convoy/@v1/demo/**", on_sample)
            board = StatusBoard(listener, "demo")
            seen_present: set[str] = set()

            def watch() -> None:
                while not done.is_set():
                    seen_present.update(r.robot_id for r in board.snapshot().robots)
                    done.wait(0.1)

            done = threading.Event()
            watcher = threading.Thread(target=watch)
            watcher.start()
            time.sleep(0.5)  # let the router learn the subscriber before the first put
            stats = replay(player, run.mcap, stop=threading.Event(), rate=RATE)
            assert wait_until(lambda: len(got) >= len(recorded), timeout_s=5.0)
            done.set()
            watcher.join(timeout=5)
            board.close()
        finally:
            player.close()
            listener.close()
    finally:
        stop_router(router)

    assert stats.messages == len(recorded)
    assert sorted(seen_present) == ROBOTS, "replayed liveliness tokens were not seen"
    # Same keys, same bytes, same order on every key.
    for key in keys:
        sent = [m.payload for m in recorded if m.key == key]
        received = [p for k, p, _ in got if k == key]
        assert received == sent, key
    # Pair the i-th payload received on a key with the i-th recorded on it (some payloads
    # repeat byte for byte, e.g. the demo's topology).
    rx_times: dict[str, list[int]] = {}
    rx_index: dict[str, list[int]] = {}
    for i, (k, _, t) in enumerate(got):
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
    # Paced by log time / rate, within a tolerance for two busy cores.
    t0_log, t0_rx = recorded[0].log_time_ns, rx[0]
    late = [abs((t - t0_rx) - (m.log_time_ns - t0_log) / RATE) * 1e-9
            for m, t in zip(recorded, rx, strict=True)]
    assert max(late) < 0.3, max(late)
    assert stats.wall_s == pytest.approx(info.duration_s / RATE, abs=0.5)
