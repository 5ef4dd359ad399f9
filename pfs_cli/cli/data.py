"""`pfs data ...`: corpus manifests, the sample cache, test sets."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Annotated, Optional

import typer

from .app import boundary, data_app
from .options import DistanceOpt, parse_distance, parse_elevations, stderr_console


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
    from ..data.corpus_sources import build_corpora

    names = tuple(c for c in corpora.split(",") if c)
    paths = build_corpora(out, corpora=names, seed=seed, n_procedural=n_procedural, folders=tuple(folder or ()),
                          folder_up=folder_up)
    for name, p in paths.items():
        stderr_console().print(f"{name}: {p}")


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
    from ..data.corpora import Manifest, load_manifests, read_id_list, select_entries, write_manifest
    from ..errors import PfsError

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
    stderr_console().print(f"{len(entries)} meshes ({split_counts}) -> {out}")


@data_app.command("build-cache")
@boundary
def data_build_cache_cmd(
    manifests: Annotated[list[Path], typer.Argument(help="Corpus manifests (JSON).")],
    out: Annotated[Path, typer.Option("--out", "-o", help="Cache folder (resumable: finished meshes are kept).")],
    splits: Annotated[str, typer.Option(help="Manifest splits to render.")] = "train,val",
    workers: Annotated[int, typer.Option(help="Render worker processes (spawn).")] = 2,
    view_az_step: Annotated[Optional[float], typer.Option("--view-az-step", help="Azimuth step of the view grid, deg "
                            "(divides 60; default 15, the shipped model's caches: cache.SHIPPED_VIEW_AZ_STEP_DEG).")] = None,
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
    from ..data.cache import SHIPPED_VIEW_AZ_STEP_DEG, CacheConfig
    from ..data.cache_build import build_cache
    from ..errors import PfsError

    az_step = SHIPPED_VIEW_AZ_STEP_DEG if view_az_step is None else view_az_step
    kw = {"view_size_px": view_size, "view_az_step_deg": az_step, "n_queries": queries, "seed": seed,
          "photo_light_prob": photo_light}
    if view_elevations is not None:
        kw["view_elevations_deg"] = parse_elevations(view_elevations)
    if distance is not None:
        kw["distance"] = parse_distance(distance)
    try:
        cfg = CacheConfig.wide(**kw) if wide else CacheConfig(**kw)
    except ValueError as e:
        raise PfsError(str(e)) from None
    rep = build_cache([str(m) for m in manifests], out, config=cfg, workers=workers, splits=tuple(splits.split(",")),
                      limit=limit, retry_failed=retry_failed)
    d = rep.to_dict()
    stderr_console().print(f"{d['done']} meshes rendered, {d['skipped_existing']} already there, {len(d['failed'])} failed "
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
    from ..data.cache_build import rerender_view_grid

    rep = rerender_view_grid(cache, [str(m) for m in manifests], parse_elevations(view_elevations))
    stderr_console().print(f"{rep['rerendered']} meshes re-rendered at elevations {rep['view_elevations_deg']} "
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
    from ..evaluate.synthetic import build_synthetic_testset

    info = build_synthetic_testset([str(m) for m in manifests], out, queries_per_mesh=queries_per_mesh, seed=seed,
                                   max_meshes=max_meshes, workers=workers, splits=tuple(splits.split(",")),
                                   view_size_px=view_size, image_size_px=image_size,
                                   view_elevations_deg=parse_elevations(view_elevations),
                                   distance_radii=parse_distance(distance))
    stderr_console().print(f"test set: {info.get('n_samples')} samples of {info.get('n_meshes')} meshes in {out}")


@data_app.command("build-findset")
@boundary
def data_build_findset_cmd(
    manifests: Annotated[list[Path], typer.Argument(help="Corpus manifests (JSON).")],
    ids: Annotated[Path, typer.Option("--ids", help="The fixed list of mesh ids (benchmarks/sets/find-*.ids).")],
    out: Annotated[Path, typer.Option("--out", "-o", help="The set's folder (a BOP dataset).")],
    photos_per_mesh: Annotated[int, typer.Option("--photos-per-mesh", help="Photos with each mesh as the target.")] = 2,
    seed: Annotated[int, typer.Option(help="Seed of the placements, viewpoints, clutter and backgrounds.")] = 28,
    split: Annotated[str, typer.Option(help="Backgrounds and textures: test (held out: validation and test sets) "
                                       "or train (a set to train on).")] = "test",
    poses: Annotated[str, typer.Option(help="The targets' viewpoints: level (elevation -25..60 deg, in-plane within "
                                       "+-20) or handheld (looking down, 5..80 deg, half the photos turned up to "
                                       "+-90 deg in-plane, as LM-O's).")] = "level",
    appearance: Annotated[str, typer.Option(help="The targets' looks: random (own colours, tints, noise or textures; "
                                            "grey models) or own (the meshes' own colours, only meshes that have "
                                            "some; models with vertex colours; a random white balance a photo).")] = "random",
):
    """Render the "find the object" set: held-out meshes 40-200 px in 640x480 photos, with clutter (BOP format;
    score it with `pfs eval bop OUT --box detect`)."""
    from ..data.findset import APPEARANCES, POSES, SPLITS, build_findset
    from ..io import check_output_dir

    if photos_per_mesh < 1:
        from ..errors import PfsError

        raise PfsError(f"--photos-per-mesh {photos_per_mesh}: must be at least 1")
    if split not in SPLITS:
        from ..errors import PfsError

        raise PfsError(f"--split {split!r}: expected one of {', '.join(SPLITS)}")
    if poses not in POSES:
        from ..errors import PfsError

        raise PfsError(f"--poses {poses!r}: expected one of {', '.join(POSES)}")
    if appearance not in APPEARANCES:
        from ..errors import PfsError

        raise PfsError(f"--appearance {appearance!r}: expected one of {', '.join(APPEARANCES)}")
    check_output_dir(out, "--out")
    info = build_findset([str(m) for m in manifests], ids, out, photos_per_mesh=photos_per_mesh, seed=seed, split=split,
                         poses=poses, appearance=appearance)
    stderr_console().print(f"find set: {info['photos']} photos of {info['meshes']} meshes in {out}")
