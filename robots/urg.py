"""Driver for the Hokuyo URG-04LX laser scanner (SCIP 2.0 over pyserial); numpy-free.

The port is opened with ``serial.serial_for_url``, so the same driver reads ``/dev/ttyACM0`` on
the leader and ``socket://127.0.0.1:PORT`` (the world's virtual URG) in simulation.

Life cycle: :meth:`UrgDriver.open` stops any stream left running, reads ``VV`` and ``PP``;
:meth:`UrgDriver.start` sends a continuous ``MD`` and starts the reader thread, which decodes
scans and hands them out through :meth:`UrgDriver.latest_scan`, :meth:`UrgDriver.wait_for_scan`
and the ``on_scan`` callback. Garbage and checksum failures are counted and skipped: the reader
resynchronises at the next blank line. No scan for ``timeout_scans`` scan periods, or the
device vanishing, closes the port and reconnects (retrying until stopped). :meth:`stop` sends
``QT``; :meth:`close` closes the port.

No-return readings (the sensor's error codes, < 20 mm) are reported as ``math.inf``.

Scan times: at each connection the driver reads the sensor's timer with the time-stamp mode
(``TM0``, ten ``TM1`` probes, ``TM2``; SCIP 2.0 section 8.6) and keeps the probe with the shortest
round trip: the host time half-way through it is taken for the timer's reading. Each scan's
24-bit stamp (its first step) is then unwrapped and mapped to the host clock
(:attr:`UrgScan.measured_ns`). The sensor's crystal drifts against the host's by tens of ppm, so
the mapping is also corrected by the arrivals: the shortest delay from a scan's first step to
its arrival over each window of scans is the same while the clocks keep pace, and a change of it
is drift (:class:`ScannerClock`). A sensor without the time-stamp mode leaves ``measured_ns``
``None``, and the caller dates the scan by its arrival.

Size: Long because :class:`UrgDriver` is one life cycle on one serial port: open and
configure the sensor, stream and decode the scans, date them against its timer, and reopen
after a failure share the driver's state and its reader thread.
"""

from __future__ import annotations

import logging
import math
import os
import select
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import serial

from convoy_runtime.engine.errors import DeviceError
from protocols import scip
from protocols.errors import DecodeError
from robots.serial_port import raw_descriptor

__all__ = ["NO_RETURN_M", "ScannerClock", "UrgDriver", "UrgScan", "UrgStats"]

_log = logging.getLogger(__name__)

#: Range reported for a beam without a valid return (an error code from the sensor).
NO_RETURN_M = math.inf

_READ_CHUNK_BYTES = 4096
_M_PER_MM = 0.001
#: A full 682-step MD reply is ~2.2 kB; anything this long without a blank line is garbage.
_MAX_PENDING_BYTES = 16384


@dataclass(frozen=True, slots=True)
class UrgScan:
    """One decoded scan.

    Attributes:
        seq: 1, 2, ... over the driver's life (continues across reconnects).
        stamp_ns: host clock (``clock_ns``) when the scan's last byte was read (ns).
        device_stamp_ms: the sensor's 24-bit millisecond timer at the scan's first step.
        ranges_m: one range per beam (m), ``NO_RETURN_M`` (inf) where the sensor had no return.
        angle_min_rad: angle of the first beam (rad, 0 ahead, positive to the left).
        angle_increment_rad: angle between consecutive beams (rad).
        range_min_m, range_max_m: the sensor's valid measuring range (m).
        scan_period_s: time of one scan (s).
        measured_ns: host clock (``clock_ns``) at the scan's first step, mapped from
            ``device_stamp_ms`` through the time-stamp mode; ``None`` if the sensor has none.
    """

    seq: int
    stamp_ns: int
    device_stamp_ms: int
    ranges_m: tuple[float, ...]
    angle_min_rad: float
    angle_increment_rad: float
    range_min_m: float
    range_max_m: float
    scan_period_s: float
    measured_ns: int | None = None

    @property
    def angle_max_rad(self) -> float:
        """Angle of the last beam (rad)."""
        return self.angle_min_rad + (len(self.ranges_m) - 1) * self.angle_increment_rad


@dataclass(frozen=True, slots=True)
class UrgStats:
    """Counters of the driver (a snapshot).

    Attributes:
        scans_ok: scans decoded and delivered.
        rejected: replies or bytes thrown away, by reason: ``checksum``, ``truncated``,
            ``malformed``, ``oversized``, ``garbage`` (bytes before a recognisable reply),
            ``status`` (an error status in the stream), ``unexpected`` (a reply to another
            command or to other scan parameters).
        timeouts: times no scan arrived within ``timeout_scans`` periods.
        disconnects: times the port failed (device unplugged, socket closed).
        reconnects: successful reconnections after a timeout or a disconnect.
        callback_errors: exceptions raised by the ``on_scan`` callback (logged, swallowed).
    """

    scans_ok: int
    rejected: dict[str, int]
    timeouts: int
    disconnects: int
    reconnects: int
    callback_errors: int


class ScannerClock:
    """Maps the sensor's 24-bit millisecond timer to the host clock (pure; one per connection).

    ``sync`` anchors it: the host time (ns) at which the timer read ``device_ms``. :meth:`map`
    unwraps each scan's stamp (stamps come in order, less than 2**23 ms apart) and adds the
    drift correction: for every ``window`` scans, the shortest delay from first step to arrival
    is compared with the first window's, and the difference (the host clock gained or lost
    against the sensor's) is applied from then on, half of each new step at a time so one late
    window cannot jerk it.
    """

    def __init__(self, host_ns: int, device_ms: int, *, window: int = 50) -> None:
        """Anchor the map at one (host time, timer reading) pair; ``window`` scans per drift step."""
        if window < 1:
            raise ValueError(f"window must be >= 1, got {window}")
        self._host_ns = host_ns
        self._device_ms = device_ms
        self._last_stamp_ms = device_ms
        self._unwrapped_ms = device_ms
        self._window = window
        self._count = 0
        self._window_min_ns: int | None = None
        self._reference_ns: int | None = None
        self._correction_ns = 0

    @property
    def anchor(self) -> tuple[int, int]:
        """The sync point: (host time in ns, timer reading in ms)."""
        return self._host_ns, self._device_ms

    @property
    def correction_ns(self) -> int:
        """The drift correction applied so far (ns; positive: the host clock runs fast)."""
        return self._correction_ns

    def map(self, stamp_ms: int, arrival_ns: int) -> int:
        """Host time (ns) of the scan stamped ``stamp_ms`` that arrived at ``arrival_ns``."""
        step = (stamp_ms - self._last_stamp_ms) % scip.TIMESTAMP_MODULUS_MS
        if step >= scip.TIMESTAMP_MODULUS_MS // 2:
            step -= scip.TIMESTAMP_MODULUS_MS
        self._last_stamp_ms = stamp_ms
        self._unwrapped_ms += step
        synced_ns = self._host_ns + (self._unwrapped_ms - self._device_ms) * 1_000_000
        delay_ns = arrival_ns - synced_ns
        if self._window_min_ns is None or delay_ns < self._window_min_ns:
            self._window_min_ns = delay_ns
        self._count += 1
        if self._count % self._window == 0:
            if self._reference_ns is None:
                self._reference_ns = self._window_min_ns
            else:
                target = self._window_min_ns - self._reference_ns
                self._correction_ns += (target - self._correction_ns) // 2
            self._window_min_ns = None
        return synced_ns + self._correction_ns


@dataclass(slots=True)
class _Counters:
    scans_ok: int = 0
    rejected: dict[str, int] = field(default_factory=dict)
    timeouts: int = 0
    disconnects: int = 0
    reconnects: int = 0
    callback_errors: int = 0

    def reject(self, reason: str, count: int = 1) -> None:
        self.rejected[reason] = self.rejected.get(reason, 0) + count


class UrgDriver:
    """A URG-04LX on a pyserial URL, scanning continuously on a reader thread.

    Thread model: until :meth:`start` the caller's thread owns the port; after it, only the
    reader thread touches the port, until :meth:`stop` has joined it.
    """

    def __init__(
        self,
        url: str,
        *,
        baudrate: int = 115200,
        start_step: int | None = None,
        end_step: int | None = None,
        cluster_count: int = 1,
        timeout_scans: float = 5.0,
        reply_timeout_s: float = 1.0,
        reconnect_delay_s: float = 0.5,
        read_timeout_s: float = 0.02,
        on_scan: Callable[[UrgScan], None] | None = None,
        clock_ns: Callable[[], int] = time.time_ns,
        clock_probes: int = 10,
    ) -> None:
        """Configure the driver; nothing is opened until :meth:`open` or :meth:`start`.

        Args:
            url: pyserial URL or device path (``/dev/ttyACM0``, ``socket://127.0.0.1:7102``).
            baudrate: serial speed (ignored by USB CDC and sockets).
            start_step, end_step: steps to measure; default the sensor's whole range (PP).
            cluster_count: adjacent steps merged into one reading by the sensor.
            timeout_scans: reconnect when no scan arrives for this many scan periods.
            reply_timeout_s: how long to wait for the reply to a command (s).
            reconnect_delay_s: pause between reconnection attempts (s).
            read_timeout_s: longest a single read blocks (s) on a port without a descriptor
                (``loop://``, ``spy://``); a tty or socket is waited on until its next bytes,
                and :meth:`stop` wakes that wait.
            on_scan: called on the reader thread with every scan; keep it short.
            clock_ns: host clock stamping the scans (ns).
            clock_probes: ``TM1`` readings of the sensor's timer per connection (0: do not use
                the time-stamp mode; scans then have no ``measured_ns``).
        """
        if timeout_scans <= 0 or reply_timeout_s <= 0 or reconnect_delay_s < 0:
            raise ValueError("timeouts must be positive and the reconnect delay non-negative")
        self._url = url
        self._baudrate = baudrate
        self._start_step = start_step
        self._end_step = end_step
        self._cluster_count = cluster_count
        self._timeout_scans = timeout_scans
        self._reply_timeout_s = reply_timeout_s
        self._reconnect_delay_s = reconnect_delay_s
        self._read_timeout_s = read_timeout_s
        self._on_scan = on_scan
        self._clock_ns = clock_ns
        self._clock_probes = clock_probes
        self._scanner_clock: ScannerClock | None = None
        self._port: serial.SerialBase | None = None
        self._fd: int | None = None
        self._wake_r: int | None = None
        self._wake_w: int | None = None
        self._buffer = bytearray()
        self._version: dict[str, str] = {}
        self._params: scip.SensorParameters | None = None
        self._md_command = b""
        self._md_prefix = b""
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._new_scan = threading.Condition(self._lock)
        self._latest: UrgScan | None = None
        self._seq = 0
        self._counters = _Counters()
        self._last_scan_s = 0.0

    # ------------------------------------------------------------------ public API

    @property
    def url(self) -> str:
        """The port this driver opens."""
        return self._url

    @property
    def version(self) -> dict[str, str]:
        """The ``VV`` reply of the last connection (VEND, PROD, FIRM, PROT, SERI)."""
        return dict(self._version)

    @property
    def parameters(self) -> scip.SensorParameters:
        """The ``PP`` reply of the last connection.

        Raises:
            DeviceError: the driver has not been opened yet.
        """
        if self._params is None:
            raise DeviceError(f"URG on {self._url} has not been opened")
        return self._params

    @property
    def scanner_clock(self) -> ScannerClock | None:
        """The map from the sensor's timer to the host clock of the last connection, if any."""
        return self._scanner_clock

    @property
    def is_running(self) -> bool:
        """True while the reader thread runs."""
        return self._thread is not None and self._thread.is_alive()

    def stats(self) -> UrgStats:
        """A snapshot of the counters."""
        with self._lock:
            c = self._counters
            return UrgStats(
                scans_ok=c.scans_ok,
                rejected=dict(c.rejected),
                timeouts=c.timeouts,
                disconnects=c.disconnects,
                reconnects=c.reconnects,
                callback_errors=c.callback_errors,
            )

    def latest_scan(self) -> UrgScan | None:
        """The most recent scan, or ``None`` before the first one."""
        with self._lock:
            return self._latest

    def wait_for_scan(self, *, after_seq: int = 0, timeout_s: float = 1.0) -> UrgScan | None:
        """Block until a scan with ``seq > after_seq`` exists; ``None`` after ``timeout_s``."""
        deadline = time.monotonic() + timeout_s
        with self._new_scan:
            while self._latest is None or self._latest.seq <= after_seq:
                remaining = deadline - time.monotonic()
                if remaining <= 0 or not self._new_scan.wait(timeout=remaining):
                    return None
            return self._latest

    def open(self) -> None:
        """Open the port, stop any running stream, read version and parameters.

        Raises:
            DeviceError: the port cannot be opened, or the sensor does not answer ``VV``/``PP``.
        """
        if self._port is not None:
            return
        self._connect()

    def start(self) -> None:
        """Open if needed, start continuous scanning and the reader thread.

        Raises:
            DeviceError: as :meth:`open`, or the sensor refuses the ``MD`` command.
        """
        if self.is_running:
            return
        self.open()
        try:
            self._start_stream()
        except DeviceError:
            self._close_port()
            raise
        self._stop.clear()
        # stop() writes to this pipe: the reader, waiting on the port's descriptor for the next
        # scan, then wakes at once instead of polling the stop flag.
        self._wake_r, self._wake_w = os.pipe()
        self._thread = threading.Thread(target=self._run, name="urg-reader", daemon=True)
        self._thread.start()

    def stop(self, *, timeout_s: float = 2.0) -> None:
        """Stop the reader thread and the sensor's stream (``QT``); the port stays open."""
        self._stop.set()
        if self._wake_w is not None:
            os.write(self._wake_w, b"x")
        if self._thread is not None:
            self._thread.join(timeout=timeout_s)
            if self._thread.is_alive():
                raise DeviceError(f"URG reader on {self._url} did not stop within {timeout_s} s")
            self._thread = None
        self._close_wake_pipe()
        if self._port is not None:
            try:
                self._transact(scip.build_qt(), timeout_s=min(self._reply_timeout_s, 0.5))
            except DeviceError as exc:
                # Stopping a sensor that is already gone must not fail the shutdown.
                _log.debug("URG on %s: QT unanswered on stop: %s", self._url, exc)

    def close(self) -> None:
        """Stop (if running) and close the port."""
        try:
            self.stop()
        finally:
            self._close_port()

    def __enter__(self) -> UrgDriver:
        self.start()
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ connection

    def _connect(self) -> None:
        """Open the port and run the handshake; on failure the port is closed again."""
        try:
            port = serial.serial_for_url(
                self._url,
                baudrate=self._baudrate,
                timeout=self._read_timeout_s,
                write_timeout=self._reply_timeout_s,
            )
        except (serial.SerialException, OSError, ValueError) as exc:
            raise DeviceError(f"cannot open URG on {self._url}: {exc}") from exc
        self._port = port
        self._fd = raw_descriptor(port)
        self._buffer.clear()
        try:
            # A URG booting in SCIP 1.1 switches here; one already in 2.0 refuses it, harmlessly.
            self._try_transact(b"SCIP2.0\n", timeout_s=0.3)
            # A host that died in time-adjust mode left the sensor refusing everything but TM.
            self._try_transact(scip.build_tm(2), timeout_s=0.3)
            self._transact(scip.build_qt())
            version = scip.decode_info(self._transact(scip.build_vv()))
            params = scip.decode_parameters(scip.decode_info(self._transact(scip.build_pp())))
            self._scanner_clock = self._sync_clock()
        except DecodeError as exc:
            self._close_port()
            raise DeviceError(f"URG on {self._url} sent an invalid VV/PP reply: {exc}") from exc
        except DeviceError:
            self._close_port()
            raise
        self._version = version
        self._params = params

    def _sync_clock(self) -> ScannerClock | None:
        """Read the sensor's timer in time-stamp mode; ``None`` if it has no such mode."""
        if self._clock_probes <= 0:
            return None
        reply = self._try_transact(scip.build_tm(0), timeout_s=min(self._reply_timeout_s, 0.5))
        if reply is None or reply.status not in ("00", "02"):
            status = "no reply" if reply is None else reply.status
            _log.info("URG on %s has no time-stamp mode (%s); scans dated by arrival",
                      self._url, status)
            return None
        best: tuple[int, int, int] | None = None  # (round trip, host mid-point, timer)
        try:
            for _ in range(self._clock_probes):
                sent_ns, reply, received_ns = self._timed_tm1()
                device_ms = scip.decode_time_reply(reply)
                round_trip_ns = received_ns - sent_ns
                if best is None or round_trip_ns < best[0]:
                    best = (round_trip_ns, sent_ns + round_trip_ns // 2, device_ms)
        finally:
            self._try_transact(scip.build_tm(2))
        assert best is not None
        _log.debug("URG on %s: timer %d ms at host %d ns (round trip %.2f ms)",
                   self._url, best[2], best[1], best[0] * 1e-6)
        return ScannerClock(best[1], best[2])

    def _timed_tm1(self) -> tuple[int, scip.Reply, int]:
        """Send ``TM1``; (host time sent, reply, host time its last byte was read).

        The reply is read up to its blank line byte by byte (it is a dozen bytes), so its
        arrival is seen when it lands, not when a chunked read times out.
        """
        assert self._port is not None
        command = scip.build_tm(1)
        deadline = time.monotonic() + self._reply_timeout_s
        sent_ns = self._clock_ns()
        self._write(command)
        while time.monotonic() < deadline:
            try:
                frame = bytes(self._port.read_until(b"\n\n", 256))
            except (serial.SerialException, OSError) as exc:
                raise DeviceError(f"URG on {self._url}: read failed: {exc}") from exc
            received_ns = self._clock_ns()
            start = frame.find(b"TM1\n")
            if start < 0 or not frame.endswith(b"\n\n"):
                continue  # noise, or a late reply to something else
            try:
                return sent_ns, scip.parse_reply(frame[start:]), received_ns
            except DecodeError:
                continue
        raise DeviceError(f"URG on {self._url} did not answer TM1")

    def _start_stream(self) -> None:
        params = self.parameters
        start = params.first_step if self._start_step is None else self._start_step
        end = params.last_step if self._end_step is None else self._end_step
        self._md_command = scip.build_md(
            start_step=start, end_step=end, cluster_count=self._cluster_count
        )
        self._md_prefix = self._md_command[:13]
        reply = self._transact(self._md_command)
        if reply.status != "00":
            meaning = scip.status_meaning("MD", reply.status)
            raise DeviceError(f"URG on {self._url} refused MD: {reply.status} ({meaning})")
        self._last_scan_s = time.monotonic()

    def _close_wake_pipe(self) -> None:
        wake_r, wake_w = self._wake_r, self._wake_w
        self._wake_r = self._wake_w = None
        for fd in (wake_r, wake_w):
            if fd is not None:
                os.close(fd)

    def _close_port(self) -> None:
        port, self._port = self._port, None
        self._fd = None
        if port is not None:
            try:
                port.close()
            except (serial.SerialException, OSError) as exc:
                _log.debug("URG on %s: error closing port: %s", self._url, exc)

    def _read(self, wait_s: float) -> bytes:
        """What the port has, waiting up to ``wait_s`` for the first byte (b"": none).

        A tty or a ``socket://`` port is read on its descriptor: ``select`` until bytes
        arrive (or :meth:`stop` writes to the wake pipe), then all there are with one
        ``os.read``; so the reader wakes once a scan, not once a ``read_timeout_s``. pyserial's
        ``read`` of a chunk waits out the whole timeout whenever fewer bytes come (a scan is
        about 2 KB); it still reads the ports without a descriptor, each read bounded by
        ``read_timeout_s``. Readable with nothing to read is a vanished device.
        """
        port = self._port
        assert port is not None
        fd = self._fd
        try:
            if fd is None:
                return bytes(port.read(_READ_CHUNK_BYTES))
            wake = self._wake_r
            ready = select.select((fd,) if wake is None else (fd, wake), (), (),
                                  max(0.0, wait_s))[0]
            if fd not in ready:
                return b""
            data = os.read(fd, _READ_CHUNK_BYTES)
        except (BlockingIOError, InterruptedError):
            return b""
        except (serial.SerialException, OSError, ValueError) as exc:
            raise DeviceError(f"URG on {self._url}: read failed: {exc}") from exc
        if not data:
            raise DeviceError(f"URG on {self._url}: read failed: the port reports data but "
                              "returned none (device disconnected or connection closed?)")
        return data

    def _write(self, data: bytes) -> None:
        if self._port is None:
            raise DeviceError(f"URG on {self._url} is not open")
        try:
            self._port.write(data)
            self._port.flush()
        except (serial.SerialException, OSError) as exc:
            raise DeviceError(f"URG on {self._url}: write failed: {exc}") from exc

    def _transact(self, command: bytes, *, timeout_s: float | None = None) -> scip.Reply:
        """Send ``command`` and return its reply, skipping stale replies and garbage.

        Raises:
            DeviceError: no valid reply echoing ``command`` within the timeout.
        """
        reply = self._try_transact(command, timeout_s=timeout_s)
        if reply is None:
            text = command.rstrip(b"\n").decode("ascii", "replace")
            raise DeviceError(f"URG on {self._url} did not answer {text}")
        return reply

    def _try_transact(self, command: bytes, *, timeout_s: float | None = None) -> scip.Reply | None:
        """As :meth:`_transact`, but ``None`` when no valid reply came in time."""
        self._write(command)
        echo = command.rstrip(b"\n") + b"\n"
        deadline = time.monotonic() + (self._reply_timeout_s if timeout_s is None else timeout_s)
        in_reader = threading.current_thread() is self._thread
        while time.monotonic() < deadline:
            if in_reader and self._stop.is_set():
                raise DeviceError(f"URG on {self._url}: stopping")
            self._buffer += self._read(deadline - time.monotonic())
            while (end := scip.find_reply_end(self._buffer)) >= 0:
                frame = bytes(self._buffer[:end])
                del self._buffer[:end]
                start = frame.find(echo)
                if start < 0:
                    continue  # a scan still in flight from before, or noise: not ours
                try:
                    return scip.parse_reply(frame[start:])
                except DecodeError:
                    continue
            if len(self._buffer) > _MAX_PENDING_BYTES:
                self._buffer.clear()
        return None

    # ------------------------------------------------------------------ reader thread

    def _run(self) -> None:
        while not self._stop.is_set():
            if self._port is None:
                self._reconnect()
                continue
            timeout_s = self._timeout_scans * self.parameters.scan_period_s
            try:
                # Until the next scan, or until it is late enough to reconnect.
                data = self._read(self._last_scan_s + timeout_s - time.monotonic() + 0.001)
            except DeviceError as exc:
                _log.warning("%s; reconnecting", exc)
                with self._lock:
                    self._counters.disconnects += 1
                self._close_port()
                continue
            if data:
                self._buffer += data
                self._drain_frames()
            if time.monotonic() - self._last_scan_s > timeout_s:
                _log.warning("URG on %s: no scan for %.2f s; reconnecting", self._url, timeout_s)
                with self._lock:
                    self._counters.timeouts += 1
                self._close_port()

    def _reconnect(self) -> None:
        try:
            self._connect()
            self._start_stream()
        except DeviceError as exc:
            _log.debug("URG reconnect failed: %s", exc)
            self._close_port()
            self._stop.wait(self._reconnect_delay_s)
            return
        with self._lock:
            self._counters.reconnects += 1
        _log.info("URG on %s reconnected", self._url)

    def _drain_frames(self) -> None:
        while (end := scip.find_reply_end(self._buffer)) >= 0:
            frame = bytes(self._buffer[:end])
            del self._buffer[:end]
            self._handle_frame(frame)
        if len(self._buffer) > _MAX_PENDING_BYTES:
            with self._lock:
                self._counters.reject("oversized")
            self._buffer.clear()

    def _handle_frame(self, frame: bytes) -> None:
        start = frame.find(self._md_prefix)
        if start > 0:
            # Noise ahead of a scan: keep the scan, count the noise.
            with self._lock:
                self._counters.reject("garbage")
            frame = frame[start:]
        try:
            reply = scip.parse_reply(frame)
            if reply.echo[:13] != self._md_prefix:
                with self._lock:
                    self._counters.reject("unexpected")
                return
            if reply.status == "00":
                return  # the acknowledgement of our MD
            if reply.status != "99":
                _log.warning(
                    "URG on %s: status %s (%s)",
                    self._url,
                    reply.status,
                    scip.status_meaning("MD", reply.status),
                )
                with self._lock:
                    self._counters.reject("status")
                return
            decoded = scip.decode_scan(reply)
        except DecodeError as exc:
            with self._lock:
                self._counters.reject(exc.reason)
            return
        self._publish(decoded)

    def _publish(self, decoded: scip.ScanReply) -> None:
        params = self.parameters
        min_mm = max(params.min_range_mm, scip.MIN_VALID_RANGE_MM)
        readings = decoded.ranges_mm
        if readings and min(readings) >= min_mm:
            # No error code in the scan: every reading in metres, without a frame per beam.
            ranges_m = tuple(map(_M_PER_MM.__rmul__, readings))
        else:
            ranges_m = tuple(NO_RETURN_M if r < min_mm else r * _M_PER_MM for r in readings)
        cluster = max(decoded.cluster_count, 1)
        # A clustered reading stands for the middle of its group of steps.
        first_step = decoded.start_step + (cluster - 1) / 2.0
        now_ns = self._clock_ns()
        self._last_scan_s = time.monotonic()
        clock = self._scanner_clock
        measured_ns = None if clock is None else clock.map(decoded.timestamp_ms, now_ns)
        with self._new_scan:
            self._seq += 1
            scan = UrgScan(
                seq=self._seq,
                stamp_ns=now_ns,
                device_stamp_ms=decoded.timestamp_ms,
                ranges_m=ranges_m,
                angle_min_rad=params.step_angle_rad(first_step),
                angle_increment_rad=params.angle_increment_rad * cluster,
                range_min_m=params.min_range_mm * 0.001,
                range_max_m=params.max_range_mm * 0.001,
                scan_period_s=params.scan_period_s,
                measured_ns=measured_ns,
            )
            self._latest = scan
            self._counters.scans_ok += 1
            self._new_scan.notify_all()
        if self._on_scan is not None:
            try:
                self._on_scan(scan)
            except Exception:
                # A consumer's bug must not stop the scanner; it is logged and counted.
                with self._lock:
                    self._counters.callback_errors += 1
                _log.exception("URG on_scan callback failed")
