"""The code passes its own linters: ruff (style and bugs) and mypy (types), as configured in
pyproject.toml."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
PACKAGES = ("convoy_runtime", "robots", "protocols", "offboard")


def _run(argv: list[str]) -> subprocess.CompletedProcess[str]:
    return subprocess.run(argv, cwd=REPO, capture_output=True, text=True, timeout=240,
                          check=False)


def test_ruff_finds_nothing() -> None:
    ruff = shutil.which("ruff")
    if ruff is None:
        pytest.skip("ruff is not installed (the test extra provides it)")
    result = _run([ruff, "check", "--no-cache", "."])
    assert result.returncode == 0, result.stdout + result.stderr


@pytest.mark.timeout(300)
def test_mypy_finds_nothing(tmp_path: Path) -> None:
    pytest.importorskip("mypy", reason="mypy is not installed (the test extra provides it)")
    result = _run([sys.executable, "-m", "mypy", "--cache-dir", str(tmp_path / "mypy"),
                   *PACKAGES])
    assert result.returncode == 0, result.stdout + result.stderr
