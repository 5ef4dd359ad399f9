"""``python -m pfs_cli.train --config cfg.json [--resume] [key=value ...]``: the torchrun entry."""

from __future__ import annotations

import json
import sys

from .config import TrainConfig, TrainError
from .loop import dist_env, train


def main(argv: list[str] | None = None) -> int:
    """``python -m pfs_cli.train --config cfg.json [--resume] [key=value ...]`` (the torchrun entry)."""
    import argparse

    ap = argparse.ArgumentParser(prog="python -m pfs_cli.train")
    ap.add_argument("--config", default=None)
    ap.add_argument("--resume", action="store_true")
    ap.add_argument("overrides", nargs="*")
    a = ap.parse_args(argv)
    try:
        cfg = TrainConfig.load(a.config, a.overrides)
        s = train(cfg, resume=a.resume)
    except (TrainError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    if dist_env()[1] == 0:
        print(json.dumps({k: v for k, v in s.items() if k != "losses"}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
