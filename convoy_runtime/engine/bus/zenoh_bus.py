"""The :class:`Bus` over a real Zenoh session, and the session-config builder."""

from __future__ import annotations

import json
import logging
import re
import threading
import time
from collections.abc import Callable, Iterable
from typing import Any

import zenoh

from convoy_runtime.engine.bus.base import (
    Bus,
    PresenceCallback,
    Publisher,
    Subscription,
    _Closer,
    parse_parameters,
)
from convoy_runtime.engine.config import ZenohSettings
from convoy_runtime.engine.errors import BusError
from protocols.keys import Congestion, QoS, Reliability
from protocols.messages import Message

log = logging.getLogger(__name__)

_RELIABILITY = {
    Reliability.RELIABLE: zenoh.Reliability.RELIABLE,
    Reliability.BEST_EFFORT: zenoh.Reliability.BEST_EFFORT,
}
_CONGESTION = {
    Congestion.DROP: zenoh.CongestionControl.DROP,
    Congestion.BLOCK: zenoh.CongestionControl.BLOCK,
}
_PRIORITY = {
    1: zenoh.Priority.REAL_TIME,
    2: zenoh.Priority.INTERACTIVE_HIGH,
    3: zenoh.Priority.INTERACTIVE_LOW,
    4: zenoh.Priority.DATA_HIGH,
    5: zenoh.Priority.DATA,
    6: zenoh.Priority.DATA_LOW,
    7: zenoh.Priority.BACKGROUND,
}


_ATTEMPT_MS = 2000
"""One attempt of a client waiting for its router (retried while ``connect_timeout_ms`` < 0)."""

_RETRY_MIN_S = 0.25
_RETRY_MAX_S = 2.0
"""Least time between two attempts of a waiting client (doubling from min to max): an attempt
that fails at once (refused, no route) must not turn the wait into a busy loop."""

_STILL_WAITING_S = 60.0
"""A waiting client says it is still waiting this often (the first miss is logged at once)."""

_RUST_LOCATION = re.compile(r"\s*\bat\s+\S+\.rs:\d+\.?")
_NO_ROUTER = re.compile(r"Unable to connect to any of \[(?P<endpoints>[^\]]*)\]"
                        r"(?P<timeout>\. Timeout)?")


def router_absent(exc: BaseException) -> bool:
    """True if a failed ``zenoh.open`` means only that no router answered at the endpoints
    (the one error worth waiting out); any other error (TLS files, shared memory, a bad
    endpoint) is reported as it is."""
    return _NO_ROUTER.search(str(exc)) is not None


def describe_zenoh_error(exc: BaseException | str) -> str:
    """One line for a person: the cause as Zenoh gives it, without Rust source locations.

    ``Unable to connect to any of [Single(tcp/127.0.0.1:1)]. Timeout! at /…/orchestrator.rs:388.``
    becomes ``no router at tcp/127.0.0.1:1 (timed out)``. The full text belongs in the
    debug log.
    """
    text = str(exc)
    match = _NO_ROUTER.search(text)
    if match is not None:
        endpoints = re.findall(r"\(([^()]*)\)", match["endpoints"]) or [match["endpoints"]]
        how = "timed out" if match["timeout"] else "refused or unreachable"
        return f"no router at {', '.join(endpoints)} ({how})"
    text = _RUST_LOCATION.sub("", text)
    text = " ".join(text.split()).replace("[", "").replace("]", "")
    return text.rstrip(" .!") or "unknown Zenoh error"


def build_zenoh_config(settings: ZenohSettings) -> zenoh.Config:
    """Turn the ``[zenoh]`` settings section into a ``zenoh.Config``.

    Multicast scouting is off unless asked for (robots reach each other through the router
    over explicit ``tcp/`` endpoints, which also works in Docker and across subnets). With TLS
    enabled the link uses mutual TLS with the fleet CA; see ``convoy certs``.
    """
    conf = zenoh.Config()

    def put(path: str, value: Any) -> None:
        try:
            conf.insert_json5(path, json.dumps(value))
        except zenoh.ZError as exc:
            log.debug("zenoh config %s = %r: %s", path, value, exc)
            raise BusError(
                f"zenoh config {path} = {value!r} rejected: {describe_zenoh_error(exc)}"
            ) from None

    put("mode", settings.mode)
    put("connect/endpoints", list(settings.connect))
    put("listen/endpoints", list(settings.listen))
    put("scouting/multicast/enabled", settings.multicast_scouting)
    put("transport/link/tx/lease", settings.lease_ms)
    put("transport/link/tx/keep_alive", settings.keep_alive)
    if settings.mode == "client":
        # Keep retrying (capped backoff) after the router goes away; the wait at start is
        # bounded per attempt so that a process waiting for its router still stops on SIGTERM
        # (ZenohBus retries the open).
        timeout_ms = settings.connect_timeout_ms
        put("connect/timeout_ms", _ATTEMPT_MS if timeout_ms < 0 else timeout_ms)
        put("connect/retry", {"period_init_ms": 250, "period_max_ms": 2000,
                              "period_increase_factor": 2})
    if settings.mode == "router":
        put("timestamping/enabled", {"router": True, "peer": True, "client": True})
    if settings.tls.enabled:
        tls = settings.tls
        put("transport/link/tls/root_ca_certificate", str(tls.ca_file))
        put("transport/link/tls/enable_mtls", True)
        put("transport/link/tls/verify_name_on_connect", tls.verify_name_on_connect)
        if settings.mode == "router" or settings.listen:
            put("transport/link/tls/listen_certificate", str(tls.cert_file))
            put("transport/link/tls/listen_private_key", str(tls.key_file))
        put("transport/link/tls/connect_certificate", str(tls.cert_file))
        put("transport/link/tls/connect_private_key", str(tls.key_file))
    if settings.access_control_file is not None:
        try:
            acl = json.loads(settings.access_control_file.read_text())
        except (OSError, ValueError) as exc:
            raise BusError(
                f"access-control file {settings.access_control_file}: {exc}"
            ) from None
        put("access_control", acl)
    for path, value in settings.extra.items():
        put(path, value)
    return conf


class _ZenohPublisher(Publisher):
    def __init__(self, bus: ZenohBus, key: str, qos: QoS, session: zenoh.Session) -> None:
        super().__init__(bus, key, qos)
        self._zpub = session.declare_publisher(
            key,
            congestion_control=_CONGESTION[qos.congestion],
            priority=_PRIORITY[int(qos.priority)],
            express=qos.express,
            reliability=_RELIABILITY[qos.reliability],
        )

    def put(self, msg: Message) -> None:
        # Straight from the codec to the declared publisher: this runs for every sample, and
        # the counter is bumped after the bytes are on their way.
        self._zpub.put(self.payload(msg))
        self._bus.stats.count_published()

    def undeclare(self) -> None:
        try:
            self._zpub.undeclare()
        except zenoh.ZError as exc:
            log.debug("publisher undeclare: %s", exc)


class NoRouterError(BusError):
    """No router answered at a client's endpoints (the session was not opened)."""


def _open_error(mode: str, endpoints: str, exc: BaseException, *, stopped: bool) -> BusError:
    cause = describe_zenoh_error(exc)
    what = (f"stopped while waiting for a Zenoh {mode} session" if stopped
            else f"cannot open a Zenoh {mode} session")
    where = "" if endpoints in cause else f" (endpoints: {endpoints})"
    kind = NoRouterError if router_absent(exc) else BusError
    return kind(f"{what}{where}: {cause}")


class ZenohBus(Bus):
    """A :class:`Bus` on a Zenoh session opened from ``settings``.

    A client whose ``connect_timeout_ms`` is -1 waits for its router: while no router answers
    at its endpoints it retries (each attempt up to 2 s, at least 0.25 s apart, doubling to
    2 s), logs the first miss and then once a minute, and gives up when ``stop`` is set. Any
    other error opening the session is raised at once.

    Raises:
        BusError: the session could not be opened (bad endpoint, TLS files missing, router
            unreachable within ``connect_timeout_ms``, or ``stop`` set while waiting). The
            message names the endpoints and the cause on one line; Zenoh's full text is in
            the debug log.
    """

    def __init__(self, settings: ZenohSettings, *, node_id: str,
                 stop: threading.Event | None = None) -> None:
        super().__init__(node_id)
        self.settings = settings
        named = {"router": settings.listen, "client": settings.connect}.get(
            settings.mode, [*settings.connect, *settings.listen])
        endpoints = ", ".join(named) or "(none)"
        wait = (settings.mode == "client" and settings.connect_timeout_ms < 0
                and not settings.exit_on_connect_failure)
        pause = stop if stop is not None else threading.Event()
        backoff_s = _RETRY_MIN_S
        attempts = 0
        first_miss = next_note = 0.0
        last_error: BaseException | None = None
        config = build_zenoh_config(settings)
        while True:
            started = time.monotonic()
            try:
                self.session = zenoh.open(config)
                break
            except zenoh.ZError as exc:
                attempts += 1
                log.debug("zenoh.open (%s, endpoints %s), attempt %d: %s", settings.mode,
                          endpoints, attempts, exc)
                if not (wait and router_absent(exc)) or pause.is_set():
                    raise _open_error(settings.mode, endpoints, exc,
                                      stopped=wait and pause.is_set()) from None
                last_error = exc
            now = time.monotonic()
            if attempts == 1:
                first_miss, next_note = now, now + _STILL_WAITING_S
                log.warning("no Zenoh router answers at %s yet; waiting for it", endpoints)
            elif now >= next_note:
                next_note = now + _STILL_WAITING_S
                log.info("still waiting for a Zenoh router at %s (%d attempts in %.0f s)",
                         endpoints, attempts, now - first_miss)
            # The attempt's own wait counts towards the pause; a stop ends the pause at once.
            if pause.wait(max(0.0, backoff_s - (now - started))):
                assert last_error is not None
                raise _open_error(settings.mode, endpoints, last_error, stopped=True)
            backoff_s = min(2 * backoff_s, _RETRY_MAX_S)
            config = build_zenoh_config(settings)
        self._closed = False
        self._declared: list[Subscription] = []

    def _declare_publisher(self, key: str, qos: QoS) -> Publisher:
        return _ZenohPublisher(self, key, qos, self.session)

    def _put(self, key: str, payload: bytes, qos: QoS) -> None:
        self.session.put(
            key,
            payload,
            congestion_control=_CONGESTION[qos.congestion],
            priority=_PRIORITY[int(qos.priority)],
            express=qos.express,
        )

    def put_raw(self, key: str, payload: bytes) -> None:
        """Send raw bytes on ``key`` (tools, benchmarks and fault injection; not for nodes)."""
        self.session.put(key, payload)

    def _track(self, sub: Subscription) -> Subscription:
        self._declared.append(sub)
        return sub

    def _subscribe_raw(self, key_expr: str, callback: Callable[[str, bytes], None]) -> Subscription:
        key = _single_key(key_expr)
        if key is None:
            def on_sample(sample: zenoh.Sample) -> None:
                callback(str(sample.key_expr), sample.payload.to_bytes())
        else:
            # Every sample's key is the one key the expression names: no key object to build
            # and convert per sample on the transport's thread.
            def on_sample(sample: zenoh.Sample) -> None:
                callback(key, sample.payload.to_bytes())

        sub = self.session.declare_subscriber(key_expr, on_sample)
        return self._track(_Closer(sub.undeclare))

    def declare_token(self, key: str) -> Subscription:
        token = self.session.liveliness().declare_token(key)
        return self._track(_Closer(token.undeclare))

    def watch_presence(
        self, key_expr: str, callback: PresenceCallback, *, history: bool = True
    ) -> Subscription:
        alive: set[str] = set()
        lock = threading.Lock()

        def on_sample(sample: zenoh.Sample) -> None:
            key = str(sample.key_expr)
            up = sample.kind == zenoh.SampleKind.PUT
            with lock:
                # The history query and the live declaration can both report one join.
                if up == (key in alive):
                    return
                (alive.add if up else alive.discard)(key)
            try:
                callback(key, up)
            except Exception:
                log.exception("presence callback failed for %s", key)

        sub = self.session.liveliness().declare_subscriber(key_expr, on_sample, history=history)
        return self._track(_Closer(sub.undeclare))

    def present(self, key_expr: str, *, timeout_s: float = 1.0) -> list[str]:
        keys = []
        for reply in self.session.liveliness().get(key_expr, timeout=timeout_s):
            if reply.ok is not None:
                keys.append(str(reply.ok.key_expr))
        return sorted(set(keys))

    def _serve_raw(
        self, key_expr: str, handler: Callable[[str, dict[str, str]], Iterable[tuple[str, bytes]]]
    ) -> Subscription:
        def on_query(query: zenoh.Query) -> None:
            params = parse_parameters(str(query.selector.parameters))
            for key, payload in handler(str(query.key_expr), params):
                try:
                    query.reply(key, payload)
                except zenoh.ZError as exc:
                    log.warning("reply on %s failed: %s", key, exc)

        queryable = self.session.declare_queryable(key_expr, on_query)
        return self._track(_Closer(queryable.undeclare))

    def _query_raw(self, selector: str, timeout_s: float) -> list[tuple[str, bytes]]:
        out = []
        for reply in self.session.get(selector, timeout=timeout_s,
                                      consolidation=zenoh.ConsolidationMode.NONE):
            if reply.ok is not None:
                out.append((str(reply.ok.key_expr), reply.ok.payload.to_bytes()))
        return out

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        for sub in reversed(self._declared):
            sub.close()
        for pub in self._publishers.values():
            if isinstance(pub, _ZenohPublisher):
                pub.undeclare()
        try:
            self.session.close()
        except zenoh.ZError as exc:
            log.debug("session close: %s", exc)


def _single_key(key_expr: str) -> str | None:
    """``key_expr`` if it names one key (no wildcard, already in canonical form), else None."""
    if "*" in key_expr or "$" in key_expr:
        return None
    try:
        canonical = str(zenoh.KeyExpr(key_expr))
    except zenoh.ZError:
        return None  # declaring the subscriber reports it
    return key_expr if canonical == key_expr else None


def open_bus(settings: ZenohSettings, *, node_id: str) -> ZenohBus:
    """Open a :class:`ZenohBus` (a convenience for ``ZenohBus(settings, node_id=...)``)."""
    return ZenohBus(settings, node_id=node_id)
