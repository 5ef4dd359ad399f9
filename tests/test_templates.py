"""The template bank and the global search (pfs_cli.predict.templates): the in-plane turn's sign against the
renderer, the search on made-up features, a real bank finding a pose far from the network's answer, and the
bank kept in the embedding file (hash-checked, used without re-rendering)."""

import numpy as np
import pytest
from conftest import SAMPLES

from pfs_cli.embedding import EmbeddingError, TemplateBank, load_embedding, save_embedding
from pfs_cli.model.decode import DecodedViewpoints
from pfs_cli.pose import Viewpoint, geodesic_error_deg, viewpoint_to_rotation
from pfs_cli.predict.templates import bank_grid, rotate_crops, search_bank


@pytest.fixture(scope="module")
def shipped():
    from pfs_cli.predict import Predictor

    return Predictor(None, tta=False)


@pytest.fixture(scope="module")
def horse(shipped):
    from pfs_cli.mesh import load_mesh

    return load_mesh(SAMPLES / "horse.obj")


@pytest.fixture(scope="module")
def horse_bank(shipped, horse, one_torch_thread):
    return shipped.refiner.build_bank(horse)


def _uniform_decoded(vp: Viewpoint) -> DecodedViewpoints:
    """A network answer ``vp`` with no belief in it (uniform bins): the search must find the pose alone."""
    one = np.array([[vp.azimuth_deg, vp.elevation_deg, vp.inplane_deg]])
    probs = (np.full((1, 24), 1 / 24), np.full((1, 12), 1 / 12), np.full((1, 24), 1 / 24))
    return DecodedViewpoints(one, np.zeros((1, 3), np.int64), np.zeros((1, 3)), np.full((1, 3), 0.05), one[:, None],
                             np.ones((1, 1)), probs)


def _textured_query(mesh, predictor, vp: Viewpoint):
    """A lit colour render of the mesh at ``vp`` on a grey background, framed like the network's crop."""
    import torch
    from PIL import Image

    from pfs_cli.camera import Intrinsics, mask_to_bbox, network_crop_box
    from pfs_cli.images import resize_and_pad

    intr = Intrinsics.from_fov(256, 256, 30.0)
    res = predictor.renderer.render(mesh, viewpoint_to_rotation(vp), np.array([0.0, 0.0, 4.0]), intr, style="color")
    img = np.where(res.mask[..., None], res.color, np.uint8(110))
    crop = resize_and_pad(Image.fromarray(img), network_crop_box(mask_to_bbox(res.mask), predictor.config.crop_context),
                          predictor.config.image_size_px)
    return torch.from_numpy(np.array(crop)).permute(2, 0, 1).float() / 255.0


def test_turning_the_query_by_minus_its_inplane_angle_gives_the_inplane_0_render(shipped, horse):
    r = shipped.refiner
    x = r.render_crops(horse, [viewpoint_to_rotation(Viewpoint(30, 20, 40)), viewpoint_to_rotation(Viewpoint(30, 20, 0))],
                       3.5)
    t = r.features(x[1:2])[0]
    back, wrong = r.features(rotate_crops(x[0], [-40.0, 40.0]))
    # measured: 0.83 against 0.12 (the query itself: 0.25)
    assert float(back @ t) > 0.6 and float(back @ t) > float(wrong @ t) + 0.3


def test_the_turn_by_0_is_the_crop_itself_and_other_turns_resample_it():
    import torch

    crop = torch.rand(3, 32, 32, generator=torch.Generator().manual_seed(0))
    out = rotate_crops(crop, [-15.0, 0.0, 90.0])
    assert torch.equal(out[1], crop)  # exact: the refinement takes the unturned query's features from this row
    assert torch.allclose(out[2], torch.rot90(crop, 1, (1, 2)), atol=1e-4) or \
        torch.allclose(out[2], torch.rot90(crop, -1, (1, 2)), atol=1e-4)  # a quarter turn moves pixels exactly
    assert float((out[0] - crop).abs().mean()) > 0.05


def test_search_on_made_up_features_finds_the_cell_its_runner_up_and_the_margin():
    az, el = bank_grid(30.0, (-30.0, 0.0, 30.0, 60.0))
    rng = np.random.default_rng(0)
    feats = rng.normal(size=(len(az) * len(el), 64))
    feats /= np.linalg.norm(feats, axis=1, keepdims=True)
    bank = TemplateBank(az, el, feats.astype(np.float16), {})
    inplane = np.arange(12) * 30.0 - 180.0
    q = np.zeros((12, 64))
    q[7] = feats[2 * len(az) + 5]  # the template at elevation 30, azimuth 150, matched at in-plane index 7
    q[3] = 0.9 * feats[0]  # a weaker match elsewhere: elevation -30, azimuth 0, in-plane index 3
    sr = search_bank(bank, q, inplane, None, 0.0, n_candidates=2, min_sep_deg=25.0)
    assert sr.best_cell == Viewpoint(150.0, 30.0, float(inplane[7]))
    assert sr.runner_up == Viewpoint(0.0, -30.0, float(inplane[3]))
    assert sr.margin == pytest.approx(0.1, abs=2e-3) and sr.templates == 48 and sr.inplane_steps == 12
    assert len(sr.candidates) == 2 and sr.as_dict()["best"]["score"] == pytest.approx(1.0, abs=2e-3)
    # the network's belief moves the choice: a belief that rules out azimuth 150 gives the runner-up
    pa = np.full(24, 1.0)
    pa[9:12] = 1e-6  # the 15-deg azimuth bins around 150
    probs = (pa / pa.sum(), np.full(12, 1 / 12), np.full(24, 1 / 24))
    assert search_bank(bank, q, inplane, probs, 0.1, 2, 25.0).best_cell == Viewpoint(0.0, -30.0, float(inplane[3]))


@pytest.mark.parametrize("truth", [Viewpoint(70.0, -10.0, -10.0), Viewpoint(200.0, 20.0, 0.0)])
def test_the_search_finds_the_pose_far_from_the_network_answer_with_few_renders(shipped, horse, horse_bank, truth,
                                                                                 one_torch_thread):
    """The network's answer faces the other way and it has no belief (uniform bins): the search alone finds
    the pose. (Not every pose of the horse is found so: from (200, 20, 25) the comparator prefers a pose 145 deg
    away, which the network's belief rules out in practice; accuracy is measured on the validation sets.)"""
    query = _textured_query(horse, shipped, truth)
    wrong = Viewpoint(truth.azimuth_deg + 180.0, truth.elevation_deg, truth.inplane_deg)
    r = shipped.refiner.refine_with_bank(horse, query, horse_bank, _uniform_decoded(wrong), 0, 4.0)
    e = geodesic_error_deg(viewpoint_to_rotation(r.viewpoint), viewpoint_to_rotation(truth))
    assert e < 12.0, e
    assert r.renders <= 100 and r.start.startswith("search candidate")
    assert r.search["templates"] == horse_bank.n_templates and r.search["margin"] > 0


def test_the_search_reaches_a_photo_turned_far_past_the_network_in_plane_belief(shipped, horse, horse_bank, monkeypatch,
                                                                                 one_torch_thread):
    """The network, trained on small in-plane angles, believes in-plane 0; the camera was turned 75 deg (LM-O has
    a quarter of its instances beyond 40 deg). The default window (13 turns, +-90 deg) reaches it; the earlier
    one (7 turns, +-45) cannot."""
    import dataclasses

    from pfs_cli.pose import angle_to_bin

    truth = Viewpoint(70.0, -10.0, 75.0)
    query = _textured_query(horse, shipped, truth)
    dec = _uniform_decoded(Viewpoint(70.0, -10.0, 0.0))
    pi = np.full(24, 1e-3)
    pi[[int(angle_to_bin("inplane", -7.5)[0]), int(angle_to_bin("inplane", 7.5)[0])]] = 1.0
    dec = dataclasses.replace(dec, bin_probs=(dec.bin_probs[0], dec.bin_probs[1], (pi / pi.sum())[None]))
    err = lambda r: geodesic_error_deg(viewpoint_to_rotation(r.viewpoint), viewpoint_to_rotation(truth))  # noqa: E731
    r = shipped.refiner.refine_with_bank(horse, query, horse_bank, dec, 0, 4.0)
    assert shipped.refiner.cfg.search_inplane_turns == 13 and err(r) < 12.0, err(r)
    monkeypatch.setattr(shipped.refiner, "cfg", dataclasses.replace(shipped.refiner.cfg, search_inplane_turns=7))
    assert err(shipped.refiner.refine_with_bank(horse, query, horse_bank, dec, 0, 4.0)) > 20.0


def test_the_bank_is_saved_in_the_embedding_and_used_without_rendering_again(tmp_path, shipped, horse, horse_bank,
                                                                           monkeypatch, one_torch_thread):
    emb = shipped.embed_mesh(horse)
    assert emb.templates is None  # made once the symmetry is known (templates_for)
    shipped.templates_for(emb, horse)
    assert emb.templates is not None and emb.templates.n_templates == horse_bank.n_templates
    assert emb.templates.classes is None and emb.templates.n_rendered == horse_bank.n_templates  # asymmetric
    path = save_embedding(emb, tmp_path / "horse.npz")
    back = load_embedding(path)
    np.testing.assert_array_equal(back.templates.features, emb.templates.features)
    assert back.templates.meta["scorer"] == "comparator"

    def no_rendering(*a, **k):
        raise AssertionError("the bank was rendered again")

    monkeypatch.setattr(type(shipped.refiner), "build_bank", no_rendering)
    assert shipped.templates_for(back, horse) is back.templates
    # an edited bank is refused, naming the file
    import json

    with np.load(path, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    arrays["template_features"] = arrays["template_features"].copy()
    arrays["template_features"][3] = arrays["template_features"][4]
    np.savez(tmp_path / "edited.npz", **arrays)
    with pytest.raises(EmbeddingError, match="edited or corrupt"):
        load_embedding(tmp_path / "edited.npz")
    meta = json.loads(arrays["meta"].tobytes())
    meta.pop("templates")
    arrays["meta"] = np.frombuffer(json.dumps(meta).encode(), np.uint8)
    np.savez(tmp_path / "no_meta.npz", **arrays)
    with pytest.raises(EmbeddingError, match="template bank lacks"):
        load_embedding(tmp_path / "no_meta.npz")


def test_the_bank_distance_is_the_one_nearest_the_photos_in_log_distance():
    from pfs_cli.predict.refine import RefineConfig

    cfg = RefineConfig()
    assert cfg.bank_distance(None) == cfg.distance_radii == 3.5  # no intrinsics: the embedding's own bank
    assert [cfg.bank_distance(d) for d in (1.6, 4.0, 6.0, 9.0, 12.0, 40.0)] == [3.5, 3.5, 7.0, 7.0, 14.0, 14.0]
    assert RefineConfig(bank_distances_radii=()).bank_distance(30.0) == 3.5
    with pytest.raises(ValueError, match="bank_distances_radii"):
        RefineConfig(bank_distances_radii=(0.5,))


def test_a_photo_with_intrinsics_is_searched_in_the_bank_at_its_distance(tmp_path, shipped, horse, one_torch_thread):
    """The sample photo's horse box (203 px at fx 579: 5.7 radii) takes the 7-radii bank, a quarter of that box
    (23 radii) the 14-radii one; both are made once, kept in memory beside the embedding's own 3.5-radii bank,
    which alone is saved; without intrinsics the photo is searched in the 3.5 one."""
    import json

    from PIL import Image

    from pfs_cli.camera import Intrinsics

    gt = json.loads((SAMPLES / "photos" / "horse_00.json").read_text())
    img = Image.open(SAMPLES / "photos" / "horse_00.jpg").convert("RGB")
    intr = Intrinsics(**gt["intrinsics"])
    x, y, w, h = gt["bbox"]
    emb = shipped.embed_mesh(horse, templates=True)
    own = emb.templates
    near, = shipped.predict([img], [gt["bbox"]], emb, intrinsics=[intr])
    far, = shipped.predict([img], [(x + w / 2 - w / 8, y + h / 2 - h / 8, w / 4, h / 4)], emb, intrinsics=[intr])
    plain, = shipped.predict([img], [gt["bbox"]], emb)
    assert near.refinement["search"]["distance_radii"] == 7.0
    assert far.refinement["search"]["distance_radii"] == 14.0
    assert plain.refinement["search"]["distance_radii"] == 3.5
    assert emb.templates is own and own.meta["distance_radii"] == 3.5
    assert sorted(emb.banks_by_distance) == [7.0, 14.0]
    assert all(b.meta["distance_radii"] == d for d, b in emb.banks_by_distance.items())
    assert not np.array_equal(emb.banks_by_distance[14.0].features, own.features)  # other renders
    # kept: a second photo at 7 radii renders no bank
    kept = emb.banks_by_distance[7.0]
    shipped.predict([img], [gt["bbox"]], emb, intrinsics=[intr])
    assert emb.banks_by_distance[7.0] is kept
    back = load_embedding(save_embedding(emb, tmp_path / "horse.npz"))
    assert back.templates.meta["distance_radii"] == 3.5 and back.banks_by_distance == {}
    # the photo's answer with its own bank is right (the ground truth of the sample)
    e = geodesic_error_deg(viewpoint_to_rotation(near.viewpoint), viewpoint_to_rotation(Viewpoint.from_dict(gt["viewpoint"])))
    assert e < 20.0, e
