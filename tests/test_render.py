"""Real offscreen renders checked against pose.py + camera.py projections."""

import numpy as np
import pytest
import trimesh

from conftest import iou, rasterize
from pfs_cli.camera import (
    Intrinsics,
    allocentric_to_egocentric,
    crop_transform,
    project_points,
    ray_direction,
    translation_on_ray,
)
from pfs_cli.mesh import load_mesh
from pfs_cli.pose import Viewpoint, angle_to_rotation_z, viewpoint_to_rotation
from pfs_cli.render import VIEW_DISTANCE, gl_platform

K = Intrinsics(520.0, 515.0, 330.0, 235.0, 640, 480)

VIEWPOINTS = [Viewpoint(0, 0, 0), Viewpoint(35, 12, 0), Viewpoint(120, 40, -25), Viewpoint(250, -20, 60), Viewpoint(300, 75, 170)]


def test_platform_is_headless():
    assert gl_platform() in ("egl", "osmesa")


@pytest.mark.parametrize("vp", VIEWPOINTS, ids=str)
@pytest.mark.parametrize("where", [(330, 235), (520, 110), (90, 400)], ids=["centre", "top-right", "bottom-left"])
def test_render_then_project_silhouettes_agree(renderer, horse_path, vp, where):
    """The key consistency test: renderer and pose/camera maths agree on where the object is."""
    mesh = load_mesh(horse_path)
    ray = ray_direction(where, K.K)
    R = allocentric_to_egocentric(viewpoint_to_rotation(vp), ray)
    t = translation_on_ray(ray, 3.2)  # the horse about 250 px tall
    res = renderer.render(mesh, R, t, K, style="color")
    proj = rasterize(project_points(mesh.vertices, R, t, K.K), mesh.faces, K.width, K.height)
    assert res.mask.sum() > 2000
    assert iou(res.mask, proj) > 0.98


def test_render_into_an_off_centre_crop_matches_the_crop_of_the_projection(renderer, horse_path):
    mesh = load_mesh(horse_path)
    R = viewpoint_to_rotation(Viewpoint(80, 20, 10))
    t = np.array([1.2, -0.8, 5.0])
    uv = project_points(mesh.vertices, R, t, K.K)
    box = (uv[:, 0].min(), uv[:, 1].min(), np.ptp(uv[:, 0]), np.ptp(uv[:, 1]))
    ct = crop_transform(box, 160)
    res = renderer.render(mesh, R, t, ct.crop_intrinsics(K.K), style="grey")
    proj = rasterize(ct.image_to_crop(uv), mesh.faces, 160, 160)
    assert iou(res.mask, proj) > 0.98
    ys, xs = np.nonzero(res.mask)
    assert max(np.ptp(xs), np.ptp(ys)) >= 155  # the box's longer side fills the crop


def test_depth_is_camera_z_in_norm_units(renderer, tmp_path):
    trimesh.creation.box(extents=[2, 2, 2]).export(tmp_path / "cube.obj")
    cube = load_mesh(tmp_path / "cube.obj", up="z")  # radius sqrt(3): half-side 1/sqrt(3) after normalising
    res = renderer.render_viewpoint(cube, Viewpoint(0, 0, 0), 64, distance_radii=3.0)
    assert res.depth[32, 32] == pytest.approx(3.0 - 1 / np.sqrt(3), abs=1e-3)
    assert res.depth[0, 0] == 0 and not res.mask[0, 0]


def test_views_ring_turns_with_the_object(renderer, horse_path):
    mesh = load_mesh(horse_path)
    views, vps = renderer.render_views(mesh, 64)
    assert views.shape == (12, 64, 64, 3) and views.dtype == np.uint8
    assert [(v.elevation_deg, v.azimuth_deg) for v in vps[:7]] == [(0, a) for a in range(0, 360, 60)] + [(30, 0)]
    masks = views.max(axis=3) > 0
    for i in range(12):  # tight: the object's longer side fills the view
        ys, xs = np.nonzero(masks[i])
        assert max(np.ptp(xs), np.ptp(ys)) >= 60
    for i in range(5):  # neighbouring azimuths look different
        assert iou(masks[i], masks[i + 1]) < 0.9
    # the views are grey: no colour
    px = views[masks]
    assert np.abs(px.astype(int) - px.mean(axis=1, keepdims=True)).max() <= 2


def test_views_are_rotated_renders_of_the_mesh(renderer, horse_path):
    """View at azimuth a == the mesh turned by -a about +Z seen from azimuth 0."""
    mesh = load_mesh(horse_path)
    a = 60.0
    res_a = renderer.render_viewpoint(mesh, Viewpoint(a, 0, 0), 96, distance_radii=VIEW_DISTANCE)
    turned = load_mesh(horse_path)
    T = np.eye(4)
    T[:3, :3] = angle_to_rotation_z(-a)
    turned.trimesh.apply_transform(T)
    res_0 = renderer.render_viewpoint(turned, Viewpoint(0, 0, 0), 96, distance_radii=VIEW_DISTANCE)
    assert iou(res_a.mask, res_0.mask) > 0.97


def test_color_style_keeps_the_texture(renderer, horse_path):
    mesh = load_mesh(horse_path)
    res = renderer.render_viewpoint(mesh, Viewpoint(90, 10, 0), 128, style="color")
    px = res.color[res.mask].astype(float)
    brownish = (px[:, 0] > px[:, 2] + 20).mean()
    assert brownish > 0.5


def test_osmesa_fallback_renders_the_same_views(tmp_path, renderer, horse_path):
    """PFS_GL_PLATFORM=osmesa (the fallback without EGL) gives the same views as the default platform."""
    import os
    import subprocess
    import sys

    from PIL import Image

    env = {**os.environ, "PFS_GL_PLATFORM": "osmesa"}
    env.pop("PYOPENGL_PLATFORM", None)
    res = subprocess.run([sys.executable, "-m", "pfs_cli", "render-views", str(horse_path), "--out", str(tmp_path),
                          "--size", "192", "--azimuths", "0,90"], env=env, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    views, _ = renderer.render_views(load_mesh(horse_path), 192, elevations_deg=[0.0], azimuths_deg=[0.0, 90.0])
    for view, png in zip(views, sorted(tmp_path.glob("*.png"))):
        assert iou(np.asarray(Image.open(png)).max(axis=2) > 0, view.max(axis=2) > 0) > 0.95


def test_lighting_applies_to_one_render_only(renderer, horse_path):
    """``render(..., lighting=)`` changes the lights and material of that render; the next render without
    it is the default one again, pixel for pixel."""
    from pfs_cli.lighting import Light, Lighting

    mesh = load_mesh(horse_path)
    R, t, intr = viewpoint_to_rotation(Viewpoint(40, 15, 0)), np.array([0.0, 0.0, 3.0]), Intrinsics.from_fov(96, 96, 40.0)
    plain = renderer.render(mesh, R, t, intr, style="color").color
    default = Lighting.default("color")
    assert np.array_equal(renderer.render(mesh, R, t, intr, style="color", lighting=default).color, plain)
    dark = Lighting((0.05,) * 3, Light(0.2), Light(0.0))
    assert renderer.render(mesh, R, t, intr, style="color", lighting=dark).color.mean() < 0.6 * plain.mean()
    lamp = Lighting((0.05,) * 3, Light(0.2), Light(0.0), object_lights=(Light(4.0, (1.0, 0.9, 0.8), from_norm=(0, 0, 1)),),
                    roughness=0.3, metallic=0.2)
    lit = renderer.render(mesh, R, t, intr, style="color", lighting=lamp).color
    assert np.abs(lit.astype(int) - plain).mean() > 0.1 * plain.mean()
    assert np.array_equal(renderer.render(mesh, R, t, intr, style="color").color, plain)
    renderer.forget(mesh)
    assert np.array_equal(renderer.render(mesh, R, t, intr, style="color").color, plain)  # a fresh scene
    with pytest.raises(ValueError):
        Lighting((0.5,) * 3, Light(1.0), Light(1.0), object_lights=(Light(1.0),))  # an object light needs from_norm
