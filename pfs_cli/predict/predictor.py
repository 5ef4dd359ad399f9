"""Images + a shape -> pose estimates, batched.

:class:`Predictor` loads weights once, embeds a mesh once (:meth:`Predictor.embed_mesh`)
and predicts batches of crops (:meth:`Predictor.predict`). The network's viewpoint is
allocentric (seen along the ray through the box centre); with intrinsics it is turned
into the egocentric ``R_orig2cam`` (the record's ``R_obj2cam``) and a translation is fitted to the box
(:func:`pfs_cli.camera.place_in_box`). Poses are reported in the mesh FILE's frame
and units (see :mod:`pfs_cli.mesh`). Records: :func:`pfs_cli.predict.record.pose_record`, docs/OUTPUT.md.
For evaluations (:mod:`pfs_cli.evaluate.runner`): :meth:`Predictor.embed_inputs` embeds given views
(a cache's) instead of renders, and :meth:`Predictor.predict_crops` predicts crops that are already the
network's input, one embedding per crop.
"""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass, field

import numpy as np

from ..camera import (allocentric_to_egocentric, bbox_center, depth_from_box, network_crop_box, place_in_box,
                      ray_direction, translation_on_ray)
from ..embedding import EmbeddingError, ShapeEmbedding, embedding_meta
from ..images import resize_and_pad
from ..pose import Viewpoint, viewpoint_to_rotation
from ..views import tta_grid_step_deg
from .confidence import answer_features, moved_deg
from .refine import ALTERNATIVES_CONSIDERED, RefineConfig, Refiner, can_refine, distance_from_box
from .symmetric import Quotient, record_symmetry
from .translation import TranslationConfig, refine_estimate_translation


@dataclass
class PoseEstimate:
    """One prediction. Rotations map the mesh file's coordinates to the camera (OpenCV)."""

    viewpoint: Viewpoint  # allocentric, of the up-aligned mesh (pfs-v1)
    confidence: dict  # per angle: softmax probability of the chosen bin
    alternatives: list  # top-k [{"viewpoint": {...}, "score": p}], best first
    # the mesh FILE's frame to the camera (the record's R_obj2cam / t_obj2cam): egocentric when intrinsics were
    # given; else allocentric, to the virtual camera looking along the ray through the box centre (``frame``)
    R_orig2cam: np.ndarray  # 3x3
    t_orig2cam: np.ndarray | None  # (3,) file units, or None
    frame: str  # "egocentric" | "allocentric"
    t_note: str  # how t was obtained, or why it is missing
    bbox: tuple  # (x, y, w, h) used for the crop
    R_norm2cam: np.ndarray = field(repr=False, default=None)  # for drawing: pose of the norm mesh
    t_norm2cam: np.ndarray | None = field(repr=False, default=None)  # norm units
    # render-and-compare refinement (pfs_cli.predict.refine), or None when it did not run: the network's own
    # viewpoint, which start won, the match scores and the renders spent
    refinement: dict | None = None
    symmetry: dict | None = None  # the shape's symmetry (the record's; pfs_cli.predict.symmetric), None: none
    confidence_features: dict | None = None  # what confidence["overall"] was computed from (pfs_cli.predict.confidence)
    translation: dict | None = None  # the translation's refinement (pfs_cli.predict.translation), None: not run


class Predictor:
    """Weights loaded once; ``embed_mesh`` then ``predict`` as often as needed."""

    def __init__(self, weights=None, device: str = "cpu", bf16: bool = False, batch_size: int = 32,
                 tta: bool | int | tuple | list = True, refine: bool = True, fast: bool = True,
                 refine_translation: bool = False):
        """``weights``: a name or path (:func:`pfs_cli.weights.load_weights`), or an in-memory PoseNet (tests,
        benchmarks: no file, no comparator; put in eval mode, and with ``fast`` in channels-last format, in place).
        ``fast``: the fast inference path: the networks in channels-last memory format (faster convolutions on
        CPU) and, for weights this predictor loads itself (an in-memory model keeps its layers), each batch norm
        folded into its convolution (:func:`pfs_cli.model.fold_batch_norms`); the results differ from the plain
        path's in the last bits (1e-6 relative), so the synthetic evaluation, whose recorded numbers were made on
        the plain path, turns it off."""
        from ..model import PoseNet
        from ..weights import LoadedWeights, load_weights

        t0 = time.perf_counter()
        if isinstance(weights, PoseNet):
            manifest = {"name": "in-memory model", "sha256": None, "provenance": {"kind": "in-memory"}}
            lw = LoadedWeights(weights.to(device).eval(), weights.config, manifest, None)
        else:
            lw = load_weights(weights, device=device)
        import torch

        from ..model import fold_batch_norms

        fold = fold_batch_norms if fast and lw.path is not None else (lambda net: net)
        fmt = lambda net: net.to(memory_format=torch.channels_last) if fast else net  # noqa: E731
        self.model, self.config, self.device = fmt(fold(lw.model.eval())), lw.config, device
        self.comparator = None if lw.comparator is None else fmt(fold(lw.comparator.eval()))  # the refinement's
        self.comparator_sha256 = lw.comparator_sha256
        self.calibration = lw.calibration  # confidence.overall's (pfs_cli.predict.confidence), or None
        prov = lw.manifest.get("provenance", {}) or {}
        self.weights_id = {**lw.id.as_dict(), "kind": str(prov.get("kind", "unknown"))}
        self.trained = self.weights_id["kind"] not in ("random init", "smoke")
        self.bf16 = bool(bf16)
        self.batch_size = int(batch_size)
        # Render-and-compare refinement of each viewpoint (pfs_cli.predict.refine): on by default for the models
        # that have the spatial match encoder it scores with; it needs the mesh (kept in memory, or
        # reloaded from an embedding's recorded path).
        self.refine = bool(refine) and can_refine(self.config)
        # Test-time augmentation (encoder 'mv'): the shape embedded under the azimuth shifts and mirrors of
        # pfs_cli.tta.tta_transforms; predict averages the passes (benchmarks/accuracy.md).
        # ``tta``: True = the default count (4 with the refinement, else 8: pfs_cli.tta.default_tta_passes), False =
        # 1, a pass count (1, 2, 4, 8), or a list of (shift_deg, flip).
        from ..tta import default_tta_passes, tta_transforms

        if isinstance(tta, (list, tuple)):  # explicit transforms (benchmarks/tta_variants.py)
            transforms = tuple((float(sh), bool(fl)) for sh, fl in tta) or ((0.0, False),)
            if transforms[0] != (0.0, False):
                raise ValueError(f"the first test-time transform must be the plain shape (0, False), got {tta[0]}")
        else:  # a bad count fails here
            transforms = tta_transforms(default_tta_passes(self.refine) if tta is True else 1 if tta is False else int(tta))
        self.tta_passes = len(transforms) if self.config.encoder == "mv" else 1
        self.transforms = transforms[: self.tta_passes]  # the (shift_deg, flip) of these passes, row 0 the plain shape
        self.tta = self.tta_passes > 1
        self._renderer = None
        # the refinement's settings: RefineConfig's defaults, with the fields a weights manifest's optional
        # "refine" object sets (docs/WEIGHTS.md); checked here, at load time, with one line naming the manifest
        self.refine_config = RefineConfig.from_dict(lw.manifest.get("refine"),
                                                    f"{lw.path.with_suffix('.json')}" if lw.path else "manifest")
        self._refiner = None
        # the translation's refinement after the rotation's (pfs_cli.predict.translation), for photos with
        # intrinsics: opt-in (it helps when the rotation is right; benchmarks/trials.md); off, the box's fit stands
        self.refine_translation, self.translation_config = bool(refine_translation), TranslationConfig()
        self.load_seconds = time.perf_counter() - t0

    @property
    def renderer(self):
        if self._renderer is None:
            from ..render import Renderer

            self._renderer = Renderer()
        return self._renderer

    @property
    def refiner(self):
        if self._refiner is None:
            self._refiner = Refiner(self.model, self.renderer, self.refine_config, device=self.device,
                                    autocast=self._autocast, comparator=self.comparator,
                                    comparator_sha256=self.comparator_sha256)
        return self._refiner

    # -- shape ------------------------------------------------------------------------------
    def embed_mesh(self, mesh, symmetry="none", templates: bool = False, distance: float | None = None) -> ShapeEmbedding:
        """Render the views (or sample points) of a loaded Mesh and encode them once.

        ``symmetry``: a :func:`pfs_cli.predict.symmetric.parse_mode` mode (``"none"``, ``"auto"``: detected from
        the mesh, or a file's Symmetries), set in the embedding's meta. ``templates``: also make the refinement's
        template bank (:meth:`templates_for`: one render per symmetry class), rendered in this thread while
        the views are encoded in a worker thread (the GL context stays in this one; torch releases the GIL):
        on 2 AVX2 cores the horse's cold embedding in predict 3.87 -> 3.51 s, ``embed-shape`` 6.40 -> 5.67 s
        (benchmarks/speed.md, session 23). The features are the same to the bit. ``distance``: the camera
        distance (radii) of the photos to come, when known: the bank is the one for it
        (:meth:`RefineConfig.bank_distance`; None: the default distance's, the one an embedding file keeps)."""
        from concurrent.futures import ThreadPoolExecutor

        from .symmetric import resolve

        x = self._shape_inputs(mesh)
        with ThreadPoolExecutor(max_workers=1) as worker:
            job = worker.submit(self._embed, x, mesh)
            found = resolve(symmetry, mesh)  # numpy, while the views encode
            at = self.refiner.cfg.bank_distance(distance) if templates and self._banks(mesh) else None
            bank = None if at is None else self.refiner.build_bank(mesh, found, at)
            emb = job.result()
        if found is not None:
            emb.meta["symmetry"] = found
        if at is not None:
            self._hold_bank(emb, at, bank)
        return emb

    def _shape_inputs(self, mesh):
        """What the shape encoder reads of a loaded Mesh: views [T, V, 3, S, S] (encoder 'mv'), points
        [1, 3, N] ('pc'), or None ('none')."""
        import torch

        cfg = self.config
        if cfg.encoder == "mv" and self.tta:
            return self._tta_views(mesh, self.transforms)
        if cfg.encoder == "mv":
            vps = [Viewpoint(a, e, 0.0) for a, e in zip(cfg.view_azimuths_deg, cfg.view_elevations_deg)]
            views = self.renderer.render_view_list(mesh.simplified(), vps, cfg.view_size_px, style="grey", tight=True)
            return torch.from_numpy(views).permute(0, 3, 1, 2).float().div_(255.0).contiguous().unsqueeze(0)
        if cfg.encoder == "pc":
            return torch.from_numpy(mesh.sample_points(cfg.n_points, seed=0).T.copy()).unsqueeze(0)
        return None

    def embed_inputs(self, mesh=None, *, view_grid=None, view_az_step_deg: float | None = None,
                     view_elevations_deg=None, points=None) -> ShapeEmbedding:
        """Like :meth:`embed_mesh`, from given shape inputs instead of renders (an evaluation's cached views).

        ``view_grid`` (encoder 'mv'): uint8 views [E, A, S, S] (grey) or [E, A, S, S, 3], rings of A azimuths
        ``view_az_step_deg`` apart at each of the E ``view_elevations_deg``; the weights' views under each of
        this predictor's test-time transforms are selected from it (:func:`pfs_cli.views.select_views`).
        ``points`` (encoder 'pc'): surface points [N, 3] of the normalised mesh. Encoder 'none': neither.
        ``mesh``: the Mesh, when known (refinement and placement need it); without it the embedding names
        no mesh file and poses stay in the normalised frame (:func:`pfs_cli.embedding.embedding_meta`)."""
        import torch

        cfg = self.config
        x = None
        if cfg.encoder == "mv":
            if view_grid is None or view_az_step_deg is None or view_elevations_deg is None:
                raise ValueError("encoder 'mv' needs view_grid, view_az_step_deg and view_elevations_deg")
            grid = np.asarray(view_grid)
            if grid.ndim not in (4, 5) or grid.shape[2:4] != (cfg.view_size_px, cfg.view_size_px):
                raise ValueError(f"view_grid must be [E, A, {cfg.view_size_px}, {cfg.view_size_px}(, 3)], "
                                 f"got {list(np.shape(view_grid))}")
            x = self._views_from_grid(grid, float(view_az_step_deg), list(view_elevations_deg), self.transforms)
        elif cfg.encoder == "pc":
            if points is None:
                raise ValueError("encoder 'pc' needs points")
            x = torch.from_numpy(np.ascontiguousarray(np.asarray(points, dtype=np.float32).T)).unsqueeze(0)
        return self._embed(x, mesh)

    def _embed(self, x, mesh) -> ShapeEmbedding:
        """Encode shape inputs ``x`` (views [T, V, 3, S, S], one set per test-time transform; points
        [1, 3, N]; None for encoder 'none') into the embedding of ``mesh`` (None: of no known mesh)."""
        import torch

        cfg = self.config
        feature = None
        meta = embedding_meta(mesh, self.weights_id, cfg)
        if cfg.encoder == "mv" and self.tta:
            meta["tta"] = [[s, f] for s, f in self.transforms]
        if cfg.encoder != "none":
            # views: one test-time pass's set at a time (the match trunk's activations of all 8 passes' 192 views at
            # once held ~0.3 GB more at the peak; the rows are independent)
            chunks = [x[k : k + 1] for k in range(len(x))] if cfg.encoder == "mv" else [x]
            with torch.inference_mode(), self._autocast():
                feature = torch.cat([self.model.encode_shape(c.to(self.device)).float().cpu() for c in chunks]).numpy()
            feature = feature if "tta" in meta else feature[0]
        return ShapeEmbedding(feature, meta, mesh=mesh)  # the bank: templates_for, once the symmetry is set

    def templates_for(self, emb: ShapeEmbedding, mesh, even_unrefined: bool = False, distance: float | None = None):
        """The embedding's template bank when this predictor refines with one: the one it holds if it fits
        this refinement (:func:`pfs_cli.predict.templates.bank_fits`), else made now from ``mesh`` and kept on
        it. None when refinement is off or climbs instead (refine setting ``search: climb``), unless
        ``even_unrefined`` (the finder's bank, :mod:`pfs_cli.predict.localise`); always None without a mesh.

        ``distance``: the photo's camera distance (radii, from intrinsics and its box), or None (unknown); the
        bank is the one at :meth:`RefineConfig.bank_distance` of it: the embedding's own (saved with it) at the
        default distance, one kept in memory (``banks_by_distance``) at another."""
        if mesh is None or not (even_unrefined or self._banks(mesh)):
            return None
        from .templates import bank_fits

        sym = emb.meta.get("symmetry")
        at = self.refiner.cfg.bank_distance(distance)
        bank = self._held_bank(emb, at)
        if bank is None or not bank_fits(bank, self.refiner, sym, at):
            bank = self._hold_bank(emb, at, self.refiner.build_bank(mesh, sym, at))  # one render per symmetry class
        return bank

    def _held_bank(self, emb: ShapeEmbedding, at: float):
        """The bank ``emb`` holds at ``at`` radii: its own (saved) one at the default distance, else one in memory."""
        return emb.templates if at == float(self.refiner.cfg.distance_radii) else emb.banks_by_distance.get(at)

    def _hold_bank(self, emb: ShapeEmbedding, at: float, bank):
        """Keep ``bank`` (rendered at ``at`` radii) on ``emb`` where :meth:`_held_bank` finds it; returns it."""
        if at == float(self.refiner.cfg.distance_radii):
            emb.templates = bank
        else:
            emb.banks_by_distance[at] = bank
        return bank

    def _banks(self, mesh) -> bool:
        """Whether this predictor refines ``mesh`` by a template bank (refinement on, ``search: bank``, a mesh)."""
        return self.refine and self.refine_config.search == "bank" and mesh is not None

    def _tta_views(self, mesh, transforms):
        """Views [T, V, 3, S, S] of the shape under each TTA transform, selected from one grid of renders
        (its azimuth step: the largest that holds every view under every shift; 15 deg for shifts of 15,
        30 for shifts 0/30, where the grid has half the renders)."""
        cfg = self.config
        step = float(tta_grid_step_deg(cfg.view_azimuths_deg, [s for s, _ in transforms]))
        elevations = sorted(set(cfg.view_elevations_deg))
        azimuths = [k * step for k in range(int(360 / step))]
        vps = [Viewpoint(a, e, 0.0) for e in elevations for a in azimuths]
        grid = self.renderer.render_view_list(mesh.simplified(), vps, cfg.view_size_px, style="grey", tight=True)
        grid = grid.reshape(len(elevations), len(azimuths), *grid.shape[1:])
        return self._views_from_grid(grid, step, elevations, transforms)

    def _views_from_grid(self, grid, step: float, elevations, transforms):
        """Views [T, V, 3, S, S] in [0, 1], the weights' views under each transform, from a grid
        [E, A, S, S, 3] (or grey [E, A, S, S]) uint8 of ``step``-deg azimuth rings at ``elevations``."""
        import torch

        from ..views import select_views

        cfg = self.config
        sets = np.stack([select_views(grid, step, elevations, cfg.view_azimuths_deg, cfg.view_elevations_deg,
                                      int(round(s / step)), f) for s, f in transforms])
        sets = np.repeat(sets[..., None], 3, axis=-1) if sets.ndim == 4 else sets  # grey -> 3 channels
        return torch.from_numpy(sets).permute(0, 1, 4, 2, 3).float().div_(255.0).contiguous()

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
            from ..tta import NETWORK_TTA_PASSES, TTA_PASS_COUNTS, tta_transforms

            emb.warned.add(("tta", self.tta_passes))
            instead = (f"--tta-passes {used}" if used > 1 and used in TTA_PASS_COUNTS
                       and set(tta_transforms(used)) <= set(held) else "--no-tta")
            made = "made with --no-tta" if len(held) == 1 else f"made with {len(held)} test-time passes"
            print(f"warning: {source}: {made}: it holds {used} of the {self.tta_passes} test-time passes asked for, "
                  f"so predict runs only {used}; re-run `pfs embed-shape` with --tta"
                  f"{'' if self.tta_passes == NETWORK_TTA_PASSES else f' --tta-passes {self.tta_passes}'}, or pass {instead}",
                  file=sys.stderr)

    def mesh_for(self, emb: ShapeEmbedding):
        """The Mesh behind an embedding: kept in memory, or reloaded from its recorded path if unchanged."""
        if emb.mesh is None and emb.meta.get("mesh") is not None:  # (None: made from given views or points)
            from ..mesh import MeshError, load_mesh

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
        from ..model import autocast_context

        return autocast_context(self.device, self.bf16)

    def predict(self, images, bboxes_xywh, embedding: ShapeEmbedding, intrinsics=None, top_k: int = 3) -> list[PoseEstimate]:
        """Predict a batch. ``intrinsics``: None, or one :class:`Intrinsics` (or None) per image."""
        if len(images) != len(bboxes_xywh):
            raise ValueError("one box per image")
        self.check_embedding(embedding)
        feats, transforms = self._shape_features([embedding])
        intrinsics = intrinsics if intrinsics is not None else [None] * len(images)
        results = []
        for s in range(0, len(images), self.batch_size):
            x = self.crops(images[s : s + self.batch_size], bboxes_xywh[s : s + self.batch_size]).to(self.device)
            part = self._predict_batch(x, feats, transforms, [embedding] * len(x), bboxes_xywh[s : s + len(x)],
                                       intrinsics[s : s + len(x)], top_k)
            for im, est, intr in zip(images[s : s + len(x)], part, intrinsics[s : s + len(x)]):
                self._refine_translation(im, est, embedding, intr)
            results += part
        return results

    def _refine_translation(self, image, est: PoseEstimate, emb: ShapeEmbedding, intr) -> None:
        """The box's translation of ``est`` refined in place on its photo (pfs_cli.predict.translation)."""
        mesh = self.mesh_for(emb) if self.refine_translation and est.t_norm2cam is not None and intr else None
        if mesh is not None:
            refine_estimate_translation(est, image, mesh.simplified(), intr, self.renderer, self.translation_config)

    def predict_crops(self, crops, embeddings, top_k: int = 3) -> list[PoseEstimate]:
        """Predict crops that are already the network's input (float tensor [B, 3, S, S] in [0, 1], S the
        weights' ``image_size_px``: an evaluation's pre-cropped queries), skipping :meth:`crops`.

        ``embeddings``: one :class:`ShapeEmbedding`, or one per crop (a batch may mix shapes: it still runs
        through the network as one batch). Without a box or intrinsics, each estimate is allocentric, its
        box the whole crop, and a refinement's camera distance the default one."""
        import torch

        embs = [embeddings] * len(crops) if isinstance(embeddings, ShapeEmbedding) else list(embeddings)
        if len(embs) != len(crops):
            raise ValueError(f"one embedding per crop: {len(embs)} embeddings for {len(crops)} crops")
        size = self.config.image_size_px
        if crops.dim() != 4 or tuple(crops.shape[1:]) != (3, size, size):
            raise ValueError(f"crops must be [B, 3, {size}, {size}], got {list(crops.shape)}")
        for e in {id(e): e for e in embs}.values():
            self.check_embedding(e)
        box = (0.0, 0.0, float(size), float(size))
        results = []
        for s in range(0, len(crops), self.batch_size):
            part = embs[s : s + self.batch_size]
            feats, transforms = self._shape_features(part)
            # in the channels_last layout, as :meth:`crops` makes them (the results depend on the layout)
            x = crops[s : s + self.batch_size].to(self.device).contiguous(memory_format=torch.channels_last)
            results += self._predict_batch(x, feats, transforms, part, [box] * len(x), [None] * len(x), top_k)
        return results

    def _shape_features(self, embeddings) -> tuple[list, list]:
        """The network's shape inputs for a batch and their transforms: per test-time pass this predictor runs
        and the embeddings hold (row 0, the plain shape, always), the feature row [D] of the one embedding
        (broadcast over the batch), or the rows [B, D] of one embedding per crop; [None] for encoder 'none'."""
        import torch

        if embeddings[0].feature is None:
            return [None], [(0.0, False)]
        rows, transforms = {}, None
        for e in embeddings:
            if id(e) in rows:
                continue
            f = torch.from_numpy(np.atleast_2d(e.feature)).to(self.device)
            held = [(float(sh), bool(fl)) for sh, fl in e.meta.get("tta", [[0.0, False]])]
            wanted = set(self.transforms)
            idx = [i for i, t in enumerate(held) if t in wanted] or [0]
            if transforms is not None and [held[i] for i in idx] != transforms:
                raise ValueError("the embeddings of one batch hold different test-time passes")
            transforms = [held[i] for i in idx]
            rows[id(e)] = [f[i] for i in idx]
        if len(rows) == 1:
            return rows[id(embeddings[0])], transforms
        return [torch.stack([rows[id(e)][k] for e in embeddings]) for k in range(len(transforms))], transforms

    def _predict_batch(self, x, feats, transforms, embeddings, bboxes, intrinsics, top_k: int) -> list[PoseEstimate]:
        """One forward pass of crops ``x`` [B, 3, S, S] on the device, decoded, refined and placed; one
        embedding, box and intrinsics (or None) per crop."""
        import torch

        from ..model import decode_viewpoints

        with torch.inference_mode(), self._autocast():
            out = self.model.forward_tta(x, feats, transforms)
        meshes = {id(e): self.mesh_for(e) if self.refine else None for e in embeddings}
        quotients = {id(e): Quotient.of(e.meta.get("symmetry"), e.mesh_frame[0]) for e in embeddings}
        refining = any(m is not None for m in meshes.values())
        # refinement starts from the network's alternatives too (the top-k does not depend on k); merged per class
        k = top_k * (4 if any(q is not None for q in quotients.values()) else 1)
        dec = decode_viewpoints(out, self.config, top_k=max(k, ALTERNATIVES_CONSIDERED) if refining else k)
        results = []
        for j in range(len(dec)):
            emb, mesh, q = embeddings[j], meshes[id(embeddings[j])], quotients[id(embeddings[j])]
            rec, vp, refinement = dec.record(j), dec.viewpoint(j), None
            rec["alternatives"] = rec["alternatives"][:top_k] if q is None else q.merge_alternatives(rec["alternatives"], top_k)
            if mesh is not None:
                vp, refinement = self._refine(mesh, emb, x[j].float().cpu(), dec, j, bboxes[j], intrinsics[j], q)
            est = self._place(vp if q is None else q.canonical_viewpoint(vp), rec, bboxes[j], intrinsics[j], emb,
                              emb.mesh_frame[0])
            est.refinement, est.symmetry = refinement, None if q is None else record_symmetry(emb.meta["symmetry"])
            est.confidence_features = answer_features(rec["confidence"], refinement, moved_deg(dec.viewpoint(j), vp, q))
            est.confidence = {**rec["confidence"], "overall": self.calibration and self.calibration.overall(
                est.confidence_features)}
            results.append(est)
        return results

    def _refine(self, mesh, emb, crop, dec, j: int, bbox, intr, quotient=None) -> tuple[Viewpoint, dict]:
        """Refine sample ``j`` of ``dec``: the global search of the embedding's template bank (over the classes of
        the symmetry ``quotient`` when given) and the polish, or the climbs (``search: climb``)."""
        t0 = time.perf_counter()
        distance = distance_from_box(bbox, intr, self.refiner.cfg.distance_radii)
        bank = self.templates_for(emb, mesh, distance=distance)  # (without intrinsics: the default distance's)
        if bank is not None:
            bank.quotient = quotient
            r = self.refiner.refine_with_bank(mesh, crop, bank, dec, j, distance)
        else:
            r = self.refiner.refine_decoded(mesh, crop, dec, j, distance)
        out = {"network_viewpoint": dec.viewpoint(j).as_dict(), "start": r.start, "score": round(r.score, 4),
               "network_score": round(r.start_score, 4), "log_prior": round(r.log_prior, 4), "scorer": r.scorer,
               "renders": r.renders, "seconds": round(time.perf_counter() - t0, 3)}
        return r.viewpoint, out if r.search is None else {**out, "search": r.search}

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
            R_n, t_n = place_in_box(mesh.simplified(), R_allo, bbox, intr, self.renderer)
            note = "estimated: the mesh in the predicted rotation, moved along the box ray until its projection fills the box"
        else:
            ray = ray_direction(bbox_center(bbox), intr.K)
            R_n = allocentric_to_egocentric(R_allo, ray)
            t_n = translation_on_ray(ray, depth_from_box(bbox, intr))
            note = "estimated roughly from the bounding sphere (the mesh file was not found to fit the box exactly)"
        t_center = t_n / scale  # file units
        return PoseEstimate(vp, rec["confidence"], rec["alternatives"], R_n @ R_orig2canon, t_center - R_n @ center,
                            "egocentric", note, tuple(bbox), R_n, t_n)
