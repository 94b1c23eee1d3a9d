"""The named tuples of a driving tick are whole (the hot path builds them with
``tuple.__new__``, which checks neither the number of fields nor their order)."""

from __future__ import annotations

import pytest

from convoy_runtime.engine.control.guard import Body, GuardOutput, SafetyGuard
from convoy_runtime.engine.control.history import PathLookup
from convoy_runtime.engine.control.laws import (
    FollowerCommand,
    FollowerInputs,
    LawOutput,
    PathPoint,
    TrackingLaw,
)
from convoy_runtime.engine.follower import ControllerSpec, FollowerCore, FollowerStep, FollowerTick

pytestmark = pytest.mark.timeout(20)


def _core() -> FollowerCore:
    core = FollowerCore(ControllerSpec(delay_s=1.0, guard_distance_m=0.31, v_max_mps=0.5,
                                       omega_max_radps=2.0, a_max_mps2=0.5,
                                       alpha_max_radps2=4.0))
    # The predecessor drove straight along x at 0.2 m/s for 4 s and is now at x = 1.6 m.
    for k in range(81):
        t = -3.2 + 0.05 * k
        core.add(t, 0.2 * (t + 7.2), 0.0, 0.0, 0.2, 0.0)
    core.backfilled = True
    return core


def test_a_driving_tick_builds_whole_tuples(monkeypatch: pytest.MonkeyPatch) -> None:
    seen: list[tuple] = []

    def spy(cls: type, name: str) -> None:
        orig = getattr(cls, name)

        def wrapped(*args: object, **kwargs: object) -> object:
            out = orig(*args, **kwargs)
            seen.append(out)
            return out

        monkeypatch.setattr(cls, name, wrapped)

    spy(TrackingLaw, "command")
    spy(SafetyGuard, "apply")
    core = _core()
    spy(type(core.controller), "step")
    spy(type(core.controller.history), "smoothed_at")
    bodies = [Body(1.6, 0.0, 0.0, 0.2), Body(3.0, 1.0, 1.0, 0.0)]
    out = core.step(FollowerTick(0.8, 0.01, 0.0, 0.2, 0.0, 0.8, 0.8, bodies))
    assert isinstance(out, FollowerStep) and len(out) == len(FollowerStep._fields)
    assert out.v_mps > 0.0 and out.gap_m == pytest.approx(0.8, abs=1e-3)
    assert isinstance(out.reference, PathPoint) and len(out.reference) == 5
    kinds = {type(x) for x in seen}
    assert {LawOutput, GuardOutput, FollowerCommand, PathLookup} <= kinds
    for x in seen:
        assert len(x) == len(type(x)._fields), type(x).__name__
    law_out = next(x for x in seen if isinstance(x, LawOutput))
    assert isinstance(law_out.reference, PathPoint) and len(law_out.reference) == 5
    assert len(FollowerInputs(0.0, 0.0, 0.0)) == len(FollowerInputs._fields)
