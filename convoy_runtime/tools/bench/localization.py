"""``convoy bench localization``: how a follower's pose error grows down the column (Fig. 4).

The column drives a scenario in the lockstep harness (ground truth). On top of that truth every
follower runs the agent's :class:`~convoy_runtime.engine.control.PoseEkf`: prediction from its noisy
wheel odometry, and at ``fix_rate_hz`` an update with a relative measurement of its predecessor
(range, bearing, relative yaw) fused with the predecessor's *broadcast estimate and
covariance*; the follower's own estimate is what it broadcasts to the robot behind it, so
errors travel down the column. The relative sensor has, per robot, a *constant* bias (drawn
once: where a laser puts the centre of the robot ahead, a mounting misalignment) on top of its
white noise. The filter, like the agent's, models only the white part and no correlation
between robots, so no amount of averaging removes a bias: each link adds its own, and a heading
bias turns into a position error that grows with the distance to the robot ahead and rotates
with the column. The leader's own estimate is ground truth plus ``noise.leader_pose_m`` (a
map-based fix, slowly varying). The report gives each robot's position error over time and the
largest convoy whose last robot stays within an error bound for the whole run.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from convoy_runtime.engine.control.estimator import PoseEkf
from convoy_runtime.tools.sim.lockstep import run_lockstep
from convoy_runtime.tools.sim.scenario import Noise, load_scenario

__all__ = ["main", "plot_errors", "run_localization_bench"]

# Noise used when the scenario itself is noise-free (laser-scanner class relative sensor).
_DEFAULT_NOISE = Noise(
    odometry_v_frac=0.02,
    odometry_omega_radps=0.01,
    relative_range_m=0.02,
    relative_bearing_rad=0.01,
    relative_yaw_rad=0.02,
    relative_range_bias_m=0.01,
    relative_bearing_bias_rad=0.01,
    relative_yaw_bias_rad=0.01,
    leader_pose_m=0.02,
)
_LEADER_ERROR_TAU_S = 10.0


def run_localization_bench(
    followers: int = 10,
    error_bound_m: float = 0.1,
    seed: int = 0,
    *,
    scenario: str = "figure8",
    duration_s: float | None = None,
    odom_rate_hz: float = 50.0,
    fix_rate_hz: float = 10.0,
    sample_period_s: float = 1.0,
) -> dict[str, Any]:
    """Run the localisation benchmark.

    Args:
        followers: number of followers behind the leader.
        error_bound_m: position error bound for the "largest convoy" answer (m). The default,
            0.1 m, is one robot radius: a follower steers on its estimate, so its localisation
            error is a tracking error, and beyond a radius the column no longer drives where
            its leader drove (the s-bend leaves 0.2 m a side between body and wall).
        seed: seed of the run (trajectory noise and sensor noise).
        scenario: scenario the column drives (name or file; default the paper's simulated
            figure-eight, 5 m between robots); its noise is used unless it has no
            relative-sensor noise, in which case laser-scanner class defaults apply (white
            2 cm / 0.01 rad / 0.02 rad, constant biases of 1-σ 1 cm / 0.01 rad / 0.01 rad).
        duration_s: stretch (or cut) the scenario's last segment to this total length (s).
        odom_rate_hz, fix_rate_hz: odometry and relative-fix rates (Hz).
        sample_period_s: spacing of the reported error series (s).

    Returns:
        JSON-able dict: ``times_s``, ``robots`` (per follower ``index``, ``error_m`` series,
        ``rms_m``, ``max_m``, ``final_m``, ``sigma_final_m``), ``largest_convoy_followers`` and
        ``largest_convoy_robots`` (leader included).
    """
    sc = load_scenario(scenario)
    update: dict[str, Any] = {"followers": followers, "seed": seed}
    if duration_s is not None:
        rest = sum(seg.duration_s for seg in sc.leader[:-1])
        last = sc.leader[-1].model_copy(update={"duration_s": max(duration_s - rest, 1.0)})
        update["leader"] = [*sc.leader[:-1], last]
        update["settle_s"] = 0.0
    sc = sc.model_copy(update=update)
    noise = sc.noise if sc.noise.relative_range_m > 0.0 else _DEFAULT_NOISE
    truth = run_lockstep(sc, "default")
    rng = np.random.default_rng(seed + 7919)

    dt = sc.dt_s
    odom_every = max(1, round(1.0 / (odom_rate_hz * dt)))
    fix_every = max(1, round(1.0 / (fix_rate_hz * dt)))
    sample_every = max(1, round(sample_period_s / dt))
    n_steps = truth.t_s.size - 1
    n_robots = followers + 1
    odt = odom_every * dt
    lead_sigma = noise.leader_pose_m
    lead_cov = (lead_sigma**2, 0.0, 0.0, 0.0, lead_sigma**2, 0.0, 0.0, 0.0, (lead_sigma / 2) ** 2)
    ekfs = [
        PoseEkf(
            x_m=float(truth.x_m[i, 0]),
            y_m=float(truth.y_m[i, 0]),
            yaw_rad=float(truth.yaw_rad[i, 0]),
            covariance=lead_cov,
            odom_v_sigma_frac=noise.odometry_v_frac,
            odom_omega_sigma_radps=noise.odometry_omega_radps,
            odom_yaw_sigma_frac=0.0,
        )
        for i in range(n_robots)
    ]
    xs, ys, yaws = truth.x_m.tolist(), truth.y_m.tolist(), truth.yaw_rad.tolist()
    vs, ws = truth.v_mps.tolist(), truth.omega_radps.tolist()
    errors: list[list[float]] = [[] for _ in range(n_robots)]
    sigmas: list[float] = [0.0] * n_robots
    times: list[float] = []
    lead_err = rng.normal(0.0, lead_sigma, 3)
    bias_r = rng.normal(0.0, 1.0, n_robots) * noise.relative_range_bias_m
    bias_b = rng.normal(0.0, 1.0, n_robots) * noise.relative_bearing_bias_rad
    bias_y = rng.normal(0.0, 1.0, n_robots) * noise.relative_yaw_bias_rad
    for k in range(0, n_steps + 1):
        if k > 0 and k % odom_every == 0:
            j = k - odom_every // 2  # odometry averages the interval: take its middle
            n_v = rng.normal(0.0, 1.0, n_robots)
            n_w = rng.normal(0.0, 1.0, n_robots)
            for i in range(1, n_robots):
                v = vs[i][j] * (1.0 + noise.odometry_v_frac * n_v[i])
                w = ws[i][j] + noise.odometry_omega_radps * n_w[i]
                ekfs[i].predict(v, w, odt)
        if k % fix_every == 0:
            # The leader's map-based error is slow (Gauss-Markov, time constant
            # _LEADER_ERROR_TAU_S), not white: followers cannot average it away.
            a = math.exp(-fix_every * dt / _LEADER_ERROR_TAU_S)
            lead_err = a * lead_err + math.sqrt(1.0 - a * a) * rng.normal(0.0, lead_sigma, 3)
            pred_pose: tuple[float, float, float] = (
                xs[0][k] + lead_err[0], ys[0][k] + lead_err[1], yaws[0][k] + lead_err[2] / 2
            )
            pred_cov: tuple[float, ...] = lead_cov
            meas = rng.normal(0.0, 1.0, (n_robots, 3))
            for i in range(1, n_robots):
                dx = xs[i - 1][k] - xs[i][k]
                dy = ys[i - 1][k] - ys[i][k]
                rng_m = math.hypot(dx, dy) + bias_r[i] + noise.relative_range_m * meas[i, 0]
                bearing = (math.atan2(dy, dx) - yaws[i][k] + bias_b[i]
                           + noise.relative_bearing_rad * meas[i, 1])
                rel_yaw = (yaws[i - 1][k] - yaws[i][k] + bias_y[i]
                           + noise.relative_yaw_rad * meas[i, 2])
                # The follower fuses the estimate its predecessor broadcast at this tick.
                ekfs[i].update_relative(
                    range_m=rng_m,
                    bearing_rad=bearing,
                    range_sigma_m=max(noise.relative_range_m, 1e-4),
                    bearing_sigma_rad=max(noise.relative_bearing_rad, 1e-5),
                    predecessor_pose=pred_pose,
                    predecessor_covariance=pred_cov,
                    relative_yaw_rad=rel_yaw,
                    relative_yaw_sigma_rad=max(noise.relative_yaw_rad, 1e-5),
                )
                pred_pose = ekfs[i].pose
                pred_cov = ekfs[i].covariance
        if k % sample_every == 0:
            times.append(k * dt)
            for i in range(1, n_robots):
                ex, ey, _ = ekfs[i].pose
                errors[i].append(math.hypot(ex - xs[i][k], ey - ys[i][k]))
                sigmas[i] = ekfs[i].position_sigma_m()
    robots = []
    largest = 0
    within = True
    for i in range(1, n_robots):
        err = np.asarray(errors[i])
        entry: dict[str, Any] = {
            "index": i,
            "error_m": [round(float(e), 5) for e in err],
            "rms_m": float(np.sqrt(np.mean(err**2))),
            "max_m": float(err.max()),
            "final_m": float(err[-1]),
            "sigma_final_m": sigmas[i],
        }
        robots.append(entry)
        within = within and entry["max_m"] <= error_bound_m
        if within:
            largest = i
    return {
        "scenario": sc.name,
        "followers": followers,
        "error_bound_m": error_bound_m,
        "seed": seed,
        "times_s": times,
        "robots": robots,
        "largest_convoy_followers": largest,
        "largest_convoy_robots": largest + 1,
    }


def plot_errors(out: dict[str, Any], out_png: str | Path) -> Path:
    """Draw every follower's position error over time (the paper's Fig. 4) and the error bound
    into ``out_png``; returns the path written."""
    from convoy_runtime.tools.report import pyplot, save_figure

    plt = pyplot()
    fig, ax = plt.subplots(figsize=(9, 5))
    cmap = plt.get_cmap("viridis")
    n = len(out["robots"])
    for r in out["robots"]:
        ax.plot(out["times_s"], r["error_m"], lw=1.0, color=cmap(r["index"] / max(n, 1)),
                label=f"R{r['index']}")
    ax.axhline(out["error_bound_m"], color="red", ls="--", lw=1.0, label="bound")
    ax.set_xlabel("t (s)")
    ax.set_ylabel("position error (m)")
    ax.set_title(f"localisation error down the column — {out['scenario']}, seed {out['seed']}")
    ax.legend(fontsize=7, ncol=2)
    return save_figure(fig, out_png, dpi=110)


def main(
    followers: int = 10,
    error_bound_m: float = 0.1,
    seed: int = 0,
    *,
    as_json: bool = False,
    plot: str | Path | None = None,
) -> dict[str, Any]:
    """What ``convoy bench localization`` does: run, print (rich table or JSON), optionally
    plot the error over time (``plot``: a PNG path)."""
    out = run_localization_bench(followers, error_bound_m, seed)
    if plot is not None:
        plot_errors(out, plot)
    if as_json:
        print(json.dumps(out, indent=2))
        return out
    from rich.console import Console
    from rich.table import Table

    table = Table(title=f"convoy bench localization — {out['scenario']}, seed {seed}")
    for col in ("robot", "rms m", "max m", "final m", "σ final m", "within"):
        table.add_column(col, justify="right")
    for r in out["robots"]:
        table.add_row(str(r["index"]), f"{r['rms_m']:.4f}", f"{r['max_m']:.4f}",
                      f"{r['final_m']:.4f}", f"{r['sigma_final_m']:.4f}",
                      "yes" if r["max_m"] <= error_bound_m else "no")
    console = Console()
    console.print(table)
    console.print(
        f"largest convoy with the last robot within {error_bound_m} m: "
        f"1 leader + {out['largest_convoy_followers']} followers"
    )
    return out
