"""The "find the object" test set: photos where a held-out mesh covers a small part of the frame, in BOP format.

Each photo (640 x 480, a 45 deg vertical field of view) holds one **target** mesh whose box is 40-200 px on its
longer side (and at least 16 px on its shorter side), at a random place and viewpoint, over a background of the held-out background split
(:func:`pfs_cli.data.backgrounds.background`, ``split='test'``: cells, plaid and crops of the bundled images kept
out of training; no natural-photo collection ships offline), with 1-3
**clutter** meshes (other meshes of the same list, so also never trained on) at other places, composed by
depth. Meshes get a random appearance (:func:`pfs_cli.data.cache_render.appearance_variant`, test textures), or
with ``appearance="own"`` the targets keep their file's own colours (:data:`APPEARANCES`).
With ``split="train"`` (``--split train``) the backgrounds and textures are the training split's instead: a set of
training meshes to train or tune a finder on, which never shares the held-out sets' looks.

The set is written as a BOP dataset (:mod:`pfs_cli.evaluate.bop_format`), so that ``pfs eval bop SET`` scores it
with ground-truth or detected boxes (``--box detect``); only the targets are annotated. Each mesh is stored as
``models/obj_NNNNNN.ply``: its ``norm`` frame (Z up, unit bounding sphere) scaled to 100 mm, so ground-truth
poses are ``R_obj2cam = R_norm2cam`` and ``t_obj2cam = 100 t_norm2cam`` (mm); with its colours as vertex colours
in an "own" set. ``meshes.json`` maps obj ids to
the corpus mesh ids. Reproducible for a seed and id list.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

IMAGE_W, IMAGE_H, FOV_Y_DEG = 640, 480, 45.0
MODEL_MM = 100.0  # norm units -> model units (mm)
BOX_PX = (40.0, 200.0)  # the target's box, longer side
MIN_THICK_PX = 16  # and its shorter side at least this (an edge-on flat part, a few px thick, is not findable)
SPLITS = ("train", "test")  # the looks a set draws: the training split's, or the held-out ones
# The target's viewpoints: "level" (elevation -25..60 deg, in-plane N(0, 8) within +-20: the default), or
# "handheld" (a camera looking down on a table, tilted as a hand holds it: elevation 5..80 deg, in-plane N(0, 10)
# for half the photos and uniform in +-90 for the rest; LM-O's are 11 / 36 / 74 deg elevation at the 10th / 50th /
# 90th percentile, and |in-plane| 15 / 41 / 68 deg at the 50th / 75th / 90th).
POSES = ("level", "handheld")
# The targets' looks: "random" (:func:`pfs_cli.data.cache_render.appearance_variant`: the file's own colours 40% of
# the time where it has any, else a random tint, noise or texture; the stored models are geometry only) or "own"
# (every target in the file's own texture / colours, only meshes that have some; the stored models carry them as
# vertex colours, and each photo gets a random white balance and exposure, as a camera's): a set for a finder that
# uses the mesh's colours.
APPEARANCES = ("random", "own")
WHITE_BALANCE = (0.85, 1.15)  # "own": per-channel gain of a photo
EXPOSURE = (0.8, 1.2)  # "own": overall gain of a photo


def _place(rng, intr, side_px: float):
    """A random centre pixel and depth (norm units) for an object whose bounding sphere spans about side_px."""
    depth = 2.0 * intr.fy / side_px
    margin = side_px / 2 + 4
    u = rng.uniform(margin, IMAGE_W - margin)
    v = rng.uniform(margin, IMAGE_H - margin)
    return (u, v), depth


def target_viewpoint(rng, poses: str):
    """A random target viewpoint of the ``poses`` kind (:data:`POSES`)."""
    from ..pose import Viewpoint

    if poses == "handheld":
        a, e = float(rng.uniform(0, 360)), float(rng.uniform(5, 80))
        i = float(np.clip(rng.normal(0, 10), -30, 30)) if rng.random() < 0.5 else float(rng.uniform(-90, 90))
        return Viewpoint(a, e, i)
    return Viewpoint(float(rng.uniform(0, 360)), float(rng.uniform(-25, 60)), float(np.clip(rng.normal(0, 8), -20, 20)))


def _render_at(renderer, mesh, rng, intr, side_px: float, poses: str = "level"):
    """The mesh at a random place, depth and viewpoint: (RenderResult, R_norm2cam, t_norm2cam)."""
    from ..camera import allocentric_to_egocentric, ray_direction, translation_on_ray
    from ..pose import viewpoint_to_rotation

    (u, v), depth = _place(rng, intr, side_px)
    vp = target_viewpoint(rng, poses)
    ray = ray_direction((u, v), intr.K)
    R = allocentric_to_egocentric(viewpoint_to_rotation(vp), ray)
    t = translation_on_ray(ray, depth)
    return renderer.render(mesh, R, t, intr, style="color"), R, t


def build_findset(manifests, ids_path, out_dir: str | os.PathLike, photos_per_mesh: int = 2, seed: int = 28,
                  clutter: tuple[int, int] = (1, 3), min_visib: float = 0.7, split: str = "test", poses: str = "level",
                  appearance: str = "random", progress=None) -> dict:
    """Render the set of the meshes listed in ``ids_path`` (a fixed id list) to ``out_dir``; returns its info.

    ``split`` picks the backgrounds and textures: "test" (held out, the default: a validation or test set) or
    "train" (a set to train a scorer on, whose looks the test sets never share). ``poses``: the targets'
    viewpoints (:data:`POSES`; the clutter's are always "level"). ``appearance``: the targets' looks
    (:data:`APPEARANCES`; the clutter's are always random)."""
    if split not in SPLITS:
        raise ValueError(f"split {split!r}: expected one of {', '.join(SPLITS)}")
    if poses not in POSES:
        raise ValueError(f"poses {poses!r}: expected one of {', '.join(POSES)}")
    if appearance not in APPEARANCES:
        raise ValueError(f"appearance {appearance!r}: expected one of {', '.join(APPEARANCES)}")
    from PIL import Image

    from ..camera import Intrinsics, mask_to_bbox
    from ..io import write_text_atomic
    from ..evaluate.bop_format import gt_box_to_bop
    from ..mesh import load_mesh
    from ..render import Renderer
    from .backgrounds import background
    from .cache_render import appearance_variant
    from .corpora import load_manifests, read_id_list, select_entries

    ids = read_id_list(ids_path)
    entries = select_entries(load_manifests(manifests), ids=ids)
    out = Path(out_dir)
    scene = out / "test" / "000001"
    (scene / "rgb").mkdir(parents=True, exist_ok=True)
    (out / "models").mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    intr = Intrinsics.from_fov(IMAGE_W, IMAGE_H, FOV_Y_DEG)
    meshes = [load_mesh(e.path, up=e.up) for e in entries]
    if appearance == "own":
        kept = [(e, m) for e, m in zip(entries, meshes) if m.has_color]
        if not kept:
            raise ValueError(f"appearance 'own': none of the {len(entries)} meshes of {ids_path} has colours")
        entries, meshes = [e for e, _ in kept], [m for _, m in kept]
    models_info, names = {}, {}
    for k, (e, m) in enumerate(zip(entries, meshes)):
        oid = k + 1
        path = out / "models" / f"obj_{oid:06d}.ply"
        import trimesh

        colours = own_vertex_colours(m) if appearance == "own" else None
        tm = trimesh.Trimesh(np.asarray(m.vertices) * MODEL_MM, np.asarray(m.faces), vertex_colors=colours,
                             process=False)
        data = tm.export(file_type="ply")
        tmp = path.with_suffix(".ply.tmp")
        tmp.write_bytes(data)
        tmp.replace(path)
        v = np.asarray(m.vertices) * MODEL_MM
        lo, hi = v.min(0), v.max(0)
        models_info[str(oid)] = {"diameter": 2.0 * float(np.linalg.norm(v, axis=1).max()),
                                 "min_x": float(lo[0]), "min_y": float(lo[1]), "min_z": float(lo[2]),
                                 "size_x": float(hi[0] - lo[0]), "size_y": float(hi[1] - lo[1]),
                                 "size_z": float(hi[2] - lo[2])}
        names[str(oid)] = {"mesh_id": e.id, "category": e.category, "split": e.split}
    scene_gt, scene_info, scene_cam = {}, {}, {}
    im_id = 0
    with Renderer() as r:
        for k, m in enumerate(meshes):
            for _ in range(photos_per_mesh):
                for _attempt in range(20):
                    target = m if appearance == "own" else appearance_variant(m, rng, split)[0]
                    side = rng.uniform(BOX_PX[0] / 0.75, BOX_PX[1] / 0.95)
                    res, R, t = _render_at(r, target, rng, intr, side, poses)
                    box = mask_to_bbox(res.mask)
                    if box is None or not BOX_PX[0] <= max(box[2], box[3]) <= BOX_PX[1] or min(box[2], box[3]) < MIN_THICK_PX:
                        continue
                    layers = [(res, True)]
                    others = [j for j in range(len(meshes)) if j != k]
                    for j in rng.choice(others, size=min(len(others), int(rng.integers(clutter[0], clutter[1] + 1))),
                                        replace=False):
                        cm, _ = appearance_variant(meshes[int(j)], rng, split)
                        cres, _, _ = _render_at(r, cm, rng, intr, rng.uniform(60, 260))
                        layers.append((cres, False))
                    img, visible = _compose(background(rng, IMAGE_H, IMAGE_W, split), layers)
                    if appearance == "own":
                        img = camera_colour(img, rng)
                    n_all, n_vis = int(res.mask.sum()), int(visible.sum())
                    if n_all and n_vis / n_all >= min_visib:
                        break
                else:
                    continue
                vbox = mask_to_bbox(visible)
                name = f"{im_id:06d}"
                Image.fromarray(img).save(scene / "rgb" / f"{name}.jpg", quality=92)
                scene_gt[str(im_id)] = [{"obj_id": k + 1, "cam_R_m2c": np.asarray(R).reshape(-1).tolist(),
                                         "cam_t_m2c": (np.asarray(t) * MODEL_MM).tolist()}]
                scene_info[str(im_id)] = [{"bbox_obj": gt_box_to_bop(box), "bbox_visib": gt_box_to_bop(vbox),
                                           "px_count_all": n_all, "px_count_visib": n_vis,
                                           "visib_fract": round(n_vis / n_all, 4)}]
                scene_cam[str(im_id)] = {"cam_K": np.asarray(intr.K).reshape(-1).tolist(), "depth_scale": 1.0}
                im_id += 1
                if progress:
                    progress(im_id, len(meshes) * photos_per_mesh)
    info = {"format": "pfs-findset/1", "ids": str(ids_path), "seed": seed, "photos_per_mesh": photos_per_mesh,
            "photos": im_id, "meshes": len(meshes), "image_size": [IMAGE_W, IMAGE_H], "fov_y_deg": FOV_Y_DEG,
            "target_box_px": list(BOX_PX), "min_thickness_px": MIN_THICK_PX, "clutter": list(clutter), "min_visib": min_visib,
            "split": split, "poses": poses, "appearance": appearance, "backgrounds": f"the {split} background split of pfs_cli.data.backgrounds"}
    for rel, obj in (("models/models_info.json", models_info), ("meshes.json", names),
                     ("test/000001/scene_gt.json", scene_gt), ("test/000001/scene_gt_info.json", scene_info),
                     ("test/000001/scene_camera.json", scene_cam), ("findset.json", info)):
        write_text_atomic(out / rel, json.dumps(obj, indent=1) + "\n")
    return info


def own_vertex_colours(mesh) -> np.ndarray:
    """The mesh's own colours as per-vertex RGBA uint8 [V, 4] (a texture sampled at the vertices' UVs, a material's
    colour, or the file's vertex / face colours): how a BOP model stores them."""
    vis = mesh.trimesh.visual
    colour = vis.to_color() if getattr(vis, "kind", None) == "texture" else vis
    colour.mesh = mesh.trimesh  # (to_color's result is not attached: it would not know the vertex count)
    return np.asarray(colour.vertex_colors, dtype=np.uint8).reshape(len(mesh.vertices), 4)


def camera_colour(img: np.ndarray, rng) -> np.ndarray:
    """A photo [H, W, 3] uint8 under a random white balance (:data:`WHITE_BALANCE`) and exposure (:data:`EXPOSURE`)."""
    gain = rng.uniform(*WHITE_BALANCE, size=3) * rng.uniform(*EXPOSURE)
    return np.clip(img.astype(np.float32) * gain, 0, 255).astype(np.uint8)


def _compose(background: np.ndarray, layers) -> tuple[np.ndarray, np.ndarray]:
    """Renders [(RenderResult, is_target)] over a background, nearest surface wins; (image, target's visible mask)."""
    img = background.astype(np.uint8).copy()
    zbuf = np.full(img.shape[:2], np.inf, np.float32)
    owner = np.zeros(img.shape[:2], bool)
    for res, is_target in layers:
        z = np.where(res.mask, res.depth, np.inf)
        near = z < zbuf
        img[near] = res.color[near]
        zbuf[near] = z[near]
        owner[near] = is_target
    return img, owner
