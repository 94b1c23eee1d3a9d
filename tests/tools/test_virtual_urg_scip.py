"""The virtual URG-04LX against SCIP 2.0 (C-42-03320B) where the vendor's library relies on it.

TM (section 8.6), SS, CR and HS (8.7 to 8.9), GD's "latest complete scan" and the commands a
URG-04LX refuses; then the driver's use of TM to date scans on the host clock.
"""

from __future__ import annotations

import time

import pytest

from convoy_runtime.tools.sim.virtual_urg import VirtualUrg, VirtualUrgServer
from protocols import scip
from robots.urg import ScannerClock, UrgDriver

GD_ALL = b"GD0044072501\n"


def _reply(urg: VirtualUrg, line: bytes, now_s: float) -> scip.Reply:
    return scip.parse_reply(urg.receive(line, now_s))


def test_tm_enters_reads_and_leaves_the_time_adjust_mode() -> None:
    urg = VirtualUrg(now_s=0.0)
    assert _reply(urg, b"TM1\n", 0.1).status == "04"  # time requested with the mode off
    assert _reply(urg, b"TM2\n", 0.1).status == "03"  # mode off while already off
    assert _reply(urg, b"TM3\n", 0.1).status == "01"  # invalid control code
    assert _reply(urg, b"TM0\n", 0.1).status == "00"
    assert _reply(urg, b"TM0\n", 0.1).status == "02"  # already on
    raw = urg.receive(b"TM1tag\n", 1.2346)
    # What urg_library's urg_time_stamp() reads: "00P", then 4 characters and their checksum.
    lines = raw.split(b"\n")
    assert lines[0] == b"TM1tag" and lines[1] == b"00P" and len(lines[2]) == 5
    assert lines[2][4] == scip.checksum(lines[2][:4])
    assert scip.decode_time_reply(scip.parse_reply(raw)) == 1235
    assert _reply(urg, b"TM2\n", 1.3).status == "00"
    assert _reply(urg, b"TM1\n", 1.3).status == "04"


def test_time_adjust_mode_switches_the_laser_off_and_refuses_other_commands() -> None:
    urg = VirtualUrg(now_s=0.0)
    assert _reply(urg, b"MD0044072501000\n", 0.0).status == "00"
    assert _reply(urg, b"TM0\n", 0.05).status == "00"
    assert not urg.streaming
    assert urg.poll(1.0) == b""
    assert _reply(urg, b"BM\n", 0.1).status == "0E"
    assert _reply(urg, b"MD0044072501000\n", 0.1).status == "0E"
    assert _reply(urg, b"TM2\n", 0.1).status == "00"
    info = scip.decode_info(_reply(urg, b"II\n", 0.1))
    assert info["LASR"] == "OFF"
    assert _reply(urg, b"BM\n", 0.1).status == "00"


def test_the_timer_wraps_at_24_bits_in_tm_replies() -> None:
    urg = VirtualUrg(now_s=0.0)
    urg.receive(b"TM0\n", 0.0)
    wrap_s = scip.TIMESTAMP_MODULUS_MS / 1000.0
    assert scip.decode_time_reply(_reply(urg, b"TM1\n", wrap_s + 0.5)) == 500


def test_gd_in_the_first_scan_period_waits_for_a_scan_measured_with_the_laser_on() -> None:
    urg = VirtualUrg(now_s=0.0)
    assert _reply(urg, b"BM\n", 0.01).status == "00"
    # No scan has completed since the laser came on: nothing yet, and never 2**24 - 100.
    assert urg.receive(GD_ALL, 0.02) == b""
    assert urg.next_event_s() == pytest.approx(0.2)
    assert urg.poll(0.15) == b""
    gd = scip.decode_scan(scip.parse_reply(urg.poll(0.2)))
    assert gd.timestamp_ms == 100  # the first scan that began with the laser on
    info = scip.decode_info(_reply(urg, b"II\n", 0.05))
    assert int(info["TIME"], 16) == 50


def test_one_time_stamp_is_one_data_set() -> None:
    urg = VirtualUrg(now_s=0.0, noise_sigma_m=0.01, seed=1)
    urg.receive(b"BM\n", 0.0)
    scans = [scip.decode_scan(_reply(urg, GD_ALL, 0.5 + i * 0.002)) for i in range(3)]
    assert len({s.timestamp_ms for s in scans}) == 1
    assert scans[0].ranges_mm == scans[1].ranges_mm == scans[2].ranges_mm
    # The stream carries the same data set for that scan, and a new scan has new noise.
    urg2 = VirtualUrg(now_s=0.0, noise_sigma_m=0.01, seed=1)
    urg2.receive(b"MD0044072501000\n", 0.0)
    out = urg2.poll(0.5)
    streamed = []
    start = 0
    while (end := scip.find_reply_end(out, start)) >= 0:
        streamed.append(scip.decode_scan(scip.parse_reply(out[start:end])))
        start = end
    by_stamp = {s.timestamp_ms: s.ranges_mm for s in streamed}
    gd = scip.decode_scan(_reply(urg2, GD_ALL, 0.51))
    assert gd.ranges_mm == by_stamp[gd.timestamp_ms]
    assert by_stamp[300] != by_stamp[400]


def test_two_character_encoding_reads_the_same_scan() -> None:
    urg = VirtualUrg(now_s=0.0, noise_sigma_m=0.01, seed=2)
    urg.receive(b"BM\n", 0.0)
    three = scip.decode_scan(_reply(urg, GD_ALL, 0.35))
    two = scip.decode_scan(_reply(urg, b"GS0044072501\n", 0.36))
    assert two.timestamp_ms == three.timestamp_ms
    assert two.ranges_mm == three.ranges_mm  # the 4 m room: every range fits 12 bits


@pytest.mark.parametrize(
    ("line", "status"),
    [
        (b"SS115200\n", "03"),  # already at that bit rate
        (b"SS057600\n", "00"),
        (b"SS057600\n", "03"),
        (b"SS12345x\n", "01"),
        (b"SS\n", "01"),
        (b"SS123456\n", "02"),
        (b"CR00\n", "03"),  # already at the default speed
        (b"CR05\n", "00"),
        (b"CR05\n", "03"),
        (b"CR99\n", "00"),  # back to the initial speed
        (b"CR11\n", "02"),
        (b"CRxx\n", "01"),
        (b"HS0\n", "02"),  # normal mode is the power-on mode
        (b"HS1\n", "00"),
        (b"HS1\n", "02"),
        (b"HS2\n", "01"),
    ],
)
def test_ss_cr_and_hs_answer_as_the_specification_says(line: bytes, status: str) -> None:
    urg = _SEQUENCE_URG
    reply = _reply(urg, line, 0.0)
    assert reply.echo == line.rstrip(b"\n")
    assert reply.status == status


# One device for the whole parametrised sequence above: each case depends on the ones before.
_SEQUENCE_URG = VirtualUrg(now_s=0.0)


@pytest.mark.parametrize("command", [b"SS057600", b"CR05", b"HS1"])
def test_a_setting_with_a_tag_too_long_is_refused_and_one_within_it_is_taken(
        command: bytes) -> None:
    urg = VirtualUrg(now_s=0.0)
    too_long = command + b"t" * (scip.MAX_TAG_CHARS + 1) + b"\n"
    assert _reply(urg, too_long, 0.0).status == "0G"
    tagged = _reply(urg, command + b"tag\n", 0.0)
    assert (tagged.status, tagged.echo) == ("00", command + b"tag")


def test_power_cycle_restores_the_settings() -> None:
    urg = VirtualUrg(now_s=0.0)
    assert _reply(urg, b"HS1\n", 0.0).status == "00"
    assert _reply(urg, b"SS057600\n", 0.0).status == "00"
    urg.power_cycle(1.0)
    assert _reply(urg, b"HS0\n", 1.0).status == "02"
    assert _reply(urg, b"SS115200\n", 1.0).status == "03"


@pytest.mark.parametrize("line", [b"ND0044072501\n", b"ME0044072501000\n", b"RB\n", b"XX\n"])
def test_commands_a_urg_04lx_does_not_have_are_refused(line: bytes) -> None:
    assert _reply(VirtualUrg(now_s=0.0), line, 0.0).status == "0E"


def test_scanner_clock_unwraps_and_follows_drift() -> None:
    drift = 200e-6  # the sensor's timer runs 200 ppm fast against the host
    latency_ns = 30_000_000
    clock = ScannerClock(host_ns=0, device_ms=0, window=20)
    errors = []
    start_device_ms = scip.TIMESTAMP_MODULUS_MS - 3_000  # wraps 3 s in
    clock = ScannerClock(host_ns=0, device_ms=start_device_ms, window=20)
    for k in range(1, 3000):
        true_ns = k * 100_000_000
        stamp = (start_device_ms + round(true_ns * 1e-6 * (1 + drift))) % scip.TIMESTAMP_MODULUS_MS
        arrival_ns = true_ns + latency_ns + (k * 7919 % 13) * 1_000_000  # jitter 0..12 ms
        errors.append(clock.map(stamp, arrival_ns) - true_ns)
    # Uncorrected, the error would reach 200 ppm of 300 s = 60 ms; corrected it stays small.
    assert abs(errors[-1]) < 3_000_000
    assert max(abs(e) for e in errors[-500:]) < 3_000_000
    assert clock.correction_ns < -50_000_000


@pytest.mark.integration
@pytest.mark.timeout(60)
def test_the_driver_dates_scans_from_the_scanner_timer() -> None:
    urg = VirtualUrg(noise_sigma_m=0.005, seed=3)
    with VirtualUrgServer(urg) as server:
        driver = UrgDriver(server.url, clock_ns=time.monotonic_ns, reply_timeout_s=2.0,
                           timeout_scans=10.0)
        driver.start()
        try:
            scans = []
            after = 0
            deadline = time.monotonic() + 10.0
            while len(scans) < 5 and time.monotonic() < deadline:
                scan = driver.wait_for_scan(after_seq=after, timeout_s=2.0)
                if scan is not None:
                    scans.append(scan)
                    after = scan.seq
        finally:
            driver.close()
    assert len(scans) == 5
    for scan in scans:
        assert scan.measured_ns is not None
        truth_ns = urg.time_of_stamp(scan.device_stamp_ms) * 1e9
        # Half the fastest TM round trip on loopback, plus the timer's 1 ms resolution.
        assert abs(scan.measured_ns - truth_ns) < 5e6
        assert scan.measured_ns < scan.stamp_ns


@pytest.mark.integration
@pytest.mark.timeout(60)
def test_without_probes_the_driver_leaves_scans_undated() -> None:
    with VirtualUrgServer(VirtualUrg()) as server:
        driver = UrgDriver(server.url, clock_probes=0, reply_timeout_s=2.0)
        driver.start()
        try:
            scan = driver.wait_for_scan(timeout_s=5.0)
        finally:
            driver.close()
    assert scan is not None and scan.measured_ns is None
