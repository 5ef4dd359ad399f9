"""`pfs embed-shape` and `pfs predict` end to end on real files (random-init weights: the
poses are not meaningful; what is tested is the plumbing, schema, frames and failures)."""

import json
import shutil
import subprocess
import sys

import jsonschema
import numpy as np
import pytest
from PIL import Image
from typer.testing import CliRunner

from conftest import ROOT, SAMPLES
from pfs_cli.cli import app

runner = CliRunner()
SCHEMA = json.loads((ROOT / "docs" / "pose.schema.json").read_text())
PHOTOS = SAMPLES / "photos"


def run(*args):
    return runner.invoke(app, [str(a) for a in args])


@pytest.fixture(autouse=True)
def in_tmp(tmp_path, monkeypatch):
    """One-image runs write their overlay to the current folder by default: keep it out of the repo."""
    monkeypatch.chdir(tmp_path)


def test_one_image_writes_its_overlay_here_by_default(tmp_path, weights, horse_path):
    res = run("predict", PHOTOS / "horse_00.jpg", horse_path, "--weights", weights["a"])
    assert res.exit_code == 0, res.output
    rec = json.loads(res.stdout)
    assert rec["overlay"] == "horse_00_overlay.png" and Image.open(tmp_path / "horse_00_overlay.png").size == (640, 480)


@pytest.fixture(scope="module")
def weights(tmp_path_factory):
    from pfs_cli.model import ModelConfig
    from pfs_cli.weights import make_random_weights

    d = tmp_path_factory.mktemp("w")
    cfg = ModelConfig(resnet_width=8, image_size_px=64, view_size_px=32)
    a = make_random_weights(d / "a.pt", cfg, seed=1, name="test-a")
    b = make_random_weights(d / "b.pt", cfg, seed=2, name="test-b")
    pc = make_random_weights(d / "pc.pt", ModelConfig(encoder="pc", resnet_width=8, image_size_px=64, n_points=256), seed=3)
    none = make_random_weights(d / "none.pt", ModelConfig(encoder="none", resnet_width=8, image_size_px=64), seed=4)
    return {"a": a, "b": b, "pc": pc, "none": none}


def test_single_image_json_follows_the_schema(weights, horse_path):
    gt = json.loads((PHOTOS / "horse_00.json").read_text())
    res = run("predict", PHOTOS / "horse_00.jpg", horse_path, "--weights", weights["a"], "--json", "--no-overlay",
              "--bbox", ",".join(map(str, gt["bbox"])), "--top-k", 4)
    assert res.exit_code == 0, res.output
    rec = json.loads(res.stdout)
    jsonschema.validate(rec, SCHEMA)
    assert rec["frame"] == "allocentric" and rec["t_obj2cam"] is None and "intrinsics" in rec["t_note"]
    assert len(rec["alternatives"]) == 4 and rec["alternatives"][0]["viewpoint"] == pytest.approx(rec["viewpoint"])
    assert rec["weights"]["kind"] == "random init" and "not meaningful" in res.stderr
    assert rec["bbox"] == gt["bbox"] and rec["bbox_source"] == "given"


def test_rotation_is_reported_in_the_mesh_file_frame(weights, horse_path):
    """R_obj2cam == viewpoint rotation composed with the up-axis turn (here --up y)."""
    from pfs_cli.mesh import up_rotation
    from pfs_cli.pose import Viewpoint, viewpoint_to_rotation

    for up in ("y", "z"):
        rec = json.loads(run("predict", PHOTOS / "horse_01.jpg", horse_path, "--weights", weights["a"], "--json", "--up", up).stdout)
        R = viewpoint_to_rotation(Viewpoint.from_dict(rec["viewpoint"])) @ up_rotation(up)
        assert np.allclose(rec["R_obj2cam"], R, atol=1e-9)


def test_intrinsics_give_an_egocentric_pose_that_fills_the_box(weights, horse_path, renderer):
    from pfs_cli.camera import Intrinsics, mask_to_bbox
    from pfs_cli.mesh import load_mesh

    gt = json.loads((PHOTOS / "horse_02.json").read_text())
    k = gt["intrinsics"]
    res = run("predict", PHOTOS / "horse_02.jpg", horse_path, "--weights", weights["a"], "--json",
              "--bbox", ",".join(map(str, gt["bbox"])), "--intrinsics", f"{k['fx']},{k['fy']},{k['cx']},{k['cy']}")
    assert res.exit_code == 0, res.output
    rec = json.loads(res.stdout)
    jsonschema.validate(rec, SCHEMA)
    assert rec["frame"] == "egocentric" and rec["intrinsics_source"] == "given"
    mesh = load_mesh(horse_path)
    R_norm2cam, t_norm2cam_orig_units = mesh.pose_to_norm_file_units(np.array(rec["R_obj2cam"]), np.array(rec["t_obj2cam"]))
    mask = renderer.render(mesh, R_norm2cam, t_norm2cam_orig_units * mesh.scale, Intrinsics(**k)).mask
    x, y, w, h = mask_to_bbox(mask)
    assert np.allclose([x + w / 2, y + h / 2], [gt["bbox"][0] + gt["bbox"][2] / 2, gt["bbox"][1] + gt["bbox"][3] / 2], atol=3)
    assert np.hypot(w, h) == pytest.approx(np.hypot(gt["bbox"][2], gt["bbox"][3]), rel=0.03)


def test_refine_translation_starts_from_the_box_fit_and_says_what_it_did(weights, horse_path):
    gt = json.loads((PHOTOS / "horse_02.json").read_text())
    k = gt["intrinsics"]
    args = ("predict", PHOTOS / "horse_02.jpg", horse_path, "--weights", weights["a"], "--json", "--no-overlay",
            "--bbox", ",".join(map(str, gt["bbox"])), "--intrinsics", f"{k['fx']},{k['fy']},{k['cx']},{k['cy']}")
    plain = json.loads(run(*args).stdout)
    res = run(*args, "--refine-translation")
    assert res.exit_code == 0, res.output
    rec = json.loads(res.stdout)
    jsonschema.validate(rec, SCHEMA)
    assert plain["translation"] is None  # off by default
    tr = rec["translation"]
    assert tr["source"] in ("edges", "box") and tr["kept"] == (tr["source"] == "edges")
    assert np.allclose(tr["t_obj2cam_box"], plain["t_obj2cam"])  # it starts from the box's fit
    assert np.allclose(rec["R_obj2cam"], plain["R_obj2cam"])  # and leaves the rotation alone
    moved = not np.allclose(rec["t_obj2cam"], plain["t_obj2cam"])
    assert moved == tr["kept"] and (tr["edge_score"] > tr["box_edge_score"]) == tr["kept"]


def test_embedding_file_gives_the_same_result_as_the_mesh(tmp_path, weights, horse_path):
    emb = tmp_path / "horse.npz"
    res = run("embed-shape", horse_path, "--out", emb, "--weights", weights["a"], "--json")
    assert res.exit_code == 0, res.output
    assert json.loads(res.stdout)["dim"] == 12 * 256
    direct = json.loads(run("predict", PHOTOS / "horse_03.jpg", horse_path, "--weights", weights["a"], "--json").stdout)
    cached = json.loads(run("predict", PHOTOS / "horse_03.jpg", emb, "--weights", weights["a"], "--json").stdout)
    for key in ("viewpoint", "confidence", "mesh_sha256"):
        assert cached[key] == pytest.approx(direct[key])
    assert np.allclose(cached["R_obj2cam"], direct["R_obj2cam"], atol=1e-9)
    assert [a["viewpoint"] for a in cached["alternatives"]] == [a["viewpoint"] for a in direct["alternatives"]]
    assert cached["embedding"] == str(emb)


def test_embedding_made_with_other_weights_is_refused(tmp_path, weights, horse_path):
    emb = tmp_path / "horse.npz"
    assert run("embed-shape", horse_path, "--out", emb, "--weights", weights["a"]).exit_code == 0
    res = subprocess.run([sys.executable, "-m", "pfs_cli", "predict", str(PHOTOS / "horse_00.jpg"), str(emb),
                          "--weights", str(weights["b"])], capture_output=True, text=True)
    assert res.returncode == 1 and "made with weights test-a" in res.stderr and "Traceback" not in res.stderr
    (tmp_path / "fake.npz").write_bytes(b"PK\x03\x04 not really")
    res = run("predict", PHOTOS / "horse_00.jpg", tmp_path / "fake.npz", "--weights", weights["a"])
    assert res.exit_code == 1 and "not a pfs embedding file" in res.output


@pytest.mark.parametrize("kind", ["pc", "none"])
def test_point_cloud_and_shape_less_weights_predict(weights, horse_path, kind):
    res = run("predict", PHOTOS / "horse_00.jpg", horse_path, "--weights", weights[kind], "--json")
    assert res.exit_code == 0, res.output
    jsonschema.validate(json.loads(res.stdout), SCHEMA)


def test_folder_keeps_going_past_bad_files_and_reports_them(tmp_path, weights, horse_path):
    d = tmp_path / "photos"
    d.mkdir()
    for i in range(3):
        shutil.copy(PHOTOS / f"horse_{i:02d}.jpg", d)
    (d / "corrupt.jpg").write_bytes((PHOTOS / "horse_00.jpg").read_bytes()[:300])
    (d / "notes.png").write_text("this is not a picture")
    (d / "readme.txt").write_text("skipped: not an image suffix")
    out = tmp_path / "poses.jsonl"
    res = subprocess.run([sys.executable, "-m", "pfs_cli", "predict", str(d), str(horse_path), "--weights", str(weights["a"]),
                          "--out", str(out), "--overlay-dir", str(tmp_path / "ov")], capture_output=True, text=True)
    assert res.returncode == 1, res.stderr
    failed = [line for line in res.stderr.splitlines() if line.startswith("failed:")]
    assert len(failed) == 2 and any("corrupt.jpg" in f for f in failed) and any("notes.png" in f for f in failed)
    assert "Traceback" not in res.stderr and "3 of 5 images predicted" in res.stderr
    records = [json.loads(line) for line in out.read_text().splitlines()]
    assert [r["image"].split("/")[-1] for r in records] == ["horse_00.jpg", "horse_01.jpg", "horse_02.jpg"]
    for r in records:
        jsonschema.validate(r, SCHEMA)
        assert Image.open(r["overlay"]).size == (640, 480)


def test_folder_json_lines_on_stdout_and_boxes_file(tmp_path, weights, horse_path):
    boxes = {f"horse_{i:02d}.jpg": json.loads((PHOTOS / f"horse_{i:02d}.json").read_text())["bbox"] for i in range(4)}
    (tmp_path / "boxes.json").write_text(json.dumps(boxes))
    res = run("predict", PHOTOS, horse_path, "--weights", weights["a"], "--json", "--bbox", tmp_path / "boxes.json")
    # the folder's *_mask.png files have no box in the file: reported as failures, the rest predicted
    lines = [json.loads(line) for line in res.stdout.splitlines()]
    assert {r["image"].split("/")[-1] for r in lines} == set(boxes)
    assert all(r["bbox"] == boxes[r["image"].split("/")[-1]] for r in lines)
    assert res.exit_code == 1 and res.output.count("no box for this image") == 4


def test_rgba_crop_uses_its_alpha_box(tmp_path, weights, horse_path):
    rgb = np.asarray(Image.open(PHOTOS / "horse_01.jpg"))
    mask = np.asarray(Image.open(PHOTOS / "horse_01_mask.png")) > 127
    Image.fromarray(np.dstack([rgb, (mask * 255).astype(np.uint8)])).save(tmp_path / "cut.png")
    rec = json.loads(run("predict", tmp_path / "cut.png", horse_path, "--weights", weights["a"], "--json").stdout)
    assert rec["bbox_source"] == "alpha"
    assert rec["bbox"] == json.loads((PHOTOS / "horse_01.json").read_text())["bbox"]


BAD = {
    "wrong box": (["--bbox", "700,10,50,50"], "outside"),
    "box not numbers": (["--bbox", "1,2,3"], "expected 4 numbers"),
    "missing image": (None, "no such file"),
    "unknown weights name": (["--weights", "pfs-no-such-weights"], "pfs-no-such-weights: not a weights file nor a shipped"),
}


@pytest.mark.parametrize("case", list(BAD))
def test_bad_predict_input_is_one_line(tmp_path, weights, horse_path, case):
    extra, fragment = BAD[case]
    image = tmp_path / "none.jpg" if extra is None else PHOTOS / "horse_00.jpg"
    args = ["predict", str(image), str(horse_path)] + (extra or [])
    if "--weights" not in args:
        args += ["--weights", str(weights["a"])]
    res = subprocess.run([sys.executable, "-m", "pfs_cli", *args], capture_output=True, text=True)
    lines = [ln for ln in res.stderr.splitlines() if not ln.startswith("warning:")]
    assert res.returncode == 1 and len(lines) == 1 and fragment in lines[0] and "Traceback" not in res.stderr, res.stderr


def test_the_shipped_default_weights_predict_without_weights_option(horse_path):
    """No --weights: the shipped, trained pfs-mv-default (pfs_cli/assets/weights) is used, named in the record
    by its manifest's sha256, with no "not meaningful" warning, and finds horse_00's pose within 30 deg."""
    from pfs_cli.pose import Viewpoint, viewpoint_to_rotation
    from pfs_cli.weights import DEFAULT_WEIGHTS_NAME, list_shipped_weights, read_manifest, resolve_weights

    assert DEFAULT_WEIGHTS_NAME == "pfs-mv-default" and DEFAULT_WEIGHTS_NAME in list_shipped_weights()
    manifest = read_manifest(resolve_weights(None))
    gt = json.loads((PHOTOS / "horse_00.json").read_text())
    res = subprocess.run([sys.executable, "-m", "pfs_cli", "predict", str(PHOTOS / "horse_00.jpg"), str(horse_path),
                          "--bbox", ",".join(map(str, gt["bbox"])), "--no-refine", "--no-tta", "--no-overlay", "--json"],
                         capture_output=True, text=True, timeout=600)
    assert res.returncode == 0 and res.stderr == "", res.stderr
    rec = json.loads(res.stdout)
    jsonschema.validate(rec, SCHEMA)
    assert rec["weights"] == {"name": DEFAULT_WEIGHTS_NAME, "sha256": manifest["sha256"], "kind": "trained"}
    # the shipped calibration gives every answer one confidence: here the network model's, of the record's numbers
    from pfs_cli.predict.confidence import answer_features
    from pfs_cli.weights import load_calibration

    cal = load_calibration(manifest, resolve_weights(None))
    assert 0.0 < rec["confidence"]["overall"] < 1.0
    assert rec["confidence"]["overall"] == pytest.approx(cal.network.probability(answer_features(rec["confidence"], None, None)), abs=2e-4)
    R, R_gt = (viewpoint_to_rotation(Viewpoint.from_dict(v)) for v in (rec["viewpoint"], gt["viewpoint"]))
    err = np.degrees(np.arccos(np.clip((np.trace(R.T @ R_gt) - 1) / 2, -1, 1)))
    assert err < 30, err


def test_wrong_weights_files_are_refused_with_one_line(tmp_path, weights, horse_path):
    bad_hash = tmp_path / "h.pt"
    shutil.copy(weights["a"], bad_hash)
    manifest = json.loads(weights["a"].with_suffix(".json").read_text())
    manifest["weights_file"] = "h.pt"
    manifest["sha256"] = "0" * 64
    bad_hash.with_suffix(".json").write_text(json.dumps(manifest))
    wrong_arch = tmp_path / "arch.pt"
    shutil.copy(weights["pc"], wrong_arch)
    m2 = json.loads(weights["a"].with_suffix(".json").read_text())  # claims 'mv' for a 'pc' state dict
    m2["weights_file"] = "arch.pt"
    from pfs_cli.io import file_sha256

    m2["sha256"] = file_sha256(wrong_arch)
    wrong_arch.with_suffix(".json").write_text(json.dumps(m2))
    not_weights = tmp_path / "text.pt"
    not_weights.write_text("hello")
    for path, fragment in ((bad_hash, "sha256"), (wrong_arch, "arch.pt"), (not_weights, "text.pt")):
        res = subprocess.run([sys.executable, "-m", "pfs_cli", "predict", str(PHOTOS / "horse_00.jpg"), str(horse_path),
                              "--weights", str(path)], capture_output=True, text=True)
        assert res.returncode == 1 and len(res.stderr.strip().splitlines()) == 1 and fragment in res.stderr, res.stderr


def test_tta_views_are_the_shifted_and_mirrored_shapes(weights, horse_path):
    """Through ``embed_mesh``: row k of a TTA embedding is the encoding of the views under transform k,
    where transform (0, no mirror) is exactly the plain views, (s, mirror) gives, for the view at azimuth
    a, the render at -a - s mirrored, and (s, no mirror) the render at a - s (real renders, encoded here).
    Checked for the default transforms, the 2-pass set and a set with 15 deg shifts and mirrors."""
    import torch

    from pfs_cli.mesh import load_mesh
    from pfs_cli import tta
    from pfs_cli.pose import Viewpoint
    from pfs_cli.predict import Predictor

    mesh = load_mesh(horse_path)
    for transforms in (tta.TTA_TRANSFORMS, tta.tta_transforms(2),
                       ((0.0, False), (15.0, False), (0.0, True), (45.0, True))):
        p = Predictor(weights["a"], tta=transforms, refine=False)
        cfg = p.config
        assert p.transforms == tuple(transforms) and transforms[0] == (0.0, False)
        views = []
        for shift, flip in transforms:
            vps = [Viewpoint((-a if flip else a) - shift, e, 0) for a, e in zip(cfg.view_azimuths_deg,
                                                                                 cfg.view_elevations_deg)]
            v = p.renderer.render_view_list(mesh, vps, cfg.view_size_px)
            views.append(v[:, :, ::-1] if flip else v)
        x = torch.from_numpy(np.ascontiguousarray(np.stack(views))).permute(0, 1, 4, 2, 3).float().div_(255.0)
        assert x.shape == (len(transforms), 12, 3, cfg.view_size_px, cfg.view_size_px)
        with torch.inference_mode():
            want = p.model.encode_shape(x.contiguous()).float().numpy()
        emb = p.embed_mesh(mesh)
        assert emb.feature.shape == want.shape
        np.testing.assert_allclose(emb.feature, want, rtol=0, atol=1e-5, err_msg=str(transforms))


def test_tta_embedding_holds_a_row_per_transform_and_no_tta_uses_the_first(tmp_path, weights, horse_path):
    emb = tmp_path / "horse.npz"
    res = run("embed-shape", horse_path, "--out", emb, "--weights", weights["a"], "--json")
    info = json.loads(res.stdout)
    from pfs_cli.tta import TTA_TRANSFORMS

    n_tta = len(TTA_TRANSFORMS)
    assert n_tta > 1 and info["tta_transforms"] == n_tta and info["dim"] == 12 * 256
    plain = tmp_path / "plain.npz"
    assert json.loads(run("embed-shape", horse_path, "--out", plain, "--weights", weights["a"], "--no-tta",
                          "--json").stdout)["tta_transforms"] == 1
    from pfs_cli.embedding import load_embedding

    e8, e1 = load_embedding(emb), load_embedding(plain)
    assert e8.feature.shape == (n_tta, 12 * 256) and e1.feature.shape == (12 * 256,)
    assert np.allclose(e8.feature[0], e1.feature, atol=1e-5)
    photo = PHOTOS / "horse_01.jpg"
    no_tta = json.loads(run("predict", photo, emb, "--weights", weights["a"], "--json", "--no-tta").stdout)
    from_plain = json.loads(run("predict", photo, plain, "--weights", weights["a"], "--json").stdout)
    assert no_tta["viewpoint"] == pytest.approx(from_plain["viewpoint"], abs=1e-3)
    with_tta = json.loads(run("predict", photo, emb, "--weights", weights["a"], "--json").stdout)
    direct = json.loads(run("predict", photo, horse_path, "--weights", weights["a"], "--json").stdout)
    assert with_tta["viewpoint"] == pytest.approx(direct["viewpoint"], abs=1e-3)
    jsonschema.validate(with_tta, SCHEMA)
    from pfs_cli.embedding import save_embedding

    e8.feature = np.concatenate([e8.feature, e8.feature[:1]])  # rows that do not fit the recorded transforms
    bad = save_embedding(e8, tmp_path / "bad.npz")
    res = run("predict", photo, bad, "--weights", weights["a"])
    assert res.exit_code == 1 and "test-time transforms" in res.output and "Traceback" not in res.output


def test_fewer_tta_passes_use_their_rows_of_an_embedding(tmp_path, weights, horse_path):
    """--tta-passes 2 embeds shifts 0/30 only; an 8-pass embedding serves it with those two rows, to the
    same result; a pass count that is not offered is one line."""
    from pfs_cli.embedding import load_embedding
    from pfs_cli.tta import TTA_TRANSFORMS, tta_transforms

    assert tta_transforms(2) == ((0.0, False), (30.0, False)) and tta_transforms(1) == ((0.0, False),)
    assert set(tta_transforms(4)) <= set(TTA_TRANSFORMS) and len(set(tta_transforms(4))) == 4
    e8, e2 = tmp_path / "e8.npz", tmp_path / "e2.npz"
    assert run("embed-shape", horse_path, "--out", e8, "--weights", weights["a"]).exit_code == 0
    info = json.loads(run("embed-shape", horse_path, "--out", e2, "--weights", weights["a"], "--tta-passes", 2,
                          "--json").stdout)
    assert info["tta_transforms"] == 2
    f8, f2 = load_embedding(e8).feature, load_embedding(e2).feature
    assert np.allclose(f2, f8[[0, 2]], atol=1e-5)  # rows (0, False) and (30, False) of the 8
    photo = PHOTOS / "horse_02.jpg"
    two = [json.loads(run("predict", photo, e, "--weights", weights["a"], "--tta-passes", 2, "--json").stdout)
           for e in (e8, e2, horse_path)]
    eight = json.loads(run("predict", photo, e8, "--weights", weights["a"], "--json").stdout)
    assert two[0]["viewpoint"] == pytest.approx(two[1]["viewpoint"], abs=1e-3)
    assert two[2]["viewpoint"] == pytest.approx(two[1]["viewpoint"], abs=1e-3)
    assert eight["confidence"] != pytest.approx(two[0]["confidence"], abs=1e-6)  # other rows were averaged
    res = run("predict", photo, e8, "--weights", weights["a"], "--tta-passes", 3)
    assert res.exit_code == 1 and "--tta-passes 3" in res.output and "Traceback" not in res.output


def test_tta_grid_step_is_the_largest_that_holds_every_shifted_view():
    from pfs_cli.model import PAPER_VIEW_AZIMUTHS_DEG
    from pfs_cli.views import tta_grid_step_deg

    assert tta_grid_step_deg(PAPER_VIEW_AZIMUTHS_DEG, (0, 15, 30, 45)) == 15
    assert tta_grid_step_deg(PAPER_VIEW_AZIMUTHS_DEG, (0, 30)) == 30
    assert tta_grid_step_deg(PAPER_VIEW_AZIMUTHS_DEG, (0,)) == 60
    assert tta_grid_step_deg((0, 45, 90), (0, 10)) == 5
    with pytest.raises(ValueError, match="whole-degree"):
        tta_grid_step_deg((0, 60), (7.5,))
