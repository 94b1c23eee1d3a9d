"""The URG-04LX driver against the virtual URG over socket://127.0.0.1:PORT."""

from __future__ import annotations

import itertools
import math
import select
import socket
import time
import types
from collections.abc import Callable, Iterator

import pytest

from convoy_runtime.engine.errors import DeviceError
from convoy_runtime.tools.sim.virtual_urg import VirtualUrg, VirtualUrgServer, square_room_ranges
from protocols import scip
from robots import urg as urg_module
from robots.urg import NO_RETURN_M, UrgDriver, UrgScan

pytestmark = [pytest.mark.integration, pytest.mark.timeout(60)]

BEAMS = 682
PERIOD_MS = 100
#: How long a test waits for something that normally takes one or two scan periods. The waits
#: return as soon as it happens, so this only has to outlast a stall of a loaded machine.
WAIT_S = 5.0


def _wait_until(predicate: Callable[[], bool], *, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.01)
    return predicate()


@pytest.fixture
def urg() -> VirtualUrg:
    return VirtualUrg(noise_sigma_m=0.005, seed=3)


@pytest.fixture
def server(urg: VirtualUrg) -> Iterator[VirtualUrgServer]:
    with VirtualUrgServer(urg) as srv:
        yield srv


def _driver(url: str, **kwargs: object) -> UrgDriver:
    # A reply normally takes milliseconds and a scan comes every 0.1 s; the timeouts are long
    # enough that a virtual URG or driver thread descheduled for half a second on a loaded
    # machine causes no failed handshake, no timeout and no reconnection.
    options: dict[str, object] = {
        "reply_timeout_s": 2.0,
        "reconnect_delay_s": 0.05,
        "timeout_scans": 10.0,
    }
    options.update(kwargs)
    return UrgDriver(url, **options)  # type: ignore[arg-type]


def test_open_reads_version_and_parameters(server: VirtualUrgServer) -> None:
    driver = _driver(server.url)
    try:
        driver.open()
        assert driver.version["PROT"] == "SCIP 2.0"
        params = driver.parameters
        assert (params.first_step, params.last_step, params.front_step) == (44, 725, 384)
        assert params.steps_per_turn == 1024
        assert params.max_range_mm == 5600
    finally:
        driver.close()


def test_a_read_returns_what_has_arrived_without_waiting_out_its_timeout(
    server: VirtualUrgServer,
) -> None:
    # The handshake is seven short replies (and ten TM1): a read that waited for a full chunk
    # until read_timeout_s would take at least 7 s here, one that returns the bytes there are,
    # a few milliseconds a reply. The margin is for a loaded machine.
    driver = _driver(server.url, read_timeout_s=1.0)
    started = time.monotonic()
    try:
        driver.open()
        assert time.monotonic() - started < 3.0
        driver.start()
        assert driver.wait_for_scan(timeout_s=WAIT_S) is not None
    finally:
        driver.close()


def test_the_reader_wakes_for_the_scans_not_for_its_read_timeout(
    server: VirtualUrgServer, monkeypatch: pytest.MonkeyPatch
) -> None:
    # A reader that woke every read_timeout_s (5 ms here) would wait 200 times a second; it
    # waits on the socket until a scan's bytes are there (once or twice a scan, 10 a second).
    waits: list[float] = []
    real_select = select.select

    def counted(*args: object) -> object:
        waits.append(time.monotonic())
        return real_select(*args)  # type: ignore[arg-type]

    with _driver(server.url, read_timeout_s=0.005) as driver:
        first = driver.wait_for_scan(timeout_s=WAIT_S)
        assert first is not None
        # Only the driver's own name for the module: other threads' waits are not counted.
        monkeypatch.setattr(urg_module, "select", types.SimpleNamespace(select=counted))
        time.sleep(1.0)
        monkeypatch.undo()
        scans = driver.stats().scans_ok - first.seq
        started = time.monotonic()
    # close() wakes the reader at once: no read timeout to wait out.
    assert time.monotonic() - started < 1.0
    assert scans >= 3
    assert len(waits) <= 3 * scans + 5, (len(waits), scans)


@pytest.mark.parametrize("readings", [
    tuple(20 + (i * 37) % 5580 for i in range(682)),  # no error code
    tuple(i % 25 if i % 7 == 0 else 20 + i * 8 for i in range(682)),  # error codes among them
    (0,), (19, 20, 21), ((1 << 18) - 1, 5600),
])
def test_readings_become_metres_and_error_codes_no_return(readings: tuple[int, ...]) -> None:
    driver = UrgDriver("loop://")
    driver._params = scip.DEFAULT_PARAMETERS
    driver._publish(scip.ScanReply(command="MD", start_step=44, end_step=44 + len(readings) - 1,
                                   cluster_count=1, scan_interval=0, remaining_scans=0, tag="",
                                   timestamp_ms=0, ranges_mm=readings))
    scan = driver.latest_scan()
    assert scan is not None
    assert scan.ranges_m == tuple(NO_RETURN_M if r < 20 else r * 0.001 for r in readings)


def test_parameters_before_open_raise() -> None:
    with pytest.raises(DeviceError):
        _ = UrgDriver("loop://").parameters


def test_scans_at_10_hz_with_682_beams_and_right_angles(
    server: VirtualUrgServer, urg: VirtualUrg
) -> None:
    received: list[UrgScan] = []
    opened = time.monotonic()
    with _driver(server.url, on_scan=received.append) as driver:
        first = driver.wait_for_scan(timeout_s=WAIT_S)
        assert first is not None
        # Watch one second of the device's own clock (a stall of this thread or of the device
        # lengthens the wait, it does not change what is counted); the stream must still run.
        assert _wait_until(
            lambda: (
                (s := driver.latest_scan()) is not None
                and s.device_stamp_ms - first.device_stamp_ms >= 10 * PERIOD_MS
            ),
            timeout_s=WAIT_S,
        ), driver.latest_scan()
    closed = time.monotonic()
    stats = driver.stats()
    assert stats.scans_ok == len(received)
    assert stats.rejected == {}
    assert [s.seq for s in received] == list(range(1, len(received) + 1))
    increment = 2 * math.pi / 1024
    assert first.angle_increment_rad == pytest.approx(increment)
    assert first.angle_min_rad == pytest.approx((44 - 384) * increment)
    assert first.angle_max_rad == pytest.approx((725 - 384) * increment)
    truth = square_room_ranges()(0.0)
    for scan in received:
        assert len(scan.ranges_m) == BEAMS
        errors = [abs(a - b) for a, b in zip(scan.ranges_m, truth, strict=True)]
        assert max(errors) < 0.03  # 5 mm sigma, 1 mm quantisation
    # The device stamps each scan with its timer at the start of a mirror turn, one turn per
    # 100 ms. Polled two periods late (its server descheduled), it skips the stale scans, so a
    # gap is a whole number of periods: one for a delivered scan, more after a skip. A scan
    # repeated or invented by the driver would make a gap of 0 or of a fraction of a period.
    stamps = [s.device_stamp_ms for s in received]
    gaps = [b - a for a, b in itertools.pairwise(stamps)]
    assert gaps and all(g > 0 and g % PERIOD_MS == 0 for g in gaps), gaps
    # Hence at most one scan per turn of the span ...
    assert len(received) <= (stamps[-1] - stamps[0]) // PERIOD_MS + 1
    # ... and the span is the device's real time, inside the wall time the driver ran.
    assert stamps[-1] - stamps[0] <= (closed - opened) * 1000.0, (stamps, closed - opened)
    # Every scan is asked for and delivered (10 Hz): most gaps are one period. A skip costs one
    # long gap per stall; asking for every other scan, or losing scans, makes them all long.
    assert sum(1 for g in gaps if g == PERIOD_MS) * 2 >= len(gaps), gaps
    # close() sent QT (the device may read it a stall later).
    assert _wait_until(lambda: not urg.streaming, timeout_s=WAIT_S)


def test_no_returns_and_error_codes_are_inf(server: VirtualUrgServer) -> None:
    def ranges(_now_s: float) -> list[float]:
        # Beams 0..99 see nothing, the rest a wall at 1 m.
        return [math.inf] * 100 + [1.0] * (BEAMS - 100)

    urg = VirtualUrg(range_fn=ranges, noise_sigma_m=0.0, dropout_probability=0.05, seed=1)
    with VirtualUrgServer(urg) as srv, _driver(srv.url) as driver:
        scan = driver.wait_for_scan(timeout_s=WAIT_S)
        assert scan is not None
    assert all(r == NO_RETURN_M for r in scan.ranges_m[:100])
    rest = scan.ranges_m[100:]
    dropped = sum(1 for r in rest if r == NO_RETURN_M)
    assert 5 <= dropped <= 60  # 5 % of 582 beams
    assert all(r == pytest.approx(1.0) for r in rest if r != NO_RETURN_M)


def test_garbage_and_checksum_errors_are_survived_and_counted(
    server: VirtualUrgServer, urg: VirtualUrg
) -> None:
    with _driver(server.url) as driver:

        def rejected(reason: str) -> int:
            return driver.stats().rejected.get(reason, 0)

        assert driver.wait_for_scan(timeout_s=WAIT_S) is not None
        urg.corrupt_next_scans(2)
        assert _wait_until(lambda: rejected("checksum") >= 2, timeout_s=WAIT_S)
        urg.inject_raw(b"\x00\xff\x13noise without end ")  # glued in front of the next scan
        assert _wait_until(lambda: rejected("garbage") >= 1, timeout_s=WAIT_S)
        urg.inject_raw(b"\n\n#!garbage\n\xfe\xfe\n\n")  # blank-line terminated junk
        assert _wait_until(lambda: rejected("malformed") >= 1, timeout_s=WAIT_S)
        before = driver.stats().scans_ok
        assert _wait_until(lambda: driver.stats().scans_ok >= before + 3, timeout_s=WAIT_S)
        latest = driver.latest_scan()
        assert latest is not None and len(latest.ranges_m) == BEAMS
        stats = driver.stats()
    # Bad replies are skipped, not a reason to reconnect (a stall of the device shorter than
    # timeout_scans, 1 s, is not one either).
    assert stats.reconnects == 0
    assert urg.stats().scans_corrupted == 2


def test_dropped_client_reconnects(server: VirtualUrgServer) -> None:
    with _driver(server.url) as driver:
        assert driver.wait_for_scan(timeout_s=WAIT_S) is not None
        server.drop_client()
        # A handshake cut short by a stall costs a reply timeout and another attempt.
        assert _wait_until(lambda: driver.stats().reconnects >= 1, timeout_s=2 * WAIT_S)
        seq = driver.stats().scans_ok
        assert driver.wait_for_scan(after_seq=seq, timeout_s=WAIT_S) is not None
        stats = driver.stats()
    assert stats.disconnects >= 1
    assert server.connections >= 2


def test_silent_device_times_out_and_reconnects(server: VirtualUrgServer, urg: VirtualUrg) -> None:
    # A shorter reply timeout keeps the failing attempts quick; 1 s still outlasts a stall.
    with _driver(server.url, reply_timeout_s=1.0) as driver:
        assert driver.wait_for_scan(timeout_s=WAIT_S) is not None
        urg.set_stalled(True)
        assert _wait_until(lambda: driver.stats().timeouts >= 1, timeout_s=WAIT_S)
        # Each attempt is a new connection (1 is the first); a third one means a whole attempt
        # failed while the device stays mute, and it did not count as a reconnection.
        assert _wait_until(lambda: server.connections >= 3, timeout_s=2 * WAIT_S)
        assert driver.stats().reconnects == 0
        urg.set_stalled(False)
        assert _wait_until(lambda: driver.stats().reconnects >= 1, timeout_s=2 * WAIT_S)
        seq = driver.stats().scans_ok
        assert driver.wait_for_scan(after_seq=seq, timeout_s=WAIT_S) is not None


def test_device_gone_for_good_keeps_retrying_and_stops_cleanly(urg: VirtualUrg) -> None:
    srv = VirtualUrgServer(urg)
    srv.start()
    # The first reconnection attempt fails within 1.3 s (refused, or the 0.3 s SCIP2.0 probe
    # and a 1 s reply timeout), then the reader waits 5 s before the next one. Closing 2.5 s
    # after the disconnect finds it in that wait, which close() must interrupt: the stop
    # latency is bounded by read_timeout_s (20 ms), not by the reconnect delay.
    driver = _driver(srv.url, reply_timeout_s=1.0, reconnect_delay_s=5.0)
    driver.start()
    try:
        assert driver.wait_for_scan(timeout_s=WAIT_S) is not None
        srv.close()
        assert _wait_until(lambda: driver.stats().disconnects >= 1, timeout_s=WAIT_S)
        time.sleep(2.5)
        assert driver.is_running  # a failed attempt does not end the reader
    finally:
        started = time.monotonic()
        driver.close()
    # Nominally a few ms; the margin is for a stall of this thread or the reader.
    assert time.monotonic() - started < 1.5
    assert not driver.is_running


def test_close_interrupts_a_reconnection_handshake(
    server: VirtualUrgServer, urg: VirtualUrg
) -> None:
    # The device goes mute: after the scan timeout the reader reconnects, and its handshake
    # waits up to 0.3 s + 3 s for replies that never come. close() must not wait that out.
    with _driver(server.url, reply_timeout_s=3.0) as driver:
        assert driver.wait_for_scan(timeout_s=WAIT_S) is not None
        urg.set_stalled(True)
        assert _wait_until(lambda: server.connections >= 2, timeout_s=WAIT_S)  # reconnecting
        time.sleep(0.3)  # well inside the handshake
        started = time.monotonic()
    # Nominally a few ms; a reader that finished the handshake first would take > 2 s (and
    # stop() would raise after 2 s).
    assert time.monotonic() - started < 1.5


def test_callback_errors_are_counted(server: VirtualUrgServer) -> None:
    def explode(_scan: UrgScan) -> None:
        raise RuntimeError("consumer bug")

    with _driver(server.url, on_scan=explode) as driver:
        assert _wait_until(lambda: driver.stats().callback_errors >= 2, timeout_s=WAIT_S)
        assert driver.is_running


def test_cluster_count_halves_the_beams(server: VirtualUrgServer) -> None:
    with _driver(server.url, cluster_count=2) as driver:
        scan = driver.wait_for_scan(timeout_s=WAIT_S)
    assert scan is not None
    assert len(scan.ranges_m) == BEAMS // 2
    increment = 2 * math.pi / 1024
    assert scan.angle_increment_rad == pytest.approx(2 * increment)
    assert scan.angle_min_rad == pytest.approx((44.5 - 384) * increment)


def _closed_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def test_missing_device_raises_device_error() -> None:
    with pytest.raises(DeviceError):
        UrgDriver(f"socket://127.0.0.1:{_closed_port()}").open()
    with pytest.raises(DeviceError):
        UrgDriver("/dev/ttyACM_convoy_missing").start()
    with pytest.raises(DeviceError):
        UrgDriver("nonsense://x").open()


def test_mute_device_raises_device_error() -> None:
    # loop:// echoes the commands back but never completes a reply: open() gives up after
    # the 0.3 s SCIP2.0 probe and one reply timeout for QT, 0.5 s; the bound leaves 1 s for a
    # stall of this thread (the only one involved) and fails a driver that waits for longer.
    reply_timeout_s = 0.2
    started = time.monotonic()
    with pytest.raises(DeviceError):
        UrgDriver("loop://", reply_timeout_s=reply_timeout_s).open()
    elapsed = time.monotonic() - started
    assert reply_timeout_s <= elapsed < 1.5, elapsed


def test_refused_md_raises_device_error(server: VirtualUrgServer) -> None:
    driver = _driver(server.url, start_step=44, end_step=900)
    with pytest.raises(DeviceError, match="04"):
        driver.start()
    assert not driver.is_running
    driver.close()


def test_virtual_urg_answers_like_the_device() -> None:
    urg = VirtualUrg(now_s=0.0)
    assert scip.parse_reply(urg.receive(b"XX\n", 0.0)).status == "0E"
    assert scip.parse_reply(urg.receive(b"GD0044072501\n", 0.0)).status == "10"
    assert scip.parse_reply(urg.receive(b"BM\n", 0.0)).status == "00"
    assert scip.parse_reply(urg.receive(b"BM\n", 0.0)).status == "02"
    gd = scip.decode_scan(scip.parse_reply(urg.receive(b"GD0044072501\n", 0.25)))
    assert len(gd.ranges_mm) == BEAMS
    assert gd.timestamp_ms == 100
    assert scip.parse_reply(urg.receive(b"MD0044072501002\n", 0.25)).status == "00"
    assert scip.parse_reply(urg.receive(b"MDx044072501000\n", 0.25)).status == "01"
    assert scip.parse_reply(urg.receive(b"MD0044004401\n", 0.25)).status == "0C"
    info = scip.decode_info(scip.parse_reply(urg.receive(b"II\n", 0.3)))
    assert info["LASR"] == "ON"


def test_virtual_urg_counts_scans_down_and_stops() -> None:
    urg = VirtualUrg(now_s=0.0)
    urg.receive(b"MD0044072501002tag\n", 0.05)
    out = urg.poll(0.25) + urg.poll(0.35)
    scans = []
    start = 0
    while (end := scip.find_reply_end(out, start)) >= 0:
        scans.append(scip.decode_scan(scip.parse_reply(out[start:end])))
        start = end
    assert [s.remaining_scans for s in scans] == [1, 0]
    assert [s.timestamp_ms for s in scans] == [100, 200]
    assert all(s.tag == "tag" for s in scans)
    assert not urg.streaming
    assert urg.poll(1.0) == b""
