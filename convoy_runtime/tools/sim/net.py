"""TCP plumbing shared by the simulator's virtual devices and the fault proxy.

:class:`TcpEndpoint` is what a client sees of any device the simulator serves on a TCP port:
its address, the pyserial URL to open, ``start`` / ``close`` and use as a context manager.
:class:`TcpServer` is the life cycle every one of them has: a listening socket, a serving
thread, a wake-up socket pair so another thread can interrupt a ``select``, ``start`` /
``close`` and use as a context manager. A subclass writes only what it does with its clients,
in :meth:`TcpServer._serve` (and, if it needs them, :meth:`TcpServer._on_start` and
:meth:`TcpServer._on_close`).
"""

from __future__ import annotations

import abc
import contextlib
import selectors
import socket
import threading
from collections.abc import Callable
from typing import ClassVar, Self

from convoy_runtime.engine.errors import DeviceError

__all__ = ["TcpEndpoint", "TcpServer", "listen_tcp"]


def listen_tcp(host: str, port: int, *, backlog: int, what: str) -> socket.socket:
    """A non-blocking listening socket on (host, port); port 0 picks a free one.

    Raises:
        DeviceError: the address cannot be bound; the message names ``what`` and the address.
    """
    listener = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        listener.bind((host, port))
        listener.listen(backlog)
    except OSError as exc:
        listener.close()
        raise DeviceError(f"{what} cannot listen on {host}:{port}: {exc}") from exc
    listener.setblocking(False)
    return listener


class TcpEndpoint(abc.ABC):
    """A device served on a TCP port: its address and life cycle, whoever does the serving.

    ``port=0`` asks for a free port; :meth:`start` sets :attr:`_port` to the one bound and
    keeps it across ``close`` / ``start``, so a device that is unplugged and plugged in again
    comes back at the same address.
    """

    what: ClassVar[str] = "TCP server"
    """What the device is called in errors and thread names."""

    def __init__(self, *, host: str = "127.0.0.1", port: int = 0) -> None:
        """Prepare the endpoint; nothing is bound until :meth:`start`. ``port=0``: a free port."""
        self._host = host
        self._port = port

    @property
    def host(self) -> str:
        """The address served."""
        return self._host

    @property
    def port(self) -> int:
        """The TCP port served.

        Raises:
            DeviceError: a free port was asked for and the server has not been started yet.
        """
        if self._port == 0:
            raise DeviceError(f"{self.what} server is not started")
        return self._port

    @property
    def url(self) -> str:
        """The pyserial URL a driver opens: ``socket://HOST:PORT``."""
        return f"socket://{self._host}:{self.port}"

    @abc.abstractmethod
    def start(self) -> None:
        """Bind and serve (does nothing while it runs).

        Raises:
            DeviceError: the port cannot be bound.
        """

    @abc.abstractmethod
    def close(self) -> None:
        """Stop serving and close the port and its clients (does nothing when not started)."""

    def __enter__(self) -> Self:
        self.start()
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()


class TcpServer(TcpEndpoint):
    """A TCP device served on its own thread (the base of the virtual devices and the proxy).

    The serving thread runs :meth:`_serve` with a selector on which the listening socket is
    registered with data ``"accept"`` and the wake-up socket with data ``"wake"`` (drain it
    with :meth:`_drain_wake`); it returns when :attr:`_stop` is set.
    """

    backlog: ClassVar[int] = 2
    """Connections the listening socket queues."""

    def __init__(self, *, host: str = "127.0.0.1", port: int = 0) -> None:
        """Prepare the server; nothing is bound until :meth:`start`. ``port=0``: a free port."""
        super().__init__(host=host, port=port)
        self._listener: socket.socket | None = None
        self._wake_r: socket.socket | None = None
        self._wake_w: socket.socket | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()

    @property
    def listening(self) -> bool:
        """Whether the server is bound (between :meth:`start` and :meth:`close`)."""
        return self._listener is not None

    def start(self) -> None:
        """Bind, listen and start the serving thread (does nothing while it runs).

        Raises:
            DeviceError: the port cannot be bound.
        """
        if self._thread is not None:
            return
        listener = listen_tcp(self._host, self._port, backlog=self.backlog, what=self.what)
        self._port = int(listener.getsockname()[1])
        self._listener = listener
        self._wake_r, self._wake_w = socket.socketpair()
        self._wake_r.setblocking(False)
        self._wake_w.setblocking(False)
        self._stop.clear()
        self._on_start()
        name = f"{self.what.lower().replace(' ', '-')}-{self._port}"
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def close(self, *, timeout_s: float = 5.0) -> None:
        """Stop the thread and close every socket (does nothing when not started)."""
        thread = self._thread
        if thread is None:
            return
        self._stop.set()
        self.wake()
        thread.join(timeout=timeout_s)
        self._thread = None
        self._on_close()
        for sock in (self._listener, self._wake_r, self._wake_w):
            if sock is not None:
                sock.close()
        self._listener = self._wake_r = self._wake_w = None

    def wake(self) -> None:
        """Interrupt the serving thread's ``select`` (from any thread)."""
        wake_w = self._wake_w
        if wake_w is not None:
            # A full wake pipe already guarantees a wake-up; a closed one means it is stopping.
            with contextlib.suppress(BlockingIOError, OSError):
                wake_w.send(b"\x01")

    # -- for subclasses ---------------------------------------------------------------------

    def _on_start(self) -> None:
        """Called by :meth:`start` after binding, before the thread starts."""

    def _on_close(self) -> None:
        """Called by :meth:`close` after the thread has ended: close the clients here."""

    @abc.abstractmethod
    def _serve(self, selector: selectors.BaseSelector) -> None:
        """The serving loop; return once :attr:`_stop` is set."""

    def _accept_client(self) -> socket.socket | None:
        """The next waiting connection (non-blocking, no delay on sends), or ``None``."""
        assert self._listener is not None
        try:
            client, _ = self._listener.accept()
        except OSError:  # BlockingIOError: another select woke for it; others: the peer left
            return None
        client.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        return client

    def _dispatch(self, selector: selectors.BaseSelector, timeout_s: float,
                  on_accept: Callable[[], None],
                  on_client: Callable[[selectors.SelectorKey, int], None]) -> None:
        """One ``select``: accept new connections, drain the wake-up, hand the rest on."""
        for key, mask in selector.select(timeout=timeout_s):
            if key.data == "accept":
                on_accept()
            elif key.data == "wake":
                self._drain_wake()
            else:
                on_client(key, mask)

    def _drain_wake(self) -> None:
        if self._wake_r is not None:
            with contextlib.suppress(BlockingIOError, OSError):
                self._wake_r.recv(4096)

    def _run(self) -> None:
        assert self._listener is not None and self._wake_r is not None
        selector = selectors.DefaultSelector()
        selector.register(self._listener, selectors.EVENT_READ, "accept")
        selector.register(self._wake_r, selectors.EVENT_READ, "wake")
        try:
            self._serve(selector)
        finally:
            selector.close()
