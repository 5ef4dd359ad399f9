"""The Python API: `from pfs_cli import PoseEstimator` gives the records the CLI writes."""

from __future__ import annotations

import json
import sys

import numpy as np
from PIL import Image
from typer.testing import CliRunner

from conftest import SAMPLES
from pfs_cli.cli import app
from pfs_cli.pose import Viewpoint, geodesic_error_deg, viewpoint_to_rotation

PHOTO = SAMPLES / "photos" / "horse_00.jpg"
BOX = (206, 157, 153, 203)


def _without_timing(rec: dict) -> dict:
    return {k: v for k, v in rec.items() if k not in ("timing_ms", "overlay")}


def test_import_is_light_and_the_estimator_is_lazy():
    import subprocess

    code = ("import sys, pfs_cli; assert not {'torch', 'trimesh', 'pyrender'} & set(sys.modules); "
            "assert pfs_cli.PoseEstimator.__name__ == 'PoseEstimator'")
    subprocess.run([sys.executable, "-c", code], check=True)


def test_estimate_gives_the_cli_record_and_a_pose_near_the_truth(tmp_path):
    from pfs_cli import PoseEstimator

    est = PoseEstimator(tta=False, refine=False)
    shape = est.shape(SAMPLES / "horse.obj")
    rec = est.estimate(PHOTO, shape, bbox=BOX, overlay=tmp_path)
    assert (tmp_path / "horse_00_overlay.png").is_file() and rec["overlay"] == str(tmp_path / "horse_00_overlay.png")
    # the CLI builds on the same class: the same record, field for field (timing aside)
    out = tmp_path / "cli.json"
    res = CliRunner().invoke(app, ["predict", str(PHOTO), str(SAMPLES / "horse.obj"), "--bbox", ",".join(map(str, BOX)),
                                   "--no-tta", "--no-refine", "--no-overlay", "--out", str(out)])
    assert res.exit_code == 0, res.output
    assert _without_timing(json.loads(out.read_text())) == _without_timing(rec)
    truth = json.loads(PHOTO.with_suffix(".json").read_text())["viewpoint"]
    err = geodesic_error_deg(viewpoint_to_rotation(Viewpoint.from_dict(rec["viewpoint"])),
                                viewpoint_to_rotation(Viewpoint.from_dict(truth)))
    assert err < 30.0, (rec["viewpoint"], truth)
    # a PIL image and a reused shape give the same answer; no box and detection off means the whole image
    again = est.estimate(Image.open(PHOTO), shape, bbox=BOX)
    np.testing.assert_allclose(again["R_obj2cam"], rec["R_obj2cam"], atol=1e-9)
    est.detect = "off"  # (with it on, the default, the object is found: tests/test_localise.py)
    whole = est.estimate(PHOTO, shape)
    assert whole["bbox_source"] == "full-image" and whole["bbox"] == [0.0, 0.0, 640.0, 480.0]
