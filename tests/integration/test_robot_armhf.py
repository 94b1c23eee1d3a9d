"""The robot side on an emulated Raspberry Pi: the real bundle, the real install.sh, and a
follower agent in an armhf Debian bookworm userland under qemu (Cortex-A7) following a leader
on this host.

What it proves: the armv7l wheels install offline on Raspberry Pi OS 12's userland, install.sh
works where systemd and udev do not run (an image build; both are stood in for by stubs that
record their calls), ``convoy doctor`` is on the PATH and judges the robot, and the emulated
follower joins a fleet on the host (router, world, leader) and follows (RUNNING, a sane gap, no
collision) and exits 0 on SIGTERM.

Skips, saying why, where ARM binaries cannot be run (no root, no binfmt_misc, no qemu). The
armhf root filesystem is made once (minutes) and cached (see tests/armhf.py).
"""

from __future__ import annotations

import json
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from convoy_runtime.tools.launch import Fleet, FleetOptions, plan_fleet
from tests import armhf
from tests.conftest import start_process, stop_process

pytestmark = [pytest.mark.slow, pytest.mark.integration, pytest.mark.timeout(3000)]

REFERENCE_LOOP = (
    "import time\n"
    "t = time.process_time()\n"
    "s = 0\n"
    "for i in range(1_000_000):\n"
    "    s += i * i\n"
    "print(time.process_time() - t)\n"
)
"""A fixed pure-Python loop: its CPU time here and under the emulation gives the emulation's
slowdown, and timed on a real Pi it carries the agent's emulated CPU over to the Pi."""

STUB = """#!/bin/sh
# Stands in for {name} (not installed in a minbase userland; not running in an image build).
echo "{name} $*" >> /var/log/convoy-stubs.log
case "$*" in
  is-system-running) echo offline; exit 1 ;;
  "control --ping") exit 1 ;;
esac
exit 0
"""


def _run(argv: list[str], *, timeout_s: float) -> subprocess.CompletedProcess[str]:
    return subprocess.run(argv, capture_output=True, text=True, timeout=timeout_s, check=False)


def test_a_follower_on_an_emulated_pi_follows_a_leader_on_this_host(
        tmp_path: Path, record_property: pytest.RecordProperty) -> None:
    reason = armhf.why_not_available()
    if reason is not None:
        pytest.skip(f"cannot run ARM binaries here: {reason}")
    timings: dict[str, float] = {}
    import resource

    cpu_before = resource.getrusage(resource.RUSAGE_CHILDREN)

    def lap(name: str, started: float) -> None:
        timings[name] = round(time.monotonic() - started, 1)

    with armhf.arm_binfmt():
        t = time.monotonic()
        rootfs, _ = armhf.ensure_rootfs(log=tmp_path / "debootstrap.log")
        lap("rootfs", t)

        t = time.monotonic()
        bundle = tmp_path / "convoy-pi"
        built = _run([sys.executable, "-m", "convoy_runtime.cli", "bundle", "--platform",
                      "linux_armv7l", "--python", "3.11", "--out", str(bundle)], timeout_s=600)
        assert built.returncode == 0, built.stdout + built.stderr
        lap("bundle", t)

        with armhf.Overlay(rootfs, tmp_path / "pi") as pi:
            shutil.copytree(bundle, pi.root / "root/convoy-pi")
            for name in ("systemctl", "udevadm"):
                stub = pi.root / "usr/local/sbin" / name
                stub.parent.mkdir(parents=True, exist_ok=True)
                stub.write_text(STUB.format(name=name))
                stub.chmod(0o755)

            t = time.monotonic()
            inst = _run(pi.command(["bash", "/root/convoy-pi/deploy/install.sh"]),
                        timeout_s=1500)
            lap("install", t)
            assert inst.returncode == 0, inst.stdout + inst.stderr
            stub_calls = (pi.root / "var/log/convoy-stubs.log").read_text().splitlines()
            assert "systemctl enable convoy-agent.service" in stub_calls, stub_calls
            assert not [c for c in stub_calls if "daemon-reload" in c or "restart" in c
                        or c.startswith("udevadm control --reload")], stub_calls
            assert "systemd is not running here" in inst.stdout
            assert any(line.startswith("convoy:") for line in
                       (pi.root / "etc/passwd").read_text().splitlines())
            assert (pi.root / "usr/local/bin/convoy").is_symlink()

            # The installed template names /dev/convoy-arduino, which this "Pi" lacks.
            t = time.monotonic()
            doctor = _run(pi.command(["convoy", "doctor", "--json"]), timeout_s=600)
            lap("doctor", t)
            assert doctor.returncode == 1, doctor.stdout + doctor.stderr
            report = json.loads(doctor.stdout)
            assert report["platform"] == "Linux armv7l" and report["python"].startswith("3.11")
            assert report["packages"]["numpy"] is None
            assert report["robot"]["needs"]["serial"] == {"port": "/dev/convoy-arduino",
                                                          "present": False}

            plan = plan_fleet(FleetOptions(followers=1, camera=False, delay_s=2.0,
                                           start_delay_s=2.0), tmp_path / "fleet")
            fleet = Fleet(plan, agents=["r0"])  # router, world and the leader on this host
            agent: subprocess.Popen[bytes] | None = None
            log_path = tmp_path / "r1-armhf.log"
            try:
                fleet.start(timeout_s=60.0)
                robot_toml = pi.root / "etc/convoy/robot.toml"
                robot_toml.write_text(plan.config_files["r1"].read_text())
                robot_toml.chmod(0o644)

                t = time.monotonic()
                doctor = _run(pi.command(["convoy", "doctor", "--json", "--endpoint",
                                          plan.router_endpoint, "--timeout-s", "20"]),
                              timeout_s=600)
                lap("doctor_router", t)
                assert doctor.returncode == 0, doctor.stdout + doctor.stderr
                assert json.loads(doctor.stdout)["router"]["zenoh"] is True

                t = time.monotonic()
                # As the unit runs it: /opt/convoy/venv/bin/convoy agent, user convoy.
                # A Pi runs its agent alone; here the emulated one shares two cores with
                # the host side of the fleet (and whatever else runs), so it gets their
                # priority back (nice -10), as a dedicated CPU would give it.
                agent = start_process(
                    ["nice", "-n", "-10", *pi.command(
                        ["/opt/convoy/venv/bin/convoy", "agent", "--config",
                         "/etc/convoy/robot.toml"],
                        env={"QEMU_CPU": "cortex-a7", "PYTHONUNBUFFERED": "1"},
                        user="convoy")],
                    log_path=log_path)
                assert fleet.wait_for(lambda: fleet.view.states().get("r1") == "RUNNING"
                                      or agent.poll() is not None, timeout_s=600), (
                    f"r1 did not start: {fleet.view.states()}\n{log_path.read_text()}")
                assert agent.poll() is None, log_path.read_text()
                lap("agent_to_running", t)

                # Follow for a while: the leader drives its course, r1 keeps its gap.
                gaps: list[float] = []
                start_xy = fleet.view.position_at("r1", time.monotonic())

                def sample() -> bool:
                    st = fleet.view.status.get("r1")
                    if st is not None and st.gap_m is not None:
                        gaps.append(st.gap_m)
                    return False

                import psutil

                emulated = psutil.Process(agent.pid)  # chroot and setpriv exec: the qemu process
                cpu0 = emulated.cpu_times()
                t_cpu = time.monotonic()
                fleet.wait_for(sample, timeout_s=20.0, period_s=0.5)
                cpu1 = emulated.cpu_times()
                agent_cpu = 100.0 * ((cpu1.user - cpu0.user) + (cpu1.system - cpu0.system)) \
                    / (time.monotonic() - t_cpu)
                end_xy = fleet.view.position_at("r1", time.monotonic())
                states = fleet.view.states()
                if states.get("r1") != "RUNNING":
                    pytest.fail(f"r1 left RUNNING: {states}; its log:\n{log_path.read_text()}")
                assert start_xy is not None and end_xy is not None
                moved_m = ((end_xy[0] - start_xy[0]) ** 2 + (end_xy[1] - start_xy[1]) ** 2) ** 0.5
                assert moved_m > 0.5, f"r1 moved {moved_m:.2f} m in 20 s"
                assert gaps, "r1 reported no gap"
                assert min(gaps) >= 0.15 and max(gaps) < 1.5, gaps
                assert not fleet.view.collisions

                t = time.monotonic()
                agent.send_signal(signal.SIGTERM)
                code = agent.wait(timeout=60)
                lap("sigterm_exit", t)
                assert code == 0, log_path.read_text()
            finally:
                if agent is not None:
                    stop_process(agent, grace_s=30.0)
                fleet.close()

            # The emulation's slowdown on a fixed loop, next to the agent's emulated CPU.
            ref_host = float(_run([sys.executable, "-c", REFERENCE_LOOP], timeout_s=300).stdout)
            ref_arm = float(_run(pi.command(["python3", "-c", REFERENCE_LOOP],
                                            env={"QEMU_CPU": "cortex-a7"}),
                                 timeout_s=600).stdout)
    cpu_after = resource.getrusage(resource.RUSAGE_CHILDREN)
    children_cpu_s = (cpu_after.ru_utime - cpu_before.ru_utime) + \
        (cpu_after.ru_stime - cpu_before.ru_stime)
    figures = {"timings_s": timings, "children_cpu_s": round(children_cpu_s, 1), "agent_cpu_percent_emulated": round(agent_cpu, 1),
               "reference_loop_s": {"host": round(ref_host, 3), "cortex_a7_emulated":
                                    round(ref_arm, 3)},
               "gap_m": [round(min(gaps), 3), round(max(gaps), 3)], "moved_m": round(moved_m, 2)}
    record_property("armhf", figures)
    (tmp_path / "armhf-figures.json").write_text(json.dumps(figures, indent=2))
    print(f"armhf figures: {json.dumps(figures)}", file=sys.stderr)
