"""The evaluation runner: any predictor on a stream of (image, box, truth) samples, scored one by one.

Both evaluations go through :func:`run`: the BOP harness (:mod:`pfs_cli.evaluate.bop`: photos, boxes
and intrinsics) and the synthetic test set (:mod:`pfs_cli.evaluate.synthetic`: crops that are already
the network's input). The caller decides what a sample is and how it is scored; the runner does the
part that is the same for every evaluation: one embedding per sample from its method, the predictor's
calls, the count check, the timing and the order of the records.

* A :class:`Sample` is a photo (a PIL image) with the object's box and the image's intrinsics, or a
  crop (a float tensor [3, S, S] in [0, 1] at the network's input size, ``bbox_xywh`` None). ``truth``
  is whatever the scorer reads; ``shape`` is the key of the object's own embedding.
* A :class:`Method` is a predictor (:class:`EvalPredictor`; :class:`pfs_cli.predict.Predictor` is one)
  with its embeddings (a mapping, or a function key -> embedding) and which embedding each sample gets
  (its own by default; another object's for a random-shape baseline).
* Batches are the caller's (it reads each photo once and bounds memory). In each batch, per method:
  photos go to ``predictor.predict`` once per embedding (the samples of one shape together, in the
  order they first appear); crops go to ``predictor.predict_crops`` in one call, one embedding per crop,
  so a batch of crops of several meshes runs through the network as one batch.
* ``score(sample, estimate, shape_key) -> record`` runs as each batch is done (the batch's images are
  then let go); :func:`run` returns the records of each method keyed by ``sample.key``, in stream order.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Hashable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Protocol


class EvalPredictor(Protocol):
    """What the evaluations use of a predictor (:class:`pfs_cli.predict.Predictor`; tests use stand-ins)."""

    weights_id: dict  # {"name", "sha256", ...}: recorded in the summaries
    tta: bool  # test-time augmentation on (more than one pass)
    tta_passes: int
    refine: bool  # render-and-compare refinement on
    comparator_sha256: str | None  # the refinement's comparator, or None
    config: Any  # the model config (ModelConfig): its crop_context is recorded

    def embed_mesh(self, mesh) -> Any: ...

    def predict(self, images, bboxes_xywh, embedding, intrinsics=None, top_k: int = 3) -> list: ...

    def predict_crops(self, crops, embeddings, top_k: int = 3) -> list: ...  # only for crop samples


@dataclass(frozen=True)
class Sample:
    """One thing to predict and score."""

    key: Hashable  # unique in the stream: the record's key
    image: Any  # a photo (PIL image), or a crop: float tensor [3, S, S] in [0, 1] at the network's input
    bbox_xywh: tuple | None  # the object's box in the photo (pixels); None for a crop
    truth: Any  # what the scorer reads (a BopInstance, the true angles, ...)
    shape: Hashable  # the key of the object's own embedding
    intrinsics: Any = None  # pfs_cli.camera.Intrinsics of the photo, or None


@dataclass
class Method:
    """A predictor under evaluation, the embeddings it predicts with, and which one each sample gets."""

    name: str
    predictor: EvalPredictor
    embeddings: Mapping | Callable[[Hashable], Any]  # shape key -> embedding
    # sample -> the key of the embedding it is given (default: its own, ``sample.shape``)
    shape_of: Callable[[Sample], Hashable] | None = None

    def shape_key(self, sample: Sample) -> Hashable:
        return sample.shape if self.shape_of is None else self.shape_of(sample)

    def embedding(self, key: Hashable):
        return self.embeddings[key] if isinstance(self.embeddings, Mapping) else self.embeddings(key)


# score(sample, estimate, shape key) -> the sample's record
ScoreFn = Callable[[Sample, Any, Hashable], Any]


@dataclass
class RunResult:
    records: dict[str, dict]  # method name -> {sample key: record}, in stream order
    predict_seconds: dict[str, float]  # method name -> seconds in the predictor's calls
    score_seconds: float  # seconds in score
    n_samples: int


def predict_batch(method: Method, samples: Sequence[Sample], top_k: int = 1) -> list:
    """The estimates of ``method`` for a batch of samples (all photos, or all crops), in batch order."""
    keys = [method.shape_key(s) for s in samples]
    crops = [s.bbox_xywh is None for s in samples]
    if any(crops) and not all(crops):
        raise ValueError("a batch holds photos with boxes or crops, not both")
    p = method.predictor
    if samples and all(crops):
        import torch

        ests = list(p.predict_crops(torch.stack([s.image for s in samples]), [method.embedding(k) for k in keys],
                                    top_k=top_k))
        if len(ests) != len(samples):
            raise RuntimeError(f"predictor {method.name!r} returned {len(ests)} estimates for {len(samples)} crops")
        return ests
    groups: dict[Hashable, list[int]] = {}
    for i, k in enumerate(keys):
        groups.setdefault(k, []).append(i)
    out: list = [None] * len(samples)
    for k, idx in groups.items():
        ests = list(p.predict([samples[i].image for i in idx], [samples[i].bbox_xywh for i in idx],
                              method.embedding(k), intrinsics=[samples[i].intrinsics for i in idx], top_k=top_k))
        if len(ests) != len(idx):
            raise RuntimeError(f"predictor {method.name!r} returned {len(ests)} estimates for {len(idx)} boxes")
        for i, e in zip(idx, ests):
            out[i] = e
    return out


def run(methods: Sequence[Method], batches: Iterable[Sequence[Sample]], score: ScoreFn, *, top_k: int = 1,
        progress: Callable[[int], None] | None = None) -> RunResult:
    """Every method on every sample of ``batches``, each estimate scored by ``score`` as its batch is done.

    ``progress(n_done)`` is called after each batch with the number of samples done so far."""
    names = [m.name for m in methods]
    if len(set(names)) != len(names):
        raise ValueError(f"method names must differ, got {names}")
    records: dict[str, dict] = {m.name: {} for m in methods}
    predict_s = {m.name: 0.0 for m in methods}
    score_s, done = 0.0, 0
    for batch in batches:
        batch = list(batch)
        for m in methods:
            t0 = time.perf_counter()
            ests = predict_batch(m, batch, top_k)
            predict_s[m.name] += time.perf_counter() - t0
            t0 = time.perf_counter()
            for s, e in zip(batch, ests):
                if s.key in records[m.name]:
                    raise ValueError(f"sample key {s.key!r} appears twice")
                records[m.name][s.key] = score(s, e, m.shape_key(s))
            score_s += time.perf_counter() - t0
        done += len(batch)
        if progress:
            progress(done)
    return RunResult(records, predict_s, score_s, done)
