"""A publisher's stamped payload is the encoding of the stamped copy, byte for byte, without
the copy (``protocols.codec.encode_stamped``, ``Publisher.payload``)."""

from __future__ import annotations

import json

import pytest
from hypothesis import given
from hypothesis import strategies as st

from convoy_runtime.engine.bus import MemoryBus, MemoryNetwork
from convoy_runtime.tools.bench.bus import sample_messages
from protocols import keys
from protocols import messages as m
from protocols.codec import decode, encode, encode_stamped
from tests.protocols.test_messages import STRATEGIES

pytestmark = pytest.mark.timeout(120)

SESSIONS = st.integers(0, 2**64 - 1)
SEQS = st.integers(0, 2**32 - 1)
# Any text, the characters JSON escapes among them (a stamped sender is not validated: the
# receivers check it).
SENDERS = st.text(max_size=70) | st.sampled_from(["", "r1", 'a"b', "back\\slash", "x" * 64,
                                                   "seq", ',"seq":1', "tab\t", "é"])


SAMPLES = sample_messages()


def _copied(msg: m.Message, session: int, seq: int, sender: str) -> bytes:
    return encode(msg.model_copy(update={"session": session, "seq": seq, "sender": sender}))


@pytest.mark.parametrize("msg_type", m.MESSAGE_TYPES, ids=lambda t: t.KIND)
@given(data=st.data(), session=SESSIONS, seq=SEQS, sender=SENDERS)
def test_the_stamped_bytes_are_those_of_the_stamped_copy(
        msg_type: type[m.Message], data: st.DataObject, session: int, seq: int,
        sender: str) -> None:
    msg = data.draw(STRATEGIES[msg_type])
    assert encode_stamped(msg, session=session, seq=seq, sender=sender) == _copied(
        msg, session, seq, sender)


@pytest.mark.parametrize("kind", sorted(SAMPLES))
@pytest.mark.parametrize(("session", "seq"), [(0, 0), (1, 1), (2**64 - 1, 2**32 - 1),
                                              (1_797_000_000_000_000_000, 123456)])
def test_the_bench_messages_stamped_at_the_edges(kind: str, session: int, seq: int) -> None:
    msg = SAMPLES[kind]
    for sender in ("", "r1", "x" * 64, 'q"uote', "r1\\"):
        assert encode_stamped(msg, session=session, seq=seq, sender=sender) == _copied(
            msg, session, seq, sender)


@pytest.mark.parametrize("msg_type", [t for t in m.MESSAGE_TYPES if t.ENCODING == "json"],
                         ids=lambda t: t.KIND)
@given(data=st.data())
def test_json_encoding_is_the_models_own_json(msg_type: type[m.Message],
                                              data: st.DataObject) -> None:
    msg = data.draw(STRATEGIES[msg_type])
    assert encode(msg) == msg.model_dump_json().encode()


@pytest.mark.filterwarnings("ignore::UserWarning")  # the serializer's, on the odd values
def test_an_unvalidated_envelope_is_encoded_as_the_copy_would_be() -> None:
    """Values a validated model cannot hold (a bool seq, a float session) take the copy's
    path, so the bytes still say what the serializer says."""
    base = SAMPLES["pose"]
    odd = base.model_copy(update={"seq": True, "session": 2.5})
    odder = base.model_copy(update={"seq": 'x,"session":1', "session": "a,b",
                                    "stamp_ns": 'y,"seq":2', "sender": 'z,"'})
    for msg in (base, odd, odder):
        for seq, session in ((True, 1), (3, 2.5), (3, 1)):
            assert encode_stamped(msg, session=session, seq=seq, sender="r1") == _copied(
                msg, session, seq, "r1")  # type: ignore[arg-type]


def test_no_copy_is_made_for_a_plain_sender(monkeypatch: pytest.MonkeyPatch) -> None:
    def no_copy(self: m.Message, **_: object) -> m.Message:
        raise AssertionError("model_copy called on the publish path")

    expected = {kind: _copied(msg, 7, 9, "r2") for kind, msg in SAMPLES.items()}
    monkeypatch.setattr(m.Message, "model_copy", no_copy)
    for kind, msg in SAMPLES.items():
        assert encode_stamped(msg, session=7, seq=9, sender="r2") == expected[kind], kind


def test_a_publisher_sends_the_encoding_of_its_stamp(monkeypatch: pytest.MonkeyPatch) -> None:
    network = MemoryNetwork()
    pub_bus, sub_bus = MemoryBus("node-a", network), MemoryBus("node-b", network)
    key = keys.robot_key("unit", "r1", "pose")
    got: list[bytes] = []
    sub_bus.subscribe_raw(key, lambda _key, payload: got.append(payload))
    publisher = pub_bus.publisher(key)
    msgs = [m.PoseEstimate(pose=m.Pose2D(x_m=0.1 * i), sender="r1" if i % 2 else "")
            for i in range(4)]
    # The same publisher's stamp() of each message, in order, is what goes out.
    reference = MemoryBus("node-a", MemoryNetwork())
    reference.session_id = pub_bus.session_id
    expected = [encode(reference.publisher(key).stamp(msg)) for msg in msgs]

    def no_copy(self: m.Message, **_: object) -> m.Message:
        raise AssertionError("model_copy called on the publish path")

    monkeypatch.setattr(m.Message, "model_copy", no_copy)
    for msg in msgs:
        publisher.put(msg)
    monkeypatch.undo()
    assert got == expected
    decoded = [decode(payload, m.PoseEstimate) for payload in got]
    assert [d.seq for d in decoded] == [0, 1, 2, 3]
    assert {d.session for d in decoded} == {pub_bus.session_id}
    # An empty sender on a robot's own key is the key's robot.
    assert {d.sender for d in decoded} == {"r1"}
    assert json.loads(got[0])["sender"] == "r1"
