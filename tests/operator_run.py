"""One short recorded demo run shared by the operator tests (status, record/replay, report).

Not a test module: :func:`shared_live_run` starts ``convoy demo`` (leader + 2 followers) in a
subprocess, records it with ``convoy record`` against the demo's router (stopped with SIGINT,
as Ctrl-C would), and asks ``convoy status`` about it while it runs. The result is cached for
the whole test session, so every operator test module reuses the same run.
"""

from __future__ import annotations

import contextlib
import json
import re
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from tests.conftest import REPO_ROOT, subprocess_env, wait_until

DEMO_DURATION_S = 14.0
FOLLOWERS = 2
ROBOTS = [f"r{i}" for i in range(FOLLOWERS + 1)]


@dataclass
class LiveRun:
    """What the shared run produced."""

    out_dir: Path
    mcap: Path
    endpoint: str
    status: dict[str, Any]
    """``convoy status --json --robot r0 ...`` while the convoy ran."""
    status_rc: int
    absent_rc: int
    absent_stderr: str
    record_rc: int
    record_stdout: str


_CACHE: dict[str, LiveRun] = {}


def _cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "convoy_runtime.cli", *args]


def _run(argv: list[str], timeout_s: float) -> subprocess.CompletedProcess[str]:
    return subprocess.run(argv, capture_output=True, text=True, timeout=timeout_s,
                          env=subprocess_env(), cwd=REPO_ROOT, stdin=subprocess.DEVNULL,
                          check=False)


def _stop(popen: subprocess.Popen[Any], sig: int = signal.SIGTERM) -> None:
    if popen.poll() is None:
        with contextlib.suppress(ProcessLookupError):
            popen.send_signal(sig)
        try:
            popen.wait(timeout=10)
        except subprocess.TimeoutExpired:
            popen.kill()
            popen.wait(timeout=5)


def shared_live_run(root: Path) -> LiveRun:
    """The session's recorded demo run (made on first call, in ``root``)."""
    if "run" in _CACHE:
        return _CACHE["run"]
    out_dir = root / "demo"
    mcap = root / "run.mcap"
    env = subprocess_env()
    demo = subprocess.Popen(
        _cli("demo", "--headless", "--followers", str(FOLLOWERS), "--duration",
             str(DEMO_DURATION_S), "--out", str(out_dir)),
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, stdin=subprocess.DEVNULL,
        env=env, cwd=REPO_ROOT)
    recorder = None
    try:
        world_toml = out_dir / "config" / "world.toml"
        assert wait_until(world_toml.exists, timeout_s=30), "the demo wrote no config"
        found = re.search(r"tcp/127\.0\.0\.1:\d+", world_toml.read_text())
        assert found is not None, world_toml.read_text()
        endpoint = found.group(0)
        port = int(endpoint.rsplit(":", 1)[1])
        from convoy_runtime.engine.proc import wait_for_port

        assert wait_for_port("127.0.0.1", port, timeout_s=20), "the demo's router is not up"
        recorder = subprocess.Popen(_cli("record", str(mcap), "--connect", endpoint),
                                    stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                    stdin=subprocess.DEVNULL, text=True, env=env,
                                    cwd=REPO_ROOT)
        robot_args = [a for r in ROBOTS for a in ("--robot", r)]
        status: dict[str, Any] = {}
        status_rc = -1
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:
            done = _run(_cli("status", "--connect", endpoint, "--json", *robot_args), 30)
            status_rc = done.returncode
            if done.stdout.strip():
                status = json.loads(done.stdout)
            states = [r.get("state") for r in status.get("robots", [])]
            if status_rc == 0 and states.count("RUNNING") == len(ROBOTS):
                break
            time.sleep(1.0)
        absent = _run(_cli("status", "--connect", endpoint, "--robot", "ghost", "--wait", "0.5"),
                      30)
        demo.wait(timeout=DEMO_DURATION_S + 60)
        _stop(recorder, signal.SIGINT)
        record_stdout = recorder.stdout.read() if recorder.stdout else ""
        run = LiveRun(out_dir, mcap, endpoint, status, status_rc, absent.returncode,
                      absent.stderr, recorder.returncode, record_stdout)
    finally:
        if recorder is not None:
            _stop(recorder, signal.SIGINT)
            for stream in (recorder.stdout, recorder.stderr):
                if stream is not None:
                    stream.close()
        _stop(demo)
    _CACHE["run"] = run
    return run
