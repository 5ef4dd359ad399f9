"""Head outputs -> viewpoints; the training loss; the original checkpoints' conventions.

Bins and offsets follow :mod:`pfs_cli.pose` (``angle_to_bin`` / ``bin_to_angle``):
for each angle the chosen bin is the argmax of the logits and its offset is
``tanh(offsets[bin])`` in [-1, 1] of half a bin. Confidence of an angle = the
softmax probability of its chosen bin. Alternatives = the best joint bin
combinations, scored by the product of the three per-angle probabilities.

StarMap convention (converted original checkpoints, ``angle_convention='starmap'``)
-----------------------------------------------------------------------------------
The original network decodes ``value = (bin + tanh(offset) / 2 + 0.5) * 15`` in
[0, 360) / [0, 180) / [0, 360) and reports azimuth = value, elevation = value - 90,
in-plane = value - 180. That is exactly ``pose.bin_to_angle`` (whose ranges start
at 0 / -90 / -180), so raw decoding is shared. Their rotation is StarMap's (and
Pascal3D's) ``R_gl = Rz(inp) Rx(ele - 90 deg) Rz(-azi)`` in an OpenGL camera
(x right, y up, z backward) with the Pascal3D camera centre ``(d cos e sin a,
-d cos e cos a, d sin e)``. Flipping it to OpenCV (``diag(1, -1, -1) @ R_gl``)
gives exactly ``pose.viewpoint_to_rotation(Viewpoint(azi, ele, inp))``
(checked in tests/test_model.py), so :func:`starmap_to_pfs_deg` is the identity
up to range normalisation. UNVERIFIED without a real checkpoint: that the
authors' object frame (the annotations' CAD frame) is pfs' canonical frame
(+Z up, front facing -Y) for meshes loaded with ``--up y``, and that their
in-plane label has Pascal3D's sign.

The authors' views were rendered in Blender with the camera at
``(r cos e sin a, r cos e cos a, r sin e)`` in Blender's Z-up frame; Blender's
default import of a Y-up OBJ is pfs' ``--up y`` rotation, so their view at
Blender azimuth ``a`` is pfs azimuth ``180 - a`` (:func:`blender_view_to_pfs_deg`;
derived from the authors' code as docs/WEIGHTS.md describes it, UNVERIFIED against the Blender script).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from pfs_cli.pose import ANGLE_NAMES, ANGLE_RANGES, BIN_SIZE_DEG, Viewpoint, angle_to_bin, bin_to_angle, wrap_deg


# -- conventions of the original checkpoints ---------------------------------------------------

def starmap_to_pfs_deg(azimuth_deg, elevation_deg, inplane_deg):
    """StarMap/Pascal3D angles (degrees, arrays) -> pfs-v1 angles (see the module docstring).

    Identity on the angles, normalised to pfs ranges: azimuth [0, 360), elevation
    [-90, 90], in-plane [-180, 180).
    """
    a = wrap_deg(azimuth_deg, 0.0) % 360.0
    e = np.clip(np.asarray(elevation_deg, dtype=np.float64), -90.0, 90.0)
    i = wrap_deg(inplane_deg, -180.0)
    i = np.where(i >= 180.0, i - 360.0, i)
    return a, e, i


def blender_view_to_pfs_deg(azimuth_deg, elevation_deg):
    """Camera angles of the authors' Blender views -> the pfs-v1 viewpoint of the same camera.

    Blender camera at ``(cos e sin a, cos e cos a, sin e)`` = pfs ``C(180 - a, e)``.
    """
    return (180.0 - np.asarray(azimuth_deg, dtype=np.float64)) % 360.0, np.asarray(elevation_deg, dtype=np.float64)


# -- decoding ----------------------------------------------------------------------------------

@dataclass(frozen=True)
class DecodedViewpoints:
    """Decoded viewpoints of a batch; columns in ``ANGLE_NAMES`` order (azimuth, elevation, inplane).

    All arrays are numpy, degrees in the pfs-v1 convention.
    """

    angles_deg: np.ndarray  # [B, 3] best viewpoint
    bins: np.ndarray  # [B, 3] int64 chosen bins
    offsets: np.ndarray  # [B, 3] tanh offsets of the chosen bins, in [-1, 1]
    confidence: np.ndarray  # [B, 3] softmax probability of the chosen bin, per angle
    topk_angles_deg: np.ndarray  # [B, K, 3] alternatives, best first (row 0 = the best viewpoint)
    topk_scores: np.ndarray  # [B, K] joint probability (product over the three angles), descending
    # per angle, the softmax probabilities of its bins [B, n_bins] (the network's belief; refinement's prior)
    bin_probs: tuple[np.ndarray, ...] = ()

    def __len__(self) -> int:
        return int(self.angles_deg.shape[0])

    def viewpoint(self, i: int) -> Viewpoint:
        return Viewpoint(*(float(v) for v in self.angles_deg[i]))

    def alternatives(self, i: int) -> list[Viewpoint]:
        """Sample ``i``'s alternatives after the best viewpoint, best first."""
        return [Viewpoint(*(float(v) for v in a)) for a in self.topk_angles_deg[i][1:]]

    def log_prior(self, i: int, vp: Viewpoint) -> float:
        """log of the network's joint probability of the bins that hold ``vp`` (sample ``i``): the sum over
        the three angles of the log softmax probability of the angle's bin (15-deg bins, so a coarse,
        piecewise-constant belief)."""
        if not self.bin_probs:
            return 0.0
        bin_size = 360.0 / self.bin_probs[0].shape[1]  # the azimuth bins span 360 deg
        return float(sum(math.log(max(float(p[i, int(angle_to_bin(name, v, bin_size)[0])]), 1e-6))
                         for name, p, v in zip(ANGLE_NAMES, self.bin_probs, (vp.azimuth_deg, vp.elevation_deg, vp.inplane_deg))))

    def log_belief(self, i: int, vp: Viewpoint) -> float:
        """A smooth :meth:`log_prior`: per angle, the bin probabilities of sample ``i`` interpolated linearly
        between bin centres (circularly for azimuth and in-plane, held at the ends for elevation), their
        logs summed over the three angles. Equal to :meth:`log_prior` at the bin centres."""
        if not self.bin_probs:
            return 0.0
        total = 0.0
        for name, p, v in zip(ANGLE_NAMES, self.bin_probs, (vp.azimuth_deg, vp.elevation_deg, vp.inplane_deg)):
            row = p[i]
            nb = row.shape[0]
            low, span, periodic = ANGLE_RANGES[name]
            rel = (float(v) - low) % span if periodic else min(max(float(v) - low, 0.0), span)
            pos = rel / (span / nb) - 0.5  # in bin units, 0 = the centre of bin 0
            b0 = math.floor(pos)
            t = pos - b0
            if periodic:
                lo, hi = b0 % nb, (b0 + 1) % nb
            else:
                lo, hi = min(max(b0, 0), nb - 1), min(max(b0 + 1, 0), nb - 1)
            total += math.log(max((1.0 - t) * float(row[lo]) + t * float(row[hi]), 1e-6))
        return total

    def record(self, i: int) -> dict:
        """JSON-ready result of sample ``i``: viewpoint, per-angle confidence, alternatives."""
        return {
            "viewpoint": self.viewpoint(i).as_dict(),
            "confidence": {name: float(c) for name, c in zip(ANGLE_NAMES, self.confidence[i])},
            "alternatives": [
                {"viewpoint": Viewpoint(*(float(v) for v in angles)).as_dict(), "score": float(score)}
                for angles, score in zip(self.topk_angles_deg[i], self.topk_scores[i])
            ],
        }


def decode_viewpoints(outputs: dict[str, Tensor], config=None, top_k: int = 5) -> DecodedViewpoints:
    """Head outputs of :class:`PoseNet` (``{angle}_logits`` / ``{angle}_offsets``, [B, n_bins]) -> viewpoints.

    ``config`` (a ModelConfig) supplies ``bin_size_deg`` and ``angle_convention``;
    None means 15 deg and 'pfs-v1'. ``top_k``: number of alternatives (at least 1).
    """
    bin_size = float(config.bin_size_deg) if config is not None else BIN_SIZE_DEG
    convention = config.angle_convention if config is not None else "pfs-v1"
    top_k = max(1, int(top_k))
    probs, offsets = [], []
    for angle in ANGLE_NAMES:
        probs.append(torch.softmax(outputs[f"{angle}_logits"].detach().float(), dim=1))
        offsets.append(torch.tanh(outputs[f"{angle}_offsets"].detach().float()))

    conf, best = zip(*(p.max(dim=1) for p in probs))
    best_bins = torch.stack(best, dim=1)  # [B, 3]
    best_off = torch.stack([o.gather(1, b[:, None])[:, 0] for o, b in zip(offsets, best)], dim=1)

    # Top bins per angle, then the best joint combinations among them.
    tops = [p.topk(min(top_k, p.shape[1]), dim=1) for p in probs]
    (pa, ia), (pe, ie), (pi, ii) = tops
    joint = pa[:, :, None, None] * pe[:, None, :, None] * pi[:, None, None, :]  # [B, ma, me, mi]
    m_e, m_i = pe.shape[1], pi.shape[1]
    k = min(top_k, joint[0].numel())
    scores, flat = joint.flatten(1).topk(k, dim=1)
    sel = [flat // (m_e * m_i), (flat // m_i) % m_e, flat % m_i]  # [B, K] index into each angle's tops
    topk_bins = torch.stack([idx.gather(1, s) for idx, s in zip((ia, ie, ii), sel)], dim=2)  # [B, K, 3]
    topk_off = torch.stack([o.gather(1, topk_bins[:, :, j]) for j, o in enumerate(offsets)], dim=2)

    angles = _bins_to_angles_deg(best_bins.cpu().numpy(), best_off.cpu().numpy(), bin_size, convention)
    topk_angles = _bins_to_angles_deg(topk_bins.cpu().numpy(), topk_off.cpu().numpy(), bin_size, convention)
    return DecodedViewpoints(
        angles_deg=angles,
        bins=best_bins.cpu().numpy().astype(np.int64),
        offsets=best_off.cpu().numpy().astype(np.float64),
        confidence=torch.stack(conf, dim=1).cpu().numpy().astype(np.float64),
        topk_angles_deg=topk_angles,
        topk_scores=scores.cpu().numpy().astype(np.float64),
        bin_probs=tuple(p.cpu().numpy().astype(np.float64) for p in probs),
    )


def _bins_to_angles_deg(bins: np.ndarray, offsets: np.ndarray, bin_size: float, convention: str) -> np.ndarray:
    """[..., 3] bins and offsets -> [..., 3] angles in degrees (pfs-v1), via pose.bin_to_angle."""
    cols = [bin_to_angle(name, bins[..., j], offsets[..., j], bin_size) for j, name in enumerate(ANGLE_NAMES)]
    if convention == "starmap":
        cols = list(starmap_to_pfs_deg(*cols))
    elif convention != "pfs-v1":
        raise ValueError(f"unknown angle convention {convention!r}")
    return np.stack(cols, axis=-1).astype(np.float64)


# -- training targets and loss -----------------------------------------------------------------

def targets_from_angles(azimuth_deg, elevation_deg, inplane_deg, bin_size_deg: float = BIN_SIZE_DEG,
                        device: torch.device | str | None = None) -> dict[str, Tensor]:
    """Ground-truth angles (degrees, [B] arrays or tensors, pfs-v1) -> loss targets.

    Returns ``{angle}_bin`` (int64 [B]) and ``{angle}_offset`` (float32 [B], in [-1, 1]),
    computed with ``pose.angle_to_bin``.
    """
    targets: dict[str, Tensor] = {}
    for name, values in zip(ANGLE_NAMES, (azimuth_deg, elevation_deg, inplane_deg)):
        if isinstance(values, Tensor):
            values = values.detach().cpu().double().numpy()
        b, off = angle_to_bin(name, np.atleast_1d(np.asarray(values, dtype=np.float64)), bin_size_deg)
        targets[f"{name}_bin"] = torch.as_tensor(b, dtype=torch.int64, device=device)
        targets[f"{name}_offset"] = torch.as_tensor(off, dtype=torch.float32, device=device)
    return targets


def pose_loss(outputs: dict[str, Tensor], targets: dict[str, Tensor],
              huber_beta: float = 1.0) -> tuple[Tensor, dict[str, Tensor]]:
    """The paper's loss: sum over angles of CE(bins) + smooth L1(tanh(offset of the GT bin), GT offset).

    ``outputs`` from :class:`PoseNet`, ``targets`` from :func:`targets_from_angles`.
    Returns (scalar loss, detached parts ``{angle}_cls`` / ``{angle}_reg``), means over the batch.
    """
    total = None
    parts: dict[str, Tensor] = {}
    for name in ANGLE_NAMES:
        logits = outputs[f"{name}_logits"].float()
        gt_bin = targets[f"{name}_bin"].to(logits.device)
        gt_off = targets[f"{name}_offset"].to(logits.device, torch.float32)
        cls = F.cross_entropy(logits, gt_bin)
        pred_off = torch.tanh(outputs[f"{name}_offsets"].float().gather(1, gt_bin[:, None])[:, 0])
        reg = F.smooth_l1_loss(pred_off, gt_off, beta=huber_beta)
        parts[f"{name}_cls"], parts[f"{name}_reg"] = cls.detach(), reg.detach()
        total = cls + reg if total is None else total + cls + reg
    return total, parts


# -- test-time augmentation --------------------------------------------------------------------

def untransform_outputs(outputs: dict[str, Tensor], shift_deg: float, flip: bool, config=None) -> dict[str, Tensor]:
    """Head outputs for a transformed input -> outputs for the original one.

    The transformed input is the query (mirrored if ``flip``) with the views of the shape
    ``[S] Rz(shift) M`` (:func:`pfs_cli.views.select_views`), whose label is
    ``transform_label(angles, shift, flip)``: azimuth ``+-(a + shift)``, in-plane ``+-i``. So a
    mirror reverses the azimuth and in-plane bins (``b -> n - 1 - b``, offsets negated) and the
    shift rolls the azimuth bins back by ``shift / bin size`` (a multiple of the bin size).
    """
    size = float(config.bin_size_deg) if config is not None else BIN_SIZE_DEG
    k = shift_deg / size
    if abs(k - round(k)) > 1e-6:
        raise ValueError(f"shift {shift_deg} deg is not a multiple of the {size} deg bins")
    out = dict(outputs)
    for angle in ("azimuth", "inplane"):
        logits, offsets = outputs[f"{angle}_logits"], outputs[f"{angle}_offsets"]
        if flip:
            logits, offsets = logits.flip(1), -offsets.flip(1)
        if angle == "azimuth" and round(k):
            logits, offsets = logits.roll(-int(round(k)), 1), offsets.roll(-int(round(k)), 1)
        out[f"{angle}_logits"], out[f"{angle}_offsets"] = logits, offsets
    out.pop("match_logits", None)  # per-view scores do not map back bin by bin
    return out


def average_outputs(outputs: list[dict[str, Tensor]]) -> dict[str, Tensor]:
    """Mean of the bin probabilities and of the tanh offsets (as logits / raw offsets again)."""
    avg: dict[str, Tensor] = {}
    for angle in ANGLE_NAMES:
        p = torch.stack([torch.softmax(o[f"{angle}_logits"].float(), 1) for o in outputs]).mean(0)
        t = torch.stack([torch.tanh(o[f"{angle}_offsets"].float()) for o in outputs]).mean(0)
        avg[f"{angle}_logits"] = torch.log(p.clamp_min(1e-12))
        avg[f"{angle}_offsets"] = torch.atanh(t.clamp(-0.999999, 0.999999))
    return avg
