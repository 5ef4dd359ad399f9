"""The sample cache and the Dataset's augmentation geometry, checked against fresh renders."""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from conftest import asymmetric_trimesh, iou
from pfs_cli.data.cache import CacheConfig, read_sample_meta
from pfs_cli.data.cache_build import build_cache
from pfs_cli.data.cache_render import query_intrinsics, render_view_grid
from pfs_cli.data.corpora import Manifest, MeshEntry, write_manifest
from pfs_cli.data.dataset import (
    AugmentConfig,
    SampleDataset,
    augment_shape_points,
    cache_items,
    rotate_about_centre,
    transform_label,
)
from pfs_cli.mesh import load_mesh
from pfs_cli.model import ModelConfig
from pfs_cli.pose import Viewpoint, angle_to_rotation_z, viewpoint_to_rotation
from pfs_cli.views import select_views

STEP = 15.0  # a coarse grid keeps the test fast; the geometry is the same at 5 deg
CFG = CacheConfig(view_size_px=48, view_az_step_deg=STEP, n_queries=3, query_render_px=96, n_points=512)
LAYOUT_AZ = (0.0, 60.0, 120.0, 180.0, 240.0, 300.0) * 2
LAYOUT_EL = (0.0,) * 6 + (30.0,) * 6


def _rotated(mesh, angle_deg: float, mirror: bool = False):
    """The norm mesh turned about +Z (and mirrored x -> -x), WITHOUT re-normalising."""
    tm = mesh.trimesh.copy()
    T = np.eye(4)
    T[:3, :3] = angle_to_rotation_z(angle_deg)
    tm.apply_transform(T)
    if mirror:
        tm.apply_transform(np.diag([-1.0, 1.0, 1.0, 1.0]))
    return dataclasses.replace(mesh, trimesh=tm)


@pytest.fixture(scope="module")
def asym_mesh(tmp_path_factory):
    p = tmp_path_factory.mktemp("m") / "asym.obj"
    asymmetric_trimesh().export(p)
    return load_mesh(p, up="z")


@pytest.fixture(scope="module")
def grid(renderer, asym_mesh):
    return render_view_grid(renderer, asym_mesh, CFG)


def _fresh_views(renderer, mesh):
    renderer.forget()  # render.py keys scenes by id(mesh): a freed mesh's id can be reused
    v, _ = renderer.render_views(mesh, CFG.view_size_px, elevations_deg=(0.0, 30.0),
                                 azimuths_deg=(0.0, 60.0, 120.0, 180.0, 240.0, 300.0), style="grey")
    return v[..., 0]


@pytest.mark.parametrize("k", [-3, 2])
def test_shifted_views_equal_renders_of_the_rotated_mesh(renderer, asym_mesh, grid, k):
    sel = select_views(grid, STEP, CFG.view_elevations_deg, LAYOUT_AZ, LAYOUT_EL, shift_steps=k).astype(float)
    fresh = _fresh_views(renderer, _rotated(asym_mesh, k * STEP)).astype(float)
    err = np.abs(sel - fresh).mean()
    opposite = select_views(grid, STEP, CFG.view_elevations_deg, LAYOUT_AZ, LAYOUT_EL, shift_steps=-k)
    wrong = np.abs(opposite.astype(float) - fresh).mean()
    assert err < 1.0, err  # same camera-object geometry, same lights: identical up to rasterisation
    assert wrong > 5 * err + 3.0  # the opposite sign is clearly wrong (a counter-example)


def test_flipped_views_equal_renders_of_the_mirrored_mesh(renderer, asym_mesh, grid):
    sel = select_views(grid, STEP, CFG.view_elevations_deg, LAYOUT_AZ, LAYOUT_EL, shift_steps=2, flip=True)
    fresh = _fresh_views(renderer, _rotated(asym_mesh, 2 * STEP, mirror=True))
    unflipped = select_views(grid, STEP, CFG.view_elevations_deg, LAYOUT_AZ, LAYOUT_EL, shift_steps=2, flip=False)
    # silhouettes agree (up to the tight crop's whole-pixel box, which rasterisation tie rules make
    # not exactly mirror-symmetric: a thin part can shift by a pixel at 48 px); shading differs
    # (render.py's second light is up-LEFT, mirrored it would be up-right)
    ious = np.array([[iou(a > 0, b > 0) for b in fresh] for a in sel])
    assert ious.diagonal().min() > 0.9 and ious.diagonal().mean() > 0.96, ious.diagonal()
    bad = [iou(a > 0, b > 0) for a, b in zip(unflipped, fresh)]
    assert np.mean(bad) < ious.diagonal().mean() - 0.05
    assert (ious.diagonal() >= ious.max(axis=0) - 1e-9).all()  # each view matches its own fresh render best


def _query(renderer, mesh, vp, d=3.0, size=160, fill=0.6):
    renderer.forget()  # see _fresh_views
    intr = query_intrinsics(size, d, fill)
    return renderer.render(mesh, viewpoint_to_rotation(vp), np.array([0, 0, d]), intr, style="grey").mask


@pytest.mark.parametrize("vp", [Viewpoint(30, 10, 5), Viewpoint(200, 35, -12)], ids=str)
def test_labels_of_shift_flip_and_rotation_reproduce_the_query(renderer, asym_mesh, vp):
    q = _query(renderer, asym_mesh, vp)
    angles = (vp.azimuth_deg, vp.elevation_deg, vp.inplane_deg)
    # shape shift: the rotated mesh at the new label looks exactly like the query
    a, e, i = transform_label(angles, shift_deg=30.0)
    assert iou(q, _query(renderer, _rotated(asym_mesh, 30.0), Viewpoint(a, e, i))) > 0.98
    a_bad = transform_label(angles, shift_deg=-30.0)[0]
    assert iou(q, _query(renderer, _rotated(asym_mesh, 30.0), Viewpoint(a_bad, e, i))) < 0.9
    # flip: the flipped query is the mirrored mesh at (-a, e, -i)
    a, e, i = transform_label(angles, flip=True)
    mirrored = _rotated(asym_mesh, 0.0, mirror=True)
    assert iou(q[:, ::-1], _query(renderer, mirrored, Viewpoint(a, e, i))) > 0.97  # edge pixels: raster tie rules
    assert iou(q[:, ::-1], _query(renderer, mirrored, Viewpoint(a, e, -i))) < 0.9  # in-plane must change sign
    # in-plane rotation (counter-clockwise as seen) = + in-plane
    a, e, i = transform_label(angles, inplane_rot_deg=20.0)
    assert iou(rotate_about_centre(q, 20.0), _query(renderer, asym_mesh, Viewpoint(a, e, i))) > 0.95
    assert iou(rotate_about_centre(q, -20.0), _query(renderer, asym_mesh, Viewpoint(a, e, i))) < 0.9
    # all three together, in the Dataset's order: rotate, then flip
    a, e, i = transform_label(angles, shift_deg=-45.0, flip=True, inplane_rot_deg=8.0)
    composed = rotate_about_centre(q, 8.0)[:, ::-1]
    assert iou(composed, _query(renderer, _rotated(asym_mesh, -45.0, mirror=True), Viewpoint(a, e, i))) > 0.95


def test_transformed_points_follow_the_mesh():
    p = np.random.default_rng(0).normal(size=(10, 3)).astype(np.float32)
    q = augment_shape_points(p, 90.0, flip=True)
    np.testing.assert_allclose(q, np.stack([p[:, 1], p[:, 0], p[:, 2]], 1), atol=1e-5)  # Rz(90): x->y; then -x


# --- building ----------------------------------------------------------------------------------------


def _procedural_manifest(tmp_path, n=3, bad=False) -> Path:
    from pfs_cli.data.procedural import write_shape

    entries = [MeshEntry(f"procedural-{s}", "procedural", f"seed {s}", str(write_shape(s, tmp_path / "shapes")), "z",
                         "CC0", "procedural", "train") for s in range(n)]
    if bad:
        p = tmp_path / "broken.obj"
        p.write_text("this is not an obj\n")
        entries.append(MeshEntry("broken", "folder", str(p), str(p), "z", "?", "x", "train"))
    return write_manifest(Manifest("t", entries), tmp_path / "manifest.json")


def test_build_resume_failures_and_dataset(tmp_path):
    man = _procedural_manifest(tmp_path, 3, bad=True)
    cache = tmp_path / "cache"
    os.environ["PFS_CACHE_FAULT"] = "procedural-1"  # fails in the middle (after its views)
    try:
        rep = build_cache([man], cache, CFG, workers=0, progress=False)
    finally:
        del os.environ["PFS_CACHE_FAULT"]
    assert rep.done == 2 and {f["id"] for f in rep.failed} == {"broken", "procedural-1"}
    assert not list((cache / "samples").glob(".*tmp*"))  # no half file of the failed mesh
    assert not (cache / "samples" / "procedural-1.npz").exists()
    reasons = {f["id"]: f["reason"] for f in rep.failed}
    assert "broken.obj" in reasons["broken"]
    mtime = (cache / "samples" / "procedural-0.npz").stat().st_mtime_ns
    rep2 = build_cache([man], cache, CFG, workers=0, progress=False, retry_failed=True)
    assert rep2.skipped_existing == 2 and rep2.done == 1 and [f["id"] for f in rep2.failed] == ["broken"]
    assert (cache / "samples" / "procedural-0.npz").stat().st_mtime_ns == mtime  # not re-rendered
    with pytest.raises(Exception, match="another cache config"):
        build_cache([man], cache, dataclasses.replace(CFG, n_queries=5), workers=0, progress=False)

    with np.load(cache / "samples" / "procedural-0.npz") as z:
        assert z["views"].shape == (2, 24, 48, 48) and z["views"].dtype == np.uint8
        assert z["q0_color"].shape == (96, 96, 3) and z["q0_mask"].any()
    assert read_sample_meta(cache / "samples" / "procedural-0.npz")["id"] == "procedural-0"

    items = cache_items(cache, [man], splits=("train",))
    assert len(items) == 3
    for enc in ("mv", "pc", "none"):
        mc = ModelConfig(encoder=enc, view_size_px=48, image_size_px=64, n_points=256)
        for level in (0, 1, 2):
            ds = SampleDataset(items, mc, AugmentConfig(realism=level), seed=1, length=10)
            s = ds[3]
            assert s["image"].shape == (3, 64, 64) and 0.0 <= s["image"].min() and s["image"].max() <= 1.0
            assert ("views" in s) == (enc == "mv") and ("points" in s) == (enc == "pc")
            if enc == "mv":
                assert s["views"].shape == (12, 3, 48, 48)
            if enc == "pc":
                assert s["points"].shape == (3, 256)
            assert 0 <= s["azimuth_bin"] < 24 and -1 <= s["azimuth_offset"] <= 1
            np.testing.assert_array_equal(ds[3]["image"], s["image"])  # fixed by (seed, key)


def test_a_killed_build_resumes(tmp_path):
    man = _procedural_manifest(tmp_path, 4)
    cache = tmp_path / "cache"
    code = (f"from pfs_cli.data.cache import CacheConfig; from pfs_cli.data.cache_build import build_cache; import json\n"
            f"cfg = CacheConfig(**json.loads({json.dumps(json.dumps(CFG.to_dict()))}))\n"
            f"r = build_cache([{str(man)!r}], {str(cache)!r}, cfg, workers=1, progress=False)\n"
            f"print('DONE', r.done, r.skipped_existing, len(r.failed))\n")
    proc = subprocess.Popen([sys.executable, "-c", code], start_new_session=True,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    t0 = time.time()
    while time.time() - t0 < 90 and not list((cache / "samples").glob("*.npz")):
        time.sleep(0.2)
    os.killpg(proc.pid, signal.SIGKILL)  # the build and its spawn worker
    proc.wait()
    first = {p.name for p in (cache / "samples").glob("*.npz")}
    assert 1 <= len(first) < 4
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=180)
    assert "DONE" in out.stdout, out.stderr[-2000:]
    done, existing, failed = (int(x) for x in out.stdout.split("DONE")[1].split())
    assert existing == len(first) and done == 4 - len(first) and failed == 0
    assert not list((cache / "samples").glob(".*tmp*"))
    for p in (cache / "samples").glob("*.npz"):
        with np.load(p) as z:
            z["views"], z["points"]  # every file is complete


def test_dataset_flip_and_shift_are_consistent_end_to_end(tmp_path):
    """compose() flips the query, the views and the label together, and shifts views and label together."""
    man = _procedural_manifest(tmp_path, 1)
    cache = tmp_path / "cache"
    build_cache([man], cache, CFG, workers=0, progress=False)
    items = cache_items(cache, [man], ("train",))
    mc = ModelConfig(encoder="mv", view_size_px=48, image_size_px=64)
    ds = SampleDataset(items, mc, AugmentConfig(realism=0, box_shift=0.0, box_scale=(1.0, 1.0)), seed=0)
    base = {"item": 0, "query": 1, "shift_steps": 0, "flip": False, "rot_deg": 0.0, "level": 0}
    a = ds.compose(base, np.random.default_rng(0))
    b = ds.compose({**base, "flip": True, "shift_steps": 2}, np.random.default_rng(0))
    assert np.abs(a["image"][:, :, ::-1] - b["image"]).mean() < 0.02  # the same crop, mirrored
    with np.load(items[0].path) as z:
        grid, vp = z["views"], z["q_viewpoints"][1]
    want = select_views(grid, STEP, CFG.view_elevations_deg, mc.view_azimuths_deg, mc.view_elevations_deg, 2, True)
    np.testing.assert_allclose(b["views"][:, 0] * 255.0, want, atol=0.5)
    np.testing.assert_allclose(b["angles_deg"], transform_label(vp, 2 * STEP, True), atol=1e-3)
    assert b["azimuth_bin"] == int(transform_label(vp, 2 * STEP, True)[0] // 15)


def test_a_crashing_worker_fails_only_its_mesh(tmp_path, monkeypatch):
    man = _procedural_manifest(tmp_path, 3)
    monkeypatch.setenv("PFS_CACHE_FAULT", "crash:procedural-1")  # the worker dies on this mesh, every time
    rep = build_cache([man], tmp_path / "cache", CFG, workers=1, progress=False)
    assert rep.done == 2 and [f["id"] for f in rep.failed] == ["procedural-1"]
    assert "worker process died" in rep.failed[0]["reason"]


def test_rerender_views_adds_elevations_and_keeps_the_queries(tmp_path, renderer):
    """`pfs data rerender-views`: the grid gains elevations (real renders of the mesh, the old ones
    bit-identical), the query renders are untouched, cache.json follows, and a dataset with a
    four-elevation model layout reads it."""
    from typer.testing import CliRunner

    from pfs_cli.cli import app

    man = _procedural_manifest(tmp_path, 2)
    cache = tmp_path / "cache"
    build_cache([man], cache, CFG, workers=0, progress=False)
    path = cache / "samples" / "procedural-0.npz"
    with np.load(path) as z:
        before = {k: z[k] for k in z.files}
    res = CliRunner().invoke(app, ["data", "rerender-views", str(cache), "--manifest", str(man),
                                   "--view-elevations=-30,0,30,60"])
    assert res.exit_code == 0, res.output
    assert "2 meshes re-rendered" in res.output
    with np.load(path) as z:
        after = {k: z[k] for k in z.files}
    assert after["views"].shape == (4, 24, 48, 48)
    np.testing.assert_array_equal(after["views"][1:3], before["views"])
    for k, v in before.items():
        if k.startswith("q") or k == "points":
            np.testing.assert_array_equal(after[k], v)
    mesh = load_mesh(json.loads(Path(man).read_text())["entries"][0]["path"], up="z")
    renderer.forget()
    fresh, _ = renderer.render_views(mesh, 48, elevations_deg=(60.0,), azimuths_deg=(0.0, 90.0), style="grey")
    assert np.abs(after["views"][3, [0, 6]].astype(int) - fresh[..., 0].astype(int)).max() <= 1
    assert json.loads((cache / "cache.json").read_text())["config"]["view_elevations_deg"] == [-30, 0, 30, 60]
    layout_el = LAYOUT_EL + (60.0,) * 6 + (-30.0,) * 6
    mc = ModelConfig(view_size_px=48, image_size_px=64, view_azimuths_deg=LAYOUT_AZ * 2, view_elevations_deg=layout_el)
    ds = SampleDataset(cache_items(cache, [man], splits=("train",)), mc, AugmentConfig(realism=0), seed=1, length=4)
    assert ds[0]["views"].shape == (24, 3, 48, 48)
    again = CliRunner().invoke(app, ["data", "rerender-views", str(cache), "--manifest", str(man),
                                     "--view-elevations=-30,0,30,60"])
    assert again.exit_code == 0 and "0 meshes re-rendered" in again.output  # a finished run is not redone
    bad = CliRunner().invoke(app, ["data", "rerender-views", str(tmp_path / "nope"), "--manifest", str(man),
                                   "--view-elevations=0,95"])
    assert bad.exit_code != 0 and "Traceback" not in bad.output


def test_an_interrupted_rerender_is_refused_until_run_again(tmp_path):
    """A rerender-views stopped midway leaves samples of two view grids: readers refuse the cache in one
    line naming the command to finish it, and running it again completes it."""
    from pfs_cli.data.cache import CacheError, load_cache_config
    from pfs_cli.data.cache_build import rerender_view_grid
    from pfs_cli.data.corpora import load_manifests

    man = _procedural_manifest(tmp_path, 2)
    cache = tmp_path / "cache"
    build_cache([man], cache, CFG, workers=0, progress=False)
    only_first = write_manifest(Manifest("t1", load_manifests([man])[:1]), tmp_path / "first.json")
    with pytest.raises(CacheError, match="procedural-1 is not in the given manifests"):
        rerender_view_grid(cache, [only_first], (0.0, 30.0, 60.0))  # stops after procedural-0
    with pytest.raises(CacheError, match=r"did not finish.*--view-elevations=0,30,60"):
        load_cache_config(cache)
    with pytest.raises(CacheError, match="finish that one first"):
        rerender_view_grid(cache, [man], (0.0, 60.0))
    rep = rerender_view_grid(cache, [man], (0.0, 30.0, 60.0))
    assert rep["rerendered"] == 1  # procedural-0 was done before the stop
    assert load_cache_config(cache).view_elevations_deg == (0.0, 30.0, 60.0)


def test_photo_lighting_changes_only_the_light_and_keeps_older_caches_digest(tmp_path):
    # the shipped model's cache (cache16) was built before photo_light_prob existed; at 0 the field is
    # left out, so its recorded digest still matches
    assert "photo_light_prob" not in CacheConfig.wide(view_size_px=64, n_queries=16).to_dict()
    assert CacheConfig.wide(view_size_px=64, n_queries=16).digest() == "1eaf0b50b10013e8"
    assert CacheConfig.from_dict(CacheConfig(photo_light_prob=0.5).to_dict()).photo_light_prob == 0.5
    with pytest.raises(ValueError, match="photo_light_prob"):
        CacheConfig(photo_light_prob=1.5)

    from pfs_cli.data.cache_render import render_mesh_samples

    from pfs_cli.data.corpora import load_manifests

    entry = dataclasses.asdict(load_manifests([_procedural_manifest(tmp_path, 1)])[0])
    plain = render_mesh_samples(entry, CFG)
    photo = render_mesh_samples(entry, dataclasses.replace(CFG, photo_light_prob=1.0))
    assert all(k.endswith("+photo") for k in json.loads(str(photo["meta"]))["appearance"])
    assert not any("+photo" in k for k in json.loads(str(plain["meta"]))["appearance"])
    # the first query draws its viewpoint, framing and appearance before the light: same geometry
    np.testing.assert_array_equal(plain["q_viewpoints"][0], photo["q_viewpoints"][0])
    np.testing.assert_array_equal(plain["q0_mask"], photo["q0_mask"])
    m = plain["q0_mask"]
    assert m.sum() > 50
    a, b = plain["q0_color"][m].astype(float), photo["q0_color"][m].astype(float)
    assert np.abs(a - b).mean() > 5.0  # lit differently


def test_query_distance_changes_the_perspective_not_the_viewpoint_or_size(tmp_path):
    with pytest.raises(ValueError, match="distance"):
        CacheConfig(distance=(0.9, 3.0))
    with pytest.raises(ValueError, match="distance"):
        CacheConfig(distance=(5.0, 3.0))
    from pfs_cli.data.cache_render import render_mesh_samples

    from pfs_cli.data.corpora import load_manifests

    entry = dataclasses.asdict(load_manifests([_procedural_manifest(tmp_path, 1)])[0])
    near = render_mesh_samples(entry, dataclasses.replace(CFG, distance=(2.2, 2.2)))
    far = render_mesh_samples(entry, dataclasses.replace(CFG, distance=(20.0, 20.0)))
    # the same random stream: the same viewpoint, and the crop framing keeps the object's size
    np.testing.assert_array_equal(near["q_viewpoints"][0], far["q_viewpoints"][0])
    a, b = near["q0_mask"], far["q0_mask"]
    assert a.sum() > 50 and 0.6 < b.sum() / a.sum() < 1.6
    assert (a != b).sum() > 0.02 * a.sum()  # but the outline changes with the perspective
