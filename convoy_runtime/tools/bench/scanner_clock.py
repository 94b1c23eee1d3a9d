"""``convoy bench scanner-clock``: how well each way of dating a URG scan finds its real time.

The driver reads a virtual URG-04LX over TCP, as the leader does; the virtual scanner's timer
runs ``drift_ppm`` fast against the host clock, as a real crystal does. For every scan the
truth is when the scanner's timer read the scan's stamp (its first step), on the host's
monotonic clock. Three estimates are compared with it:

- ``arrival``: the arrival time less ``[lidar] scan_latency_s`` (one scan period), what the
  leader used before the driver read the scanner's timer, and still uses for a scanner without
  the time-stamp mode;
- ``tm``: the time-stamp mode's reading at connection, then the scan stamps alone;
- ``tm+drift``: the same, corrected for drift by the arrivals (:class:`robots.urg.ScannerClock`,
  what the driver reports as ``measured_ns``).

Errors are in milliseconds (estimate minus truth); ``p95`` and ``max`` are of the magnitude.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from typing import Any

__all__ = ["print_scanner_clock_bench", "run_scanner_clock_bench"]


def _summary(errors_ms: list[float]) -> dict[str, float]:
    magnitudes = sorted(abs(e) for e in errors_ms)
    return {
        "mean_ms": round(sum(errors_ms) / len(errors_ms), 3),
        "p95_ms": round(magnitudes[min(len(magnitudes) - 1, math.ceil(0.95 * len(magnitudes)) - 1)], 3),
        "max_ms": round(magnitudes[-1], 3),
        "last_ms": round(errors_ms[-1], 3),
    }


def run_scanner_clock_bench(
    *,
    scans: int = 300,
    drift_ppm: float = 100.0,
    progress: Callable[[int, int], None] | None = None,
) -> dict[str, Any]:
    """Read ``scans`` scans (10 per second) and compare the three ways of dating them."""
    from convoy_runtime.engine.config import LidarSettings
    from convoy_runtime.tools.sim.virtual_urg import VirtualUrg, VirtualUrgServer
    from robots.urg import UrgDriver

    if scans < 10:
        raise ValueError("scans must be at least 10")
    latency_ns = int(LidarSettings().scan_latency_s * 1e9)
    urg = VirtualUrg(noise_sigma_m=0.005, seed=0, clock_drift_ppm=drift_ppm)
    errors: dict[str, list[float]] = {"arrival": [], "tm": [], "tm+drift": []}
    with VirtualUrgServer(urg) as server:
        driver = UrgDriver(server.url, clock_ns=time.monotonic_ns, reply_timeout_s=2.0,
                           timeout_scans=20.0)
        driver.start()
        try:
            clock = driver.scanner_clock
            if clock is None:
                raise RuntimeError("the virtual URG did not answer the time-stamp mode")
            sync_host_ns, sync_device_ms = clock.anchor
            after = 0
            deadline = time.monotonic() + scans * 0.1 * 3 + 10.0
            while len(errors["arrival"]) < scans and time.monotonic() < deadline:
                scan = driver.wait_for_scan(after_seq=after, timeout_s=2.0)
                if scan is None:
                    continue
                after = scan.seq
                truth_ns = urg.time_of_stamp(scan.device_stamp_ms) * 1e9
                tm_ns = sync_host_ns + (scan.device_stamp_ms - sync_device_ms) * 1e6
                errors["arrival"].append((scan.stamp_ns - latency_ns - truth_ns) * 1e-6)
                errors["tm"].append((tm_ns - truth_ns) * 1e-6)
                assert scan.measured_ns is not None
                errors["tm+drift"].append((scan.measured_ns - truth_ns) * 1e-6)
                if progress is not None:
                    progress(len(errors["arrival"]), scans)
            stats = driver.stats()
        finally:
            driver.close()
    if len(errors["arrival"]) < scans:
        raise RuntimeError(f"only {len(errors['arrival'])} of {scans} scans arrived in time")
    return {
        "scans": scans,
        "duration_s": round(scans * 0.1, 1),
        "drift_ppm": drift_ppm,
        "scan_latency_s": latency_ns * 1e-9,
        "rejected": stats.rejected,
        "methods": {name: _summary(values) for name, values in errors.items()},
    }


def print_scanner_clock_bench(result: dict[str, Any]) -> None:
    """Print the result as a table."""
    print(f"{result['scans']} scans over {result['duration_s']} s; scanner timer "
          f"{result['drift_ppm']:+.0f} ppm against the host; errors in ms (estimate - truth)")
    print(f"{'method':<10} {'mean':>8} {'p95 |e|':>8} {'max |e|':>8} {'last':>8}")
    for name, row in result["methods"].items():
        print(f"{name:<10} {row['mean_ms']:>8.2f} {row['p95_ms']:>8.2f} {row['max_ms']:>8.2f} "
              f"{row['last_ms']:>8.2f}")
    if result["rejected"]:
        print(f"rejected replies: {result['rejected']}")
