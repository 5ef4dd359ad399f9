"""Symmetry detection (issue 30): procedural meshes with known groups, in any placement of the file."""

import json
import math
import time

import numpy as np
import pytest
import trimesh

from pfs_cli.mesh import load_mesh
from pfs_cli.symmetry import Symmetries, detect_symmetries

# an arbitrary placement of the file: the symmetry axes are not the file's axes
R_FILE = trimesh.transformations.euler_matrix(0.54, -0.99, 0.21)[:3, :3]
T_FILE = np.eye(4)
T_FILE[:3, :3] = R_FILE
T_FILE[:3, 3] = [30.0, -20.0, 50.0]


def cylinder():
    return trimesh.creation.cylinder(radius=10, height=20, sections=64)


def notched_cylinder():
    """A cylinder with a block stuck on its side, off-centre in height: no rotation survives."""
    block = trimesh.creation.box([3, 3, 3]).apply_translation([10.0, 0, 5.0])
    return trimesh.util.concatenate([cylinder(), block])


SHAPES = {
    # name: (mesh, kind, number of discrete members other than the identity, continuous axes)
    "cylinder": (cylinder, "continuous+flip", 1, 1),
    "cone": (lambda: trimesh.creation.cone(radius=10, height=20, sections=64), "continuous", 0, 1),
    "hexagonal prism": (lambda: trimesh.creation.cylinder(radius=10, height=15, sections=6), "D6", 11, 0),
    "box": (lambda: trimesh.creation.box([10, 20, 30]), "D2", 3, 0),
    "cube": (lambda: trimesh.creation.box([10, 10, 10]), "O24", 23, 0),
    "notched cylinder": (notched_cylinder, "none", 0, 0),
}


def _load(tmp_path, tm, placed: bool):
    tm = tm.copy()
    if placed:
        tm.apply_transform(T_FILE)
    path = tmp_path / "m.ply"
    tm.export(path)
    return load_mesh(path, up="y"), tm


def _symmetry_check(tm):
    """``f(T)``: how much farther surface points land from the file's surface once moved by ``T``
    than unmoved (largest nearest-neighbour distance to a dense sample), share of the extent."""
    from scipy.spatial import cKDTree

    ref, _ = trimesh.sample.sample_surface(tm, 30000, seed=1)
    pts, _ = trimesh.sample.sample_surface(tm, 2000, seed=2)
    tree = cKDTree(ref)
    still = tree.query(pts)[0].max()
    extent = np.ptp(tm.vertices, axis=0).max()
    return lambda T: float((tree.query(pts @ T[:3, :3].T + T[:3, 3])[0].max() - still) / extent)


@pytest.mark.parametrize("placed", [False, True], ids=["aligned", "placed"])
@pytest.mark.parametrize("name", list(SHAPES))
def test_known_symmetries_are_found_exactly(tmp_path, name, placed):
    make, kind, n_disc, n_cont = SHAPES[name]
    mesh, tm = _load(tmp_path, make(), placed)
    s = detect_symmetries(mesh)
    assert (s.kind, len(s.discrete), len(s.continuous)) == (kind, n_disc, n_cont)
    check = _symmetry_check(tm)
    assert s.is_symmetric == (kind != "none")
    # in the FILE's frame and units: every listed transform maps the file's surface onto itself
    for d in s.discrete:
        T = np.asarray(d).reshape(4, 4)
        assert np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-6) and np.allclose(T[3], [0, 0, 0, 1])
        assert check(T) < 0.01
    for c in s.continuous:
        axis, offset = np.asarray(c["axis"]), np.asarray(c["offset"])
        true_axis = R_FILE[:, 2] if placed else np.array([0, 0, 1.0])  # trimesh builds along z
        assert abs(axis @ true_axis) == pytest.approx(1, abs=1e-4)
        # the axis passes through the centroid of the surface (the file's origin, moved)
        c0 = T_FILE[:3, 3] if placed else np.zeros(3)
        off = offset - c0
        if name == "cylinder":
            assert np.linalg.norm(off) < 1e-3
        else:  # a cone's surface centroid lies on the axis, away from the origin
            assert np.linalg.norm(off - (off @ axis) * axis) < 1e-3
    # every sampled member of the group is a symmetry too
    for T in s.transforms(step_deg=40.0)[1:]:
        assert check(T) < 0.01


def test_group_listing_and_bop_form(tmp_path):
    mesh, _ = _load(tmp_path, cylinder(), True)
    s = detect_symmetries(mesh)
    Rs = s.rotations(step_deg=10.0)
    assert Rs.shape == (2 * 36, 3, 3) and np.allclose(Rs[0], np.eye(3))
    assert np.allclose(np.einsum("kij,kil->kjl", Rs, Rs), np.eye(3), atol=1e-9)
    # the same rotations in the norm frame, where trimesh's z axis is R_orig2canon @ R_FILE z
    a = mesh.R_orig2canon @ R_FILE[:, 2]
    for R in s.rotations_norm(mesh, step_deg=30.0):
        assert abs(abs(a @ R @ a) - 1) < 1e-6
    box = detect_symmetries(_load(tmp_path, SHAPES["box"][0](), False)[0])
    assert box.transforms().shape == (4, 4, 4)


def test_to_dict_round_trip_is_json_safe(tmp_path):
    for name in ("cylinder", "hexagonal prism", "notched cylinder"):
        s = detect_symmetries(_load(tmp_path, SHAPES[name][0](), True)[0])
        d = json.loads(json.dumps(s.to_dict()))
        assert set(d) == {"symmetries_continuous", "symmetries_discrete"}
        back = Symmetries.from_dict(d)
        assert back.to_dict() == d and back.is_symmetric == s.is_symmetric
        assert np.allclose(back.transforms(20.0), s.transforms(20.0))
    # one object of a BOP models_info.json (other keys ignored, fields absent = none)
    bop = Symmetries.from_dict({"diameter": 10.0, "symmetries_discrete": [np.eye(4).ravel().tolist()]})
    assert bop.is_symmetric and not bop.continuous and bop.kind == "discrete2"
    assert not Symmetries.from_dict({"diameter": 1.0}).is_symmetric
    with pytest.raises(ValueError):
        Symmetries.from_dict({"symmetries_discrete": [[1, 2, 3]]})


def test_an_asymmetric_mesh_has_none(horse_path):
    s = detect_symmetries(load_mesh(horse_path))
    assert not s.is_symmetric and s.kind == "none" and s.to_dict() == {"symmetries_continuous": [],
                                                                       "symmetries_discrete": []}


def test_a_100k_face_mesh_is_fast(tmp_path, capsys):
    tm = trimesh.creation.cylinder(radius=10, height=15, sections=6)  # the slow path: an isotropic inertia
    while len(tm.faces) < 90_000:  # 98,304 faces
        tm = tm.subdivide()
    mesh, _ = _load(tmp_path, tm, True)
    t0 = time.perf_counter()
    s = detect_symmetries(mesh)
    dt = time.perf_counter() - t0
    with capsys.disabled():
        print(f"\n  symmetry detection of {len(tm.faces):,} faces: {dt:.2f} s ({s.kind})")
    assert s.kind == "D6" and dt < 10.0


def _random_placements(n: int, seed: int):
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(seed)
    for _ in range(n):
        T = np.eye(4)
        T[:3, :3] = Rotation.random(random_state=int(rng.integers(1 << 30))).as_matrix()
        T[:3, 3] = rng.uniform(-50, 50, 3)
        yield T


@pytest.mark.parametrize("name", ["hexagonal prism", "cube"])
def test_the_group_is_the_same_in_any_placement(name):
    """A hexagonal prism's covariance is nearly isotropic (radius 10, height 15): its eigenvectors in the
    hexagon's plane are arbitrary and pass as approximate half-turns beside the exact flips found by the
    scan, a few degrees apart; closing them together overflowed into a wrong group ("discrete5") in 4 of
    these 8 placements of the prism and 2 of the cube's before the near-duplicate axes were merged."""
    make, kind, n_disc, _ = SHAPES[name]
    for T in _random_placements(8, seed=2 if name == "cube" else 1):
        tm = make()
        tm.apply_transform(T)
        s = detect_symmetries(tm)
        assert (s.kind, len(s.discrete)) == (kind, n_disc)
        check = _symmetry_check(tm)
        assert all(check(np.asarray(d).reshape(4, 4)) < 0.01 for d in s.discrete)


def test_a_100k_face_prism_in_any_placement_is_d6(tmp_path):
    tm0 = trimesh.creation.cylinder(radius=10, height=15, sections=6)
    while len(tm0.faces) < 90_000:  # 98,304 faces
        tm0 = tm0.subdivide()
    bare = np.eye(4)
    bare[:3, :3] = R_FILE  # this placement without translation gave "discrete5" (two flips 3.6 deg apart)
    for i, T in enumerate([bare, *_random_placements(2, seed=5)]):
        tm = tm0.copy()
        tm.apply_transform(T)
        tm.export(tmp_path / f"p{i}.ply")
        s = detect_symmetries(load_mesh(tmp_path / f"p{i}.ply", up="y"))
        assert (s.kind, len(s.discrete)) == ("D6", 11)


def bottle(label: bool = True):
    """A wine bottle, a 64-section revolve about z with a neck; ``label``: an open strip of a cylinder just
    outside the glass over 120 degrees (as Sweet Home 3D's wine bottle has), whose area moves the surface
    centroid 1.5% of the diameter off the axis and tilts the principal axis by 1 degree."""
    prof = np.array([[0, 0], [1.0, 0], [1.0, 3.0], [0.9, 3.4], [0.35, 4.0], [0.3, 5.2], [0.33, 5.3], [0, 5.3]])
    tm = trimesh.creation.revolve(prof, sections=64)
    if not label:
        return tm
    th = np.linspace(-np.pi / 3, np.pi / 3, 9)
    V = np.array([[1.01 * np.cos(t), 1.01 * np.sin(t), z] for t in th for z in (0.8, 2.4)])
    F = [[2 * i, 2 * i + 2, 2 * i + 1] for i in range(8)] + [[2 * i + 1, 2 * i + 2, 2 * i + 3] for i in range(8)]
    return trimesh.util.concatenate([tm, trimesh.Trimesh(V, F, process=False)])


def column(capital=(2.4, 2.4)):
    """A porch column: a tall round shaft on a square plinth under a box capital (square: C4; wider than the
    plinth one way, like an Ionic capital's volutes: C2)."""
    shaft = trimesh.creation.cylinder(radius=0.8, height=10, sections=64)
    base = trimesh.creation.box([2.2, 2.2, 0.5]).apply_translation([0, 0, -5.25])
    cap = trimesh.creation.box([capital[0], capital[1], 0.8]).apply_translation([0, 0, 5.4])
    return trimesh.util.concatenate([shaft, base, cap])


@pytest.mark.parametrize("placed", [False, True], ids=["aligned", "placed"])
def test_a_labelled_bottle_is_round(tmp_path, placed):
    """About the centroid's axis the rotations fail (C7 was found on the real bottle); the axis re-fitted
    near it holds, and the symmetry is given about that line."""
    mesh, tm = _load(tmp_path, bottle(), placed)
    s = detect_symmetries(mesh)
    assert (s.kind, len(s.discrete), len(s.continuous)) == ("continuous", 0, 1)  # the neck: no flip
    axis, offset = np.asarray(s.continuous[0]["axis"]), np.asarray(s.continuous[0]["offset"])
    true_axis, origin = (R_FILE[:, 2], T_FILE[:3, 3]) if placed else (np.array([0, 0, 1.0]), np.zeros(3))
    assert abs(axis @ true_axis) > math.cos(math.radians(0.3))
    off = offset - origin
    assert np.linalg.norm(off - (off @ true_axis) * true_axis) < 0.01  # on the glass's axis (radius 1)
    centroid = (tm.area_faces[:, None] * tm.triangles_center).sum(axis=0) / tm.area
    assert np.linalg.norm(np.cross(centroid - origin, true_axis)) > 0.05  # ... which the surface centroid is not on


@pytest.mark.parametrize("capital, kind", [((2.4, 2.4), "C4"), ((3.2, 1.8), "C2")])
def test_a_column_is_not_round_for_its_capital(tmp_path, capital, kind):
    """The capital is a small part of a tall column: its corners' deviation under a rotation about the shaft
    is held by a few points (the mean barely grows), which the concentration rule catches: the square one
    was found continuous."""
    mesh, _ = _load(tmp_path, column(capital), True)
    s = detect_symmetries(mesh)
    assert s.kind == kind and not s.continuous


def bowl(toppings=()):
    """A 64-section bowl (a revolve) with small boxes lying in it off the axis (Sweet Home 3D's bowl with salad
    was found continuous for its toppings)."""
    prof = np.array([[0, 0], [1.5, 0], [3.0, 0.6], [4.0, 2.0], [3.9, 2.05], [2.9, 0.7], [1.5, 0.1], [0, 0.1]])
    parts = [trimesh.creation.revolve(prof, sections=64)]
    parts += [trimesh.creation.box(size).apply_translation(at) for size, at in toppings]
    return trimesh.util.concatenate(parts)


@pytest.mark.parametrize("n_toppings", [0, 1, 2, 3])
def test_small_parts_off_the_axis_break_a_round_symmetry(tmp_path, n_toppings):
    """Their deviation stays within the mean and tail tolerances (a bowl 8 wide, boxes under 1): the old rule
    found 1 and 2 toppings continuous, 3 C3; the tail held by a few points, many times the mean, breaks it."""
    toppings = [([0.8, 0.5, 0.3], [1.2, 0.3, 0.3]), ([0.5, 0.9, 0.3], [-0.6, -1.4, 0.35]),
                ([0.6, 0.6, 0.4], [-1.0, 1.0, 0.4])][:n_toppings]
    s = detect_symmetries(_load(tmp_path, bowl(toppings), True)[0])
    assert s.kind == ("continuous" if n_toppings == 0 else "none")
