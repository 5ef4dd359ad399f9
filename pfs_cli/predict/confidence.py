"""One calibrated confidence per answer: ``confidence.overall``, the probability that the rotation error is
below 30 deg (docs/OUTPUT.md).

The answer's **features** (:func:`answer_features`) are what the prediction already knows: the template
search's margin over the best answer elsewhere on the sphere (another symmetry class for a symmetric
shape), the comparator's score of the answer and its gain over the network's own viewpoint, how far the
answer moved from the network's viewpoint (symmetry-aware), the network's belief in its bins and in the
answer's. Without refinement only the network's
features exist (the ``network`` model).

An answer in a box the finder found (``bbox_source`` "detected", :mod:`pfs_cli.predict.localise`) is right only if
the box is: its ``overall`` is then the ``detected`` model's (``detected_network`` for the network's own answer;
:meth:`Calibration.localised`), of the answer's calibrated confidence (as a logit) and the localiser's score and
margin over the best other place (:data:`DETECTED_FEATURES`); without that model the box is not weighed.

The **calibration** (:class:`Calibration`) is a logistic model per feature set, fitted on the validation
sets only (benchmarks/fit_confidence.py) and shipped beside the weights as ``<stem>.confidence.json``,
named with its sha256 in the weights' manifest (``"confidence"``), checked on load like the comparator:
a missing, edited or malformed file is one :class:`pfs_cli.weight_files.WeightsError` line. Weights
without one (a user's own training, an in-memory model) report ``overall`` null.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

CALIBRATION_FORMAT = "pfs-confidence"
CALIBRATION_VERSION = 1
HIT_THRESHOLD_DEG = 30.0  # what "right" means: rotation error below pi/6

# the feature sets, in the order of each model's coefficients
NETWORK_FEATURES = ("log_bin_prob", "min_bin_prob")
REFINED_FEATURES = ("margin", "score", "score_gain", "moved_deg", "log_prior", *NETWORK_FEATURES)
DETECTED_FEATURES = ("answer_logit", "loc_score", "loc_margin")
LOC_MARGIN_CAP = 0.2  # a localisation margin above this, or no other place at all, counts as this
MODEL_KEYS = ("refined", "network", "detected", "detected_network")  # a calibration file's models


def _f(x, default: float = 0.0) -> float:
    try:
        v = float(x)
    except (TypeError, ValueError):
        return default
    return v if math.isfinite(v) else default


def answer_features(confidence: dict, refinement: dict | None, moved_deg: float | None) -> dict:
    """The features of one answer (names of :data:`REFINED_FEATURES`, or :data:`NETWORK_FEATURES` when
    ``refinement`` is None). ``confidence``: the per-angle bin probabilities; ``moved_deg``: the
    (symmetry-aware) rotation between the network's viewpoint and the answer. (Nothing from the
    alternatives: their number is the user's ``--top-k``.)"""
    probs = [max(_f(confidence.get(k), 1e-6), 1e-6) for k in ("azimuth", "elevation", "inplane")]
    out = {"log_bin_prob": float(sum(math.log(p) for p in probs)), "min_bin_prob": float(min(probs))}
    if refinement is None:
        return out
    search = refinement.get("search") or {}
    score = _f(refinement.get("score"))
    return {"margin": _f(search.get("margin")), "score": score,
            "score_gain": score - _f(refinement.get("network_score"), score),
            "moved_deg": min(_f(moved_deg), 180.0), "log_prior": max(_f(refinement.get("log_prior"), -20.0), -20.0),
            **out}


def detected_features(overall: float, loc_score, loc_margin) -> dict:
    """The features of an answer in a found box (:data:`DETECTED_FEATURES`): its calibrated confidence
    ``overall`` as a logit, the localiser's score and its margin (None: no other place; capped at
    :data:`LOC_MARGIN_CAP`)."""
    c = min(max(_f(overall, 0.5), 1e-4), 1.0 - 1e-4)
    margin = LOC_MARGIN_CAP if loc_margin is None else min(_f(loc_margin), LOC_MARGIN_CAP)
    return {"answer_logit": math.log(c / (1.0 - c)), "loc_score": _f(loc_score), "loc_margin": margin}


@dataclass(frozen=True)
class LogisticModel:
    """p = sigmoid(intercept + coef . (x - mean) / scale) over ``features``."""

    features: tuple
    mean: np.ndarray
    scale: np.ndarray
    coef: np.ndarray
    intercept: float

    def probability(self, feats: dict) -> float:
        x = np.array([_f(feats.get(k)) for k in self.features])
        z = self.intercept + float(self.coef @ ((x - self.mean) / self.scale))
        return float(1.0 / (1.0 + math.exp(-max(min(z, 50.0), -50.0))))

    def as_dict(self) -> dict:
        return {"features": list(self.features), "mean": self.mean.tolist(), "scale": self.scale.tolist(),
                "coef": self.coef.tolist(), "intercept": float(self.intercept)}

    @classmethod
    def from_dict(cls, d: dict, where: str) -> LogisticModel:
        try:
            feats = tuple(str(k) for k in d["features"])
            arrs = [np.asarray(d[k], dtype=np.float64).reshape(-1) for k in ("mean", "scale", "coef")]
            icpt = float(d["intercept"])
        except (KeyError, TypeError, ValueError) as e:
            raise ValueError(f"{where}: bad model ({type(e).__name__}: {e})") from None
        if any(len(a) != len(feats) for a in arrs) or not all(np.isfinite(a).all() for a in arrs) \
                or not math.isfinite(icpt) or (arrs[1] <= 0).any():
            raise ValueError(f"{where}: the model's mean/scale/coef must be {len(feats)} finite numbers (scale > 0)")
        unknown = set(feats) - set(REFINED_FEATURES) - set(DETECTED_FEATURES)
        if unknown:
            raise ValueError(f"{where}: unknown features {sorted(unknown)}")
        return cls(feats, arrs[0], arrs[1], arrs[2], icpt)


def fit_logistic(X: np.ndarray, y: np.ndarray, features, l2: float = 1.0, iters: int = 50) -> LogisticModel:
    """Logistic regression by Newton's method on standardised features, an L2 penalty ``l2`` on the
    coefficients (not the intercept)."""
    X = np.asarray(X, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    mean, scale = X.mean(0), X.std(0)
    scale = np.where(scale > 1e-9, scale, 1.0)
    Z = np.hstack([np.ones((len(X), 1)), (X - mean) / scale])
    w = np.zeros(Z.shape[1])
    reg = np.full(Z.shape[1], float(l2))
    reg[0] = 0.0
    for _ in range(iters):
        p = 1.0 / (1.0 + np.exp(-np.clip(Z @ w, -50, 50)))
        g = Z.T @ (p - y) + reg * w
        H = (Z * (p * (1 - p))[:, None]).T @ Z + np.diag(reg) + 1e-9 * np.eye(len(w))
        step = np.linalg.solve(H, g)
        w -= step
        if np.abs(step).max() < 1e-10:
            break
    return LogisticModel(tuple(features), mean, scale, w[1:], float(w[0]))


@dataclass(frozen=True)
class Calibration:
    """The shipped calibration: a model for refined answers, one for the network's alone and, optionally, one for
    each of them in found boxes (``detected``, ``detected_network``)."""

    refined: LogisticModel | None
    network: LogisticModel | None
    provenance: dict
    detected: LogisticModel | None = None
    detected_network: LogisticModel | None = None

    def overall(self, feats: dict) -> float | None:
        """The calibrated probability that the answer is right, for features of either set (None: no model)."""
        model = self.refined if "margin" in feats else self.network
        return None if model is None else round(model.probability(feats), 4)

    def localised(self, overall: float | None, feats: dict, loc_score, loc_margin) -> float | None:
        """``overall`` of an answer in a found box: the probability of its :func:`detected_features` under the
        ``detected`` model (a refined answer: ``feats`` with the refined features) or ``detected_network`` (the
        network's own); ``overall`` as it is without that model or without an ``overall``."""
        model = self.detected if "margin" in (feats or {}) else self.detected_network
        if model is None or overall is None:
            return overall
        return round(model.probability(detected_features(overall, loc_score, loc_margin)), 4)

    def as_dict(self) -> dict:
        return {"format": CALIBRATION_FORMAT, "format_version": CALIBRATION_VERSION,
                "hit_threshold_deg": HIT_THRESHOLD_DEG,
                "models": {k: getattr(self, k).as_dict() for k in MODEL_KEYS if getattr(self, k) is not None},
                "provenance": self.provenance}

    @classmethod
    def from_dict(cls, d, where: str) -> Calibration:
        if not isinstance(d, dict) or d.get("format") != CALIBRATION_FORMAT:
            raise ValueError(f"{where}: not a pfs confidence calibration (no \"format\": \"{CALIBRATION_FORMAT}\")")
        if d.get("format_version") != CALIBRATION_VERSION:
            raise ValueError(f"{where}: format_version {d.get('format_version')!r}, this pfs reads {CALIBRATION_VERSION}")
        models = d.get("models") if isinstance(d.get("models"), dict) else {}
        got = {k: LogisticModel.from_dict(models[k], f"{where} ({k})") for k in MODEL_KEYS if k in models}
        if not got.keys() & {"refined", "network"}:
            raise ValueError(f"{where}: holds no model (\"refined\" or \"network\")")
        for k in ("detected", "detected_network"):
            if k in got and set(got[k].features) != set(DETECTED_FEATURES):
                raise ValueError(f"{where} ({k}): its features must be {', '.join(DETECTED_FEATURES)}")
        return cls(got.get("refined"), got.get("network"), dict(d.get("provenance") or {}), got.get("detected"),
                   got.get("detected_network"))

    @classmethod
    def read(cls, path: str | Path) -> Calibration:
        p = Path(path)
        try:
            d = json.loads(p.read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
            raise ValueError(f"{p}: unreadable ({type(e).__name__}: {e})") from None
        return cls.from_dict(d, str(p))


def moved_deg(network_vp, answer_vp, quotient=None) -> float:
    """The rotation (degrees) from the network's viewpoint to the answer's: between their symmetry classes
    when ``quotient`` (:class:`pfs_cli.predict.symmetric.Quotient`) is given."""
    from ..pose import geodesic_error_deg, viewpoint_to_rotation

    A, B = viewpoint_to_rotation(network_vp), viewpoint_to_rotation(answer_vp)
    return float(geodesic_error_deg(A, B) if quotient is None else quotient.distance_deg(A, B))
