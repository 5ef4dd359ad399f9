"""``python -m weights_tools``: verify, inspect and convert pfs weight files.

Errors print one line on stderr and exit with code 1 (no traceback). Heavy
imports (torch) happen inside the commands, so ``--help`` is fast.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Optional

import typer

app = typer.Typer(
    add_completion=False,
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    help="Verify, inspect and convert pfs weight files (see docs/WEIGHTS.md).",
)


def _fail(error: Exception) -> None:
    message = " ".join(str(error).split())  # one line
    typer.echo(f"error: {message}", err=True)
    raise typer.Exit(code=1)


@app.command()
def verify(
    file: Annotated[Optional[str], typer.Argument(help="Weight file (.pt) or shipped name; default: the shipped default weights.")] = None,
) -> None:
    """Check a weight file's sha256 against its manifest and load it strictly."""
    from pfs_cli.weights import WeightsError, count_parameters, load_weights

    try:
        loaded = load_weights(file, device="cpu", verify_hash=True)
    except (WeightsError, OSError) as e:
        _fail(e)
    wid = loaded.id
    typer.echo(f"ok: {loaded.path} name={wid.name} sha256={wid.sha256} "
               f"parameters={count_parameters(loaded.model)} (hash checked, strict load)")
    if loaded.comparator is not None:
        entry = loaded.manifest["refine_comparator"]
        typer.echo(f"ok: {loaded.path.parent / entry['file']} refinement comparator sha256={entry['sha256']} "
                   f"parameters={count_parameters(loaded.comparator)} (hash checked, strict load)")
    if loaded.calibration is not None:
        entry = loaded.manifest["confidence"]
        models = ", ".join(k for k in ("refined", "network") if getattr(loaded.calibration, k) is not None)
        typer.echo(f"ok: {loaded.path.parent / entry['file']} confidence calibration sha256={entry['sha256']} "
                   f"models={models} (hash checked, validated)")


@app.command()
def inspect(
    file: Annotated[str, typer.Argument(help="Weight file (.pt) or shipped name.")],
    as_json: Annotated[bool, typer.Option("--json", help="Print one JSON object.")] = False,
) -> None:
    """Show a weight file's config, size, parameter count, provenance and metrics."""
    from pfs_cli.io import file_sha256
    from pfs_cli.weight_files import read_state_dict
    from pfs_cli.weights import COMPARATOR_KEY, WeightsError, count_parameters, read_manifest, resolve_weights

    try:
        path = resolve_weights(file)
        manifest = read_manifest(path)
        state = read_state_dict(path)
        sha = file_sha256(path)
    except (WeightsError, OSError) as e:
        _fail(e)
    info = {
        "path": str(path),
        "name": manifest.get("name"),
        "size_bytes": path.stat().st_size,
        "sha256": sha,
        "sha256_matches_manifest": sha == manifest.get("sha256"),
        "n_parameters": count_parameters(state),
        "n_tensors": len(state),
        "model_config": manifest.get("model_config"),
        "convention_id": manifest.get("convention_id"),
        "provenance": manifest.get("provenance"),
        "metrics": manifest.get("metrics"),
        "created_utc": manifest.get("created_utc"),
    }
    entry = manifest.get(COMPARATOR_KEY)
    if isinstance(entry, dict):  # the refinement comparator beside the network (docs/WEIGHTS.md)
        cpath = path.parent / str(entry.get("file", ""))
        info[COMPARATOR_KEY] = {
            "path": str(cpath),
            "present": cpath.is_file(),
            "sha256_matches_manifest": cpath.is_file() and file_sha256(cpath) == entry.get("sha256"),
            **{k: entry.get(k) for k in ("size_bytes", "first_block", "n_parameters", "storage_dtype", "provenance",
                                         "metrics", "created_utc")},
        }
    if as_json:
        typer.echo(json.dumps(info, indent=2))
        return
    for key, value in info.items():
        if isinstance(value, dict):
            typer.echo(f"{key}:")
            for k, v in value.items():
                typer.echo(f"  {k}: {json.dumps(v) if isinstance(v, (list, dict)) else v}")
        else:
            typer.echo(f"{key}: {value}")


@app.command("convert-original")
def convert_original_cmd(
    checkpoint: Annotated[Path, typer.Argument(help="The authors' .pth checkpoint (MultiView or PointCloud).")],
    out: Annotated[Path, typer.Option("--out", help="Output weight file (.pt); the manifest goes beside it.")],
    name: Annotated[Optional[str], typer.Option(help="Name recorded in the manifest (default: original-<stem>).")] = None,
) -> None:
    """Convert an original PoseFromShape checkpoint to a pfs weight file + manifest."""
    from pfs_cli.weights import WeightsError, read_manifest
    from weights_tools.convert import convert_original

    try:
        path = convert_original(checkpoint, out, name)
        manifest = read_manifest(path)
    except (WeightsError, OSError) as e:
        _fail(e)
    cfg = manifest["model_config"]
    typer.echo(f"wrote {path} (+ {path.with_suffix('.json').name}): name={manifest['name']} "
               f"encoder={cfg['encoder']} width={cfg['resnet_width']} view_feature_dim={cfg['view_feature_dim']} "
               f"sha256={manifest['sha256']}")


@app.command("fp16")
def fp16_cmd(
    file: Annotated[str, typer.Argument(help="Weight file (.pt) or shipped name.")],
    out: Annotated[Path, typer.Option("--out", help="Output weight file (.pt); the manifest goes beside it.")],
) -> None:
    """Re-save weights with float16 storage (half the size): same name, provenance and config."""
    from pfs_cli.weights import (CALIBRATION_KEY, COMPARATOR_KEY, WeightsError, load_weights, read_manifest,
                                 save_calibration, save_comparator, save_weights)

    try:
        src = load_weights(file, device="cpu", verify_hash=True)
        if Path(out).resolve() == Path(src.path).resolve():
            raise WeightsError(f"{out}: choose an output other than the input")
        prov = {**src.manifest.get("provenance", {}), "fp16_from_sha256": src.manifest["sha256"]}
        save_weights(src.model, out, src.manifest["name"], prov, src.manifest.get("metrics"), fp16=True)
        if src.comparator is not None:  # the refinement comparator goes along (it is float16 already)
            entry = src.manifest[COMPARATOR_KEY]
            save_comparator(src.comparator, out, entry.get("provenance", {}), entry.get("metrics"))
        if src.calibration is not None:  # and the confidence calibration (the same network, in float16)
            save_calibration(src.calibration, out, src.manifest[CALIBRATION_KEY].get("metrics"))
        manifest = read_manifest(out)
    except (WeightsError, OSError) as e:
        _fail(e)
    typer.echo(f"wrote {out}: {manifest['size_bytes'] / 1e6:.1f} MB (from {src.path.stat().st_size / 1e6:.1f} MB), "
               f"sha256={manifest['sha256']}")


def main() -> None:
    app(prog_name="python -m weights_tools")
