"""Reading weight files safely (the format: :mod:`pfs_cli.weights`).

:func:`load_tensor_file` is ``torch.load(weights_only=True)``: tensors and plain containers only, never
other Python objects. A file it refuses gets one :class:`WeightsError` line saying what the file is
(a plain pickle, random bytes, a pickle of objects), found from its bytes without unpickling them.
:func:`read_state_dict` checks that a file is a flat state dict of tensors, and
:func:`check_state_dict_matches` that a state dict fits a model (missing / unexpected keys, shapes),
so that loading is strict.
"""

from __future__ import annotations

import os
import pickle
import re
import warnings
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn

from pfs_cli.errors import PfsError


class WeightsError(PfsError):
    """A weight file or manifest that cannot be used; the message names the file and the fix."""


def load_tensor_file(path: str | os.PathLike, map_location: str | torch.device = "cpu") -> Any:
    """``torch.load(path, weights_only=True)`` with one-line :class:`WeightsError` on failure."""
    p = Path(path)
    if not p.is_file():
        raise WeightsError(f"{p}: no such weights file; check the path or pass a shipped weights name")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # e.g. "Detected pickle protocol 4"
            return torch.load(p, map_location=map_location, weights_only=True)
    except pickle.UnpicklingError as e:
        raise WeightsError(_refusal(p, str(e))) from None
    except Exception:  # zip/format errors, truncated files, text files, protocol-2 pickles...
        if _file_kind(p) == "pickle":
            raise WeightsError(_PLAIN_PICKLE.format(p=p, what="")) from None
        raise WeightsError(f"{p}: not a torch weights file (torch.load cannot read it); {_PASS_PFS_FILE}") from None


_PASS_PFS_FILE = ("pass a .pt file written by pfs or convert an original checkpoint with "
                  "'python -m weights_tools convert-original'")
_PLAIN_PICKLE = ("{p}: a plain Python pickle (pickle.dump){what}, not a torch.save state dict; pfs never "
                 "unpickles objects: re-export it with torch.save(model.state_dict(), path)")
# the first pickle of torch.save's legacy (pre-zip) format: its magic number, protocol 2
_LEGACY_TORCH_MAGIC = b"\x80\x02\x8a\x0al\xfc\x9cF\xf9 j\xa8P\x19."


def _refusal(p: Path, message: str) -> str:
    """One line for a file torch's weights-only unpickler refused, saying what the file is.

    torch's message alone does not tell: random bytes and a plain ``pickle.dump`` file (harmless or
    with a malicious ``__reduce__``) are all "Unsupported operand" to it. So the file's own bytes are
    looked at (:func:`_file_kind`, which decodes opcodes and never unpickles)."""
    reason, kind = _unpickling_reason(message), _file_kind(p)
    if kind == "other":
        return (f"{p}: not a torch weights file (not the zip archive torch.save writes, nor its older "
                f"format: random or corrupt bytes); {_PASS_PFS_FILE}")
    if kind == "pickle":
        return _PLAIN_PICKLE.format(p=p, what=f" of an {reason}" if reason.startswith("object") else "")
    return (f"{p}: holds Python objects that pfs refuses to unpickle ({reason}); "
            "only tensor state dicts are accepted: re-export it as a state dict of tensors")


def _file_kind(path: Path, max_ops: int = 1_000_000) -> str:
    """``'torch'`` (a torch.save zip archive or legacy file), ``'pickle'`` (one complete pickle stream
    ending at the end of the file) or ``'other'``, from the bytes alone.

    :func:`pickletools.genops` only decodes the opcodes and their arguments: it imports, calls and
    builds nothing, so a malicious pickle is safe to look at."""
    import pickletools

    try:
        with open(path, "rb") as f:
            head = f.read(len(_LEGACY_TORCH_MAGIC))
            if head.startswith(b"PK\x03\x04") or head == _LEGACY_TORCH_MAGIC:
                return "torch"
            f.seek(0)
            size = os.fstat(f.fileno()).st_size
            for n, (op, _arg, _pos) in enumerate(pickletools.genops(f)):
                if op.name == "STOP":
                    return "pickle" if f.tell() == size else "other"
                if n >= max_ops:  # that many valid opcodes are no accident
                    return "pickle"
    except Exception:  # an unknown opcode, a truncated argument, an unreadable file
        return "other"
    return "other"


def _unpickling_reason(message: str) -> str:
    """The useful part of torch's long weights-only refusal."""
    m = re.search(r"(?:Unsupported global: GLOBAL|unsupported GLOBAL) (\S+)", message)
    if m:
        return f"object of type {m.group(1)}"
    return "objects outside the weights-only allow list"


def read_state_dict(path: str | os.PathLike, map_location: str | torch.device = "cpu") -> dict[str, Tensor]:
    """A pfs weight file -> its flat ``{name: tensor}`` state dict (tensors only, checked)."""
    obj = load_tensor_file(path, map_location)
    if not isinstance(obj, dict):
        raise WeightsError(f"{path}: holds a {type(obj).__name__}, not a state dict; pass a pfs .pt weights file")
    bad = [k for k, v in obj.items() if not (isinstance(k, str) and isinstance(v, Tensor))]
    if bad:
        hint = ("; it looks like an original PoseFromShape checkpoint: convert it with "
                "'python -m weights_tools convert-original'") if "state_dict" in obj else ""
        raise WeightsError(
            f"{path}: not a flat state dict of tensors (non-tensor entries: {_few(bad)}){hint or '; pass a pfs .pt weights file'}"
        )
    return obj


def check_state_dict_matches(model: nn.Module, state: dict[str, Tensor], where: str | os.PathLike) -> None:
    """Raise a one-line WeightsError listing a few missing / unexpected keys and shape mismatches."""
    expected = model.state_dict()
    missing = [k for k in expected if k not in state]
    unexpected = [k for k in state if k not in expected]
    shapes = [f"{k} {list(state[k].shape)} vs {list(v.shape)}" for k, v in expected.items()
              if k in state and tuple(state[k].shape) != tuple(v.shape)]
    if missing or unexpected or shapes:
        parts = []
        if missing:
            parts.append(f"{len(missing)} missing key(s) e.g. {_few(missing)}")
        if unexpected:
            parts.append(f"{len(unexpected)} unexpected key(s) e.g. {_few(unexpected)}")
        if shapes:
            parts.append(f"{len(shapes)} shape mismatch(es) e.g. {_few(shapes)} (file vs model)")
        raise WeightsError(
            f"{where}: weights do not fit the architecture of the manifest's model_config: {'; '.join(parts)}; "
            "use the manifest that came with these weights"
        )


def _few(items: list[str], n: int = 3) -> str:
    shown = ", ".join(items[:n])
    return shown + (f", ... (+{len(items) - n})" if len(items) > n else "")
