"""The topology manager: state table, operations, versions, stale messages, unplanned leave."""

from __future__ import annotations

import re
import threading
import time
from pathlib import Path

import pytest

from convoy_runtime.engine.bus import Received
from convoy_runtime.engine.bus.memory import MemoryBus, MemoryNetwork
from convoy_runtime.engine.config import AgentSettings
from convoy_runtime.engine.control.history import PoseHistory
from convoy_runtime.engine.manoeuvre import (
    Manoeuvre,
    ManoeuvreLimits,
    join_ready,
    measure_on_path,
    nearest_on_path,
)
from convoy_runtime.engine.topology import (
    OUT,
    TRANSITIONS,
    TopologyCore,
    TopologyError,
    TopologyManager,
    fixed_topology,
)
from convoy_runtime.tools.sim.topology_lockstep import (
    TOPOLOGY_SCENARIOS,
    evaluate_topology,
    run_topology_lockstep,
)
from protocols.codec import encode
from protocols.keys import fleet_key, robot_key
from protocols.messages import (
    Column,
    ConvoyTopology,
    OperatorAction,
    OperatorCommand,
    RobotState,
    RobotStatus,
    Role,
    TopologyMode,
    TopologyOp,
    TopologyRequest,
)
from robots.agent import Agent
from robots.follower import FollowerRole
from tests.conftest import wait_until

pytestmark = pytest.mark.timeout(60)

REPO = Path(__file__).resolve().parents[2]
IDS = ["r0", "r1", "r2", "r3", "r4"]


def columns(core: TopologyCore) -> dict[str, list[str]]:
    return {c.convoy_id: list(c.robots) for c in core.snapshot().columns}


# -- the state table ---------------------------------------------------------------------------


def test_a_fixed_topology_names_its_columns_main_c1_and_keeps_their_order() -> None:
    topo = fixed_topology([["r0", "r1"], ["r2", "r3"]], version=3, sender="launcher")
    assert [(c.convoy_id, c.robots) for c in topo.columns] == [
        ("main", ("r0", "r1")), ("c1", ("r2", "r3"))]
    assert (topo.version, topo.sender, topo.modes) == (3, "launcher", {})
    assert [topo.target_of(r)[0] for r in ("r0", "r1", "r2", "r3")] == [None, "r0", None, "r2"]


def test_docs_state_table_is_the_code_row_for_row() -> None:
    text = (REPO / "docs" / "topology.md").read_text()
    rows = re.findall(r"^\| `(\w+)` \| `(\w+)` \| `(\w+)` \| `(\w+)` \| `(\w+)` \|", text, re.M)
    documented = {(s, e): (n, g, a) for s, e, g, n, a in rows}
    code = {k: (t.next_state, t.guard, t.action) for k, t in TRANSITIONS.items()}
    assert documented == code


def test_every_guard_and_action_of_the_table_exists() -> None:
    for row in TRANSITIONS.values():
        assert callable(getattr(TopologyCore, f"_guard_{row.guard}"))
        assert callable(getattr(TopologyCore, f"_act_{row.action}"))


def test_an_event_without_a_row_is_refused_and_changes_nothing() -> None:
    core = TopologyCore({"main": IDS[:3]})
    with pytest.raises(TopologyError, match="does not apply"):
        core.join("r1")  # r1 is FOLLOWING: no (FOLLOWING, join) row
    with pytest.raises(TopologyError, match="does not apply"):
        core.confirm("r2")
    assert core.version == 0 and columns(core) == {"main": IDS[:3]}


# -- operations ---------------------------------------------------------------------------------


def test_each_operation_gives_its_columns_and_bumps_the_version_by_one() -> None:
    core = TopologyCore({"main": IDS})
    versions = [core.version]

    core.leave("r2", "clear")
    assert columns(core) == {"main": IDS}  # listed until it has pulled out
    assert core.state_of("r2") == "LEAVING" and core.offsets_m["r2"] == pytest.approx(0.45)
    topo = core.snapshot()
    assert topo.predecessor_of("r3") == "r1"  # the robot behind re-targets at once
    versions.append(core.version)
    core.settled("r2", core.version)
    assert columns(core) == {"main": ["r0", "r1", "r3", "r4"]}
    assert core.state_of("r2") == OUT
    versions.append(core.version)

    core.join("r2")
    assert columns(core) == {"main": ["r0", "r1", "r3", "r4", "r2"]}
    assert core.state_of("r2") == "JOINING"
    versions.append(core.version)
    core.settled("r2", core.version)
    assert core.state_of("r2") == "FOLLOWING"
    versions.append(core.version)

    new = core.split("r3")
    assert new == "main-2"
    assert columns(core) == {"main": ["r0", "r1"], "main-2": ["r3", "r4", "r2"]}
    assert core.state_of("r3") == "LEADING"
    versions.append(core.version)

    core.merge("main-2", behind="main")
    assert columns(core) == {"main": ["r0", "r1", "r3", "r4", "r2"]}
    assert core.state_of("r3") == "JOINING"
    topo = core.snapshot()
    assert topo.target_of("r4") == ("r1", 1)  # skips the joiner, keeps two gaps
    versions.append(core.version)
    assert versions == list(range(len(versions)))
    assert [e.version for e in core.events] == list(range(1, core.version + 1))


def test_join_after_a_robot_inserts_and_the_robot_behind_keeps_two_gaps() -> None:
    core = TopologyCore({"main": ["r0", "r1", "r2"]})
    core.join("r9", after="r0")
    topo = core.snapshot()
    assert topo.columns[0].robots == ("r0", "r9", "r1", "r2")
    assert topo.target_of("r1") == ("r0", 1)
    assert topo.target_of("r9") == ("r0", 0)
    core.settled("r9", core.version)
    assert core.snapshot().predecessor_of("r1") == "r9"


@pytest.mark.parametrize(("op", "reason"), [
    (lambda c: c.leave("r1"), "must be the tail"),
    (lambda c: c.leave("r0", "clear"), "leader with followers"),
    (lambda c: c.leave("r1", "drive"), "'stop' or 'clear'"),
    (lambda c: c.join("r9", after="nobody"), "in no column"),
    (lambda c: c.merge("main", behind="main"), "no other convoy"),
    (lambda c: c.merge("nope", behind="main"), "no convoy"),
    (lambda c: c.split("r0"), "does not apply"),
])
def test_operations_that_do_not_apply_are_refused_with_the_reason(op, reason) -> None:  # type: ignore[no-untyped-def]
    core = TopologyCore({"main": ["r0", "r1", "r2"]})
    with pytest.raises(TopologyError, match=reason):
        op(core)
    assert core.version == 0


def test_the_tail_may_stop_in_its_lane_and_a_lone_leader_may_leave() -> None:
    core = TopologyCore({"main": ["r0", "r1"]})
    core.leave("r1")
    assert core.offsets_m["r1"] == 0.0
    core.settled("r1", core.version)
    core.leave("r0")
    core.settled("r0", core.version)
    assert columns(core) == {}


def test_a_settled_report_for_an_older_version_is_ignored() -> None:
    core = TopologyCore({"main": ["r0", "r1", "r2"]})
    core.leave("r2")
    started = core.version
    with pytest.raises(TopologyError, match="older than the manoeuvre"):
        core.settled("r2", started - 1)
    assert core.state_of("r2") == "LEAVING"
    core.settled("r2", started)
    with pytest.raises(TopologyError):
        core.settled("r2", started)  # duplicated: r2 is OUT now


def test_unplanned_leave_proposes_and_confirm_applies_it() -> None:
    core = TopologyCore({"main": IDS})
    core.lost("r2")
    assert core.state_of("r2") == "HOLD"
    assert core.proposals["r2"] == ("r3", "r4")
    topo = core.snapshot()
    assert topo.predecessor_of("r3") == "r2"  # still held behind the lost robot
    assert core.lost("r2") is None  # a repeated loss changes nothing
    core.confirm("r2")
    assert columns(core) == {"main": ["r0", "r1", "r3", "r4"]}
    assert core.to_resume == ["r3", "r4"]


def test_a_lost_leader_is_replaced_by_the_next_robot() -> None:
    core = TopologyCore({"main": IDS[:3]})
    core.lost("r0")
    core.confirm("r0")
    assert core.state_of("r1") == "LEADING"
    assert core.snapshot().mode_of("r1") is TopologyMode.LEADING


def test_requests_map_to_operations() -> None:
    core = TopologyCore({"main": IDS[:4]})
    core.apply(TopologyRequest(op=TopologyOp.SPLIT, robot="r2"))
    core.apply(TopologyRequest(op=TopologyOp.MERGE, convoy="main-2", behind="main"))
    core.apply(TopologyRequest(op=TopologyOp.SETTLED, robot="r2", version=core.version))
    core.apply(TopologyRequest(op=TopologyOp.LEAVE, robot="r3"))
    assert core.state_of("r3") == "LEAVING"


def test_core_round_trips_through_a_published_topology() -> None:
    core = TopologyCore({"main": IDS}, version=7)
    core.leave("r2", "clear")
    again = TopologyCore.from_topology(core.snapshot())
    assert again.version == 8 and again.state_of("r2") == "LEAVING"
    assert again.offsets_m == core.offsets_m


# -- the follower's manoeuvre -------------------------------------------------------------------


def test_manoeuvre_moves_gap_and_offset_at_bounded_rates() -> None:
    lim = ManoeuvreLimits(gap_rate=0.5, lateral_mps=0.1)
    man = Manoeuvre(delay_s=2.0, limits=lim)
    man.start(delay_s=5.0, offset_m=0.3, hold_s=1.0)
    man.aim()
    man.step(1.0)
    assert man.delay_s == pytest.approx(5.0)  # held while a robot in between pulls out
    assert man.offset_m == pytest.approx(0.2)
    man.step(1.0)
    assert man.delay_s == pytest.approx(4.5) and man.offset_m == pytest.approx(0.1)
    for _ in range(10):
        man.step(1.0)
    assert man.in_place and man.delay_s == pytest.approx(2.0) and man.offset_m == 0.0


def test_measure_on_path_finds_gap_and_side() -> None:
    hist = PoseHistory()
    for k in range(101):
        t = k * 0.1
        hist.add(t, 0.2 * t, 0.0, 0.0, 0.2, 0.0)
    found = measure_on_path(hist, 1.0, -0.4, 10.0)
    assert found is not None
    delay_s, offset_m = found
    assert delay_s == pytest.approx(5.0, abs=0.06)
    assert offset_m == pytest.approx(-0.4, abs=1e-6)


def test_join_ready_needs_the_path_near_and_the_predecessor_ahead() -> None:
    hist = PoseHistory()
    for k in range(101):
        t = k * 0.1
        hist.add(t, 0.2 * t, 0.0, 0.0, 0.2, 0.0)
    beside = nearest_on_path(hist, 1.0, 0.45, 10.0)
    assert beside is not None and not beside.newest
    assert beside.distance_m == pytest.approx(0.45, abs=1e-6)
    assert join_ready(beside, reach_m=0.6, min_delay_s=3.0)
    # Across the loop: the path never comes near, so the robot waits instead of cutting over.
    assert not join_ready(nearest_on_path(hist, 1.0, 1.5, 10.0), reach_m=0.6, min_delay_s=3.0)
    # The predecessor passed only 1 s ago, or not at all (nearest point is its newest one).
    assert not join_ready(nearest_on_path(hist, 1.8, 0.1, 10.0), reach_m=0.6, min_delay_s=3.0)
    ahead = nearest_on_path(hist, 2.5, 0.0, 10.0)
    assert ahead is not None and ahead.newest
    assert not join_ready(ahead, reach_m=float("inf"), min_delay_s=0.0)


def test_manager_resumes_held_robots_whose_target_a_change_replaces() -> None:
    net = MemoryNetwork()
    robots = {r: MemoryBus(r, net) for r in IDS}
    for r, b in robots.items():
        b.declare_token(robot_key("lab", r, "alive"))
    ops: list[OperatorCommand] = []
    robots["r0"].subscribe(fleet_key("lab", "operator"), OperatorCommand,
                           lambda rec: ops.append(rec.msg))
    mgr = TopologyManager(MemoryBus("mgr", net), "lab", columns={"main": IDS}, adopt_s=0.0,
                          resume_after_s=0.05)
    mgr.start()
    try:
        stale = ("latched:predecessor data older than 1.5 s",)
        for r, faults in (("r3", stale), ("r4", stale), ("r1", ("latched:operator hold",))):
            robots[r].publish(robot_key("lab", r, "status"), RobotStatus(
                robot_id=r, role=Role.FOLLOWER, state=RobotState.HOLD, faults=faults))
        time.sleep(0.1)
        mgr.leave("r2", "clear")  # r3 re-targets to r1; r4 keeps r3
        assert wait_until(lambda: bool(ops), timeout_s=3.0)
        assert ops[0].action is OperatorAction.RESUME_INPUTS and ops[0].targets == ("r3",)
        # Split in front of r1: it now leads, but its hold is an operator's, so it stays held.
        ops.clear()
        mgr.split("r1")
        time.sleep(0.4)
        assert ops == []
    finally:
        mgr.close()


# -- stale and duplicated topology messages -----------------------------------------------------


def _agent(network: MemoryNetwork, robot: str = "r2") -> Agent:
    settings = AgentSettings(robot_id=robot, fleet="lab", role="follower")
    bus = MemoryBus(robot, network)
    agent = Agent(settings, bus=bus)
    agent.follower = FollowerRole(settings, bus, lambda stamp, arrival: None)
    return agent


def _rec(topo: ConvoyTopology) -> Received[ConvoyTopology]:
    return Received(key=fleet_key("lab", "topology"), msg=topo, recv_ns=time.time_ns(),
                    recv_mono_ns=time.monotonic_ns(), size=0)


def test_agent_ignores_stale_and_duplicated_topologies() -> None:
    agent = _agent(MemoryNetwork())
    v5 = ConvoyTopology(version=5, columns=(Column(robots=("r0", "r1", "r2")),))
    agent._on_topology(_rec(v5))
    assert agent.role is Role.FOLLOWER and agent.follower is not None
    assert agent.follower.predecessor == "r1"
    # An older version and a duplicate of v5 carrying other columns: both ignored.
    stale = ConvoyTopology(version=4, columns=(Column(robots=("r2", "r0", "r1")),))
    dup = ConvoyTopology(version=5, columns=(Column(robots=("r0", "r2", "r1")),))
    for msg in (stale, dup, stale):
        agent._on_topology(_rec(msg))
    assert agent._topology is v5
    assert agent.role is Role.FOLLOWER and agent.follower.predecessor == "r1"
    newer = ConvoyTopology(version=6, columns=(Column(robots=("r2", "r0", "r1")),))
    agent._on_topology(_rec(newer))
    assert agent.role is Role.LEADER and agent.follower.predecessor is None
    agent.follower.close()


def test_agent_skips_a_leaving_robot_and_takes_its_mode() -> None:
    agent = _agent(MemoryNetwork(), robot="r3")
    topo = ConvoyTopology(version=2, columns=(Column(robots=("r0", "r1", "r2", "r3")),),
                          modes={"r2": TopologyMode.LEAVING}, pull_out_m={"r2": 0.45})
    agent._on_topology(_rec(topo))
    assert agent.follower is not None and agent.follower.predecessor == "r1"
    assert agent.follower.mode is TopologyMode.FOLLOWING
    agent.follower.close()


def test_manager_ignores_stale_and_duplicated_topologies_and_adopts_newer() -> None:
    net = MemoryNetwork()
    other = MemoryBus("other", net)
    seen: list[ConvoyTopology] = []
    other.subscribe(fleet_key("lab", "topology"), ConvoyTopology,
                    lambda rec: seen.append(rec.msg) if rec.msg.sender == "topology" else None)
    mgr = TopologyManager(MemoryBus("mgr", net), "lab", columns={"main": IDS[:3]}, adopt_s=0.0)
    mgr.start()
    try:
        mgr.core.present.update(IDS)
        mgr.leave("r2")
        v = mgr.topology().version
        for version in (v - 1, v):
            other.publish(fleet_key("lab", "topology"), ConvoyTopology(
                version=version, columns=(Column(robots=("r2", "r1", "r0")),), sender="other"))
        assert mgr.topology().version == v
        assert mgr.topology().columns[0].robots == ("r0", "r1", "r2")
        assert wait_until(lambda: any(t.version == v for t in seen), timeout_s=3.0)
        other.publish(fleet_key("lab", "topology"), ConvoyTopology(
            version=v + 10, columns=(Column(robots=("r1", "r0")),), sender="other"))
        assert mgr.topology().version == v + 10
        assert mgr.topology().columns[0].robots == ("r1", "r0")
        versions = [t.version for t in seen]
        assert versions == sorted(versions)
    finally:
        mgr.close()


def test_manager_applies_bus_requests_and_counts_refusals() -> None:
    net = MemoryNetwork()
    cli = MemoryBus("cli", net)
    mgr = TopologyManager(MemoryBus("mgr", net), "lab", columns={"main": IDS[:3]}, adopt_s=0.0)
    mgr.start()
    try:
        key = fleet_key("lab", "topology/request")
        cli.publish(key, TopologyRequest(op=TopologyOp.SPLIT, robot="r1"))
        assert mgr.state_of("r1") == "LEADING"
        cli.publish(key, TopologyRequest(op=TopologyOp.JOIN, robot="r7"))  # not on the bus
        assert mgr.rejected == 1 and mgr.state_of("r7") == OUT
        cli.declare_token(robot_key("lab", "r7", "alive"))
        cli.publish(key, TopologyRequest(op=TopologyOp.JOIN, robot="r7"))
        assert mgr.state_of("r7") == "JOINING"
    finally:
        mgr.close()


def test_lost_robot_holds_until_confirm_then_resumes_only_held_robots() -> None:
    net = MemoryNetwork()
    robots = {r: MemoryBus(r, net) for r in IDS[:4]}
    tokens = {r: b.declare_token(robot_key("lab", r, "alive")) for r, b in robots.items()}
    ops: list[OperatorCommand] = []
    robots["r0"].subscribe(fleet_key("lab", "operator"), OperatorCommand,
                           lambda rec: ops.append(rec.msg))
    mgr = TopologyManager(MemoryBus("mgr", net), "lab", columns={"main": IDS[:4]}, adopt_s=0.0,
                          resume_after_s=0.05)
    mgr.start()
    try:
        for r, st in (("r2", RobotState.HOLD), ("r3", RobotState.ESTOP)):
            robots[r].publish(robot_key("lab", r, "status"), RobotStatus(
                robot_id=r, role=Role.FOLLOWER, state=st,
                faults=("latched:predecessor data older than 1.5 s",)))
        tokens["r1"].close()
        assert mgr.state_of("r1") == "HOLD"
        assert mgr.core.proposals["r1"] == ("r2", "r3")
        time.sleep(0.2)
        assert mgr.topology().columns[0].robots == ("r0", "r1", "r2", "r3")
        assert ops == []  # nothing applied without the operator
        mgr.confirm("r1")
        assert mgr.topology().columns[0].robots == ("r0", "r2", "r3")
        assert wait_until(lambda: bool(ops), timeout_s=3.0)
        # r3 is in ESTOP: an emergency stop is never cleared by the manager.
        assert ops[0].action is OperatorAction.RESUME_INPUTS and ops[0].targets == ("r2",)
    finally:
        mgr.close()


def test_auto_confirm_applies_the_proposal_after_the_hold() -> None:
    net = MemoryNetwork()
    bus = MemoryBus("r1", net)
    token = bus.declare_token(robot_key("lab", "r1", "alive"))
    mgr = TopologyManager(MemoryBus("mgr", net), "lab", columns={"main": ["r0", "r1", "r2"]},
                          adopt_s=0.0, auto_confirm=True, auto_confirm_s=0.1)
    mgr.start()
    try:
        token.close()
        assert mgr.state_of("r1") == "HOLD"
        assert mgr.wait_state("r1", {OUT}, timeout_s=3.0)
        assert mgr.topology().columns[0].robots == ("r0", "r2")
    finally:
        mgr.close()


def test_manager_close_joins_its_thread() -> None:
    mgr = TopologyManager(MemoryBus("mgr"), "lab", columns={"main": ["r0"]}, adopt_s=0.0)
    mgr.start()
    mgr.close()
    assert all(t.name != "topology" for t in threading.enumerate())


# -- the benchmark ------------------------------------------------------------------------------


@pytest.mark.parametrize("name", sorted(TOPOLOGY_SCENARIOS))
def test_topology_scenarios_meet_the_targets(name: str) -> None:
    out = evaluate_topology(run_topology_lockstep(name))
    failed = [c for c in out["checks"] if not c["pass"]]
    assert not failed, failed
    assert out["events"]


# -- who may change the topology (issue 14, finding 1) --------------------------------------


def _status(bus: MemoryBus, robot: str, state: RobotState, *faults: str) -> None:
    bus.publish(robot_key("lab", robot, "status"), RobotStatus(
        robot_id=robot, role=Role.FOLLOWER, state=state, faults=faults))


def test_a_robot_cannot_change_the_topology_over_the_bus() -> None:
    net = MemoryNetwork()
    r1 = MemoryBus("r1", net)
    operator = MemoryBus("convoy-topology", net)
    mgr = TopologyManager(MemoryBus("mgr", net), "lab", columns={"main": IDS[:4]}, adopt_s=0.0)
    mgr.start()
    try:
        key = fleet_key("lab", "topology/request")
        v = mgr.topology().version
        # r1 (a robot in the column) asks, naming itself, another node, or no one.
        for sender in ("r1", "", "r3"):
            r1.publish(key, TopologyRequest(op=TopologyOp.SPLIT, robot="r2", sender=sender))
        r1.put_raw(key, encode(TopologyRequest(op=TopologyOp.SPLIT, robot="r2", sender="")))
        # A SETTLED on the fleet key is refused too: robots report on their own key.
        operator.publish(key, TopologyRequest(op=TopologyOp.SETTLED, robot="r2"))
        assert mgr.rejected == 5
        assert mgr.topology().version == v and mgr.state_of("r2") == "FOLLOWING"
        # Positive control: the operator's tool may.
        operator.publish(key, TopologyRequest(op=TopologyOp.SPLIT, robot="r2"))
        assert mgr.state_of("r2") == "LEADING" and mgr.rejected == 5
    finally:
        mgr.close()


def test_settled_comes_only_from_the_robots_own_key() -> None:
    net = MemoryNetwork()
    buses = {r: MemoryBus(r, net) for r in IDS[:4]}
    for r, b in buses.items():
        b.declare_token(robot_key("lab", r, "alive"))
    mgr = TopologyManager(MemoryBus("mgr", net), "lab", columns={"main": IDS[:3]}, adopt_s=0.0)
    mgr.start()
    try:
        mgr.join("r3")
        v = mgr.topology().version
        # r2 reports for r3, on its own key and forged on r3's: both refused.
        buses["r2"].publish(robot_key("lab", "r2", "settled"), TopologyRequest(
            op=TopologyOp.SETTLED, robot="r3", version=v))
        buses["r2"].publish(robot_key("lab", "r3", "settled"), TopologyRequest(
            op=TopologyOp.SETTLED, robot="r3", version=v, sender="r2"))
        # A split on a robot's settled key is not a settled report.
        buses["r3"].publish(robot_key("lab", "r3", "settled"), TopologyRequest(
            op=TopologyOp.SPLIT, robot="r1"))
        assert mgr.state_of("r3") == "JOINING" and mgr.state_of("r1") == "FOLLOWING"
        assert mgr.rejected == 2
        assert mgr.bus.stats.snapshot() == {"settled:sender": 1}
        buses["r3"].publish(robot_key("lab", "r3", "settled"), TopologyRequest(
            op=TopologyOp.SETTLED, robot="r3", version=v))
        assert mgr.state_of("r3") == "FOLLOWING"
    finally:
        mgr.close()


def test_a_change_never_lifts_an_operator_hold_or_an_estop() -> None:
    # The finding: r2 held by the operator; a split in front of it and a merge back made the
    # authority resume it.
    net = MemoryNetwork()
    buses = {r: MemoryBus(r, net) for r in IDS}
    for r, b in buses.items():
        b.declare_token(robot_key("lab", r, "alive"))
    ops: list[OperatorCommand] = []
    buses["r0"].subscribe(fleet_key("lab", "operator"), OperatorCommand,
                          lambda rec: ops.append(rec.msg))
    mgr = TopologyManager(MemoryBus("mgr", net), "lab", columns={"main": IDS[:4]}, adopt_s=0.0,
                          resume_after_s=0.05)
    mgr.start()
    try:
        _status(buses["r2"], "r2", RobotState.HOLD, "latched:operator hold")
        _status(buses["r3"], "r3", RobotState.ESTOP, "latched:operator estop")
        time.sleep(0.05)
        convoy_b = mgr.split("r2")
        mgr.merge(convoy_b, behind="main")
        # r4 joins with no status seen yet: it is not resumed blindly either.
        mgr.join("r4")
        time.sleep(0.4)
        assert ops == []
        # Positive control: a merged leader held only because its plan stopped is resumed.
        _status(buses["r2"], "r2", RobotState.HOLD, "latched:planner silent for more than 2 s")
        buses["r2"].publish(robot_key("lab", "r2", "settled"), TopologyRequest(
            op=TopologyOp.SETTLED, robot="r2", version=mgr.topology().version))
        assert mgr.state_of("r2") == "FOLLOWING"
        time.sleep(0.05)
        convoy_b = mgr.split("r2")
        mgr.merge(convoy_b, behind="main")
        assert wait_until(lambda: bool(ops), timeout_s=3.0)
        assert [(o.action, o.targets) for o in ops] == [(OperatorAction.RESUME_INPUTS, ("r2",))]
    finally:
        mgr.close()


def test_the_latches_a_change_lifts_are_those_the_supervisor_sets() -> None:
    from convoy_runtime.engine.safety import SafetyInputs, SafetySupervisor
    from convoy_runtime.engine.topology import _CHANGE_LATCHES

    seen = []
    for stale in ({"predecessor_age_s": 9.0}, {"planner_age_s": 9.0},
                  {"column_age_s": 9.0, "predecessor_age_s": None}):
        sup = SafetySupervisor()
        sup.step(SafetyInputs(arduino_ok=True))  # BOOT -> READY
        sup.step(SafetyInputs(arduino_ok=True))  # READY -> RUNNING
        out = sup.step(SafetyInputs(arduino_ok=True, **stale))  # type: ignore[arg-type]
        assert out.state is RobotState.HOLD
        seen.append(next(f for f in out.faults if f.startswith("latched:")))
    assert [any(f.startswith(p) for p in _CHANGE_LATCHES) for f in seen] == [True] * 3
