"""The start / close life cycle the launchers share (convoy_runtime.engine.proc.Lifecycle)."""

from __future__ import annotations

import pytest

from convoy_runtime.engine.proc import Lifecycle


class _Thing(Lifecycle):
    def __init__(self, *, fail: bool = False) -> None:
        self.fail = fail
        self.calls: list[str] = []

    def start(self) -> None:
        self.calls.append("start")
        if self.fail:
            raise RuntimeError("half-way")

    def close(self) -> None:
        self.calls.append("close")


def test_entering_starts_and_leaving_closes() -> None:
    with _Thing() as thing:
        assert thing.calls == ["start"]
    assert thing.calls == ["start", "close"]


def test_a_start_that_fails_closes_what_it_brought_up_and_raises() -> None:
    thing = _Thing(fail=True)
    with pytest.raises(RuntimeError, match="half-way"), thing:
        pytest.fail("the body must not run after a failed start")
    assert thing.calls == ["start", "close"]
