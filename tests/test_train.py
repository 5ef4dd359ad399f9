"""Training loop: a loss that falls, exact resume, 2-process DDP (gloo), config files, bad input."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from pfs_cli.data.cache import CacheConfig
from pfs_cli.data.cache_build import build_cache
from pfs_cli.data.corpora import Manifest, MeshEntry, write_manifest
from pfs_cli.train import TrainConfig, TrainError, train

ROOT = Path(__file__).resolve().parents[1]
TINY_CACHE = CacheConfig(view_size_px=32, view_az_step_deg=15.0, n_queries=4, query_render_px=80, n_points=256)
TINY_MODEL = {"view_feature_dim": 16, "img_feature_dim": 64, "fusion_dims": [64, 32, 32], "n_points": 128}


@pytest.fixture(scope="module")
def tiny_cache(tmp_path_factory):
    from pfs_cli.data.procedural import write_shape

    d = tmp_path_factory.mktemp("tc")
    entries = [MeshEntry(f"procedural-{s}", "procedural", f"seed {s}", str(write_shape(s, d / "shapes")), "z", "CC0",
                         "procedural", "val" if s == 4 else "train") for s in range(5)]
    man = write_manifest(Manifest("t", entries), d / "manifest.json")
    rep = build_cache([man], d / "cache", TINY_CACHE, workers=0, progress=False)
    assert rep.done == 5, rep.failed
    return d, man


def _cfg(tiny_cache, run, **kw) -> TrainConfig:
    d, man = tiny_cache
    base = dict(cache_dir=str(d / "cache"), manifests=[str(man)], run_dir=str(run), encoder="mv", resnet_width=8,
                image_size_px=64, model_overrides=TINY_MODEL, steps=8, batch_size=8, lr=1e-3, num_workers=0,
                threads=1, val_every=0, val_samples=16, log_every=2, realism_schedule=[[0.0, 0.0]], live=False,
                export=False, lr_drop_fraction=1.0)
    base.update(kw)
    return TrainConfig(**base)


def test_smoke_training_lowers_the_loss_and_exports(tiny_cache, tmp_path):
    # A fixed small training set (16 samples seen again and again, no augmentation), fp32 and a high lr: the
    # network overfits it. Measured on an AVX2-only AMD EPYC: 9.5 -> 3.6 (0.38x) in 60 steps; 0.6x leaves a
    # margin that float differences between CPUs cannot cross, and that no broken gradient clears
    # (40 bf16 steps at lr 1e-3 gave 0.76-0.80x there, which an 0.8x threshold could not tell from noise).
    cfg = _cfg(tiny_cache, tmp_path / "run", steps=60, lr=3e-3, bf16=False, export=True,
               augment={"azimuth_shift_deg": 0, "flip_prob": 0, "inplane_rot_deg": 0})
    cfg.realism_schedule = [[0.0, 0.0]]
    s = train(cfg)
    first, last = np.mean(s["losses"][:4]), np.mean(s["losses"][-4:])
    assert last < 0.6 * first, (first, last)
    run = Path(cfg.run_dir)
    assert (run / "config.json").exists() and (run / "checkpoint.pt").exists() and (run / "metrics.json").exists()
    log = [json.loads(x) for x in (run / "log.jsonl").read_text().splitlines()]
    assert log[0]["step"] == 2 and any("val" in r for r in log)
    from pfs_cli.weights import load_weights

    lw = load_weights(s["weights"].replace(".json", ".pt"))
    assert lw.manifest["provenance"]["steps"] == 60 and lw.config.encoder == "mv"


@pytest.mark.parametrize("encoder", ["pc", "none"])
def test_other_encoders_run(tiny_cache, tmp_path, encoder):
    s = train(_cfg(tiny_cache, tmp_path / encoder, encoder=encoder, steps=3, bf16=False))
    assert s["step"] == 3 and np.isfinite(s["losses"]).all()


def test_resume_continues_from_the_same_step_and_optimizer_state(tiny_cache, tmp_path):
    full = train(_cfg(tiny_cache, tmp_path / "full", steps=6, bf16=False))
    part = train(_cfg(tiny_cache, tmp_path / "part", steps=6, bf16=False, stop_at_step=3))
    assert part["step"] == 3 and part["stopped_early"]
    ck = torch.load(tmp_path / "part" / "checkpoint.pt", weights_only=True)
    assert ck["step"] == 3 and all(int(st["step"]) == 3 for st in ck["optimizer"]["state"].values())
    with pytest.raises(TrainError, match="resume"):
        train(_cfg(tiny_cache, tmp_path / "part", steps=6, bf16=False))  # refuses to overwrite a run
    rest = train(_cfg(tiny_cache, tmp_path / "part", steps=6, bf16=False), resume=True)
    assert rest["step"] == 6 and len(rest["losses"]) == 3
    np.testing.assert_allclose(part["losses"] + rest["losses"], full["losses"], rtol=1e-4)
    a = torch.load(tmp_path / "full" / "checkpoint.pt", weights_only=True)["model"]
    b = torch.load(tmp_path / "part" / "checkpoint.pt", weights_only=True)["model"]
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=1e-4, atol=1e-5)


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.slow  # about 16 s (two processes); `make test-slow` runs it (the suite stays under 10 min)
def test_two_process_ddp_matches_one_process(tiny_cache, tmp_path):
    fixed = {"azimuth_shift_deg": 0, "flip_prob": 0, "inplane_rot_deg": 0}
    kw = dict(steps=16, batch_size=16, bf16=False, log_every=4, augment=fixed)
    cfg = _cfg(tiny_cache, tmp_path / "ddp", **kw)
    one = train(_cfg(tiny_cache, tmp_path / "one", **kw))
    cfg_path = tmp_path / "ddp.json"
    cfg_path.write_text(json.dumps(cfg.to_dict()))
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(ROOT)}
    out = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2", "--master_port",
                          str(_free_port()), "-m", "pfs_cli.train", "--config", str(cfg_path)],
                         capture_output=True, text=True, timeout=240, env=env, cwd=ROOT)
    assert out.returncode == 0, out.stderr[-3000:]
    log = [json.loads(x) for x in (tmp_path / "ddp" / "log.jsonl").read_text().splitlines() if '"loss"' in x]
    ddp = np.array([r["loss"] for r in log])
    one_w = np.array([np.mean(one["losses"][i:i + 4]) for i in range(0, 16, 4)])
    assert json.loads((tmp_path / "ddp" / "config.json").read_text())["world_size"] == 2
    print("loss per 4 steps, 2 processes:", ddp.round(3), "1 process:", one_w.round(3))
    # same samples per step, same initialisation: the same curve up to BatchNorm's per-process statistics
    assert abs(ddp[0] - one_w[0]) < 0.03 * one_w[0]
    assert ddp[-1] < 0.9 * ddp[0] and one_w[-1] < 0.9 * one_w[0]  # both fall
    assert np.abs(ddp - one_w).mean() < 0.06 * one_w.mean()


def test_config_files_and_overrides(tmp_path):
    p = tmp_path / "c.toml"
    p.write_text('[train]\nencoder = "pc"\nsteps = 12\nrealism_schedule = [[0.0, 1.0]]\n')
    cfg = TrainConfig.load(p, ["batch_size=4", "lr=0.001", "run_dir=/tmp/x"])
    assert (cfg.encoder, cfg.steps, cfg.batch_size, cfg.lr, cfg.run_dir) == ("pc", 12, 4, 0.001, "/tmp/x")
    assert cfg.realism_at(5) == 1.0
    j = tmp_path / "c.json"
    j.write_text(json.dumps({"steps": 100, "lr_drop_fraction": 0.5}))
    c2 = TrainConfig.load(j)
    assert c2.lr_at(49) == pytest.approx(1e-4) and c2.lr_at(50) == pytest.approx(1e-5)
    with pytest.raises(TrainError, match="unknown"):
        TrainConfig.load(j, ["nosuch=1"])
    with pytest.raises(TrainError, match="no such config"):
        TrainConfig.load(tmp_path / "missing.json")


def test_bad_cache_is_one_clear_error(tmp_path):
    from pfs_cli.data.cache import CacheError

    with pytest.raises(CacheError, match="build the cache"):
        train(TrainConfig(cache_dir=str(tmp_path / "nothing"), manifests=["x.json"], run_dir=str(tmp_path / "r")))


def test_cache_and_run_folders_must_be_set(tmp_path):
    """They have no default (a path of one machine): an empty one is one TrainError line naming it."""
    assert TrainConfig().cache_dir == "" and TrainConfig().run_dir == ""
    with pytest.raises(TrainError, match=r"^set cache_dir .* and run_dir .*cache_dir=PATH run_dir=PATH"):
        train(TrainConfig(manifests=["x.json"]))
    with pytest.raises(TrainError, match=r"^set run_dir \(a folder") as e:
        train(TrainConfig(cache_dir=str(tmp_path), manifests=["x.json"]))
    assert "\n" not in str(e.value) and not (tmp_path / "config.json").exists()


def test_synthetic_testset_and_report(tmp_path):
    from pfs_cli.data.procedural import write_shape
    from pfs_cli.model import ModelConfig, PoseNet
    from pfs_cli.evaluate.synthetic import build_synthetic_testset, evaluate_synthetic

    entries = [MeshEntry(f"procedural-{s}", "procedural", f"seed {s}", str(write_shape(s, tmp_path / "shapes")), "z",
                         "CC0", cat, "novel") for s, cat in ((10, "a"), (11, "b"), (12, "train-only"))]
    entries[2].split = "train"
    man = write_manifest(Manifest("t", entries), tmp_path / "m.json")
    info = build_synthetic_testset([man], tmp_path / "ts", queries_per_mesh=3, image_size_px=64, view_size_px=32,
                                   workers=0, progress=False)
    assert info["n_meshes"] == 2 and info["n_samples"] == 6 and info["categories"] == {"a": 3, "b": 3}
    again = np.load(tmp_path / "ts" / "testset.npz")["images"]
    torch.manual_seed(0)
    for enc in ("mv", "pc", "none"):
        model = PoseNet(ModelConfig(encoder=enc, resnet_width=8, image_size_px=64, view_size_px=32, **TINY_MODEL))
        rep = evaluate_synthetic(model, tmp_path / "ts", out_dir=tmp_path / f"rep-{enc}")
        assert rep["overall"]["n"] == 6 and set(rep["per_category"]) == {"a", "b"}
        assert 0 <= rep["mean_over_categories"]["acc_pi6"] <= 100
        assert (tmp_path / f"rep-{enc}" / "report.md").read_text().count("|") > 10
        if enc == "mv":  # test-time augmentation: 8 shape shifts / mirrors, averaged
            rep_tta = evaluate_synthetic(model, tmp_path / "ts", tta=True)
            assert rep_tta["tta"] and not rep["tta"] and rep_tta["overall"]["n"] == 6
        else:  # the transforms act on views: ignored, and the report says so
            assert not evaluate_synthetic(model, tmp_path / "ts", tta=True, limit=2)["tta"]
    assert again.shape == (6, 64, 64, 3)
    # one record per sample: the error is the geodesic distance of its own predicted and true angles
    from pfs_cli.pose import Viewpoint, geodesic_error_deg, viewpoint_to_rotation

    rec = rep["samples"][4]
    assert len(rep["samples"]) == 6 and rec["category"] == "b" and rec["mesh"] == "procedural-11"
    assert abs(rec["err_deg"] - geodesic_error_deg(viewpoint_to_rotation(Viewpoint(*rec["pred_deg"])),
                                                   viewpoint_to_rotation(Viewpoint(*rec["true_deg"])))) < 1e-6
    # weights wanting views at an elevation the test set lacks: one clear error naming the fix
    from pfs_cli.evaluate.synthetic import SyntheticTestsetError

    az = (0.0, 60.0, 120.0, 180.0, 240.0, 300.0)
    wide = PoseNet(ModelConfig(resnet_width=8, image_size_px=64, view_size_px=32, view_azimuths_deg=az * 3,
                               view_elevations_deg=(0.0,) * 6 + (30.0,) * 6 + (60.0,) * 6, **TINY_MODEL))
    with pytest.raises(SyntheticTestsetError, match="rerender-views"):
        evaluate_synthetic(wide, tmp_path / "ts", limit=2)


@pytest.mark.slow
def test_training_with_full_augmentation_lowers_the_loss(tiny_cache, tmp_path):
    """Realism 2, shape shift, flip, in-plane rotation, jitter: the loss still falls (about 1 min)."""
    s = train(_cfg(tiny_cache, tmp_path / "full", steps=150, log_every=10, realism_schedule=[[0.0, 2.0]]))
    first, last = np.mean(s["losses"][:15]), np.mean(s["losses"][-15:])
    assert last < 0.9 * first, (first, last)


def test_match_fusion_with_the_auxiliary_view_loss_trains(tiny_cache, tmp_path):
    """fusion 'match' exposes the query-view similarities; the nearest-view loss is added and falls."""
    cfg = _cfg(tiny_cache, tmp_path / "run", fusion="match", aux_match_weight=1.0, steps=30,
               augment={"azimuth_shift_deg": 0, "flip_prob": 0, "inplane_rot_deg": 0})
    s = train(cfg)
    assert np.isfinite(s["losses"]).all() and np.mean(s["losses"][-4:]) < 0.85 * np.mean(s["losses"][:4])
    log = [json.loads(x) for x in (Path(cfg.run_dir) / "log.jsonl").read_text().splitlines()]
    aux = [r["aux_match_loss"] for r in log if "aux_match_loss" in r]
    assert len(aux) >= 10 and aux[0] > 1.5  # about log(12) = 2.48 at the start
    from pfs_cli.model import ModelConfig, PoseNet

    for fusion, has in (("match", True), ("concat", False)):
        m = PoseNet(ModelConfig(resnet_width=8, image_size_px=64, view_size_px=32, fusion=fusion, **TINY_MODEL)).eval()
        with torch.no_grad():
            out = m(torch.rand(2, 3, 64, 64), shape=torch.rand(2, 12, 3, 32, 32))
        assert ("match_logits" in out) == has and (not has or out["match_logits"].shape == (2, 12))


def test_match_stage_then_pose_stage_from_it(tiny_cache, tmp_path):
    """Stage 'match' trains only the view encoder (its loss falls, nothing else moves); a pose stage
    then starts from it, with the image encoder copied from the views and the view encoder frozen."""
    from pfs_cli.train import init_model_from

    aug = {"azimuth_shift_deg": 0, "flip_prob": 0, "inplane_rot_deg": 0}
    over = {**TINY_MODEL, "match_skip": True}
    a = _cfg(tiny_cache, tmp_path / "a", stage="match", fusion="match", model_overrides=over, steps=30,
             group_size=4, match_sigma_deg=20.0, augment=aug)
    sa = train(a)
    assert np.mean(sa["losses"][-4:]) < 0.9 * np.mean(sa["losses"][:4]), sa["losses"]
    assert sa["weights"] is None  # a match stage is an initialisation, not shipped weights
    ck = torch.load(Path(a.run_dir) / "checkpoint.pt", weights_only=True)["model"]
    torch.manual_seed(a.seed)
    from pfs_cli.model import PoseNet

    fresh = PoseNet(a.model_config(32)).state_dict()
    moved = {k for k in ck if not torch.equal(ck[k], fresh[k])}
    assert any(k.startswith("shape_encoder.") for k in moved)
    assert not any(k.startswith(("img_encoder.", "compress.", "fc_")) for k in moved), sorted(moved)[:5]

    b = _cfg(tiny_cache, tmp_path / "b", fusion="match", model_overrides=over, steps=6, group_size=4,
             aux_match_weight=1.0, init_from=str(Path(a.run_dir) / "checkpoint.pt"),
             init_image_encoder_from_views=True, freeze=["shape_encoder."], augment=aug)
    train(b)
    ckb = torch.load(Path(b.run_dir) / "checkpoint.pt", weights_only=True)["model"]
    for k in ck:
        if k.startswith("shape_encoder."):  # frozen: weights and BatchNorm statistics unchanged
            assert torch.equal(ckb[k], ck[k]), k
    log = json.loads((Path(b.run_dir) / "log.jsonl").read_text().splitlines()[0])
    assert log["init"]["copied"] > len([k for k in ck if k.startswith("shape_encoder.")])
    m = PoseNet(b.model_config(32))
    init_model_from(m, str(Path(a.run_dir) / "checkpoint.pt"), image_encoder_from_views=True)
    sd = m.state_dict()
    assert torch.equal(sd["img_encoder.conv1.weight"], ck["shape_encoder.render_encoder.conv1.weight"])
    with pytest.raises(TrainError, match="no such file"):
        init_model_from(m, str(tmp_path / "missing.pt"))
    with pytest.raises(TrainError, match="group_size"):
        train(_cfg(tiny_cache, tmp_path / "c", group_size=3))
    with pytest.raises(TrainError, match="stage 'match'"):
        train(_cfg(tiny_cache, tmp_path / "d", stage="match"))


def test_grouped_samples_share_mesh_shift_and_flip(tiny_cache):
    from pfs_cli.data.dataset import AugmentConfig, SampleDataset, cache_items
    from pfs_cli.model import ModelConfig

    d, man = tiny_cache
    mc = ModelConfig(resnet_width=8, image_size_px=64, view_size_px=32, **TINY_MODEL)
    ds = SampleDataset(cache_items(d / "cache", [man]), mc, AugmentConfig(realism=2.0), seed=3, length=64,
                       group_size=4)
    for g in range(4):
        s = [ds[4 * g + i] for i in range(4)]
        assert all(np.array_equal(s[0]["views"], x["views"]) and x["mesh_index"] == s[0]["mesh_index"] for x in s)
        assert len({x["image"].tobytes() for x in s}) == 4  # different query images
    half = SampleDataset(cache_items(d / "cache", [man]), mc, AugmentConfig(realism=2.0, compose_scale=0.5), seed=3)
    assert half[0]["image"].shape == (3, 64, 64) and np.isfinite(half[0]["image"]).all()


def test_low_resolution_crops_lose_detail_but_keep_geometry(tiny_cache):
    """lowres_prob shrinks and re-enlarges the crop: the same sample (same key, same draws before it)
    keeps its label and size, and has less fine detail; with the default 0 nothing is drawn for it."""
    from pfs_cli.data.dataset import AugmentConfig, SampleDataset, cache_items
    from pfs_cli.model import ModelConfig

    d, man = tiny_cache
    mc = ModelConfig(resnet_width=8, image_size_px=64, view_size_px=32, **TINY_MODEL)
    items = cache_items(d / "cache", [man])

    def detail(x):  # mean absolute difference of neighbouring pixels
        return float(np.abs(np.diff(x, axis=1)).mean() + np.abs(np.diff(x, axis=2)).mean())

    plain = {"realism": 2.0, "blur_prob": 0.0, "colour_jitter": 0.0, "clutter_prob": 0.0, "occluder_prob": 0.0,
             "grey_prob": 0.0, "noise_std_max": 0.0}
    sharp = SampleDataset(items, mc, AugmentConfig(**plain), seed=4, length=16)
    small = SampleDataset(items, mc, AugmentConfig(**plain, lowres_prob=1.0, lowres_side_px=(16.0, 20.0)), seed=4,
                          length=16)
    for k in range(6):
        a, b = sharp[k], small[k]
        assert b["image"].shape == a["image"].shape
        np.testing.assert_array_equal(a["angles_deg"], b["angles_deg"])
        assert detail(b["image"]) < 0.8 * detail(a["image"])
    off = SampleDataset(items, mc, AugmentConfig(**plain, lowres_prob=0.0, lowres_side_px=(16.0, 20.0)), seed=4)
    np.testing.assert_array_equal(off[2]["image"], sharp[2]["image"])


def test_wide_inplane_turns_replace_the_small_ones_at_their_rate(tiny_cache):
    """inplane_wide_prob draws the query's extra turn from +-inplane_wide_deg instead of +-inplane_rot_deg
    (hand-held photos); at 0 nothing is drawn for it, so older configurations keep their samples."""
    from pfs_cli.data.dataset import AugmentConfig, SampleDataset, cache_items
    from pfs_cli.model import ModelConfig

    d, man = tiny_cache
    mc = ModelConfig(resnet_width=8, image_size_px=64, view_size_px=32, **TINY_MODEL)
    items = cache_items(d / "cache", [man])
    plain = SampleDataset(items, mc, AugmentConfig(realism=2.0), seed=5, length=16)
    off = SampleDataset(items, mc, AugmentConfig(realism=2.0, inplane_wide_prob=0.0, inplane_wide_deg=30.0), seed=5)
    for k in (0, 3):
        np.testing.assert_array_equal(off[k]["image"], plain[k]["image"])
        np.testing.assert_array_equal(off[k]["angles_deg"], plain[k]["angles_deg"])

    def turns(prob):
        ds = SampleDataset(items, mc, AugmentConfig(realism=2.0, inplane_wide_prob=prob, inplane_wide_deg=90.0), seed=5)
        return np.array([ds.draw_params(np.random.default_rng([5, k]))["rot_deg"] for k in range(400)])

    small, half, wide = turns(0.0), turns(0.5), turns(1.0)
    assert np.abs(small).max() <= 10.0 and np.abs(wide).max() <= 90.0
    assert (np.abs(wide) > 45.0).mean() > 0.4  # uniform in +-90: half beyond 45
    assert 0.3 < (np.abs(half) > 10.0).mean() < 0.6  # about half of the draws (8/9 of them beyond 10 deg)
    for k in range(4):  # a turn of 70 deg moves the label's in-plane by 70 (by -70 when the image is mirrored)
        p = plain.draw_params(np.random.default_rng([5, k]))
        p.update(query=0, pool=0)
        a = plain.compose(dict(p), np.random.default_rng(1))
        b = plain.compose(dict(p, rot_deg=p["rot_deg"] + 70.0), np.random.default_rng(1))
        di = (b["angles_deg"][2] - a["angles_deg"][2] - (-70.0 if p["flip"] else 70.0) + 180.0) % 360.0 - 180.0
        assert abs(di) < 1e-3
        np.testing.assert_array_equal(a["angles_deg"][:2], b["angles_deg"][:2])
        assert not np.array_equal(a["image"], b["image"])


def test_the_model_declares_the_crop_framing_it_was_trained_on():
    assert TrainConfig().model_config(64).crop_context == pytest.approx(1.125)  # mean of box_scale (0.95, 1.3)
    assert TrainConfig(augment={"box_scale": [1.0, 1.0]}).model_config(64).crop_context == 1.0
    assert TrainConfig(model_overrides={"crop_context": 0.0}).model_config(64).crop_context == 0.0
    with pytest.raises(TrainError, match="crop_context"):
        TrainConfig(model_overrides={"crop_context": 0.2}).model_config(64)


def test_init_from_a_model_with_fewer_views_grows_them(tmp_path):
    """A checkpoint of the paper's 12 views initialises a model with 6 more views at elevation 60:
    old columns land in their new places, new ones start neutral, so the 12 shared views give the same
    outputs; the skip maps gain prior columns for the new views."""
    from pfs_cli.model import PAPER_VIEW_AZIMUTHS_DEG as AZ, PAPER_VIEW_ELEVATIONS_DEG as EL, PoseNet
    from pfs_cli.train import init_model_from

    over = TINY_MODEL
    old_cfg = TrainConfig(encoder="mv", fusion="match", resnet_width=8, image_size_px=64, model_overrides=over)
    torch.manual_seed(0)
    old = PoseNet(old_cfg.model_config(32)).eval()
    with torch.no_grad():  # a learned-looking first layer, not its random init only
        old.compress[0].weight.mul_(3.0)
    path = tmp_path / "checkpoint.pt"
    torch.save({"model": old.state_dict(), "config": json.dumps(old_cfg.to_dict())}, path)

    grown_over = {**over, "view_azimuths_deg": list(AZ) + [0, 60, 120, 180, 240, 300],
                  "view_elevations_deg": list(EL) + [60.0] * 6}
    new_cfg = TrainConfig(encoder="mv", fusion="match", resnet_width=8, image_size_px=64, model_overrides=grown_over)
    new = PoseNet(new_cfg.model_config(32)).eval()
    rep = init_model_from(new, str(path))
    assert rep["copied"] == rep["of"]  # every tensor came from the checkpoint, the grown ones included
    w_old, w_new = old.compress[0].weight, new.compress[0].weight
    f, img = 16, 64
    assert torch.equal(w_new[:, : 12 * f], w_old[:, : 12 * f])
    assert torch.equal(w_new[:, 18 * f: 18 * f + img], w_old[:, 12 * f: 12 * f + img])
    assert torch.equal(w_new[:, 18 * f + img: 18 * f + img + 12], w_old[:, 12 * f + img:])
    assert not w_new[:, 12 * f: 18 * f].any() and not w_new[:, -6:].any()
    # The 'views' matcher compares each view on its own: on the shared views the grown model = the old one.
    images, views = torch.rand(2, 3, 64, 64), torch.rand(2, 18, 3, 32, 32)
    with torch.no_grad():
        a, b = old(images, shape=views[:, :12]), new(images, shape=views)
    for k in ("azimuth_logits", "elevation_logits", "inplane_offsets"):
        assert torch.allclose(a[k], b[k], atol=1e-5), k

    # match skip: the old columns copied, the new ones a scaled Gaussian prior of their own views
    over_s = {**over, "match_skip": True}
    torch.manual_seed(1)
    old_s = PoseNet(TrainConfig(encoder="mv", fusion="match", resnet_width=8, model_overrides=over_s).model_config(32))
    with torch.no_grad():
        old_s.match_to_ele.weight.mul_(2.0)
    old_s_cfg = TrainConfig(encoder="mv", fusion="match", resnet_width=8, model_overrides=over_s)
    torch.save({"model": old_s.state_dict(), "config": json.dumps(old_s_cfg.to_dict())}, path)
    new_s = PoseNet(TrainConfig(encoder="mv", fusion="match", resnet_width=8,
                                model_overrides={**grown_over, "match_skip": True})
                    .model_config(32))
    prior = new_s.match_to_ele.weight.detach().clone()
    init_model_from(new_s, str(path))
    w = new_s.match_to_ele.weight.detach()
    assert torch.equal(w[:, :12], old_s.match_to_ele.weight.detach())
    assert torch.allclose(w[:, 12:], 2.0 * prior[:, 12:], rtol=1e-4)
    # elevation-60 views vote for the elevation bins near 60 deg (bin centres -82.5 ... 82.5)
    assert int(w[:, 12].argmax()) in (9, 10)


def test_extra_caches_add_other_queries_of_the_same_meshes(tiny_cache, tmp_path):
    import dataclasses

    from pfs_cli.model import ModelConfig
    from pfs_cli.train import make_datasets

    d, man = tiny_cache
    second = tmp_path / "seed1"
    rep = build_cache([man], second, dataclasses.replace(TINY_CACHE, seed=1, photo_light_prob=0.5), workers=0,
                      progress=False, splits=("train",))
    assert rep.done == 4
    mc = ModelConfig(encoder="mv", view_size_px=32, image_size_px=64, resnet_width=8, **TINY_MODEL)
    one, val1, _ = make_datasets(_cfg(tiny_cache, tmp_path / "r1"), mc)
    both, val2, _ = make_datasets(_cfg(tiny_cache, tmp_path / "r2", extra_cache_dirs=[str(second)]), mc)
    assert len(one.items) == 4 and len(both.items) == 8  # the 4 train meshes, twice
    assert {Path(it.path).parent.parent for it in both.items} == {d / "cache", second}
    with np.load(both.items[0].path) as a, np.load(both.items[4].path) as b:  # same mesh, other queries
        assert not np.array_equal(a["q_viewpoints"], b["q_viewpoints"])
    assert len(val1.items) == len(val2.items) == 1  # validation stays on cache_dir
    s = train(_cfg(tiny_cache, tmp_path / "run", extra_cache_dirs=[str(second)], steps=3, bf16=False, export=True))
    assert s["step"] == 3 and np.isfinite(s["losses"]).all()
    from pfs_cli.weights import load_weights

    prov = load_weights(s["weights"].replace(".json", ".pt")).manifest["provenance"]
    assert prov["data"]["extra_cache_dirs"] == [str(second)]

    other = tmp_path / "grid"
    build_cache([man], other, dataclasses.replace(TINY_CACHE, view_size_px=24), workers=0, progress=False,
                splits=("train",), limit=1)
    with pytest.raises(TrainError, match="view_size_px"):
        make_datasets(_cfg(tiny_cache, tmp_path / "r3", extra_cache_dirs=[str(other)]), mc)


class _Evil:
    """Unpickling this creates ``marker``: proof that a loader ran code from a file."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (open, (self.marker, "w"))


@pytest.mark.parametrize("site", ["resume", "init_from"])
def test_checkpoints_with_python_objects_are_refused(tiny_cache, tmp_path, site):
    from pfs_cli.errors import PfsError

    marker = tmp_path / "pwned"
    run = tmp_path / "run"
    run.mkdir()
    evil = run / "checkpoint.pt"
    torch.save({"config": "{}", "model": {"w": _Evil(marker)}, "optimizer": {}, "step": 1}, evil)
    with pytest.raises(PfsError) as e:
        if site == "resume":
            train(_cfg(tiny_cache, run, bf16=False), resume=True)
        else:
            train(_cfg(tiny_cache, tmp_path / "other", bf16=False, init_from=str(evil)))
    assert str(evil) in str(e.value) and "weights_only" not in str(e.value)
    assert not marker.exists()
