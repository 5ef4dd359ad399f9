"""Hand-edited embedding files through the real CLI: `pfs embed-shape` once (the shipped default weights,
--no-tta: one row), then edited copies written with numpy. Every bad file is exit 1 and ONE `error:` line
naming it (never exit 2, never a pose from a meaningless feature); the good file and a file from before
the feature hash still predict; an embedding with fewer test-time rows than the passes asked for warns once."""

import hashlib
import json
import subprocess
import sys

import numpy as np
import pytest
from typer.testing import CliRunner

from conftest import SAMPLES
from pfs_cli.cli import app

PHOTO = SAMPLES / "photos" / "horse_00.jpg"
BOX = "206,157,153,203"
runner = CliRunner()
pytestmark = pytest.mark.usefixtures("one_torch_thread")


def predict(emb, *extra):
    return runner.invoke(app, ["predict", str(PHOTO), str(emb), "--bbox", BOX, "--no-refine", "--no-overlay", "--json",
                               *map(str, extra)])


@pytest.fixture(scope="module")
def good(tmp_path_factory):
    """A real embedding of the sample horse (the shipped weights, --no-tta; no template bank: its checks are
    tests/test_templates.py's)."""
    out = tmp_path_factory.mktemp("emb") / "horse.npz"
    res = subprocess.run([sys.executable, "-m", "pfs_cli", "embed-shape", str(SAMPLES / "horse.obj"), "--out", str(out),
                          "--no-tta", "--no-refine", "--json"], capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr
    return out


@pytest.fixture(scope="module")
def good_record(good):
    res = predict(good, "--no-tta")
    assert res.exit_code == 0, res.output
    return json.loads(res.stdout)


def read(path):
    with np.load(path, allow_pickle=False) as z:
        return z["feature"].copy(), json.loads(z["meta"].tobytes().decode("utf-8"))


def write(path, feature, meta, raw_meta=None):
    meta_bytes = raw_meta if raw_meta is not None else json.dumps(meta).encode("utf-8")
    arrays = {"meta": np.frombuffer(meta_bytes, np.uint8)}
    if feature is not None:
        arrays["feature"] = feature
    np.savez(path, **arrays)
    return path


def rehash(feature, meta):
    """What a careful editor (or pfs itself) would record for an edited feature."""
    meta["feature_sha256"] = hashlib.sha256(np.ascontiguousarray(feature, "<f4").tobytes()).hexdigest()
    return meta


def old(meta):
    """A file written before the feature hash was recorded."""
    meta.pop("feature_sha256")
    return meta


def _set(keys, value):
    def edit(f, m):
        d = m
        for k in keys[:-1]:
            d = d[k]
        d[keys[-1]] = value
        return f, m
    return edit


def _drop(*keys):
    def edit(f, m):
        d = m
        for k in keys[:-1]:
            d = d[k]
        del d[keys[-1]]
        return f, m
    return edit


def _nan(f, m):
    f = f.copy()
    f[7] = np.nan
    return f, old(m)


def _inf(f, m):
    f = f.copy()
    f[-1] = np.inf
    return f, old(m)


R_Y = [[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]]  # the rotation of up 'y', the horse's

# name: (edit(feature, meta) -> (feature, meta), a fragment of the one error line)
BAD = {
    # the feature
    "NaN in the feature": (_nan, "NaN or infinite"),
    "inf in the feature": (_inf, "NaN or infinite"),
    "feature scaled by 1e30": (lambda f, m: (f * np.float32(1e30), old(m)), "beyond the"),
    "feature scaled by 1e30, hash kept": (lambda f, m: (f * np.float32(1e30), m), "edited or corrupt"),
    "feature nudged, hash kept": (lambda f, m: (f * np.float32(1.001), m), "edited or corrupt"),
    "feature of zeros": (lambda f, m: (np.zeros_like(f), old(m)), "row of zeros"),
    "half-length feature": (lambda f, m: (f[: f.size // 2].copy(), old(m)), "the weights expect 79872"),
    "half-length feature, rehashed": (lambda f, m: (f[: f.size // 2].copy(), rehash(f[: f.size // 2], m)),
                                      "the weights expect 79872"),
    "feature one value short": (lambda f, m: (f[:-1].copy(), old(m)), "not a multiple of its 24 views"),
    "feature of whole numbers": (lambda f, m: (f.astype(np.int32), old(m)), "not float32"),
    "no feature array": (lambda f, m: (None, m), "no feature array"),
    "2-D feature without tta": (lambda f, m: (f[None], m), "does not fit its no test-time transforms"),
    "tta listed for one row": (lambda f, m: (f, {**m, "tta": [[0.0, False], [30.0, False]]}), "test-time transforms"),
    "tta not a pfs transform": (lambda f, m: (f[None], {**m, "tta": [[7.5, False]]}), "pfs test-time transforms"),
    "bad feature_sha256": (_set(["feature_sha256"], "xyz"), "feature_sha256 'xyz'"),
    # the meta
    "no normalisation": (_drop("normalisation"), "lacks normalisation"),
    "no mesh": (_drop("mesh"), "lacks mesh"),
    "no mesh.sha256": (_drop("mesh", "sha256"), "lacks mesh.sha256"),
    "mesh.path a number": (_set(["mesh", "path"], 5), "mesh.path"),
    "mesh.sha256 short": (_set(["mesh", "sha256"], "abc123"), "mesh.sha256 'abc123'"),
    "up q": (_set(["mesh", "up"], "q"), "mesh.up 'q'"),
    "up z, rotation of y": (_set(["mesh", "up"], "z"), "not the rotation of its up axis z"),
    "mesh.faces text": (_set(["mesh", "faces"], "many"), "mesh.faces"),
    "rotation scaled": (_set(["normalisation", "R_orig2canon"], [[2 * v for v in r] for r in R_Y]), "proper rotation"),
    "rotation a reflection": (_set(["normalisation", "R_orig2canon"], [[-1.0, 0.0, 0.0], *R_Y[1:]]), "proper rotation"),
    "rotation 2x3": (_set(["normalisation", "R_orig2canon"], R_Y[:2]), "3x3 matrix"),
    "rotation text": (_set(["normalisation", "R_orig2canon"], "identity"), "3x3 matrix"),
    "center of 2 numbers": (_set(["normalisation", "center_canon"], [0.0, 1.0]), "center_canon"),
    "center NaN": (_set(["normalisation", "center_canon"], [0.0, float("nan"), 1.0]), "center_canon"),
    "scale 0": (_set(["normalisation", "scale"], 0.0), "normalisation.scale"),
    "scale text": (_set(["normalisation", "scale"], "big"), "normalisation.scale"),
    "no weights.sha256": (_drop("weights", "sha256"), "lacks weights.sha256"),
    "weights.name a number": (_set(["weights", "name"], 3), "weights.name"),
    "other weights": (_set(["weights", "sha256"], "0" * 64), "made with weights pfs-mv-default"),
    "encoder unknown": (_set(["encoder"], "xx"), "encoder 'xx'"),
    "encoder pc": (_set(["encoder"], "pc"), "encoder pc does not match"),
    "no views": (_drop("views"), "lacks views"),
    "views size text": (_set(["views", "size_px"], "64"), "views.size_px"),
    "views size edited": (_set(["views", "size_px"], 32), "view layout"),
    "no n_points": (_drop("n_points"), "lacks n_points"),
    "wrong format": (_set(["format"], "pfs-embedding/9"), "not a pfs-embedding/1 file"),
}


@pytest.mark.parametrize("case", list(BAD))
def test_an_edited_embedding_is_one_error_line_naming_it(tmp_path, good, case):
    edit, fragment = BAD[case]
    feature, meta = edit(*read(good))
    bad = write(tmp_path / "edited.npz", feature, meta)
    res = predict(bad)
    lines = res.stderr.strip().splitlines()
    assert res.exit_code == 1 and res.stdout == "", res.output
    assert len(lines) == 1 and lines[0].startswith(f"error: {bad}: ") and fragment in lines[0], res.stderr


@pytest.mark.parametrize("raw, fragment", [(b"{not json", "not UTF-8 JSON"), (b"\xff\xfe", "not UTF-8 JSON"),
                                           (b"[1, 2]", "not a pfs-embedding/1 file")])
def test_a_meta_that_is_not_a_json_object_is_one_error_line(tmp_path, good, raw, fragment):
    feature, _ = read(good)
    bad = write(tmp_path / "edited.npz", feature, None, raw_meta=raw)
    res = predict(bad)
    lines = res.stderr.strip().splitlines()
    assert res.exit_code == 1 and len(lines) == 1 and lines[0].startswith(f"error: {bad}: ") and fragment in lines[0]


def test_a_bad_file_is_exit_1_from_the_real_process(tmp_path, good):
    feature, meta = read(good)
    bad = write(tmp_path / "scaled.npz", feature * np.float32(1e30), old(meta))
    res = subprocess.run([sys.executable, "-m", "pfs_cli", "predict", str(PHOTO), str(bad), "--bbox", BOX, "--no-refine",
                          "--no-overlay"], capture_output=True, text=True, timeout=600)
    assert res.returncode == 1 and res.stdout == "", res.stderr
    assert res.stderr.count("\n") == 1 and res.stderr.startswith(f"error: {bad}: ") and "Traceback" not in res.stderr


def test_the_written_file_records_its_feature_hash_and_predicts(good, good_record):
    feature, meta = read(good)
    assert meta["feature_sha256"] == hashlib.sha256(feature.astype("<f4").tobytes()).hexdigest()
    assert good_record["embedding"] == str(good) and good_record["up"] == "y"
    assert good_record["mesh_sha256"] == meta["mesh"]["sha256"]


def test_a_file_from_before_the_hash_still_predicts_the_same(tmp_path, good, good_record):
    feature, meta = read(good)
    legacy = write(tmp_path / "legacy.npz", feature, old(meta))
    res = predict(legacy, "--no-tta")
    assert res.exit_code == 0 and res.stderr == "", res.output
    rec = json.loads(res.stdout)
    assert rec["viewpoint"] == good_record["viewpoint"] and rec["confidence"] == good_record["confidence"]


def test_a_no_tta_embedding_with_default_tta_warns_once(good):
    res = predict(good)  # the default --tta: 8 passes asked for, the file holds 1
    assert res.exit_code == 0, res.output
    warnings = [ln for ln in res.stderr.splitlines() if ln.startswith("warning:")]
    assert len(warnings) == 1 and res.stderr.strip() == warnings[0], res.stderr
    w = warnings[0]
    assert w.startswith(f"warning: {good}: ") and "1 of the 8" in w and "--tta" in w and "--no-tta" in w
    quiet = predict(good, "--no-tta")
    assert quiet.exit_code == 0 and quiet.stderr == ""
    assert json.loads(res.stdout)["viewpoint"] == json.loads(quiet.stdout)["viewpoint"]  # the one pass it holds


def test_a_two_pass_embedding_with_eight_passes_warns_and_names_its_count(tmp_path, good):
    feature, meta = read(good)
    two = np.stack([feature, feature])  # the row of shift 30 stands in for a real one: only the warning is tested
    meta["tta"] = [[0.0, False], [30.0, False]]
    e2 = write(tmp_path / "two.npz", two, rehash(two, meta))
    res = predict(e2)
    warnings = [ln for ln in res.stderr.splitlines() if ln.startswith("warning:")]
    assert res.exit_code == 0 and len(warnings) == 1, res.output
    assert "2 of the 8" in warnings[0] and "--tta-passes 2" in warnings[0]
    quiet = predict(e2, "--tta-passes", 2)
    assert quiet.exit_code == 0 and quiet.stderr == "", quiet.output
