"""Operator tools on the laptop: live status, recording and replay, Foxglove view, commands.

Modules (each imported by its ``convoy`` command only, so the CLI starts fast):

- :mod:`.status`  — ``convoy status``: who is present, in which state, how fresh their data is.
- :mod:`.record`  — ``convoy record``: the fleet's keys to an MCAP file, byte for byte.
- :mod:`.replay`  — ``convoy replay``: a recording back onto the bus, paced by its log times.
- :mod:`.viz`     — ``convoy viz``: a Foxglove WebSocket server (and MCAP) of the convoy.
- :mod:`.commands` — ``convoy estop / resume / hold / goal``: operator orders to the fleet.

This module holds what they share: how an operator tool joins the bus, and its error.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

from convoy_runtime.engine.errors import BusError, ConvoyError

if TYPE_CHECKING:
    from convoy_runtime.engine.bus.zenoh_bus import ZenohBus
    from convoy_runtime.engine.config import ProcessSettings

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
"""The local router every operator tool connects to unless told otherwise."""

CONNECT_TIMEOUT_MS = 3000
"""An operator tool gives up on an absent router after this long (robots wait forever)."""

__all__ = [
    "CONNECT_TIMEOUT_MS",
    "DEFAULT_ENDPOINT",
    "OperatorError",
    "RecordingError",
    "load_operator_settings",
    "open_operator_bus",
]


class OperatorError(ConvoyError):
    """An operator command cannot do what it was asked (absent robot, bad goal name, ...)."""


class RecordingError(OperatorError):
    """A recording file is missing, unreadable, not MCAP, or holds nothing usable."""


def load_operator_settings(
    config: Path | None = None, connect: str | None = None, fleet: str | None = None
) -> ProcessSettings:
    """The settings of an operator tool: ``config`` (a ProcessSettings TOML), then overrides.

    ``connect`` replaces the router endpoints, ``fleet`` the fleet id. Without a file the tool
    connects to :data:`DEFAULT_ENDPOINT`. A client session gives up after
    :data:`CONNECT_TIMEOUT_MS` instead of waiting for the router forever.

    Raises:
        ConfigError: the file or a ``CONVOY_`` variable is invalid.
    """
    from convoy_runtime.engine.config import ProcessSettings, load_settings

    settings = load_settings(ProcessSettings, config)
    zenoh_update: dict[str, object] = {"connect_timeout_ms": CONNECT_TIMEOUT_MS,
                                       "exit_on_connect_failure": True}
    if connect is not None:
        zenoh_update["connect"] = [connect]
    update: dict[str, object] = {"zenoh": settings.zenoh.model_copy(update=zenoh_update)}
    if fleet is not None:
        from protocols.keys import validate_id

        update["fleet"] = validate_id(fleet, what="fleet id")
    return settings.model_copy(update=update)


def open_operator_bus(settings: ProcessSettings, *, node_id: str) -> ZenohBus:
    """Join the bus as the client ``node_id``.

    Raises:
        BusError: no router answers at the configured endpoints; the message says how to start
            one or which option points elsewhere.
    """
    from convoy_runtime.engine.bus.zenoh_bus import ZenohBus

    endpoints = ", ".join(settings.zenoh.connect) or "(no endpoint)"
    try:
        return ZenohBus(settings.zenoh, node_id=node_id)
    except BusError as exc:
        raise BusError(
            f"no router at {endpoints}: start one with `convoy router` or pass --connect "
            f"ENDPOINT ({exc})"
        ) from None
