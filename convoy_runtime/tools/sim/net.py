"""TCP plumbing shared by the simulator's virtual devices and the fault proxy."""

from __future__ import annotations

import socket

from convoy_runtime.engine.errors import DeviceError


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
