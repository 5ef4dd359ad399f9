"""The evaluation runner (pfs_cli.evaluate.runner), and the Predictor entry points it uses for
pre-cropped samples: predict_crops and embed_inputs (random-init weights: the poses mean nothing;
that these agree with predict and embed_mesh does)."""

import numpy as np
import pytest
import torch
from PIL import Image

from pfs_cli.evaluate.runner import Method, Sample, run


class _Recorder:
    """A stand-in predictor that records its calls; its estimate is the embedding it was given."""

    weights_id = {"name": "recorder", "sha256": "2" * 64}
    tta, tta_passes, refine, comparator_sha256 = False, 1, False, None

    def __init__(self):
        self.calls = []

    def predict(self, images, bboxes_xywh, embedding, intrinsics=None, top_k=3):
        self.calls.append(("predict", embedding, len(images)))
        return [embedding] * len(images)

    def predict_crops(self, crops, embeddings, top_k=3):
        self.calls.append(("crops", tuple(embeddings), len(crops)))
        return list(embeddings)


def test_photos_go_once_per_shape_crops_in_one_call_and_records_keep_the_stream_order():
    p = _Recorder()
    photos = [Sample(k, object(), (0, 0, 4, 4), None, shape) for k, shape in enumerate("abab")]
    crops = [Sample(k, torch.zeros(3, 4, 4), None, None, shape) for k, shape in enumerate("abab", start=4)]
    own = Method("own", p, {"a": "A", "b": "B"})
    swapped = Method("swapped", p, lambda key: key.upper(), shape_of=lambda s: "b" if s.shape == "a" else "a")
    done = []
    res = run([own, swapped], [photos, crops], lambda s, est, key: (est, key), progress=done.append)
    assert p.calls == [("predict", "A", 2), ("predict", "B", 2), ("predict", "B", 2), ("predict", "A", 2),
                       ("crops", ("A", "B", "A", "B"), 4), ("crops", ("B", "A", "B", "A"), 4)]
    assert list(res.records["own"]) == list(range(8)) and done == [4, 8] and res.n_samples == 8
    assert res.records["own"][1] == ("B", "b") and res.records["swapped"][1] == ("A", "a")
    assert set(res.predict_seconds) == {"own", "swapped"}
    with pytest.raises(ValueError, match="not both"):
        run([own], [photos[:1] + crops[:1]], lambda s, est, key: est)
    with pytest.raises(ValueError, match="twice"):
        run([own], [photos[:1], photos[:1]], lambda s, est, key: est)


@pytest.fixture(scope="module")
def predictor(tmp_path_factory):
    from pfs_cli.model import ModelConfig
    from pfs_cli.predict import Predictor
    from pfs_cli.weights import make_random_weights

    path = make_random_weights(tmp_path_factory.mktemp("w") / "mv.pt",
                               ModelConfig(resnet_width=8, image_size_px=64, view_size_px=32), seed=1)
    return Predictor(path, tta=2, refine=False)


def test_given_views_and_crops_agree_with_renders_and_photos(predictor, horse_path):
    from pfs_cli.mesh import load_mesh
    from pfs_cli.pose import Viewpoint

    p, mesh = predictor, load_mesh(horse_path)
    emb = p.embed_mesh(mesh)
    # the grid embed_mesh renders for 2 test-time passes (shifts 0 and 30 deg), given instead of rendered
    step, elevations = 30.0, sorted(set(p.config.view_elevations_deg))
    grid = p.renderer.render_view_list(mesh, [Viewpoint(a, e, 0.0) for e in elevations for a in np.arange(0, 360, step)],
                                       32, style="grey", tight=True).reshape(len(elevations), -1, 32, 32, 3)
    given = p.embed_inputs(mesh, view_grid=grid, view_az_step_deg=step, view_elevations_deg=elevations)
    assert np.array_equal(given.feature, emb.feature) and given.meta == emb.meta and given.feature.shape[0] == 2
    grey = p.embed_inputs(view_grid=grid[..., 0], view_az_step_deg=step, view_elevations_deg=elevations)
    assert np.array_equal(grey.feature, emb.feature) and grey.meta["mesh"] is None and p.mesh_for(grey) is None
    with pytest.raises(ValueError, match="view_grid"):
        p.embed_inputs(mesh, view_grid=grid[:, :, :16], view_az_step_deg=step, view_elevations_deg=elevations)

    # photos at the network's input size with whole-image boxes are their own crops
    rng = np.random.default_rng(0)
    photos = [Image.fromarray(rng.integers(0, 256, (64, 64, 3), dtype=np.uint8)) for _ in range(3)]
    a = p.predict(photos, [(0, 0, 64, 64)] * 3, emb, top_k=2)
    crops = torch.from_numpy(np.stack([np.asarray(im) for im in photos])).permute(0, 3, 1, 2).float() / 255.0
    b = p.predict_crops(crops, [emb, grey, emb], top_k=2)  # one embedding per crop
    assert len(b) == 3 and [e.frame for e in b] == ["allocentric"] * 3
    for x, y in zip(a, b):
        assert np.allclose(list(x.viewpoint.as_dict().values()), list(y.viewpoint.as_dict().values()), atol=1e-4)
        assert len(y.alternatives) == 2 and y.bbox == (0.0, 0.0, 64.0, 64.0)
    with pytest.raises(ValueError, match="one embedding per crop"):
        p.predict_crops(crops, [emb])
