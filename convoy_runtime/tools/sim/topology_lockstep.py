"""Topology changes in lockstep: join, leave, split and merge on simulated unicycles.

The same classes as on the robots: :class:`~convoy_runtime.engine.topology.TopologyCore` (the
manager's state machine, stepped on simulated time) and, for every robot but the original
leader, the agent's :class:`~convoy_runtime.engine.follower.FollowerCore` (the law under the
guard, the manoeuvres of a join, a re-target or a pull-out, the reference handed down, the
SETTLED report), whose guard sees every robot's broadcast pose (the other column after a
split, robots standing out of every column). Each core is fed the broadcasts of whichever
robot the topology makes its target; on a re-target it is backfilled with that robot's past,
as the agent's ``history`` query does. A robot at the head of a column that is not the
original leader holds (brakes to a stop and stands); a robot out of every column stands still.

Scenarios (:data:`TOPOLOGY_SCENARIOS`): ``join-tail``, ``leave-middle``, ``split``, ``merge``.
:func:`evaluate_topology` gives the issue's figures: time to re-form, largest cross-track
error of the followers not manoeuvring, smallest body-to-body gap, peak acceleration.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from convoy_runtime.engine.control.guard import Body
from convoy_runtime.engine.control.laws import PathPoint
from convoy_runtime.engine.errors import ConfigError
from convoy_runtime.engine.follower import FollowerCore, FollowerTick
from convoy_runtime.engine.manoeuvre import ManoeuvreLimits
from convoy_runtime.engine.topology import (
    TopologyCore,
    TopologyError,
)
from convoy_runtime.tools.sim.lockstep import controller_spec, leader_commands
from convoy_runtime.tools.sim.metrics import CentreLine
from convoy_runtime.tools.sim.scenario import Scenario

__all__ = [
    "ROBOT_RADIUS_M",
    "TOPOLOGY_SCENARIOS",
    "TopologyResult",
    "TopologyScenario",
    "base_scenario",
    "evaluate_topology",
    "run_topology_lockstep",
]

ROBOT_RADIUS_M = 0.08
"""Robots are 16 cm across, as in the demo; gaps are reported body to body."""
MIN_GAP_M = 0.15
MAX_CROSS_TRACK_M = 0.10
REFORM_TOLERANCE = 0.10


def base_scenario() -> Scenario:
    """Leader + 4 followers of the demo's size: 0.2 m/s, T = 2.5 s, two gentle arcs."""
    return Scenario.model_validate({
        "name": "topology",
        "description": "small robots, v = 0.2 m/s, T = 2.5 s, straight / left arc / "
                       "straight / right arc / straight",
        "followers": 4,
        "delay_s": 2.5,
        "dt_s": 0.01,
        "control_rate_hz": 50.0,
        "pose_rate_hz": 50.0,
        "seed": 0,
        # The guard works centre to centre: 0.15 m between the bodies.
        "safety_distance_m": MIN_GAP_M + 2.0 * ROBOT_RADIUS_M,
        "limits": {"v_max_mps": 0.4, "omega_max_radps": 2.0, "a_max_mps2": 0.5,
                   "alpha_max_radps2": 4.0, "lag_s": 0.05},
        "leader": [
            {"v_mps": 0.2, "omega_radps": 0.0, "duration_s": 10.0},
            {"v_mps": 0.2, "omega_radps": 0.15, "duration_s": 12.0},
            {"v_mps": 0.2, "omega_radps": 0.0, "duration_s": 10.0},
            {"v_mps": 0.2, "omega_radps": -0.15, "duration_s": 12.0},
            {"v_mps": 0.2, "omega_radps": 0.0, "duration_s": 46.0},
        ],
    })


@dataclass(frozen=True, slots=True)
class TopologyScenario:
    """A topology change on the base scenario.

    ``column`` is how many robots start in the column (leader included); the others stand
    at ``standing`` poses (x_m, y_m, yaw_rad), out of every column. ``ops`` are
    ``(t_s, op, args)`` applied to the core at simulated time ``t_s``.
    """

    name: str
    description: str
    column: int
    standing: tuple[tuple[float, float, float], ...] = ()
    ops: tuple[tuple[float, str, dict[str, Any]], ...] = ()
    movers: tuple[int, ...] = ()
    """Indices of the manoeuvring robots (left out of the followers' cross-track target)."""


TOPOLOGY_SCENARIOS: dict[str, TopologyScenario] = {
    s.name: s
    for s in (
        TopologyScenario(
            "join-tail", "r4 stands 0.45 m right of the path; after the column has passed it "
            "joins at the tail", column=4, standing=((1.0, -0.45, 0.0),),
            ops=((16.0, "join", {"robot": "r4"}),), movers=(4,)),
        TopologyScenario(
            "leave-middle", "r2 pulls out 0.45 m left on the straight and stops; r3 closes "
            "the gap to r1", column=5, ops=((22.0, "leave", {"robot": "r2", "mode": "clear"}),),
            movers=(2,)),
        TopologyScenario(
            "split", "the column breaks in front of r2, which holds (brakes to a stop); r3 "
            "and r4 stop behind it", column=5, ops=((22.0, "split", {"robot": "r2"}),),
            movers=(2,)),
        TopologyScenario(
            "merge", "split in front of r2 as in 'split', then r2's convoy merges behind "
            "r1: r2 catches up and follows", column=5,
            ops=((22.0, "split", {"robot": "r2"}),
                 (30.0, "merge", {"convoy": "main-2", "behind": "main"})),
            movers=(2,)),
    )
}
"""The shipped topology scenarios by name."""


@dataclass(frozen=True)
class TopologyResult:
    """Ground truth of a topology run: arrays ``[robot, step]`` as in LockstepResult."""

    scenario: TopologyScenario
    base: Scenario
    ids: list[str]
    t_s: np.ndarray
    x_m: np.ndarray
    y_m: np.ndarray
    yaw_rad: np.ndarray
    v_mps: np.ndarray
    events: list[Any]
    """The core's :class:`~convoy_runtime.engine.topology.TopologyEvent` s (t_s simulated)."""
    busy_until_s: list[tuple[float, float]]
    """Per operation: (its time, when the last manoeuvre it started was done) (s)."""
    final_columns: dict[str, list[str]] = field(default_factory=dict)


def run_topology_lockstep(name: str, *, limits: ManoeuvreLimits | None = None
                          ) -> TopologyResult:
    """Run one topology scenario by name.

    Raises:
        ConfigError: unknown scenario name.
        TopologyError: an operation of the scenario does not apply.
    """
    if name not in TOPOLOGY_SCENARIOS:
        raise ConfigError(f"unknown topology scenario {name!r}; expected one of "
                          f"{sorted(TOPOLOGY_SCENARIOS)}")
    ts = TOPOLOGY_SCENARIOS[name]
    sc = base_scenario()
    lim = sc.limits
    dt = sc.dt_s
    v_lead, w_lead = leader_commands(sc)
    n_steps = len(v_lead)
    pose_every = round(1.0 / (sc.pose_rate_hz * dt))
    ctrl_every = round(1.0 / (sc.control_rate_hz * dt))
    spacing = sc.spacing_m
    v0 = sc.initial_speed_mps

    n_col = ts.column
    ids = [f"r{i}" for i in range(n_col + len(ts.standing))]
    n = len(ids)
    xs = [-i * spacing for i in range(n_col)] + [p[0] for p in ts.standing]
    ys = [0.0] * n_col + [p[1] for p in ts.standing]
    yaws = [0.0] * n_col + [p[2] for p in ts.standing]
    vs = [v0] * n_col + [0.0] * len(ts.standing)
    ws = [0.0] * n
    cmd_v = list(vs)
    cmd_w = [0.0] * n
    rec: list[list[list[float]]] = [[[xs[i]], [ys[i]], [yaws[i]], [vs[i]], [ws[i]]]
                                    for i in range(n)]

    core = TopologyCore({"main": ids[:n_col]})
    index = {rid: i for i, rid in enumerate(ids)}
    pre_steps = round((sc.delay_s + 2.0) * sc.pose_rate_hz)
    backfill_s = 3.0 * sc.delay_s + 30.0

    def sample(j: int, k: int) -> tuple[float, float, float, float, float, float]:
        """Robot j's state after step k; before t = 0 the straight pre-history."""
        if k >= 0:
            r = rec[j]
            return (k * dt, r[0][k], r[1][k], r[2][k], r[3][k], r[4][k])
        t = k * dt
        return (t, rec[j][0][0] + v0 * t, rec[j][1][0], 0.0, v0, 0.0)

    # Each robot's law reference at each control tick it ran (what its pose carried).
    refs: list[list[PathPoint | None]] = [[None] * (n_steps + 1) for _ in range(n)]

    def feed(f: FollowerCore, j: int, kk: int, k_now: int) -> None:
        """Robot j's pose of step kk into ``f``, with the reference of its latest control
        tick by then (at kk = k_now this step's control has not run yet)."""
        ref = None
        ref_t = None
        if kk >= 0:
            kr = kk - kk % ctrl_every
            if kr == k_now:
                kr -= ctrl_every
            if kr >= 0:
                ref = refs[j][kr]
                ref_t = kr * dt
        f.add(*sample(j, kk), ref, ref_t)

    # Every robot but the original leader runs the agent's follower core; ``target`` says
    # whom each one follows now (None: it holds or stands).
    spec = controller_spec(sc, "default")
    cores = {j: FollowerCore(spec, limits=limits) for j in range(1, n)}
    target: dict[int, int | None] = dict.fromkeys(cores)

    def retarget(j: int, tj: int | None, k: int) -> None:
        """Point robot j's core at robot tj and backfill it with tj's past, as the agent's
        ``history`` query does (the column's robots have the straight pre-history)."""
        f = cores[j]
        target[j] = tj
        f.retarget(None if tj is None else ids[tj])
        if tj is None:
            hold_v[j] = vs[j]
            return
        first = k - round(backfill_s / dt)
        if k == 0:
            first = -pre_steps * pose_every
        if j >= n_col or tj >= n_col:
            first = max(first, 0)
        # Newest first, as the agent inserts its backfill.
        newest = k - k % pose_every
        for kk in range(newest, first - 1, -pose_every):
            feed(f, tj, kk, k)
        f.backfilled = True

    seen_version = -1
    ops = sorted(ts.ops, key=lambda o: o[0])
    busy: list[list[float]] = []
    hold_v = [0.0] * n

    def apply_topology(k: int) -> None:
        topo = core.snapshot()
        for j, f in cores.items():
            rid = ids[j]
            found = topo.locate(rid)
            tid = f.apply_topology(topo, rid)
            tj = None if found is None or tid is None else index[tid]
            if tj != target[j]:
                retarget(j, tj, k)

    for k in range(n_steps):
        t = k * dt
        core.now_s = t
        while ops and ops[0][0] <= t + 1e-9:
            _, op, args = ops.pop(0)
            if op == "join":
                core.join(args["robot"], args.get("after"))
            elif op == "leave":
                core.leave(args["robot"], args.get("mode", "stop"))
            elif op == "split":
                core.split(args["robot"])
            elif op == "merge":
                core.merge(args["convoy"], behind=args["behind"])
            else:
                raise TopologyError(f"unknown operation {op!r}")
            busy.append([t, t])
        if core.version != seen_version:
            apply_topology(k)
            seen_version = core.version
        if k % pose_every == 0:
            for j, tj in target.items():
                if tj is not None:
                    feed(cores[j], tj, k, k)
        if k % ctrl_every == 0:
            # Every robot's newest broadcast pose (standing ones and other columns too): the
            # bodies each follower's guard keeps clear of.
            kp = k - k % pose_every
            bodies = [Body(*sample(i, kp)[1:6], age_s=(k - kp) * dt) for i in range(n)]
            for j, tj in target.items():
                if tj is None:
                    continue
                f = cores[j]
                out = f.step(FollowerTick(xs[j], ys[j], yaws[j], vs[j], ws[j], t, t,
                                          bodies[:j] + bodies[j + 1:]))
                refs[j][k] = out.reference
                cmd_v[j], cmd_w[j] = out.v_mps, out.omega_radps
                if busy and (f.waiting or not f.manoeuvre.in_place):
                    busy[-1][1] = t
                if out.settled:
                    core.settled(ids[j], f.topology_version)
                    if busy:
                        busy[-1][1] = t
        for j in range(n):
            if target.get(j) is not None:
                continue
            if j == 0:
                cmd_v[j], cmd_w[j] = v_lead[k], w_lead[k]
            else:
                # A head that is not the original leader holds; a robot out stands still.
                hold_v[j] = max(0.0, hold_v[j] - ManoeuvreLimits().decel_mps2 * dt)
                cmd_v[j], cmd_w[j] = hold_v[j], 0.0
                if hold_v[j] > 0.0 and busy:
                    busy[-1][1] = t
        gain = 1.0 if lim.lag_s <= dt else dt / lim.lag_s
        dv_max = lim.a_max_mps2 * dt
        dw_max = lim.alpha_max_radps2 * dt
        for i in range(n):
            vc = min(max(cmd_v[i], 0.0), lim.v_max_mps)
            wc = min(max(cmd_w[i], -lim.omega_max_radps), lim.omega_max_radps)
            dv = min(max((vc - vs[i]) * gain, -dv_max), dv_max)
            dw = min(max((wc - ws[i]) * gain, -dw_max), dw_max)
            vs[i] += dv
            ws[i] += dw
            mid = yaws[i] + 0.5 * ws[i] * dt
            xs[i] += vs[i] * dt * math.cos(mid)
            ys[i] += vs[i] * dt * math.sin(mid)
            yaws[i] += ws[i] * dt
            r = rec[i]
            r[0].append(xs[i])
            r[1].append(ys[i])
            r[2].append(yaws[i])
            r[3].append(vs[i])
            r[4].append(ws[i])

    arr = np.asarray(rec, dtype=float)
    return TopologyResult(
        scenario=ts, base=sc, ids=ids, t_s=np.arange(n_steps + 1) * dt,
        x_m=arr[:, 0], y_m=arr[:, 1], yaw_rad=arr[:, 2], v_mps=arr[:, 3],
        events=list(core.events), busy_until_s=[(a, b) for a, b in busy],
        final_columns={c: list(r) for c, r in core.columns.items()},
    )


def evaluate_topology(res: TopologyResult) -> dict[str, Any]:
    """The figures of one run and the issue's targets, as a JSON-able dict."""
    sc, ts = res.base, res.scenario
    t = res.t_s
    n = len(res.ids)
    T = sc.delay_s
    t_op = min(b[0] for b in res.busy_until_s)
    t_end = max(b[1] for b in res.busy_until_s)
    window = (t >= t_op) & (t <= t_end + 3.0 * T)
    # The leader's path, with the straight line the column started on.
    back = np.arange(-sc.spacing_m * (n + 2), 0.0, 0.05)
    lead = CentreLine(np.concatenate([back, res.x_m[0]]),
                      np.concatenate([np.zeros_like(back), res.y_m[0]]))
    cross: dict[str, float] = {}
    for i in range(1, n):
        in_column = any(res.ids[i] in col for col in res.final_columns.values())
        if i in ts.movers or not in_column:
            continue
        signed, _ = lead.project(res.x_m[i][window], res.y_m[i][window])
        cross[res.ids[i]] = float(np.max(np.abs(signed)))
    mover_cross = {}
    for i in ts.movers:
        signed, _ = lead.project(res.x_m[i][window], res.y_m[i][window])
        mover_cross[res.ids[i]] = float(np.max(np.abs(signed)))
    min_gap = math.inf
    pair = ("", "")
    for i in range(n):
        for j in range(i + 1, n):
            d = np.hypot(res.x_m[i] - res.x_m[j], res.y_m[i] - res.y_m[j]) - 2 * ROBOT_RADIUS_M
            k = int(np.argmin(d))
            if d[k] < min_gap:
                min_gap, pair = float(d[k]), (res.ids[i], res.ids[j])
    dv = np.diff(res.v_mps, axis=1) / sc.dt_s
    peak_acc = float(np.max(np.abs(dv[:, window[1:]])))
    # Re-formed: every link of the final columns within 10 % of its steady gap, from then to
    # the end of the evaluation (3T + 10 s after the manoeuvre); steady is the median over
    # the evaluation's last 5 s. The horizon is bounded because a column that stands longer
    # than its history span (3T + 30 s) creeps up to the guard's distance.
    horizon = t <= t_end + 3.0 * T + 10.0
    last = horizon & (t >= t_end + 3.0 * T + 5.0)
    ok = np.ones_like(t, dtype=bool)
    links = []
    for col in res.final_columns.values():
        for a, b in itertools.pairwise(col):
            ia, ib = res.ids.index(a), res.ids.index(b)
            g = np.hypot(res.x_m[ia] - res.x_m[ib], res.y_m[ia] - res.y_m[ib])
            steady = float(np.median(g[last]))
            links.append({"link": f"{a}-{b}", "steady_gap_m": steady - 2 * ROBOT_RADIUS_M})
            ok &= np.abs(g - steady) <= REFORM_TOLERANCE * steady
    bad = np.flatnonzero(~ok & horizon)
    t_reformed = float(t[bad[-1] + 1]) if len(bad) and bad[-1] + 1 < len(t) else (
        float(t[0]) if not len(bad) else math.inf)
    reform_after_end = max(0.0, t_reformed - t_end)
    worst_cross = max(cross.values()) if cross else 0.0
    out: dict[str, Any] = {
        "scenario": ts.name,
        "description": ts.description,
        "delay_s": T,
        "manoeuvre_start_s": t_op,
        "manoeuvre_end_s": t_end,
        "time_to_reform_s": reform_after_end,
        "reformed_at_s": t_reformed,
        "min_gap_m": min_gap,
        "min_gap_pair": list(pair),
        "collision": min_gap <= 0.0,
        "cross_track_max_m": cross,
        "mover_cross_track_max_m": mover_cross,
        "peak_accel_mps2": peak_acc,
        "links": links,
        "final_columns": res.final_columns,
        "events": [{"t_s": round(e.t_s, 2), "version": e.version, "event": e.event,
                    "robot": e.robot, "from": e.from_state, "to": e.to_state,
                    "detail": e.detail} for e in res.events],
    }
    out["checks"] = [
        {"target": f"min gap >= {MIN_GAP_M} m (body to body)", "value": min_gap,
         "pass": bool(min_gap >= MIN_GAP_M)},
        {"target": "no collision", "value": min_gap <= 0.0, "pass": bool(min_gap > 0.0)},
        {"target": f"followers' cross-track max <= {MAX_CROSS_TRACK_M} m (movers excluded)",
         "value": worst_cross, "pass": bool(worst_cross <= MAX_CROSS_TRACK_M)},
        {"target": f"re-formed within 3T = {3 * T:g} s after the manoeuvre",
         "value": reform_after_end, "pass": bool(reform_after_end <= 3 * T)},
        {"target": f"peak acceleration <= a_max = {sc.limits.a_max_mps2:g} m/s²",
         "value": peak_acc, "pass": bool(peak_acc <= sc.limits.a_max_mps2 + 1e-9)},
    ]
    return out
