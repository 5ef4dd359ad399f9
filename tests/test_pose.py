"""The pose convention, pinned by round trips and counter-examples."""

import itertools
import math

import numpy as np
import pytest

from pfs_cli.pose import (
    ANGLE_NAMES,
    Viewpoint,
    angle_to_bin,
    bin_to_angle,
    camera_direction,
    geodesic_error_deg,
    n_bins,
    project_to_so3,
    rotation_to_viewpoint,
    viewpoint_to_rotation,
)

GRID = list(
    itertools.product(np.arange(0, 360, 22.5), [-89.0, -60.0, -30.0, -5.0, 0.0, 12.5, 45.0, 75.0, 89.0], np.arange(-180, 180, 30.0))
)


def test_round_trip_over_full_ranges():
    for a, e, i in GRID:
        vp = Viewpoint(a, e, i)
        R = viewpoint_to_rotation(vp)
        assert np.allclose(R @ R.T, np.eye(3), atol=1e-12) and np.isclose(np.linalg.det(R), 1.0)
        back = rotation_to_viewpoint(R)
        assert back.elevation_deg == pytest.approx(e, abs=1e-7)
        assert (back.azimuth_deg - a + 180) % 360 - 180 == pytest.approx(0, abs=1e-7)
        assert (back.inplane_deg - i + 180) % 360 - 180 == pytest.approx(0, abs=1e-7)


def test_poles_round_trip_to_the_same_rotation():
    for e in (90.0, -90.0):
        for a, i in [(0, 0), (40, 10), (200, -100)]:
            R = viewpoint_to_rotation(Viewpoint(a, e, i))
            assert geodesic_error_deg(R, viewpoint_to_rotation(rotation_to_viewpoint(R))) < 1e-5


def test_worked_example_front_view():
    # the docstring's example: object +X -> image right, +Z -> image up (-y), +Y -> away
    R = viewpoint_to_rotation(Viewpoint(0, 0, 0))
    assert np.allclose(R, [[1, 0, 0], [0, 0, -1], [0, 1, 0]])


def test_convention_azimuth_walks_counter_clockwise_seen_from_above():
    # azimuth 90: the camera is on +X, looking along -X (counter-example: on -X would be azimuth 270)
    assert np.allclose(camera_direction(90, 0), [1, 0, 0], atol=1e-12)
    R = viewpoint_to_rotation(Viewpoint(90, 0, 0))
    assert np.allclose(R[2], [-1, 0, 0], atol=1e-12)
    assert not np.allclose(R, viewpoint_to_rotation(Viewpoint(270, 0, 0)))
    # camera at azimuth 0 sits on -Y: the object's front (-Y) faces it
    assert np.allclose(camera_direction(0, 0), [0, -1, 0], atol=1e-12)


def test_convention_elevation_is_above_the_horizon():
    R = viewpoint_to_rotation(Viewpoint(0, 90, 0))
    assert np.allclose(R[2], [0, 0, -1], atol=1e-12)  # looking straight down
    # at +30 the object's top (+Z) tilts towards the camera: its camera z is negative
    z_cam = viewpoint_to_rotation(Viewpoint(0, 30, 0)) @ [0, 0, 1]
    assert z_cam[2] < 0


def test_convention_positive_inplane_turns_the_image_counter_clockwise():
    up0 = viewpoint_to_rotation(Viewpoint(0, 0, 0)) @ [0, 0, 1]
    up30 = viewpoint_to_rotation(Viewpoint(0, 0, 30)) @ [0, 0, 1]
    assert np.allclose(up0, [0, -1, 0], atol=1e-12)  # image up
    # on screen (x right, y down) a counter-clockwise turn of "up" leans it to the left
    assert up30[0] < 0 and up30[1] < 0
    assert math.degrees(math.atan2(-up30[0], -up30[1])) == pytest.approx(30.0)


def test_viewpoint_normalises_and_validates():
    vp = Viewpoint(-10, 5, 190)
    assert (vp.azimuth_deg, vp.inplane_deg) == pytest.approx((350, -170))
    assert Viewpoint(360, 0, 180).as_dict() == {"azimuth": 0.0, "elevation": 0.0, "inplane": -180.0}
    with pytest.raises(ValueError):
        Viewpoint(0, 91, 0)
    with pytest.raises(ValueError):
        Viewpoint(float("nan"), 0, 0)


def test_geodesic_error_known_values():
    R0 = viewpoint_to_rotation(Viewpoint(10, 20, 30))
    assert geodesic_error_deg(R0, R0) == pytest.approx(0, abs=1e-6)
    for deg in (1, 29, 90, 179):
        assert geodesic_error_deg(R0, viewpoint_to_rotation(Viewpoint(10, 20, 30 + deg))) == pytest.approx(deg, abs=1e-6)
    flip = np.diag([-1.0, -1.0, 1.0])
    assert geodesic_error_deg(np.eye(3), flip) == pytest.approx(180)


def test_project_to_so3_fixes_small_errors():
    R = viewpoint_to_rotation(Viewpoint(33, 12, -7)) + 1e-2 * np.random.default_rng(0).normal(size=(3, 3))
    Q = project_to_so3(R)
    assert np.allclose(Q @ Q.T, np.eye(3), atol=1e-12) and np.linalg.det(Q) == pytest.approx(1)


@pytest.mark.parametrize("angle", ANGLE_NAMES)
def test_bins_round_trip_exactly(angle):
    lo = {"azimuth": 0, "elevation": -90, "inplane": -180}[angle]
    span = 180 if angle == "elevation" else 360
    values = np.linspace(lo, lo + span, 7201)[:-1] if angle != "elevation" else np.linspace(-90, 90, 3601)
    b, off = angle_to_bin(angle, values)
    assert b.min() >= 0 and b.max() == n_bins(angle) - 1
    assert np.all(np.abs(off) <= 1)
    assert np.allclose(bin_to_angle(angle, b, off), values, atol=1e-9)


def test_bin_counts_and_edges():
    assert [n_bins(a) for a in ANGLE_NAMES] == [24, 12, 24]
    assert angle_to_bin("azimuth", 7.5) == (0, 0.0)  # bin centre
    assert angle_to_bin("azimuth", 359.999)[0] == 23
    assert angle_to_bin("azimuth", 360.0)[0] == 0  # periodic
    assert angle_to_bin("elevation", 90.0) == (11, 1.0)  # the top edge stays in the last bin
    assert angle_to_bin("inplane", -180.0) == (0, -1.0)
    assert bin_to_angle("inplane", 23, 1.0) == pytest.approx(-180.0)  # wraps to the range
