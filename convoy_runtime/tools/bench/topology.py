"""``convoy bench topology``: join, leave, split and merge in lockstep, against the targets.

:func:`run_topology_bench` runs one scenario of
:data:`~convoy_runtime.tools.sim.topology_lockstep.TOPOLOGY_SCENARIOS` (or all of them) and returns
the JSON-able figures; :func:`print_topology` renders them with rich.
"""

from __future__ import annotations

import json
import math
from typing import Any

from convoy_runtime.tools.sim.topology_lockstep import (
    TOPOLOGY_SCENARIOS,
    evaluate_topology,
    run_topology_lockstep,
)

__all__ = ["main", "print_topology", "run_topology_bench"]


def run_topology_bench(scenario: str = "all") -> list[dict[str, Any]]:
    """The figures of one scenario by name, or of every one for ``"all"``.

    Raises:
        ConfigError: unknown scenario name.
    """
    names = sorted(TOPOLOGY_SCENARIOS) if scenario == "all" else [scenario]
    return [evaluate_topology(run_topology_lockstep(name)) for name in names]


def _fmt(value: Any) -> str:
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, float):
        return f"{value:.3f}" if math.isfinite(value) else str(value)
    return str(value)


def print_topology(results: list[dict[str, Any]]) -> None:
    """One row per scenario, then each scenario's events and checks."""
    from rich.console import Console
    from rich.table import Table

    console = Console(width=max(Console().width, 120))
    table = Table(title="convoy bench topology (lockstep, body-to-body gaps)")
    for col in ("scenario", "manoeuvre s", "re-form s", "min gap m", "pair",
                "cross-track max m", "mover max m", "peak accel m/s²", "pass"):
        table.add_column(col, justify="right")
    for r in results:
        worst = max(r["cross_track_max_m"].values(), default=0.0)
        mover = max(r["mover_cross_track_max_m"].values(), default=0.0)
        table.add_row(
            r["scenario"], f"{r['manoeuvre_start_s']:.1f}–{r['manoeuvre_end_s']:.1f}",
            _fmt(r["time_to_reform_s"]), _fmt(r["min_gap_m"]), "-".join(r["min_gap_pair"]),
            _fmt(worst), _fmt(mover), _fmt(r["peak_accel_mps2"]),
            "[green]yes[/]" if all(c["pass"] for c in r["checks"]) else "[red]no[/]",
        )
    console.print(table)
    for r in results:
        console.print(f"[bold]{r['scenario']}[/]: {r['description']}")
        for e in r["events"]:
            console.print(f"  t={e['t_s']:6.2f} s v{e['version']} {e['event']} {e['robot']}: "
                          f"{e['from']} → {e['to']} {e['detail']}")
        for c in r["checks"]:
            mark = "[green]PASS[/]" if c["pass"] else "[red]FAIL[/]"
            console.print(f"  {mark} {c['target']}: {_fmt(c['value'])}")


def main(scenario: str = "all", *, as_json: bool = False) -> list[dict[str, Any]]:
    """What ``convoy bench topology`` does: run, then print JSON or tables."""
    results = run_topology_bench(scenario)
    if as_json:
        print(json.dumps(results, indent=2))
    else:
        print_topology(results)
    return results
