"""Render the pictures of docs/CONVENTIONS.md from the real renderer and pose code.

    python docs/make_figures.py        # writes docs/img/conventions.png
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from pfs_cli.camera import Intrinsics, project_points  # noqa: E402
from pfs_cli.mesh import load_mesh  # noqa: E402
from pfs_cli.pose import Viewpoint, camera_direction, viewpoint_to_rotation  # noqa: E402
from pfs_cli.render import Renderer  # noqa: E402

TILE = 220
PANELS = [
    (Viewpoint(0, 0, 0), "az 0, el 0, ip 0\n(front)"),
    (Viewpoint(90, 0, 0), "az 90\n(camera on +X)"),
    (Viewpoint(180, 0, 0), "az 180\n(from behind)"),
    (Viewpoint(0, 45, 0), "el 45\n(from above)"),
    (Viewpoint(0, 0, 30), "ip +30\n(image turns CCW)"),
    (Viewpoint(35, 12, 0), "az 35, el 12\n(horse_00)"),
]


def _axes(draw, R, origin, length, K_small):
    t = np.array([0.0, 0.0, 3.0])
    pts = np.array([[0, 0, 0], [length, 0, 0], [0, length, 0], [0, 0, length]], float)
    uv = project_points(pts, R, t, K_small) + origin
    for i, (col, name) in enumerate(zip(((230, 60, 60), (60, 200, 60), (80, 120, 255)), "XYZ")):
        draw.line([tuple(uv[0]), tuple(uv[i + 1])], fill=col, width=3)
        draw.text(tuple(uv[i + 1] + 3), name, fill=col)


def main() -> None:
    mesh = load_mesh(ROOT / "samples" / "horse.obj")
    sheet = Image.new("RGB", (TILE * 3 + 260, TILE * 2 + 40), (255, 255, 255))
    d = ImageDraw.Draw(sheet)
    K = Intrinsics.from_fov(TILE, TILE, 45.0)
    with Renderer() as r:
        for i, (vp, label) in enumerate(PANELS):
            res = r.render(mesh, viewpoint_to_rotation(vp), np.array([0, 0, 3.0]), K, style="color")
            tile = np.full((TILE, TILE, 3), 235, np.uint8)
            tile[res.mask] = res.color[res.mask]
            im = Image.fromarray(tile)
            x0, y0 = (i % 3) * TILE, (i // 3) * (TILE + 20)
            sheet.paste(im, (x0, y0))
            _axes(d, viewpoint_to_rotation(vp), np.array([x0 - TILE / 2 + 30, y0 - TILE / 2 + 30]), 0.35, K.K)
            d.multiline_text((x0 + 6, y0 + TILE - 28), label, fill=(0, 0, 0))
    # top view of the camera positions
    cx, cy, rad = TILE * 3 + 130, 150, 90
    d.text((TILE * 3 + 20, 10), "seen from above (+Z up, toward you)", fill=(0, 0, 0))
    d.ellipse([cx - rad, cy - rad, cx + rad, cy + rad], outline=(160, 160, 160))
    d.line([cx, cy, cx + 40, cy], fill=(230, 60, 60), width=3)
    d.text((cx + 42, cy - 6), "+X", fill=(230, 60, 60))
    d.line([cx, cy, cx, cy - 40], fill=(60, 200, 60), width=3)
    d.text((cx + 3, cy - 52), "+Y", fill=(60, 200, 60))
    d.line([cx, cy, cx, cy + 45], fill=(0, 0, 0), width=1)
    d.text((cx + 4, cy + 30), "front (-Y)", fill=(0, 0, 0))
    for a in range(0, 360, 45):
        c = camera_direction(a, 0)
        px, py = cx + rad * c[0], cy - rad * c[1]
        d.ellipse([px - 5, py - 5, px + 5, py + 5], fill=(0, 0, 0))
        d.text((px + 7 * c[0] - 8, py - 9 * c[1] - 5 + (12 if c[1] < -0.5 else 0)), f"{a}", fill=(0, 0, 0))
    d.text((cx - 110, cy + rad + 20), "camera azimuth grows counter-clockwise", fill=(0, 0, 0))
    out = ROOT / "docs" / "img" / "conventions.png"
    out.parent.mkdir(parents=True, exist_ok=True)
    sheet.save(out)
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
