"""``convoy bench agent``: what one follower agent costs, and its pose → wheels latency.

A leader and one follower run as processes against the world on loopback (router, world,
two agents). Over the measurement window the follower's process is sampled with psutil:
``cpu_percent`` (% of one core), ``rss_mb`` (peak resident memory). The follower records, for
every SET_WHEELS frame computed from a freshly received predecessor pose, the time from the
leader's stamp on that pose to the frame leaving the serial port (``pose_to_wheels_ms``; the
two processes share this machine's wall clock) and the time from the pose's arrival in the
follower to the frame (``arrival_to_wheels_ms``). The follower's loop is driven by arrivals,
so there is no wait for a control tick to report separately (``tick_wait_ms`` = 0 by
construction; the fallback tick only runs when no pose arrives).
"""

from __future__ import annotations

import json
import statistics
import tempfile
import time
from pathlib import Path
from typing import Any

from convoy_runtime.tools.launch import Fleet, FleetOptions, plan_fleet

TARGETS = {"cpu_percent": 3.0, "rss_mb": 60.0, "pose_to_wheels_ms_p50": 2.0,
           "pose_to_wheels_ms_p99": 10.0}


def _percentile(values: list[float], q: float) -> float:
    if not values:
        return float("nan")
    ordered = sorted(values)
    index = min(len(ordered) - 1, max(0, round(q / 100.0 * (len(ordered) - 1))))
    return ordered[index]


def run_agent_bench(*, duration_s: float = 30.0, out_dir: Path | None = None,
                    progress: Any = None) -> dict[str, Any]:
    """Run the benchmark and return its figures (see the module docstring)."""
    import psutil

    work = Path(out_dir) if out_dir is not None else Path(tempfile.mkdtemp(prefix="bench-agent-"))
    metrics_file = work / "r1-metrics.json"
    plan = plan_fleet(FleetOptions(followers=1, delay_s=2.0), work)
    fleet = Fleet(plan, agent_args={"r1": ["--metrics-out", str(metrics_file)]})
    try:
        fleet.start()
        if not fleet.wait_for(lambda: fleet.view.states().get("r0") == "RUNNING"
                              and "r1" in fleet.view.states(), timeout_s=40.0):
            raise RuntimeError(f"the convoy did not start; see {plan.out_dir / 'logs'}")
        proc = psutil.Process(fleet.children["r1"].popen.pid)
        # Let start-up (imports, history backfill) pass before measuring.
        fleet.wait_for(lambda: False, timeout_s=3.0)
        cpu0 = proc.cpu_times()
        t0 = time.monotonic()
        rss_peak = proc.memory_info().rss
        while time.monotonic() - t0 < duration_s:
            fleet.wait_for(lambda: False, timeout_s=0.5)
            rss_peak = max(rss_peak, proc.memory_info().rss)
            if progress is not None:
                progress(time.monotonic() - t0, duration_s)
        cpu1 = proc.cpu_times()
        elapsed = time.monotonic() - t0
        cpu_s = (cpu1.user - cpu0.user) + (cpu1.system - cpu0.system)
        distance = fleet.view.snapshot().get("r1")
    finally:
        fleet.close()
    samples = json.loads(metrics_file.read_text()) if metrics_file.exists() else {}
    p2w = samples.get("pose_to_wheels_ms", [])
    a2w = samples.get("arrival_to_wheels_ms", [])
    result: dict[str, Any] = {
        "duration_s": round(elapsed, 1),
        "cpu_percent": round(100.0 * cpu_s / elapsed, 2),
        "rss_mb": round(rss_peak / 2**20, 1),
        "pose_to_wheels_ms_p50": round(_percentile(p2w, 50), 3),
        "pose_to_wheels_ms_p99": round(_percentile(p2w, 99), 3),
        "arrival_to_wheels_ms_p50": round(_percentile(a2w, 50), 3),
        "arrival_to_wheels_ms_p99": round(_percentile(a2w, 99), 3),
        "tick_wait_ms": 0.0,
        "latency_samples": len(p2w),
        "follower_moved_m": round(distance.distance_m, 2) if distance else 0.0,
    }
    result["pose_to_wheels_ms_mean"] = round(statistics.fmean(p2w), 3) if p2w else None
    result["targets"] = {
        name: {"limit": limit, "value": result[name],
               "pass": bool(result[name] == result[name] and result[name] <= limit)}
        for name, limit in TARGETS.items()
    }
    return result


def print_agent_bench(result: dict[str, Any]) -> None:
    """The figures as a rich table."""
    from rich.console import Console
    from rich.table import Table

    table = Table(title=f"convoy bench agent ({result['duration_s']} s, "
                        f"{result['latency_samples']} latency samples)")
    table.add_column("figure")
    table.add_column("value", justify="right")
    table.add_column("target", justify="right")
    for name in ("cpu_percent", "rss_mb", "pose_to_wheels_ms_p50", "pose_to_wheels_ms_p99",
                 "arrival_to_wheels_ms_p50", "arrival_to_wheels_ms_p99", "tick_wait_ms"):
        target = result["targets"].get(name)
        mark = "" if target is None else (
            f"≤ {target['limit']} {'[green]ok[/]' if target['pass'] else '[red]missed[/]'}")
        table.add_row(name, str(result[name]), mark)
    Console().print(table)
