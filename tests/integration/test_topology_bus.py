"""The four topology operations over the real bus: router, world and agents as processes.

The manager runs in-process on its own Zenoh session; every robot's status must show the
re-targeting (predecessor, convoy, version) the manager published, and the JOINING / LEAVING
robots must report SETTLED over the bus.
"""

from __future__ import annotations

import re
import threading
import time
from pathlib import Path

import pytest

from convoy_runtime.cli.topology import request_and_wait
from convoy_runtime.engine.bus.zenoh_bus import ZenohBus
from convoy_runtime.engine.config import ZenohSettings
from convoy_runtime.engine.proc import ProcessGroup, python_command, wait_for_port
from convoy_runtime.engine.topology import OUT, TopologyManager
from convoy_runtime.tools.demo import DemoOptions, plan_demo
from convoy_runtime.tools.security import secure_settings
from protocols.keys import fleet_key, robot_wildcard
from protocols.messages import RobotStatus, Role, TopologyOp, TopologyRequest

pytestmark = [pytest.mark.integration, pytest.mark.timeout(240)]

FLEET = "demo"


class _Statuses:
    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.latest: dict[str, RobotStatus] = {}

    def on_status(self, rec: object) -> None:
        msg: RobotStatus = rec.msg  # type: ignore[attr-defined]
        with self.lock:
            self.latest[msg.robot_id] = msg

    def get(self, robot: str) -> RobotStatus | None:
        with self.lock:
            return self.latest.get(robot)


def _brief(statuses: _Statuses, robots: tuple[str, ...]) -> str:
    """State, faults, predecessor and topology version of each robot (for failure messages)."""
    out = []
    for rid in robots:
        st = statuses.get(rid)
        out.append(f"{rid}: none" if st is None else
                   f"{rid}: {st.state.value} {list(st.faults)} pred={st.predecessor} "
                   f"v{st.topology_version}")
    return "; ".join(out)


def _wait(pred, timeout_s: float) -> bool:  # type: ignore[no-untyped-def]
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.1)
    return False


def test_join_leave_split_merge_over_the_bus(tmp_path: Path) -> None:
    plan = plan_demo(DemoOptions(followers=3, out_dir=tmp_path, fleet=FLEET, delay_s=2.5))
    ids = plan.robot_ids
    group = ProcessGroup(log_dir=tmp_path / "logs")
    bus = cli = None
    manager = None
    statuses = _Statuses()
    try:
        port = int(plan.router_endpoint.rsplit(":", 1)[1])
        group.start("router", python_command("convoy_runtime.cli", "router", "--listen",
                                             plan.router_endpoint))
        assert wait_for_port("127.0.0.1", port, timeout_s=15.0)
        bus = ZenohBus(ZenohSettings(connect=[plan.router_endpoint]), node_id="topology")
        cli = ZenohBus(ZenohSettings(connect=[plan.router_endpoint]), node_id="cli")
        bus.subscribe(robot_wildcard(FLEET, "status"), RobotStatus, statuses.on_status)
        group.start("world", python_command("convoy_runtime.cli", "world", "--config",
                                            str(plan.config_files["world"])))
        assert _wait(lambda: bool(bus.present(fleet_key(FLEET, "world/alive"), timeout_s=0.5)),
                     30.0), "the world did not come up"
        for rid in reversed(ids):
            group.start(rid, python_command("robots.agent", "--config",
                                            str(plan.config_files[rid])))
        manager = TopologyManager(bus, FLEET, columns={"main": list(ids)}, adopt_s=0.5)
        manager.start()

        def shows(robot: str, *, pred: str | None, convoy: str, version: int | None = None
                  ) -> bool:
            st = statuses.get(robot)
            v = manager.topology().version if version is None else version
            return (st is not None and st.predecessor == pred and st.convoy_id == convoy
                    and st.topology_version >= v)

        assert _wait(lambda: all(shows(r, pred=p, convoy="main") for r, p in
                                 zip(ids, [None, *ids[:-1]], strict=True)), 40.0), (
            f"robots did not take the topology: {statuses.latest}")

        # leave (pulling out): r2 behind r1 re-targets to r0 at once, r1 reports SETTLED.
        manager.leave("r1", "clear")
        assert _wait(lambda: shows("r2", pred="r0", convoy="main"), 10.0)
        assert manager.wait_state("r1", {OUT}, timeout_s=25.0), manager.state_of("r1")
        assert manager.topology().columns[0].robots == ("r0", "r2", "r3")

        # join at the tail: r1 follows r3, goes JOINING -> FOLLOWING on its own report.
        manager.join("r1")
        assert _wait(lambda: shows("r1", pred="r3", convoy="main"), 10.0)
        # r1 joins once r3 has passed it; r2 and r3 keep 0.15 m from r1's body on the way (on
        # the world's ground truth r1-r2 and r2-r3 touched here before the guard kept every
        # body apart), which takes them about 30 s.
        assert manager.wait_state("r1", {"FOLLOWING"}, timeout_s=75.0), manager.state_of("r1")

        # split, sent by the CLI over the bus: r3 leads convoy main-2.
        topo = request_and_wait(cli, FLEET, TopologyRequest(op=TopologyOp.SPLIT, robot="r3",
                                                            sender="cli"), timeout_s=5.0)
        assert {c.convoy_id: c.robots for c in topo.columns} == {
            "main": ("r0", "r2"), "main-2": ("r3", "r1")}
        assert _wait(lambda: shows("r3", pred=None, convoy="main-2")
                     and statuses.get("r3").role is Role.LEADER, 10.0)  # type: ignore[union-attr]

        # merge main-2 behind main: r3 follows r2 again. r3 is JOINING until it reports
        # SETTLED, and r1 behind it follows r2 meanwhile; like the join above, the robots keep
        # 0.15 m from every body on the way, which can take them longer than 10 s.
        manager.merge("main-2", behind="main")
        assert _wait(lambda: shows("r3", pred="r2", convoy="main")
                     and shows("r1", pred="r3", convoy="main"), 30.0), (
            f"merge not taken: {_brief(statuses, ('r1', 'r3'))}; "
            f"r3 {manager.state_of('r3')}; logs in {tmp_path / 'logs'}")
        assert manager.topology().columns[0].robots == ("r0", "r2", "r3", "r1")
        versions = [e.version for e in manager.events()]
        assert versions == sorted(versions) and len(set(versions)) == len(versions)
        assert not [c.name for c in group.children if not c.alive]
    finally:
        if manager is not None:
            manager.close()
        group.stop_all(grace_s=5.0)
        for b in (cli, bus):
            if b is not None:
                b.close()


def test_a_leave_and_join_in_secure_mode_backfill_from_history(tmp_path: Path) -> None:
    """Mutual TLS and the ACL on: the leaver's and joiner's SETTLED reports pass on their own
    keys, and the joiner fills its predecessor's history with the ``history`` query."""
    plan = plan_demo(DemoOptions(followers=2, out_dir=tmp_path, fleet=FLEET, delay_s=2.5,
                                 secure=True))
    assert plan.certs_dir is not None
    ids = plan.robot_ids
    group = ProcessGroup(log_dir=tmp_path / "logs")
    bus = None
    manager = None
    statuses = _Statuses()
    try:
        port = int(plan.router_endpoint.rsplit(":", 1)[1])
        group.start("router", python_command("convoy_runtime.cli", "router", "--config",
                                             str(plan.config_files["router"])))
        assert wait_for_port("127.0.0.1", port, timeout_s=15.0)
        bus = ZenohBus(secure_settings(plan.certs_dir, "operator",
                                       ZenohSettings(connect=[plan.router_endpoint])),
                       node_id="topology")
        bus.subscribe(robot_wildcard(FLEET, "status"), RobotStatus, statuses.on_status)
        group.start("world", python_command("convoy_runtime.cli", "world", "--config",
                                            str(plan.config_files["world"])))
        assert _wait(lambda: bool(bus.present(fleet_key(FLEET, "world/alive"), timeout_s=0.5)),
                     30.0), "the world did not come up"
        for rid in reversed(ids):
            group.start(rid, python_command("robots.agent", "--config",
                                            str(plan.config_files[rid])))
        manager = TopologyManager(bus, FLEET, columns={"main": list(ids)}, adopt_s=0.5)
        manager.start()
        assert _wait(lambda: all((st := statuses.get(r)) is not None and st.predecessor == p
                                 for r, p in zip(ids, [None, *ids[:-1]], strict=True)), 40.0), (
            f"robots did not take the topology: {_brief(statuses, tuple(ids))}")
        tail = ids[-1]
        manager.leave(tail, "clear")
        assert manager.wait_state(tail, {OUT}, timeout_s=25.0), manager.state_of(tail)
        log_path = tmp_path / "logs" / f"{tail}.log"
        before = len(log_path.read_text(errors="replace"))
        # Out of the column, the robot follows nobody; joining, it must fetch its predecessor's
        # history (had it not seen the topology without it, it would keep the old stream).
        out_version = manager.topology().version
        assert _wait(lambda: (st := statuses.get(tail)) is not None and st.predecessor is None
                     and st.topology_version >= out_version, 10.0), _brief(statuses, (tail,))
        manager.join(tail)
        assert manager.wait_state(tail, {"FOLLOWING"}, timeout_s=40.0), (
            f"{manager.state_of(tail)}; {_brief(statuses, tuple(ids))}")
        log_text = log_path.read_text(errors="replace")[before:]
        filled = [int(n) for n in re.findall(rf"history of {ids[-2]}: (\d+) samples", log_text)]
        assert filled and max(filled) > 0, (
            f"no history backfill in {tail}'s log after the join: "
            f"{[line for line in log_text.splitlines() if 'history' in line]}")
        assert not [c.name for c in group.children if not c.alive]
    finally:
        if manager is not None:
            manager.close()
        group.stop_all(grace_s=5.0)
        if bus is not None:
            bus.close()
