"""The message models build their validators when first used, not at import: a robot loads
every model of the protocol but validates a handful of them (``docs/performance.md``)."""

from __future__ import annotations

import subprocess
import sys

_PROBE = """
import protocols.messages as m
from protocols.codec import decode, encode

models = [getattr(m, n) for n in dir(m)
          if isinstance(getattr(m, n), type) and issubclass(getattr(m, n), m.BaseModel)
          and getattr(m, n) is not m.BaseModel]
# Pose2D and Twist2D are built by the default values (instances) other models declare.
built = sorted(c.__name__ for c in models if c.__pydantic_complete__)
assert built == ["Pose2D", "Twist2D"], f"built at import: {built}"
msg = m.PoseEstimate(pose=m.Pose2D(x_m=1.0), sender="r1", stamp_ns=5)
assert decode(encode(msg), m.PoseEstimate) == msg
assert m.PoseEstimate.__pydantic_complete__
assert not m.OccupancyGrid.__pydantic_complete__
print("ok")
"""


def test_models_are_built_on_first_use_only() -> None:
    out = subprocess.run([sys.executable, "-c", _PROBE], capture_output=True, text=True,
                         timeout=60)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "ok"
