"""Counters that several threads add to, read as one consistent snapshot.

A device or streamer that counts what its threads do (frames sent, errors, reconnects) keeps
the counts in a frozen dataclass, its public ``...Stats`` record, behind
:class:`LockedCounters`: a thread adds with :meth:`LockedCounters.add`, a reader takes
:meth:`LockedCounters.snapshot`. The record is replaced, never changed in place, so a snapshot
is the record itself and no reader sees half an update.
"""

from __future__ import annotations

import dataclasses
import threading
from collections.abc import Callable
from typing import TYPE_CHECKING, Generic, TypeVar

if TYPE_CHECKING:
    from _typeshed import DataclassInstance

__all__ = ["LockedCounters"]

RecordT = TypeVar("RecordT", bound="DataclassInstance")


class LockedCounters(Generic[RecordT]):
    """A frozen dataclass record of counters, replaced under a lock of its own.

    The lock is held only to replace the record, never while calling out, so an owner may
    add from inside its own locks.

    Args:
        record: the starting counts, a frozen dataclass instance (usually all zeros).

    Raises:
        TypeError: ``record`` is not a frozen dataclass instance.

    Example::

        counters = LockedCounters(CameraStats())
        counters.add(grabbed=1, dropped=1)
        counters.snapshot().grabbed  # 1
    """

    def __init__(self, record: RecordT) -> None:
        params = getattr(type(record), "__dataclass_params__", None)
        if isinstance(record, type) or params is None or not params.frozen:
            raise TypeError(f"LockedCounters needs a frozen dataclass instance, "
                            f"not {type(record).__name__}")
        self._lock = threading.Lock()
        self._record = record

    def add(self, **amounts: float) -> None:
        """Add each amount to the field of that name, all in one step: ``add(sent=1)``.

        Raises:
            AttributeError: a name is not a field of the record.
        """
        with self._lock:
            record = self._record
            self._record = dataclasses.replace(
                record, **{name: getattr(record, name) + n for name, n in amounts.items()})

    def update(self, change: Callable[[RecordT], RecordT]) -> None:
        """Replace the record with ``change(record)``, in one step: for a field that is not a
        sum, such as the last error beside the error count."""
        with self._lock:
            self._record = change(self._record)

    def snapshot(self) -> RecordT:
        """The counts now (the record is immutable: it is safe to keep)."""
        with self._lock:
            return self._record
