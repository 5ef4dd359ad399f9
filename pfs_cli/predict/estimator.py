"""The public Python API: :class:`PoseEstimator` (weights loaded once, records like ``pfs predict``).

>>> from pfs_cli import PoseEstimator
>>> est = PoseEstimator()                                  # the shipped weights, refinement on
>>> shape = est.shape("samples/horse.obj")                 # or an .npz from `pfs embed-shape`
>>> rec = est.estimate("samples/photos/horse_00.jpg", shape, bbox=(206, 157, 153, 203))
>>> rec["viewpoint"], rec["R_obj2cam"]

A record is the ``pfs-pose/1`` JSON object that ``pfs predict`` writes (docs/OUTPUT.md); the CLI
is built on this class. Images are paths or PIL images; boxes are ``(x, y, w, h)`` in pixels.
Box choice, when none is given: the opaque part of an RGBA image, else the object is found in the photo from
its mesh (:mod:`pfs_cli.predict.localise`; ``detect="off"``: the whole image).
"""

from __future__ import annotations

import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from ..errors import PfsError
from ..tta import predictor_tta

BoxSource = str  # "given" | "alpha" | "detected" | "full-image" | "file:<name>"


@dataclass
class Shape:
    """A mesh or an embedding opened for prediction; the embedding is made on first use."""

    source: str  # the path the user gave
    mesh_sha256: str
    up: str
    mesh: object | None = field(default=None, repr=False)  # a loaded Mesh (None: an embedding file)
    embedding: object | None = field(default=None, repr=False)  # its ShapeEmbedding, once made or loaded
    embed_ms: float = 0.0

    @property
    def record_fields(self) -> dict:
        """The record's mesh fields (``mesh``, ``embedding``, ``mesh_sha256``)."""
        if self.mesh is None:
            return {"mesh": self.embedding.meta["mesh"]["path"], "embedding": self.source, "mesh_sha256": self.mesh_sha256}
        return {"mesh": self.source, "embedding": None, "mesh_sha256": self.mesh_sha256}


@dataclass
class ImageInput:
    """One photo to predict: its record name, the RGB image, the box used and how it was chosen."""

    name: str
    image: object  # PIL RGB
    bbox_xywh: tuple
    bbox_source: BoxSource
    intrinsics: object | None = None  # camera.Intrinsics, or None (allocentric record)
    load_ms: float = 0.0
    localisation: object | None = None  # pfs_cli.predict.localise.Localisation when the box was found ("detected")


def choose_box(img, bbox_xywh=None, source: BoxSource = "given") -> tuple[tuple, BoxSource]:
    """The crop box of a PIL image: the given one, else the alpha box of an RGBA image, else the whole image.

    Validated against the image (:func:`pfs_cli.camera.validate_bbox`): a box outside it is a PfsError.
    """
    from ..camera import validate_bbox
    from ..images import alpha_bbox

    if bbox_xywh is None:
        source = "full-image"
        if img.mode == "RGBA":
            bbox_xywh = alpha_bbox(img)
            source = "alpha" if bbox_xywh is not None else "full-image"
        if bbox_xywh is None:
            bbox_xywh = (0, 0, img.width, img.height)
    return validate_bbox(bbox_xywh, img.width, img.height), source


def prepare_image(image, name: str | None = None, bbox_xywh=None, bbox_source: BoxSource = "given",
                  intrinsics_for=None) -> ImageInput:
    """A path or PIL image -> :class:`ImageInput` (loaded, box chosen, RGB); bad input is a PfsError line.

    ``intrinsics_for``: a function ``(width, height) -> Intrinsics``, or None.
    """
    from ..images import load_image

    t0 = time.perf_counter()
    if isinstance(image, (str, os.PathLike)):
        name = str(image) if name is None else name
        image = load_image(image, keep_alpha=True)
    box, source = choose_box(image, bbox_xywh, bbox_source)
    if image.mode != "RGB":
        image = image.convert("RGB")
    K = intrinsics_for(image.width, image.height) if intrinsics_for else None
    return ImageInput(name or "<image>", image, box, source, K, (time.perf_counter() - t0) * 1000)


class PoseEstimator:
    """Weights loaded once; :meth:`shape` opens a mesh or embedding; :meth:`estimate` gives records.

    Options as the CLI's: ``tta`` / ``tta_passes`` (test-time passes over shifted and mirrored copies
    of the shape; None: 4 with the refinement, else 8), ``refine`` (render-and-compare), ``refine_translation``
    (the box's translation refined on the photo's edges, pfs_cli.predict.translation; off by default), ``bf16``
    (autocast, fast only with AMX),
    ``symmetry`` (``"auto"``: detect the mesh's symmetry, or use the one an embedding holds; ``"none"``;
    a path to a JSON with BOP's two symmetry keys; or a :class:`pfs_cli.symmetry.Symmetries`):
    a symmetric shape's records report one canonical member of the class (docs/OUTPUT.md).
    """

    def __init__(self, weights: str | None = None, *, tta: bool = True, tta_passes: int | None = None, refine: bool = True,
                 bf16: bool = False, batch_size: int = 32, device: str = "cpu", symmetry="auto", detect: str = "auto",
                 refine_translation: bool = False):
        from .predictor import Predictor

        if batch_size < 1:
            raise PfsError(f"--batch-size {batch_size}: must be at least 1")
        from ..symmetry import Symmetries
        from .symmetric import parse_mode

        self.symmetry = symmetry if isinstance(symmetry, Symmetries) else parse_mode(symmetry)
        self.predictor = Predictor(weights, device=device, bf16=bf16, batch_size=batch_size,
                                   tta=predictor_tta(tta, tta_passes), refine=refine,
                                   refine_translation=refine_translation)
        from .localise import DETECT_MODES

        if detect not in DETECT_MODES:
            raise PfsError(f"detect={detect!r}: use one of {', '.join(DETECT_MODES)}")
        # find the object when no box is given (pfs_cli.predict.localise): "auto" (no box and no alpha), "on", "off"
        self.detect = detect

    @property
    def weights_id(self) -> dict:
        return self.predictor.weights_id

    # -- shapes ---------------------------------------------------------------------------------
    def open_shape(self, path: str | os.PathLike, up: str = "y", embedding=None) -> Shape:
        """Open a mesh file or an ``.npz`` embedding without embedding yet (a mesh is loaded and hashed;
        an embedding is validated against these weights). ``up`` is the mesh file's up axis.
        ``embedding``: the ShapeEmbedding already loaded from ``path`` (it is not read again)."""
        from ..embedding import is_embedding_path, load_embedding
        from ..mesh import load_mesh

        if is_embedding_path(path):
            emb = embedding if embedding is not None else load_embedding(path)
            self.predictor.check_embedding(emb, str(path))
            return Shape(str(path), emb.meta["mesh"]["sha256"], emb.meta["mesh"]["up"], embedding=emb)
        mesh = load_mesh(path, up=up)
        return Shape(str(path), mesh.sha256, up, mesh=mesh)

    def embed(self, shape: Shape, distance: float | None = None) -> Shape:
        """Make the shape's embedding (renders its views and its template bank once, with the symmetry of this
        estimator's ``symmetry`` mode; the bank for photos at ``distance`` radii when known) if it has none yet;
        set a loaded embedding's symmetry by the mode (:func:`pfs_cli.predict.symmetric.apply_to_embedding`)."""
        from .symmetric import apply_to_embedding

        if shape.embedding is None:
            t0 = time.perf_counter()
            shape.embedding = self.predictor.embed_mesh(shape.mesh, self.symmetry, templates=True, distance=distance)
            shape.embed_ms = (time.perf_counter() - t0) * 1000
            return shape
        emb = shape.embedding
        need_mesh = self.symmetry == "auto" and "symmetry" not in emb.meta
        apply_to_embedding(emb, self.symmetry, self.mesh_of(shape) if need_mesh else None)
        return shape

    def shape(self, mesh_or_embedding, up: str = "y") -> Shape:
        """A path, a loaded Mesh or a ShapeEmbedding -> an embedded :class:`Shape`."""
        from ..embedding import ShapeEmbedding

        if isinstance(mesh_or_embedding, Shape):
            return self.embed(mesh_or_embedding)
        if isinstance(mesh_or_embedding, ShapeEmbedding):
            emb = mesh_or_embedding
            self.predictor.check_embedding(emb, str(emb.meta["mesh"]["path"]))
            return Shape(emb.meta["mesh"]["path"], emb.meta["mesh"]["sha256"], emb.meta["mesh"]["up"], mesh=emb.mesh,
                         embedding=emb)
        if isinstance(mesh_or_embedding, (str, os.PathLike)):
            return self.embed(self.open_shape(mesh_or_embedding, up))
        return self.embed(Shape(str(mesh_or_embedding.path), mesh_or_embedding.sha256, mesh_or_embedding.up,
                                mesh=mesh_or_embedding))

    def mesh_of(self, shape: Shape):
        """The Mesh behind a shape (reloaded from an embedding's recorded path), or None if gone or changed."""
        return shape.mesh if shape.mesh is not None else self.predictor.mesh_for(shape.embedding)

    def warn_if_unrefinable(self, shape: Shape) -> None:
        """One warning line when refinement is on but an embedding's mesh is gone or changed."""
        if self.predictor.refine and self.mesh_of(shape) is None:
            print(f"warning: {shape.source}: the embedding's mesh {shape.embedding.meta['mesh']['path']} is gone or "
                  "changed, so the viewpoints are not refined (pass the mesh itself, or --no-refine to silence this)",
                  file=sys.stderr)

    # -- prediction -----------------------------------------------------------------------------
    def estimate_batch(self, inputs: list[ImageInput], shape: Shape, top_k: int = 3,
                       overlay_dir: str | os.PathLike | None = None) -> list[tuple[dict, str | None]]:
        """Records of prepared images, in order, each with the overlay's error line (None if fine or not asked)."""
        from .record import pose_record

        if top_k < 1:
            raise PfsError(f"--top-k {top_k}: must be at least 1")
        self.embed(shape, self.bank_distance_hint([(x.bbox_xywh, x.intrinsics, x.bbox_source) for x in inputs]))
        from .localise import add_to_record, localise_confidence, localise_inputs

        localise_inputs(self, inputs, shape, self.detect)
        p = self.predictor
        t_net = time.perf_counter()
        ests = p.predict([x.image for x in inputs], [x.bbox_xywh for x in inputs], shape.embedding,
                         intrinsics=[x.intrinsics for x in inputs], top_k=top_k)
        net_ms = (time.perf_counter() - t_net) * 1000 / max(1, len(inputs))
        out = []
        for x, est in zip(inputs, ests):
            localise_confidence(est, x.localisation, p.calibration)
            rec = pose_record(est, image=x.name, image_size=x.image.size, mesh_source=shape.record_fields,
                              weights_id=p.weights_id, bbox_source=x.bbox_source, intrinsics=x.intrinsics,
                              intrinsics_source="given" if x.intrinsics is not None else None, up=shape.up,
                              timing_ms={"load": x.load_ms, "network_and_placement": net_ms,
                                         "embed_shape_once": shape.embed_ms})
            add_to_record(rec, x.localisation)
            problem = None
            if overlay_dir is not None:
                path = Path(overlay_dir) / f"{Path(x.name).stem}_overlay.png"
                try:
                    self.draw_overlay(shape, x, est, path)
                    rec["overlay"] = str(path)
                except PfsError as e:
                    problem = f"overlay: {e}"
            out.append((rec, problem))
        return out

    def bank_distance_hint(self, photos) -> float | None:
        """The camera distance (radii) of the first of ``photos`` (``(bbox_xywh, intrinsics or None, bbox_source)``
        each) with a box and intrinsics: the bank a new embedding renders first; None when a photo will be searched
        for its object (the finder uses the default bank) or none has intrinsics."""
        from .refine import distance_from_box

        photos = list(photos)
        if self.detect == "on" or (self.detect != "off" and any(src == "full-image" for _, _, src in photos)):
            return None
        for box, intr, src in photos:
            if intr is not None and src != "full-image":
                return distance_from_box(box, intr, self.predictor.refine_config.distance_radii)
        return None

    def estimate(self, image, shape, bbox=None, intrinsics=None, top_k: int = 3,
                 overlay: str | os.PathLike | None = None) -> dict:
        """One photo (a path or PIL image) -> its record. ``intrinsics``: an Intrinsics (then the record is
        egocentric with a translation) or None. ``overlay``: a folder to write ``<name>_overlay.png`` in."""
        shape = self.shape(shape)
        x = prepare_image(image, bbox_xywh=bbox, intrinsics_for=(lambda w, h: intrinsics) if intrinsics else None)
        rec, problem = self.estimate_batch([x], shape, top_k=top_k, overlay_dir=overlay)[0]
        if problem:
            raise PfsError(problem)
        return rec

    def draw_overlay(self, shape: Shape, x: ImageInput, est, path) -> None:
        """The mesh drawn in the estimated pose over the photo, written atomically to ``path``."""
        from ..camera import assumed_intrinsics, place_in_box
        from ..images import save_image_atomic
        from ..overlay import add_caption, confidence_caption, draw_overlay

        mesh = self.mesh_of(shape)
        if mesh is None:
            raise PfsError(f"{shape.source}: the embedding's mesh {shape.embedding.meta['mesh']['path']} is gone or "
                           "changed; pass the mesh itself to draw overlays")
        r = self.predictor.renderer
        if est.t_norm2cam is not None and x.intrinsics is not None:
            R, t, intr = est.R_norm2cam, est.t_norm2cam, x.intrinsics
        else:
            intr = assumed_intrinsics(x.image.width, x.image.height)
            R, t = place_in_box(mesh, est.R_norm2cam, est.bbox, intr, r)
        photo = x.image
        if x.localisation is not None:  # the detected box, drawn under the mesh
            from .localise import draw_box

            photo = draw_box(photo, x.bbox_xywh, (255, 200, 0) if x.localisation.found else (255, 60, 60))
        save_image_atomic(add_caption(draw_overlay(photo, mesh, R, t, intr, r), *confidence_caption(est.confidence)),
                          path)
