"""Lockstep harness: the agent's controller classes against simulated unicycle robots.

No Zenoh, no threads, no wall clock in the logic: one loop steps a leader that drives the scenario's velocity
profile and N followers, each running the very :class:`~convoy_runtime.engine.control.FollowerController`
the robot agent runs (history, law, guard), against unicycle robots with a first-order
actuation lag, speed / yaw-rate / acceleration limits and actuation noise. Each robot broadcasts
its pose (ground truth plus the scenario's broadcast noise) to its follower at ``pose_rate_hz``,
with the reference its law steered to at its latest control tick, stamped with that tick's time
(exact: it is data the robot computed, not a measurement), as the agent does. Each follower
steers from its own ground-truth pose at ``control_rate_hz`` (localisation is evaluated
separately, by :mod:`convoy_runtime.tools.bench.localization`). The run is deterministic for the
scenario's seed.

The loop keeps the per-step cost low on purpose: plain Python floats and lists (tiny numpy
arrays cost more per operation than they save), random numbers drawn up front, no allocation
inside the physics step. Trajectories are turned into numpy arrays once, at the end.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from convoy_runtime.engine.control.laws import (
    FollowerController,
    FollowerInputs,
    PathPoint,
    make_controller,
)
from convoy_runtime.tools.sim.scenario import Scenario

__all__ = ["LockstepResult", "build_controller", "leader_commands", "nominal_path", "run_lockstep"]


@dataclass(frozen=True, slots=True)
class LockstepResult:
    """Ground truth of one lockstep run. Arrays are indexed ``[robot, step]``; robot 0 is the
    leader; step 0 is the initial state at t = 0 and step k the state after k steps."""

    scenario: Scenario
    controller: str
    follows: str
    """What the followers tracked: ``"path"`` (the references handed down) or ``"pose"``."""
    t_s: np.ndarray
    x_m: np.ndarray
    y_m: np.ndarray
    yaw_rad: np.ndarray
    v_mps: np.ndarray
    omega_radps: np.ndarray
    cmd_v_mps: np.ndarray
    cmd_omega_radps: np.ndarray
    """Commands in force during each step (the leader's profile, the followers' guarded
    commands), before actuation noise and lag; column k is the command applied in step k."""
    wall_s: float
    """Wall-clock time of the loop (s)."""
    cpu_s: float
    """CPU time of this process during the loop (s): what one core spent, whatever else the
    machine runs."""
    control_calls: int
    control_s: float
    """Number of follower ``step`` calls and the CPU time (process time) they took (s)."""
    prehistory_m: float
    """Length of the straight pre-history the column starts on, behind the leader (m)."""

    @property
    def realtime_factor(self) -> float:
        """Simulated time divided by the loop's CPU time (one core)."""
        return float(self.t_s[-1]) / self.cpu_s if self.cpu_s > 0.0 else math.inf

    @property
    def step_us_mean(self) -> float:
        """Mean CPU time of one follower controller step (µs)."""
        return 1e6 * self.control_s / self.control_calls if self.control_calls else 0.0


def leader_commands(scenario: Scenario) -> tuple[list[float], list[float]]:
    """The leader's commanded ``(v, ω)`` for every step of the run (lists of floats)."""
    dt = scenario.dt_s
    n_steps = round(scenario.duration_s / dt)
    v_cmd = [0.0] * n_steps
    w_cmd = [0.0] * n_steps
    bounds = []
    t_end = 0.0
    for seg in scenario.leader:
        t_end += seg.duration_s
        bounds.append((t_end, seg.v_mps, seg.omega_radps))
    j = 0
    for k in range(n_steps):
        t_mid = (k + 0.5) * dt
        while j < len(bounds) - 1 and t_mid >= bounds[j][0]:
            j += 1
        if t_mid < bounds[-1][0]:
            v_cmd[k] = bounds[j][1]
            w_cmd[k] = bounds[j][2]
    return v_cmd, w_cmd


def nominal_path(scenario: Scenario, step_m: float = 0.01) -> np.ndarray:
    """The leader's profile integrated exactly, without lag or noise, as ``(n, 2)`` points
    (m), including the straight pre-history behind the start. The corridor's centre line."""
    pts = []
    back = scenario.spacing_m * (scenario.followers + 1)
    for s in np.arange(-back, 0.0, step_m):
        pts.append((s, 0.0))
    x = y = yaw = 0.0
    for seg in scenario.leader:
        length = abs(seg.v_mps) * seg.duration_s
        n = max(1, math.ceil(length / step_m))
        dt = seg.duration_s / n
        for _ in range(n):
            pts.append((x, y))
            if abs(seg.omega_radps) > 1e-12:
                radius = seg.v_mps / seg.omega_radps
                yaw2 = yaw + seg.omega_radps * dt
                x += radius * (math.sin(yaw2) - math.sin(yaw))
                y -= radius * (math.cos(yaw2) - math.cos(yaw))
                yaw = yaw2
            else:
                x += seg.v_mps * dt * math.cos(yaw)
                y += seg.v_mps * dt * math.sin(yaw)
    pts.append((x, y))
    return np.asarray(pts, dtype=float)


def build_controller(scenario: Scenario, controller: str, **overrides: Any) -> FollowerController:
    """A follower controller for a scenario: its T, safety distance and limits, the
    scenario's per-controller parameters, then ``overrides``."""
    lim = scenario.limits
    params: dict[str, Any] = {
        "delay_s": scenario.delay_s,
        "safety_distance_m": scenario.guard_distance_m,
        "v_max_mps": lim.v_max_mps,
        "omega_max_radps": lim.omega_max_radps,
        "a_max_mps2": lim.a_max_mps2,
        "alpha_max_radps2": lim.alpha_max_radps2,
        "allow_reverse": lim.allow_reverse,
    }
    if controller == "default":
        # Read the feed-forward one actuation lag plus one control period ahead.
        params["preview_s"] = lim.lag_s + 1.0 / scenario.control_rate_hz
    params.update(scenario.controllers.get(controller, {}))
    params.update(overrides)
    return make_controller(controller, **params)


def run_lockstep(scenario: Scenario, controller: str, **overrides: Any) -> LockstepResult:
    """Run a scenario with every follower on the named controller.

    Args:
        scenario: the loaded scenario.
        controller: a name from :data:`convoy_runtime.engine.control.CONTROLLER_NAMES`.
        **overrides: controller parameters that win over the scenario's.

    Raises:
        ConfigError: unknown controller or parameter.
    """
    dt = scenario.dt_s
    n_robots = scenario.followers + 1
    lim = scenario.limits
    noise = scenario.noise
    v_cmd_lead, w_cmd_lead = leader_commands(scenario)
    n_steps = len(v_cmd_lead)
    pose_every = round(1.0 / (scenario.pose_rate_hz * dt))
    ctrl_every = round(1.0 / (scenario.control_rate_hz * dt))
    rng = np.random.default_rng(scenario.seed)

    v0 = scenario.initial_speed_mps
    spacing = scenario.spacing_m
    xs = [-i * spacing for i in range(n_robots)]
    ys = [0.0] * n_robots
    yaws = [0.0] * n_robots
    vs = [v0] * n_robots
    ws = [0.0] * n_robots
    cmd_v = [v0] * n_robots
    cmd_w = [0.0] * n_robots

    controllers = [build_controller(scenario, controller, **overrides) for _ in range(n_robots - 1)]
    # Each follower starts with its predecessor's straight pre-history (T plus margin of it).
    pre_s = scenario.delay_s + 2.0
    pre_steps = round(pre_s * scenario.pose_rate_hz)
    for i, ctrl in enumerate(controllers, start=1):
        for j in range(-pre_steps, 0):
            t_j = j / scenario.pose_rate_hz
            ctrl.add(t_j, xs[i - 1] + v0 * t_j, 0.0, 0.0, v0, 0.0)
        ctrl.guard.reset(v_mps=v0)

    def draws(sigma: float, rows: int) -> list[list[float]] | None:
        if sigma <= 0.0:
            return None
        return rng.normal(0.0, sigma, (rows, n_robots)).tolist()

    n_pose = n_steps // pose_every + 1
    act_v = draws(noise.actuation_v_mps, n_steps)
    act_w = draws(noise.actuation_omega_radps, n_steps)
    pn_x = draws(noise.predecessor_xy_m, n_pose)
    pn_y = draws(noise.predecessor_xy_m, n_pose)
    pn_yaw = draws(noise.predecessor_yaw_rad, n_pose)
    od_v = draws(noise.odometry_v_frac, n_pose)
    od_w = draws(noise.odometry_omega_radps, n_pose)

    lag = lim.lag_s
    gain = 1.0 if lag <= dt else dt / lag
    dv_max = lim.a_max_mps2 * dt
    dw_max = lim.alpha_max_radps2 * dt
    v_hi = lim.v_max_mps
    v_lo = -lim.v_max_mps if lim.allow_reverse else 0.0
    w_hi = lim.omega_max_radps
    cos = math.cos
    sin = math.sin
    clock = time.process_time
    robots = range(n_robots)
    followers = list(enumerate(controllers, start=1))

    rec_x = list(xs)
    rec_y = list(ys)
    rec_yaw = list(yaws)
    rec_v = list(vs)
    rec_w = list(ws)
    rec_cv: list[float] = []
    rec_cw: list[float] = []
    control_s = 0.0
    control_calls = 0
    # Each robot's reference at its latest control tick and that tick's time (the leader has none).
    refs: list[PathPoint | None] = [None] * n_robots
    ref_t: list[float | None] = [None] * n_robots

    wall0 = time.perf_counter()
    cpu0 = clock()
    for k in range(n_steps):
        t = k * dt
        if k % pose_every == 0:
            p = k // pose_every
            for i, ctrl in followers:
                j = i - 1
                ctrl.add(
                    t,
                    xs[j] + (pn_x[p][j] if pn_x else 0.0),
                    ys[j] + (pn_y[p][j] if pn_y else 0.0),
                    yaws[j] + (pn_yaw[p][j] if pn_yaw else 0.0),
                    vs[j] * (1.0 + od_v[p][j]) if od_v else vs[j],
                    ws[j] + (od_w[p][j] if od_w else 0.0),
                    refs[j],
                    ref_t[j],
                )
        if k % ctrl_every == 0:
            c0 = clock()
            for i, ctrl in followers:
                cmd = ctrl.step(FollowerInputs(xs[i], ys[i], yaws[i], vs[i], ws[i]), t)
                refs[i] = cmd.reference
                ref_t[i] = t
                cmd_v[i] = cmd.v_mps
                cmd_w[i] = cmd.omega_radps
            control_s += clock() - c0
            control_calls += n_robots - 1
        cmd_v[0] = v_cmd_lead[k]
        cmd_w[0] = w_cmd_lead[k]
        rec_cv.extend(cmd_v)
        rec_cw.extend(cmd_w)
        av = act_v[k] if act_v else None
        aw = act_w[k] if act_w else None
        for i in robots:
            vc = cmd_v[i] + av[i] if av else cmd_v[i]
            wc = cmd_w[i] + aw[i] if aw else cmd_w[i]
            vc = v_hi if vc > v_hi else (v_lo if vc < v_lo else vc)
            wc = w_hi if wc > w_hi else (-w_hi if wc < -w_hi else wc)
            v = vs[i]
            w = ws[i]
            dv = (vc - v) * gain
            dw = (wc - w) * gain
            v += dv_max if dv > dv_max else (-dv_max if dv < -dv_max else dv)
            w += dw_max if dw > dw_max else (-dw_max if dw < -dw_max else dw)
            yaw = yaws[i]
            mid = yaw + 0.5 * w * dt
            xs[i] += v * dt * cos(mid)
            ys[i] += v * dt * sin(mid)
            yaws[i] = yaw + w * dt
            vs[i] = v
            ws[i] = w
        rec_x.extend(xs)
        rec_y.extend(ys)
        rec_yaw.extend(yaws)
        rec_v.extend(vs)
        rec_w.extend(ws)
    wall_s = time.perf_counter() - wall0
    cpu_s = clock() - cpu0

    def arr(rec: list[float], rows: int) -> np.ndarray:
        return np.asarray(rec, dtype=float).reshape(rows, n_robots).T.copy()

    cv = arr(rec_cv, n_steps)
    cw = arr(rec_cw, n_steps)
    return LockstepResult(
        scenario=scenario,
        controller=controller,
        follows=controllers[0].follows if controllers else "pose",
        t_s=np.arange(n_steps + 1) * dt,
        x_m=arr(rec_x, n_steps + 1),
        y_m=arr(rec_y, n_steps + 1),
        yaw_rad=arr(rec_yaw, n_steps + 1),
        v_mps=arr(rec_v, n_steps + 1),
        omega_radps=arr(rec_w, n_steps + 1),
        cmd_v_mps=np.concatenate([cv, cv[:, -1:]], axis=1),
        cmd_omega_radps=np.concatenate([cw, cw[:, -1:]], axis=1),
        wall_s=wall_s,
        cpu_s=cpu_s,
        control_calls=control_calls,
        control_s=control_s,
        prehistory_m=spacing * (n_robots + 1),
    )
