"""Pose metrics: small pure functions on numpy arrays (no I/O, no model, no rendering).

Conventions: ``R_pred``/``R_gt`` (3x3) and ``t_pred``/``t_gt`` (3,) map the object's model frame
(one frame for both and for the points: BOP's ``m`` of ``R_m2c``, the file's ``orig`` in
:mod:`pfs_cli.evaluate.bop`) to the OpenCV camera, ``p_cam = R @ p_model + t``; angles in degrees;
distances in the model's units (mm for BOP).

* Rotation error: the geodesic distance ``||log(R_pred^T R_gt)||_F / sqrt(2)`` in [0, 180]
  (:func:`pfs_cli.pose.geodesic_error_deg`).
* Symmetries: a list of model-frame transforms ``(R_sym, t_sym)`` that leave the object's
  appearance unchanged (BOP ``symmetries_discrete``). The pose ``(R_gt R_sym, R_gt t_sym + t_gt)``
  is then as true as ``(R_gt, t_gt)``; the symmetry-aware error is the minimum over them,
  identity included.
* ``Acc_pi/6``: percent of errors strictly below 30 deg. ``MedErr``: median error (deg).
* ADD: mean distance between the model points moved by the predicted and by the true pose.
  ADD-S (symmetric objects): mean, over the points moved by the true pose, of the distance to
  the *closest* point moved by the predicted pose. ``ADD(-S)-0.1d``: percent of instances with
  an ADD(-S) below 10 % of the object's diameter.

Missing values (no translation predicted) enter as ``nan`` and count as failures in the
accuracies; medians and means ignore them and the caller reports how many there were.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from ..camera import transform_points
from ..pose import geodesic_error_deg

ACC_THRESHOLD_DEG = 30.0  # Acc_pi/6
ADD_DIAMETER_FRACTION = 0.1  # ADD-0.1d

Symmetry = tuple[np.ndarray, np.ndarray]  # (R_sym (3, 3), t_sym (3,)) in the model frame


def symmetry_from_4x4(T) -> Symmetry:
    """A 4x4 (or 16 numbers, row-major, as BOP writes them) -> ``(R_sym, t_sym)``."""
    T = np.asarray(T, dtype=np.float64).reshape(4, 4)
    return T[:3, :3].copy(), T[:3, 3].copy()


def rotation_error_deg(R_pred: np.ndarray, R_gt: np.ndarray) -> float:
    """Geodesic rotation error in degrees, in [0, 180]."""
    return geodesic_error_deg(R_pred, R_gt)


def symmetric_rotation_error_deg(R_pred: np.ndarray, R_gt: np.ndarray, symmetries: Sequence[Symmetry] = ()) -> float:
    """min over ``S`` in {identity} + ``symmetries`` of ``rotation_error_deg(R_pred, R_gt @ R_S)``."""
    R_gt = np.asarray(R_gt, dtype=np.float64)
    errs = [geodesic_error_deg(R_pred, R_gt)]
    errs += [geodesic_error_deg(R_pred, R_gt @ np.asarray(R_s, dtype=np.float64)) for R_s, _ in symmetries]
    return min(errs)


def add_error(R_pred, t_pred, R_gt, t_gt, points: np.ndarray) -> float:
    """ADD: mean ``||(R_pred p + t_pred) - (R_gt p + t_gt)||`` over the model points (``nan`` if no ``t_pred``)."""
    if t_pred is None:
        return math.nan
    d = transform_points(points, R_pred, t_pred) - transform_points(points, R_gt, t_gt)
    return float(np.linalg.norm(d, axis=1).mean())


def closest_point_distances(query: np.ndarray, reference: np.ndarray, chunk: int = 1024) -> np.ndarray:
    """For each row of ``query`` (N, 3), the distance to the closest row of ``reference`` (M, 3). Exact.

    Uses a k-d tree (scipy, installed with pyrender) when available, else chunked brute force O(N M).
    """
    q = np.asarray(query, dtype=np.float64)
    r = np.asarray(reference, dtype=np.float64)
    try:
        from scipy.spatial import cKDTree
    except ImportError:
        cKDTree = None
    if cKDTree is not None:
        return np.asarray(cKDTree(r).query(q, k=1)[0], dtype=np.float64)
    r2 = (r * r).sum(axis=1)
    rT = np.ascontiguousarray(r.T)
    out = np.empty(len(q))
    for s in range(0, len(q), chunk):
        qc = q[s : s + chunk]
        d2 = qc @ rT
        d2 *= -2.0
        d2 += r2[None, :]
        out[s : s + chunk] = d2.min(axis=1) + (qc * qc).sum(axis=1)
    return np.sqrt(np.maximum(out, 0.0))


def adds_error(R_pred, t_pred, R_gt, t_gt, points: np.ndarray) -> float:
    """ADD-S: mean over true-pose points of the distance to the closest predicted-pose point (``nan`` if no ``t_pred``)."""
    if t_pred is None:
        return math.nan
    gt = transform_points(points, R_gt, t_gt)
    pred = transform_points(points, R_pred, t_pred)
    return float(closest_point_distances(gt, pred).mean())


def translation_error(t_pred, t_gt) -> float:
    """``||t_pred - t_gt||`` (``nan`` if no ``t_pred``)."""
    if t_pred is None:
        return math.nan
    return float(np.linalg.norm(np.asarray(t_pred, dtype=np.float64) - np.asarray(t_gt, dtype=np.float64)))


def accuracy_pct(errors, threshold: float) -> float:
    """Percent of ``errors`` strictly below ``threshold``; ``nan`` entries count as failures. ``nan`` if empty."""
    e = np.asarray(errors, dtype=np.float64).ravel()
    if e.size == 0:
        return math.nan
    with np.errstate(invalid="ignore"):
        return float(100.0 * np.count_nonzero(e < threshold) / e.size)


def acc_pi6(errors_deg) -> float:
    """``Acc_pi/6``: percent of rotation errors below 30 deg."""
    return accuracy_pct(errors_deg, ACC_THRESHOLD_DEG)


def median_error(errors) -> float:
    """Median of the finite errors (``nan`` if none)."""
    e = np.asarray(errors, dtype=np.float64).ravel()
    e = e[np.isfinite(e)]
    return float(np.median(e)) if e.size else math.nan


def add_accuracy_pct(add_errors, diameters, fraction: float = ADD_DIAMETER_FRACTION) -> float:
    """``ADD(-S)-0.1d``: percent of instances with ``add < fraction * diameter`` (``nan`` adds fail)."""
    a = np.asarray(add_errors, dtype=np.float64).ravel()
    d = np.broadcast_to(np.asarray(diameters, dtype=np.float64), a.shape)
    if a.size == 0:
        return math.nan
    with np.errstate(invalid="ignore"):
        return float(100.0 * np.count_nonzero(a < fraction * d) / a.size)


def accuracy_curve_pct(errors, thresholds) -> np.ndarray:
    """Cumulative accuracy: percent of ``errors`` below each threshold (a curve for plots)."""
    e = np.asarray(errors, dtype=np.float64).ravel()
    th = np.asarray(thresholds, dtype=np.float64)
    if e.size == 0:
        return np.full(th.shape, np.nan)
    e = np.where(np.isfinite(e), e, np.inf)
    return 100.0 * (e[None, :] < th[:, None]).sum(axis=1) / e.size


def summarize(rot_errors_deg, add_errors, diameters) -> dict:
    """The summary keys of a group of instances: ``n_instances``, ``acc_pi6`` (%), ``median_err_deg``,
    ``add_01d`` (%), ``median_add`` (model units) and ``n_no_translation``."""
    rot = np.asarray(rot_errors_deg, dtype=np.float64).ravel()
    add = np.asarray(add_errors, dtype=np.float64).ravel()
    return {
        "n_instances": int(rot.size),
        "acc_pi6": acc_pi6(rot),
        "median_err_deg": median_error(rot),
        "add_01d": add_accuracy_pct(add, diameters),
        "median_add": median_error(add),
        "n_no_translation": int(np.count_nonzero(~np.isfinite(add))),
    }


def mean_over_groups(groups: dict[object, dict], keys=("acc_pi6", "median_err_deg", "add_01d")) -> dict:
    """The paper's "mean" column: the unweighted mean of each key over groups (objects), ignoring ``nan``."""
    out = {}
    for k in keys:
        vals = [float(g[k]) for g in groups.values() if g.get(k) is not None and math.isfinite(float(g[k]))]
        out[k] = float(np.mean(vals)) if vals else math.nan
    out["n_objects"] = len(groups)
    return out
