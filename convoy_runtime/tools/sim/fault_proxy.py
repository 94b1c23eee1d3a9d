"""A userspace TCP proxy between one agent and the Zenoh router, with injectable link faults.

The agent connects to the proxy's port instead of the router's; every accepted connection is
paired with a fresh connection to the upstream router and bytes are copied both ways by one
thread. Modes (switchable at any time, thread-safe):

``normal``
    bytes pass at once.
``delay``
    every chunk is held for ``delay_s`` before it is forwarded (both directions).
``blackhole``
    connections are accepted and read, but nothing is forwarded; leaving the blackhole closes
    the connections that lost bytes (their byte streams are corrupt), so the peers reconnect.
:meth:`FaultProxy.reset`
    closes every connection now, as a TCP reset would; the proxy keeps accepting.

Buffers are bounded: a direction holding more than ``max_buffer_bytes`` (a delayed or stuck
peer) closes that connection pair instead of growing. Test and benchmark tool only.
"""

from __future__ import annotations

import collections
import contextlib
import enum
import logging
import selectors
import socket
import threading
import time
from dataclasses import dataclass

from convoy_runtime.tools.sim.net import listen_tcp

__all__ = ["FaultProxy", "ProxyMode", "ProxyStats"]

log = logging.getLogger(__name__)

_CHUNK = 65536
_TICK_S = 0.002
"""Longest sleep of the proxy thread while delayed bytes are pending (delay resolution)."""


class ProxyMode(enum.Enum):
    """What the proxy does with the bytes it reads."""

    NORMAL = "normal"
    DELAY = "delay"
    BLACKHOLE = "blackhole"


@dataclass
class ProxyStats:
    """Counters since construction."""

    accepted: int = 0
    bytes_forwarded: int = 0
    bytes_blackholed: int = 0
    resets: int = 0
    overflows: int = 0
    upstream_failures: int = 0


class _Direction:
    """One direction of a pair: bytes read from ``src`` waiting to be written to ``dst``."""

    def __init__(self, src: socket.socket, dst: socket.socket) -> None:
        self.src = src
        self.dst = dst
        self.queue: collections.deque[tuple[float, bytes]] = collections.deque()
        self.size = 0


class _Pair:
    def __init__(self, client: socket.socket, upstream: socket.socket) -> None:
        self.client = client
        self.upstream = upstream
        self.up = _Direction(client, upstream)
        self.down = _Direction(upstream, client)
        self.lost_bytes = False

    def sockets(self) -> tuple[socket.socket, socket.socket]:
        return (self.client, self.upstream)


class FaultProxy:
    """Forward ``listen_host:listen_port`` to ``upstream_host:upstream_port`` with faults.

    Args:
        upstream_host, upstream_port: the router.
        listen_host: address to listen on (loopback).
        listen_port: 0 for a free port (see :attr:`port`).
        max_buffer_bytes: bytes one direction may hold before its pair is closed.
        connect_timeout_s: timeout of each upstream connect.
    """

    def __init__(
        self,
        *,
        upstream_host: str,
        upstream_port: int,
        listen_host: str = "127.0.0.1",
        listen_port: int = 0,
        max_buffer_bytes: int = 4 << 20,
        connect_timeout_s: float = 1.0,
    ) -> None:
        self._upstream = (upstream_host, upstream_port)
        self._listen = (listen_host, listen_port)
        self._max_buffer = max_buffer_bytes
        self._connect_timeout_s = connect_timeout_s
        self._lock = threading.Lock()
        self._mode = ProxyMode.NORMAL
        self._delay_s = 0.0
        self._reset_requested = False
        self._close_lossy = False
        self._pairs: list[_Pair] = []
        self._listener: socket.socket | None = None
        self._wake_r: socket.socket | None = None
        self._wake_w: socket.socket | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self.stats = ProxyStats()
        """Counters (written by the proxy thread; read them as a snapshot)."""

    # -- lifecycle --------------------------------------------------------------------------

    @property
    def port(self) -> int:
        """The port the proxy listens on (assigned by :meth:`start`)."""
        return self._listen[1]

    @property
    def endpoint(self) -> str:
        """The Zenoh endpoint an agent connects to: ``tcp/HOST:PORT``."""
        return f"tcp/{self._listen[0]}:{self._listen[1]}"

    def start(self) -> None:
        """Listen and start the proxy thread.

        Raises:
            DeviceError: the listening port cannot be bound.
        """
        if self._thread is not None:
            return
        listener = listen_tcp(*self._listen, backlog=16, what="fault proxy")
        self._listen = (self._listen[0], listener.getsockname()[1])
        self._listener = listener
        self._wake_r, self._wake_w = socket.socketpair()
        self._wake_r.setblocking(False)
        self._wake_w.setblocking(False)
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name=f"fault-proxy-{self.port}",
                                        daemon=True)
        self._thread.start()

    def close(self) -> None:
        """Stop the thread and close every socket (idempotent)."""
        thread = self._thread
        if thread is None:
            return
        self._stop.set()
        self._wake()
        thread.join(timeout=5.0)
        self._thread = None
        for pair in self._pairs:
            self._close_pair_sockets(pair)
        self._pairs.clear()
        for sock in (self._listener, self._wake_r, self._wake_w):
            if sock is not None:
                sock.close()
        self._listener = self._wake_r = self._wake_w = None

    def __enter__(self) -> FaultProxy:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- faults -----------------------------------------------------------------------------

    @property
    def mode(self) -> ProxyMode:
        """The current mode."""
        with self._lock:
            return self._mode

    def set_normal(self) -> None:
        """Forward at once (leaving a blackhole closes the connections that lost bytes)."""
        with self._lock:
            if self._mode is ProxyMode.BLACKHOLE:
                self._close_lossy = True
            self._mode = ProxyMode.NORMAL
            self._delay_s = 0.0
        self._wake()

    def set_delay(self, delay_s: float) -> None:
        """Hold every chunk ``delay_s`` seconds (> 0) before forwarding it."""
        if not delay_s > 0.0:
            raise ValueError(f"delay_s must be positive, got {delay_s}")
        with self._lock:
            if self._mode is ProxyMode.BLACKHOLE:
                self._close_lossy = True
            self._mode = ProxyMode.DELAY
            self._delay_s = float(delay_s)
        self._wake()

    def set_blackhole(self) -> None:
        """Accept and read, forward nothing."""
        with self._lock:
            self._mode = ProxyMode.BLACKHOLE
        self._wake()

    def reset(self) -> None:
        """Close every current connection (the peers see the link drop and reconnect)."""
        with self._lock:
            self._reset_requested = True
        self._wake()

    @property
    def connections(self) -> int:
        """Connection pairs open now."""
        with self._lock:
            return len(self._pairs)

    # -- proxy thread -----------------------------------------------------------------------

    def _wake(self) -> None:
        wake_w = self._wake_w
        if wake_w is not None:
            with contextlib.suppress(BlockingIOError, OSError):
                wake_w.send(b"\x01")

    def _close_pair_sockets(self, pair: _Pair) -> None:
        for sock in pair.sockets():
            with contextlib.suppress(OSError):
                sock.close()

    def _drop(self, selector: selectors.BaseSelector, pair: _Pair) -> None:
        for sock in pair.sockets():
            with contextlib.suppress(KeyError, ValueError, OSError):
                selector.unregister(sock)
        self._close_pair_sockets(pair)
        with self._lock:
            if pair in self._pairs:
                self._pairs.remove(pair)

    def _accept(self, selector: selectors.BaseSelector) -> None:
        assert self._listener is not None
        try:
            client, _ = self._listener.accept()
        except (BlockingIOError, OSError):
            return
        try:
            upstream = socket.create_connection(self._upstream, timeout=self._connect_timeout_s)
        except OSError as exc:
            # No router behind us: refuse like the router itself would.
            log.debug("fault proxy: upstream %s unreachable: %s", self._upstream, exc)
            self.stats.upstream_failures += 1
            client.close()
            return
        for sock in (client, upstream):
            sock.setblocking(False)
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        pair = _Pair(client, upstream)
        with self._lock:
            self._pairs.append(pair)
        selector.register(client, selectors.EVENT_READ, (pair, pair.up))
        selector.register(upstream, selectors.EVENT_READ, (pair, pair.down))
        self.stats.accepted += 1

    def _read(self, selector: selectors.BaseSelector, pair: _Pair, way: _Direction,
              mode: ProxyMode, delay_s: float) -> None:
        try:
            data = way.src.recv(_CHUNK)
        except BlockingIOError:
            return
        except OSError:
            data = b""
        if not data:
            self._drop(selector, pair)
            return
        if mode is ProxyMode.BLACKHOLE:
            pair.lost_bytes = True
            self.stats.bytes_blackholed += len(data)
            return
        due_s = time.monotonic() + (delay_s if mode is ProxyMode.DELAY else 0.0)
        way.queue.append((due_s, data))
        way.size += len(data)
        if way.size > self._max_buffer:
            log.warning("fault proxy: %d bytes buffered on one direction; closing the pair",
                        way.size)
            self.stats.overflows += 1
            self._drop(selector, pair)

    def _flush(self, selector: selectors.BaseSelector, pair: _Pair, way: _Direction) -> float:
        """Write the due bytes of ``way``; returns when the next chunk is due (inf: none)."""
        now = time.monotonic()
        while way.queue:
            due_s, data = way.queue[0]
            if due_s > now:
                return due_s
            try:
                sent = way.dst.send(data)
            except BlockingIOError:
                return now + _TICK_S
            except OSError:
                self._drop(selector, pair)
                return float("inf")
            self.stats.bytes_forwarded += sent
            way.size -= sent
            if sent < len(data):
                way.queue[0] = (due_s, data[sent:])
                return now + _TICK_S
            way.queue.popleft()
        return float("inf")

    def _run(self) -> None:
        assert self._listener is not None and self._wake_r is not None
        selector = selectors.DefaultSelector()
        selector.register(self._listener, selectors.EVENT_READ, "accept")
        selector.register(self._wake_r, selectors.EVENT_READ, "wake")
        next_due_s = float("inf")
        try:
            while not self._stop.is_set():
                timeout_s = min(0.05, max(0.0, next_due_s - time.monotonic()))
                events = selector.select(timeout_s)
                with self._lock:
                    mode, delay_s = self._mode, self._delay_s
                    reset, self._reset_requested = self._reset_requested, False
                    close_lossy, self._close_lossy = self._close_lossy, False
                    pairs = list(self._pairs)
                if reset:
                    self.stats.resets += 1
                    for pair in pairs:
                        self._drop(selector, pair)
                elif close_lossy:
                    for pair in pairs:
                        if pair.lost_bytes:
                            self._drop(selector, pair)
                for key, _mask in events:
                    if key.data == "accept":
                        self._accept(selector)
                    elif key.data == "wake":
                        with contextlib.suppress(BlockingIOError, OSError):
                            self._wake_r.recv(4096)
                    else:
                        pair, way = key.data
                        with self._lock:
                            alive = pair in self._pairs
                        if alive:
                            self._read(selector, pair, way, mode, delay_s)
                next_due_s = float("inf")
                with self._lock:
                    pairs = list(self._pairs)
                for pair in pairs:
                    for way in (pair.up, pair.down):
                        next_due_s = min(next_due_s, self._flush(selector, pair, way))
        finally:
            selector.close()
