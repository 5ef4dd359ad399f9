"""`pfs predict`: a photo or a folder of photos, with records written as they are made."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Annotated, Optional

import typer

from .app import app, boundary
from .options import (
    Bf16Opt,
    JsonOpt,
    RefineOpt,
    RefineTranslationOpt,
    SymmetryOpt,
    TtaOpt,
    TtaPassesOpt,
    UpOpt,
    WeightsOpt,
    four_numbers,
    intrinsics_option,
    stderr_console,
    symmetry_option,
    warn_if_untrained,
    write_json_atomic,
)


@app.command("predict")
@boundary
def predict_cmd(
    images: Annotated[Path, typer.Argument(metavar="IMAGE_OR_DIR", help="A photo, or a folder of photos.")],
    shape: Annotated[Path, typer.Argument(metavar="MESH_OR_EMBEDDING", help="The object's mesh, or an .npz from `pfs embed-shape`.")],
    bbox: Annotated[Optional[str], typer.Option(help="Object box x,y,w,h in pixels, or a JSON/CSV file of boxes per image. "
                                                "Default: the alpha box of an RGBA image, else the object is found "
                                                "in the photo from its mesh.")] = None,
    detect: Annotated[Optional[bool], typer.Option("--detect/--no-detect", help="Find the object from its mesh even in an "
                                                   "RGBA image / never (--no-detect: the whole image is the crop). "
                                                   "Default: when there is neither --bbox nor an alpha.")] = None,
    weights: WeightsOpt = None,
    top_k: Annotated[int, typer.Option("--top-k", help="Number of alternative viewpoints to report.")] = 3,
    overlay_dir: Annotated[Optional[Path], typer.Option("--overlay-dir", help="Write <image>_overlay.png here for each image "
                                                        "(one image: the current folder by default).")] = None,
    no_overlay: Annotated[bool, typer.Option("--no-overlay", help="One image: do not write the overlay.")] = False,
    out: Annotated[Optional[Path], typer.Option("--out", "-o", help="Write the result: JSON for one image, JSON Lines for a folder.")] = None,
    intrinsics: Annotated[Optional[str], typer.Option(help="Camera fx,fy,cx,cy in pixels (or a JSON file): then R_obj2cam is "
                                                      "egocentric, t_obj2cam is estimated and the template search uses "
                                                      "views rendered at the photo's camera distance.")] = None,
    up: UpOpt = "y",
    batch_size: Annotated[int, typer.Option(help="Images per forward pass.")] = 32,
    bf16: Bf16Opt = False,
    tta: TtaOpt = True,
    tta_passes: TtaPassesOpt = None,
    refine: RefineOpt = True,
    refine_translation: RefineTranslationOpt = False,
    symmetry: SymmetryOpt = "auto",
    min_confidence: Annotated[Optional[float], typer.Option(
        "--min-confidence", min=0.0, max=1.0,
        help="Flag answers whose confidence.overall (the calibrated probability that the rotation error is below "
             "30 deg) is below this: \"low_confidence\": true in the record, listed at the end and, for a folder "
             "with --out, in <out>.low_confidence.txt.")] = None,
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

    from ..io import JsonlWriter, check_output_dir, check_output_file, read_jsonl
    from ..embedding import is_embedding_path, load_embedding
    from ..errors import PfsError
    from ..images import MAX_IMAGE_PIXELS
    from ..predict import PoseEstimator, prepare_image, read_boxes_file

    t_start = time.perf_counter()
    files, skipped = list_images(images)
    single = images.is_file()
    if single and overlay_dir is None and not no_overlay:
        overlay_dir = Path(".")
    if top_k < 1:
        raise PfsError(f"--top-k {top_k}: must be at least 1")
    if batch_size < 1:
        raise PfsError(f"--batch-size {batch_size}: must be at least 1")
    if detect and bbox is not None:
        raise PfsError("--detect and --bbox: give one (a given box always wins)")
    # outputs are checked before any work, and nothing is written until a record exists
    if out is not None:
        check_output_file(out, "--out")
    if overlay_dir is not None:
        check_output_dir(overlay_dir, "--overlay-dir")
    previous, broken_tail = [], False
    if out is not None and not single and out.exists() and not overwrite:
        previous, broken_tail = read_jsonl(out)
    box_for = lambda f: (None, "")  # noqa: E731
    fixed = None
    if bbox is not None:
        bp = Path(bbox)
        if bp.suffix.lower() in (".json", ".csv", ".txt"):
            table = read_boxes_file(bp)
            box_for = lambda f: (table.get(f.name), f"file:{bp.name}")  # noqa: E731
        else:
            fixed = four_numbers(bbox, "--bbox")
            box_for = lambda f: (fixed, "given")  # noqa: E731
    intr_for = intrinsics_option(intrinsics)
    sym_mode = symmetry_option(symmetry)
    emb = load_embedding(shape) if is_embedding_path(shape) else None  # a bad file is refused before the weights load
    estimator = PoseEstimator(weights, tta=tta, tta_passes=tta_passes, refine=refine, bf16=bf16, batch_size=batch_size,
                              refine_translation=refine_translation,
                              symmetry=sym_mode, detect="auto" if detect is None else "on" if detect else "off")
    warn_if_untrained(estimator.predictor)
    opened = estimator.open_shape(shape, up=up, embedding=emb)
    check_resumable(out, previous, opened.mesh_sha256, estimator.weights_id)
    # one box and intrinsics for every photo (the focal lengths do not depend on the image size): the embedding's
    # bank is rendered at their camera distance
    same = [] if fixed is None or intr_for is None else [(fixed, intr_for(1, 1), "given")]
    estimator.embed(opened, estimator.bank_distance_hint(same))
    if overlay_dir is not None and estimator.mesh_of(opened) is None:
        raise PfsError(f"{shape}: the embedding's mesh {opened.embedding.meta['mesh']['path']} is gone or changed; "
                       "pass the mesh itself to draw overlays")
    estimator.warn_if_unrefinable(opened)

    done_before = {r.get("image") for r in previous}
    todo = [f for f in files if str(f) not in done_before]
    records, failures = [], []
    writer = None
    if out is not None and not single:
        writer = JsonlWriter(out, keep=previous, append=bool(previous) and not broken_tail)
    console = stderr_console()
    if len(todo) < len(files):
        console.print(f"{len(files) - len(todo)} of {len(files)} images already in {out}: skipped "
                      "(--overwrite to predict them again)")
    progress = Progress(TextColumn("predicting"), BarColumn(), MofNCompleteColumn(), TimeRemainingColumn(),
                        console=console, transient=True, disable=single or not sys.stderr.isatty())
    try:
        with progress:
            task = progress.add_task("predict", total=len(todo))
            for chunk in image_batches(todo, batch_size, MAX_IMAGE_PIXELS):
                batch = []
                for f in chunk:
                    try:
                        box, source = box_for(f)
                        if bbox is not None and box is None:
                            raise PfsError(f"{f}: no box for this image in {bbox}")
                        batch.append(prepare_image(f, bbox_xywh=box, bbox_source=source, intrinsics_for=intr_for))
                    except PfsError as e:
                        failures.append((f, str(e)))
                        progress.advance(task)
                if not batch:
                    continue
                load_ms = sum(x.load_ms for x in batch) / len(batch)
                for x in batch:
                    x.load_ms = load_ms  # the batch's mean, as recorded before
                for x, (rec, problem) in zip(batch, estimator.estimate_batch(batch, opened, top_k, overlay_dir)):
                    if min_confidence is not None:
                        rec["low_confidence"] = is_low_confidence(rec, min_confidence)
                    if problem:
                        failures.append((x.name, problem))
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
    if min_confidence is not None:
        report_low_confidence(previous + records, min_confidence, None if single else out, console)
    report_not_found(records, single, console)
    for f, why in failures:
        print(f"failed: {why}" if str(f) in why else f"failed: {f}: {why}", file=sys.stderr)
    if failures:
        raise typer.Exit(1)


def is_low_confidence(rec: dict, threshold: float) -> bool | None:
    """Whether a record's confidence.overall is below ``threshold`` (None: the weights give no overall)."""
    c = (rec.get("confidence") or {}).get("overall")
    return None if c is None else bool(float(c) < threshold)


def report_low_confidence(records: list[dict], threshold: float, out: Path | None, console) -> None:
    """The end of a run with --min-confidence: how many answers need a look, those listed (a folder run with
    --out: in ``<out>.low_confidence.txt``, written atomically, one ``image<TAB>confidence`` per line)."""
    from ..io import write_text_atomic

    low = [r for r in records if is_low_confidence(r, threshold)]
    unknown = sum(is_low_confidence(r, threshold) is None for r in records)
    msg = f"{len(low)} of {len(records)} answers have confidence below {threshold:g}: check them by eye"
    if unknown:
        msg += f" ({unknown} without a calibrated confidence: these weights ship no calibration)"
    if out is not None:
        path = out.with_name(out.name + ".low_confidence.txt")
        lines = [f"# confidence.overall < {threshold:g} ({len(low)} of {len(records)} records of {out.name})"]
        lines += [f"{r['image']}\t{float(r['confidence']['overall']):.4f}" for r in low]
        write_text_atomic(path, "\n".join(lines) + "\n")
        msg += f"; listed in {path}"
    console.print(msg)
    if out is None:
        for r in low[:50]:
            console.print(f"  low confidence {float(r['confidence']['overall']):.2f}: {r['image']}")


def report_not_found(records: list[dict], single: bool, console) -> None:
    """The photos whose object was not found (``"found": false``), one line each, on stderr."""
    lost = [r for r in records if r.get("found") is False]
    if not lost:
        return
    if not single:
        console.print(f"{len(lost)} of {len(records)} photos: the object was not found (their poses are of the best "
                      "candidate box; pass --bbox):")
    for r in lost:
        print(f"not found: {r['image']}: {r['localisation']['reason']}", file=sys.stderr)


def list_images(path: Path):
    """(image files, skipped non-image files) of a folder, sorted; or the one file."""
    from ..images import IMAGE_SUFFIXES, ImageError

    if not path.exists():
        raise ImageError(f"{path}: no such file or folder")
    if path.is_file():
        return [path], []
    files = sorted(p for p in path.iterdir() if p.is_file() and not p.name.startswith("."))
    images = [p for p in files if p.suffix.lower() in IMAGE_SUFFIXES]
    if not images:
        raise ImageError(f"{path}: no images in this folder (looked for {', '.join(IMAGE_SUFFIXES)})")
    return images, [p for p in files if p.suffix.lower() not in IMAGE_SUFFIXES]


def image_batches(files, batch_size, max_pixels):
    """Chunks of at most batch_size files and, past the first file, at most max_pixels pixels in all
    (read from the headers): a batch of big photos holds no more decoded pixels than one such photo."""
    from ..images import header_pixels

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


def check_resumable(out, previous: list[dict], mesh_sha256: str, weights_id: dict) -> None:
    """Refuse to add records to a JSON Lines file that holds records of another mesh or weights."""
    from ..errors import PfsError

    for r in previous:
        w = r.get("weights") if isinstance(r.get("weights"), dict) else {}
        if r.get("mesh_sha256") != mesh_sha256 or w.get("sha256") != weights_id.get("sha256"):
            raise PfsError(f"--out {out}: holds records of another mesh or other weights ({r.get('image')}); "
                           "pass --overwrite to start it afresh, or choose another --out")
