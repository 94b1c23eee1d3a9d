"""Tests for the CARMEN log reader."""

from __future__ import annotations

import gzip
import math
from pathlib import Path

import pytest

from offboard.carmen import (
    CarmenFormatError,
    CarmenOdom,
    CarmenReader,
    CarmenScan,
    beam_angles_rad,
    read_scans,
)
from protocols.errors import ConvoyError

pytestmark = pytest.mark.timeout(30)

GOOD = """# message formats defined: PARAM SYNC ODOM FLASER
PARAM robot_front_laser_max 80.99 nohost 0
ODOM 0.5 0.25 0.1 0.2 0.01 0 12.5 host 12.5
FLASER 4 1.0 2.5 81.91 0.5 1.0 2.0 0.3 1.1 2.1 0.31 13.0 host 13.5
NEFF 15
FLASER 3 1.0 1.0 1.0 0 0 0 0 0 0 14.0 host 0
"""


def _write(tmp_path: Path, text: str, *, gz: bool = False) -> Path:
    if gz:
        path = tmp_path / "t.log.gz"
        with gzip.open(path, "wt") as f:
            f.write(text)
    else:
        path = tmp_path / "t.log"
        path.write_text(text)
    return path


@pytest.mark.parametrize("gz", [False, True])
def test_reads_scans_odom_and_params(tmp_path: Path, gz: bool) -> None:
    reader = CarmenReader(_write(tmp_path, GOOD, gz=gz))
    msgs = list(reader.messages())
    assert [type(m) for m in msgs] == [CarmenOdom, CarmenScan, CarmenScan]
    assert reader.params["robot_front_laser_max"] == "80.99"
    odom = msgs[0]
    assert isinstance(odom, CarmenOdom)
    assert odom.pose_xyyaw == (0.5, 0.25, 0.1)
    assert odom.v_mps == 0.2
    scan = msgs[1]
    assert isinstance(scan, CarmenScan)
    assert scan.line_no == 4
    assert scan.ranges_m == (1.0, 2.5, 81.91, 0.5)
    assert scan.no_return == (False, False, True, False)
    assert scan.pose_xyyaw == (1.0, 2.0, 0.3)
    assert scan.odom_xyyaw == (1.1, 2.1, 0.31)
    assert scan.stamp_s == 13.5
    # Four beams over 180°, first at -90°, 45° apart.
    assert scan.angles_rad[0] == pytest.approx(-math.pi / 2)
    assert scan.angles_rad[1] - scan.angles_rad[0] == pytest.approx(math.pi / 4)
    # A zero logger stamp falls back to the IPC stamp.
    assert msgs[2].stamp_s == 14.0


def test_endpoint_convention_reaches_plus_90(tmp_path: Path) -> None:
    scans, _ = read_scans(_write(tmp_path, GOOD))
    reader = CarmenReader(_write(tmp_path, GOOD), endpoints=True)
    scan = next(iter(reader.scans()))
    assert scan.angles_rad[-1] == pytest.approx(math.pi / 2)
    assert scans[0].angles_rad[-1] == pytest.approx(math.pi / 4)


def test_beam_spacing_follows_the_beam_count() -> None:
    # An odd count spans the field of view end to end (181 beams: 1° steps, one straight
    # ahead); an even count is one beam short of it (180 beams: 1° steps, -90° .. +89°).
    odd = beam_angles_rad(181)
    assert odd[1] - odd[0] == pytest.approx(math.radians(1.0))
    assert odd[90] == pytest.approx(0.0, abs=1e-12)
    assert odd[-1] == pytest.approx(math.pi / 2)
    even = beam_angles_rad(180)
    assert even[1] - even[0] == pytest.approx(math.radians(1.0))
    assert even[-1] == pytest.approx(math.radians(89.0))
    assert beam_angles_rad(361)[-1] == pytest.approx(math.pi / 2)
    assert beam_angles_rad(361, endpoints=False)[-1] < math.pi / 2 - 1e-3


def test_reader_spaces_an_odd_scan_end_to_end(tmp_path: Path) -> None:
    scans, _ = read_scans(_write(tmp_path, GOOD))
    assert scans[1].angles_rad == pytest.approx((-math.pi / 2, 0.0, math.pi / 2))


@pytest.mark.parametrize(
    "bad",
    [
        "FLASER 4 1.0 2.0 3.0 0 0 0 0 0 0 1.0 host 1.0",  # one range short
        "FLASER x 1.0",
        "FLASER 2 1.0 abc 0 0 0 0 0 0 1.0 host 1.0",
        "FLASER 2 1.0 -1.0 0 0 0 0 0 0 1.0 host 1.0",
        "FLASER 2 1.0 nan 0 0 0 0 0 0 1.0 host 1.0",
        "ODOM 1 2",
        "PARAM lonely",
    ],
)
def test_malformed_line_raises_with_line_number(tmp_path: Path, bad: str) -> None:
    text = GOOD + bad + "\n"
    path = _write(tmp_path, text)
    with pytest.raises(CarmenFormatError) as info:
        list(CarmenReader(path).messages())
    assert info.value.line_no == 7
    assert f"{path}:7:" in str(info.value)
    assert isinstance(info.value, ConvoyError)


def test_skip_and_count_malformed(tmp_path: Path) -> None:
    text = GOOD.replace("NEFF 15", "FLASER 3 1.0 zz 1.0 0 0 0 0 0 0 1 h 1") + "ODOM 1\n"
    scans, reader = read_scans(_write(tmp_path, text), skip_malformed=True)
    assert len(scans) == 2
    assert reader.malformed_lines == 2
    assert reader.malformed_line_nos == [5, 7]


def test_max_scans_and_missing_file(tmp_path: Path) -> None:
    scans, _ = read_scans(_write(tmp_path, GOOD), max_scans=1)
    assert len(scans) == 1
    with pytest.raises(CarmenFormatError):
        read_scans(tmp_path / "missing.log")


def test_truncated_gzip_is_a_format_error(tmp_path: Path) -> None:
    path = _write(tmp_path, GOOD * 50, gz=True)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(CarmenFormatError):
        list(CarmenReader(path, skip_malformed=True).messages())


DATASET = Path(__file__).resolve().parents[3] / "shared" / "datasets" / "intel-corrected.log.gz"


@pytest.mark.skipif(not DATASET.exists(), reason="shared dataset not present")
def test_reads_intel_log() -> None:
    scans, reader = read_scans(DATASET)
    assert len(scans) == 910
    assert reader.malformed_lines == 0
    assert all(len(s.ranges_m) == 180 for s in scans)
    no_return = sum(sum(s.no_return) for s in scans) / (910 * 180)
    assert 0.01 < no_return < 0.05
