"""Lockstep harness: the agent's controller classes against simulated unicycle robots.

No Zenoh, no threads, no wall clock in the logic: one loop steps a leader that drives the scenario's velocity
profile and N followers, each stepping the very :class:`~convoy_runtime.engine.follower.FollowerCore`
the robot agent steps (history, law, guard, manoeuvre), against unicycle robots with a first-order
actuation lag, speed / yaw-rate / acceleration limits and actuation noise. Each robot broadcasts
its pose (ground truth plus the scenario's broadcast noise) to its follower at ``pose_rate_hz``,
with the reference its law steered to at its latest control tick, stamped with that tick's time
(exact: it is data the robot computed, not a measurement), as the agent does; every
follower's guard gets every other robot's newest broadcast pose as a body, as the agent's
does. Each follower steers from its own ground-truth pose at ``control_rate_hz``
(localisation is evaluated separately, by :mod:`convoy_runtime.tools.bench.localization`). The
scenario's extra columns (``[[columns]]``: parked robots, columns crossing) run in the same
loop, each leader on its own profile. The run is deterministic for the scenario's seed.

The loop keeps the per-step cost low on purpose: plain Python floats and lists (tiny numpy
arrays cost more per operation than they save), random numbers drawn up front, no allocation
inside the physics step. Trajectories are turned into numpy arrays once, at the end.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from convoy_runtime.engine.control.guard import Body
from convoy_runtime.engine.control.laws import PathPoint
from convoy_runtime.engine.follower import ControllerSpec, FollowerCore, FollowerTick
from convoy_runtime.tools.sim.scenario import Scenario, Segment

__all__ = ["LockstepResult", "controller_spec", "leader_commands", "nominal_path", "run_lockstep"]


@dataclass(frozen=True, slots=True)
class LockstepResult:
    """Ground truth of one lockstep run. Arrays are indexed ``[robot, step]``; robot 0 is the
    leader, 1..followers its followers, then each of the scenario's extra columns (leader,
    followers); step 0 is the initial state at t = 0 and step k the state after k steps."""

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
    guard_limited_steps: int = 0
    """Follower ``step`` calls in which the guard lowered the law's speed (gap or body)."""
    body_guard: bool = True
    """Whether the followers' guard kept clear of every body (False: the robot ahead only)."""

    @property
    def realtime_factor(self) -> float:
        """Simulated time divided by the loop's CPU time (one core)."""
        return float(self.t_s[-1]) / self.cpu_s if self.cpu_s > 0.0 else math.inf

    @property
    def step_us_mean(self) -> float:
        """Mean CPU time of one follower controller step (µs)."""
        return 1e6 * self.control_s / self.control_calls if self.control_calls else 0.0


def leader_commands(scenario: Scenario, segments: Sequence[Segment] | None = None
                    ) -> tuple[list[float], list[float]]:
    """The leader's commanded ``(v, ω)`` for every step of the run (lists of floats);
    ``segments``: another leader's profile (a :class:`Column`'s), zero after its end."""
    dt = scenario.dt_s
    n_steps = round(scenario.duration_s / dt)
    v_cmd = [0.0] * n_steps
    w_cmd = [0.0] * n_steps
    bounds = []
    t_end = 0.0
    for seg in scenario.leader if segments is None else segments:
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


def controller_spec(scenario: Scenario, controller: str) -> ControllerSpec:
    """The follower controller of a scenario: its T, safety distance and limits, and the
    scenario's per-controller parameters."""
    lim = scenario.limits
    return ControllerSpec(
        controller=controller,
        delay_s=scenario.delay_s,
        guard_distance_m=scenario.guard_distance_m,
        v_max_mps=lim.v_max_mps,
        omega_max_radps=lim.omega_max_radps,
        a_max_mps2=lim.a_max_mps2,
        alpha_max_radps2=lim.alpha_max_radps2,
        allow_reverse=lim.allow_reverse,
        # Read the feed-forward one actuation lag plus one control period ahead.
        preview_s=lim.lag_s + 1.0 / scenario.control_rate_hz,
        params=scenario.controllers.get(controller, {}),
    )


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
    lim = scenario.limits
    noise = scenario.noise
    pose_every = round(1.0 / (scenario.pose_rate_hz * dt))
    ctrl_every = round(1.0 / (scenario.control_rate_hz * dt))
    rng = np.random.default_rng(scenario.seed)

    # Every column: (leader's start pose, followers, profile); the main one first.
    columns = [(0.0, 0.0, 0.0, scenario.followers, list(scenario.leader))]
    columns += [(c.x_m, c.y_m, c.yaw_rad, c.followers, list(c.leader)) for c in scenario.columns]
    xs: list[float] = []
    ys: list[float] = []
    yaws: list[float] = []
    vs: list[float] = []
    pred: list[int] = []  # each robot's predecessor, -1 for a column's leader
    profiles: dict[int, tuple[list[float], list[float]]] = {}
    for x0, y0, yaw0, n_fol, segments in columns:
        v_col = segments[0].v_mps
        spacing = scenario.spacing_for(v_col)
        head = len(xs)
        profiles[head] = leader_commands(scenario, segments)
        for i in range(n_fol + 1):
            xs.append(x0 - i * spacing * math.cos(yaw0))
            ys.append(y0 - i * spacing * math.sin(yaw0))
            yaws.append(yaw0)
            vs.append(v_col)
            pred.append(head + i - 1 if i else -1)
    n_robots = len(xs)
    n_steps = len(profiles[0][0])
    spacing = scenario.spacing_m
    ws = [0.0] * n_robots
    cmd_v = list(vs)
    cmd_w = [0.0] * n_robots

    spec = controller_spec(scenario, controller)
    followers = [(i, FollowerCore(spec, **overrides)) for i in range(n_robots) if pred[i] >= 0]
    controllers = [core.controller for _, core in followers]
    # Each follower starts with its predecessor's straight pre-history (T plus margin of it).
    pre_s = scenario.delay_s + 2.0
    pre_steps = round(pre_s * scenario.pose_rate_hz)
    for i, core in followers:
        j = pred[i]
        cj, sj = math.cos(yaws[j]), math.sin(yaws[j])
        for k in range(-pre_steps, 0):
            t_k = k / scenario.pose_rate_hz
            core.add(t_k, xs[j] + vs[j] * t_k * cj, ys[j] + vs[j] * t_k * sj, yaws[j], vs[j], 0.0)
        core.reset_guard(vs[i])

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
    # The bounds' negatives once, not per robot and step.
    w_lo = -w_hi
    dv_min = -dv_max
    dw_min = -dw_max
    cos = math.cos
    sin = math.sin
    clock = time.process_time
    robots = range(n_robots)
    leaders = [(i, *profiles[i]) for i in sorted(profiles)]

    rec_x = list(xs)
    rec_y = list(ys)
    rec_yaw = list(yaws)
    rec_v = list(vs)
    rec_w = list(ws)
    rec_cv: list[float] = []
    rec_cw: list[float] = []
    control_s = 0.0
    control_calls = 0
    held = 0
    # Each robot's reference at its latest control tick and that tick's time (the leader has none).
    refs: list[PathPoint | None] = [None] * n_robots
    ref_t: list[float | None] = [None] * n_robots

    # Every robot's newest broadcast pose and its time: the bodies each follower's guard sees.
    bcast: list[Body] = []
    bcast_t = 0.0
    wall0 = time.perf_counter()
    cpu0 = clock()
    for k in range(n_steps):
        t = k * dt
        if k % pose_every == 0:
            p = k // pose_every
            nx = pn_x[p] if pn_x else None
            ny = pn_y[p] if pn_y else None
            nyaw = pn_yaw[p] if pn_yaw else None
            nv = od_v[p] if od_v else None
            nw = od_w[p] if od_w else None
            bcast = [
                Body(
                    xs[j] + (nx[j] if nx else 0.0),
                    ys[j] + (ny[j] if ny else 0.0),
                    yaws[j] + (nyaw[j] if nyaw else 0.0),
                    vs[j] * (1.0 + nv[j]) if nv else vs[j],
                    ws[j] + (nw[j] if nw else 0.0),
                )
                for j in robots
            ]
            bcast_t = t
            for i, core in followers:
                j = pred[i]
                bx, by, byaw, bv, bw, _ = bcast[j]
                core.add(t, bx, by, byaw, bv, bw, refs[j], ref_t[j])
        if k % ctrl_every == 0:
            c0 = clock()
            age = t - bcast_t
            seen = bcast if age <= 0.0 else [b._replace(age_s=age) for b in bcast]
            for i, core in followers:
                v, w, refs[i], _, h, _ = core.step(FollowerTick(
                    xs[i], ys[i], yaws[i], vs[i], ws[i], t, t, seen[:i] + seen[i + 1:]))
                ref_t[i] = t
                cmd_v[i] = v
                cmd_w[i] = w
                held += h
            control_s += clock() - c0
            control_calls += len(followers)
        for i, v_prof, w_prof in leaders:
            cmd_v[i] = v_prof[k]
            cmd_w[i] = w_prof[k]
        rec_cv.extend(cmd_v)
        rec_cw.extend(cmd_w)
        av = act_v[k] if act_v else None
        aw = act_w[k] if act_w else None
        for i in robots:
            vc = cmd_v[i] + av[i] if av else cmd_v[i]
            wc = cmd_w[i] + aw[i] if aw else cmd_w[i]
            vc = v_hi if vc > v_hi else (v_lo if vc < v_lo else vc)
            wc = w_hi if wc > w_hi else (w_lo if wc < w_lo else wc)
            v = vs[i]
            w = ws[i]
            dv = (vc - v) * gain
            dw = (wc - w) * gain
            v += dv_max if dv > dv_max else (dv_min if dv < dv_min else dv)
            w += dw_max if dw > dw_max else (dw_min if dw < dw_min else dw)
            yaw = yaws[i]
            mid = yaw + 0.5 * w * dt
            ds = v * dt
            xs[i] += ds * cos(mid)
            ys[i] += ds * sin(mid)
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
        prehistory_m=spacing * (scenario.followers + 2),
        guard_limited_steps=held,
        body_guard=controllers[0].guard.limits.body_guard if controllers else True,
    )
