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

This module holds the manifest, the registry, loading and saving; reading the tensor
files themselves (weights-only unpickling, what a refused file is, the strict key and
shape checks) and :class:`WeightsError` are in :mod:`pfs_cli.weight_files`.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn

from pfs_cli.io import file_sha256, torch_save_atomic, write_text_atomic
from pfs_cli.model.posenet import ModelConfig, PoseNet
from pfs_cli.model.encoders import MatchComparator
from pfs_cli.pose import CONVENTION_ID
from pfs_cli.weight_files import WeightsError, check_state_dict_matches, read_state_dict

FORMAT_NAME = "pfs-weights"
FORMAT_VERSION = 1
DEFAULT_WEIGHTS_NAME = "pfs-mv-default"
SHIPPED_WEIGHTS_DIR = Path(__file__).resolve().parent / "assets" / "weights"
WEIGHTS_SUFFIX = ".pt"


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
    # the confidence calibration (pfs_cli.predict.confidence; its own JSON file, named in the manifest), or None
    calibration: Any = None

    @property
    def comparator_sha256(self) -> str | None:
        """The comparator file's sha256 from the manifest, or None without a comparator."""
        return None if self.comparator is None else self.manifest[COMPARATOR_KEY]["sha256"]

    @property
    def id(self) -> WeightsId:
        return WeightsId(str(self.manifest["name"]), str(self.manifest["sha256"]))


# -- manifests ---------------------------------------------------------------------------------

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
    return LoadedWeights(model=model, config=config, manifest=manifest, path=path, comparator=comparator,
                         calibration=load_calibration(manifest, path, verify_hash=verify_hash))


COMPARATOR_KEY = "refine_comparator"


def _entry_file(manifest: dict[str, Any], weights_path, key: str, fields: tuple, what: str, verify_hash: bool):
    """(entry, path) of the file beside the weights that the manifest's ``key`` names, its fields present, the file
    there and (``verify_hash``) its sha256 the entry's; None when the manifest names none. One WeightsError line."""
    entry = manifest.get(key)
    if entry is None:
        return None
    mp = manifest_path(weights_path)
    if not isinstance(entry, dict) or not set(fields) <= set(entry):
        names = ", ".join(fields[:-1]) + " and " + fields[-1]
        raise WeightsError(f"{mp}: '{key}' needs {names}; restore the original .json")
    path = Path(weights_path).parent / str(entry["file"])
    if not path.is_file():
        raise WeightsError(f"{path}: {what} named in {mp.name} is missing; keep it beside the weights")
    if verify_hash and file_sha256(path) != entry["sha256"]:
        raise WeightsError(f"{path}: sha256 does not match {mp.name}'s {key}; the file is corrupt or "
                           "not the one the manifest describes: restore it")
    return entry, path


def comparator_path(weights_path: str | os.PathLike) -> Path:
    """``<dir>/<stem>.comparator.pt`` beside ``<dir>/<stem>.pt``."""
    p = Path(weights_path)
    return p.with_name(p.stem + ".comparator" + WEIGHTS_SUFFIX)


def load_comparator(manifest: dict[str, Any], weights_path: str | os.PathLike,
                    verify_hash: bool = True) -> MatchComparator | None:
    """The refinement comparator that the manifest names (``refine_comparator``), checked and loaded
    strictly; None when the manifest names none."""
    found = _entry_file(manifest, weights_path, COMPARATOR_KEY, ("file", "sha256", "first_block"),
                        "the comparator file", verify_hash)
    if found is None:
        return None
    entry, path = found
    mp = manifest_path(weights_path)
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
    torch_save_atomic(state, path)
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
    write_text_atomic(manifest_path(weights_path), text)
    return path


CALIBRATION_KEY = "confidence"


def calibration_path(weights_path: str | os.PathLike) -> Path:
    """``<dir>/<stem>.confidence.json`` beside ``<dir>/<stem>.pt``."""
    p = Path(weights_path)
    return p.with_name(p.stem + ".confidence.json")


def load_calibration(manifest: dict[str, Any], weights_path: str | os.PathLike, verify_hash: bool = True):
    """The confidence calibration (:class:`pfs_cli.predict.confidence.Calibration`) that the manifest names
    (``confidence``), hash-checked and validated; None when the manifest names none."""
    from pfs_cli.predict.confidence import Calibration

    found = _entry_file(manifest, weights_path, CALIBRATION_KEY, ("file", "sha256"), "the confidence calibration",
                        verify_hash)
    if found is None:
        return None
    try:
        return Calibration.read(found[1])
    except ValueError as e:
        raise WeightsError(f"{e}; restore the original file") from None


def save_calibration(calibration, weights_path: str | os.PathLike, metrics: dict[str, Any] | None = None) -> Path:
    """Write ``calibration`` beside the weight file and name it in the weights' manifest (both atomically;
    the network's file and sha256 are unchanged). Returns the calibration's path."""
    manifest = read_manifest(weights_path)
    path = calibration_path(weights_path)
    write_text_atomic(path, json.dumps(calibration.as_dict(), indent=1) + "\n")
    manifest[CALIBRATION_KEY] = {
        "file": path.name,
        "sha256": file_sha256(path),
        "size_bytes": path.stat().st_size,
        "metrics": dict(metrics or {}),
        "created_utc": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
    }
    write_text_atomic(manifest_path(weights_path), json.dumps(manifest, indent=2, sort_keys=False) + "\n")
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
    torch_save_atomic(state, path)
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
    write_text_atomic(mp, text)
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
