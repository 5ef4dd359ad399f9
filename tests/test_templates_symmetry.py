"""The template bank of a symmetric shape (issue 30): one render per symmetry class, the others given its
features; the classes kept in the embedding file (versioned, hash-checked, old files still load); the polish
spends no renders moving along a continuous symmetry."""

import json
import types

import numpy as np
import pytest
import trimesh

from pfs_cli.embedding import EmbeddingError, ShapeEmbedding, load_embedding, save_embedding
from pfs_cli.mesh import load_mesh
from pfs_cli.pose import Viewpoint, geodesic_error_deg, viewpoint_to_rotation
from pfs_cli.predict.refine import RefineConfig, Refiner, quotient_moves
from pfs_cli.predict.symmetric import Quotient, resolve
from pfs_cli.predict.templates import bank_fits, bank_grid, build_bank

CFG = RefineConfig()


def c2_trimesh():
    """A box with two knobs that a half-turn about the up axis (y) swaps: C2 only."""
    knobs = [trimesh.creation.box([3, 3, 3]).apply_translation(t) for t in ([6, 8, 3], [-6, 8, -3])]
    return trimesh.util.concatenate([trimesh.creation.box([10, 20, 30])] + knobs)


@pytest.fixture(scope="module")
def meshes(tmp_path_factory):
    d = tmp_path_factory.mktemp("sym")
    trimesh.creation.cylinder(radius=10, height=30, sections=64).export(d / "cyl.obj")
    c2_trimesh().export(d / "c2.obj")
    return {"cylinder": load_mesh(d / "cyl.obj", up="z"), "C2": load_mesh(d / "c2.obj", up="y")}


class CountingRefiner:
    """A stand-in for Refiner.render_crops / features: counts renders; a template's feature encodes its
    rotation (so a template that got its representative's row is told apart from one rendered itself)."""

    scorer_name, comparator_sha256, cfg = "match features", None, CFG

    def __init__(self):
        self.renders = 0

    def render_crops(self, mesh, rotations, distance):
        import torch

        self.renders += len(rotations)
        return torch.tensor(np.stack([np.asarray(R).ravel() for R in rotations]), dtype=torch.float32)

    def features(self, crops):
        import torch

        x = torch.cat([crops, torch.ones(len(crops), 1)], 1)
        return torch.nn.functional.normalize(x, dim=1)


def _bank(mesh, refiner):
    sym = resolve("auto", mesh)
    q = Quotient.of(sym, mesh.R_orig2canon)
    return build_bank(refiner, mesh, CFG.bank_azimuth_step_deg, CFG.bank_elevations_deg, quotient=q, symmetry=sym), sym, q


@pytest.mark.parametrize("name, rendered", [("cylinder", 8), ("C2", 96)])
def test_one_render_per_class_and_the_classes_are_the_symmetry(meshes, name, rendered):
    mesh, r = meshes[name], CountingRefiner()
    bank, sym, q = _bank(mesh, r)
    az, el = bank_grid(CFG.bank_azimuth_step_deg, CFG.bank_elevations_deg)
    assert sym["kind"] == ("continuous+flip" if name == "cylinder" else "C2")
    assert r.renders == rendered == bank.n_rendered and bank.n_templates == len(az) * len(el) == 192
    rots = [viewpoint_to_rotation(Viewpoint(float(a), float(e), 0.0)) for e in el for a in az]
    for i, c in enumerate(bank.classes):  # each template carries its class representative's features
        np.testing.assert_array_equal(bank.features[i], bank.features[c])
        assert q.distance_deg(rots[i], rots[c]) < 1e-3  # on this grid the classes are exact
    if name == "cylinder":  # a whole azimuth ring is one template
        assert sorted(np.unique(bank.classes)) == [e * len(az) for e in range(len(el))]
    else:  # a half-turn about the up axis: azimuth a and a + 180 deg
        A = len(az)
        assert all(bank.classes[e * A + a] == e * A + a % (A // 2) for e in range(len(el)) for a in range(A))
    # an asymmetric shape (no quotient): every template rendered, no classes
    r2 = CountingRefiner()
    plain = build_bank(r2, mesh, CFG.bank_azimuth_step_deg, CFG.bank_elevations_deg)
    assert r2.renders == 192 and plain.classes is None and plain.meta["symmetry"] is None


def test_a_representative_shows_the_members_picture(meshes, renderer):
    """With real renders: the cylinder's template at azimuth 0 is the picture at azimuth 135 (the feature the
    bank gives that template), to the render's pixel noise."""
    from pfs_cli.predict import Predictor

    p = Predictor(None, tta=False)
    crops = p.refiner.render_crops(meshes["cylinder"], [viewpoint_to_rotation(Viewpoint(a, 30.0, 0.0))
                                                        for a in (0.0, 135.0)], CFG.distance_radii)
    f = p.refiner.features(crops).numpy()
    assert float(f[0] @ f[1]) > 0.99


def test_the_classes_are_saved_and_loaded_and_checked(tmp_path, meshes):
    mesh = meshes["cylinder"]
    bank, sym, _ = _bank(mesh, CountingRefiner())
    emb = ShapeEmbedding(None, _meta(mesh, sym), templates=bank)
    path = save_embedding(emb, tmp_path / "cyl.npz")
    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files}
    assert arrays["template_features"].shape[0] == 8 and arrays["template_classes"].shape == (192,)
    back = load_embedding(path).templates
    np.testing.assert_array_equal(back.features, bank.features)
    np.testing.assert_array_equal(back.classes, bank.classes)
    assert back.meta["format"] == "pfs-templates/2" and back.meta["symmetry"] == bank.meta["symmetry"]
    # fits the embedding's own symmetry, not another one nor none (rendered again in full then)
    fake = types.SimpleNamespace(cfg=CFG, scorer_name="match features", comparator_sha256=None)
    assert bank_fits(back, fake, sym) and not bank_fits(back, fake, None)
    assert not bank_fits(back, fake, {**sym, "symmetries_discrete": []})
    meta = json.loads(arrays["meta"].tobytes())
    edits = [("template_classes", lambda a: np.roll(a, 1), "classes_sha256"),
             ("template_classes", lambda a: a.astype(np.int64), "int32"),
             ("template_features", lambda a: a[:4], "template features"),
             ("meta", lambda m: {**m, "templates": {**m["templates"], "format": "pfs-templates/9"}}, "pfs-templates/9")]
    for key, edit, match in edits:
        bad = dict(arrays)
        if key == "meta":
            bad["meta"] = np.frombuffer(json.dumps(edit(meta)).encode(), dtype=np.uint8)
        else:
            bad[key] = edit(arrays[key])
        np.savez(tmp_path / "bad.npz", **bad)
        with pytest.raises(EmbeddingError, match=match) as e:
            load_embedding(tmp_path / "bad.npz")
        assert "\n" not in str(e.value) and "bad.npz" in str(e.value)
    no_classes = {k: v for k, v in arrays.items() if k != "template_classes"}
    np.savez(tmp_path / "bad.npz", **no_classes)
    with pytest.raises(EmbeddingError, match="symmetry classes are incomplete"):
        load_embedding(tmp_path / "bad.npz")


def test_a_bank_file_of_format_1_still_loads(tmp_path, meshes):
    """Files written before the classes (pfs-templates/1: one row per template) load as they were."""
    mesh = meshes["C2"]
    plain = build_bank(CountingRefiner(), mesh, CFG.bank_azimuth_step_deg, CFG.bank_elevations_deg)
    path = save_embedding(ShapeEmbedding(None, _meta(mesh, None), templates=plain), tmp_path / "c2.npz")
    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files}
    meta = json.loads(arrays["meta"].tobytes())
    t = {k: v for k, v in meta["templates"].items() if k not in ("symmetry", "class_tol_deg")}
    arrays["meta"] = np.frombuffer(json.dumps({**meta, "templates": {**t, "format": "pfs-templates/1"}}).encode(),
                                   dtype=np.uint8)
    np.savez(tmp_path / "old.npz", **arrays)
    back = load_embedding(tmp_path / "old.npz").templates
    assert back.classes is None and back.n_rendered == 192
    np.testing.assert_array_equal(back.features, plain.features)
    fake = types.SimpleNamespace(cfg=CFG, scorer_name="match features", comparator_sha256=None)
    assert bank_fits(back, fake, resolve("auto", mesh))  # a full bank fits any symmetry


def _meta(mesh, sym):
    from pfs_cli.embedding import embedding_meta
    from pfs_cli.model import ModelConfig

    meta = embedding_meta(mesh, {"name": "test", "sha256": "0" * 64}, ModelConfig(encoder="none"))
    if sym is not None:
        meta["symmetry"] = sym
    return meta


def test_the_polish_renders_no_move_along_a_continuous_symmetry(meshes):
    """At elevation 0 the camera's y turn of a shape round about its up axis is a turn along the symmetry:
    the climb does not render it; a C2 shape's (or an asymmetric one's) moves are all rendered."""
    from pfs_cli.predict.refine import _AXIS_MOVES, move

    sym = {"cylinder": resolve("auto", meshes["cylinder"]), "C2": resolve("auto", meshes["C2"])}
    qc = Quotient.of(sym["cylinder"], meshes["cylinder"].R_orig2canon)
    qd = Quotient.of(sym["C2"], meshes["C2"].R_orig2canon)
    R = viewpoint_to_rotation(Viewpoint(40.0, 0.0, 0.0))
    cands = [move(R, m, 5.0) for m in _AXIS_MOVES]
    kept = quotient_moves(qc, R, cands, 5.0)
    assert len(kept) == 4  # camera x (elevation) and z (in-plane) turns; the two y turns dropped
    for K in kept:
        assert min(geodesic_error_deg(K, move(R, m, 5.0)) for m in _AXIS_MOVES if m[1] == 0) < 1e-4
    assert len(quotient_moves(qd, R, cands, 5.0)) == 6

    # the climb itself: every score call is counted; the best class is 12 deg up in elevation
    target = viewpoint_to_rotation(Viewpoint(0.0, 12.0, 0.0))

    def climb(quotient):
        calls = []

        def score(rots):
            calls.append(len(rots))
            return np.array([-qc.distance_deg(x, target) for x in rots])

        fake = types.SimpleNamespace(cfg=CFG)
        Rf, s = Refiner._climb(fake, R, score([R])[0], score, CFG.polish_steps_deg, False, quotient)
        return sum(calls) - 1, s

    full, s_full = climb(None)
    quot, s_quot = climb(qc)
    assert quot < full and s_quot >= s_full - 0.5 and s_quot > -2.0
