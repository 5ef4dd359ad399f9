"""The "find the object" set (pfs_cli.data.findset, `pfs data build-findset`) and `pfs eval bop --box detect`:
the set is a valid BOP dataset whose ground truth reprojects onto the target, and the box metrics are right."""

import json

import numpy as np
import pytest
from bop_fixture import asymmetric_mesh, symmetric_mesh
from cli_helpers import pfs

from pfs_cli.camera import Intrinsics, box_iou, mask_to_bbox
from pfs_cli.data.corpora import Manifest, MeshEntry, write_manifest
from pfs_cli.evaluate.bop_detect import add_box_metrics, box_metrics


@pytest.fixture(scope="module")
def findset(tmp_path_factory):
    d = tmp_path_factory.mktemp("find")
    entries = []
    for name, tm in (("asym", asymmetric_mesh()), ("sym", symmetric_mesh())):
        path = d / f"{name}.ply"
        tm.export(path)
        entries.append(MeshEntry(f"test-{name}", "test", "made here", str(path), "z", "CC0", "shapes", "novel"))
    write_manifest(Manifest("test", entries), d / "m.json")
    (d / "ids").write_text("# two meshes\ntest-asym\ntest-sym\n")
    out = d / "set"
    res = pfs("data", "build-findset", d / "m.json", "--ids", d / "ids", "--out", out, "--photos-per-mesh", "2")
    assert "4 photos of 2 meshes" in res.stderr
    return out


def test_the_set_is_a_bop_dataset_with_small_targets_and_their_true_poses(findset):
    from pfs_cli.evaluate.bop_format import load_bop_dataset
    from pfs_cli.mesh import load_mesh
    from pfs_cli.render import Renderer

    ds = load_bop_dataset(findset, split="test", min_visib=0.0, box="gt_visib")
    assert len(ds.instances) == 4 and sorted({i.obj_id for i in ds.instances}) == [1, 2]
    info = json.loads((findset / "test" / "000001" / "scene_gt_info.json").read_text())
    with Renderer() as r:
        for inst in ds.instances:
            box = info[str(inst.im_id)][0]["bbox_obj"]
            assert 40 <= max(box[2:]) <= 200 and min(box[2:]) >= 16  # the object covers a small part of 640x480
            mesh = load_mesh(ds.objects[inst.obj_id].model_path, up="z")  # as the evaluation loads it
            R_n, t_file = mesh.pose_to_norm_file_units(inst.R_orig2cam, inst.t_orig2cam)
            res = r.render(mesh, R_n, t_file * mesh.scale, Intrinsics.from_K(inst.K, 640, 480), depth_only=True)
            assert box_iou(mask_to_bbox(res.mask), box) > 0.9  # the ground truth puts the model where the photo has it


def test_box_metrics_overall_and_per_object():
    recs = [{"obj_id": o, "localisation": {"iou_visib": v, "found": f, "seconds": 1.0}}
            for o, v, f in ((1, 0.8, True), (1, 0.4, False), (2, 0.55, True), (2, 0.1, True))]
    summary = {"per_object": {"1": {}, "2": {}}}
    add_box_metrics(summary, recs, [1, 2])
    assert summary["box_recall_iou50"] == 50.0 and summary["median_box_iou"] == pytest.approx(0.475)
    assert summary["found_pct"] == 75.0
    assert summary["per_object"]["1"]["box_recall_iou50"] == 50.0
    assert summary["per_object"]["2"]["median_box_iou"] == pytest.approx(np.median([0.55, 0.1]))
    assert box_metrics([]) == {}


@pytest.mark.slow
def test_eval_bop_box_detect_reports_box_recall(findset, tmp_path):
    res = pfs("eval", "bop", findset, "--box", "detect", "--min-visib", "0", "--no-tta", "--json")
    s = json.loads(res.stdout)
    assert s["box_source"].startswith("detect") and 0.0 <= s["box_recall_iou50"] <= 100.0
    assert 0.0 <= s["median_box_iou"] <= 1.0 and "box_recall_iou50" in s["per_object"]["1"]


def test_the_split_is_recorded_and_a_bad_one_is_one_line(findset, tmp_path):
    """--split train draws the training split's backgrounds and textures (other photos, the same meshes and
    layout rules); the default is the held-out looks."""
    from PIL import Image

    from pfs_cli.data.findset import build_findset

    assert json.loads((findset / "findset.json").read_text())["split"] == "test"  # held-out looks by default
    d = findset.parent
    info = build_findset([str(d / "m.json")], d / "ids", tmp_path / "train", photos_per_mesh=1, split="train")
    assert info["split"] == "train" and info["photos"] == 2
    rgb = lambda root: np.asarray(Image.open(root / "test" / "000001" / "rgb" / "000000.jpg"), dtype=np.float32)  # noqa: E731
    assert np.abs(rgb(tmp_path / "train") - rgb(findset)).mean() > 5.0
    with pytest.raises(ValueError, match="split"):
        build_findset([str(d / "m.json")], d / "ids", tmp_path / "bad", split="val")
    res = pfs("data", "build-findset", findset / "missing.json", "--ids", findset / "x", "--out", tmp_path / "o",
              "--split", "val", ok=False)
    assert res.returncode == 1 and "--split 'val'" in res.stderr and "Traceback" not in res.stderr


def test_handheld_poses_look_down_and_turn_in_plane_and_a_bad_kind_is_one_line(findset, tmp_path):
    """--poses handheld: targets seen from above (elevation 5-80 deg) with half of them turned far in-plane, as
    LM-O's photos (their recorded poses seen from above); the default stays level."""
    from pfs_cli.data.findset import build_findset
    from pfs_cli.evaluate.bop_format import load_bop_dataset
    from pfs_cli.pose import rotation_to_viewpoint

    assert json.loads((findset / "findset.json").read_text())["poses"] == "level"
    d = findset.parent
    info = build_findset([str(d / "m.json")], d / "ids", tmp_path / "hh", photos_per_mesh=3, seed=3, poses="handheld")
    assert info["poses"] == "handheld" and info["photos"] == 6
    ds = load_bop_dataset(tmp_path / "hh", split="test", min_visib=0.0, box="gt_visib")
    vps = [rotation_to_viewpoint(i.R_orig2cam) for i in ds.instances]  # models are stored in the norm frame
    elev = np.array([v.elevation_deg for v in vps])
    assert (elev > -5.0).all() and (elev < 90.0).all()  # 5-80 deg at the object, seen along its ray
    rng = np.random.default_rng(0)
    from pfs_cli.data.findset import target_viewpoint

    draws = [target_viewpoint(rng, "handheld") for _ in range(400)]
    turned = np.mean([abs(v.inplane_deg) > 30 for v in draws])
    assert 0.25 < turned < 0.5 and all(5 <= v.elevation_deg <= 80 for v in draws)
    assert all(abs(target_viewpoint(rng, "level").inplane_deg) <= 20 for _ in range(100))
    res = pfs("data", "build-findset", findset / "missing.json", "--ids", findset / "x", "--out", tmp_path / "o",
              "--poses", "tilted", ok=False)
    assert res.returncode == 1 and "--poses 'tilted'" in res.stderr and "Traceback" not in res.stderr


def test_own_appearance_keeps_the_meshes_colours_in_the_photos_and_the_models(findset, tmp_path):
    """--appearance own: only meshes with colours, every target in them, and the stored models carry them as
    vertex colours (what a colour-using finder reads); a set of grey meshes is an error; a bad kind is one line."""
    from PIL import Image

    from pfs_cli.data.findset import build_findset
    from pfs_cli.evaluate.bop_format import load_bop_dataset
    from pfs_cli.mesh import load_mesh

    d = tmp_path / "col"
    d.mkdir()
    tm = asymmetric_mesh()
    tm.visual.vertex_colors = np.tile([30, 200, 60, 255], (len(tm.vertices), 1))  # a green part
    tm.export(d / "green.ply")
    import trimesh

    sym = symmetric_mesh()
    trimesh.Trimesh(sym.vertices, sym.faces, process=False).export(d / "grey.ply")  # geometry only
    entries = [MeshEntry(f"test-{n}", "test", "made here", str(d / f"{n}.ply"), "z", "CC0", "shapes", "novel")
               for n in ("green", "grey")]
    write_manifest(Manifest("test", entries), d / "m.json")
    (d / "ids").write_text("test-green\ntest-grey\n")
    info = build_findset([str(d / "m.json")], d / "ids", d / "set", photos_per_mesh=2, seed=5, appearance="own")
    assert info["appearance"] == "own" and info["meshes"] == 1 and info["photos"] == 2  # the grey mesh left out
    ds = load_bop_dataset(d / "set", split="test", min_visib=0.0, box="gt_visib")
    model = load_mesh(ds.objects[1].model_path, up="z")
    assert model.has_color
    assert np.abs(np.asarray(model.trimesh.visual.vertex_colors)[:, :3].astype(int) - [30, 200, 60]).max() <= 1
    for inst in ds.instances:  # the target is green in the photo (under a camera's white balance)
        x, y, w, h = (int(round(v)) for v in inst.bbox_xywh)
        rgb = np.asarray(Image.open(inst.rgb_path).convert("RGB"), dtype=np.float32)[y : y + h, x : x + w]
        greenish = (rgb[..., 1] > rgb[..., 0] + 30) & (rgb[..., 1] > rgb[..., 2] + 30)
        assert greenish.mean() > 0.15
    (d / "ids2").write_text("test-grey\n")
    with pytest.raises(ValueError, match="has colours"):
        build_findset([str(d / "m.json")], d / "ids2", d / "set2", appearance="own")
    assert json.loads((findset / "findset.json").read_text())["appearance"] == "random"
    res = pfs("data", "build-findset", d / "m.json", "--ids", d / "ids", "--out", tmp_path / "o", "--appearance", "pink",
              ok=False)
    assert res.returncode == 1 and "--appearance 'pink'" in res.stderr and "Traceback" not in res.stderr
