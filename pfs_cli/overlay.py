"""Draw a mesh in a pose over a photo, so a person can check the pose by eye.

The pose comes in the ``pfs-pose/1`` record written by ``pfs predict`` (see
docs/OUTPUT.md): an egocentric ``R_obj2cam`` + ``t_obj2cam`` (of the file's ``orig`` frame) with
intrinsics, or an allocentric viewpoint + box, placed in the box with :func:`pfs_cli.camera.place_in_box`.
What is drawn is the ``norm`` mesh at ``(R_norm2cam, t_norm2cam)`` (norm units).
"""

from __future__ import annotations

import numpy as np

from .errors import PfsError

from .camera import Intrinsics, assumed_intrinsics, place_in_box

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
    """The grey render of the pose, of the mesh's simplified copy (:meth:`Mesh.simplified`: itself when small)."""
    return renderer.render(mesh.simplified(), R_norm2cam, t_norm2cam, intrinsics, style="grey")


# The longer side of an overlay (of each panel with ``side_by_side``) by default: a bigger photo is
# drawn downscaled, so a 10000 x 10000 photo costs a 2048 x 2048 render, not a 100-megapixel one.
OVERLAY_MAX_SIDE_PX = 2048


def bounded_size(width: int, height: int, max_side_px: int | None) -> tuple[int, int]:
    """``(width, height)`` scaled down (aspect kept, rounded, at least 1 px) so the longer side is at most ``max_side_px``."""
    if max_side_px is None or max(width, height) <= max_side_px:
        return int(width), int(height)
    s = max_side_px / max(width, height)
    return max(1, min(max_side_px, round(width * s))), max(1, min(max_side_px, round(height * s)))


def draw_overlay(photo, mesh, R_norm2cam, t_norm2cam, intrinsics: Intrinsics, renderer, side_by_side: bool = False,
                 max_side_px: int | None = OVERLAY_MAX_SIDE_PX):
    """PIL photo + pose of the norm mesh -> PIL overlay (or photo | overlay | mesh alone).

    ``intrinsics`` are those of the photo (scaled to its size when they are for another size).
    When the photo's longer side exceeds ``max_side_px`` (None: never), the photo is downscaled
    to it and the camera scaled with it, so the mesh lies at the same relative place; the
    output is then at most ``max_side_px`` on its longer side (each of the three panels with
    ``side_by_side``).
    """
    from PIL import Image

    if max_side_px is not None and max_side_px < 1:
        raise ValueError(f"max_side_px must be >= 1 or None, got {max_side_px}")
    if (photo.width, photo.height) != (intrinsics.width, intrinsics.height):
        intrinsics = intrinsics.scaled_to(photo.width, photo.height)
    size = bounded_size(photo.width, photo.height, max_side_px)
    if size != (photo.width, photo.height):
        # reducing_gap: a cheap box reduction first, then a bicubic pass; memory of the small image only
        photo = photo.resize(size, Image.BICUBIC, reducing_gap=3.0)
        intrinsics = intrinsics.scaled_to(*size)
    if photo.mode != "RGB":
        photo = photo.convert("RGB")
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


def add_caption(image, text: str, confidence: float | None = None):
    """``image`` (PIL RGB) with ``text`` in a dark band at its top left, the band's edge coloured by
    ``confidence`` (green >= 0.7, amber >= 0.4, red below; grey when None). Returns a new image."""
    from PIL import ImageDraw, ImageFont

    out = image.convert("RGB").copy()
    d = ImageDraw.Draw(out)
    size = max(11, min(28, out.height // 24))
    try:
        font = ImageFont.load_default(size=size)
    except TypeError:  # Pillow < 10.1
        font = ImageFont.load_default()
    x0, y0, x1, y1 = d.textbbox((6, 4), text, font=font)
    color = (150, 150, 150) if confidence is None else (60, 200, 80) if confidence >= 0.7 else \
        (240, 170, 30) if confidence >= 0.4 else (230, 50, 40)
    d.rectangle([0, 0, x1 + 6, y1 + 5], fill=(20, 20, 20))
    d.rectangle([0, y1 + 3, x1 + 6, y1 + 5], fill=color)
    d.text((6, 4), text, fill=(255, 255, 255), font=font)
    return out


def confidence_caption(confidence: dict | None) -> tuple[str, float | None]:
    """The overlay's caption of a record's ``confidence`` and the number it is coloured by."""
    c = None if not confidence else confidence.get("overall")
    return ("confidence: n/a (no calibration)" if c is None else f"confidence {float(c):.2f}"), c


# --- reading and checking a pose record -----------------------------------------------------------

# How far a record's R_obj2cam may be from orthonormal (max |R^T R - I|) and still be taken as a
# rotation: ground-truth files (BOP) are off by up to 1e-2, a scaled, sheared or garbage matrix by
# far more. An accepted matrix is projected onto the nearest rotation (SVD) before use.
ROTATION_TOLERANCE = 0.05

_FRAMES = ("allocentric", "egocentric")
_SCHEMA_HINT = "see docs/OUTPUT.md"


def _is_number(v) -> bool:
    import numbers

    return isinstance(v, numbers.Real) and not isinstance(v, (bool, np.bool_))


def _number(v, what: str, source: str) -> float:
    if not _is_number(v):
        raise PoseFileError(f"{source}: {what} must be a number, got {v!r} ({_SCHEMA_HINT})")
    f = float(v)
    if not np.isfinite(f):
        raise PoseFileError(f"{source}: {what} must be a finite number, got {v!r}")
    return f


def _as_list(v):
    return v.tolist() if isinstance(v, np.ndarray) else v


def _numbers(v, n: int, what: str, source: str) -> np.ndarray:
    v = _as_list(v)
    if not isinstance(v, (list, tuple)) or len(v) != n:
        raise PoseFileError(f"{source}: {what} must be a list of {n} numbers, got {_short(v)} ({_SCHEMA_HINT})")
    return np.array([_number(x, f"{what}[{i}]", source) for i, x in enumerate(v)], dtype=np.float64)


def _short(v) -> str:
    s = repr(v)
    return s if len(s) <= 80 else s[:77] + "..."


def _rotation(v, source: str, key: str = "R_obj2cam") -> np.ndarray:
    """A record's 3x3 rotation (nested rows, or 9 numbers row-major), checked and projected onto SO(3)."""
    v = _as_list(v)
    if isinstance(v, (list, tuple)) and len(v) == 9 and all(not isinstance(x, (list, tuple)) for x in v):
        R = _numbers(v, 9, repr(key), source).reshape(3, 3)
    elif isinstance(v, (list, tuple)) and len(v) == 3:
        R = np.stack([_numbers(row, 3, f"{key!r} row {i}", source) for i, row in enumerate(v)])
    else:
        raise PoseFileError(f"{source}: {key!r} must be a 3x3 matrix (3 rows of 3 numbers), got {_short(v)} ({_SCHEMA_HINT})")
    dev = float(np.abs(R.T @ R - np.eye(3)).max())
    if dev > ROTATION_TOLERANCE:
        raise PoseFileError(f"{source}: {key!r} is not a rotation: R^T R differs from the identity by {dev:.3g} "
                            f"(at most {ROTATION_TOLERANCE:g} accepted); give an orthonormal matrix with determinant +1")
    det = float(np.linalg.det(R))
    if det <= 0:
        raise PoseFileError(f"{source}: {key!r} is a reflection (determinant {det:.3g}), not a rotation; "
                            "give an orthonormal matrix with determinant +1")
    U, _, Vt = np.linalg.svd(R)
    return U @ Vt


def _record_intrinsics(v, source: str) -> Intrinsics:
    if not isinstance(v, dict):
        raise PoseFileError(f"{source}: 'intrinsics' must be an object {{fx, fy, cx, cy, width, height}}, got {_short(v)}")
    for k in ("fx", "fy", "cx", "cy", "width", "height"):
        if k not in v or v[k] is None:
            raise PoseFileError(f"{source}: 'intrinsics' lacks {k!r} (needs fx, fy, cx, cy, width, height; {_SCHEMA_HINT})")
    fx, fy, cx, cy = (_number(v[k], f"intrinsics {k!r}", source) for k in ("fx", "fy", "cx", "cy"))
    if fx <= 0 or fy <= 0:
        raise PoseFileError(f"{source}: intrinsics 'fx' and 'fy' must be > 0 (focal lengths in pixels), got {fx:g}, {fy:g}")
    wh = []
    for k in ("width", "height"):
        n = _number(v[k], f"intrinsics {k!r}", source)
        if n < 1 or n != int(n):
            raise PoseFileError(f"{source}: intrinsics {k!r} must be a whole number of pixels >= 1, got {v[k]!r}")
        wh.append(int(n))
    return Intrinsics(fx, fy, cx, cy, wh[0], wh[1])


def _check_given_intrinsics(intr: Intrinsics) -> Intrinsics:
    vals = (intr.fx, intr.fy, intr.cx, intr.cy)
    if not all(_is_number(x) and np.isfinite(float(x)) for x in vals) or intr.fx <= 0 or intr.fy <= 0:
        raise PoseFileError(f"intrinsics {','.join(map(str, vals))}: fx and fy must be finite and > 0, cx and cy finite")
    if not (_is_number(intr.width) and _is_number(intr.height)) or intr.width < 1 or intr.height < 1:
        raise PoseFileError(f"intrinsics for a {intr.width}x{intr.height} image: the size must be >= 1 px")
    return intr


def _viewpoint(v, source: str):
    from .pose import Viewpoint

    if not isinstance(v, dict):
        raise PoseFileError(f"{source}: 'viewpoint' must be an object {{azimuth, elevation, inplane}} in degrees, got {_short(v)}")
    for k in ("azimuth", "elevation"):
        if k not in v or v[k] is None:
            raise PoseFileError(f"{source}: 'viewpoint' lacks {k!r} (needs azimuth, elevation, inplane in degrees)")
    az = _number(v["azimuth"], "viewpoint 'azimuth'", source)
    el = _number(v["elevation"], "viewpoint 'elevation'", source)
    inp = _number(v["inplane"], "viewpoint 'inplane'", source) if v.get("inplane") is not None else 0.0
    if not -90.0 <= el <= 90.0:
        raise PoseFileError(f"{source}: viewpoint 'elevation' must be in [-90, 90] degrees, got {el:g}")
    return Viewpoint(az, el, inp)


def _bbox(v, source: str) -> list[float]:
    x, y, w, h = _numbers(v, 4, "'bbox' [x, y, w, h]", source)
    if w <= 0 or h <= 0:
        raise PoseFileError(f"{source}: 'bbox' [x, y, w, h] must have w > 0 and h > 0, got {_short(_as_list(v))}")
    return [float(x), float(y), float(w), float(h)]


def pose_from_record(record: dict, mesh, image_size: tuple[int, int], renderer, intrinsics: Intrinsics | None = None, source: str = "pose file"):
    """A pose record -> ``(R_norm2cam, t_norm2cam, intrinsics used)`` for drawing.

    Egocentric records with ``t_obj2cam`` are used as they are (with the record's
    intrinsics or ``intrinsics``); otherwise the rotation is taken as allocentric and
    placed in the record's ``bbox``.

    The fields used are checked first: a rotation that is not one (not 3x3, not finite,
    not orthonormal within :data:`ROTATION_TOLERANCE`, a reflection), a translation that is
    not 3 finite numbers or puts the object behind the camera, intrinsics, viewpoint or box
    that are not finite numbers (focal lengths, box sides > 0) raise :class:`PoseFileError`
    naming ``source``. A nearly orthonormal rotation is projected onto the nearest one.
    """
    from .pose import viewpoint_to_rotation

    if not isinstance(record, dict):
        raise PoseFileError(f"{source}: expected one JSON object (a pfs-pose/1 record, {_SCHEMA_HINT})")

    def need(key):
        if key not in record or record[key] is None:
            raise PoseFileError(f"{source}: missing field {key!r} (expected a pfs-pose/1 record, {_SCHEMA_HINT})")
        return record[key]

    frame = record.get("frame", "allocentric")
    if frame is not None and frame not in _FRAMES:
        raise PoseFileError(f"{source}: 'frame' must be 'allocentric' or 'egocentric', got {_short(frame)}")
    if intrinsics is not None:
        intr = _check_given_intrinsics(intrinsics)
    elif record.get("intrinsics"):
        intr = _record_intrinsics(record["intrinsics"], source)
    else:
        intr = None
    if frame == "egocentric" and record.get("t_obj2cam") is not None and intr is not None:
        R_orig2cam = _rotation(need("R_obj2cam"), source)  # the record's R_obj2cam is of the file's frame
        t_orig2cam = _numbers(record["t_obj2cam"], 3, "'t_obj2cam'", source)
        if t_orig2cam[2] <= 0:
            raise PoseFileError(f"{source}: 't_obj2cam' has z = {t_orig2cam[2]:g} <= 0: the object would be behind the camera "
                                "(OpenCV camera, z forward); z must be > 0")
        R_norm2cam, t_norm2cam_orig_units = mesh.pose_to_norm_file_units(R_orig2cam, t_orig2cam)
        if t_norm2cam_orig_units[2] <= 0:
            raise PoseFileError(f"{source}: the pose puts the mesh's centre behind the camera "
                                f"(z = {t_norm2cam_orig_units[2]:g} <= 0); check 't_obj2cam' and 'up'")
        return R_norm2cam, t_norm2cam_orig_units * mesh.scale, intr
    bbox = _bbox(need("bbox"), source)
    if record.get("R_obj2cam") is not None and frame == "allocentric":
        R_norm2virt, _ = mesh.pose_to_norm_file_units(_rotation(record["R_obj2cam"], source))
    else:
        R_norm2virt = viewpoint_to_rotation(_viewpoint(need("viewpoint"), source))
    intr = intr or assumed_intrinsics(*image_size)
    R_norm2cam, t_norm2cam = place_in_box(mesh, R_norm2virt, bbox, intr, renderer)
    return R_norm2cam, t_norm2cam, intr
