"""Training the refinement's comparator: ranking tuples -> fine-tuned match-trunk blocks -> a weight set.

The comparator (:class:`pfs_cli.model.encoders.MatchComparator`) scores the renders of the refinement's polish
(:mod:`pfs_cli.refine`). It is trained to rank renders of the mesh at the true rotation above renders a few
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
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import shutil
import time
import types
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .atomic import append_jsonl, torch_save_atomic, write_atomic, write_text_atomic
from .errors import PfsError
from .pose import axis_angle_to_rotation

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
        from .model.encoders import MATCH_TRUNK_BLOCKS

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
    """The 19 rotations of a tuple (object to camera) and their angles from the truth (180 for the flips)."""
    rots, angs = [R_true], [0.0]
    for d in PERTURBATIONS_DEG:
        for _ in range(2):
            rots.append(axis_angle_to_rotation(rng.normal(size=3), d) @ R_true)
            angs.append(d)
    rots += [R_flip, axis_angle_to_rotation(rng.normal(size=3), FLIP_TURN_DEG) @ R_flip]
    angs += [180.0, 180.0]
    return rots, angs


class _TupleMaker:
    """Per process: the network, a grey renderer, the split's dataset and the mesh in use."""

    def __init__(self, cfg: ComparatorConfig, split: str):
        import torch

        from .data.corpora import load_manifests
        from .data.dataset import AugmentConfig, SampleDataset, cache_items
        from .refine import RefineConfig, Refiner
        from .render import Renderer
        from .weights import load_weights

        torch.set_num_threads(1)
        self.cfg, self.split = cfg, split
        self.model = load_weights(cfg.weights).model.eval()
        self.refiner = Refiner(self.model, Renderer(), RefineConfig())
        self.entries = {e.id: e for e in load_manifests(list(cfg.manifests))}
        items = cache_items(cfg.cache_dir, list(cfg.manifests), splits=(split,))
        aug = AugmentConfig(realism=2.0, azimuth_shift_deg=0.0, flip_prob=0.0, lowres_prob=cfg.lowres_prob)
        # the query only: the dataset composes no views
        mc = types.SimpleNamespace(**{**vars(self.model.config), "encoder": "none"})
        self.ds = SampleDataset(items, mc, aug, seed=cfg.seed + 100 * (split != "train"))
        self.mesh_id, self.mesh = None, None

    def grey112(self, images):
        import torch

        with torch.inference_mode():
            g = self.model.match_encoder.grey_input(images.float())
        return (g[:, 0] * 255).round().clamp(0, 255).numpy().astype(np.uint8)

    def make(self, keys: list[int]) -> dict:
        import torch

        from .mesh import load_mesh
        from .pose import Viewpoint, viewpoint_to_rotation
        from .refine import flipped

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
    write_atomic(path, lambda f: np.savez(f, **arrays), mode="wb")
    return {"chunk": Path(path).name, "tuples": len(keys), "seconds": round(time.time() - t0, 1)}


def _worker_init(lp_threads: int):
    os.environ.setdefault("LP_NUM_THREADS", str(lp_threads))
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")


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


# ---------------------------------------------------------------- fine-tuning


def ranking_metrics(scores, angles) -> dict:
    """How well scores [N, 19] rank a tuple's renders (angles [N, 19] from the truth, 0 = the truth)."""
    j = scores.argmax(1)
    top = angles.gather(1, j[:, None])[:, 0]
    out = {"top1_gt": float((top == 0).float().mean()), "top_within_5": float((top <= 5).float().mean()),
           "mean_top_angle": float(top.clamp(max=40).mean())}
    for d in (1.25, 2.5, 5.0, 10.0, 20.0, 180.0):  # the truth against each perturbation size
        m = angles == d
        out[f"gt>{d:g}"] = float((scores[:, :1] > scores)[m].float().mean()) if bool(m.any()) else float("nan")
    return {k: (None if math.isnan(v) else round(v, 4)) for k, v in out.items()}


CHECKPOINT_KEYS = ("epoch", "top", "opt", "log_scale", "rng", "best", "history")


def read_checkpoint(path: Path) -> dict:
    """A comparator run's ``checkpoint.pt``: tensors, numbers, strings and containers only.

    Loaded with ``weights_only=True`` (:func:`pfs_cli.weights.load_tensor_file`): a file holding
    any other Python object is refused with one line naming it, and nothing in it runs.
    """
    from .weights import load_tensor_file

    ck = load_tensor_file(path)
    if not isinstance(ck, dict) or not set(CHECKPOINT_KEYS) <= set(ck):
        raise ComparatorTrainError(f"{path}: not a comparator training checkpoint (expected "
                                      f"{', '.join(CHECKPOINT_KEYS)}); use a new --run-dir")
    return ck


def _frozen_maps(comparator, encoder, files, batch: int = 64):
    """The frozen part's maps [N, 20, C, h, w] (fp16) of each tuple's query (index 0) and renders, and the
    renders' angles [N, 19]."""
    import torch

    M, A = [], []
    for f in files:
        with np.load(f, allow_pickle=False) as d:
            imgs = np.concatenate([d["qimg"][:, None], d["rimg"]], 1)
            ang = d["ang"]
        n = len(imgs)
        flat = torch.from_numpy(imgs.reshape(-1, 1, *imgs.shape[-2:]))
        out = []
        with torch.inference_mode():
            for i in range(0, len(flat), batch):
                x = encoder.trunk_input_from_grey(flat[i:i + batch].float() / 255.0)
                out.append(comparator.bottom(encoder, x.contiguous(memory_format=torch.channels_last)).half()
                           .contiguous())
        m = torch.cat(out)
        M.append(m.view(n, 1 + RENDERS_PER_TUPLE, *m.shape[1:]))
        A.append(torch.from_numpy(ang))
    return torch.cat(M), torch.cat(A)


def _scores(comparator, encoder, maps):
    import torch

    n, k = maps.shape[:2]
    f = comparator.head(encoder, maps.flatten(0, 1).float()).view(n, k, -1)
    return torch.einsum("nd,nkd->nk", f[:, 0], f[:, 1:])


def _eval_scores(comparator, encoder, maps, batch: int = 100):
    import torch

    with torch.inference_mode():
        return torch.cat([_scores(comparator, encoder, maps[i:i + batch]) for i in range(0, len(maps), batch)])


def fine_tune(cfg: ComparatorConfig, train_files, val_files, log=print):
    """Fine-tune the copies (resumable from ``checkpoint.pt``). Returns (comparator with the best epoch's
    copies, its summary)."""
    import torch
    import torch.nn.functional as F

    from .model.encoders import MatchComparator
    from .weights import load_weights

    run = Path(cfg.run_dir)
    torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    model = load_weights(cfg.weights).model.eval()
    for p in model.parameters():
        p.requires_grad_(False)
    enc = model.match_encoder
    enc.net.to(memory_format=torch.channels_last)
    comp = MatchComparator.from_match_encoder(enc, cfg.first_block).eval()  # batch norm stays in eval mode
    t0 = time.time()
    Mt, At = _frozen_maps(comp, enc, train_files)
    Mv, Av = _frozen_maps(comp, enc, val_files)
    log(f"frozen maps: {len(Mt)} training and {len(Mv)} validation tuples, {time.time() - t0:.0f} s")
    start_metrics = ranking_metrics(_eval_scores(comp, enc, Mv), Av)
    params = list(comp.top.parameters())
    for p in params:
        p.requires_grad_(True)
    log_scale = torch.nn.Parameter(torch.tensor(3.0))
    opt = torch.optim.Adam(params + [log_scale], lr=cfg.lr)
    ckpt_path = run / "checkpoint.pt"
    first_epoch, best, history = 0, None, []
    if ckpt_path.is_file():
        ck = read_checkpoint(ckpt_path)
        comp.top.load_state_dict(ck["top"])
        opt.load_state_dict(ck["opt"])
        with torch.no_grad():
            log_scale.copy_(ck["log_scale"])
        torch.set_rng_state(ck["rng"])
        first_epoch, best, history = ck["epoch"] + 1, ck["best"], ck["history"]
        log(f"resumed after epoch {ck['epoch']}")
    target = F.softmax(-At / cfg.tau_deg, dim=1)
    n, k = len(Mt), cfg.renders_per_step
    for ep in range(first_epoch, cfg.epochs):
        perm = torch.randperm(n)
        total, t1 = 0.0, time.time()
        for i in range(0, max(n - cfg.batch_size + 1, 1), cfg.batch_size):
            idx = perm[i:i + cfg.batch_size]
            M, T = Mt[idx], target[idx]
            if k < RENDERS_PER_TUPLE:  # the query, the truth and a random subset of the other renders
                keep = torch.cat([torch.zeros(1, dtype=torch.long),
                                  1 + torch.randperm(RENDERS_PER_TUPLE - 1)[:k - 1]]).sort().values
                M, T = M[:, torch.cat([torch.zeros(1, dtype=torch.long), keep + 1])], T[:, keep]
                T = T / T.sum(1, keepdim=True)
            loss = -(T * F.log_softmax(_scores(comp, enc, M) * log_scale.exp(), 1)).sum(1).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
            total += float(loss.detach()) * len(idx)
        m = ranking_metrics(_eval_scores(comp, enc, Mv), Av)
        rec = {"epoch": ep, "loss": round(total / n, 5), "seconds": round(time.time() - t1, 1), "val": m}
        history.append(rec)
        append_jsonl(run / "log.jsonl", rec)
        log(f"epoch {ep}: loss {rec['loss']:.4f}, validation truth > 10 deg {m['gt>10']}, "
            f"mean top angle {m['mean_top_angle']} deg ({rec['seconds']:.0f} s)")
        if best is None or m["mean_top_angle"] < best["mean_top_angle"]:
            best = {"epoch": ep, "mean_top_angle": m["mean_top_angle"],
                    "top": {kk: v.detach().clone() for kk, v in comp.top.state_dict().items()}}
        torch_save_atomic({"epoch": ep, "top": comp.top.state_dict(), "opt": opt.state_dict(),
                            "log_scale": log_scale.detach(), "rng": torch.get_rng_state(), "best": best,
                            "history": history}, ckpt_path)
    comp.top.load_state_dict(best["top"])
    summary = {"best_epoch": best["epoch"], "history": history, "start": start_metrics,
               "trained": history[best["epoch"]]["val"], "train_tuples": len(Mt), "val_tuples": len(Mv)}
    return comp.eval(), summary


# ---------------------------------------------------------------- the whole run


def _check_setup(cfg: ComparatorConfig):
    from .data.dataset import cache_items
    from .refine import can_refine
    from .weights import WeightsError, load_weights, resolve_weights

    try:
        src = resolve_weights(cfg.weights)
        model = load_weights(src).model
    except WeightsError as e:
        raise ComparatorTrainError(str(e)) from None
    if not can_refine(model.config):
        raise ComparatorTrainError(f"{src}: the network has no EfficientNet match encoder (match_encoder "
                                   "'effnet_lite0'), so it does not refine and needs no comparator")
    for m in cfg.manifests:
        if not Path(m).is_file():
            raise ComparatorTrainError(f"{m}: no such corpus manifest")
    if not Path(cfg.cache_dir, "cache.json").is_file():
        raise ComparatorTrainError(f"{cfg.cache_dir}: not a sample cache (no cache.json); build one with "
                                   "`pfs data build-cache`")
    for split in cfg.splits:
        if not cache_items(cfg.cache_dir, list(cfg.manifests), splits=(split,)):
            raise ComparatorTrainError(f"{cfg.cache_dir}: no cached meshes of the '{split}' split of the "
                                       "manifests; the comparator needs both training and validation meshes")
    return src


def _copy_atomic(src: Path, dst: Path):
    def write(f):
        with open(src, "rb") as s:
            shutil.copyfileobj(s, f)

    write_atomic(dst, write, mode="wb")


def train_comparator(cfg: ComparatorConfig, log=print) -> dict:
    """Tuples, fine-tuning and the weight set (see the module doc). Resumable: run it again with the same
    config and it goes on from the chunks and the epoch it finished."""
    from .weights import COMPARATOR_KEY, file_sha256, manifest_path, read_manifest, save_comparator

    src = _check_setup(cfg)
    run = Path(cfg.run_dir)
    cfg_file = run / "config.json"
    if cfg_file.is_file():
        old = json.loads(cfg_file.read_text())
        if old != cfg.to_dict():
            diff = sorted(k for k in set(old) | set(cfg.to_dict()) if old.get(k) != cfg.to_dict().get(k))
            raise ComparatorTrainError(f"{run}: holds a run with another config ({', '.join(diff)} differ); "
                                       "use a new --run-dir, or the same options to resume")
    write_text_atomic(cfg_file, json.dumps(cfg.to_dict(), indent=2) + "\n")
    t0 = time.time()
    files = make_tuples(cfg, log)
    t_tuples = time.time() - t0
    train_files = [p for s, p in files if s == cfg.splits[0]]
    val_files = [p for s, p in files if s == cfg.splits[1]]
    comp, summary = fine_tune(cfg, train_files, val_files, log)
    # the weight set: a copy of the network and its manifest, the comparator beside it
    out = run / "weights" / src.name
    _copy_atomic(src, out)
    manifest = read_manifest(src)
    manifest.pop(COMPARATOR_KEY, None)
    write_text_atomic(manifest_path(out), json.dumps(manifest, indent=2) + "\n")
    provenance = {
        "kind": "trained",
        "trainer": "pfs train-comparator",
        "config": cfg.to_dict(),
        "start_weights": {"file": src.name, "sha256": file_sha256(src)},
        "data": {"tuples": f"{summary['train_tuples']} '{cfg.splits[0]}'-split and {summary['val_tuples']} "
                           f"'{cfg.splits[1]}'-split tuples of the cache (benchmarks/trials.md, session 11)",
                 "per_tuple": "a training-style query (realism 2) and 19 grey renders: the truth, 2 random-axis "
                              "turns each of 1.25-30 deg, the azimuth flip and the flip turned by 10 deg"},
        "best_epoch": summary["best_epoch"],
        "seconds": {"tuples": round(t_tuples, 1), "total": round(time.time() - t0, 1)},
    }
    metrics = {"validation_tuples": {"start": summary["start"], "trained": summary["trained"]}}
    cpath = save_comparator(comp, out, provenance, metrics)
    result = {"weights": str(out), "comparator": str(cpath), "best_epoch": summary["best_epoch"],
              "validation_tuples": metrics["validation_tuples"], "seconds": provenance["seconds"]}
    write_text_atomic(run / "metrics.json", json.dumps(result, indent=2) + "\n")
    return result
