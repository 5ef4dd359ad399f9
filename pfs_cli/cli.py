"""The `pfs` command line: thin commands over the library, one error boundary.

Every command imports its heavy parts (torch, trimesh, pyrender) lazily, so that
``pfs --help`` is instant. User errors (:class:`pfs_cli.errors.PfsError`) are printed
as one line on stderr with exit code 1; anything unexpected as one line with exit
code 2 (set ``PFS_DEBUG=1`` for the traceback). Machine-readable output goes to
stdout only with ``--json``; progress and summaries go to stderr.
"""

from __future__ import annotations

import functools
import json
import os
import sys
from pathlib import Path
from typing import Annotated, Optional

import typer

app = typer.Typer(
    add_completion=False,
    no_args_is_help=True,
    rich_markup_mode=None,
    pretty_exceptions_enable=False,
    help="pfs - Pose from Shape: the 3D orientation of any object in a photo, from its mesh.",
)
def _version(value: bool):
    if value:
        from . import __version__
        from .pose import CONVENTION_ID

        print(f"pfs {__version__} (convention {CONVENTION_ID})")
        raise typer.Exit()


@app.callback()
def _main_options(
    version: Annotated[bool, typer.Option("--version", callback=_version, is_eager=True, help="Print the version and exit.")] = False,
):
    """pfs - Pose from Shape: the 3D orientation of any object in a photo, from its mesh."""


eval_app = typer.Typer(no_args_is_help=True, help="Measure accuracy: on a BOP-format dataset or a synthetic set.")
app.add_typer(eval_app, name="eval")

UpOpt = Annotated[str, typer.Option("--up", help="The mesh file's up axis: x, y, z, -x, -y or -z.")]
JsonOpt = Annotated[bool, typer.Option("--json", help="Print the result as JSON on stdout (nothing else goes to stdout).")]


def boundary(fn):
    """The error boundary of a command: a user error is one line and exit 1, never a traceback."""

    @functools.wraps(fn)
    def run(*args, **kwargs):
        from .errors import PfsError

        try:
            return fn(*args, **kwargs)
        except PfsError as e:
            print(f"error: {e}", file=sys.stderr)
            raise typer.Exit(1) from None
        except KeyboardInterrupt:
            print("interrupted", file=sys.stderr)
            raise typer.Exit(130) from None
        except (typer.Exit, typer.Abort):
            raise
        except Exception as e:
            if os.environ.get("PFS_DEBUG"):
                raise
            print(f"internal error: {type(e).__name__}: {e} (set PFS_DEBUG=1 for the traceback)", file=sys.stderr)
            raise typer.Exit(2) from None

    return run


def _console():
    from rich.console import Console

    return Console(stderr=True, highlight=False)


def _floats(text: str, what: str) -> list[float]:
    from .errors import PfsError

    try:
        vals = [float(v) for v in text.replace(" ", "").split(",") if v != ""]
    except ValueError:
        raise PfsError(f"{what}: expected comma-separated numbers, got {text!r}") from None
    if not vals:
        raise PfsError(f"{what}: expected at least one number, got {text!r}")
    return vals


def write_json_atomic(path: Path, obj) -> None:
    """Write JSON through a temporary file and a rename: never a half-written file."""
    from .atomic import write_text_atomic

    write_text_atomic(path, json.dumps(obj, indent=2) + "\n")


# ------------------------------------------------------------------------------------------------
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
    as_json: JsonOpt = False,
):
    """Render the views ring of a mesh (the paper's 12 views by default): PNGs plus views.json."""
    import tempfile
    import time

    from PIL import Image

    from .camera import Intrinsics
    from .errors import PfsError
    from .mesh import load_mesh
    from .pose import CONVENTION_ID
    from .render import VIEW_DISTANCE, Renderer, fit_fov_deg, viewpoint_pose

    azs, els = _floats(azimuths, "--azimuths"), _floats(elevations, "--elevations")
    if not 8 <= size <= 4096:
        raise PfsError(f"--size {size}: use 8 to 4096 px")
    if style not in ("grey", "color"):
        raise PfsError(f"--style {style!r}: use grey or color")
    if any(abs(e) > 90 for e in els):
        raise PfsError(f"--elevations {elevations}: elevations must be in [-90, 90] deg")
    from .atomic import check_output_dir

    check_output_dir(out, "--out")  # before the work
    t0 = time.perf_counter()
    mesh = load_mesh(mesh_path, up=up)
    out.mkdir(parents=True, exist_ok=True)
    intr = Intrinsics.from_fov(size, size, fit_fov_deg(VIEW_DISTANCE, margin=1.02))
    cameras = []
    with Renderer() as r, tempfile.TemporaryDirectory(dir=out, prefix=".render-views-") as tmp:
        views, vps = _progress_views(r, mesh, size, els, azs, style, tight)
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
        _console().print(f"[green]wrote[/] {len(names)} views of {mesh_path.name} ({len(mesh.faces):,} faces) "
                         f"to {out}/ in {dt:.2f} s")


def _progress_views(renderer, mesh, size, els, azs, style, tight):
    """render_views with a progress bar on a terminal."""
    import numpy as np

    from rich.progress import Progress

    total = len(els) * len(azs)
    imgs, vps = [], []
    with Progress(console=_console(), transient=True, disable=not sys.stderr.isatty()) as bar:
        task = bar.add_task("rendering views", total=total)
        for e in els:
            v, p = renderer.render_views(mesh, size, elevations_deg=[e], azimuths_deg=azs, style=style, tight=tight)
            imgs.extend(v)
            vps.extend(p)
            bar.advance(task, len(azs))
    return np.stack(imgs), vps


# ------------------------------------------------------------------------------------------------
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
    from .camera import Intrinsics, validate_bbox
    from .images import load_image, save_image_atomic
    from .mesh import load_mesh
    from .overlay import PoseFileError, draw_overlay, pose_from_record
    from .render import Renderer

    from .atomic import check_output_file

    check_output_file(out, "--out")
    if max_side < 0:
        from .errors import PfsError

        raise PfsError(f"--max-side {max_side}: give a positive size in px, or 0 for the full size")
    record = _read_pose_record(pose)
    photo = load_image(image_path)
    mesh = load_mesh(mesh_path, up=up or record.get("up") or "y")
    if bbox is not None:
        record = {**record, "bbox": list(validate_bbox(_floats(bbox, "--bbox"), photo.width, photo.height)), "frame": "allocentric"}
        if "viewpoint" not in record:
            raise PoseFileError(f"{pose}: missing field 'viewpoint' (needed with --bbox)")
    elif record.get("bbox") is not None:
        try:
            validate_bbox(record["bbox"], photo.width, photo.height)
        except ValueError as e:
            raise PoseFileError(f"{pose}: bbox does not fit {image_path} ({e})") from None
    intr = None
    if intrinsics is not None:
        fx, fy, cx, cy = _four(intrinsics, "--intrinsics")
        intr = Intrinsics(fx, fy, cx, cy, photo.width, photo.height)
    with Renderer() as r:
        R, t, intr_used = pose_from_record(record, mesh, (photo.width, photo.height), r, intrinsics=intr, source=str(pose))
        img = draw_overlay(photo, mesh, R, t, intr_used, r, side_by_side=side_by_side, max_side_px=max_side or None)
    save_image_atomic(img, out)
    _console().print(f"[green]wrote[/] {out}")


def _four(text: str, what: str) -> tuple[float, float, float, float]:
    from .errors import PfsError

    vals = _floats(text, what)
    if len(vals) != 4:
        raise PfsError(f"{what}: expected 4 numbers, got {len(vals)} in {text!r}")
    return tuple(vals)


def _read_pose_record(path: Path) -> dict:
    from .overlay import PoseFileError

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


# ------------------------------------------------------------------------------------------------
WeightsOpt = Annotated[
    Optional[str], typer.Option("--weights", "-w", help="Shipped weights name or a .pt file (default: pfs-mv-default).")
]
Bf16Opt = Annotated[bool, typer.Option("--bf16/--fp32", help="bfloat16 autocast on the CPU (faster; see benchmarks/).")]
TtaOpt = Annotated[bool, typer.Option("--tta/--no-tta", help="Average passes over shape azimuth shifts and mirrors "
                                      "(more accurate: benchmarks/accuracy.md; with 8 passes 4x the view renders per "
                                      "mesh and about 2x slower in a folder run: benchmarks/speed.md).")]
TtaPassesOpt = Annotated[int, typer.Option("--tta-passes", help="Test-time passes with --tta: 8 (shifts 0/15/30/45 x "
                                           "mirror), 4 (shifts 0/30 x mirror), 2 (shifts 0/30: a quarter of the "
                                           "shape-side work of 8) or 1 (= --no-tta).")]

RefineOpt = Annotated[bool, typer.Option("--refine/--no-refine", help="Refine each viewpoint by rendering the mesh "
                                         "around it and comparing with the crop (more accurate: benchmarks/accuracy.md; "
                                         "about 360 grey renders, some 2-5 s per image on 2 cores: benchmarks/speed.md).")]


def _check_tta_passes(tta_passes: int) -> None:
    from .errors import PfsError
    from .model.decode import TTA_PASS_COUNTS

    if tta_passes not in TTA_PASS_COUNTS:
        raise PfsError(f"--tta-passes {tta_passes}: must be one of {', '.join(map(str, TTA_PASS_COUNTS))}")


def _predictor(weights, bf16, batch_size=32, tta=True, tta_passes=8, refine=True):
    from .predict import Predictor

    _check_tta_passes(tta_passes)
    p = Predictor(weights, bf16=bf16, batch_size=batch_size, tta=tta_passes if tta else False, refine=refine)
    if not p.trained:
        print(f"warning: weights {p.weights_id['name']} are {p.weights_id['kind']}: the poses are not meaningful",
              file=sys.stderr)
    return p


@app.command("embed-shape")
@boundary
def embed_shape_cmd(
    mesh_path: Annotated[Path, typer.Argument(metavar="MESH", help="Mesh file: OBJ, PLY, STL, OFF, GLB or glTF.")],
    out: Annotated[Path, typer.Option("--out", "-o", help="Embedding file to write (.npz).")],
    weights: WeightsOpt = None,
    up: UpOpt = "y",
    bf16: Bf16Opt = False,
    tta: TtaOpt = True,
    tta_passes: TtaPassesOpt = 8,
    as_json: JsonOpt = False,
):
    """Encode a mesh once (views or points) and save its shape embedding, for many predictions."""
    import time

    from .embedding import save_embedding
    from .mesh import load_mesh

    if out.suffix != ".npz":
        from .embedding import EmbeddingError

        raise EmbeddingError(f"{out}: embedding files end in .npz; choose an .npz output path")
    from .atomic import check_output_file

    check_output_file(out, "--out")  # before the work
    predictor = _predictor(weights, bf16, tta=tta, tta_passes=tta_passes)
    t0 = time.perf_counter()
    mesh = load_mesh(mesh_path, up=up)
    emb = predictor.embed_mesh(mesh)
    save_embedding(emb, out)
    dt = time.perf_counter() - t0
    info = {"embedding": str(out), "mesh": str(mesh_path), "mesh_sha256": mesh.sha256, "weights": predictor.weights_id,
            "encoder": predictor.config.encoder, "dim": 0 if emb.feature is None else int(emb.feature.shape[-1]),
            "tta_transforms": len(emb.meta.get("tta", [])) or 1, "seconds": round(dt, 3)}
    if as_json:
        print(json.dumps(info))
    else:
        _console().print(f"[green]wrote[/] {out} ({info['encoder']}, {info['dim']} values) in {dt:.2f} s")


def _list_images(path: Path):
    """(image files, skipped non-image files) of a folder, sorted; or the one file."""
    from .images import IMAGE_SUFFIXES, ImageError

    if not path.exists():
        raise ImageError(f"{path}: no such file or folder")
    if path.is_file():
        return [path], []
    files = sorted(p for p in path.iterdir() if p.is_file() and not p.name.startswith("."))
    images = [p for p in files if p.suffix.lower() in IMAGE_SUFFIXES]
    if not images:
        raise ImageError(f"{path}: no images in this folder (looked for {', '.join(IMAGE_SUFFIXES)})")
    return images, [p for p in files if p.suffix.lower() not in IMAGE_SUFFIXES]


def _intrinsics_option(text: str | None):
    """``fx,fy,cx,cy`` or a JSON file with fx, fy, cx, cy (or K) -> a function of the image size."""
    from .camera import Intrinsics
    from .errors import PfsError

    if text is None:
        return None
    p = Path(text)
    if p.suffix.lower() == ".json":
        if not p.is_file():
            raise PfsError(f"{p}: no such intrinsics file")
        try:
            d = json.loads(p.read_text())
            if "K" in d or "cam_K" in d:
                K = d.get("K", d.get("cam_K"))
                K = [float(v) for v in (K if len(K) == 9 else sum(K, []))]
                vals = (K[0], K[4], K[2], K[5])
            else:
                vals = tuple(float(d[k]) for k in ("fx", "fy", "cx", "cy"))
        except (ValueError, KeyError, TypeError) as e:
            raise PfsError(f"{p}: expected fx, fy, cx, cy (or a 3x3 K) in JSON ({type(e).__name__}: {e})") from None
    else:
        vals = _four(text, "--intrinsics")
    if min(vals[0], vals[1]) <= 0:
        raise PfsError(f"--intrinsics: focal lengths must be positive, got {vals}")
    return lambda w, h: Intrinsics(vals[0], vals[1], vals[2], vals[3], w, h)


@app.command("predict")
@boundary
def predict_cmd(
    images: Annotated[Path, typer.Argument(metavar="IMAGE_OR_DIR", help="A photo, or a folder of photos.")],
    shape: Annotated[Path, typer.Argument(metavar="MESH_OR_EMBEDDING", help="The object's mesh, or an .npz from `pfs embed-shape`.")],
    bbox: Annotated[Optional[str], typer.Option(help="Object box x,y,w,h in pixels, or a JSON/CSV file of boxes per image. "
                                                "Default: the alpha box of an RGBA image, else the whole image.")] = None,
    weights: WeightsOpt = None,
    top_k: Annotated[int, typer.Option("--top-k", help="Number of alternative viewpoints to report.")] = 3,
    overlay_dir: Annotated[Optional[Path], typer.Option("--overlay-dir", help="Write <image>_overlay.png here for each image "
                                                        "(one image: the current folder by default).")] = None,
    no_overlay: Annotated[bool, typer.Option("--no-overlay", help="One image: do not write the overlay.")] = False,
    out: Annotated[Optional[Path], typer.Option("--out", "-o", help="Write the result: JSON for one image, JSON Lines for a folder.")] = None,
    intrinsics: Annotated[Optional[str], typer.Option(help="Camera fx,fy,cx,cy in pixels (or a JSON file): then R_obj2cam is "
                                                      "egocentric and t_obj2cam is estimated.")] = None,
    up: UpOpt = "y",
    batch_size: Annotated[int, typer.Option(help="Images per forward pass.")] = 32,
    bf16: Bf16Opt = False,
    tta: TtaOpt = True,
    tta_passes: TtaPassesOpt = 8,
    refine: RefineOpt = True,
    overwrite: Annotated[bool, typer.Option("--overwrite", help="A folder run: start --out afresh instead of "
                                            "skipping the images it already holds.")] = False,
    as_json: JsonOpt = False,
):
    """Estimate the object's pose in a photo or a folder of photos.

    A folder run with --out writes each record as soon as it is made (JSON Lines, valid at any moment),
    and a rerun with the same --out skips the images already there (--overwrite starts afresh).
    """
    import time

    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    from .atomic import JsonlWriter, check_output_dir, check_output_file, read_jsonl
    from .camera import validate_bbox
    from .embedding import is_embedding_path, load_embedding
    from .errors import PfsError
    from .images import MAX_IMAGE_PIXELS, alpha_bbox, load_image
    from .mesh import load_mesh
    from .predict import pose_record, read_boxes_file

    t_start = time.perf_counter()
    files, skipped = _list_images(images)
    single = images.is_file()
    if single and overlay_dir is None and not no_overlay:
        overlay_dir = Path(".")
    if top_k < 1:
        raise PfsError(f"--top-k {top_k}: must be at least 1")
    if batch_size < 1:
        raise PfsError(f"--batch-size {batch_size}: must be at least 1")
    # outputs are checked before any work, and nothing is written until a record exists
    if out is not None:
        check_output_file(out, "--out")
    if overlay_dir is not None:
        check_output_dir(overlay_dir, "--overlay-dir")
    previous, broken_tail = [], False
    if out is not None and not single and out.exists() and not overwrite:
        previous, broken_tail = read_jsonl(out)
    box_for = None
    if bbox is not None:
        bp = Path(bbox)
        if bp.suffix.lower() in (".json", ".csv", ".txt"):
            table = read_boxes_file(bp)
            box_for = lambda f: (table.get(f.name), f"file:{bp.name}")  # noqa: E731
        else:
            fixed = _four(bbox, "--bbox")
            box_for = lambda f: (fixed, "given")  # noqa: E731
    intr_for = _intrinsics_option(intrinsics)
    emb = load_embedding(shape) if is_embedding_path(shape) else None  # a bad file is refused before the weights load
    predictor = _predictor(weights, bf16, batch_size, tta, tta_passes, refine)
    t0 = time.perf_counter()
    if emb is not None:
        predictor.check_embedding(emb, str(shape))
        mesh_source = {"mesh": emb.meta["mesh"]["path"], "embedding": str(shape), "mesh_sha256": emb.meta["mesh"]["sha256"]}
        up = emb.meta["mesh"]["up"]
        _check_resumable(out, previous, mesh_source["mesh_sha256"], predictor.weights_id)
    else:
        mesh = load_mesh(shape, up=up)
        mesh_source = {"mesh": str(shape), "embedding": None, "mesh_sha256": mesh.sha256}
        _check_resumable(out, previous, mesh.sha256, predictor.weights_id)
        emb = predictor.embed_mesh(mesh)
    embed_ms = (time.perf_counter() - t0) * 1000
    if overlay_dir is not None and predictor.mesh_for(emb) is None:
        raise PfsError(f"{shape}: the embedding's mesh {emb.meta['mesh']['path']} is gone or changed; "
                       "pass the mesh itself to draw overlays")
    if predictor.refine and predictor.mesh_for(emb) is None:
        print(f"warning: {shape}: the embedding's mesh {emb.meta['mesh']['path']} is gone or changed, so the "
              "viewpoints are not refined (pass the mesh itself, or --no-refine to silence this)", file=sys.stderr)

    done_before = {r.get("image") for r in previous}
    todo = [f for f in files if str(f) not in done_before]
    records, failures = [], []
    writer = None
    if out is not None and not single:
        writer = JsonlWriter(out, keep=previous, append=bool(previous) and not broken_tail)
    console = _console()
    if len(todo) < len(files):
        console.print(f"{len(files) - len(todo)} of {len(files)} images already in {out}: skipped "
                      "(--overwrite to predict them again)")
    progress = Progress(TextColumn("predicting"), BarColumn(), MofNCompleteColumn(), TimeRemainingColumn(),
                        console=console, transient=True, disable=single or not sys.stderr.isatty())
    try:
        with progress:
            task = progress.add_task("predict", total=len(todo))
            for chunk in _batches(todo, batch_size, MAX_IMAGE_PIXELS):
                batch = []
                t_load = time.perf_counter()
                for f in chunk:
                    try:
                        img = load_image(f, keep_alpha=True)
                        source = "full-image"
                        box = None
                        if box_for is not None:
                            box, source = box_for(f)
                            if box is None:
                                raise PfsError(f"{f}: no box for this image in {bbox}")
                        elif img.mode == "RGBA":
                            box, source = alpha_bbox(img), "alpha"
                            if box is None:
                                box, source = (0, 0, img.width, img.height), "full-image"
                        if box is None:
                            box = (0, 0, img.width, img.height)
                        box = validate_bbox(box, img.width, img.height)
                        if img.mode != "RGB":
                            img = img.convert("RGB")
                        K = intr_for(img.width, img.height) if intr_for else None
                        batch.append((f, img, box, source, K))
                    except PfsError as e:
                        failures.append((f, str(e)))
                        progress.advance(task)
                if not batch:
                    continue
                load_ms = (time.perf_counter() - t_load) * 1000 / len(batch)
                t_net = time.perf_counter()
                ests = predictor.predict([b[1] for b in batch], [b[2] for b in batch], emb,
                                         intrinsics=[b[4] for b in batch], top_k=top_k)
                net_ms = (time.perf_counter() - t_net) * 1000 / len(batch)
                for (f, img, _box, source, K), est in zip(batch, ests):
                    rec = pose_record(est, image=str(f), image_size=img.size, mesh_source=mesh_source,
                                      weights_id=predictor.weights_id, bbox_source=source, intrinsics=K,
                                      intrinsics_source="given" if K is not None else None, up=up,
                                      timing_ms={"load": load_ms, "network_and_placement": net_ms,
                                                 "embed_shape_once": embed_ms})
                    if overlay_dir is not None:
                        ov = overlay_dir / f"{f.stem}_overlay.png"
                        try:
                            _draw_prediction_overlay(predictor, emb, img, est, K, ov)
                            rec["overlay"] = str(ov)
                        except PfsError as e:
                            failures.append((f, f"overlay: {e}"))
                    records.append(rec)
                    if writer is not None:
                        writer.write(rec)
                    if as_json and not single:
                        print(json.dumps(rec), flush=True)
                    progress.advance(task)
    finally:
        if writer is not None:
            writer.close()

    if out is not None and single and records:
        write_json_atomic(out, records[0])
    if single and records and (as_json or out is None):
        print(json.dumps(records[0], indent=2))
    total = time.perf_counter() - t_start
    if single and failures:
        raise PfsError(failures[0][1])
    if single and records and records[0].get("overlay"):
        console.print(f"overlay: {records[0]['overlay']}")
    if not single:
        console.print(f"{len(records)} of {len(todo)} images predicted in {total:.1f} s"
                      + (f" ({len(files) - len(todo)} done before)" if len(todo) < len(files) else "")
                      + (f", {len(skipped)} non-image files skipped" if skipped else "")
                      + (f"; records in {out}" if out is not None and (records or previous) else ""))
    for f, why in failures:
        print(f"failed: {why}" if str(f) in why else f"failed: {f}: {why}", file=sys.stderr)
    if failures:
        raise typer.Exit(1)


def _batches(files, batch_size, max_pixels):
    """Chunks of at most batch_size files and, past the first file, at most max_pixels pixels in all
    (read from the headers): a batch of big photos holds no more decoded pixels than one such photo."""
    from .images import header_pixels

    chunk, px = [], 0
    for f in files:
        n = header_pixels(f)
        if chunk and (len(chunk) >= batch_size or px + n > max_pixels):
            yield chunk
            chunk, px = [], 0
        chunk.append(f)
        px += n
    if chunk:
        yield chunk


def _check_resumable(out, previous: list[dict], mesh_sha256: str, weights_id: dict) -> None:
    """Refuse to add records to a JSON Lines file that holds records of another mesh or weights."""
    from .errors import PfsError

    for r in previous:
        w = r.get("weights") if isinstance(r.get("weights"), dict) else {}
        if r.get("mesh_sha256") != mesh_sha256 or w.get("sha256") != weights_id.get("sha256"):
            raise PfsError(f"--out {out}: holds records of another mesh or other weights ({r.get('image')}); "
                           "pass --overwrite to start it afresh, or choose another --out")


def _draw_prediction_overlay(predictor, emb, img, est, K, path):
    from .images import save_image_atomic
    from .overlay import draw_overlay
    from .placement import assumed_intrinsics, place_in_box

    mesh = predictor.mesh_for(emb)
    if est.t_norm2cam is not None and K is not None:
        R, t, intr = est.R_norm2cam, est.t_norm2cam, K
    else:
        intr = assumed_intrinsics(img.width, img.height)
        R, t = place_in_box(mesh, est.R_norm2cam, est.bbox, intr, predictor.renderer)
    save_image_atomic(draw_overlay(img, mesh, R, t, intr, predictor.renderer), path)


@eval_app.command("bop")
@boundary
def eval_bop_cmd(
    dataset: Annotated[Path, typer.Argument(metavar="DATASET_DIR", help="A BOP-format dataset folder (models/, test/...).")],
    split: Annotated[str, typer.Option(help="Split folder inside the dataset.")] = "test",
    objects: Annotated[Optional[str], typer.Option(help="Object ids, comma-separated (default: all with models).")] = None,
    min_visib: Annotated[float, typer.Option("--min-visib", help="Keep instances with visib_fract at least this.")] = 0.8,
    box: Annotated[str, typer.Option(help="Boxes: gt_visib (the paper's protocol), gt_obj, or a JSON file of boxes.")] = "gt_visib",
    weights: WeightsOpt = None,
    baseline_weights: Annotated[Optional[str], typer.Option("--baseline-weights", help="Also evaluate these weights "
                                                            "(e.g. the shape-less Baseline) on the same instances.")] = None,
    random_shape: Annotated[bool, typer.Option("--random-shape/--no-random-shape", help="Also run with each instance given "
                                               "another object's mesh: what the 3D model adds.")] = False,
    out: Annotated[Optional[Path], typer.Option("--out", "-o", help="Folder for report.json, report.md and the plots.")] = None,
    bf16: Bf16Opt = False,
    tta: TtaOpt = True,
    tta_passes: TtaPassesOpt = 8,
    refine: RefineOpt = True,
    as_json: JsonOpt = False,
):
    """Accuracy on a BOP-format dataset (real photos, ground-truth poses): Acc_pi/6, MedErr, ADD(-S)-0.1d."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    from .bop import run_bop_eval
    from .errors import PfsError

    obj_ids = None
    if objects:
        try:
            obj_ids = [int(v) for v in objects.split(",") if v.strip()]
        except ValueError:
            raise PfsError(f"--objects {objects!r}: expected comma-separated integers") from None
    if not 0.0 <= min_visib <= 1.0:
        raise PfsError(f"--min-visib {min_visib}: must be in [0, 1]")
    if out is not None:
        from .atomic import check_output_dir

        check_output_dir(out, "--out")
    predictor = _predictor(weights, bf16, tta=tta, tta_passes=tta_passes, refine=refine)
    extra = None
    if baseline_weights:
        extra = {"baseline": _predictor(baseline_weights, bf16, tta=tta, tta_passes=tta_passes, refine=refine)}
    console = _console()
    with Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeRemainingColumn(),
                  console=console, transient=True, disable=not sys.stderr.isatty()) as bar:
        tasks = {}

        def progress(stage, done, total):
            if stage not in tasks:
                tasks[stage] = bar.add_task(stage, total=total)
            bar.update(tasks[stage], completed=done, total=total)

        summary = run_bop_eval(dataset, predictor, split=split, objects=obj_ids, min_visib=min_visib, box=box,
                               out_dir=out, random_shape=random_shape, extra_predictors=extra, progress=progress)
    if as_json:
        print(json.dumps(summary))
    else:
        console.print(f"{summary['n_instances']} instances: Acc_pi/6 {_pct(summary['acc_pi6'])}, "
                      f"MedErr {_num(summary['median_err_deg'])} deg, ADD(-S)-0.1d {_pct(summary['add_01d'])}"
                      + (f"; report in {out}/" if out else ""))


def _pct(v):
    return "n/a" if v is None else f"{v:.1f}%"


def _num(v):
    return "n/a" if v is None else f"{v:.1f}"


@app.command("train", context_settings={"allow_extra_args": True, "ignore_unknown_options": False})
@boundary
def train_cmd(
    ctx: typer.Context,
    config: Annotated[Optional[Path], typer.Option("--config", "-c", help="Training config (JSON or TOML; docs/TRAINING.md).")] = None,
    resume: Annotated[bool, typer.Option("--resume", help="Continue the run in the config's run_dir from its checkpoint.")] = False,
    encoder: Annotated[Optional[str], typer.Option(help="Override: mv, pc or none.")] = None,
    steps: Annotated[Optional[int], typer.Option(help="Override: optimisation steps.")] = None,
    run_dir: Annotated[Optional[str], typer.Option("--run-dir", help="Override: run folder (outside the repository).")] = None,
    cache_dir: Annotated[Optional[str], typer.Option("--cache-dir", help="Override: sample cache folder.")] = None,
    manifest: Annotated[Optional[list[str]], typer.Option("--manifest", help="Override: corpus manifest (repeatable).")] = None,
    fp32: Annotated[bool, typer.Option("--fp32", help="Train in fp32 instead of bf16 autocast.")] = False,
):
    """Train a model on mesh corpora (see docs/TRAINING.md). Extra KEY=VALUE arguments override config fields.

    Multi-process: torchrun --nproc_per_node N -m pfs_cli.train --config cfg.json
    """
    from .train import TrainConfig, train

    overrides = list(ctx.args)
    for key, val in (("encoder", encoder), ("steps", steps), ("run_dir", run_dir), ("cache_dir", cache_dir)):
        if val is not None:
            overrides.append(f"{key}={val}")
    if manifest:
        overrides.append("manifests=" + json.dumps(list(manifest)))
    if fp32:
        overrides.append("bf16=false")
    cfg = TrainConfig.load(config, overrides)
    summary = train(cfg, resume=resume)
    _console().print(f"step {summary['step']}, loss {summary['final_loss']}, val {summary.get('val')}, "
                     f"weights {summary.get('weights')}")


@app.command("train-comparator")
@boundary
def train_comparator_cmd(
    cache_dir: Annotated[Path, typer.Option("--cache-dir", help="Sample cache (`pfs data build-cache`).")],
    manifest: Annotated[list[Path], typer.Option("--manifest", help="The cache's corpus manifest (repeatable).")],
    run_dir: Annotated[Path, typer.Option("--run-dir", help="Run folder (outside the repository); resumes there.")],
    weights: Annotated[str, typer.Option(help="The pose network (id or .pt path) the comparator is for.")] = "pfs-mv-default",
    tuples: Annotated[int, typer.Option(help="Training tuples (training-split meshes).")] = 8000,
    val_tuples: Annotated[int, typer.Option("--val-tuples", help="Validation tuples, for the epoch choice.")] = 600,
    epochs: Annotated[int, typer.Option(help="Fine-tuning epochs.")] = 3,
    first_block: Annotated[int, typer.Option("--first-block", help="Copies of the match trunk's blocks from this one on are trained.")] = 12,
    seed: Annotated[int, typer.Option(help="Seed of the tuples and the fine-tuning.")] = 21,
    workers: Annotated[int, typer.Option(help="Render worker processes for the tuples (spawn; 0 = in this process).")] = 2,
    threads: Annotated[int, typer.Option(help="Torch threads for the fine-tuning.")] = 2,
):
    """Train the refinement's comparator for a network (docs/TRAINING.md) and write a weight set with it.

    The result, RUN_DIR/weights/<name>.pt with its manifest and <name>.comparator.pt, is used with
    `pfs predict --weights RUN_DIR/weights/<name>.pt`. Run it again with the same options to resume.
    """
    from .comparator_training import ComparatorConfig, train_comparator

    cfg = ComparatorConfig(weights=weights, cache_dir=str(cache_dir), manifests=tuple(str(m) for m in manifest),
                           run_dir=str(run_dir), tuples=tuples, val_tuples=val_tuples, epochs=epochs,
                           first_block=first_block, seed=seed, workers=workers, threads=threads)
    console = _console()
    res = train_comparator(cfg, log=lambda msg: console.print(msg, highlight=False, soft_wrap=True))
    v = res["validation_tuples"]
    console.print(f"comparator {res['comparator']} (epoch {res['best_epoch']}): validation truth > 10 deg "
                  f"{v['start']['gt>10']} -> {v['trained']['gt>10']}; weights {res['weights']}", highlight=False,
                  soft_wrap=True)


data_app = typer.Typer(no_args_is_help=True, help="Training data: corpus manifests, the sample cache, test sets.")
app.add_typer(data_app, name="data")


@data_app.command("build-corpora")
@boundary
def data_build_corpora_cmd(
    out: Annotated[Path, typer.Option("--out", "-o", help="Folder for the manifests and extracted meshes.")],
    corpora: Annotated[str, typer.Option(help="Comma-separated: sh3d, pybullet, procedural.")] = "sh3d,pybullet,procedural",
    folder: Annotated[Optional[list[Path]], typer.Option("--folder", help="Also a folder of your own meshes (repeatable).")] = None,
    folder_up: Annotated[str, typer.Option("--folder-up", help="Up axis of the meshes in --folder.")] = "y",
    n_procedural: Annotated[int, typer.Option(help="Number of procedural shapes.")] = 500,
    seed: Annotated[int, typer.Option(help="Seed of the splits and procedural shapes.")] = 0,
):
    """Write one manifest per corpus (mesh id, source, licence, category, split), with seeded splits."""
    from .data.corpora import build_corpora

    names = tuple(c for c in corpora.split(",") if c)
    paths = build_corpora(out, corpora=names, seed=seed, n_procedural=n_procedural, folders=tuple(folder or ()),
                          folder_up=folder_up)
    for name, p in paths.items():
        _console().print(f"{name}: {p}")


def _parse_elevations(text: str) -> tuple[float, ...]:
    from .errors import PfsError

    vals = tuple(_floats(text, "--view-elevations"))
    if any(not -90.0 < v < 90.0 for v in vals) or len(set(vals)) != len(vals):
        raise PfsError(f"--view-elevations {text!r}: give distinct elevations strictly between -90 and 90 deg")
    return vals


def _parse_distance(text: str | None) -> tuple[float, float] | None:
    """``--distance MIN,MAX``: the query cameras' distance range, in bounding-sphere radii."""
    from .errors import PfsError

    if text is None:
        return None
    from .data.cache import CacheConfig

    vals = tuple(_floats(text, "--distance"))
    try:
        return CacheConfig(distance=vals).distance  # the one rule for the range: CacheConfig's own check
    except ValueError as e:
        raise PfsError(f"--distance {text!r}: {e}; give MIN,MAX in bounding-sphere radii") from None


DistanceOpt = Annotated[Optional[str], typer.Option(
    "--distance", help="Query camera distances MIN,MAX in bounding-sphere radii (default 2.2,5; far, e.g. 8,20: "
    "the weak perspective of most photos).")]


@data_app.command("subset")
@boundary
def data_subset_cmd(
    manifests: Annotated[list[Path], typer.Argument(help="Corpus manifests (JSON).")],
    out: Annotated[Path, typer.Option("--out", "-o", help="The subset manifest to write.")],
    ids: Annotated[Optional[Path], typer.Option("--ids", help="A list of mesh ids, one per line, kept in its order "
                                                "(the fixed test sets: benchmarks/sets/).")] = None,
    count: Annotated[Optional[list[str]], typer.Option("--count", help="SPLIT=N: N random meshes of that split "
                                                       "(SPLIT=all: every one); repeatable; other splits are left out.")] = None,
    max_faces: Annotated[Optional[int], typer.Option("--max-faces", help="Only meshes with at most this many faces.")] = None,
    seed: Annotated[int, typer.Option(help="Seed of the random choice.")] = 0,
):
    """Write a manifest of some of the meshes: an id list, or a seeded random subset per split."""
    from .data.corpora import Manifest, load_manifests, read_id_list, select_entries, write_manifest
    from .errors import PfsError

    if (ids is None) == (not count):
        raise PfsError("give either --ids FILE or --count SPLIT=N (not both)")
    counts = None
    if count:
        counts = {}
        for c in count:
            split, _, n = c.partition("=")
            if split not in ("train", "val", "novel") or not (n == "all" or (n.isdigit() and int(n) > 0)):
                raise PfsError(f"--count {c!r}: write SPLIT=N with SPLIT train, val or novel and N > 0 (or all)")
            counts[split] = None if n == "all" else int(n)
    entries = select_entries(load_manifests(manifests), ids=read_id_list(ids) if ids is not None else None,
                             counts=counts, max_faces=max_faces, seed=seed)
    corpora = sorted({e.corpus for e in entries})
    man = Manifest(corpora[0] if len(corpora) == 1 else "subset", entries, seed=seed)
    write_manifest(man, out)
    split_counts = ", ".join(f"{k} {v}" for k, v in man.counts().items() if v)
    _console().print(f"{len(entries)} meshes ({split_counts}) -> {out}")


@data_app.command("build-cache")
@boundary
def data_build_cache_cmd(
    manifests: Annotated[list[Path], typer.Argument(help="Corpus manifests (JSON).")],
    out: Annotated[Path, typer.Option("--out", "-o", help="Cache folder (resumable: finished meshes are kept).")],
    splits: Annotated[str, typer.Option(help="Manifest splits to render.")] = "train,val",
    workers: Annotated[int, typer.Option(help="Render worker processes (spawn).")] = 2,
    view_az_step: Annotated[float, typer.Option("--view-az-step", help="Azimuth step of the view grid, deg (divides 60).")] = 15.0,
    view_size: Annotated[int, typer.Option("--view-size", help="Grid view side, px (the model's view size).")] = 64,
    queries: Annotated[int, typer.Option(help="Query renders per mesh.")] = 16,
    view_elevations: Annotated[Optional[str], typer.Option(
        "--view-elevations", help="Elevations of the view grid, deg, comma-separated; write "
        "--view-elevations=-30,0,30,60 for a negative first one (default 0,30; with --wide -30,0,30,60).")] = None,
    wide: Annotated[bool, typer.Option("--wide", help="Query viewpoints spread to top-down and tilted photos, "
                                       "views at four elevations (CacheConfig.wide; the shipped model's cache).")] = False,
    seed: Annotated[int, typer.Option(help="Seed of the query renders (another seed: other queries of the same "
                                      "meshes, e.g. a second cache to train on beside the first).")] = 0,
    photo_light: Annotated[float, typer.Option("--photo-light", help="Share of the queries lit like a photo "
                                               "(one strong key light, highlights), 0-1.")] = 0.0,
    distance: DistanceOpt = None,
    limit: Annotated[Optional[int], typer.Option(help="At most this many meshes.")] = None,
    retry_failed: Annotated[bool, typer.Option("--retry-failed", help="Try the meshes that failed before again.")] = False,
):
    """Render the sample cache: per mesh a grid of grey views and many random query renders."""
    from .data.cache import CacheConfig, build_cache
    from .errors import PfsError

    kw = {"view_size_px": view_size, "view_az_step_deg": view_az_step, "n_queries": queries, "seed": seed,
          "photo_light_prob": photo_light}
    if view_elevations is not None:
        kw["view_elevations_deg"] = _parse_elevations(view_elevations)
    if distance is not None:
        kw["distance"] = _parse_distance(distance)
    try:
        cfg = CacheConfig.wide(**kw) if wide else CacheConfig(**kw)
    except ValueError as e:
        raise PfsError(str(e)) from None
    rep = build_cache([str(m) for m in manifests], out, config=cfg, workers=workers, splits=tuple(splits.split(",")),
                      limit=limit, retry_failed=retry_failed)
    d = rep.to_dict()
    _console().print(f"{d['done']} meshes rendered, {d['skipped_existing']} already there, {len(d['failed'])} failed "
                     f"in {d['seconds']:.0f} s")
    for f in d["failed"]:
        print(f"failed: {f['id']}: {f['reason']}", file=sys.stderr)
    if d["failed"]:
        raise typer.Exit(1)  # the others are in the cache; --retry-failed tries these again


@data_app.command("rerender-views")
@boundary
def data_rerender_views_cmd(
    cache: Annotated[Path, typer.Argument(help="A built cache folder (e.g. a test set's <dir>/cache).")],
    manifests: Annotated[list[Path], typer.Option("--manifest", help="The manifests it was built from (repeatable).")],
    view_elevations: Annotated[str, typer.Option("--view-elevations", help="New grid elevations, deg, comma-separated "
                                                 "(--view-elevations=-30,0,30,60).")],
):
    """Re-render only the view grid of a cache at other elevations; its query renders stay as they are."""
    from .data.cache import rerender_view_grid

    rep = rerender_view_grid(cache, [str(m) for m in manifests], _parse_elevations(view_elevations))
    _console().print(f"{rep['rerendered']} meshes re-rendered at elevations {rep['view_elevations_deg']} "
                     f"in {rep['seconds']:.0f} s")


@data_app.command("build-testset")
@boundary
def data_build_testset_cmd(
    manifests: Annotated[list[Path], typer.Argument(help="Corpus manifests (JSON).")],
    out: Annotated[Path, typer.Option("--out", "-o", help="Test set folder.")],
    splits: Annotated[str, typer.Option(help="Manifest splits (default: the held-out novel meshes).")] = "novel",
    queries_per_mesh: Annotated[int, typer.Option("--queries-per-mesh")] = 4,
    max_meshes: Annotated[Optional[int], typer.Option("--max-meshes")] = None,
    seed: Annotated[int, typer.Option()] = 1234,
    workers: Annotated[int, typer.Option()] = 2,
    view_size: Annotated[int, typer.Option("--view-size", help="View side, px (the model's view size).")] = 64,
    image_size: Annotated[int, typer.Option("--image-size", help="Query crop side, px (the model's image size).")] = 128,
    view_elevations: Annotated[str, typer.Option("--view-elevations", help="Elevations of the view grid, deg "
                                                 "(--view-elevations=-30,0,30,60 for the shipped model).")] = "0,30",
    distance: DistanceOpt = None,
):
    """Render the fixed-seed synthetic test set (backgrounds and textures not used in training)."""
    from .synthetic_eval import build_synthetic_testset

    info = build_synthetic_testset([str(m) for m in manifests], out, queries_per_mesh=queries_per_mesh, seed=seed,
                                   max_meshes=max_meshes, workers=workers, splits=tuple(splits.split(",")),
                                   view_size_px=view_size, image_size_px=image_size,
                                   view_elevations_deg=_parse_elevations(view_elevations),
                                   distance_radii=_parse_distance(distance))
    _console().print(f"test set: {info.get('n_samples')} samples of {info.get('n_meshes')} meshes in {out}")


@eval_app.command("synthetic")
@boundary
def eval_synthetic_cmd(
    testset: Annotated[Path, typer.Argument(metavar="TESTSET_DIR", help="Made by `pfs data build-testset`.")],
    weights: WeightsOpt = None,
    random_shape: Annotated[bool, typer.Option("--random-shape", help="Give each sample another mesh's shape.")] = False,
    out: Annotated[Optional[Path], typer.Option("--out", "-o", help="Folder for report.json and report.md.")] = None,
    limit: Annotated[Optional[int], typer.Option(help="Only the first N samples.")] = None,
    tta: TtaOpt = True,
    tta_passes: TtaPassesOpt = 8,
    refine: RefineOpt = True,
    bf16: Bf16Opt = False,
    as_json: JsonOpt = False,
):
    """Acc_pi/6 and MedErr on a synthetic test set of held-out meshes, per category and mean."""
    from .model.decode import tta_transforms
    from .synthetic_eval import evaluate_synthetic
    from .weights import DEFAULT_WEIGHTS_NAME

    _check_tta_passes(tta_passes)
    if out is not None:
        from .atomic import check_output_dir

        check_output_dir(out, "--out")
    rep = evaluate_synthetic(weights or DEFAULT_WEIGHTS_NAME, testset, out_dir=out, bf16=bf16, limit=limit,
                             random_shape=random_shape, tta=list(tta_transforms(tta_passes)) if tta else False,
                             refine=refine)
    if as_json:
        print(json.dumps(rep))
    else:
        o, m = rep["overall"], rep["mean_over_categories"]
        _console().print(f"{o['n']} samples: Acc_pi/6 {o['acc_pi6']:.1f}%, MedErr {o['median_err_deg']:.1f} deg "
                         f"(mean over categories {m['acc_pi6']:.1f}% / {m['median_err_deg']:.1f} deg)")


# ------------------------------------------------------------------------------------------------
def main() -> None:
    """Console-script entry point."""
    app()


if __name__ == "__main__":
    main()
