"""Session 17: the init_from file of run 17 (mv_48views.json). init_model_from grows views only from a run's
checkpoint, which names its model config; the shipped weights file holds the tensors alone. So this writes the
shipped tensors (as float32) with run 16b's config string (the same 24-view model) as a checkpoint:
    views48_prep.py  ->  /work/cache/pfs/s17/init11b_ckpt.pt
"""
import torch

ck = torch.load("/work/cache/pfs/runs/mv-m2/checkpoint.pt", map_location="cpu", weights_only=True)
sd = torch.load("pfs_cli/assets/weights/pfs-mv-default.pt", map_location="cpu", weights_only=True)
sd = {k: v.float() if v.is_floating_point() else v for k, v in sd.items()}
torch.save({"model": sd, "config": ck["config"]}, "/work/cache/pfs/s17/init11b_ckpt.pt")
