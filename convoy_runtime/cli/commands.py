"""Commands registered on the ``convoy`` app beyond the setup ones in :mod:`.main`.

Imported by :func:`convoy_runtime.cli.main.main` before the app runs; each command imports its
implementation lazily.
"""

from __future__ import annotations

import threading
from pathlib import Path
from typing import Annotated

import typer

from convoy_runtime.cli.app import (
    RUN,
    app,
    bench_app,
    fail,
    print_result,
    run_process,
    setup_logging,
    with_progress,
)
from convoy_runtime.engine.errors import ConvoyError
from robots.agent_command import agent_command


def _run_agent(config: Path | None, metrics_out: Path | None) -> int:
    from robots.agent import run_agent

    return run_agent(config, metrics_out)


# Declared in robots/agent_command.py, which python -m robots.agent shares.
app.command("agent", rich_help_panel=RUN)(agent_command(_run_agent))


@app.command(rich_help_panel=RUN)
def world(
    config: Annotated[Path | None, typer.Option(help="The world's TOML file.")] = None,
) -> None:
    """Run the world simulator: robots with virtual Arduinos (and URGs), ground truth.

    Example: convoy world --config world.toml   (convoy config dump --role world > world.toml)
    """
    from convoy_runtime.tools.sim.world_config import WorldSettings
    from convoy_runtime.tools.sim.world_runner import run_world

    run_process(WorldSettings, config, run_world)


@app.command(rich_help_panel=RUN)
def demo(
    followers: Annotated[int, typer.Option(min=1, max=10, help="Followers behind the leader.")] = 4,
    duration: Annotated[
        float | None, typer.Option(help="Stop this many seconds after the fleet is up "
                                   "(default: course end).")
    ] = None,
    headless: Annotated[bool, typer.Option(help="No live table; progress lines only.")] = False,
    out: Annotated[
        Path | None, typer.Option(help="Output folder (default: ./convoy-run-<time>).")
    ] = None,
    controller: Annotated[
        str, typer.Option(help="Follower law: default, paper or direct.")
    ] = "default",
    delay: Annotated[float, typer.Option(help="The time delay T (s).")] = 3.0,
    k1: Annotated[float, typer.Option(help="Paper law gain k1.")] = 1.0,
    k2: Annotated[float, typer.Option(help="Paper law gain k2.")] = 1.0,
    seed: Annotated[int, typer.Option(help="Seed of the world's noise.")] = 0,
    check: Annotated[
        bool, typer.Option(help="Exit 1 unless every follower met the targets.")
    ] = False,
    secure: Annotated[
        bool, typer.Option(help="Mutual TLS + default-deny ACL (certificates in OUT/certs).")
    ] = False,
    topology: Annotated[
        bool, typer.Option(help="Leave, re-join at the tail, split and merge while driving "
                           "(a two-lap course).")
    ] = False,
    explore: Annotated[
        bool, typer.Option(help="The unknown room: the leader maps it and passes goals A-D "
                           "through the offboard service.")
    ] = False,
    world: Annotated[
        str, typer.Option(help="--explore's world: room (all in view from the start), office "
                          "(a partition hides goal A), or a map file.")
    ] = "room",
    kept_map: Annotated[
        Path | None, typer.Option("--map", help="--explore in a kept map (convoy map save, or "
                                  "OUT/kept-map of an earlier run): localise in it and plan "
                                  "the goals on it at once.")
    ] = None,
    firmware: Annotated[
        bool, typer.Option(help="Every robot's board runs the Uno firmware in simavr "
                           "(needs gcc-avr, libsimavr-dev) instead of its Python model.")
    ] = False,
    record: Annotated[
        bool, typer.Option(help="Record the whole run into OUT/run.mcap (as convoy record).")
    ] = False,
) -> None:
    """Run a whole convoy on this machine: router, world, leader and followers as processes.

    The first line names the router's endpoint: tcp/127.0.0.1:7447 when that port is free, so
    convoy status, record and viz work from another terminal as they are; OUT/report.html is
    the run's report page.

    Examples:

      convoy demo

      convoy demo --headless --duration 30 --out /tmp/run1

      convoy demo --controller paper --check

      convoy demo --secure

      convoy demo --topology       # leave, join, split, merge while driving

      convoy demo --explore        # map the unknown room, pass goals A-D

      convoy demo --explore --map /tmp/run1/kept-map   # again, in the map kept by run 1

      convoy demo --explore --world office --out /tmp/o1   # goal A hidden behind a partition

      convoy demo --firmware --headless   # the boards run the real firmware in simavr
      convoy demo --record --out /tmp/run1    # also /tmp/run1/run.mcap
    """
    from convoy_runtime.engine.proc import install_stop_signals
    from convoy_runtime.tools.demo import DemoOptions, demo_ok, run_demo

    setup_logging("WARNING")
    stop = threading.Event()
    install_stop_signals(stop)
    if topology and explore:
        fail("choose one of --topology and --explore")
    if firmware and explore:
        fail("--firmware runs the course demo; --explore keeps the Python boards")
    if kept_map is not None and not explore:
        fail("--map is a kept map for --explore")
    if world != "room" and not explore:
        fail("--world is the world of --explore")
    if topology and followers < 3:
        fail("--topology needs at least 3 followers")
    opts = DemoOptions(followers=followers, duration_s=duration, headless=headless, out_dir=out,
                       controller=controller, delay_s=delay, k1=k1, k2=k2, seed=seed,
                       secure=secure, topology=topology,
                       course="lab-loop" if topology else "lab",
                       board="firmware" if firmware else "python", record=record)
    try:
        if explore:
            from convoy_runtime.tools.explore import ExploreOptions, run_explore

            report = run_explore(ExploreOptions(
                followers=followers, out_dir=out, seed=seed, controller=controller,
                headless=headless, record=record, kept_map=kept_map, map_name=world), stop=stop)
        else:
            report = run_demo(opts, stop=stop)
    except (ConvoyError, RuntimeError) as exc:
        fail(str(exc), code=3)
    if check and not demo_ok(report):
        fail("the convoy missed its targets (cross-track ≤ 0.15 m, gap ≥ 0.15 m, no collision)",
             code=1)


@bench_app.command("bus")
def bench_bus(
    samples: Annotated[int, typer.Option(help="Messages per measurement.")] = 2000,
    as_json: Annotated[bool, typer.Option("--json", help="Print one JSON object.")] = False,
) -> None:
    """Bus latency against raw Zenoh through a router on loopback, codec costs, wire sizes.

    Example: convoy bench bus --json
    """
    from convoy_runtime.tools.bench.bus import print_bus_bench, run_bus_bench

    print_result(run_bus_bench(samples=samples), as_json, print_bus_bench)


@bench_app.command("control")
def bench_control(
    scenario: Annotated[
        str, typer.Option(help="A shipped scenario (figure8, figure8-noisy, corner, s-bend, "
                          "stop-and-go, hairpin, parked, crossing, column-30) or a path to a "
                          "scenario TOML file.")
    ] = "figure8",
    controller: Annotated[
        str, typer.Option(help="default, paper, direct, or all (side-by-side table).")
    ] = "default",
    as_json: Annotated[bool, typer.Option("--json", help="Print JSON.")] = False,
    plot: Annotated[
        Path | None, typer.Option(help="Draw paths and the last robot's speed to this PNG.")
    ] = None,
    seeds: Annotated[
        int, typer.Option(min=1, max=100, help="Also run this many seeds (from the scenario's) "
                          "and report each link's γ over them.")
    ] = 1,
    follows: Annotated[
        str | None, typer.Option(help="Override what the followers track: path (the "
                                 "references handed down the column) or pose (the "
                                 "predecessor's poses). Default: each law's own choice.")
    ] = None,
    body_guard: Annotated[
        bool, typer.Option(help="Let the guard keep clear of every robot body; "
                           "--no-body-guard: of the predecessor ahead only.")
    ] = True,
) -> None:
    """Lockstep simulation of the follower laws (no Zenoh): tracking, gaps, string stability.

    Examples:

      convoy bench control --scenario figure8 --controller all

      convoy bench control --scenario figure8-noisy --seeds 10

      convoy bench control --scenario figure8-noisy --follows pose

      convoy bench control --scenario my-course.toml --controller paper --json --plot out.png

      convoy bench control --scenario crossing --controller all --no-body-guard
    """
    from convoy_runtime.tools.bench.control import main as control_main

    if follows not in (None, "path", "pose"):
        fail(f"--follows must be path or pose, not {follows!r}")
    try:
        control_main(scenario, controller, as_json=as_json, plot=plot, seeds=seeds,
                     follows=follows, body_guard=body_guard)
    except ConvoyError as exc:
        fail(str(exc))


@bench_app.command("localization")
def bench_localization(
    followers: Annotated[int, typer.Option(min=1, max=50, help="Followers in the column.")] = 10,
    error_bound: Annotated[
        float, typer.Option(help="Largest acceptable position error of the last robot (m).")
    ] = 0.1,
    seed: Annotated[int, typer.Option(help="Noise seed.")] = 0,
    as_json: Annotated[bool, typer.Option("--json", help="Print JSON.")] = False,
    plot: Annotated[
        Path | None, typer.Option(help="Draw the error over time per robot to this PNG.")
    ] = None,
) -> None:
    """Follower EKFs down the column (the paper's Fig. 4): error per robot index.

    Example: convoy bench localization --followers 10 --error-bound 0.1 --plot fig4.png
    """
    from convoy_runtime.tools.bench.localization import main as loc_main

    loc_main(followers, error_bound, seed, as_json=as_json, plot=plot)


@bench_app.command("camera")
def bench_camera(
    frames: Annotated[int, typer.Option(min=1, help="Frames to render.")] = 200,
    width: Annotated[int | None, typer.Option(min=16, help="Image width (default: the "
                                              "world's [camera] width).")] = None,
    height: Annotated[int | None, typer.Option(min=16, help="Image height (default: the "
                                               "world's [camera] height).")] = None,
    rate_hz: Annotated[float | None, typer.Option(help="Frame rate the core share is given "
                                                  "for (default: the world's).")] = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print one JSON object.")] = False,
) -> None:
    """CPU time of one simulated camera frame (ray cast + JPEG) and the core share at a rate.

    Examples:

      convoy bench camera --json

      convoy bench camera --width 320 --height 240 --rate-hz 5
    """
    from convoy_runtime.tools.bench.camera import print_camera_bench, run_camera_bench

    if rate_hz is not None and rate_hz <= 0:
        fail(f"--rate-hz must be positive, not {rate_hz}")
    result = with_progress("rendering", frames, lambda progress: run_camera_bench(
        frames=frames, width=width, height=height, rate_hz=rate_hz, progress=progress),
        hidden=as_json)
    print_result(result, as_json, print_camera_bench)


@bench_app.command("scanner-clock")
def bench_scanner_clock(
    scans: Annotated[int, typer.Option(min=10, help="Scans to read (10 per second).")] = 300,
    drift_ppm: Annotated[float, typer.Option(help="How fast the virtual scanner's timer runs "
                                             "against the host clock (ppm).")] = 100.0,
    as_json: Annotated[bool, typer.Option("--json", help="Print one JSON object.")] = False,
) -> None:
    """How well scans are dated: by arrival, by the URG's time-stamp mode, and with drift.

    Examples:

      convoy bench scanner-clock

      convoy bench scanner-clock --scans 1200 --drift-ppm 50 --json
    """
    from convoy_runtime.tools.bench.scanner_clock import (
        print_scanner_clock_bench,
        run_scanner_clock_bench,
    )

    result = with_progress("reading scans", scans, lambda progress: run_scanner_clock_bench(
        scans=scans, drift_ppm=drift_ppm, progress=progress), hidden=as_json)
    print_result(result, as_json, print_scanner_clock_bench)


@bench_app.command("agent")
def bench_agent(
    duration: Annotated[float, typer.Option(help="Measurement window (s).")] = 30.0,
    as_json: Annotated[bool, typer.Option("--json", help="Print one JSON object.")] = False,
    role: Annotated[str, typer.Option(
        help="Which agent to measure: follower, or leader (streaming the URG at 10 Hz).")
    ] = "follower",
    camera: Annotated[bool, typer.Option(
        help="The follower also streams its camera (as the column's last robot does).")
    ] = False,
) -> None:
    """An agent's CPU, memory and pose → SET_WHEELS latency (leader + 1 follower).

    Examples:

      convoy bench agent --json

      convoy bench agent --role follower --camera

      convoy bench agent --role leader --duration 20
    """
    from convoy_runtime.tools.bench.agent import print_agent_bench, run_agent_bench

    try:
        result = with_progress(f"measuring the {role}", duration, lambda progress: run_agent_bench(
            duration_s=duration, role=role, camera=camera, progress=progress), hidden=as_json)
    except ValueError as exc:
        fail(str(exc))
    except RuntimeError as exc:
        fail(str(exc), code=3)
    print_result(result, as_json, print_agent_bench)
