"""Render-and-compare refinement: a mesh, a query crop and the network's belief -> a better viewpoint.

The network classifies each angle into 15-deg bins plus an offset; many of its answers land 10-40 deg
off, and some face the wrong way (the azimuth turned by about 180 deg). Refinement compares the query
crop with grey renders of the mesh, each framed as the network's crop frames the object
(``camera.network_crop_box`` of the render's box) and scored by the cosine of their unit features: the
fine-tuned comparator's when the weights ship one (:class:`pfs_cli.model.encoders.MatchComparator`, the
default's do), else the network's match encoder's (grey input, so textures and colours count little).

The default (``search: bank``, session 19): the renders are made once per shape, over a grid of
viewpoints, and kept as features in the shape embedding (the **template bank**,
:mod:`pfs_cli.predict.templates`); per photo, the **global search** turns the query through a window of
in-plane angles, scores every template in one matrix product, adds ``search_belief_weight`` x the network's
smooth log belief, and takes the best cell, its angles refined below the grid step. Two renders score the
answer and the network's own viewpoint for the record. ``polish_after_search`` adds a rendered **polish**.

The earlier search (``search: climb``, sessions 8-17, kept to compare): a greedy climb of the match score
from three **starts** (the network's viewpoint, its azimuth flip, its best distinct alternative), moving
by small rotations about the camera's axes, the **choice** of the best result by score + ``prior_weight``
x log belief, then the comparator's polish. It renders the mesh about 380 times per photo.

Glossary of refinement: **refinement** is the whole render-and-compare step after the network; the
**template bank** is the per-shape renders kept as features; the **search** is the global search over
them (``bank``) or the greedy **climb** from each **start** (``climb``); the **polish** is a finer
climb of the comparator's score (plus ``polish_prior_weight`` x the smooth belief) with renders.

Renders are grey, shaded from a depth-only pass like the views (several times faster than lit renders
on llvmpipe), of the mesh's simplified copy (:meth:`pfs_cli.mesh.Mesh.simplified`). Measured in
benchmarks/trials.md (sessions 8-19) and benchmarks/accuracy.md.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..camera import Intrinsics, depth_from_box, mask_to_bbox, network_crop_box
from ..pose import (Viewpoint, angle_to_rotation_x, angle_to_rotation_y, angle_to_rotation_z, geodesic_error_deg,
                   rotation_to_viewpoint, viewpoint_to_rotation)


ALTERNATIVES_CONSIDERED = 8  # how many of the network's top viewpoints the callers decode for the starts


@dataclass(frozen=True)
class RefineConfig:
    """The search. Defaults measured on the validation set (benchmarks/trials.md, session 8)."""

    # Rotation step sizes, coarse to fine (deg). The first step tries all 26 neighbours on the 3 x 3 x 3
    # grid of rotations about the camera's x, y and z axes; the finer steps try the 6 single-axis moves.
    steps_deg: tuple[float, ...] = (10.0, 5.0, 2.5, 1.25)
    moves_per_step: int = 5  # at most this many accepted moves at each step size
    flip_start: bool = True  # also start from the viewpoint turned 180 deg in azimuth
    # also start from this many of the network's next-best viewpoints (its top-k alternatives), each at
    # least ``alternative_min_sep_deg`` away from every start before it
    alternative_starts: int = 1
    alternative_min_sep_deg: float = 25.0
    # The winner maximises score + prior_weight * log p, where p is the network's probability of the
    # result's bins (its belief): without it the flip start wins too often where the render scores
    # nearly tie (session 9, benchmarks/trials.md). 0 = the scores alone.
    prior_weight: float = 0.015
    render_px: int = 128  # side of the square render before cropping
    # With a fine-tuned comparator (pfs_cli.model.encoders.MatchComparator, named in the weights'
    # manifest): "search" scores the whole search with it; "polish" searches with the network's match
    # features and then climbs the comparator's score from the chosen result at ``polish_steps_deg``.
    comparator_use: str = "polish"
    polish_steps_deg: tuple[float, ...] = (5.0, 2.5, 1.25)
    # The polish climbs the comparator's score + polish_prior_weight * the network's smooth log belief
    # (DecodedViewpoints.log_belief: its bin probabilities interpolated between bin centres), which keeps
    # the climb from drifting into the comparator's noise (session 17, benchmarks/trials.md). 0 = the
    # comparator's score alone.
    polish_prior_weight: float = 0.1
    # Camera distance in bounding-sphere radii when it cannot be told from intrinsics and the box
    # (the middle of the training caches' 2.2-5); the embedding's template bank is rendered at it.
    distance_radii: float = 3.5
    # The camera distances (radii) of the template banks: a photo whose distance is told by intrinsics and its
    # box is searched in the bank nearest it (in log distance; :meth:`RefineConfig.bank_distance`), made when
    # first needed, so that the templates' perspective is the photo's. distance_radii is always one of them.
    # On the validation find set (objects at 6-29 radii) {3.5, 7, 14} against 3.5 alone: Acc_pi/6 77.3 -> 81.5,
    # median 11.6 -> 9.9 deg, ADD 48.6 -> 56.0; a finer grid (3.5-28, 2^0.5 apart) 80.6 / 9.7 / 58.3, with 28
    # 81.5 / 9.9 / 54.2 (benchmarks/trials.md, session 25).
    bank_distances_radii: tuple[float, ...] = (7.0, 14.0)
    # The template bank (pfs_cli.predict.templates), made once per shape: the azimuth ring's step and the
    # elevations of its rings; the query is turned through in-plane angles ``search_inplane_step_deg`` apart.
    bank_azimuth_step_deg: float = 15.0
    bank_elevations_deg: tuple[float, ...] = (-30.0, -15.0, 0.0, 15.0, 30.0, 45.0, 60.0, 75.0)
    search_inplane_step_deg: float = 15.0
    # how many of those turns the search scores: the window of the ring around the peak of the network's
    # in-plane belief (13: +-90 deg); 0 = all. The network was trained on small in-plane angles and its belief
    # peaks near 0 even for a photo turned 60-90 deg (a quarter of LM-O's instances are beyond 40 deg); on the
    # validation find set with handheld poses (findset-val-hh) 7 turns (+-45) gave 72.7% Acc_pi/6 (31.7% beyond
    # 60 deg), 13 turns 78.2% (58.5%), 11 the same Acc, all 24 the same as 13; on the level validation find set
    # 7, 13 and 24 give the same answers (benchmarks/trials.md, sessions 19 and 26).
    search_inplane_turns: int = 13
    # The global search ranks cells by template score + search_belief_weight x the network's smooth log
    # belief, keeps ``polish_candidates`` cells at least ``candidate_min_sep_deg`` apart and polishes each
    # (0.02: the middle of the plateau 0.015-0.025 on valset-w, session 19, benchmarks/trials.md).
    search_belief_weight: float = 0.02
    polish_candidates: int = 1
    candidate_min_sep_deg: float = 25.0
    # Polish the search's best ``polish_candidates`` by renders (the comparator's climb at polish_steps_deg)?
    # Off: the search's answer as it is (two renders, to score it and the network's answer). On valset-w the
    # polish of the best candidate gained 1 of 216 samples (87.5% / 9.4 deg against 87.0% / 9.4) for about 60
    # renders a photo, so it is off (session 19, benchmarks/trials.md).
    polish_after_search: bool = False
    # "bank": the global search over the template bank, then the polish of its candidates; "climb": the
    # greedy climbs from the network's starts (sessions 8-17), kept to compare.
    search: str = "bank"

    def __post_init__(self):
        if not self.steps_deg or any(not s > 0 for s in self.steps_deg):
            raise ValueError(f"steps_deg must be positive, got {self.steps_deg}")
        if self.moves_per_step < 1 or self.render_px < 32 or not self.distance_radii > 1.0:
            raise ValueError("moves_per_step >= 1, render_px >= 32 and distance_radii > 1 are needed")
        if any(not d > 1.0 for d in self.bank_distances_radii):
            raise ValueError(f"bank_distances_radii must be > 1, got {self.bank_distances_radii}")
        if self.comparator_use not in ("search", "polish"):
            raise ValueError(f"comparator_use must be 'search' or 'polish', got {self.comparator_use!r}")
        if self.alternative_starts < 0 or self.prior_weight < 0 or self.polish_prior_weight < 0:
            raise ValueError("alternative_starts, prior_weight and polish_prior_weight must be >= 0")
        if self.search not in ("bank", "climb"):
            raise ValueError(f"search must be 'bank' or 'climb', got {self.search!r}")
        if not 0 < self.bank_azimuth_step_deg <= 90 or not 0 < self.search_inplane_step_deg <= 90:
            raise ValueError("bank_azimuth_step_deg and search_inplane_step_deg must be in (0, 90]")
        if not self.bank_elevations_deg or any(not -90 <= e <= 90 for e in self.bank_elevations_deg):
            raise ValueError(f"bank_elevations_deg must be in [-90, 90], got {self.bank_elevations_deg}")
        if self.polish_candidates < 1 or self.search_belief_weight < 0 or self.search_inplane_turns < 0:
            raise ValueError("polish_candidates >= 1, search_belief_weight >= 0 and search_inplane_turns >= 0 are needed")

    def bank_distance(self, distance: float | None) -> float:
        """The camera distance (radii) of the bank to search a photo at ``distance`` in: the nearest of
        ``distance_radii`` and ``bank_distances_radii`` in log distance (``distance_radii`` when None)."""
        if distance is None:
            return float(self.distance_radii)
        grid = sorted({float(self.distance_radii), *(float(d) for d in self.bank_distances_radii)})
        return min(grid, key=lambda g: abs(math.log(float(distance) / g)))

    @classmethod
    def from_dict(cls, d: dict | None, source: str = "refine settings") -> "RefineConfig":
        """The defaults with ``d``'s fields replaced (a weights manifest's ``"refine"`` object); lists become
        tuples. An unknown field or a bad value is one :class:`~pfs_cli.errors.PfsError` line naming ``source``."""
        import dataclasses

        from ..errors import PfsError

        if not d:
            return cls()
        if not isinstance(d, dict):
            raise PfsError(f"{source}: 'refine' must be an object of RefineConfig fields, got {type(d).__name__}")
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise PfsError(f"{source}: unknown refine setting(s) {', '.join(unknown)}; known: {', '.join(sorted(names))}")
        vals = {k: tuple(v) if isinstance(v, list) else v for k, v in d.items()}
        try:
            return cls(**vals)
        except (TypeError, ValueError) as e:
            raise PfsError(f"{source}: bad refine settings ({e})") from None


@dataclass
class RefineResult:
    viewpoint: Viewpoint  # the refined viewpoint (allocentric, pfs-v1)
    score: float  # cosine of its render with the query (match features)
    start: str  # which start it climbed from: "network", "azimuth flip" or "alternative"
    start_score: float  # the score of the network's viewpoint itself (the comparator's after a polish)
    renders: int  # renders spent
    log_prior: float = 0.0  # the network's log probability of the result's bins (0 without a prior)
    # what scored: "match features" (the network's), "comparator" (the whole search) or
    # "match features + comparator polish" (``score`` is then the comparator's)
    scorer: str = "match features"
    search: dict | None = None  # what the template search found (templates.SearchResult.as_dict), or None


def can_refine(config) -> bool:
    """Refinement needs the spatial match encoder (``match_encoder: effnet_lite0``)."""
    return getattr(config, "match_encoder", None) == "effnet_lite0"


# One step about the camera's x, y and z axes, by an angle in degrees. About y the step turns x
# towards z (a right-handed turn by minus the angle), as the search was measured with: the moves
# come in +- pairs, so the sign only sets the order in which they are tried.
_CAMERA_AXIS_TURNS = (angle_to_rotation_x, lambda angle_deg: angle_to_rotation_y(-angle_deg), angle_to_rotation_z)
_GRID_MOVES = [(i, j, k) for i in (-1, 0, 1) for j in (-1, 0, 1) for k in (-1, 0, 1) if (i, j, k) != (0, 0, 0)]
_AXIS_MOVES = [(1, 0, 0), (-1, 0, 0), (0, 1, 0), (0, -1, 0), (0, 0, 1), (0, 0, -1)]


def move(R_norm2cam: np.ndarray, steps: tuple[int, int, int], step_deg: float) -> np.ndarray:
    """``R_norm2cam`` turned by ``steps * step_deg`` about the camera's x, y and z axes (in that order;
    the y turn is left-handed: :data:`_CAMERA_AXIS_TURNS`)."""
    D = np.eye(3)
    for axis, n in enumerate(steps):
        if n:
            D = _CAMERA_AXIS_TURNS[axis](n * step_deg) @ D
    return D @ R_norm2cam


def quotient_moves(quotient, R_norm2cam: np.ndarray, candidates: list, step_deg: float) -> list:
    """The climb's ``candidates`` (rotations one ``step_deg`` move from ``R_norm2cam``) that move the
    picture, up to the shape's symmetry ``quotient`` (:class:`pfs_cli.predict.symmetric.Quotient`): a move
    whose class lies within half a step of the current one goes (mostly) along a continuous symmetry, and
    one within half a step of an earlier kept move's class shows the same picture; neither is rendered.
    For a discrete symmetry no small move is dropped (its members are far apart)."""
    tol = 0.5 * float(step_deg)
    cands = np.stack(candidates)
    keep = np.flatnonzero(quotient.distances_deg(R_norm2cam, cands) >= tol)
    out = []
    for i in keep:
        if not out or (quotient.distances_deg(cands[i], np.stack(out)) >= tol).all():
            out.append(cands[i])
    return out


def flipped(vp: Viewpoint) -> Viewpoint:
    """The viewpoint turned 180 deg in azimuth: the front/back confusion."""
    return Viewpoint(vp.azimuth_deg + 180.0, vp.elevation_deg, vp.inplane_deg)


def distance_from_box(bbox_xywh, intrinsics: Intrinsics | None, default: float) -> float:
    """The refinement's camera distance in radii: :func:`pfs_cli.camera.depth_from_box` (the unit
    bounding sphere spans the box's longer side; an over-estimate by the share of the sphere the object
    does not fill, harmless for the perspective) clipped to [1.5, 200], or ``default`` without intrinsics."""
    if intrinsics is None:
        return float(default)
    return float(np.clip(depth_from_box(bbox_xywh, intrinsics), 1.5, 200.0))


class Refiner:
    """Scores renders of a mesh against a query crop with a PoseNet's match encoder."""

    def __init__(self, model, renderer, config: RefineConfig | None = None, device: str = "cpu",
                 autocast=None, comparator=None, comparator_sha256: str | None = None):
        if not can_refine(model.config):
            raise ValueError("refinement needs a model with match_encoder 'effnet_lite0'")
        self.model, self.renderer, self.device = model, renderer, device
        # a fine-tuned :class:`pfs_cli.model.encoders.MatchComparator` for the scores, or None: the
        # network's own match features
        self.comparator = comparator
        self.comparator_sha256 = comparator_sha256 if comparator is not None else None
        # what the template bank's features and the polish score with
        self.scorer_name = "comparator" if comparator is not None else "match features"
        self.cfg = config or RefineConfig()
        self.crop_context = float(model.config.crop_context)
        self.crop_px = int(model.config.image_size_px)
        self._autocast = autocast

    def render_crops(self, mesh, rotations, distance: float):
        """Grey renders [N, 3, S, S] in [0, 1] of the norm mesh at the rotations (object on the optical
        axis at ``distance`` radii), each framed like the network's crop of the object's box."""
        import torch
        from PIL import Image

        from ..images import resize_and_pad

        rs = self.cfg.render_px
        mesh = mesh.simplified()  # at most RENDER_MAX_FACES faces: the render's cost does not grow with the mesh
        out = []
        for R in rotations:
            res = self.renderer.render_grey(mesh, R, distance, rs)
            box = mask_to_bbox(res.mask) or (rs / 4, rs / 4, rs / 2, rs / 2)
            out.append(np.asarray(resize_and_pad(Image.fromarray(res.color), network_crop_box(box, self.crop_context),
                                                 self.crop_px)))
        return torch.from_numpy(np.stack(out)).permute(0, 3, 1, 2).float().div_(255.0)

    def features(self, images, comparator: bool | None = None):
        """Unit-length match features [N, D] of crops [N, 3, S, S] in [0, 1]: the comparator's when there
        is one (``comparator`` None or True), else the network's match encoder's."""
        import contextlib

        import torch

        ctx = self._autocast() if self._autocast is not None else contextlib.nullcontext()
        with torch.inference_mode(), ctx:
            if self.comparator is not None and comparator is not False:
                return self.comparator(self.model.match_encoder, images.to(self.device)).float().cpu()
            f = self.model.match_encoder(images.to(self.device)).float()
        return torch.nn.functional.normalize(f, dim=1).cpu()

    def starts(self, start: Viewpoint, alternatives=()) -> list[tuple[str, Viewpoint]]:
        """The search's starts: the network's viewpoint, its azimuth flip, then the first
        ``alternative_starts`` of ``alternatives`` (best first) that lie far enough from all before."""
        out = [("network", start)] + ([("azimuth flip", flipped(start))] if self.cfg.flip_start else [])
        rots = [viewpoint_to_rotation(v) for _, v in out]
        n_alt = 0
        for alt in alternatives:
            if n_alt >= self.cfg.alternative_starts:
                break
            Ra = viewpoint_to_rotation(alt)
            if all(geodesic_error_deg(Ra, R) > self.cfg.alternative_min_sep_deg for R in rots):
                out.append(("alternative", alt))
                rots.append(Ra)
                n_alt += 1
        return out

    def refine_decoded(self, mesh, query, dec, j: int, distance: float | None = None) -> RefineResult:
        """Refine sample ``j`` of a decoded batch (:class:`pfs_cli.model.decode.DecodedViewpoints`, decoded
        with ``top_k >= ALTERNATIVES_CONSIDERED``): its viewpoint, its alternatives and its bin beliefs."""
        return self.refine(mesh, query, dec.viewpoint(j), distance, alternatives=dec.alternatives(j),
                           log_prior=lambda v: dec.log_prior(j, v), log_belief=lambda v: dec.log_belief(j, v))

    def build_bank(self, mesh, symmetry: dict | None = None, distance: float | None = None):
        """The template bank of ``mesh`` at this config's grid (:func:`pfs_cli.predict.templates.build_bank`),
        one render per class of the shape's ``symmetry`` (an embedding's meta ``"symmetry"``, or None), rendered
        at ``distance`` radii (None: the config's ``distance_radii``)."""
        from .symmetric import Quotient
        from .templates import build_bank

        quotient = Quotient.of(symmetry, mesh.R_orig2canon) if symmetry else None
        return build_bank(self, mesh, self.cfg.bank_azimuth_step_deg, self.cfg.bank_elevations_deg,
                          quotient=quotient, symmetry=symmetry, distance=distance)

    def refine_with_bank(self, mesh, query, bank, dec, j: int, distance: float | None = None) -> RefineResult:
        """Refine sample ``j`` of a decoded batch by the global search over ``bank`` (its template bank): the
        query turned through the window of in-plane angles around the network's belief, scored against every
        template, the best cell's angles refined below the grid. With ``polish_after_search``, the search's best
        ``polish_candidates`` are then polished (climbs of the score + polish_prior_weight x the network's smooth
        belief at ``polish_steps_deg``) and the best polished one wins. The query crop ``query`` [3, S, S] is in
        [0, 1]."""
        from .templates import rotate_crops, search_bank

        cfg = self.cfg
        distance = float(distance or cfg.distance_radii)
        n_in = max(1, int(round(360.0 / cfg.search_inplane_step_deg)))
        step = 360.0 / n_in
        ring = np.array([((k * step) + 180.0) % 360.0 - 180.0 for k in range(n_in)])
        probs = [p[j] for p in dec.bin_probs] if dec.bin_probs else None
        inplane = ring
        if probs is not None and 0 < cfg.search_inplane_turns < n_in:  # a window around the belief's peak
            from .templates import belief_terms

            peak = int(np.argmax(belief_terms(probs[2], "inplane", ring)))
            half = cfg.search_inplane_turns // 2
            inplane = ring[[(peak + d) % n_in for d in range(-half, cfg.search_inplane_turns - half)]]
        # the unturned query rides in the same comparator pass (the window's turn by 0 when it has one)
        zero = np.flatnonzero(np.abs(inplane) < 1e-9)
        turns = inplane if len(zero) else np.append(inplane, 0.0)
        f_turned = self.features(rotate_crops(query, -turns))
        q = f_turned[int(zero[0]) if len(zero) else len(inplane)]
        q_turned = f_turned[: len(inplane)].numpy()
        sr = search_bank(bank, q_turned, inplane, probs, cfg.search_belief_weight, cfg.polish_candidates,
                         cfg.candidate_min_sep_deg, step)
        renders = 0
        w = cfg.polish_prior_weight if dec.bin_probs else 0.0

        def score(rotations):
            nonlocal renders
            renders += len(rotations)
            return (self.features(self.render_crops(mesh, rotations, distance)) @ q).numpy()

        def belief(rotations):
            return np.array([dec.log_belief(j, rotation_to_viewpoint(x)) for x in rotations]) if w > 0 \
                else np.zeros(len(rotations))

        def total(rotations):
            return score(rotations) + w * belief(rotations)

        starts = [viewpoint_to_rotation(v) for v, _, _ in sr.candidates]
        network_R = viewpoint_to_rotation(dec.viewpoint(j))
        if not cfg.polish_after_search or not cfg.polish_steps_deg:  # the answer as found; two renders score it
            s_best, network_score = (float(x) for x in score([starts[0], network_R]))  # and the network's
            return RefineResult(sr.candidates[0][0], s_best, "search candidate 1", network_score, renders,
                                float(dec.log_prior(j, sr.candidates[0][0])), f"{self.scorer_name} (template search)",
                                search=sr.as_dict())
        first = total(starts + [network_R])
        network_score = float(first[-1] - w * belief([network_R])[0])
        best = None
        for n, (R, t) in enumerate(zip(starts, first[:-1])):
            if cfg.polish_steps_deg:
                R, t = self._climb(R, float(t), total, cfg.polish_steps_deg, grid_first=False, quotient=bank.quotient)
            if best is None or t > best[0]:
                best = (float(t), R, n)
        t, R, n = best
        s = t - w * float(belief([R])[0])
        return RefineResult(rotation_to_viewpoint(R), s, f"search candidate {n + 1}", network_score, renders,
                            float(dec.log_prior(j, rotation_to_viewpoint(R))), f"{self.scorer_name} (template search)",
                            search=sr.as_dict())

    def refine(self, mesh, query, start: Viewpoint, distance: float | None = None, alternatives=(),
               log_prior=None, log_belief=None) -> RefineResult:
        """Refine ``start`` for one query crop ``query`` [3, S, S] (float in [0, 1], the network's input).

        ``alternatives``: the network's next-best viewpoints, best first (more starts); ``log_prior``:
        a function viewpoint -> the network's log probability of it, weighed by ``prior_weight`` in
        choosing among the starts' results; ``log_belief``: its smooth counterpart, weighed by
        ``polish_prior_weight`` in the comparator's polish."""
        distance = float(distance or self.cfg.distance_radii)
        polish = self.comparator is not None and self.cfg.comparator_use == "polish"
        # the search's scorer: the comparator, unless it only polishes
        search_with_comparator = self.comparator is not None and not polish
        q = self.features(query[None].float(), search_with_comparator)[0]
        renders = 0

        def scorer(q, comparator):
            def score(rotations):
                nonlocal renders
                renders += len(rotations)
                return (self.features(self.render_crops(mesh, rotations, distance), comparator) @ q).numpy()
            return score

        def prior(vp):
            return float(log_prior(vp)) if log_prior is not None and self.cfg.prior_weight > 0 else 0.0

        score = scorer(q, search_with_comparator)
        starts = self.starts(start, alternatives)
        start_R = [viewpoint_to_rotation(v) for _, v in starts]
        start_scores = score(start_R)
        best = None
        for (kind, _), R, s in zip(starts, start_R, start_scores):
            cur_R, cur_s = self._climb(R, float(s), score, self.cfg.steps_deg, grid_first=True)
            lp = prior(rotation_to_viewpoint(cur_R))
            total = cur_s + self.cfg.prior_weight * lp
            if best is None or total > best[0]:
                best = (total, cur_R, cur_s, kind, lp)
        _, R, s, kind, lp = best
        network_score = float(start_scores[0])
        if polish:  # climb the comparator's score (+ the network's smooth belief) from the chosen result
            cscore = scorer(self.features(query[None].float(), True)[0], True)
            w = self.cfg.polish_prior_weight if log_belief is not None else 0.0

            def belief(rotations):
                return np.array([float(log_belief(rotation_to_viewpoint(x))) for x in rotations]) if w > 0 \
                    else np.zeros(len(rotations))

            def pscore(rotations):
                return cscore(rotations) + w * belief(rotations)

            s_R, network_score = (float(x) for x in cscore([R, start_R[0]]))  # both on the comparator's scale
            R, total = self._climb(R, s_R + w * float(belief([R])[0]), pscore, self.cfg.polish_steps_deg,
                                   grid_first=False)
            s = total - w * float(belief([R])[0])  # the comparator's score of the result
            lp = prior(rotation_to_viewpoint(R))
        used = "match features + comparator polish" if polish else "comparator" if search_with_comparator \
            else "match features"
        return RefineResult(rotation_to_viewpoint(R), s, kind, network_score, renders, lp, used)

    def _climb(self, R, s: float, score, steps_deg, grid_first: bool, quotient=None):
        """Greedy ascent of ``score`` from rotation ``R`` (score ``s``): at each step size at most
        ``moves_per_step`` accepted moves, the first size over the 26 grid moves if ``grid_first``. With the
        shape's symmetry ``quotient``, the climb moves in the quotient (:func:`quotient_moves`)."""
        for n, step in enumerate(steps_deg):
            moves = _GRID_MOVES if (n == 0 and grid_first) else _AXIS_MOVES
            for _ in range(self.cfg.moves_per_step):
                cands = [move(R, m, step) for m in moves]
                if quotient is not None:
                    cands = quotient_moves(quotient, R, cands, step)
                    if not cands:
                        break
                sc = score(cands)
                j = int(np.argmax(sc))
                if sc[j] <= s:
                    break
                R, s = cands[j], float(sc[j])
        return R, s
