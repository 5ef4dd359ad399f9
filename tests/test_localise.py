"""Finding the object from its mesh (pfs_cli.predict.localise): a rendered object placed small in a photo is
found (box IoU with the truth), a photo without it is reported "not found", the pooled bank is exact, the
record is schema-valid with ``bbox_source`` "detected", and the CLI's box options behave (exit codes)."""

import json
from pathlib import Path

import jsonschema
import numpy as np
import pytest
import torch
from cli_helpers import pfs
from conftest import SAMPLES

from pfs_cli.camera import Intrinsics, allocentric_to_egocentric, box_iou, mask_to_bbox, ray_direction, translation_on_ray
from pfs_cli.pose import Viewpoint, viewpoint_to_rotation
from pfs_cli.predict.localise import Localiser, LocaliseConfig, bank_for_localising, clip_box

ROOT = Path(__file__).resolve().parent.parent
SCHEMA = json.loads((ROOT / "docs" / "pose.schema.json").read_text())


@pytest.fixture(scope="module")
def estimator():
    from pfs_cli import PoseEstimator

    return PoseEstimator(tta=False, refine=False)


@pytest.fixture(scope="module")
def horse_shape(estimator, one_torch_thread):
    return estimator.shape(SAMPLES / "horse.obj")


def _photo_with_horse(mesh, renderer, center_px, depth_radii, vp, seed=0, size=(640, 480)):
    """The horse rendered in colour at a pixel and depth over smooth noise: (PIL image, its true box)."""
    from PIL import Image

    from pfs_cli.data.backgrounds import value_noise

    w, h = size
    intr = Intrinsics.from_fov(w, h, 45.0)
    ray = ray_direction(center_px, intr.K)
    R = allocentric_to_egocentric(viewpoint_to_rotation(vp), ray)
    res = renderer.render(mesh, R, translation_on_ray(ray, depth_radii), intr, style="color")
    rng = np.random.default_rng(seed)
    bg = (np.stack([value_noise(rng, h, w) for _ in range(3)], -1) * 255).astype(np.uint8)
    img = np.where(res.mask[..., None], res.color, bg)
    return Image.fromarray(img), mask_to_bbox(res.mask)


def test_clip_box_keeps_boxes_inside_the_image():
    assert clip_box((-10, -5, 50, 40), 100, 80) == (0.0, 0.0, 40.0, 35.0)
    assert clip_box((90, 70, 50, 40), 100, 80) == (90.0, 70.0, 10.0, 10.0)
    x, y, w, h = clip_box((200, 200, 10, 10), 100, 80)  # outside: a sliver at the border, still a valid box
    assert w >= 2 and h >= 2 and x + w <= 100 and y + h <= 80


def test_thepooled_bank_is_the_pooled_features_renormalised(estimator):
    loc = Localiser(estimator.predictor.refiner, LocaliseConfig(propose_cells=2))
    g = loc.grid
    rng = np.random.default_rng(0)
    maps = torch.from_numpy(rng.normal(size=(5, 8, g, g)).astype(np.float32))  # 5 templates, 8 channels
    feats = torch.nn.functional.normalize(maps.flatten(1), dim=1)  # as the bank holds them
    pooled = loc.pooled_bank(feats.T.contiguous()).T
    want = torch.nn.functional.normalize(torch.nn.functional.adaptive_avg_pool2d(maps, 2).flatten(1), dim=1)
    assert torch.allclose(pooled, want, atol=1e-5)


def test_places_are_ranked_by_score_plus_the_size_prior(estimator):
    """A place's rank is its score plus the prior per doubling of its side above the smallest region searched;
    the default prior is on (small windows are many: the best of them by chance outscores the object)."""
    ref = estimator.predictor.refiner
    lo = ref.crop_context * LocaliseConfig().min_object_px
    loc = Localiser(ref, LocaliseConfig(size_prior_per_octave=0.05))
    assert loc.rank(0.5, lo) == pytest.approx(0.5) and loc.rank(0.5, 4 * lo) == pytest.approx(0.6)
    assert loc.rank(0.58, lo) < loc.rank(0.5, 4 * lo)  # a small place needs a clearly better score to win
    assert Localiser(ref, LocaliseConfig(size_prior_per_octave=0.0)).rank(0.5, 4 * lo) == pytest.approx(0.5)
    assert LocaliseConfig().size_prior_per_octave > 0


def test_a_small_object_is_found_and_its_box_recovered(estimator, horse_shape, renderer):
    """The horse about 110 px wide in a 640x480 photo, off-centre, seen from the side: the found box overlaps the
    truth (harder views miss more often: benchmarks/accuracy.md, "Finding the object")."""
    img, truth = _photo_with_horse(horse_shape.mesh, renderer, (430.0, 300.0), 9.0, Viewpoint(90.0, 10.0, 0.0), seed=1)
    bank = bank_for_localising(estimator.predictor, horse_shape.embedding, horse_shape.mesh)
    r = Localiser(estimator.predictor.refiner).locate(img, bank, horse_shape.mesh)
    assert max(truth[2], truth[3]) < 160  # the object covers a small part of the frame
    assert box_iou(r.bbox_xywh, truth) >= 0.5, (r.bbox_xywh, truth, r.score)
    assert r.found and r.reason is None
    assert r.candidates[0]["bbox"] == [round(v, 1) for v in r.bbox_xywh]


def test_the_edge_templates_place_the_horse_among_their_best_matches(estimator, horse_shape, renderer):
    """LINE-2D on the mesh's outline (pfs_cli.predict.edge_proposals): of its 15 best distinct places in a photo
    of the horse over noise, one is the horse's box; every template is one of the searched object sizes."""
    img, truth = _photo_with_horse(horse_shape.mesh, renderer, (200.0, 150.0), 10.0, Viewpoint(45.0, 20.0, 0.0), seed=3)
    bank = bank_for_localising(estimator.predictor, horse_shape.embedding, horse_shape.mesh)
    loc = Localiser(estimator.predictor.refiner)
    edges = loc.edge_templates(bank, horse_shape.mesh)
    assert loc.edge_templates(bank, horse_shape.mesh) is edges  # built once per bank
    assert len(edges) >= 0.8 * 6 * len(bank.azimuths_deg) * len(bank.elevations_deg)  # 6 sizes, 40 to 226 px
    wanted = 40.0 * 2 ** (np.arange(6) / 2)  # 40, 57, ..., 226
    off_by = [np.abs(max(w, h) / wanted - 1).min() for _, _, w, h in edges.boxes_px.values()]
    assert max(off_by) < 0.1  # (the silhouette's side after the render is scaled: within rounding)
    found = edges.boxes(img, 15, LocaliseConfig().edge_threshold_pct)
    assert 0 < len(found) <= 15 and all(s >= LocaliseConfig().edge_threshold_pct for _, s in found)
    assert max(box_iou(b, truth) for b, _ in found) >= 0.5, (truth, found[:3])
    r = loc.locate(img, bank, horse_shape.mesh)  # the finder verifies them beside its windows
    assert r.edge_places == len(found) and r.crops >= LocaliseConfig().proposals + len(found)
    off = Localiser(estimator.predictor.refiner, LocaliseConfig(edge_proposals=0)).locate(img, bank, horse_shape.mesh)
    assert off.edge_places == 0 and off.crops < r.crops


def test_photos_of_any_size_are_searched_without_a_crash(estimator, horse_shape):
    """OpenCV's LINE-2D asserts on, or crashes the process (SIGSEGV) for, photos whose sides are not multiples of
    16 at each pyramid level; and a photo smaller than the smallest object's window left the local search
    nothing to move to. Each size, in a child process (a crash fails the test, not the run): not found, exit 0."""
    import subprocess
    import sys

    code = f"""
import numpy as np
from PIL import Image
from pfs_cli import PoseEstimator
from pfs_cli.predict.localise import Localiser, bank_for_localising
est = PoseEstimator(tta=False, refine=False)
shape = est.shape({str(SAMPLES / "horse.obj")!r})
bank = bank_for_localising(est.predictor, shape.embedding, shape.mesh)
loc = Localiser(est.predictor.refiner)
for w, h in [(400, 300), (333, 251), (641, 479), (97, 61), (30, 500), (8, 8), (1, 1)]:
    im = Image.fromarray((np.random.default_rng(0).random((h, w, 3)) * 255).astype(np.uint8))
    r = loc.locate(im, bank, shape.mesh)
    assert r.bbox_xywh is not None and not r.found, (w, h, r)
    print(w, h, r.edge_places)
"""
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr[-2000:]
    counts = {}
    for line in res.stdout.strip().splitlines()[-7:]:
        w, h, n = (int(v) for v in line.split())
        counts[(w, h)] = n
    assert counts[(400, 300)] > 0 and counts[(333, 251)] > 0  # noise has edges: LINE-2D matched there


def test_an_opencv_error_in_the_edge_search_is_one_clear_error():
    import cv2
    from PIL import Image

    from pfs_cli.errors import PfsError
    from pfs_cli.predict.edge_proposals import EdgeTemplates

    class Failing:
        def match(self, *args):
            raise cv2.error("OpenCV(5.1.0) linemod.cpp:1: error: (-215:Assertion failed) something")

    with pytest.raises(PfsError, match=r"could not search this 64x48 photo \(.*Assertion failed.*\); pass --bbox"):
        EdgeTemplates(Failing(), {0: (0, 0, 10, 10)}).boxes(Image.new("RGB", (64, 48)), 15, 50.0)


def test_an_opencv_without_its_contrib_modules_is_one_clear_error(monkeypatch):
    import types

    from pfs_cli.errors import PfsError
    from pfs_cli.predict.edge_proposals import linemod

    monkeypatch.setitem(__import__("sys").modules, "cv2", types.ModuleType("cv2"))  # opencv-python: no cv2.linemod
    with pytest.raises(PfsError, match="opencv-contrib-python-headless"):
        linemod()


@pytest.mark.slow
def test_a_bigger_photo_is_searched_at_640_px_and_its_box_scaled_back(estimator, horse_shape, renderer):
    img, truth = _photo_with_horse(horse_shape.mesh, renderer, (430.0, 300.0), 9.0, Viewpoint(90.0, 10.0, 0.0), seed=1)
    bank = bank_for_localising(estimator.predictor, horse_shape.embedding, horse_shape.mesh)
    big = Localiser(estimator.predictor.refiner).locate(img.resize((1280, 960)), bank, horse_shape.mesh)
    assert box_iou(big.bbox_xywh, [2 * v for v in truth]) >= 0.5 and big.bbox_xywh[0] + big.bbox_xywh[2] <= 1280


def test_a_photo_without_the_object_is_not_found(estimator, horse_shape):
    from PIL import Image

    bank = bank_for_localising(estimator.predictor, horse_shape.embedding, horse_shape.mesh)
    r = Localiser(estimator.predictor.refiner).locate(Image.new("RGB", (320, 240), (128, 128, 128)), bank,
                                                      horse_shape.mesh)
    assert not r.found and r.reason
    assert r.bbox_xywh is not None  # the best candidate is still reported


def test_predict_without_a_box_detects_and_the_record_is_schema_valid(estimator, horse_shape, renderer, tmp_path):
    img, truth = _photo_with_horse(horse_shape.mesh, renderer, (150.0, 330.0), 10.0, Viewpoint(120.0, 15.0, 0.0), seed=1)
    rec = estimator.estimate(img, horse_shape, overlay=tmp_path)
    jsonschema.validate(rec, SCHEMA)
    assert rec["bbox_source"] == "detected" and rec["found"] is True
    assert box_iou(rec["bbox"], truth) >= 0.5
    assert rec["localisation"]["method"] == "pfs-localise/2" and rec["timing_ms"]["localise"] > 0
    assert Path(rec["overlay"]).is_file()
    # a given box wins, and the whole image is the crop with detection off
    given = estimator.estimate(img, horse_shape, bbox=truth)
    assert given["bbox_source"] == "given" and "found" not in given
    estimator.detect = "off"
    try:
        whole = estimator.estimate(img, horse_shape)
    finally:
        estimator.detect = "auto"
    assert whole["bbox_source"] == "full-image" and whole["bbox"] == [0.0, 0.0, 640.0, 480.0]


def test_cli_detect_and_bbox_together_is_one_error_line(tmp_path):
    res = pfs("predict", SAMPLES / "photos" / "horse_00.jpg", SAMPLES / "horse.obj", "--detect", "--bbox", "1,2,30,40",
              ok=False)
    assert res.returncode == 1
    assert res.stderr.strip().startswith("error:") and "--detect" in res.stderr and "Traceback" not in res.stderr


def test_a_folder_run_lists_the_photos_whose_object_was_not_found(capsys):
    from rich.console import Console

    from pfs_cli.cli.predict import report_not_found

    recs = [{"image": "a.jpg", "found": True, "localisation": {"reason": None}},
            {"image": "b.jpg", "found": False, "localisation": {"reason": "ambiguous: 2 places score within 0.05"}},
            {"image": "c.jpg"}]  # (a given box: no "found")
    report_not_found(recs, single=False, console=Console(stderr=True))
    err = capsys.readouterr().err
    assert "1 of 3 photos: the object was not found" in err
    assert "not found: b.jpg: ambiguous" in err and "a.jpg" not in err and "c.jpg" not in err


def test_a_refined_answer_in_a_found_box_has_the_detected_confidence(horse_path, renderer, one_torch_thread):
    """With refinement (the default path), the answer in a found box reports the calibration's detected
    confidence: the same answer given that box as --bbox, its localiser's score and margin weighed in."""
    from pfs_cli import PoseEstimator

    est = PoseEstimator(tta=False)
    shape = est.shape(horse_path)
    img, truth = _photo_with_horse(shape.mesh, renderer, (430.0, 300.0), 9.0, Viewpoint(90.0, 10.0, 0.0), seed=1)
    found = est.estimate(img, shape)
    given = est.estimate(img, shape, bbox=found["bbox"])
    assert found["bbox_source"] == "detected" and given["bbox_source"] == "given"
    assert found["viewpoint"] == pytest.approx(given["viewpoint"], abs=1e-6)  # the same crop, the same answer
    cal, loc = est.predictor.calibration, found["localisation"]
    want = cal.localised(given["confidence"]["overall"], {"margin": 0.0}, loc["score"], loc["margin"])
    assert found["confidence"]["overall"] == pytest.approx(want, abs=2e-3)
    assert found["confidence"]["overall"] != pytest.approx(given["confidence"]["overall"], abs=1e-3)
    jsonschema.validate(found, SCHEMA)
