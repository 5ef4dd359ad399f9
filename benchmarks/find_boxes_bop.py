"""Box recall of the localiser (issue 28) on a BOP split: detection only, no pose, every STEP-th photo, per object.

    python benchmarks/find_boxes_bop.py ../shared/data/lmo-dev 4 lmo-boxes.json

Instances with visib_fract >= 0.8; each object's box is searched for in its photos with its own mesh's template
bank (pfs_cli.evaluate.bop_detect, as `pfs eval bop --box detect` does before it predicts). One torch thread (two
were 17x slower on a shared 2-core machine). Writes the per-instance localisation records and prints the summary.
"""

import json
import sys
import time

import torch

from pfs_cli.evaluate.bop_detect import box_metrics, locate_instances, record_fields
from pfs_cli.evaluate.bop_format import load_bop_dataset
from pfs_cli.mesh import load_mesh
from pfs_cli.predict import Predictor


def main(root: str, step: int, out: str) -> None:
    torch.set_num_threads(1)
    ds = load_bop_dataset(root, split="test", min_visib=0.8, box="gt_visib")
    paths = sorted({i.rgb_path for i in ds.instances})[::step]
    keep = set(paths)
    insts = [i for i in ds.instances if i.rgb_path in keep]
    p = Predictor(None, tta=False)
    meshes = {o: load_mesh(ds.objects[o].model_path, up="z") for o in ds.eval_obj_ids}
    embs = {o: p.embed_mesh(m) for o, m in meshes.items()}
    t0 = time.perf_counter()
    found = locate_instances(insts, p, embs, meshes)
    wall = time.perf_counter() - t0
    recs = [{"obj_id": i.obj_id, "localisation": record_fields(found[k])} for k, i in enumerate(insts)]
    res = {"dataset": root, "photos": len(paths), "photo_step": step, "instances": len(insts), "wall_s": round(wall, 1),
           "all": box_metrics(recs),
           "per_object": {o: box_metrics([r for r in recs if r["obj_id"] == o]) for o in ds.eval_obj_ids}}
    with open(out, "w") as fh:
        json.dump({**res, "records": recs}, fh, indent=1)
    print(json.dumps(res, indent=1))


if __name__ == "__main__":
    if len(sys.argv) != 4:
        sys.exit("usage: python benchmarks/find_boxes_bop.py BOP_DIR STEP OUT.json")
    main(sys.argv[1], int(sys.argv[2]), sys.argv[3])
