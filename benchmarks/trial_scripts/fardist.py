"""Refined synthetic eval with another render distance for the refinement (no intrinsics)."""
import json, sys, torch
sys.path.insert(0, "/work/main")
torch.set_num_threads(1)
import pfs_cli.synthetic_eval as se
from pfs_cli.refine import Refiner, RefineConfig
d = float(sys.argv[2])
import pfs_cli.refine as rmod
rmod.Refiner = lambda model, renderer, device="cpu", autocast=None: Refiner(model, renderer, RefineConfig(distance_radii=d), device=device, autocast=autocast)
rep = se.evaluate_synthetic("pfs-mv-default", sys.argv[1], refine=True)
json.dump(rep, open(sys.argv[3], "w")); print(d, rep["overall"])
