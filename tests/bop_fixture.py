"""A tiny BOP-format dataset made on the fly, and oracle predictors built from its ground truth.

Reusable by any test (no pytest fixtures here)::

    from tests.bop_fixture import make_tiny_bop, OraclePredictor
    info = make_tiny_bop(tmp_path / "bop")           # ~1 s: two meshes, 4 rendered photos
    summary = run_bop_eval(info.root, OraclePredictor(info.root))

Objects (mm, Z up, as BOP models):

* obj 1 "blocks": an asymmetric composed box mesh (three coloured boxes), its centre off the origin.
* obj 2 "plinth": a 70 x 44 x 20 mm box with a centred 30 x 20 x 12 mm box on top: symmetric under
  a 180 deg turn about Z only, written as ``symmetries_discrete``.

Scene 000001 has ``n_images`` photos; each shows obj 1 (left) and obj 2 (right). In the last
photo obj 1 stands behind obj 2, mostly hidden (visib_fract < 0.8). Rotations are written
slightly non-orthonormal (noise ``rot_noise``), as in real BOP files.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path
from types import SimpleNamespace

import numpy as np


from pfs_cli.camera import Intrinsics, bbox_center, egocentric_to_allocentric, mask_to_bbox, ray_direction
from pfs_cli.evaluate.bop_format import gt_box_to_bop
from pfs_cli.pose import axis_angle_to_rotation, random_rotation, rotation_to_viewpoint

OBJ_ASYM = 1
OBJ_SYM = 2
ROT_Z_180 = np.diag([-1.0, -1.0, 1.0])


def _boxes_mesh(parts):
    """parts: [(extents, centre, rgb)] -> one trimesh with vertex colours."""
    import trimesh

    meshes = []
    for extents, centre, rgb in parts:
        m = trimesh.creation.box(extents=extents)
        m.apply_translation(centre)
        m.visual = trimesh.visual.ColorVisuals(m, vertex_colors=np.tile([*rgb, 255], (len(m.vertices), 1)))
        meshes.append(m)
    return trimesh.util.concatenate(meshes)


def asymmetric_mesh():
    return _boxes_mesh(
        [
            ((60.0, 40.0, 30.0), (5.0, -3.0, 2.0), (200, 60, 50)),  # body
            ((20.0, 20.0, 24.0), (20.0, 6.0, 29.0), (60, 170, 60)),  # tower, back right
            ((36.0, 10.0, 10.0), (48.0, -15.0, -6.0), (50, 80, 210)),  # arm sticking out on +X, front
        ]
    )


def symmetric_mesh():
    return _boxes_mesh(
        [
            ((70.0, 44.0, 20.0), (0.0, 0.0, 0.0), (210, 190, 60)),
            ((30.0, 20.0, 12.0), (0.0, 0.0, 16.0), (210, 190, 60)),
        ]
    )


def _diameter(v: np.ndarray) -> float:
    d = np.linalg.norm(v[:, None, :] - v[None, :, :], axis=2)
    return float(d.max())


@dataclass
class TinyBop:
    root: Path
    scene_dir: Path
    intrinsics: Intrinsics
    diameters: dict  # obj_id -> mm
    true_poses: dict = field(default_factory=dict)  # (im_id, gt_index) -> (obj_id, R (exact), t)
    n_visible: dict = field(default_factory=dict)  # obj_id -> instances with visib_fract >= 0.8


def _write_json(path: Path, obj) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(obj, indent=1))


def make_tiny_bop(
    root: str | Path,
    *,
    n_images: int = 4,
    width: int = 200,
    height: int = 150,
    rot_noise: float = 3e-3,
    seed: int = 0,
    with_models_eval: bool = False,
) -> TinyBop:
    """Write the dataset under ``root`` (see the module doc) and return what was written."""
    from PIL import Image

    from pfs_cli.mesh import load_mesh
    from pfs_cli.render import Renderer

    root = Path(root)
    rng = np.random.default_rng(seed)
    models = root / "models"
    models.mkdir(parents=True, exist_ok=True)
    tms = {OBJ_ASYM: asymmetric_mesh(), OBJ_SYM: symmetric_mesh()}
    info = {}
    for oid, tm in tms.items():
        tm.export(models / f"obj_{oid:06d}.ply")
        if with_models_eval:
            (root / "models_eval").mkdir(exist_ok=True)
            tm.export(root / "models_eval" / f"obj_{oid:06d}.ply")
        v = np.asarray(tm.vertices)
        lo, hi = v.min(axis=0), v.max(axis=0)
        e = {"diameter": _diameter(v)}
        e.update({f"min_{a}": float(lo[i]) for i, a in enumerate("xyz")})
        e.update({f"size_{a}": float(hi[i] - lo[i]) for i, a in enumerate("xyz")})
        if oid == OBJ_SYM:
            T = np.eye(4)
            T[:3, :3] = ROT_Z_180
            e["symmetries_discrete"] = [T.ravel().tolist()]
        info[str(oid)] = e
    _write_json(models / "models_info.json", info)
    intr = Intrinsics(260.0, 262.0, width / 2 + 3.0, height / 2 - 2.0, width, height)
    K = intr.K
    meshes = {oid: load_mesh(models / f"obj_{oid:06d}.ply", up="z") for oid in tms}
    scene = root / "test" / "000001"
    (scene / "rgb").mkdir(parents=True, exist_ok=True)
    out = TinyBop(root, scene, intr, {int(k): v["diameter"] for k, v in info.items()})
    out.n_visible = {OBJ_ASYM: 0, OBJ_SYM: 0}
    gt, gt_info, cam = {}, {}, {}
    yy, xx = np.mgrid[0:height, 0:width]
    with Renderer() as renderer:
        for im_id in range(n_images):
            last = im_id == n_images - 1 and n_images > 1
            poses = [
                (OBJ_ASYM, random_rotation(rng), np.array([-55.0, rng.uniform(-15, 15), rng.uniform(430, 520)])),
                (OBJ_SYM, random_rotation(rng), np.array([45.0, rng.uniform(-15, 15), rng.uniform(430, 520)])),
            ]
            if last:  # obj 1 hidden behind obj 2
                poses[0] = (OBJ_ASYM, poses[0][1], poses[1][2] * np.array([1.0, 1.0, 1.0]) + np.array([8.0, 0.0, 160.0]))
            renders = []
            for oid, R, t in poses:
                mesh = meshes[oid]
                R_n, t_c = mesh.pose_to_norm_file_units(R, t)
                res = renderer.render(mesh, R_n, t_c * mesh.scale, intr, style="color")
                depth_mm = np.where(res.mask, res.depth / mesh.scale, np.inf)
                renders.append((res, depth_mm))
            bg = np.stack(
                [
                    90 + 60 * np.sin(xx / 13.0),
                    110 + 50 * np.cos(yy / 9.0),
                    np.full(xx.shape, 120.0) + rng.normal(0, 12, xx.shape),
                ],
                axis=2,
            )
            img = np.clip(bg, 0, 255).astype(np.uint8)
            zbuf = np.full((height, width), np.inf)
            for res, depth in renders:
                closer = depth < zbuf
                img[closer] = res.color[closer]
                zbuf = np.minimum(zbuf, depth)
            Image.fromarray(img).save(scene / "rgb" / f"{im_id:06d}.png")
            gt_list, info_list = [], []
            for j, ((oid, R, t), (res, depth)) in enumerate(zip(poses, renders)):
                R_noisy = R + rng.uniform(-rot_noise, rot_noise, (3, 3))
                gt_list.append({"cam_R_m2c": R_noisy.ravel().tolist(), "cam_t_m2c": t.tolist(), "obj_id": oid})
                visible = res.mask & (depth <= zbuf)
                n_all, n_vis = int(res.mask.sum()), int(visible.sum())
                vf = n_vis / n_all if n_all else 0.0
                info_list.append(
                    {
                        "bbox_obj": gt_box_to_bop(mask_to_bbox(res.mask) or (-1, -1, 0, 0)),
                        "bbox_visib": gt_box_to_bop(mask_to_bbox(visible) or (-1, -1, 0, 0)),
                        "px_count_all": n_all,
                        "px_count_valid": n_all,
                        "px_count_visib": n_vis,
                        "visib_fract": vf,
                    }
                )
                out.true_poses[(im_id, j)] = (oid, R, t)
                if vf >= 0.8:
                    out.n_visible[oid] += 1
            gt[str(im_id)] = gt_list
            gt_info[str(im_id)] = info_list
            cam[str(im_id)] = {"cam_K": K.ravel().tolist(), "depth_scale": 1.0}
    _write_json(scene / "scene_gt.json", gt)
    _write_json(scene / "scene_gt_info.json", gt_info)
    _write_json(scene / "scene_camera.json", cam)
    _write_json(
        root / "camera.json",
        {"cx": intr.cx, "cy": intr.cy, "fx": intr.fx, "fy": intr.fy, "width": width, "height": height, "depth_scale": 1.0},
    )
    return out


# --- predictors built from the ground truth ------------------------------------------------------


class _StandIn:
    """What the evaluation reads of a predictor besides its calls (pfs_cli.evaluate.runner.EvalPredictor)."""

    tta, tta_passes, refine, comparator_sha256 = False, 1, False, None
    config = SimpleNamespace(crop_context=None)


def _estimate(R, t, bbox, intr, confidence: dict, t_note: str):
    """A pfs_cli.predict.PoseEstimate of the egocentric ``R`` (its viewpoint along the box ray)."""
    from pfs_cli.predict.predictor import PoseEstimate

    R_allo = R if intr is None else egocentric_to_allocentric(R, ray_direction(bbox_center(bbox), intr.K))
    return PoseEstimate(rotation_to_viewpoint(R_allo), confidence, [], R, t, "egocentric", t_note, tuple(bbox))


def _image_key(img) -> str:
    return hashlib.blake2b(img.tobytes(), digest_size=16).hexdigest()


def _iou(a, b) -> float:
    ax, ay, aw, ah = a
    bx, by, bw, bh = b
    iw = max(0.0, min(ax + aw, bx + bw) - max(ax, bx))
    ih = max(0.0, min(ay + ah, by + bh) - max(ay, by))
    return iw * ih / (aw * ah + bw * bh - iw * ih)


def _value(v, inst):
    return v(inst) if callable(v) else v


class OraclePredictor(_StandIn):
    """Returns the ground-truth pose of the instance a box belongs to, optionally perturbed.

    ``R_pred = R_cam_offset @ R_gt @ R_obj_offset``, ``t_pred = t_gt + t_offset`` (camera frame, mm),
    each offset a constant or a function of the :class:`pfs_cli.evaluate.BopInstance`. When the embedding
    is another object's mesh, the rotation is further turned by ``wrong_shape_deg`` about the camera x
    axis (a method that reads the shape fails without the right one). ``no_translation``: t is None.
    """

    def __init__(
        self,
        dataset_root,
        split: str = "test",
        *,
        R_cam_offset=None,
        R_obj_offset=None,
        t_offset=None,
        wrong_shape_deg: float = 90.0,
        no_translation: bool = False,
        name: str = "oracle",
    ):
        from pfs_cli.evaluate.bop_format import load_bop_dataset
        from pfs_cli.images import load_image

        self.weights_id = {"name": name, "sha256": "0" * 64}
        ds = load_bop_dataset(dataset_root, split=split, min_visib=0.0, box="gt_obj")
        self._by_image: dict[str, list] = {}
        paths = {}
        for inst in ds.instances:
            paths.setdefault(inst.rgb_path, []).append(inst)
        for p, insts in paths.items():
            self._by_image[_image_key(load_image(p))] = insts
        self.R_cam_offset, self.R_obj_offset, self.t_offset = R_cam_offset, R_obj_offset, t_offset
        self.wrong_shape_deg = wrong_shape_deg
        self.no_translation = no_translation
        self.n_embed = 0
        self.n_predict_calls = 0
        self.n_predicted = 0

    def embed_mesh(self, mesh):
        self.n_embed += 1
        return {"obj_id": int(Path(mesh.path).stem.split("_")[-1]), "up": mesh.up}

    def _find(self, img, bbox, obj_id):
        insts = self._by_image[_image_key(img)]
        scored = []
        for inst in insts:
            refs = [b for b in (inst.bbox_visib, inst.bbox_obj) if b is not None]
            iou = max((_iou(bbox, b) for b in refs), default=0.0)
            scored.append((iou + (0.5 if inst.obj_id == obj_id else 0.0), inst))
        return max(scored, key=lambda s: s[0])[1]

    def predict(self, images, bboxes_xywh, embedding, intrinsics=None, top_k: int = 3):
        self.n_predict_calls += 1
        out = []
        for img, bbox, intr in zip(images, bboxes_xywh, intrinsics or [None] * len(images)):
            inst = self._find(img, bbox, embedding["obj_id"])
            R = inst.R_orig2cam
            if self.R_cam_offset is not None:
                R = _value(self.R_cam_offset, inst) @ R
            if self.R_obj_offset is not None:
                R = R @ _value(self.R_obj_offset, inst)
            if embedding["obj_id"] != inst.obj_id:
                R = axis_angle_to_rotation([1, 0, 0], self.wrong_shape_deg) @ R
            t = None if self.no_translation else inst.t_orig2cam + (0 if self.t_offset is None else _value(self.t_offset, inst))
            out.append(_estimate(R, t, bbox, intr, {"azimuth": 1.0, "elevation": 1.0, "inplane": 1.0},
                                 "oracle: the true t of the instance the box belongs to, plus the offset"))
        self.n_predicted += len(out)
        return out


class ConstantPredictor(_StandIn):
    """A shape-less stand-in: the same rotation for every box (identity by default), t on the box ray."""

    def __init__(self, R=None, depth_mm: float = 500.0, name: str = "constant"):
        self.weights_id = {"name": name, "sha256": "1" * 64}
        self.R = np.eye(3) if R is None else np.asarray(R)
        self.depth_mm = depth_mm

    def embed_mesh(self, mesh):
        return None

    def predict(self, images, bboxes_xywh, embedding, intrinsics=None, top_k: int = 3):
        from pfs_cli.camera import translation_on_ray

        out = []
        for bbox, intr in zip(bboxes_xywh, intrinsics):
            t = translation_on_ray(ray_direction(bbox_center(bbox), intr.K), self.depth_mm)
            out.append(_estimate(self.R, t, bbox, intr, {}, "constant: on the box ray at a fixed depth"))
        return out
