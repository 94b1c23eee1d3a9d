"""A scan's ranges go on the wire as the spec says (millimetres rounded, clipped to a u16),
whichever of the codec's two ways computes them."""

from __future__ import annotations

import struct

import pytest
from hypothesis import example, given
from hypothesis import strategies as st

from protocols import messages as m
from protocols.codec import _SCAN, encode
from protocols.errors import ProtocolError

pytestmark = pytest.mark.timeout(60)

EDGES = [0.0, 0.0005, 0.0015, 0.0025, 1.0005, 65.534, 65.5345, 65.53449999999999, 65.535,
         65.5355, 65.536, 100.0, 1000.0]
"""Ties on the half millimetre (rounded to even) and the u16 limit, each side."""


def _spec_millimetres(ranges: tuple[float, ...]) -> list[int]:
    return [min(65535, max(0, round(r * 1000.0))) for r in ranges]


def _wire_millimetres(msg: m.LaserScan) -> list[int]:
    wire = encode(msg)
    n = len(msg.ranges_m)
    return list(struct.unpack_from(f"<{n}H", wire, len(wire) - 2 * n))


def _scan(ranges: tuple[float, ...]) -> m.LaserScan:
    return m.LaserScan(angle_min_rad=-2.0, angle_increment_rad=0.006, ranges_m=ranges,
                       sender="r0")


@given(ranges=st.lists(st.floats(0.0, 1000.0) | st.sampled_from(EDGES), max_size=700))
@example(ranges=EDGES)
@example(ranges=[65.5345] * 3)
@example(ranges=[])
def test_scan_ranges_are_rounded_and_clipped_as_the_spec_says(ranges: list[float]) -> None:
    msg = _scan(tuple(ranges))
    assert _wire_millimetres(msg) == _spec_millimetres(msg.ranges_m)
    assert len(encode(msg)) == 25 + len(msg.sender) + _SCAN.size + 2 * len(ranges)


def test_ranges_a_model_cannot_hold_are_clipped_or_refused_the_same() -> None:
    """Built without validation: a negative range is clipped to 0, a non-finite one is
    refused, as the per-beam formula does."""
    base = _scan((1.0, 2.0))
    negative = base.model_copy(update={"ranges_m": (-0.5, -0.0004, 1.0)})
    assert _wire_millimetres(negative) == [0, 0, 1000]
    with pytest.raises((ProtocolError, OverflowError)):
        encode(base.model_copy(update={"ranges_m": (1.0, float("inf"))}))


def test_ranges_that_are_not_floats_or_not_numbers_take_the_per_beam_formula() -> None:
    """An int range (built without validation) is encoded as its float; a NaN is refused
    with the per-beam formula's own error, wherever it sits in the scan."""
    base = _scan((1.0, 2.0))
    assert _wire_millimetres(base.model_copy(update={"ranges_m": (1, 2.5, 65536)})) == [
        1000, 2500, 65535]
    for ranges in ((float("nan"), 1.0), (1.0, float("nan")), (70.0, float("nan"))):
        with pytest.raises(ValueError, match="NaN"):
            encode(base.model_copy(update={"ranges_m": ranges}))
