"""The message models no robot uses build their validators when first used, not at import;
every model a robot sends or receives is built at import, so no message a robot handles (an
ESTOP, for one) waits for its validator to be built (``docs/performance.md``)."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

NEVER_ON_A_ROBOT = ("Goal", "GoalList", "GoalStatus", "MapSaveReply", "OccupancyGrid",
                    "GroundTruth", "SimEvent", "SimControl")

_PROBE = """
import sys
import protocols.messages as m
from protocols.codec import decode, encode

never = set(sys.argv[1:])
models = {n: getattr(m, n) for n in dir(m)
          if isinstance(getattr(m, n), type) and issubclass(getattr(m, n), m.BaseModel)
          and getattr(m, n) is not m.BaseModel}
assert never <= set(models), never - set(models)
built = {n for n, c in models.items() if c.__pydantic_complete__}
assert not built & never, f"built at import: {sorted(built & never)}"
assert built == set(models) - never, f"not built at import: {sorted(set(models) - never - built)}"
# Still the same models once used.
ev = m.SimEvent(kind=m.SimEventKind.COLLISION_ROBOT, robots=("r1", "r2"), sender="world", stamp_ns=5)
assert decode(encode(ev), m.SimEvent) == ev and m.SimEvent.__pydantic_complete__
assert m.SimEvent.model_config["frozen"] and m.SimEvent.model_config["extra"] == "forbid"
print("ok")
"""


def test_only_the_models_no_robot_uses_are_built_on_first_use() -> None:
    out = subprocess.run([sys.executable, "-c", _PROBE, *NEVER_ON_A_ROBOT],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "ok"


def test_no_robot_module_uses_a_model_left_to_build_on_first_use() -> None:
    root = Path(__file__).resolve().parents[2] / "robots"
    used: dict[str, set[str]] = {}
    for path in sorted(root.glob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and node.module == "protocols.messages":
                for alias in node.names:
                    used.setdefault(alias.name, set()).add(path.name)
    assert used, "no robot module imports protocols.messages?"
    assert not {n: used[n] for n in NEVER_ON_A_ROBOT if n in used}
