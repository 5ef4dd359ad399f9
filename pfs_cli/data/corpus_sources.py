"""The mesh corpora (all offline), each read into a :class:`pfs_cli.data.corpora.Manifest`.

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

:func:`build_corpora` writes the manifests of several of them (the format and the splits:
:mod:`pfs_cli.data.corpora`).
"""

from __future__ import annotations

import os
import re
import zipfile
from pathlib import Path

import numpy as np

from pfs_cli.io import OutputError, write_bytes_atomic, write_text_atomic

from .corpora import (NOVEL_CATEGORIES, NOVEL_SHARE, VAL_SHARE, CorpusError, Manifest, MeshEntry, assign_split, slug,
                      timestamp, validate_entries, write_manifest)

DEFAULT_SH3D_DIR = "/usr/share/sweethome3d/furniture"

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
            data = z.read(name)
            write_bytes_atomic(dst, data)
    if rotation is None:
        return target
    rotated = target.with_name(target.stem + ".pfs.obj")
    if not rotated.exists():
        M = np.asarray(rotation, dtype=np.float64).reshape(3, 3)
        text = _rotate_obj_text(target.read_text(encoding="latin-1"), M)
        write_text_atomic(rotated, text, encoding="latin-1")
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
            mid = f"sh3d-{slug(f.stem)}-{m['index']:03d}"
            src = f"{f}!{m['model']}"
            if not m["in_zip"]:
                skipped.append({"id": mid, "source": src, "reason": "model file not in the zip"})
                continue
            try:
                path = extract_sh3d_model(f, m["model"], m["rotation"], Path(cache_dir) / "sh3d" / slug(f.stem))
            except (OSError, OutputError, zipfile.BadZipFile, UnicodeDecodeError) as e:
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
        entries = validate_entries(entries, skipped)
    return Manifest("sh3d", entries, skipped, seed, timestamp())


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
            mid = f"pybullet-random-{slug(obj.stem)}"
            entries.append(MeshEntry(mid, "pybullet", f"pybullet_data/{obj.relative_to(root)}", str(obj), "z", "zlib",
                                     "random_urdfs", assign_split(mid, "random_urdfs", seed, novel_share, val_share)))
    if include_others:
        for rel, (up, cat) in PYBULLET_OTHERS.items():
            p = root / rel
            if p.exists():
                mid = f"pybullet-{slug(rel.rsplit('.', 1)[0].replace('/', '-'))}"
                entries.append(MeshEntry(mid, "pybullet", f"pybullet_data/{rel}", str(p), up, "zlib", cat,
                                         assign_split(mid, cat, seed, 0.0, val_share)))
    if limit:
        entries = entries[:limit]
    if not entries:
        raise CorpusError(f"{root}: no pybullet_data meshes found")
    skipped: list[dict] = []
    if validate:
        entries = validate_entries(entries, skipped)
    return Manifest("pybullet", entries, skipped, seed, timestamp())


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
        entries = validate_entries(entries, skipped)
    return Manifest("procedural", entries, skipped, seed, timestamp())


# --- a user folder ------------------------------------------------------------------------------


def folder_corpus(folder: str | os.PathLike, up: str = "y", licence: str = "unknown", name: str | None = None,
                  seed: int = 0, validate: bool = True, novel_share: float = 0.0,
                  val_share: float = VAL_SHARE, novel_categories=()) -> Manifest:
    """Every mesh file under ``folder`` (recursive). Category = the first sub-folder (or the folder name)."""
    from pfs_cli.mesh import MESH_SUFFIXES

    root = Path(folder)
    if not root.is_dir():
        raise CorpusError(f"{root}: not a folder of meshes")
    name = slug(name or root.name) or "folder"
    files = sorted(p for p in root.rglob("*") if p.is_file() and p.suffix.lower() in MESH_SUFFIXES)
    if not files:
        raise CorpusError(f"{root}: no mesh files ({', '.join(MESH_SUFFIXES)}) inside")
    entries = []
    for p in files:
        rel = p.relative_to(root)
        cat = rel.parts[0] if len(rel.parts) > 1 else name
        mid = f"{name}-{slug(str(rel.with_suffix('')).replace('/', '-'))}"
        entries.append(MeshEntry(mid, name, str(p), str(p), up, licence, cat,
                                 assign_split(mid, cat, seed, novel_share, val_share, novel_categories)))
    skipped: list[dict] = []
    if validate:
        entries = validate_entries(entries, skipped)
    if not entries:
        reasons = "; ".join(s["reason"] for s in skipped[:3])
        raise CorpusError(f"{root}: none of the {len(files)} mesh files could be loaded ({reasons})")
    return Manifest(name, entries, skipped, seed, timestamp())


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
