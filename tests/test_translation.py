"""The translation's refinement (pfs_cli/predict/translation.py) on real renders: a mesh composited over a
background at a known pose, its box cut short as an occluder would cut it; the box's fit is then too far and
off-centre, and sliding the outline over the photo's edges brings it back."""

from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

from pfs_cli.camera import (Intrinsics, bbox_center, egocentric_to_allocentric, mask_to_bbox, place_in_box,
                            ray_direction)
from pfs_cli.data.backgrounds import background
from pfs_cli.mesh import load_mesh
from pfs_cli.pose import Viewpoint, viewpoint_to_rotation
from pfs_cli.predict.translation import TranslationConfig, contour_points, refine_translation

INTR = Intrinsics(600.0, 600.0, 320.0, 240.0, 640, 480)


def _scene(renderer, mesh, vp: Viewpoint, t_norm2cam, seed: int):
    """A 640x480 photo of the mesh at an egocentric pose over smooth noise, and its mask."""
    R = viewpoint_to_rotation(vp)
    res = renderer.render(mesh, R, np.asarray(t_norm2cam, float), INTR)
    rng = np.random.default_rng(seed)
    bg = background(rng, 480, 640, "test").astype(np.float32)  # a held-out background family of the training sets
    img = np.where(res.mask[..., None], res.color.astype(np.float32), bg)
    img = img + rng.normal(0, 3, img.shape)  # camera noise
    return Image.fromarray(img.clip(0, 255).astype(np.uint8)), R, res.mask


@pytest.mark.parametrize("vp, cut, seed", [(Viewpoint(30, 20, 0), 0.10, 3), (Viewpoint(120, 10, 15), 0.08, 4),
                                           (Viewpoint(300, 35, -10), 0.12, 5)])
def test_a_box_cut_short_gets_its_depth_back_from_the_edges(renderer, horse_path, vp, cut, seed):
    mesh = load_mesh(horse_path).simplified()
    t_true = np.array([0.3, -0.2, 9.0])  # norm units (bounding-sphere radii): the horse about 130 px tall
    image, R_true, mask = _scene(renderer, mesh, vp, t_true, seed)
    x, y, w, h = mask_to_bbox(mask)
    box = (x, y, w * (1 - cut), h)  # an occluder takes the right side of the outline
    # the box's fit, with the true rotation (as seen from the box's ray): too far and off to the left
    R_allo = egocentric_to_allocentric(R_true, ray_direction(bbox_center(box), INTR.K))
    R_n, t_box = place_in_box(mesh, R_allo, box, INTR)
    r = refine_translation(image, mesh, R_n, t_box, INTR, renderer, box)
    err_box, err_ref = np.linalg.norm(t_box - t_true), np.linalg.norm(r.t_norm2cam - t_true)
    dz_box, dz_ref = abs(t_box[2] - t_true[2]) / t_true[2], abs(r.t_norm2cam[2] - t_true[2]) / t_true[2]
    assert dz_box > 0.03  # the cut box puts it >3% too far
    assert r.kept and r.score > r.start_score
    # the prior (sigma 4% in scale) holds it back from a far jump: at least 30% closer, in depth and in all
    assert dz_ref < 0.7 * dz_box and err_ref < 0.7 * err_box, (dz_box, dz_ref, err_box, err_ref)


def test_a_photo_without_edges_keeps_the_box_fit(renderer, horse_path):
    mesh = load_mesh(horse_path).simplified()
    R = viewpoint_to_rotation(Viewpoint(30, 20, 0))
    t = np.array([0.0, 0.0, 9.0])
    box = mask_to_bbox(renderer.render(mesh, R, t, INTR, depth_only=True).mask)
    flat = Image.new("RGB", (640, 480), (128, 128, 128))
    r = refine_translation(flat, mesh, R, t, INTR, renderer, box)
    assert not r.kept and np.array_equal(r.t_norm2cam, t)


def test_the_photo_border_is_not_an_edge(renderer, horse_path):
    """A box at the photo's corner: the crop around it leaves the photo, and the fill there is no outline to snap to."""
    mesh = load_mesh(horse_path).simplified()
    R = viewpoint_to_rotation(Viewpoint(30, 20, 0))
    t = np.array([0.0, 0.0, 9.0])
    box = mask_to_bbox(renderer.render(mesh, R, t, INTR, depth_only=True).mask)
    # the same flat grey photo, cut so that the object's box touches its top-left corner
    flat = Image.new("RGB", (640 - int(box[0]) + 2, 480 - int(box[1]) + 2), (128, 128, 128))
    intr = Intrinsics(INTR.fx, INTR.fy, INTR.cx - box[0] + 2, INTR.cy - box[1] + 2, flat.width, flat.height)
    r = refine_translation(flat, mesh, R, t, intr, renderer, (2, 2, box[2], box[3]))
    assert not r.kept and r.score == 0.0 and np.array_equal(r.t_norm2cam, t)


def test_contour_points_lie_on_the_outline_with_outward_normals():
    mask = np.zeros((64, 64), bool)
    mask[16:48, 20:44] = True
    pts, normals = contour_points(mask, 400)
    inside = mask[np.clip(pts[:, 1].astype(int), 0, 63), np.clip(pts[:, 0].astype(int), 0, 63)]
    assert 0.2 < inside.mean() < 0.8  # a band across the outline
    centre = np.array([31.5, 31.5])
    assert ((pts - centre) * normals).sum(axis=1).min() > 0  # every normal points away from the inside
    assert contour_points(np.zeros((64, 64), bool), 400) is None
    assert TranslationConfig().max_scale > 0
