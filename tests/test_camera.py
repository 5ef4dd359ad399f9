"""Camera frames, crops, allocentric <-> egocentric."""

import numpy as np
import pytest
from PIL import Image

from pfs_cli.camera import (
    Intrinsics,
    allocentric_to_egocentric,
    crop_transform,
    egocentric_to_allocentric,
    mask_to_bbox,
    network_crop_box,
    opencv_to_opengl,
    project_points,
    ray_direction,
    translation_on_ray,
    validate_bbox,
    virtual_to_camera_rotation,
)
from pfs_cli.images import resize_and_pad
from pfs_cli.pose import Viewpoint, viewpoint_to_rotation


def test_opencv_to_opengl_flips_y_and_z_and_is_its_own_inverse():
    R = viewpoint_to_rotation(Viewpoint(40, 10, 5))
    t = np.array([0.1, 0.2, 3.0])
    R_gl, t_gl = opencv_to_opengl(R, t)
    assert np.allclose(R_gl[0], R[0]) and np.allclose(R_gl[1:], -R[1:])
    assert np.allclose(t_gl, [0.1, -0.2, -3.0])  # in front of an OpenGL camera means negative z
    R2, t2 = opencv_to_opengl(R_gl, t_gl)
    assert np.allclose(R2, R) and np.allclose(t2, t)


def test_crop_transform_centres_the_box_and_fills_the_longer_side():
    ct = crop_transform((100, 50, 80, 40), 224)
    (u0, v0), (u1, v1) = ct.image_to_crop(np.array([[100, 50], [180, 90]]))
    assert (u0, u1) == pytest.approx((0, 224))
    assert (v0 + v1) / 2 == pytest.approx(112) and v1 - v0 == pytest.approx(112)
    assert np.allclose(ct.crop_to_image(ct.image_to_crop(np.array([[3.0, 4.0]]))), [[3, 4]])


def test_crop_intrinsics_project_like_the_crop_of_the_image():
    K = Intrinsics(500, 510, 320, 240, 640, 480)
    ct = crop_transform((400, 300, 120, 90), 128)
    pts = np.random.default_rng(0).normal(size=(50, 3)) + [0, 0, 6]
    R, t = np.eye(3), np.zeros(3)
    direct = project_points(pts, R, t, ct.crop_intrinsics(K.K).K)
    via_image = ct.image_to_crop(project_points(pts, R, t, K.K))
    assert np.allclose(direct, via_image)


def test_resize_and_pad_puts_pixels_where_crop_transform_says():
    img = np.zeros((120, 200, 3), np.uint8)
    img[40:60, 90:130] = 255  # a 40 x 20 white block
    box = (80, 30, 60, 40)
    crop = np.asarray(resize_and_pad(Image.fromarray(img), box, 96))
    ct = crop_transform(box, 96)
    white = mask_to_bbox(crop[..., 0] > 127)
    (u0, v0), (u1, v1) = ct.image_to_crop(np.array([[90, 40], [130, 60]]))
    assert white == pytest.approx((u0, v0, u1 - u0, v1 - v0), abs=1.01)
    # outside the box (above and below it, inside the square) is padding
    assert crop[:10].max() == 0 and crop[-10:].max() == 0


def test_resize_and_pad_fills_outside_the_image_with_zero():
    img = Image.new("RGB", (50, 50), (200, 100, 50))
    crop = np.asarray(resize_and_pad(img, (30, 30, 40, 40), 40))
    assert crop[5, 5].tolist() == [200, 100, 50] and crop[35, 35].tolist() == [0, 0, 0]


def test_network_crop_box_is_the_box_or_a_square_around_its_centre():
    box = (100, 50, 40, 80)
    assert network_crop_box(box, 0.0) == box
    x, y, w, h = network_crop_box(box, 1.25)
    assert w == h == pytest.approx(100) and (x + w / 2, y + h / 2) == pytest.approx((120, 90))


def test_predictor_crop_holds_context_when_the_model_was_trained_with_it():
    """A tall box: the paper's framing pads its sides with zeros; a crop_context model sees the image there."""
    from types import SimpleNamespace

    from pfs_cli.model import ModelConfig
    from pfs_cli.predict import Predictor

    img = Image.new("RGB", (200, 200), (90, 150, 210))
    box = (80, 40, 40, 120)
    tight = Predictor.crops(SimpleNamespace(config=ModelConfig(crop_context=0.0)), [img], [box])[0].numpy()
    context = Predictor.crops(SimpleNamespace(config=ModelConfig(crop_context=1.125)), [img], [box])[0].numpy()
    assert tight.shape == context.shape == (3, 128, 128)
    assert tight[:, :, :20].max() == 0 and tight[:, 60, 64] == pytest.approx([90 / 255, 150 / 255, 210 / 255])
    assert context.min() == pytest.approx(90 / 255)  # no padding: the square lies inside the image
    whole = (0, 0, 200, 200)  # a photo without a box: taken as framed, no frame of zeros added around it
    full = Predictor.crops(SimpleNamespace(config=ModelConfig(crop_context=1.125)), [img], [whole])[0].numpy()
    assert full.min() == pytest.approx(90 / 255)
    with pytest.raises(ValueError, match="crop_context"):
        ModelConfig(crop_context=0.2)


def test_virtual_camera_turns_the_optical_axis_onto_the_ray():
    K = Intrinsics(500, 500, 320, 240, 640, 480).K
    ray = ray_direction((600, 50), K)
    Rv = virtual_to_camera_rotation(ray)
    assert np.allclose(Rv @ [0, 0, 1], ray)
    assert np.allclose(virtual_to_camera_rotation(ray_direction((320, 240), K)), np.eye(3))
    R_allo = viewpoint_to_rotation(Viewpoint(100, 20, 10))
    assert np.allclose(egocentric_to_allocentric(allocentric_to_egocentric(R_allo, ray), ray), R_allo)


def test_allocentric_pose_looks_the_same_anywhere_on_the_image():
    """The same allocentric rotation, placed on two rays, projects to shapes equal up to a shift (small objects)."""
    K = Intrinsics(2000, 2000, 1000, 1000, 2000, 2000).K
    pts = np.random.default_rng(1).normal(size=(30, 3)) * 0.02
    R_allo = viewpoint_to_rotation(Viewpoint(30, 15, 0))
    shapes = []
    for uv in [(1000, 1000), (1700, 300)]:
        ray = ray_direction(uv, K)
        uv_p = project_points(pts, allocentric_to_egocentric(R_allo, ray), translation_on_ray(ray, 10.0), K)
        shapes.append(uv_p - uv_p.mean(axis=0))
    # not exact (perspective), but far closer than the egocentric rotation reused on the off-centre ray
    ego_same = project_points(pts, R_allo, translation_on_ray(ray_direction((1700, 300), K), 10.0), K)
    assert np.abs(shapes[0] - shapes[1]).max() < 0.5 * np.abs(shapes[0] - (ego_same - ego_same.mean(axis=0))).max()


def test_validate_bbox_rejects_bad_boxes():
    assert validate_bbox([1, 2, 30, 40], 100, 100) == (1, 2, 30, 40)
    for bad in ([1, 2, 3], [0, 0, 0, 10], [200, 0, 10, 10], [0, 0, float("nan"), 5], "a,b"):
        with pytest.raises(ValueError):
            validate_bbox(bad, 100, 100)
