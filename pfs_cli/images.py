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


# Our own limit on the pixels of a photo, checked from the header before anything is decoded.
# Pillow keeps an RGB (or RGBA) image in 4 bytes a pixel, so a decode of 150 megapixels is 600 MB;
# loading holds at most two such copies at once (the decode and its EXIF-oriented copy), 1.2 GB,
# which keeps `pfs predict` of any one photo under about 2 GB with the network beside it. A
# 12000 x 12000 photo (144 MP) still loads; 14000 x 14000 (196 MP) is refused. Pillow's own
# decompression-bomb check (a warning above 89 MP, an error above 179 MP) is handled here: its
# warning is silenced for the images we accept, its error becomes an ImageError like ours.
MAX_IMAGE_PIXELS = 150_000_000

_HIGH_BIT_MODES = ("I;16", "I;16B", "I;16L", "I", "F")


def _too_large(p: Path, size: tuple[int, int]) -> ImageError:
    w, h = size
    return ImageError(
        f"{p}: image of {w}x{h} px ({w * h:,} pixels) is over the limit of {MAX_IMAGE_PIXELS:,} pixels "
        f"({MAX_IMAGE_PIXELS / 1e6:g} megapixels); downscale it (e.g. to 8000 px on its longer side)"
    )


def _header_size(p: Path) -> tuple[int, int] | None:
    """The size in an image's header with Pillow's bomb check off (nothing is decoded); None if unreadable."""
    from PIL import Image

    saved = Image.MAX_IMAGE_PIXELS
    Image.MAX_IMAGE_PIXELS = None
    try:
        with Image.open(p) as im:
            return im.size
    except Exception:
        return None
    finally:
        Image.MAX_IMAGE_PIXELS = saved


def _high_bit_to_rgb(im):
    """A 16-bit or float grey image scaled to 8 bits (max -> 255 when above 255), as RGB; row chunks keep memory low."""
    from PIL import Image

    a = np.asarray(im)
    hi = float(a.max()) if a.size else 255.0
    hi = hi if hi > 255 else 255.0
    out = np.empty(a.shape, np.uint8)
    step = max(1, (1 << 22) // max(1, a.shape[1]))  # about 4 M pixels per chunk
    for i in range(0, a.shape[0], step):
        out[i : i + step] = np.clip(a[i : i + step].astype(np.float32) * np.float32(255.0 / hi), 0, 255)
    del a
    return Image.fromarray(out).convert("RGB")


def header_pixels(path: str | os.PathLike) -> int:
    """Width x height read from an image file's header, nothing decoded (to budget memory before
    loading); 0 when the file cannot be read as an image (:func:`load_image` then says why)."""
    import warnings

    from PIL import Image

    p = Path(path)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)
            with Image.open(p) as im:
                return im.width * im.height
    except Image.DecompressionBombError:
        size = _header_size(p)
        return size[0] * size[1] if size else 0
    except Exception:
        return 0


def load_image(path: str | os.PathLike, keep_alpha: bool = False):
    """Open an image as a PIL image in RGB (or RGBA with ``keep_alpha`` when it has alpha).

    Applies the EXIF orientation; 16-bit and float images are scaled to 8 bits;
    grey and palette images are converted. Images above :data:`MAX_IMAGE_PIXELS` are
    refused from their header, before decoding.
    """
    import warnings

    from PIL import Image, ImageOps, UnidentifiedImageError

    p = Path(path)
    if not p.exists():
        raise ImageError(f"{p}: no such file")
    if p.is_dir():
        raise ImageError(f"{p}: is a folder, expected an image")
    try:
        with warnings.catch_warnings():
            # below our own limit Pillow's bomb warning is noise; above it we refuse first
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)
            with Image.open(p) as im:  # lazy: reads the header only
                if im.width * im.height > MAX_IMAGE_PIXELS:
                    raise _too_large(p, im.size)
                im.load()
                # a new image (turned, or a copy) that outlives the file; the decode is freed on close
                out = ImageOps.exif_transpose(im)
    except Image.DecompressionBombError:
        # Pillow refuses above twice its limit (179 MP by default), which is above ours
        size = _header_size(p)
        if size is not None:
            raise _too_large(p, size) from None
        raise ImageError(f"{p}: image is over the limit of {MAX_IMAGE_PIXELS / 1e6:g} megapixels; downscale it") from None
    except UnidentifiedImageError:
        raise ImageError(f"{p}: not an image (or an image format Pillow cannot read)") from None
    except (OSError, SyntaxError, ValueError) as e:
        if isinstance(e, ImageError):
            raise
        raise ImageError(f"{p}: corrupt or truncated image ({str(e)[:100]})") from None
    im = out
    if im.mode in _HIGH_BIT_MODES:
        im = _high_bit_to_rgb(im)
    has_alpha = im.mode in ("RGBA", "LA", "PA") or (im.mode == "P" and "transparency" in im.info)
    want = "RGBA" if keep_alpha and has_alpha else "RGB"
    return im if im.mode == want else im.convert(want)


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

    if img.mode != "RGB":  # (convert would copy even an RGB image: 4 bytes a pixel of a big photo)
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


def save_image_atomic(img, path: str | os.PathLike) -> None:
    """Write a PIL image through a temporary file and rename, so no half-written file is left."""
    from .io import write_atomic

    fmt = {".jpg": "JPEG", ".jpeg": "JPEG"}.get(Path(path).suffix.lower(), "PNG")
    write_atomic(path, lambda f: img.save(f, format=fmt), mode="wb")
