"""Ray casting: known geometry, both backends, and their agreement on random scenes."""

from __future__ import annotations

import math
import random

import pytest

from convoy_runtime.tools.sim.raycast import cast_rays, numpy_available

pytestmark = pytest.mark.timeout(60)

BACKENDS = [
    False,
    pytest.param(True, marks=pytest.mark.skipif(not numpy_available(), reason="no numpy")),
]

WALL_X2 = (2.0, -5.0, 2.0, 5.0)  # a wall along x = 2


@pytest.mark.parametrize("use_numpy", BACKENDS)
def test_wall_straight_ahead_and_at_45_degrees(use_numpy: bool) -> None:
    ranges = cast_rays(
        0.0, 0.0, 0.0, [0.0, math.pi / 4, -math.pi / 4], [WALL_X2], [], 10.0, use_numpy=use_numpy
    )
    assert ranges == pytest.approx([2.0, 2.0 * math.sqrt(2), 2.0 * math.sqrt(2)])


@pytest.mark.parametrize("use_numpy", BACKENDS)
def test_misses_are_inf(use_numpy: bool) -> None:
    short_wall = (2.0, -0.5, 2.0, 0.5)
    angles = [math.pi, math.pi / 2, math.atan2(0.6, 2.0), math.atan2(0.4, 2.0)]
    ranges = cast_rays(0.0, 0.0, 0.0, angles, [short_wall], [], 10.0, use_numpy=use_numpy)
    assert ranges[0] == math.inf  # behind
    assert ranges[1] == math.inf  # parallel to the wall's line
    assert ranges[2] == math.inf  # passes beyond the wall's end
    assert ranges[3] == pytest.approx(math.hypot(2.0, 0.4))


@pytest.mark.parametrize("use_numpy", BACKENDS)
def test_max_range_cuts_off(use_numpy: bool) -> None:
    far_wall = (10.0, -5.0, 10.0, 5.0)
    assert cast_rays(0.0, 0.0, 0.0, [0.0], [far_wall], [], 5.6, use_numpy=use_numpy) == [math.inf]
    assert cast_rays(0.0, 0.0, 0.0, [0.0], [far_wall], [], 10.0, use_numpy=use_numpy) == [10.0]


@pytest.mark.parametrize("use_numpy", BACKENDS)
def test_origin_and_yaw_move_the_beams(use_numpy: bool) -> None:
    wall_y3 = (-5.0, 3.0, 5.0, 3.0)
    ranges = cast_rays(
        1.0,
        1.0,
        math.pi / 2,
        [0.0, -math.pi / 2],
        [wall_y3, WALL_X2],
        [],
        10.0,
        use_numpy=use_numpy,
    )
    assert ranges == pytest.approx([2.0, 1.0])


@pytest.mark.parametrize("use_numpy", BACKENDS)
def test_nearest_of_several_walls(use_numpy: bool) -> None:
    walls = [(5.0, -1.0, 5.0, 1.0), (3.0, -1.0, 3.0, 1.0), (4.0, -1.0, 4.0, 1.0)]
    assert cast_rays(0.0, 0.0, 0.0, [0.0], walls, [], 10.0, use_numpy=use_numpy) == [3.0]


@pytest.mark.parametrize("use_numpy", BACKENDS)
def test_circles(use_numpy: bool) -> None:
    robot = (3.0, 0.0, 0.5)
    own_body = (0.0, 0.0, 0.2)
    angles = [0.0, math.asin(0.5 / 3.0) + 1e-6, math.pi]
    ranges = cast_rays(
        0.0,
        0.0,
        0.0,
        angles,
        [WALL_X2, (4.0, -9, 4.0, 9)],
        [robot, own_body],
        10.0,
        use_numpy=use_numpy,
    )
    assert ranges[0] == pytest.approx(2.0)  # the wall is in front of the robot
    ranges = cast_rays(0.0, 0.0, 0.0, angles, [], [robot, own_body], 10.0, use_numpy=use_numpy)
    assert ranges[0] == pytest.approx(2.5)
    assert ranges[1] == math.inf  # just past the tangent
    assert ranges[2] == math.inf  # own body ignored, nothing behind


@pytest.mark.parametrize("use_numpy", BACKENDS)
def test_inside_a_closed_room_every_beam_hits(use_numpy: bool) -> None:
    room = [
        (-2.0, -2.0, 2.0, -2.0),
        (2.0, -2.0, 2.0, 2.0),
        (2.0, 2.0, -2.0, 2.0),
        (-2.0, 2.0, -2.0, -2.0),
    ]
    angles = [i * 2 * math.pi / 360 for i in range(360)]
    ranges = cast_rays(0.0, 0.0, 0.3, angles, room, [], 5.6, use_numpy=use_numpy)
    expected = [2.0 / max(abs(math.cos(a + 0.3)), abs(math.sin(a + 0.3))) for a in angles]
    assert ranges == pytest.approx(expected, abs=1e-9)


@pytest.mark.skipif(not numpy_available(), reason="no numpy")
def test_backends_agree_on_random_scenes() -> None:
    rng = random.Random(7)
    angles = [(-340 + i) * 2 * math.pi / 1024 for i in range(682)]
    for _ in range(10):
        segments = [tuple(rng.uniform(-6, 6) for _ in range(4)) for _ in range(40)]
        circles = [
            (rng.uniform(-4, 4), rng.uniform(-4, 4), rng.uniform(0.1, 0.4)) for _ in range(5)
        ]
        args = (
            rng.uniform(-1, 1),
            rng.uniform(-1, 1),
            rng.uniform(-3, 3),
            angles,
            segments,
            circles,
            5.6,
        )
        fast = cast_rays(*args, use_numpy=True)  # type: ignore[arg-type]
        slow = cast_rays(*args, use_numpy=False)  # type: ignore[arg-type]
        assert fast == pytest.approx(slow, abs=1e-9)
