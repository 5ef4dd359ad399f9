"""lmo-dev refined, with the refinement's render distance from (fixed) 3.5 radii or from the assumed 50-deg lens."""
import sys
sys.path.insert(0, "/work/main")
import pfs_cli.predict as P
from pfs_cli.placement import assumed_intrinsics
mode, out = sys.argv[1], sys.argv[2]
orig = P.distance_from_box
if mode == "fixed":
    P.distance_from_box = lambda bbox, intr, default: float(default)
elif mode == "assumed":
    P.distance_from_box = lambda bbox, intr, default: orig(bbox, assumed_intrinsics(intr.width, intr.height) if intr else None, default)
from pfs_cli.cli import app
app(["eval", "bop", "../shared/data/lmo-dev", "--objects", "1,6,8,10", "--min-visib", "0.8", "--box", "gt_visib",
     "--weights", "pfs-mv-default", "--out", out, "--json"])
