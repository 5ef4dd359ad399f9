"""Metrics against hand-computed cases (pfs_cli.evaluate.metrics)."""

from __future__ import annotations

import math
import sys

import numpy as np
import pytest

from pfs_cli.evaluate import metrics as ev
from pfs_cli.pose import angle_to_rotation_x, angle_to_rotation_y, angle_to_rotation_z


def rot(axis: str, deg: float) -> np.ndarray:
    return {"x": angle_to_rotation_x, "y": angle_to_rotation_y, "z": angle_to_rotation_z}[axis](deg)


RZ180 = np.diag([-1.0, -1.0, 1.0])
R_GT = rot("x", 35) @ rot("z", -70) @ rot("y", 12)  # a generic true rotation


@pytest.mark.parametrize("axis", "xyz")
@pytest.mark.parametrize("deg", [0.0, 1.0, 20.0, 90.0, 179.0])
def test_rotation_error_is_the_angle_of_the_offset(axis, deg):
    # left (camera side) and right (object side) offsets by the same angle give that angle
    assert ev.rotation_error_deg(rot(axis, deg) @ R_GT, R_GT) == pytest.approx(deg, abs=1e-5)
    assert ev.rotation_error_deg(R_GT @ rot(axis, deg), R_GT) == pytest.approx(deg, abs=1e-5)


def test_rotation_error_180_and_symmetric_in_arguments():
    assert ev.rotation_error_deg(RZ180, np.eye(3)) == pytest.approx(180.0)
    a, b = rot("x", 10) @ R_GT, rot("y", -25) @ R_GT
    assert ev.rotation_error_deg(a, b) == pytest.approx(ev.rotation_error_deg(b, a))


def test_symmetric_error_is_the_minimum_over_symmetries_including_identity():
    syms = [(RZ180, np.zeros(3))]
    # the symmetric pose itself: plain error 180, symmetry-aware 0
    R_pred = R_GT @ RZ180
    assert ev.rotation_error_deg(R_pred, R_GT) == pytest.approx(180.0)
    assert ev.symmetric_rotation_error_deg(R_pred, R_GT, syms) == pytest.approx(0.0, abs=1e-5)
    # 20 deg away from the symmetric pose: 20 (trace of Rz180 Rx20 is -1, so the plain error is 180)
    R_pred = R_GT @ RZ180 @ rot("x", 20)
    assert ev.rotation_error_deg(R_pred, R_GT) == pytest.approx(180.0)
    assert ev.symmetric_rotation_error_deg(R_pred, R_GT, syms) == pytest.approx(20.0, abs=1e-5)
    # identity is always among the candidates
    R_pred = rot("y", 7) @ R_GT
    assert ev.symmetric_rotation_error_deg(R_pred, R_GT, syms) == pytest.approx(7.0, abs=1e-5)
    assert ev.symmetric_rotation_error_deg(R_pred, R_GT, []) == pytest.approx(7.0, abs=1e-5)


def test_symmetry_from_4x4_is_row_major():
    T = [-1, 0, 0, 0.5, 0, -1, 0, 0.7, 0, 0, 1, -0.1, 0, 0, 0, 1]  # as BOP's symmetries_discrete
    R, t = ev.symmetry_from_4x4(T)
    np.testing.assert_allclose(R, RZ180)
    np.testing.assert_allclose(t, [0.5, 0.7, -0.1])


def test_acc_pi6_strict_threshold_and_nan_counts_as_failure():
    assert ev.acc_pi6([10.0, 29.9, 30.0, 45.0, math.nan]) == pytest.approx(40.0)
    assert ev.acc_pi6([0.0]) == 100.0
    assert math.isnan(ev.acc_pi6([]))


def test_median_ignores_nan():
    assert ev.median_error([3.0, 1.0, math.nan, 2.0]) == 2.0
    assert ev.median_error([1.0, 2.0, 3.0, 10.0]) == 2.5
    assert math.isnan(ev.median_error([math.nan]))


POINTS_4 = np.array([[1.0, 0, 0], [-1.0, 0, 0], [0, 1.0, 0], [0, -1.0, 0]])


def test_add_translation_offset_is_its_length():
    t = np.array([10.0, -5.0, 300.0])
    assert ev.add_error(R_GT, t + [3.0, 4.0, 0.0], R_GT, t, POINTS_4) == pytest.approx(5.0)


def test_add_rotation_by_90_about_z_moves_each_point_by_sqrt2_while_adds_is_zero():
    t = np.zeros(3)
    assert ev.add_error(rot("z", 90), t, np.eye(3), t, POINTS_4) == pytest.approx(math.sqrt(2.0))
    assert ev.adds_error(rot("z", 90), t, np.eye(3), t, POINTS_4) == pytest.approx(0.0, abs=1e-12)


def test_adds_closest_point_hand_case():
    # true points x = 0 and 10; predicted shifted by 6: 6 and 16. Closest: 0 -> 6 (6), 10 -> 6 (4): mean 5
    pts = np.array([[0.0, 0, 0], [10.0, 0, 0]])
    I, z = np.eye(3), np.zeros(3)
    assert ev.adds_error(I, [6.0, 0, 0], I, z, pts) == pytest.approx(5.0)
    assert ev.add_error(I, [6.0, 0, 0], I, z, pts) == pytest.approx(6.0)


def test_add_without_translation_is_nan():
    assert math.isnan(ev.add_error(R_GT, None, R_GT, np.zeros(3), POINTS_4))
    assert math.isnan(ev.adds_error(R_GT, None, R_GT, np.zeros(3), POINTS_4))
    assert math.isnan(ev.translation_error(None, np.zeros(3)))


def test_closest_points_brute_force_fallback_matches_kdtree(monkeypatch):
    rng = np.random.default_rng(1)
    q, r = rng.normal(size=(300, 3)), rng.normal(size=(500, 3))
    fast = ev.closest_point_distances(q, r)
    monkeypatch.setitem(sys.modules, "scipy.spatial", None)  # import fails -> brute force
    slow = ev.closest_point_distances(q, r, chunk=64)
    exact = np.sqrt(((q[:, None, :] - r[None, :, :]) ** 2).sum(axis=2)).min(axis=1)
    np.testing.assert_allclose(fast, exact, atol=1e-9)
    np.testing.assert_allclose(slow, exact, atol=1e-6)


def test_add_accuracy_is_strictly_below_a_tenth_of_the_diameter():
    assert ev.add_accuracy_pct([5.0, 10.0, 15.0, math.nan], 100.0) == pytest.approx(25.0)
    assert ev.add_accuracy_pct([5.0, 5.0], [40.0, 60.0]) == pytest.approx(50.0)  # per-instance diameters


def test_accuracy_curve_is_cumulative():
    curve = ev.accuracy_curve_pct([5.0, 15.0, 100.0, math.nan], [0, 10, 20, 180, 181])
    np.testing.assert_allclose(curve, [0.0, 25.0, 50.0, 75.0, 75.0])


def test_summarize_and_mean_over_objects():
    s = ev.summarize([10.0, 40.0, 20.0], [1.0, math.nan, 30.0], 100.0)
    assert s["n_instances"] == 3
    assert s["acc_pi6"] == pytest.approx(200.0 / 3)
    assert s["median_err_deg"] == 20.0
    assert s["add_01d"] == pytest.approx(100.0 / 3)
    assert s["n_no_translation"] == 1
    m = ev.mean_over_groups({1: {"acc_pi6": 50.0, "median_err_deg": 10.0, "add_01d": math.nan},
                             2: {"acc_pi6": 100.0, "median_err_deg": 20.0, "add_01d": 40.0}})
    assert m == {"acc_pi6": 75.0, "median_err_deg": 15.0, "add_01d": 40.0, "n_objects": 2}
