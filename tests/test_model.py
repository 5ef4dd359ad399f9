"""Network shapes, decoding round trips, the loss, bf16 autocast, and the StarMap convention."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from pfs_cli.model import (
    PAPER_VIEW_AZIMUTHS_DEG,
    PAPER_VIEW_ELEVATIONS_DEG,
    ModelConfig,
    PoseNet,
    ResNet18,
    autocast_context,
    blender_view_to_pfs_deg,
    decode_viewpoints,
    pose_loss,
    starmap_to_pfs_deg,
    targets_from_angles,
)
from pfs_cli.pose import (ANGLE_NAMES, Viewpoint, angle_to_bin, camera_direction, geodesic_error_deg, n_bins,
                          viewpoint_to_rotation)

N_BINS = {name: n_bins(name) for name in ANGLE_NAMES}


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def tiny_config(**overrides) -> ModelConfig:
    base = dict(resnet_width=8, image_size_px=32, view_size_px=32, view_feature_dim=16, img_feature_dim=32,
                fusion_dims=(48, 32, 24), n_points=64)
    return ModelConfig(**{**base, **overrides})


def fake_shape(config: ModelConfig, batch: int, generator=None):
    if config.encoder == "mv":
        s = config.view_size_px
        return torch.rand(batch, config.n_views, 3, s, s, generator=generator)
    if config.encoder == "pc":
        return torch.rand(batch, 3, config.n_points, generator=generator) * 2 - 1
    return None


def fake_images(config: ModelConfig, batch: int, generator=None):
    s = config.image_size_px
    return torch.rand(batch, 3, s, s, generator=generator)


def check_output_shapes(out: dict, batch: int) -> None:
    assert set(out) - {"match_logits"} == {f"{a}_{k}" for a in ANGLE_NAMES for k in ("logits", "offsets")}
    for a in ANGLE_NAMES:
        assert out[f"{a}_logits"].shape == (batch, N_BINS[a])
        assert out[f"{a}_offsets"].shape == (batch, N_BINS[a])
        assert torch.isfinite(out[f"{a}_logits"]).all()


# -- architecture ------------------------------------------------------------------------------

@pytest.mark.parametrize("encoder,fusion", [("mv", "concat"), ("mv", "match"), ("pc", "concat"), ("none", "concat")])
def test_output_shapes_tiny(encoder, fusion):
    cfg = tiny_config(encoder=encoder, fusion=fusion)
    model = PoseNet(cfg)  # train mode: batch of 3 for BatchNorm
    out = model.forward_full(fake_images(cfg, 3), fake_shape(cfg, 3))
    check_output_shapes(out, 3)
    feat = model.encode_shape(fake_shape(cfg, 3))
    assert (feat is None) if encoder == "none" else feat.shape == (3, cfg.shape_feature_dim)
    assert model.compress[0].in_features == cfg.fused_dim


@pytest.mark.parametrize("encoder", ["mv", "pc", "none"])
@pytest.mark.parametrize("make", [ModelConfig.paper, ModelConfig.cpu_default], ids=["paper", "cpu"])
def test_output_shapes_full_configs(encoder, make):
    cfg = make(encoder=encoder, n_points=500)  # fewer points: PointNet cost only
    model = PoseNet(cfg).eval()
    with torch.no_grad():
        feat = model.encode_shape(fake_shape(cfg, 1))
        out = model(fake_images(cfg, 1), feat)
    check_output_shapes(out, 1)
    expected_shape_dim = {"mv": 12 * 256, "pc": 1024, "none": 0}[encoder]
    assert cfg.shape_feature_dim == expected_shape_dim
    assert model.compress[0].in_features == expected_shape_dim + 1024
    assert model.img_encoder.fc.in_features == 8 * cfg.resnet_width


def test_paper_and_cpu_config_values():
    paper, cpu = ModelConfig.paper(), ModelConfig.cpu_default()
    assert (paper.resnet_width, paper.image_size_px, paper.view_size_px) == (64, 224, 224)
    assert (cpu.resnet_width, cpu.image_size_px, cpu.view_size_px) == (32, 128, 64)
    for c in (paper, cpu):
        assert c.view_feature_dim == 256 and c.img_feature_dim == 1024 and c.fusion_dims == (800, 400, 200)
        assert c.bin_size_deg == 15.0 and c.n_points == 2500 and c.view_norm == "none"
        assert c.query_norm == "imagenet" and c.fusion == "concat" and c.angle_convention == "pfs-v1"
    assert list(zip(paper.view_azimuths_deg, paper.view_elevations_deg))[:7] == [
        (0, 0), (60, 0), (120, 0), (180, 0), (240, 0), (300, 0), (0, 30)]
    assert PAPER_VIEW_AZIMUTHS_DEG[6:] == PAPER_VIEW_AZIMUTHS_DEG[:6] and set(PAPER_VIEW_ELEVATIONS_DEG[6:]) == {30.0}


def test_config_dict_round_trip_and_errors():
    cfg = tiny_config(encoder="pc", angle_convention="starmap")
    text = json.dumps(cfg.to_dict())
    assert ModelConfig.from_dict(json.loads(text)) == cfg
    with pytest.raises(ValueError, match="unknown model config field"):
        ModelConfig.from_dict({**cfg.to_dict(), "dropout": 0.5})
    with pytest.raises(ValueError, match="encoder"):
        ModelConfig(encoder="voxels")
    with pytest.raises(ValueError, match="match"):
        ModelConfig(encoder="pc", fusion="match")
    with pytest.raises(ValueError, match="equal length"):
        ModelConfig(view_azimuths_deg=(0.0, 90.0), view_elevations_deg=(0.0,))


def test_resnet_parameter_names_are_torchvision():
    expected = {"conv1.weight", "fc.weight", "fc.bias"}
    bn = ("weight", "bias", "running_mean", "running_var", "num_batches_tracked")
    expected |= {f"bn1.{p}" for p in bn}
    for layer in range(1, 5):
        for block in (0, 1):
            pre = f"layer{layer}.{block}."
            expected |= {pre + "conv1.weight", pre + "conv2.weight"}
            expected |= {pre + f"bn{i}.{p}" for i in (1, 2) for p in bn}
        if layer > 1:
            expected |= {f"layer{layer}.0.downsample.0.weight"} | {f"layer{layer}.0.downsample.1.{p}" for p in bn}
    net = ResNet18(out_dim=10, base_width=64)
    assert set(net.state_dict()) == expected
    assert net.conv1.weight.shape == (64, 3, 7, 7) and net.conv1.bias is None
    assert net.fc.weight.shape == (10, 512)
    assert ResNet18(out_dim=10, base_width=32).fc.in_features == 256


def test_resnet_any_input_size_and_channels_last():
    torch.manual_seed(0)
    net = ResNet18(out_dim=5, base_width=8).eval()
    x = torch.rand(2, 3, 45, 61)
    with torch.no_grad():
        y = net(x)
        net_cl = net.to(memory_format=torch.channels_last)
        assert net_cl.conv1.weight.is_contiguous(memory_format=torch.channels_last)
        y_cl = net_cl(x)
    assert y.shape == (2, 5)
    torch.testing.assert_close(y_cl, y, rtol=1e-4, atol=1e-5)


def test_cached_shape_feature_broadcasts_to_a_batch():
    torch.manual_seed(0)
    cfg = tiny_config(encoder="mv", fusion="match")
    model = PoseNet(cfg).eval()
    views = fake_shape(cfg, 1)
    images = fake_images(cfg, 4)
    with torch.no_grad():
        feat = model.encode_shape(views)  # [1, D]: a cached embedding
        out_cached = model(images, feat)
        out_vector = model(images, feat[0])  # [D]
        out_full = model.forward_full(images, views.expand(4, -1, -1, -1, -1))
    for k in out_full:
        torch.testing.assert_close(out_cached[k], out_full[k], rtol=1e-4, atol=1e-5)
        torch.testing.assert_close(out_vector[k], out_full[k], rtol=1e-4, atol=1e-5)
    with pytest.raises(ValueError, match="shape feature"):
        model(images, feat[:, :-1])
    with pytest.raises(ValueError, match="views must be"):
        model.encode_shape(torch.rand(1, 5, 3, 32, 32))


def test_views_are_concatenated_in_order_shape_first():
    torch.manual_seed(0)
    cfg = tiny_config(encoder="mv")
    model = PoseNet(cfg).eval()
    views = fake_shape(cfg, 2)
    with torch.no_grad():
        feat = model.encode_shape(views)
        v3 = model.shape_encoder.render_encoder(views[:, 3])
    torch.testing.assert_close(feat[:, 3 * 16:4 * 16], v3, rtol=1e-4, atol=1e-5)


# -- decoding ----------------------------------------------------------------------------------

def one_hot_outputs(angles_deg: np.ndarray, bin_size_deg: float = 15.0) -> dict[str, torch.Tensor]:
    """Fake head outputs that put all mass on the true bin with the true offset (pre-tanh)."""
    out = {}
    for j, name in enumerate(ANGLE_NAMES):
        b, off = angle_to_bin(name, angles_deg[:, j], bin_size_deg)
        logits = torch.full((len(b), n_bins(name, bin_size_deg)), -20.0)
        logits[torch.arange(len(b)), torch.as_tensor(b)] = 20.0
        offsets = torch.zeros_like(logits)
        offsets[torch.arange(len(b)), torch.as_tensor(b)] = torch.atanh(torch.as_tensor(off).clamp(-1 + 1e-6, 1 - 1e-6)).float()
        out[f"{name}_logits"], out[f"{name}_offsets"] = logits, offsets
    return out


def angle_diff_deg(a, b, periodic=True):
    d = np.abs(np.asarray(a) - np.asarray(b))
    return np.minimum(d, 360.0 - d) if periodic else d


def test_decode_encode_round_trip_all_ranges():
    az = np.arange(0.0, 360.0, 2.5)
    el = np.linspace(-90.0, 90.0, len(az))
    inp = np.arange(-180.0, 180.0, 2.5)
    rng = np.random.default_rng(0)
    grid = np.stack([az, el, inp], axis=1)
    edges = np.array([[0.0, -90.0, -180.0], [359.999, 90.0, 179.999], [15.0, -75.0, -165.0], [7.5, 0.0, 0.0]])
    random = np.stack([rng.uniform(0, 360, 200), rng.uniform(-90, 90, 200), rng.uniform(-180, 180, 200)], axis=1)
    angles = np.concatenate([grid, edges, random])
    dec = decode_viewpoints(one_hot_outputs(angles), top_k=3)
    assert dec.angles_deg.shape == angles.shape
    assert angle_diff_deg(dec.angles_deg[:, 0], angles[:, 0]).max() < 1e-3
    assert angle_diff_deg(dec.angles_deg[:, 1], angles[:, 1], periodic=False).max() < 1e-3
    assert angle_diff_deg(dec.angles_deg[:, 2], angles[:, 2]).max() < 1e-3
    assert np.all((dec.angles_deg[:, 0] >= 0) & (dec.angles_deg[:, 0] < 360))
    assert np.all((dec.angles_deg[:, 2] >= -180) & (dec.angles_deg[:, 2] < 180))
    assert np.allclose(dec.confidence, 1.0, atol=1e-6)
    v = dec.viewpoint(3)
    assert isinstance(v, Viewpoint) and abs(v.azimuth_deg - angles[3, 0]) < 1e-3


def test_decode_top_k_alternatives():
    torch.manual_seed(0)
    out = {f"{a}_{k}": torch.randn(5, N_BINS[a]) * 2 for a in ANGLE_NAMES for k in ("logits", "offsets")}
    dec = decode_viewpoints(out, top_k=4)
    assert dec.topk_angles_deg.shape == (5, 4, 3) and dec.topk_scores.shape == (5, 4)
    assert np.all(np.diff(dec.topk_scores, axis=1) <= 1e-9)
    np.testing.assert_allclose(dec.topk_scores[:, 0], dec.confidence.prod(axis=1), rtol=1e-5)
    np.testing.assert_allclose(dec.topk_angles_deg[:, 0], dec.angles_deg, atol=1e-6)
    # Brute force: the best joint score over all 24 * 12 * 24 combinations.
    p = [torch.softmax(out[f"{a}_logits"], 1) for a in ANGLE_NAMES]
    joint = (p[0][:, :, None, None] * p[1][:, None, :, None] * p[2][:, None, None, :]).flatten(1)
    np.testing.assert_allclose(dec.topk_scores, joint.topk(4, dim=1).values.numpy(), rtol=1e-5)
    rec = dec.record(0)
    assert set(rec) == {"viewpoint", "confidence", "alternatives"} and len(rec["alternatives"]) == 4
    json.dumps(rec)
    # the network's belief in a viewpoint: the log of the joint probability of its bins
    for i in range(5):
        alts = dec.alternatives(i)
        assert len(alts) == 3 and alts[0] == Viewpoint(*dec.topk_angles_deg[i, 1])
        for k, vp in enumerate([dec.viewpoint(i), *alts]):
            assert dec.log_prior(i, vp) == pytest.approx(np.log(dec.topk_scores[i, k]), rel=1e-6)


def test_the_smooth_belief_interpolates_the_bin_probabilities():
    """DecodedViewpoints.log_belief: log_prior at the bin centres, the log of the linear mix of the two
    neighbouring bins' probabilities between them, circular in azimuth and in-plane, held at the elevation ends."""
    torch.manual_seed(1)
    out = {f"{a}_{k}": torch.randn(3, N_BINS[a]) * 2 for a in ANGLE_NAMES for k in ("logits", "offsets")}
    dec = decode_viewpoints(out, top_k=4)
    p = [torch.softmax(out[f"{a}_logits"], 1).numpy() for a in ANGLE_NAMES]
    i = 2
    centre = Viewpoint(7.5 + 15 * 4, -90 + 7.5 + 15 * 6, -180 + 7.5 + 15 * 10)  # centres of bins 4, 6, 10
    assert dec.log_belief(i, centre) == pytest.approx(dec.log_prior(i, centre), rel=1e-6)
    # half-way between azimuth bins 4 and 5, a quarter of the way from elevation bin 6 to 7
    vp = Viewpoint(centre.azimuth_deg + 7.5, centre.elevation_deg + 3.75, centre.inplane_deg)
    want = np.log(0.5 * p[0][i, 4] + 0.5 * p[0][i, 5]) + np.log(0.75 * p[1][i, 6] + 0.25 * p[1][i, 7]) + np.log(p[2][i, 10])
    assert dec.log_belief(i, vp) == pytest.approx(want, rel=1e-6)
    # azimuth 0 lies half-way between the last bin and the first; in-plane likewise at -180
    edge = Viewpoint(0.0, centre.elevation_deg, -180.0)
    want = np.log(0.5 * p[0][i, 23] + 0.5 * p[0][i, 0]) + np.log(p[1][i, 6]) + np.log(0.5 * p[2][i, 23] + 0.5 * p[2][i, 0])
    assert dec.log_belief(i, edge) == pytest.approx(want, rel=1e-6)
    # elevation beyond the first bin's centre keeps that bin's probability
    low = Viewpoint(centre.azimuth_deg, -89.0, centre.inplane_deg)
    assert dec.log_belief(i, low) == pytest.approx(np.log(p[0][i, 4]) + np.log(p[1][i, 0]) + np.log(p[2][i, 10]), rel=1e-6)
    # continuous: a step of 0.01 deg moves it by little
    a, b = dec.log_belief(i, vp), dec.log_belief(i, Viewpoint(vp.azimuth_deg + 0.01, vp.elevation_deg, vp.inplane_deg))
    assert abs(a - b) < 0.01


def test_decode_accepts_bf16_outputs():
    out = {f"{a}_{k}": torch.randn(2, N_BINS[a]).bfloat16() for a in ANGLE_NAMES for k in ("logits", "offsets")}
    assert decode_viewpoints(out).angles_deg.dtype == np.float64


# -- StarMap / original conventions --------------------------------------------------------------

def _rx(t):
    c, s = math.cos(t), math.sin(t)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def _rz(t):
    c, s = math.cos(t), math.sin(t)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def starmap_R_opengl(azimuth_deg, elevation_deg, inplane_deg):
    """StarMap / Pascal3D: R = Rz(inp) Rx(ele - pi/2) Rz(-azi), OpenGL camera (independent of pfs)."""
    a, e, i = np.radians([azimuth_deg, elevation_deg, inplane_deg])
    return _rz(i) @ _rx(e - math.pi / 2) @ _rz(-a)


def test_starmap_convention_maps_to_the_same_rotation():
    rng = np.random.default_rng(1)
    gl_to_cv = np.diag([1.0, -1.0, -1.0])
    for _ in range(50):
        a, e, i = rng.uniform(0, 360), rng.uniform(-89, 89), rng.uniform(-180, 180)
        pa, pe, pi = (float(x) for x in starmap_to_pfs_deg(a, e, i))
        R_pfs = viewpoint_to_rotation(Viewpoint(pa, pe, pi))
        np.testing.assert_allclose(gl_to_cv @ starmap_R_opengl(a, e, i), R_pfs, atol=1e-9)
    # Counter-example: negating the azimuth would not give the same rotation.
    assert not np.allclose(gl_to_cv @ starmap_R_opengl(30, 10, 0), viewpoint_to_rotation(Viewpoint(-30, 10, 0)))
    a, e, i = starmap_to_pfs_deg(np.array([360.0, 10.0]), np.array([0.0, 90.0]), np.array([180.0, -190.0]))
    np.testing.assert_allclose(a, [0.0, 10.0])
    np.testing.assert_allclose(i, [-180.0, 170.0])


def test_starmap_decode_uses_the_same_bins():
    angles = np.array([[100.0, 20.0, -30.0], [5.0, -80.0, 170.0]])
    out = one_hot_outputs(angles)
    native = decode_viewpoints(out, tiny_config())
    starmap = decode_viewpoints(out, tiny_config(angle_convention="starmap"))
    np.testing.assert_allclose(starmap.angles_deg, native.angles_deg, atol=1e-9)


def test_blender_view_cameras_in_pfs_azimuths():
    for a_b, e_b in [(0.0, 0.0), (60.0, 0.0), (300.0, 30.0), (90.0, 30.0)]:
        blender_pos = np.array([math.cos(math.radians(e_b)) * math.sin(math.radians(a_b)),
                                math.cos(math.radians(e_b)) * math.cos(math.radians(a_b)),
                                math.sin(math.radians(e_b))])
        a, e = blender_view_to_pfs_deg(a_b, e_b)
        np.testing.assert_allclose(camera_direction(float(a), float(e)), blender_pos, atol=1e-12)


# -- loss --------------------------------------------------------------------------------------

def test_targets_from_angles_use_pose_bins():
    az, el, inp = np.array([0.0, 359.0, 187.5]), np.array([-90.0, 0.0, 90.0]), np.array([-180.0, 0.0, 179.0])
    t = targets_from_angles(torch.as_tensor(az), el, inp)
    for name, values in zip(ANGLE_NAMES, (az, el, inp)):
        b, off = angle_to_bin(name, values)
        assert t[f"{name}_bin"].dtype == torch.int64 and t[f"{name}_bin"].tolist() == b.tolist()
        np.testing.assert_allclose(t[f"{name}_offset"].numpy(), off, atol=1e-6)


def test_loss_is_small_for_perfect_outputs():
    angles = np.array([[10.0, 20.0, 30.0], [200.0, -45.0, -100.0]])
    loss, parts = pose_loss(one_hot_outputs(angles), targets_from_angles(*angles.T))
    assert float(loss) < 1e-4
    assert set(parts) == {f"{a}_{k}" for a in ANGLE_NAMES for k in ("cls", "reg")}


@pytest.mark.parametrize("encoder", ["mv", "pc", "none"])
def test_loss_finite_gradients_and_overfit(encoder):
    torch.manual_seed(0)
    g = torch.Generator().manual_seed(0)
    cfg = tiny_config(encoder=encoder)
    model = PoseNet(cfg).train()
    images, shape = fake_images(cfg, 4, g), fake_shape(cfg, 4, g)
    targets = targets_from_angles(np.array([10.0, 100.0, 200.0, 300.0]), np.array([-60.0, -10.0, 20.0, 70.0]),
                                  np.array([-150.0, -20.0, 40.0, 160.0]))
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    losses = []
    for step in range(12):
        loss, _ = pose_loss(model.forward_full(images, shape), targets)
        assert torch.isfinite(loss)
        opt.zero_grad()
        loss.backward()
        if step == 0:
            grads = [p.grad for p in model.parameters() if p.grad is not None]
            assert grads and all(torch.isfinite(gr).all() for gr in grads)
            assert any(float(gr.abs().sum()) > 0 for gr in grads)
        opt.step()
        losses.append(loss.item())
    assert losses[-1] < 0.7 * losses[0], losses


# -- bf16 --------------------------------------------------------------------------------------

def test_autocast_context():
    lin = torch.nn.Linear(4, 4)
    with autocast_context("cpu", True):
        assert lin(torch.rand(2, 4)).dtype == torch.bfloat16
    with autocast_context(torch.device("cpu"), False):
        assert lin(torch.rand(2, 4)).dtype == torch.float32


@pytest.mark.parametrize("encoder", ["mv", "pc", "none"])
def test_bf16_autocast_agrees_with_fp32(encoder):
    """Same random-init CPU-default model and inputs, fp32 vs bf16 autocast.

    Measured (seed 0, batch 32, 2500 points): bins agree 100% (mv, none) and 97-100% (pc);
    where bins agree, angle differences median about 0.003 deg, max about 0.015 deg.
    """
    torch.manual_seed(0)
    g = torch.Generator().manual_seed(1)
    cfg = ModelConfig.cpu_default(encoder=encoder, n_points=500)
    model = PoseNet(cfg).eval()
    images, shape = fake_images(cfg, 16, g), fake_shape(cfg, 16, g)
    with torch.no_grad():
        out32 = model.forward_full(images, shape)
        with autocast_context("cpu", True):
            out16 = model.forward_full(images, shape)
    assert out16["azimuth_logits"].dtype == torch.bfloat16
    d32, d16 = decode_viewpoints(out32, cfg), decode_viewpoints(out16, cfg)
    same = d32.bins == d16.bins
    assert same.mean() >= 0.9, same.mean(axis=0)
    diff = np.stack([angle_diff_deg(d32.angles_deg[:, 0], d16.angles_deg[:, 0]),
                     angle_diff_deg(d32.angles_deg[:, 1], d16.angles_deg[:, 1], periodic=False),
                     angle_diff_deg(d32.angles_deg[:, 2], d16.angles_deg[:, 2])], axis=1)
    assert np.median(diff[same]) < 0.1 and diff[same].max() < 1.0, (np.median(diff[same]), diff[same].max())
    np.testing.assert_allclose(d16.confidence, d32.confidence, atol=0.01)


def test_match_skip_votes_for_the_bins_of_the_matching_view():
    """match_skip: a query identical to view k raises the azimuth / elevation logits near view k."""
    from pfs_cli.model.posenet import match_skip_kernel
    from pfs_cli.pose import angle_to_bin

    cfg = tiny_config(fusion="match", match_skip=True)
    k_az, k_el = match_skip_kernel(cfg, "azimuth"), match_skip_kernel(cfg, "elevation")
    assert k_az.shape == (24, 12) and k_el.shape == (12, 12)
    for v, (a, e) in enumerate(zip(cfg.view_azimuths_deg, cfg.view_elevations_deg)):
        near_a = {int(angle_to_bin("azimuth", a + d)[0]) for d in (-1, 1)}
        near_e = {int(angle_to_bin("elevation", e + d)[0]) for d in (-1, 1)}
        assert int(k_az[:, v].argmax()) in near_a and int(k_el[:, v].argmax()) in near_e
    m = PoseNet(cfg).eval()
    for lin in (m.match_to_azi, m.match_to_ele):
        lin.weight.data *= 1000  # make the skip dominate the (random) MLP
    views = fake_shape(cfg, 1)
    with torch.no_grad():
        out = m(views[:, 3], shape=views)  # the query IS view 3 (azimuth 180, elevation 0)
    assert int(out["match_logits"].argmax()) == 3
    assert int(out["azimuth_logits"].argmax()) in (11, 12)
    with pytest.raises(ValueError, match="match_skip"):
        ModelConfig(match_skip=True)


@pytest.mark.parametrize("shift_deg,flip", [(0.0, True), (15.0, False), (45.0, True), (30.0, False)])
def test_untransform_outputs_recovers_the_original_viewpoint(shift_deg, flip):
    """Outputs peaked at the TRANSFORMED label (shape shifted / mirrored, as in training) decode,
    after untransform_outputs, to the original viewpoint; averaging agreeing outputs keeps it."""
    from pfs_cli.data.dataset import transform_label
    from pfs_cli.model.decode import average_outputs, targets_from_angles, untransform_outputs

    rng = np.random.default_rng(int(shift_deg) + flip)
    angles = np.stack([rng.uniform(0, 360, 6), rng.uniform(-80, 80, 6), rng.uniform(-170, 170, 6)], 1)

    def peaked(a):
        t = targets_from_angles(a[:, 0], a[:, 1], a[:, 2])
        out = {}
        for name in ANGLE_NAMES:
            logits = torch.full((len(a), N_BINS[name]), -20.0)
            logits[torch.arange(len(a)), t[f"{name}_bin"]] = 20.0
            off = torch.zeros(len(a), N_BINS[name])
            off[torch.arange(len(a)), t[f"{name}_bin"]] = torch.atanh(t[f"{name}_offset"].clamp(-0.999, 0.999))
            out[f"{name}_logits"], out[f"{name}_offsets"] = logits, off
        return out

    transformed = np.stack([transform_label(a, shift_deg, flip) for a in angles])
    back = untransform_outputs(peaked(transformed), shift_deg, flip)
    for out in (back, average_outputs([back, peaked(angles)])):
        dec = decode_viewpoints(out, top_k=1)
        for pred, gt in zip(dec.angles_deg, angles):
            err = geodesic_error_deg(viewpoint_to_rotation(Viewpoint(*pred)), viewpoint_to_rotation(Viewpoint(*gt)))
            assert err < 0.05, (pred, gt)
    with pytest.raises(ValueError, match="multiple"):
        untransform_outputs(peaked(angles), 10.0, False)
