"""Weight files: save/load round trip, hash and architecture checks, refusals, registry, CLI."""

from __future__ import annotations

import json
import os
import pickle
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from pfs_cli import weight_files as WF
from pfs_cli import weights as W
from pfs_cli.io import file_sha256
from pfs_cli.model import ModelConfig, PoseNet
from pfs_cli.pose import CONVENTION_ID
from weights_tools.cli import app

TINY = dict(resnet_width=8, image_size_px=32, view_size_px=32, view_feature_dim=16, img_feature_dim=32,
            fusion_dims=(48, 32, 24), n_points=64)


pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture
def tiny_weights(tmp_path):
    """A random-init tiny MV model saved as tmp/tiny.pt (+ tiny.json)."""
    cfg = ModelConfig(encoder="mv", **TINY)
    path = W.make_random_weights(tmp_path / "tiny.pt", cfg, seed=3, name="tiny-test", kind="smoke")
    return path, cfg


def one_line_error(excinfo) -> str:
    msg = str(excinfo.value)
    assert "\n" not in msg and msg.strip() == msg
    return msg


def test_save_load_round_trip_identical_outputs(tmp_path):
    torch.manual_seed(0)
    cfg = ModelConfig(encoder="mv", fusion="match", **TINY)
    model = PoseNet(cfg)
    # Non-trivial BN statistics: one training-mode pass.
    images, views = torch.rand(3, 3, 32, 32), torch.rand(3, 12, 3, 32, 32)
    model.forward_full(images, views)
    model.eval()
    mp = W.save_weights(model, tmp_path / "m.pt", "round-trip", {"kind": "smoke", "seed": 0}, {"acc_pi6": 0.5})
    assert mp == tmp_path / "m.json"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m.json", "m.pt"]  # no temp files left
    loaded = W.load_weights(tmp_path / "m.pt")
    assert not loaded.model.training and loaded.config == cfg
    with torch.no_grad():
        a, b = model.forward_full(images, views), loaded.model.forward_full(images, views)
    for k in a:
        assert torch.equal(a[k], b[k]), k
    manifest = json.loads(mp.read_text())
    assert manifest["format"] == "pfs-weights" and manifest["format_version"] == W.FORMAT_VERSION
    assert manifest["sha256"] == file_sha256(tmp_path / "m.pt") and manifest["weights_file"] == "m.pt"
    assert manifest["convention_id"] == CONVENTION_ID and manifest["metrics"] == {"acc_pi6": 0.5}
    assert manifest["n_parameters"] == sum(p.numel() for p in model.parameters())
    assert loaded.id.as_dict() == {"name": "round-trip", "sha256": manifest["sha256"]}
    # The file holds tensors only and loads with weights_only=True.
    state = torch.load(tmp_path / "m.pt", weights_only=True)
    assert all(isinstance(v, torch.Tensor) for v in state.values())


def test_make_random_weights_records_provenance(tiny_weights):
    path, cfg = tiny_weights
    manifest = W.read_manifest(path)
    assert manifest["provenance"]["kind"] == "smoke" and manifest["provenance"]["seed"] == 3
    assert ModelConfig.from_dict(manifest["model_config"]) == cfg
    # Same seed -> same weights; the global RNG is left alone.
    torch.manual_seed(123)
    expected_next = torch.rand(1)
    torch.manual_seed(123)
    W.make_random_weights(path.with_name("again.pt"), cfg, seed=3)
    assert torch.equal(torch.rand(1), expected_next)
    a, b = WF.read_state_dict(path), WF.read_state_dict(path.with_name("again.pt"))
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_wrong_hash_refused(tiny_weights, tmp_path):
    path, cfg = tiny_weights
    other = W.make_random_weights(tmp_path / "other.pt", cfg, seed=4)
    shutil.copyfile(other, path)  # different bytes under the old manifest
    with pytest.raises(W.WeightsError) as e:
        W.load_weights(path)
    msg = one_line_error(e)
    assert str(path) in msg and "sha256" in msg and "does not match" in msg
    W.load_weights(path, verify_hash=False)  # the explicit escape hatch still loads


def test_wrong_architecture_refused(tiny_weights):
    path, _ = tiny_weights
    mp = W.manifest_path(path)
    manifest = json.loads(mp.read_text())
    manifest["model_config"]["view_feature_dim"] = 8  # shapes differ
    manifest["model_config"]["encoder"] = "pc"  # keys differ
    mp.write_text(json.dumps(manifest))
    with pytest.raises(W.WeightsError) as e:
        W.load_weights(path)
    msg = one_line_error(e)
    assert str(path) in msg and "missing key" in msg and "unexpected key" in msg
    assert "shape_encoder.conv1.weight" in msg and "shape_encoder.render_encoder" in msg


def test_shape_mismatch_listed(tiny_weights):
    path, _ = tiny_weights
    mp = W.manifest_path(path)
    manifest = json.loads(mp.read_text())
    manifest["model_config"]["img_feature_dim"] = 40
    mp.write_text(json.dumps(manifest))
    with pytest.raises(W.WeightsError) as e:
        W.load_weights(path)
    msg = one_line_error(e)
    assert "shape mismatch" in msg and "img_encoder.fc.weight [32, 64] vs [40, 64]" in msg


def test_missing_and_broken_manifest(tiny_weights):
    path, _ = tiny_weights
    mp = W.manifest_path(path)
    mp.write_text("{not json")
    with pytest.raises(W.WeightsError) as e:
        W.load_weights(path)
    assert "unreadable manifest" in one_line_error(e)
    mp.unlink()
    with pytest.raises(W.WeightsError) as e:
        W.load_weights(path)
    msg = one_line_error(e)
    assert "manifest tiny.json is missing" in msg and str(path) in msg


def test_not_a_weights_file_refused(tmp_path):
    text = tmp_path / "notes.pt"
    text.write_text("hello, not weights")
    with pytest.raises(W.WeightsError) as e:
        WF.read_state_dict(text)
    assert "not a torch weights file" in one_line_error(e)
    with pytest.raises(W.WeightsError) as e:
        W.load_weights(text)  # no manifest either: refused before any unpickling
    assert "manifest" in one_line_error(e)
    torch.save(torch.zeros(3), tmp_path / "tensor.pt")
    with pytest.raises(W.WeightsError, match="not a state dict"):
        WF.read_state_dict(tmp_path / "tensor.pt")
    with pytest.raises(W.WeightsError, match="no such weights file"):
        W.load_weights(tmp_path / "absent.pt")


class NotATensor:
    pass


def test_pickle_with_objects_refused(tmp_path):
    torch.save({"conv.weight": torch.zeros(1), "config": NotATensor()}, tmp_path / "evil.pt")
    with pytest.raises(W.WeightsError) as e:
        WF.read_state_dict(tmp_path / "evil.pt")
    msg = one_line_error(e)
    assert "refuses to unpickle" in msg and "NotATensor" in msg
    torch.save({"epoch": 3, "state_dict": {"a": torch.zeros(1)}}, tmp_path / "orig.pt")
    with pytest.raises(W.WeightsError) as e:
        WF.read_state_dict(tmp_path / "orig.pt")
    assert "convert-original" in one_line_error(e)


class MakesADirectory:
    """Unpickling it would run os.mkdir(path): it must never happen."""

    def __init__(self, path):
        self.path = str(path)

    def __reduce__(self):
        return (os.mkdir, (self.path,))


def test_random_bytes_and_plain_pickles_are_named_for_what_they_are(tiny_weights, tmp_path):
    """torch's weights-only loader says "Unsupported operand" alike for random bytes and for a pickle.dump
    file: the one line says which it is (random bytes are not called a pickle), with a manifest that matches
    the file (so the hash check passes and the loader is reached); nothing is ever unpickled."""
    path, _ = tiny_weights
    manifest = json.loads(W.manifest_path(path).read_text())

    def with_manifest(name, data):
        p = tmp_path / name
        p.write_bytes(data)
        W.manifest_path(p).write_text(json.dumps({**manifest, "weights_file": p.name, "sha256": file_sha256(p),
                                                  "size_bytes": len(data)}))
        return p

    rand = with_manifest("random.pt", np.random.default_rng(0).bytes(4096))
    with pytest.raises(W.WeightsError) as e:
        W.load_weights(rand)
    msg = one_line_error(e)
    assert msg.startswith(f"{rand}: not a torch weights file") and "zip archive" in msg
    assert "pickle" not in msg.lower() and "weights_only" not in msg
    r = CliRunner().invoke(app, ["verify", str(rand)])
    assert r.exit_code == 1 and r.stderr.count("\n") == 1 and "not a torch weights file" in r.stderr
    marker = tmp_path / "unpickled"
    for name, data in (("plain.pt", pickle.dumps({"conv.weight": [0.0, 1.0]})),
                       ("plain2.pt", pickle.dumps({"conv.weight": [0.0, 1.0]}, protocol=2)),
                       ("evil.pt", pickle.dumps(MakesADirectory(marker)))):
        p = with_manifest(name, data)
        with pytest.raises(W.WeightsError) as e:
            W.load_weights(p)
        msg = one_line_error(e)
        assert msg.startswith(f"{p}: a plain Python pickle") and "torch.save" in msg and "weights_only" not in msg
    # protocol 2: torch's loader stops at the global it would import, and the line names it
    p = with_manifest("evil2.pt", pickle.dumps(MakesADirectory(marker), protocol=2))
    with pytest.raises(W.WeightsError) as e:
        W.load_weights(p)
    msg = one_line_error(e)
    assert msg.startswith(f"{p}: a plain Python pickle (pickle.dump) of an object of type ") and "mkdir" in msg
    assert "weights_only" not in msg
    assert not marker.exists()


def test_registry_without_shipped_weights(tmp_path, monkeypatch):
    monkeypatch.setattr(W, "SHIPPED_WEIGHTS_DIR", tmp_path / "none-here")
    assert W.list_shipped_weights() == []
    for arg in (None, W.DEFAULT_WEIGHTS_NAME):
        with pytest.raises(W.WeightsError) as e:
            W.resolve_weights(arg)
        msg = one_line_error(e)
        assert "no trained default weights are shipped yet" in msg and "--weights" in msg
    with pytest.raises(W.WeightsError, match="not a weights file nor a shipped weights name"):
        W.resolve_weights("some-name")


def test_registry_resolves_shipped_names_and_paths(tmp_path, monkeypatch):
    shipped = tmp_path / "assets"
    cfg = ModelConfig(encoder="none", **TINY)
    W.make_random_weights(shipped / f"{W.DEFAULT_WEIGHTS_NAME}.pt", cfg, name=W.DEFAULT_WEIGHTS_NAME)
    monkeypatch.setattr(W, "SHIPPED_WEIGHTS_DIR", shipped)
    assert W.list_shipped_weights() == [W.DEFAULT_WEIGHTS_NAME]
    assert W.resolve_weights(None) == shipped / f"{W.DEFAULT_WEIGHTS_NAME}.pt"
    assert W.resolve_weights(str(shipped / f"{W.DEFAULT_WEIGHTS_NAME}.json")) == shipped / f"{W.DEFAULT_WEIGHTS_NAME}.pt"
    assert W.load_weights().id.name == W.DEFAULT_WEIGHTS_NAME


@pytest.mark.parametrize("name", W.list_shipped_weights() or [pytest.param(None, marks=pytest.mark.skip("no shipped weights yet"))])
def test_shipped_weights_hash_and_strict_load(name):
    loaded = W.load_weights(name)
    assert loaded.id.sha256 == file_sha256(loaded.path)
    assert loaded.path.stat().st_size <= 50e6  # issue 6: the package's default weights stay <= 50 MB
    assert all(p.dtype == torch.float32 for p in loaded.model.parameters())
    if name == W.DEFAULT_WEIGHTS_NAME:  # the refinement's comparator ships beside it (session 11)
        assert loaded.comparator is not None and not loaded.comparator.training
        entry = loaded.manifest["refine_comparator"]
        assert entry["sha256"] == file_sha256(loaded.path.parent / entry["file"])
        assert loaded.path.stat().st_size + entry["size_bytes"] <= 50e6


def test_fp16_storage_halves_the_file_and_loads_as_float32(tiny_weights, tmp_path):
    """`python -m weights_tools fp16`: same name and config, float16 on disk, float32 in memory, outputs
    within float16 rounding of the original's; the output may not overwrite its input."""
    path, cfg = tiny_weights
    out = tmp_path / "half" / "tiny.pt"
    res = CliRunner().invoke(app, ["fp16", str(path), "--out", str(out)])
    assert res.exit_code == 0, res.output
    half, full = W.load_weights(out), W.load_weights(path)
    m = json.loads(out.with_suffix(".json").read_text())
    assert m["storage_dtype"] == "float16" and m["name"] == "tiny-test" and half.config == cfg
    assert m["provenance"]["fp16_from_sha256"] == file_sha256(path)
    assert out.stat().st_size < 0.6 * path.stat().st_size
    assert all(v.dtype in (torch.float16, torch.int64) for v in torch.load(out, weights_only=True).values())
    assert all(p.dtype == torch.float32 for p in half.model.parameters())
    torch.manual_seed(0)
    images, views = torch.rand(2, 3, 32, 32), torch.rand(2, 12, 3, 32, 32)
    with torch.no_grad():
        a, b = full.model.forward_full(images, views), half.model.forward_full(images, views)
    assert all(torch.allclose(a[k], b[k], atol=2e-2, rtol=2e-2) for k in a)
    same = CliRunner().invoke(app, ["fp16", str(path), "--out", str(path)])
    assert same.exit_code == 1 and "other than the input" in same.output


def test_save_rejects_bad_suffix(tmp_path):
    with pytest.raises(W.WeightsError, match=r"must end in \.pt"):
        W.save_weights(PoseNet(ModelConfig(encoder="none", **TINY)), tmp_path / "m.bin", "x", {"kind": "smoke"})
    assert issubclass(W.WeightsError, ValueError)


# -- CLI ---------------------------------------------------------------------------------------

runner = CliRunner()


def test_cli_verify_and_inspect(tiny_weights):
    path, _ = tiny_weights
    r = runner.invoke(app, ["verify", str(path)])
    assert r.exit_code == 0, r.output
    assert "ok:" in r.stdout and file_sha256(path) in r.stdout
    r = runner.invoke(app, ["inspect", str(path), "--json"])
    assert r.exit_code == 0, r.output
    info = json.loads(r.stdout)
    assert info["sha256_matches_manifest"] and info["provenance"]["kind"] == "smoke"
    assert info["model_config"]["encoder"] == "mv" and info["size_bytes"] > 0
    assert info["n_parameters"] == W.read_manifest(path)["n_parameters"] > 0
    r = runner.invoke(app, ["inspect", str(path)])
    assert r.exit_code == 0 and "provenance:" in r.stdout


def test_cli_errors_exit_1_one_line(tiny_weights, tmp_path, monkeypatch):
    path, cfg = tiny_weights
    shutil.copyfile(W.make_random_weights(tmp_path / "other.pt", cfg, seed=9), path)
    r = runner.invoke(app, ["verify", str(path)])
    assert r.exit_code == 1 and r.stdout == ""
    assert r.stderr.startswith("error: ") and r.stderr.count("\n") == 1 and "sha256" in r.stderr
    assert "Traceback" not in r.output
    monkeypatch.setattr(W, "SHIPPED_WEIGHTS_DIR", tmp_path / "none-here")
    r = runner.invoke(app, ["verify"])
    assert r.exit_code == 1 and "no trained default weights are shipped yet" in r.stderr
    r = runner.invoke(app, ["inspect", str(tmp_path / "absent.pt")])
    assert r.exit_code == 1 and "no such weights file" in r.stderr


def test_cli_module_entry_point():
    repo = Path(__file__).resolve().parents[1]
    r = subprocess.run([sys.executable, "-m", "weights_tools", "--help"], capture_output=True, text=True,
                       timeout=60, cwd=repo)
    assert r.returncode == 0 and "convert-original" in r.stdout


def test_refinement_comparator_round_trip_and_refusals(tmp_path):
    """A comparator saved beside the weights is named in their manifest, loads with them (hash checked) and
    scores with its own blocks; a corrupt or missing comparator file is refused in one line."""
    from pfs_cli.model.encoders import MatchComparator

    cfg = ModelConfig(**{**TINY, "encoder": "mv", "fusion": "match", "match_skip": True,
                         "match_encoder": "effnet_lite0", "match_size_px": 64, "match_grid": 2})
    path = W.make_random_weights(tmp_path / "m.pt", cfg, seed=1, name="cmp-test", kind="smoke")
    plain = W.load_weights(path)
    assert plain.comparator is None
    net_sha = plain.manifest["sha256"]
    enc = plain.model.match_encoder
    images = torch.rand(3, 3, 32, 32)
    start = MatchComparator.from_match_encoder(enc, first_block=13).eval()
    with torch.no_grad():  # a comparator copied from the encoder scores exactly as the encoder does
        assert torch.allclose(start(enc, images), torch.nn.functional.normalize(enc(images), dim=1), atol=1e-6)
        for p in start.parameters():
            p.add_(0.05 * torch.randn_like(p))
        want = start(enc, images)
    cp = W.save_comparator(start, path, {"kind": "smoke"}, {"val_mean_top_angle": 1.0})
    assert cp == tmp_path / "m.comparator.pt"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m.comparator.pt", "m.json", "m.pt"]
    # `weights_tools inspect` shows it; `weights_tools fp16` takes it along
    from weights_tools.cli import app

    info = json.loads(CliRunner().invoke(app, ["inspect", str(path), "--json"]).stdout)["refine_comparator"]
    assert info["present"] and info["sha256_matches_manifest"] and info["first_block"] == 13
    half_dir = tmp_path / "half"
    res = CliRunner().invoke(app, ["fp16", str(path), "--out", str(half_dir / "h.pt")])
    assert res.exit_code == 0, res.output
    half = W.load_weights(half_dir / "h.pt")
    assert half.comparator is not None and half.manifest["refine_comparator"]["metrics"] == {"val_mean_top_angle": 1.0}
    with torch.no_grad():
        assert torch.allclose(half.comparator(half.model.match_encoder, images), want, atol=5e-3)
    loaded = W.load_weights(path)
    entry = loaded.manifest["refine_comparator"]
    assert loaded.manifest["sha256"] == net_sha and entry["sha256"] == file_sha256(cp)
    assert entry["first_block"] == 13 and entry["metrics"] == {"val_mean_top_angle": 1.0}
    with torch.no_grad():
        got = loaded.comparator(loaded.model.match_encoder, images)
    assert torch.allclose(got, want, atol=5e-3)  # float16 storage
    assert not torch.allclose(got, torch.nn.functional.normalize(enc(images), dim=1), atol=5e-3)
    bad = bytearray(cp.read_bytes())
    bad[len(bad) // 2] ^= 0xFF
    cp.write_bytes(bytes(bad))
    with pytest.raises(W.WeightsError) as e:
        W.load_weights(path)
    assert "m.comparator.pt" in one_line_error(e) and "sha256" in str(e.value)
    cp.unlink()
    with pytest.raises(W.WeightsError) as e:
        W.load_weights(path)
    assert "missing" in one_line_error(e)
