"""Convert the authors' PoseFromShape checkpoints (MultiView, PointCloud) to pfs weights.

Facts used (docs/WEIGHTS.md, "Converting the authors' checkpoints"): a ``torch.save({'epoch', 'state_dict',
'optimizer'})`` file, possibly with ``module.`` key prefixes, whose state dict
names match :class:`pfs_cli.model.PoseNet` one to one (``img_encoder.*``,
``shape_encoder.render_encoder.*`` or ``shape_encoder.conv1..3/bn1..3``,
``compress.0/1/3/4/6/7``, ``fc_cls_*`` / ``fc_reg_*``). So conversion is: read
tensors only, strip ``module.``, infer the architecture from tensor shapes, load
strictly into a PoseNet, save in the pfs format with a manifest that records
the source and the input conventions the weights expect.
"""

from __future__ import annotations

import datetime as _dt
import os
from pathlib import Path
from typing import Any

from torch import Tensor

from pfs_cli.io import file_sha256
from pfs_cli.model.decode import blender_view_to_pfs_deg
from pfs_cli.model.posenet import PAPER_VIEW_AZIMUTHS_DEG, PAPER_VIEW_ELEVATIONS_DEG, ModelConfig, PoseNet
from pfs_cli.pose import ANGLE_NAMES, ANGLE_RANGES
from pfs_cli.weight_files import WeightsError, check_state_dict_matches, load_tensor_file
from pfs_cli.weights import save_weights

ORIGINAL_SIZE_PX = 224  # query and view side the authors trained with
ORIGINAL_N_VIEWS = 12
ORIGINAL_N_POINTS = 2500
# The authors' view order, as Blender camera angles (azimuth about Blender's Z, from +Y).
BLENDER_VIEW_AZIMUTHS_DEG = PAPER_VIEW_AZIMUTHS_DEG
BLENDER_VIEW_ELEVATIONS_DEG = PAPER_VIEW_ELEVATIONS_DEG
_UNUSED_INPUTS = {"mv": {"points"}, "pc": {"views"}, "none": {"views", "points"}}
_HEADS = {"azimuth": "azi", "elevation": "ele", "inplane": "inp"}

INPUT_CONVENTIONS = {
    "query": "RGB crop resize-and-padded (aspect kept, zero padding, centred) to 224x224, values in [0, 1], "
             "then ImageNet mean/std (applied inside PoseNet, query_norm='imagenet')",
    "views": "12 renders 224x224 in [0, 1], no mean/std (view_norm='none'); originally Blender 2.77, untextured "
             "mesh normalised to the unit sphere, two point lamps, camera at radius 2 (1.5 for Pascal3D) looking "
             "at the centroid, each view cropped to its box and resize-padded; order: elevation 0 at Blender "
             "azimuths 0, 60, ..., 300, then elevation 30; Blender camera (r cos e sin a, r cos e cos a, r sin e) "
             "in its Z-up frame = pfs azimuth 180 - a (model_config.view_azimuths_deg, unverified)",
    "points": "[B, 3, 2500] surface points of the mesh normalised to the unit sphere",
    "angles": "StarMap/Pascal3D convention (angle_convention='starmap'); mapped to pfs-v1 by "
              "pfs_cli.model.decode.starmap_to_pfs_deg (identity up to ranges; object frame unverified)",
}


class ConvertError(WeightsError):
    """An original checkpoint that cannot be converted; the message names the file and the fix."""


def read_original_checkpoint(path: str | os.PathLike) -> tuple[dict[str, Tensor], dict[str, Any]]:
    """Checkpoint file -> (state dict without ``module.`` prefixes, metadata such as the epoch).

    Accepts ``{'state_dict': ..., 'epoch': ..., 'optimizer': ...}`` or a bare state dict;
    loads with ``weights_only=True`` on the CPU. The optimizer state is ignored.
    """
    obj = load_tensor_file(path, map_location="cpu")
    meta: dict[str, Any] = {}
    if isinstance(obj, dict) and "state_dict" in obj:
        epoch = obj.get("epoch")
        if isinstance(epoch, int):
            meta["epoch"] = epoch
        obj = obj["state_dict"]
    if not isinstance(obj, dict) or not obj:
        raise ConvertError(f"{path}: no state dict inside (expected {{'state_dict': ...}} or a bare state dict); "
                           "pass an original PoseFromShape .pth checkpoint")
    state: dict[str, Tensor] = {}
    for key, value in obj.items():
        if not isinstance(value, Tensor):
            raise ConvertError(f"{path}: state dict entry {key!r} is a {type(value).__name__}, not a tensor; "
                               "pass an original PoseFromShape .pth checkpoint")
        name = str(key)
        while name.startswith("module."):
            name = name[len("module."):]
        state[name] = value
    return state, meta


def infer_original_config(state: dict[str, Tensor], where: str | os.PathLike = "checkpoint") -> ModelConfig:
    """Infer encoder kind, ResNet width, feature sizes, fusion dims and bins from tensor shapes."""

    def shape_of(key: str) -> tuple[int, ...]:
        if key not in state:
            raise ConvertError(f"{where}: key {key!r} missing: not a PoseFromShape MultiView/PointCloud checkpoint "
                               "(see docs/WEIGHTS.md for the supported layouts)")
        return tuple(state[key].shape)

    width = shape_of("img_encoder.conv1.weight")[0]
    img_dim = shape_of("img_encoder.fc.weight")[0]
    fusion_dims, i = [], 0
    while f"compress.{i}.weight" in state:
        fusion_dims.append(shape_of(f"compress.{i}.weight")[0])
        i += 3
    fused_in = shape_of("compress.0.weight")[1]
    n_azimuth_bins = shape_of("fc_cls_azi.weight")[0]
    bin_size = ANGLE_RANGES["azimuth"][1] / n_azimuth_bins
    for angle in ANGLE_NAMES:
        n = shape_of(f"fc_cls_{_HEADS[angle]}.weight")[0]
        if abs(n * bin_size - ANGLE_RANGES[angle][1]) > 1e-6:
            raise ConvertError(f"{where}: fc_cls_{_HEADS[angle]} has {n} bins, inconsistent with {n_azimuth_bins} "
                               "azimuth bins; not a supported checkpoint")

    kind, view_dim = "none", 256
    if "shape_encoder.render_encoder.fc.weight" in state:
        kind = "mv"
        view_dim = shape_of("shape_encoder.render_encoder.fc.weight")[0]
        view_width = shape_of("shape_encoder.render_encoder.conv1.weight")[0]
        if view_width != width:
            raise ConvertError(f"{where}: view encoder width {view_width} differs from image encoder width {width}; "
                               "pfs uses one width for both")
        n_views, rest = divmod(fused_in - img_dim, view_dim)
        if rest or n_views != ORIGINAL_N_VIEWS:
            raise ConvertError(f"{where}: compress.0 takes {fused_in} features, not {ORIGINAL_N_VIEWS} views x "
                               f"{view_dim} + {img_dim}; unsupported view count")
    elif "shape_encoder.conv1.weight" in state:
        kind = "pc"
        if fused_in != 1024 + img_dim:
            raise ConvertError(f"{where}: compress.0 takes {fused_in} features, not 1024 + {img_dim}; "
                               "unsupported PointCloud checkpoint")
    elif any(k.startswith("shape_encoder.") for k in state):
        raise ConvertError(f"{where}: unknown shape encoder layout (e.g. {next(k for k in state if k.startswith('shape_encoder.'))}); "
                           "only the MultiView and PointCloud models are supported")
    elif fused_in != img_dim:
        raise ConvertError(f"{where}: compress.0 takes {fused_in} features, expected {img_dim} for a Baseline")

    view_az, view_el = blender_view_to_pfs_deg(BLENDER_VIEW_AZIMUTHS_DEG, BLENDER_VIEW_ELEVATIONS_DEG)
    return ModelConfig(
        encoder=kind,
        fusion="concat",
        resnet_width=width,
        image_size_px=ORIGINAL_SIZE_PX,
        view_size_px=ORIGINAL_SIZE_PX,
        view_azimuths_deg=tuple(float(a) for a in view_az),
        view_elevations_deg=tuple(float(e) for e in view_el),
        view_style="blender-original",
        view_feature_dim=view_dim,
        img_feature_dim=img_dim,
        fusion_dims=tuple(fusion_dims),
        bin_size_deg=bin_size,
        n_points=ORIGINAL_N_POINTS,
        view_norm="none",
        query_norm="imagenet",
        angle_convention="starmap",
    )


def convert_original(checkpoint: str | os.PathLike, out: str | os.PathLike, name: str | None = None) -> Path:
    """Convert an original checkpoint to ``out`` (.pt) + manifest; returns the weight file path."""
    checkpoint, out = Path(checkpoint), Path(out)
    state, meta = read_original_checkpoint(checkpoint)
    config = infer_original_config(state, checkpoint)
    model = PoseNet(config)
    check_state_dict_matches(model, state, checkpoint)
    model.load_state_dict(state, strict=True)
    provenance = {
        "kind": "converted",
        "source_file": checkpoint.name,
        "source_sha256": file_sha256(checkpoint),
        **({"source_epoch": meta["epoch"]} if "epoch" in meta else {}),
        "data": "the authors' training (Pose from Shape, Xiao et al. BMVC 2019); see the source file",
        "command": f"python -m weights_tools convert-original {checkpoint.name} --out {out.name}",
        "date": _dt.datetime.now(_dt.timezone.utc).date().isoformat(),
        "input_conventions": {k: v for k, v in INPUT_CONVENTIONS.items() if k not in _UNUSED_INPUTS[config.encoder]},
    }
    save_weights(model, out, name or f"original-{checkpoint.stem}", provenance, metrics={})
    return out
