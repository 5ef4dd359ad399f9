"""The live display of a training run: a rich table on a terminal, silent otherwise."""

from __future__ import annotations

import math

from .config import TrainConfig


class LiveDisplay:
    """rich live table (loss, samples/s, ETA, validation) on a terminal; silent otherwise."""

    def __init__(self, cfg: TrainConfig, enabled: bool):
        self.cfg, self.enabled, self._live = cfg, enabled, None

    def __enter__(self):
        if self.enabled:
            from rich.live import Live

            self._live = Live(refresh_per_second=2)
            self._live.__enter__()
        return self

    def __exit__(self, *exc):
        if self._live is not None:
            self._live.__exit__(*exc)

    def update(self, step: int, rec: dict, val: dict):
        if self._live is None:
            return
        from rich.table import Table

        rate = rec["samples_per_s"]
        eta = (self.cfg.steps - step) * self.cfg.batch_size / rate if rate > 0 else math.nan
        t = Table(title=f"pfs train: {self.cfg.encoder} -> {self.cfg.run_dir}")
        for c in ("step", "loss", "lr", "realism", "samples/s", "ETA", "val Acc_pi/6", "val MedErr"):
            t.add_column(c)
        t.add_row(f"{step}/{self.cfg.steps}", f"{rec['loss']:.3f}", f"{rec['lr']:.1e}", f"{rec['realism']:.1f}",
                  f"{rate:.1f}", f"{eta / 60:.1f} min" if math.isfinite(eta) else "-",
                  f"{val['acc_pi6']:.1f}%" if val else "-", f"{val['median_err_deg']:.1f}" if val else "-")
        self._live.update(t)
