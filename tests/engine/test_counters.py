"""LockedCounters: adds from many threads are never lost and a snapshot never changes."""

from __future__ import annotations

import threading
from dataclasses import dataclass, replace

import pytest

from convoy_runtime.engine.counters import LockedCounters


@dataclass(frozen=True, slots=True)
class _Stats:
    sent: int = 0
    dropped: int = 0
    cpu_s: float = 0.0
    last_error: str = ""


def test_add_sums_each_named_field() -> None:
    counters = LockedCounters(_Stats())
    counters.add(sent=2, dropped=1)
    counters.add(sent=1, cpu_s=0.25)
    assert counters.snapshot() == _Stats(sent=3, dropped=1, cpu_s=0.25)


def test_update_replaces_the_record_in_one_step() -> None:
    counters = LockedCounters(_Stats(sent=4))
    counters.update(lambda s: replace(s, dropped=s.dropped + 1, last_error="timeout"))
    assert counters.snapshot() == _Stats(sent=4, dropped=1, last_error="timeout")


def test_a_snapshot_does_not_move_with_later_adds() -> None:
    counters = LockedCounters(_Stats())
    before = counters.snapshot()
    counters.add(sent=1)
    assert before.sent == 0
    assert counters.snapshot().sent == 1


def test_adds_from_several_threads_are_all_counted() -> None:
    counters = LockedCounters(_Stats())
    per_thread = 2000

    def bump() -> None:
        for _ in range(per_thread):
            counters.add(sent=1, dropped=1)

    threads = [threading.Thread(target=bump) for _ in range(4)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(timeout=30.0)
    assert counters.snapshot() == _Stats(sent=4 * per_thread, dropped=4 * per_thread)


def test_an_unknown_field_is_an_error() -> None:
    counters = LockedCounters(_Stats())
    with pytest.raises(AttributeError):
        counters.add(recieved=1)
    assert counters.snapshot() == _Stats()


@dataclass
class _Mutable:
    sent: int = 0


@pytest.mark.parametrize("record", [_Mutable(), {"sent": 0}, _Stats],
                         ids=["mutable dataclass", "dict", "the class itself"])
def test_only_a_frozen_dataclass_instance_is_taken(record: object) -> None:
    with pytest.raises(TypeError, match="frozen dataclass instance"):
        LockedCounters(record)  # type: ignore[type-var]
