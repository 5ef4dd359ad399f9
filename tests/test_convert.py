"""Converting original PoseFromShape checkpoints.

A fake checkpoint is built here from the documented layout alone (docs/WEIGHTS.md; exact key names
and shapes, random tensors, ``module.`` prefixes, the {'epoch', 'state_dict',
'optimizer'} wrapper). After conversion, pfs' PoseNet must reproduce a reference
forward pass written below with torch.nn.functional on the RAW original state
dict, following the paper (eval mode), and pfs' decoding must reproduce the
original decoding formula.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from typer.testing import CliRunner

from pfs_cli.io import file_sha256
from pfs_cli.model import decode_viewpoints
from pfs_cli.weights import WeightsError, load_weights, read_manifest
from weights_tools.cli import app
from weights_tools.convert import ConvertError, convert_original, infer_original_config, read_original_checkpoint

HEADS = {"azi": 24, "ele": 12, "inp": 24}
IMAGENET_MEAN = torch.tensor([0.485, 0.456, 0.406], dtype=torch.float64).view(1, 3, 1, 1)
IMAGENET_STD = torch.tensor([0.229, 0.224, 0.225], dtype=torch.float64).view(1, 3, 1, 1)


pytestmark = pytest.mark.usefixtures("one_torch_thread")


# -- a fake original checkpoint, from the documented layout ------------------------------------

class FakeState:
    def __init__(self, seed: int):
        self.g = torch.Generator().manual_seed(seed)
        self.sd: dict[str, torch.Tensor] = {}

    def randn(self, *shape, scale=1.0):
        return torch.randn(*shape, generator=self.g) * scale

    def conv(self, key, c_out, c_in, k, scale=1.0):
        self.sd[key] = self.randn(c_out, c_in, k, k, scale=scale * math.sqrt(2.0 / (c_in * k * k)))

    def bn(self, prefix, c):
        self.sd[prefix + ".weight"] = 1.0 + self.randn(c, scale=0.1)
        self.sd[prefix + ".bias"] = self.randn(c, scale=0.1)
        self.sd[prefix + ".running_mean"] = self.randn(c, scale=0.1)
        self.sd[prefix + ".running_var"] = 0.5 + torch.rand(c, generator=self.g)
        self.sd[prefix + ".num_batches_tracked"] = torch.tensor(12345, dtype=torch.int64)

    def linear(self, prefix, d_out, d_in):
        self.sd[prefix + ".weight"] = self.randn(d_out, d_in, scale=1.0 / math.sqrt(d_in))
        self.sd[prefix + ".bias"] = self.randn(d_out, scale=0.1)

    def resnet18(self, p, width, fc_out):
        w = width
        self.conv(p + "conv1.weight", w, 3, 7)
        self.bn(p + "bn1", w)
        c_in = w
        for layer, c_out in zip((1, 2, 3, 4), (w, 2 * w, 4 * w, 8 * w)):
            for block in (0, 1):
                b = f"{p}layer{layer}.{block}."
                self.conv(b + "conv1.weight", c_out, c_in if block == 0 else c_out, 3)
                self.bn(b + "bn1", c_out)
                self.conv(b + "conv2.weight", c_out, c_out, 3, scale=0.5)
                self.bn(b + "bn2", c_out)
                if block == 0 and layer > 1:
                    self.conv(b + "downsample.0.weight", c_out, c_in, 1)
                    self.bn(b + "downsample.1", c_out)
            c_in = c_out
        self.linear(p + "fc", fc_out, 8 * w)

    def pointnet(self, p):
        for i, (c_in, c_out) in enumerate([(3, 64), (64, 128), (128, 1024)], start=1):
            self.sd[f"{p}conv{i}.weight"] = self.randn(c_out, c_in, 1, scale=math.sqrt(2.0 / c_in))
            self.sd[f"{p}conv{i}.bias"] = self.randn(c_out, scale=0.1)
            self.bn(f"{p}bn{i}", c_out)

    def fusion_and_heads(self, p, d_in):
        for idx, d_out in zip((0, 3, 6), (800, 400, 200)):
            self.linear(f"{p}compress.{idx}", d_out, d_in)
            self.bn(f"{p}compress.{idx + 1}", d_out)
            d_in = d_out
        for kind in ("cls", "reg"):
            for head, n in HEADS.items():
                self.linear(f"{p}fc_{kind}_{head}", n, 200)


def fake_original_state(shape: str, width=64, view_dim=256, img_dim=1024, prefix="module.", seed=0):
    f = FakeState(seed)
    f.resnet18(prefix + "img_encoder.", width, img_dim)
    if shape == "MultiView":
        f.resnet18(prefix + "shape_encoder.render_encoder.", width, view_dim)
        f.fusion_and_heads(prefix, 12 * view_dim + img_dim)
    else:  # PointCloud
        f.pointnet(prefix + "shape_encoder.")
        f.fusion_and_heads(prefix, 1024 + img_dim)
    return f.sd


def wrap_checkpoint(sd):
    params = [k for k in sd if not k.endswith(("running_mean", "running_var", "num_batches_tracked"))]
    optimizer = {"state": {0: {"step": torch.tensor(7.0), "exp_avg": torch.zeros(3), "exp_avg_sq": torch.zeros(3)}},
                 "param_groups": [{"lr": 1e-4, "betas": (0.9, 0.999), "eps": 1e-8, "weight_decay": 0,
                                   "amsgrad": False, "params": list(range(len(params)))}]}
    return {"epoch": 42, "state_dict": sd, "optimizer": optimizer}


# -- the reference forward pass, from the paper, on the raw state dict -------------------------

def ref_bn(sd, p, x):
    return F.batch_norm(x, sd[p + ".running_mean"], sd[p + ".running_var"], sd[p + ".weight"], sd[p + ".bias"],
                        training=False, eps=1e-5)


def ref_resnet18(sd, p, x):
    x = F.relu(ref_bn(sd, p + "bn1", F.conv2d(x, sd[p + "conv1.weight"], stride=2, padding=3)))
    x = F.max_pool2d(x, kernel_size=3, stride=2, padding=1)
    for layer in (1, 2, 3, 4):
        for block in (0, 1):
            b = f"{p}layer{layer}.{block}."
            stride = 2 if (layer > 1 and block == 0) else 1
            out = F.relu(ref_bn(sd, b + "bn1", F.conv2d(x, sd[b + "conv1.weight"], stride=stride, padding=1)))
            out = ref_bn(sd, b + "bn2", F.conv2d(out, sd[b + "conv2.weight"], padding=1))
            if b + "downsample.0.weight" in sd:
                x = ref_bn(sd, b + "downsample.1", F.conv2d(x, sd[b + "downsample.0.weight"], stride=stride))
            x = F.relu(out + x)
    return F.linear(x.mean(dim=(2, 3)), sd[p + "fc.weight"], sd[p + "fc.bias"])


def ref_pointnet(sd, p, points):
    x = F.relu(ref_bn(sd, p + "bn1", F.conv1d(points, sd[p + "conv1.weight"], sd[p + "conv1.bias"])))
    x = F.relu(ref_bn(sd, p + "bn2", F.conv1d(x, sd[p + "conv2.weight"], sd[p + "conv2.bias"])))
    x = ref_bn(sd, p + "bn3", F.conv1d(x, sd[p + "conv3.weight"], sd[p + "conv3.bias"]))
    return x.max(dim=2).values


def ref_posefromshape(sd, images01, shape, kind, prefix="module."):
    """images01: [B, 3, H, W] in [0, 1]; shape: views [B, 12, 3, S, S] in [0, 1] or points [B, 3, N]."""
    query = (images01 - IMAGENET_MEAN.to(images01)) / IMAGENET_STD.to(images01)  # ToTensor + Normalize
    img_feature = ref_resnet18(sd, prefix + "img_encoder.", query)
    if kind == "MultiView":  # ToTensor only, one shared encoder, concatenated in view order
        shape_feature = torch.cat([ref_resnet18(sd, prefix + "shape_encoder.render_encoder.", shape[:, v])
                                   for v in range(shape.shape[1])], dim=1)
    else:
        shape_feature = ref_pointnet(sd, prefix + "shape_encoder.", shape)
    x = torch.cat([shape_feature, img_feature], dim=1)  # shape FIRST
    for idx in (0, 3, 6):
        x = F.linear(x, sd[f"{prefix}compress.{idx}.weight"], sd[f"{prefix}compress.{idx}.bias"])
        x = F.relu(ref_bn(sd, f"{prefix}compress.{idx + 1}", x))
    return {f"{kind_}_{h}": F.linear(x, sd[f"{prefix}fc_{kind_}_{h}.weight"], sd[f"{prefix}fc_{kind_}_{h}.bias"])
            for kind_ in ("cls", "reg") for h in HEADS}


def ref_decode(out):
    """The original decoding: value = (bin + tanh(offset)/2 + 0.5) * 15; ele - 90, inp - 180."""
    angles = []
    for h, shift in (("azi", 0.0), ("ele", 90.0), ("inp", 180.0)):
        b = out[f"cls_{h}"].argmax(dim=1)
        off = torch.tanh(out[f"reg_{h}"].gather(1, b[:, None])[:, 0])
        angles.append(((b.double() + off / 2 + 0.5) * 15.0 - shift).numpy())
    return np.stack(angles, axis=1)


# -- tests -------------------------------------------------------------------------------------

def double_state(sd):
    return {k: (v.double() if v.is_floating_point() else v) for k, v in sd.items()}


def check_against_reference(out_path, raw_sd, kind, prefix, shape_input, images):
    loaded = load_weights(out_path)
    model = loaded.model.double()
    assert not model.training
    with torch.no_grad():
        ours = model.forward_full(images.double(), shape_input.double())
        ref = ref_posefromshape(double_state(raw_sd), images.double(), shape_input.double(), kind, prefix)
    names = {"azi": "azimuth", "ele": "elevation", "inp": "inplane"}
    for h, name in names.items():
        torch.testing.assert_close(ours[f"{name}_logits"], ref[f"cls_{h}"], rtol=1e-7, atol=1e-8)
        torch.testing.assert_close(ours[f"{name}_offsets"], ref[f"reg_{h}"], rtol=1e-7, atol=1e-8)
    # Decoding: ours (StarMap -> pfs-v1, identity) equals the original formula.
    dec = decode_viewpoints(ours, loaded.config)
    np.testing.assert_allclose(dec.angles_deg, ref_decode(ref), atol=1e-6)
    return loaded


@pytest.mark.parametrize("width,view_dim,img_dim", [(64, 256, 1024), (16, 32, 64)], ids=["F256", "small"])
def test_convert_multiview_matches_reference(tmp_path, width, view_dim, img_dim):
    sd = fake_original_state("MultiView", width, view_dim, img_dim, prefix="module.")
    ckpt = tmp_path / "ObjectNet3D.pth"
    torch.save(wrap_checkpoint(sd), ckpt)
    out = convert_original(ckpt, tmp_path / "on3d.pt")
    cfg = read_manifest(out)["model_config"]
    assert cfg["encoder"] == "mv" and cfg["resnet_width"] == width and cfg["view_feature_dim"] == view_dim
    assert cfg["img_feature_dim"] == img_dim and cfg["fusion_dims"] == [800, 400, 200]
    g = torch.Generator().manual_seed(5)
    images, views = torch.rand(2, 3, 40, 40, generator=g), torch.rand(2, 12, 3, 32, 32, generator=g)
    check_against_reference(out, sd, "MultiView", "module.", views, images)


def test_convert_pointcloud_bare_state_dict_matches_reference(tmp_path):
    sd = fake_original_state("PointCloud", prefix="", seed=1)
    ckpt = tmp_path / "ObjectNet3D_novel_pointcloud.pth"
    torch.save(sd, ckpt)  # a bare state dict, no prefix
    out = convert_original(ckpt, tmp_path / "pc.pt", name="on3d-novel-pc")
    g = torch.Generator().manual_seed(6)
    images, points = torch.rand(2, 3, 40, 40, generator=g), torch.rand(2, 3, 300, generator=g) * 2 - 1
    loaded = check_against_reference(out, sd, "PointCloud", "", points, images)
    assert loaded.config.encoder == "pc" and loaded.id.name == "on3d-novel-pc"
    prov = loaded.manifest["provenance"]
    assert "source_epoch" not in prov and "points" in prov["input_conventions"] and "views" not in prov["input_conventions"]


def test_converted_manifest_records_source_and_conventions(tmp_path):
    sd = fake_original_state("MultiView", 8, 16, 32, seed=2)
    ckpt = tmp_path / "Pascal3D.pth"
    torch.save(wrap_checkpoint(sd), ckpt)
    manifest = read_manifest(convert_original(ckpt, tmp_path / "p3d.pt"))
    prov, cfg = manifest["provenance"], manifest["model_config"]
    assert manifest["name"] == "original-Pascal3D"
    assert prov["kind"] == "converted" and prov["source_file"] == "Pascal3D.pth"
    assert prov["source_sha256"] == file_sha256(ckpt) and prov["source_epoch"] == 42
    assert {"query", "views", "angles"} <= set(prov["input_conventions"])
    assert cfg["angle_convention"] == "starmap" and cfg["view_norm"] == "none" and cfg["query_norm"] == "imagenet"
    assert cfg["image_size_px"] == 224 and cfg["view_size_px"] == 224 and cfg["view_style"] == "blender-original"
    assert cfg["view_elevations_deg"] == [0.0] * 6 + [30.0] * 6
    assert cfg["view_azimuths_deg"][:6] == [180.0, 120.0, 60.0, 0.0, 300.0, 240.0]  # Blender 0, 60, ... in pfs-v1


def test_read_original_strips_prefix_and_ignores_optimizer(tmp_path):
    sd = fake_original_state("MultiView", 8, 16, 32, prefix="module.")
    torch.save(wrap_checkpoint(sd), tmp_path / "c.pth")
    state, meta = read_original_checkpoint(tmp_path / "c.pth")
    assert meta == {"epoch": 42}
    assert set(state) == {k[len("module."):] for k in sd}
    assert infer_original_config(state).view_feature_dim == 16


def test_convert_refuses_bad_checkpoints(tmp_path):
    sd = fake_original_state("MultiView", 8, 16, 32, prefix="")
    del sd["fc_cls_ele.weight"]
    torch.save({"state_dict": sd}, tmp_path / "broken.pth")
    with pytest.raises(ConvertError) as e:
        convert_original(tmp_path / "broken.pth", tmp_path / "x.pt")
    msg = str(e.value)
    assert "\n" not in msg and "fc_cls_ele.weight" in msg and "broken.pth" in msg
    sd = fake_original_state("MultiView", 8, 16, 32, prefix="")
    sd["extra_head.weight"] = torch.zeros(3)
    torch.save({"state_dict": sd}, tmp_path / "extra.pth")
    with pytest.raises(WeightsError, match="unexpected key.*extra_head.weight"):
        convert_original(tmp_path / "extra.pth", tmp_path / "x.pt")
    torch.save({"state_dict": {"a": 1}}, tmp_path / "notensor.pth")
    with pytest.raises(ConvertError, match="not a tensor"):
        convert_original(tmp_path / "notensor.pth", tmp_path / "x.pt")
    assert not (tmp_path / "x.pt").exists()


def test_cli_convert_original(tmp_path):
    sd = fake_original_state("MultiView", 8, 16, 32, seed=3)
    ckpt = tmp_path / "ShapeNetCore.pth"
    torch.save(wrap_checkpoint(sd), ckpt)
    runner = CliRunner()
    r = runner.invoke(app, ["convert-original", str(ckpt), "--out", str(tmp_path / "snc.pt")])
    assert r.exit_code == 0, r.output
    assert "encoder=mv" in r.stdout and "view_feature_dim=16" in r.stdout
    r = runner.invoke(app, ["verify", str(tmp_path / "snc.pt")])
    assert r.exit_code == 0, r.output
    r = runner.invoke(app, ["inspect", str(tmp_path / "snc.pt"), "--json"])
    assert r.exit_code == 0 and json.loads(r.stdout)["provenance"]["source_file"] == "ShapeNetCore.pth"
    (tmp_path / "junk.pth").write_text("junk")
    r = runner.invoke(app, ["convert-original", str(tmp_path / "junk.pth"), "--out", str(tmp_path / "j.pt")])
    assert r.exit_code == 1 and r.stderr.startswith("error: ") and r.stderr.count("\n") == 1
    assert "Traceback" not in r.output
