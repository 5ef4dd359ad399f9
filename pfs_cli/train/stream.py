"""The training data stream: the datasets of a run and the keys each step and process draws.

Training sample ``n`` (counted over the whole run and all processes) is ``SampleDataset[n]``, fixed by
``(seed, n)``: step ``s`` of a global batch ``B`` uses keys ``s*B .. s*B+B-1``, rank ``r`` of ``W`` takes
its ``B/W`` share. A resumed run therefore continues the very same stream, and a ``W``-process run sees
the same samples per step as a 1-process run.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from .config import TrainConfig, TrainError


class KeyedDataset:
    """``ds[(key, realism)]``: a SampleDataset sample at a per-sample realism level (for the curriculum)."""

    def __init__(self, ds):
        self.ds = ds

    def __len__(self):
        return len(self.ds)

    def __getitem__(self, kr):
        k, realism = kr
        ds = self.ds
        if ds.aug.realism != realism:
            ds.aug = dataclasses.replace(ds.aug, realism=float(realism))
        return ds[int(k)]


class StreamSampler:
    """Keys of steps ``start..steps-1`` for one rank (see the module doc)."""

    def __init__(self, cfg: TrainConfig, start_step: int, rank: int, world: int):
        self.cfg, self.start, self.rank, self.world = cfg, start_step, rank, world
        self.per_rank = cfg.batch_size // world

    def __iter__(self):
        B = self.cfg.batch_size
        for s in range(self.start, self.cfg.steps):
            lv = self.cfg.realism_at(s)
            for i in range(self.per_rank):
                yield (s * B + self.rank * self.per_rank + i, lv)

    def __len__(self):
        return (self.cfg.steps - self.start) * self.per_rank


def collate_samples(batch):
    """Stack a list of samples (dicts of arrays) into a dict of tensors."""
    import torch

    out = {}
    for k in batch[0]:
        out[k] = torch.as_tensor(np.stack([b[k] for b in batch]))
    return out


# CacheConfig fields the training samples of every cache must share: the dataset indexes all view grids
# with the first cache's geometry.
_GRID_FIELDS = ("view_size_px", "view_az_step_deg", "view_elevations_deg")


def _check_same_grid(cc, other, other_dir: str, cache_dir: str) -> None:
    for f in _GRID_FIELDS:
        if getattr(cc, f) != getattr(other, f):
            raise TrainError(f"extra_cache_dirs: {other_dir} has {f} {getattr(other, f)}, {cache_dir} has "
                             f"{getattr(cc, f)}; the caches must share the view grid")


def make_datasets(cfg: TrainConfig, model_config):
    from pfs_cli.data.cache import load_cache_config
    from pfs_cli.data.dataset import AugmentConfig, SampleDataset, cache_items

    if not cfg.manifests:
        raise TrainError("no manifests given: set manifests (the corpus JSON files the cache was built from)")
    cc = load_cache_config(cfg.cache_dir)
    try:
        aug = AugmentConfig(**{**cfg.augment, "realism": cfg.realism_at(0)})
    except TypeError as e:
        raise TrainError(f"bad augment option: {e}") from None
    train_items = cache_items(cfg.cache_dir, cfg.manifests, tuple(cfg.train_splits))
    if not train_items:
        raise TrainError(f"{cfg.cache_dir}: no cached meshes in splits {cfg.train_splits}; build the cache first")
    for extra in cfg.extra_cache_dirs:
        _check_same_grid(cc, load_cache_config(extra), extra, cfg.cache_dir)
        more = cache_items(extra, cfg.manifests, tuple(cfg.train_splits))
        if not more:
            raise TrainError(f"{extra}: no cached meshes in splits {cfg.train_splits}; build the cache first")
        train_items += more
    train_ds = SampleDataset(train_items, model_config, aug, seed=cfg.seed, length=cfg.steps * cfg.batch_size,
                             cache_config=cc, group_size=cfg.group_size)
    val_ds = None
    if cfg.val_splits and cfg.val_samples > 0:
        val_items = cache_items(cfg.cache_dir, cfg.manifests, tuple(cfg.val_splits))
        if val_items:
            val_aug = dataclasses.replace(aug, realism=cfg.val_realism)
            val_ds = SampleDataset(val_items, model_config, val_aug, seed=10_000 + cfg.seed, length=cfg.val_samples,
                                   cache_config=cc)
    return train_ds, val_ds, cc


def batch_shape_input(batch, encoder: str):
    return batch.get("views") if encoder == "mv" else batch.get("points") if encoder == "pc" else None


def train_ds_per_rank(cfg: TrainConfig, world: int) -> int:
    return cfg.batch_size // world


def cache_view_size(cfg: TrainConfig) -> int:
    from pfs_cli.data.cache import load_cache_config

    return load_cache_config(cfg.cache_dir).view_size_px
