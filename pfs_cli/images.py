"""Image loading and the crop the network sees.

Pixels as in :mod:`pfs_cli.camera`: ``(u, v)``, u right, v down, boxes ``(x, y, w, h)``.
"""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np

from .errors import PfsError

from .camera import crop_transform, mask_to_bbox

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp")


class ImageError(PfsError):
    """An image that cannot be used; the message names the file and the problem."""


def load_image(path: str | os.PathLike, keep_alpha: bool = False):
    """Open an image as a PIL image in RGB (or RGBA with ``keep_alpha`` when it has alpha).

    Applies the EXIF orientation; 16-bit and float images are scaled to 8 bits;
    grey and palette images are converted.
    """
    from PIL import Image, ImageOps, UnidentifiedImageError

    p = Path(path)
    if not p.exists():
        raise ImageError(f"{p}: no such file")
    if p.is_dir():
        raise ImageError(f"{p}: is a folder, expected an image")
    try:
        with Image.open(p) as im:
            im.load()
            im = ImageOps.exif_transpose(im)
    except UnidentifiedImageError:
        raise ImageError(f"{p}: not an image (or an image format Pillow cannot read)") from None
    except (OSError, SyntaxError, ValueError) as e:
        raise ImageError(f"{p}: corrupt or truncated image ({str(e)[:100]})") from None
    if im.mode in ("I;16", "I;16B", "I;16L", "I", "F"):
        a = np.asarray(im, dtype=np.float64)
        hi = a.max() if a.size and a.max() > 255 else 255.0
        im = Image.fromarray(np.clip(a / hi * 255.0, 0, 255).astype(np.uint8)).convert("RGB")
    has_alpha = im.mode in ("RGBA", "LA", "PA") or (im.mode == "P" and "transparency" in im.info)
    if keep_alpha and has_alpha:
        return im.convert("RGBA")
    return im.convert("RGB")


def alpha_bbox(img) -> tuple[int, int, int, int] | None:
    """The box of the non-transparent pixels of an RGBA image (None: no alpha or all transparent)."""
    if img.mode != "RGBA":
        return None
    alpha = np.asarray(img)[..., 3]
    if alpha.min() == 255:
        return None
    return mask_to_bbox(alpha > 127)


def resize_and_pad(img, bbox_xywh, size: int):
    """The network's crop: the box's longer side scaled to ``size``, centred, zero padding.

    Pixels of the box outside the image are zero too. The coordinate map is
    :func:`pfs_cli.camera.crop_transform` (exact up to rounding to whole output pixels).
    Returns an RGB PIL image ``size`` x ``size``.
    """
    from PIL import Image

    img = img.convert("RGB")
    ct = crop_transform(bbox_xywh, size)
    x, y, w, h = (float(v) for v in bbox_xywh)
    # the part of the box inside the image, in image pixels
    l, t = max(0.0, x), max(0.0, y)
    r, b = min(float(img.width), x + w), min(float(img.height), y + h)
    canvas = Image.new("RGB", (size, size))
    if r - l < 1e-6 or b - t < 1e-6:
        return canvas
    (u0, v0), (u1, v1) = ct.image_to_crop(np.array([[l, t], [r, b]]))
    iu0, iv0 = int(math.floor(u0 + 0.5)), int(math.floor(v0 + 0.5))
    iu1, iv1 = int(math.floor(u1 + 0.5)), int(math.floor(v1 + 0.5))
    if iu1 <= iu0 or iv1 <= iv0:
        return canvas
    # sample exactly the image region that maps onto the integer output pixels
    (sl, st), (sr, sb) = ct.crop_to_image(np.array([[iu0, iv0], [iu1, iv1]]))
    sl, st = max(0.0, sl), max(0.0, st)
    sr, sb = min(float(img.width), sr), min(float(img.height), sb)
    part = img.resize((iu1 - iu0, iv1 - iv0), Image.BILINEAR, box=(sl, st, sr, sb), reducing_gap=2.0)
    canvas.paste(part, (iu0, iv0))
    return canvas


def to_tensor_layout(img, mean=None, std=None) -> np.ndarray:
    """PIL RGB -> float32 (3, H, W) in [0, 1], optionally normalised ``(x - mean) / std``."""
    a = np.asarray(img.convert("RGB"), dtype=np.float32) / 255.0
    if mean is not None:
        a = (a - np.asarray(mean, np.float32)) / np.asarray(std, np.float32)
    return np.ascontiguousarray(a.transpose(2, 0, 1))


def save_image_atomic(img, path: str | os.PathLike) -> None:
    """Write a PIL image through a temporary file and rename, so no half-written file is left."""
    from .atomic import write_atomic

    fmt = {".jpg": "JPEG", ".jpeg": "JPEG"}.get(Path(path).suffix.lower(), "PNG")
    write_atomic(path, lambda f: img.save(f, format=fmt), mode="wb")
