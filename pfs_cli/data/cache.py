"""The sample cache: its format, its :class:`CacheConfig`, and reading a built cache.

Per mesh one compressed ``samples/<mesh id>.npz`` (written atomically by :func:`pfs_cli.io.write_npz_atomic`):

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

The cache's three modules: this one (the format, the config, reading), :mod:`pfs_cli.data.cache_render`
(the renders of one mesh) and :mod:`pfs_cli.data.cache_build` (the build over worker processes, its
resume and failures, re-rendering the view grid).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pfs_cli.errors import PfsError

CACHE_VERSION = 1


class CacheError(PfsError):
    """A cache folder that cannot be used (other config, unreadable); the message says the fix."""


# CacheConfig fields added after caches were built, and the value that means "as before".
_OMITTED_WHEN_OFF = {"photo_light_prob": 0.0}
# Azimuth step of the view grid of every cache the shipped model was trained on (benchmarks/training.md:
# cache15; CacheConfig.wide: cache16-20): the default of CacheConfig.wide and of `pfs data build-cache`.
SHIPPED_VIEW_AZ_STEP_DEG = 15.0


@dataclass(frozen=True)
class CacheConfig:
    """What is rendered per mesh. Changing a field needs a new cache folder."""

    # Side of each grey grid view, px (the model's view_size_px; 64 = the CPU default).
    view_size_px: int = 64
    # Azimuth step of the view grid, degrees; must divide 60 (the model's view spacing). 5 = the paper's grid
    # (the Python default, which the synthetic test sets use); the CLI and CacheConfig.wide default to
    # SHIPPED_VIEW_AZ_STEP_DEG = 15, the shipped model's caches (3x fewer views to render and store).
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
    # Share of the colour queries lit like a photo (pfs_cli.data.cache_render._photo_lights): one strong key
    # light, little ambient light, a glossier material (highlights). 0 = every query has the random lights
    # of cache_render._randomise_lights (caches built before this field; left out of the digest at 0).
    photo_light_prob: float = 0.0

    @classmethod
    def wide(cls, **overrides) -> "CacheConfig":
        """Views at elevations -30, 0, 30 and 60 and query viewpoints spread wider than the defaults:
        half the elevations uniform in [-30, 88] (top-down photos: LM-O's median is 39 deg), in-plane
        N(0, 25) for 30% of queries, clipped at 75 (the session-4 model; benchmarks/trials.md)."""
        base = {"view_az_step_deg": SHIPPED_VIEW_AZ_STEP_DEG, "view_elevations_deg": (-30.0, 0.0, 30.0, 60.0), "elev_low_prob": 0.5,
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


# --- reading ---------------------------------------------------------------------------------------


def sample_path(cache_dir: str | os.PathLike, mesh_id: str) -> Path:
    return Path(cache_dir) / "samples" / f"{mesh_id}.npz"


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


def read_sample_meta(path: str | os.PathLike) -> dict:
    """The ``meta`` member of a sample npz (mesh id, sha256, up, faces, appearance of each query)."""
    with np.load(path, allow_pickle=False) as z:
        return json.loads(str(z["meta"]))
