"""Reliability of images and pose records on real files: huge photos are refused from their header
or drawn at a bounded size; impossible poses in a record are refused with one line, never drawn."""

import json
import struct
import subprocess
import sys
import warnings
import zlib

import numpy as np
import pytest
from PIL import Image
from typer.testing import CliRunner

from conftest import SAMPLES, iou
from pfs_cli.cli import app
from pfs_cli.images import MAX_IMAGE_PIXELS, ImageError, load_image

runner = CliRunner()
PHOTOS = SAMPLES / "photos"
HORSE = SAMPLES / "horse.obj"
GT = json.loads((PHOTOS / "horse_01.json").read_text())


def run(*args):
    return runner.invoke(app, [str(a) for a in args])


def grey_png(path, width, height, value=90):
    """A valid 8-bit grey PNG of one colour, written row block by row block: no full-size image is
    ever in memory (a 14000 x 14000 one is about 0.2 MB on disk and takes well under a second)."""

    def chunk(tag, data):
        return struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(tag + data) & 0xFFFFFFFF)

    rows = 256
    block = (b"\x00" + bytes([value]) * width) * rows  # filter byte 0, then the row
    z = zlib.compressobj(6)
    parts = [z.compress(block) for _ in range(height // rows)]
    parts += [z.compress(block[: (height % rows) * (width + 1)]), z.flush()]
    with open(path, "wb") as f:
        f.write(b"\x89PNG\r\n\x1a\n")
        f.write(chunk(b"IHDR", struct.pack(">IIBBBBB", width, height, 8, 0, 0, 0, 0)))
        f.write(chunk(b"IDAT", b"".join(parts)))
        f.write(chunk(b"IEND", b""))
    return path


def one_error_line(stderr: str, *fragments) -> str:
    lines = stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), stderr
    assert all(f in lines[0] for f in fragments), stderr
    assert "Traceback" not in stderr and "Warning" not in stderr
    return lines[0]


# --- ITEM 5: huge photos -------------------------------------------------------------------------------


def test_the_limit_is_between_pillows_warning_and_error():
    # Pillow warns above 89 MP and refuses above 179 MP; ours refuses first and owns the whole range
    assert Image.MAX_IMAGE_PIXELS < MAX_IMAGE_PIXELS < 2 * Image.MAX_IMAGE_PIXELS
    assert 12000 * 12000 <= MAX_IMAGE_PIXELS < 14000 * 14000


@pytest.fixture(scope="module")
def huge_png(tmp_path_factory):
    """A valid 14000 x 14000 PNG: above our limit and above Pillow's own error threshold too."""
    return grey_png(tmp_path_factory.mktemp("huge") / "huge.png", 14000, 14000)


def test_14000_square_photo_is_one_image_error_naming_it(huge_png):
    p = huge_png
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no DecompressionBombWarning either
        with pytest.raises(ImageError) as e:
            load_image(p)
    msg = str(e.value)
    assert "\n" not in msg and "huge.png" in msg and "14000x14000" in msg and f"{MAX_IMAGE_PIXELS:,}" in msg
    assert "downscale" in msg


def test_just_over_the_limit_is_refused_from_the_header_without_decoding(tmp_path):
    side = int(MAX_IMAGE_PIXELS**0.5) + 1  # 12248 x 12248: 150.01 MP, in Pillow's warning range
    assert side * side > MAX_IMAGE_PIXELS and (side - 1) ** 2 <= MAX_IMAGE_PIXELS
    p = grey_png(tmp_path / "over.png", side, side)
    # in a fresh process: its peak memory shows nothing was decoded (a decode to RGB would be 600 MB)
    # VmHWM: the peak of this process's own memory map (ru_maxrss can carry the forking parent's peak)
    code = ("import sys\nfrom pfs_cli.images import ImageError, load_image\n"
            "try:\n    load_image(sys.argv[1])\nexcept ImageError as e:\n    print(e)\n"
            "with open('/proc/self/status') as f:\n    hwm = [ln for ln in f if ln.startswith('VmHWM:')][0]\n"
            "print(int(hwm.split()[1]) // 1024)")
    res = subprocess.run([sys.executable, "-W", "default", "-c", code, str(p)], capture_output=True, text=True, timeout=60)
    assert res.returncode == 0 and res.stderr == "", res.stderr  # no warning reaches stderr
    msg, peak_mb = res.stdout.strip().splitlines()
    assert "over.png" in msg and f"{side}x{side}" in msg and "limit" in msg
    assert int(peak_mb) < 300, peak_mb


def test_header_pixels_reads_only_the_header(tmp_path, huge_png):
    from pfs_cli.images import header_pixels

    assert header_pixels(huge_png) == 14000 * 14000
    assert header_pixels(PHOTOS / "horse_00.jpg") == 640 * 480
    (tmp_path / "t.png").write_text("not a picture")
    assert header_pixels(tmp_path / "t.png") == 0 and header_pixels(tmp_path / "none.png") == 0


def test_an_image_at_the_limit_loads_and_one_pixel_more_does_not(tmp_path, monkeypatch):
    import pfs_cli.images as images

    p = tmp_path / "p.png"
    Image.new("RGB", (50, 40), (10, 20, 30)).save(p)
    monkeypatch.setattr(images, "MAX_IMAGE_PIXELS", 50 * 40)
    assert load_image(p).size == (50, 40)
    monkeypatch.setattr(images, "MAX_IMAGE_PIXELS", 50 * 40 - 1)
    with pytest.raises(ImageError, match="50x40"):
        load_image(p)


def test_a_big_allowed_photo_loads_without_pillows_warning(tmp_path):
    # 9500 x 9500 = 90.25 MP: over Pillow's 89.5 MP warning threshold, under our limit
    p = grey_png(tmp_path / "big.png", 9500, 9500, value=77)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        img = load_image(p)
    assert img.size == (9500, 9500) and img.mode == "RGB" and img.getpixel((9499, 9499)) == (77, 77, 77)


def test_16_bit_grey_is_scaled_to_8_bits(tmp_path):
    a = np.linspace(0, 4000, 64 * 48, dtype=np.uint16).reshape(48, 64)
    Image.fromarray(a).save(tmp_path / "d.png")
    img = load_image(tmp_path / "d.png")
    got = np.asarray(img)
    assert img.mode == "RGB" and got[0, 0, 0] == 0 and got[-1, -1, 0] == 255
    assert np.abs(got[..., 0].astype(int) - np.round(a / 4000 * 255)).max() <= 1


@pytest.fixture(scope="module")
def big_photo(tmp_path_factory):
    """horse_01.jpg upscaled 6.25 times to 4000 x 3000, as a JPEG file."""
    p = tmp_path_factory.mktemp("big") / "big_horse.jpg"
    Image.open(PHOTOS / "horse_01.jpg").resize((4000, 3000), Image.BILINEAR).save(p, quality=90)
    return p


def _changed(over, base):
    return np.abs(np.asarray(over).astype(int) - np.asarray(base).astype(int)).sum(axis=2) > 60


def test_overlay_of_a_big_photo_is_bounded_and_lines_up(renderer, big_photo):
    from pfs_cli.mesh import load_mesh
    from pfs_cli.overlay import draw_overlay, pose_from_record

    mesh = load_mesh(HORSE)
    photo = load_image(big_photo)
    R, t, intr = pose_from_record(GT, mesh, photo.size, renderer)  # intrinsics of the 640 x 480 original
    over = draw_overlay(photo, mesh, R, t, intr, renderer, max_side_px=2048)
    assert over.size == (2048, 1536)
    true_mask = np.asarray(Image.open(PHOTOS / "horse_01_mask.png").convert("L").resize((2048, 1536), Image.NEAREST)) > 127
    assert iou(_changed(over, photo.resize((2048, 1536), Image.BICUBIC)), true_mask) > 0.8
    # intrinsics for the full-size photo give the same drawing; side by side: three bounded panels
    small_over = draw_overlay(photo, mesh, R, t, intr, renderer, max_side_px=512)
    same = draw_overlay(photo, mesh, R, t, intr.scaled_to(4000, 3000), renderer, max_side_px=512)
    assert small_over.size == (512, 384) and np.array_equal(np.asarray(same), np.asarray(small_over))
    sheet = draw_overlay(photo, mesh, R, t, intr, renderer, side_by_side=True, max_side_px=512)
    assert sheet.size == (3 * 512, 384)
    assert np.array_equal(np.asarray(sheet)[:, 512:1024], np.asarray(small_over))
    # a photo within the bound is drawn at its own size; None is always full size
    small = load_image(PHOTOS / "horse_01.jpg")
    assert draw_overlay(small, mesh, R, t, intr, renderer).size == (640, 480)
    assert draw_overlay(small, mesh, R, t, intr, renderer, max_side_px=None).size == (640, 480)
    assert draw_overlay(small, mesh, R, t, intr, renderer, max_side_px=320).size == (320, 240)


def test_overlay_command_on_a_big_photo_writes_a_bounded_image(tmp_path, big_photo):
    out = tmp_path / "o.png"
    res = run("overlay", big_photo, HORSE, "--pose", PHOTOS / "horse_01.json", "--out", out)
    assert res.exit_code == 0, res.output
    assert Image.open(out).size == (2048, 1536)


def test_overlay_command_refuses_a_huge_photo_in_one_line(tmp_path):
    p = grey_png(tmp_path / "over.png", 12300, 12300)
    out = tmp_path / "o.png"
    res = subprocess.run([sys.executable, "-m", "pfs_cli", "overlay", str(p), str(HORSE), "--pose", str(PHOTOS / "horse_01.json"),
                          "--out", str(out)], capture_output=True, text=True, timeout=120)
    assert res.returncode == 1, res.stderr
    one_error_line(res.stderr, "over.png", "12300x12300", "limit")
    assert not out.exists()


@pytest.mark.slow  # about 15 s: the predictor's start (embedding the mesh) dominates
def test_predict_folder_goes_on_past_a_huge_photo_and_bounds_the_overlays(tmp_path, big_photo, huge_png):
    from pfs_cli.model import ModelConfig
    from pfs_cli.weights import make_random_weights

    w = make_random_weights(tmp_path / "w.pt", ModelConfig(resnet_width=8, image_size_px=64, view_size_px=32), seed=1, name="t")
    d = tmp_path / "photos"
    d.mkdir()
    (d / "a_small.jpg").write_bytes((PHOTOS / "horse_00.jpg").read_bytes())
    (d / "b_big.jpg").write_bytes(big_photo.read_bytes())
    (d / "c_huge.png").write_bytes(huge_png.read_bytes())
    out = tmp_path / "poses.jsonl"
    res = subprocess.run([sys.executable, "-m", "pfs_cli", "predict", str(d), str(HORSE), "--weights", str(w), "--no-refine",
                          "--out", str(out), "--overlay-dir", str(tmp_path / "ov")], capture_output=True, text=True, timeout=300)
    assert res.returncode == 1, res.stderr
    assert "Traceback" not in res.stderr and "DecompressionBomb" not in res.stderr and "internal error" not in res.stderr
    failed = [line for line in res.stderr.splitlines() if line.startswith("failed:")]
    assert len(failed) == 1 and "c_huge.png" in failed[0] and "14000x14000" in failed[0], res.stderr
    records = [json.loads(line) for line in out.read_text().splitlines()]
    assert [r["image"].split("/")[-1] for r in records] == ["a_small.jpg", "b_big.jpg"]
    assert records[1]["image_size"] == [4000, 3000]
    assert Image.open(records[0]["overlay"]).size == (640, 480)
    assert Image.open(records[1]["overlay"]).size == (2048, 1536)


# --- ITEM 6: impossible poses in a record ----------------------------------------------------------------

EGO = {k: GT[k] for k in ("frame", "R_obj2cam", "t_obj2cam", "intrinsics", "up")}
ALLO = {"frame": "allocentric", "viewpoint": GT["viewpoint"], "bbox": GT["bbox"], "intrinsics": GT["intrinsics"]}
R_GT = np.asarray(GT["R_obj2cam"])


def _with(base, **changes):
    rec = json.loads(json.dumps(base))
    for k, v in changes.items():
        if "." in k:
            outer, inner = k.split(".")
            rec[outer][inner] = v
        else:
            rec[k] = v
    return rec


BAD_RECORDS = {
    "NaN in R": (_with(EGO, R_obj2cam=[[float("nan"), 0, 0], [0, 1, 0], [0, 0, 1]]), "finite"),
    "NaN in t": (_with(EGO, t_obj2cam=[0.0, float("nan"), 8.0]), "finite"),
    "infinite t": (_with(EGO, t_obj2cam=[0.0, 0.0, float("inf")]), "finite"),
    "scaled R (2 I)": (_with(EGO, R_obj2cam=(2 * np.eye(3)).tolist()), "not a rotation"),
    "sheared R": (_with(EGO, R_obj2cam=[[1, 0.2, 0], [0, 1, 0], [0, 0, 1]]), "not a rotation"),
    "reflection": (_with(EGO, R_obj2cam=(R_GT @ np.diag([1.0, 1.0, -1.0])).tolist()), "reflection"),
    "R not 3x3": (_with(EGO, R_obj2cam=[[1, 0], [0, 1]]), "3x3"),
    "R of strings": (_with(EGO, R_obj2cam=[["1", "0", "0"], ["0", "1", "0"], ["0", "0", "1"]]), "must be a number"),
    "t behind the camera": (_with(EGO, t_obj2cam=[-0.27, 1.4, -8.1]), "behind the camera"),
    "t of 2 numbers": (_with(EGO, t_obj2cam=[0.0, 8.0]), "3 numbers"),
    "fx a string": (_with(EGO, **{"intrinsics.fx": "x"}), "'fx'"),
    "fy zero": (_with(EGO, **{"intrinsics.fy": 0}), "> 0"),
    "cx NaN": (_with(EGO, **{"intrinsics.cx": float("nan")}), "'cx'"),
    "width missing": (_with(EGO, intrinsics={k: v for k, v in GT["intrinsics"].items() if k != "width"}), "'width'"),
    "height fractional": (_with(EGO, **{"intrinsics.height": 480.5}), "'height'"),
    "intrinsics a list": (_with(EGO, intrinsics=[1, 2, 3]), "'intrinsics'"),
    "azimuth a string": (_with(ALLO, **{"viewpoint.azimuth": "north"}), "'azimuth'"),
    "elevation NaN": (_with(ALLO, **{"viewpoint.elevation": float("nan")}), "'elevation'"),
    "elevation 100": (_with(ALLO, **{"viewpoint.elevation": 100}), "[-90, 90]"),
    "viewpoint a number": (_with(ALLO, viewpoint=3), "'viewpoint'"),
    "bbox of 3": (_with(ALLO, bbox=[1, 2, 3]), "4 numbers"),
    "bbox zero width": (_with(ALLO, bbox=[200, 150, 0, 200]), "bbox"),
    "bbox NaN": (_with(ALLO, bbox=[200, 150, float("nan"), 200]), "bbox"),
    "allocentric R reflection": (_with(ALLO, R_obj2cam=np.diag([1.0, 1.0, -1.0]).tolist()), "reflection"),
    "unknown frame": (_with(ALLO, frame="ego"), "'frame'"),
}


@pytest.mark.parametrize("case", list(BAD_RECORDS))
def test_overlay_refuses_an_impossible_pose_in_one_line(tmp_path, case):
    record, fragment = BAD_RECORDS[case]
    pose = tmp_path / "bad.json"
    pose.write_text(json.dumps(record))  # NaN / Infinity as Python's json writes them (and reads them)
    out = tmp_path / "x.png"
    res = run("overlay", PHOTOS / "horse_01.jpg", HORSE, "--pose", pose, "--out", out)
    assert res.exit_code == 1, (res.exit_code, res.output)
    line = one_error_line(res.stderr, fragment)
    assert line.startswith(f"error: {pose}: "), line
    assert not out.exists()


def test_the_cli_subprocess_gives_the_same_one_line(tmp_path):
    pose = tmp_path / "nan.json"
    pose.write_text(json.dumps(_with(EGO, R_obj2cam=[[float("nan")] * 3] * 3)))
    out = tmp_path / "x.png"
    res = subprocess.run([sys.executable, "-m", "pfs_cli", "overlay", str(PHOTOS / "horse_00.jpg"), str(HORSE), "--pose", str(pose),
                          "--out", str(out)], capture_output=True, text=True, timeout=120)
    assert res.returncode == 1 and res.stdout == "", res.stderr
    one_error_line(res.stderr, "nan.json", "R_obj2cam")
    assert not out.exists()


@pytest.mark.parametrize("name", ["horse_00", "horse_01"])
def test_good_records_still_draw(tmp_path, name):
    out = tmp_path / "o.png"
    res = run("overlay", PHOTOS / f"{name}.jpg", HORSE, "--pose", PHOTOS / f"{name}.json", "--out", out)
    assert res.exit_code == 0, res.output
    changed = _changed(Image.open(out).convert("RGB"), Image.open(PHOTOS / f"{name}.jpg").convert("RGB"))
    assert iou(changed, np.asarray(Image.open(PHOTOS / f"{name}_mask.png").convert("L")) > 127) > 0.8


def test_slightly_non_orthonormal_rotation_is_accepted_and_projected(renderer):
    from pfs_cli.mesh import load_mesh
    from pfs_cli.overlay import pose_from_record

    mesh = load_mesh(HORSE)
    exact = pose_from_record(EGO, mesh, (640, 480), renderer)
    # ground-truth files are off by up to 1e-2 (BOP): drawn as the nearest rotation
    noisy = _with(EGO, R_obj2cam=(R_GT + 0.01 * np.array([[1, -1, 0.5], [0.3, 0, -1], [-0.5, 1, 0.2]])).tolist())
    R, t, _ = pose_from_record(noisy, mesh, (640, 480), renderer)
    assert np.allclose(R.T @ R, np.eye(3), atol=1e-9) and np.linalg.det(R) > 0
    assert np.abs(R - exact[0]).max() < 0.01 and np.abs(t - exact[1]).max() < 0.01


@pytest.mark.parametrize("case", list(BAD_RECORDS))
def test_pose_from_record_names_the_source_in_one_line(renderer, case):
    from pfs_cli.mesh import load_mesh
    from pfs_cli.overlay import PoseFileError, pose_from_record

    record, _ = BAD_RECORDS[case]
    with pytest.raises(PoseFileError) as e:
        pose_from_record(record, load_mesh(HORSE), (640, 480), renderer, source="rec.json")
    assert str(e.value).startswith("rec.json: ") and "\n" not in str(e.value)


def test_pose_from_record_checks_the_box_itself(renderer):
    from pfs_cli.mesh import load_mesh
    from pfs_cli.overlay import PoseFileError, pose_from_record

    with pytest.raises(PoseFileError, match=r"rec.json: 'bbox' \[x, y, w, h\] must have w > 0"):
        pose_from_record(_with(ALLO, bbox=[200, 150, 0, 200]), load_mesh(HORSE), (640, 480), renderer, source="rec.json")
