"""docker/docker-compose.firmware.yml: the compose fleet's world on real firmware, proven
without a Docker engine (as tests/integration/test_compose.py does for the base file)."""

from __future__ import annotations

import os
import shlex
import shutil
import socket
import time
from pathlib import Path
from typing import Any

import pytest

yaml = pytest.importorskip("yaml", reason="PyYAML (test extra) parses the compose file")

from convoy_runtime.engine.proc import ProcessGroup  # noqa: E402
from tests.integration.test_compose import COMPOSE, LocalFleet, load_compose  # noqa: E402
from tests.repo.test_dockerfiles import parse_dockerfile  # noqa: E402

OVERRIDE = COMPOSE.parent / "docker-compose.firmware.yml"
DOCKERFILE = COMPOSE.parent / "Dockerfile.firmware"


def merged() -> dict[str, Any]:
    """The base compose file with the override merged in, as ``docker compose -f -f`` does
    for these keys (mappings merge, the rest replaces)."""
    base = load_compose()
    override = yaml.safe_load(OVERRIDE.read_text())
    for name, svc in override["services"].items():
        assert name in base["services"], f"the override adds a service {name}"
        target = base["services"][name]
        for key, value in svc.items():
            if isinstance(value, dict) and isinstance(target.get(key), dict):
                target[key] = {**target[key], **value}
            else:
                target[key] = value
    return base


def test_override_runs_the_world_from_the_firmware_image() -> None:
    compose = merged()
    override = yaml.safe_load(OVERRIDE.read_text())
    assert list(override["services"]) == ["world"], "only the world changes"
    world = compose["services"]["world"]
    assert world["build"]["dockerfile"] == "docker/Dockerfile.firmware"
    env = world["environment"]
    assert env["CONVOY_BOARD"] == "firmware"
    assert env["CONVOY_FLEET"] == "demo", "the base file's environment is kept"
    # The image puts the ELF and the bridge where the environment says.
    instructions = parse_dockerfile(DOCKERFILE)
    copied = [i for i in instructions if i.keyword == "COPY" and i.flags.get("from") == "firmware"]
    assert len(copied) == 1
    words = shlex.split(copied[0].args)
    dest = words[-1]
    names = {Path(w).name for w in words[:-1]}
    for key in ("CONVOY_FIRMWARE__ELF", "CONVOY_FIRMWARE__BRIDGE"):
        assert Path(env[key]).parent == Path(dest) and Path(env[key]).name in names
    context = (COMPOSE.parent / world["build"]["context"]).resolve()
    for ins in instructions:
        if ins.keyword == "COPY" and "from" not in ins.flags:
            for source in shlex.split(ins.args)[:-1]:
                assert (context / source).exists(), f"Dockerfile.firmware:{ins.line}: {source}"
    assert any("make -C robots/firmware" in i.args and "bridge" in i.args
               for i in instructions if i.keyword == "RUN")
    assert any("libsimavr2" in i.args for i in instructions if i.keyword == "RUN")
    assert [i.args for i in instructions if i.keyword == "USER"][-1] not in ("root", "0")


@pytest.mark.integration
@pytest.mark.timeout(120)
@pytest.mark.skipif(
    shutil.which("avr-gcc") is None or not Path("/usr/include/simavr/sim_avr.h").exists(),
    reason="needs gcc-avr, avr-libc and libsimavr-dev",
)
def test_world_service_serves_firmware_boards(tmp_path: Path) -> None:
    from convoy_runtime.tools.sim.firmware_board import build_firmware
    from protocols.arduino_link import FrameDecoder, Hello

    elf, bridge = build_firmware()
    compose = merged()
    fleet = LocalFleet(compose, tmp_path)
    env = fleet.env("world")
    # the image's paths, here the locally built firmware and bridge
    env["CONVOY_FIRMWARE__ELF"] = str(elf)
    env["CONVOY_FIRMWARE__BRIDGE"] = str(bridge)
    group = ProcessGroup(log_dir=tmp_path / "logs")
    try:
        # the world joins the bus before it serves its devices: the router first
        group.start("router", fleet.command("router"), env=fleet.env("router"))
        world = group.start("world", fleet.command("world"), env={**os.environ, **env})
        port = fleet.host_port[("world", 7102)]  # r1's board
        deadline = time.monotonic() + 60.0
        sock = None
        while sock is None:
            assert world.alive, (tmp_path / "logs" / "world.log").read_text()[-2000:]
            try:
                sock = socket.create_connection(("127.0.0.1", port), timeout=1.0)
            except OSError:
                assert time.monotonic() < deadline, "the world never listened"
                time.sleep(0.3)
        with sock:
            sock.settimeout(0.2)
            raw = bytearray()
            hello = None
            decoder = FrameDecoder()
            end = time.monotonic() + 10.0
            while hello is None and time.monotonic() < end:
                try:
                    data = sock.recv(4096)
                except TimeoutError:
                    continue
                raw += data
                hello = next((f for f in decoder.feed(data) if isinstance(f.frame, Hello)), None)
        assert hello is not None, f"no HELLO: {bytes(raw)[:64]!r}"
        # The firmware (not the Python model) sends a delimiter before its HELLO.
        assert raw[0] == 0 and hello.frame.fw_major == 0 and hello.frame.fw_minor == 1
    finally:
        group.stop_all(grace_s=5.0)
    log = (tmp_path / "logs" / "world.log").read_text()
    assert "firmware board fault" not in log, log[-2000:]
