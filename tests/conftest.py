"""Shared fixtures: real files only (the shipped samples, meshes written by trimesh)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
SAMPLES = ROOT / "samples"


@pytest.fixture(scope="session")
def horse_path() -> Path:
    return SAMPLES / "horse.obj"


@pytest.fixture(scope="module")
def one_torch_thread():
    """One intra-op torch thread for a test module: faster and steadier than two on a shared 2-core machine."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture(scope="session")
def renderer():
    from pfs_cli.render import Renderer

    r = Renderer()
    yield r
    r.close()


def asymmetric_trimesh():
    """An L-shaped block with a bump: no rotational symmetry, closed-form extents."""
    import trimesh

    a = trimesh.creation.box(extents=[2.0, 1.0, 0.6])
    b = trimesh.creation.box(extents=[0.6, 1.0, 1.6])
    b.apply_translation([0.7, 0.0, 1.1])
    c = trimesh.creation.icosphere(subdivisions=1, radius=0.3)
    c.apply_translation([-0.8, 0.5, 0.4])
    return trimesh.util.concatenate([a, b, c])


@pytest.fixture(scope="session")
def asym_obj(tmp_path_factory) -> Path:
    p = tmp_path_factory.mktemp("meshes") / "asym.obj"
    asymmetric_trimesh().export(p)
    return p


def rasterize(uv: np.ndarray, faces: np.ndarray, width: int, height: int) -> np.ndarray:
    """Exact silhouette of projected triangles, sampled at pixel centres (u + 0.5, v + 0.5)."""
    mask = np.zeros((height, width), bool)
    for f in faces:
        p = uv[f]
        u0, v0 = np.floor(p.min(axis=0)).astype(int)
        u1, v1 = np.ceil(p.max(axis=0)).astype(int)
        u0, v0, u1, v1 = max(u0, 0), max(v0, 0), min(u1, width), min(v1, height)
        if u1 <= u0 or v1 <= v0:
            continue
        gu, gv = np.meshgrid(np.arange(u0, u1) + 0.5, np.arange(v0, v1) + 0.5)
        (ax, ay), (bx, by), (cx, cy) = p
        d = (by - cy) * (ax - cx) + (cx - bx) * (ay - cy)
        if abs(d) < 1e-12:
            continue
        l1 = ((by - cy) * (gu - cx) + (cx - bx) * (gv - cy)) / d
        l2 = ((cy - ay) * (gu - cx) + (ax - cx) * (gv - cy)) / d
        inside = (l1 >= 0) & (l2 >= 0) & (l1 + l2 <= 1)
        mask[v0:v1, u0:u1] |= inside
    return mask


def iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / max(1, (a | b).sum()))
