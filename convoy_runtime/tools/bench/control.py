"""``convoy bench control``: follower laws on lockstep scenarios, measured against targets.

:func:`run_control_bench` runs one scenario with one controller (or all of them) in the
lockstep harness and returns JSON-able dicts; :func:`print_tables` renders them side by side
with rich; :func:`plot_run` draws the paths (the paper's Fig. 4a) and the last robot's speed
(Fig. 4b); :func:`main` does all of it the way the CLI calls it.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from convoy_runtime.engine.control.laws import CONTROLLER_NAMES
from convoy_runtime.tools.sim.lockstep import LockstepResult, nominal_path, run_lockstep
from convoy_runtime.tools.sim.metrics import (
    CentreLine,
    body_gaps_m,
    gap_series_m,
    omega_total_variation,
    restart_delays_s,
    steady_circle_radius_m,
    time_gap_error_s,
    wall_contacts,
)
from convoy_runtime.tools.sim.scenario import Scenario, load_scenario

__all__ = [
    "evaluate",
    "main",
    "plot_run",
    "print_tables",
    "run_control_bench",
    "steady_state_radii",
]

# Longest steady arc used for the steady-state circle radius (the paper's figure-eight).
_MIN_CIRCLE_S = 20.0


def _path_with_prehistory(res: LockstepResult, robot: int) -> CentreLine:
    """A robot's true path, preceded by the straight line it was on before t = 0."""
    sc = res.scenario
    v0 = max(abs(sc.initial_speed_mps), 1e-3)
    x0 = float(res.x_m[robot, 0])
    back = np.arange(-res.prehistory_m - sc.spacing_m * robot, 0.0, 0.05)
    return CentreLine(
        np.concatenate([x0 + back, res.x_m[robot]]),
        np.concatenate([np.zeros_like(back), res.y_m[robot]]),
        np.concatenate([back / v0, res.t_s]),
    )


def _circle(sc: Scenario) -> float | None:
    for seg in sc.leader:
        if abs(seg.omega_radps) > 1e-6 and seg.duration_s >= _MIN_CIRCLE_S:
            return seg.omega_radps
    return None


def steady_state_radii(
    sc: Scenario, omega_circle_radps: float, *, circle_s: float = 600.0, average_s: float = 20.0
) -> dict[str, Any]:
    """The paper law's steady circle per link: the scenario's column on one long circle.

    The paper law has no lateral feedback, so a follower's radius settles with a time constant
    of the order of 100 s on the figure-eight; a 63 s circle is still transient. This runs the
    same robots, gains and T on a ``circle_s`` circle and measures each robot's radius as the
    mean of v/ω over the last ``average_s`` seconds, next to the formula
    ``R_(i-1)·(k1/ω)·sin(ω/k2)`` applied to the measured radius of the robot ahead.
    """
    first = sc.leader[0]
    long_sc = sc.model_copy(
        update={
            "name": f"{sc.name}-circle",
            "settle_s": 0.0,
            "leader": [
                first,
                first.model_copy(update={"omega_radps": omega_circle_radps, "duration_s": circle_s}),
            ],
        }
    )
    res = run_lockstep(long_sc, "paper")
    lo = int(np.searchsorted(res.t_s, res.t_s[-1] - average_s))
    radius = [float(np.mean(res.v_mps[i, lo:] / res.omega_radps[i, lo:]))
              for i in range(sc.followers + 1)]
    params = sc.controllers.get("paper", {})
    k1 = float(params.get("k1", 1.0))
    k2 = float(params.get("k2", 1.0))
    w = abs(omega_circle_radps)
    formula = [radius[i - 1] * (k1 / w) * math.sin(w / k2) for i in range(1, len(radius))]
    return {
        "circle_s": circle_s,
        "radius_m": radius,
        "formula_m": formula,
        "error_m": [radius[i] - formula[i - 1] for i in range(1, len(radius))],
    }


def evaluate(res: LockstepResult) -> dict[str, Any]:
    """Metrics of one lockstep run as the JSON object ``convoy bench control`` prints."""
    sc = res.scenario
    duration_s = float(res.t_s[-1])
    leader_path = _path_with_prehistory(res, 0)
    corridor = None
    if sc.corridor is not None:
        centre = nominal_path(sc)
        corridor = CentreLine(centre[:, 0], centre[:, 1])
    omega_c = _circle(sc)

    def contacts(i: int) -> int:
        if corridor is None or sc.corridor is None:
            return 0
        return wall_contacts(
            corridor, res.x_m[i], res.y_m[i], width_m=sc.corridor.width_m,
            robot_radius_m=sc.body_radius_m,
        )

    def radius(i: int) -> float | None:
        if omega_c is None:
            return None
        return steady_circle_radius_m(
            res.t_s, res.x_m[i], res.y_m[i], res.omega_radps[i], omega_c
        )

    leader_tv = omega_total_variation(res.omega_radps[0], duration_s)
    # Gaps between every pair of bodies, the extra columns' robots included.
    all_gaps, (pair_a, pair_b, pair_k) = body_gaps_m(res.x_m, res.y_m, sc.robot_radius_m)
    robots: list[dict[str, Any]] = []
    prev_rms = 0.0
    for i in range(1, sc.followers + 1):
        ct = leader_path.cross_track(res.x_m[i], res.y_m[i])
        gaps = gap_series_m(res.x_m[i], res.y_m[i], res.x_m[i - 1], res.y_m[i - 1])
        pred_path = _path_with_prehistory(res, i - 1)
        restart_lead = restart_delays_s(res.t_s, res.v_mps[0], res.v_mps[i])
        restart_pred = restart_delays_s(res.t_s, res.v_mps[i - 1], res.v_mps[i])
        entry: dict[str, Any] = {
            "index": i,
            "cross_track_rms_m": ct.rms_m,
            "cross_track_max_m": ct.max_m,
            "signed_mean_m": ct.signed_mean_m,
            "gamma": (ct.rms_m / prev_rms) if i > 1 and prev_rms > 0.0 else None,
            "min_gap_m": float(all_gaps[i]),
            "min_gap_pred_m": float(np.min(gaps)) - 2.0 * sc.robot_radius_m,
            "time_gap_error_s": time_gap_error_s(
                res.t_s, res.x_m[i], res.y_m[i], res.v_mps[i], pred_path, sc.delay_s
            ),
            "omega_tv": omega_total_variation(res.omega_radps[i], duration_s),
            "omega_cmd_tv": omega_total_variation(res.cmd_omega_radps[i], duration_s),
            "wall_contacts": contacts(i),
            "reverse": bool(np.min(res.v_mps[i]) < -1e-3),
            "restart_delay_s": max(restart_lead) if restart_lead else None,
            "restart_delay_pred_s": max(restart_pred) if restart_pred else None,
            "travelled_m": _travelled_m(res, i),
        }
        entry["circle_radius_m"] = radius(i)
        robots.append(entry)
        prev_rms = ct.rms_m
    out: dict[str, Any] = {
        "scenario": sc.name,
        "controller": res.controller,
        "follows": res.follows,
        "seed": sc.seed,
        "realtime_factor": res.realtime_factor,
        "step_us_mean": res.step_us_mean,
        "duration_s": duration_s,
        "leader": {
            "omega_tv": leader_tv,
            "wall_contacts": contacts(0),
            "circle_radius_m": radius(0),
            "travelled_m": _travelled_m(res, 0),
        },
        "robots": robots,
        "min_gap_all_m": float(np.min(all_gaps)),
        "min_gap_pair": [int(pair_a), int(pair_b)],
        "min_gap_t_s": float(res.t_s[pair_k]),
        "guard_limited_frac": _guard_share(res),
        "body_guard": res.body_guard,
    }
    if res.controller == "paper" and omega_c is not None:
        out["steady_state"] = steady_state_radii(sc, omega_c)
    out["checks"] = _checks(out, sc)
    return out


def _travelled_m(res: LockstepResult, robot: int) -> float:
    """Length of a robot's path over the run (m): a follower that stops for good shows here."""
    return float(np.sum(np.hypot(np.diff(res.x_m[robot]), np.diff(res.y_m[robot]))))


def _guard_share(res: LockstepResult) -> float:
    """Share of the followers' control steps in which the guard held the robot below its
    law's speed (for the robot ahead or another body)."""
    return res.guard_limited_steps / res.control_calls if res.control_calls else 0.0


def _check(name: str, value: Any, ok: bool) -> dict[str, Any]:
    return {"target": name, "value": value, "pass": bool(ok)}


def _checks(out: dict[str, Any], sc: Scenario) -> list[dict[str, Any]]:
    """The issue's targets that apply to this scenario and controller."""
    robots = out["robots"]
    last = robots[-1]
    ctrl = out["controller"]
    name = sc.name
    lead_tv = out["leader"]["omega_tv"]
    checks: list[dict[str, Any]] = []
    tv_ratio = max(r["omega_tv"] for r in robots) / lead_tv if lead_tv > 0.0 else math.inf
    if name == "figure8" and ctrl == "paper":
        errs = [abs(e) for e in out["steady_state"]["error_m"]]
        checks.append(_check("steady radius within 0.02 m of formula, every link", max(errs),
                             max(errs) <= 0.02))
        checks.append(_check("last cross_track_rms_m in [1.5, 2.5]", last["cross_track_rms_m"],
                             1.5 <= last["cross_track_rms_m"] <= 2.5))
        checks.append(_check("omega_tv <= 2x leader", tv_ratio, tv_ratio <= 2.0))
    if name == "figure8" and ctrl == "default":
        checks.append(_check("last cross_track_rms_m <= 0.05", last["cross_track_rms_m"],
                             last["cross_track_rms_m"] <= 0.05))
        checks.append(_check("realtime_factor >= 100", out["realtime_factor"],
                             out["realtime_factor"] >= 100.0))
    if name == "figure8-noisy" and ctrl == "default":
        checks.append(_check("last cross_track_rms_m <= 0.2", last["cross_track_rms_m"],
                             last["cross_track_rms_m"] <= 0.2))
        gammas = [r["gamma"] for r in robots if r["gamma"] is not None]
        checks.append(_check("gamma <= 1 every link", max(gammas) if gammas else None,
                             all(g <= 1.0 for g in gammas)))
        checks.append(_check("omega_tv <= 5x leader", tv_ratio, tv_ratio <= 5.0))
    if name == "corner" and ctrl == "default":
        worst = max(r["cross_track_max_m"] for r in robots)
        checks.append(_check("cross_track_max_m <= 0.05 every follower", worst, worst <= 0.05))
    if name == "s-bend" and ctrl == "default":
        total = sum(r["wall_contacts"] for r in robots)
        checks.append(_check("zero wall contacts", total, total == 0))
    gap = out["min_gap_all_m"]
    checks.append(_check(f"min gap between all bodies >= {sc.safety_distance_m:g} m", gap,
                         gap >= sc.safety_distance_m))
    if name == "stop-and-go":
        rev = any(r["reverse"] for r in robots)
        checks.append(_check("no reverse motion", rev, not rev))
        delays = [r["restart_delay_s"] for r in robots if r["restart_delay_s"] is not None]
        worst = max(delays) if delays else None
        checks.append(_check(f"restart within T+1 = {sc.delay_s + 1.0:g} s of the leader",
                             worst, worst is not None and worst <= sc.delay_s + 1.0))
    if ctrl == "default":
        checks.append(_check("step_us_mean <= 200", out["step_us_mean"],
                             out["step_us_mean"] <= 200.0))
    return checks


def run_control_bench(
    scenario: str | Path | Scenario, controller: str = "default"
) -> dict[str, Any] | list[dict[str, Any]]:
    """Run a scenario (name, file or loaded model) with a controller name, or ``"all"``.

    Returns:
        One JSON-able result object, or a list of them (one per controller) for ``"all"``.

    Raises:
        ConfigError: unknown scenario, invalid file, or unknown controller.
    """
    sc = scenario if isinstance(scenario, Scenario) else load_scenario(scenario)
    if controller == "all":
        return [evaluate(run_lockstep(sc, name)) for name in CONTROLLER_NAMES]
    return evaluate(run_lockstep(sc, controller))


def _fmt(value: Any, digits: int = 3) -> str:
    if value is None:
        return "-"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, float):
        if not math.isfinite(value):
            return str(value)
        return f"{value:.{digits}f}"
    return str(value)


_COLUMNS = (
    ("cross_track_rms_m", "rms m", 3),
    ("cross_track_max_m", "max m", 3),
    ("signed_mean_m", "signed m", 3),
    ("gamma", "γ", 2),
    ("min_gap_m", "gap m", 3),
    ("time_gap_error_s", "Δt s", 2),
    ("omega_tv", "ωTV", 4),
    ("wall_contacts", "walls", 0),
)


def print_tables(results: dict[str, Any] | list[dict[str, Any]]) -> None:
    """Print results with rich: one row per robot and controller (controllers side by side
    for each robot), then each controller's summary and checks."""
    from rich.console import Console
    from rich.table import Table

    items = results if isinstance(results, list) else [results]
    console = Console(width=max(Console().width, 120))
    head = items[0]
    table = Table(title=f"convoy bench control — {head['scenario']}")
    table.add_column("robot", justify="right")
    table.add_column("controller")
    for _, label, _ in _COLUMNS:
        table.add_column(label, justify="right")
    for row in range(len(head["robots"])):
        for n, item in enumerate(items):
            robot = item["robots"][row]
            table.add_row(
                str(robot["index"]) if n == 0 else "",
                item["controller"],
                *(_fmt(robot[key], digits) for key, _, digits in _COLUMNS),
                end_section=n == len(items) - 1,
            )
    console.print(table)
    for item in items:
        extra = ""
        steady = item.get("steady_state")
        if steady:
            extra = " steady radius m: " + " ".join(_fmt(r, 3) for r in steady["radius_m"])
        restarts = [r.get("restart_delay_s") for r in item["robots"]]
        if any(r is not None for r in restarts):
            extra += " restart s: " + " ".join(_fmt(r, 2) for r in restarts)
        a, b = item["min_gap_pair"]
        extra += (f", min gap all pairs {item['min_gap_all_m']:.3f} m (robots {a}–{b} at "
                  f"{item['min_gap_t_s']:.1f} s), guard-held {100 * item['guard_limited_frac']:.0f}%")
        console.print(
            f"[bold]{item['controller']}[/]: realtime ×{item['realtime_factor']:.0f}, "
            f"step {item['step_us_mean']:.1f} µs, leader ωTV {item['leader']['omega_tv']:.4f}, "
            f"reverse {'yes' if any(r['reverse'] for r in item['robots']) else 'no'}, "
            f"follows {item['follows']}"
            + ("" if item.get("body_guard", True) else ", body guard off") + extra
        )
        over = item.get("gamma_over_seeds")
        if over and over.get("links"):
            console.print(
                f"  γ over {over['seeds']} seeds: mean {over['mean']:.3f}, min {over['min']:.3f},"
                f" max {over['max']:.3f}, {over['links_above_1']} of {over['links']} links > 1;"
                " per link: " + " ".join(f"{g:.3f}" for g in over["per_link_mean"])
            )
        for chk in item["checks"]:
            mark = "[green]PASS[/]" if chk["pass"] else "[red]FAIL[/]"
            console.print(f"  {mark} {chk['target']}: {_fmt(chk['value'], 4)}")


def plot_run(res: LockstepResult, out_png: str | Path) -> Path:
    """Draw every robot's path over the leader's (Fig. 4a) and the last robot's speed
    (Fig. 4b) into ``out_png``; returns the path written."""
    from convoy_runtime.tools.report import pyplot, save_figure

    plt = pyplot()
    fig, (ax_path, ax_v) = plt.subplots(1, 2, figsize=(13, 5.5))
    for i in range(res.x_m.shape[0]):
        ax_path.plot(res.x_m[i], res.y_m[i], lw=1.6 if i == 0 else 0.9,
                     label="leader" if i == 0 else f"R{i}")
    ax_path.set_aspect("equal", adjustable="datalim")
    ax_path.set_xlabel("x (m)")
    ax_path.set_ylabel("y (m)")
    ax_path.set_title(f"{res.scenario.name} — {res.controller}: paths")
    ax_path.legend(fontsize=7, ncol=2)
    last = res.x_m.shape[0] - 1
    ax_v.plot(res.t_s, res.v_mps[last], label=f"R{last} v (m/s)")
    ax_v.plot(res.t_s, res.omega_radps[last], label=f"R{last} ω (rad/s)")
    ax_v.set_xlabel("t (s)")
    ax_v.set_title("last robot's speed")
    ax_v.legend()
    return save_figure(fig, out_png, dpi=110)


def gamma_over_seeds(
    sc: Scenario, controller: str, seeds: int, first: dict[str, Any] | None = None,
    **overrides: Any,
) -> dict[str, Any]:
    """γ of every link over ``seeds`` runs, seeds ``sc.seed`` to ``sc.seed + seeds - 1``.

    One run's γ_i carries sampling noise (a few % on ``figure8-noisy``); over seeds its mean
    shows whether a link amplifies. ``first``: an already evaluated run with ``sc.seed``.
    """
    per_run: list[list[float]] = []
    for k in range(seeds):
        out = first if k == 0 and first is not None else evaluate(
            run_lockstep(sc.model_copy(update={"seed": sc.seed + k}), controller, **overrides))
        per_run.append([r["gamma"] for r in out["robots"] if r["gamma"] is not None])
    flat = [g for run in per_run for g in run]
    if not flat:
        return {"seeds": seeds, "links": 0}
    per_link = [float(np.mean(col)) for col in zip(*per_run, strict=True)]
    return {
        "seeds": seeds,
        "per_link_mean": per_link,
        "mean": float(np.mean(flat)),
        "min": float(np.min(flat)),
        "max": float(np.max(flat)),
        "links": len(flat),
        "links_above_1": sum(g > 1.0 for g in flat),
    }


def main(
    scenario: str = "figure8",
    controller: str = "default",
    *,
    as_json: bool = False,
    plot: str | Path | None = None,
    seeds: int = 1,
    follows: str | None = None,
    body_guard: bool = True,
) -> dict[str, Any] | list[dict[str, Any]]:
    """What ``convoy bench control`` does: run, print (JSON or tables), optionally plot.

    With ``plot`` and ``controller="all"`` one figure per controller is written, the
    controller's name inserted before the suffix (``out-paper.png``). ``seeds`` > 1 adds
    ``gamma_over_seeds`` (:func:`gamma_over_seeds`) to each result; ``follows`` (``"path"``
    or ``"pose"``) overrides what every controller tracks; ``body_guard`` False leaves the
    guard against every body out (only the predecessor ahead limits the speed).
    """
    sc = load_scenario(scenario)
    names = list(CONTROLLER_NAMES) if controller == "all" else [controller]
    overrides: dict[str, Any] = {} if follows is None else {"follows": follows}
    if not body_guard:
        overrides["body_guard"] = False
    results = []
    for name in names:
        res = run_lockstep(sc, name, **overrides)
        item = evaluate(res)
        if seeds > 1:
            item["gamma_over_seeds"] = gamma_over_seeds(sc, name, seeds, item, **overrides)
        results.append(item)
        if plot is not None:
            target = Path(plot)
            if controller == "all":
                target = target.with_name(f"{target.stem}-{name}{target.suffix}")
            plot_run(res, target)
    out: dict[str, Any] | list[dict[str, Any]] = results if controller == "all" else results[0]
    if as_json:
        print(json.dumps(out, indent=2))
    else:
        print_tables(out)
    return out
