"""Symmetry through the tool (issue 30): eval bop --symmetry, the embedding's symmetry, the record's canonical
member and merged alternatives, the quotient search, and detected vs true groups in the symmetric error."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import trimesh
from typer.testing import CliRunner

try:
    from bop_fixture import OBJ_ASYM, OBJ_SYM, ROT_Z_180, OraclePredictor, make_tiny_bop
except ImportError:  # tests/ imported as a package
    from tests.bop_fixture import OBJ_ASYM, OBJ_SYM, ROT_Z_180, OraclePredictor, make_tiny_bop

from conftest import ROOT, SAMPLES
from pfs_cli.cli import app
from pfs_cli.evaluate import run_bop_eval
from pfs_cli.evaluate.bop_format import symmetry_pairs
from pfs_cli.evaluate.metrics import symmetric_rotation_error_deg
from pfs_cli.pose import Viewpoint, axis_angle_to_rotation, random_rotation, viewpoint_to_rotation
from pfs_cli.predict.symmetric import EQUIVALENT_DEG, Quotient
from pfs_cli.symmetry import Symmetries, detect_symmetries

runner = CliRunner()
OFFSET = ROT_Z_180 @ axis_angle_to_rotation([1, 0, 0], 20.0)  # the symmetry of obj 2, then 20 deg about model X


def run(*args):
    return runner.invoke(app, [str(a) for a in args])


def T4(R):
    T = np.eye(4)
    T[:3, :3] = R
    return T.reshape(16).tolist()


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    return make_tiny_bop(tmp_path_factory.mktemp("tiny") / "bop")


# --- eval bop --symmetry ---------------------------------------------------------------------------


def test_eval_symmetry_modes_sources_and_errors(tiny, tmp_path):
    oracle = OraclePredictor(tiny.root, R_obj_offset=OFFSET)
    auto = run_bop_eval(tiny.root, oracle)
    none = run_bop_eval(tiny.root, oracle, symmetry="none")
    f = tmp_path / "sym.json"
    f.write_text(json.dumps({str(OBJ_SYM): {"symmetries_discrete": [T4(ROT_Z_180)]}}))
    from_file = run_bop_eval(tiny.root, oracle, symmetry=f)
    per = {m: s["per_object"] for m, s in (("auto", auto), ("none", none), ("file", from_file))}
    sym, asym = str(OBJ_SYM), str(OBJ_ASYM)
    assert [per[m][sym]["symmetry_source"] for m in ("auto", "none", "file")] == ["dataset", "none", "file"]
    assert all(per[m][asym]["symmetry_source"] == "none" for m in per)  # not in models_info, none detected
    assert per["auto"][sym]["detected_kind"] == "C2" and per["auto"][asym]["detected_kind"] == "none"
    assert per["auto"][sym]["add_metric"] == "ADD-S" and per["none"][sym]["add_metric"] == "ADD"
    assert auto["symmetry"] == "auto" and none["symmetry"] == "none" and from_file["symmetry"] == f"file:{f}"
    # the symmetric error of the symmetric object: 20 deg with its symmetry, 180 without
    assert per["auto"][sym]["median_err_deg"] == pytest.approx(20.0, abs=1e-4)
    assert per["file"][sym]["median_err_deg"] == pytest.approx(20.0, abs=1e-4)
    assert per["none"][sym]["median_err_deg"] == pytest.approx(180.0, abs=1e-4)
    assert per["auto"][sym]["acc_pi6"] >= per["none"][sym]["acc_pi6"]
    assert per["auto"][asym]["median_err_deg"] == per["none"][asym]["median_err_deg"]


def test_eval_auto_falls_back_to_the_detected_symmetry(tiny, tmp_path):
    root = tmp_path / "bop"
    shutil.copytree(tiny.root, root)
    info_path = root / "models" / "models_info.json"
    info = json.loads(info_path.read_text())
    info[str(OBJ_SYM)].pop("symmetries_discrete")
    info_path.write_text(json.dumps(info))
    oracle = OraclePredictor(root, R_obj_offset=OFFSET)
    s = run_bop_eval(root, oracle, objects=[OBJ_SYM])
    o = s["per_object"][str(OBJ_SYM)]
    assert o["symmetry_source"] == "detected" and o["symmetry_kind"] == "C2" and o["symmetric"]
    assert o["median_err_deg"] == pytest.approx(20.0, abs=0.2)  # the detected axis is the true one within 0.1 deg


def test_eval_symmetry_file_errors_are_one_line(tiny, tmp_path):
    from pfs_cli.errors import PfsError

    bad = tmp_path / "bad.json"
    for text, match in (("{", "not valid JSON"), ('{"x": {}}', "not an integer obj_id"),
                        ('{"2": {"symmetries_discrete": [[1, 0]]}}', "16 finite numbers")):
        bad.write_text(text)
        with pytest.raises(PfsError, match=match) as e:
            run_bop_eval(tiny.root, OraclePredictor(tiny.root), symmetry=bad)
        assert "\n" not in str(e.value)


def test_sampled_group_is_the_old_enumeration():
    """BOP's continuous x discrete group as bop_format enumerated it before Symmetries.transforms took over."""
    axis, off, Rd = np.array([0.0, 0.6, 0.8]), np.array([1.0, 2.0, 3.0]), axis_angle_to_rotation([1, 0, 0], 180.0)
    Td = np.eye(4)
    Td[:3, :3], Td[:3, 3] = Rd, [0, 4.0, 6.0]
    sym = Symmetries.from_dict({"symmetries_continuous": [{"axis": axis.tolist(), "offset": off.tolist()}],
                                "symmetries_discrete": [Td.reshape(16).tolist()]})
    old = [(Rd, Td[:3, 3])]
    for s in range(1, 72):
        Rc = axis_angle_to_rotation(axis, 5.0 * s)
        tc = off - Rc @ off
        old += [(Rc, tc), (Rc @ Rd, Rc @ Td[:3, 3] + tc)]
    new = symmetry_pairs(sym)
    assert len(new) == len(old)
    rng = np.random.default_rng(0)
    for _ in range(20):
        A, B = random_rotation(rng), random_rotation(rng)
        assert symmetric_rotation_error_deg(A, B, new) == pytest.approx(symmetric_rotation_error_deg(A, B, old), abs=1e-9)


# --- the embedding and the record ------------------------------------------------------------------


@pytest.fixture(scope="module")
def weights(tmp_path_factory):
    from pfs_cli.model import ModelConfig
    from pfs_cli.weights import make_random_weights

    d = tmp_path_factory.mktemp("w")
    return make_random_weights(d / "a.pt", ModelConfig(resnet_width=8, image_size_px=64, view_size_px=32), seed=1,
                               name="test-a")


@pytest.fixture(scope="module")
def cylinder_obj(tmp_path_factory):
    path = tmp_path_factory.mktemp("cyl") / "cylinder.obj"
    trimesh.creation.cylinder(radius=10, height=30, sections=64).export(path)
    return path


def test_embedding_carries_the_symmetry_and_a_bad_field_is_one_line(tmp_path, weights, cylinder_obj):
    from pfs_cli.embedding import EmbeddingError, load_embedding

    out = tmp_path / "cyl.npz"
    res = run("embed-shape", cylinder_obj, "--out", out, "--weights", weights, "--no-refine", "--no-tta", "--json")
    assert res.exit_code == 0, res.output
    assert json.loads(res.stdout)["symmetry"] == "continuous+flip"
    sym = load_embedding(out).meta["symmetry"]
    assert sym["source"] == "detected" and sym["kind"] == "continuous+flip"
    assert len(sym["symmetries_continuous"]) == 1 and len(sym["symmetries_discrete"]) == 1
    none = tmp_path / "none.npz"
    assert run("embed-shape", cylinder_obj, "--out", none, "--weights", weights, "--no-refine", "--no-tta",
               "--symmetry", "none").exit_code == 0
    assert "symmetry" not in load_embedding(none).meta  # as in files made before issue 30: they load
    with np.load(out) as z:
        arrays = {k: z[k] for k in z.files}
    meta = json.loads(arrays["meta"].tobytes())
    for bad, match in (({**sym, "source": "guess"}, "source 'guess'"),
                       ({**sym, "symmetries_discrete": [[1.0] * 16]}, "not a proper rotation"),
                       ("yes", "not an object")):
        arrays["meta"] = np.frombuffer(json.dumps({**meta, "symmetry": bad}).encode(), dtype=np.uint8)
        np.savez(tmp_path / "bad.npz", **arrays)
        with pytest.raises(EmbeddingError, match=match) as e:
            load_embedding(tmp_path / "bad.npz")
        assert "\n" not in str(e.value) and "symmetry" in str(e.value)


def test_predict_a_cylinder_reports_one_member_per_class(tmp_path, weights, cylinder_obj):
    import jsonschema

    from pfs_cli.mesh import up_rotation

    schema = json.loads((ROOT / "docs" / "pose.schema.json").read_text())
    photo = SAMPLES / "photos" / "horse_00.jpg"
    args = ("predict", photo, cylinder_obj, "--weights", weights, "--json", "--no-overlay", "--no-refine",
            "--no-tta", "--bbox", "200,150,160,200", "--top-k", 6)
    res = run(*args)
    assert res.exit_code == 0, res.output
    rec = json.loads(res.stdout)
    jsonschema.validate(rec, schema)
    assert rec["symmetry"]["kind"].startswith("continuous") and rec["symmetry"]["source"] == "detected"
    q = Quotient.of(rec["symmetry"], up_rotation("y"))
    R = viewpoint_to_rotation(Viewpoint.from_dict(rec["viewpoint"]))
    np.testing.assert_allclose(q.canonical(R), R, atol=1e-6)  # the reported member is the canonical one
    alts = [viewpoint_to_rotation(Viewpoint.from_dict(a["viewpoint"])) for a in rec["alternatives"]]
    for i in range(len(alts)):
        for j in range(i):
            assert q.distance_deg(alts[i], alts[j]) >= EQUIVALENT_DEG
    scores = [a["score"] for a in rec["alternatives"]]
    assert scores == sorted(scores, reverse=True) and max(scores) <= 1.0
    # none: no symmetry key content, the network's own alternatives
    res = run(*args, "--symmetry", "none")
    assert res.exit_code == 0, res.output
    plain = json.loads(res.stdout)
    jsonschema.validate(plain, schema)
    assert plain["symmetry"] is None and len(plain["alternatives"]) == 6
    assert plain["confidence"] == rec["confidence"]  # the per-angle confidence is the network's, unchanged
    # a FILE: the symmetry as given
    f = tmp_path / "s.json"
    f.write_text(json.dumps({"symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]}))
    res = run(*args, "--symmetry", f)
    assert res.exit_code == 0, res.output
    assert json.loads(res.stdout)["symmetry"]["source"] == "file"
    res = run(*args, "--symmetry", tmp_path / "missing.json")
    assert res.exit_code == 1 and "no such file" in res.output


def test_canonical_member_and_class_distance():
    """Closed-form class distance and canonical member agree with a fine sampling of the group."""
    from pfs_cli.pose import geodesic_error_deg

    F = T4(axis_angle_to_rotation([1, 0, 0], 180.0))
    sym = Symmetries([{"axis": [0, 0, 1], "offset": [0, 0, 0]}], [F])
    q = Quotient.of({"source": "file", "kind": sym.kind, **sym.to_dict()}, np.eye(3))
    G = sym.rotations(0.5)
    rng = np.random.default_rng(3)
    for _ in range(10):
        A, B = random_rotation(rng), random_rotation(rng)
        assert q.distance_deg(A, B) == pytest.approx(min(geodesic_error_deg(A, B @ S) for S in G), abs=0.3)
        C = q.canonical(A)
        assert q.distance_deg(A, C) < 1e-5
        S = G[rng.integers(len(G))]
        np.testing.assert_allclose(q.canonical(A @ S), C, atol=1e-6)  # one member per class, whatever the input


def test_search_bank_candidates_are_distinct_classes():
    """The global search over a bank of a shape symmetric about its up axis: candidates in distinct classes."""
    from pfs_cli.embedding import TemplateBank
    from pfs_cli.predict.templates import search_bank

    rng = np.random.default_rng(0)
    az, el = np.arange(24) * 15.0, np.array([-30.0, 0.0, 30.0, 60.0])
    # templates that depend on the elevation only (a body of revolution about the up axis), plus a little noise
    base = rng.normal(size=(len(el), 16))
    feats = np.repeat(base, len(az), axis=0) + 0.01 * rng.normal(size=(len(el) * len(az), 16))
    feats /= np.linalg.norm(feats, axis=1, keepdims=True)
    bank = TemplateBank(az, el, feats.astype(np.float16), {})
    inplane = np.arange(-180.0, 180.0, 30.0)
    query = rng.normal(size=(len(inplane), 16))  # the query turned in-plane: it matches only unturned (k = 6)
    query[6] = feats[len(az)]  # the elevation-0 ring at in-plane 0
    query /= np.linalg.norm(query, axis=1, keepdims=True)
    plain = search_bank(bank, query, inplane, n_candidates=3, min_sep_deg=25.0)
    bank.quotient = Quotient(np.eye(3)[None], axis=[0, 0, 1])
    quot = search_bank(bank, query, inplane, n_candidates=3, min_sep_deg=25.0)
    rots = lambda sr: [viewpoint_to_rotation(v) for v, _, _ in sr.candidates]  # noqa: E731
    plain_d = [bank.quotient.distance_deg(a, b) for i, a in enumerate(rots(plain)) for b in rots(plain)[:i]]
    assert min(plain_d) < 5.0  # without the symmetry, the candidates are members of one class (azimuths)
    quot_d = [bank.quotient.distance_deg(a, b) for i, a in enumerate(rots(quot)) for b in rots(quot)[:i]]
    assert min(quot_d) > 20.0  # with it: distinct classes (the cells' angles move below the grid step)


# --- detected vs true groups: the same symmetric errors ----------------------------------------------


def _true_groups():
    Rx, c6 = axis_angle_to_rotation([1, 0, 0], 180.0), [axis_angle_to_rotation([0, 0, 1], 60.0 * k) for k in range(6)]
    z = [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]
    return {
        "cylinder": (trimesh.creation.cylinder(radius=10, height=20, sections=64), Symmetries(z, [T4(Rx)])),
        "cone": (trimesh.creation.cone(radius=10, height=20, sections=64), Symmetries(z, [])),
        "hexagonal prism": (trimesh.creation.cylinder(radius=10, height=15, sections=6),
                            Symmetries([], [T4(R) for R in c6[1:]] + [T4(R @ Rx) for R in c6])),
        "box": (trimesh.creation.box([10, 20, 30]),
                Symmetries([], [T4(axis_angle_to_rotation(a, 180.0)) for a in np.eye(3)])),
    }


@pytest.mark.parametrize("name", list(_true_groups()))
def test_detected_symmetries_give_the_true_symmetric_errors(tmp_path, name):
    from pfs_cli.mesh import load_mesh

    tm, true = _true_groups()[name]
    path = tmp_path / "m.ply"
    tm.export(path)
    det = detect_symmetries(load_mesh(path, up="y"))
    assert (len(det.continuous), len(det.discrete)) == (len(true.continuous), len(true.discrete))
    step = 1.0  # fine sampling of a continuous axis: both groups' samples within 0.5 deg of any member
    pt, pd = symmetry_pairs(true, step), symmetry_pairs(det, step)
    rng = np.random.default_rng(7)
    G = true.rotations(step)
    e_true, e_det = [], []
    for k in range(30):
        R_gt = random_rotation(rng)
        # half near a symmetric copy of the truth (what a good prediction is), half anywhere
        R_pred = (R_gt @ G[rng.integers(len(G))] @ axis_angle_to_rotation(rng.normal(size=3), rng.uniform(0, 45))
                  if k % 2 == 0 else random_rotation(rng))
        e_true.append(symmetric_rotation_error_deg(R_pred, R_gt, pt))
        e_det.append(symmetric_rotation_error_deg(R_pred, R_gt, pd))
    np.testing.assert_allclose(e_det, e_true, atol=1.0 if true.continuous else 0.2)


# --- eval synthetic --symmetry -----------------------------------------------------------------------


@pytest.fixture(scope="module")
def symmetric_testset(tmp_path_factory):
    """A tiny synthetic test set of a cylinder and a hexagonal prism (both with up "y", so their original frame is
    not the normalised one) and an asymmetric procedural shape, with the two symmetric meshes' true groups."""
    from pfs_cli.data.corpora import Manifest, MeshEntry, write_manifest
    from pfs_cli.data.procedural import write_shape
    from pfs_cli.evaluate.synthetic import build_synthetic_testset

    root = tmp_path_factory.mktemp("symset")
    groups = _true_groups()
    entries = []
    for name in ("cylinder", "hexagonal prism"):
        path = root / f"{name.replace(' ', '_')}.ply"
        groups[name][0].export(path)
        entries.append(MeshEntry(name.replace(" ", "_"), "procedural", name, str(path), "y", "CC0", "sym", "novel"))
    entries.append(MeshEntry("blob", "procedural", "seed 10", str(write_shape(10, root / "shapes")), "z", "CC0",
                             "asym", "novel"))
    man = write_manifest(Manifest("sym", entries), root / "m.json")
    build_synthetic_testset([man], root / "ts", queries_per_mesh=4, image_size_px=64, view_size_px=32, workers=0,
                            progress=False)
    true = {e.id: groups[e.source][1] for e in entries[:2]}
    return root / "ts", true


def test_eval_synthetic_symmetry_modes_agree_with_the_true_groups(symmetric_testset, tmp_path):
    import torch

    from pfs_cli.evaluate.synthetic import evaluate_synthetic
    from pfs_cli.model import ModelConfig, PoseNet

    ts, true = symmetric_testset
    torch.manual_seed(0)
    model = PoseNet(ModelConfig(resnet_width=8, image_size_px=64, view_size_px=32, view_feature_dim=16,
                                img_feature_dim=64, fusion_dims=[64, 32, 32]))
    plain = evaluate_synthetic(model, ts, symmetry="none")
    auto = evaluate_synthetic(model, ts, symmetry="auto")
    given = evaluate_synthetic(model, ts, symmetry=true)
    assert plain["symmetry"] == {"mode": "none", "symmetric_meshes": []}
    assert auto["symmetry"] == {"mode": "auto", "symmetric_meshes": ["cylinder", "hexagonal_prism"]}
    assert given["symmetry"]["mode"] == "file" and given["symmetry"]["symmetric_meshes"] == ["cylinder", "hexagonal_prism"]
    for a, p, g in zip(auto["samples"], plain["samples"], given["samples"]):
        assert p["err_deg"] == p["plain_err_deg"] and p["symmetry_kind"] == "none"
        if a["mesh"] == "blob":  # not symmetric: the same prediction and error as without symmetry
            assert a["symmetry_kind"] == "none" and a["pred_deg"] == p["pred_deg"] and a["err_deg"] == p["err_deg"]
            continue
        assert a["symmetry_kind"] != "none" and a["err_deg"] <= a["plain_err_deg"] + 1e-6
        # detected and true groups: the same canonical answer and error (a continuous axis sampled in the metric)
        assert abs(a["err_deg"] - g["err_deg"]) < 1.5
    errs = lambda r, m: [s["err_deg"] for s in r["samples"] if s["mesh"] == m]  # noqa: E731
    assert max(errs(auto, "cylinder")) <= 90.0 + 1e-6  # any answer is within 90 deg of a member of a round flip-symmetric class
    assert auto["overall"]["acc_pi6"] == given["overall"]["acc_pi6"]


def test_the_synthetic_metric_group_maps_the_normalised_mesh_onto_itself(symmetric_testset):
    """The metric's members are turned into the normalised frame of the set's angles (a cylinder loaded with up
    "y" lies along the normalised x or y axis): each maps the normalised mesh's vertices onto its surface."""
    from pfs_cli.evaluate.synthetic import _mesh_symmetry
    from pfs_cli.evaluate.metrics import closest_point_distances
    from pfs_cli.mesh import load_mesh

    ts, _ = symmetric_testset
    entries = {e["id"]: e for e in json.loads((ts / "testset_manifest.json").read_text())["entries"]}
    for mesh_id in ("cylinder", "hexagonal_prism"):
        mesh = load_mesh(entries[mesh_id]["path"], up="y")
        meta, pairs = _mesh_symmetry("auto", mesh_id, mesh)
        assert meta is not None and pairs
        V = np.asarray(mesh.vertices, dtype=np.float64)  # normalised: unit bounding sphere about the origin
        dense = np.asarray(trimesh.Trimesh(V, mesh.faces).sample(20000, seed=0))
        for R, _t in pairs[:: max(1, len(pairs) // 12)]:
            assert closest_point_distances(V @ R.T, dense).max() < 0.05
        turned = axis_angle_to_rotation([0, 0, 1], 90.0) if mesh_id == "cylinder" else None
        if turned is not None:  # a turn about the normalised z is not a member: the frames are really different
            assert closest_point_distances(V @ turned.T, dense).max() > 0.2


def test_eval_synthetic_symmetry_file_problems_are_one_line(symmetric_testset, tmp_path):
    ts, _ = symmetric_testset
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"cylinder": {"symmetries_continuous": [{"axis": [0, 0]}]}}))
    for arg in (bad, tmp_path / "missing.json"):
        res = run("eval", "synthetic", ts, "--symmetry", arg)
        assert res.exit_code == 1 and "Traceback" not in res.output and len(res.output.strip().splitlines()) == 1
        assert str(arg.name) in res.output
