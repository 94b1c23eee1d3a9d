"""Secure mode: certificates, the generated default-deny ACL, and a real mutual-TLS router.

The integration tests share one secure ``convoy router`` subprocess (module scope) whose ACL
lists robots r0 and r1, the offboard service, the operator and the world. Certificates also
exist for r2 (issued, then left out of the ACL: revoked) and ``stranger`` (never listed), and
another CA issued its own r0.
"""

from __future__ import annotations

import json
import stat
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import replace
from pathlib import Path

import pytest
import zenoh
from typer.testing import CliRunner

import convoy_runtime.cli.security  # noqa: F401  (registers `convoy certs` on the app)
from convoy_runtime.cli.main import app
from convoy_runtime.engine.bus.zenoh_bus import ZenohBus
from convoy_runtime.engine.config import AgentSettings, RouterSettings, ZenohSettings, load_settings
from convoy_runtime.engine.errors import BusError
from convoy_runtime.tools.security import (
    CA_CERT_FILE,
    CertRole,
    SecurityError,
    access_table,
    build_acl,
    init_ca,
    issue_cert,
    issue_fleet,
    list_certs,
    publishers_of,
    secure_config_file,
    secure_router_settings,
    secure_settings,
    write_router_config,
    zenoh_table,
)
from protocols.keys import KEYS, OWN_SUBJECTS, ROBOT_SUBJECTS, ROOT, robot_key, robot_wildcard
from protocols.messages import Pose2D, PoseEstimate
from tests.conftest import (
    REPO_ROOT,
    RouterProcess,
    free_port,
    start_process,
    stop_router,
    wait_until,
)

pytestmark = pytest.mark.timeout(90)

FLEET = "sectest"
B = f"{ROOT}/{FLEET}"
ACL_ROBOTS = ("r0", "r1")
REFUSED_CONNECT_MS = 1500
"""How long a node that should be refused tries before giving up."""
DELIVERY_S = 3.0
"""How long a positive check publishes before concluding delivery failed."""
SILENCE_S = 1.0
"""How long a negative check publishes forbidden samples (then a positive control follows)."""

PROBE = b"allowed probe"
FORBIDDEN = b"forbidden"

runner = CliRunner()


# ------------------------------------------------------------------------------------------
# The access-control list, checked with zenoh's own key-expression inclusion
# ------------------------------------------------------------------------------------------


def _rules_of(acl: dict, name: str, *, flow: str, message: str) -> list[str]:
    policy = next(p for p in acl["policies"] if p["id"].endswith(f":{name}"))
    keys: list[str] = []
    for rule in acl["rules"]:
        if rule["id"] in policy["rules"] and flow in rule["flows"] and message in rule["messages"]:
            assert rule["permission"] == "allow"
            keys.extend(rule["key_exprs"])
    return keys


def _allowed(acl: dict, name: str, key: str, *, flow: str = "ingress",
             message: str = "put") -> bool:
    """Whether zenoh would let ``name`` send ``message`` on ``key``: some allow rule's key
    expression must include the message's key expression (default deny)."""
    target = zenoh.KeyExpr(key)
    return any(zenoh.KeyExpr(k).includes(target)
               for k in _rules_of(acl, name, flow=flow, message=message))


@pytest.fixture(scope="module")
def acl() -> dict:
    return build_acl(FLEET, ["r0", "r1", "r2"], world=["world"])


def test_acl_is_default_deny_with_allow_rules_only(acl: dict) -> None:
    assert acl["enabled"] is True
    assert acl["default_permission"] == "deny"
    assert acl["rules"] and all(r["permission"] == "allow" for r in acl["rules"])
    ids = {s["id"] for s in acl["subjects"]}
    assert all(set(p["subjects"]) <= ids for p in acl["policies"])
    rule_ids = {r["id"] for r in acl["rules"]}
    assert all(set(p["rules"]) <= rule_ids for p in acl["policies"])
    assert {s["cert_common_names"][0] for s in acl["subjects"]} == {
        "r0", "r1", "r2", "offboard", "operator", "world"}
    # Every rule key stays inside the fleet: nobody gets "**" or another fleet.
    for rule in acl["rules"]:
        for key in rule["key_exprs"]:
            assert zenoh.KeyExpr(f"{B}/**").includes(zenoh.KeyExpr(key)), key


def test_a_robot_may_publish_exactly_its_own_keys(acl: dict) -> None:
    own = {s for s, spec in ROBOT_SUBJECTS.items() if CertRole.ROBOT in publishers_of(spec)}
    assert own == {"pose", "odom", "scan", "camera", "status", "alive", "history", "settled"}
    # The subjects whose sender the bus binds to the key are exactly the robot's own payloads.
    assert own - {"alive"} == OWN_SUBJECTS
    for subject in ("pose", "odom", "scan", "camera", "status"):
        assert _allowed(acl, "r0", f"{B}/r0/{subject}")
        assert not _allowed(acl, "r0", f"{B}/r1/{subject}")
    assert _allowed(acl, "r0", f"{B}/r0/alive", message="liveliness_token")
    assert not _allowed(acl, "r0", f"{B}/r1/alive", message="liveliness_token")
    assert _allowed(acl, "r0", f"{B}/r0/history", message="declare_queryable")
    assert _allowed(acl, "r0", f"{B}/r0/history", message="reply")
    assert not _allowed(acl, "r0", f"{B}/r1/history", message="reply")


@pytest.mark.parametrize("key", [
    f"{B}/r0/cmd", f"{B}/r1/cmd", f"{B}/*/cmd", f"{B}/r0/correction", f"{B}/*/pose", f"{B}/**",
    f"{B}/operator", f"{B}/topology", f"{B}/goals", f"{B}/plan", f"{B}/map",
    f"{B}/sim/truth/r0", f"{B}/sim/control", "convoy/**", "**", "convoy/@v1/other/r0/pose",
])
def test_a_robot_may_not_publish_commands_or_through_wildcards(acl: dict, key: str) -> None:
    assert not _allowed(acl, "r0", key)


@pytest.mark.parametrize("subject", ["topology/request", "operator", "goals", "topology"])
def test_no_robot_may_put_topology_requests_resume_estop_or_goals(acl: dict,
                                                                   subject: str) -> None:
    for robot in ("r0", "r1", "r2"):
        assert not _allowed(acl, robot, f"{B}/{subject}"), (robot, subject)
    assert _allowed(acl, "operator", f"{B}/{subject}")


def test_publisher_roles_are_read_as_whole_words() -> None:
    spec = replace(KEYS[0], publisher="operator, agents (settled)")
    assert publishers_of(spec) == {CertRole.OPERATOR}
    assert publishers_of(replace(KEYS[0], publisher="leader agent")) == {CertRole.ROBOT}


def test_history_queries_of_every_robot_reach_each_robot(acl: dict) -> None:
    # A query of "*/history" is delivered to r0 only if a rule includes "*/history".
    assert _allowed(acl, "r0", f"{B}/*/history", flow="egress", message="query")
    assert _allowed(acl, "r1", f"{B}/*/history", message="query")
    assert _allowed(acl, "r1", f"{B}/r0/history", flow="egress", message="reply")
    assert not _allowed(acl, "r0", f"{B}/r1/history", message="reply")


def test_only_trusted_identities_publish_control_keys(acl: dict) -> None:
    for key in (f"{B}/r1/cmd", f"{B}/topology", f"{B}/operator", f"{B}/goals"):
        assert _allowed(acl, "operator", key), key
        assert not _allowed(acl, "world", key), key
    for key in (f"{B}/r1/cmd", f"{B}/topology", f"{B}/plan", f"{B}/map", f"{B}/r0/correction"):
        assert _allowed(acl, "offboard", key), key
    assert _allowed(acl, "world", f"{B}/sim/truth/r0")
    assert not _allowed(acl, "operator", f"{B}/sim/truth/r0")
    # Trusted roles are bounded too: no wildcard reaching outside the fleet.
    assert not _allowed(acl, "operator", "**")
    assert not _allowed(acl, "offboard", f"{B}/r0/pose")


def test_a_robot_reads_what_it_needs_and_not_others_commands(acl: dict) -> None:
    for key in (f"{B}/*/pose", f"{B}/r1/pose", f"{B}/*/status", f"{B}/topology",
                f"{B}/operator", f"{B}/plan", f"{B}/r0/cmd", f"{B}/r0/correction"):
        assert _allowed(acl, "r0", key, message="declare_subscriber"), key
        assert _allowed(acl, "r0", key, flow="egress", message="put"), key
    assert _allowed(acl, "r0", f"{B}/r1/history", message="query")
    assert _allowed(acl, "r0", f"{B}/*/alive", message="declare_liveliness_subscriber")
    for key in (f"{B}/r1/cmd", f"{B}/*/cmd", f"{B}/**", "**", f"{B}/goals"):
        assert not _allowed(acl, "r0", key, message="declare_subscriber"), key
        assert not _allowed(acl, "r0", key, flow="egress", message="put"), key


def test_the_docs_access_table_is_the_generated_acl() -> None:
    doc = (REPO_ROOT / "docs" / "security.md").read_text(encoding="utf-8")
    block = doc.split("<!-- acl-table")[1].split("<!-- /acl-table -->")[0]
    rows = [tuple(c.strip().strip("`") for c in line.strip("|").split("|"))
            for line in block.splitlines()[3:] if line.startswith("|")]
    assert rows == access_table()
    assert len(rows) == len(KEYS)
    # The table is read back from the ACL, so it shows the fix of issue 14 finding 1.
    table = {key: put for key, put, _sub, _query in rows}
    for key in ("topology/request", "operator", "goals"):
        assert "robot" not in table[key], (key, table[key])


def test_every_key_of_the_table_has_a_publisher_role() -> None:
    for spec in KEYS:
        assert publishers_of(spec), spec.subject


def test_a_key_whose_publisher_names_no_role_is_an_error() -> None:
    spec = replace(KEYS[0], publisher="someone new")
    with pytest.raises(SecurityError, match="names no known role"):
        publishers_of(spec)


def test_sim_keys_get_rules_only_with_a_world(acl: dict) -> None:
    real = build_acl(FLEET, ["r0"])
    assert not any("sim/" in k for r in real["rules"] for k in r["key_exprs"])
    assert any("sim/" in k for r in acl["rules"] for k in r["key_exprs"])


@pytest.mark.parametrize("robots, kwargs, match", [
    ([], {}, "at least one robot"),
    (["r0", "r0"], {}, "listed twice"),
    (["r0"], {"operators": ["r0"]}, "listed twice"),
    (["operator"], {"operators": ["laptop"]}, "reserved"),
    (["r*"], {}, "invalid robot id"),
])
def test_bad_acl_inputs_are_refused(robots: list[str], kwargs: dict, match: str) -> None:
    with pytest.raises(SecurityError, match=match):
        build_acl(FLEET, robots, **kwargs)


# ------------------------------------------------------------------------------------------
# Certificates
# ------------------------------------------------------------------------------------------


def test_certificates_have_the_node_name_as_cn_and_private_keys(tmp_path: Path) -> None:
    init_ca(tmp_path, fleet="lab")
    issue_cert(tmp_path, "router", role=CertRole.ROUTER, hosts=["192.168.1.10", "convoy-laptop"])
    robot = issue_cert(tmp_path, "r3", role=CertRole.ROBOT)
    assert stat.S_IMODE(robot.key_file.stat().st_mode) == 0o600
    assert stat.S_IMODE((tmp_path / "ca.key").stat().st_mode) == 0o600
    certs = {c.name: c for c in list_certs(tmp_path)}
    assert certs["convoy lab CA"].is_ca
    assert certs["r3"].role == "robot" and certs["r3"].fleet == "lab"
    assert certs["r3"].signed_by_fleet_ca and not certs["r3"].is_ca
    assert set(certs["router"].hosts) >= {"router", "localhost", "127.0.0.1", "192.168.1.10",
                                          "convoy-laptop"}


def test_certificates_are_not_overwritten_and_names_are_checked(tmp_path: Path) -> None:
    with pytest.raises(SecurityError, match="no fleet CA"):
        issue_cert(tmp_path, "r0", role=CertRole.ROBOT)
    init_ca(tmp_path, fleet="lab")
    with pytest.raises(SecurityError, match="already exists"):
        init_ca(tmp_path, fleet="lab")
    issue_cert(tmp_path, "r0", role=CertRole.ROBOT)
    with pytest.raises(SecurityError, match="already exists"):
        issue_cert(tmp_path, "r0", role=CertRole.ROBOT)
    with pytest.raises(SecurityError, match="reserved"):
        issue_cert(tmp_path, "topology", role=CertRole.ROBOT)
    with pytest.raises(SecurityError, match="invalid"):
        issue_cert(tmp_path, "../evil", role=CertRole.OPERATOR)


def test_a_certificate_from_another_ca_is_flagged(tmp_path: Path) -> None:
    init_ca(tmp_path / "a", fleet="lab")
    init_ca(tmp_path / "b", fleet="lab")
    issue_cert(tmp_path / "b", "r0", role=CertRole.ROBOT)
    (tmp_path / "a" / "r0.pem").write_bytes((tmp_path / "b" / "r0.pem").read_bytes())
    listed = {c.name: c for c in list_certs(tmp_path / "a")}
    assert listed["r0"].signed_by_fleet_ca is False


def test_secure_settings_switch_to_tls_with_the_node_files(tmp_path: Path) -> None:
    issue_fleet(tmp_path, fleet=FLEET, robots=["r0"])
    base = ZenohSettings(connect=["tcp/127.0.0.1:7447"])
    s = secure_settings(tmp_path, "r0", base)
    assert s.connect == ["tls/127.0.0.1:7447"]
    assert s.tls.enabled and s.tls.verify_name_on_connect
    assert s.tls.cert_file == (tmp_path / "r0.pem").resolve()
    assert s.tls.ca_file == (tmp_path / CA_CERT_FILE).resolve()
    table = zenoh_table(s)
    assert table["tls"]["enabled"] is True and table["connect"] == ["tls/127.0.0.1:7447"]
    with pytest.raises(SecurityError, match="missing"):
        secure_settings(tmp_path, "r9", base)
    with pytest.raises(SecurityError, match="TLS"):
        secure_settings(tmp_path, "r0", ZenohSettings(connect=["udp/127.0.0.1:7447"]))


def test_secure_router_config_round_trips_through_toml(tmp_path: Path) -> None:
    issue_fleet(tmp_path, fleet=FLEET, robots=["r0"])
    settings = secure_router_settings(tmp_path, FLEET, ["r0"], ["tcp/127.0.0.1:7447"])
    path = write_router_config(settings, tmp_path / "router.toml")
    loaded = load_settings(RouterSettings, path)
    assert loaded.zenoh.listen == ["tls/127.0.0.1:7447"]
    assert loaded.zenoh.tls.enabled
    assert loaded.zenoh.access_control_file is not None
    acl = json.loads(loaded.zenoh.access_control_file.read_text())
    assert acl["default_permission"] == "deny"


def test_secure_config_file_rewrites_only_the_zenoh_section(tmp_path: Path) -> None:
    issue_fleet(tmp_path, fleet=FLEET, robots=["r1"])
    path = tmp_path / "r1.toml"
    path.write_text('fleet = "sectest"\nrobot_id = "r1"\n\n[zenoh]\n'
                    'connect = ["tcp/127.0.0.1:7447"]\n\n[control]\ndelay_s = 2.5\n')
    secure_config_file(path, tmp_path, "r1")
    loaded = load_settings(AgentSettings, path)
    assert loaded.zenoh.connect == ["tls/127.0.0.1:7447"]
    assert loaded.zenoh.tls.enabled and loaded.zenoh.tls.key_file == (tmp_path / "r1.key").resolve()
    assert loaded.control.delay_s == 2.5 and loaded.robot_id == "r1"


def test_cli_init_issue_acl_list(tmp_path: Path) -> None:
    d = str(tmp_path / "certs")
    assert runner.invoke(app, ["certs", "init", "--dir", d, "--fleet", "lab"]).exit_code == 0
    for args in (["r0"], ["r1"], ["laptop", "--role", "operator"],
                 ["router", "--role", "router", "--host", "10.0.0.5"]):
        result = runner.invoke(app, ["certs", "issue", *args, "--dir", d])
        assert result.exit_code == 0, result.output
    again = runner.invoke(app, ["certs", "issue", "r0", "--dir", d])
    assert again.exit_code == 2
    bad_role = runner.invoke(app, ["certs", "issue", "x", "--role", "admin", "--dir", d])
    assert bad_role.exit_code == 2
    out = tmp_path / "acl.json"
    result = runner.invoke(app, ["certs", "acl", "--fleet", "lab", "--robots", "r0,r1",
                                 "--operators", "laptop", "--out", str(out)])
    assert result.exit_code == 0, result.output
    names = {s["cert_common_names"][0] for s in json.loads(out.read_text())["subjects"]}
    assert names == {"r0", "r1", "laptop", "offboard"}
    listed = runner.invoke(app, ["certs", "list", "--dir", d, "--json"])
    assert listed.exit_code == 0, listed.output
    rows = {r["name"]: r for r in json.loads(listed.output)}
    assert rows["laptop"]["role"] == "operator" and rows["router"]["signed_by_fleet_ca"]


# ------------------------------------------------------------------------------------------
# A real secure router
# ------------------------------------------------------------------------------------------


class SecureFleet:
    """A secure router subprocess and the certificates of everyone who may or may not use it."""

    def __init__(self, certs: Path, other_ca: Path, router: RouterProcess) -> None:
        self.certs = certs
        self.other_ca = other_ca
        self.router = router
        self.endpoint = router.endpoint

    def settings(self, node: str, *, certs: Path | None = None,
                 connect_timeout_ms: int = 5000) -> ZenohSettings:
        base = ZenohSettings(connect=[self.endpoint], connect_timeout_ms=connect_timeout_ms,
                             exit_on_connect_failure=True)
        return secure_settings(certs or self.certs, node, base)

    def bus(self, node: str) -> ZenohBus:
        return ZenohBus(self.settings(node), node_id=node)


def _start_secure_router(tmp: Path, certs: Path) -> RouterProcess:
    for attempt in range(3):
        port = free_port()
        settings = secure_router_settings(certs, FLEET, list(ACL_ROBOTS),
                                          [f"tcp/127.0.0.1:{port}"], world=["world"])
        config = write_router_config(settings, tmp / f"router-{attempt}.toml")
        log_path = tmp / f"router-{port}.log"
        popen = start_process(
            [sys.executable, "-m", "convoy_runtime.cli", "router", "--config", str(config)],
            log_path=log_path)
        proc = RouterProcess(port=port, endpoint=f"tls/127.0.0.1:{port}", popen=popen,
                             log_path=log_path)
        up = wait_until(lambda p=proc: "router listening" in p.log_text()
                        or p.popen.poll() is not None, timeout_s=20.0, poll_s=0.05)
        if up and popen.poll() is None:
            return proc
        stop_router(proc)
    raise RuntimeError(f"secure router did not come up:\n{proc.log_text()}")


@pytest.fixture(scope="module")
def fleet(tmp_path_factory: pytest.TempPathFactory) -> Iterator[SecureFleet]:
    tmp = tmp_path_factory.mktemp("secure")
    certs = tmp / "certs"
    issue_fleet(certs, fleet=FLEET, robots=[*ACL_ROBOTS, "r2"], world=["world"])
    issue_cert(certs, "stranger", role=CertRole.OPERATOR)
    other = tmp / "other-ca"
    init_ca(other, fleet=FLEET)
    issue_cert(other, "r0", role=CertRole.ROBOT)
    router = _start_secure_router(tmp, certs)
    try:
        yield SecureFleet(certs, other, router)
    finally:
        stop_router(router)


class Collector:
    """Samples (key, payload) received by a subscription, with an event on the first one."""

    def __init__(self) -> None:
        self.samples: list[tuple[str, bytes]] = []
        self.lock = threading.Lock()
        self.event = threading.Event()
        self.handle: object = None

    def __call__(self, sample: zenoh.Sample) -> None:
        with self.lock:
            self.samples.append((str(sample.key_expr), sample.payload.to_bytes()))
        self.event.set()

    def seen(self) -> set[str]:
        """The keys received."""
        with self.lock:
            return {key for key, _ in self.samples}

    def payloads(self) -> set[bytes]:
        """The payloads received."""
        with self.lock:
            return {payload for _, payload in self.samples}


def _subscribe(bus: ZenohBus, key_expr: str) -> Collector:
    # A raw zenoh subscriber: it counts every sample that arrives, whatever its payload (the
    # bus's typed subscribers would drop the probes as undecodable).
    got = Collector()
    got.handle = bus.session.declare_subscriber(key_expr, got)
    return got


def _put_until(bus: ZenohBus, key: str, done: Callable[[], bool], *, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        bus.put_raw(key, PROBE)
        if done():
            return True
        time.sleep(0.05)
    return done()


def _spray(bus: ZenohBus, keys: list[str], *, duration_s: float) -> None:
    deadline = time.monotonic() + duration_s
    while time.monotonic() < deadline:
        for key in keys:
            bus.put_raw(key, FORBIDDEN)
        time.sleep(0.05)


@pytest.fixture
def operator(fleet: SecureFleet) -> Iterator[ZenohBus]:
    bus = fleet.bus("operator")
    try:
        yield bus
    finally:
        bus.close()


@pytest.fixture
def r0(fleet: SecureFleet) -> Iterator[ZenohBus]:
    bus = fleet.bus("r0")
    try:
        yield bus
    finally:
        bus.close()


@pytest.fixture
def r1(fleet: SecureFleet) -> Iterator[ZenohBus]:
    bus = fleet.bus("r1")
    try:
        yield bus
    finally:
        bus.close()


@pytest.mark.integration
def test_a_valid_robot_publishes_its_pose(operator: ZenohBus, r0: ZenohBus,
                                          r1: ZenohBus) -> None:
    at_operator = _subscribe(operator, f"{B}/**")
    at_follower = _subscribe(r1, f"{B}/*/pose")
    assert _put_until(r0, f"{B}/r0/pose",
                      lambda: at_operator.event.is_set() and at_follower.event.is_set(),
                      timeout_s=DELIVERY_S)
    assert at_operator.seen() == {f"{B}/r0/pose"}
    assert at_follower.seen() == {f"{B}/r0/pose"}


@pytest.mark.integration
def test_typed_publishers_reach_typed_subscribers(operator: ZenohBus, r0: ZenohBus,
                                                  r1: ZenohBus) -> None:
    # The agents' path: declared publishers (write-side filtering needs the router to forward
    # the subscribers' declarations to the robot) and typed, decoding subscribers.
    follower_got = threading.Event()
    operator_got = threading.Event()
    r1.subscribe(robot_key(FLEET, "r0", "pose"), PoseEstimate, lambda _rec: follower_got.set())
    operator.subscribe(robot_wildcard(FLEET, "pose"), PoseEstimate,
                       lambda _rec: operator_got.set())
    msg = PoseEstimate(pose=Pose2D(x_m=1.0, y_m=2.0, yaw_rad=0.5), seq=1, sender="r0")
    deadline = time.monotonic() + DELIVERY_S
    while time.monotonic() < deadline and not (follower_got.is_set() and operator_got.is_set()):
        r0.publish(robot_key(FLEET, "r0", "pose"), msg)
        time.sleep(0.05)
    assert follower_got.is_set() and operator_got.is_set()


@pytest.mark.integration
def test_presence_and_history_work_under_the_acl(r0: ZenohBus, r1: ZenohBus) -> None:
    r0.declare_token(f"{B}/r0/alive")
    queryable = r0.session.declare_queryable(
        f"{B}/r0/history", lambda query: query.reply(f"{B}/r0/history", b"h"))

    def history() -> list[bytes]:
        replies = r1.session.get(f"{B}/r0/history?seconds=5", timeout=0.5)
        return [r.ok.payload.to_bytes() for r in replies if r.ok is not None]

    assert wait_until(lambda: r1.present(f"{B}/*/alive", timeout_s=0.5) == [f"{B}/r0/alive"],
                      timeout_s=DELIVERY_S)
    assert wait_until(lambda: history() == [b"h"], timeout_s=DELIVERY_S)
    queryable.undeclare()


@pytest.mark.integration
def test_a_history_query_of_every_robot_gets_the_owners_reply(r0: ZenohBus, r1: ZenohBus) -> None:
    # ``*/history`` as ``convoy`` tools and a joiner looking for any predecessor ask it.
    sample = PoseEstimate(pose=Pose2D(x_m=1.0), sender="r0")
    server = r0.serve(robot_key(FLEET, "r0", "history"),
                      lambda _key, _params: [(robot_key(FLEET, "r0", "history"), sample)])
    try:
        def replies() -> list[PoseEstimate]:
            return r1.query(robot_wildcard(FLEET, "history") + "?seconds=5", PoseEstimate,
                            timeout_s=0.5)

        assert wait_until(lambda: [m.pose.x_m for m in replies()] == [1.0],
                          timeout_s=DELIVERY_S)
        assert r1.stats.rejected_total == 0
    finally:
        server.close()


def _refused(settings: ZenohSettings) -> bool:
    try:
        bus = ZenohBus(settings, node_id="intruder")
    except BusError:
        return True
    bus.close()
    return False


@pytest.mark.integration
def test_a_node_without_a_certificate_cannot_connect(fleet: SecureFleet) -> None:
    # It trusts the fleet CA (so it would accept the router) but has no certificate to show.
    settings = ZenohSettings(connect=[fleet.endpoint], connect_timeout_ms=REFUSED_CONNECT_MS,
                             exit_on_connect_failure=True,
                             extra={"transport/link/tls/root_ca_certificate":
                                    str(fleet.certs / CA_CERT_FILE)})
    assert _refused(settings)
    plain = ZenohSettings(connect=[fleet.endpoint.replace("tls/", "tcp/")],
                          connect_timeout_ms=REFUSED_CONNECT_MS, exit_on_connect_failure=True)
    assert _refused(plain)


@pytest.mark.integration
def test_a_node_with_a_certificate_from_another_ca_cannot_connect(fleet: SecureFleet) -> None:
    # Its own r0 certificate comes from another CA; it trusts ours, so only the router's check
    # of its certificate can stop it.
    settings = fleet.settings("r0", certs=fleet.other_ca,
                              connect_timeout_ms=REFUSED_CONNECT_MS)
    settings = settings.model_copy(update={"tls": settings.tls.model_copy(
        update={"ca_file": (fleet.certs / CA_CERT_FILE).resolve()})})
    assert _refused(settings)


@pytest.mark.integration
@pytest.mark.parametrize("name", ["stranger", "r2"], ids=["unknown", "revoked"])
def test_a_name_missing_from_the_acl_can_do_nothing(fleet: SecureFleet, operator: ZenohBus,
                                                    r0: ZenohBus, name: str) -> None:
    # Valid certificate of the fleet CA, so TLS succeeds; the ACL has no subject for its CN.
    intruder = fleet.bus(name)
    try:
        at_operator = _subscribe(operator, f"{B}/**")
        intruder_sees = _subscribe(intruder, f"{B}/**")
        _spray(intruder, [f"{B}/{name}/pose", f"{B}/r0/pose", f"{B}/operator", f"{B}/r1/cmd",
                          f"{B}/**", "**"], duration_s=SILENCE_S)
        # Positive control: the operator's subscription works, the intruder's does not.
        assert _put_until(r0, f"{B}/r0/pose", at_operator.event.is_set, timeout_s=DELIVERY_S)
        time.sleep(0.3)
        assert at_operator.seen() == {f"{B}/r0/pose"}
        assert at_operator.payloads() == {PROBE}
        # Zenoh hands a session its own puts locally, without the router; nothing else of
        # the fleet may reach it.
        assert PROBE not in intruder_sees.payloads()
    finally:
        intruder.close()


@pytest.mark.integration
def test_a_robot_cannot_put_on_other_keys_even_through_wildcards(
        operator: ZenohBus, r0: ZenohBus, r1: ZenohBus) -> None:
    at_operator = _subscribe(operator, f"{B}/**")
    at_r1_cmd = _subscribe(r1, f"{B}/r1/cmd")
    at_r1_topology = _subscribe(r1, f"{B}/topology")
    at_r1_operator = _subscribe(r1, f"{B}/operator")
    _spray(r0, [f"{B}/r1/pose", f"{B}/r1/cmd", f"{B}/*/cmd", f"{B}/**", "convoy/**", "**",
                f"{B}/operator", f"{B}/topology", f"{B}/goals", f"{B}/r0/cmd",
                f"{B}/sim/truth/r0"], duration_s=SILENCE_S)
    # Positive control: r0's own pose still arrives, so the subscriber was listening.
    assert _put_until(r0, f"{B}/r0/pose", at_operator.event.is_set, timeout_s=DELIVERY_S)
    time.sleep(0.3)
    assert at_operator.seen() == {f"{B}/r0/pose"}
    assert at_r1_cmd.seen() == set()
    assert at_r1_topology.seen() == set()
    assert at_r1_operator.seen() == set()


@pytest.mark.integration
def test_a_robot_cannot_read_everything(operator: ZenohBus, r0: ZenohBus, r1: ZenohBus) -> None:
    everything = _subscribe(r0, "**")
    fleet_wide = _subscribe(r0, f"{B}/**")
    others_cmd = _subscribe(r0, f"{B}/r1/cmd")
    own_cmd = _subscribe(r0, f"{B}/r0/cmd")
    _spray(operator, [f"{B}/r1/cmd", f"{B}/goals"], duration_s=SILENCE_S)
    assert _put_until(operator, f"{B}/r0/cmd", own_cmd.event.is_set, timeout_s=DELIVERY_S)
    time.sleep(0.3)
    # The session receives only what the ACL lets through to it (its own cmd); a wide local
    # subscriber may see that, never another robot's commands or the goals.
    for sub in (everything, fleet_wide, others_cmd):
        assert sub.seen() <= {f"{B}/r0/cmd"}
        assert FORBIDDEN not in sub.payloads()


@pytest.mark.integration
def test_the_operator_commands_the_fleet(operator: ZenohBus, r0: ZenohBus, r1: ZenohBus) -> None:
    orders = _subscribe(r0, f"{B}/operator")
    topology = _subscribe(r1, f"{B}/topology")
    cmd = _subscribe(r1, f"{B}/r1/cmd")
    assert _put_until(operator, f"{B}/operator", orders.event.is_set, timeout_s=DELIVERY_S)
    assert _put_until(operator, f"{B}/topology", topology.event.is_set, timeout_s=DELIVERY_S)
    assert _put_until(operator, f"{B}/r1/cmd", cmd.event.is_set, timeout_s=DELIVERY_S)
