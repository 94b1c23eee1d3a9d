"""One short recorded demo run shared by the operator tests (status, record/replay, report).

Not a test module: :func:`shared_live_run` starts ``convoy demo --record`` (leader + 2
followers) in a subprocess, takes the router's endpoint from the first line the demo prints,
records it with ``convoy record`` against that endpoint (stopped with SIGINT, as Ctrl-C would),
and asks ``convoy status`` about it while it runs. The result is cached for
the whole test session, so every operator test module reuses the same run.
"""

from __future__ import annotations

import json
import re
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from tests.conftest import REPO_ROOT, start_process, stop_process, subprocess_env, wait_until

DEMO_DURATION_S = 14.0
FOLLOWERS = 2
ROBOTS = [f"r{i}" for i in range(FOLLOWERS + 1)]


@dataclass
class LiveRun:
    """What the shared run produced."""

    out_dir: Path
    mcap: Path
    endpoint: str
    """The endpoint named by the demo's first line."""
    first_line: str
    config_endpoint: str
    """The endpoint in the world's config file (what the processes were given)."""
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


def shared_live_run(root: Path) -> LiveRun:
    """The session's recorded demo run (made on first call, in ``root``)."""
    if "run" in _CACHE:
        return _CACHE["run"]
    out_dir = root / "demo"
    mcap = root / "run.mcap"
    root.mkdir(parents=True, exist_ok=True)
    with (root / "demo.stdout").open("w") as demo_out:
        demo = start_process(
            _cli("demo", "--headless", "--record", "--followers", str(FOLLOWERS), "--duration",
                 str(DEMO_DURATION_S), "--out", str(out_dir)),
            stdout=demo_out, stderr=subprocess.DEVNULL)
    recorder = None
    try:
        printed = root / "demo.stdout"
        assert wait_until(lambda: "\n" in printed.read_text(), timeout_s=30), \
            "the demo printed nothing"
        first_line = printed.read_text().splitlines()[0]
        found = re.search(r"tcp/127\.0\.0\.1:\d+", first_line)
        assert found is not None, first_line
        endpoint = found.group(0)
        world_toml = out_dir / "config" / "world.toml"
        configured = re.search(r"tcp/127\.0\.0\.1:\d+", world_toml.read_text())
        assert configured is not None, world_toml.read_text()
        port = int(endpoint.rsplit(":", 1)[1])
        from convoy_runtime.engine.proc import wait_for_port

        assert wait_for_port("127.0.0.1", port, timeout_s=20), "the demo's router is not up"
        recorder = start_process(_cli("record", str(mcap), "--connect", endpoint),
                                 stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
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
        stop_process(recorder, grace_s=10.0, sig=signal.SIGINT)
        record_stdout = recorder.stdout.read() if recorder.stdout else ""
        run = LiveRun(out_dir, mcap, endpoint, first_line, configured.group(0), status,
                      status_rc, absent.returncode, absent.stderr, recorder.returncode,
                      record_stdout)
    finally:
        if recorder is not None:
            stop_process(recorder, grace_s=10.0, sig=signal.SIGINT)
            for stream in (recorder.stdout, recorder.stderr):
                if stream is not None:
                    stream.close()
        stop_process(demo, grace_s=10.0)
    _CACHE["run"] = run
    return run
