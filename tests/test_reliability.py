"""Reliability of the commands: nothing lost, nothing executed, one clear line (exit 1) for bad input.

Each test here failed before its fix (the issue's reproduction) and checks the promised behaviour:
outputs checked before the work, never emptied or half-written by a failed run; folder runs that
write each record as it is made and resume; files never unpickled; option values checked.
"""

from __future__ import annotations

import errno
import json
import os
import shutil
import signal
import subprocess
import sys
import time

import pytest
import torch
from typer.testing import CliRunner

from cli_helpers import PFS, pfs
from conftest import SAMPLES
from pfs_cli.cli import app

runner = CliRunner()
PHOTO = SAMPLES / "photos" / "horse_00.jpg"
BOX = "206,157,153,203"
FAST = ("--no-refine", "--no-tta", "--no-overlay")


@pytest.fixture(scope="module")
def horse_npz(tmp_path_factory):
    """The sample horse's one-pass embedding: predictions without rendering the mesh again."""
    out = tmp_path_factory.mktemp("emb") / "horse.npz"
    res = runner.invoke(app, ["embed-shape", str(SAMPLES / "horse.obj"), "--out", str(out), "--no-tta"])
    assert res.exit_code == 0, res.output
    return out


def one_error_line(stderr: str) -> str:
    lines = [ln for ln in stderr.splitlines() if ln.strip()]
    assert lines and lines[-1].startswith("error: "), stderr
    assert "Traceback" not in stderr and "internal error" not in stderr, stderr
    return lines[-1]


class Evil:
    """Unpickling this creates ``marker``: proof that a loader ran code from a file."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (open, (self.marker, "w"))


# --- a failed run keeps what was there --------------------------------------------------------------
def test_failed_predict_keeps_the_existing_out(tmp_path, horse_npz):
    keep = tmp_path / "keep.json"
    keep.write_text('{"old": true}\n')
    res = pfs("predict", PHOTO, horse_npz, "--bbox", "700,500,50,50", "--out", keep, *FAST, ok=False)
    assert res.returncode == 1
    one_error_line(res.stderr)
    assert keep.read_text() == '{"old": true}\n'
    truncated = tmp_path / "trunc.jpg"
    truncated.write_bytes(PHOTO.read_bytes()[:3000])
    res = pfs("predict", truncated, horse_npz, "--out", keep, *FAST, ok=False)
    assert res.returncode == 1 and "trunc.jpg" in one_error_line(res.stderr)
    assert keep.read_text() == '{"old": true}\n'


def test_folder_run_where_every_image_fails_writes_nothing(tmp_path, horse_npz):
    folder = tmp_path / "photos"
    folder.mkdir()
    for i in range(2):
        (folder / f"bad{i}.jpg").write_bytes(PHOTO.read_bytes()[:2000])
    out = tmp_path / "poses.jsonl"
    out.write_text('{"image": "old.jpg"}\n')
    for extra in ((), ("--overwrite",)):
        res = runner.invoke(app, ["predict", str(folder), str(horse_npz), "--out", str(out), "--no-refine", "--no-tta",
                                  *extra])
        assert res.exit_code == 1, res.output
        assert out.read_text() == '{"image": "old.jpg"}\n'
    fresh = tmp_path / "fresh.jsonl"
    res = pfs("predict", folder, horse_npz, "--out", fresh, "--no-refine", "--no-tta", ok=False)
    assert res.returncode == 1 and not fresh.exists() and res.stderr.count("failed: ") == 2
    assert "Traceback" not in res.stderr


# --- unwritable outputs: found before the work, one line ---------------------------------------------
@pytest.mark.parametrize("cmd", ["predict", "embed-shape", "overlay", "render-views"])
def test_unwritable_outputs_are_one_line_before_any_work(tmp_path, monkeypatch, cmd):
    import pfs_cli.mesh
    import pfs_cli.predict.predictor

    def no_work(*a, **k):
        raise AssertionError("the work started before the output path was checked")

    # refused before loading weights or the mesh: either would be an internal error (exit 2) here
    monkeypatch.setattr(pfs_cli.predict.predictor.Predictor, "__init__", no_work)
    monkeypatch.setattr(pfs_cli.mesh, "load_mesh", no_work)
    a_file = tmp_path / "a_file"
    a_file.write_text("x")
    a_dir = tmp_path / "a_dir.json"
    a_dir.mkdir()
    outs = {"predict": [a_file / "p.json", a_dir], "embed-shape": [a_file / "e.npz"],
            "overlay": [a_file / "o.png", a_dir], "render-views": [a_file / "views", a_file]}[cmd]
    for out in outs:
        args = {"predict": ["predict", PHOTO, SAMPLES / "horse.obj", "--bbox", BOX, "--out", out, *FAST],
                "embed-shape": ["embed-shape", SAMPLES / "horse.obj", "--out", out],
                "overlay": ["overlay", PHOTO, SAMPLES / "horse.obj", "--pose", PHOTO.with_suffix(".json"), "--out", out],
                "render-views": ["render-views", SAMPLES / "horse.obj", "--out", out]}[cmd]
        res = runner.invoke(app, [str(a) for a in args])
        assert res.exit_code == 1, res.output
        assert str(out.name) in one_error_line(res.stderr)
    assert a_file.read_text() == "x" and not any(a_dir.iterdir())


def test_full_disk_is_one_line_and_the_old_file_stays(tmp_path, monkeypatch):
    import pfs_cli.io as pfs_io

    keep = tmp_path / "keep.json"
    keep.write_text('{"old": true}\n')

    def no_space(fd):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(pfs_io.os, "fsync", no_space)
    res = runner.invoke(app, ["predict", str(PHOTO), str(SAMPLES / "horse.obj"), "--bbox", BOX, "--out", str(keep),
                              *FAST])
    assert res.exit_code == 1, res.output
    assert "No space left on device" in one_error_line(res.stderr)
    assert keep.read_text() == '{"old": true}\n'
    assert [p.name for p in tmp_path.iterdir()] == ["keep.json"]  # no temporary file left behind


# --- folder runs: each record as it is made; a rerun resumes -----------------------------------------
def _folder(tmp_path, n):
    folder = tmp_path / "photos"
    folder.mkdir()
    for i in range(n):
        shutil.copy(SAMPLES / "photos" / f"horse_0{i % 4}.jpg", folder / f"p{i}.jpg")
    return folder


def test_interrupted_folder_run_keeps_its_records_and_a_rerun_skips_them(tmp_path, horse_npz):
    n = 48  # enough that the run is still going when it is interrupted, even on a loaded machine (one photo a
    # batch: 0.1-1 s each; with 16, a run beside other jobs once finished before the signal landed)
    folder = _folder(tmp_path, n)
    out = tmp_path / "poses.jsonl"
    args = [*PFS, "predict", str(folder), str(horse_npz), "--bbox", BOX, "--out", str(out),
            "--no-refine", "--no-tta", "--batch-size", "1"]
    # Ctrl-C in a shell: the child starts with SIGINT's default action, whatever this test process inherited
    # (an ignored SIGINT is inherited across exec, and Python then installs no KeyboardInterrupt handler; in the
    # full suite the run once ignored the signal and finished with 0, which a run of this module alone never did)
    parent_sigint = signal.getsignal(signal.SIGINT)
    proc = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    deadline = time.time() + 120
    while time.time() < deadline and proc.poll() is None:
        if out.exists() and out.read_text().count("\n") >= 2:
            break
        time.sleep(0.01)
    assert proc.poll() is None, "the run ended before it could be interrupted"
    proc.send_signal(signal.SIGINT)
    proc.communicate(timeout=60)
    assert proc.returncode == 130, (proc.returncode, parent_sigint)
    kept = [json.loads(x) for x in out.read_text().splitlines()]  # every line whole and valid
    assert 2 <= len(kept) < n
    # a kill mid-line leaves a partial last line: the rerun drops it and resumes
    with open(out, "a") as f:
        f.write('{"image": "half a rec')
    res = subprocess.run(args, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    assert f"{len(kept)} of {n} images already in" in res.stderr
    recs = [json.loads(x) for x in out.read_text().splitlines()]
    assert sorted(r["image"] for r in recs) == sorted(str(folder / f"p{i}.jpg") for i in range(n))
    assert recs[: len(kept)] == kept  # the earlier records untouched
    again = subprocess.run(args, capture_output=True, text=True, timeout=300)
    assert again.returncode == 0 and f"{n} of {n} images already in" in again.stderr
    assert [json.loads(x) for x in out.read_text().splitlines()] == recs


def test_resume_refuses_records_of_another_mesh(tmp_path):
    folder = _folder(tmp_path, 1)
    out = tmp_path / "poses.jsonl"
    out.write_text(json.dumps({"image": "x.jpg", "mesh_sha256": "0" * 64, "weights": {"sha256": "1" * 64}}) + "\n")
    before = out.read_text()
    res = runner.invoke(app, ["predict", str(folder), str(SAMPLES / "horse.obj"), "--bbox", BOX, "--out", str(out),
                              "--no-refine", "--no-tta"])
    assert res.exit_code == 1 and "--overwrite" in one_error_line(res.stderr)
    assert out.read_text() == before
    res = runner.invoke(app, ["predict", str(folder), str(SAMPLES / "horse.obj"), "--bbox", BOX, "--out", str(out),
                              "--no-refine", "--no-tta", "--overwrite"])
    assert res.exit_code == 0, res.output
    recs = [json.loads(x) for x in out.read_text().splitlines()]
    assert [r["image"] for r in recs] == [str(folder / "p0.jpg")]


# --- option values -------------------------------------------------------------------------------
def test_batch_size_zero_is_one_line():
    res = runner.invoke(app, ["predict", str(PHOTO), str(SAMPLES / "horse.obj"), "--batch-size", "0", *FAST])
    assert res.exit_code == 1 and "--batch-size" in one_error_line(res.stderr)


@pytest.mark.parametrize("config, expect", [([1, 2], "JSON object"), ({"steps": "many"}, "steps"),
                                             ({"bf16": "yes"}, "bf16"), ({"lr": None}, "lr")])
def test_bad_training_configs_are_one_line(tmp_path, config, expect):
    p = tmp_path / "cfg.json"
    p.write_text(json.dumps(config))
    res = runner.invoke(app, ["train", "--config", str(p)])
    assert res.exit_code == 1, res.output
    assert expect in one_error_line(res.stderr)


# --- no file is ever unpickled -------------------------------------------------------------------
def test_comparator_checkpoint_with_python_objects_is_refused(tmp_path):
    from pfs_cli.train.comparator_tune import read_checkpoint
    from pfs_cli.errors import PfsError

    marker = tmp_path / "pwned"
    ck = tmp_path / "checkpoint.pt"
    torch.save({"epoch": 0, "top": {}, "opt": Evil(marker), "log_scale": torch.zeros(()), "rng": torch.zeros(1),
                "best": None, "history": []}, ck)
    with pytest.raises(PfsError) as e:
        read_checkpoint(ck)
    assert str(ck) in str(e.value) and "weights_only=False" not in str(e.value)
    assert not marker.exists()
    # a real checkpoint's contents (tensors, numbers, strings, nested containers) load
    good = {"epoch": 1, "top": {"w": torch.ones(2)}, "opt": {"state": {}, "param_groups": [{"lr": 1e-4}]},
            "log_scale": torch.tensor(3.0), "rng": torch.get_rng_state(), "best": {"epoch": 1, "top": {}},
            "history": [{"epoch": 0, "loss": 0.5, "val": {"gt>10": None}}]}
    torch.save(good, ck)
    assert read_checkpoint(ck)["history"] == good["history"]


def test_no_loader_in_the_package_can_unpickle():
    """Every torch.load passes weights_only=True and no loader allows pickles (a guard for new load sites)."""
    import re
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    offenders = []
    for p in [*(root / "pfs_cli").rglob("*.py"), *(root / "weights_tools").rglob("*.py")]:
        for i, line in enumerate(p.read_text().splitlines(), 1):
            code = line.split("#", 1)[0]
            if re.search(r"torch\.load\(", code) and "weights_only=True" not in code:
                offenders.append(f"{p.name}:{i}")
            if re.search(r"allow_pickle\s*=\s*True|pickle\.loads?\(|np\.load\((?![^)]*allow_pickle=False)", code):
                offenders.append(f"{p.name}:{i}")
    assert not offenders, offenders


def test_cli_error_for_a_malicious_file_never_suggests_weights_only_false(tmp_path):
    marker = tmp_path / "pwned"
    evil = tmp_path / "evil.pt"
    torch.save({"x": Evil(marker)}, evil)
    res = pfs("predict", PHOTO, SAMPLES / "horse.obj", "--weights", evil, *FAST, ok=False)
    assert res.returncode == 1 and "weights_only" not in one_error_line(res.stderr)
    assert not marker.exists()


if __name__ == "__main__":
    sys.exit(pytest.main([__file__, "-q"]))
