"""Render-and-compare refinement (pfs_cli.predict.refine): its moves, and the shipped weights recovering the
sample photos' ground-truth viewpoints from starts that are off, as `pfs predict` reports them."""

import json

import jsonschema
import numpy as np
import pytest
from conftest import ROOT, SAMPLES
from typer.testing import CliRunner

from pfs_cli.camera import Intrinsics
from pfs_cli.cli import app
from pfs_cli.pose import (
    Viewpoint,
    geodesic_error_deg,
    rotation_to_viewpoint,
    viewpoint_to_rotation,
)
from pfs_cli.predict.refine import RefineConfig, distance_from_box, flipped, move

PHOTOS = SAMPLES / "photos"
SCHEMA = json.loads((ROOT / "docs" / "pose.schema.json").read_text())


def test_moves_turn_about_the_camera_axes():
    R = viewpoint_to_rotation(Viewpoint(30.0, 20.0, 0.0))
    vp = rotation_to_viewpoint(move(R, (0, 0, 1), 10.0))  # about the optical axis: in-plane only
    assert vp.azimuth_deg == pytest.approx(30.0) and vp.elevation_deg == pytest.approx(20.0)
    assert abs(vp.inplane_deg) == pytest.approx(10.0)
    for steps, expected in [((1, 0, 0), 10.0), ((0, -1, 0), 10.0), ((0, 0, 2), 20.0)]:
        assert geodesic_error_deg(R, move(R, steps, 10.0)) == pytest.approx(expected)
    assert 10.0 < geodesic_error_deg(R, move(R, (1, 1, 0), 10.0)) < 20.0  # two turns about perpendicular axes
    np.testing.assert_allclose(move(move(R, (1, 0, 0), 7.0), (-1, 0, 0), 7.0), R, atol=1e-12)
    assert flipped(Viewpoint(300.0, 10.0, -5.0)) == Viewpoint(120.0, 10.0, -5.0)


def test_distance_from_box_and_config_checks():
    intr = Intrinsics(500.0, 500.0, 320.0, 240.0, 640, 480)
    assert distance_from_box((0, 0, 100, 50), intr, 3.5) == pytest.approx(10.0)  # 2 radii span 100 px
    assert distance_from_box((0, 0, 100, 50), None, 3.5) == 3.5
    for bad in ({"steps_deg": ()}, {"steps_deg": (5.0, 0.0)}, {"moves_per_step": 0}, {"distance_radii": 1.0},
                {"alternative_starts": -1}, {"prior_weight": -0.1}, {"comparator_use": "rank"}):
        with pytest.raises(ValueError):
            RefineConfig(**bad)


@pytest.fixture(scope="module")
def shipped():
    from pfs_cli.predict import Predictor

    return Predictor(None, tta=False)


def _photo(i):
    from pfs_cli.images import load_image

    gt = json.loads((PHOTOS / f"horse_{i:02d}.json").read_text())
    return load_image(PHOTOS / f"horse_{i:02d}.jpg"), gt


def _colour_query(mesh, renderer, vp: Viewpoint, size: int, context: float):
    """A textured render of the mesh at ``vp`` on a grey background, framed like the network's crop."""
    import torch
    from PIL import Image

    from pfs_cli.camera import mask_to_bbox, network_crop_box
    from pfs_cli.images import resize_and_pad

    intr = Intrinsics.from_fov(256, 256, 30.0)
    res = renderer.render(mesh, viewpoint_to_rotation(vp), np.array([0.0, 0.0, 4.0]), intr, style="color")
    img = np.where(res.mask[..., None], res.color, np.uint8(110))
    crop = resize_and_pad(Image.fromarray(img), network_crop_box(mask_to_bbox(res.mask), context), size)
    return torch.from_numpy(np.array(crop)).permute(2, 0, 1).float() / 255.0


@pytest.mark.parametrize("truth", [Viewpoint(200.0, 20.0, 5.0), Viewpoint(70.0, -10.0, -10.0)])
def test_refinement_recovers_a_textured_render_from_a_start_20_deg_off(shipped, horse_path, renderer, truth,
                                                                       one_torch_thread):
    from pfs_cli.mesh import load_mesh

    mesh = load_mesh(horse_path)
    query = _colour_query(mesh, renderer, truth, shipped.config.image_size_px, shipped.config.crop_context)
    start = Viewpoint(truth.azimuth_deg + 20.0, truth.elevation_deg - 8.0, truth.inplane_deg + 6.0)
    R_true = viewpoint_to_rotation(truth)
    e_start = geodesic_error_deg(viewpoint_to_rotation(start), R_true)
    r = shipped.refiner.refine(mesh, query, start, 4.0)
    e = geodesic_error_deg(viewpoint_to_rotation(r.viewpoint), R_true)
    # measured: 20.8 -> 4.5 and 23.6 -> 17.0 deg (the greedy search can stop in a local maximum)
    assert e_start > 20.0 and e < 0.75 * e_start, (e_start, e)
    assert r.score > r.start_score and r.start == "network" and r.renders > 26


def test_refinement_recovers_the_photo_viewpoint_from_a_start_20_deg_off(shipped, horse_path, one_torch_thread):
    from pfs_cli.mesh import load_mesh

    img, gt = _photo(0)
    truth = Viewpoint.from_dict(gt["viewpoint"])
    start = Viewpoint(truth.azimuth_deg + 20.0, truth.elevation_deg - 8.0, truth.inplane_deg + 6.0)
    R_true = viewpoint_to_rotation(truth)
    crop = shipped.crops([img], [gt["bbox"]])[0].float()
    r = shipped.refiner.refine(load_mesh(horse_path), crop, start,
                               distance_from_box(gt["bbox"], Intrinsics(**gt["intrinsics"]), 3.5))
    assert geodesic_error_deg(viewpoint_to_rotation(start), R_true) > 20.0
    assert geodesic_error_deg(viewpoint_to_rotation(r.viewpoint), R_true) < 10.0


def test_refinement_turns_a_back_to_front_start_around(shipped, horse_path, one_torch_thread):
    from pfs_cli.mesh import load_mesh

    img, gt = _photo(0)
    truth = Viewpoint.from_dict(gt["viewpoint"])
    crop = shipped.crops([img], [gt["bbox"]])[0].float()
    r = shipped.refiner.refine(load_mesh(horse_path), crop, flipped(truth),
                               distance_from_box(gt["bbox"], Intrinsics(**gt["intrinsics"]), 3.5))
    assert r.start == "azimuth flip"  # the azimuth flip of the (wrong) start won
    assert geodesic_error_deg(viewpoint_to_rotation(r.viewpoint), viewpoint_to_rotation(truth)) < 15.0


def test_starts_are_the_network_its_flip_and_distinct_alternatives(shipped):
    ref = shipped.refiner
    vp = Viewpoint(40.0, 10.0, 0.0)
    alts = [Viewpoint(50.0, 10.0, 0.0),  # 10 deg from the network's answer: skipped
            Viewpoint(225.0, 5.0, 0.0),  # 16 deg from its flip: skipped
            Viewpoint(130.0, 20.0, 0.0), Viewpoint(310.0, 0.0, 0.0)]
    kinds = ref.starts(vp, alts)
    assert [k for k, _ in kinds] == ["network", "azimuth flip", "alternative"]
    assert kinds[2][1] == alts[2] and kinds[1][1] == flipped(vp)
    from pfs_cli.predict.refine import Refiner

    two = Refiner(shipped.model, shipped.renderer, RefineConfig(flip_start=False, alternative_starts=2))
    assert [v for _, v in two.starts(vp, alts)] == [vp, alts[1], alts[2]]  # no flip: 225 deg is distinct


def test_a_comparator_scores_the_search_or_polishes_its_result(shipped, horse_path, one_torch_thread):
    """With a comparator, 'search' scores every render with it and 'polish' climbs its score after the
    network-feature search; a comparator that copies the match encoder changes nothing in 'search'."""
    import torch

    from pfs_cli.mesh import load_mesh
    from pfs_cli.model.encoders import MatchComparator
    from pfs_cli.predict.refine import Refiner

    img, gt = _photo(0)
    truth = Viewpoint.from_dict(gt["viewpoint"])
    crop = shipped.crops([img], [gt["bbox"]])[0].float()
    mesh, d = load_mesh(horse_path), distance_from_box(gt["bbox"], Intrinsics(**gt["intrinsics"]), 3.5)
    start = Viewpoint(truth.azimuth_deg + 15.0, truth.elevation_deg - 5.0, truth.inplane_deg)
    model = shipped.model
    plain = Refiner(model, shipped.renderer).refine(mesh, crop, start, d)
    copy = MatchComparator.from_match_encoder(model.match_encoder).eval()
    same = Refiner(model, shipped.renderer, RefineConfig(comparator_use="search"), comparator=copy).refine(
        mesh, crop, start, d)
    assert same.viewpoint == plain.viewpoint and same.renders == plain.renders
    assert same.score == pytest.approx(plain.score, abs=1e-6)
    assert (plain.scorer, same.scorer) == ("match features", "comparator")
    other = MatchComparator.from_match_encoder(model.match_encoder).eval()
    with torch.no_grad():
        for p in other.parameters():
            p.mul_(1.0 + 0.2 * torch.randn_like(p))
    pol = Refiner(model, shipped.renderer, RefineConfig(comparator_use="polish"), comparator=other)
    r = pol.refine(mesh, crop, start, d)
    assert r.scorer == "match features + comparator polish"
    assert r.renders > plain.renders  # the polish's renders on top of the same search
    q = pol.features(crop[None], True)[0]

    def at(v):
        return float(pol.features(pol.render_crops(mesh, [viewpoint_to_rotation(v)], d), True)[0] @ q)

    # the polish only climbs: its result scores at least the search's result under the comparator
    assert r.score == pytest.approx(at(r.viewpoint), abs=1e-4) and r.score >= at(plain.viewpoint) - 1e-6


def test_the_polish_weighs_the_network_belief(shipped, horse_path, one_torch_thread):
    """polish_prior_weight adds w x log_belief to the comparator's score in the polish: a belief centred
    elsewhere pulls the result towards it, w = 0 ignores it, and the result's score stays the comparator's."""
    from dataclasses import replace

    from pfs_cli.mesh import load_mesh
    from pfs_cli.predict.refine import Refiner

    img, gt = _photo(0)
    truth = Viewpoint.from_dict(gt["viewpoint"])
    crop = shipped.crops([img], [gt["bbox"]])[0].float()
    mesh, d = load_mesh(horse_path), distance_from_box(gt["bbox"], Intrinsics(**gt["intrinsics"]), 3.5)
    base = shipped.refiner
    assert base.comparator is not None and base.cfg.comparator_use == "polish" and base.cfg.polish_prior_weight > 0
    start = Viewpoint(truth.azimuth_deg + 8.0, truth.elevation_deg - 4.0, truth.inplane_deg)
    R_target = viewpoint_to_rotation(Viewpoint(truth.azimuth_deg - 12.0, truth.elevation_deg + 8.0, truth.inplane_deg))

    def belief(v):
        return -(geodesic_error_deg(viewpoint_to_rotation(v), R_target) / 5.0) ** 2

    def with_weight(w):
        return Refiner(base.model, base.renderer, replace(base.cfg, flip_start=False, polish_prior_weight=w),
                       comparator=base.comparator)

    def off_target(r):
        return geodesic_error_deg(viewpoint_to_rotation(r.viewpoint), R_target)

    plain = with_weight(0.05).refine(mesh, crop, start, d)  # no belief given: the comparator alone
    assert with_weight(0.0).refine(mesh, crop, start, d, log_belief=belief).viewpoint == plain.viewpoint
    pulled = with_weight(0.1).refine(mesh, crop, start, d, log_belief=belief)
    assert off_target(pulled) < off_target(plain) - 5.0
    q = base.features(crop[None], True)[0]
    at = float(base.features(base.render_crops(mesh, [viewpoint_to_rotation(pulled.viewpoint)], d), True)[0] @ q)
    assert pulled.score == pytest.approx(at, abs=1e-4)


def test_an_alternative_start_and_the_prior_choose_the_result(shipped, horse_path, one_torch_thread):
    from pfs_cli.mesh import load_mesh

    img, gt = _photo(0)
    truth = Viewpoint.from_dict(gt["viewpoint"])
    R_true = viewpoint_to_rotation(truth)
    crop = shipped.crops([img], [gt["bbox"]])[0].float()
    mesh, d = load_mesh(horse_path), distance_from_box(gt["bbox"], Intrinsics(**gt["intrinsics"]), 3.5)
    wrong = Viewpoint(truth.azimuth_deg + 90.0, truth.elevation_deg, truth.inplane_deg)  # side-on: neither it nor its flip
    near = Viewpoint(truth.azimuth_deg - 12.0, truth.elevation_deg + 6.0, truth.inplane_deg)
    r = shipped.refiner.refine(mesh, crop, wrong, d, alternatives=[near])
    assert r.start == "alternative"
    assert geodesic_error_deg(viewpoint_to_rotation(r.viewpoint), R_true) < 15.0
    # a prior that believes only in the network's answer overrules the render scores
    R_wrong = viewpoint_to_rotation(wrong)
    r = shipped.refiner.refine(mesh, crop, wrong, d, alternatives=[near],
                               log_prior=lambda v: 0.0 if geodesic_error_deg(viewpoint_to_rotation(v), R_wrong) < 60 else -100.0)
    assert r.start == "network" and r.log_prior == 0.0
    assert geodesic_error_deg(viewpoint_to_rotation(r.viewpoint), R_true) > 30.0


def test_default_test_time_passes_follow_the_refinement():
    """--tta without --tta-passes: 4 passes when the refinement runs (as accurate as 8 there), 8 without it (the
    network alone loses with 4); a count asked for is kept either way."""
    from pfs_cli.predict import Predictor
    from pfs_cli.tta import tta_transforms

    on, off = Predictor(None, refine=True), Predictor(None, refine=False)
    assert on.refine and on.transforms == tta_transforms(4) == ((0.0, False), (30.0, False), (0.0, True), (30.0, True))
    assert not off.refine and off.transforms == tta_transforms(8) and len(set(off.transforms)) == 8
    assert Predictor(None, tta=8).tta_passes == 8 and Predictor(None, tta=2, refine=False).tta_passes == 2
    assert Predictor(None, tta=False).tta_passes == 1


def test_predict_reports_the_refinement_and_no_refine_turns_it_off(tmp_path, horse_path, monkeypatch, one_torch_thread):
    monkeypatch.chdir(tmp_path)
    _, gt = _photo(0)
    K = gt["intrinsics"]
    args = ["predict", str(PHOTOS / "horse_00.jpg"), str(horse_path), "--bbox", ",".join(map(str, gt["bbox"])),
            "--intrinsics", f"{K['fx']},{K['fy']},{K['cx']},{K['cy']}", "--json", "--no-overlay", "--tta-passes", "2"]
    from pfs_cli.predict.refine import Refiner

    built, build = [], Refiner.build_bank

    def counted(self, mesh, symmetry=None, distance=None):
        built.append(distance)
        return build(self, mesh, symmetry, distance)

    monkeypatch.setattr(Refiner, "build_bank", counted)
    runner = CliRunner()
    res = runner.invoke(app, args)
    assert res.exit_code == 0, res.output
    rec = json.loads(res.stdout)
    jsonschema.validate(rec, SCHEMA)
    ref = rec["refinement"]
    # the box and the intrinsics put the camera 5.7 radii away: one bank, rendered at 7 (not 3.5 and then 7)
    assert ref["search"]["distance_radii"] == 7.0 and built == [7.0]
    # the template search (the default): its answer and the network's are each rendered once
    assert ref["renders"] == 2 and ref["start"] == "search candidate 1"
    assert ref["scorer"] == "comparator (template search)"  # the shipped weights' comparator
    assert ref["search"]["templates"] == 192 and ref["search"]["inplane_steps"] == 13 and ref["search"]["margin"] >= 0
    # the reported pose is the refined one, within 30 deg of the ground truth (egocentric, file frame)
    err = geodesic_error_deg(np.asarray(rec["R_obj2cam"]), np.asarray(gt["R_obj2cam"]))
    assert err < 30.0, err
    off = runner.invoke(app, [*args, "--no-refine"])
    assert off.exit_code == 0, off.output
    rec_off = json.loads(off.stdout)
    jsonschema.validate(rec_off, SCHEMA)
    assert rec_off["refinement"] is None
    assert rec_off["viewpoint"] == pytest.approx(ref["network_viewpoint"], abs=1e-6)


def test_embedding_whose_mesh_is_gone_predicts_unrefined_with_a_warning(tmp_path, horse_path, monkeypatch,
                                                                         one_torch_thread):
    import shutil

    monkeypatch.chdir(tmp_path)
    mesh = tmp_path / "horse.obj"
    shutil.copy(horse_path, mesh)
    runner = CliRunner()
    res = runner.invoke(app, ["embed-shape", str(mesh), "--out", str(tmp_path / "h.npz"), "--tta-passes", "2"])
    assert res.exit_code == 0, res.output
    mesh.unlink()
    _, gt = _photo(1)
    res = runner.invoke(app, ["predict", str(PHOTOS / "horse_01.jpg"), str(tmp_path / "h.npz"), "--tta-passes", "2",
                              "--bbox", ",".join(map(str, gt["bbox"])), "--json", "--no-overlay"])
    assert res.exit_code == 0, res.output
    assert json.loads(res.stdout)["refinement"] is None
    assert "not refined" in res.stderr and "Traceback" not in res.stderr


def test_a_weights_manifest_sets_the_refinement(tmp_path, shipped):
    """RefineConfig is reachable: a manifest's optional "refine" object replaces defaults, checked at load."""
    import shutil

    from pfs_cli.errors import PfsError
    from pfs_cli.predict import Predictor

    assert shipped.refine_config == RefineConfig() and shipped.refiner.cfg == RefineConfig()
    src = ROOT / "pfs_cli" / "assets" / "weights"
    for f in src.glob("pfs-mv-default*"):
        shutil.copy(f, tmp_path / f.name)
    man_path = tmp_path / "pfs-mv-default.json"
    man = json.loads(man_path.read_text())
    man_path.write_text(json.dumps({**man, "refine": {"moves_per_step": 3, "polish_steps_deg": [5, 2.5]}}))
    p = Predictor(str(tmp_path / "pfs-mv-default.pt"), tta=False)
    assert p.refiner.cfg.moves_per_step == 3 and p.refiner.cfg.polish_steps_deg == (5, 2.5)
    assert p.refiner.cfg.prior_weight == RefineConfig().prior_weight  # the rest stays default
    for bad, why in (({"moves": 3}, "unknown refine setting"), ({"moves_per_step": 0}, "bad refine settings"),
                     ([1], "must be an object")):
        man_path.write_text(json.dumps({**man, "refine": bad}))
        with pytest.raises(PfsError, match=why) as e:
            Predictor(str(tmp_path / "pfs-mv-default.pt"), tta=False)
        assert str(man_path) in str(e.value)
