"""Mesh loading on real files of every format, normalisation, frames, bad input."""

import numpy as np
import pytest
import trimesh

from conftest import asymmetric_trimesh
from pfs_cli.camera import Intrinsics, project_points
from pfs_cli.mesh import MeshError, load_mesh, up_rotation
from pfs_cli.pose import Viewpoint, viewpoint_to_rotation


@pytest.mark.parametrize("suffix", [".obj", ".ply", ".stl", ".off", ".glb", ".gltf"])
def test_every_format_loads_and_normalises(tmp_path, suffix):
    tm = asymmetric_trimesh()
    path = tmp_path / f"m{suffix}"
    tm.export(path)
    m = load_mesh(path, up="z")
    assert len(m.faces) == len(tm.faces)
    v = m.vertices
    assert np.linalg.norm(v, axis=1).max() == pytest.approx(1.0)
    assert np.allclose((v.min(axis=0) + v.max(axis=0)) / 2, 0, atol=1e-9)
    # back in the file's frame and units
    back = m.norm_to_orig(v)
    assert np.allclose([back.min(axis=0), back.max(axis=0)], tm.bounds, atol=1e-5)


def test_gltf_scene_of_several_meshes_is_flattened(tmp_path):
    parts = [trimesh.creation.box(), trimesh.creation.icosphere(subdivisions=1).apply_translation([3, 0, 0])]
    trimesh.Scene(parts).export(tmp_path / "s.glb")
    m = load_mesh(tmp_path / "s.glb", up="z")
    assert len(m.faces) == sum(len(p.faces) for p in parts)
    assert np.ptp(m.norm_to_orig(m.vertices)[:, 0]) == pytest.approx(np.ptp(trimesh.util.concatenate(parts).vertices[:, 0]))


def test_up_axis_y_makes_a_tall_y_mesh_tall_in_z(tmp_path):
    tall = trimesh.creation.box(extents=[1, 5, 1])
    tall.export(tmp_path / "tall.obj")
    m = load_mesh(tmp_path / "tall.obj", up="y")
    ext = np.ptp(m.vertices, axis=0)
    assert ext[2] > 4 * ext[0] and ext[2] > 4 * ext[1]
    for up in ("x", "y", "z", "-x", "-y", "-z"):
        R = up_rotation(up)
        axis = {"x": [1, 0, 0], "y": [0, 1, 0], "z": [0, 0, 1]}[up.lstrip("-")]
        sign = -1 if up.startswith("-") else 1
        assert np.allclose(R @ (sign * np.array(axis)), [0, 0, 1]) and np.linalg.det(R) == pytest.approx(1)


def test_pose_in_norm_frame_equals_pose_in_file_frame(asym_obj):
    m = load_mesh(asym_obj, up="y")
    K = Intrinsics(600, 600, 320, 240, 640, 480).K
    R_n = viewpoint_to_rotation(Viewpoint(70, 20, -15))
    t_c = np.array([0.3, -0.1, 8.0])  # centre in the camera, file units
    R, t = m.pose_to_orig(R_n, t_c)
    orig = m.norm_to_orig(m.vertices)
    assert np.allclose(project_points(orig, R, t, K), project_points(m.vertices, R_n, t_c * m.scale, K), atol=1e-6)
    R_back, t_back = m.pose_to_norm_file_units(R, t)
    assert np.allclose(R_back, R_n) and np.allclose(t_back, t_c)


def test_textures_are_kept_and_points_are_on_the_surface(horse_path):
    m = load_mesh(horse_path)
    assert m.has_color and m.trimesh.visual.kind == "texture"
    pts = m.sample_points(500, seed=3)
    assert pts.shape == (500, 3) and np.array_equal(pts, m.sample_points(500, seed=3))
    assert _distance_to_surface(pts[:50], m.vertices[m.faces]).max() < 1e-5


def _distance_to_surface(points, tris):
    """Distance of each point to the nearest triangle it projects into (enough for points on faces)."""
    a, b, c = tris[:, 0], tris[:, 1], tris[:, 2]
    n = np.cross(b - a, c - a)
    n = n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    out = []
    for p in points:
        d = np.einsum("ij,ij->i", p - a, n)
        q = p - d[:, None] * n
        inside = np.ones(len(tris), bool)
        for u, v in ((a, b), (b, c), (c, a)):
            inside &= np.einsum("ij,ij->i", np.cross(v - u, q - u), n) >= -1e-9
        out.append(np.abs(d[inside]).min() if inside.any() else np.inf)
    return np.array(out)


def test_content_hash_is_stable_and_tells_files_apart(tmp_path, asym_obj, horse_path):
    a, b = load_mesh(asym_obj), load_mesh(asym_obj)
    assert a.sha256 == b.sha256 and len(a.sha256) == 64
    assert a.sha256 != load_mesh(horse_path).sha256
    assert load_mesh(asym_obj, up="z").cache_key != a.cache_key


def _expect(path, fragment, **kw):
    with pytest.raises(MeshError) as err:
        load_mesh(path, **kw)
    msg = str(err.value)
    assert str(path) in msg and fragment in msg and "\n" not in msg
    return msg


def test_bad_meshes_get_one_clear_line(tmp_path):
    _expect(tmp_path / "missing.obj", "no such file")
    (tmp_path / "text.obj").write_text("this is not a mesh\nhello\n")
    _expect(tmp_path / "text.obj", "no triangle mesh")
    (tmp_path / "empty.stl").write_bytes(b"")
    _expect(tmp_path / "empty.stl", "empty")
    (tmp_path / "nan.obj").write_text("v nan 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    _expect(tmp_path / "nan.obj", "NaN")
    trimesh.PointCloud(np.random.default_rng(0).normal(size=(50, 3))).export(tmp_path / "cloud.ply")
    _expect(tmp_path / "cloud.ply", "point cloud")
    (tmp_path / "m.xyz").write_text("1 2 3\n")
    _expect(tmp_path / "m.xyz", "unsupported mesh format")
    _expect(tmp_path, "is a folder")
    asymmetric_trimesh().export(tmp_path / "big.obj")
    _expect(tmp_path / "big.obj", "more than the limit", max_faces=10)
    (tmp_path / "flat.obj").write_text("v 0 0 0\nv 0 0 0\nv 0 0 0\nf 1 2 3\n")
    _expect(tmp_path / "flat.obj", "zero size")
    with pytest.raises(MeshError, match="unknown up axis"):
        load_mesh(tmp_path / "big.obj", up="w")
