"""Validation: the accuracy of a model on fixed batches of held-out samples."""

from __future__ import annotations

import numpy as np

from pfs_cli.views import nearest_view_index

from .stream import batch_shape_input


def evaluate_batches(model, batches, device, bf16: bool) -> dict:
    """Acc_pi/6 and MedErr (deg) of ``model`` on an iterable of collated batches; also per-sample errors."""
    import torch

    from pfs_cli.evaluate.metrics import acc_pi6, median_error
    from pfs_cli.model import autocast_context, decode_viewpoints
    from pfs_cli.pose import Viewpoint, geodesic_error_deg, viewpoint_to_rotation

    model.eval()
    errs, match_hits = [], []
    cfg = model.config
    with torch.no_grad():
        for b in batches:
            shape = batch_shape_input(b, cfg.encoder)
            with autocast_context(device, bf16):
                out = model(b["image"].to(device), shape=None if shape is None else shape.to(device))
            if "match_logits" in out:
                near = nearest_view_index(b["angles_deg"].numpy(), cfg.view_azimuths_deg, cfg.view_elevations_deg)
                match_hits += list(out["match_logits"].float().argmax(1).cpu().numpy() == near)
            dec = decode_viewpoints(out, cfg, top_k=1)
            for pred, gt in zip(dec.angles_deg, b["angles_deg"].numpy()):
                errs.append(geodesic_error_deg(viewpoint_to_rotation(Viewpoint(*pred)),
                                               viewpoint_to_rotation(Viewpoint(*gt))))
    r = {"acc_pi6": acc_pi6(errs), "median_err_deg": median_error(errs), "n": len(errs), "errors": errs}
    if match_hits:  # share of queries whose most similar view is the nearest one (chance ~ 1/V)
        r["match_acc"] = float(np.mean(match_hits))
    return r
