"""``convoy router``: a Zenoh router hosted in this Python process."""

from __future__ import annotations

import logging
import threading

from convoy_runtime.engine.bus.zenoh_bus import ZenohBus
from convoy_runtime.engine.config import RouterSettings

log = logging.getLogger(__name__)


def run_router(settings: RouterSettings, *, stop: threading.Event) -> None:
    """Open a router session on ``settings.zenoh.listen`` and keep it until ``stop`` is set.

    Raises:
        BusError: the endpoints cannot be bound (port in use, bad address, TLS files missing).
    """
    zsettings = settings.zenoh.model_copy(update={"mode": "router"})
    bus = ZenohBus(zsettings, node_id="router")
    secure = "mutual TLS" if zsettings.tls.enabled else "plain TCP"
    acl = "with access control" if zsettings.access_control_file else "without access control"
    log.info("router listening on %s (%s, %s)", ", ".join(zsettings.listen), secure, acl)
    try:
        while not stop.wait(0.5):
            pass
    finally:
        bus.close()
        log.info("router stopped")
