"""Weight files, their manifests, and the named-model registry.

A weight file ``<stem>.pt`` is a flat state dict of tensors written with
``torch.save`` and read with ``torch.load(weights_only=True)``: no other objects.
Beside it, ``<stem>.json`` is its manifest::

    {"format": "pfs-weights", "format_version": 1, "name": ..., "weights_file": "<stem>.pt",
     "sha256": ..., "size_bytes": ..., "n_parameters": ..., "model_config": {...},
     "convention_id": "pfs-v1", "provenance": {...}, "metrics": {...}, "created_utc": ...}

Loading checks the sha256 and loads strictly. Every failure is a
:class:`WeightsError` whose message is one line naming the file, the problem and
the fix. Shipped weights live in ``pfs_cli/assets/weights/<name>.pt`` + ``.json``
(package data); :func:`resolve_weights` maps a name or a path to a file. See
docs/WEIGHTS.md.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import json
import os
import pickle
import re
import tempfile
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn

from pfs_cli.io import file_sha256
from pfs_cli.errors import PfsError
from pfs_cli.model.posenet import ModelConfig, PoseNet
from pfs_cli.model.encoders import MatchComparator
from pfs_cli.pose import CONVENTION_ID

FORMAT_NAME = "pfs-weights"
FORMAT_VERSION = 1
DEFAULT_WEIGHTS_NAME = "pfs-mv-default"
SHIPPED_WEIGHTS_DIR = Path(__file__).resolve().parent / "assets" / "weights"
WEIGHTS_SUFFIX = ".pt"


class WeightsError(PfsError):
    """A weight file or manifest that cannot be used; the message names the file and the fix."""


@dataclass(frozen=True)
class WeightsId:
    """How outputs identify the weights: the manifest's name and the file's sha256."""

    name: str
    sha256: str

    def as_dict(self) -> dict[str, str]:
        return {"name": self.name, "sha256": self.sha256}


@dataclass
class LoadedWeights:
    """A model built and loaded from a verified weight file (in eval mode)."""

    model: PoseNet
    config: ModelConfig
    manifest: dict[str, Any]
    path: Path
    # the refinement's fine-tuned comparator (its own file, named in the manifest), or None
    comparator: MatchComparator | None = None

    @property
    def comparator_sha256(self) -> str | None:
        """The comparator file's sha256 from the manifest, or None without a comparator."""
        return None if self.comparator is None else self.manifest[COMPARATOR_KEY]["sha256"]

    @property
    def id(self) -> WeightsId:
        return WeightsId(str(self.manifest["name"]), str(self.manifest["sha256"]))


# -- files -------------------------------------------------------------------------------------

def manifest_path(weights_path: str | os.PathLike) -> Path:
    """``<dir>/<stem>.json`` beside ``<dir>/<stem>.pt``."""
    return Path(weights_path).with_suffix(".json")


def count_parameters(state_or_model: nn.Module | dict[str, Tensor]) -> int:
    """Number of trainable parameter values (a model), or of floating values in a state dict
    excluding BN running statistics."""
    if isinstance(state_or_model, nn.Module):
        return sum(p.numel() for p in state_or_model.parameters())
    skip = ("running_mean", "running_var", "num_batches_tracked")
    return sum(t.numel() for k, t in state_or_model.items() if not k.endswith(skip))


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


def read_manifest(weights_path: str | os.PathLike) -> dict[str, Any]:
    """The manifest beside a weight file, checked for format and required fields."""
    mp = manifest_path(weights_path)
    if not mp.is_file():
        raise WeightsError(
            f"{weights_path}: manifest {mp.name} is missing beside it; keep the .json made with the "
            "weights next to the .pt (or re-create it with save_weights)"
        )
    try:
        manifest = json.loads(mp.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise WeightsError(f"{mp}: unreadable manifest ({type(e).__name__}: {e}); restore the original .json") from None
    if not isinstance(manifest, dict) or manifest.get("format") != FORMAT_NAME:
        raise WeightsError(f"{mp}: not a pfs weights manifest (no \"format\": \"{FORMAT_NAME}\"); restore the original .json")
    version = manifest.get("format_version")
    if version != FORMAT_VERSION:
        raise WeightsError(
            f"{mp}: manifest format_version {version!r}, this pfs reads {FORMAT_VERSION}; use a matching pfs version"
        )
    missing = [k for k in ("name", "sha256", "model_config") if k not in manifest]
    if missing:
        raise WeightsError(f"{mp}: manifest lacks {', '.join(missing)}; restore the original .json")
    return manifest


def config_from_manifest(manifest: dict[str, Any], where: str | os.PathLike) -> ModelConfig:
    try:
        return ModelConfig.from_dict(manifest["model_config"])
    except (TypeError, ValueError) as e:
        raise WeightsError(f"{where}: invalid model_config in the manifest ({e}); restore the original .json") from None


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


# -- registry ----------------------------------------------------------------------------------

def list_shipped_weights() -> list[str]:
    """Names of the weights shipped inside the package (both .pt and .json present)."""
    if not SHIPPED_WEIGHTS_DIR.is_dir():
        return []
    return sorted(p.stem for p in SHIPPED_WEIGHTS_DIR.glob(f"*{WEIGHTS_SUFFIX}") if manifest_path(p).is_file())


def resolve_weights(name_or_path: str | os.PathLike | None = None) -> Path:
    """A shipped weights name (default :data:`DEFAULT_WEIGHTS_NAME`) or a path -> the .pt file.

    A path to the manifest (.json) resolves to its weight file.
    """
    if name_or_path is None:
        name_or_path = DEFAULT_WEIGHTS_NAME
    text = str(name_or_path)
    p = Path(text).expanduser()
    looks_like_path = isinstance(name_or_path, os.PathLike) or os.sep in text or p.suffix in (WEIGHTS_SUFFIX, ".json")
    if p.is_file() or looks_like_path:
        if p.suffix == ".json":
            if not p.is_file():
                raise WeightsError(f"{p}: no such manifest file; check the path")
            try:
                inner = json.loads(p.read_text(encoding="utf-8")).get("weights_file", p.stem + WEIGHTS_SUFFIX)
            except (OSError, ValueError, AttributeError):
                raise WeightsError(f"{p}: unreadable manifest; pass the .pt weights file instead") from None
            p = p.with_name(str(inner))
        if not p.is_file():
            raise WeightsError(f"{p}: no such weights file; check the path or pass a shipped weights name")
        return p
    shipped = SHIPPED_WEIGHTS_DIR / f"{text}{WEIGHTS_SUFFIX}"
    if shipped.is_file():
        return shipped
    known = list_shipped_weights()
    if text == DEFAULT_WEIGHTS_NAME and not known:
        raise WeightsError(
            f"{DEFAULT_WEIGHTS_NAME}: no trained default weights are shipped yet; pass --weights FILE.pt "
            "(made by 'pfs train' or 'python -m weights_tools convert-original')"
        )
    raise WeightsError(
        f"{text}: not a weights file nor a shipped weights name (shipped: {', '.join(known) or 'none'}); "
        "pass --weights FILE.pt"
    )


# -- loading -----------------------------------------------------------------------------------

def load_weights(name_or_path: str | os.PathLike | None = None, device: str | torch.device = "cpu",
                 verify_hash: bool = True) -> LoadedWeights:
    """Resolve, check the manifest and sha256, build the PoseNet and load it strictly (eval mode)."""
    path = resolve_weights(name_or_path)
    manifest = read_manifest(path)
    if verify_hash:
        actual = file_sha256(path)
        if actual != manifest["sha256"]:
            raise WeightsError(
                f"{path}: sha256 {actual[:12]}... does not match the manifest's {str(manifest['sha256'])[:12]}...; "
                "the file is corrupt or not the one the manifest describes: re-download or re-export it"
            )
    config = config_from_manifest(manifest, manifest_path(path))
    state = read_state_dict(path, map_location="cpu")
    with _skip_random_init():  # every tensor is overwritten by the strict load below
        model = PoseNet(config)
    check_state_dict_matches(model, state, path)
    model.load_state_dict(state, strict=True)
    model.eval().to(device)
    comparator = load_comparator(manifest, path, verify_hash=verify_hash)
    if comparator is not None:
        comparator.to(device)
    return LoadedWeights(model=model, config=config, manifest=manifest, path=path, comparator=comparator)


COMPARATOR_KEY = "refine_comparator"


def comparator_path(weights_path: str | os.PathLike) -> Path:
    """``<dir>/<stem>.comparator.pt`` beside ``<dir>/<stem>.pt``."""
    p = Path(weights_path)
    return p.with_name(p.stem + ".comparator" + WEIGHTS_SUFFIX)


def load_comparator(manifest: dict[str, Any], weights_path: str | os.PathLike,
                    verify_hash: bool = True) -> MatchComparator | None:
    """The refinement comparator that the manifest names (``refine_comparator``), checked and loaded
    strictly; None when the manifest names none."""
    entry = manifest.get(COMPARATOR_KEY)
    if entry is None:
        return None
    mp = manifest_path(weights_path)
    if not isinstance(entry, dict) or not {"file", "sha256", "first_block"} <= set(entry):
        raise WeightsError(f"{mp}: '{COMPARATOR_KEY}' needs file, sha256 and first_block; restore the original .json")
    path = Path(weights_path).parent / str(entry["file"])
    if not path.is_file():
        raise WeightsError(f"{path}: the comparator file named in {mp.name} is missing; keep it beside the weights")
    if verify_hash and file_sha256(path) != entry["sha256"]:
        raise WeightsError(f"{path}: sha256 does not match {mp.name}'s {COMPARATOR_KEY}; the file is corrupt or "
                           "not the one the manifest describes: restore it")
    try:
        with _skip_random_init():
            comparator = MatchComparator(int(entry["first_block"]))
    except (TypeError, ValueError) as e:
        raise WeightsError(f"{mp}: invalid {COMPARATOR_KEY} first_block ({e}); restore the original .json") from None
    state = read_state_dict(path)
    check_state_dict_matches(comparator, state, path)
    comparator.load_state_dict(state, strict=True)
    return comparator.eval()


def save_comparator(comparator: MatchComparator, weights_path: str | os.PathLike, provenance: dict[str, Any],
                    metrics: dict[str, Any] | None = None) -> Path:
    """Write ``comparator`` (float16) beside the weight file and name it in the weights' manifest
    (both atomically; the network's file and sha256 are unchanged). Returns the comparator's path."""
    manifest = read_manifest(weights_path)
    path = comparator_path(weights_path)
    state = {k: (v.half() if v.is_floating_point() else v).detach().cpu().contiguous().clone()
             for k, v in comparator.state_dict().items()}
    _atomic_write_bytes(path, lambda f: torch.save(state, f))
    manifest[COMPARATOR_KEY] = {
        "file": path.name,
        "sha256": file_sha256(path),
        "size_bytes": path.stat().st_size,
        "first_block": comparator.first_block,
        "n_parameters": count_parameters(comparator),
        "storage_dtype": "float16",
        "provenance": dict(provenance),
        "metrics": dict(metrics or {}),
        "created_utc": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
    }
    text = json.dumps(manifest, indent=2, sort_keys=False) + "\n"
    _atomic_write_bytes(manifest_path(weights_path), lambda f: f.write(text.encode("utf-8")))
    return path


@contextlib.contextmanager
def _skip_random_init():
    """Make the ``torch.nn.init`` fillers no-ops while a model is built for loading.

    Its random initialisation is thrown away by the strict state-dict load that follows; skipping it
    cuts building the shipped model from about 0.25 s to 0.02 s on this CPU (a cold predict pays it).
    """
    from torch import nn

    names = [n for n in dir(nn.init) if n.endswith("_") and not n.startswith("_")]
    saved = {n: getattr(nn.init, n) for n in names}
    try:
        for n in names:
            setattr(nn.init, n, lambda tensor, *args, **kwargs: tensor)
        yield
    finally:
        for n, f in saved.items():
            setattr(nn.init, n, f)


# -- saving ------------------------------------------------------------------------------------

def _atomic_write_bytes(path: Path, write) -> None:
    """Write via a temp file in the same folder + os.replace, so readers never see half a file."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def save_weights(model: PoseNet, path: str | os.PathLike, name: str, provenance: dict[str, Any],
                 metrics: dict[str, Any] | None = None, fp16: bool = False) -> Path:
    """Write ``model``'s state dict to ``path`` (.pt) and its manifest beside it; returns the manifest path.

    ``provenance``: JSON-safe dict, e.g. {"kind": "trained", "data": ..., "command": ...,
    "seed": ..., "steps": ..., "date": ...} or {"kind": "random init", "seed": 0}.
    ``fp16``: store the floating-point tensors as float16 (half the file; loading casts them back
    to float32, so the model runs as before on float16-rounded weights: measure before shipping).
    """
    path = Path(path)
    if path.suffix != WEIGHTS_SUFFIX:
        raise WeightsError(f"{path}: weight files must end in {WEIGHTS_SUFFIX}; choose a .pt output path")
    state = {k: v.detach().to("cpu").contiguous().clone() for k, v in model.state_dict().items()}
    if fp16:
        state = {k: v.half() if v.is_floating_point() else v for k, v in state.items()}
    _atomic_write_bytes(path, lambda f: torch.save(state, f))
    manifest = {
        "format": FORMAT_NAME,
        "format_version": FORMAT_VERSION,
        "name": str(name),
        "weights_file": path.name,
        "sha256": file_sha256(path),
        "size_bytes": path.stat().st_size,
        "n_parameters": count_parameters(model),
        "storage_dtype": "float16" if fp16 else "float32",
        "model_config": model.config.to_dict(),
        "convention_id": CONVENTION_ID,
        "provenance": dict(provenance),
        "metrics": dict(metrics or {}),
        "created_utc": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
    }
    text = json.dumps(manifest, indent=2, sort_keys=False) + "\n"
    mp = manifest_path(path)
    _atomic_write_bytes(mp, lambda f: f.write(text.encode("utf-8")))
    return mp


def make_random_weights(path: str | os.PathLike, config: ModelConfig | None = None, seed: int = 0,
                        name: str = "random-init", kind: str = "random init") -> Path:
    """Save a randomly initialised PoseNet (for tests and smoke runs; predicts nothing useful).

    ``kind`` goes into the provenance ('random init' or 'smoke'). Returns the weight file path.
    """
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        model = PoseNet(config or ModelConfig())
    date = _dt.datetime.now(_dt.timezone.utc).date().isoformat()
    save_weights(model, path, name, {"kind": kind, "seed": int(seed), "steps": 0, "date": date}, {})
    return Path(path)
