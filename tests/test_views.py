"""The view rings: which view of a layout a viewpoint is nearest (pure geometry, no renders; the view
selection is checked against fresh renders in tests/test_cache.py)."""

import numpy as np

from pfs_cli.model import PAPER_VIEW_AZIMUTHS_DEG as AZ, PAPER_VIEW_ELEVATIONS_DEG as EL
from pfs_cli.views import nearest_view_index, view_targets


def test_nearest_view_index_picks_the_closest_camera():
    angles = np.array([[0, 0, 0], [55, 5, 10], [185, 28, -5], [340, 40, 0], [299, -10, 90]], np.float32)
    assert nearest_view_index(angles, AZ, EL).tolist() == [0, 1, 9, 6, 5]


def test_view_targets_soft_and_one_hot():
    angles = np.array([[0, 0, 0], [30, 0, 0], [0, 15, 0], [185, 28, -5]], np.float32)
    hard = view_targets(angles, AZ, EL, 0.0)
    assert np.allclose(hard.sum(1), 1) and hard.argmax(1).tolist() == nearest_view_index(angles, AZ, EL).tolist()
    soft = view_targets(angles, AZ, EL, 20.0)
    assert np.allclose(soft.sum(1), 1) and soft[0].argmax() == 0 and soft[0, 0] > 0.7
    # half-way between two views (azimuth 0 and 60 at elevation 0; elevation 0 and 30 at azimuth 0): an even split
    assert abs(soft[1, 0] - soft[1, 1]) < 1e-6 and soft[1, 0] > 0.3 and soft[1].argmax() in (0, 1)
    assert abs(soft[2, 0] - soft[2, 6]) < 1e-6 and soft[2, 0] > 0.3
