"""Corpus manifests and splits: what the training and test sets are made of.

A manifest (JSON, one per corpus) lists per mesh ``id``, ``source`` (where it came from),
``path`` (the file to load), ``up``, ``licence``, ``category``, ``split``, ``faces``, and the
meshes skipped with the reason (e.g. NaN vertices). Splits are fixed by a seeded hash of
the mesh id (never by order): ``novel`` = the held-out test set (whole categories of
Sweet Home 3D: Vehicles, Characters; :data:`NOVEL_SHARE` of procedural and random_urdfs
shapes), ``val`` = held-out shapes of training categories (validation during training),
``train`` = the rest. Subsets of manifests: :func:`select_entries` (an id list or a seeded
count per split).

The corpora themselves (Sweet Home 3D, pybullet_data, procedural shapes, a user folder) are read
by :mod:`pfs_cli.data.corpus_sources`, which writes their manifests.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from pfs_cli.errors import PfsError
from pfs_cli.io import write_text_atomic

MANIFEST_VERSION = 1
NOVEL_CATEGORIES = ("Vehicles", "Characters")
NOVEL_SHARE = 0.15
VAL_SHARE = 0.05
SPLITS = ("train", "val", "novel")


class CorpusError(PfsError):
    """A corpus that cannot be read or is empty; the message names the folder and the fix."""


@dataclass
class MeshEntry:
    """One mesh of a corpus manifest."""

    id: str  # unique across corpora, file-name safe: "<corpus>-<...>"
    corpus: str  # sh3d / pybullet / procedural / folder name
    source: str  # where it comes from (zip + member, package path, seed)
    path: str  # the file to load with pfs_cli.mesh.load_mesh
    up: str  # up axis for load_mesh
    licence: str
    category: str
    split: str = "train"  # train / val / novel
    faces: int | None = None
    extra: dict = field(default_factory=dict)


@dataclass
class Manifest:
    """A corpus manifest: its meshes, the ones skipped and why, and how it was made."""

    corpus: str
    entries: list[MeshEntry]
    skipped: list[dict] = field(default_factory=list)  # {"source", "reason"}
    seed: int = 0
    created: str = ""
    version: int = MANIFEST_VERSION

    def split(self, name: str) -> list[MeshEntry]:
        return [e for e in self.entries if e.split == name]

    def counts(self) -> dict[str, int]:
        return {s: sum(e.split == s for e in self.entries) for s in SPLITS}

    def to_dict(self) -> dict:
        return {
            "version": self.version,
            "corpus": self.corpus,
            "seed": self.seed,
            "created": self.created,
            "counts": self.counts(),
            "entries": [asdict(e) for e in self.entries],
            "skipped": self.skipped,
        }


def write_manifest(manifest: Manifest, path: str | os.PathLike) -> Path:
    """Write a manifest JSON atomically (:func:`pfs_cli.io.write_text_atomic`)."""
    return write_text_atomic(Path(path), json.dumps(manifest.to_dict(), indent=1))


def load_manifest(path: str | os.PathLike) -> Manifest:
    p = Path(path)
    try:
        d = json.loads(p.read_text())
    except FileNotFoundError:
        raise CorpusError(f"{p}: no such manifest; write it with `pfs data build-corpora` (or `pfs data subset`)") from None
    except (OSError, json.JSONDecodeError) as e:
        raise CorpusError(f"{p}: not a readable manifest ({e})") from None
    if d.get("version") != MANIFEST_VERSION:
        raise CorpusError(f"{p}: manifest version {d.get('version')} (expected {MANIFEST_VERSION}); rebuild it")
    return Manifest(d["corpus"], [MeshEntry(**e) for e in d["entries"]], d.get("skipped", []), d.get("seed", 0),
                    d.get("created", ""), d["version"])


def load_manifests(paths) -> list[MeshEntry]:
    """All entries of several manifests; mesh ids must be unique."""
    out, seen = [], set()
    for p in paths:
        for e in load_manifest(p).entries:
            if e.id in seen:
                raise CorpusError(f"{p}: mesh id {e.id} is in two manifests")
            seen.add(e.id)
            out.append(e)
    return out


def read_id_list(path: str | os.PathLike) -> list[str]:
    """Mesh ids, one per line, in order; blank lines and ``#`` comments are skipped."""
    p = Path(path)
    try:
        lines = p.read_text().splitlines()
    except (OSError, UnicodeDecodeError) as e:
        raise CorpusError(f"{p}: not a readable id list ({e})") from None
    ids = [ln.split("#", 1)[0].strip() for ln in lines]
    ids = [i for i in ids if i]
    if not ids:
        raise CorpusError(f"{p}: no mesh ids in it (one id per line)")
    if len(set(ids)) != len(ids):
        dup = next(i for i in ids if ids.count(i) > 1)
        raise CorpusError(f"{p}: mesh id {dup} is listed twice")
    return ids


def select_entries(entries: list[MeshEntry], ids=None, counts: dict[str, int | None] | None = None,
                   max_faces: int | None = None, seed: int = 0) -> list[MeshEntry]:
    """A subset of manifest entries: the meshes of an id list, in its order, or a seeded random
    subset with ``counts[split]`` meshes of each named split (``None``: all of them; splits not
    named are left out) among those with at most ``max_faces`` faces, in manifest order.

    The fixed test and validation sets are id lists (``benchmarks/sets/``); training subsets
    are ``counts`` (docs/TRAINING.md)."""
    if ids is not None:
        by_id = {e.id: e for e in entries}
        missing = [i for i in ids if i not in by_id]
        if missing:
            raise CorpusError(f"{len(missing)} listed mesh ids are not in the manifests, e.g. {', '.join(missing[:3])}")
        return [by_id[i] for i in ids]
    if not counts:
        raise CorpusError("give an id list or the number of meshes per split (for example train=330)")
    pool = [e for e in entries if max_faces is None or (e.faces is not None and e.faces <= max_faces)]
    rng = np.random.default_rng(seed)
    chosen: set[str] = set()
    for split in sorted(counts):  # one draw per split, in a fixed order: the result depends on the seed only
        cand = [e for e in pool if e.split == split]
        n = counts[split]
        if n is None:
            chosen.update(e.id for e in cand)
            continue
        if n > len(cand):
            cap = f" with at most {max_faces} faces" if max_faces is not None else ""
            raise CorpusError(f"{n} {split} meshes asked for; the manifests have {len(cand)}{cap}")
        chosen.update(cand[i].id for i in rng.permutation(len(cand))[:n])
    return [e for e in entries if e.id in chosen]


# --- splits ------------------------------------------------------------------------------------


def hash_unit(key: str, seed: int = 0) -> float:
    """A fixed pseudo-random number in [0, 1) for a key and seed."""
    return int(hashlib.sha256(f"{seed}:{key}".encode()).hexdigest()[:12], 16) / float(16**12)


def assign_split(mesh_id: str, category: str, seed: int = 0, novel_share: float = 0.0,
                 val_share: float = VAL_SHARE, novel_categories=()) -> str:
    """Fixed split of one mesh: whole held-out categories, else a seeded hash share."""
    if category in novel_categories:
        return "novel"
    u = hash_unit(mesh_id, seed)
    if u < novel_share:
        return "novel"
    if u < novel_share + val_share:
        return "val"
    return "train"


# --- helpers of the corpus readers (pfs_cli.data.corpus_sources) -------------------------------


def timestamp() -> str:
    """Local time, ``YYYY-MM-DDTHH:MM:SS`` (a manifest's ``created``)."""
    return time.strftime("%Y-%m-%dT%H:%M:%S")


def slug(s: str) -> str:
    """``s`` made file-name safe (runs of other characters -> ``_``), for mesh ids."""
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", s).strip("_")


def validate_entries(entries: list[MeshEntry], skipped: list[dict]) -> list[MeshEntry]:
    """Load each mesh once (pfs_cli.mesh.load_mesh); failing ones move to ``skipped``."""
    from pfs_cli.mesh import MeshError, load_mesh

    ok = []
    for e in entries:
        try:
            m = load_mesh(e.path, up=e.up)
        except MeshError as err:
            skipped.append({"id": e.id, "source": e.source, "reason": str(err)})
            continue
        except Exception as err:  # a loader crash on one file must not stop the corpus
            skipped.append({"id": e.id, "source": e.source, "reason": f"{type(err).__name__}: {str(err)[:160]}"})
            continue
        e.faces = int(len(m.faces))
        ok.append(e)
    return ok
