"""Where the object sits in the camera: from a box, intrinsics and a rotation to a full pose.

The network gives an allocentric rotation (relative to the ray through the crop
centre, see :mod:`pfs_cli.camera`). With intrinsics (given or assumed) and the box,
:func:`place_in_box` finds the egocentric ``R_obj2cam`` and the translation whose
render fills the box: the object is moved along the box's ray until the render's
box has the size of the given box, and the ray is moved until the two boxes share a
centre. The rotation stays the one seen along the ray through the box centre (the
definition of the allocentric viewpoint); only the translation moves. Both in the
``norm`` frame of :class:`pfs_cli.mesh.Mesh` (unit radius).
"""

from __future__ import annotations

import math

import numpy as np

from .camera import (
    Intrinsics,
    allocentric_to_egocentric,
    bbox_center,
    mask_to_bbox,
    ray_direction,
    translation_on_ray,
)

ASSUMED_FOV_Y_DEG = 50.0  # when no intrinsics are known: a typical phone / webcam lens, about 28 mm equivalent


def assumed_intrinsics(width: int, height: int) -> Intrinsics:
    """Intrinsics assumed for a photo without calibration: square pixels, centred, 50 deg vertical FoV."""
    return Intrinsics.from_fov(width, height, ASSUMED_FOV_Y_DEG)


def place_in_box(
    mesh,
    R_obj2virt: np.ndarray,
    bbox_xywh,
    intrinsics: Intrinsics,
    renderer,
    iterations: int = 3,
    max_side_px: int = 320,
) -> tuple[np.ndarray, np.ndarray]:
    """Allocentric rotation + box -> ``(R_norm2cam, t_norm2cam)`` (norm units), egocentric.

    Renders the silhouette at most ``iterations`` times at a reduced resolution.
    """
    x, y, w, h = (float(v) for v in bbox_xywh)
    f = 0.5 * (intrinsics.fx + intrinsics.fy)
    depth = f * 2.0 / max(w, h)  # unit sphere: diameter 2 spans about the box
    target_c = bbox_center(bbox_xywh)
    aim = target_c.copy()
    shrink = min(1.0, max_side_px / max(intrinsics.width, intrinsics.height))
    small = intrinsics.scaled_to(max(8, round(intrinsics.width * shrink)), max(8, round(intrinsics.height * shrink)))
    sx, sy = small.width / intrinsics.width, small.height / intrinsics.height
    R = allocentric_to_egocentric(R_obj2virt, ray_direction(target_c, intrinsics.K))
    for _ in range(iterations):
        t = translation_on_ray(ray_direction(aim, intrinsics.K), depth)
        res = renderer.render(mesh, R, t, small, depth_only=True)
        box = mask_to_bbox(res.mask)
        if box is None:  # out of view: keep the first guess
            break
        bx, by, bw, bh = box[0] / sx, box[1] / sy, box[2] / sx, box[3] / sy
        ratio = math.hypot(bw, bh) / math.hypot(w, h)
        depth *= ratio
        got_c = np.array([bx + bw / 2.0, by + bh / 2.0])
        aim = aim + (target_c - got_c)
        if abs(ratio - 1.0) < 0.01 and np.abs(target_c - got_c).max() < 0.5:
            break
    return R, translation_on_ray(ray_direction(aim, intrinsics.K), depth)
