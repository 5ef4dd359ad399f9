"""Commands on a mesh: `pfs render-views`, `pfs embed-shape`, `pfs overlay`."""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path
from typing import Annotated, Optional

import typer

from ..tta import NETWORK_TTA_PASSES
from .app import app, boundary
from .options import (
    Bf16Opt,
    JsonOpt,
    SymmetryOpt,
    TtaOpt,
    TtaPassesOpt,
    UpOpt,
    WeightsOpt,
    floats,
    four_numbers,
    make_predictor,
    stderr_console,
    symmetry_option,
    write_json_atomic,
)


@app.command("render-views")
@boundary
def render_views_cmd(
    mesh_path: Annotated[Path, typer.Argument(metavar="MESH", help="Mesh file: OBJ, PLY, STL, OFF, GLB or glTF.")],
    out: Annotated[Path, typer.Option("--out", "-o", help="Folder for the PNGs and views.json.")],
    azimuths: Annotated[str, typer.Option(help="View azimuths in degrees, comma-separated.")] = "0,60,120,180,240,300",
    elevations: Annotated[str, typer.Option(help="View elevations in degrees, comma-separated.")] = "0,30",
    size: Annotated[int, typer.Option(help="View size in pixels (square).")] = 224,
    style: Annotated[str, typer.Option(help="grey (untextured, as the network's views) or color (the mesh's own).")] = "grey",
    tight: Annotated[bool, typer.Option(help="Crop each view to the object's box and resize-pad, as the network sees it.")] = True,
    up: UpOpt = "y",
    symmetry: SymmetryOpt = "auto",
    as_json: JsonOpt = False,
):
    """Render the views ring of a mesh (the paper's 12 views by default): PNGs plus views.json."""
    import tempfile
    import time

    from PIL import Image

    from ..camera import Intrinsics
    from ..errors import PfsError
    from ..mesh import load_mesh
    from ..pose import CONVENTION_ID
    from ..predict.symmetric import resolve
    from ..render import VIEW_DISTANCE, Renderer, fit_fov_deg, viewpoint_pose

    azs, els = floats(azimuths, "--azimuths"), floats(elevations, "--elevations")
    if not 8 <= size <= 4096:
        raise PfsError(f"--size {size}: use 8 to 4096 px")
    if style not in ("grey", "color"):
        raise PfsError(f"--style {style!r}: use grey or color")
    if any(abs(e) > 90 for e in els):
        raise PfsError(f"--elevations {elevations}: elevations must be in [-90, 90] deg")
    from ..io import check_output_dir

    check_output_dir(out, "--out")  # before the work
    sym_mode = symmetry_option(symmetry)
    t0 = time.perf_counter()
    mesh = load_mesh(mesh_path, up=up)
    out.mkdir(parents=True, exist_ok=True)
    intr = Intrinsics.from_fov(size, size, fit_fov_deg(VIEW_DISTANCE, margin=1.02))
    cameras = []
    with Renderer() as r, tempfile.TemporaryDirectory(dir=out, prefix=".render-views-") as tmp:
        views, vps = progress_views(r, mesh, size, els, azs, style, tight)
        names = []
        for i, (img, vp) in enumerate(zip(views, vps)):
            name = f"view_{i:02d}_e{vp.elevation_deg:+04.0f}_a{vp.azimuth_deg:03.0f}.png"
            Image.fromarray(img).save(Path(tmp) / name)
            names.append(name)
            R, t = viewpoint_pose(vp, VIEW_DISTANCE)
            R_orig, t_orig = mesh.pose_to_orig(R, t / mesh.scale)
            cameras.append(
                {
                    "file": name,
                    "viewpoint": vp.as_dict(),
                    "R_obj2cam": R_orig.tolist(),
                    "t_obj2cam": t_orig.tolist(),
                    "distance_radii": VIEW_DISTANCE,
                    "intrinsics": intr.as_dict(),
                    "tight_crop": tight,
                }
            )
        meta = {
            "mesh": str(mesh_path),
            "mesh_sha256": mesh.sha256,
            "up": up,
            "convention": CONVENTION_ID,
            "style": style,
            "size": size,
            "order": "elevation-major: all azimuths at the first elevation, then the next",
            "symmetry": resolve(sym_mode, mesh),
            "note": "R_obj2cam/t_obj2cam map the mesh file's coordinates (its units) to the OpenCV camera of each "
            "view before the tight crop; with tight_crop the PNG is that render cropped to the object's box",
            "views": cameras,
        }
        for name in names:
            os.replace(Path(tmp) / name, out / name)
    write_json_atomic(out / "views.json", meta)
    dt = time.perf_counter() - t0
    if as_json:
        print(json.dumps(meta))
    else:
        stderr_console().print(f"[green]wrote[/] {len(names)} views of {mesh_path.name} ({len(mesh.faces):,} faces) "
                         f"to {out}/ in {dt:.2f} s")


def progress_views(renderer, mesh, size, els, azs, style, tight):
    """render_views with a progress bar on a terminal."""
    import numpy as np
    from rich.progress import Progress

    total = len(els) * len(azs)
    imgs, vps = [], []
    with Progress(console=stderr_console(), transient=True, disable=not sys.stderr.isatty()) as bar:
        task = bar.add_task("rendering views", total=total)
        for e in els:
            v, p = renderer.render_views(mesh, size, elevations_deg=[e], azimuths_deg=azs, style=style, tight=tight)
            imgs.extend(v)
            vps.extend(p)
            bar.advance(task, len(azs))
    return np.stack(imgs), vps


@app.command("embed-shape")
@boundary
def embed_shape_cmd(
    mesh_path: Annotated[Path, typer.Argument(metavar="MESH", help="Mesh file: OBJ, PLY, STL, OFF, GLB or glTF.")],
    out: Annotated[Path, typer.Option("--out", "-o", help="Embedding file to write (.npz).")],
    weights: WeightsOpt = None,
    up: UpOpt = "y",
    bf16: Bf16Opt = False,
    tta: TtaOpt = True,
    tta_passes: TtaPassesOpt = NETWORK_TTA_PASSES,
    refine: Annotated[bool, typer.Option("--refine/--no-refine", help="Also render the refinement's template bank "
                                         "(the mesh over a viewpoint grid, kept as features) into the file, so "
                                         "predict refines without rendering it per run.")] = True,
    symmetry: SymmetryOpt = "auto",
    as_json: JsonOpt = False,
):
    """Encode a mesh once (views or points, and the refinement's template bank) and save its shape embedding,
    for many predictions."""
    import time

    from ..embedding import save_embedding
    from ..mesh import load_mesh

    if out.suffix != ".npz":
        from ..embedding import EmbeddingError

        raise EmbeddingError(f"{out}: embedding files end in .npz; choose an .npz output path")
    from ..io import check_output_file

    check_output_file(out, "--out")  # before the work
    sym_mode = symmetry_option(symmetry)
    predictor = make_predictor(weights, bf16, tta=tta, tta_passes=tta_passes, refine=refine)
    t0 = time.perf_counter()
    mesh = load_mesh(mesh_path, up=up)
    # the shape's symmetry in the file's meta (issue 30) and the template bank (with --refine): one render per class
    emb = predictor.embed_mesh(mesh, sym_mode, templates=True)
    save_embedding(emb, out)
    dt = time.perf_counter() - t0
    info = {"embedding": str(out), "mesh": str(mesh_path), "mesh_sha256": mesh.sha256, "weights": predictor.weights_id,
            "encoder": predictor.config.encoder, "dim": 0 if emb.feature is None else int(emb.feature.shape[-1]),
            "tta_transforms": len(emb.meta.get("tta", [])) or 1,
            "templates": 0 if emb.templates is None else emb.templates.n_templates,
            "templates_rendered": 0 if emb.templates is None else emb.templates.n_rendered,
            "symmetry": (emb.meta.get("symmetry") or {}).get("kind", "none"), "seconds": round(dt, 3)}
    if as_json:
        print(json.dumps(info))
    else:
        bank = f", {info['templates']} templates" if info["templates"] else ""
        if info["templates_rendered"] != info["templates"]:
            bank += f" ({info['templates_rendered']} rendered: one per symmetry class)"
        sym = f", symmetry {info['symmetry']}" if info["symmetry"] != "none" else ""
        stderr_console().print(f"[green]wrote[/] {out} ({info['encoder']}, {info['dim']} values{bank}{sym}) in {dt:.2f} s")


@app.command("overlay")
@boundary
def overlay_cmd(
    image_path: Annotated[Path, typer.Argument(metavar="IMAGE", help="The photo.")],
    mesh_path: Annotated[Path, typer.Argument(metavar="MESH", help="The object's mesh file.")],
    pose: Annotated[Path, typer.Option("--pose", help="A pose record (JSON written by `pfs predict`, docs/OUTPUT.md).")],
    out: Annotated[Path, typer.Option("--out", "-o", help="Output image (PNG or JPEG).")],
    bbox: Annotated[Optional[str], typer.Option(help="Override the record's box: x,y,w,h in pixels.")] = None,
    intrinsics: Annotated[Optional[str], typer.Option(help="Camera fx,fy,cx,cy in pixels (else the record's, else assumed).")] = None,
    side_by_side: Annotated[bool, typer.Option("--side-by-side", help="Write photo | overlay | mesh alone.")] = False,
    up: Annotated[Optional[str], typer.Option("--up", help="Mesh up axis (default: the record's, else y).")] = None,
    max_side: Annotated[int, typer.Option("--max-side", help="Longest side of the output (of each panel with "
                                          "--side-by-side) in px; 0: the photo's full size.")] = 2048,
):
    """Draw the mesh in a given pose over the photo (shaded, semi-transparent, with a contour)."""
    from ..io import check_output_file
    from ..camera import Intrinsics, validate_bbox
    from ..images import load_image, save_image_atomic
    from ..mesh import load_mesh
    from ..overlay import PoseFileError, draw_overlay, pose_from_record
    from ..render import Renderer

    check_output_file(out, "--out")
    if max_side < 0:
        from ..errors import PfsError

        raise PfsError(f"--max-side {max_side}: give a positive size in px, or 0 for the full size")
    record = read_pose_record(pose)
    photo = load_image(image_path)
    mesh = load_mesh(mesh_path, up=up or record.get("up") or "y")
    if bbox is not None:
        record = {**record, "bbox": list(validate_bbox(floats(bbox, "--bbox"), photo.width, photo.height)), "frame": "allocentric"}
        if "viewpoint" not in record:
            raise PoseFileError(f"{pose}: missing field 'viewpoint' (needed with --bbox)")
    elif record.get("bbox") is not None:
        try:
            validate_bbox(record["bbox"], photo.width, photo.height)
        except ValueError as e:
            raise PoseFileError(f"{pose}: bbox does not fit {image_path} ({e})") from None
    intr = None
    if intrinsics is not None:
        fx, fy, cx, cy = four_numbers(intrinsics, "--intrinsics")
        intr = Intrinsics(fx, fy, cx, cy, photo.width, photo.height)
    with Renderer() as r:
        R, t, intr_used = pose_from_record(record, mesh, (photo.width, photo.height), r, intrinsics=intr, source=str(pose))
        img = draw_overlay(photo, mesh, R, t, intr_used, r, side_by_side=side_by_side, max_side_px=max_side or None)
    save_image_atomic(img, out)
    stderr_console().print(f"[green]wrote[/] {out}")


def read_pose_record(path: Path) -> dict:
    from ..overlay import PoseFileError

    if not path.exists():
        raise PoseFileError(f"{path}: no such file")
    try:
        rec = json.loads(path.read_text())
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise PoseFileError(f"{path}: not valid JSON ({e})") from None
    if isinstance(rec, list) and len(rec) == 1:
        rec = rec[0]
    if not isinstance(rec, dict):
        raise PoseFileError(f"{path}: expected one JSON object (a pfs-pose/1 record)")
    return rec
