"""``convoy bench bus`` runs end to end and reports sane figures (not the timing targets)."""

from __future__ import annotations

import json
import math

import pytest
from typer.testing import CliRunner

from convoy_runtime.tools.bench import bus as bench
from protocols import messages as m
from protocols.codec import decode, encode

pytestmark = pytest.mark.timeout(120)


@pytest.fixture(autouse=True)
def quick_codec_timing(monkeypatch: pytest.MonkeyPatch) -> None:
    """Time each codec briefly: this checks the shape, not the speed."""
    monkeypatch.setattr(bench, "CODEC_BUDGET_S", 0.005)
    monkeypatch.setattr(bench, "CODEC_MIN_ITERATIONS", 3)


def test_sample_messages_cover_every_type_and_round_trip() -> None:
    samples = bench.sample_messages()
    assert set(samples) == {t.KIND for t in m.MESSAGE_TYPES}
    for kind, msg in samples.items():
        assert kind == msg.KIND
        assert decode(encode(msg), type(msg)).seq == msg.seq
    scan = samples["scan"]
    assert isinstance(scan, m.LaserScan) and len(scan.ranges_m) == 682


def test_percentile_nearest_rank() -> None:
    values = [float(v) for v in range(1, 101)]
    assert bench._percentile(values, 50) == 50.0
    assert bench._percentile(values, 99) == 99.0
    assert bench._percentile(values, 100) == 100.0
    assert bench._percentile([7.0], 99) == 7.0
    assert math.isnan(bench._percentile([], 50))


def test_bad_arguments_are_refused() -> None:
    with pytest.raises(ValueError):
        bench.run_bus_bench(samples=0)
    with pytest.raises(ValueError):
        bench.run_bus_bench(samples=10, rate_hz=0.0)


@pytest.mark.integration
def test_run_bus_bench_reports_every_figure() -> None:
    result = bench.run_bus_bench(samples=60, rate_hz=1000.0)
    json.dumps(result)  # JSON-able as `convoy bench bus --json` prints it
    for name in ("raw_zenoh_latency_us_p50", "raw_zenoh_latency_us_p99", "latency_us_p50",
                 "latency_us_p99"):
        assert 1.0 < result[name] < 1_000_000.0, name
    assert result["raw_zenoh_latency_us_p50"] <= result["raw_zenoh_latency_us_p99"]
    assert result["latency_us_p50"] <= result["latency_us_p99"]
    assert result["lost"] == {"raw": 0, "bus": 0}
    assert result["router_exit_code"] == 0
    assert result["ratio_p50"] == pytest.approx(
        result["latency_us_p50"] / result["raw_zenoh_latency_us_p50"], rel=0.01)
    kinds = {t.KIND for t in m.MESSAGE_TYPES}
    assert set(result["encode_us"]) == set(result["decode_us"]) == kinds
    assert all(v > 0 for v in result["encode_us"].values())
    assert all(v > 0 for v in result["decode_us"].values())
    assert result["scan_bytes"] == result["wire_bytes"]["scan"] <= 1600
    # The raw path carries the Bus's own stamped pose: the sample's bytes with a 19-digit
    # session instead of 0 and a small publisher seq instead of the sample's 123456.
    assert 0 < result["payload_bytes"] - result["wire_bytes"]["pose"] <= 18
    paced = result["pose_codec_paced_us"]
    assert paced["encode_us_p50"] > 0 and paced["decode_us_p50"] > 0
    assert set(result["targets"]) == {"bus_p50_vs_raw_p50", "bus_p99_us", "scan_bytes",
                                      "pose_encode_decode_us"}
    for target in result["targets"].values():
        assert isinstance(target["pass"], bool)
        assert target["pass"] == (target["value"] <= target["limit"])
    assert result["targets"]["scan_bytes"]["pass"] is True
    assert result["all_pass"] == all(t["pass"] for t in result["targets"].values())


@pytest.mark.integration
def test_cli_bench_bus_prints_json_and_table(monkeypatch: pytest.MonkeyPatch) -> None:
    from convoy_runtime.cli import commands  # noqa: F401  (registers `bench bus`)
    from convoy_runtime.cli.main import app

    runner = CliRunner()
    result = runner.invoke(app, ["bench", "bus", "--json", "--samples", "20"])
    assert result.exit_code == 0, result.output
    figures = json.loads(result.output)
    assert figures["samples"] == 20
    table = runner.invoke(app, ["bench", "bus", "--samples", "20"])
    assert table.exit_code == 0, table.output
    for text in ("raw zenoh", "Bus", "Targets", "scan", "paced"):
        assert text in table.output
