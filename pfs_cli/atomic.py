"""Atomic file writes: a temporary file in the same folder, then a rename.

A reader (or a kill) never sees half a file, and an existing file is only replaced
once the new one is complete.
"""

from __future__ import annotations

import os
from pathlib import Path


def write_atomic(path: str | os.PathLike, write, mode: str = "w") -> Path:
    """Call ``write(f)`` on a temporary file opened with ``mode``, then rename it to ``path``."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    tmp = p.with_name(f".{p.name}.tmp{os.getpid()}{p.suffix}")
    try:
        with open(tmp, mode, **({} if "b" in mode else {"encoding": "utf-8"})) as f:
            write(f)
        os.replace(tmp, p)
    finally:
        if tmp.exists():
            tmp.unlink()
    return p


def write_text_atomic(path: str | os.PathLike, text: str) -> Path:
    return write_atomic(path, lambda f: f.write(text))


def torch_save_atomic(obj, path: str | os.PathLike) -> Path:
    """``torch.save(obj)`` to ``path`` atomically (checkpoints)."""
    import torch

    return write_atomic(path, lambda f: torch.save(obj, f), mode="wb")


def append_jsonl(path: str | os.PathLike, record: dict) -> None:
    """Append one JSON line to a log file."""
    import json

    with open(path, "a", encoding="utf-8") as f:
        f.write(json.dumps(record) + "\n")
