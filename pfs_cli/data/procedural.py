"""Procedural shapes: random compositions of primitives, mostly asymmetric, with random colours.

A shape is fixed by its integer seed (:func:`make_shape`): 2-6 primitives (box, cylinder,
cone, capsule, ellipsoid, torus) with random sizes, orientations and positions, each
attached to an earlier part so the whole is one connected-looking object. About 15% of
the shapes are made mirror-symmetric (x -> -x) on purpose, as many real objects are; the
rest have no symmetry. Frame: +Z up (load with ``up='z'``), arbitrary scale (the mesh
loader normalises it).

Appearance: either per-part vertex colours modulated by low-frequency noise (written as
PLY), or a procedural UV texture on triplanar-projected coordinates (written as GLB with
the texture embedded). Both load through :func:`pfs_cli.mesh.load_mesh`.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from pfs_cli.io import write_atomic
from pfs_cli.pose import random_rotation

PRIMITIVES = ("box", "cylinder", "cone", "capsule", "ellipsoid", "torus")
SYMMETRIC_SHARE = 0.15


def _primitive(rng, kind: str):
    import trimesh

    s = rng.uniform(0.15, 0.6, size=3)
    if kind == "box":
        return trimesh.creation.box(extents=s * 2)
    if kind == "cylinder":
        return trimesh.creation.cylinder(radius=s[0], height=s[2] * 2, sections=int(rng.integers(6, 24)))
    if kind == "cone":
        return trimesh.creation.cone(radius=s[0], height=s[2] * 2, sections=int(rng.integers(5, 24)))
    if kind == "capsule":
        return trimesh.creation.capsule(radius=s[0] * 0.6, height=s[2] * 2, count=[12, 12])
    if kind == "ellipsoid":
        m = trimesh.creation.icosphere(subdivisions=2)
        m.apply_scale(s)
        return m
    if kind == "torus":
        return trimesh.creation.torus(major_radius=s[0] + 0.1, minor_radius=min(s[1], s[0]) * 0.4 + 0.03,
                                      major_sections=24, minor_sections=10)
    raise ValueError(kind)


def _part_colours(rng, n_parts: int) -> np.ndarray:
    base = rng.integers(30, 256, size=3)
    cols = []
    for _ in range(n_parts):
        cols.append(rng.integers(30, 256, size=3) if rng.random() < 0.6 else (base * rng.uniform(0.6, 1.0)).astype(int))
    return np.array(cols, np.float32)


def make_shape(seed: int, min_parts: int = 2, max_parts: int = 6):
    """The procedural shape of ``seed``: a ``trimesh.Trimesh`` (Z up) with ``metadata['pfs']``
    describing it (parts, symmetric, texture kind) and per-part vertex colours set."""
    import trimesh

    rng = np.random.default_rng(int(seed))
    n = int(rng.integers(min_parts, max_parts + 1))
    symmetric = bool(rng.random() < SYMMETRIC_SHARE)
    parts, kinds = [], []
    for _ in range(n):
        kind = PRIMITIVES[int(rng.integers(len(PRIMITIVES)))]
        m = _primitive(rng, kind)
        T = np.eye(4)
        T[:3, :3] = random_rotation(rng) if rng.random() < 0.7 else np.eye(3)
        if parts:
            # attach to a random earlier part: centre near a point on its surface
            host = parts[int(rng.integers(len(parts)))]
            p = host.vertices[int(rng.integers(len(host.vertices)))]
            T[:3, 3] = p + rng.normal(scale=0.05, size=3)
        m.apply_transform(T)
        parts.append(m)
        kinds.append(kind)
        if symmetric and parts and abs(T[0, 3]) > 0.05:
            mirror = m.copy()
            mirror.apply_transform(np.diag([-1.0, 1.0, 1.0, 1.0]))
            parts.append(mirror)
            kinds.append(kind)
    cols = _part_colours(rng, len(parts))
    for m, c in zip(parts, cols):
        # low-frequency colour variation over each part
        w = rng.normal(size=3)
        shade = 0.8 + 0.2 * np.sin(m.vertices @ w * 3.0 + rng.uniform(0, 6))
        vc = np.clip(c[None] * shade[:, None], 0, 255).astype(np.uint8)
        m.visual = trimesh.visual.ColorVisuals(m, vertex_colors=np.hstack([vc, np.full((len(vc), 1), 255, np.uint8)]))
    mesh = trimesh.util.concatenate(parts)
    if symmetric:
        mesh.apply_translation([-0.5 * (mesh.bounds[0, 0] + mesh.bounds[1, 0]), 0, 0])  # keep the mirror plane x=0
    texture_kind = "vertex" if rng.random() < 0.5 else "uv"
    mesh.metadata["pfs"] = {"seed": int(seed), "parts": kinds, "symmetric": symmetric, "texture": texture_kind}
    return mesh


def triplanar_uv(mesh) -> np.ndarray:
    """Per-vertex UVs by projecting on the plane of each vertex normal's dominant axis, (V, 2) in [0, 1]."""
    v = np.asarray(mesh.vertices, dtype=np.float64)
    nrm = np.abs(np.asarray(mesh.vertex_normals, dtype=np.float64))
    ax = np.argmax(nrm, axis=1)
    lo, span = v.min(axis=0), np.ptp(v, axis=0).max() + 1e-9
    q = (v - lo) / span
    uv = np.where(ax[:, None] == 0, q[:, [1, 2]], np.where(ax[:, None] == 1, q[:, [0, 2]], q[:, [0, 1]]))
    return uv.clip(0, 1)


def write_shape(seed: int, folder: str | os.PathLike, texture_size: int = 128) -> Path:
    """Write the shape of ``seed`` to ``folder`` (PLY with vertex colours or GLB with a texture),
    atomically; returns the path. An existing file is reused."""
    import trimesh
    from PIL import Image

    from .backgrounds import texture

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    for suffix in (".ply", ".glb"):
        p = folder / f"proc-{int(seed):06d}{suffix}"
        if p.exists() and p.stat().st_size > 0:
            return p
    mesh = make_shape(seed)
    info = mesh.metadata["pfs"]
    if info["texture"] == "uv":
        rng = np.random.default_rng([int(seed), 7])
        img = Image.fromarray(texture(rng, texture_size, "train"))
        mesh.visual = trimesh.visual.TextureVisuals(uv=triplanar_uv(mesh), image=img)
        out = folder / f"proc-{int(seed):06d}.glb"
    else:
        out = folder / f"proc-{int(seed):06d}.ply"
    write_atomic(out, lambda f: mesh.export(file_obj=f, file_type=out.suffix[1:]), mode="wb")
    return out
