"""The robot agent and both lockstep harnesses step one follower core (issue 15).

One change injected into :class:`convoy_runtime.engine.follower.FollowerCore` (a core that
never lets the robot move) shows in the agent's follower, in the lockstep benchmark and in the
topology lockstep alike; and none of the three builds a controller or runs a manoeuvre itself.
"""

from __future__ import annotations

import ast
from collections.abc import Iterator
from pathlib import Path

import pytest

from convoy_runtime.engine.follower import FollowerCore, FollowerStep, FollowerTick
from convoy_runtime.tools.sim.lockstep import run_lockstep
from convoy_runtime.tools.sim.scenario import Scenario
from convoy_runtime.tools.sim.topology_lockstep import run_topology_lockstep
from tests.follower_run import follower_behind, speed_after_two_ticks

pytestmark = pytest.mark.timeout(120)

ROOT = Path(__file__).resolve().parents[2]
SHELLS = ("robots/follower.py", "convoy_runtime/tools/sim/lockstep.py",
          "convoy_runtime/tools/sim/topology_lockstep.py")
# The parts of the per-tick decision: a shell that imports one of them decides on its own.
DECISION_PARTS = {"make_controller", "FollowerController", "FollowerInputs", "Manoeuvre",
                  "shifted_pose", "join_ready", "nearest_on_path", "measure_on_path",
                  "pull_out_wait_s"}


@pytest.fixture
def frozen_core(monkeypatch: pytest.MonkeyPatch) -> Iterator[list[FollowerTick]]:
    """The injected change: the core's every step commands a stop. Yields the ticks seen."""
    seen: list[FollowerTick] = []

    def step(self: FollowerCore, tick: FollowerTick) -> FollowerStep:
        seen.append(tick)
        return FollowerStep(0.0, 0.0, None, None, False, False)

    monkeypatch.setattr(FollowerCore, "step", step)
    yield seen


def _agent_speed() -> float:
    """r2's follower, 1.5 m behind r1 driving at 0.2 m/s: its speed after two ticks."""
    with follower_behind(ahead_m=1.5, v_mps=0.2) as (role, _):
        return speed_after_two_ticks(role, 0.2)


def _short_scenario() -> Scenario:
    return Scenario.model_validate({
        "name": "short", "followers": 2, "delay_s": 1.0, "dt_s": 0.01,
        "limits": {"v_max_mps": 0.5, "omega_max_radps": 2.0, "a_max_mps2": 0.5,
                   "alpha_max_radps2": 4.0, "lag_s": 0.05},
        "leader": [{"v_mps": 0.3, "omega_radps": 0.2, "duration_s": 6.0}],
    })


def _followers_travelled_m(res: object) -> float:
    x, y = res.x_m, res.y_m  # type: ignore[attr-defined]
    return float(min(abs(x[i, -1] - x[i, 0]) + abs(y[i, -1] - y[i, 0])
                     for i in range(1, x.shape[0])))


def test_the_agent_steps_the_core() -> None:
    assert _agent_speed() > 0.1


def test_the_agent_fails_with_the_injected_change(frozen_core: list[FollowerTick]) -> None:
    assert _agent_speed() == 0.0
    assert frozen_core and frozen_core[-1].t_s is not None


def test_the_lockstep_steps_the_core() -> None:
    assert _followers_travelled_m(run_lockstep(_short_scenario(), "default")) > 1.0


def test_the_lockstep_fails_with_the_injected_change(frozen_core: list[FollowerTick]) -> None:
    res = run_lockstep(_short_scenario(), "default")
    # The column starts at 0.3 m/s: a follower that commands stops brakes within 1 s.
    assert _followers_travelled_m(res) < 0.3
    assert res.cmd_v_mps[1:, 1:-1].max() == 0.0
    assert len(frozen_core) == res.control_calls


def test_the_topology_lockstep_steps_the_core() -> None:
    assert _followers_travelled_m(run_topology_lockstep("split")) > 2.0


def test_the_topology_lockstep_fails_with_the_injected_change(
        frozen_core: list[FollowerTick]) -> None:
    res = run_topology_lockstep("split")
    # r0 drives the profile; every other robot's core commands stops from the first tick.
    assert float(res.x_m[1:, -1].max() - res.x_m[1:, 0].max()) < 0.3
    assert frozen_core


@pytest.mark.parametrize("path", SHELLS)
def test_no_shell_decides_on_its_own(path: str) -> None:
    tree = ast.parse((ROOT / path).read_text(), path)
    imported = {alias.asname or alias.name for node in ast.walk(tree)
                if isinstance(node, ast.ImportFrom) for alias in node.names}
    assert not imported & DECISION_PARTS, f"{path} imports {sorted(imported & DECISION_PARTS)}"


def test_one_place_builds_a_follower_controller() -> None:
    callers = []
    for package in ("convoy_runtime", "robots", "offboard", "protocols"):
        for file in (ROOT / package).rglob("*.py"):
            rel = file.relative_to(ROOT).as_posix()
            if rel.startswith("convoy_runtime/engine/control/"):
                continue  # where make_controller is defined
            for node in ast.walk(ast.parse(file.read_text(), rel)):
                if isinstance(node, ast.Call) and getattr(node.func, "id", None) in (
                        "make_controller", "FollowerController"):
                    callers.append(rel)
    assert callers == ["convoy_runtime/engine/follower.py"]
