"""confidence.overall: the metrics, the logistic fit, the calibration file (shipped beside weights, hash-checked),
and what a folder run with --min-confidence writes."""

import json
import subprocess
import sys

import jsonschema
import numpy as np
import pytest

from cli_helpers import calibrated_copy
from conftest import ROOT, SAMPLES
from pfs_cli.evaluate.confidence import accuracy_at_coverage, auroc, confidence_metrics, reliability_bins
from pfs_cli.predict.confidence import (NETWORK_FEATURES, REFINED_FEATURES, Calibration, LogisticModel,
                                        answer_features, fit_logistic)

SCHEMA = json.loads((ROOT / "docs" / "pose.schema.json").read_text())


def test_auroc_is_the_pairwise_ordering_probability():
    rng = np.random.default_rng(0)
    s = np.round(rng.random(60), 1)  # ties on purpose
    h = rng.random(60) < 0.5
    pos, neg = s[h], s[~h]
    brute = np.mean([(p > q) + 0.5 * (p == q) for p in pos for q in neg])
    assert auroc(s, h) == pytest.approx(brute, abs=1e-12)
    assert auroc([0.9, 0.8, 0.2, 0.1], [1, 1, 0, 0]) == 1.0
    assert auroc([0.1, 0.2, 0.8, 0.9], [1, 1, 0, 0]) == 0.0
    assert auroc([0.5, 0.5], [1, 0]) == 0.5
    assert auroc([0.3, 0.4], [1, 1]) is None


def test_ece_coverage_and_bins_on_a_known_case():
    # 10 answers at confidence 0.95 of which 5 right, 10 at 0.15 of which 1 right
    conf = [0.95] * 10 + [0.15] * 10
    err = [10.0] * 5 + [90.0] * 5 + [10.0] + [90.0] * 9
    m = confidence_metrics(conf, err)
    assert m["ece"] == pytest.approx(0.5 * 0.45 + 0.5 * 0.05)
    assert m["acc_pi6_at_coverage"]["50"] == pytest.approx(50.0)
    assert m["confidence_n"] == 20 and m["mean_confidence"] == pytest.approx(0.55)
    bins = reliability_bins(conf, np.array(err) < 30)
    assert [b["n"] for b in bins] == [0, 10, 0, 0, 0, 0, 0, 0, 0, 10]
    assert bins[9]["accuracy"] == pytest.approx(0.5) and bins[1]["accuracy"] == pytest.approx(0.1)
    assert accuracy_at_coverage([0.9, 0.1, 0.5], [1, 0, 1], 66) == 100.0
    empty = confidence_metrics([None, None], [1.0, 2.0])
    assert empty["confidence_n"] == 0 and empty["confidence_auroc"] is None


def test_logistic_fit_recovers_a_known_model_and_is_calibrated():
    rng = np.random.default_rng(1)
    X = rng.normal(size=(4000, 2)) * [2.0, 0.5] + [1.0, -3.0]
    z = 0.3 + 1.5 * (X[:, 0] - 1.0) - 2.0 * (X[:, 1] + 3.0)
    y = rng.random(4000) < 1 / (1 + np.exp(-z))
    m = fit_logistic(X, y, ("margin", "score"), l2=0.0)
    # back to raw-unit coefficients
    assert m.coef / m.scale == pytest.approx([1.5, -2.0], rel=0.1)
    p = np.array([m.probability({"margin": a, "score": b}) for a, b in X])
    assert abs(p.mean() - y.mean()) < 0.01
    assert confidence_metrics(p, np.where(y, 0.0, 90.0))["ece"] < 0.03


def test_features_of_refined_and_network_answers():
    conf = {"azimuth": 0.5, "elevation": 0.8, "inplane": 0.9}
    f = answer_features(conf, None, None)
    assert set(f) == set(NETWORK_FEATURES)
    assert f["log_bin_prob"] == pytest.approx(np.log(0.36)) and f["min_bin_prob"] == 0.5
    ref = {"score": 0.6, "network_score": 0.4, "log_prior": -3.0, "search": {"margin": 0.05}}
    g = answer_features(conf, ref, 12.0)
    assert set(g) == set(REFINED_FEATURES)
    assert g["margin"] == 0.05 and g["score_gain"] == pytest.approx(0.2) and g["moved_deg"] == 12.0
    model = LogisticModel(("margin",), np.zeros(1), np.ones(1), np.array([10.0]), 0.0)
    cal = Calibration(model, None, {})
    assert cal.overall(g) == pytest.approx(1 / (1 + np.exp(-0.5)), abs=1e-4)
    assert cal.overall(f) is None  # no network model


def _calibrated_copy(tmp_path, weights_path):
    return calibrated_copy(tmp_path / "wc", weights_path)


def test_a_calibration_round_trips_and_a_bad_one_is_one_line(tmp_path, weights):
    from pfs_cli.weights import WeightsError, calibration_path, load_weights

    p = _calibrated_copy(tmp_path, weights["a"])
    lw = load_weights(p)
    assert lw.calibration is not None and lw.calibration.network.features == NETWORK_FEATURES
    cp = calibration_path(p)
    d = json.loads(cp.read_text())
    d["models"]["network"]["coef"][0] = 5.0  # edited: the hash no longer matches
    cp.write_text(json.dumps(d))
    with pytest.raises(WeightsError, match="sha256 does not match") as e:
        load_weights(p)
    assert "\n" not in str(e.value)
    cp.unlink()
    with pytest.raises(WeightsError, match="calibration named in .* is missing"):
        load_weights(p)
    with pytest.raises(ValueError, match="scale"):
        Calibration.from_dict({"format": "pfs-confidence", "format_version": 1, "models": {"network": {
            "features": ["margin"], "mean": [0], "scale": [0], "coef": [1], "intercept": 0}}}, "x")


@pytest.fixture(scope="module")
def weights(tmp_path_factory):
    from pfs_cli.model import ModelConfig
    from pfs_cli.weights import make_random_weights

    d = tmp_path_factory.mktemp("w")
    cfg = ModelConfig(resnet_width=8, image_size_px=64, view_size_px=32)
    return {"a": make_random_weights(d / "a.pt", cfg, seed=1, name="test-a")}


def test_folder_run_flags_and_lists_the_low_confidence_answers(tmp_path, weights, horse_path):
    """--min-confidence: each record's low_confidence is overall < X, the list file holds exactly those, and the
    end of the run says how many; the overall is the calibration's probability of the record's own numbers."""
    import shutil

    from pfs_cli.weights import load_weights

    p = _calibrated_copy(tmp_path, weights["a"])
    d = tmp_path / "photos"
    d.mkdir()
    for i in range(4):
        shutil.copy(SAMPLES / "photos" / f"horse_{i:02d}.jpg", d)
    out = tmp_path / "poses.jsonl"
    recs = None
    for threshold in ("0.5", "1"):
        res = subprocess.run([sys.executable, "-m", "pfs_cli", "predict", str(d), str(horse_path), "--weights", str(p),
                              "--out", str(out), "--overwrite", "--no-tta", "--no-refine", "--no-overlay", "--min-confidence", threshold],
                             capture_output=True, text=True, timeout=600)
        assert res.returncode == 0, res.stderr
        recs = [json.loads(line) for line in out.read_text().splitlines()]
        listed = (tmp_path / "poses.jsonl.low_confidence.txt").read_text().splitlines()
        low = [r for r in recs if r["low_confidence"]]
        assert [r["low_confidence"] for r in recs] == [r["confidence"]["overall"] < float(threshold) for r in recs]
        assert [line.split("\t")[0] for line in listed[1:]] == [r["image"] for r in low]
        assert f"{len(low)} of 4 answers have confidence below {float(threshold):g}" in res.stderr
    assert all(r["low_confidence"] for r in recs)  # threshold 1: every answer is below
    cal = load_weights(p).calibration
    for r in recs:
        jsonschema.validate(r, SCHEMA)
        f = answer_features(r["confidence"], None, None)
        assert r["confidence"]["overall"] == pytest.approx(cal.network.probability(f), abs=2e-4)


def test_fp16_copy_keeps_the_calibration(tmp_path, weights):
    """`python -m weights_tools fp16` re-saves the same network: its calibration goes along, hash-checked."""
    from typer.testing import CliRunner

    from pfs_cli.weights import load_weights
    from weights_tools.cli import app

    p = _calibrated_copy(tmp_path, weights["a"])
    out = tmp_path / "half" / "a16.pt"
    out.parent.mkdir()
    res = CliRunner().invoke(app, ["fp16", str(p), "--out", str(out)])
    assert res.exit_code == 0, res.output
    assert load_weights(out).calibration.as_dict()["models"] == load_weights(p).calibration.as_dict()["models"]


def test_an_answer_in_a_found_box_weighs_the_localisation_in():
    """The detected model: the refined answer's own confidence (a logit) and the localiser's score and margin
    (capped; None = no other place); a network-only answer, a missing model or a missing overall are unchanged."""
    import math
    from types import SimpleNamespace

    from pfs_cli.predict.confidence import DETECTED_FEATURES, LOC_MARGIN_CAP, detected_features
    from pfs_cli.predict.localise import localise_confidence

    f = detected_features(0.8, 0.55, None)
    assert f["answer_logit"] == pytest.approx(math.log(4.0)) and f["loc_score"] == 0.55 and f["loc_margin"] == LOC_MARGIN_CAP
    assert detected_features(0.8, 0.55, 0.5)["loc_margin"] == LOC_MARGIN_CAP and detected_features(1.0, 0.5, 0.01)["loc_margin"] == 0.01
    assert math.isfinite(detected_features(1.0, 0.5, 0.01)["answer_logit"])  # (clipped, not infinite)
    det = LogisticModel(DETECTED_FEATURES, np.zeros(3), np.ones(3), np.array([1.0, 0.0, 10.0]), -1.0)
    cal = Calibration(None, None, {}, det)
    refined = {"margin": 0.1}  # (refined features: the record of a refined answer)
    p = cal.localised(0.8, refined, 0.55, 0.02)
    assert p == pytest.approx(1 / (1 + math.exp(-(math.log(4.0) + 10 * 0.02 - 1.0))), abs=1e-4)
    assert cal.localised(0.8, refined, 0.55, 0.15) > p  # a clearer winner, more trust
    assert cal.localised(0.8, {"log_bin_prob": -2.0}, 0.55, 0.02) == 0.8  # the network alone: no model for it
    det_net = LogisticModel(DETECTED_FEATURES, np.zeros(3), np.ones(3), np.array([1.0, 0.0, 0.0]), -2.0)
    both = Calibration(None, None, {}, det, det_net)
    assert both.localised(0.8, {"log_bin_prob": -2.0}, 0.55, 0.02) == pytest.approx(
        1 / (1 + math.exp(-(math.log(4.0) - 2.0))), abs=1e-4)  # the network's answer: its own detected model
    assert both.localised(0.8, refined, 0.55, 0.02) == p
    assert cal.localised(None, refined, 0.55, 0.02) is None
    assert Calibration(None, None, {}).localised(0.8, refined, 0.55, 0.02) == 0.8  # no detected model
    est = SimpleNamespace(confidence={"azimuth": 0.5, "overall": 0.8}, confidence_features=refined)
    localise_confidence(est, SimpleNamespace(score=0.55, margin=0.02), cal)
    assert est.confidence == {"azimuth": 0.5, "overall": p}
    localise_confidence(est, None, cal)  # a given box: nothing to weigh
    assert est.confidence["overall"] == p
    net = LogisticModel(NETWORK_FEATURES, np.zeros(2), np.ones(2), np.zeros(2), 0.0)
    d = Calibration(None, net, {}, det, det_net).as_dict()
    back = Calibration.from_dict(d, "x")
    assert back.detected.features == DETECTED_FEATURES and back.detected_network.intercept == -2.0
    d["models"]["detected"]["features"] = ["margin", "score", "loc_score"]
    with pytest.raises(ValueError, match="detected.*must be"):
        Calibration.from_dict(d, "x")


def test_the_shipped_calibration_has_a_detected_model_fitted_on_validation_reports():
    from pfs_cli.predict.confidence import DETECTED_FEATURES
    from pfs_cli.weights import calibration_path, read_manifest, resolve_weights

    w = resolve_weights(None)
    cal = Calibration.read(calibration_path(w))
    for key in ("detected", "detected_network"):  # refined answers and the network's own
        model = getattr(cal, key)
        assert model is not None and model.features == DETECTED_FEATURES
        assert model.coef[0] > 0 and model.coef[2] > 0  # trusts the answer, and a clear winner more
        assert sorted(cal.provenance[key]["datasets"]) == ["findset-val", "findset-val-hh"]  # validation only
        assert read_manifest(w)["confidence"]["metrics"][f"{key}_validation"]["records"] > 0
