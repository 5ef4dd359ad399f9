"""Atomic file writes (a temporary file in the same folder, then a rename), output-path checks, JSON Lines, file hashes.

A reader (or a kill) never sees half a file, and an existing file is only replaced
once the new one is complete. Every atomic write of pfs goes through :func:`write_atomic`
(text, bytes, copies, npz, torch checkpoints: the helpers below).
"""

from __future__ import annotations

import json
import os
from pathlib import Path

from .errors import PfsError


class OutputError(PfsError):
    """An output path that cannot be written; the message names it and says what is wrong."""


def _first_existing_ancestor(p: Path) -> Path:
    a = p.absolute().parent
    while not a.exists() and a != a.parent:
        a = a.parent
    return a


def check_output_file(path: str | os.PathLike, what: str = "--out") -> Path:
    """Refuse, before any work, an output file path that cannot be written.

    The path must not be a folder; its nearest existing ancestor must be a writable folder (missing
    folders in between are made when writing). Raises :class:`OutputError` with one line.
    """
    p = Path(path)
    if p.is_dir():
        raise OutputError(f"{what} {p}: is a folder; give a file path")
    if p.exists() and not os.access(p, os.W_OK):
        raise OutputError(f"{what} {p}: the file is not writable")
    a = _first_existing_ancestor(p)
    if not a.is_dir():
        raise OutputError(f"{what} {p}: {a} is a file, not a folder")
    if not os.access(a, os.W_OK | os.X_OK):
        raise OutputError(f"{what} {p}: cannot write in {a} (permission denied)")
    return p


def check_output_dir(path: str | os.PathLike, what: str = "--out") -> Path:
    """Refuse, before any work, an output folder that cannot be made or written (one line)."""
    p = Path(path)
    if p.exists() and not p.is_dir():
        raise OutputError(f"{what} {p}: is a file; give a folder")
    a = p if p.is_dir() else _first_existing_ancestor(p)
    if not a.is_dir():
        raise OutputError(f"{what} {p}: {a} is a file, not a folder")
    if not os.access(a, os.W_OK | os.X_OK):
        raise OutputError(f"{what} {p}: cannot write in {a} (permission denied)")
    return p


def _os_error(p: Path, e: OSError) -> OutputError:
    why = e.strerror or type(e).__name__
    return OutputError(f"{p}: cannot write ({why}); an earlier file there, if any, is unchanged")


TEMP_GLOB = ".*.tmp*"  # the temporary files of write_atomic: ".<name>.tmp<pid>" (no suffix: a "*.npz" glob skips them)


def write_atomic(path: str | os.PathLike, write, mode: str = "w", encoding: str = "utf-8") -> Path:
    """Call ``write(f)`` on a temporary file opened with ``mode`` (text in ``encoding``), then rename it
    to ``path``; missing folders above it are made.

    An OS failure (a full disk, a folder in the way, no permission) is one :class:`OutputError`
    line, and the file that was at ``path`` before stays as it was.
    """
    p = Path(path)
    tmp = p.with_name(f".{p.name}.tmp{os.getpid()}")  # TEMP_GLOB matches it
    try:
        p.parent.mkdir(parents=True, exist_ok=True)
        if p.is_dir():
            raise OutputError(f"{p}: is a folder; give a file path")
        with open(tmp, mode, **({} if "b" in mode else {"encoding": encoding})) as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, p)
    except OSError as e:
        raise _os_error(p, e) from None
    finally:
        try:
            if tmp.exists():
                tmp.unlink()
        except OSError:
            pass
    return p


def remove_temp_files(folder: str | os.PathLike) -> None:
    """Delete the temporary files that killed atomic writes left in ``folder`` (not in its sub-folders)."""
    for tmp in Path(folder).glob(TEMP_GLOB):
        tmp.unlink(missing_ok=True)


def write_text_atomic(path: str | os.PathLike, text: str, encoding: str = "utf-8") -> Path:
    """``text`` to ``path`` atomically (JSON, manifests, configs)."""
    return write_atomic(path, lambda f: f.write(text), encoding=encoding)


def write_bytes_atomic(path: str | os.PathLike, data: bytes) -> Path:
    """``data`` to ``path`` atomically."""
    return write_atomic(path, lambda f: f.write(data), mode="wb")


def copy_atomic(src: str | os.PathLike, dst: str | os.PathLike) -> Path:
    """A copy of the file ``src``'s bytes at ``dst``, atomically."""
    import shutil

    def write(f):
        with open(src, "rb") as s:
            shutil.copyfileobj(s, f)

    return write_atomic(dst, write, mode="wb")


def write_npz_atomic(path: str | os.PathLike, arrays: dict, compressed: bool = True) -> int:
    """``np.savez_compressed`` (or ``np.savez``) of ``arrays`` to ``path`` atomically; returns its size in bytes."""
    import numpy as np

    save = np.savez_compressed if compressed else np.savez
    return write_atomic(path, lambda f: save(f, **arrays), mode="wb").stat().st_size


def torch_save_atomic(obj, path: str | os.PathLike) -> Path:
    """``torch.save(obj)`` to ``path`` atomically (checkpoints)."""
    import torch

    return write_atomic(path, lambda f: torch.save(obj, f), mode="wb")


def append_jsonl(path: str | os.PathLike, record: dict) -> None:
    """Append one JSON line to a log file."""
    with open(path, "a", encoding="utf-8") as f:
        f.write(json.dumps(record) + "\n")


def read_jsonl(path: str | os.PathLike) -> tuple[list[dict], bool]:
    """The JSON-object lines of a JSON Lines file, and whether a broken last line was dropped.

    A run killed mid-write can leave at most one partial last line (:class:`JsonlWriter` writes
    whole lines); any other line that is not a JSON object is an :class:`OutputError`.
    """
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as e:
        raise OutputError(f"{p}: cannot read it as JSON Lines ({type(e).__name__})") from None
    lines = text.split("\n")
    records, dropped = [], False
    for i, line in enumerate(lines):
        if not line.strip():
            continue
        try:
            rec = json.loads(line)
        except json.JSONDecodeError:
            rec = None
        if not isinstance(rec, dict):
            if i == len(lines) - 1:  # the unterminated last line of an interrupted write
                dropped = True
                continue
            raise OutputError(f"{p}: line {i + 1} is not a JSON object; not a pfs JSON Lines file "
                              "(choose another --out, or --overwrite)")
        records.append(rec)
    return records, dropped


class JsonlWriter:
    """Append records to a JSON Lines file as they are made: whole lines, flushed and synced.

    The file is valid JSON Lines at any moment (a kill can at most cut the line being written,
    which :func:`read_jsonl` drops). ``keep`` records are written first when the file is
    (re)started; nothing is created or truncated until the first :meth:`write`, so a run in
    which nothing succeeds leaves an existing file untouched.
    """

    def __init__(self, path: str | os.PathLike, keep: list[dict] | None = None, append: bool = False):
        self.path = Path(path)
        self.keep = list(keep or [])
        self.append = append  # the file holds exactly ``keep`` already (a clean resume)
        self._f = None

    def _open(self):
        if self.append:
            self._f = open(self.path, "a", encoding="utf-8")
            return
        # (re)start: the kept records first, through a temporary file and a rename
        write_text_atomic(self.path, "".join(json.dumps(r) + "\n" for r in self.keep))
        self._f = open(self.path, "a", encoding="utf-8")

    def write(self, record: dict) -> None:
        try:
            if self._f is None:
                self._open()
            self._f.write(json.dumps(record) + "\n")
            self._f.flush()
            os.fsync(self._f.fileno())
        except OSError as e:
            raise _os_error(self.path, e) from None

    def close(self) -> None:
        if self._f is not None:
            self._f.close()
            self._f = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def file_sha256(path: str | os.PathLike, chunk: int = 1 << 20) -> str:
    """Hex sha256 of a file's bytes (read in ``chunk``-byte blocks): what manifests and records name files by."""
    import hashlib

    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(chunk), b""):
            h.update(block)
    return h.hexdigest()
