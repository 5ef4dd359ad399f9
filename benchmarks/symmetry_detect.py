"""Symmetry detection over a corpus (issue 30): what is found per mesh, how long it takes, the share
flagged symmetric; and on BOP models (lmo-dev), the detected symmetries against the dataset's own.

    python benchmarks/symmetry_detect.py --manifests /work/cache/pfs/data/manifests/*.json \\
        --ids benchmarks/sets/novel80.ids --bop-models /work/shared/data/lmo-dev/models --out sym.json

Without ``--ids``, every mesh of the ``--split`` splits (default: the held-out ``novel`` and ``val``).
Prints one line per mesh (id, category, faces, kind, seconds) and a summary; ``--out`` writes the
same as JSON. The BOP comparison reports, per object, the dataset's and the detected symmetries and
the largest angle between a dataset member and its nearest detected member (and back).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pfs_cli.data.corpora import load_manifests, read_id_list, select_entries  # noqa: E402
from pfs_cli.mesh import load_mesh  # noqa: E402
from pfs_cli.symmetry import Symmetries, detect_symmetries  # noqa: E402


def _angle_deg(Ra: np.ndarray, Rb: np.ndarray) -> float:
    c = (np.trace(Ra.T @ Rb) - 1) / 2
    return math.degrees(math.acos(max(-1.0, min(1.0, c))))


def _set_distance(A: np.ndarray, B: np.ndarray) -> float:
    """Largest angle from a member of A to its nearest member of B, and back (degrees)."""
    def one(X, Y):
        return max(min(_angle_deg(x, y) for y in Y) for x in X)

    return max(one(A, B), one(B, A))


def run_corpus(args) -> list[dict]:
    entries = load_manifests(args.manifests)
    if args.ids:
        ids = [i for f in args.ids for i in read_id_list(f)]
        chosen = select_entries(entries, ids=list(dict.fromkeys(ids)))
    else:
        chosen = [e for e in entries if e.split in args.split]
    if args.limit:
        chosen = chosen[: args.limit]
    rows = []
    for e in chosen:
        try:
            mesh = load_mesh(e.path, up=e.up)
        except Exception as ex:  # a mesh that does not load is reported, not fatal
            rows.append({"id": e.id, "category": e.category, "error": str(ex)[:200]})
            print(f"{e.id:48s} ERROR {ex}", flush=True)
            continue
        t0 = time.perf_counter()
        s = detect_symmetries(mesh, tolerance=args.tolerance, tail_tolerance=args.tail_tolerance)
        dt = time.perf_counter() - t0
        row = {"id": e.id, "corpus": e.corpus, "category": e.category, "split": e.split,
               "name": (e.extra or {}).get("name", ""), "faces": int(len(mesh.faces)), "kind": s.kind,
               "seconds": round(dt, 3), "symmetries": s.to_dict()}
        rows.append(row)
        print(f"{e.id:48s} {e.category[:18]:18s} {row['faces']:>8,} {s.kind:16s} {dt:6.2f} s", flush=True)
    return rows


def run_bop(models: Path, args) -> list[dict]:
    info = json.loads((models / "models_info.json").read_text())
    out = []
    for key in sorted(info, key=int):
        path = models / f"obj_{int(key):06d}.ply"
        if not path.exists():
            continue
        mesh = load_mesh(path, up="z")
        t0 = time.perf_counter()
        det = detect_symmetries(mesh, tolerance=args.tolerance, tail_tolerance=args.tail_tolerance)
        dt = time.perf_counter() - t0
        truth = Symmetries.from_dict(info[key])
        row = {"obj_id": int(key), "faces": int(len(mesh.faces)), "dataset_kind": truth.kind,
               "detected_kind": det.kind, "seconds": round(dt, 3), "agree": truth.is_symmetric == det.is_symmetric,
               "detected": det.to_dict()}
        if truth.is_symmetric or det.is_symmetric:
            row["max_angle_between_groups_deg"] = round(_set_distance(truth.rotations(5.0), det.rotations(5.0)), 3)
            tt, td = truth.transforms(5.0), det.transforms(5.0)
            if len(tt) == len(td):  # translations (file units) of matching members
                row["max_translation_diff"] = round(float(np.abs(tt[:, :3, 3] - td[:, :3, 3]).max()), 3)
        out.append(row)
        extra = f"  max angle {row.get('max_angle_between_groups_deg', '-')} deg" if "max_angle_between_groups_deg" in row else ""
        print(f"obj {key:>3s}: dataset {truth.kind:12s} detected {det.kind:12s} {dt:5.2f} s{extra}", flush=True)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--manifests", nargs="*", default=[])
    ap.add_argument("--ids", nargs="*", default=[], help="id lists (benchmarks/sets/*.ids); default: the splits")
    ap.add_argument("--split", nargs="*", default=["novel", "val"])
    ap.add_argument("--limit", type=int, default=0)
    ap.add_argument("--bop-models", type=Path, default=None, help="a BOP models/ folder with models_info.json")
    ap.add_argument("--tolerance", type=float, default=None)
    ap.add_argument("--tail-tolerance", type=float, default=None)
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args(argv)
    from pfs_cli import symmetry

    args.tolerance = symmetry.DEFAULT_TOLERANCE if args.tolerance is None else args.tolerance
    args.tail_tolerance = symmetry.DEFAULT_TAIL_TOLERANCE if args.tail_tolerance is None else args.tail_tolerance
    result: dict = {"tolerance": args.tolerance, "tail_tolerance": args.tail_tolerance}
    if args.manifests:
        rows = run_corpus(args)
        ok = [r for r in rows if "error" not in r]
        secs = np.array([r["seconds"] for r in ok]) if ok else np.zeros(1)
        flagged = [r for r in ok if r["kind"] != "none"]
        kinds: dict[str, int] = {}
        for r in ok:
            kinds[r["kind"]] = kinds.get(r["kind"], 0) + 1
        result["corpus"] = {"meshes": len(ok), "errors": len(rows) - len(ok), "flagged_symmetric": len(flagged),
                            "share_flagged": round(len(flagged) / max(1, len(ok)), 4), "kinds": kinds,
                            "seconds_median": round(float(np.median(secs)), 3),
                            "seconds_max": round(float(secs.max()), 3), "rows": rows}
        print(f"\n{len(ok)} meshes ({len(rows) - len(ok)} errors): {len(flagged)} flagged symmetric "
              f"({100 * len(flagged) / max(1, len(ok)):.1f}%); kinds {kinds}; "
              f"time median {np.median(secs):.2f} s, max {secs.max():.2f} s")
        for r in flagged:
            print(f"  flagged: {r['id']} ({r['category']}, {r.get('name', '')}): {r['kind']}")
    if args.bop_models:
        result["bop"] = run_bop(args.bop_models, args)
    if args.out:
        args.out.write_text(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
