"""`pfs eval bop` from the command line, on a tiny BOP dataset made here (random-init weights:
the numbers mean nothing; the plumbing, the summary's keys, the report files and errors do)."""

import json
import subprocess
import sys

import pytest

from bop_fixture import make_tiny_bop
from cli_helpers import calibrated_copy

PFS = [sys.executable, "-m", "pfs_cli"]


@pytest.fixture(scope="module")
def weights(tmp_path_factory):
    from pfs_cli.model import ModelConfig
    from pfs_cli.weights import make_random_weights

    d = tmp_path_factory.mktemp("w")
    small = dict(resnet_width=8, image_size_px=64, view_size_px=32)
    # the evaluated weights carry a (stand-in) confidence calibration: the summary's confidence fields are numbers
    return (calibrated_copy(d / "cal", make_random_weights(d / "mv.pt", ModelConfig(**small), seed=1)),
            make_random_weights(d / "none.pt", ModelConfig(encoder="none", **small), seed=2))


def test_eval_bop_prints_the_documented_summary_and_writes_the_report(tmp_path, weights):
    bop = make_tiny_bop(tmp_path / "bop")
    res = subprocess.run([*PFS, "eval", "bop", str(bop.root), "--weights", str(weights[0]), "--baseline-weights",
                          str(weights[1]), "--random-shape", "--out", str(tmp_path / "rep"), "--json"],
                         capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr
    s = json.loads(res.stdout)
    for key in ("n_instances", "acc_pi6", "median_err_deg", "add_01d", "per_object"):
        assert key in s
    assert s["n_instances"] == sum(bop.n_visible.values())
    for per in s["per_object"].values():
        assert {"acc_pi6", "median_err_deg", "add_01d"} <= set(per)
    # --baseline-weights and --random-shape add exactly these two (the dataset has 2 models: none skipped),
    # scored on the same instances, each with its own predictor's weights
    from pfs_cli.io import file_sha256

    assert set(s["baselines"]) == {"baseline", "random_shape"} and s["notes"] == []
    assert s["weights"]["sha256"] == file_sha256(weights[0])
    assert s["baselines"]["baseline"]["weights"]["sha256"] == file_sha256(weights[1])
    assert s["baselines"]["random_shape"]["weights"] == s["weights"]
    for base in s["baselines"].values():
        assert base["n_instances"] == s["n_instances"] and {"acc_pi6", "median_err_deg", "add_01d", "per_object"} <= set(base)
    for f in ("report.json", "report.md", "accuracy_curve.png", "per_object.png", "contact_sheet.png",
              "reliability.png", "coverage.png"):
        assert (tmp_path / "rep" / f).is_file()
    # confidence.overall of every instance, summarised; the baseline's weights have no calibration
    assert s["confidence_n"] == s["n_instances"] and 0.0 <= s["ece"] <= 1.0
    assert s["confidence_auroc"] is None or 0.0 <= s["confidence_auroc"] <= 1.0
    assert set(s["acc_pi6_at_coverage"]) == {"50", "80"} and len(s["reliability"]) == 10
    assert sum(b["n"] for b in s["reliability"]) == s["n_instances"]
    assert s["baselines"]["baseline"]["confidence_n"] == 0
    assert "## Confidence" in (tmp_path / "rep" / "report.md").read_text()


def test_eval_bop_bad_folder_is_one_line(tmp_path, weights):
    (tmp_path / "empty").mkdir()
    res = subprocess.run([*PFS, "eval", "bop", str(tmp_path / "empty"), "--weights", str(weights[0])],
                         capture_output=True, text=True, timeout=300)
    lines = [ln for ln in res.stderr.splitlines() if not ln.startswith("warning:")]
    assert res.returncode == 1 and len(lines) == 1 and lines[0].startswith("error: ") and "Traceback" not in res.stderr
