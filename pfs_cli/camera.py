"""Cameras, boxes and crops; placement (an allocentric rotation + a box -> a full pose).

Conventions (see :mod:`pfs_cli.pose` for the object frame and viewpoints):

* Camera frames. **OpenCV** (vision): x right, y down, z forward. **OpenGL**
  (graphics, pyrender): x right, y up, z backward. :func:`opencv_to_opengl` is
  the one converter; nothing else flips axes.
* Pixels: ``(u, v)`` with u to the right and v down; pixel centres at integer
  + 0.5 (the top-left pixel covers [0, 1) x [0, 1)).
* Boxes: ``bbox_xywh = (x, y, w, h)`` in pixels, (x, y) the top-left corner.
* Intrinsics ``K = [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]``.
* Allocentric vs egocentric: a crop sees the object along the ray through the
  crop centre. The *virtual camera* of a crop has its optical axis on that
  ray and is turned from the real camera by the smallest rotation
  ``R_virt2cam`` (axis ``z x ray``). Then
  ``R_src2cam (egocentric) = R_virt2cam @ R_src2virt (allocentric)``.
* ``src`` in a name: the object frame the caller works in (``orig`` or ``norm`` of
  :mod:`pfs_cli.mesh`, docs/ARCHITECTURE.md "Frames"); the function does not care which.
* Placement: :func:`place_in_box` turns the network's allocentric rotation and a box
  into the egocentric ``R_norm2cam`` and the translation whose projection fills the
  box; :func:`assumed_intrinsics` stands in for a photo without calibration. It lives
  here, below predict/, because overlay.py (which predict/ and evaluate/ use) needs it too.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .errors import PfsError
from .pose import vectors_to_rotation

# OpenCV <-> OpenGL camera axes: flip y and z. Its own inverse.
_CV_GL = np.diag([1.0, -1.0, -1.0])


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics in pixels for an image of ``width`` x ``height``."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @classmethod
    def from_fov(cls, width: int, height: int, fov_y_deg: float) -> "Intrinsics":
        """Square pixels, principal point at the image centre, vertical field of view."""
        fy = 0.5 * height / math.tan(math.radians(fov_y_deg) / 2.0)
        return cls(fy, fy, width / 2.0, height / 2.0, int(width), int(height))

    @classmethod
    def from_K(cls, K, width: int, height: int) -> "Intrinsics":
        K = np.asarray(K, dtype=np.float64)
        return cls(float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]), int(width), int(height))

    def as_dict(self) -> dict:
        return {"fx": self.fx, "fy": self.fy, "cx": self.cx, "cy": self.cy, "width": self.width, "height": self.height}

    def scaled_to(self, width: int, height: int) -> "Intrinsics":
        """The same camera for an image resized to ``width`` x ``height``."""
        sx, sy = width / self.width, height / self.height
        return Intrinsics(self.fx * sx, self.fy * sy, self.cx * sx, self.cy * sy, int(width), int(height))


def opencv_to_opengl(R_cv: np.ndarray, t_cv: np.ndarray | None = None):
    """Pose in an OpenCV camera -> the same pose in an OpenGL camera (and back: it is an involution).

    ``R_cv`` maps an object frame -> OpenCV camera; returns ``R_gl`` (and ``t_gl`` when ``t_cv`` is given).
    """
    R_gl = _CV_GL @ np.asarray(R_cv, dtype=np.float64)
    if t_cv is None:
        return R_gl
    return R_gl, _CV_GL @ np.asarray(t_cv, dtype=np.float64)


def transform_points(points: np.ndarray, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """``(N, 3)`` points -> ``R @ p + t`` for each row, float64 (e.g. object -> camera with
    ``R_src2cam`` (3, 3) and ``t_src2cam`` (3,))."""
    p = np.asarray(points, dtype=np.float64)
    return p @ np.asarray(R, dtype=np.float64).T + np.asarray(t, dtype=np.float64).reshape(1, 3)


def project_points(points_src: np.ndarray, R_src2cam: np.ndarray, t_src2cam: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Project Nx3 object points (of the frame ``src``) to Nx2 pixels (u, v) with an OpenCV camera."""
    p_cam = transform_points(points_src, R_src2cam, t_src2cam)
    uvw = p_cam @ np.asarray(K, dtype=np.float64).T
    return uvw[:, :2] / uvw[:, 2:3]


# --- boxes and crops ---------------------------------------------------------------------------


class BoxError(PfsError):
    """A box that does not fit its image."""


def validate_bbox(bbox_xywh, image_width: int, image_height: int) -> tuple[float, float, float, float]:
    """Check a box against an image; returns it as floats. Raises :class:`BoxError` with the reason."""
    try:
        x, y, w, h = (float(v) for v in bbox_xywh)
    except (TypeError, ValueError):
        raise BoxError(f"box must be 4 numbers x,y,w,h, got {bbox_xywh!r}") from None
    if not all(math.isfinite(v) for v in (x, y, w, h)):
        raise BoxError(f"box has non-finite values: {bbox_xywh!r}")
    if w < 2 or h < 2:
        raise BoxError(f"box {x:g},{y:g},{w:g},{h:g} is smaller than 2 px")
    if x + w <= 0 or y + h <= 0 or x >= image_width or y >= image_height:
        raise BoxError(f"box {x:g},{y:g},{w:g},{h:g} lies outside the {image_width}x{image_height} image")
    return x, y, w, h


@dataclass(frozen=True)
class CropTransform:
    """Affine map of a resize-and-pad crop: ``crop_uv = scale * image_uv + offset``."""

    scale: float
    offset_u: float
    offset_v: float
    size: int

    def image_to_crop(self, uv: np.ndarray) -> np.ndarray:
        uv = np.asarray(uv, dtype=np.float64)
        return uv * self.scale + np.array([self.offset_u, self.offset_v])

    def crop_to_image(self, uv: np.ndarray) -> np.ndarray:
        uv = np.asarray(uv, dtype=np.float64)
        return (uv - np.array([self.offset_u, self.offset_v])) / self.scale

    def crop_intrinsics(self, K: np.ndarray) -> Intrinsics:
        """Intrinsics of the crop seen as a (zoomed, shifted) image of the same camera."""
        K = np.asarray(K, dtype=np.float64)
        return Intrinsics(
            K[0, 0] * self.scale,
            K[1, 1] * self.scale,
            K[0, 2] * self.scale + self.offset_u,
            K[1, 2] * self.scale + self.offset_v,
            self.size,
            self.size,
        )


def crop_transform(bbox_xywh, size: int) -> CropTransform:
    """Resize-and-pad: the box's longer side fills ``size`` px, the box is centred, the rest is padding."""
    x, y, w, h = (float(v) for v in bbox_xywh)
    s = size / max(w, h)
    return CropTransform(s, size / 2.0 - s * (x + w / 2.0), size / 2.0 - s * (y + h / 2.0), int(size))


def square_box(bbox_xywh, scale: float = 1.0) -> tuple[float, float, float, float]:
    """The square box of side ``scale * max(w, h)`` with the same centre."""
    x, y, w, h = (float(v) for v in bbox_xywh)
    side = max(w, h) * scale
    return x + w / 2.0 - side / 2.0, y + h / 2.0 - side / 2.0, side, side


def network_crop_box(bbox_xywh, crop_context: float) -> tuple[float, float, float, float]:
    """The region the network sees for a box (``ModelConfig.crop_context``): the box itself (0),
    or the square box of side ``crop_context * max(w, h)`` around its centre. The centre, and so
    the ray of the allocentric viewpoint, is the box's in both cases."""
    if not crop_context:
        return tuple(float(v) for v in bbox_xywh)
    return square_box(bbox_xywh, crop_context)


def box_iou(a_xywh, b_xywh) -> float:
    """Intersection over union of two boxes (x, y, w, h); 0 when the union is empty."""
    ax, ay, aw, ah = (float(v) for v in a_xywh)
    bx, by, bw, bh = (float(v) for v in b_xywh)
    iw = max(0.0, min(ax + aw, bx + bw) - max(ax, bx))
    ih = max(0.0, min(ay + ah, by + bh) - max(ay, by))
    inter = iw * ih
    union = aw * ah + bw * bh - inter
    return inter / union if union > 0 else 0.0


def bbox_center(bbox_xywh) -> np.ndarray:
    x, y, w, h = (float(v) for v in bbox_xywh)
    return np.array([x + w / 2.0, y + h / 2.0])


def mask_to_bbox(mask: np.ndarray) -> tuple[int, int, int, int] | None:
    """Tight box (x, y, w, h) of a boolean mask, or None when the mask is empty."""
    ys, xs = np.nonzero(mask)
    if len(xs) == 0:
        return None
    x0, x1, y0, y1 = int(xs.min()), int(xs.max()), int(ys.min()), int(ys.max())
    return x0, y0, x1 - x0 + 1, y1 - y0 + 1


# --- allocentric <-> egocentric ------------------------------------------------------------------


def ray_direction(uv, K: np.ndarray) -> np.ndarray:
    """Unit ray (OpenCV camera) through pixel ``uv``."""
    d = np.linalg.inv(np.asarray(K, dtype=np.float64)) @ np.array([uv[0], uv[1], 1.0])
    return d / np.linalg.norm(d)


def virtual_to_camera_rotation(ray_cam: np.ndarray) -> np.ndarray:
    """``R_virt2cam``: the smallest rotation taking the optical axis (0, 0, 1) onto ``ray_cam``."""
    return vectors_to_rotation((0.0, 0.0, 1.0), ray_cam)


def allocentric_to_egocentric(R_src2virt: np.ndarray, ray_cam: np.ndarray) -> np.ndarray:
    """Rotation seen by the crop's virtual camera -> rotation in the real camera (``R_src2cam``)."""
    return virtual_to_camera_rotation(ray_cam) @ np.asarray(R_src2virt, dtype=np.float64)


def egocentric_to_allocentric(R_src2cam: np.ndarray, ray_cam: np.ndarray) -> np.ndarray:
    """Rotation in the real camera -> rotation seen along ``ray_cam`` (``R_src2virt``)."""
    return virtual_to_camera_rotation(ray_cam).T @ np.asarray(R_src2cam, dtype=np.float64)


def translation_on_ray(ray_cam: np.ndarray, depth: float) -> np.ndarray:
    """The point on ``ray_cam`` at depth ``depth`` (its z, in the caller's units), as a ``t_src2cam``."""
    r = np.asarray(ray_cam, dtype=np.float64)
    return r * (depth / r[2])


# --- placement: an allocentric rotation + a box -> a full pose ----------------------------------
#
# With intrinsics (given or assumed) and the box, :func:`place_in_box` finds the egocentric
# ``R_norm2cam`` and the translation whose projection fills the box: the object is moved along the
# box's ray until its projected box has the size of the given box, and the ray is moved until the two
# boxes share a centre. The rotation stays the one seen along the ray through the box centre (the
# definition of the allocentric viewpoint); only the translation moves. The box of a rendered
# silhouette is the box of the projected vertices, and those of the convex hull suffice: no rendering
# is needed. All in the ``norm`` frame of :class:`pfs_cli.mesh.Mesh` (unit radius).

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


def place_in_box(mesh, R_norm2virt: np.ndarray, bbox_xywh, intrinsics: Intrinsics, renderer=None, iterations: int = 8):
    """Allocentric rotation + box -> ``(R_norm2cam, t_norm2cam)`` (norm units), egocentric.

    ``renderer`` is not needed (kept for callers that pass one).
    """
    x, y, w, h = (float(v) for v in bbox_xywh)
    K = intrinsics.K
    depth_radii = max(depth_from_box(bbox_xywh, intrinsics), 1.05)  # the unit sphere spans about the box; stay in front
    target_c = bbox_center(bbox_xywh)  # pixels, as aim and got_c
    aim = target_c.copy()
    R_norm2cam = allocentric_to_egocentric(R_norm2virt, ray_direction(target_c, K))
    points_norm = hull_points(mesh)
    for _ in range(iterations):
        t_norm2cam = translation_on_ray(ray_direction(aim, K), depth_radii)
        if transform_points(points_norm, R_norm2cam, t_norm2cam)[:, 2].min() <= 1e-6:  # part of the object behind the camera: back off
            depth_radii *= 1.5
            continue
        uv = project_points(points_norm, R_norm2cam, t_norm2cam, K)
        (u0, v0), (u1, v1) = uv.min(axis=0), uv.max(axis=0)
        ratio = math.hypot(u1 - u0, v1 - v0) / math.hypot(w, h)
        depth_radii *= ratio
        got_c = np.array([(u0 + u1) / 2.0, (v0 + v1) / 2.0])
        aim = aim + (target_c - got_c)
        if abs(ratio - 1.0) < 1e-4 and np.abs(target_c - got_c).max() < 0.05:
            break
    return R_norm2cam, translation_on_ray(ray_direction(aim, K), depth_radii)
