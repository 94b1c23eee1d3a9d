"""An in-process :class:`Bus` for unit tests: same interface, same codecs, no network.

Several ``MemoryBus`` objects made from one :class:`MemoryNetwork` see each other, like nodes
on one router. Delivery is synchronous (the publisher's thread runs the callbacks), which makes
unit tests deterministic.
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Iterable
from typing import Any

import zenoh

from convoy_runtime.engine.bus.base import (
    Bus,
    PresenceCallback,
    Subscription,
    _Closer,
    parse_parameters,
)
from protocols.keys import QoS


def _intersects(a: str, b: str) -> bool:
    return bool(zenoh.KeyExpr(a).intersects(zenoh.KeyExpr(b)))


class MemoryNetwork:
    """The shared medium of a group of :class:`MemoryBus` nodes."""

    def __init__(self) -> None:
        self.lock = threading.RLock()
        self.subscribers: dict[int, tuple[str, Callable[[str, bytes], None]]] = {}
        self.tokens: dict[int, str] = {}
        self.watchers: dict[int, tuple[str, PresenceCallback]] = {}
        self.queryables: dict[
            int, tuple[str, Callable[[str, dict[str, str]], Iterable[tuple[str, bytes]]]]
        ] = {}
        self._next = 0
        self.blackholed = False
        """While true, puts are silently lost (a link cut, for tests)."""

    def new_id(self) -> int:
        with self.lock:
            self._next += 1
            return self._next

    def notify_presence(self, key: str, alive: bool) -> None:
        with self.lock:
            watchers = [cb for expr, cb in self.watchers.values() if _intersects(expr, key)]
        for cb in watchers:
            cb(key, alive)


class MemoryBus(Bus):
    """A node on a :class:`MemoryNetwork` (a private one if none is given)."""

    def __init__(self, node_id: str = "test", network: MemoryNetwork | None = None) -> None:
        super().__init__(node_id)
        self.network = network or MemoryNetwork()
        self._mine: list[Subscription] = []

    def _put(self, key: str, payload: bytes, qos: QoS) -> None:
        self.put_raw(key, payload)

    def put_raw(self, key: str, payload: bytes) -> None:
        """Deliver raw bytes on ``key`` to every matching subscriber (fault injection too)."""
        net = self.network
        if net.blackholed:
            return
        with net.lock:
            targets = [cb for expr, cb in net.subscribers.values() if _intersects(expr, key)]
        for cb in targets:
            cb(key, payload)

    def _register(self, table: dict[int, Any], value: object) -> Subscription:
        ident = self.network.new_id()
        with self.network.lock:
            table[ident] = value

        def undeclare() -> None:
            with self.network.lock:
                table.pop(ident, None)

        sub = _Closer(undeclare)
        self._mine.append(sub)
        return sub

    def _subscribe_raw(self, key_expr: str, callback: Callable[[str, bytes], None]) -> Subscription:
        zenoh.KeyExpr(key_expr)
        return self._register(self.network.subscribers, (key_expr, callback))

    def declare_token(self, key: str) -> Subscription:
        net = self.network
        ident = net.new_id()
        with net.lock:
            net.tokens[ident] = key
        net.notify_presence(key, True)

        def undeclare() -> None:
            with net.lock:
                removed = net.tokens.pop(ident, None)
            if removed is not None:
                net.notify_presence(key, False)

        sub = _Closer(undeclare)
        self._mine.append(sub)
        return sub

    def watch_presence(
        self, key_expr: str, callback: PresenceCallback, *, history: bool = True
    ) -> Subscription:
        sub = self._register(self.network.watchers, (key_expr, callback))
        if history:
            for key in self.present(key_expr):
                callback(key, True)
        return sub

    def present(self, key_expr: str, *, timeout_s: float = 1.0) -> list[str]:
        with self.network.lock:
            keys = [k for k in self.network.tokens.values() if _intersects(key_expr, k)]
        return sorted(set(keys))

    def _serve_raw(
        self, key_expr: str, handler: Callable[[str, dict[str, str]], Iterable[tuple[str, bytes]]]
    ) -> Subscription:
        return self._register(self.network.queryables, (key_expr, handler))

    def _query_raw(self, selector: str, timeout_s: float) -> list[tuple[str, bytes]]:
        key_expr, _, params_text = selector.partition("?")
        params = parse_parameters(params_text)
        with self.network.lock:
            handlers = [h for expr, h in self.network.queryables.values()
                        if _intersects(expr, key_expr)]
        out: list[tuple[str, bytes]] = []
        for handler in handlers:
            out.extend(handler(key_expr, params))
        return out

    def close(self) -> None:
        for sub in reversed(self._mine):
            sub.close()
        self._mine.clear()
