"""Render-and-compare refinement: a mesh, a query crop and starting viewpoints -> a better viewpoint.

The network classifies each angle into 15-deg bins plus an offset; many of its answers land 10-40 deg
off, and some face the wrong way (the azimuth turned by about 180 deg). Refinement renders the mesh at
candidate rotations around each starting viewpoint, frames each render as the network's crop frames
the object (``camera.network_crop_box`` of the render's box), and scores it by the cosine between the
match encoder's spatial features of the render and of the query crop: the features the network
already uses to compare the query with its views (:class:`pfs_cli.model.encoders.SpatialMatchEncoder`,
grey input, so textures and colours count little). A greedy search climbs from each start, moving by
small rotations about the camera's axes (no gimbal trouble near the poles); the highest score over all
starts wins. The starts are the network's viewpoint and the same viewpoint turned 180 deg in azimuth.

Renders are grey, shaded from a depth-only pass like the views (several times faster than lit renders
on llvmpipe). Measured in benchmarks/trials.md (session 8) and benchmarks/accuracy.md.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .camera import Intrinsics, mask_to_bbox, network_crop_box
from .pose import Viewpoint, rotation_to_viewpoint, viewpoint_to_rotation


@dataclass(frozen=True)
class RefineConfig:
    """The search. Defaults measured on the validation set (benchmarks/trials.md, session 8)."""

    # Rotation step sizes, coarse to fine (deg). The first step tries all 26 neighbours on the 3 x 3 x 3
    # grid of rotations about the camera's x, y and z axes; the finer steps try the 6 single-axis moves.
    steps_deg: tuple[float, ...] = (10.0, 5.0, 2.5, 1.25)
    moves_per_step: int = 5  # at most this many accepted moves at each step size
    flip_start: bool = True  # also start from the viewpoint turned 180 deg in azimuth
    render_px: int = 128  # side of the square render before cropping
    # Camera distance in bounding-sphere radii when it cannot be told from intrinsics and the box
    # (the middle of the training caches' 2.2-5).
    distance_radii: float = 3.5

    def __post_init__(self):
        if not self.steps_deg or any(not s > 0 for s in self.steps_deg):
            raise ValueError(f"steps_deg must be positive, got {self.steps_deg}")
        if self.moves_per_step < 1 or self.render_px < 32 or not self.distance_radii > 1.0:
            raise ValueError("moves_per_step >= 1, render_px >= 32 and distance_radii > 1 are needed")


@dataclass
class RefineResult:
    viewpoint: Viewpoint  # the refined viewpoint (allocentric, pfs-v1)
    score: float  # cosine of its render with the query (match features)
    start_index: int  # which start it climbed from (0: the network's viewpoint, 1: its azimuth flip)
    start_score: float  # the score of the network's viewpoint itself
    renders: int  # renders spent


def can_refine(config) -> bool:
    """Refinement needs the spatial match encoder (``match_encoder: effnet_lite0``)."""
    return getattr(config, "match_encoder", None) == "effnet_lite0"


def _axis_rotation(axis: int, angle_deg: float) -> np.ndarray:
    c, s = math.cos(math.radians(angle_deg)), math.sin(math.radians(angle_deg))
    i, j = [k for k in range(3) if k != axis]
    R = np.eye(3)
    R[i, i], R[i, j], R[j, i], R[j, j] = c, -s, s, c
    return R


_GRID_MOVES = [(i, j, k) for i in (-1, 0, 1) for j in (-1, 0, 1) for k in (-1, 0, 1) if (i, j, k) != (0, 0, 0)]
_AXIS_MOVES = [(1, 0, 0), (-1, 0, 0), (0, 1, 0), (0, -1, 0), (0, 0, 1), (0, 0, -1)]


def move(R_obj2cam: np.ndarray, steps: tuple[int, int, int], step_deg: float) -> np.ndarray:
    """``R_obj2cam`` turned by ``steps * step_deg`` about the camera's x, y and z axes (in that order)."""
    D = np.eye(3)
    for axis, n in enumerate(steps):
        if n:
            D = _axis_rotation(axis, n * step_deg) @ D
    return D @ R_obj2cam


def flipped(vp: Viewpoint) -> Viewpoint:
    """The viewpoint turned 180 deg in azimuth: the front/back confusion."""
    return Viewpoint(vp.azimuth_deg + 180.0, vp.elevation_deg, vp.inplane_deg)


def distance_from_box(bbox_xywh, intrinsics: Intrinsics | None, default: float) -> float:
    """The camera distance in radii at which the unit bounding sphere spans the box's longer side
    (an over-estimate by the share of the sphere the object does not fill: harmless for the
    perspective), or ``default`` without intrinsics."""
    if intrinsics is None:
        return float(default)
    side = max(float(bbox_xywh[2]), float(bbox_xywh[3]), 1.0)
    return float(np.clip(0.5 * (intrinsics.fx + intrinsics.fy) * 2.0 / side, 1.5, 200.0))


class Refiner:
    """Scores renders of a mesh against a query crop with a PoseNet's match encoder."""

    def __init__(self, model, renderer, config: RefineConfig | None = None, device: str = "cpu",
                 autocast=None):
        if not can_refine(model.config):
            raise ValueError("refinement needs a model with match_encoder 'effnet_lite0'")
        self.model, self.renderer, self.device = model, renderer, device
        self.cfg = config or RefineConfig()
        self.crop_context = float(model.config.crop_context)
        self.crop_px = int(model.config.image_size_px)
        self._autocast = autocast

    def render_crops(self, mesh, rotations, distance: float):
        """Grey renders [N, 3, S, S] in [0, 1] of the norm mesh at the rotations (object on the optical
        axis at ``distance`` radii), each framed like the network's crop of the object's box."""
        import torch
        from PIL import Image

        from .images import resize_and_pad

        rs = self.cfg.render_px
        out = []
        for R in rotations:
            res = self.renderer.render_grey(mesh, R, distance, rs)
            box = mask_to_bbox(res.mask) or (rs / 4, rs / 4, rs / 2, rs / 2)
            out.append(np.asarray(resize_and_pad(Image.fromarray(res.color), network_crop_box(box, self.crop_context),
                                                 self.crop_px)))
        return torch.from_numpy(np.stack(out)).permute(0, 3, 1, 2).float().div_(255.0)

    def features(self, images):
        """Unit-length match features [N, D] of crops [N, 3, S, S] in [0, 1]."""
        import contextlib

        import torch

        ctx = self._autocast() if self._autocast is not None else contextlib.nullcontext()
        with torch.inference_mode(), ctx:
            f = self.model.match_encoder(images.to(self.device)).float()
        return torch.nn.functional.normalize(f, dim=1).cpu()

    def refine(self, mesh, query, start: Viewpoint, distance: float | None = None) -> RefineResult:
        """Refine ``start`` for one query crop ``query`` [3, S, S] (float in [0, 1], the network's input)."""
        distance = float(distance or self.cfg.distance_radii)
        q = self.features(query[None].float())[0]
        renders = 0

        def score(rotations):
            nonlocal renders
            renders += len(rotations)
            return (self.features(self.render_crops(mesh, rotations, distance)) @ q).numpy()

        starts = [start] + ([flipped(start)] if self.cfg.flip_start else [])
        start_R = [viewpoint_to_rotation(v) for v in starts]
        start_scores = score(start_R)
        best = None
        for k, (R, s) in enumerate(zip(start_R, start_scores)):
            cur_R, cur_s = R, float(s)
            for n, step in enumerate(self.cfg.steps_deg):
                moves = _GRID_MOVES if n == 0 else _AXIS_MOVES
                for _ in range(self.cfg.moves_per_step):
                    cands = [move(cur_R, m, step) for m in moves]
                    sc = score(cands)
                    j = int(np.argmax(sc))
                    if sc[j] <= cur_s:
                        break
                    cur_R, cur_s = cands[j], float(sc[j])
            if best is None or cur_s > best[1]:
                best = (cur_R, cur_s, k)
        R, s, k = best
        return RefineResult(rotation_to_viewpoint(R), s, k, float(start_scores[0]), renders)
