"""A virtual Hokuyo URG-04LX speaking SCIP 2.0, for the world simulator and the tests.

:class:`VirtualUrg` is the device's protocol state machine with no I/O: bytes in
(:meth:`VirtualUrg.receive`), bytes out, and scans produced on the device's own schedule
(:meth:`VirtualUrg.poll`). :class:`VirtualUrgServer` puts it behind a TCP port, so the robot's
driver opens ``socket://127.0.0.1:PORT`` exactly as it opens ``/dev/ttyACM0`` on a robot.

The scene is injected: ``range_fn(now_s)`` returns the true ranges (m, ``inf`` for no hit) of the
682 beams from step 44 to step 725; the world simulator ray-casts its walls and robots there
(see :mod:`convoy_runtime.tools.sim.raycast`). The device adds gaussian range noise, reports ranges
beyond 5.6 m as an error code, and drops random beams to error codes at a configurable rate.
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

from convoy_runtime.engine.errors import DeviceError
from convoy_runtime.tools.sim.net import listen_tcp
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

    commands: int
    scans_sent: int
    scans_corrupted: int
    scans_failed: int
    lines_discarded: int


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
    ``GD``/``GS``; anything else gets status ``0E``. The mirror turns once per scan period; a
    continuous scan is sent when the mirror completes it, stamped with the device's 24-bit
    millisecond timer at its first step.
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
        self._lock = threading.Lock()
        self._line = bytearray()
        self._pending_raw = bytearray()
        self._corrupt_next = 0
        self._stalled = False
        self._commands = 0
        self._scans_sent = 0
        self._scans_corrupted = 0
        self._scans_failed = 0
        self._lines_discarded = 0
        self._boot_s = time.monotonic() if now_s is None else now_s
        self._laser_on = False
        self._stream: _Stream | None = None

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
        with self._lock:
            return VirtualUrgStats(
                commands=self._commands,
                scans_sent=self._scans_sent,
                scans_corrupted=self._scans_corrupted,
                scans_failed=self._scans_failed,
                lines_discarded=self._lines_discarded,
            )

    def power_cycle(self, now_s: float) -> None:
        """Return to the power-on state (laser off, no stream, timer restarted) at ``now_s``."""
        with self._lock:
            self._line.clear()
            self._pending_raw.clear()
            self._boot_s = now_s
            self._laser_on = False
            self._stream = None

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
                    self._lines_discarded += 1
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
            if self._stream is None:
                return None
            return self._stream.next_scan_start_s + self.scan_period_s

    # ------------------------------------------------------------------ internals

    def _take_raw(self) -> bytes:
        if not self._pending_raw:
            return b""
        raw = bytes(self._pending_raw)
        self._pending_raw.clear()
        return raw

    def _timer_ms(self, at_s: float) -> int:
        return round((at_s - self._boot_s) * 1000.0)

    def _handle(self, line: bytes, now_s: float) -> bytes:
        self._commands += 1
        code = line[:2]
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
            self._laser_on = True
            return scip.encode_reply(line, status)
        if code in (b"QT", b"RS"):
            self._stream = None
            self._laser_on = False
            if code == b"RS":
                self._boot_s = now_s
            return scip.encode_reply(line, "00")
        return scip.encode_reply(line, "0E")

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
        self._laser_on = True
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
        start_step, end_step, cluster_count = values
        encoding_chars = 3 if line[1:2] == b"D" else 2
        # The latest complete scan is the one that began a full period before the last turn.
        period_s = self.scan_period_s
        start_s = self._boot_s + (math.floor((now_s - self._boot_s) / period_s) - 1) * period_s
        ranges = self._measure(start_s, start_step, end_step, cluster_count, encoding_chars)
        return scip.encode_scan_reply(
            line, "00", self._timer_ms(start_s), ranges, encoding_chars=encoding_chars
        )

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
            self._scans_failed += 1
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
        self._scans_sent += 1
        if self._corrupt_next > 0:
            self._corrupt_next -= 1
            self._scans_corrupted += 1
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
        params = self._params
        true_m = self._range_fn(start_s)
        beams = params.last_step - params.first_step + 1
        if len(true_m) != beams:
            raise ValueError(f"range_fn returned {len(true_m)} ranges, expected {beams}")
        max_mm = params.max_range_mm
        if encoding_chars == 2:
            max_mm = min(max_mm, 4095)
        min_mm = params.min_range_mm
        gauss = self._rng.gauss
        uniform = self._rng.random
        readings = []
        for step in range(start_step, end_step + 1):
            index = step - params.first_step
            if not 0 <= index < beams:
                readings.append(NON_MEASURABLE_CODE)
                continue
            if self._dropout_probability and uniform() < self._dropout_probability:
                readings.append(DROPOUT_CODES[int(uniform() * len(DROPOUT_CODES))])
                continue
            true_range_m = true_m[index]
            if not math.isfinite(true_range_m) or true_range_m * 1000.0 > max_mm:
                readings.append(NO_ECHO_CODE)
                continue
            noisy_mm = round((true_range_m + gauss(0.0, self._noise_sigma_m)) * 1000.0)
            if noisy_mm < min_mm or noisy_mm > max_mm:
                readings.append(NO_ECHO_CODE)
            else:
                readings.append(noisy_mm)
        if cluster_count <= 1:
            return readings
        clustered = []
        for i in range(0, len(readings), cluster_count):
            group = readings[i : i + cluster_count]
            valid = [r for r in group if r >= scip.MIN_VALID_RANGE_MM]
            clustered.append(min(valid) if valid else group[0])
        return clustered


class VirtualUrgServer:
    """Serves a :class:`VirtualUrg` on a TCP port, one client at a time.

    A new connection replaces the current one and power-cycles the device, as plugging the
    scanner's USB cable in again would. Open it from the driver as ``socket://HOST:PORT``.
    """

    def __init__(self, urg: VirtualUrg, *, host: str = "127.0.0.1", port: int = 0) -> None:
        """Prepare the server; nothing is bound until :meth:`start`. ``port=0`` picks a free port."""
        self._urg = urg
        self._host = host
        self._requested_port = port
        self._listener: socket.socket | None = None
        self._client: socket.socket | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._drop = threading.Event()
        self._connections = 0
        self._lock = threading.Lock()

    @property
    def port(self) -> int:
        """The bound TCP port (valid after :meth:`start`)."""
        if self._listener is None:
            raise DeviceError("virtual URG server is not started")
        return int(self._listener.getsockname()[1])

    @property
    def url(self) -> str:
        """The pyserial URL of this server, ``socket://HOST:PORT``."""
        return f"socket://{self._host}:{self.port}"

    @property
    def connections(self) -> int:
        """How many clients have connected so far."""
        with self._lock:
            return self._connections

    def start(self) -> None:
        """Bind, listen and start the serving thread."""
        if self._thread is not None:
            return
        listener = listen_tcp(self._host, self._requested_port, backlog=2, what="virtual URG")
        self._listener = listener
        self._stop.clear()
        self._thread = threading.Thread(target=self._serve, name="virtual-urg", daemon=True)
        self._thread.start()

    def drop_client(self) -> None:
        """Close the current client's connection (an unplugged cable); the next one may connect."""
        self._drop.set()

    def close(self, *, timeout_s: float = 2.0) -> None:
        """Stop the thread and close every socket."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=timeout_s)
            self._thread = None
        self._close_client()
        if self._listener is not None:
            self._listener.close()
            self._listener = None

    def __enter__(self) -> VirtualUrgServer:
        self.start()
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()

    def _close_client(self) -> None:
        if self._client is not None:
            try:
                self._client.close()
            finally:
                self._client = None

    def _serve(self) -> None:
        assert self._listener is not None
        with selectors.DefaultSelector() as selector:
            selector.register(self._listener, selectors.EVENT_READ)
            while not self._stop.is_set():
                if self._drop.is_set():
                    self._drop.clear()
                    if self._client is not None:
                        selector.unregister(self._client)
                        self._close_client()
                now_s = time.monotonic()
                due_s = self._urg.next_event_s()
                wait_s = 0.02 if due_s is None else min(0.02, max(0.0, due_s - now_s))
                for key, _ in selector.select(timeout=wait_s):
                    if key.fileobj is self._listener:
                        self._accept(selector)
                    else:
                        self._read_client(selector)
                if self._client is not None:
                    self._send(selector, self._urg.poll(time.monotonic()))
            if self._client is not None:
                selector.unregister(self._client)

    def _accept(self, selector: selectors.BaseSelector) -> None:
        assert self._listener is not None
        try:
            client, _ = self._listener.accept()
        except OSError:
            return
        if self._client is not None:
            selector.unregister(self._client)
            self._close_client()
        client.setblocking(True)
        client.settimeout(1.0)
        client.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self._client = client
        with self._lock:
            self._connections += 1
        self._urg.power_cycle(time.monotonic())
        selector.register(client, selectors.EVENT_READ)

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
