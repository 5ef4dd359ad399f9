"""Where the object sits in the camera: from a box, intrinsics and a rotation to a full pose.

The network gives an allocentric rotation (relative to the ray through the crop
centre, see :mod:`pfs_cli.camera`). With intrinsics (given or assumed) and the box,
:func:`place_in_box` finds the egocentric ``R_obj2cam`` and the translation whose
projection fills the box: the object is moved along the box's ray until its projected
box has the size of the given box, and the ray is moved until the two boxes share a
centre. The rotation stays the one seen along the ray through the box centre (the
definition of the allocentric viewpoint); only the translation moves.

The box of a rendered silhouette is the box of the projected vertices, and those of the
convex hull suffice: no rendering is needed. All in the ``norm`` frame of
:class:`pfs_cli.mesh.Mesh` (unit radius).
"""

from __future__ import annotations

import math

import numpy as np

from .camera import (
    Intrinsics,
    allocentric_to_egocentric,
    bbox_center,
    project_points,
    ray_direction,
    transform_points,
    translation_on_ray,
)

ASSUMED_FOV_Y_DEG = 50.0  # when no intrinsics are known: a typical phone / webcam lens, about 28 mm equivalent
MAX_HULL_POINTS = 4000


def assumed_intrinsics(width: int, height: int) -> Intrinsics:
    """Intrinsics assumed for a photo without calibration: square pixels, centred, 50 deg vertical FoV."""
    return Intrinsics.from_fov(width, height, ASSUMED_FOV_Y_DEG)


def depth_from_box(bbox_xywh, intrinsics: Intrinsics) -> float:
    """The depth (camera z, in ``norm`` units: bounding-sphere radii) at which the unit bounding
    sphere's diameter spans the box's longer side: ``f * 2 / max(w, h)`` with ``f`` the mean focal
    length in pixels (a small-angle estimate; a side under 1 px counts as 1 px)."""
    side = max(float(bbox_xywh[2]), float(bbox_xywh[3]), 1.0)
    f = 0.5 * (intrinsics.fx + intrinsics.fy)
    return f * 2.0 / side


def hull_points(mesh) -> np.ndarray:
    """Vertices of the mesh's convex hull (norm frame), cached on the mesh."""
    pts = mesh.extra.get("hull_points")
    if pts is None:
        try:
            pts = np.asarray(mesh.trimesh.convex_hull.vertices)
        except Exception:  # degenerate (flat) meshes: qhull fails; all vertices do the same job
            pts = mesh.vertices
        if len(pts) > MAX_HULL_POINTS:
            pts = pts[np.linspace(0, len(pts) - 1, MAX_HULL_POINTS).astype(int)]
        mesh.extra["hull_points"] = pts
    return pts


def place_in_box(mesh, R_obj2virt: np.ndarray, bbox_xywh, intrinsics: Intrinsics, renderer=None, iterations: int = 8):
    """Allocentric rotation + box -> ``(R_norm2cam, t_norm2cam)`` (norm units), egocentric.

    ``renderer`` is not needed (kept for callers that pass one).
    """
    x, y, w, h = (float(v) for v in bbox_xywh)
    K = intrinsics.K
    depth = max(depth_from_box(bbox_xywh, intrinsics), 1.05)  # the unit sphere spans about the box; stay in front
    target_c = bbox_center(bbox_xywh)
    aim = target_c.copy()
    R = allocentric_to_egocentric(R_obj2virt, ray_direction(target_c, K))
    pts = hull_points(mesh)
    for _ in range(iterations):
        t = translation_on_ray(ray_direction(aim, K), depth)
        if transform_points(pts, R, t)[:, 2].min() <= 1e-6:  # part of the object behind the camera: back off
            depth *= 1.5
            continue
        uv = project_points(pts, R, t, K)
        (u0, v0), (u1, v1) = uv.min(axis=0), uv.max(axis=0)
        ratio = math.hypot(u1 - u0, v1 - v0) / math.hypot(w, h)
        depth *= ratio
        got_c = np.array([(u0 + u1) / 2.0, (v0 + v1) / 2.0])
        aim = aim + (target_c - got_c)
        if abs(ratio - 1.0) < 1e-4 and np.abs(target_c - got_c).max() < 0.05:
            break
    return R, translation_on_ray(ray_direction(aim, K), depth)
