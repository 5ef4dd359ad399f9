"""`pfs train-comparator` end to end on a tiny procedural corpus: tuples -> fine-tuning -> a weight set that
`load_weights` and the refinement use; resuming; one-line refusals."""

import json

import numpy as np
import pytest
from cli_helpers import pfs

from pfs_cli.pose import geodesic_error_deg
from pfs_cli.train.comparator import (PERTURBATIONS_DEG, RENDERS_PER_TUPLE, ComparatorConfig, make_tuples,
                                     tuple_rotations)


@pytest.fixture(scope="module")
def tiny_cache(tmp_path_factory):
    d = tmp_path_factory.mktemp("cmp")
    pfs("data", "build-corpora", "--out", d / "data", "--corpora", "procedural", "--n-procedural", 8)
    man = d / "data" / "manifests" / "procedural.json"
    m = json.loads(man.read_text())
    for i, e in enumerate(m["entries"]):  # both splits the comparator needs, whatever the corpus drew
        e["split"] = "val" if i >= 6 else "train"
    man.write_text(json.dumps(m))
    pfs("data", "build-cache", man, "--out", d / "cache", "--workers", 0, "--view-size", 32, "--queries", 3,
        "--splits", "train,val")
    return d, man


def test_tuple_rotations_are_the_stated_turns():
    rng = np.random.default_rng(0)
    R = np.eye(3)
    F = np.diag([-1.0, 1.0, -1.0])
    rots, angs = tuple_rotations(R, F, rng)
    assert len(rots) == len(angs) == RENDERS_PER_TUPLE == 19
    assert angs[0] == 0 and sorted(set(angs[1:-2])) == list(PERTURBATIONS_DEG) and angs[-2:] == [180.0, 180.0]
    for Rk, a in zip(rots[1:-2], angs[1:-2]):
        assert geodesic_error_deg(Rk, R) == pytest.approx(a, abs=1e-6)
    assert geodesic_error_deg(rots[-1], F) == pytest.approx(10.0, abs=1e-6)


def test_tuples_do_not_depend_on_the_chunking(tiny_cache, tmp_path):
    d, man = tiny_cache
    base = dict(weights="pfs-mv-default", cache_dir=str(d / "cache"), manifests=(str(man),), tuples=4,
                val_tuples=1, workers=0)
    a = make_tuples(ComparatorConfig(**base, run_dir=str(tmp_path / "a"), chunk_size=4), log=lambda m: None)
    b = make_tuples(ComparatorConfig(**base, run_dir=str(tmp_path / "b"), chunk_size=3), log=lambda m: None)
    assert [s for s, _ in a] == ["train", "val"] and [s for s, _ in b] == ["train", "train", "val"]

    def cat(files, split, key):
        return np.concatenate([np.load(p)[key] for s, p in files if s == split])

    for key in ("qimg", "rimg", "ang", "keys"):
        assert np.array_equal(cat(a, "train", key), cat(b, "train", key)), key
    rimg = cat(a, "train", "rimg")
    assert rimg.shape == (4, 19, 112, 112) and rimg.dtype == np.uint8
    assert rimg[:, 0].std() > 5  # real renders of the mesh, not blank images
    # the truth and a 30-deg turn differ; the truth and a 1.25-deg turn differ less
    near = np.abs(rimg[:, 0].astype(int) - rimg[:, 1]).mean()
    far = np.abs(rimg[:, 0].astype(int) - rimg[:, 15]).mean()
    assert 0 < near < far


def test_train_comparator_writes_a_weight_set_and_resumes(tiny_cache, tmp_path):
    d, man = tiny_cache
    run = tmp_path / "run"
    args = ["train-comparator", "--cache-dir", d / "cache", "--manifest", man, "--run-dir", run, "--tuples", 6,
            "--val-tuples", 3, "--epochs", 2, "--workers", 0, "--threads", 1]
    res = pfs(*args)
    assert "epoch 1" in res.stderr and "comparator" in res.stderr
    weights = run / "weights" / "pfs-mv-default.pt"
    manifest = json.loads(weights.with_suffix(".json").read_text())
    entry = manifest["refine_comparator"]
    assert entry["provenance"]["trainer"] == "pfs train-comparator" and entry["first_block"] == 12
    assert entry["provenance"]["config"]["tuples"] == 6
    assert set(entry["metrics"]["validation_tuples"]) == {"start", "trained"}
    assert "confidence" not in manifest  # the start weights' calibration was fitted to their comparator's scores
    log = [json.loads(line) for line in (run / "log.jsonl").read_text().splitlines()]
    assert [r["epoch"] for r in log] == [0, 1] and all(np.isfinite(r["loss"]) for r in log)

    from pfs_cli.weights import load_weights

    lw = load_weights(weights)
    assert lw.comparator is not None and lw.comparator.first_block == 12
    # the copies were trained: they differ from the network's own blocks
    own = load_weights("pfs-mv-default").comparator
    diff = max(float((a.float() - b.float()).abs().max())
               for a, b in zip(lw.comparator.state_dict().values(), own.state_dict().values()))
    assert diff > 0

    # run again with the same options: every chunk and epoch is done, the same comparator comes out
    sha = entry["sha256"]
    again = pfs(*args)
    assert "already written" in again.stderr and "resumed after epoch 1" in again.stderr
    assert json.loads(weights.with_suffix(".json").read_text())["refine_comparator"]["sha256"] == sha

    # other options in the same run folder: one line, exit 1
    other = pfs(*args[:-4], "--epochs", 3, "--workers", 0, "--threads", 1, ok=False)
    assert other.returncode == 1 and "another config" in other.stderr and "epochs" in other.stderr
    assert len(other.stderr.strip().splitlines()) == 1


def test_train_comparator_refuses_bad_setups(tiny_cache, tmp_path):
    from pfs_cli.weights import make_random_weights

    d, man = tiny_cache
    no_match = make_random_weights(tmp_path / "resnet.pt")  # the default ModelConfig: no EfficientNet match trunk
    cases = [
        (["--cache-dir", tmp_path / "nope", "--manifest", man], "not a sample cache"),
        (["--cache-dir", d / "cache", "--manifest", tmp_path / "none.json"], "no such corpus manifest"),
        (["--cache-dir", d / "cache", "--manifest", man, "--weights", no_match], "needs no comparator"),
        (["--cache-dir", d / "cache", "--manifest", man, "--first-block", 15], "first_block"),
    ]
    for extra, msg in cases:
        res = pfs("train-comparator", "--run-dir", tmp_path / "run", "--workers", 0, *extra, ok=False)
        assert res.returncode == 1, res.stderr
        assert msg in res.stderr and "Traceback" not in res.stderr and len(res.stderr.strip().splitlines()) == 1
