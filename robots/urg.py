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
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import serial

from convoy_runtime.engine.errors import DeviceError
from protocols import scip
from protocols.errors import DecodeError

__all__ = ["NO_RETURN_M", "UrgDriver", "UrgScan", "UrgStats"]

_log = logging.getLogger(__name__)

#: Range reported for a beam without a valid return (an error code from the sensor).
NO_RETURN_M = math.inf

_READ_CHUNK_BYTES = 4096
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
            read_timeout_s: longest a single port read blocks (s); bounds stop latency.
            on_scan: called on the reader thread with every scan; keep it short.
            clock_ns: host clock stamping the scans (ns).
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
        self._port: serial.SerialBase | None = None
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
        self._thread = threading.Thread(target=self._run, name="urg-reader", daemon=True)
        self._thread.start()

    def stop(self, *, timeout_s: float = 2.0) -> None:
        """Stop the reader thread and the sensor's stream (``QT``); the port stays open."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=timeout_s)
            if self._thread.is_alive():
                raise DeviceError(f"URG reader on {self._url} did not stop within {timeout_s} s")
            self._thread = None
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
        self._buffer.clear()
        try:
            # A URG booting in SCIP 1.1 switches here; one already in 2.0 refuses it, harmlessly.
            self._try_transact(b"SCIP2.0\n", timeout_s=0.3)
            self._transact(scip.build_qt())
            version = scip.decode_info(self._transact(scip.build_vv()))
            params = scip.decode_parameters(scip.decode_info(self._transact(scip.build_pp())))
        except DecodeError as exc:
            self._close_port()
            raise DeviceError(f"URG on {self._url} sent an invalid VV/PP reply: {exc}") from exc
        except DeviceError:
            self._close_port()
            raise
        self._version = version
        self._params = params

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

    def _close_port(self) -> None:
        port, self._port = self._port, None
        if port is not None:
            try:
                port.close()
            except (serial.SerialException, OSError) as exc:
                _log.debug("URG on %s: error closing port: %s", self._url, exc)

    def _read(self) -> bytes:
        assert self._port is not None
        try:
            return bytes(self._port.read(_READ_CHUNK_BYTES))
        except (serial.SerialException, OSError) as exc:
            raise DeviceError(f"URG on {self._url}: read failed: {exc}") from exc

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
            self._buffer += self._read()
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
            try:
                data = self._read()
            except DeviceError as exc:
                _log.warning("%s; reconnecting", exc)
                with self._lock:
                    self._counters.disconnects += 1
                self._close_port()
                continue
            if data:
                self._buffer += data
                self._drain_frames()
            timeout_s = self._timeout_scans * self.parameters.scan_period_s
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
        ranges_m = tuple(NO_RETURN_M if r < min_mm else r * 0.001 for r in decoded.ranges_mm)
        cluster = max(decoded.cluster_count, 1)
        # A clustered reading stands for the middle of its group of steps.
        first_step = decoded.start_step + (cluster - 1) / 2.0
        now_ns = self._clock_ns()
        self._last_scan_s = time.monotonic()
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
