"""The sample cache: per mesh, a grey view grid and query renders, built once and reused.

Per mesh one compressed ``samples/<mesh id>.npz`` (written atomically: temp + ``os.replace``):

* ``views``: ``(E, A, S, S) uint8``, grey renders (the paper's view style, :meth:`Renderer.render_views`,
  tight crop) at elevations ``view_elevations_deg`` (E) x azimuths ``k * az_step`` (A = 360 / step,
  72 at 5 deg), elevation-major. Shape azimuth randomisation by ``k`` steps is then an index
  shift (see :mod:`pfs_cli.data.dataset`). Stored single-channel (the grey style has R = G = B).
* ``q{j}_color`` ``(R, R, 3) uint8``, ``q{j}_grey`` ``(R, R) uint8``, ``q{j}_mask`` ``(R, R) bool``: query j
  rendered at viewpoint ``q_viewpoints[j]`` (azimuth, elevation, in-plane, degrees, pfs-v1), once
  with a random appearance (own texture / tint / noise colours / procedural texture, random
  lights) and once in the grey view style (for curriculum level 0). The object's origin (bbox
  centre) projects to the image centre, so the viewpoint is also the allocentric one; the
  bounding sphere covers ``object_fill`` of the side, so a box jitter has real pixels around it.
  One member per query: a sample decompresses only what it uses.
* ``points``: ``(P, 3) float16`` surface points (norm frame).
* ``meta``: JSON (mesh id, sha256, up, faces, appearance of each query, cache config hash).

``cache.json`` records the :class:`CacheConfig`; ``failures.jsonl`` the meshes that failed and why.
A build is resumable and kill-safe: finished meshes are skipped, a killed build leaves no
half file (temp files are removed at the next start).
"""

from __future__ import annotations

import concurrent.futures as cf
import dataclasses
import hashlib
import io
import json
import math
import multiprocessing as mp
import os
import sys
import time
import traceback
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pfs_cli.errors import PfsError

CACHE_VERSION = 1
# Test hook: "<mesh id>" makes that mesh raise after its views are rendered; "crash:<mesh id>" kills the
# worker process there (as a segfaulting GL driver would).
FAULT_ENV = "PFS_CACHE_FAULT"


class CacheError(PfsError):
    """A cache folder that cannot be used (other config, unreadable); the message says the fix."""


# CacheConfig fields added after caches were built, and the value that means "as before".
_OMITTED_WHEN_OFF = {"photo_light_prob": 0.0}


@dataclass(frozen=True)
class CacheConfig:
    """What is rendered per mesh. Changing a field needs a new cache folder."""

    # Side of each grey grid view, px (the model's view_size_px; 64 = the CPU default).
    view_size_px: int = 64
    # Azimuth step of the view grid, degrees; must divide 60 (the model's view spacing). 5 = the paper's grid.
    view_az_step_deg: float = 5.0
    # Elevations of the view grid, degrees (the model's view elevations).
    view_elevations_deg: tuple[float, ...] = (0.0, 30.0)
    # Query renders per mesh.
    n_queries: int = 16
    # Side of a query render, px: larger than the model's crop (128) so box jitter shows real pixels.
    query_render_px: int = 192
    # Range of the share of the render side covered by the bounding sphere.
    object_fill: tuple[float, float] = (0.45, 0.8)
    # Range of camera distances, in bounding-sphere radii (perspective strength).
    distance: tuple[float, float] = (2.2, 5.0)
    # Elevation distribution: with probability elev_low_prob N(elev_low_mean, elev_low_std) clipped to
    # elev_low_clip, else uniform in elev_wide (deg). Real photos: mostly low elevations.
    elev_low_prob: float = 0.8
    elev_low_mean: float = 12.0
    elev_low_std: float = 12.0
    elev_low_clip: tuple[float, float] = (-15.0, 70.0)
    elev_wide: tuple[float, float] = (-30.0, 85.0)
    # In-plane distribution: N(0, inplane_std) with probability inplane_small_prob, else N(0, inplane_wide_std),
    # clipped to +-inplane_clip (deg). Real photos: small in-plane.
    inplane_small_prob: float = 0.85
    inplane_std: float = 4.0
    inplane_wide_std: float = 15.0
    inplane_clip: float = 45.0
    # Surface points stored per mesh (the PC encoder samples n_points of them).
    n_points: int = 4096
    # Background / texture split used for the procedural textures of queries ('train'; 'test' for eval sets).
    texture_split: str = "train"
    # Seed of the per-mesh random streams (mixed with the mesh id).
    seed: int = 0
    # Share of the colour queries lit like a photo (:func:`_photo_lights`): one strong key light, little
    # ambient light, a glossier material (highlights). 0 = every query has the random lights of
    # :func:`_randomise_lights` (caches built before this field; left out of the digest at 0).
    photo_light_prob: float = 0.0

    @classmethod
    def wide(cls, **overrides) -> "CacheConfig":
        """Views at elevations -30, 0, 30 and 60 and query viewpoints spread wider than the defaults:
        half the elevations uniform in [-30, 88] (top-down photos: LM-O's median is 39 deg), in-plane
        N(0, 25) for 30% of queries, clipped at 75 (the session-4 model; benchmarks/trials.md)."""
        base = {"view_az_step_deg": 15.0, "view_elevations_deg": (-30.0, 0.0, 30.0, 60.0), "elev_low_prob": 0.5,
                "elev_wide": (-30.0, 88.0), "inplane_small_prob": 0.7, "inplane_wide_std": 25.0, "inplane_clip": 75.0}
        return cls(**{**base, **overrides})

    def __post_init__(self):
        object.__setattr__(self, "view_elevations_deg", tuple(float(e) for e in self.view_elevations_deg))
        object.__setattr__(self, "object_fill", tuple(float(v) for v in self.object_fill))
        object.__setattr__(self, "distance", tuple(float(v) for v in self.distance))
        object.__setattr__(self, "elev_low_clip", tuple(float(v) for v in self.elev_low_clip))
        object.__setattr__(self, "elev_wide", tuple(float(v) for v in self.elev_wide))
        steps = 60.0 / self.view_az_step_deg
        if self.view_az_step_deg <= 0 or abs(steps - round(steps)) > 1e-9:
            raise ValueError(f"view_az_step_deg must divide 60, got {self.view_az_step_deg}")
        if len(self.distance) != 2 or not 1.0 < self.distance[0] <= self.distance[1]:
            raise ValueError(f"distance must be (min, max) radii with 1 < min <= max, got {self.distance}")
        if not 0.0 <= self.photo_light_prob <= 1.0:
            raise ValueError(f"photo_light_prob must be in [0, 1], got {self.photo_light_prob}")
        if self.n_queries < 1 or self.view_size_px < 8 or self.query_render_px < 16:
            raise ValueError("n_queries >= 1, view_size_px >= 8 and query_render_px >= 16 are needed")

    @property
    def n_azimuths(self) -> int:
        return int(round(360.0 / self.view_az_step_deg))

    @property
    def grid_azimuths_deg(self) -> np.ndarray:
        return np.arange(self.n_azimuths) * self.view_az_step_deg

    def to_dict(self) -> dict:
        d = {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(self).items()}
        for k, off in _OMITTED_WHEN_OFF.items():  # fields added later: at their "off" value, older caches
            if d[k] == off:                        # keep their config and digest
                del d[k]
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "CacheConfig":
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ValueError(f"unknown cache config field(s): {', '.join(unknown)}")
        return cls(**d)

    def digest(self) -> str:
        return hashlib.sha256(json.dumps(self.to_dict(), sort_keys=True).encode()).hexdigest()[:16]


# --- sampling --------------------------------------------------------------------------------------


def sample_viewpoint(rng, cfg: CacheConfig):
    """A random query viewpoint: azimuth uniform, elevation / in-plane as in photos (see CacheConfig)."""
    from pfs_cli.pose import Viewpoint

    a = rng.uniform(0.0, 360.0)
    if rng.random() < cfg.elev_low_prob:
        e = float(np.clip(rng.normal(cfg.elev_low_mean, cfg.elev_low_std), *cfg.elev_low_clip))
    else:
        e = rng.uniform(*cfg.elev_wide)
    std = cfg.inplane_std if rng.random() < cfg.inplane_small_prob else cfg.inplane_wide_std
    i = float(np.clip(rng.normal(0.0, std), -cfg.inplane_clip, cfg.inplane_clip))
    return Viewpoint(a, e, i)


def query_intrinsics(size: int, distance: float, fill: float):
    """Square intrinsics in which the unit bounding sphere at ``distance`` spans ``fill`` of the side."""
    from pfs_cli.camera import Intrinsics

    half = math.tan(math.asin(min(1.0, 1.0 / distance)))  # tangent of the sphere's angular radius
    fov = 2.0 * math.degrees(math.atan(half / fill))
    return Intrinsics.from_fov(size, size, fov)


def appearance_variant(mesh, rng, split: str = "train"):
    """A copy of ``mesh`` with a random appearance; returns ``(mesh copy, kind)``.

    kinds: 'own' (the file's texture / colours), 'tint' (one flat colour), 'noise' (smooth
    3D colour noise), 'texture' (a procedural image on triplanar UVs).
    """
    import trimesh
    from PIL import Image

    from .backgrounds import texture
    from .procedural import triplanar_uv

    r = rng.random()
    if mesh.has_color and r < 0.4:
        kind = "own"
    else:
        kind = ("tint", "noise", "texture")[int(rng.integers(3))]
    tm = mesh.trimesh.copy()
    if kind == "tint":
        c = np.append(rng.integers(20, 256, size=3), 255).astype(np.uint8)
        tm.visual = trimesh.visual.ColorVisuals(tm, vertex_colors=np.tile(c, (len(tm.vertices), 1)))
    elif kind == "noise":
        v = np.asarray(tm.vertices)
        cols = np.zeros((len(v), 3))
        base = rng.integers(20, 256, size=3)
        for ch in range(3):
            w = rng.normal(scale=rng.uniform(1, 6), size=3)
            cols[:, ch] = base[ch] * (0.6 + 0.4 * np.sin(v @ w + rng.uniform(0, 6)))
        vc = np.hstack([cols.clip(0, 255), np.full((len(v), 1), 255)]).astype(np.uint8)
        tm.visual = trimesh.visual.ColorVisuals(tm, vertex_colors=vc)
    elif kind == "texture":
        img = Image.fromarray(texture(rng, 128, split))
        tm.visual = trimesh.visual.TextureVisuals(uv=triplanar_uv(tm), image=img)
    return dataclasses.replace(mesh, trimesh=tm, has_color=True), kind


def _randomise_lights(rng):
    """Random lights of a colour query (a :class:`pfs_cli.render.Lighting`): random strengths and colours
    of the renderer's two camera lights, a random ambient level and, 70% of the time, one more light
    fixed in the object frame."""
    from pfs_cli.render import Light, Lighting

    warm = rng.uniform(-0.15, 0.15)
    camera_lights = [Light(scale, np.clip(np.array([1.0 + warm, 1.0, 1.0 - warm]) * rng.uniform(0.85, 1.0, 3), 0, 1))
                     for scale in (rng.uniform(0.4, 2.2), rng.uniform(0.0, 2.0))]
    ambient = np.full(3, rng.uniform(0.1, 0.6))
    object_lights = ()
    if rng.random() < 0.7:
        d = rng.normal(size=3)
        d[2] = abs(d[2]) + 0.3  # from above, mostly
        object_lights = (Light(rng.uniform(0.5, 2.5), from_obj=d),)
    return Lighting(ambient, *camera_lights, object_lights=object_lights)


def _photo_lights(rng):
    """Photo-like lights of a colour query (a :class:`pfs_cli.render.Lighting`): one strong key light from
    above (object frame), a weak fill along the camera, little ambient light, and a glossier material, so
    that the query has hard shading and specular highlights (a lab photo under one lamp) rather than the
    even light of the views."""
    from pfs_cli.render import Light, Lighting

    fill = Light(rng.uniform(0.2, 0.9))  # along the camera
    ambient = np.full(3, rng.uniform(0.05, 0.25))
    d = rng.normal(size=3)
    d[2] = abs(d[2]) + 0.5  # from above: object frame z is up
    warm = rng.uniform(-0.1, 0.1)
    colour = np.clip(np.array([1.0 + warm, 1.0, 1.0 - warm]), 0, 1)
    key = Light(rng.uniform(2.5, 5.0), colour, from_obj=d)
    roughness, metallic = float(rng.uniform(0.2, 0.6)), float(rng.uniform(0.0, 0.4))
    return Lighting(ambient, fill, Light(0.0), object_lights=(key,), roughness=roughness, metallic=metallic)


# --- one mesh -----------------------------------------------------------------------------------------

_RENDERER = None


def _renderer():
    global _RENDERER
    if _RENDERER is None:
        from pfs_cli.render import Renderer

        _RENDERER = Renderer()
    return _RENDERER


def _close_renderer():
    global _RENDERER
    if _RENDERER is not None:
        _RENDERER.close()
        _RENDERER = None


def mesh_rng(cfg: CacheConfig, mesh_id: str) -> np.random.Generator:
    return np.random.default_rng([cfg.seed, int(hashlib.sha256(mesh_id.encode()).hexdigest()[:12], 16)])


def render_view_grid(renderer, mesh, cfg: CacheConfig) -> np.ndarray:
    """``(E, A, S, S) uint8`` grey grid views (elevation-major)."""
    views, _ = renderer.render_views(mesh, cfg.view_size_px, elevations_deg=cfg.view_elevations_deg,
                                     azimuths_deg=tuple(float(a) for a in cfg.grid_azimuths_deg), style="grey")
    return views[..., 0].reshape(len(cfg.view_elevations_deg), cfg.n_azimuths, cfg.view_size_px, cfg.view_size_px)


def render_mesh_samples(entry: dict, cfg: CacheConfig, renderer=None) -> dict[str, np.ndarray]:
    """Render everything of one manifest entry (a :class:`MeshEntry` as dict); returns the npz members."""
    from pfs_cli.mesh import load_mesh
    from pfs_cli.pose import viewpoint_to_rotation

    renderer = renderer or _renderer()
    rng = mesh_rng(cfg, entry["id"])
    mesh = load_mesh(entry["path"], up=entry["up"])
    # Renderer caches scenes by id(mesh); a freed mesh's id can be reused by the next mesh, which would
    # then be drawn with the old geometry. Start every mesh with an empty scene cache.
    renderer.forget()
    out: dict[str, np.ndarray] = {"views": render_view_grid(renderer, mesh, cfg)}
    out["view_elevations_deg"] = np.asarray(cfg.view_elevations_deg, np.float32)
    out["view_azimuths_deg"] = cfg.grid_azimuths_deg.astype(np.float32)
    if os.environ.get(FAULT_ENV) == entry["id"]:
        raise RuntimeError(f"fault injected by {FAULT_ENV} after the views of {entry['id']}")
    if os.environ.get(FAULT_ENV) == f"crash:{entry['id']}":
        os._exit(3)
    vps, kinds = [], []
    size = cfg.query_render_px
    for j in range(cfg.n_queries):
        vp = sample_viewpoint(rng, cfg)
        d = rng.uniform(*cfg.distance)
        intr = query_intrinsics(size, d, rng.uniform(*cfg.object_fill))
        R, t = viewpoint_to_rotation(vp), np.array([0.0, 0.0, d])
        variant, kind = appearance_variant(mesh, rng, cfg.texture_split)
        # no draw when photo_light_prob is 0: caches built before it get the same queries
        if cfg.photo_light_prob > 0 and rng.random() < cfg.photo_light_prob:
            lighting = _photo_lights(rng)
            kind += "+photo"
        else:
            lighting = _randomise_lights(rng)
        col = renderer.render(variant, R, t, intr, style="color", lighting=lighting)
        grey = renderer.render(mesh, R, t, intr, style="grey")
        out[f"q{j}_color"] = col.color
        out[f"q{j}_grey"] = grey.color[..., 0]
        out[f"q{j}_mask"] = grey.mask
        vps.append([vp.azimuth_deg, vp.elevation_deg, vp.inplane_deg])
        kinds.append(kind)
        renderer.forget(variant)  # variants are single-use
    out["q_viewpoints"] = np.asarray(vps, np.float32)
    out["points"] = mesh.sample_points(cfg.n_points, seed=int(rng.integers(1 << 31))).astype(np.float16)
    meta = {"id": entry["id"], "sha256": mesh.sha256, "up": entry["up"], "faces": int(len(mesh.faces)),
            "category": entry.get("category"), "appearance": kinds, "cache_config": cfg.digest()}
    out["meta"] = np.array(json.dumps(meta))
    renderer.forget()
    return out


def write_npz_atomic(path: Path, arrays: dict[str, np.ndarray]) -> int:
    """np.savez_compressed to a temp file, then os.replace; returns the size in bytes."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    try:
        with open(tmp, "wb") as f:
            np.savez_compressed(f, **arrays)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return path.stat().st_size


# --- workers -------------------------------------------------------------------------------------------

_WORKER: dict = {}


def _worker_init(cfg_dict: dict, samples_dir: str, lp_threads: int):
    os.environ.setdefault("LP_NUM_THREADS", str(lp_threads))  # before any GL import (spawn: fresh process)
    _WORKER["cfg"] = CacheConfig.from_dict(cfg_dict)
    _WORKER["dir"] = Path(samples_dir)
    import atexit

    atexit.register(_close_renderer)


def _worker_task(entry: dict) -> dict:
    t0 = time.perf_counter()
    try:
        arrays = render_mesh_samples(entry, _WORKER["cfg"])
        size = write_npz_atomic(_WORKER["dir"] / f"{entry['id']}.npz", arrays)
    except Exception as e:
        _close_renderer()  # a GL error can leave the context unusable
        return {"id": entry["id"], "ok": False, "reason": f"{type(e).__name__}: {str(e)[:300]}",
                "trace": traceback.format_exc(limit=3)[-800:]}
    return {"id": entry["id"], "ok": True, "bytes": size, "seconds": time.perf_counter() - t0,
            "n_views": int(arrays["views"].shape[0] * arrays["views"].shape[1])}


def sample_path(cache_dir: str | os.PathLike, mesh_id: str) -> Path:
    return Path(cache_dir) / "samples" / f"{mesh_id}.npz"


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
    tmp = info.with_name(f".{info.name}.tmp{os.getpid()}")
    tmp.write_text(json.dumps({"version": CACHE_VERSION, "config": cfg.to_dict(), "config_digest": cfg.digest(),
                               "manifests": [str(m) for m in manifests]}, indent=1))
    os.replace(tmp, info)


RERENDER_KEY = "rerender_in_progress"  # cache.json: target elevations of an unfinished rerender_view_grid


def load_cache_config(cache_dir: str | os.PathLike) -> CacheConfig:
    info = Path(cache_dir) / "cache.json"
    try:
        rec = json.loads(info.read_text())
        if RERENDER_KEY in rec:  # its samples mix two view grids: reading them would pick wrong elevations
            raise CacheError(f"{cache_dir}: `pfs data rerender-views` did not finish; run it again with "
                             f"--view-elevations={','.join(f'{e:g}' for e in rec[RERENDER_KEY])}")
        return CacheConfig.from_dict(rec["config"])
    except FileNotFoundError:
        raise CacheError(f"{cache_dir}: no cache.json; build the cache first (`pfs data build-cache`)") from None
    except (OSError, json.JSONDecodeError, KeyError, ValueError) as e:
        raise CacheError(f"{info}: unreadable cache description ({e})") from None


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
    for tmp in samples.glob(".*.tmp*"):  # left by a killed build
        tmp.unlink(missing_ok=True)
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


def read_sample_meta(path: str | os.PathLike) -> dict:
    with np.load(path, allow_pickle=False) as z:
        return json.loads(str(z["meta"]))


def npz_bytes(arrays: dict[str, np.ndarray]) -> int:
    """Size of the compressed npz of ``arrays`` (for benchmarks)."""
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    return buf.getbuffer().nbytes


def rerender_view_grid(cache_dir: str | os.PathLike, manifests, view_elevations_deg) -> dict:
    """Re-render only the grey view grid of every sample of a finished cache at ``view_elevations_deg``.

    The query renders (and so a test set composed from them) stay as they are; the views of the
    elevations already there come out the same (the grid is deterministic). Each npz is replaced
    atomically; until the last one is done, ``cache.json`` marks the cache as mixed and
    :func:`load_cache_config` refuses it, so a killed run is never read half-done, only run again.
    """
    from pfs_cli.mesh import load_mesh

    from .corpora import load_manifests

    from pfs_cli.io import write_text_atomic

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
    renderer, done, t0 = _renderer(), 0, time.perf_counter()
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
        _close_renderer()
    rec.pop(RERENDER_KEY)
    rec.update(config=cfg.to_dict(), config_digest=cfg.digest())
    write_text_atomic(info, json.dumps(rec, indent=1))
    return {"rerendered": done, "seconds": time.perf_counter() - t0, "view_elevations_deg": list(cfg.view_elevations_deg)}
