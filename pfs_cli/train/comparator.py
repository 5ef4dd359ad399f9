"""Training the refinement's comparator: ranking tuples -> fine-tuned match-trunk blocks -> a weight set.

The comparator (:class:`pfs_cli.model.encoders.MatchComparator`) scores the renders of the refinement's polish
(:mod:`pfs_cli.predict.refine`). It is trained to rank renders of the mesh at the true rotation above renders a few
degrees off and above the azimuth flip, for queries composed as in training (benchmarks/trials.md, session 11).

``train_comparator(config)`` writes a run folder::

    <run_dir>/config.json                   the ComparatorConfig
    <run_dir>/tuples/{train,val}_NNN.npz    chunks of ranking tuples (atomic; a resumed run skips finished ones)
    <run_dir>/checkpoint.pt                 after every epoch (atomic): the copies, optimiser, best epoch so far
    <run_dir>/log.jsonl                     one line per chunk and per epoch
    <run_dir>/weights/<name>.pt, .json      a copy of the network and its manifest ...
    <run_dir>/weights/<name>.comparator.pt  ... with the comparator named in it (``refine_comparator``)

A tuple is one training-style query of a cached mesh of the split (realism 2, the training backgrounds,
low-resolution crops 30% of the time, no flip or shape shift) and 19 grey renders framed as the search frames
them: the truth, two random camera-frame axes at each of ``PERTURBATIONS_DEG``, the azimuth flip and the
flip turned by 10 deg. Stored are the match trunk's grey 112 px inputs (uint8). Tuple ``k`` of a split is
fixed by ``(seed, split, k)``, whatever the chunking and the number of workers.

Fine-tuning: the network's blocks before ``first_block`` are frozen and run once per image; copies of the
blocks from there on are trained (batch norm in eval mode) with a soft cross-entropy over each tuple's
renders, target proportional to exp(-angle / tau_deg). Each step scores the truth and ``renders_per_step - 1``
random others. The epoch kept is the one whose top-scored validation render lies closest to the truth.

Here: the config and the tuples; the fine-tuning and the whole run (:func:`train_comparator`):
:mod:`pfs_cli.train.comparator_tune`.
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pfs_cli.io import write_npz_atomic
from pfs_cli.errors import PfsError
from pfs_cli.pose import axis_angle_to_rotation

PERTURBATIONS_DEG = (1.25, 2.5, 5.0, 7.5, 10.0, 15.0, 20.0, 30.0)  # two random axes each
RENDERS_PER_TUPLE = 1 + 2 * len(PERTURBATIONS_DEG) + 2  # the truth, the turns, the flip and the flip turned
FLIP_TURN_DEG = 10.0


class ComparatorTrainError(PfsError):
    """A comparator training setup that cannot run; the message names the option or file."""


@dataclass(frozen=True)
class ComparatorConfig:
    """``pfs train-comparator``. Defaults: the recipe of the shipped comparator (benchmarks/trials.md, session 11)."""

    weights: str  # the pose network (id or .pt path) whose match trunk the comparator starts from
    cache_dir: str  # the sample cache (`pfs data build-cache`)
    manifests: tuple[str, ...]  # its corpus manifests (their splits pick the training / validation meshes)
    run_dir: str
    tuples: int = 8000  # training tuples (training-split meshes)
    val_tuples: int = 600  # validation tuples (validation-split meshes), for the epoch choice
    seed: int = 21
    first_block: int = 12  # copies of the match trunk's blocks first_block..14 are trained
    epochs: int = 3
    lr: float = 1e-4
    tau_deg: float = 2.5
    batch_size: int = 32
    renders_per_step: int = 10  # the truth and this many - 1 random others of the 19, per tuple and step
    workers: int = 2  # render processes for the tuples (spawn; 0 = in this process)
    threads: int = 2  # torch threads for the fine-tuning
    chunk_size: int = 250  # tuples per chunk file
    lowres_prob: float = 0.3
    render_distance_radii: float = 3.5  # the refinement's default (RefineConfig.distance_radii)
    splits: tuple[str, str] = field(default=("train", "val"))

    def __post_init__(self):
        from pfs_cli.model.encoders import MATCH_TRUNK_BLOCKS

        checks = [
            (self.tuples >= 1 and self.val_tuples >= 1, "tuples and val_tuples must be >= 1"),
            (self.epochs >= 1 and self.batch_size >= 1, "epochs and batch_size must be >= 1"),
            (1 <= self.first_block < MATCH_TRUNK_BLOCKS, f"first_block must be in 1..{MATCH_TRUNK_BLOCKS - 1}"),
            (2 <= self.renders_per_step <= RENDERS_PER_TUPLE, f"renders_per_step must be in 2..{RENDERS_PER_TUPLE}"),
            (self.lr > 0 and self.tau_deg > 0, "lr and tau_deg must be positive"),
            (self.workers >= 0 and self.threads >= 1 and self.chunk_size >= 1,
             "workers >= 0, threads >= 1 and chunk_size >= 1 are needed"),
            (0.0 <= self.lowres_prob <= 1.0, "lowres_prob must be in [0, 1]"),
            (bool(self.manifests), "at least one corpus manifest is needed"),
        ]
        for ok, msg in checks:
            if not ok:
                raise ComparatorTrainError(f"train-comparator: {msg}")

    def to_dict(self) -> dict:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(self).items()}


# ---------------------------------------------------------------- tuples


def tuple_rotations(R_true: np.ndarray, R_flip: np.ndarray, rng) -> tuple[list[np.ndarray], list[float]]:
    """The 19 rotations of a tuple (each an ``R_norm2cam``, as ``R_true`` and ``R_flip``) and their angles from
    the truth (180 for the flips)."""
    rots, angs = [R_true], [0.0]
    for turn_deg in PERTURBATIONS_DEG:
        for _ in range(2):
            rots.append(axis_angle_to_rotation(rng.normal(size=3), turn_deg) @ R_true)
            angs.append(turn_deg)
    rots += [R_flip, axis_angle_to_rotation(rng.normal(size=3), FLIP_TURN_DEG) @ R_flip]
    angs += [180.0, 180.0]
    return rots, angs


class _TupleMaker:
    """Per process: the network, a grey renderer, the split's dataset and the mesh in use."""

    def __init__(self, cfg: ComparatorConfig, split: str):
        import torch

        from pfs_cli.data.corpora import load_manifests
        from pfs_cli.data.dataset import AugmentConfig, SampleDataset, cache_items
        from pfs_cli.predict.refine import RefineConfig, Refiner
        from pfs_cli.render import Renderer
        from pfs_cli.weights import load_weights

        torch.set_num_threads(1)
        self.cfg, self.split = cfg, split
        self.model = load_weights(cfg.weights).model.eval()
        self.refiner = Refiner(self.model, Renderer(), RefineConfig())
        self.entries = {e.id: e for e in load_manifests(list(cfg.manifests))}
        items = cache_items(cfg.cache_dir, list(cfg.manifests), splits=(split,))
        aug = AugmentConfig(realism=2.0, azimuth_shift_deg=0.0, flip_prob=0.0, lowres_prob=cfg.lowres_prob)
        # the query only: the dataset composes no views (the shape-less encoder needs no view fusion either)
        mc = dataclasses.replace(self.model.config, encoder="none", fusion="concat", match_skip=False,
                                 match_encoder="views")
        self.ds = SampleDataset(items, mc, aug, seed=cfg.seed + 100 * (split != "train"))
        self.mesh_id, self.mesh = None, None

    def grey112(self, images):
        import torch

        with torch.inference_mode():
            g = self.model.match_encoder.grey_input(images.float())
        return (g[:, 0] * 255).round().clamp(0, 255).numpy().astype(np.uint8)

    def make(self, keys: list[int]) -> dict:
        import torch

        from pfs_cli.mesh import load_mesh
        from pfs_cli.pose import Viewpoint, viewpoint_to_rotation
        from pfs_cli.predict.refine import flipped

        ds = self.ds
        # in mesh order, so that each mesh is loaded once per chunk
        order = sorted(keys, key=lambda k: (ds.draw_params(np.random.default_rng([ds.seed, k]))["item"], k))
        out = {k: None for k in keys}
        for k in order:
            s = ds[k]
            item = ds.items[int(s["mesh_index"])]
            if item.id != self.mesh_id:
                self.refiner.renderer.close()
                e = self.entries[item.id]
                self.mesh, self.mesh_id = load_mesh(e.path, up=e.up), item.id
            vp = Viewpoint(*map(float, s["angles_deg"]))
            rng = np.random.default_rng([self.cfg.seed, int(k), int(self.split == "train")])
            rots, angs = tuple_rotations(viewpoint_to_rotation(vp), viewpoint_to_rotation(flipped(vp)), rng)
            crops = self.refiner.render_crops(self.mesh, rots, self.cfg.render_distance_radii)
            out[k] = (self.grey112(torch.as_tensor(s["image"])[None])[0], self.grey112(crops), angs, item.id)
        rows = [out[k] for k in keys]
        return {"qimg": np.stack([r[0] for r in rows]), "rimg": np.stack([r[1] for r in rows]),
                "ang": np.array([r[2] for r in rows], np.float32), "ids": np.array([r[3] for r in rows]),
                "keys": np.array(keys, np.int64)}


_MAKERS: dict = {}


def _chunk_task(cfg_dict: dict, split: str, keys: list[int], path: str) -> dict:
    cfg = ComparatorConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in cfg_dict.items()})
    # one maker per process and setup (the fields the tuples depend on)
    key = (split, cfg.weights, cfg.cache_dir, cfg.manifests, cfg.seed, cfg.lowres_prob, cfg.render_distance_radii)
    maker = _MAKERS.get(key)
    if maker is None:
        maker = _MAKERS[key] = _TupleMaker(cfg, split)
    t0 = time.time()
    arrays = maker.make(keys)
    write_npz_atomic(path, arrays, compressed=False)
    return {"chunk": Path(path).name, "tuples": len(keys), "seconds": round(time.time() - t0, 1)}


def _worker_init(lp_threads: int):
    os.environ.setdefault("LP_NUM_THREADS", str(lp_threads))  # before the GL import (spawn: a fresh process)


def chunk_plan(cfg: ComparatorConfig) -> list[tuple[str, list[int], Path]]:
    """(split, keys, file) of every chunk of tuples."""
    tdir = Path(cfg.run_dir) / "tuples"
    plan = []
    for split, n in ((cfg.splits[0], cfg.tuples), (cfg.splits[1], cfg.val_tuples)):
        for c, start in enumerate(range(0, n, cfg.chunk_size)):
            plan.append((split, list(range(start, min(start + cfg.chunk_size, n))), tdir / f"{split}_{c:03d}.npz"))
    return plan


def make_tuples(cfg: ComparatorConfig, log=print) -> list[tuple[str, Path]]:
    """Write every chunk not yet on disk (in ``cfg.workers`` spawn processes); returns (split, file) of all."""
    import concurrent.futures as cf
    import multiprocessing as mp

    plan = chunk_plan(cfg)
    todo = [(s, k, p) for s, k, p in plan if not p.is_file()]
    if len(todo) < len(plan):
        log(f"tuples: {len(plan) - len(todo)} of {len(plan)} chunks already written")
    cd = cfg.to_dict()
    if cfg.workers == 0:
        for s, k, p in todo:
            log(json.dumps(_chunk_task(cd, s, k, str(p))))
    elif todo:
        ctx = mp.get_context("spawn")  # never fork after a GL context exists
        try:
            with cf.ProcessPoolExecutor(cfg.workers, mp_context=ctx, initializer=_worker_init,
                                        initargs=(1,)) as ex:
                futs = [ex.submit(_chunk_task, cd, s, k, str(p)) for s, k, p in todo]
                for f in cf.as_completed(futs):
                    log(json.dumps(f.result()))
        except cf.process.BrokenProcessPool:
            done = sum(p.is_file() for _, _, p in plan)
            raise ComparatorTrainError(f"a render worker died ({done} of {len(plan)} chunks written); run the same "
                                       "command again to go on from there") from None
    return [(s, p) for s, _, p in plan]
