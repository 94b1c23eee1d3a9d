"""The ``Bus`` interface: typed publish/subscribe, presence, and queries over a transport.

Two implementations share it: :class:`convoy_runtime.engine.bus.zenoh_bus.ZenohBus` (the real one)
and :class:`convoy_runtime.engine.bus.memory.MemoryBus` (in-process, for unit tests). Both go through
the wire codecs, so a unit test on the memory bus exercises the same bytes as a robot.

Rules every implementation keeps:

- A subscriber callback runs on the transport's thread. It must be quick; a consumer that is
  slow (the mapper) reads through :class:`RingChannel` or :class:`LatestChannel` on its own
  thread instead.
- A payload that does not decode is *counted* in :attr:`Bus.stats` (by subject and reason) and
  dropped; an exception raised by a user callback is logged and counted. Neither ever reaches
  the transport's thread.
- Every message published goes out with the envelope stamped: ``session`` (this bus's boot,
  :attr:`Bus.session_id`), ``seq`` (the publisher's own counter) and, when the message names
  none, ``sender`` (the key's robot on a robot's own key, else :attr:`Bus.node_id`).
- Every subscription admits a decoded message only if it passes :class:`SampleGate`: on a
  robot's own key (``protocols.keys.OWN_SUBJECTS``) the claimed ``sender`` must be that robot
  (else counted as ``<subject>:sender``), and a sample older than one already delivered from
  that robot is dropped (counted as ``<subject>:replay``).

Size: The interface, its channels, its statistics and the sample gate stay in one module: the
Zenoh and in-memory buses implement the interface against all of them, and a subscription
applies the gate and the counters on every sample.
"""

from __future__ import annotations

import collections
import functools
import logging
import threading
import time
from abc import ABC, abstractmethod
from collections.abc import Callable, Collection, Iterable
from dataclasses import dataclass, field
from typing import Generic, TypeVar

from protocols.codec import decode, decoder_for, encode, encode_stamped
from protocols.errors import DecodeError, KeySpaceError
from protocols.keys import QoS, owner_of, qos_for
from protocols.keys import parse_key as _parse_key
from protocols.messages import Message

log = logging.getLogger(__name__)

M = TypeVar("M", bound=Message)


@dataclass(frozen=True, slots=True)
class Received(Generic[M]):
    """A decoded message with where and when it arrived (receiver's clocks)."""

    key: str
    msg: M
    recv_ns: int
    """Receiver wall clock at arrival, ``time.time_ns()``."""
    recv_mono_ns: int
    """Receiver monotonic clock at arrival, ``time.monotonic_ns()``; use it for ages."""
    size: int
    """Payload size in bytes."""


# A frozen dataclass's ``__init__`` goes through ``object.__setattr__`` field by field; a
# subscription sets the slots of each ``Received`` through their descriptors instead, in half
# the time. The result is an ordinary ``Received`` (equal, hashable, frozen against later
# assignment).
_new_object = object.__new__
_set_key = Received.__dict__["key"].__set__
_set_msg = Received.__dict__["msg"].__set__
_set_recv_ns = Received.__dict__["recv_ns"].__set__
_set_recv_mono_ns = Received.__dict__["recv_mono_ns"].__set__
_set_size = Received.__dict__["size"].__set__


class Subscription(ABC):
    """Something declared on the bus that must be undeclared: call :meth:`close`."""

    @abstractmethod
    def close(self) -> None:
        """Undeclare; idempotent."""

    def __enter__(self) -> Subscription:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class _Closer(Subscription):
    def __init__(self, undeclare: Callable[[], None]) -> None:
        self._undeclare: Callable[[], None] | None = undeclare
        self._lock = threading.Lock()

    def close(self) -> None:
        with self._lock:
            undeclare, self._undeclare = self._undeclare, None
        if undeclare is not None:
            try:
                undeclare()
            except Exception as exc:  # the session may already be closed
                log.debug("undeclare failed: %s", exc)


def _subject_of(key: str) -> str:
    try:
        return _parse_key(key).subject
    except KeySpaceError:
        return "foreign"


@dataclass
class BusStats:
    """Thread-safe counters of what a bus did: received, published and rejected payloads."""

    received: int = 0
    published: int = 0
    rejected: dict[str, int] = field(default_factory=dict)
    """``"<subject>:<reason>"`` → count, e.g. ``"pose:malformed"``, ``"cmd:callback"``."""
    _lock: threading.Lock = field(default_factory=threading.Lock, repr=False)

    def reject(self, key: str, reason: str) -> None:
        """Count one rejected payload on ``key``."""
        label = f"{_subject_of(key)}:{reason}"
        with self._lock:
            self.rejected[label] = self.rejected.get(label, 0) + 1

    def count_received(self) -> None:
        with self._lock:
            self.received += 1

    def count_published(self) -> None:
        with self._lock:
            self.published += 1

    @property
    def rejected_total(self) -> int:
        """All rejections together."""
        with self._lock:
            return sum(self.rejected.values())

    def snapshot(self) -> dict[str, int]:
        """A copy of the rejection counters."""
        with self._lock:
            return dict(self.rejected)


_KEY_CACHE = 4096
"""Keys whose owner is remembered, and publishers whose last sample a gate remembers."""

_owner = functools.lru_cache(maxsize=_KEY_CACHE)(owner_of)
_SEQ_WRAP = 2**32
_SEQ_HALF = 2**31
"""``seq`` comes after ``last`` on the 32-bit counter that wraps if
``0 < (seq - last) % _SEQ_WRAP < _SEQ_HALF`` (RFC 1982 serial number arithmetic)."""


RESTART_SILENCE_S = 2.0
"""How long a robot's session must have been silent before a *smaller* session of that robot is
taken as a restart: a reboot whose clock came up behind (no RTC, no NTP) rather than an old
boot's samples put again while the robot runs. A robot restarting takes longer than this."""
_RETIRED = 4
"""Earlier sessions remembered per robot key (their samples are replays from then on)."""


@dataclass(slots=True)
class _Seen:
    session: int
    seq: int
    seen_s: float
    retired: tuple[int, ...] = ()


class SampleGate:
    """What a subscriber admits on a robot's own keys: sender binding and replay protection.

    Only a robot's own keys (``protocols.keys.OWN_SUBJECTS``: ``<robot>/pose``, ``status``,
    ...) are checked, where the key names the one publisher; fleet keys and keys addressed to
    a robot pass (their publishers are several nodes on several clocks; the ACL decides who may
    put there).

    - **Sender binding.** The message's ``sender`` must be the key's ``<robot>``: with TLS the
      router's ACL lets only that robot put there, so the key is the authenticated identity and
      a different claim is a forgery (another robot's captured bytes re-put on its own key).
      Reason ``sender``.
    - **Replay.** Per key, the newest (``session``, ``seq``) admitted. The same session with a
      ``seq`` not after the last one is old or repeated; a session the robot already left (it
      restarted since) is an old boot. A new session is a restart and is admitted, starting
      over, if it is larger (a later boot: the session is the robot's wall clock at boot) or if
      the current one has been silent for :data:`RESTART_SILENCE_S` (a boot whose clock came up
      behind). Otherwise it is an old boot's sample put again. Reason ``replay``. Messages with
      session 0 are not stamped (raw bytes from a tool) and are not ordered.

    Thread-safe; at most :data:`_KEY_CACHE` keys are remembered (the oldest is forgotten
    first).

    Args:
        restart_silence_s: see :data:`RESTART_SILENCE_S`.
        clock: monotonic seconds (tests pass their own).
    """

    def __init__(self, *, restart_silence_s: float = RESTART_SILENCE_S,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.restart_silence_s = restart_silence_s
        self._clock = clock
        self._seen: dict[str, _Seen] = {}
        self._lock = threading.Lock()

    def admit(self, key: str, msg: Message) -> str | None:
        """None if ``msg`` on ``key`` is admitted, else the reason it is rejected."""
        owner = _owner(key)
        if owner is None:
            return None
        if msg.sender != owner:
            return "sender"
        session = msg.session
        if session == 0:
            return None
        return self._admit_seq(key, session, msg.seq)

    def _admit_seq(self, key: str, session: int, seq: int) -> str | None:
        """:meth:`admit`'s rules for a sample of its key's owner with a non-zero session."""
        now_s = self._clock()
        with self._lock:
            seen = self._seen.get(key)
            if seen is not None and session == seen.session:
                # The usual sample: the next one of the same boot, unless its seq does not
                # come after the last one's (``_SEQ_HALF``).
                if not 0 < (seq - seen.seq) % _SEQ_WRAP < _SEQ_HALF:
                    return "replay"
            elif seen is None:
                if len(self._seen) >= _KEY_CACHE:
                    del self._seen[next(iter(self._seen))]
                self._seen[key] = _Seen(session, seq, now_s)
                return None
            elif session in seen.retired or (
                    session < seen.session
                    and now_s - seen.seen_s < self.restart_silence_s):
                return "replay"
            else:  # the robot restarted
                seen.retired = (seen.session, *seen.retired)[:_RETIRED]
                seen.session = session
            seen.seq = seq
            seen.seen_s = now_s
        return None

    def admit_on(self, key: str) -> Callable[[Message], str | None]:
        """:meth:`admit` for the samples on ``key``, specialised once (a subscription on one
        key): ``admit_on(key)(msg) == admit(key, msg)``, with the key's owner looked up once
        and the usual sample (the next ``seq`` of the session already seen) decided without
        the general rules, which decide everything else."""
        owner = _owner(key)
        if owner is None:
            return _admit_any
        admit_seq = self._admit_seq
        lock = self._lock
        seen_by_key = self._seen
        clock = self._clock

        def admit_on_key(msg: Message) -> str | None:
            if msg.sender != owner:
                return "sender"
            session = msg.session
            if session == 0:
                return None
            seq = msg.seq
            with lock:
                seen = seen_by_key.get(key)
                if (seen is not None and session == seen.session
                        and 0 < (seq - seen.seq) % _SEQ_WRAP < _SEQ_HALF):
                    seen.seq = seq
                    seen.seen_s = clock()
                    return None
            return admit_seq(key, session, seq)

        return admit_on_key


def _admit_any(_msg: Message) -> None:
    """The gate of a key no single robot owns: everything passes."""
    return None


class LatestChannel(Generic[M]):
    """Keeps only the newest message per key; readers never block the transport.

    Use it for control inputs where only the latest value matters (a predecessor's pose, the
    topology). :meth:`wait` lets a worker thread sleep until something new arrives.
    """

    def __init__(self) -> None:
        self._latest: dict[str, Received[M]] = {}
        self._cond = threading.Condition()
        self._version = 0
        self.subscription: Subscription | None = None

    def push(self, item: Received[M]) -> None:
        """Store ``item`` as the latest of its key (called from the transport thread)."""
        with self._cond:
            self._latest[item.key] = item
            self._version += 1
            self._cond.notify_all()

    def get(self, key: str | None = None) -> Received[M] | None:
        """The latest message on ``key`` (or on any key, newest first, if ``key`` is None)."""
        with self._cond:
            if key is not None:
                return self._latest.get(key)
            if not self._latest:
                return None
            return max(self._latest.values(), key=lambda r: r.recv_mono_ns)

    def items(self) -> dict[str, Received[M]]:
        """A copy of the latest message of every key seen."""
        with self._cond:
            return dict(self._latest)

    def wait(self, timeout_s: float, *, since: int | None = None) -> int:
        """Block until a message newer than version ``since`` arrives or ``timeout_s`` passes.

        Returns the current version number (pass it back as ``since``).
        """
        deadline = time.monotonic() + timeout_s
        with self._cond:
            start = self._version if since is None else since
            while self._version == start:
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    break
                self._cond.wait(remaining)
            return self._version

    def close(self) -> None:
        """Undeclare the underlying subscription."""
        if self.subscription is not None:
            self.subscription.close()


class RingChannel(Generic[M]):
    """A bounded FIFO: when full, the *oldest* message is dropped (and counted).

    For slow consumers such as the mapper: it reads on a worker thread with :meth:`recv`, and
    if it falls behind it skips old data instead of queueing without bound.
    """

    def __init__(self, capacity: int) -> None:
        if capacity < 1:
            raise ValueError("capacity must be >= 1")
        self._items: collections.deque[Received[M]] = collections.deque(maxlen=capacity)
        self._cond = threading.Condition()
        self.dropped = 0
        self.subscription: Subscription | None = None

    def push(self, item: Received[M]) -> None:
        """Append ``item``, dropping the oldest if full (called from the transport thread)."""
        with self._cond:
            if len(self._items) == self._items.maxlen:
                self.dropped += 1
            self._items.append(item)
            self._cond.notify()

    def recv(self, timeout_s: float) -> Received[M] | None:
        """The oldest queued message, waiting up to ``timeout_s``; ``None`` on timeout."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while not self._items:
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    return None
                self._cond.wait(remaining)
            return self._items.popleft()

    def drain(self) -> list[Received[M]]:
        """Everything queued, oldest first, without waiting."""
        with self._cond:
            items = list(self._items)
            self._items.clear()
            return items

    def __len__(self) -> int:
        with self._cond:
            return len(self._items)

    def close(self) -> None:
        """Undeclare the underlying subscription."""
        if self.subscription is not None:
            self.subscription.close()


PresenceCallback = Callable[[str, bool], None]
"""Called with (token key, alive) when a liveliness token appears (True) or goes (False)."""

QueryHandler = Callable[[str, dict[str, str]], Iterable[tuple[str, Message]]]
"""Answers a query: (queried key expression, selector parameters) → (key, message) replies."""


class Publisher:
    """A declared publisher for one key with its QoS and its own sequence counter."""

    def __init__(self, bus: Bus, key: str, qos: QoS) -> None:
        self.key = key
        self.qos = qos
        self._bus = bus
        self._seq = 0
        self._lock = threading.Lock()

    def next_seq(self) -> int:
        """The next sequence number of this publisher (wraps at 2**32)."""
        with self._lock:
            seq = self._seq
            self._seq = (seq + 1) % _SEQ_WRAP
            return seq

    def stamp(self, msg: Message) -> Message:
        """``msg`` with the envelope this publisher sends: the bus's ``session``, the next
        ``seq`` and, when ``msg`` names none, the ``sender`` (see the module docstring).

        :meth:`put` sends the encoding of this copy without making it (:meth:`payload`).
        """
        return msg.model_copy(update={
            "session": self._bus.session_id,
            "seq": self.next_seq(),
            "sender": msg.sender or self._default_sender,
        })

    def payload(self, msg: Message) -> bytes:
        """The bytes :meth:`put` sends for ``msg``: ``encode(self.stamp(msg))``, built without
        the copy (:func:`protocols.codec.encode_stamped`); takes the next ``seq``."""
        with self._lock:  # ``next_seq()``, without its frame: this runs for every message
            seq = self._seq
            self._seq = (seq + 1) % _SEQ_WRAP
        return encode_stamped(msg, session=self._bus.session_id, seq=seq,
                              sender=msg.sender or self._default_sender)

    @functools.cached_property
    def _default_sender(self) -> str:
        return _owner(self.key) or self._bus.node_id

    def put(self, msg: Message) -> None:
        """Stamp, encode and send ``msg``."""
        self._send(self.payload(msg))
        self._bus.stats.count_published()

    def _send(self, payload: bytes) -> None:
        self._bus._put(self.key, payload, self.qos)


class Bus(ABC):
    """Typed publish/subscribe, presence and queries for one node.

    Args:
        node_id: the name this node uses as ``sender`` in the messages it publishes.
    """

    def __init__(self, node_id: str) -> None:
        self.node_id = node_id
        self.session_id = time.time_ns()
        """This bus's boot, stamped on every message it publishes (its wall clock at start,
        so a later boot of the same node has a larger one)."""
        self.stats = BusStats()
        self._publishers: dict[str, Publisher] = {}
        self._pub_lock = threading.Lock()

    # -- transport primitives, implemented per transport --------------------------------------

    @abstractmethod
    def _put(self, key: str, payload: bytes, qos: QoS) -> None: ...

    @abstractmethod
    def _subscribe_raw(self, key_expr: str, callback: Callable[[str, bytes], None]) -> Subscription:
        """Deliver (key, payload bytes) of every sample matching ``key_expr``."""

    def subscribe_raw(self, key_expr: str, callback: Callable[[str, bytes], None]) -> Subscription:
        """Deliver (key, payload bytes) of every sample matching ``key_expr``, undecoded.

        For tools that handle every payload kind (recording, bridging); nodes use
        :meth:`subscribe`. The callback runs on the transport thread and must not raise.
        """
        return self._subscribe_raw(key_expr, callback)

    @abstractmethod
    def declare_token(self, key: str) -> Subscription:
        """Declare a liveliness token (presence) on ``key``; close it to leave."""

    @abstractmethod
    def watch_presence(
        self, key_expr: str, callback: PresenceCallback, *, history: bool = True
    ) -> Subscription:
        """Call ``callback(key, alive)`` as tokens matching ``key_expr`` appear and go.

        With ``history`` the tokens already present are reported at once.
        """

    @abstractmethod
    def present(self, key_expr: str, *, timeout_s: float = 1.0) -> list[str]:
        """The keys of the liveliness tokens matching ``key_expr`` present now."""

    @abstractmethod
    def _serve_raw(
        self, key_expr: str, handler: Callable[[str, dict[str, str]], Iterable[tuple[str, bytes]]]
    ) -> Subscription: ...

    @abstractmethod
    def _query_raw(self, selector: str, timeout_s: float) -> list[tuple[str, bytes]]: ...

    @abstractmethod
    def close(self) -> None:
        """Close the session and everything declared on it."""

    # -- typed API, shared ----------------------------------------------------------------------

    def publisher(self, key: str, qos: QoS | None = None) -> Publisher:
        """The publisher for ``key`` (declared once), with the spec's QoS unless given."""
        with self._pub_lock:
            pub = self._publishers.get(key)
            if pub is None:
                pub = self._declare_publisher(key, qos or qos_for(key))
                self._publishers[key] = pub
            return pub

    def _declare_publisher(self, key: str, qos: QoS) -> Publisher:
        return Publisher(self, key, qos)

    def publish(self, key: str, msg: Message) -> None:
        """Encode and publish ``msg`` on ``key`` with the spec's QoS."""
        self.publisher(key).put(msg)

    def subscribe(
        self,
        key_expr: str,
        msg_type: type[M],
        callback: Callable[[Received[M]], None],
        *,
        on_reject: Callable[[str, DecodeError], None] | None = None,
        skip_keys: Collection[str] = (),
    ) -> Subscription:
        """Call ``callback`` with every message of type ``msg_type`` matching ``key_expr``.

        Samples on one of ``skip_keys`` are dropped before they are decoded (a robot's own
        key under a fleet-wide wildcard); they are not counted anywhere.

        Payloads that fail to decode are counted in :attr:`stats` (and passed to
        ``on_reject``); they never raise into the transport. Messages the subscription's
        :class:`SampleGate` refuses (a forged sender, a replayed sample) are counted and
        dropped the same way (reasons ``sender`` and ``replay``).
        """

        # Everything the happy path touches is bound once here: this closure runs for every
        # sample on the transport's thread, where each lookup and call adds latency.
        stats = self.stats
        count_lock = stats._lock
        decode_payload = decoder_for(msg_type)
        time_ns = time.time_ns
        monotonic_ns = time.monotonic_ns
        gate = SampleGate()
        admit = gate.admit
        # A key expression without wildcards names one key, on which every sample comes.
        one_key = None if "*" in key_expr or "$" in key_expr else key_expr
        admit_one = gate.admit_on(key_expr) if one_key is not None else _admit_any

        def reject(key: str, size: int, exc: DecodeError) -> None:
            stats.reject(key, exc.reason)
            log.debug("rejected %d bytes on %s: %s", size, key, exc)
            if on_reject is not None:
                try:
                    on_reject(key, exc)
                except Exception:
                    log.exception("on_reject callback failed for %s", key)

        skipped = frozenset(skip_keys)

        def deliver(key: str, payload: bytes) -> None:
            if key in skipped:
                return
            recv_ns = time_ns()
            mono_ns = monotonic_ns()
            try:
                msg = decode_payload(payload)
            except DecodeError as exc:
                reject(key, len(payload), exc)
                return
            refused = admit_one(msg) if key == one_key else admit(key, msg)
            if refused is not None:
                reject(key, len(payload), DecodeError(
                    f"{msg.KIND} from {msg.sender!r} (session {msg.session}, seq {msg.seq}) "
                    f"refused: {refused}", reason=refused))
                return
            with count_lock:
                stats.received += 1
            # ``Received(key, msg, recv_ns, mono_ns, len(payload))``, through its slots.
            item: Received[M] = _new_object(Received)
            _set_key(item, key)
            _set_msg(item, msg)
            _set_recv_ns(item, recv_ns)
            _set_recv_mono_ns(item, mono_ns)
            _set_size(item, len(payload))
            try:
                callback(item)
            except Exception:
                stats.reject(key, "callback")
                log.exception("subscriber callback failed for %s", key)

        return self._subscribe_raw(key_expr, deliver)

    def subscribe_latest(self, key_expr: str, msg_type: type[M]) -> LatestChannel[M]:
        """A :class:`LatestChannel` fed by a subscription on ``key_expr``."""
        channel: LatestChannel[M] = LatestChannel()
        channel.subscription = self.subscribe(key_expr, msg_type, channel.push)
        return channel

    def subscribe_ring(self, key_expr: str, msg_type: type[M], capacity: int) -> RingChannel[M]:
        """A :class:`RingChannel` of ``capacity`` fed by a subscription on ``key_expr``."""
        channel: RingChannel[M] = RingChannel(capacity)
        channel.subscription = self.subscribe(key_expr, msg_type, channel.push)
        return channel

    def serve(
        self, key_expr: str, handler: Callable[[str, dict[str, str]], Iterable[tuple[str, Message]]]
    ) -> Subscription:
        """Answer queries on ``key_expr``: ``handler(key_expr, params)`` yields (key, message).

        An exception in the handler is logged and the query gets no reply (it times out at the
        querier), rather than breaking the queryable.
        """

        def raw(query_key: str, params: dict[str, str]) -> list[tuple[str, bytes]]:
            try:
                return [(k, encode(m if m.sender else m.model_copy(
                    update={"sender": _owner(k) or self.node_id})))
                        for k, m in handler(query_key, params)]
            except Exception:
                log.exception("query handler failed for %s", query_key)
                return []

        return self._serve_raw(key_expr, raw)

    def query(self, selector: str, msg_type: type[M], *, timeout_s: float = 1.0) -> list[M]:
        """Ask the queryables matching ``selector`` (``key?param=value;...``) and decode replies.

        Replies that do not decode, or whose ``sender`` is not the robot owning the reply's
        key (a robot's own key, see :class:`SampleGate`), are counted and skipped.
        """
        out: list[M] = []
        for key, payload in self._query_raw(selector, timeout_s):
            try:
                msg = decode(payload, msg_type)
            except DecodeError as exc:
                self.stats.reject(key, exc.reason)
                continue
            owner = _owner(key)
            if owner is not None and msg.sender != owner:
                self.stats.reject(key, "sender")
                continue
            out.append(msg)
        return out

    def __enter__(self) -> Bus:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def parse_parameters(text: str) -> dict[str, str]:
    """Parse Zenoh selector parameters ``a=1;b=2`` into a dict (last value wins)."""
    params: dict[str, str] = {}
    for part in text.split(";"):
        if not part:
            continue
        name, _, value = part.partition("=")
        params[name] = value
    return params
