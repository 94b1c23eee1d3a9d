"""A robot's last pose on local storage, so that a restarted agent resumes where its robot
stands (``docs/safety.md``, a restarted agent).

The agent hands the store its map-frame pose every tick, with the velocity it commanded and
how long the board drives on with it unheard (the command's ttl); a writer thread puts the
newest one in ``<dir>/<robot>.pose.json`` at most every :data:`WRITE_PERIOD_S` (written to a
temporary file and renamed over the old one, so a crash mid-write leaves the previous pose,
never half of one). A process that ends on purpose stores its pose once more after the motors
were stopped (no coast). At start, :func:`decide_start` tells a fresh start from a restart
mid-run:

======================================================  =========================================
what the store holds                                    the agent starts from
======================================================  =========================================
no file (first boot, or removed by the operator)        the configured ``initial_pose`` (fresh)
a pose saved by this boot within ``resume_window_s``    that pose, moved on by its coast (a
                                                        restart mid-run: the board drove the last
                                                        command until its watchdog, then stood)
a pose of a robot that has not moved since its pose     that pose (it stands where it was set)
was set (configured or by ``convoy pose``)
anything else (older, another boot, unreadable)         nothing: READY with ``pose:unknown``
                                                        until ``convoy pose`` sets it
======================================================  =========================================

Robot side: no numpy.
"""

from __future__ import annotations

import json
import logging
import math
import os
import threading
import time
from dataclasses import dataclass
from enum import StrEnum
from pathlib import Path

from protocols.geometry import wrap_angle

log = logging.getLogger("convoy.pose_store")

PREDICTED_GAP_MARGIN_M = 0.10
"""A robot resumed from a pose stored by a process that ended unannounced (a SIGKILL: its
coast is a prediction) may be off by as much until an operator sets its pose: it keeps this
much more gap to the robot ahead, and the robot behind it keeps this much more to it."""
POSE_PREDICTED = "pose:predicted"
"""The fault such a robot reports in its status while its pose is that prediction."""

WRITE_PERIOD_S = 0.1
"""The stored pose is at most this old when a process dies without saying so (SIGKILL): ten
small writes a second."""
MOVED_M = 0.01
"""Wheel travel (m, both wheels together) after which the robot has moved from its set pose."""
BOOT_ID_FILE = Path("/proc/sys/kernel/random/boot_id")
"""Linux: a new random id at every boot of the machine."""


def boot_id() -> str:
    """This machine's boot id ("" where there is none): a pose saved by an earlier boot may be
    from before the robot was switched off and carried."""
    try:
        return BOOT_ID_FILE.read_text().strip()
    except OSError:
        return ""


@dataclass(frozen=True, slots=True)
class StoredPose:
    """What the store holds: the map-frame pose, when and by which boot it was saved, and
    whether the robot had moved since its pose was last set."""

    x_m: float
    y_m: float
    yaw_rad: float
    saved_ns: int
    boot_id: str
    moved: bool
    v_mps: float = 0.0
    omega_radps: float = 0.0
    coast_s: float = 0.0
    """How long the board drives on at (v_mps, omega_radps) if nothing follows this pose (the
    ttl of the last command; 0 once the motors were stopped)."""

    def coasted(self) -> tuple[float, float, float]:
        """The pose after the coast: the arc driven at (v, ω) for ``coast_s``."""
        v, w, t = self.v_mps, self.omega_radps, max(0.0, self.coast_s)
        yaw = self.yaw_rad
        if abs(w) < 1e-9:
            return (self.x_m + v * t * math.cos(yaw), self.y_m + v * t * math.sin(yaw), yaw)
        r = v / w
        yaw_end = yaw + w * t
        return (self.x_m + r * (math.sin(yaw_end) - math.sin(yaw)),
                self.y_m - r * (math.cos(yaw_end) - math.cos(yaw)),
                wrap_angle(yaw_end))


class StartKind(StrEnum):
    """Where a starting agent takes its pose from (:func:`decide_start`)."""

    FRESH = "fresh"
    RESUMED = "resumed"
    STANDING = "standing"
    UNKNOWN = "unknown"


@dataclass(frozen=True, slots=True)
class StartDecision:
    """The pose an agent starts from (None: unknown) and why."""

    kind: StartKind
    pose: tuple[float, float, float] | None
    reason: str


class UnreadableStore(Exception):
    """The state file exists but holds no valid pose (the decision is then: unknown)."""


def decide_start(stored: StoredPose | None, *, configured: tuple[float, float, float],
                 now_ns: int, boot: str, resume_window_s: float,
                 unreadable: str = "") -> StartDecision:
    """Tell a fresh start from a restart mid-run (the table of the module docstring).

    Args:
        stored: the store's content (None: no file).
        configured: the configured ``initial_pose`` (x_m, y_m, yaw_rad).
        now_ns: the wall clock now. boot: this machine's boot id.
        resume_window_s: how old a stored pose of a moving robot may be to resume from it.
        unreadable: why the file could not be read ("" if it was, or there is none).
    """
    if unreadable:
        return StartDecision(StartKind.UNKNOWN, None, f"the stored pose is unreadable "
                             f"({unreadable})")
    if stored is None:
        return StartDecision(StartKind.FRESH, configured, "no stored pose: a fresh start from "
                             "the configured initial pose")
    pose = (stored.x_m, stored.y_m, stored.yaw_rad)
    age_s = (now_ns - stored.saved_ns) * 1e-9
    same_boot = bool(boot) and stored.boot_id == boot
    if not stored.moved:
        return StartDecision(StartKind.STANDING, pose, "the robot has not moved since its "
                             "pose was set")
    if same_boot and 0.0 <= age_s <= resume_window_s:
        return StartDecision(StartKind.RESUMED, stored.coasted(), f"a restart mid-run: "
                             f"resuming from the pose stored {age_s:.1f} s ago (+ "
                             f"{stored.coast_s:.2f} s of coast)")
    why = (f"stored {age_s:.0f} s ago (more than {resume_window_s:g} s)" if same_boot
           else "stored before this machine booted")
    return StartDecision(StartKind.UNKNOWN, None, f"the robot had moved and its last pose was "
                         f"{why}: it may have been moved since")


class PoseStore:
    """The state file of one robot and the thread that writes it.

    Args:
        path: the file (its directory is created).
    """

    def __init__(self, path: Path) -> None:
        self.path = path
        self._boot = boot_id()
        self._lock = threading.Lock()
        self._pending: StoredPose | None = None
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.write_errors = 0

    @property
    def boot(self) -> str:
        """This machine's boot id, as the store writes it."""
        return self._boot

    def load(self) -> StoredPose | None:
        """The stored pose, or None when there is no file.

        Raises:
            UnreadableStore: the file exists but is not a valid stored pose.
        """
        try:
            text = self.path.read_text()
        except FileNotFoundError:
            return None
        except OSError as exc:
            raise UnreadableStore(f"{self.path}: {exc}") from None
        try:
            data = json.loads(text)
            stored = StoredPose(x_m=float(data["x_m"]), y_m=float(data["y_m"]),
                                yaw_rad=float(data["yaw_rad"]), saved_ns=int(data["saved_ns"]),
                                boot_id=str(data["boot_id"]), moved=bool(data["moved"]),
                                v_mps=float(data.get("v_mps", 0.0)),
                                omega_radps=float(data.get("omega_radps", 0.0)),
                                coast_s=float(data.get("coast_s", 0.0)))
        except (ValueError, TypeError, KeyError, AttributeError) as exc:
            raise UnreadableStore(f"{self.path}: {exc!r}") from None
        numbers = (stored.x_m, stored.y_m, stored.yaw_rad, stored.v_mps, stored.omega_radps,
                   stored.coast_s)
        if not all(math.isfinite(v) for v in numbers):
            raise UnreadableStore(f"{self.path}: a number is not finite")
        if abs(stored.v_mps) > 10.0 or abs(stored.omega_radps) > 50.0 or not (
                0.0 <= stored.coast_s <= 1.0):
            raise UnreadableStore(f"{self.path}: the stored velocity or coast is out of range")
        return stored

    def save(self, x_m: float, y_m: float, yaw_rad: float, *, moved: bool) -> None:
        """Write the pose now (on the caller's thread), atomically."""
        self._write(StoredPose(x_m, y_m, yaw_rad, time.time_ns(), self._boot, moved))

    def offer(self, x_m: float, y_m: float, yaw_rad: float, *, moved: bool, v_mps: float = 0.0,
              omega_radps: float = 0.0, coast_s: float = 0.0) -> None:
        """Hand over the newest pose (and the command the board drives on with, for
        ``coast_s``); the writer thread stores it within WRITE_PERIOD_S."""
        with self._lock:
            self._pending = StoredPose(x_m, y_m, yaw_rad, time.time_ns(), self._boot, moved,
                                       v_mps, omega_radps, coast_s)
        self._wake.set()

    def start(self) -> None:
        """Start the writer thread."""
        if self._thread is None:
            self._stop.clear()
            self._thread = threading.Thread(target=self._run, name="pose-store", daemon=True)
            self._thread.start()

    def stop(self) -> None:
        """Write what is pending and join the writer thread."""
        self._stop.set()
        self._wake.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None
        self._flush()

    def _run(self) -> None:
        while not self._stop.is_set():
            self._wake.wait()
            self._wake.clear()
            self._flush()
            self._stop.wait(WRITE_PERIOD_S)

    def _flush(self) -> None:
        with self._lock:
            pending, self._pending = self._pending, None
        if pending is not None:
            self._write(pending)

    def _write(self, stored: StoredPose) -> None:
        tmp = self.path.with_name(self.path.name + ".tmp")
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            tmp.write_text(json.dumps({
                "x_m": stored.x_m, "y_m": stored.y_m, "yaw_rad": stored.yaw_rad,
                "saved_ns": stored.saved_ns, "boot_id": stored.boot_id,
                "moved": stored.moved, "v_mps": stored.v_mps,
                "omega_radps": stored.omega_radps, "coast_s": stored.coast_s}))
            os.replace(tmp, self.path)
        except OSError as exc:
            self.write_errors += 1
            if self.write_errors == 1:
                log.warning("the pose could not be stored in %s: %s", self.path, exc)
