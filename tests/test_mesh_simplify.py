"""Mesh.simplified: the render copy of a dense mesh (issue 27): under the face limit, same frames,
same silhouette as the original at the render sizes; small meshes untouched."""

import numpy as np
import pytest
import trimesh

from conftest import iou
from pfs_cli.mesh import RENDER_MAX_FACES, cluster_simplify, load_mesh
from pfs_cli.pose import Viewpoint, viewpoint_to_rotation

VIEWPOINTS = [Viewpoint(0, 0, 0), Viewpoint(35, 12, 0), Viewpoint(120, 40, -25), Viewpoint(250, -20, 60),
              Viewpoint(300, 75, 170), Viewpoint(90, 0, 0), Viewpoint(0, 89, 0)]


def dense_sphere() -> trimesh.Trimesh:
    return trimesh.creation.icosphere(subdivisions=6).subdivide()  # 327,680 faces


def table_with_ring() -> trimesh.Trimesh:
    """Non-convex, with holes and thin parts: a 3%-thick top on legs 4% of its length across, a torus
    (a hole) and a flat ring (a hole in a thin sheet) above it; subdivided to 164,608 faces."""
    top = trimesh.creation.box(extents=[1.6, 1.0, 0.03])
    top.apply_translation([0, 0, 0.8])
    parts = [top]
    for x in (-0.75, 0.75):
        for y in (-0.45, 0.45):
            leg = trimesh.creation.cylinder(radius=0.02, height=0.8, sections=16)
            leg.apply_translation([x, y, 0.4])
            parts.append(leg)
    torus = trimesh.creation.torus(major_radius=0.35, minor_radius=0.05)
    torus.apply_translation([0, 0, 1.2])
    ring = trimesh.creation.annulus(r_min=0.2, r_max=0.25, height=0.02)
    ring.apply_translation([0.5, 0, 1.0])
    tm = trimesh.util.concatenate(parts + [torus, ring])
    while len(tm.faces) < 100_000:
        tm = tm.subdivide()
    return tm


def triangle_soup(tm: trimesh.Trimesh) -> trimesh.Trimesh:
    """Every face with its own three vertices (as an STL reads)."""
    return trimesh.Trimesh(tm.vertices[tm.faces].reshape(-1, 3), np.arange(3 * len(tm.faces)).reshape(-1, 3),
                           process=False)


@pytest.fixture(scope="module")
def dense_meshes(tmp_path_factory):
    d = tmp_path_factory.mktemp("dense")
    out = {}
    for name, tm in [("sphere", dense_sphere()), ("table", table_with_ring())]:
        tm.export(d / f"{name}.ply")
        out[name] = load_mesh(d / f"{name}.ply", up="z")
    triangle_soup(table_with_ring()).export(d / "soup.ply")
    out["soup"] = load_mesh(d / "soup.ply", up="z")
    return out


@pytest.mark.parametrize("name", ["sphere", "table", "soup"])
def test_a_dense_mesh_is_simplified_under_the_limit_with_the_same_silhouette(renderer, dense_meshes, name):
    mesh = dense_meshes[name]
    assert len(mesh.faces) > 100_000
    simple = mesh.simplified()
    assert 0.5 * RENDER_MAX_FACES <= len(simple.faces) <= RENDER_MAX_FACES
    for size in (128, 256):
        for vp in VIEWPOINTS[:3] if name == "sphere" else VIEWPOINTS:  # a sphere looks the same from anywhere
            R = viewpoint_to_rotation(vp)
            a = renderer.render_grey(mesh, R, 2.0, size).mask
            b = renderer.render_grey(simple, R, 2.0, size).mask
            assert a.sum() > 0.02 * size * size
            assert iou(a, b) >= 0.97, (size, vp, iou(a, b))
    held = renderer.n_scenes
    renderer.forget(mesh)  # drops the mesh's scene and its copy's (the cache holds up to 9, both just used)
    assert held - renderer.n_scenes == 2


def test_the_copy_keeps_the_frames_and_is_cached(dense_meshes):
    mesh = dense_meshes["table"]
    simple = mesh.simplified()
    assert simple is mesh.simplified()  # cached on the instance
    assert simple.simplified() is simple
    assert simple is not mesh and simple.trimesh is not mesh.trimesh
    for f in ("path", "up", "scale", "sha256", "cache_key"):
        assert getattr(simple, f) == getattr(mesh, f)
    assert np.array_equal(simple.R_orig2canon, mesh.R_orig2canon)
    assert np.array_equal(simple.center_canon, mesh.center_canon)
    assert simple.simplified_from_faces == len(mesh.faces) and mesh.simplified_from_faces is None
    assert not simple.has_color
    # still in the norm frame: inside the unit sphere and filling it (the points sit on the surface)
    r = np.linalg.norm(simple.vertices, axis=1)
    assert r.max() <= 1.0 + 1e-3 and r.max() > 0.99
    # a smaller limit is another copy, under that limit
    smaller = mesh.simplified(max_faces=5000)
    assert smaller is not simple and len(smaller.faces) <= 5000


def test_no_degenerate_or_repeated_faces(dense_meshes):
    simple = dense_meshes["sphere"].simplified()
    f = simple.faces
    assert ((f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])).all()
    assert len(np.unique(np.sort(f, axis=1), axis=0)) == len(f)
    assert np.array_equal(np.unique(f), np.arange(len(simple.vertices)))  # every vertex used


def test_a_small_mesh_is_returned_as_is(horse_path):
    mesh = load_mesh(horse_path)
    assert len(mesh.faces) < RENDER_MAX_FACES
    assert mesh.simplified() is mesh
    assert mesh.simplified(max_faces=len(mesh.faces)) is mesh
    v, f = cluster_simplify(mesh.vertices, mesh.faces)
    assert v is not None and np.array_equal(f, mesh.faces)


def test_the_deprecated_pose_name_is_the_new_one(horse_path):
    mesh = load_mesh(horse_path)
    R = viewpoint_to_rotation(Viewpoint(30, 20, 10))
    t = np.array([0.1, -0.2, 3.0])
    for a, b in zip(mesh.pose_from_orig(R, t), mesh.pose_to_norm_file_units(R, t)):
        assert np.array_equal(a, b)
