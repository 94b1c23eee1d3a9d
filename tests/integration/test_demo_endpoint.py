"""Watching a demo from a second terminal: the router takes the operator tools' default port
when it is free, the demo's first line names the endpoint, and ``--record`` writes the whole
run into ``run.mcap`` in the output folder."""

from __future__ import annotations

import dataclasses
import json
import re
import socket
from pathlib import Path

import pytest

from convoy_runtime.engine.proc import free_tcp_port, tcp_port_or_free
from convoy_runtime.tools.demo import DemoOptions, endpoint_line
from convoy_runtime.tools.explore import ExploreOptions
from convoy_runtime.tools.launch import Fleet, FleetOptions, plan_fleet
from convoy_runtime.tools.operator import DEFAULT_ENDPOINT
from convoy_runtime.tools.operator.record import read_recording, recording_info
from protocols.keys import robot_key
from tests.operator_run import ROBOTS, shared_live_run


def test_both_demos_ask_for_the_operator_tools_default_port() -> None:
    assert DemoOptions().fleet_options().router_port == 7447
    assert ExploreOptions().fleet_options().router_port == 7447
    assert DEFAULT_ENDPOINT == "tcp/127.0.0.1:7447"


def test_a_demo_starts_the_fleet_it_was_asked_for() -> None:
    chosen = {"followers": 2, "controller": "pure_pursuit", "delay_s": 2.5, "course": "line",
              "fleet": "lab", "k1": 1.5, "k2": 0.5, "seed": 7}
    fleet = DemoOptions(**chosen, secure=True, board="firmware").fleet_options()
    assert {name: getattr(fleet, name) for name in chosen} == chosen
    assert fleet.secure and fleet.world_overrides == {"board": "firmware"}


def test_a_free_preferred_port_is_taken_a_busy_one_is_not(tmp_path: Path) -> None:
    port = free_tcp_port()
    assert tcp_port_or_free(port) == port
    plan = plan_fleet(FleetOptions(followers=1, router_port=port), tmp_path / "free")
    assert plan.router_endpoint == f"tcp/127.0.0.1:{port}"
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        taken = busy.getsockname()[1]
        other = tcp_port_or_free(taken)
        assert other != taken
        plan = plan_fleet(FleetOptions(followers=1, router_port=taken), tmp_path / "busy")
        assert plan.router_port != taken
        assert f"tcp/127.0.0.1:{plan.router_port}" in plan.config_files["world"].read_text()
        # The line names the endpoint and, off the default port, how to connect to it.
        line = endpoint_line(plan)
        assert line.startswith(f"convoy demo: router on {plan.router_endpoint}, fleet 'demo'")
        assert f"convoy status --connect {plan.router_endpoint}" in line


def test_on_the_default_port_the_tools_need_no_option(tmp_path: Path) -> None:
    plan = plan_fleet(FleetOptions(followers=1, fleet="lab"), tmp_path)
    line = endpoint_line(dataclasses.replace(plan, router_endpoint=DEFAULT_ENDPOINT), "x")
    assert line.startswith(f"x: router on {DEFAULT_ENDPOINT}, fleet 'lab'")
    assert "--connect" not in line and "convoy status" in line and "--fleet lab" in line


@pytest.mark.integration
@pytest.mark.timeout(150)
def test_a_second_process_watches_the_demo_at_its_first_line(
        tmp_path_factory: pytest.TempPathFactory) -> None:
    run = shared_live_run(Path(tmp_path_factory.getbasetemp()) / "operator-run")
    assert re.match(r"convoy demo: router on tcp/127\.0\.0\.1:\d+, fleet 'demo'", run.first_line)
    assert run.endpoint == run.config_endpoint
    # convoy record, a separate process, connected to the printed endpoint and recorded the
    # fleet (test_operator_status checks convoy status the same way).
    assert run.record_rc == 0, run.record_stdout
    info = recording_info(run.mcap)
    assert info.fleet == "demo" and info.messages > 0
    assert "convoy/@v1/demo/world/alive" in info.channels


@pytest.mark.integration
@pytest.mark.timeout(150)
def test_demo_record_writes_the_whole_run(tmp_path_factory: pytest.TempPathFactory) -> None:
    run = shared_live_run(Path(tmp_path_factory.getbasetemp()) / "operator-run")
    own = run.out_dir / "run.mcap"
    info = recording_info(own)
    assert info.fleet == "demo"
    keys = set(info.channels)
    for rid in ROBOTS:
        assert {robot_key("demo", rid, s) for s in ("pose", "status")} <= keys
        assert f"convoy/@v1/demo/sim/truth/{rid}" in keys
    # From the start (the world's token appearing first) to the end (every token gone).
    presence = [(m.key, m.payload) for m in read_recording(own)
                if m.encoding == "convoy-presence"]
    assert presence[0] == ("convoy/@v1/demo/world/alive", b"+")
    for rid in ROBOTS:
        key = robot_key("demo", rid, "alive")
        assert presence.index((key, b"+")) < presence.index((key, b"-"))
    # Every ground-truth sample the demo's report is made of is in the recording.
    truth: dict[str, int] = {}
    for m in read_recording(own):
        if m.kind == "truth":
            rid = m.key.rsplit("/", 1)[1]
            truth[rid] = truth.get(rid, 0) + 1
    report = json.loads((run.out_dir / "report.json").read_text())
    for robot in report["robots"]:
        assert truth[robot["id"]] >= robot["samples"] > 0, (robot, truth)
    page = (run.out_dir / "report.html").read_text()
    assert 'href="run.mcap"' in page and 'href="report.json"' in page
    # The same run as a ROS 2 bag, read back by a third-party reader, and linked from the page.
    bag = run.out_dir / "run_bag"
    assert (bag / "metadata.yaml").is_file()
    from rosbags.highlevel import AnyReader

    with AnyReader([bag]) as reader:
        topics = {c.topic for c in reader.connections}
        assert {f"/{rid}/odom" for rid in ROBOTS} <= topics, topics
        assert sum(1 for _ in reader.messages()) > 0
    assert 'href="run_bag"' in page


@pytest.mark.timeout(60)
def test_a_port_taken_after_the_check_is_an_error_not_someone_elses_router(
        tmp_path: Path) -> None:
    plan = plan_fleet(FleetOptions(followers=1, router_port=free_tcp_port()), tmp_path)
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as thief:
        thief.bind(("127.0.0.1", plan.router_port))
        thief.listen()
        fleet = Fleet(plan)
        try:
            with pytest.raises(RuntimeError, match=r"could not listen on tcp/127\.0\.0\.1:\d+: "
                                                   "another process took the port"):
                fleet.start(timeout_s=30)
            assert "world" not in fleet.children
        finally:
            fleet.close()


def test_a_secure_demo_names_its_tls_endpoint(tmp_path: Path) -> None:
    pytest.importorskip("cryptography")
    plan = plan_fleet(FleetOptions(followers=1, secure=True), tmp_path)
    line = endpoint_line(plan)
    assert line.startswith(f"convoy demo: router on tls/127.0.0.1:{plan.router_port} "
                           "(mutual TLS)")
    assert str(tmp_path / "certs") in line
