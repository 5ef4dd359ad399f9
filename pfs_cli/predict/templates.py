"""The template bank and the global search: render the mesh once per shape, search every viewpoint per photo.

A **template** is a grey render of the norm mesh at one viewpoint of a grid (azimuth x elevation, in-plane
0), framed like the network's crop of the render's box, kept only as its unit score features (the
comparator's when the weights ship one, else the match encoder's: ``Refiner.features``), float16. The
**bank** is all of them; it is made once per shape (:func:`build_bank`) and stored in the shape embedding
(``pfs embed-shape``), tied to the weights' and the comparator's hashes.

The **global search** (:func:`search_bank`) scores every template against the query crop turned through a
ring of in-plane angles (the query is rotated, the templates are not re-rendered: a turn of the image about
the crop centre is a turn of the camera about its optical axis), in one matrix product, adds the network's
smooth log belief of each (azimuth, elevation, in-plane) cell, and keeps the best cells that lie at least
``candidate_min_sep_deg`` apart (distinct basins: a front/back flip is a cell of its own; for a symmetric
shape, whose bank carries its :class:`pfs_cli.predict.symmetric.Quotient`, apart up to the symmetry, so the
candidates are distinct classes: a quotient search). Each candidate's
angles are then refined below the grid step by a parabola through its neighbours' totals (no renders). The
search reports the best cell, its score, the runner-up in another basin and the margin between them.

The rendered **polish** (:class:`pfs_cli.predict.refine.Refiner`'s climb) then starts from the candidates.

**Symmetric shapes** (issue 30): templates whose rotations are one class up to the shape's symmetry (class
distance, :meth:`pfs_cli.predict.symmetric.Quotient.distances_deg`, below half the grid step:
:func:`template_classes`) show the same picture, so :func:`build_bank` renders one representative per class
(the first of the grid's order: elevation-major, azimuth ascending) and gives the others its features; for a
continuous symmetry about the up axis a whole azimuth ring is one render. The search is unchanged (it scores
every template). The bank records the symmetry its classes were made with, and :func:`bank_fits` refuses it
for an embedding whose symmetry differs (``--symmetry none`` on a symmetric bank: rendered again in full).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..embedding import BANK_FORMAT, TemplateBank, features_sha256
from ..pose import ANGLE_RANGES, Viewpoint, geodesic_error_deg, viewpoint_to_rotation, wrap_deg

def bank_grid(azimuth_step_deg: float, elevations_deg) -> tuple[np.ndarray, np.ndarray]:
    n = int(round(360.0 / float(azimuth_step_deg)))
    return np.arange(n) * (360.0 / n), np.asarray(sorted(float(e) for e in elevations_deg))


def class_tolerance_deg(azimuths_deg, elevations_deg) -> float:
    """Half the grid's finest step (azimuth step, or the closest two elevations): templates closer than this up
    to the symmetry are one class."""
    steps = [360.0 / len(azimuths_deg)] + [float(d) for d in np.diff(np.asarray(elevations_deg, float)) if d > 0]
    return 0.5 * min(steps)


def template_classes(azimuths_deg, elevations_deg, quotient, tol_deg: float) -> np.ndarray:
    """[E * A]: for each template (row ``e * A + a``) the row of its class's representative, the first
    template of the grid's order within ``tol_deg`` of it up to the symmetry ``quotient`` (greedy: each
    template joins the first representative that holds it)."""
    rots = np.stack([viewpoint_to_rotation(Viewpoint(float(a), float(e), 0.0))
                     for e in elevations_deg for a in azimuths_deg])
    classes = np.full(len(rots), -1, dtype=np.int64)
    for i in range(len(rots)):
        if classes[i] >= 0:
            continue
        classes[i] = i
        free = np.flatnonzero(classes < 0)
        if free.size:
            classes[free[quotient.distances_deg(rots[i], rots[free]) < tol_deg]] = i
    return classes


def build_bank(refiner, mesh, azimuth_step_deg: float, elevations_deg, batch: int = 16, quotient=None,
               symmetry: dict | None = None, distance: float | None = None) -> TemplateBank:
    """Render and encode the templates of ``mesh`` (a loaded Mesh) with a :class:`Refiner`'s renderer and
    scorer, at ``distance`` radii (None: its default camera distance). With the shape's symmetry ``quotient``
    (:class:`pfs_cli.predict.symmetric.Quotient`, from ``symmetry``: the embedding's meta, BOP lists), only
    one template per class is rendered (:func:`template_classes`).

    The scorer encodes each ``batch`` of renders in a worker thread while this thread renders the next (the GL
    context stays in the thread that made it; torch releases the GIL): the horse's bank 2.4 s -> 1.3-1.6 s on
    2 AVX2 cores, and batches of 16 encode faster than of 48 or 192 there (benchmarks/speed.md, session 22)."""
    from concurrent.futures import ThreadPoolExecutor

    azimuths, elevations = bank_grid(azimuth_step_deg, elevations_deg)
    vps = [Viewpoint(float(a), float(e), 0.0) for e in elevations for a in azimuths]
    classes, tol = None, None
    if quotient is not None:
        tol = class_tolerance_deg(azimuths, elevations)
        classes = template_classes(azimuths, elevations, quotient, tol)
        if (classes == np.arange(len(classes))).all():  # no two templates alike: a plain bank
            classes = None
    todo = list(range(len(vps))) if classes is None else [int(i) for i in np.unique(classes)]
    distance = float(refiner.cfg.distance_radii if distance is None else distance)
    with ThreadPoolExecutor(max_workers=1) as encoder:
        jobs = [encoder.submit(refiner.features,
                               refiner.render_crops(mesh, [viewpoint_to_rotation(vps[i]) for i in todo[s : s + batch]],
                                                    distance))
                for s in range(0, len(todo), batch)]
        features = np.concatenate([j.result().numpy() for j in jobs]).astype(np.float16)
    if classes is not None:  # each template gets its representative's row
        features = features[np.searchsorted(np.asarray(todo), classes)]
    meta = {"format": BANK_FORMAT, "scorer": refiner.scorer_name, "comparator_sha256": refiner.comparator_sha256,
            "distance_radii": distance, "render_px": int(refiner.cfg.render_px),
            "features_sha256": features_sha256(features),
            "symmetry": None if classes is None else _symmetry_lists(symmetry),
            "class_tol_deg": None if classes is None else round(tol, 6)}
    return TemplateBank(azimuths, elevations, features, meta, classes)


def _symmetry_lists(symmetry) -> dict | None:
    """The BOP lists of a ``symmetry`` meta (what a bank's classes depend on), or None."""
    if not symmetry or not (symmetry.get("symmetries_continuous") or symmetry.get("symmetries_discrete")):
        return None
    return {k: symmetry.get(k) or [] for k in ("symmetries_continuous", "symmetries_discrete")}


def bank_fits(bank: TemplateBank, refiner, symmetry: dict | None = None, distance: float | None = None) -> bool:
    """Whether a bank (an embedding file's) was made as ``refiner`` would make it: its scorer, the comparator's
    sha256, the camera distance (``distance``, None: the config's default), the render size and the grid of the
    refiner's config; a bank rendered per symmetry class also needs the embedding's ``symmetry`` (its meta) to
    be the one of its classes (a bank of every template fits any symmetry)."""
    cfg = refiner.cfg
    az, el = bank_grid(cfg.bank_azimuth_step_deg, cfg.bank_elevations_deg)
    m = bank.meta
    want = float(cfg.distance_radii if distance is None else distance)
    return (m.get("scorer") == refiner.scorer_name and m.get("comparator_sha256") == refiner.comparator_sha256
            and float(m.get("distance_radii", -1)) == want
            and int(m.get("render_px", -1)) == int(cfg.render_px)
            and bank.azimuths_deg.shape == az.shape and np.allclose(bank.azimuths_deg, az, atol=1e-6)
            and bank.elevations_deg.shape == el.shape and np.allclose(bank.elevations_deg, el, atol=1e-6)
            and (bank.classes is None or m.get("symmetry") == _symmetry_lists(symmetry)))


def rotate_crops(crop, angles_deg):
    """A crop [3, S, S] turned about its centre by each angle: [K, 3, S, S]. The turn by ``a`` is what the
    camera sees when it turns by in-plane ``-a`` (pfs-v1: ``viewpoint_to_rotation``), so turning a query by
    ``-inplane`` brings a view at that in-plane angle to the templates' in-plane 0. Outside the crop: its
    border pixels repeated (zeros leave dark corners that no template has: the true cell's comparator score
    fell from 0.71 to 0.47 on a textured horse turned 25 deg, and from 0.69 to 0.26 at 45 deg)."""
    import torch
    import torch.nn.functional as F

    a = torch.tensor(np.radians(np.asarray(angles_deg, dtype=np.float64)), dtype=torch.float32)
    c, s = torch.cos(a), torch.sin(a)
    # affine_grid maps output to input coordinates (x right, y down in normalised units)
    theta = torch.stack([torch.stack([c, -s, torch.zeros_like(a)], 1), torch.stack([s, c, torch.zeros_like(a)], 1)], 1)
    x = crop[None].float().expand(len(a), -1, -1, -1)
    grid = F.affine_grid(theta, list(x.shape), align_corners=False)
    out = F.grid_sample(x, grid, mode="bilinear", padding_mode="border", align_corners=False)
    out[a == 0] = crop.float()  # the turn by 0 is the crop itself, not a resampling of it within rounding
    return out


def belief_terms(bin_probs_row, name: str, values_deg) -> np.ndarray:
    """log of one angle's bin probabilities interpolated linearly between bin centres at ``values_deg``
    (circular for azimuth and in-plane, held at the ends for elevation): the terms of
    :meth:`pfs_cli.model.decode.DecodedViewpoints.log_belief`, vectorised."""
    row = np.asarray(bin_probs_row, dtype=np.float64)
    nb = row.shape[0]
    low, span, periodic = ANGLE_RANGES[name]
    v = np.asarray(values_deg, dtype=np.float64)
    rel = (v - low) % span if periodic else np.clip(v - low, 0.0, span)
    pos = rel / (span / nb) - 0.5
    b0 = np.floor(pos).astype(np.int64)
    t = pos - b0
    if periodic:
        lo, hi = b0 % nb, (b0 + 1) % nb
    else:
        lo, hi = np.clip(b0, 0, nb - 1), np.clip(b0 + 1, 0, nb - 1)
    return np.log(np.maximum((1.0 - t) * row[lo] + t * row[hi], 1e-6))


@dataclass
class SearchResult:
    candidates: list  # [(Viewpoint, total, score)] best first, in distinct basins, angles refined below the grid
    best_cell: Viewpoint  # the best grid cell itself
    best_score: float  # its template score (cosine)
    runner_up: Viewpoint | None  # the best cell in another basin
    runner_up_score: float | None
    margin: float | None  # best total - runner-up total (score + weight x log belief)
    templates: int
    inplane_steps: int
    distance_radii: float | None = None  # the camera distance the bank's templates were rendered at

    def as_dict(self) -> dict:
        return {"templates": self.templates, "inplane_steps": self.inplane_steps,
                "distance_radii": None if self.distance_radii is None else round(float(self.distance_radii), 3),
                "best": {"viewpoint": self.best_cell.as_dict(), "score": round(self.best_score, 4)},
                "runner_up": None if self.runner_up is None else
                {"viewpoint": self.runner_up.as_dict(), "score": round(float(self.runner_up_score), 4)},
                "margin": None if self.margin is None else round(float(self.margin), 4)}


def search_bank(bank: TemplateBank, query_features: np.ndarray, inplane_deg: np.ndarray, bin_probs=None,
                belief_weight: float = 0.0, n_candidates: int = 3, min_sep_deg: float = 25.0,
                inplane_step_deg: float | None = None) -> SearchResult:
    """The global search of one query. ``query_features`` [K, D]: unit features of the query turned by
    ``-inplane_deg[k]`` (:func:`rotate_crops`), consecutive angles ``inplane_step_deg`` apart (None: the whole
    ring, 360 / K); a window of the ring is not circular. ``bin_probs``: the network's per-angle bin
    probabilities of this query (azimuth, elevation, in-plane rows), or None for the scores alone."""
    A, E = len(bank.azimuths_deg), len(bank.elevations_deg)
    K = len(inplane_deg)
    scores = (np.asarray(query_features, np.float32) @ bank.features.astype(np.float32).T).reshape(K, E, A)
    total = scores.astype(np.float64)
    if bin_probs is not None and belief_weight > 0:
        la = belief_terms(bin_probs[0], "azimuth", bank.azimuths_deg)
        le = belief_terms(bin_probs[1], "elevation", bank.elevations_deg)
        li = belief_terms(bin_probs[2], "inplane", inplane_deg)
        total = total + belief_weight * (li[:, None, None] + le[None, :, None] + la[None, None, :])
    order = np.argsort(total, axis=None)[::-1]
    picked, rots = [], []
    quotient = bank.quotient  # a symmetric shape: basins are classes (pfs_cli.predict.symmetric.Quotient)
    for flat in order[: 4000]:
        k, e, a = np.unravel_index(flat, total.shape)
        R = viewpoint_to_rotation(Viewpoint(float(bank.azimuths_deg[a]), float(bank.elevations_deg[e]),
                                            float(inplane_deg[k])))
        if rots:  # the distance to each pick, symmetry-aware where the shape has symmetries
            far = quotient.distances_deg(R, np.stack(rots)) if quotient is not None else \
                [geodesic_error_deg(R, Q) for Q in rots]
            if not all(d > min_sep_deg for d in far):
                continue
        picked.append((int(k), int(e), int(a)))
        rots.append(R)
        if len(picked) >= max(2, n_candidates):
            break
    step = 360.0 / K if inplane_step_deg is None else float(inplane_step_deg)
    cands = [(_subgrid(total, bank, inplane_deg, step, *c), float(total[c]), float(scores[c])) for c in picked]
    (k, e, a), second = picked[0], picked[1] if len(picked) > 1 else None
    cell = Viewpoint(float(bank.azimuths_deg[a]), float(bank.elevations_deg[e]), float(inplane_deg[k]))
    ru = None if second is None else Viewpoint(float(bank.azimuths_deg[second[2]]),
                                               float(bank.elevations_deg[second[1]]), float(inplane_deg[second[0]]))
    return SearchResult(cands[:n_candidates], cell, float(scores[k, e, a]), ru,
                        None if second is None else float(scores[second]),
                        None if second is None else float(total[k, e, a] - total[second]), bank.n_templates, K,
                        bank.meta.get("distance_radii"))


def _subgrid(total: np.ndarray, bank: TemplateBank, inplane_deg, in_step: float, k: int, e: int, a: int) -> Viewpoint:
    """The cell's angles moved by a parabola through its neighbours' totals along each axis (at most half a
    step; circular in azimuth, and in-plane when the turns make the whole ring; not past the first or last
    elevation, nor past the ends of a window of in-plane turns)."""
    K, E, A = total.shape

    def vertex(lo, mid, hi) -> float:
        den = lo - 2.0 * mid + hi
        return 0.0 if den >= -1e-12 else float(np.clip(0.5 * (lo - hi) / den, -0.5, 0.5))

    az_step = 360.0 / A
    da = vertex(total[k, e, (a - 1) % A], total[k, e, a], total[k, e, (a + 1) % A]) * az_step
    ring = abs(K * in_step - 360.0) < 1e-6
    di = 0.0
    if K > 2 and (ring or 0 < k < K - 1):
        di = vertex(total[(k - 1) % K, e, a], total[k, e, a], total[(k + 1) % K, e, a]) * in_step
    de = 0.0
    if 0 < e < E - 1:
        el = bank.elevations_deg
        de = vertex(total[k, e - 1, a], total[k, e, a], total[k, e + 1, a]) * float(el[e + 1] - el[e])
    return Viewpoint(float(wrap_deg(bank.azimuths_deg[a] + da)), float(bank.elevations_deg[e] + de),
                     float(wrap_deg(inplane_deg[k] + di, -180.0)))

