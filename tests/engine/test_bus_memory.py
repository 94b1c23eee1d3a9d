"""MemoryBus: the Bus interface without a network (and the channel classes it feeds)."""

from __future__ import annotations

import threading
import time

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from convoy_runtime.engine.bus import (
    LatestChannel,
    MemoryBus,
    MemoryNetwork,
    Received,
    RingChannel,
    SampleGate,
)
from convoy_runtime.engine.bus.base import parse_parameters
from protocols import keys
from protocols.codec import encode
from protocols.errors import DecodeError
from protocols.messages import LaserScan, Pose2D, PoseEstimate, VelocityCommand

pytestmark = pytest.mark.timeout(30)

FLEET = "unit"


def pose_key(robot: str) -> str:
    return keys.robot_key(FLEET, robot, "pose")


def pose(x_m: float, *, seq: int = 0, sender: str = "") -> PoseEstimate:
    return PoseEstimate(pose=Pose2D(x_m=x_m), seq=seq, sender=sender)


def received(key: str, msg: PoseEstimate, *, mono_ns: int) -> Received[PoseEstimate]:
    return Received(key=key, msg=msg, recv_ns=mono_ns, recv_mono_ns=mono_ns, size=1)


# ------------------------------------------------------------------------------ pub/sub


def test_typed_pub_sub_between_nodes(memory_network: MemoryNetwork) -> None:
    a = MemoryBus("a", memory_network)
    b = MemoryBus("b", memory_network)
    got: list[Received[PoseEstimate]] = []
    b.subscribe(pose_key("r1"), PoseEstimate, got.append)
    sent = pose(1.0, seq=4, sender="r1")
    a.publish(pose_key("r1"), sent)
    assert len(got) == 1
    # The bus stamps the envelope: its boot's session and the publisher's own sequence.
    assert got[0].msg.session == a.session_id and got[0].msg.seq == 0
    assert got[0].msg.model_copy(update={"seq": 4, "session": 0}) == sent
    assert got[0].key == pose_key("r1")
    assert got[0].size == len(encode(got[0].msg))
    assert got[0].recv_mono_ns <= time.monotonic_ns()
    assert (a.stats.published, b.stats.received) == (1, 1)


def test_binary_messages_go_through_the_codec(memory_network: MemoryNetwork) -> None:
    a = MemoryBus("a", memory_network)
    got: list[Received[LaserScan]] = []
    a.subscribe(keys.robot_key(FLEET, "r0", "scan"), LaserScan, got.append)
    a.publish(keys.robot_key(FLEET, "r0", "scan"),
              LaserScan(angle_min_rad=0.0, angle_increment_rad=0.01, ranges_m=(1.23449,)))
    assert got[0].msg.ranges_m == (1.234,)  # millimetres on the wire


def test_wildcards_match_like_zenoh(memory_network: MemoryNetwork) -> None:
    a = MemoryBus("a", memory_network)
    every_pose: list[str] = []
    whole_fleet: list[str] = []
    a.subscribe(keys.robot_wildcard(FLEET, "pose"), PoseEstimate,
                lambda r: every_pose.append(r.key))
    a.subscribe_raw(keys.fleet_wildcard(FLEET), lambda k, _p: whole_fleet.append(k))
    a.publish(pose_key("r1"), pose(0.0))
    a.publish(pose_key("r2"), pose(0.0))
    a.publish(keys.robot_key(FLEET, "r1", "cmd"), VelocityCommand(v_mps=0.1, omega_radps=0.0))
    a.publish(keys.robot_key("elsewhere", "r1", "pose"), pose(0.0))
    assert every_pose == [pose_key("r1"), pose_key("r2")]
    assert whole_fleet == [pose_key("r1"), pose_key("r2"), keys.robot_key(FLEET, "r1", "cmd")]


def test_closed_subscriptions_receive_nothing(memory_network: MemoryNetwork) -> None:
    a = MemoryBus("a", memory_network)
    got: list[Received[PoseEstimate]] = []
    sub = a.subscribe(pose_key("r1"), PoseEstimate, got.append)
    sub.close()
    sub.close()  # idempotent
    a.publish(pose_key("r1"), pose(1.0))
    assert got == []


def test_closing_the_bus_undeclares_everything(memory_network: MemoryNetwork) -> None:
    a = MemoryBus("a", memory_network)
    b = MemoryBus("b", memory_network)
    got: list[Received[PoseEstimate]] = []
    a.subscribe(pose_key("r1"), PoseEstimate, got.append)
    a.declare_token(keys.robot_key(FLEET, "r1", "alive"))
    a.close()
    b.publish(pose_key("r1"), pose(1.0))
    assert got == []
    assert b.present(f"{keys.ROOT}/{FLEET}/**") == []


def test_rejected_payloads_are_counted_by_subject_and_reason(
    memory_network: MemoryNetwork,
) -> None:
    a = MemoryBus("a", memory_network)
    got: list[Received[PoseEstimate]] = []
    rejects: list[tuple[str, str]] = []
    a.subscribe(keys.robot_wildcard(FLEET, "pose"), PoseEstimate, got.append,
                on_reject=lambda key, exc: rejects.append((key, exc.reason)))
    a.put_raw(pose_key("r1"), b"\x00garbage")
    a.put_raw(pose_key("r1"), b'{"pose": {"x_m": "far"}}')
    a.put_raw(pose_key("r2"), b"{")
    doc = encode(pose(1.0)).replace(b'"schema_version":1', b'"schema_version":7')
    a.put_raw(pose_key("r2"), doc)
    assert got == []
    assert a.stats.snapshot() == {"pose:malformed": 2, "pose:invalid": 1, "pose:version": 1}
    assert a.stats.rejected_total == 4
    assert a.stats.received == 0
    assert rejects[0] == (pose_key("r1"), "malformed")
    # The subscription still works.
    a.publish(pose_key("r1"), pose(2.0))
    assert len(got) == 1


def test_skipped_keys_are_dropped_before_decoding(memory_network: MemoryNetwork) -> None:
    a = MemoryBus("a", memory_network)
    got: list[Received[PoseEstimate]] = []
    a.subscribe(keys.robot_wildcard(FLEET, "pose"), PoseEstimate, got.append,
                skip_keys=(pose_key("r1"),))
    a.put_raw(pose_key("r1"), b"\x00garbage")  # never decoded, so never rejected
    a.publish(pose_key("r1"), pose(1.0))
    a.publish(pose_key("r2"), pose(2.0))
    assert [rec.key for rec in got] == [pose_key("r2")]
    assert a.stats.snapshot() == {}
    assert a.stats.received == 1


def test_a_raising_on_reject_callback_is_contained(memory_network: MemoryNetwork) -> None:
    a = MemoryBus("a", memory_network)

    def bad_hook(_key: str, _exc: DecodeError) -> None:
        raise RuntimeError("hook bug")

    a.subscribe(pose_key("r1"), PoseEstimate, lambda _r: None, on_reject=bad_hook)
    a.put_raw(pose_key("r1"), b"junk")
    assert a.stats.snapshot() == {"pose:malformed": 1}


def test_a_raising_callback_is_counted_and_not_propagated(memory_network: MemoryNetwork) -> None:
    a = MemoryBus("a", memory_network)
    b = MemoryBus("b", memory_network)
    healthy: list[Received[PoseEstimate]] = []

    def broken(_item: Received[PoseEstimate]) -> None:
        raise ValueError("consumer bug")

    b.subscribe(pose_key("r1"), PoseEstimate, broken)
    b.subscribe(pose_key("r1"), PoseEstimate, healthy.append)
    a.publish(pose_key("r1"), pose(1.0))  # must not raise in the publisher's thread
    a.publish(pose_key("r1"), pose(2.0))
    assert b.stats.snapshot() == {"pose:callback": 2}
    assert len(healthy) == 2


def test_foreign_keys_are_counted_as_foreign(memory_network: MemoryNetwork) -> None:
    a = MemoryBus("a", memory_network)
    a.subscribe_raw("elsewhere/**", lambda _k, _p: None)
    a.subscribe("elsewhere/**", PoseEstimate, lambda _r: None)
    a.put_raw("elsewhere/thing", b"junk")
    assert a.stats.snapshot() == {"foreign:malformed": 1}


def test_publisher_qos_and_sequence(memory_network: MemoryNetwork) -> None:
    a = MemoryBus("a", memory_network)
    pub = a.publisher(keys.robot_key(FLEET, "r1", "cmd"))
    assert pub is a.publisher(keys.robot_key(FLEET, "r1", "cmd"))
    assert pub.qos == keys.QOS_CONTROL
    assert a.publisher(keys.robot_key(FLEET, "r0", "scan")).qos == keys.QOS_BULK
    assert [pub.next_seq() for _ in range(3)] == [0, 1, 2]
    pub._seq = 2**32 - 1
    assert [pub.next_seq(), pub.next_seq()] == [2**32 - 1, 0]


def test_a_blackholed_network_loses_puts(memory_network: MemoryNetwork) -> None:
    a = MemoryBus("a", memory_network)
    got: list[Received[PoseEstimate]] = []
    a.subscribe(pose_key("r1"), PoseEstimate, got.append)
    memory_network.blackholed = True
    a.publish(pose_key("r1"), pose(1.0))
    memory_network.blackholed = False
    a.publish(pose_key("r1"), pose(2.0))
    assert [r.msg.pose.x_m for r in got] == [2.0]


# ------------------------------------------------------------------------------ channels


def test_latest_channel_keeps_the_newest_per_key(memory_network: MemoryNetwork) -> None:
    a = MemoryBus("a", memory_network)
    channel = a.subscribe_latest(keys.robot_wildcard(FLEET, "pose"), PoseEstimate)
    assert channel.get() is None and channel.get(pose_key("r1")) is None
    a.publish(pose_key("r1"), pose(1.0))
    a.publish(pose_key("r1"), pose(2.0))
    a.publish(pose_key("r2"), pose(3.0))
    latest_r1 = channel.get(pose_key("r1"))
    assert latest_r1 is not None and latest_r1.msg.pose.x_m == 2.0
    newest = channel.get()
    assert newest is not None and newest.key == pose_key("r2")
    assert set(channel.items()) == {pose_key("r1"), pose_key("r2")}
    channel.close()
    a.publish(pose_key("r1"), pose(9.0))
    after = channel.get(pose_key("r1"))
    assert after is not None and after.msg.pose.x_m == 2.0


def test_latest_channel_get_without_key_is_by_arrival_time() -> None:
    channel: LatestChannel[PoseEstimate] = LatestChannel()
    channel.push(received("k/b", pose(1.0), mono_ns=200))
    channel.push(received("k/a", pose(2.0), mono_ns=100))
    newest = channel.get()
    assert newest is not None and newest.key == "k/b"


def test_latest_channel_wait_wakes_on_push_and_times_out() -> None:
    channel: LatestChannel[PoseEstimate] = LatestChannel()
    started = time.monotonic()
    version = channel.wait(0.05)
    assert version == 0 and time.monotonic() - started >= 0.04

    def later() -> None:
        time.sleep(0.05)
        channel.push(received("k/a", pose(1.0), mono_ns=1))

    worker = threading.Thread(target=later)
    worker.start()
    try:
        woke = channel.wait(5.0, since=version)
    finally:
        worker.join(timeout=5.0)
    assert woke == 1
    # Already newer than `since`: returns at once.
    started = time.monotonic()
    assert channel.wait(5.0, since=0) == 1
    assert time.monotonic() - started < 1.0


def test_ring_channel_drops_the_oldest_and_counts(memory_network: MemoryNetwork) -> None:
    a = MemoryBus("a", memory_network)
    ring = a.subscribe_ring(pose_key("r1"), PoseEstimate, capacity=3)
    for i in range(5):
        a.publish(pose_key("r1"), pose(float(i), seq=i))
    assert len(ring) == 3
    assert ring.dropped == 2
    first = ring.recv(timeout_s=0.1)
    assert first is not None and first.msg.seq == 2
    assert [r.msg.seq for r in ring.drain()] == [3, 4]
    assert len(ring) == 0
    ring.close()


def test_ring_channel_recv_times_out_and_wakes() -> None:
    ring: RingChannel[PoseEstimate] = RingChannel(2)
    started = time.monotonic()
    assert ring.recv(timeout_s=0.05) is None
    assert time.monotonic() - started >= 0.04

    def later() -> None:
        time.sleep(0.05)
        ring.push(received("k/a", pose(1.0), mono_ns=1))

    worker = threading.Thread(target=later)
    worker.start()
    try:
        item = ring.recv(timeout_s=5.0)
    finally:
        worker.join(timeout=5.0)
    assert item is not None and item.key == "k/a"


def test_ring_channel_capacity_must_be_positive() -> None:
    with pytest.raises(ValueError):
        RingChannel(0)


# ------------------------------------------------------------------------------ presence


def test_presence_join_and_leave_with_history(memory_network: MemoryNetwork) -> None:
    a = MemoryBus("a", memory_network)
    b = MemoryBus("b", memory_network)
    alive_expr = f"{keys.ROOT}/{FLEET}/*/alive"
    early = a.declare_token(keys.robot_key(FLEET, "r1", "alive"))
    events: list[tuple[str, bool]] = []
    b.watch_presence(alive_expr, lambda k, alive: events.append((k, alive)))
    assert events == [(keys.robot_key(FLEET, "r1", "alive"), True)]  # history
    late = a.declare_token(keys.robot_key(FLEET, "r2", "alive"))
    assert events[-1] == (keys.robot_key(FLEET, "r2", "alive"), True)
    assert b.present(alive_expr) == [keys.robot_key(FLEET, "r1", "alive"),
                                     keys.robot_key(FLEET, "r2", "alive")]
    early.close()
    early.close()  # a second close reports no second leave
    assert events[-1] == (keys.robot_key(FLEET, "r1", "alive"), False)
    assert len(events) == 3
    late.close()
    assert events[-1] == (keys.robot_key(FLEET, "r2", "alive"), False)
    assert b.present(alive_expr) == []


def test_presence_without_history(memory_network: MemoryNetwork) -> None:
    a = MemoryBus("a", memory_network)
    a.declare_token(keys.robot_key(FLEET, "r1", "alive"))
    events: list[tuple[str, bool]] = []
    a.watch_presence(f"{keys.ROOT}/{FLEET}/*/alive", lambda k, v: events.append((k, v)),
                     history=False)
    assert events == []


def test_presence_watchers_only_see_matching_tokens(memory_network: MemoryNetwork) -> None:
    a = MemoryBus("a", memory_network)
    events: list[tuple[str, bool]] = []
    a.watch_presence(keys.robot_key(FLEET, "r1", "alive"), lambda k, v: events.append((k, v)))
    a.declare_token(keys.robot_key(FLEET, "r2", "alive"))
    a.declare_token(keys.fleet_key(FLEET, "offboard/alive"))
    assert events == []


# ------------------------------------------------------------------------------ queries


def test_query_and_serve_with_parameters(memory_network: MemoryNetwork) -> None:
    a = MemoryBus("a", memory_network)
    b = MemoryBus("b", memory_network)
    key = keys.robot_key(FLEET, "r1", "history")
    history = [pose(float(i), seq=i) for i in range(10)]
    calls: list[tuple[str, dict[str, str]]] = []

    def answer(query_key: str, params: dict[str, str]) -> list[tuple[str, PoseEstimate]]:
        calls.append((query_key, params))
        last = int(params.get("last", "10"))
        return [(key, msg) for msg in history[-last:]]

    server = a.serve(key, answer)
    assert [m.seq for m in b.query(f"{key}?last=3;since=5", PoseEstimate)] == [7, 8, 9]
    assert calls == [(key, {"last": "3", "since": "5"})]
    assert len(b.query(keys.robot_wildcard(FLEET, "history"), PoseEstimate)) == 10
    assert b.query(keys.robot_key(FLEET, "r2", "history"), PoseEstimate) == []
    server.close()
    assert b.query(key, PoseEstimate) == []


def test_a_failing_handler_gives_no_replies(memory_network: MemoryNetwork) -> None:
    a = MemoryBus("a", memory_network)
    key = keys.robot_key(FLEET, "r1", "history")

    def broken(_key: str, _params: dict[str, str]) -> list[tuple[str, PoseEstimate]]:
        raise RuntimeError("handler bug")

    a.serve(key, broken)
    assert a.query(key, PoseEstimate) == []


def test_replies_of_the_wrong_type_are_counted(memory_network: MemoryNetwork) -> None:
    a = MemoryBus("a", memory_network)
    key = keys.robot_key(FLEET, "r1", "history")
    a.serve(key, lambda _k, _p: [(key, VelocityCommand(v_mps=0.1, omega_radps=0.0))])
    assert a.query(key, PoseEstimate) == []
    assert a.stats.snapshot() == {"history:invalid": 1}


def test_parse_parameters() -> None:
    assert parse_parameters("") == {}
    assert parse_parameters("a=1;b=two;;c") == {"a": "1", "b": "two", "c": ""}
    assert parse_parameters("a=1;a=2") == {"a": "2"}
    assert parse_parameters("expr=x=y") == {"expr": "x=y"}


# -- sender binding and replay (protocols/README.md) ------------------------------------------


def test_a_sender_that_is_not_the_robot_of_its_own_key_is_rejected(
        memory_network: MemoryNetwork) -> None:
    a = MemoryBus("a", memory_network)
    got: list[Received[PoseEstimate]] = []
    a.subscribe(keys.robot_wildcard(FLEET, "pose"), PoseEstimate, got.append)
    a.publish(pose_key("r1"), pose(1.0, sender="r0"))  # r0's pose re-put on r1's key
    a.put_raw(pose_key("r1"), encode(pose(2.0, sender="")))  # a claim of no one
    a.publish(pose_key("r1"), pose(3.0))  # the bus names the key's robot
    assert [(r.key, r.msg.sender, r.msg.pose.x_m) for r in got] == [(pose_key("r1"), "r1", 3.0)]
    assert a.stats.snapshot() == {"pose:sender": 2}
    # Keys addressed to a robot carry their publisher's name.
    cmds: list[Received[VelocityCommand]] = []
    a.subscribe(keys.robot_key(FLEET, "r1", "cmd"), VelocityCommand, cmds.append)
    a.publish(keys.robot_key(FLEET, "r1", "cmd"), VelocityCommand(v_mps=0.1, omega_radps=0.0))
    assert [r.msg.sender for r in cmds] == ["a"]


def test_old_samples_are_dropped_and_a_restart_is_accepted(memory_network: MemoryNetwork) -> None:
    sub = MemoryBus("sub", memory_network)
    got: list[Received[PoseEstimate]] = []
    sub.subscribe(pose_key("r1"), PoseEstimate, got.append)

    def put(x_m: float, *, session: int, seq: int, sender: str = "r1") -> None:
        sub.put_raw(pose_key("r1"), encode(PoseEstimate(
            pose=Pose2D(x_m=x_m), session=session, seq=seq, sender=sender)))

    put(0.0, session=100, seq=5)
    put(1.0, session=100, seq=5)  # repeated
    put(2.0, session=100, seq=4)  # older
    put(3.0, session=100, seq=6)
    put(4.0, session=99, seq=50)  # an earlier boot
    put(5.0, session=200, seq=0)  # restarted: a later boot starts over
    put(6.0, session=100, seq=7)  # the boot before it is now a replay
    put(7.0, session=200, seq=1)
    assert [r.msg.pose.x_m for r in got] == [0.0, 3.0, 5.0, 7.0]
    assert sub.stats.snapshot() == {"pose:replay": 4}


def test_the_sequence_wraps_without_a_replay() -> None:
    gate = SampleGate()
    key = pose_key("r1")
    for seq in (2**32 - 2, 2**32 - 1, 0, 1):
        assert gate.admit(key, PoseEstimate(pose=Pose2D(), session=1, seq=seq, sender="r1")
                          ) is None, seq
    assert gate.admit(key, PoseEstimate(pose=Pose2D(), session=1, seq=2**32 - 1,
                                        sender="r1")) == "replay"
    # Unstamped messages (session 0) are not ordered.
    for _ in range(2):
        assert gate.admit(key, PoseEstimate(pose=Pose2D(), sender="r1")) is None
    # Fleet keys and keys addressed to a robot have several publishers on several clocks (two
    # operator laptops): they are not ordered, so no estop is ever dropped as a replay.
    for other in (keys.fleet_key(FLEET, "operator"), keys.robot_key(FLEET, "r1", "cmd")):
        for session in (5, 3, 3):
            assert gate.admit(other, VelocityCommand(v_mps=0.0, omega_radps=0.0,
                                                     session=session, sender="operator")) is None


def test_a_robot_rebooting_with_its_clock_behind_is_accepted_after_its_silence() -> None:
    now = [0.0]
    gate = SampleGate(restart_silence_s=2.0, clock=lambda: now[0])
    key = pose_key("r1")

    def admit(session: int, seq: int) -> str | None:
        return gate.admit(key, PoseEstimate(pose=Pose2D(), session=session, seq=seq,
                                            sender="r1"))

    assert admit(1000, 0) is None
    now[0] = 1.0
    assert admit(500, 0) == "replay"  # an old boot's sample while r1 runs
    assert admit(1000, 1) is None
    now[0] = 2.5
    assert admit(500, 0) == "replay"  # 1.5 s of silence: still too short for a reboot
    now[0] = 6.0
    assert admit(700, 0) is None  # silent 5 s, back with its clock behind: a restart
    assert admit(1000, 2) == "replay"  # the boot it left is over
    assert admit(700, 1) is None


_GATE_STEPS = st.lists(st.tuples(
    st.sampled_from(["r1", "r1", "r1", "r2"]),  # the sender: mostly the key's owner
    st.sampled_from([0, 500, 700, 1000, 1000, 1000]),  # the session (0: not stamped)
    st.sampled_from([0, 1, 2, 3, 2**31, 2**32 - 1]),  # the seq, wrapping
    st.sampled_from([0.0, 0.5, 3.0])), max_size=40)  # time passed since the last sample


@given(steps=_GATE_STEPS)
@settings(max_examples=300)
def test_the_gate_of_one_key_decides_as_the_general_gate(
        steps: list[tuple[str, int, int, float]]) -> None:
    """``SampleGate.admit_on(key)`` (a subscription on one key) agrees with ``admit`` on every
    sequence of senders, sessions, seqs and silences: the same verdicts, in the same order."""
    now = [0.0]
    general = SampleGate(restart_silence_s=2.0, clock=lambda: now[0])
    specialised = SampleGate(restart_silence_s=2.0, clock=lambda: now[0])
    key = pose_key("r1")
    admit_one = specialised.admit_on(key)
    for sender, session, seq, silence_s in steps:
        now[0] += silence_s
        msg = PoseEstimate(pose=Pose2D(), session=session, seq=seq, sender=sender)
        assert admit_one(msg) == general.admit(key, msg), (sender, session, seq)


def test_the_gate_of_a_fleet_key_admits_everything() -> None:
    admit = SampleGate().admit_on(keys.fleet_key(FLEET, "operator"))
    for session in (5, 3, 3):
        assert admit(VelocityCommand(v_mps=0.0, omega_radps=0.0, session=session,
                                     sender="anyone")) is None


def test_every_published_message_is_stamped_with_the_bus_session(
        memory_network: MemoryNetwork) -> None:
    a = MemoryBus("a", memory_network)
    got: list[Received[PoseEstimate]] = []
    a.subscribe(pose_key("r1"), PoseEstimate, got.append)
    for _ in range(3):
        a.publish(pose_key("r1"), pose(1.0, seq=77))
    assert [(r.msg.session, r.msg.seq) for r in got] == [(a.session_id, i) for i in range(3)]
    assert MemoryBus("later", memory_network).session_id > a.session_id
