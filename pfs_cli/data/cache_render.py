"""The renders of one mesh's cache sample (:mod:`pfs_cli.data.cache` has the format): the grey view
grid, and the query renders at random viewpoints with a random appearance and random or photo-like
lights. Each process keeps one renderer (:func:`shared_renderer`), created on first use.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os

import numpy as np

from .cache import CacheConfig

# Test hook: "<mesh id>" makes that mesh raise after its views are rendered; "crash:<mesh id>" kills the
# worker process there (as a segfaulting GL driver would).
FAULT_ENV = "PFS_CACHE_FAULT"


def sample_viewpoint(rng, cfg: CacheConfig):
    """A random query viewpoint: azimuth uniform, elevation / in-plane as in photos (see CacheConfig)."""
    from pfs_cli.pose import Viewpoint

    a = rng.uniform(0.0, 360.0)
    if rng.random() < cfg.elev_low_prob:
        e = float(np.clip(rng.normal(cfg.elev_low_mean, cfg.elev_low_std), *cfg.elev_low_clip))
    else:
        e = rng.uniform(*cfg.elev_wide)
    std = cfg.inplane_std if rng.random() < cfg.inplane_small_prob else cfg.inplane_wide_std
    i = float(np.clip(rng.normal(0.0, std), -cfg.inplane_clip, cfg.inplane_clip))
    return Viewpoint(a, e, i)


def query_intrinsics(size_px: int, distance_radii: float, fill: float):
    """Square intrinsics in which the unit bounding sphere at ``distance_radii`` spans ``fill`` of the side."""
    from pfs_cli.camera import Intrinsics

    half = math.tan(math.asin(min(1.0, 1.0 / distance_radii)))  # tangent of the sphere's angular radius
    fov_deg = 2.0 * math.degrees(math.atan(half / fill))
    return Intrinsics.from_fov(size_px, size_px, fov_deg)


def appearance_variant(mesh, rng, split: str = "train"):
    """A copy of ``mesh`` with a random appearance; returns ``(mesh copy, kind)``.

    kinds: 'own' (the file's texture / colours), 'tint' (one flat colour), 'noise' (smooth
    3D colour noise), 'texture' (a procedural image on triplanar UVs).
    """
    import trimesh
    from PIL import Image

    from .backgrounds import texture
    from .procedural import triplanar_uv

    r = rng.random()
    if mesh.has_color and r < 0.4:
        kind = "own"
    else:
        kind = ("tint", "noise", "texture")[int(rng.integers(3))]
    tm = mesh.trimesh.copy()
    if kind == "tint":
        c = np.append(rng.integers(20, 256, size=3), 255).astype(np.uint8)
        tm.visual = trimesh.visual.ColorVisuals(tm, vertex_colors=np.tile(c, (len(tm.vertices), 1)))
    elif kind == "noise":
        v = np.asarray(tm.vertices)
        cols = np.zeros((len(v), 3))
        base = rng.integers(20, 256, size=3)
        for ch in range(3):
            w = rng.normal(scale=rng.uniform(1, 6), size=3)
            cols[:, ch] = base[ch] * (0.6 + 0.4 * np.sin(v @ w + rng.uniform(0, 6)))
        vc = np.hstack([cols.clip(0, 255), np.full((len(v), 1), 255)]).astype(np.uint8)
        tm.visual = trimesh.visual.ColorVisuals(tm, vertex_colors=vc)
    elif kind == "texture":
        img = Image.fromarray(texture(rng, 128, split))
        tm.visual = trimesh.visual.TextureVisuals(uv=triplanar_uv(tm), image=img)
    return dataclasses.replace(mesh, trimesh=tm, has_color=True), kind


def _randomise_lights(rng):
    """Random lights of a colour query (a :class:`pfs_cli.lighting.Lighting`): random strengths and colours
    of the renderer's two camera lights, a random ambient level and, 70% of the time, one more light
    fixed in the object frame."""
    from pfs_cli.lighting import Light, Lighting

    warm = rng.uniform(-0.15, 0.15)
    camera_lights = [Light(scale, np.clip(np.array([1.0 + warm, 1.0, 1.0 - warm]) * rng.uniform(0.85, 1.0, 3), 0, 1))
                     for scale in (rng.uniform(0.4, 2.2), rng.uniform(0.0, 2.0))]
    ambient = np.full(3, rng.uniform(0.1, 0.6))
    object_lights = ()
    if rng.random() < 0.7:
        from_norm = rng.normal(size=3)
        from_norm[2] = abs(from_norm[2]) + 0.3  # from above, mostly
        object_lights = (Light(rng.uniform(0.5, 2.5), from_norm=from_norm),)
    return Lighting(ambient, *camera_lights, object_lights=object_lights)


def _photo_lights(rng):
    """Photo-like lights of a colour query (a :class:`pfs_cli.lighting.Lighting`): one strong key light from
    above (``norm`` frame), a weak fill along the camera, little ambient light, and a glossier material, so
    that the query has hard shading and specular highlights (a lab photo under one lamp) rather than the
    even light of the views."""
    from pfs_cli.lighting import Light, Lighting

    fill = Light(rng.uniform(0.2, 0.9))  # along the camera
    ambient = np.full(3, rng.uniform(0.05, 0.25))
    from_norm = rng.normal(size=3)
    from_norm[2] = abs(from_norm[2]) + 0.5  # from above: the norm frame's z is up
    warm = rng.uniform(-0.1, 0.1)
    colour = np.clip(np.array([1.0 + warm, 1.0, 1.0 - warm]), 0, 1)
    key = Light(rng.uniform(2.5, 5.0), colour, from_norm=from_norm)
    roughness, metallic = float(rng.uniform(0.2, 0.6)), float(rng.uniform(0.0, 0.4))
    return Lighting(ambient, fill, Light(0.0), object_lights=(key,), roughness=roughness, metallic=metallic)


# --- one mesh -----------------------------------------------------------------------------------------

_RENDERER = None


def shared_renderer():
    """This process's renderer of cache samples (created on first use)."""
    global _RENDERER
    if _RENDERER is None:
        from pfs_cli.render import Renderer

        _RENDERER = Renderer()
    return _RENDERER


def close_shared_renderer():
    """Drop this process's renderer (after a GL error, at the end of a build)."""
    global _RENDERER
    if _RENDERER is not None:
        _RENDERER.close()
        _RENDERER = None


def mesh_rng(cfg: CacheConfig, mesh_id: str) -> np.random.Generator:
    return np.random.default_rng([cfg.seed, int(hashlib.sha256(mesh_id.encode()).hexdigest()[:12], 16)])


def render_view_grid(renderer, mesh, cfg: CacheConfig) -> np.ndarray:
    """``(E, A, S, S) uint8`` grey grid views (elevation-major)."""
    views, _ = renderer.render_views(mesh, cfg.view_size_px, elevations_deg=cfg.view_elevations_deg,
                                     azimuths_deg=tuple(float(a) for a in cfg.grid_azimuths_deg), style="grey")
    return views[..., 0].reshape(len(cfg.view_elevations_deg), cfg.n_azimuths, cfg.view_size_px, cfg.view_size_px)


def render_mesh_samples(entry: dict, cfg: CacheConfig, renderer=None) -> dict[str, np.ndarray]:
    """Render everything of one manifest entry (a :class:`MeshEntry` as dict); returns the npz members."""
    from pfs_cli.mesh import load_mesh
    from pfs_cli.pose import viewpoint_to_rotation

    renderer = renderer or shared_renderer()
    rng = mesh_rng(cfg, entry["id"])
    mesh = load_mesh(entry["path"], up=entry["up"])
    # Renderer caches scenes by id(mesh); a freed mesh's id can be reused by the next mesh, which would
    # then be drawn with the old geometry. Start every mesh with an empty scene cache.
    renderer.forget()
    out: dict[str, np.ndarray] = {"views": render_view_grid(renderer, mesh, cfg)}
    out["view_elevations_deg"] = np.asarray(cfg.view_elevations_deg, np.float32)
    out["view_azimuths_deg"] = cfg.grid_azimuths_deg.astype(np.float32)
    if os.environ.get(FAULT_ENV) == entry["id"]:
        raise RuntimeError(f"fault injected by {FAULT_ENV} after the views of {entry['id']}")
    if os.environ.get(FAULT_ENV) == f"crash:{entry['id']}":
        os._exit(3)
    vps, kinds = [], []
    size_px = cfg.query_render_px
    for j in range(cfg.n_queries):
        vp = sample_viewpoint(rng, cfg)
        distance_radii = rng.uniform(*cfg.distance)
        intr = query_intrinsics(size_px, distance_radii, rng.uniform(*cfg.object_fill))
        R_norm2cam, t_norm2cam = viewpoint_to_rotation(vp), np.array([0.0, 0.0, distance_radii])
        variant, kind = appearance_variant(mesh, rng, cfg.texture_split)
        # no draw when photo_light_prob is 0: caches built before it get the same queries
        if cfg.photo_light_prob > 0 and rng.random() < cfg.photo_light_prob:
            lighting = _photo_lights(rng)
            kind += "+photo"
        else:
            lighting = _randomise_lights(rng)
        col = renderer.render(variant, R_norm2cam, t_norm2cam, intr, style="color", lighting=lighting)
        grey = renderer.render(mesh, R_norm2cam, t_norm2cam, intr, style="grey")
        out[f"q{j}_color"] = col.color
        out[f"q{j}_grey"] = grey.color[..., 0]
        out[f"q{j}_mask"] = grey.mask
        vps.append([vp.azimuth_deg, vp.elevation_deg, vp.inplane_deg])
        kinds.append(kind)
        renderer.forget(variant)  # variants are single-use
    out["q_viewpoints"] = np.asarray(vps, np.float32)
    out["points"] = mesh.sample_points(cfg.n_points, seed=int(rng.integers(1 << 31))).astype(np.float16)
    meta = {"id": entry["id"], "sha256": mesh.sha256, "up": entry["up"], "faces": int(len(mesh.faces)),
            "category": entry.get("category"), "appearance": kinds, "cache_config": cfg.digest()}
    out["meta"] = np.array(json.dumps(meta))
    renderer.forget()
    return out
