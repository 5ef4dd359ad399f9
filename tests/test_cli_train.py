"""The training commands end to end on a tiny procedural corpus: data -> cache -> train -> eval."""

import json

import pytest

from cli_helpers import pfs


@pytest.mark.slow  # about 60 s: the suite's longest; `make test-slow` runs it (the suite stays under 10 min)
def test_corpora_cache_train_and_synthetic_eval(tmp_path):
    pfs("data", "build-corpora", "--out", tmp_path / "data", "--corpora", "procedural", "--n-procedural", 8)
    man = tmp_path / "data" / "manifests" / "procedural.json"
    entries = json.loads(man.read_text())["entries"]
    assert len(entries) == 8 and {e["split"] for e in entries} <= {"train", "val", "novel"}
    # every split gets meshes in the tiny corpus: force a train/val/novel mix
    for i, e in enumerate(entries):
        e["split"] = ["train", "train", "train", "train", "train", "val", "novel", "novel"][i]
    man.write_text(json.dumps({**json.loads(man.read_text()), "entries": entries}))
    pfs("data", "build-cache", man, "--out", tmp_path / "cache", "--workers", 0, "--view-size", 32, "--queries", 4,
        "--splits", "train,val")
    # a second cache of other queries of the same meshes (for extra_cache_dirs), half of them lit like a photo
    pfs("data", "build-cache", man, "--out", tmp_path / "cache2", "--workers", 0, "--view-size", 32, "--queries", 4,
        "--splits", "train", "--seed", 1, "--photo-light", 0.5, "--limit", 1)
    rec = json.loads((tmp_path / "cache2" / "cache.json").read_text())["config"]
    assert rec["seed"] == 1 and rec["photo_light_prob"] == 0.5
    assert rec["view_az_step_deg"] == 15.0  # the CLI's default grid: cache.SHIPPED_VIEW_AZ_STEP_DEG, not CacheConfig's 5
    bad_light = pfs("data", "build-cache", man, "--out", tmp_path / "cache3", "--photo-light", 2, ok=False)
    assert bad_light.returncode == 1 and "photo_light_prob" in bad_light.stderr and "Traceback" not in bad_light.stderr
    cfg = {"cache_dir": str(tmp_path / "cache"), "manifests": [str(man)], "run_dir": str(tmp_path / "run"),
           "encoder": "mv", "fusion": "match", "aux_match_weight": 1.0, "resnet_width": 8, "image_size_px": 64,
           "model_overrides": {"view_feature_dim": 16, "img_feature_dim": 64, "fusion_dims": [64, 32, 32]},
           "steps": 6, "batch_size": 4, "num_workers": 0, "threads": 1, "val_every": 0, "val_samples": 8,
           "log_every": 2, "live": False, "export_name": "tiny"}
    (tmp_path / "cfg.json").write_text(json.dumps(cfg))
    res = pfs("train", "--config", tmp_path / "cfg.json", "lr=0.001")
    weights = tmp_path / "run" / "weights" / "tiny.pt"
    assert weights.exists() and "step 6" in res.stderr
    manifest = json.loads(weights.with_suffix(".json").read_text())
    assert manifest["provenance"]["kind"] == "trained" and manifest["provenance"]["steps"] == 6
    pfs("data", "build-testset", man, "--out", tmp_path / "test", "--queries-per-mesh", 2, "--workers", 0,
        "--view-size", 32, "--image-size", 64)
    true_shape = json.loads(pfs("eval", "synthetic", tmp_path / "test", "--weights", weights, "--json").stdout)
    rand_shape = json.loads(pfs("eval", "synthetic", tmp_path / "test", "--weights", weights, "--json",
                                "--random-shape").stdout)
    assert true_shape["overall"]["n"] == 4 and rand_shape["random_shape"] is True
    assert 0 <= true_shape["overall"]["acc_pi6"] <= 100
    assert json.loads((tmp_path / "test" / "testset.json").read_text())["distance_radii"] == [2.2, 5.0]
    # the same test set seen from far away (weak perspective), and a distance range that cannot be
    pfs("data", "build-testset", man, "--out", tmp_path / "far", "--queries-per-mesh", 2, "--workers", 0,
        "--view-size", 32, "--image-size", 64, "--distance", "8,20")
    far = json.loads((tmp_path / "far" / "testset.json").read_text())
    assert far["distance_radii"] == [8.0, 20.0] and far["n_samples"] == 4
    far_rep = json.loads(pfs("eval", "synthetic", tmp_path / "far", "--weights", weights, "--json", "--no-tta").stdout)
    assert far_rep["testset"]["distance_radii"] == [8.0, 20.0] and far_rep["overall"]["n"] == 4
    bad_far = pfs("data", "build-testset", man, "--out", tmp_path / "far2", "--distance", "0.5,3", ok=False)
    assert bad_far.returncode == 1 and "--distance" in bad_far.stderr and "Traceback" not in bad_far.stderr
    assert len(bad_far.stderr.strip().splitlines()) == 1
    # a bad config is one clear line
    (tmp_path / "bad.json").write_text(json.dumps({**cfg, "no_such_field": 1}))
    bad = pfs("train", "--config", tmp_path / "bad.json", ok=False)
    assert bad.returncode == 1 and "unknown training option" in bad.stderr and "Traceback" not in bad.stderr
