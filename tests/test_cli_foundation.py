"""`pfs` commands of the foundation on real files: exit codes, outputs, bad input."""

import json
import subprocess
import sys

import numpy as np
import pytest
from PIL import Image
from typer.testing import CliRunner

from conftest import SAMPLES, asymmetric_trimesh, iou
from pfs_cli.cli import app

runner = CliRunner()
PHOTO = SAMPLES / "photos" / "horse_01.jpg"
POSE = SAMPLES / "photos" / "horse_01.json"


def run(*args):
    return runner.invoke(app, [str(a) for a in args])


def test_help_is_light_and_needs_no_gl():
    code = "import sys, pfs_cli.cli; assert not {'torch', 'trimesh', 'pyrender', 'OpenGL'} & set(sys.modules), sys.modules.keys()"
    subprocess.run([sys.executable, "-c", code], check=True)
    res = subprocess.run([sys.executable, "-m", "pfs_cli", "--help"], capture_output=True, text=True)
    assert res.returncode == 0 and "render-views" in res.stdout and "predict" in res.stdout


def test_render_views_writes_the_paper_views(tmp_path, horse_path):
    res = run("render-views", horse_path, "--out", tmp_path / "v", "--size", 64, "--json")
    assert res.exit_code == 0, res.output
    meta = json.loads(res.stdout)
    assert meta == json.loads((tmp_path / "v" / "views.json").read_text())
    assert len(meta["views"]) == 12
    assert [v["viewpoint"]["elevation"] for v in meta["views"]] == [0.0] * 6 + [30.0] * 6
    pngs = sorted((tmp_path / "v").glob("*.png"))
    assert len(pngs) == 12 and not list((tmp_path / "v").glob(".*"))  # no temporary leftovers
    masks = [np.asarray(Image.open(p)).max(axis=2) > 0 for p in pngs]
    assert all(iou(masks[i], masks[i + 1]) < 0.9 for i in range(5))
    assert np.asarray(meta["views"][0]["R_obj2cam"]).shape == (3, 3)


def test_render_views_options(tmp_path, horse_path):
    res = run("render-views", horse_path, "--out", tmp_path, "--azimuths", "0,90", "--elevations", "10", "--size", 32, "--style", "color")
    assert res.exit_code == 0, res.output
    assert len(list(tmp_path.glob("*.png"))) == 2
    assert Image.open(next(tmp_path.glob("*.png"))).size == (32, 32)
    assert run("render-views", horse_path, "--out", tmp_path, "--elevations", "100").exit_code == 1
    assert run("render-views", horse_path, "--out", tmp_path, "--azimuths", "a,b").exit_code == 1


def _silhouette(path):
    return np.asarray(Image.open(path).convert("L")) > 127


@pytest.mark.parametrize("i", range(4))
def test_overlay_of_ground_truth_lies_on_the_object(renderer, horse_path, i):
    from pfs_cli.mesh import load_mesh
    from pfs_cli.overlay import pose_from_record

    photo = SAMPLES / "photos" / f"horse_{i:02d}.jpg"
    gt = json.loads((SAMPLES / "photos" / f"horse_{i:02d}.json").read_text())
    true_mask = _silhouette(SAMPLES / "photos" / f"horse_{i:02d}_mask.png")
    mesh = load_mesh(horse_path)
    w, h = Image.open(photo).size
    # egocentric record with intrinsics, and the same pose as an allocentric viewpoint in a box
    for record in (gt, {"viewpoint": gt["viewpoint"], "bbox": gt["bbox"], "frame": "allocentric", "intrinsics": gt["intrinsics"]}):
        R, t, intr = pose_from_record(record, mesh, (w, h), renderer)
        assert iou(renderer.render(mesh, R, t, intr).mask, true_mask) > 0.9


def test_overlay_command_draws_on_the_photo(tmp_path, horse_path):
    out = tmp_path / "o.png"
    res = run("overlay", PHOTO, horse_path, "--pose", POSE, "--out", out)
    assert res.exit_code == 0, res.output
    over, photo = np.asarray(Image.open(out)).astype(int), np.asarray(Image.open(PHOTO)).astype(int)
    changed = np.abs(over - photo).sum(axis=2) > 60
    assert iou(changed, _silhouette(SAMPLES / "photos" / "horse_01_mask.png")) > 0.8
    res = run("overlay", PHOTO, horse_path, "--pose", POSE, "--out", tmp_path / "s.png", "--side-by-side")
    assert res.exit_code == 0 and Image.open(tmp_path / "s.png").size == (3 * 640, 480)


def _bad(tmp_path):
    (tmp_path / "text.obj").write_text("not a mesh\n")
    (tmp_path / "empty.obj").write_text("")
    (tmp_path / "nan.obj").write_text("v nan 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    import trimesh

    trimesh.PointCloud(np.random.default_rng(0).normal(size=(20, 3))).export(tmp_path / "cloud.ply")
    (tmp_path / "broken.jpg").write_bytes(b"\xff\xd8\xff\xe0 truncated")
    (tmp_path / "nofields.json").write_text(json.dumps({"viewpoint": {"azimuth": 10, "elevation": 0, "inplane": 0}}))
    (tmp_path / "notjson.json").write_text("{oops")
    asymmetric_trimesh().export(tmp_path / "ok.obj")


BAD_CASES = {
    "missing mesh": (["render-views", "{t}/nope.obj", "--out", "{t}/o"], "no such file"),
    "text named .obj": (["render-views", "{t}/text.obj", "--out", "{t}/o"], "no triangle mesh"),
    "empty mesh": (["render-views", "{t}/empty.obj", "--out", "{t}/o"], "empty"),
    "NaN vertices": (["render-views", "{t}/nan.obj", "--out", "{t}/o"], "NaN"),
    "point cloud": (["render-views", "{t}/cloud.ply", "--out", "{t}/o"], "point cloud"),
    "unreadable image": (["overlay", "{t}/broken.jpg", "{t}/ok.obj", "--pose", str(POSE), "--out", "{t}/o.png"], "broken.jpg"),
    "missing image": (["overlay", "{t}/none.jpg", "{t}/ok.obj", "--pose", str(POSE), "--out", "{t}/o.png"], "no such file"),
    "pose missing fields": (["overlay", str(PHOTO), "{t}/ok.obj", "--pose", "{t}/nofields.json", "--out", "{t}/o.png"], "missing field 'bbox'"),
    "pose not json": (["overlay", str(PHOTO), "{t}/ok.obj", "--pose", "{t}/notjson.json", "--out", "{t}/o.png"], "not valid JSON"),
    "wrong box": (["overlay", str(PHOTO), "{t}/ok.obj", "--pose", str(POSE), "--bbox", "900,10,5,5", "--out", "{t}/o.png"], "outside"),
}


@pytest.mark.parametrize("case", list(BAD_CASES))
def test_bad_input_is_one_line_and_nonzero_and_writes_nothing(tmp_path, case):
    _bad(tmp_path)
    args, fragment = BAD_CASES[case]
    args = [a.format(t=tmp_path) for a in args]
    res = subprocess.run([sys.executable, "-m", "pfs_cli", *args], capture_output=True, text=True, timeout=120)
    assert res.returncode == 1, (res.stdout, res.stderr)
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and fragment in lines[0], res.stderr
    assert "Traceback" not in res.stderr and res.stdout == ""
    assert not (tmp_path / "o").exists() or not any((tmp_path / "o").iterdir())
    assert not (tmp_path / "o.png").exists()


def test_train_without_a_cache_is_one_clear_line(tmp_path):
    res = run("train", f"cache_dir={tmp_path / 'nothing'}", f"run_dir={tmp_path / 'run'}")
    assert res.exit_code == 1 and "no cache.json" in res.output and "Traceback" not in res.output
