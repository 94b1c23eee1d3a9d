"""A virtual Hokuyo URG-04LX speaking SCIP 2.0, for the world simulator and the tests.

:class:`VirtualUrg` is the device's protocol state machine with no I/O: bytes in
(:meth:`VirtualUrg.receive`), bytes out, and scans produced on the device's own schedule
(:meth:`VirtualUrg.poll`). :class:`VirtualUrgServer` puts it behind a TCP port, so the robot's
driver opens ``socket://127.0.0.1:PORT`` exactly as it opens ``/dev/ttyACM0`` on a robot.

The scene is injected: ``range_fn(now_s)`` returns the true ranges (m, ``inf`` for no hit) of the
682 beams from step 44 to step 725; the world simulator ray-casts its walls and robots there
(see :mod:`convoy_runtime.tools.sim.raycast`). The device adds gaussian range noise, reports ranges
beyond 5.6 m as an error code, and drops random beams to error codes at a configurable rate.

Size: Long because SCIP 2.0 is: the state machine answers every command a URG-04LX has, in one
class; the TCP server is short and sits on the shared TcpServer base.
"""

from __future__ import annotations

import logging
import math
import random
import selectors
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

from convoy_runtime.engine.counters import LockedCounters
from convoy_runtime.tools.sim.net import TcpServer
from protocols import scip

__all__ = ["RangeFn", "VirtualUrg", "VirtualUrgServer", "VirtualUrgStats", "square_room_ranges"]

_log = logging.getLogger(__name__)

#: ``range_fn(now_s) -> ranges_m``: true ranges of the beams from step 44 to step 725.
RangeFn = Callable[[float], list[float]]

#: Highest step number the URG-04LX accepts in a command (steps beyond 725 are not measured).
MAX_STEP = 768
#: Error code for a beam that saw nothing within range (weak reflected light).
NO_ECHO_CODE = 1
#: Error code for steps outside the measurable 44..725 range.
NON_MEASURABLE_CODE = 19
#: Error codes drawn for simulated dropouts.
DROPOUT_CODES = (6, 7, 8, 9)

_MAX_LINE_BYTES = 256
_MAX_BACKLOG_SCANS = 2
#: Scans whose readings are kept, so every request for one scan gets the same data set.
_KEPT_SCANS = 4
#: Bit rates ``SS`` accepts (C-42-03320B section 8.7).
SS_BIT_RATES = frozenset({19200, 38400, 57600, 115200, 250000, 500000, 750000})
#: The bit rate a URG-04LX ships with.
DEFAULT_BIT_RATE = 115200


def square_room_ranges(*, half_size_m: float = 2.0) -> RangeFn:
    """A range source for a sensor at the centre of an empty square room (walls at ±half size).

    Used when no world is attached, so the virtual scanner always has something to see.
    """
    params = scip.DEFAULT_PARAMETERS
    ranges = []
    for step in range(params.first_step, params.last_step + 1):
        angle = params.step_angle_rad(step)
        ranges.append(half_size_m / max(abs(math.cos(angle)), abs(math.sin(angle))))
    return lambda _now_s: list(ranges)


@dataclass(frozen=True, slots=True)
class VirtualUrgStats:
    """Counters of a :class:`VirtualUrg` (a snapshot)."""

    commands: int = 0
    scans_sent: int = 0
    scans_corrupted: int = 0
    scans_failed: int = 0
    lines_discarded: int = 0


@dataclass(slots=True)
class _Stream:
    start_step: int
    end_step: int
    cluster_count: int
    scan_interval: int
    remaining: int  # 0 = until QT
    encoding_chars: int
    echo_prefix: bytes  # echo without the scan count
    tag: bytes
    next_scan_start_s: float
    skip: int


class VirtualUrg:
    """The SCIP 2.0 state machine of a URG-04LX (no sockets, no threads; thread-safe).

    Commands answered: ``VV``, ``PP``, ``II``, ``BM``, ``QT``, ``RS``, ``MD``/``MS``,
    ``GD``/``GS``, ``TM``, ``SS``, ``CR``, ``HS``; anything else gets status ``0E``, as ``ND``,
    ``ME`` and ``RB`` do on a real URG-04LX. The mirror turns once per scan period; a continuous
    scan is sent when the mirror completes it, stamped with the device's 24-bit millisecond
    timer at its first step.

    Each scan is measured once: every reply that carries it (a ``GD`` or a stream's ``MD``)
    has the same time stamp and the same ranges. A ``GD`` answers with the latest scan
    completed with the laser on; when none is complete yet (just after power-on or ``BM``) the
    reply waits for the first one, so no time stamp is ever from before the laser came on.

    ``TM0`` enters the time-adjust mode (laser off, stream stopped), ``TM1`` reads the timer,
    ``TM2`` leaves the mode; while it is on every other command is refused with ``0E``
    (section 8.6 says the sensor takes no other command; it names no status for that). ``SS``
    checks and records the bit rate but changes nothing on a TCP link, as on USB. ``CR`` and
    ``HS`` check and record their parameter; the mirror keeps its standard speed and the range
    noise its sigma (neither effect is modelled).
    """

    def __init__(
        self,
        *,
        range_fn: RangeFn | None = None,
        noise_sigma_m: float = 0.01,
        seed: int = 0,
        dropout_probability: float = 0.0,
        params: scip.SensorParameters = scip.DEFAULT_PARAMETERS,
        serial_number: str = "H0000000",
        now_s: float | None = None,
        clock_drift_ppm: float = 0.0,
    ) -> None:
        """Create the device, powered on at ``now_s`` (default ``time.monotonic()``).

        Args:
            range_fn: true ranges (m, ``inf`` for no hit) of steps ``first..last_step`` at a
                given time (s); default: the centre of an empty 4 m × 4 m room.
            noise_sigma_m: standard deviation of the gaussian range noise (m).
            seed: seed of the noise and dropout generator (runs are reproducible).
            dropout_probability: chance per beam per scan of an error code instead of a range.
            params: what ``PP`` reports and how the scan is laid out.
            serial_number: what ``VV`` reports as ``SERI``.
            now_s: power-on time (s, the clock of every ``now_s`` given to this device).
            clock_drift_ppm: how fast the device's timer runs against that clock (ppm; a
                real sensor's crystal is off by tens of ppm).
        """
        if noise_sigma_m < 0.0:
            raise ValueError(f"noise_sigma_m must be >= 0, got {noise_sigma_m}")
        if not 0.0 <= dropout_probability <= 1.0:
            raise ValueError(f"dropout_probability must be in [0, 1], got {dropout_probability}")
        self._range_fn = range_fn if range_fn is not None else square_room_ranges()
        self._noise_sigma_m = noise_sigma_m
        self._dropout_probability = dropout_probability
        self._params = params
        self._serial_number = serial_number
        self._rng = random.Random(seed)
        self._timer_rate = 1.0 + clock_drift_ppm * 1e-6
        self._lock = threading.Lock()
        self._line = bytearray()
        self._pending_raw = bytearray()
        self._corrupt_next = 0
        self._stalled = False
        self._counters = LockedCounters(VirtualUrgStats())
        self._boot_s = time.monotonic() if now_s is None else now_s
        self._laser_on = False
        self._laser_on_s = self._boot_s
        self._stream: _Stream | None = None
        self._time_adjust = False
        self._bit_rate = DEFAULT_BIT_RATE
        self._motor_speed = 0
        self._high_sensitivity = False
        # GD requests waiting for the first complete scan: (due time, command line, steps).
        self._pending_gd: list[tuple[float, bytes, tuple[int, int, int], int]] = []
        self._scans: dict[int, list[int]] = {}

    # ------------------------------------------------------------------ public API

    @property
    def params(self) -> scip.SensorParameters:
        """The sensor parameters this device reports."""
        return self._params

    @property
    def scan_period_s(self) -> float:
        """Time of one scan (s): 0.1 for the URG-04LX."""
        return self._params.scan_period_s

    @property
    def streaming(self) -> bool:
        """True while a continuous ``MD``/``MS`` scan is running."""
        with self._lock:
            return self._stream is not None

    def stats(self) -> VirtualUrgStats:
        """A snapshot of the device's counters."""
        return self._counters.snapshot()

    def time_of_stamp(self, stamp_ms: int) -> float:
        """When (s, in the ``now_s`` clock) the timer read ``stamp_ms`` since the last power-on.

        The ground truth a benchmark compares a driver's scan times with (first 2**24 ms only).
        """
        with self._lock:
            return self._boot_s + stamp_ms / 1000.0 / self._timer_rate

    def power_cycle(self, now_s: float) -> None:
        """Return to the power-on state (laser off, no stream, timer restarted) at ``now_s``."""
        with self._lock:
            self._line.clear()
            self._pending_raw.clear()
            self._boot_s = now_s
            self._reset(now_s)
            self._bit_rate = DEFAULT_BIT_RATE
            self._motor_speed = 0
            self._high_sensitivity = False

    def inject_raw(self, data: bytes) -> None:
        """Send ``data`` verbatim with the next output (line noise, garbage, partial replies)."""
        with self._lock:
            self._pending_raw += data

    def corrupt_next_scans(self, count: int = 1) -> None:
        """Alter one data character in each of the next ``count`` scans so its checksum fails."""
        with self._lock:
            self._corrupt_next += count

    def set_stalled(self, stalled: bool) -> None:
        """Simulate a hung device: while stalled it reads commands but sends nothing at all."""
        with self._lock:
            self._stalled = stalled

    def receive(self, data: bytes, now_s: float) -> bytes:
        """Feed bytes from the host; returns the replies to every command line completed.

        Lines end with LF or CR. A line longer than 256 bytes is discarded unanswered.
        """
        out = bytearray()
        with self._lock:
            for byte in data:
                if byte in (0x0A, 0x0D):
                    if self._line:
                        reply = self._handle(bytes(self._line), now_s)
                        if not self._stalled:
                            out += reply
                    self._line.clear()
                elif len(self._line) >= _MAX_LINE_BYTES:
                    self._line.clear()
                    self._counters.add(lines_discarded=1)
                else:
                    self._line.append(byte)
            out += self._take_raw()
        return bytes(out)

    def poll(self, now_s: float) -> bytes:
        """Scans completed by ``now_s`` (and any injected bytes), ready to send.

        When polled late the device keeps at most two scans of backlog and skips older ones,
        as a consumer that stalls would otherwise receive a burst of stale scans.
        """
        out = bytearray()
        with self._lock:
            out += self._answer_pending_gd(now_s)
            stream = self._stream
            period_s = self.scan_period_s
            while stream is not None and stream.next_scan_start_s + period_s <= now_s:
                start_s = stream.next_scan_start_s
                stream.next_scan_start_s += period_s
                late = now_s - (start_s + period_s) >= _MAX_BACKLOG_SCANS * period_s
                if late or self._stalled:
                    continue
                if stream.skip > 0:
                    stream.skip -= 1
                    continue
                stream.skip = stream.scan_interval
                out += self._scan_reply(stream, start_s)
                if stream.remaining:
                    stream.remaining -= 1
                    if stream.remaining == 0:
                        self._stream = None
                        self._laser_on = False
                        stream = None
            out += self._take_raw()
        return bytes(out)

    def next_event_s(self) -> float | None:
        """When :meth:`poll` will next have a scan to send (s), or ``None`` if not streaming."""
        with self._lock:
            due = [entry[0] for entry in self._pending_gd]
            if self._stream is not None:
                due.append(self._stream.next_scan_start_s + self.scan_period_s)
            return min(due) if due else None

    # ------------------------------------------------------------------ internals

    def _take_raw(self) -> bytes:
        if not self._pending_raw:
            return b""
        raw = bytes(self._pending_raw)
        self._pending_raw.clear()
        return raw

    def _timer_ms(self, at_s: float) -> int:
        return round((at_s - self._boot_s) * 1000.0 * self._timer_rate)

    def _reset(self, now_s: float) -> None:
        """Laser off, no stream, no waiting request, time-adjust mode off."""
        self._laser_on = False
        self._laser_on_s = now_s
        self._stream = None
        self._time_adjust = False
        self._pending_gd.clear()
        self._scans.clear()

    def _laser_on_at(self, now_s: float) -> None:
        if not self._laser_on:
            self._laser_on = True
            self._laser_on_s = now_s

    def _handle(self, line: bytes, now_s: float) -> bytes:
        self._counters.add(commands=1)
        code = line[:2]
        if code == b"TM":
            return self._handle_tm(line, now_s)
        if self._time_adjust:
            return scip.encode_reply(line, "0E")
        if code in (b"MD", b"MS"):
            return self._handle_md(line, now_s)
        if code in (b"GD", b"GS"):
            return self._handle_gd(line, now_s)
        tag = line[2:]
        if len(tag) > scip.MAX_TAG_CHARS:
            return scip.encode_reply(line, "0G")
        if code == b"VV":
            return scip.encode_info_reply(line, "00", self._version_items())
        if code == b"PP":
            return scip.encode_info_reply(line, "00", scip.encode_parameters(self._params))
        if code == b"II":
            return scip.encode_info_reply(line, "00", self._state_items(now_s))
        if code == b"BM":
            status = "02" if self._laser_on else "00"
            self._laser_on_at(now_s)
            return scip.encode_reply(line, status)
        if code in (b"QT", b"RS"):
            self._reset(now_s)
            if code == b"RS":
                self._boot_s = now_s
                self._laser_on_s = now_s
                self._bit_rate = DEFAULT_BIT_RATE
                self._motor_speed = 0
                self._high_sensitivity = False
            return scip.encode_reply(line, "00")
        if code == b"SS":
            return self._handle_ss(line)
        if code == b"CR":
            return self._handle_cr(line)
        if code == b"HS":
            return self._handle_hs(line)
        return scip.encode_reply(line, "0E")

    def _handle_tm(self, line: bytes, now_s: float) -> bytes:
        if len(line) - 3 > scip.MAX_TAG_CHARS:
            return scip.encode_reply(line, "0G")
        control = line[2:3]
        if control == b"0":
            if self._time_adjust:
                return scip.encode_reply(line, "02")
            self._reset(now_s)
            self._time_adjust = True
            return scip.encode_reply(line, "00")
        if control == b"1":
            if not self._time_adjust:
                return scip.encode_reply(line, "04")
            return scip.encode_reply(line, "00", [scip.encode_timestamp(self._timer_ms(now_s))])
        if control == b"2":
            if not self._time_adjust:
                return scip.encode_reply(line, "03")
            self._time_adjust = False
            return scip.encode_reply(line, "00")
        return scip.encode_reply(line, "01")

    @staticmethod
    def _setting_field(line: bytes, width: int) -> tuple[bytes, bytes | None]:
        """The value field of a setting command (``SS``, ``CR``, ``HS``: the code, ``width``
        digits, a tag) and the error reply if it has one: ``0G`` for a tag too long, ``01`` for
        a field that is not ``width`` digits."""
        field = line[2:2 + width]
        if len(line) - 2 - width > scip.MAX_TAG_CHARS:
            return field, scip.encode_reply(line, "0G")
        if len(field) != width or not field.isdigit():
            return field, scip.encode_reply(line, "01")
        return field, None

    def _handle_ss(self, line: bytes) -> bytes:
        field, error = self._setting_field(line, 6)
        if error is not None:
            return error
        bit_rate = int(field)
        if bit_rate not in SS_BIT_RATES:
            return scip.encode_reply(line, "02")
        if bit_rate == self._bit_rate:
            return scip.encode_reply(line, "03")
        self._bit_rate = bit_rate
        return scip.encode_reply(line, "00")

    def _handle_cr(self, line: bytes) -> bytes:
        field, error = self._setting_field(line, 2)
        if error is not None:
            return error
        speed = 0 if field == b"99" else int(field)
        if speed > 10:
            return scip.encode_reply(line, "02")
        if speed == self._motor_speed:
            return scip.encode_reply(line, "03")
        self._motor_speed = speed
        return scip.encode_reply(line, "00")

    def _handle_hs(self, line: bytes) -> bytes:
        field, error = self._setting_field(line, 1)
        if error is None and field not in (b"0", b"1"):
            error = scip.encode_reply(line, "01")
        if error is not None:
            return error
        high = field == b"1"
        if high == self._high_sensitivity:
            return scip.encode_reply(line, "02")
        self._high_sensitivity = high
        return scip.encode_reply(line, "00")

    def _version_items(self) -> list[tuple[str, str]]:
        return [
            ("VEND", "Hokuyo Automatic Co.,Ltd."),
            ("PROD", "SOKUIKI Sensor URG-04LX"),
            ("FIRM", "3.3.00 (convoy-runtime virtual URG)"),
            ("PROT", "SCIP 2.0"),
            ("SERI", self._serial_number),
        ]

    def _state_items(self, now_s: float) -> list[tuple[str, str]]:
        return [
            ("MODL", self._params.model),
            ("LASR", "ON" if self._laser_on else "OFF"),
            ("SCSP", f"Initial({self._params.motor_rpm}[rpm])"),
            ("MESM", "Measuring by Normal Mode"),
            ("SBPS", "USB only"),
            # Hex rather than the 4-character encoding: ';' could appear in the latter.
            ("TIME", f"{self._timer_ms(now_s) % scip.TIMESTAMP_MODULUS_MS:06X}"),
            ("STAT", "Sensor works well."),
        ]

    @staticmethod
    def _scan_params(line: bytes, *, continuous: bool) -> tuple[str, tuple[int, ...]]:
        """Parse the fixed-width fields; returns (status, values) with status "00" when valid."""
        fields: list[tuple[int, int, str]] = [(2, 6, "01"), (6, 10, "02"), (10, 12, "03")]
        if continuous:
            fields += [(12, 13, "06"), (13, 15, "07")]
        if len(line) < fields[-1][1]:
            return "0C", ()
        values = []
        for begin, end, bad_status in fields:
            field = line[begin:end]
            if not field.isdigit():
                return bad_status, ()
            values.append(int(field))
        if values[1] > MAX_STEP:
            return "04", ()
        if values[1] < values[0]:
            return "05", ()
        if len(line) - fields[-1][1] > scip.MAX_TAG_CHARS:
            return "0G", ()
        return "00", tuple(values)

    def _handle_md(self, line: bytes, now_s: float) -> bytes:
        status, values = self._scan_params(line, continuous=True)
        if status != "00":
            return scip.encode_reply(line, status)
        start_step, end_step, cluster_count, scan_interval, num_scans = values
        period_s = self.scan_period_s
        # The mirror turns continuously: the first scan is the next one to begin after now.
        turns = math.ceil((now_s - self._boot_s) / period_s - 1e-9)
        self._laser_on_at(now_s)
        self._stream = _Stream(
            start_step=start_step,
            end_step=end_step,
            cluster_count=cluster_count,
            scan_interval=scan_interval,
            remaining=num_scans,
            encoding_chars=3 if line[1:2] == b"D" else 2,
            echo_prefix=line[:13],
            tag=line[15:],
            next_scan_start_s=self._boot_s + max(turns, 0) * period_s,
            skip=0,
        )
        return scip.encode_reply(line, "00")

    def _handle_gd(self, line: bytes, now_s: float) -> bytes:
        status, values = self._scan_params(line, continuous=False)
        if status != "00":
            return scip.encode_reply(line, status)
        if not self._laser_on:
            return scip.encode_reply(line, "10")
        encoding_chars = 3 if line[1:2] == b"D" else 2
        steps = (values[0], values[1], values[2])
        # The latest complete scan is the one that began a full period before the last turn;
        # it must have been measured with the laser on.
        period_s = self.scan_period_s
        index = math.floor((now_s - self._boot_s) / period_s + 1e-9) - 1
        first = self._first_scan_index()
        if index < first:
            due_s = self._boot_s + (first + 1) * period_s
            self._pending_gd.append((due_s, line, steps, encoding_chars))
            return b""
        return self._gd_reply(line, steps, encoding_chars, index)

    def _first_scan_index(self) -> int:
        """Index of the first scan that begins with the laser on."""
        return max(0, math.ceil((self._laser_on_s - self._boot_s) / self.scan_period_s - 1e-9))

    def _gd_reply(
        self, line: bytes, steps: tuple[int, int, int], encoding_chars: int, index: int
    ) -> bytes:
        start_s = self._boot_s + index * self.scan_period_s
        try:
            ranges = self._measure(start_s, *steps, encoding_chars)
        except Exception:
            self._counters.add(scans_failed=1)
            _log.exception("virtual URG: range source failed, GD not answered with data")
            return scip.encode_reply(line, "0A")
        return scip.encode_scan_reply(
            line, "00", self._timer_ms(start_s), ranges, encoding_chars=encoding_chars
        )

    def _answer_pending_gd(self, now_s: float) -> bytes:
        out = bytearray()
        waiting = []
        for entry in self._pending_gd:
            due_s, line, steps, encoding_chars = entry
            if due_s > now_s:
                waiting.append(entry)
                continue
            index = math.floor((now_s - self._boot_s) / self.scan_period_s + 1e-9) - 1
            out += self._gd_reply(line, steps, encoding_chars, index)
        self._pending_gd = waiting
        return bytes(out)

    def _scan_reply(self, stream: _Stream, start_s: float) -> bytes:
        try:
            ranges = self._measure(
                start_s,
                stream.start_step,
                stream.end_step,
                stream.cluster_count,
                stream.encoding_chars,
            )
        except Exception:
            # A faulty range source (the world's ray-caster) costs this scan, not the device.
            self._counters.add(scans_failed=1)
            _log.exception("virtual URG: range source failed, scan skipped")
            return b""
        echo = (
            stream.echo_prefix + f"{stream.remaining - 1 if stream.remaining else 0:02d}".encode()
        )
        raw = scip.encode_scan_reply(
            echo + stream.tag,
            "99",
            self._timer_ms(start_s),
            ranges,
            encoding_chars=stream.encoding_chars,
        )
        self._counters.add(scans_sent=1)
        if self._corrupt_next > 0:
            self._corrupt_next -= 1
            self._counters.add(scans_corrupted=1)
            raw = self._corrupt(raw)
        return raw

    @staticmethod
    def _corrupt(raw: bytes) -> bytes:
        """Change one data character of the first data line, keeping it a valid character."""
        lines_start = 0
        for _ in range(3):  # echo, status, time stamp
            lines_start = raw.index(b"\n", lines_start) + 1
        index = lines_start + 1
        out = bytearray(raw)
        out[index] = out[index] + 1 if out[index] < 0x6F else out[index] - 1
        return bytes(out)

    def _measure(
        self,
        start_s: float,
        start_step: int,
        end_step: int,
        cluster_count: int,
        encoding_chars: int,
    ) -> list[int]:
        """The readings of steps ``start..end`` of the scan that began at ``start_s``."""
        params = self._params
        readings_all = self._scan_readings(start_s)
        max_mm = 4095 if encoding_chars == 2 else params.max_range_mm
        readings = []
        for step in range(start_step, end_step + 1):
            index = step - params.first_step
            if not 0 <= index < len(readings_all):
                readings.append(NON_MEASURABLE_CODE)
                continue
            reading = readings_all[index]
            # 2-character encoding cannot carry more than 4095 mm: beyond it, no echo.
            readings.append(NO_ECHO_CODE if reading > max_mm else reading)
        if cluster_count <= 1:
            return readings
        clustered = []
        for i in range(0, len(readings), cluster_count):
            group = readings[i : i + cluster_count]
            valid = [r for r in group if r >= scip.MIN_VALID_RANGE_MM]
            clustered.append(min(valid) if valid else group[0])
        return clustered

    def _scan_readings(self, start_s: float) -> list[int]:
        """Every measurable step of one scan (mm, or an error code), measured once per scan."""
        key = round((start_s - self._boot_s) / self.scan_period_s)
        kept = self._scans.get(key)
        if kept is not None:
            return kept
        params = self._params
        true_m = self._range_fn(start_s)
        beams = params.last_step - params.first_step + 1
        if len(true_m) != beams:
            raise ValueError(f"range_fn returned {len(true_m)} ranges, expected {beams}")
        max_mm = params.max_range_mm
        min_mm = params.min_range_mm
        gauss = self._rng.gauss
        uniform = self._rng.random
        readings = []
        for true_range_m in true_m:
            if self._dropout_probability and uniform() < self._dropout_probability:
                readings.append(DROPOUT_CODES[int(uniform() * len(DROPOUT_CODES))])
                continue
            if not math.isfinite(true_range_m) or true_range_m * 1000.0 > max_mm:
                readings.append(NO_ECHO_CODE)
                continue
            noisy_mm = round((true_range_m + gauss(0.0, self._noise_sigma_m)) * 1000.0)
            readings.append(NO_ECHO_CODE if noisy_mm < min_mm or noisy_mm > max_mm else noisy_mm)
        self._scans[key] = readings
        for old in [k for k in self._scans if k <= key - _KEPT_SCANS]:
            del self._scans[old]
        return readings


class VirtualUrgServer(TcpServer):
    """Serves a :class:`VirtualUrg` on a TCP port, one client at a time.

    A new connection replaces the current one and power-cycles the device, as plugging the
    scanner's USB cable in again would. Open it from the driver as ``socket://HOST:PORT``.
    """

    what = "virtual URG"

    def __init__(self, urg: VirtualUrg, *, host: str = "127.0.0.1", port: int = 0) -> None:
        """Prepare the server; nothing is bound until :meth:`start`. ``port=0`` picks a free port."""
        super().__init__(host=host, port=port)
        self._urg = urg
        self._client: socket.socket | None = None
        self._drop = threading.Event()
        self._connections = 0
        self._lock = threading.Lock()

    @property
    def connections(self) -> int:
        """How many clients have connected so far."""
        with self._lock:
            return self._connections

    def drop_client(self) -> None:
        """Close the current client's connection (an unplugged cable); the next one may connect."""
        self._drop.set()
        self.wake()

    def _on_close(self) -> None:
        self._close_client()

    def _close_client(self) -> None:
        if self._client is not None:
            try:
                self._client.close()
            finally:
                self._client = None

    def _serve(self, selector: selectors.BaseSelector) -> None:
        while not self._stop.is_set():
            if self._drop.is_set():
                self._drop.clear()
                if self._client is not None:
                    selector.unregister(self._client)
                    self._close_client()
            now_s = time.monotonic()
            due_s = self._urg.next_event_s()
            wait_s = 0.02 if due_s is None else min(0.02, max(0.0, due_s - now_s))
            self._dispatch(selector, wait_s, lambda: self._accept(selector),
                           lambda _key, _mask: self._read_client(selector))
            if self._client is not None:
                self._send(selector, self._urg.poll(time.monotonic()))
        if self._client is not None:
            selector.unregister(self._client)

    def _accept(self, selector: selectors.BaseSelector) -> None:
        client = self._accept_client()
        if client is None:
            return
        if self._client is not None:
            selector.unregister(self._client)
            self._close_client()
        client.setblocking(True)
        client.settimeout(1.0)
        self._client = client
        with self._lock:
            self._connections += 1
        self._urg.power_cycle(time.monotonic())
        selector.register(client, selectors.EVENT_READ, "client")

    def _read_client(self, selector: selectors.BaseSelector) -> None:
        assert self._client is not None
        try:
            data = self._client.recv(4096)
        except OSError:
            data = b""
        if not data:
            selector.unregister(self._client)
            self._close_client()
            return
        self._send(selector, self._urg.receive(data, time.monotonic()))

    def _send(self, selector: selectors.BaseSelector, data: bytes) -> None:
        if not data or self._client is None:
            return
        try:
            self._client.sendall(data)
        except OSError:
            # The client vanished or stopped reading for a second: a dead host, drop it.
            selector.unregister(self._client)
            self._close_client()
