"""The URG-04LX driver against the virtual URG over socket://127.0.0.1:PORT."""

from __future__ import annotations

import itertools
import math
import socket
import time
from collections.abc import Callable, Iterator

import pytest

from convoy_runtime.errors import DeviceError
from convoy_runtime.sim.virtual_urg import VirtualUrg, VirtualUrgServer, square_room_ranges
from protocols import scip
from robots.urg import NO_RETURN_M, UrgDriver, UrgScan

pytestmark = [pytest.mark.integration, pytest.mark.timeout(60)]

BEAMS = 682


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
    options: dict[str, object] = {
        "reply_timeout_s": 0.5,
        "reconnect_delay_s": 0.05,
        "timeout_scans": 4.0,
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


def test_parameters_before_open_raise() -> None:
    with pytest.raises(DeviceError):
        _ = UrgDriver("loop://").parameters


def test_scans_at_10_hz_with_682_beams_and_right_angles(
    server: VirtualUrgServer, urg: VirtualUrg
) -> None:
    received: list[UrgScan] = []
    with _driver(server.url, on_scan=received.append) as driver:
        first = driver.wait_for_scan(timeout_s=1.0)
        assert first is not None
        time.sleep(1.0)
    stats = driver.stats()
    # 1 s plus the first scan: 10 Hz, with slack for a loaded machine.
    assert 9 <= len(received) <= 13, len(received)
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
    stamps = [s.device_stamp_ms for s in received]
    # One scan every 100 ms of the device's timer (a scan may be skipped on a loaded machine).
    assert all(b - a in (100, 200) for a, b in itertools.pairwise(stamps))
    assert not urg.streaming  # close() sent QT


def test_no_returns_and_error_codes_are_inf(server: VirtualUrgServer) -> None:
    def ranges(_now_s: float) -> list[float]:
        # Beams 0..99 see nothing, the rest a wall at 1 m.
        return [math.inf] * 100 + [1.0] * (BEAMS - 100)

    urg = VirtualUrg(range_fn=ranges, noise_sigma_m=0.0, dropout_probability=0.05, seed=1)
    with VirtualUrgServer(urg) as srv, _driver(srv.url) as driver:
        scan = driver.wait_for_scan(timeout_s=1.0)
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
        assert driver.wait_for_scan(timeout_s=1.0) is not None
        urg.corrupt_next_scans(2)
        assert _wait_until(lambda: driver.stats().rejected.get("checksum", 0) >= 2, timeout_s=2.0)
        urg.inject_raw(b"\x00\xff\x13noise without end ")  # glued in front of the next scan
        assert _wait_until(lambda: driver.stats().rejected.get("garbage", 0) >= 1, timeout_s=2.0)
        urg.inject_raw(b"\n\n#!garbage\n\xfe\xfe\n\n")  # blank-line terminated junk
        assert _wait_until(lambda: driver.stats().rejected.get("malformed", 0) >= 1, timeout_s=2.0)
        before = driver.stats().scans_ok
        assert _wait_until(lambda: driver.stats().scans_ok >= before + 3, timeout_s=2.0)
        latest = driver.latest_scan()
        assert latest is not None and len(latest.ranges_m) == BEAMS
        stats = driver.stats()
    assert stats.reconnects == 0
    assert urg.stats().scans_corrupted == 2


def test_dropped_client_reconnects(server: VirtualUrgServer) -> None:
    with _driver(server.url) as driver:
        assert driver.wait_for_scan(timeout_s=1.0) is not None
        server.drop_client()
        assert _wait_until(lambda: driver.stats().reconnects >= 1, timeout_s=3.0)
        seq = driver.stats().scans_ok
        assert driver.wait_for_scan(after_seq=seq, timeout_s=1.0) is not None
        stats = driver.stats()
    assert stats.disconnects >= 1
    assert server.connections >= 2


def test_silent_device_times_out_and_reconnects(server: VirtualUrgServer, urg: VirtualUrg) -> None:
    with _driver(server.url, timeout_scans=3.0) as driver:
        assert driver.wait_for_scan(timeout_s=1.0) is not None
        urg.set_stalled(True)
        assert _wait_until(lambda: driver.stats().timeouts >= 1, timeout_s=2.0)
        time.sleep(0.3)  # reconnection attempts fail while the device stays mute
        assert driver.stats().reconnects == 0
        urg.set_stalled(False)
        assert _wait_until(lambda: driver.stats().reconnects >= 1, timeout_s=3.0)
        seq = driver.stats().scans_ok
        assert driver.wait_for_scan(after_seq=seq, timeout_s=1.0) is not None


def test_device_gone_for_good_keeps_retrying_and_stops_cleanly(urg: VirtualUrg) -> None:
    srv = VirtualUrgServer(urg)
    srv.start()
    driver = _driver(srv.url)
    driver.start()
    try:
        assert driver.wait_for_scan(timeout_s=1.0) is not None
        srv.close()
        assert _wait_until(lambda: driver.stats().disconnects >= 1, timeout_s=2.0)
        time.sleep(0.2)
        assert driver.is_running
    finally:
        started = time.monotonic()
        driver.close()
    assert time.monotonic() - started < 2.0
    assert not driver.is_running


def test_callback_errors_are_counted(server: VirtualUrgServer) -> None:
    def explode(_scan: UrgScan) -> None:
        raise RuntimeError("consumer bug")

    with _driver(server.url, on_scan=explode) as driver:
        assert _wait_until(lambda: driver.stats().callback_errors >= 2, timeout_s=2.0)
        assert driver.is_running


def test_cluster_count_halves_the_beams(server: VirtualUrgServer) -> None:
    with _driver(server.url, cluster_count=2) as driver:
        scan = driver.wait_for_scan(timeout_s=1.0)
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
    # loop:// echoes the commands back but never completes a reply.
    started = time.monotonic()
    with pytest.raises(DeviceError):
        UrgDriver("loop://", reply_timeout_s=0.2).open()
    assert time.monotonic() - started < 2.0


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
