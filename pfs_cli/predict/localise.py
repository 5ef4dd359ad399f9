"""Find the object: a photo + the shape's template bank -> the object's box, or "not found".

No detector is trained or downloaded: the boxes are proposed and scored against the shape itself, with the
refinement's scorer (the comparator's unit features, :meth:`pfs_cli.predict.refine.Refiner.features`) and the
shape's template bank (:mod:`pfs_cli.predict.templates`, 192 grey renders of the mesh). A window's **score** is
its best cosine over the templates: how much the photo's content there looks like the mesh seen from some
viewpoint.

1. **Propose** (the CNOS idea with our own encoder): the photo's grey image is scaled so that a square
   window of side ``S`` px becomes the scorer's input size, and goes through the scorer's trunk once per
   scale; each 4x4 block of its feature map (stride 32) is then the feature of one window, like the grid the
   bank's features pool to. Scales: crop-region sides from ``context x min_object_px`` to the photo's shorter
   side, ``scale_step`` apart.
   Beside them, ``edge_proposals`` places where the photo's edges match the mesh's outline (LINE-2D,
   :mod:`pfs_cli.predict.edge_proposals`: independent of the object's colours and the templates' shading).
2. **Verify**: the ``proposals`` best windows (non-maximum suppressed) and the edge places are cropped as the network crops a box
   (resize-and-pad of the square region) and scored exactly; the ``refine_top`` best are moved by a local
   search of their centre and side (``refine_rounds`` rounds of 6 moves, the step halved each round).
3. **Box**: the winner is a square region (the network's crop region, ``crop_context x`` the box's longer
   side); the object box inside it is the silhouette box of the winning template, rendered once and framed
   the same way, so the reported box has the object's aspect, not the square's.

**Ranking** (:meth:`Localiser.rank`): places are compared by their score plus a size prior,
``size_prior_per_octave`` per doubling of the region's side above the smallest searched. Small windows are
many (a quarter as many per doubling), so the best of them by chance (a texture, a corner of another object)
often outscores the object itself; the prior was tuned on the validation find set (benchmarks/trials.md, session 22).

**Found or not** (:class:`LocaliseConfig` thresholds, tuned on a validation set, benchmarks/accuracy.md): the
winner's score must reach ``min_score``, and its rank beat the best verified place elsewhere (IoU under
``distinct_iou`` with it) by ``min_margin``; else the result says why (``reason``) and lists the candidates.

Boxes are ``(x, y, w, h)`` in photo pixels; a region is the square the network crops.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from ..camera import box_iou, mask_to_bbox, network_crop_box

LOCALISER_ID = "pfs-localise/2"  # 2: edge proposals beside the windows


@dataclass(frozen=True)
class LocaliseConfig:
    min_object_px: float = 40.0  # the smallest object box side (longer side, px) searched
    max_photo_px: int = 640  # a bigger photo is searched at this longer side (bounded time and memory), boxes scaled back
    scale_step: float = 2 ** 0.5  # ratio between consecutive proposal scales
    propose_cells: int = 4  # a proposal window is this many feature-map cells (stride 32) a side: 2 (the bank
    # pooled to 2x2, the photo scaled 4x less: 4x cheaper) or the scorer's grid (4: as an exact crop sees it)
    proposals: int = 30  # windows verified with exact crops, after non-maximum suppression
    nms_iou: float = 0.3  # proposals overlapping a better one more than this are dropped
    refine_top: int = 3  # verified windows moved by the local search
    refine_rounds: int = 2  # rounds of the local search (step halved each round)
    refine_step: float = 0.125  # first step of the search: this share of the region side (centre), 2**step (side)
    grow_tolerance: float = 0.0  # then the region grows (2**0.25, 2**0.5) while it scores at most this below its best:
    # the score is flat over a part of the object and the whole of it; > 0 prefers the whole
    distinct_iou: float = 0.25  # a candidate overlapping the winner less than this is another place
    min_score: float = 0.45  # found: the winner scores at least this (cosine) ...
    min_margin: float = 0.05  # ... and this much above the best other place
    candidates_reported: int = 3  # places listed in the result
    size_prior_per_octave: float = 0.05  # places are ranked by score + this x log2(region side / the smallest
    # region side): small windows are many, so the best of them by chance scores high (a texture, part of another object)
    edge_proposals: int = 15  # distinct LINE-2D matches verified beside the windows (0: none)
    edge_threshold_pct: float = 50.0  # LINE-2D's similarity threshold (%): a match below it is not a place
    edge_max_object_px: float = 230.0  # edge templates at object sides from min_object_px up to this, scale_step apart
    min_template_aspect: float = 0.15  # templates whose silhouette box is thinner (short / long side) are left out:
    # an edge-on view of a flat part is a line, and lines are everywhere in a photo


@dataclass
class Localisation:
    """Where the object is, with the evidence. ``bbox_xywh`` is None only when the search had no window."""

    bbox_xywh: tuple | None  # the object's box (the winning template's silhouette framed in the winner)
    region_xywh: tuple | None  # the winning square crop region
    score: float  # the winner's best template cosine
    found: bool
    reason: str | None  # why not found (None when found)
    runner_up_score: float | None  # the best verified place elsewhere
    candidates: list = field(default_factory=list)  # [{"bbox": [x, y, w, h], "score": s}] best first, distinct places
    template: dict | None = None  # the winning template's viewpoint {azimuth, elevation}
    windows: int = 0  # windows scored in the proposal stage
    edge_places: int = 0  # places proposed by the edge templates (verified with the windows)
    crops: int = 0  # exact crops scored
    seconds: float = 0.0

    @property
    def margin(self) -> float | None:
        return None if self.runner_up_score is None else self.score - self.runner_up_score

    def as_dict(self) -> dict:
        """The record's ``localisation`` object (docs/OUTPUT.md)."""
        r4 = lambda v: None if v is None else round(float(v), 4)  # noqa: E731
        return {"method": LOCALISER_ID, "found": self.found, "reason": self.reason, "score": r4(self.score),
                "runner_up_score": r4(self.runner_up_score), "margin": r4(self.margin),
                "template": self.template, "candidates": self.candidates,
                "windows": self.windows, "edge_places": self.edge_places, "crops": self.crops, "seconds": round(self.seconds, 3)}


class Localiser:
    """Finds a shape in photos with a :class:`pfs_cli.predict.refine.Refiner`'s scorer and the shape's bank."""

    def __init__(self, refiner, config: LocaliseConfig | None = None, batch: int = 32):
        self.refiner, self.cfg, self.batch = refiner, config or LocaliseConfig(), int(batch)
        enc = refiner.model.match_encoder
        self.grid = int(enc.grid)  # the scorer's pooling grid
        self.cells = int(self.cfg.propose_cells)
        if self.cells < 1 or self.grid % self.cells:
            raise ValueError(f"propose_cells must divide the scorer's grid {self.grid}, got {self.cells}")
        self.input_px = int(enc.size_px) * self.cells // self.grid  # a proposal window is scaled to this side
        self._silhouettes, self._edges = {}, {}

    # -- features --------------------------------------------------------------------------
    def _feature_map(self, grey):
        """Grey [1, 1, H, W] in [0, 1] -> the scorer's feature map [C, H/32, W/32] (before pooling)."""
        import torch

        enc, cmp = self.refiner.model.match_encoder, self.refiner.comparator
        x = enc.trunk_input_from_grey(grey).to(self.refiner.device)
        with torch.inference_mode():
            m = enc.net.forward_map(x) if cmp is None else cmp.top(cmp.bottom(enc, x))
        return m[0].float().cpu()

    def pooled_bank(self, bank_t):
        """Bank features [D, T] (D = C x grid x grid) pooled to the proposal windows' ``cells x cells`` grid, unit
        columns (the mean of a unit vector's cells, renormalised: exact, one norm scales them all)."""
        import torch.nn.functional as F

        if self.cells == self.grid:
            return bank_t
        g = self.grid
        f = bank_t.T.reshape(bank_t.shape[1], -1, g, g)
        return F.normalize(F.adaptive_avg_pool2d(f, self.cells).flatten(1), dim=1).T.contiguous()

    def _window_scores(self, fmap, bank_t):
        """Every ``cells x cells`` block of a feature map -> (best template cosine, its template) per block,
        [rows, cols] each; ``bank_t`` pooled to that grid."""
        import torch.nn.functional as F

        C, H, W = fmap.shape
        g = self.cells
        if H < g or W < g:
            return None, None
        u = F.unfold(fmap[None], g)[0].T  # [L, C * g * g], channel-major like the pooled features
        s = F.normalize(u, dim=1) @ bank_t
        best, idx = s.max(1)
        return best.view(H - g + 1, W - g + 1).numpy(), idx.view(H - g + 1, W - g + 1).numpy()

    def _crop_scores(self, image, regions, bank_t) -> tuple[np.ndarray, np.ndarray]:
        """Exact scores of square regions of a PIL image, cropped as the network crops: (best, template) each."""
        import torch

        from ..images import resize_and_pad

        px = self.refiner.crop_px
        best, idx = [], []
        for s in range(0, len(regions), self.batch):
            arr = np.stack([np.asarray(resize_and_pad(image, r, px)) for r in regions[s : s + self.batch]])
            x = torch.from_numpy(arr).permute(0, 3, 1, 2).float().div_(255.0)
            sc = self.refiner.features(x) @ bank_t
            b, i = sc.max(1)
            best.append(b.numpy())
            idx.append(i.numpy())
        return np.concatenate(best), np.concatenate(idx)

    # -- the search ------------------------------------------------------------------------
    def rank(self, score: float, side: float) -> float:
        """A place's rank: its score plus the size prior (:attr:`LocaliseConfig.size_prior_per_octave`)."""
        lo = self.refiner.crop_context * self.cfg.min_object_px
        return float(score) + self.cfg.size_prior_per_octave * float(np.log2(max(side, 1e-6) / lo))

    def place_rank(self, place) -> float:
        """The rank of a place ``(score, square region, ...)``: :meth:`rank` of its score and the region's side."""
        return self.rank(place[0], place[1][2])

    def scales(self, width: int, height: int) -> list[float]:
        """Region sides (px) of the proposal stage: from the smallest object's region to the shorter side."""
        hi = float(min(width, height))
        return geometric_steps(self.refiner.crop_context * self.cfg.min_object_px, hi, self.cfg.scale_step) or [hi]

    def propose(self, image, bank_t) -> list[tuple[float, tuple]]:
        """(score, square region) of every window of every scale, best first."""
        import torch
        import torch.nn.functional as F

        rgb = torch.from_numpy(np.array(image.convert("RGB"))).permute(2, 0, 1).float().div_(255.0)
        grey = (rgb * rgb.new_tensor([0.299, 0.587, 0.114]).view(3, 1, 1)).sum(0)[None, None]
        stride_px = 32.0  # the trunk's stride, in the scaled image's pixels
        out, pooled = [], self.pooled_bank(bank_t)
        for side in self.scales(image.width, image.height):
            f = self.input_px / side
            h, w = max(self.input_px, int(round(image.height * f))), max(self.input_px, int(round(image.width * f)))
            g = F.interpolate(grey, size=(h, w), mode="bilinear", align_corners=False, antialias=f < 1)
            best, _ = self._window_scores(self._feature_map(g), pooled)
            if best is None:
                continue
            for (i, j), s in np.ndenumerate(best):
                if (j * stride_px + self.input_px) / f <= image.width + 1 and (i * stride_px + self.input_px) / f <= image.height + 1:
                    out.append((float(s), (j * stride_px / f, i * stride_px / f, side, side)))
        out.sort(key=lambda t: -self.place_rank(t))
        return out

    def silhouettes(self, bank, mesh) -> np.ndarray | None:
        """The templates' silhouette boxes [T, 4] (x, y, w, h in the render's pixels; NaN when empty), rendered
        once per bank and kept; None without a mesh."""
        if mesh is None:
            return None
        def make():
            rs = int(bank.meta.get("render_px", self.refiner.cfg.render_px))
            simple, out = mesh.simplified(), []
            for R in bank_rotations(bank):
                box = mask_to_bbox(self.refiner.renderer.render_grey(simple, R, self._bank_distance(bank), rs).mask)
                out.append(box if box is not None else (np.nan,) * 4)
            return np.asarray(out, dtype=np.float64)

        return self._per_bank(self._silhouettes, bank, make)

    def edge_templates(self, bank, mesh):
        """The shape's edge templates (:class:`pfs_cli.predict.edge_proposals.EdgeTemplates`) at the bank's
        viewpoints and the searched object sizes, built once per bank and kept; None without a mesh or when
        ``edge_proposals`` is 0."""
        if mesh is None or self.cfg.edge_proposals <= 0:
            return None
        from .edge_proposals import EdgeTemplates

        sides = geometric_steps(self.cfg.min_object_px, self.cfg.edge_max_object_px, self.cfg.scale_step)
        return self._per_bank(self._edges, bank, lambda: EdgeTemplates.build(
            self.refiner.renderer, mesh.simplified(), bank_rotations(bank), self._bank_distance(bank), sides))

    def _bank_distance(self, bank) -> float:
        """The camera distance (radii) the bank's templates were rendered at."""
        return float(bank.meta.get("distance_radii", self.refiner.cfg.distance_radii))

    @staticmethod
    def _per_bank(store: dict, bank, make):
        """``make()`` once per bank (by identity and features), kept in ``store`` (bounded: an evaluation's shapes)."""
        key = (id(bank), bank.meta.get("features_sha256"))
        if key not in store:
            if len(store) >= 64:
                store.clear()
            store[key] = make()
        return store[key]

    def edge_regions(self, image, bank, mesh) -> list[tuple]:
        """Square regions (the network's crop of each box) of the edge templates' best distinct matches."""
        edges = self.edge_templates(bank, mesh)
        if edges is None:
            return []
        found = edges.boxes(image, self.cfg.edge_proposals, self.cfg.edge_threshold_pct)
        return [fit_region(network_crop_box(b, self.refiner.crop_context), image.width, image.height) for b, _ in found]

    def locate(self, image, bank, mesh) -> Localisation:
        """Find the object of ``bank`` (a :class:`pfs_cli.embedding.TemplateBank` of ``mesh``, a loaded Mesh, or
        None: no silhouettes, so no template left out and square boxes) in a PIL image. A photo whose longer side
        is above ``max_photo_px`` is searched at that size, and the boxes are scaled back to the photo."""
        t0 = time.perf_counter()
        k = self.cfg.max_photo_px / max(image.width, image.height)
        if k >= 1:
            return self._locate(image, bank, mesh, t0)
        from PIL import Image

        small = image.convert("RGB").resize((max(1, round(image.width * k)), max(1, round(image.height * k))),
                                            Image.BILINEAR, reducing_gap=2.0)
        r = self._locate(small, bank, mesh, t0)
        up = lambda b: None if b is None else clip_box([v / k for v in b], image.width, image.height)  # noqa: E731
        r.bbox_xywh = up(r.bbox_xywh)
        r.region_xywh = None if r.region_xywh is None else tuple(v / k for v in r.region_xywh)
        r.candidates = [{**c, "bbox": [round(v, 1) for v in up(c["bbox"])]} for c in r.candidates]
        r.seconds = time.perf_counter() - t0
        return r

    def _locate(self, image, bank, mesh, t0) -> Localisation:
        import torch

        cfg = self.cfg
        feats = np.asarray(bank.features, dtype=np.float32)
        sil = self.silhouettes(bank, mesh)
        if sil is not None:  # thin (edge-on) and empty templates left out, unless that leaves none
            aspect = np.nan_to_num(np.minimum(sil[:, 2], sil[:, 3]) / np.maximum(sil[:, 2], sil[:, 3]), nan=0.0)
            keep = aspect >= cfg.min_template_aspect
            if keep.any():
                feats = np.where(keep[:, None], feats, 0.0).astype(np.float32)  # a zero row scores 0
        bank_t = torch.from_numpy(feats).T.contiguous()
        windows = self.propose(image, bank_t)
        kept = []
        for s, r in windows:  # non-maximum suppression
            if all(box_iou(r, k) <= cfg.nms_iou for _, k in kept):
                kept.append((s, r))
                if len(kept) >= cfg.proposals:
                    break
        if not kept:
            return Localisation(None, None, 0.0, False, "the photo is smaller than the smallest window", None,
                                windows=len(windows), seconds=time.perf_counter() - t0)
        edge = self.edge_regions(image, bank, mesh)
        regions = [r for _, r in kept] + edge
        scores, tmpl = self._crop_scores(image, regions, bank_t)
        n_crops = len(regions)
        places = [(float(scores[k]), regions[k], int(tmpl[k])) for k in range(len(regions))]
        places.sort(key=lambda t: -self.place_rank(t))
        moved = []
        for s, r, t in places[: cfg.refine_top]:
            (s, r, t), n = self._local_search(image, bank_t, s, r, t)
            n_crops += n
            moved.append((s, r, t))
        places = sorted(moved + places[cfg.refine_top :], key=lambda t: -self.place_rank(t))
        best_s, best_r, best_t = places[0]
        distinct = [p for p in places[1:] if box_iou(p[1], best_r) < cfg.distinct_iou]
        runner = distinct[0][0] if distinct else None
        rank_gap = None if not distinct else self.place_rank(places[0]) - self.place_rank(distinct[0])
        box, vp = self._object_box(bank, mesh, best_t, best_r, image.width, image.height)
        reported = [(best_s, best_r, best_t)]
        for p in distinct:
            if all(box_iou(p[1], q[1]) < cfg.distinct_iou for q in reported):
                reported.append(p)
        cands = [{"bbox": [round(v, 1) for v in (box if k == 0 else self._region_box(p[1], image.width, image.height))],
                  "score": round(p[0], 4)} for k, p in enumerate(reported[: cfg.candidates_reported])]
        reason = None
        if best_s < cfg.min_score:
            reason = f"no place looks like the mesh: best score {best_s:.3f} < {cfg.min_score}"
        elif rank_gap is not None and rank_gap < cfg.min_margin:
            best_rank = self.place_rank(places[0])
            close = sum(1 for p in distinct if best_rank - self.place_rank(p) < cfg.min_margin) + 1
            reason = (f"ambiguous: {close} places score within {cfg.min_margin} of the best "
                      f"({best_s:.3f} vs {runner:.3f})")
        return Localisation(box, best_r, best_s, reason is None, reason, runner, cands, vp, len(windows), len(edge),
                            n_crops, time.perf_counter() - t0)

    def _local_search(self, image, bank_t, score, region, tmpl):
        """Move a square region (centre and side) while its exact score rises; returns ((score, region, template),
        crops scored)."""
        cfg = self.cfg
        step, n = cfg.refine_step, 0
        for _ in range(cfg.refine_rounds):
            x, y, side, _ = region
            cx, cy = x + side / 2, y + side / 2
            d, k = step * side, 2 ** step
            moves = [(cx + d, cy, side), (cx - d, cy, side), (cx, cy + d, side), (cx, cy - d, side),
                     (cx, cy, side * k), (cx, cy, side / k)]
            cand = [fit_region((mx - ms / 2, my - ms / 2, ms, ms), image.width, image.height) for mx, my, ms in moves
                    if ms >= self.refiner.crop_context * cfg.min_object_px * 0.8]
            if not cand:  # (a photo smaller than the smallest object's region: its one window stays)
                break
            sc, tm = self._crop_scores(image, cand, bank_t)
            n += len(cand)
            ranks = [self.rank(v, c[2]) for v, c in zip(sc, cand)]
            j = int(np.argmax(ranks))
            if ranks[j] > self.rank(score, region[2]):
                score, region, tmpl = float(sc[j]), cand[j], int(tm[j])
            step /= 2
        if cfg.grow_tolerance > 0:
            x, y, side, _ = region
            cx, cy = x + side / 2, y + side / 2
            big = [fit_region((cx - side * k / 2, cy - side * k / 2, side * k, side * k), image.width, image.height)
                   for k in (2 ** 0.25, 2 ** 0.5)]
            sc, tm = self._crop_scores(image, big, bank_t)
            n += len(big)
            for j in (1, 0):
                if sc[j] >= score - cfg.grow_tolerance:
                    score, region, tmpl = max(score, float(sc[j])), big[j], int(tm[j])
                    break
        return (score, region, tmpl), n

    def _region_box(self, region, width: int, height: int) -> tuple:
        """The object box of a square region without a silhouette: the square of side region / context."""
        x, y, s, _ = region
        b = s / self.refiner.crop_context
        return clip_box((x + (s - b) / 2, y + (s - b) / 2, b, b), width, height)

    def _object_box(self, bank, mesh, template: int, region, width: int, height: int):
        """The winning template's silhouette box framed in ``region`` (the render's crop region mapped onto it),
        clipped to the photo; and the template's viewpoint."""
        A = len(bank.azimuths_deg)
        template_vp = {"azimuth": float(bank.azimuths_deg[template % A]),
                       "elevation": float(bank.elevations_deg[template // A])}
        boxes = self.silhouettes(bank, mesh)
        sil = None if boxes is None or np.isnan(boxes[template]).any() else tuple(boxes[template])
        if sil is None:  # (no mesh: an embedding whose mesh file is gone; or an empty render)
            return self._region_box(region, width, height), template_vp
        tx, ty, ts, _ = network_crop_box(sil, self.refiner.crop_context)
        x, y, s, _ = region
        k = s / ts
        box = (x + (sil[0] - tx) * k, y + (sil[1] - ty) * k, sil[2] * k, sil[3] * k)
        return clip_box(box, width, height), template_vp


DETECT_MODES = ("auto", "on", "off")  # auto: when there is neither a box nor an alpha; on: unless a box is given


def localise_inputs(estimator, inputs, shape, mode: str = "auto") -> None:
    """Find the object in the prepared images that need it (:data:`DETECT_MODES`), in place: their box becomes
    the found one (``bbox_source`` "detected") and ``localisation`` the :class:`Localisation`. A given box always
    wins; an alpha box wins in mode "auto". Weights without the refinement's match encoder cannot localise: an
    error in mode "on", the whole image in "auto"."""
    from ..errors import PfsError
    from .refine import can_refine

    if mode not in DETECT_MODES:
        raise PfsError(f"detect mode {mode!r}: use one of {', '.join(DETECT_MODES)}")
    todo = [x for x in inputs if mode != "off" and (x.bbox_source == "full-image"
                                                    or (mode == "on" and x.bbox_source == "alpha"))]
    if not todo:
        return
    p = estimator.predictor
    if not can_refine(p.config):
        if mode == "on":
            raise PfsError(f"--detect: the weights {p.weights_id.get('name')} have no match encoder to find the object "
                           "with; pass --bbox")
        return
    mesh = estimator.mesh_of(shape)
    emb = shape.embedding
    if mesh is None and emb.templates is None:
        raise PfsError(f"{shape.source}: the embedding's mesh is gone or changed and it holds no template bank, so the "
                       "object cannot be found; pass the mesh itself, or --bbox")
    bank = bank_for_localising(p, emb, mesh) if mesh is not None else emb.templates
    loc = getattr(estimator, "localiser", None)  # made once per estimator
    if loc is None:
        loc = estimator.localiser = Localiser(p.refiner)
    for x in todo:
        r = loc.locate(x.image, bank, mesh)
        if r.bbox_xywh is None:
            continue  # nothing to search (a tiny photo): the whole image, as without detection
        x.bbox_xywh, x.bbox_source, x.localisation = tuple(r.bbox_xywh), "detected", r


def add_to_record(rec: dict, loc: Localisation | None) -> dict:
    """The record's ``found`` and ``localisation`` fields (docs/OUTPUT.md) and its time; unchanged without one."""
    if loc is not None:
        rec["found"] = bool(loc.found)
        rec["localisation"] = loc.as_dict()
        if isinstance(rec.get("timing_ms"), dict):
            rec["timing_ms"]["localise"] = round(loc.seconds * 1000.0, 2)
    return rec


def localise_confidence(est, loc: Localisation | None, calibration) -> None:
    """An answer's ``confidence.overall`` in a found box, in place: the calibration's ``detected`` model weighs the
    localiser's score and margin in (:meth:`pfs_cli.predict.confidence.Calibration.localised`); unchanged without
    a found box or a calibration."""
    if loc is None or calibration is None or not est.confidence:
        return
    est.confidence = {**est.confidence, "overall": calibration.localised(
        est.confidence.get("overall"), est.confidence_features, loc.score, loc.margin)}


def bank_rotations(bank) -> list[np.ndarray]:
    """The bank's viewpoints (in-plane 0) as norm -> camera rotations, in the order of its templates (elevation
    major, azimuth minor)."""
    from ..pose import Viewpoint, viewpoint_to_rotation

    return [viewpoint_to_rotation(Viewpoint(float(a), float(e), 0.0)) for e in bank.elevations_deg
            for a in bank.azimuths_deg]


def geometric_steps(lo: float, hi: float, step: float) -> list[float]:
    """``lo, lo x step, lo x step^2, ...`` up to ``hi`` (within 0.1%)."""
    out, s = [], float(lo)
    while s <= hi * 1.001:
        out.append(s)
        s *= step
    return out


def fit_region(region, width: int, height: int) -> tuple:
    """A square region moved (and shrunk, if need be) to lie inside the image: a crop past the border is padded
    with black, which the templates' black background matches too well."""
    x, y, s, _ = (float(v) for v in region)
    s = min(s, float(width), float(height))
    return (min(max(0.0, x), width - s), min(max(0.0, y), height - s), s, s)


def clip_box(bbox_xywh, width: int, height: int, min_side: float = 2.0) -> tuple:
    """A box cut to the image (at least ``min_side`` px each way)."""
    x, y, w, h = (float(v) for v in bbox_xywh)
    x0, y0 = min(max(0.0, x), width - min_side), min(max(0.0, y), height - min_side)
    x1, y1 = max(min(float(width), x + w), x0 + min_side), max(min(float(height), y + h), y0 + min_side)
    return (x0, y0, x1 - x0, y1 - y0)


def bank_for_localising(predictor, embedding, mesh):
    """The template bank to localise with: the embedding's when it fits the predictor's refiner, else built
    now from ``mesh`` and kept on the embedding (also when refinement is off: :meth:`Predictor.templates_for`)."""
    return predictor.templates_for(embedding, mesh, even_unrefined=True)


def draw_box(image, bbox_xywh, colour=(255, 200, 0), width: int | None = None):
    """A copy of a PIL image with a box outline drawn (the overlay's detected box)."""
    from PIL import ImageDraw

    out = image.convert("RGB").copy()
    w = width or max(2, int(round(max(out.size) / 320)))
    x, y, bw, bh = (float(v) for v in bbox_xywh)
    ImageDraw.Draw(out).rectangle([x, y, x + bw, y + bh], outline=colour, width=w)
    return out
