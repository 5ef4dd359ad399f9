"""Initialisation of a run's model: ImageNet EfficientNet weights, the tensors of another run or weight
file, and growing a model's view ring (new views start where they change nothing)."""

from __future__ import annotations

import json
from pathlib import Path

from .config import TrainConfig, TrainError


def init_imagenet(model) -> int:
    """Load ImageNet EfficientNet-Lite0 weights into every EfficientNet of ``model``; returns how many."""
    from pfs_cli.model.efficientnet import EfficientNetLite0, load_imagenet_state_dict

    nets = [m for m in model.modules() if isinstance(m, EfficientNetLite0)]
    if not nets:
        raise TrainError("imagenet_init: this model has no EfficientNet (set model_overrides.match_encoder "
                         "'effnet_lite0')")
    try:
        sd = load_imagenet_state_dict()
    except RuntimeError as e:
        raise TrainError(str(e)) from None
    for net in nets:
        net.load_imagenet(sd)
    return len(nets)


def init_model_from(model, path: str, image_encoder_from_views: bool = False) -> dict:
    """Copy the tensors of ``path`` (a run's checkpoint.pt or a weights .pt) whose names and shapes match.

    With ``image_encoder_from_views``, then copy ``shape_encoder.render_encoder.*`` into
    ``img_encoder.*`` where the shapes match (all but the final fc). Returns counts for the log.
    """
    import torch

    p = Path(path)
    if not p.is_file():
        raise TrainError(f"init_from {path}: no such file (a run's checkpoint.pt or a weights .pt)")
    from pfs_cli.weight_files import WeightsError, load_tensor_file

    try:
        obj = load_tensor_file(p)  # refuses Python objects (never unpickled)
    except WeightsError as e:
        raise TrainError(f"init_from: {e}") from None
    src = obj.get("model", obj) if isinstance(obj, dict) else None
    if not isinstance(src, dict) or not all(isinstance(v, torch.Tensor) for v in src.values()):
        raise TrainError(f"init_from {path}: holds no state dict of tensors")
    own = model.state_dict()
    copied = {k: v for k, v in src.items() if k in own and own[k].shape == v.shape}
    if isinstance(obj, dict) and isinstance(obj.get("config"), str):
        copied.update(_grow_view_tensors(src, own, _source_model_config(obj["config"], model.config), model.config))
    if image_encoder_from_views:
        pre = "shape_encoder.render_encoder."
        for k, v in list({**own, **copied}.items()):
            if k.startswith(pre):
                dst = "img_encoder." + k[len(pre):]
                if dst in own and own[dst].shape == v.shape:
                    copied[dst] = v
    if not copied:
        raise TrainError(f"init_from {path}: no tensor matches this model's names and shapes")
    model.load_state_dict({**own, **copied}, strict=True)
    return {"from": str(p), "copied": len(copied), "of": len(own)}


def _source_model_config(config_json: str, target):
    """The ModelConfig of a run's checkpoint (its TrainConfig JSON), at the target's view size."""
    try:
        return TrainConfig.from_dict(json.loads(config_json)).model_config(target.view_size_px)
    except (TrainError, ValueError, TypeError, KeyError):
        return None


def _grow_view_tensors(src: dict, own: dict, old, new) -> dict:
    """Tensors of a model with views ``old`` mapped into a model whose views START with them.

    Adding views (say a ring at elevation 60) widens the first fusion layer (``compress.0.weight``:
    columns [V * F view features | image feature | V match logits]) and the match-skip maps
    (``match_to_azi/ele.weight``: one column per view). The old columns are copied to their new
    places; the new views' fusion columns start at zero (with the 'views' matcher and no skip the grown
    model computes exactly what the old one did; the EfficientNet matcher centres its similarities over
    all views, so there it is close), and their skip columns start at the Gaussian prior scaled to the
    old columns' learned size.
    Returns {} when the view lists are equal or ``old`` is not a prefix of ``new``.
    """
    if old is None or new.encoder != "mv" or old.encoder != "mv" or old.view_feature_dim != new.view_feature_dim:
        return {}
    old_views = list(zip(old.view_azimuths_deg, old.view_elevations_deg))
    new_views = list(zip(new.view_azimuths_deg, new.view_elevations_deg))
    v0, v1 = len(old_views), len(new_views)
    if v1 <= v0 or new_views[:v0] != old_views:
        return {}
    import torch

    out = {}
    f, img = new.view_feature_dim, new.img_feature_dim
    w = src.get("compress.0.weight")
    if w is not None and w.shape[1] == old.fused_dim and own["compress.0.weight"].shape[1] == new.fused_dim:
        grown = torch.zeros_like(own["compress.0.weight"])
        grown[:, : v0 * f] = w[:, : v0 * f]
        grown[:, v1 * f: v1 * f + img] = w[:, v0 * f: v0 * f + img]
        if old.fusion == "match" and new.fusion == "match":
            grown[:, v1 * f + img: v1 * f + img + v0] = w[:, v0 * f + img: v0 * f + img + v0]
        out["compress.0.weight"] = grown
    for suffix in ("azi", "ele"):
        k = f"match_to_{suffix}.weight"
        if k in src and k in own and src[k].shape[1] == v0 and own[k].shape[1] == v1:
            prior = own[k]  # the freshly initialised Gaussian prior of the new model
            scale = src[k].norm() / prior[:, :v0].norm().clamp_min(1e-12)
            out[k] = torch.cat([src[k], prior[:, v0:] * scale], dim=1)
    return out
