"""Options and argument parsing shared by the commands (no command lives here)."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Annotated, Optional

import typer

UpOpt = Annotated[str, typer.Option("--up", help="The mesh file's up axis: x, y, z, -x, -y or -z.")]


JsonOpt = Annotated[bool, typer.Option("--json", help="Print the result as JSON on stdout (nothing else goes to stdout).")]


WeightsOpt = Annotated[
    Optional[str], typer.Option("--weights", "-w", help="Shipped weights name or a .pt file (default: pfs-mv-default).")
]


Bf16Opt = Annotated[bool, typer.Option("--bf16/--fp32", help="bfloat16 autocast on the CPU (faster; see benchmarks/).")]


TtaOpt = Annotated[bool, typer.Option("--tta/--no-tta", help="Average passes over shape azimuth shifts and mirrors "
                                      "(more accurate: benchmarks/accuracy.md; with the default 4 passes twice the view "
                                      "renders per mesh: benchmarks/speed.md).")]


TtaPassesOpt = Annotated[Optional[int], typer.Option(
    "--tta-passes", show_default=False, help="Test-time passes with --tta: 4 (shifts 0/30 x mirror) or 8 (shifts "
    "0/15/30/45 x mirror); 2 (shifts 0/30) or 1 (= --no-tta). Default: 4 with the refinement (as accurate as 8 there, "
    "half the shape-side work), 8 with --no-refine; embed-shape stores 8 (an embedding serves fewer).")]


RefineOpt = Annotated[bool, typer.Option("--refine/--no-refine", help="Refine each viewpoint against renders of the "
                                         "mesh made once per shape (the template bank, stored by embed-shape): every "
                                         "viewpoint is searched (more accurate: benchmarks/accuracy.md; about 0.2 s and "
                                         "2 renders per image on 2 cores, the bank about 2 s once: benchmarks/speed.md).")]


SymmetryOpt = Annotated[str, typer.Option("--symmetry", help="The shape's rotational symmetry: auto (detected "
                                           "from the mesh; an embedding's stored one), none, or a JSON FILE with "
                                           "BOP's symmetries_continuous / symmetries_discrete. A symmetric shape's "
                                           "record reports one canonical member (docs/OUTPUT.md).")]


DistanceOpt = Annotated[Optional[str], typer.Option(
    "--distance", help="Query camera distances MIN,MAX in bounding-sphere radii (default 2.2,5; far, e.g. 8,20: "
    "the weak perspective of most photos).")]


def stderr_console():
    from rich.console import Console

    return Console(stderr=True, highlight=False)


def floats(text: str, what: str) -> list[float]:
    from ..errors import PfsError

    try:
        vals = [float(v) for v in text.replace(" ", "").split(",") if v != ""]
    except ValueError:
        raise PfsError(f"{what}: expected comma-separated numbers, got {text!r}") from None
    if not vals:
        raise PfsError(f"{what}: expected at least one number, got {text!r}")
    return vals


def four_numbers(text: str, what: str) -> tuple[float, float, float, float]:
    from ..errors import PfsError

    vals = floats(text, what)
    if len(vals) != 4:
        raise PfsError(f"{what}: expected 4 numbers, got {len(vals)} in {text!r}")
    return tuple(vals)


def write_json_atomic(path: Path, obj) -> None:
    """Write JSON through a temporary file and a rename: never a half-written file."""
    from ..io import write_text_atomic

    write_text_atomic(path, json.dumps(obj, indent=2) + "\n")


RefineTranslationOpt = Annotated[bool, typer.Option(
    "--refine-translation/--no-refine-translation", help="With intrinsics: after the rotation, slide and scale the "
    "mesh's outline over the photo's edges to refine the box's translation (record: translation). Off by default: it "
    "helps when the rotation is right, not yet on average (benchmarks/trials.md); about 0.4 s a photo.")]


def make_predictor(weights, bf16, batch_size=32, tta=True, tta_passes=None, refine=True, refine_translation=False):
    from ..predict import Predictor
    from ..tta import predictor_tta

    p = Predictor(weights, bf16=bf16, batch_size=batch_size, tta=predictor_tta(tta, tta_passes), refine=refine,
                  refine_translation=refine_translation)
    warn_if_untrained(p)
    return p


def warn_if_untrained(predictor) -> None:
    """One warning line when the weights are a random initialisation or a smoke test."""
    if not predictor.trained:
        print(f"warning: weights {predictor.weights_id['name']} are {predictor.weights_id['kind']}: the poses are "
              "not meaningful", file=sys.stderr)


def intrinsics_option(text: str | None):
    """``fx,fy,cx,cy`` or a JSON file with fx, fy, cx, cy (or K) -> a function of the image size."""
    from ..camera import Intrinsics
    from ..errors import PfsError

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
        vals = four_numbers(text, "--intrinsics")
    if min(vals[0], vals[1]) <= 0:
        raise PfsError(f"--intrinsics: focal lengths must be positive, got {vals}")
    return lambda w, h: Intrinsics(vals[0], vals[1], vals[2], vals[3], w, h)


def parse_elevations(text: str) -> tuple[float, ...]:
    from ..errors import PfsError

    vals = tuple(floats(text, "--view-elevations"))
    if any(not -90.0 < v < 90.0 for v in vals) or len(set(vals)) != len(vals):
        raise PfsError(f"--view-elevations {text!r}: give distinct elevations strictly between -90 and 90 deg")
    return vals


def parse_distance(text: str | None) -> tuple[float, float] | None:
    """``--distance MIN,MAX``: the query cameras' distance range, in bounding-sphere radii."""
    from ..errors import PfsError

    if text is None:
        return None
    from ..data.cache import CacheConfig

    vals = tuple(floats(text, "--distance"))
    try:
        return CacheConfig(distance=vals).distance  # the one rule for the range: CacheConfig's own check
    except ValueError as e:
        raise PfsError(f"--distance {text!r}: {e}; give MIN,MAX in bounding-sphere radii") from None


def symmetry_option(text: str, per_object: bool = False, key=int):
    """``--symmetry``: "auto", "none", or the FILE's symmetries (one line per problem, before any work);
    ``per_object``: a file of objects keyed by ``key`` (int: BOP obj_ids, str: mesh ids)."""
    from ..predict.symmetric import parse_mode

    return parse_mode(text, per_object=per_object, key=key)


def pct(v):
    return "n/a" if v is None else f"{v:.1f}%"


def num(v):
    return "n/a" if v is None else f"{v:.1f}"
