"""The pose convention, pinned by round trips and counter-examples."""

import itertools
import math

import numpy as np
import pytest

from pfs_cli.pose import (
    ANGLE_NAMES,
    Viewpoint,
    angle_to_bin,
    angle_to_rotation_x,
    angle_to_rotation_y,
    angle_to_rotation_z,
    axis_angle_to_rotation,
    bin_to_angle,
    camera_direction,
    geodesic_error_deg,
    n_bins,
    project_to_so3,
    quaternion_to_rotation,
    random_rotation,
    rotation_to_viewpoint,
    vectors_to_rotation,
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


# --- rotation builders ---------------------------------------------------------------------------

AXIS_BUILDERS = {0: angle_to_rotation_x, 1: angle_to_rotation_y, 2: angle_to_rotation_z}


def _is_rotation(R):
    return R.shape == (3, 3) and np.allclose(R @ R.T, np.eye(3), atol=1e-12) and np.linalg.det(R) == pytest.approx(1.0)


@pytest.mark.parametrize("axis", [0, 1, 2])
def test_convention_axis_builders_are_right_handed_in_degrees(axis):
    # +90 deg turns the next axis onto the one after it (x -> y about z, y -> z about x, z -> x about y)
    e = np.eye(3)
    R = AXIS_BUILDERS[axis](90.0)
    np.testing.assert_allclose(R @ e[(axis + 1) % 3], e[(axis + 2) % 3], atol=1e-15)
    np.testing.assert_allclose(R @ e[axis], e[axis])
    # counter-examples: not radians, not left-handed
    assert not np.allclose(R @ e[(axis + 1) % 3], -e[(axis + 2) % 3], atol=1e-6)
    assert not np.allclose(AXIS_BUILDERS[axis](1.0), AXIS_BUILDERS[axis](math.degrees(1.0)))
    for deg in (-170.0, -33.0, 0.0, 12.5, 90.0, 180.0, 725.0):
        R = AXIS_BUILDERS[axis](deg)
        assert _is_rotation(R)
        np.testing.assert_allclose(R, axis_angle_to_rotation(e[axis], deg), atol=1e-15)
        np.testing.assert_allclose(R.T, AXIS_BUILDERS[axis](-deg), atol=0)


def test_axis_angle_to_rotation_any_axis_length():
    rng = np.random.default_rng(3)
    for _ in range(20):
        axis, deg = rng.normal(size=3), rng.uniform(-180, 180)
        R = axis_angle_to_rotation(axis, deg)
        assert _is_rotation(R)
        np.testing.assert_allclose(R @ axis, axis, atol=1e-12)  # the axis stays
        assert geodesic_error_deg(np.eye(3), R) == pytest.approx(abs(deg), abs=1e-6)
        np.testing.assert_allclose(axis_angle_to_rotation(7.5 * axis, deg), R, atol=1e-15)
    for bad in ([0, 0, 0], [np.nan, 1, 0]):
        with pytest.raises(ValueError):
            axis_angle_to_rotation(bad, 10.0)


def test_vectors_to_rotation_takes_one_direction_onto_the_other():
    rng = np.random.default_rng(4)
    for _ in range(20):
        a, b = rng.normal(size=3), rng.normal(size=3)
        R = vectors_to_rotation(a, b)
        assert _is_rotation(R)
        np.testing.assert_allclose(R @ (a / np.linalg.norm(a)), b / np.linalg.norm(b), atol=1e-12)
        np.testing.assert_allclose(R @ np.cross(a, b), np.cross(a, b), atol=1e-12)  # the smallest: about a x b
    np.testing.assert_array_equal(vectors_to_rotation([0, 0, 2.0], [0, 0, 1.0]), np.eye(3))
    for a in ([0, 0, 1.0], [1.0, 2.0, -0.5]):  # opposite directions: a half turn
        R = vectors_to_rotation(a, -3.0 * np.asarray(a))
        assert _is_rotation(R)
        np.testing.assert_allclose(R @ np.asarray(a), -np.asarray(a), atol=1e-12)


def test_quaternion_to_rotation_is_scalar_first():
    s = math.sqrt(0.5)
    np.testing.assert_allclose(quaternion_to_rotation([s, 0, 0, s]), angle_to_rotation_z(90.0), atol=1e-15)
    np.testing.assert_allclose(quaternion_to_rotation([2.0, 0, 0, 0]), np.eye(3))  # normalised
    # counter-example: the quarter turn written (x, y, z, w) = (0, 0, s, s), read scalar-first, is a half turn
    assert not np.allclose(quaternion_to_rotation([0, 0, s, s]), angle_to_rotation_z(90.0))
    R = random_rotation(np.random.default_rng(5))
    assert _is_rotation(R)
