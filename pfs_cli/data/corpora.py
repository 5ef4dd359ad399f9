"""Mesh corpora for training and the novel-object test set: loaders, manifests, splits.

Corpora (all offline):

* ``sh3d``: the Sweet Home 3D catalogues of the Debian package ``sweethome3d-furniture``
  (``/usr/share/sweethome3d/furniture/*.sh3f``, zip files). Each catalogue's
  ``PluginFurnitureCatalog.properties`` (latin-1) gives per entry N ``model#N`` (a path in
  the zip starting with '/'), ``category#N``, ``width#N`` / ``depth#N`` / ``height#N`` (cm)
  and, on some entries, ``modelRotation#N``: a row-major 3x3 ``M`` with
  ``p_yup = M @ p_file`` (checked against width/height/depth: :func:`check_sh3d_rotation`).
  A model's folder is extracted to the cache; when it has a rotation, a rotated copy of
  the OBJ (``*.pfs.obj``, vertices and normals turned, materials untouched) is written.
  Then every model is Y-up: ``up='y'``. Licence: the catalogue's ``license`` line.
* ``pybullet``: ``pybullet_data/random_urdfs/*/*.obj`` (1,000 blobs, Z up) and a
  curated list of the other meshes with their up axis (:data:`PYBULLET_OTHERS`). zlib.
* ``procedural``: :mod:`pfs_cli.data.procedural` shapes, written to the cache (Z up).
* ``folder``: any folder of meshes (recursive); category = first sub-folder name.

A manifest (JSON, one per corpus) lists per mesh ``id``, ``source`` (where it came from),
``path`` (the file to load), ``up``, ``licence``, ``category``, ``split``, ``faces``, and the
meshes skipped with the reason (e.g. NaN vertices). Splits are fixed by a seeded hash of
the mesh id (never by order): ``novel`` = the held-out test set (whole categories of
Sweet Home 3D: Vehicles, Characters; :data:`NOVEL_SHARE` of procedural and random_urdfs
shapes), ``val`` = held-out shapes of training categories (validation during training),
``train`` = the rest.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import time
import zipfile
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from pfs_cli.errors import PfsError

MANIFEST_VERSION = 1
DEFAULT_SH3D_DIR = "/usr/share/sweethome3d/furniture"
NOVEL_CATEGORIES = ("Vehicles", "Characters")
NOVEL_SHARE = 0.15
VAL_SHARE = 0.05
SPLITS = ("train", "val", "novel")

# pybullet_data meshes other than random_urdfs: relative path -> (up axis, category).
# Up axes chosen from the meshes' extents and their URDFs (lego's URDF turns it by +90 deg
# about x, i.e. the file is Y up); not checked one by one on renders.
PYBULLET_OTHERS = {
    "duck.obj": ("y", "toy"),
    "teddy2_VHACD_CHs.obj": ("y", "toy"),
    "objects/mug.obj": ("z", "kitchen"),
    "lego/lego.obj": ("y", "toy"),
    "domino/domino.obj": ("z", "toy"),
    "soccerball.obj": ("z", "toy"),
    "torus/torus_textured.obj": ("y", "primitive"),
    "stone.obj": ("z", "primitive"),
    "tray/tray_textured.obj": ("z", "kitchen"),
    "toys/shape_sorter.obj": ("z", "toy"),
    "toys/concave_box.obj": ("z", "primitive"),
    "racecar/meshes/cone.obj": ("z", "primitive"),
    "kuka_iiwa/meshes/link_0.obj": ("z", "robot"),
    "franka_panda/meshes/visual/hand.obj": ("z", "robot"),
}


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
    """Write a manifest JSON atomically (temp file + os.replace)."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    tmp = p.with_name(f".{p.name}.tmp{os.getpid()}")
    tmp.write_text(json.dumps(manifest.to_dict(), indent=1))
    os.replace(tmp, p)
    return p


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


def _now() -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%S")


def _slug(s: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", s).strip("_")


def _validate(entries: list[MeshEntry], skipped: list[dict]) -> list[MeshEntry]:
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


# --- Sweet Home 3D ---------------------------------------------------------------------------


def read_properties(text: str) -> dict[str, str]:
    """Java .properties (the subset the catalogues use): key=value lines, '#' / '!' comments."""
    out = {}
    for line in text.splitlines():
        s = line.strip()
        if not s or s[0] in "#!" or "=" not in s:
            continue
        k, v = s.split("=", 1)
        out[k.strip()] = v.strip()
    return out


def sh3d_catalogue_entries(sh3f_path: str | os.PathLike) -> tuple[dict, list[dict]]:
    """``(catalogue info, entries)`` of one .sh3f; each entry has index, model, category, sizes, rotation."""
    p = Path(sh3f_path)
    try:
        with zipfile.ZipFile(p) as z:
            props = read_properties(z.read("PluginFurnitureCatalog.properties").decode("latin-1"))
            names = set(z.namelist())
    except (zipfile.BadZipFile, OSError) as e:
        raise CorpusError(f"{p}: not a readable Sweet Home 3D catalogue ({e})") from None
    except KeyError:
        raise CorpusError(f"{p}: no PluginFurnitureCatalog.properties inside; is it a furniture catalogue?") from None
    info = {k: props[k] for k in ("id", "name", "license", "provider", "version") if k in props}
    entries = []
    for k in props:
        m = re.fullmatch(r"model#(\d+)", k)
        if not m:
            continue
        i = int(m.group(1))
        rot = props.get(f"modelRotation#{i}")
        entry = {
            "index": i,
            "model": props[k],
            "name": props.get(f"name#{i}", ""),
            "category": props.get(f"category#{i}", "Unknown"),
            "creator": props.get(f"creator#{i}", ""),
            "size_cm": [float(props.get(f"{d}#{i}", "nan")) for d in ("width", "height", "depth")],
            "rotation": [float(v) for v in rot.split()] if rot else None,
            "in_zip": props[k].lstrip("/") in names,
        }
        entries.append(entry)
    entries.sort(key=lambda e: e["index"])
    return info, entries


def _rotate_obj_text(text: str, M: np.ndarray) -> str:
    """Apply ``p' = M p`` to the ``v`` and ``vn`` lines of an OBJ, keep everything else."""
    out = []
    for line in text.splitlines():
        if line.startswith("v ") or line.startswith("vn "):
            parts = line.split()
            try:
                xyz = np.array([float(x) for x in parts[1:4]])
            except ValueError:
                out.append(line)
                continue
            r = M @ xyz
            out.append(" ".join([parts[0], *(f"{x:.7g}" for x in r), *parts[4:]]))
        else:
            out.append(line)
    return "\n".join(out) + "\n"


def extract_sh3d_model(sh3f_path, model: str, rotation, out_dir: str | os.PathLike) -> Path:
    """Extract a model's folder (OBJ + MTL + textures) from the zip; returns the OBJ to load.

    With a rotation, writes ``<name>.pfs.obj`` beside it (Y-up). Idempotent, atomic per file.
    """
    member = model.lstrip("/")
    folder = member.rsplit("/", 1)[0] + "/" if "/" in member else ""
    out_dir = Path(out_dir)
    target = out_dir / member
    with zipfile.ZipFile(sh3f_path) as z:
        for name in z.namelist():
            if name.endswith("/") or not name.startswith(folder) or (folder == "" and name != member):
                continue
            if "/" in name[len(folder):]:  # only the model's own folder, not sub-folders of others
                continue
            dst = out_dir / name
            if dst.exists() and dst.stat().st_size == z.getinfo(name).file_size:
                continue
            dst.parent.mkdir(parents=True, exist_ok=True)
            tmp = dst.with_name(f".{dst.name}.tmp{os.getpid()}")
            tmp.write_bytes(z.read(name))
            os.replace(tmp, dst)
    if rotation is None:
        return target
    rotated = target.with_name(target.stem + ".pfs.obj")
    if not rotated.exists():
        M = np.asarray(rotation, dtype=np.float64).reshape(3, 3)
        tmp = rotated.with_name(f".{rotated.name}.tmp{os.getpid()}")
        tmp.write_text(_rotate_obj_text(target.read_text(encoding="latin-1"), M), encoding="latin-1")
        os.replace(tmp, rotated)
    return rotated


def check_sh3d_rotation(obj_path, size_cm) -> float:
    """Largest relative mismatch between the (Y-up) model's extents (x, y, z) and the catalogue's
    (width, height, depth), after a common scale. Small (< 0.1) = the rotation is right."""
    import trimesh

    ext = np.asarray(trimesh.load(str(obj_path), force="mesh", process=False).extents, dtype=np.float64)
    size = np.asarray(size_cm, dtype=np.float64)
    if not np.isfinite(size).all() or (size <= 0).any():
        return float("nan")
    s = np.exp(np.mean(np.log(np.maximum(ext, 1e-9) / size)))
    return float(np.max(np.abs(ext / (s * size) - 1.0)))


def sh3d_corpus(cache_dir: str | os.PathLike, furniture_dir: str | os.PathLike = DEFAULT_SH3D_DIR, seed: int = 0,
                validate: bool = True, novel_categories=NOVEL_CATEGORIES, val_share: float = VAL_SHARE,
                limit: int | None = None) -> Manifest:
    """The Sweet Home 3D corpus: every model of every ``*.sh3f`` under ``furniture_dir``."""
    folder = Path(furniture_dir)
    files = sorted(folder.glob("*.sh3f")) if folder.is_dir() else []
    if not files:
        raise CorpusError(f"{folder}: no *.sh3f catalogues; install them with `apt-get install sweethome3d-furniture`")
    entries, skipped = [], []
    for f in files:
        try:
            info, models = sh3d_catalogue_entries(f)
        except CorpusError as e:
            skipped.append({"source": str(f), "reason": str(e)})
            continue
        licence = info.get("license", "unknown")
        for m in models:
            mid = f"sh3d-{_slug(f.stem)}-{m['index']:03d}"
            src = f"{f}!{m['model']}"
            if not m["in_zip"]:
                skipped.append({"id": mid, "source": src, "reason": "model file not in the zip"})
                continue
            try:
                path = extract_sh3d_model(f, m["model"], m["rotation"], Path(cache_dir) / "sh3d" / _slug(f.stem))
            except (OSError, zipfile.BadZipFile, UnicodeDecodeError) as e:
                skipped.append({"id": mid, "source": src, "reason": f"cannot extract ({e})"})
                continue
            cat = m["category"]
            entries.append(MeshEntry(
                mid, "sh3d", src, str(path), "y", licence, cat,
                assign_split(mid, cat, seed, 0.0, val_share, novel_categories),
                extra={"name": m["name"], "creator": m["creator"], "size_cm": m["size_cm"],
                       "model_rotation": m["rotation"]},
            ))
            if limit and len(entries) >= limit:
                break
        if limit and len(entries) >= limit:
            break
    if validate:
        entries = _validate(entries, skipped)
    return Manifest("sh3d", entries, skipped, seed, _now())


# --- pybullet_data -----------------------------------------------------------------------------


def pybullet_corpus(seed: int = 0, validate: bool = True, include_random: bool = True, include_others: bool = True,
                    novel_share: float = NOVEL_SHARE, val_share: float = VAL_SHARE, limit: int | None = None,
                    data_dir: str | os.PathLike | None = None) -> Manifest:
    """pybullet_data meshes: random_urdfs (Z up; :data:`NOVEL_SHARE` novel) + :data:`PYBULLET_OTHERS` (train/val)."""
    if data_dir is None:
        try:
            import pybullet_data
        except ImportError:
            raise CorpusError("pybullet is not installed: `pip install pybullet==3.2.7` (the `train` extra)") from None
        data_dir = pybullet_data.getDataPath()
    root = Path(data_dir)
    entries = []
    if include_random:
        for obj in sorted(root.glob("random_urdfs/*/*.obj")):
            if "_vhacd" in obj.stem or "_col" in obj.stem:
                continue
            mid = f"pybullet-random-{_slug(obj.stem)}"
            entries.append(MeshEntry(mid, "pybullet", f"pybullet_data/{obj.relative_to(root)}", str(obj), "z", "zlib",
                                     "random_urdfs", assign_split(mid, "random_urdfs", seed, novel_share, val_share)))
    if include_others:
        for rel, (up, cat) in PYBULLET_OTHERS.items():
            p = root / rel
            if p.exists():
                mid = f"pybullet-{_slug(rel.rsplit('.', 1)[0].replace('/', '-'))}"
                entries.append(MeshEntry(mid, "pybullet", f"pybullet_data/{rel}", str(p), up, "zlib", cat,
                                         assign_split(mid, cat, seed, 0.0, val_share)))
    if limit:
        entries = entries[:limit]
    if not entries:
        raise CorpusError(f"{root}: no pybullet_data meshes found")
    skipped: list[dict] = []
    if validate:
        entries = _validate(entries, skipped)
    return Manifest("pybullet", entries, skipped, seed, _now())


# --- procedural ---------------------------------------------------------------------------------


def procedural_corpus(n: int, cache_dir: str | os.PathLike, seed: int = 0, validate: bool = True,
                      novel_share: float = NOVEL_SHARE, val_share: float = VAL_SHARE) -> Manifest:
    """``n`` procedural shapes (seeds ``seed * 1_000_000 + k``), written under ``cache_dir/procedural``."""
    from .procedural import write_shape

    if n < 1:
        raise CorpusError(f"procedural corpus needs n >= 1, got {n}")
    out = Path(cache_dir) / "procedural"
    entries, skipped = [], []
    for k in range(n):
        s = int(seed) * 1_000_000 + k
        mid = f"procedural-{s:07d}"
        try:
            path = write_shape(s, out)
        except Exception as e:  # a primitive combination trimesh cannot export: skip it
            skipped.append({"id": mid, "source": f"procedural seed {s}", "reason": f"{type(e).__name__}: {e}"})
            continue
        entries.append(MeshEntry(mid, "procedural", f"procedural seed {s}", str(path), "z", "CC0 (generated)",
                                 "procedural", assign_split(mid, "procedural", seed, novel_share, val_share),
                                 extra={"seed": s}))
    if validate:
        entries = _validate(entries, skipped)
    return Manifest("procedural", entries, skipped, seed, _now())


# --- a user folder ------------------------------------------------------------------------------


def folder_corpus(folder: str | os.PathLike, up: str = "y", licence: str = "unknown", name: str | None = None,
                  seed: int = 0, validate: bool = True, novel_share: float = 0.0,
                  val_share: float = VAL_SHARE, novel_categories=()) -> Manifest:
    """Every mesh file under ``folder`` (recursive). Category = the first sub-folder (or the folder name)."""
    from pfs_cli.mesh import MESH_SUFFIXES

    root = Path(folder)
    if not root.is_dir():
        raise CorpusError(f"{root}: not a folder of meshes")
    name = _slug(name or root.name) or "folder"
    files = sorted(p for p in root.rglob("*") if p.is_file() and p.suffix.lower() in MESH_SUFFIXES)
    if not files:
        raise CorpusError(f"{root}: no mesh files ({', '.join(MESH_SUFFIXES)}) inside")
    entries = []
    for p in files:
        rel = p.relative_to(root)
        cat = rel.parts[0] if len(rel.parts) > 1 else name
        mid = f"{name}-{_slug(str(rel.with_suffix('')).replace('/', '-'))}"
        entries.append(MeshEntry(mid, name, str(p), str(p), up, licence, cat,
                                 assign_split(mid, cat, seed, novel_share, val_share, novel_categories)))
    skipped: list[dict] = []
    if validate:
        entries = _validate(entries, skipped)
    if not entries:
        reasons = "; ".join(s["reason"] for s in skipped[:3])
        raise CorpusError(f"{root}: none of the {len(files)} mesh files could be loaded ({reasons})")
    return Manifest(name, entries, skipped, seed, _now())


def build_corpora(cache_dir: str | os.PathLike, corpora=("sh3d", "pybullet", "procedural"), seed: int = 0,
                  n_procedural: int = 500, folders=(), folder_up: str = "y", validate: bool = True,
                  limit: int | None = None) -> dict[str, Path]:
    """Build the manifests of the named corpora under ``cache_dir/manifests``; returns name -> path."""
    cache_dir = Path(cache_dir)
    out = {}
    for name in corpora:
        if name == "sh3d":
            m = sh3d_corpus(cache_dir / "corpora", seed=seed, validate=validate, limit=limit)
        elif name == "pybullet":
            m = pybullet_corpus(seed=seed, validate=validate, limit=limit)
        elif name == "procedural":
            m = procedural_corpus(min(n_procedural, limit or n_procedural), cache_dir / "corpora", seed, validate)
        else:
            raise CorpusError(f"unknown corpus {name!r}: use sh3d, pybullet, procedural (or --folder PATH)")
        out[name] = write_manifest(m, cache_dir / "manifests" / f"{name}.json")
    for f in folders:
        m = folder_corpus(f, up=folder_up, seed=seed, validate=validate)
        out[m.corpus] = write_manifest(m, cache_dir / "manifests" / f"{m.corpus}.json")
    return out
