"""Building a sample cache (:mod:`pfs_cli.data.cache` has the format): :func:`build_cache` renders every
mesh of some manifests in spawn worker processes, resumable and kill-safe, with the failing meshes in
``failures.jsonl``; :func:`rerender_view_grid` re-renders only the view grid of a finished cache.
"""

from __future__ import annotations

import concurrent.futures as cf
import dataclasses
import json
import multiprocessing as mp
import os
import sys
import time
import traceback
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pfs_cli.io import remove_temp_files, write_npz_atomic, write_text_atomic

from .cache import CACHE_VERSION, RERENDER_KEY, CacheConfig, CacheError, load_cache_config, sample_path
from .cache_render import close_shared_renderer, render_mesh_samples, render_view_grid, shared_renderer


# --- workers -------------------------------------------------------------------------------------------

_WORKER: dict = {}


def _worker_init(cfg_dict: dict, samples_dir: str, lp_threads: int):
    os.environ.setdefault("LP_NUM_THREADS", str(lp_threads))  # before any GL import (spawn: fresh process)
    _WORKER["cfg"] = CacheConfig.from_dict(cfg_dict)
    _WORKER["dir"] = Path(samples_dir)
    import atexit

    atexit.register(close_shared_renderer)


def _worker_task(entry: dict) -> dict:
    t0 = time.perf_counter()
    try:
        arrays = render_mesh_samples(entry, _WORKER["cfg"])
        size = write_npz_atomic(_WORKER["dir"] / f"{entry['id']}.npz", arrays)
    except Exception as e:
        close_shared_renderer()  # a GL error can leave the context unusable
        return {"id": entry["id"], "ok": False, "reason": f"{type(e).__name__}: {str(e)[:300]}",
                "trace": traceback.format_exc(limit=3)[-800:]}
    return {"id": entry["id"], "ok": True, "bytes": size, "seconds": time.perf_counter() - t0,
            "n_views": int(arrays["views"].shape[0] * arrays["views"].shape[1])}


def _check_config(cache_dir: Path, cfg: CacheConfig, manifests) -> None:
    info = cache_dir / "cache.json"
    if info.exists():
        try:
            old = json.loads(info.read_text())
        except (OSError, json.JSONDecodeError) as e:
            raise CacheError(f"{info}: unreadable ({e}); remove the file to rebuild") from None
        if old.get("config_digest") != cfg.digest():
            raise CacheError(f"{cache_dir}: was built with another cache config ({old.get('config')}); "
                             f"use a new cache folder or the same options")
        return
    cache_dir.mkdir(parents=True, exist_ok=True)
    write_text_atomic(info, json.dumps({"version": CACHE_VERSION, "config": cfg.to_dict(), "config_digest": cfg.digest(),
                                        "manifests": [str(m) for m in manifests]}, indent=1))


def _read_failures(path: Path) -> dict[str, str]:
    out = {}
    if path.exists():
        for line in path.read_text().splitlines():
            try:
                d = json.loads(line)
                out[d["id"]] = d["reason"]
            except (json.JSONDecodeError, KeyError):
                continue
    return out


@dataclass
class BuildReport:
    """What a build did."""

    done: int  # meshes rendered by this run
    skipped_existing: int  # already in the cache
    failed: list[dict]  # {"id", "reason"} of this run (and earlier ones not retried)
    seconds: float
    bytes_written: int
    total_in_cache: int

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def build_cache(manifests, cache_dir: str | os.PathLike, config: CacheConfig | None = None, workers: int = 2,
                splits=("train", "val", "novel"), limit: int | None = None, retry_failed: bool = False,
                progress: bool | None = None, lp_threads: int = 1) -> BuildReport:
    """Render the sample cache of every mesh of ``manifests`` (paths) in ``splits``.

    ``workers``: spawn worker processes (0 = in this process, for debugging). Resumable: meshes
    with a finished npz are skipped, meshes in failures.jsonl too unless ``retry_failed``.
    ``progress``: rich progress bar (default: only on a terminal).
    """
    from .corpora import load_manifests

    cfg = config or CacheConfig()
    cache_dir = Path(cache_dir)
    entries = [e for e in load_manifests(manifests) if e.split in splits]
    if limit:
        entries = entries[:limit]
    _check_config(cache_dir, cfg, manifests)
    samples = cache_dir / "samples"
    samples.mkdir(parents=True, exist_ok=True)
    remove_temp_files(samples)  # left by a killed build
    fail_path = cache_dir / "failures.jsonl"
    old_fail = _read_failures(fail_path)
    if retry_failed and old_fail:
        fail_path.unlink()
        old_fail = {}
    todo, existing = [], 0
    for e in entries:
        if sample_path(cache_dir, e.id).exists():
            existing += 1
        elif e.id not in old_fail:
            todo.append(dataclasses.asdict(e))
    failed = [{"id": k, "reason": v} for k, v in old_fail.items() if any(e.id == k for e in entries)]
    t0 = time.perf_counter()
    done, nbytes = 0, 0
    show = sys.stderr.isatty() if progress is None else progress

    def record(res: dict):
        nonlocal done, nbytes
        if res["ok"]:
            done += 1
            nbytes += res["bytes"]
        else:
            failed.append({"id": res["id"], "reason": res["reason"]})
            with open(fail_path, "a") as f:
                f.write(json.dumps({"id": res["id"], "reason": res["reason"]}) + "\n")

    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    console = Console(stderr=True)
    with Progress(TextColumn("rendering"), BarColumn(), MofNCompleteColumn(), TimeRemainingColumn(),
                  TextColumn("{task.fields[last]}"), console=console, disable=not show, transient=False) as bar:
        task = bar.add_task("cache", total=len(todo), last="")
        if workers <= 0:
            _worker_init(cfg.to_dict(), str(samples), lp_threads)
            for e in todo:
                res = _worker_task(e)
                record(res)
                bar.update(task, advance=1, last=res["id"])
        else:
            # A dying worker (e.g. a GL crash on one mesh) breaks the whole pool, and we cannot tell which
            # of the meshes in flight killed it: they become suspects, re-run one at a time in a fresh pool;
            # a suspect that breaks a pool alone is the culprit and is recorded as failed. Pools that break
            # without finishing anything, several in a row, mean the workers cannot run at all.
            pending, suspects = list(reversed(todo)), []
            empty_breaks, crashed = 0, []
            while pending or suspects:
                ctx = mp.get_context("spawn")
                completed_here = 0
                with cf.ProcessPoolExecutor(workers, mp_context=ctx, initializer=_worker_init,
                                            initargs=(cfg.to_dict(), str(samples), lp_threads)) as pool:
                    inflight: dict = {}
                    broken = suspect_mode = False
                    while (pending or suspects or inflight) and not broken:
                        if not inflight:
                            suspect_mode = bool(suspects)
                        src, limit = (suspects, 1) if suspect_mode else (pending, 2 * workers)
                        while src and len(inflight) < limit:
                            e = src.pop()
                            inflight[pool.submit(_worker_task, e)] = e
                        finished, _ = cf.wait(list(inflight), return_when=cf.FIRST_COMPLETED)
                        for fut in finished:
                            try:
                                res = fut.result()
                            except cf.process.BrokenProcessPool:
                                broken = True
                                continue
                            inflight.pop(fut)
                            completed_here += 1
                            record(res)
                            bar.update(task, advance=1, last=res["id"])
                if broken:
                    empty_breaks = empty_breaks + 1 if completed_here == 0 else 0
                    if empty_breaks >= 4:
                        raise CacheError(
                            "the render worker processes die before finishing any mesh (spawn needs an importable "
                            "__main__: run from a script or `pfs`, not from stdin); try workers=0 to see the error")
                    if suspect_mode and len(inflight) == 1:
                        (e,) = inflight.values()
                        crashed.append({"id": e["id"], "ok": False, "reason": "its render worker process died "
                                        "(a crash in the renderer or out of memory)"})
                        bar.update(task, advance=1, last=e["id"])
                    else:
                        suspects.extend(inflight.values())
            for res in crashed:
                record(res)
    total = sum(1 for e in entries if sample_path(cache_dir, e.id).exists())
    return BuildReport(done, existing, failed, time.perf_counter() - t0, nbytes, total)


def rerender_view_grid(cache_dir: str | os.PathLike, manifests, view_elevations_deg) -> dict:
    """Re-render only the grey view grid of every sample of a finished cache at ``view_elevations_deg``.

    The query renders (and so a test set composed from them) stay as they are; the views of the
    elevations already there come out the same (the grid is deterministic). Each npz is replaced
    atomically; until the last one is done, ``cache.json`` marks the cache as mixed and
    :func:`load_cache_config` refuses it, so a killed run is never read half-done, only run again.
    """
    from pfs_cli.mesh import load_mesh

    from .corpora import load_manifests

    cache_dir = Path(cache_dir)
    info = cache_dir / "cache.json"
    target = [float(e) for e in view_elevations_deg]
    try:
        rec = json.loads(info.read_text())
    except (OSError, json.JSONDecodeError):
        load_cache_config(cache_dir)  # raises its one-line error for a missing or unreadable cache.json
        raise
    if rec.get(RERENDER_KEY) not in (None, target):
        raise CacheError(f"{cache_dir}: an unfinished rerender-views was for elevations {rec[RERENDER_KEY]}; "
                         "finish that one first")
    if RERENDER_KEY not in rec:
        load_cache_config(cache_dir)  # checks the recorded config
        rec[RERENDER_KEY] = target
        write_text_atomic(info, json.dumps(rec, indent=1))  # readers refuse the cache until the end
    cfg = dataclasses.replace(CacheConfig.from_dict(rec["config"]), view_elevations_deg=tuple(target))
    entries = {e.id: e for e in load_manifests(manifests)}
    renderer, done, t0 = shared_renderer(), 0, time.perf_counter()
    try:
        for path in sorted((cache_dir / "samples").glob("*.npz")):
            with np.load(path, allow_pickle=False) as z:
                arrays = {k: z[k] for k in z.files}
            if [float(e) for e in arrays["view_elevations_deg"]] == target:
                continue  # done by an earlier, interrupted run
            meta = json.loads(str(arrays["meta"]))
            if meta["id"] not in entries:
                raise CacheError(f"{path}: mesh {meta['id']} is not in the given manifests")
            mesh = load_mesh(entries[meta["id"]].path, up=meta["up"])
            if mesh.sha256 != meta["sha256"]:
                raise CacheError(f"{path}: the mesh file of {meta['id']} changed since the cache was built")
            renderer.forget()
            arrays["views"] = render_view_grid(renderer, mesh, cfg)
            arrays["view_elevations_deg"] = np.asarray(cfg.view_elevations_deg, np.float32)
            meta["cache_config"] = cfg.digest()
            arrays["meta"] = np.array(json.dumps(meta))
            write_npz_atomic(path, arrays)
            done += 1
    finally:
        close_shared_renderer()
    rec.pop(RERENDER_KEY)
    rec.update(config=cfg.to_dict(), config_digest=cfg.digest())
    write_text_atomic(info, json.dumps(rec, indent=1))
    return {"rerendered": done, "seconds": time.perf_counter() - t0, "view_elevations_deg": list(cfg.view_elevations_deg)}
