"""The view rings and view selection.

A model's *views* are renders of the normalised mesh from a ring of cameras looking at its centre, one
``(azimuth, elevation)`` pair per view in the model's layout order (``ModelConfig.view_azimuths_deg`` /
``view_elevations_deg``, pfs-v1 degrees; the paper: elevations 0 and 30 x azimuths 0, 60, ..., 300).
A *grid* is a denser ring: ``(E, A, S, S[, 3])`` views at E elevations x azimuths ``k * step`` (k < A =
360 / step), elevation-major, as the sample cache stores it and the test-time augmentation renders it.

* :func:`select_views`: a layout's views of the shape turned about its up axis by whole grid steps
  and / or mirrored, taken from the grid of the unturned shape (shape azimuth randomisation and
  the horizontal flip are then index shifts; the geometry is in :mod:`pfs_cli.data.dataset`).
* :func:`nearest_view_index`, :func:`view_targets`: which views of a layout a query viewpoint is
  nearest (the camera directions' angle), as one index or a soft distribution over the views.
"""

from __future__ import annotations

import math

import numpy as np

from .pose import camera_direction


def select_views(grid: np.ndarray, grid_az_step_deg: float, grid_elevations_deg, layout_azimuths_deg,
                 layout_elevations_deg, shift_steps: int = 0, flip: bool = False) -> np.ndarray:
    """The model's views of the shape ``[S] Rz(shift_steps * step) M`` from M's grid.

    ``grid``: ``(E, A, S, S[, 3])`` views of M (elevation-major, azimuth ``k * step``).
    Returns ``(V, S, S[, 3])`` in the layout order (the derivation: :mod:`pfs_cli.data.dataset`).
    """
    n_az = grid.shape[1]
    elevs = [float(e) for e in grid_elevations_deg]
    out = []
    for a, e in zip(layout_azimuths_deg, layout_elevations_deg):
        try:
            ei = elevs.index(float(e))
        except ValueError:
            raise ValueError(f"view elevation {e} is not in the cache's grid {elevs}") from None
        src = (-float(a) if flip else float(a)) - shift_steps * grid_az_step_deg
        k = src / grid_az_step_deg
        if abs(k - round(k)) > 1e-6:
            raise ValueError(f"view azimuth {a} is not on the cache's {grid_az_step_deg} deg grid")
        v = grid[ei, int(round(k)) % n_az]
        out.append(v[:, ::-1] if flip else v)
    return np.ascontiguousarray(np.stack(out))


def view_targets(angles_deg: np.ndarray, view_azimuths_deg, view_elevations_deg, sigma_deg: float = 0.0) -> np.ndarray:
    """[B, 3] query viewpoints -> [B, V] target distribution over the views (float32, rows sum to 1).

    ``sigma_deg`` 0: one-hot on the nearest view (:func:`nearest_view_index`); otherwise weights
    ``exp(-(angle between the camera directions / sigma)^2 / 2)``, normalised.
    """
    cos = _camera_cosines(angles_deg, view_azimuths_deg, view_elevations_deg)
    if sigma_deg <= 0:
        out = np.zeros_like(cos)
        out[np.arange(len(cos)), np.argmax(cos, axis=1)] = 1.0
        return out.astype(np.float32)
    w = np.exp(-0.5 * (np.degrees(np.arccos(cos)) / sigma_deg) ** 2)
    w = np.maximum(w, 1e-12)
    return (w / w.sum(axis=1, keepdims=True)).astype(np.float32)


def nearest_view_index(angles_deg: np.ndarray, view_azimuths_deg, view_elevations_deg) -> np.ndarray:
    """[B, 3] query viewpoints -> [B] index of the view whose camera direction is nearest (int64)."""
    return np.argmax(_camera_cosines(angles_deg, view_azimuths_deg, view_elevations_deg), axis=1).astype(np.int64)


def _camera_cosines(angles_deg: np.ndarray, view_azimuths_deg, view_elevations_deg) -> np.ndarray:
    """[B, V] cosines between each query's camera direction and each view's (clipped to [-1, 1])."""
    views = np.stack([camera_direction(a, e) for a, e in zip(view_azimuths_deg, view_elevations_deg)])
    q = np.stack([camera_direction(float(a), float(e)) for a, e, _ in np.asarray(angles_deg)])
    return np.clip(q @ views.T, -1.0, 1.0)


def tta_grid_step_deg(view_azimuths_deg, shifts_deg) -> int:
    """The largest whole-degree azimuth step whose grid holds every view azimuth, shifted and mirrored."""
    step = 0
    for a in [*view_azimuths_deg, *shifts_deg]:
        if abs(a - round(a)) > 1e-9:
            raise ValueError(f"test-time augmentation needs whole-degree view azimuths and shifts, got {a}")
        step = math.gcd(step, int(round(float(a))) % 360)
    return step or 360
