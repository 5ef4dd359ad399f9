"""Draw a mesh in a pose over a photo, so a person can check the pose by eye.

The pose comes in the ``pfs-pose/1`` record written by ``pfs predict`` (see
docs/OUTPUT.md): an egocentric ``R_obj2cam`` + ``t_obj2cam`` with intrinsics, or an
allocentric viewpoint + box, placed in the box with :func:`pfs_cli.placement.place_in_box`.
"""

from __future__ import annotations

import numpy as np

from .errors import PfsError

from .camera import Intrinsics
from .placement import assumed_intrinsics, place_in_box

OVERLAY_RGB = (40, 200, 255)  # tint of the shaded mesh
CONTOUR_RGB = (255, 230, 0)


class PoseFileError(PfsError):
    """A pose record that cannot be used; the message names the file and the missing field."""


def blend_render(photo_rgb: np.ndarray, render, alpha: float = 0.55, tint=OVERLAY_RGB, contour=CONTOUR_RGB) -> np.ndarray:
    """Shaded, tinted mesh blended over the photo inside its mask, plus a 2-px contour line."""
    from PIL import Image, ImageFilter

    out = photo_rgb.astype(np.float32).copy()
    m = render.mask
    shade = render.color.astype(np.float32).mean(axis=2, keepdims=True) / 255.0
    tinted = np.clip(shade * 1.3, 0, 1) * np.asarray(tint, np.float32)
    out[m] = (1 - alpha) * out[m] + alpha * tinted[m]
    mask_img = Image.fromarray((m * 255).astype(np.uint8))
    grown = np.asarray(mask_img.filter(ImageFilter.MaxFilter(3))) > 0
    shrunk = np.asarray(mask_img.filter(ImageFilter.MinFilter(3))) > 0
    edge = grown & ~shrunk
    out[edge] = contour
    return np.clip(out, 0, 255).astype(np.uint8)


def render_pose(renderer, mesh, R_norm2cam, t_norm2cam, intrinsics: Intrinsics):
    return renderer.render(mesh, R_norm2cam, t_norm2cam, intrinsics, style="grey")


def draw_overlay(photo, mesh, R_norm2cam, t_norm2cam, intrinsics: Intrinsics, renderer, side_by_side: bool = False):
    """PIL photo + pose of the norm mesh -> PIL overlay (or photo | overlay | mesh alone)."""
    from PIL import Image

    photo = photo.convert("RGB")
    if (photo.width, photo.height) != (intrinsics.width, intrinsics.height):
        intrinsics = intrinsics.scaled_to(photo.width, photo.height)
    res = render_pose(renderer, mesh, R_norm2cam, t_norm2cam, intrinsics)
    arr = np.asarray(photo)
    over = Image.fromarray(blend_render(arr, res))
    if not side_by_side:
        return over
    alone = np.full_like(arr, 40)
    alone[res.mask] = res.color[res.mask]
    sheet = Image.new("RGB", (photo.width * 3, photo.height))
    for i, im in enumerate((photo, over, Image.fromarray(alone))):
        sheet.paste(im, (i * photo.width, 0))
    return sheet


def pose_from_record(record: dict, mesh, image_size: tuple[int, int], renderer, intrinsics: Intrinsics | None = None, source: str = "pose file"):
    """A pose record -> ``(R_norm2cam, t_norm2cam, intrinsics used)`` for drawing.

    Egocentric records with ``t_obj2cam`` are used as they are (with the record's
    intrinsics or ``intrinsics``); otherwise the rotation is taken as allocentric and
    placed in the record's ``bbox``.
    """
    from .pose import Viewpoint, viewpoint_to_rotation

    def need(key):
        if key not in record or record[key] is None:
            raise PoseFileError(f"{source}: missing field {key!r} (expected a pfs-pose/1 record, see docs/OUTPUT.md)")
        return record[key]

    try:
        intr = intrinsics
        if intr is None and record.get("intrinsics"):
            intr = Intrinsics(**{k: record["intrinsics"][k] for k in ("fx", "fy", "cx", "cy", "width", "height")})
        frame = record.get("frame", "allocentric")
        if frame == "egocentric" and record.get("t_obj2cam") is not None and intr is not None:
            R = np.asarray(need("R_obj2cam"), dtype=np.float64).reshape(3, 3)
            t = np.asarray(record["t_obj2cam"], dtype=np.float64).reshape(3)
            R_n, t_c = mesh.pose_from_orig(R, t)
            return R_n, t_c * mesh.scale, intr
        bbox = need("bbox")
        if record.get("R_obj2cam") is not None and frame == "allocentric":
            R_allo, _ = mesh.pose_from_orig(np.asarray(record["R_obj2cam"], dtype=np.float64).reshape(3, 3))
        else:
            R_allo = viewpoint_to_rotation(Viewpoint.from_dict(need("viewpoint")))
        if len(bbox) != 4:
            raise PoseFileError(f"{source}: 'bbox' must be [x, y, w, h], got {bbox!r}")
    except (KeyError, TypeError, ValueError) as e:
        if isinstance(e, PoseFileError):
            raise
        raise PoseFileError(f"{source}: malformed pose record ({type(e).__name__}: {e})") from None
    intr = intr or assumed_intrinsics(*image_size)
    R_n, t_n = place_in_box(mesh, R_allo, bbox, intr, renderer)
    return R_n, t_n, intr
