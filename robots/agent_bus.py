"""The agent's bus as the agent and its roles see it: live inputs only, and a callback that
raises ends the agent (``docs/safety.md``, a dead loop; stamps a day away)."""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from typing import Any

from convoy_runtime.engine.bus import Bus, Received

log = logging.getLogger("convoy.agent")


STAMP_WINDOW_S = 86_400.0
"""A message a robot acts on is stamped within a day of the robot's own wall clock (s).

Clocks of different robots need not agree (``protocols/messages.py``), but a day apart is no
clock offset: it is a replay of an old recording, or a broken or hostile sender."""


class AgentBus:
    """The agent's bus as its roles see it.

    - Live inputs only: a received message (or history reply) stamped more than
      :data:`STAMP_WINDOW_S` away from this robot's wall clock is rejected and counted as
      ``<subject>:range:stamp_ns`` (a recording keeps its stamps; only a robot acting on one
      checks them against now).
    - Every callback registered on it (subscribers, presence watchers, query handlers) is
      wrapped so that an exception in it ends the agent: the bus alone would log and count
      the exception and go on, leaving a robot whose state stopped changing while its process
      looks alive.
    """

    def __init__(self, bus: Bus, on_crash: Callable[[str, BaseException], None]) -> None:
        self._bus = bus
        self._on_crash = on_crash
        self._window_ns = int(STAMP_WINDOW_S * 1e9)

    def _live(self, key: str, stamp_ns: int, now_ns: int) -> bool:
        if abs(stamp_ns - now_ns) <= self._window_ns:
            return True
        self._bus.stats.reject(key, "range:stamp_ns")
        log.debug("rejected a message on %s stamped %.0f s from now", key,
                  (stamp_ns - now_ns) * 1e-9)
        return False

    def __getattr__(self, name: str) -> Any:
        return getattr(self._bus, name)

    def _guard(self, where: str, fn: Callable[..., Any], fallback: Any = None
               ) -> Callable[..., Any]:
        on_crash = self._on_crash

        def guarded(*args: Any) -> Any:
            try:
                return fn(*args)
            except Exception as exc:
                on_crash(where, exc)
                return fallback

        return guarded

    def subscribe(self, key_expr: str, msg_type: Any, callback: Callable[..., None],
                  **kwargs: Any) -> Any:
        guarded = self._guard(f"callback {key_expr}", callback)

        def live(rec: Received[Any]) -> None:
            if self._live(rec.key, rec.msg.stamp_ns, rec.recv_ns):
                guarded(rec)

        return self._bus.subscribe(key_expr, msg_type, live, **kwargs)

    def query(self, selector: str, msg_type: Any, *, timeout_s: float = 1.0) -> list[Any]:
        replies = self._bus.query(selector, msg_type, timeout_s=timeout_s)
        now_ns = time.time_ns()
        key = selector.partition("?")[0]
        return [m for m in replies if self._live(key, m.stamp_ns, now_ns)]

    def serve(self, key_expr: str, handler: Callable[..., Any]) -> Any:
        return self._bus.serve(key_expr, self._guard(f"query handler {key_expr}", handler, []))

    def watch_presence(self, key_expr: str, callback: Callable[..., None], **kwargs: Any) -> Any:
        return self._bus.watch_presence(
            key_expr, self._guard(f"presence callback {key_expr}", callback), **kwargs)
