"""Camera monitoring: the CameraFrame codec, the TCP framing, the simulated camera's picture,
the streamer's rate and back-pressure, and the path world → agent → bus → Foxglove / MCAP."""

from __future__ import annotations

import io
import itertools
import json
import socket
import struct
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from PIL import Image as PilImage
from pydantic import ValidationError

from convoy_runtime.engine.bus import MemoryBus, MemoryNetwork, Received
from convoy_runtime.engine.config import AgentSettings, CameraSettings
from convoy_runtime.tools.bench.camera import run_camera_bench
from convoy_runtime.tools.sim.virtual_camera import (
    CEILING_RGB,
    FLOOR_RGB,
    CameraRenderer,
    VirtualCameraServer,
    encode_jpeg,
)
from convoy_runtime.tools.sim.world_config import WorldSettings
from convoy_runtime.tools.sim.world_runner import WorldRunner
from protocols import camera_link
from protocols.codec import decode, encode
from protocols.errors import DecodeError
from protocols.keys import QOS_BULK, ROBOT_SUBJECTS, robot_key
from protocols.messages import JPEG_SOI, MAX_IMAGE_BYTES, CameraFrame
from robots.camera import (
    CameraError,
    CameraSource,
    CameraStreamer,
    Image,
    OpenCvSource,
    PiCamera2Source,
    TcpJpegSource,
    make_source,
    start_camera,
)
from tests.conftest import free_port, wait_until

pytestmark = pytest.mark.timeout(60)

FLEET = "lab"


def _jpeg(width: int = 32, height: int = 24, rgb: tuple[int, int, int] = (200, 30, 30)) -> bytes:
    return encode_jpeg(np.full((height, width, 3), rgb, dtype=np.uint8), quality=80)


def _decode_jpeg(data: bytes) -> Any:
    return np.asarray(PilImage.open(io.BytesIO(data)).convert("RGB"), dtype=np.int16)


FRAME = CameraFrame(width=32, height=24, data=_jpeg(), seq=7, sender="r2", stamp_ns=123)


# -- protocol ------------------------------------------------------------------------------------


def test_the_camera_key_is_bulk_and_the_frame_binary() -> None:
    spec = ROBOT_SUBJECTS["camera"]
    assert spec.payload == CameraFrame.KIND == "camera"
    assert spec.qos == QOS_BULK
    assert CameraFrame.ENCODING == "binary"
    assert robot_key(FLEET, "r2", "camera") == "convoy/@v1/lab/r2/camera"


def test_codec_round_trip_keeps_the_jpeg_bytes() -> None:
    wire = encode(FRAME)
    assert wire[:3] == b"CV\x03"
    assert decode(wire, CameraFrame) == FRAME
    assert wire.endswith(FRAME.data)
    assert len(wire) == len(FRAME.data) + 36  # header with a 2-character sender + 9-byte body


def _reason(wire: bytes) -> str:
    with pytest.raises(DecodeError) as info:
        decode(wire, CameraFrame)
    return info.value.reason


def test_codec_refuses_truncated_trailing_oversized_and_foreign_frames() -> None:
    wire = encode(FRAME)
    for cut in range(len(wire)):
        assert _reason(wire[:cut]) in {"truncated", "malformed"}, cut
    assert _reason(wire + b"\x00") == "malformed"
    body_at = len(wire) - len(FRAME.data) - 9
    bad_format = bytearray(wire)
    bad_format[body_at] = 9
    assert _reason(bytes(bad_format)) == "malformed"
    huge = bytearray(wire)
    struct.pack_into("<I", huge, body_at + 5, MAX_IMAGE_BYTES + 1)
    assert _reason(bytes(huge)) == "oversized"
    not_jpeg = wire[:body_at + 9] + b"\x00\x00" + FRAME.data[2:]
    assert _reason(not_jpeg) == "invalid"
    zero_width = bytearray(wire)
    struct.pack_into("<H", zero_width, body_at + 1, 0)
    assert _reason(bytes(zero_width)) == "range:width"  # named by the field it breaks
    wrong_version = bytearray(wire)
    wrong_version[3] = 2
    assert _reason(bytes(wrong_version)) == "version"


def test_the_model_refuses_what_is_not_a_small_jpeg() -> None:
    with pytest.raises(ValidationError, match="start-of-image"):
        CameraFrame(width=1, height=1, data=b"\x89PNG....")
    with pytest.raises(ValidationError):
        CameraFrame(width=1, height=1, data=JPEG_SOI + bytes(MAX_IMAGE_BYTES))
    with pytest.raises(ValidationError):
        CameraFrame(width=1, height=1, data=FRAME.data, format="png")


def test_the_tcp_framing_and_the_jpeg_size() -> None:
    data = _jpeg(40, 30)
    framed = camera_link.frame(data)
    assert framed[:4] == struct.pack(">I", len(data)) and framed[4:] == data
    assert camera_link.jpeg_size(data) == (40, 30)
    with pytest.raises(DecodeError):
        camera_link.frame(b"")
    with pytest.raises(DecodeError):
        camera_link.frame(b"GIF89a")
    with pytest.raises(DecodeError) as info:
        camera_link.check_length(MAX_IMAGE_BYTES + 1)
    assert info.value.reason == "oversized"
    with pytest.raises(DecodeError) as info:
        camera_link.jpeg_size(data[:10])
    assert info.value.reason == "truncated"


@given(data=st.binary(max_size=300))
def test_jpeg_size_raises_only_decode_error(data: bytes) -> None:
    for candidate in (data, JPEG_SOI + data):
        try:
            width, height = camera_link.jpeg_size(candidate)
        except DecodeError:
            continue
        assert width > 0 and height > 0


# -- the simulated camera ------------------------------------------------------------------------


def _wall_rows(jpeg: bytes, column: int) -> int:
    """How many rows of ``column`` are neither ceiling nor floor (the drawn slice)."""
    picture = _decode_jpeg(jpeg)[:, column]
    background = np.array([CEILING_RGB, FLOOR_RGB], dtype=np.int16)
    distance = np.abs(picture[:, None, :] - background[None, :, :]).max(axis=2).min(axis=1)
    return int((distance > 40).sum())


def test_a_nearer_wall_is_drawn_taller() -> None:
    renderer = CameraRenderer(width=160, height=120)
    heights = []
    for distance_m in (1.2, 2.4, 4.0):  # all three slices fit in the picture
        wall = [(distance_m, -5.0, distance_m, 5.0)]
        jpeg = renderer.render_jpeg(0.0, 0.0, 0.0, walls=wall, obstacles=[], robots=[])
        assert camera_link.jpeg_size(jpeg) == (160, 120)
        heights.append(_wall_rows(jpeg, 80))
    assert heights[0] > heights[1] > heights[2] > 0, heights
    # Height ~ 1/distance: twice as far, about half as tall (JPEG edges blur a row or two).
    assert heights[1] == pytest.approx(heights[0] / 2, abs=3)


def test_a_robot_ahead_is_red_in_front_of_the_wall_and_nothing_is_behind_the_camera() -> None:
    renderer = CameraRenderer(width=160, height=120)
    wall = [(3.0, -5.0, 3.0, 5.0)]
    jpeg = renderer.render_jpeg(0.0, 0.0, 0.0, walls=wall, obstacles=[],
                                robots=[(0.8, 0.0, 0.1), (-1.0, 0.0, 0.1)])
    centre = _decode_jpeg(jpeg)[60, 78:83].mean(axis=0)
    assert centre[0] > 150 and centre[1] < 90 and centre[2] < 90, centre  # red robot body
    edge = _decode_jpeg(jpeg)[60, 5]
    assert abs(int(edge[0]) - int(edge[1])) < 25  # grey wall beside it
    looking_back = renderer.render_jpeg(0.0, 0.0, 3.14159, walls=[], obstacles=[], robots=[])
    assert _wall_rows(looking_back, 80) == 0  # open floor: only ceiling and floor


def test_camera_bench_reports_the_cost_of_a_frame() -> None:
    # The cost itself is a figure of `convoy bench camera`, not a bound of the test suite.
    figures = run_camera_bench(frames=5, width=64, height=48, rate_hz=4.0)
    assert (figures["frames"], figures["width"], figures["height"]) == (5, 64, 48)
    assert 0 < figures["render_cpu_ms_p50"] <= figures["render_cpu_ms_p95"]
    assert figures["render_cpu_ms_p95"] <= figures["render_cpu_ms_max"]
    assert figures["first_frame_cpu_ms"] > 0 and figures["jpeg_bytes_mean"] > 100
    assert figures["core_percent_at_rate"] == pytest.approx(
        figures["render_cpu_ms_mean"] * 4.0 / 10.0, abs=2e-3)
    with pytest.raises(ValueError, match="frames"):
        run_camera_bench(frames=0)


# -- the streamer --------------------------------------------------------------------------------


class FakeSource(CameraSource):
    """Images on demand; ``fail_grabs`` grabs fail first, ``fail_opens`` opens fail first."""

    def __init__(self, *, fail_opens: int = 0, fail_grabs: int = 0) -> None:
        self.data = _jpeg(16, 16)
        self.fail_opens = fail_opens
        self.fail_grabs = fail_grabs
        self.opens = 0
        self.closes = 0
        self.grabs = 0

    @property
    def name(self) -> str:
        return "fake"

    def open(self) -> None:
        self.opens += 1
        if self.fail_opens:
            self.fail_opens -= 1
            raise CameraError("no camera on this bench")

    def grab(self, timeout_s: float) -> Image:
        self.grabs += 1
        if self.fail_grabs:
            self.fail_grabs -= 1
            raise CameraError("cable wobbles")
        return Image(self.data, 16, 16)

    def close(self) -> None:
        self.closes += 1


def _collect(bus: MemoryBus, robot: str = "r2") -> list[Received[CameraFrame]]:
    got: list[Received[CameraFrame]] = []
    bus.subscribe(robot_key(FLEET, robot, "camera"), CameraFrame, got.append)
    return got


class GatedSource(FakeSource):
    """A :class:`FakeSource` whose ``open()`` waits until ``gate`` is set (a camera that takes
    its time to appear); it notes on which thread it was opened."""

    def __init__(self) -> None:
        super().__init__()
        self.gate = threading.Event()
        self.opened_on: list[str] = []

    def open(self) -> None:
        self.opened_on.append(threading.current_thread().name)
        self.gate.wait(timeout=30.0)
        super().open()


def _on_grid(gaps_s: list[float], period_s: float) -> list[float]:
    """The gaps that are one period (±20 ms: the scheduling jitter of an unstalled thread)."""
    return [g for g in gaps_s if abs(g - period_s) <= 0.02]


def test_the_streamer_publishes_at_its_rate() -> None:
    rate_hz, period_s = 10.0, 0.1
    net = MemoryNetwork()
    got = _collect(MemoryBus("viewer", net))
    source = GatedSource()
    readings_ns: list[int] = []

    def stamp_ns() -> int:  # the streamer reads its clock once per grab: this logs each grab
        readings_ns.append(time.monotonic_ns())
        return readings_ns[-1]

    streamer = CameraStreamer(source, MemoryBus("r2", net), robot_key(FLEET, "r2", "camera"),
                              sender="r2", rate_hz=rate_hz, stamp_ns=stamp_ns)
    # start() must not wait for the camera: open() blocks until the gate opens, and only this
    # timer opens it before the test does, so a start() that waited would return after it.
    timer = threading.Timer(3.0, source.gate.set)
    timer.start()
    try:
        streamer.start()
        returned_before_open = not source.gate.is_set()
        opening = wait_until(lambda: bool(source.opened_on), timeout_s=10.0)
    finally:
        timer.cancel()
    assert returned_before_open, "start() must not wait for the camera to open"
    assert opening and source.opened_on[0] != threading.current_thread().name, source.opened_on

    def published_gaps_s() -> list[float]:
        stamps = [r.msg.stamp_ns for r in list(got)]
        return [(b - a) * 1e-9 for a, b in itertools.pairwise(stamps)]

    began_s = time.monotonic()
    source.gate.set()
    # Observe until ten frames have followed their predecessor by one period. A stalled thread
    # only postpones that (a stall disturbs at most two gaps: a long one and, as the loop
    # re-phases, a short one), a streamer at another rate or one that sends late never gets
    # there.
    wait_until(lambda: len(_on_grid(published_gaps_s(), period_s)) >= 10, timeout_s=15.0)
    streamer.stop()
    window_s = time.monotonic() - began_s

    # The grab loop: paced, not bursty. A stall disturbs two gaps at most and delays grabs but
    # never adds one: at most one grab per period from the first (+1: after the slow open()
    # the loop re-phases with an immediate second grab).
    grab_gaps_s = [(b - a) * 1e-9 for a, b in itertools.pairwise(readings_ns)]
    assert len(_on_grid(grab_gaps_s, period_s)) * 3 >= len(grab_gaps_s), grab_gaps_s
    assert len(readings_ns) <= window_s * rate_hz + 2, (len(readings_ns), window_s)
    assert len(readings_ns) >= window_s * rate_hz / 3, (len(readings_ns), window_s)
    # The send thread: a grabbed frame goes out at once (or is replaced by a newer one), so
    # published frames too follow each other by one period.
    gaps_s = published_gaps_s()
    assert len(_on_grid(gaps_s, period_s)) >= 10, gaps_s
    assert [r.msg.seq for r in got] == list(range(len(got)))
    assert all(r.msg.sender == "r2" and r.msg.data == source.data for r in got)
    stamps = [r.msg.stamp_ns for r in got]
    assert stamps == sorted(set(stamps)) and set(stamps) <= set(readings_ns)
    stats = streamer.stats
    assert stats.published == len(got) and stats.errors == 0, stats
    assert stats.grabbed == len(readings_ns), stats
    # Every grab is published or dropped; one may still sit in the mailbox at stop().
    assert stats.grabbed - 1 <= stats.published + stats.dropped <= stats.grabbed, stats
    assert source.closes >= 1 and not any(
        t.name.startswith("camera-") and t.is_alive() for t in threading.enumerate())


def test_a_slow_bus_drops_frames_and_never_slows_the_grabbing() -> None:
    block_s = 5.0
    net = MemoryNetwork()
    viewer = MemoryBus("viewer", net)
    delivered: list[int] = []
    congested = threading.Event()
    release = threading.Event()

    def slow(rec: Received[CameraFrame]) -> None:
        # MemoryBus delivers on the publisher's thread: a link congested for block_s per frame.
        congested.set()
        release.wait(block_s)
        delivered.append(rec.msg.seq)

    viewer.subscribe(robot_key(FLEET, "r2", "camera"), CameraFrame, slow)
    streamer = CameraStreamer(FakeSource(), MemoryBus("r2", net),
                              robot_key(FLEET, "r2", "camera"), sender="r2", rate_hz=20.0)
    # A stand-in for the control loop at 100 Hz, reading the camera's counters as a status
    # report would: neither may ever wait for the camera.
    ticks: list[float] = []
    stop = threading.Event()

    def control_loop() -> None:
        while not stop.wait(0.01):
            _ = streamer.stats  # a snapshot: it must not wait for a publish
            ticks.append(time.monotonic())

    loop = threading.Thread(target=control_loop, name="control")
    # Should reading the counters wait for the bus, this ends the congestion after the grabs'
    # deadline below, so that the test fails on the control loop's gap rather than hanging.
    valve = threading.Timer(15.0, release.set)
    loop.start()
    try:
        streamer.start()
        assert congested.wait(10.0), "no frame reached the subscriber"
        since_s = time.monotonic()
        valve.start()
        first = streamer.stats.grabbed
        # While the subscriber sits on a frame for block_s, grabbing goes on at 20 Hz (ten
        # grabs take 0.5 s); a grab loop that waited for the bus would get one per block_s.
        # The control loop is watched for 2 s of congestion at least (and for as long as the
        # test's own reading of the counters is held up, as a waiting control loop's would be).
        wait_until(lambda: streamer.stats.grabbed >= first + 10
                   and time.monotonic() - since_s >= 2.0, timeout_s=10.0)
        stats = streamer.stats
        until_s = time.monotonic()
    finally:
        valve.cancel()
        release.set()
        streamer.stop()
        stop.set()
        loop.join(timeout=5)
    assert stats.grabbed >= first + 10, (first, stats)
    # Nothing queues: every frame the bus could not take was replaced by a newer one (one frame
    # is on the bus and one in the mailbox at most).
    assert stats.grabbed - 2 <= stats.published + stats.dropped <= stats.grabbed, stats
    assert stats.dropped >= stats.grabbed - stats.published - 2 >= 8, stats
    assert delivered and delivered == sorted(set(delivered)), delivered
    # A loop that waited for the camera would stop for block_s; a thread of a loaded machine
    # misses half a second now and then, a few times in a row at worst.
    during = [since_s, *(t for t in ticks if since_s < t < until_s), until_s]
    worst_gap_s = max(b - a for a, b in itertools.pairwise(during))
    assert worst_gap_s < block_s / 2, worst_gap_s


def test_camera_failures_are_counted_and_the_camera_reopened() -> None:
    net = MemoryNetwork()
    got = _collect(MemoryBus("viewer", net))
    source = FakeSource(fail_opens=2, fail_grabs=1)
    streamer = CameraStreamer(source, MemoryBus("r2", net), robot_key(FLEET, "r2", "camera"),
                              sender="r2", rate_hz=20.0, reconnect_s=0.05)
    streamer.start()
    try:
        assert wait_until(lambda: len(got) >= 3, timeout_s=5.0)
    finally:
        streamer.stop()
    stats = streamer.stats
    assert stats.errors == 3 and stats.reconnects == 2, stats
    assert "cable wobbles" in stats.last_error
    assert source.opens == 4


def test_sources_are_made_from_the_settings_and_name_what_to_install(
        monkeypatch: pytest.MonkeyPatch) -> None:
    assert isinstance(make_source(CameraSettings(source="picamera2")), PiCamera2Source)
    cv = make_source(CameraSettings(source="v4l2:/dev/video7"))
    assert isinstance(cv, OpenCvSource) and cv.target == "/dev/video7"
    tcp = make_source(CameraSettings(source="tcp://127.0.0.1:7301"))
    assert isinstance(tcp, TcpJpegSource) and (tcp.host, tcp.port) == ("127.0.0.1", 7301)
    for bad in ("tcp://nowhere", "tcp://h:notaport", "v4l2:"):
        with pytest.raises(CameraError):
            make_source(CameraSettings(source=bad))
    with pytest.raises(ValidationError, match="camera source"):
        CameraSettings(source="/dev/video0")
    assert AgentSettings().camera.source == ""
    monkeypatch.setitem(sys.modules, "cv2", None)
    monkeypatch.setitem(sys.modules, "picamera2", None)
    with pytest.raises(CameraError, match=r"convoy-runtime\[camera\]"):
        cv.open()
    with pytest.raises(CameraError, match="picamera2"):
        PiCamera2Source(width=320, height=240).open()


def _unacknowledged(sock: socket.socket) -> int:
    """Bytes ``sock`` has sent that its peer has not acknowledged yet (Linux ``SIOCOUTQ``)."""
    import fcntl
    import termios

    return int(struct.unpack("i", fcntl.ioctl(sock.fileno(), termios.TIOCOUTQ, b"\0" * 4))[0])


def test_tcp_source_keeps_the_newest_frame_and_refuses_a_broken_stream() -> None:
    listener = socket.create_server(("127.0.0.1", 0))
    port = listener.getsockname()[1]
    source = TcpJpegSource("127.0.0.1", port)
    source.open()
    server_side, _ = listener.accept()
    try:
        old, new = _jpeg(8, 8), _jpeg(24, 16)
        server_side.sendall(camera_link.frame(old) + camera_link.frame(old)
                            + camera_link.frame(new))
        # All three frames are in the client's buffer once the client has acknowledged them.
        assert wait_until(lambda: _unacknowledged(server_side) == 0, timeout_s=10.0)
        image = source.grab(1.0)
        assert (image.data, image.width, image.height) == (new, 24, 16)
        with pytest.raises(CameraError, match="timeout"):
            source.grab(0.2)
        server_side.sendall(struct.pack(">I", MAX_IMAGE_BYTES + 1))
        with pytest.raises(CameraError, match="oversized"):
            source.grab(1.0)
    finally:
        source.close()
        server_side.close()
        listener.close()
    with pytest.raises(CameraError, match="cannot be reached"):
        TcpJpegSource("127.0.0.1", free_port(), connect_timeout_s=0.5).open()


# -- integration ---------------------------------------------------------------------------------


def _world(tmp_path: Path, bus: MemoryBus) -> WorldRunner:
    settings = WorldSettings.model_validate({
        "fleet": FLEET, "map_file": "lab", "ports_file": str(tmp_path / "ports.json"),
        "camera": {"rate_hz": 5.0},
        "robots": [{"id": "r1", "x_m": 4.0, "y_m": 3.0},
                   {"id": "r2", "x_m": 3.5, "y_m": 3.0, "camera": True}],
    })
    return WorldRunner(settings, bus=bus)


@pytest.mark.integration
def test_world_camera_through_a_tcp_streamer_reaches_the_bus(tmp_path: Path) -> None:
    net = MemoryNetwork()
    got = _collect(MemoryBus("viewer", net))
    with _world(tmp_path, MemoryBus("world", net)) as world:
        ports = json.loads((tmp_path / "ports.json").read_text())
        assert ports["r1"]["camera"] is None and ports["r2"]["camera"] > 0
        settings = CameraSettings(source=f"tcp://127.0.0.1:{ports['r2']['camera']}",
                                  rate_hz=5.0)
        streamer = start_camera(settings, MemoryBus("r2", net), fleet=FLEET, robot_id="r2")
        try:
            assert wait_until(lambda: len(got) >= 3, timeout_s=10.0), streamer.stats
        finally:
            streamer.stop()
        server = world.camera_server("r2")
        assert server is not None and server.stats.frames >= 3
        assert server.stats.render_cpu_s > 0  # its cost per frame: `convoy bench camera`
    frame = got[-1].msg
    assert (frame.width, frame.height) == (160, 120)
    picture = _decode_jpeg(frame.data)
    assert picture.shape == (120, 160, 3)
    # r1 stands 0.5 m ahead of r2's camera: red in the middle of the picture.
    red = picture[55:70, 70:90].mean(axis=(0, 1))
    assert red[0] > 150 and red[1] < 100, red


@pytest.mark.integration
def test_the_agent_streams_its_camera_and_stops_it(tmp_path: Path) -> None:
    from robots.agent import Agent

    net = MemoryNetwork()
    got = _collect(MemoryBus("viewer", net))
    with _world(tmp_path, MemoryBus("world", net)) as world:
        ports = world.ports["r2"]
        settings = AgentSettings.model_validate({
            "fleet": FLEET, "robot_id": "r2", "role": "follower",
            "serial": {"port": f"socket://127.0.0.1:{ports['arduino']}"},
            "camera": {"source": f"tcp://127.0.0.1:{ports['camera']}", "rate_hz": 5.0},
        })
        agent = Agent(settings, bus=MemoryBus("r2", net))
        stop = threading.Event()
        runner = threading.Thread(target=agent.run, args=(stop,))
        runner.start()
        try:
            assert wait_until(lambda: len(got) >= 2, timeout_s=15.0)
        finally:
            stop.set()
            runner.join(timeout=10)
        assert not runner.is_alive()
        assert agent.camera is not None and agent.camera.stats.published >= 2
        assert not any(t.name.startswith("camera-") and t.is_alive()
                       for t in threading.enumerate())


def test_the_server_disconnects_a_client_that_does_not_read() -> None:
    big = _jpeg(8, 8) + bytes(200_000)  # a JPEG prefix padded: the server does not decode it
    with VirtualCameraServer(lambda: big, rate_hz=50.0) as server:
        client = socket.create_connection(("127.0.0.1", server.port))
        client.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        try:
            assert wait_until(lambda: server.stats.dropped_clients == 1, timeout_s=10.0)
        finally:
            client.close()
        assert server.stats.frames >= 1


# -- operator tools ------------------------------------------------------------------------------


def test_viz_advertises_each_robots_camera_and_sends_its_frames() -> None:
    from websockets.sync.client import connect
    from websockets.typing import Subprotocol

    from convoy_runtime.tools.operator.viz import camera_topic, start_viz
    from tests.tools.test_viz import MESSAGE_DATA, SUBPROTOCOLS, _recv, _unknown_channel

    net = MemoryNetwork()
    robot = MemoryBus("r2", net)
    served = start_viz(MemoryBus("viz", net), FLEET, port=free_port(), rate_hz=20.0)
    try:
        with connect(f"ws://127.0.0.1:{served.port}",
                     subprotocols=[Subprotocol(p) for p in SUBPROTOCOLS],
                     open_timeout=10) as ws:
            robot.publish(robot_key(FLEET, "r2", "camera"), FRAME)
            channel: dict[str, Any] | None = None
            deadline = time.monotonic() + 10
            while channel is None and time.monotonic() < deadline:
                frame = _recv(ws, 1.0)
                if isinstance(frame, str) and json.loads(frame)["op"] == "advertise":
                    for c in json.loads(frame)["channels"]:
                        if c["topic"] == camera_topic("r2"):
                            channel = c
            assert channel is not None, "no camera channel advertised"
            assert channel["schemaName"] == "foxglove.CompressedImage"
            subscribe = json.dumps({"op": "subscribe",
                                    "subscriptions": [{"id": 1, "channelId": channel["id"]}]})
            ws.send(subscribe)
            # A frame is sent once, and the server may take its time to see the subscription:
            # the robot publishes a new frame every 0.2 s until one reaches the client.
            size = 0
            seq = itertools.count(8)
            fed_s = float("-inf")
            deadline = time.monotonic() + 10
            while not size and time.monotonic() < deadline:
                if time.monotonic() - fed_s >= 0.2:
                    robot.publish(robot_key(FLEET, "r2", "camera"),
                                  FRAME.model_copy(update={"seq": next(seq)}))
                    fed_s = time.monotonic()
                frame = _recv(ws, 0.2)
                if _unknown_channel(frame):
                    ws.send(subscribe)
                if isinstance(frame, bytes) and frame[0] == MESSAGE_DATA:
                    size = len(frame) - 13
            # The CompressedImage carries the JPEG unchanged, so it is at least that large.
            assert size >= len(FRAME.data)
        # The bridge counts a frame after handing it to the server, which may be just after the
        # client has it: give the counter a moment instead of racing it.
        deadline = time.monotonic() + 5.0
        while served.bridge.sent[camera_topic("r2")] < 2 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert served.bridge.sent[camera_topic("r2")] >= 2
    finally:
        served.close()


def test_record_writes_camera_frames_with_their_binary_schema(tmp_path: Path) -> None:
    from mcap.reader import make_reader

    from convoy_runtime.tools.operator.record import BINARY_ENCODING, McapRecorder, read_recording

    path = tmp_path / "cam.mcap"
    recorder = McapRecorder(path, fleet=FLEET)
    key = robot_key(FLEET, "r2", "camera")
    recorder.add(key, encode(FRAME), time.time_ns())
    recorder.close()
    with path.open("rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    (schema,) = summary.schemas.values()
    assert schema.name == "convoy.v1.CameraFrame" and schema.encoding == BINARY_ENCODING
    assert b"JPEG" in schema.data
    (message,) = list(read_recording(path))
    assert message.kind == "camera" and message.publish_time_ns == FRAME.stamp_ns
    assert decode(message.payload, CameraFrame) == FRAME
