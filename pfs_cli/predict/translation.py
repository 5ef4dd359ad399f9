"""Translation refinement: slide and scale the render's silhouette over the photo's edges.

The box gives the translation (:func:`pfs_cli.camera.place_in_box`: the mesh in the predicted rotation, moved
along the box's ray until its projection fills the box) to about 2% in depth on real photos; ADD(-S) at 0.1 of
the diameter needs about 1% for an object a metre away. The box is what the object's outline leaves after
occlusion and pixel rounding; the outline itself is in the photo.

Given the final rotation, :func:`refine_translation` renders the mesh's silhouette in a square crop around
the box (``crop_px`` pixels, ``context`` times the box's longer side), takes points on its contour with their
outward normals, and searches a 2D similarity of them (a scale ``s`` about the projected centre of the
norm mesh and a shift ``(dx, dy)``, crop pixels) for the one along whose contour the photo changes most
across the outline: the mean of ``g / (g + c)``, ``g = |grad(photo) . normal|`` at each point and ``c`` the crop's
``edge_quantile`` gradient (a soft cap: a few strong edges of the clutter do not win alone, and a strong outline
still peaks where it fits), minus a quadratic prior
that keeps the answer near the box's fit (``sigma_scale``, ``sigma_shift_px``). A coarse grid, then a fine one
around its best. The scale moves the depth (``z / s``), the shifted centre the ray. The answer is kept only
when its edge score beats the box fit's by ``min_gain``; else the box's translation stands.

The rotation is not changed (it is what the refinement scored); only ``t_norm2cam``. No renders but one.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from ..camera import Intrinsics, crop_transform, project_points, square_box


REFINED_NOTE = ("refined: the box's fit, then the render's outline slid and scaled over the photo's edges "
                "(the record's translation)")


@dataclass(frozen=True)
class TranslationConfig:
    crop_px: int = 256  # side of the crop the search runs in
    context: float = 1.5  # the crop's side / the box's longer side
    points: int = 600  # contour points scored (a fixed random subset when there are more)
    max_scale: float = 0.08  # the search's scale range: 1 +- this (depth +- about as much)
    max_shift_frac: float = 0.04  # the shift range: +- this fraction of the crop per axis
    sigma_scale: float = 0.04  # the prior's spread around the box fit
    sigma_shift_frac: float = 0.03
    prior_weight: float = 0.02  # edge-score units per sigma^2 of the prior
    edge_quantile: float = 90.0  # the soft cap of each point's gradient (percentile of the crop's magnitudes)
    min_gain: float = 0.0  # the refined edge score must beat the box fit's by this much
    colour: bool = True  # the photo's colour gradient (object and background differ in hue, shading in brightness)
    blur_px: float = 1.0  # the photo's blur before its gradient (crop pixels)


@dataclass(frozen=True)
class TranslationResult:
    t_norm2cam: np.ndarray  # norm units: the refined translation, or the box fit's when not kept
    kept: bool  # whether the refined translation replaced the box fit
    scale: float  # the best similarity's scale (depth / scale) and shift (crop px)
    shift_px: tuple
    score: float  # edge scores (0..1) of the best and of the box fit
    start_score: float

    def as_dict(self) -> dict:
        return {"kept": self.kept, "scale": round(self.scale, 4), "shift_px": [round(v, 2) for v in self.shift_px],
                "edge_score": round(self.score, 4), "box_edge_score": round(self.start_score, 4)}


def _bilinear(a: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """``a`` [H, W, K] sampled at (u, v) (any equal shapes S) -> [*S, K]."""
    H, W = a.shape[:2]
    u = np.clip(u, 0.0, W - 1.001).astype(np.float32)
    v = np.clip(v, 0.0, H - 1.001).astype(np.float32)
    u0, v0 = u.astype(np.int64), v.astype(np.int64)
    fu, fv = (u - u0)[..., None], (v - v0)[..., None]
    return ((a[v0, u0] * (1 - fu) + a[v0, u0 + 1] * fu) * (1 - fv)
            + (a[v0 + 1, u0] * (1 - fu) + a[v0 + 1, u0 + 1] * fu) * fv)


def _nearest(a: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """``a`` [H, W, K] at the pixels nearest (u, v) -> [*S, K] (for a photo blurred wider than a pixel)."""
    H, W = a.shape[:2]
    return a[np.clip(np.rint(v), 0, H - 1).astype(np.int64), np.clip(np.rint(u), 0, W - 1).astype(np.int64)]


def _gradients(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    gx, gy = np.zeros_like(a), np.zeros_like(a)
    gx[:, 1:-1] = 0.5 * (a[:, 2:] - a[:, :-2])
    gy[1:-1] = 0.5 * (a[2:] - a[:-2])
    return gx, gy


def _blurred(a: np.ndarray, sigma: float = 1.0) -> np.ndarray:
    r = int(3 * sigma + 1)
    k = np.exp(-np.arange(-r, r + 1) ** 2 / (2.0 * sigma * sigma))
    k /= k.sum()
    p = np.pad(a, r, mode="edge")
    p = sum(k[i] * p[:, i : i + a.shape[1]] for i in range(2 * r + 1))
    return sum(k[i] * p[i : i + a.shape[0]] for i in range(2 * r + 1))


def _crop_channels(image, ct, size: int, colour: bool) -> tuple[list[np.ndarray], np.ndarray]:
    """The crop of the photo (RGB channels, or grey), each [size, size] in 0..1, and where the crop lies inside the
    photo (bool [size, size], a few pixels in from its border: the fill outside is not an edge of the scene)."""
    from PIL import Image

    s = ct.scale
    data = (1 / s, 0, -ct.offset_u / s, 0, 1 / s, -ct.offset_v / s)
    crop = image.convert("RGB" if colour else "L").transform((size, size), Image.AFFINE, data, resample=Image.BILINEAR)
    inside = Image.new("L", image.size, 255).transform((size, size), Image.AFFINE, data, resample=Image.NEAREST)
    a = np.asarray(crop, dtype=np.float32) / 255.0
    valid = _blurred(np.asarray(inside, dtype=np.float32) / 255.0, 3.0) > 0.999
    return ([a[..., c] for c in range(3)] if colour else [a]), valid


def contour_points(mask: np.ndarray, n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray] | None:
    """Points (u, v) on the outline of a boolean mask and their outward unit normals; None when the outline
    has fewer than 20 points (a mask too small to align)."""
    m = _blurred(mask.astype(np.float32), 1.0)
    mx, my = _gradients(m)
    mag = np.hypot(mx, my)
    v, u = np.nonzero(mag > 0.15)
    if len(u) < 20:
        return None
    if len(u) > n:
        keep = np.random.default_rng(seed).permutation(len(u))[:n]
        u, v = u[keep], v[keep]
    normals = -np.stack([mx[v, u], my[v, u]], axis=1) / mag[v, u, None]  # the mask falls off outwards
    return np.stack([u, v], axis=1).astype(np.float64), normals


def refine_translation(image, mesh, R_norm2cam: np.ndarray, t_norm2cam: np.ndarray, intrinsics: Intrinsics,
                       renderer, bbox_xywh, cfg: TranslationConfig = TranslationConfig()) -> TranslationResult:
    """Refine ``t_norm2cam`` (norm units, OpenCV camera) of the norm ``mesh`` (a render copy) in the RGB PIL
    ``image`` of ``intrinsics``, the rotation held; ``bbox_xywh`` frames the search (the box the pose came from)."""
    t0 = np.asarray(t_norm2cam, dtype=np.float64)
    size = int(cfg.crop_px)
    ct = crop_transform(square_box(bbox_xywh, cfg.context), size)
    intr = ct.crop_intrinsics(intrinsics.K)
    unchanged = TranslationResult(t0, False, 1.0, (0.0, 0.0), 0.0, 0.0)
    mask = renderer.render(mesh, R_norm2cam, t0, intr, depth_only=True).mask
    contour = contour_points(mask, cfg.points)
    if contour is None:
        return unchanged
    pts, normals = contour
    channels, valid = _crop_channels(image, ct, size, cfg.colour)
    centre = project_points(np.zeros((1, 3)), R_norm2cam, t0, intr.K)[0]
    rel = pts - centre
    sig_s, sig_d = cfg.sigma_scale, cfg.sigma_shift_frac * size

    def totals(cands: np.ndarray, blur_px: float, sample=_bilinear) -> tuple[np.ndarray, np.ndarray]:
        """cands [C, 3] of (s, dx, dy) -> (edge score - prior, edge score in 0..1), the photo blurred ``blur_px``."""
        grads = np.stack([g for c in channels for g in _gradients(_blurred(c, blur_px))], axis=-1)  # [H, W, 2K]
        grads *= valid[..., None]  # no edges where the crop leaves the photo
        cap = float(np.percentile(np.sqrt((grads**2).sum(axis=-1)), cfg.edge_quantile)) + 1e-6
        r, n = rel, normals
        u = centre[0] + cands[:, :1] * r[None, :, 0] + cands[:, 1:2]
        v = centre[1] + cands[:, :1] * r[None, :, 1] + cands[:, 2:3]
        at = sample(grads, u, v)  # [C, P, 2K]: (gx, gy) per channel
        g = np.sqrt(((at[..., 0::2] * n[None, :, :1] + at[..., 1::2] * n[None, :, 1:]) ** 2).sum(axis=-1))
        e = (g / (g + cap)).mean(axis=1)
        prior = ((cands[:, 0] - 1.0) / sig_s) ** 2 + (cands[:, 1] ** 2 + cands[:, 2] ** 2) / sig_d**2
        return e - cfg.prior_weight * prior, e

    def grid(s0, d0, s_half, s_step, d_half, d_step):
        ss = np.arange(s0 - s_half, s0 + s_half + 1e-9, s_step)
        dx = np.arange(d0[0] - d_half, d0[0] + d_half + 1e-9, d_step)
        dy = np.arange(d0[1] - d_half, d0[1] + d_half + 1e-9, d_step)
        return np.stack(np.meshgrid(ss, dx, dy, indexing="ij"), axis=-1).reshape(-1, 3)

    # coarse to fine: the photo blurred wider for the coarse grid (its edges reach the grid's steps), then sharp
    d_max = cfg.max_shift_frac * size
    coarse = grid(1.0, (0.0, 0.0), cfg.max_scale, 0.01, d_max, max(d_max / 5.0, 0.5))
    tot, _ = totals(coarse, 3.0 * cfg.blur_px, _nearest)
    s0, dx0, dy0 = coarse[int(np.argmax(tot))]
    fine = grid(s0, (dx0, dy0), 0.01, 0.0025, max(d_max / 5.0, 0.5), max(d_max / 20.0, 0.25))
    fine = np.concatenate([fine, [[1.0, 0.0, 0.0]]])
    tot, edge = totals(fine, cfg.blur_px)
    b = int(np.argmax(tot))
    s, dx, dy = (float(v) for v in fine[b])
    start = float(edge[-1])
    if s <= 0 or edge[b] <= start + cfg.min_gain:
        return TranslationResult(t0, False, s, (dx, dy), float(edge[b]), start)
    c_new = centre + np.array([dx, dy])
    ray = np.linalg.solve(intr.K, np.array([c_new[0], c_new[1], 1.0]))
    t_new = ray / ray[2] * (t0[2] / s)
    return TranslationResult(t_new, True, s, (dx, dy), float(edge[b]), start)


def refine_estimate_translation(est, image, mesh, intrinsics: Intrinsics, renderer,
                                cfg: TranslationConfig = TranslationConfig()) -> None:
    """Refine a :class:`pfs_cli.predict.predictor.PoseEstimate`'s box translation in place: its ``translation``
    gets what the search found (and the box's ``t_obj2cam_box``); when kept, ``t_norm2cam``, ``t_orig2cam`` and
    ``t_note`` change. ``mesh``: the norm mesh (or its render copy: the same frames)."""
    t0 = time.perf_counter()
    r = refine_translation(image, mesh, est.R_norm2cam, est.t_norm2cam, intrinsics, renderer, est.bbox, cfg)
    est.translation = {"source": "edges" if r.kept else "box", **r.as_dict(),
                       "t_obj2cam_box": [float(v) for v in est.t_orig2cam], "seconds": round(time.perf_counter() - t0, 3)}
    if r.kept:
        est.t_norm2cam = r.t_norm2cam
        _, est.t_orig2cam = mesh.pose_to_orig(est.R_norm2cam, r.t_norm2cam / mesh.scale)  # file units
        est.t_note = REFINED_NOTE
