"""BOP reading and the evaluation harness, on a tiny BOP-format dataset made here (tests/bop_fixture.py)."""

from __future__ import annotations

import json
import math
import re
import shutil
from pathlib import Path

import numpy as np
import pytest

try:
    from bop_fixture import OBJ_ASYM, OBJ_SYM, ROT_Z_180, ConstantPredictor, OraclePredictor, make_tiny_bop
except ImportError:  # tests/ imported as a package
    from tests.bop_fixture import OBJ_ASYM, OBJ_SYM, ROT_Z_180, ConstantPredictor, OraclePredictor, make_tiny_bop

from pfs_cli.evaluate import BopError, load_bop_dataset, read_box_file, run_bop_eval
from pfs_cli.errors import PfsError
from pfs_cli.pose import axis_angle_to_rotation

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    return make_tiny_bop(tmp_path_factory.mktemp("tiny") / "bop")


@pytest.fixture(scope="module")
def oracle(tiny):
    return OraclePredictor(tiny.root)


@pytest.fixture
def broken(tiny, tmp_path):
    """A fresh copy of the tiny dataset, to break."""
    dst = tmp_path / "bop"
    shutil.copytree(tiny.root, dst)
    return dst


def errs(summary_or_records, key="rot_deg"):
    return [r["errors"][key] for r in summary_or_records]


def load_report(out):
    with open(out / "report.json") as f:
        return json.load(f)


# --- reading -------------------------------------------------------------------------------------


def test_reader_counts_filters_and_projects_rotations(tiny):
    ds = load_bop_dataset(tiny.root, min_visib=0.8)
    assert ds.stats["n_annotated"] == 8
    assert ds.stats["below_min_visib"] == 1  # obj 1 hidden behind obj 2 in the last photo
    assert len(ds.instances) == sum(tiny.n_visible.values()) == 7
    assert ds.eval_obj_ids == [OBJ_ASYM, OBJ_SYM]
    raw = json.loads((tiny.scene_dir / "scene_gt.json").read_text())
    for inst in ds.instances:
        R = inst.R_orig2cam
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
        assert np.linalg.det(R) == pytest.approx(1.0)
        R_raw = np.array(raw[str(inst.im_id)][inst.gt_index]["cam_R_m2c"]).reshape(3, 3)
        assert inst.R_orthonormality_error > 1e-4  # the file really is non-orthonormal
        assert np.abs(R - R_raw).max() < 1e-2
        _, R_true, t_true = tiny.true_poses[(inst.im_id, inst.gt_index)]
        assert np.abs(R - R_true).max() < 1e-2
        np.testing.assert_allclose(inst.t_orig2cam, t_true)
        np.testing.assert_allclose(inst.K, tiny.intrinsics.K)
        assert inst.bbox_xywh == inst.bbox_visib
    assert load_bop_dataset(tiny.root, min_visib=0.0).stats["n_instances"] == 8
    assert len(load_bop_dataset(tiny.root, objects=[OBJ_SYM]).instances) == tiny.n_visible[OBJ_SYM]


def test_reader_symmetries_and_diameters(tiny):
    ds = load_bop_dataset(tiny.root)
    sym, asym = ds.objects[OBJ_SYM], ds.objects[OBJ_ASYM]
    assert sym.symmetric and not asym.symmetric
    assert len(sym.symmetries) == 1
    np.testing.assert_allclose(sym.symmetries[0][0], ROT_Z_180, atol=1e-12)
    assert asym.diameter == pytest.approx(tiny.diameters[OBJ_ASYM])
    assert asym.eval_model_path is None  # no models_eval/ here: ADD uses the model's vertices


def test_ground_truth_boxes_count_pixels_as_pfs_boxes_do(tiny):
    """BOP writes w = x_max - x_min (bop_toolkit's calc_2d_bbox); pfs boxes count the pixels: one more."""
    from pfs_cli.camera import mask_to_bbox
    from pfs_cli.evaluate.bop_format import gt_box_from_bop, gt_box_to_bop

    mask = np.zeros((40, 60), bool)
    mask[5:25, 10:50] = True  # x 10..49, y 5..24: 40 x 20 pixels
    assert mask_to_bbox(mask) == (10, 5, 40, 20)
    assert gt_box_to_bop(mask_to_bbox(mask)) == [10, 5, 39, 19]  # what BOP's scene_gt_info.json holds
    assert gt_box_from_bop([10, 5, 39, 19]) == (10.0, 5.0, 40.0, 20.0)
    info = json.loads((tiny.root / "test" / "000001" / "scene_gt_info.json").read_text())
    ds = load_bop_dataset(tiny.root, min_visib=0.0)
    for inst in ds.instances:
        raw = info[str(inst.im_id)][inst.gt_index]["bbox_visib"]
        assert inst.bbox_visib == (raw[0], raw[1], raw[2] + 1, raw[3] + 1)


def test_box_sources(tiny, tmp_path):
    ds = load_bop_dataset(tiny.root, box="gt_obj", min_visib=0.0)
    assert all(i.bbox_xywh == i.bbox_obj for i in ds.instances)
    # BOP detection format, shifted boxes, one extra false detection far away; no box for obj 2 in image 0
    gt = load_bop_dataset(tiny.root, min_visib=0.0).instances
    dets = []
    for i in gt:
        if (i.obj_id, i.im_id) == (OBJ_SYM, 0):
            continue
        x, y, w, h = i.bbox_visib
        dets.append({"scene_id": 1, "image_id": i.im_id, "category_id": i.obj_id, "bbox": [x + 1, y, w, h], "score": 0.9})
    dets.append({"scene_id": 1, "image_id": 1, "category_id": OBJ_ASYM, "bbox": [0, 0, 5, 5], "score": 0.99})
    path = tmp_path / "dets.json"
    path.write_text(json.dumps(dets))
    assert len(read_box_file(path)) == len(dets)
    ds = load_bop_dataset(tiny.root, box=path, min_visib=0.0)
    assert ds.stats["no_box"] == 1
    assert len(ds.instances) == 7
    for i in ds.instances:
        assert i.bbox_xywh[0] == i.bbox_visib[0] + 1 and i.box_score == 0.9


# --- the harness ---------------------------------------------------------------------------------


def test_oracle_gives_zero_error_and_writes_the_report(tiny, oracle, tmp_path):
    out = tmp_path / "report"
    calls = []
    n_calls = oracle.n_predict_calls
    s = run_bop_eval(tiny.root, oracle, out_dir=out, progress=lambda *a: calls.append(a))
    assert s["n_instances"] == 7
    assert s["acc_pi6"] == 100.0 and s["add_01d"] == 100.0
    assert s["median_err_deg"] < 1e-4
    assert s["per_object"][str(OBJ_ASYM)]["n_instances"] == tiny.n_visible[OBJ_ASYM]
    assert s["per_object"][str(OBJ_SYM)]["add_metric"] == "ADD-S"
    assert s["mean_over_objects"]["acc_pi6"] == 100.0
    assert s["filter"] == {"objects": [1, 2], "min_visib": 0.8} and s["box_source"] == "gt_visib"
    assert s["weights"]["name"] == "oracle"
    assert "box" in s["translation_source"]
    assert oracle.n_predict_calls - n_calls == 2  # batched: one call per object for these 4 photos
    assert {c[0] for c in calls} >= {"embed", "predict", "report"}
    json.dumps(s, allow_nan=False)
    rep = load_report(out)
    assert len(rep["instances"]) == 7 and rep["summary"]["n_instances"] == 7
    inst = rep["instances"][0]
    for k in ("scene_id", "im_id", "obj_id", "bbox_xywh", "gt", "pred", "errors"):
        assert k in inst
    assert max(errs(rep["instances"], "add")) < 1e-6
    md = (out / "report.md").read_text()
    assert "| method | obj 1 | obj 2* | mean | all |" in md and "| pfs | 100.0 | 100.0 | 100.0 | 100.0 |" in md
    from PIL import Image

    for name in ("accuracy_curve.png", "error_histogram.png", "per_object.png", "contact_sheet.png"):
        with Image.open(out / name) as im:
            assert im.width > 100 and im.height > 100
    assert not [p for p in out.iterdir() if ".tmp" in p.name]  # atomic writes leave no temporary files


def test_rotation_offset_gives_that_error_and_acc_counts(tiny):
    # 20 deg for obj 1 (about the camera's (1, 1, 0) axis), 40 deg for obj 2 (about an object axis)
    p = OraclePredictor(
        tiny.root,
        R_cam_offset=lambda i: axis_angle_to_rotation([1, 1, 0], 20.0) if i.obj_id == OBJ_ASYM else np.eye(3),
        R_obj_offset=lambda i: axis_angle_to_rotation([0.3, -1, 0.5], 40.0) if i.obj_id == OBJ_SYM else np.eye(3),
    )
    s = run_bop_eval(tiny.root, p)
    po = s["per_object"]
    assert po["1"]["median_err_deg"] == pytest.approx(20.0, abs=1e-4)
    assert po["2"]["median_err_deg"] == pytest.approx(40.0, abs=1e-4)
    assert (po["1"]["acc_pi6"], po["2"]["acc_pi6"]) == (100.0, 0.0)
    assert s["acc_pi6"] == pytest.approx(100.0 * 3 / 7)
    assert s["mean_over_objects"]["acc_pi6"] == pytest.approx(50.0)


def test_symmetric_object_uses_the_minimum_over_its_symmetries(tiny, tmp_path):
    # both objects predicted turned by the symmetry (180 deg about model Z), then 20 deg about model X
    off = ROT_Z_180 @ axis_angle_to_rotation([1, 0, 0], 20.0)
    s = run_bop_eval(tiny.root, OraclePredictor(tiny.root, R_obj_offset=off), out_dir=tmp_path)
    recs = load_report(tmp_path)["instances"]
    for r in recs:
        if r["obj_id"] == OBJ_SYM:
            assert r["errors"]["rot_deg"] == pytest.approx(20.0, abs=1e-4)
            assert r["errors"]["rot_plain_deg"] == pytest.approx(180.0, abs=1e-4)
        else:
            assert r["errors"]["rot_deg"] == pytest.approx(180.0, abs=1e-4)
    assert s["per_object"]["2"]["acc_pi6"] == 100.0 and s["per_object"]["1"]["acc_pi6"] == 0.0
    # the exact symmetric pose is a perfect ADD-S
    s = run_bop_eval(tiny.root, OraclePredictor(tiny.root, R_obj_offset=ROT_Z_180), objects=[OBJ_SYM])
    assert s["median_err_deg"] < 1e-4 and s["add_01d"] == 100.0 and s["median_add"] < 1e-6


def test_add_with_a_known_translation_offset(tiny, tmp_path):
    s = run_bop_eval(tiny.root, OraclePredictor(tiny.root, t_offset=np.array([3.0, 4.0, 0.0])), out_dir=tmp_path)
    for r in load_report(tmp_path)["instances"]:
        if r["obj_id"] == OBJ_ASYM:
            assert r["errors"]["add"] == pytest.approx(5.0)  # a pure translation moves every point by 5 mm
        else:
            assert 0.0 < r["errors"]["add"] <= 5.0 + 1e-9  # closest points: at most the shift
        assert r["errors"]["t_err"] == pytest.approx(5.0)
    assert s["add_01d"] == 100.0 and s["acc_pi6"] == 100.0  # 5 mm < 0.1 d (d = 85 and 102 mm)
    big = 0.15 * max(tiny.diameters.values())
    s = run_bop_eval(tiny.root, OraclePredictor(tiny.root, t_offset=np.array([0.0, 0.0, big])))
    assert s["add_01d"] == 0.0 and s["acc_pi6"] == 100.0


def test_add_with_and_without_the_translation_refinement_in_one_run(tiny, tmp_path):
    """A record whose translation was refined carries the box's fit (translation.t_obj2cam_box): the summary scores
    both (add_01d, add_01d_box); without a refinement add_01d_box is null."""

    class Refined(OraclePredictor):
        def predict(self, *a, **k):
            out = super().predict(*a, **k)
            for est in out:  # the exact pose, "refined" from a box fit a metre off
                est.translation = {"source": "edges", "t_obj2cam_box": (np.asarray(est.t_orig2cam) + [1000.0, 0, 0]).tolist()}
            return out

    s = run_bop_eval(tiny.root, Refined(tiny.root), out_dir=tmp_path)
    assert s["add_01d"] == 100.0 and s["add_01d_box"] == 0.0
    assert all(p["add_01d_box"] == 0.0 for p in s["per_object"].values())
    r = load_report(tmp_path)["instances"][0]
    assert r["errors"]["add_box"] > r["errors"]["add"]
    plain = run_bop_eval(tiny.root, OraclePredictor(tiny.root))
    assert plain["add_01d_box"] is None and plain["add_01d"] == 100.0


def test_missing_translation_counts_as_add_failure(tiny):
    s = run_bop_eval(tiny.root, OraclePredictor(tiny.root, no_translation=True))
    assert s["add_01d"] == 0.0 and s["n_no_translation"] == 7 and s["median_add"] is None
    assert s["acc_pi6"] == 100.0


def test_random_shape_and_extra_predictors(tiny, tmp_path):
    p = OraclePredictor(tiny.root, wrong_shape_deg=90.0)
    s = run_bop_eval(tiny.root, p, random_shape=True, extra_predictors={"shapeless": ConstantPredictor()}, out_dir=tmp_path)
    assert p.n_embed == 2  # each mesh embedded once, shared by the method and its random_shape row
    assert s["acc_pi6"] == 100.0
    rs = s["baselines"]["random_shape"]
    assert rs["acc_pi6"] == 0.0 and rs["median_err_deg"] == pytest.approx(90.0, abs=1e-4)
    assert s["baselines"]["shapeless"]["weights"]["name"] == "constant"
    rep = load_report(tmp_path)
    assert all(r["shape_obj_id"] != r["obj_id"] for r in rep["baselines"]["random_shape"])
    assert len(rep["baselines"]["shapeless"]) == 7
    md = (tmp_path / "report.md").read_text()
    assert "| random_shape |" in md and "| shapeless |" in md


def test_summary_matches_the_json_schema_in_docs(tiny, oracle, tmp_path):
    text = (ROOT / "docs" / "EVAL.md").read_text()
    schema = json.loads(re.search(r"```json\n(\{.*?\n\})\n```", text, re.S).group(1))
    s = run_bop_eval(tiny.root, oracle, out_dir=tmp_path, random_shape=True)
    validate(json.loads(json.dumps(s, allow_nan=False)), schema, schema)
    with pytest.raises(AssertionError):
        validate({**s, "acc_pi6": 120.0}, schema, schema)  # the validator does check


def validate(x, sch, root, path="$"):
    """A small JSON Schema subset: type, const, enum, required, properties, additionalProperties,
    items, minimum, maximum, $ref to #/$defs."""
    if "$ref" in sch:
        sch = root["$defs"][sch["$ref"].split("/")[-1]]
    types = sch.get("type")
    if types is not None:
        types = [types] if isinstance(types, str) else types
        py = {"object": dict, "array": list, "string": str, "boolean": bool, "null": type(None),
              "integer": int, "number": (int, float)}
        ok = any(isinstance(x, py[t]) and not (t in ("integer", "number") and isinstance(x, bool)) for t in types)
        assert ok, f"{path}: {x!r} is not {types}"
    if "const" in sch:
        assert x == sch["const"], f"{path}: {x!r} != {sch['const']!r}"
    if "enum" in sch:
        assert x in sch["enum"], f"{path}: {x!r} not in {sch['enum']}"
    if isinstance(x, (int, float)) and not isinstance(x, bool):
        assert x >= sch.get("minimum", -math.inf) and x <= sch.get("maximum", math.inf), f"{path}: {x} out of range"
    if isinstance(x, dict):
        for k in sch.get("required", []):
            assert k in x, f"{path}: missing {k!r}"
        props = sch.get("properties", {})
        for k, v in x.items():
            if k in props:
                validate(v, props[k], root, f"{path}.{k}")
            elif isinstance(sch.get("additionalProperties"), dict):
                validate(v, sch["additionalProperties"], root, f"{path}.{k}")
    if isinstance(x, list) and "items" in sch:
        for n, v in enumerate(x):
            validate(v, sch["items"], root, f"{path}[{n}]")


# --- bad dataset folders -------------------------------------------------------------------------


def bop_error(root, match, **kw):
    with pytest.raises(BopError, match=match) as e:
        load_bop_dataset(root, **kw)
    msg = str(e.value)
    assert "\n" not in msg and isinstance(e.value, PfsError)
    return msg


def edit_json(path: Path, fn):
    d = json.loads(path.read_text())
    fn(d)
    path.write_text(json.dumps(d))


def test_missing_scene_gt(broken):
    (broken / "test" / "000001" / "scene_gt.json").unlink()
    msg = bop_error(broken, "scene_gt.json: missing")
    assert str(broken) in msg


def test_wrong_rotation_shape(broken):
    edit_json(broken / "test/000001/scene_gt.json", lambda d: d["2"][1].update(cam_R_m2c=d["2"][1]["cam_R_m2c"][:8]))
    bop_error(broken, r"scene_gt.json: image 2, instance 1: cam_R_m2c \(3x3 row-major\) has 8 numbers, expected 9")


def test_not_a_rotation(broken):
    edit_json(broken / "test/000001/scene_gt.json", lambda d: d["0"][0].update(cam_R_m2c=[2 * v for v in d["0"][0]["cam_R_m2c"]]))
    bop_error(broken, "image 0, instance 0: cam_R_m2c is not a rotation")


def test_missing_model(broken):
    (broken / "models" / "obj_000002.ply").unlink()
    bop_error(broken, r"obj_000002.ply: missing \(the model of object 2")
    assert len(load_bop_dataset(broken, objects=[OBJ_ASYM], min_visib=0.8).instances) == 3  # fine without evaluating obj 2


def test_other_bad_folders(broken, tmp_path):
    bop_error(tmp_path / "nope", "no such dataset folder")
    bop_error(broken, r"val: missing \(split 'val'", split="val")
    bop_error(broken / "test" / "000001", "is a scene folder")
    bop_error(broken, "no object 7", objects=[7])
    bop_error(broken, "min_visib must be in", min_visib=1.5)
    bop_error(broken, "box.json: missing", box=tmp_path / "box.json")
    (tmp_path / "empty.json").write_text("[]")
    bop_error(broken, "no instances left after filtering", box=tmp_path / "empty.json")
    (broken / "test/000001/scene_camera.json").write_text("{ not json")
    bop_error(broken, r"scene_camera.json: not valid JSON \(line 1")


def test_bad_info_and_camera(broken):
    edit_json(broken / "test/000001/scene_gt_info.json", lambda d: d["1"].pop())
    bop_error(broken, "scene_gt_info.json: image 1: 1 entries, but scene_gt.json lists 2 instances")
    edit_json(broken / "models/models_info.json", lambda d: d["2"].update(symmetries_discrete=[[1, 0, 0]]))
    bop_error(broken, r"models_info.json: object 2: symmetries_discrete\[0\] \(4x4 row-major\) has 3 numbers")


def test_missing_image_and_camera_entry(broken):
    (broken / "test/000001/rgb/000003.png").unlink()
    bop_error(broken, "000003.png: missing")
    edit_json(broken / "test/000001/scene_camera.json", lambda d: d.pop("0"))
    bop_error(broken, "scene_camera.json: image 0 .* has no entry")


def test_continuous_symmetry_is_sampled(broken):
    edit_json(broken / "models/models_info.json",
              lambda d: d["2"].update(symmetries_discrete=[], symmetries_continuous=[{"axis": [0, 0, 1], "offset": [0, 0, 0]}]))
    ds = load_bop_dataset(broken, objects=[OBJ_SYM])
    obj = ds.objects[OBJ_SYM]
    assert obj.symmetric and obj.n_continuous_symmetries == 1 and len(obj.symmetries) == 71  # 5 deg steps
    s = run_bop_eval(broken, OraclePredictor(broken, R_obj_offset=axis_angle_to_rotation([0, 0, 1], 37.0)), objects=[OBJ_SYM])
    assert s["median_err_deg"] == pytest.approx(2.0, abs=1e-4)  # 37 deg is 2 deg from the sample at 35
