"""Edge proposals for the finder: the places where the photo's gradient orientations match the mesh's outline.

The finder (:mod:`pfs_cli.predict.localise`) proposes windows with the grey templates' learned features, which
on tilted views and on objects in their own colours often rank clutter above the object. **LINE-2D**
(Hinterstoisser et al., TPAMI 2012, the method the LINEMOD dataset was recorded to evaluate; OpenCV contrib's
``cv2.linemod``, colour-gradient modality) matches quantised gradient orientations along the silhouette and the
inner edges, which do not depend on the object's colours or on the templates' shading, in tens of milliseconds a
photo. Its own best match is rarely the object (photo textures have edges everywhere), so its best few distinct
boxes only **join the windows the finder verifies** with exact crops; the finder's scores still choose
(benchmarks/trials.md, session 30).

Templates: the template bank's viewpoints, rendered grey once per shape (:meth:`Renderer.render_grey`, the
bank's distance), each scaled so that the silhouette's longer side is each of the finder's object sizes. A
match places the template's silhouette box in the photo. Boxes are ``(x, y, w, h)`` in photo pixels.
"""

from __future__ import annotations

import numpy as np

from ..camera import box_iou, mask_to_bbox
from ..errors import PfsError

RENDER_PX = 256  # the templates' render side; every template is this render scaled down
PAD_PX = 8  # the render is cut to the silhouette box plus this margin before it is scaled
WEAK_GRADIENT, STRONG_GRADIENT, FEATURES = 10.0, 55.0, 63  # OpenCV's LINE-2D defaults (cv2.linemod.getDefaultLINE)
PYRAMID_T = (4, 8)  # the spreading neighbourhood per pyramid level, as OpenCV's default
CLASS_ID = "mesh"


def linemod():
    """OpenCV contrib's ``cv2.linemod``, or one clear error."""
    try:
        import cv2
    except ImportError:
        raise PfsError("finding the object needs OpenCV contrib: pip install opencv-contrib-python-headless") from None
    if not hasattr(cv2, "linemod"):
        raise PfsError("the installed OpenCV has no contrib modules (cv2.linemod): pip uninstall opencv-python "
                       "opencv-python-headless, then pip install opencv-contrib-python-headless")
    return cv2


class EdgeTemplates:
    """A shape's LINE-2D templates: :meth:`build` them once, then :meth:`boxes` per photo."""

    def __init__(self, detector, boxes_px: dict):
        self.detector = detector
        self.boxes_px = boxes_px  # template id -> (dx, dy, w, h): the silhouette box against the match's corner

    def __len__(self) -> int:
        return len(self.boxes_px)

    @classmethod
    def build(cls, renderer, mesh, rotations, distance_radii: float, sides_px) -> EdgeTemplates:
        """Templates of a loaded Mesh at ``rotations`` (norm -> camera, each a 3x3), each at every silhouette
        side in ``sides_px`` (its longer side, px). Views with an empty render or too few edges are left out."""
        cv2 = linemod()
        lm = cv2.linemod
        det = lm.Detector([lm.ColorGradient_create(WEAK_GRADIENT, FEATURES, STRONG_GRADIENT)], list(PYRAMID_T))
        boxes = {}
        for R in rotations:
            res = renderer.render_grey(mesh, R, distance_radii, RENDER_PX)
            sil = mask_to_bbox(res.mask)
            if sil is None:
                continue
            x, y, w, h = sil
            x0, y0 = int(max(0, x - PAD_PX)), int(max(0, y - PAD_PX))
            x1, y1 = int(min(RENDER_PX, x + w + PAD_PX)), int(min(RENDER_PX, y + h + PAD_PX))
            colour = res.color[y0:y1, x0:x1]
            mask = res.mask[y0:y1, x0:x1].astype(np.uint8) * 255
            for side in sides_px:
                k = float(side) / max(w, h)
                size = (max(1, int(round(colour.shape[1] * k))), max(1, int(round(colour.shape[0] * k))))
                c = np.ascontiguousarray(cv2.resize(colour, size, interpolation=cv2.INTER_AREA))
                m = cv2.resize(mask, size, interpolation=cv2.INTER_NEAREST)
                tid, feature_box = det.addTemplate([c], CLASS_ID, m)
                if tid < 0:  # too few edges at this size
                    continue
                ob = mask_to_bbox(m > 0)
                boxes[int(tid)] = (ob[0] - feature_box[0], ob[1] - feature_box[1], ob[2], ob[3])
        return cls(det, boxes)

    def boxes(self, image, n: int, threshold_pct: float, nms_iou: float = 0.3) -> list[tuple[tuple, float]]:
        """The ``n`` best distinct matches in a PIL image: [(silhouette box, similarity in %)], best first; a match
        overlapping a better one by more than ``nms_iou`` is the same place."""
        if not self.boxes_px or n <= 0:
            return []
        cv2 = linemod()
        bgr = np.asarray(image.convert("RGB"))[:, :, ::-1]
        h, w = bgr.shape[:2]
        # OpenCV's LINE-2D asserts that each pyramid level's side is a multiple of its T, and crashes (SIGSEGV in
        # orUnaligned8u, opencv/opencv#29559) unless every level's row is a multiple of 16 bytes: pad right and
        # bottom to a multiple of 16 px at the coarsest level (32 at the photo's), by repeating the border (no new
        # edges there)
        step = 16 * 2 ** (len(PYRAMID_T) - 1)
        bgr = cv2.copyMakeBorder(np.ascontiguousarray(bgr), 0, -h % step, 0, -w % step, cv2.BORDER_REPLICATE)
        try:
            matches, _ = self.detector.match([bgr], float(threshold_pct), [CLASS_ID])
        except cv2.error as e:
            msg = str(e).strip().splitlines()[-1] if str(e).strip() else type(e).__name__
            raise PfsError(f"the edge templates could not search this {w}x{h} photo ({msg}); pass --bbox") from None
        out = []
        for m in matches:  # sorted by similarity
            dx, dy, bw, bh = self.boxes_px[m.template_id]
            box = (float(m.x + dx), float(m.y + dy), float(bw), float(bh))
            if all(box_iou(box, b) <= nms_iou for b, _ in out):
                out.append((box, float(m.similarity)))
                if len(out) >= n:
                    break
        return out
