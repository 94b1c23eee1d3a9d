"""Camera monitoring: JPEG frames of an on-board camera on the robot's ``camera`` key.

The paper's last follower carries a Raspberry Pi camera (``raspicam_node``) so the operator
sees the convoy from its tail. Here a :class:`CameraSource` delivers JPEG images and a
:class:`CameraStreamer` publishes them as :class:`~protocols.messages.CameraFrame` at a low
rate (``[camera] rate_hz``, 2 Hz by default), best effort, on two threads of its own:

- ``camera-grab`` takes one image per period from the source; a failing camera is closed,
  counted, logged once per outage and reopened every ``reconnect_s``;
- ``camera-send`` publishes the newest grabbed image. Between the two sits a one-frame mailbox:
  when publishing is slower than grabbing, the unsent frame is replaced (and counted as
  dropped), so nothing queues up and nothing ever waits on the control loop, or it on them.

Sources (``[camera] source``):

==========================  =====================================================================
``picamera2``               :class:`PiCamera2Source`, the Pi camera through ``picamera2``
                            (Raspberry Pi OS: ``apt install python3-picamera2``)
``v4l2:/dev/video0``        :class:`OpenCvSource`: a V4L2 device, an index (``v4l2:0``) or any
                            URL OpenCV opens (extra ``camera``: opencv-python-headless)
``tcp://127.0.0.1:PORT``    :class:`TcpJpegSource`: the world simulator's camera
                            (``protocols/camera_link.py`` framing)
==========================  =====================================================================

Robot side: this module imports no numpy; the OpenCV and picamera2 backends (which need it)
are imported when their source opens, with an error that names what to install.
"""

from __future__ import annotations

import io
import logging
import select
import socket
import threading
import time
from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any
from urllib.parse import urlsplit

from pydantic import ValidationError

from convoy_runtime.engine.bus import Bus
from convoy_runtime.engine.config import CameraSettings
from convoy_runtime.engine.counters import LockedCounters
from convoy_runtime.engine.errors import ConvoyError, DeviceError
from protocols import camera_link
from protocols.errors import DecodeError
from protocols.keys import robot_key
from protocols.messages import CameraFrame

__all__ = [
    "CameraError",
    "CameraSource",
    "CameraStats",
    "CameraStreamer",
    "Image",
    "OpenCvSource",
    "PiCamera2Source",
    "TcpJpegSource",
    "make_source",
    "start_camera",
]

log = logging.getLogger("convoy.camera")

_MAX_DRAIN_FRAMES = 32
"""A TCP source reads at most this many buffered frames per grab to reach the newest."""


class CameraError(DeviceError):
    """The camera is missing, its backend is not installed, or a grab failed."""


@dataclass(frozen=True, slots=True)
class Image:
    """One JPEG image as a source delivers it: the stream and its size in pixels."""

    data: bytes
    width: int
    height: int


class CameraSource(ABC):
    """Where images come from. Not thread-safe: one thread opens, grabs and closes it."""

    @property
    @abstractmethod
    def name(self) -> str:
        """What the source is, for logs (``"v4l2:/dev/video0"``, ``"tcp://..."``)."""

    @abstractmethod
    def open(self) -> None:
        """Open the camera.

        Raises:
            CameraError: the device is absent or its backend is not installed.
        """

    @abstractmethod
    def grab(self, timeout_s: float) -> Image:
        """The newest image, waiting at most about ``timeout_s``.

        Raises:
            CameraError: no image (device gone, timeout, garbage); close and reopen.
        """

    @abstractmethod
    def close(self) -> None:
        """Release the camera (idempotent)."""


class PiCamera2Source(CameraSource):
    """The Raspberry Pi camera through ``picamera2`` (libcamera), JPEG-encoded by it.

    Args:
        width, height: the image size in pixels.
        quality: JPEG quality, 1..95.
    """

    def __init__(self, *, width: int, height: int, quality: int = 70) -> None:
        self.width = width
        self.height = height
        self.quality = quality
        self._cam: Any = None

    @property
    def name(self) -> str:
        return "picamera2"

    def open(self) -> None:
        try:
            from picamera2 import Picamera2
        except ImportError:
            raise CameraError(
                "camera source 'picamera2' needs the picamera2 package (Raspberry Pi OS: "
                "apt install python3-picamera2; it is not on PyPI for other machines)"
            ) from None
        try:
            cam = Picamera2()
            cam.configure(cam.create_video_configuration(
                main={"size": (self.width, self.height), "format": "RGB888"}))
            cam.options["quality"] = self.quality
            cam.start()
        except Exception as exc:  # libcamera raises RuntimeError, IndexError (no camera), ...
            raise CameraError(f"the Pi camera cannot be opened: {exc}") from None
        self._cam = cam

    def grab(self, timeout_s: float) -> Image:
        if self._cam is None:
            raise CameraError("the Pi camera is not open")
        buffer = io.BytesIO()
        try:
            job = self._cam.capture_file(buffer, format="jpeg", wait=False)
            self._cam.wait(job, timeout=timeout_s)
        except Exception as exc:  # picamera2's own errors and TimeoutError
            raise CameraError(f"Pi camera capture failed: {exc}") from None
        data = buffer.getvalue()
        return Image(data, self.width, self.height)

    def close(self) -> None:
        cam, self._cam = self._cam, None
        if cam is None:
            return
        try:
            cam.stop()
            cam.close()
        except Exception as exc:  # closing a camera that already failed may fail again
            log.debug("Pi camera close: %s", exc)


class OpenCvSource(CameraSource):
    """Any camera OpenCV opens: a V4L2 device path, a device index or a stream URL.

    Frames are resized to ``width`` × ``height`` when the device delivers another size and
    JPEG-encoded at ``quality``. Needs the ``camera`` extra (opencv-python-headless).
    """

    def __init__(self, target: str, *, width: int, height: int, quality: int = 70) -> None:
        if not target:
            raise CameraError("an OpenCV camera source needs a device or URL, e.g. "
                              "'v4l2:/dev/video0'")
        self.target = target
        self.width = width
        self.height = height
        self.quality = quality
        self._cv2: Any = None
        self._cap: Any = None

    @property
    def name(self) -> str:
        return f"v4l2:{self.target}"

    def open(self) -> None:
        try:
            import cv2
        except ImportError:
            raise CameraError(
                f"camera source {self.name!r} needs OpenCV: pip install 'convoy-runtime[camera]'"
            ) from None
        target: int | str = int(self.target) if self.target.isdigit() else self.target
        cap = cv2.VideoCapture(target)
        if not cap.isOpened():
            cap.release()
            raise CameraError(f"camera {self.target!r} cannot be opened (is it connected, and "
                              "may this user read it? group 'video')")
        cap.set(cv2.CAP_PROP_FRAME_WIDTH, self.width)
        cap.set(cv2.CAP_PROP_FRAME_HEIGHT, self.height)
        # One buffered frame: at 2 Hz a deeper driver queue would hand out stale pictures.
        cap.set(cv2.CAP_PROP_BUFFERSIZE, 1)
        self._cv2, self._cap = cv2, cap

    def grab(self, timeout_s: float) -> Image:
        cv2, cap = self._cv2, self._cap
        if cap is None:
            raise CameraError(f"camera {self.target!r} is not open")
        try:
            ok, picture = cap.read()
            if not ok or picture is None:
                raise CameraError(f"camera {self.target!r} delivered no frame")
            if picture.shape[1] != self.width or picture.shape[0] != self.height:
                picture = cv2.resize(picture, (self.width, self.height),
                                     interpolation=cv2.INTER_AREA)
            ok, encoded = cv2.imencode(".jpg", picture,
                                       [cv2.IMWRITE_JPEG_QUALITY, self.quality])
        except cv2.error as exc:  # a driver hiccup or an odd pixel format
            raise CameraError(f"camera {self.target!r}: {exc}") from None
        if not ok:
            raise CameraError(f"camera {self.target!r}: JPEG encoding failed")
        return Image(encoded.tobytes(), self.width, self.height)

    def close(self) -> None:
        cap, self._cap = self._cap, None
        if cap is not None:
            cap.release()


class TcpJpegSource(CameraSource):
    """JPEG frames from a TCP server in the framing of :mod:`protocols.camera_link` (the world
    simulator's camera). A grab returns the newest complete frame the server has sent.

    Args:
        host, port: the server.
        connect_timeout_s: how long opening may take.
    """

    def __init__(self, host: str, port: int, *, connect_timeout_s: float = 2.0) -> None:
        self.host = host
        self.port = port
        self.connect_timeout_s = connect_timeout_s
        self._sock: socket.socket | None = None

    @property
    def name(self) -> str:
        return f"tcp://{self.host}:{self.port}"

    def open(self) -> None:
        try:
            self._sock = socket.create_connection((self.host, self.port),
                                                  timeout=self.connect_timeout_s)
        except OSError as exc:
            raise CameraError(f"camera {self.name} cannot be reached: {exc}") from None

    def grab(self, timeout_s: float) -> Image:
        sock = self._sock
        if sock is None:
            raise CameraError(f"camera {self.name} is not open")
        data = self._read_frame(sock, timeout_s)
        # Frames the server sent while nobody grabbed are old news: keep only the newest.
        for _ in range(_MAX_DRAIN_FRAMES):
            try:
                readable, _, _ = select.select([sock], [], [], 0.0)
            except (OSError, ValueError) as exc:
                raise CameraError(f"camera {self.name}: {exc}") from None
            if not readable:
                break
            data = self._read_frame(sock, timeout_s)
        try:
            width, height = camera_link.jpeg_size(data)
        except DecodeError as exc:
            raise CameraError(f"camera {self.name} sent a broken JPEG: {exc}") from None
        return Image(data, width, height)

    def _read_frame(self, sock: socket.socket, timeout_s: float) -> bytes:
        deadline_s = time.monotonic() + timeout_s
        (length,) = camera_link.LENGTH.unpack(self._read_exact(sock, 4, deadline_s))
        try:
            camera_link.check_length(length)
        except DecodeError as exc:
            raise CameraError(f"camera {self.name}: {exc}") from None
        return self._read_exact(sock, length, deadline_s)

    def _read_exact(self, sock: socket.socket, n: int, deadline_s: float) -> bytes:
        chunks: list[bytes] = []
        got = 0
        while got < n:
            remaining_s = deadline_s - time.monotonic()
            if remaining_s <= 0:
                raise CameraError(f"camera {self.name}: no frame within the timeout")
            try:
                sock.settimeout(remaining_s)
                chunk = sock.recv(min(n - got, 1 << 16))
            except TimeoutError:
                raise CameraError(f"camera {self.name}: no frame within the timeout") from None
            except OSError as exc:
                raise CameraError(f"camera {self.name}: {exc}") from None
            if not chunk:
                raise CameraError(f"camera {self.name} closed the connection")
            chunks.append(chunk)
            got += len(chunk)
        return b"".join(chunks)

    def close(self) -> None:
        sock, self._sock = self._sock, None
        if sock is not None:
            sock.close()


def make_source(settings: CameraSettings) -> CameraSource:
    """The source ``settings.source`` names (not opened yet).

    Raises:
        CameraError: the source string is empty or names no known kind of source.
    """
    source = settings.source
    if source == "picamera2":
        return PiCamera2Source(width=settings.width, height=settings.height,
                               quality=settings.quality)
    if source.startswith("v4l2:"):
        return OpenCvSource(source.removeprefix("v4l2:"), width=settings.width,
                            height=settings.height, quality=settings.quality)
    if source.startswith("tcp://"):
        parts = urlsplit(source)
        try:
            port = parts.port
        except ValueError:
            port = None
        if not parts.hostname or port is None:
            raise CameraError(f"camera source {source!r}: use tcp://HOST:PORT")
        return TcpJpegSource(parts.hostname, port, connect_timeout_s=settings.timeout_s)
    raise CameraError(f"unknown camera source {source!r}: use 'picamera2', "
                      "'v4l2:/dev/video0' or 'tcp://HOST:PORT'")


@dataclass(frozen=True, slots=True)
class CameraStats:
    """What a :class:`CameraStreamer` did so far (a snapshot)."""

    grabbed: int = 0
    """Images taken from the source."""
    published: int = 0
    """Frames put on the bus."""
    dropped: int = 0
    """Grabbed frames replaced by a newer one before they could be sent (a slow bus)."""
    errors: int = 0
    """Failed opens, grabs and publishes."""
    reconnects: int = 0
    """Times the source was reopened after a failure."""
    last_error: str = ""


class CameraStreamer:
    """Grabs images from ``source`` at ``rate_hz`` and publishes them on ``key``, best effort.

    Args:
        source: the camera (opened on the grab thread, so a missing camera never delays the
            caller of :meth:`start`).
        bus: where to publish.
        key: the robot's ``camera`` key.
        sender: the robot id put in every frame.
        rate_hz: frames per second (at most; a slower source sets the pace).
        timeout_s: longest wait for one image.
        reconnect_s: pause before reopening a failed source.
        stamp_ns: the clock of the frames' ``stamp_ns`` (the agent's wall clock), read when
            the image is grabbed.
    """

    def __init__(self, source: CameraSource, bus: Bus, key: str, *, sender: str,
                 rate_hz: float = 2.0, timeout_s: float = 2.0, reconnect_s: float = 2.0,
                 stamp_ns: Callable[[], int] = time.time_ns) -> None:
        if rate_hz <= 0 or timeout_s <= 0 or reconnect_s <= 0:
            raise ValueError("rate_hz, timeout_s and reconnect_s must be positive")
        self.source = source
        self.key = key
        self.sender = sender
        self.rate_hz = rate_hz
        self.timeout_s = timeout_s
        self.reconnect_s = reconnect_s
        self._stamp_ns = stamp_ns
        self._publisher = bus.publisher(key)
        self._lock = threading.Lock()
        self._ready = threading.Condition(self._lock)
        self._mailbox: tuple[int, Image] | None = None
        self._counters = LockedCounters(CameraStats())
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []

    # -- lifecycle ----------------------------------------------------------------------------

    def start(self) -> None:
        """Start the grab and send threads (returns at once)."""
        if self._threads:
            return
        self._stop.clear()
        self._threads = [
            threading.Thread(target=self._grab_loop, name="camera-grab", daemon=True),
            threading.Thread(target=self._send_loop, name="camera-send", daemon=True),
        ]
        for thread in self._threads:
            thread.start()

    def stop(self, *, timeout_s: float = 3.0) -> None:
        """Stop both threads (each joined within ``timeout_s``) and close the source."""
        self._stop.set()
        with self._ready:
            self._ready.notify_all()
        for thread in self._threads:
            thread.join(timeout=timeout_s)
            if thread.is_alive():
                log.warning("camera thread %s did not stop within %.1f s", thread.name,
                            timeout_s)
        self._threads.clear()

    @property
    def stats(self) -> CameraStats:
        """The counters so far."""
        return self._counters.snapshot()

    # -- threads ------------------------------------------------------------------------------

    def _error(self, error: str) -> None:
        self._counters.update(lambda s: replace(s, errors=s.errors + 1, last_error=error))

    def _grab_loop(self) -> None:
        period_s = 1.0 / self.rate_hz
        opened = False
        failing = False
        try:
            next_s = time.monotonic()
            while not self._stop.is_set():
                if not opened:
                    try:
                        self.source.open()
                    except ConvoyError as exc:
                        failing = self._failed(f"open: {exc}", failing)
                        self._stop.wait(self.reconnect_s)
                        continue
                    opened = True
                    if failing:
                        self._counters.add(reconnects=1)
                try:
                    stamp_ns = self._stamp_ns()
                    image = self.source.grab(self.timeout_s)
                except ConvoyError as exc:
                    failing = self._failed(f"grab: {exc}", failing)
                    self.source.close()
                    opened = False
                    self._stop.wait(self.reconnect_s)
                    continue
                if failing:
                    log.info("camera %s delivers frames again", self.source.name)
                    failing = False
                self._post(stamp_ns, image)
                next_s += period_s
                now_s = time.monotonic()
                if next_s < now_s:  # the source is slower than the rate: do not catch up
                    next_s = now_s
                self._stop.wait(next_s - now_s)
        finally:
            self.source.close()

    def _failed(self, error: str, failing: bool) -> bool:
        self._error(error)
        # One warning per outage; the retries of a camera that stays away go to debug.
        if failing:
            log.debug("camera %s: %s", self.source.name, error)
        else:
            log.warning("camera %s: %s (retrying every %.1f s)", self.source.name, error,
                        self.reconnect_s)
        return True

    def _post(self, stamp_ns: int, image: Image) -> None:
        with self._ready:
            replaced = self._mailbox is not None
            self._mailbox = (stamp_ns, image)
            self._ready.notify()
        self._counters.add(grabbed=1, dropped=int(replaced))

    def _send_loop(self) -> None:
        while not self._stop.is_set():
            with self._ready:
                if self._mailbox is None:
                    self._ready.wait(timeout=0.5)
                item, self._mailbox = self._mailbox, None
            if item is None:
                continue
            stamp_ns, image = item
            try:
                frame = CameraFrame(width=image.width, height=image.height, data=image.data,
                                    stamp_ns=stamp_ns, sender=self.sender)
            except ValidationError as exc:
                self._error(f"bad image: {exc.errors()[0].get('msg', exc)}")
                continue
            try:
                self._publisher.put(frame)
            except ConvoyError as exc:
                self._error(f"publish: {exc}")
                log.debug("camera frame not published: %s", exc)
                continue
            self._counters.add(published=1)


def start_camera(settings: CameraSettings, bus: Bus, *, fleet: str, robot_id: str,
                 stamp_ns: Callable[[], int] = time.time_ns) -> CameraStreamer:
    """Start streaming the camera ``settings`` describe on ``robot_id``'s ``camera`` key.

    Raises:
        CameraError: the source string is invalid (a missing camera is not an error here:
            the streamer keeps retrying and counts the failures).
    """
    streamer = CameraStreamer(
        make_source(settings), bus, robot_key(fleet, robot_id, "camera"), sender=robot_id,
        rate_hz=settings.rate_hz, timeout_s=settings.timeout_s,
        reconnect_s=settings.reconnect_s, stamp_ns=stamp_ns,
    )
    streamer.start()
    log.info("camera %s streaming at %.1f Hz", streamer.source.name, settings.rate_hz)
    return streamer
