"""Images + a shape -> pose estimates, batched.

:class:`Predictor` loads weights once, embeds a mesh once (:meth:`Predictor.embed_mesh`)
and predicts batches of crops (:meth:`Predictor.predict`). The network's viewpoint is
allocentric (seen along the ray through the box centre); with intrinsics it is turned
into the egocentric ``R_obj2cam`` and a translation is fitted to the box
(:func:`pfs_cli.placement.place_in_box`). Poses are reported in the mesh FILE's frame
and units (see :mod:`pfs_cli.mesh`). Records: :func:`pose_record`, docs/OUTPUT.md.
"""

from __future__ import annotations

import math
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .camera import (Intrinsics, allocentric_to_egocentric, bbox_center, network_crop_box, ray_direction,
                     translation_on_ray)
from .embedding import EmbeddingError, ShapeEmbedding, embedding_meta
from .errors import PfsError
from .images import resize_and_pad
from .pose import CONVENTION_ID, Viewpoint, viewpoint_to_rotation
from .placement import depth_from_box
from .refine import ALTERNATIVES_CONSIDERED, Refiner, can_refine, distance_from_box

RECORD_SCHEMA = "pfs-pose/1"


@dataclass
class PoseEstimate:
    """One prediction. Rotations map the mesh file's coordinates to the camera (OpenCV)."""

    viewpoint: Viewpoint  # allocentric, of the up-aligned mesh (pfs-v1)
    confidence: dict  # per angle: softmax probability of the chosen bin
    alternatives: list  # top-k [{"viewpoint": {...}, "score": p}], best first
    R_obj2cam: np.ndarray  # 3x3; egocentric when intrinsics were given, else allocentric
    t_obj2cam: np.ndarray | None  # (3,) file units, or None
    frame: str  # "egocentric" | "allocentric"
    t_note: str  # how t was obtained, or why it is missing
    bbox: tuple  # (x, y, w, h) used for the crop
    R_norm2cam: np.ndarray = field(repr=False, default=None)  # for drawing: pose of the norm mesh
    t_norm2cam: np.ndarray | None = field(repr=False, default=None)  # norm units
    # render-and-compare refinement (pfs_cli.refine), or None when it did not run: the network's own
    # viewpoint, which start won, the match scores and the renders spent
    refinement: dict | None = None


def tta_grid_step_deg(view_azimuths_deg, shifts_deg) -> int:
    """The largest whole-degree azimuth step whose grid holds every view azimuth, shifted and mirrored."""
    step = 0
    for a in [*view_azimuths_deg, *shifts_deg]:
        if abs(a - round(a)) > 1e-9:
            raise ValueError(f"test-time augmentation needs whole-degree view azimuths and shifts, got {a}")
        step = math.gcd(step, int(round(float(a))) % 360)
    return step or 360


class Predictor:
    """Weights loaded once; ``embed_mesh`` then ``predict`` as often as needed."""

    def __init__(self, weights: str | None = None, device: str = "cpu", bf16: bool = False, batch_size: int = 32,
                 tta: bool | int = True, refine: bool = True):
        from .weights import load_weights

        t0 = time.perf_counter()
        lw = load_weights(weights, device=device)
        import torch

        self.model, self.config, self.device = lw.model.to(memory_format=torch.channels_last), lw.config, device
        # the refinement's fine-tuned comparator, if the weights name one
        self.comparator = None if lw.comparator is None else lw.comparator.to(memory_format=torch.channels_last)
        self.comparator_sha256 = lw.comparator_sha256
        prov = lw.manifest.get("provenance", {}) or {}
        self.weights_id = {**lw.id.as_dict(), "kind": str(prov.get("kind", "unknown"))}
        self.trained = self.weights_id["kind"] not in ("random init", "smoke")
        self.bf16 = bool(bf16)
        self.batch_size = int(batch_size)
        # Test-time augmentation (encoder 'mv'): the shape embedded under the azimuth shifts and mirrors of
        # pfs_cli.model.decode.tta_transforms; predict averages the passes (benchmarks/accuracy.md).
        # ``tta``: True = 8 passes, False = 1, or a pass count (1, 2, 4, 8).
        from .model.decode import tta_transforms

        passes = 8 if tta is True else 1 if tta is False else int(tta)
        self.tta_passes = passes if self.config.encoder == "mv" else 1
        # the (shift_deg, flip) transforms of these passes, row 0 the plain shape; a bad count fails here
        self.transforms = tta_transforms(passes)[: self.tta_passes]
        self.tta = self.tta_passes > 1
        self._renderer = None
        # Render-and-compare refinement of each viewpoint (pfs_cli.refine): on by default for the models
        # that have the spatial match encoder it scores with; it needs the mesh (kept in memory, or
        # reloaded from an embedding's recorded path).
        self.refine = bool(refine) and can_refine(self.config)
        self._refiner = None
        self.load_seconds = time.perf_counter() - t0

    @property
    def renderer(self):
        if self._renderer is None:
            from .render import Renderer

            self._renderer = Renderer()
        return self._renderer

    @property
    def refiner(self):
        if self._refiner is None:
            self._refiner = Refiner(self.model, self.renderer, device=self.device, autocast=self._autocast,
                                    comparator=self.comparator)
        return self._refiner

    # -- shape ------------------------------------------------------------------------------
    def embed_mesh(self, mesh) -> ShapeEmbedding:
        """Render the views (or sample points) of a loaded Mesh and encode them once."""
        import torch

        cfg = self.config
        feature = None
        meta = embedding_meta(mesh, self.weights_id, cfg)
        if cfg.encoder == "mv" and self.tta:
            transforms = self.transforms
            x = self._tta_views(mesh, transforms)
            meta["tta"] = [[s, f] for s, f in transforms]
        elif cfg.encoder == "mv":
            vps = [Viewpoint(a, e, 0.0) for a, e in zip(cfg.view_azimuths_deg, cfg.view_elevations_deg)]
            views = self.renderer.render_view_list(mesh, vps, cfg.view_size_px, style="grey", tight=True)
            x = torch.from_numpy(views).permute(0, 3, 1, 2).float().div_(255.0).contiguous().unsqueeze(0)
        elif cfg.encoder == "pc":
            x = torch.from_numpy(mesh.sample_points(cfg.n_points, seed=0).T.copy()).unsqueeze(0)
        if cfg.encoder != "none":
            with torch.inference_mode(), self._autocast():
                feature = self.model.encode_shape(x.to(self.device)).float().cpu().numpy()
            feature = feature if "tta" in meta else feature[0]
        return ShapeEmbedding(feature, meta, mesh=mesh)

    def _tta_views(self, mesh, transforms):
        """Views [T, V, 3, S, S] of the shape under each TTA transform, selected from one grid of renders
        (its azimuth step: the largest that holds every view under every shift; 15 deg for shifts of 15,
        30 for shifts 0/30, where the grid has half the renders)."""
        import torch

        from .views import select_views

        cfg = self.config
        step = float(tta_grid_step_deg(cfg.view_azimuths_deg, [s for s, _ in transforms]))
        elevations = sorted(set(cfg.view_elevations_deg))
        azimuths = [k * step for k in range(int(360 / step))]
        vps = [Viewpoint(a, e, 0.0) for e in elevations for a in azimuths]
        grid = self.renderer.render_view_list(mesh, vps, cfg.view_size_px, style="grey", tight=True)
        grid = grid.reshape(len(elevations), len(azimuths), *grid.shape[1:])
        sets = [select_views(grid, step, elevations, cfg.view_azimuths_deg, cfg.view_elevations_deg,
                             int(round(s / step)), f) for s, f in transforms]
        return torch.from_numpy(np.stack(sets)).permute(0, 1, 4, 2, 3).float().div_(255.0).contiguous()

    def check_embedding(self, emb: ShapeEmbedding, source: str | None = None) -> None:
        """Refuse an embedding these weights cannot use: one EmbeddingError naming ``source`` (default: the
        file it was loaded from). The file's own fields are checked by ``load_embedding``; here what needs
        the weights: their sha256, encoder, feature length and view layout. When this predictor runs more
        test-time passes than the embedding holds rows for (one made with --no-tta, used with --tta),
        :meth:`predict` runs only the rows it holds: say so once, on stderr."""
        source = source or (str(emb.path) if emb.path is not None else "embedding")
        cfg = self.config
        fix = "re-run `pfs embed-shape` with these weights"
        if emb.weights_sha256 != self.weights_id["sha256"]:
            raise EmbeddingError(
                f"{source}: made with weights {emb.meta['weights'].get('name')} ({emb.weights_sha256[:12]}...), "
                f"not the loaded {self.weights_id['name']} ({self.weights_id['sha256'][:12]}...); {fix}"
            )
        if emb.meta.get("encoder") != cfg.encoder:
            raise EmbeddingError(f"{source}: encoder {emb.meta.get('encoder')} does not match the weights' {cfg.encoder}; {fix}")
        if cfg.encoder == "none":
            if emb.feature is not None:
                raise EmbeddingError(f"{source}: holds a shape feature, which the shape-less weights do not use; {fix}")
        elif emb.feature is None or int(emb.feature.shape[-1]) != cfg.shape_feature_dim:
            have = "no shape feature" if emb.feature is None else f"{int(emb.feature.shape[-1])} values per feature row"
            raise EmbeddingError(f"{source}: holds {have}, the weights expect {cfg.shape_feature_dim}; {fix}")
        if cfg.encoder == "mv":
            v = emb.meta.get("views") or {}
            layout = ([float(a) for a in v.get("azimuths_deg", [])], [float(e) for e in v.get("elevations_deg", [])],
                      v.get("size_px"), v.get("style"))
            if layout != ([float(a) for a in cfg.view_azimuths_deg], [float(e) for e in cfg.view_elevations_deg],
                          cfg.view_size_px, cfg.view_style):
                raise EmbeddingError(f"{source}: its views (azimuths, elevations, size, style) are not the weights' "
                                     f"view layout; {fix}")
        # the rows predict uses: those of this predictor's passes that the embedding holds (row 0 at least)
        held = [(float(s), bool(f)) for s, f in emb.meta.get("tta", [[0.0, False]])]
        used = sum(t in set(self.transforms) for t in held) or 1
        if emb.feature is not None and self.tta_passes > used and ("tta", self.tta_passes) not in emb.warned:
            from .model.decode import TTA_PASS_COUNTS, tta_transforms

            emb.warned.add(("tta", self.tta_passes))
            instead = (f"--tta-passes {used}" if used > 1 and used in TTA_PASS_COUNTS
                       and set(tta_transforms(used)) <= set(held) else "--no-tta")
            made = "made with --no-tta" if len(held) == 1 else f"made with {len(held)} test-time passes"
            print(f"warning: {source}: {made}: it holds {used} of the {self.tta_passes} test-time passes asked for, "
                  f"so predict runs only {used}; re-run `pfs embed-shape` with --tta"
                  f"{'' if self.tta_passes == 8 else f' --tta-passes {self.tta_passes}'}, or pass {instead}",
                  file=sys.stderr)

    def mesh_for(self, emb: ShapeEmbedding):
        """The Mesh behind an embedding: kept in memory, or reloaded from its recorded path if unchanged."""
        if emb.mesh is None:
            from .mesh import MeshError, load_mesh

            m = emb.meta["mesh"]
            try:
                mesh = load_mesh(m["path"], up=m["up"])
            except MeshError:
                return None
            if mesh.sha256 != m["sha256"]:
                return None
            emb.mesh = mesh
        return emb.mesh

    # -- images -----------------------------------------------------------------------------
    def crops(self, images, bboxes_xywh):
        """PIL images + boxes -> float tensor [B, 3, S, S] in [0, 1]: resize-and-pad of each box's
        network crop region (``camera.network_crop_box``: the box, or a square around it). A box that
        is the whole image is cropped as it is: there is nothing around it, and a photo without a box
        is taken to be framed on the object already."""
        import torch

        size, context = self.config.image_size_px, self.config.crop_context

        def region(im, box):
            whole = tuple(float(v) for v in box) == (0.0, 0.0, float(im.width), float(im.height))
            return network_crop_box(box, 0.0 if whole else context)

        arr = np.stack([np.asarray(resize_and_pad(im, region(im, box), size)) for im, box in zip(images, bboxes_xywh)])
        # NHWC bytes are already the channels_last layout: keep it (a plain permute is 3x slower in conv/BN)
        x = torch.from_numpy(arr).permute(0, 3, 1, 2).float().div_(255.0)
        return x.contiguous(memory_format=torch.channels_last)

    def _autocast(self):
        from .model import autocast_context

        return autocast_context(self.device, self.bf16)

    def predict(self, images, bboxes_xywh, embedding: ShapeEmbedding, intrinsics=None, top_k: int = 3) -> list[PoseEstimate]:
        """Predict a batch. ``intrinsics``: None, or one :class:`Intrinsics` (or None) per image."""
        import torch

        from .model import decode_viewpoints

        if len(images) != len(bboxes_xywh):
            raise ValueError("one box per image")
        self.check_embedding(embedding)
        feats = [None]
        transforms = [(0.0, False)]
        if embedding.feature is not None:
            f = torch.from_numpy(np.atleast_2d(embedding.feature)).to(self.device)
            held = [(float(sh), bool(fl)) for sh, fl in embedding.meta.get("tta", [[0.0, False]])]
            # the rows of this predictor's passes that the embedding holds (row 0, the plain shape, always)
            wanted = set(self.transforms)
            rows = [i for i, t in enumerate(held) if t in wanted] or [0]
            transforms = [held[i] for i in rows]
            feats = [f[i] for i in rows]
        R_orig2canon, _, _ = embedding.mesh_frame
        intrinsics = intrinsics if intrinsics is not None else [None] * len(images)
        mesh = self.mesh_for(embedding) if self.refine else None
        results = []
        for s in range(0, len(images), self.batch_size):
            x = self.crops(images[s : s + self.batch_size], bboxes_xywh[s : s + self.batch_size]).to(self.device)
            with torch.inference_mode(), self._autocast():
                out = self.model.forward_tta(x, feats, transforms)
            # refinement also starts from the network's alternatives (the joint top-k does not depend on k)
            dec = decode_viewpoints(out, self.config, top_k=max(top_k, ALTERNATIVES_CONSIDERED) if mesh is not None else top_k)
            for j in range(len(dec)):
                i = s + j
                rec, vp, refinement = dec.record(j), dec.viewpoint(j), None
                rec["alternatives"] = rec["alternatives"][:top_k]
                if mesh is not None:
                    vp, refinement = self._refine(mesh, x[j].float().cpu(), dec, j, bboxes_xywh[i], intrinsics[i])
                est = self._place(vp, rec, bboxes_xywh[i], intrinsics[i], embedding, R_orig2canon)
                est.refinement = refinement
                results.append(est)
        return results

    def _refine(self, mesh, crop, dec, j: int, bbox, intr) -> tuple[Viewpoint, dict]:
        """Refine sample ``j`` of the decoded batch ``dec`` (its viewpoint, alternatives and bin beliefs)."""
        t0 = time.perf_counter()
        r = self.refiner.refine_decoded(mesh, crop, dec, j, distance_from_box(bbox, intr, self.refiner.cfg.distance_radii))
        return r.viewpoint, {"network_viewpoint": dec.viewpoint(j).as_dict(), "start": r.start,
                             "score": round(r.score, 4), "network_score": round(r.start_score, 4),
                             "log_prior": round(r.log_prior, 4), "scorer": r.scorer,
                             "renders": r.renders, "seconds": round(time.perf_counter() - t0, 3)}

    def _place(self, vp, rec, bbox, intr, emb, R_orig2canon) -> PoseEstimate:
        R_allo = viewpoint_to_rotation(vp)
        if intr is None:
            return PoseEstimate(vp, rec["confidence"], rec["alternatives"], R_allo @ R_orig2canon, None, "allocentric",
                                "no intrinsics given: the rotation is relative to the ray through the box centre; "
                                "pass --intrinsics for R_obj2cam in the camera frame and a translation",
                                tuple(bbox), R_allo, None)
        _, center, scale = emb.mesh_frame
        mesh = self.mesh_for(emb)
        if mesh is not None:
            from .placement import place_in_box

            R_n, t_n = place_in_box(mesh, R_allo, bbox, intr, self.renderer)
            note = "estimated: the mesh in the predicted rotation, moved along the box ray until its projection fills the box"
        else:
            ray = ray_direction(bbox_center(bbox), intr.K)
            R_n = allocentric_to_egocentric(R_allo, ray)
            t_n = translation_on_ray(ray, depth_from_box(bbox, intr))
            note = "estimated roughly from the bounding sphere (the mesh file was not found to fit the box exactly)"
        t_center = t_n / scale  # file units
        return PoseEstimate(vp, rec["confidence"], rec["alternatives"], R_n @ R_orig2canon, t_center - R_n @ center,
                            "egocentric", note, tuple(bbox), R_n, t_n)


def pose_record(est: PoseEstimate, *, image: str, image_size, mesh_source: dict, weights_id: dict, bbox_source: str,
                intrinsics: Intrinsics | None, intrinsics_source: str | None, up: str, timing_ms: dict) -> dict:
    """The ``pfs-pose/1`` record of one image (docs/OUTPUT.md, docs/pose.schema.json)."""
    return {
        "schema": RECORD_SCHEMA,
        "image": image,
        "image_size": [int(image_size[0]), int(image_size[1])],
        **mesh_source,
        "up": up,
        "bbox": [float(v) for v in est.bbox],
        "bbox_source": bbox_source,
        "viewpoint": est.viewpoint.as_dict(),
        "confidence": {k: float(v) for k, v in est.confidence.items()},
        "alternatives": est.alternatives,
        "refinement": est.refinement,
        "frame": est.frame,
        "R_obj2cam": np.asarray(est.R_obj2cam).tolist(),
        "t_obj2cam": None if est.t_obj2cam is None else [float(v) for v in est.t_obj2cam],
        "t_note": est.t_note,
        "intrinsics": None if intrinsics is None else intrinsics.as_dict(),
        "intrinsics_source": intrinsics_source,
        "weights": weights_id,
        "convention": CONVENTION_ID,
        "timing_ms": {k: round(float(v), 2) for k, v in timing_ms.items()},
    }


class BoxesError(PfsError):
    """A boxes file (JSON or CSV) that cannot be read."""


def read_boxes_file(path: Path) -> dict[str, tuple]:
    """``{image file name: (x, y, w, h)}`` from JSON (``{"a.jpg": [x, y, w, h]}``) or CSV (``a.jpg,x,y,w,h``)."""
    import csv
    import json

    if not path.is_file():
        raise BoxesError(f"{path}: no such boxes file")
    out = {}
    try:
        if path.suffix.lower() == ".json":
            data = json.loads(path.read_text())
            if not isinstance(data, dict):
                raise ValueError("expected an object {image: [x, y, w, h]}")
            items = data.items()
        else:
            rows = [r for r in csv.reader(path.read_text().splitlines()) if r and not r[0].startswith("#")]
            if rows and rows[0][0].strip().lower() in ("image", "file", "name"):
                rows = rows[1:]
            items = [(r[0], r[1:5]) for r in rows]
        for name, box in items:
            vals = [float(v) for v in box]
            if len(vals) != 4:
                raise ValueError(f"{name}: expected 4 numbers")
            out[Path(str(name).strip()).name] = tuple(vals)
    except (ValueError, IndexError, UnicodeDecodeError) as e:
        raise BoxesError(f"{path}: cannot read boxes ({e}); use JSON {{\"img.jpg\": [x, y, w, h]}} or CSV img.jpg,x,y,w,h") from None
    return out
