"""Tests for the lockstep harness and scenario files."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from convoy_runtime.engine.errors import ConfigError
from convoy_runtime.tools.sim.lockstep import leader_commands, run_lockstep
from convoy_runtime.tools.sim.scenario import load_scenario, scenario_names

pytestmark = pytest.mark.timeout(20)


def test_shipped_scenarios_load() -> None:
    names = scenario_names()
    for name in ("figure8", "figure8-noisy", "corner", "s-bend", "stop-and-go"):
        assert name in names
        assert load_scenario(name).name == name
    fig8 = load_scenario("figure8")
    assert fig8.followers == 10 and fig8.delay_s == 1.0
    assert fig8.duration_s == pytest.approx(185.66)
    # The long column of the follower core's benchmark: the figure-eight with 30 followers.
    column = load_scenario("column-30")
    assert column.name == "column-30" and column.followers == 30
    assert column.model_copy(update={"name": "figure8", "description": fig8.description,
                                     "followers": 10}) == fig8


def test_deterministic_for_a_seed() -> None:
    sc = load_scenario("figure8-noisy").model_copy(update={"followers": 2})
    sc = sc.model_copy(update={"leader": [s.model_copy(update={"duration_s": 5.0})
                                          for s in sc.leader]})
    a = run_lockstep(sc, "default")
    b = run_lockstep(sc, "default")
    assert np.array_equal(a.x_m, b.x_m) and np.array_equal(a.y_m, b.y_m)
    c = run_lockstep(sc.model_copy(update={"seed": sc.seed + 1}), "default")
    assert not np.array_equal(a.x_m, c.x_m)


def test_leader_follows_its_profile() -> None:
    sc = load_scenario("corner")
    v, w = leader_commands(sc)
    assert len(v) == len(w) == round(sc.duration_s / sc.dt_s)
    assert max(w) == 1.5
    res = run_lockstep(sc, "paper")
    # 90° left turn: the leader ends heading +y.
    assert res.yaw_rad[0, -1] == pytest.approx(np.pi / 2, abs=0.01)
    assert res.x_m.shape == (sc.followers + 1, len(v) + 1)


def test_scenario_errors_name_key_and_file(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="unknown scenario"):
        load_scenario("no-such-scenario")
    bad = tmp_path / "bad.toml"
    bad.write_text(Path(load_scenario.__code__.co_filename).with_name("scenarios")
                   .joinpath("corner.toml").read_text() + "\nbogus_key = 1\n")
    with pytest.raises(ConfigError, match=r"bad\.toml.*bogus_key"):
        load_scenario(bad)
    broken = tmp_path / "broken.toml"
    broken.write_text("name = ")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_scenario(broken)
    neg = tmp_path / "neg.toml"
    neg.write_text('name = "x"\nfollowers = 0\ndelay_s = 1.0\n[limits]\nv_max_mps = 1\n'
                   'omega_max_radps = 1\na_max_mps2 = 1\nalpha_max_radps2 = 1\n'
                   '[[leader]]\nv_mps = 1\nduration_s = 1\n')
    with pytest.raises(ConfigError, match="followers"):
        load_scenario(neg)


def test_guard_keeps_distance_when_leader_stops() -> None:
    sc = load_scenario("stop-and-go")
    for name in ("paper", "direct", "default"):
        res = run_lockstep(sc, name)
        centres = np.hypot(res.x_m[1:] - res.x_m[:-1], res.y_m[1:] - res.y_m[:-1])
        assert sc.robot_radius_m == 0.1
        assert centres.min() - 2.0 * sc.robot_radius_m >= sc.safety_distance_m, name
        assert res.v_mps.min() >= -1e-9, name


def test_localisation_biases_accumulate(tmp_path: Path) -> None:
    from convoy_runtime.tools.bench.localization import run_localization_bench

    base = (Path(load_scenario.__code__.co_filename).with_name("scenarios") / "s-bend.toml")
    text = base.read_text()
    finals = {}
    for bias in (0.0, 0.03):
        path = tmp_path / f"bias{bias}.toml"
        path.write_text(text + f"\n[noise]\nrelative_range_m = 0.001\nleader_pose_m = 0.0\n"
                        f"odometry_v_frac = 0.02\nodometry_omega_radps = 0.01\n"
                        f"relative_bearing_bias_rad = {bias}\nrelative_yaw_bias_rad = {bias}\n")
        out = run_localization_bench(3, 0.1, 1, scenario=str(path), duration_s=25.0)
        finals[bias] = [r["rms_m"] for r in out["robots"]]
    assert max(finals[0.0]) < 0.01
    assert finals[0.03][-1] > 3.0 * finals[0.0][-1]


def test_handed_down_references_stop_noise_adding_up() -> None:
    """figure8-noisy with 6 followers: tracking the predecessor's poses, every robot passes its
    own actuation noise to all behind it (RMS grows like sqrt(i)); tracking the references
    handed down the column (the default), the last robot is no worse than the first."""
    from convoy_runtime.tools.bench.control import evaluate

    sc = load_scenario("figure8-noisy").model_copy(update={"followers": 6})
    rms = {}
    for follows in ("path", "pose"):
        robots = evaluate(run_lockstep(sc, "default", follows=follows))["robots"]
        rms[follows] = [r["cross_track_rms_m"] for r in robots]
    assert rms["pose"][-1] / rms["pose"][0] > 1.8, rms
    assert rms["path"][-1] / rms["path"][0] < 1.15, rms
    assert max(rms["path"]) < 0.6 * rms["pose"][-1], rms


def test_gamma_over_seeds_counts_every_link() -> None:
    from convoy_runtime.tools.bench.control import gamma_over_seeds

    sc = load_scenario("figure8-noisy").model_copy(update={"followers": 3})
    sc = sc.model_copy(update={"leader": [s.model_copy(update={"duration_s": 10.0})
                                          for s in sc.leader]})
    out = gamma_over_seeds(sc, "default", 3)
    assert out["seeds"] == 3 and out["links"] == 3 * 2
    assert len(out["per_link_mean"]) == 2
    assert out["min"] <= out["mean"] <= out["max"]
    assert 0 <= out["links_above_1"] <= out["links"]
    # Seeds differ: the runs are not copies of one another.
    assert out["min"] < out["max"]


def test_followers_held_back_by_the_guard_stay_on_the_corner() -> None:
    """corner keeps 0.15 m between bodies of radius 0.1 m (the agent's setting). v·T = 0.4 m
    between centres leaves the guard's speed ramp no room, so it holds the followers back and
    they run behind their time gap. The default law keeps them on the leader's path anyway;
    aiming at the scheduled point instead cuts the corner by decimetres."""
    from convoy_runtime.tools.bench.control import evaluate

    sc = load_scenario("corner")
    worst = {}
    for project in (True, False):
        out = evaluate(run_lockstep(sc, "default", project=project))
        worst[project] = max(r["cross_track_max_m"] for r in out["robots"])
        assert max(r["time_gap_error_s"] for r in out["robots"]) > 0.3  # held back
    assert worst[True] < 0.05, worst
    assert worst[False] > 0.1, worst


def test_followers_held_back_hand_down_the_path_not_their_deviations() -> None:
    """Held back, each follower hands down the path point abreast of it, so its own error
    does not reach the robots behind: on corner none of them does worse than the first."""
    from convoy_runtime.tools.bench.control import evaluate

    robots = evaluate(run_lockstep(load_scenario("corner"), "default"))["robots"]
    first, *rest = [r["cross_track_max_m"] for r in robots]
    assert max(rest) <= first, (first, rest)


def test_bodies_set_the_guard_the_gaps_and_the_corridor(tmp_path: Path) -> None:
    from convoy_runtime.tools.bench.control import evaluate

    sc = load_scenario("stop-and-go")
    assert sc.guard_distance_m == pytest.approx(0.35)
    res = run_lockstep(sc, "default")
    centres = np.hypot(res.x_m[1:] - res.x_m[:-1], res.y_m[1:] - res.y_m[:-1])
    robots = evaluate(res)["robots"]
    assert [r["min_gap_pred_m"] for r in robots] == pytest.approx(list(centres.min(axis=1) - 0.2))
    # min_gap_m: to any other body, here the robot ahead or the one behind.
    to_any = np.minimum(np.r_[centres.min(axis=1), np.inf], np.r_[np.inf, centres.min(axis=1)])
    assert [r["min_gap_m"] for r in robots] == pytest.approx(list(to_any[1:] - 0.2))
    assert load_scenario("figure8").robot_radius_m == 0.0
    bend = load_scenario("s-bend")
    assert bend.body_radius_m == 0.1
    text = (Path(load_scenario.__code__.co_filename).with_name("scenarios") / "s-bend.toml")
    wide = tmp_path / "wide.toml"
    wide.write_text(text.read_text().replace("robot_radius_m = 0.1", "robot_radius_m = 0.3"))
    with pytest.raises(ConfigError, match="wider than a robot"):
        load_scenario(wide)
