"""Typed publish/subscribe over Zenoh (and an in-memory twin for tests).

Public face::

    from convoy_runtime.engine.bus import Bus, ZenohBus, MemoryBus, open_bus, Received

The Zenoh implementation is imported lazily so that ``MemoryBus`` users and pure tools do not
open native sessions they do not need.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from convoy_runtime.engine.bus.base import (
    Bus,
    BusStats,
    LatestChannel,
    Publisher,
    Received,
    RingChannel,
    Subscription,
)
from convoy_runtime.engine.bus.memory import MemoryBus, MemoryNetwork

if TYPE_CHECKING:
    from convoy_runtime.engine.bus.zenoh_bus import ZenohBus, build_zenoh_config, open_bus

__all__ = [
    "Bus",
    "BusStats",
    "LatestChannel",
    "MemoryBus",
    "MemoryNetwork",
    "Publisher",
    "Received",
    "RingChannel",
    "Subscription",
    "ZenohBus",
    "build_zenoh_config",
    "open_bus",
]


def __getattr__(name: str) -> Any:
    if name in {"ZenohBus", "build_zenoh_config", "open_bus"}:
        from convoy_runtime.engine.bus import zenoh_bus

        return getattr(zenoh_bus, name)
    raise AttributeError(name)
