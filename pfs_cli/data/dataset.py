"""A torch Dataset that composes training samples on the fly from the sample cache.

Geometry of the augmentations (pfs-v1, :mod:`pfs_cli.pose`; ``S = diag(-1, 1, 1)``, ``Rz(d)``
the rotation by ``d`` about the ``norm`` frame's +Z, up):

* **Shape azimuth randomisation** by ``k`` grid steps, ``d = k * step``: the network is shown the
  shape ``M' = Rz(d) M`` with the *same* query image. A camera at azimuth ``a`` of ``M`` is at
  azimuth ``a + d`` of ``M'`` (elevation, in-plane unchanged), so the label becomes ``a + d``,
  and the view of ``M'`` at azimuth ``v`` is the view of ``M`` at ``v - d``: grid index
  ``(v - d) / step``. Points: ``Rz(d) p``.
* **Horizontal flip** of the query: ``F R(a, e, i) S = R(-a, e, -i)`` with ``F = diag(-1, 1, 1)``
  in the camera (u -> W - u), so the flipped photo is the mirrored shape ``S M`` at
  ``(-a, e, -i)``. The views must show ``S M`` too: the view of ``S M`` at azimuth ``v`` is the
  flipped view of ``M`` at ``-v``. Points: ``S p``.
* Both: views of ``S Rz(d) M`` at ``v`` = flipped view of ``M`` at ``-v - d``; label
  ``(-(a + d), e, -(i + r))``.
* **In-plane rotation** by ``r`` degrees (counter-clockwise in the picture, PIL's sense) about
  the image centre, where the object origin projects: label in-plane ``i + r``.

All four are checked against fresh renders in tests/test_cache.py.

Curriculum (``realism``; early trials, benchmarks/trials.md: the appearance gap between queries
and grey views is the obstacle): level 0 = the grey query (the views' style) on black; 1 = the grey
query tinted, on procedural backgrounds; 2 = the colour render (random material and lights) on procedural /
image backgrounds with clutter and occluders, low resolution, colour jitter, blur, grey-scale.
A fractional level mixes the two neighbours (1.3 = 70% level 1, 30% level 2).
"""

from __future__ import annotations

import math
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pfs_cli.pose import ANGLE_NAMES, angle_to_bin, angle_to_rotation_z
from pfs_cli.views import select_views


@dataclass(frozen=True)
class AugmentConfig:
    """On-the-fly augmentation of training samples."""

    # Curriculum level in [0, 2] (see module doc); fractional = mix of the two neighbours.
    realism: float = 2.0
    # Shape azimuth randomisation: +- this many degrees, in grid steps (0 = off). The paper: 45.
    azimuth_shift_deg: float = 45.0
    # Probability of a horizontal flip (query, views and label together).
    flip_prob: float = 0.5
    # Extra in-plane rotation of the query, uniform in +- this (deg).
    inplane_rot_deg: float = 10.0
    # With this probability the extra rotation is drawn uniform in +- inplane_wide_deg instead: hand-held
    # photos are turned far more than the cached queries (LM-O: a third beyond 30 deg, a tenth beyond 68).
    inplane_wide_prob: float = 0.0
    inplane_wide_deg: float = 90.0
    # Box jitter: centre shift up to this share of the box side; side scaled in box_scale.
    box_shift: float = 0.1
    box_scale: tuple[float, float] = (0.95, 1.3)
    # Level 2 only: colour jitter strength, blur / grey-scale probabilities.
    colour_jitter: float = 0.3
    blur_prob: float = 0.25
    grey_prob: float = 0.1
    # Level 2 only: Gaussian pixel noise, its standard deviation uniform in [0, this] (0-255 scale).
    noise_std_max: float = 6.0
    # Level 2 only: probability of clutter behind (other renders) and of an occluder in front.
    clutter_prob: float = 0.5
    occluder_prob: float = 0.3
    # Level 2 only: probability that the crop is seen at low resolution, as a small object in a photo
    # is (LM-O's crops are 50-165 px, median 70): the crop is shrunk to a side drawn log-uniformly in
    # lowres_side_px, then enlarged back (both bilinear, as pfs_cli.images.resize_and_pad enlarges).
    lowres_prob: float = 0.0
    lowres_side_px: tuple[float, float] = (40.0, 112.0)
    # Compose at this share of the cached render's size (0.5: 4x fewer pixels to composite; for a
    # matcher that sees the crop at the 64 px view size). 1 = full size.
    compose_scale: float = 1.0
    # Backgrounds / textures: 'train' families and images, or 'test' (synthetic test set only).
    background_split: str = "train"

    def to_dict(self) -> dict:
        import dataclasses

        return {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(self).items()}


# --- geometry of the augmentations (pure functions, tested) -----------------------------------------


def transform_label(angles_deg, shift_deg: float = 0.0, flip: bool = False, inplane_rot_deg: float = 0.0):
    """(azimuth, elevation, in-plane) of the query after shape shift, in-plane rotation and flip."""
    a, e, i = (float(x) for x in angles_deg)
    a, i = a + shift_deg, i + inplane_rot_deg
    if flip:
        a, i = -a, -i
    a = a % 360.0
    i = (i + 180.0) % 360.0 - 180.0
    return np.array([a, e, i], np.float64)


def augment_shape_points(points: np.ndarray, shift_deg: float = 0.0, flip: bool = False) -> np.ndarray:
    """The shape augmentation of :func:`transform_label` on points: points of M -> points of
    ``[S] Rz(shift) M`` ((N, 3) float32, norm frame; ``S`` mirrors x)."""
    p = np.asarray(points, np.float32) @ angle_to_rotation_z(shift_deg).T.astype(np.float32)
    if flip:
        p = p * np.array([-1.0, 1.0, 1.0], np.float32)
    return p


def rotate_about_centre(img: np.ndarray, angle_deg: float, resample: str = "bilinear") -> np.ndarray:
    """Rotate an (H, W[, C]) uint8 / bool array counter-clockwise (as seen) about its centre."""
    from PIL import Image

    if abs(angle_deg) < 1e-9:
        return img
    is_bool = img.dtype == bool
    pil = Image.fromarray(img.astype(np.uint8) * 255 if is_bool else img)
    res = Image.NEAREST if resample == "nearest" else Image.BILINEAR
    out = np.asarray(pil.rotate(angle_deg, resample=res, center=(img.shape[1] / 2.0, img.shape[0] / 2.0)))
    return out > 127 if is_bool else out


# --- cache items ------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class CacheItem:
    id: str
    path: str
    category: str
    corpus: str
    n_queries: int


def cache_items(cache_dir, manifests, splits=("train",)) -> list[CacheItem]:
    """The cached meshes of the given manifest splits (meshes missing from the cache are left out)."""
    from .cache import load_cache_config, sample_path
    from .corpora import load_manifests

    cfg = load_cache_config(cache_dir)
    out = []
    for e in load_manifests(manifests):
        p = sample_path(cache_dir, e.id)
        if e.split in splits and p.exists():
            out.append(CacheItem(e.id, str(p), e.category, e.corpus, cfg.n_queries))
    return out


class _NpzLRU:
    """A few open npz files and decoded view grids per process (DataLoader workers each have one)."""

    def __init__(self, max_files: int = 48, max_grids: int = 96):
        self.files: OrderedDict = OrderedDict()
        self.grids: OrderedDict = OrderedDict()
        self.max_files, self.max_grids = max_files, max_grids

    def file(self, path: str):
        z = self.files.pop(path, None)
        if z is None:
            z = np.load(path, allow_pickle=False)
            while len(self.files) >= self.max_files:
                self.files.popitem(last=False)[1].close()
        self.files[path] = z
        return z

    def grid(self, path: str) -> np.ndarray:
        g = self.grids.pop(path, None)
        if g is None:
            g = self.file(path)["views"]
            while len(self.grids) >= self.max_grids:
                self.grids.popitem(last=False)
        self.grids[path] = g
        return g


# --- composition ----------------------------------------------------------------------------------------


def _paste(dst: np.ndarray, src_rgb: np.ndarray, src_mask: np.ndarray, x: int, y: int, scale: float) -> None:
    """Alpha-paste a masked render onto ``dst`` (in place) at (x, y) after scaling by ``scale``."""
    from PIL import Image

    from pfs_cli.camera import mask_to_bbox

    box = mask_to_bbox(src_mask)
    if box is None:
        return
    bx, by, bw, bh = box
    w, h = max(2, int(bw * scale)), max(2, int(bh * scale))
    rgb = np.asarray(Image.fromarray(src_rgb[by:by + bh, bx:bx + bw]).resize((w, h), Image.BILINEAR), np.float32)
    m8 = Image.fromarray(src_mask[by:by + bh, bx:bx + bw].astype(np.uint8) * 255)
    a = np.asarray(m8.resize((w, h), Image.BILINEAR), np.float32)[..., None] / 255.0
    H, W = dst.shape[:2]
    x0, y0, x1, y1 = max(0, x), max(0, y), min(W, x + w), min(H, y + h)
    if x1 <= x0 or y1 <= y0:
        return
    sub = dst[y0:y1, x0:x1].astype(np.float32)
    s_rgb, s_a = rgb[y0 - y:y1 - y, x0 - x:x1 - x], a[y0 - y:y1 - y, x0 - x:x1 - x]
    dst[y0:y1, x0:x1] = (s_rgb * s_a + sub * (1 - s_a)).clip(0, 255).astype(np.uint8)


def _colour_jitter(img: np.ndarray, rng, strength: float) -> np.ndarray:
    x = img.astype(np.float32)
    x = x * rng.uniform(1 - strength, 1 + strength)  # brightness
    m = x.mean()
    x = (x - m) * rng.uniform(1 - strength, 1 + strength) + m  # contrast
    g = x.mean(axis=2, keepdims=True)
    x = (x - g) * rng.uniform(1 - strength, 1 + strength) + g  # saturation
    x = x * rng.uniform(1 - strength / 3, 1 + strength / 3, size=3)  # colour balance
    return x.clip(0, 255).astype(np.uint8)


class SampleDataset:
    """Training / evaluation samples composed from the cache. ``ds[k]`` is fixed by ``(seed, k)``.

    ``length`` is the number of distinct keys (any value; the training loop draws keys in
    order from its step counter, so a resumed run continues the same stream).
    Output (numpy, the default collate makes tensors): ``image`` float32 [3, H, W] in [0, 1]
    (the model normalises it); ``views`` float32 [V, 3, S, S] in [0, 1] ('mv'); ``points``
    float32 [3, N] ('pc'); ``angles_deg`` float32 [3]; ``{angle}_bin`` int64 and
    ``{angle}_offset`` float32 as :func:`pfs_cli.model.decode.targets_from_angles`; ``mesh_index``.
    """

    def __init__(self, items: list[CacheItem], model_config, augment: AugmentConfig | None = None, seed: int = 0,
                 length: int | None = None, cache_config=None, group_size: int = 1):
        if not items:
            raise ValueError("no cached meshes for this dataset: build the cache (`pfs data build-cache`) "
                             "and check the manifest splits")
        from .cache import load_cache_config

        self.items = items
        self.mc = model_config
        self.aug = augment or AugmentConfig()
        self.seed = int(seed)
        # Keys k // group_size share the mesh, shape shift and flip (so the same views): the training
        # loop then encodes the views once per group. 1 = every sample independent.
        self.group_size = max(1, int(group_size))
        self.length = int(length or sum(it.n_queries for it in items))
        self.cc = cache_config or load_cache_config(Path(items[0].path).parent.parent)
        if self.mc.encoder == "mv":
            if self.mc.view_size_px != self.cc.view_size_px:
                raise ValueError(f"model view_size_px {self.mc.view_size_px} != cache view_size_px "
                                 f"{self.cc.view_size_px}: build a cache with --view-size {self.mc.view_size_px}")
            for e in self.mc.view_elevations_deg:
                if float(e) not in self.cc.view_elevations_deg:
                    raise ValueError(f"model view elevation {e} is not in the cache grid {self.cc.view_elevations_deg}")
        self._lru = None

    def __len__(self) -> int:
        return self.length

    @property
    def lru(self) -> _NpzLRU:
        if self._lru is None:
            self._lru = _NpzLRU()
        return self._lru

    def __getstate__(self):  # DataLoader workers get a fresh LRU (open files do not pickle)
        d = dict(self.__dict__)
        d["_lru"] = None
        return d

    def draw_params(self, rng) -> dict:
        """The random choices of one sample (exposed for tests)."""
        a = self.aug
        max_k = int(round(a.azimuth_shift_deg / self.cc.view_az_step_deg))
        r = float(np.clip(a.realism, 0.0, 2.0))
        level = int(math.floor(r)) + int(rng.random() < r - math.floor(r))
        p = {
            "item": int(rng.integers(len(self.items))),
            "query": None,
            "shift_steps": int(rng.integers(-max_k, max_k + 1)) if max_k > 0 else 0,
            "flip": bool(rng.random() < a.flip_prob),
            "rot_deg": float(rng.uniform(-a.inplane_rot_deg, a.inplane_rot_deg)) if a.inplane_rot_deg > 0 else 0.0,
            "level": min(level, 2),
        }
        # drawn last and only when on, so that the streams of configurations without it are unchanged
        if a.inplane_wide_prob > 0 and rng.random() < a.inplane_wide_prob:
            p["rot_deg"] = float(rng.uniform(-a.inplane_wide_deg, a.inplane_wide_deg))
        return p

    def __getitem__(self, k: int) -> dict:
        rng = np.random.default_rng([self.seed, int(k)])
        p = self.draw_params(rng)
        if self.group_size > 1:
            group = self.draw_params(np.random.default_rng([self.seed, int(k) // self.group_size, 1]))
            p.update(item=group["item"], shift_steps=group["shift_steps"], flip=group["flip"])
        p["query"] = int(rng.integers(self.items[p["item"]].n_queries))
        p["pool"] = int(k) // 512  # clutter comes from a pool of meshes that changes every 512 keys
        return self.compose(p, rng)

    def compose(self, p: dict, rng) -> dict:
        """One sample from explicit parameters ``p`` (item, query, shift_steps, flip, rot_deg, level)."""
        from PIL import Image, ImageFilter

        from pfs_cli.camera import mask_to_bbox, square_box
        from pfs_cli.images import resize_and_pad

        from .backgrounds import background

        item = self.items[p["item"]]
        z = self.lru.file(item.path)
        j, level, flip = p["query"], p["level"], p["flip"]
        vp = z["q_viewpoints"][j]
        mask = z[f"q{j}_mask"]
        if level == 0 or level == 1:
            rgb = np.repeat(z[f"q{j}_grey"][..., None], 3, axis=2)
        else:
            rgb = z[f"q{j}_color"]
        cs = float(self.aug.compose_scale)
        if cs != 1.0:
            side = max(8, int(round(mask.shape[0] * cs)))
            rgb = np.asarray(Image.fromarray(rgb).resize((side, side), Image.BILINEAR))
            mask = np.asarray(Image.fromarray(mask.astype(np.uint8) * 255).resize((side, side), Image.BILINEAR)) > 127
        rgb = rotate_about_centre(rgb, p["rot_deg"])
        mask = rotate_about_centre(mask, p["rot_deg"])
        if flip:
            rgb, mask = rgb[:, ::-1], mask[:, ::-1]
        H, W = mask.shape
        split = self.aug.background_split
        if level == 0:
            bg = np.zeros((H, W, 3), np.uint8)
        elif level == 1:
            tint = rng.uniform(0.25, 1.2, size=3) * rng.uniform(0.6, 1.3)
            rgb = (rgb.astype(np.float32) * tint).clip(0, 255).astype(np.uint8)
            fams = ("noise", "gradient", "stripes", "checker", "shapes") if split == "train" else ("cells", "plaid")
            bg = np.array(background(rng, H, W, split, fams))
        else:
            bg = np.array(background(rng, H, W, split))  # writable: clutter is pasted in place
            if rng.random() < self.aug.clutter_prob:
                for _ in range(int(rng.integers(1, 4))):
                    o_rgb, o_mask = self._other_render(rng, p.get("pool"))
                    _paste(bg, o_rgb, o_mask, int(rng.integers(-W // 4, W)), int(rng.integers(-H // 4, H)),
                           rng.uniform(0.3, 0.9) * cs)
        alpha = mask.astype(np.float32)[..., None]
        img = (rgb.astype(np.float32) * alpha + bg.astype(np.float32) * (1 - alpha)).astype(np.uint8)
        box = mask_to_bbox(mask)
        if box is None:
            box = (W / 4, H / 4, W / 2, H / 2)
        if level == 2 and rng.random() < self.aug.occluder_prob:
            o_rgb, o_mask = self._other_render(rng, p.get("pool"))
            bx, by, bw, bh = box
            side = max(bw, bh)
            ang = rng.uniform(0, 2 * math.pi)  # enter from one side, covering part of the object
            cx, cy = bx + bw / 2 + math.cos(ang) * side * 0.6, by + bh / 2 + math.sin(ang) * side * 0.6
            ob = mask_to_bbox(o_mask)
            if ob is not None:
                sc = rng.uniform(0.3, 0.6) * side / max(ob[2], ob[3])
                _paste(img, o_rgb, o_mask, int(cx - ob[2] * sc / 2), int(cy - ob[3] * sc / 2), sc)
        # box jitter on the (possibly occluded) object's true box
        x, y, w, h = square_box(box)
        s = rng.uniform(*self.aug.box_scale)
        dx, dy = rng.uniform(-self.aug.box_shift, self.aug.box_shift, size=2) * w
        side = w * s
        crop_box = (x + w / 2 + dx - side / 2, y + h / 2 + dy - side / 2, side, side)
        crop = resize_and_pad(Image.fromarray(np.ascontiguousarray(img)), crop_box, self.mc.image_size_px)
        if level == 2:
            if self.aug.lowres_prob > 0 and rng.random() < self.aug.lowres_prob:  # no draw when off
                lo, hi = self.aug.lowres_side_px
                side = round(math.exp(rng.uniform(math.log(lo), math.log(hi))))
                if side < crop.width:
                    crop = crop.resize((side, side), Image.BILINEAR).resize(crop.size, Image.BILINEAR)
            if rng.random() < self.aug.blur_prob:
                crop = crop.filter(ImageFilter.GaussianBlur(radius=float(rng.uniform(0.3, 1.5))))
            arr = _colour_jitter(np.asarray(crop), rng, self.aug.colour_jitter)
            if rng.random() < self.aug.grey_prob:
                arr = np.repeat(arr.mean(axis=2, keepdims=True), 3, axis=2).astype(np.uint8)
            noise = rng.normal(0, rng.uniform(0, self.aug.noise_std_max), arr.shape)
            arr = (arr + noise).clip(0, 255).astype(np.uint8)
        else:
            arr = np.asarray(crop)
        out = {"image": np.ascontiguousarray(arr.transpose(2, 0, 1), dtype=np.float32) / 255.0}
        shift_deg = p["shift_steps"] * self.cc.view_az_step_deg
        angles = transform_label(vp, shift_deg, flip, p["rot_deg"])
        out["angles_deg"] = angles.astype(np.float32)
        for name, val in zip(ANGLE_NAMES, angles):
            b, off = angle_to_bin(name, val, self.mc.bin_size_deg)
            out[f"{name}_bin"] = np.int64(b)
            out[f"{name}_offset"] = np.float32(off)
        if self.mc.encoder == "mv":
            views = select_views(self.lru.grid(item.path), self.cc.view_az_step_deg, self.cc.view_elevations_deg,
                                 self.mc.view_azimuths_deg, self.mc.view_elevations_deg, p["shift_steps"], flip)
            out["views"] = np.repeat(views[:, None], 3, axis=1).astype(np.float32) / 255.0
        elif self.mc.encoder == "pc":
            pts = z["points"].astype(np.float32)
            idx = rng.choice(len(pts), self.mc.n_points, replace=len(pts) < self.mc.n_points)
            out["points"] = np.ascontiguousarray(augment_shape_points(pts[idx], shift_deg, flip).T)
        out["mesh_index"] = np.int64(p["item"])
        return out

    def _other_render(self, rng, pool: int | None = None):
        """A random colour render and mask of another cached mesh (clutter, occluders).

        With ``pool``, from 24 meshes fixed by (seed, pool), so their files stay open (LRU) across
        the samples of a pool instead of one file opened per paste.
        """
        if pool is None:
            idx = int(rng.integers(len(self.items)))
        else:
            prng = np.random.default_rng([self.seed, int(pool), 2])
            idx = int(prng.integers(len(self.items), size=24)[int(rng.integers(24))])
        it = self.items[idx]
        z = self.lru.file(it.path)
        j = int(rng.integers(it.n_queries))
        return z[f"q{j}_color"], z[f"q{j}_mask"]
