"""Make the shipped samples: a textured low-poly horse and photos of it at known poses.

    python samples/make_samples.py            # writes samples/horse.obj (+ .mtl, texture) and samples/photos/

The horse is built from primitives in a Y-up frame (pfs's default ``--up y``), its head
towards +Z, so after loading it faces -Y: azimuth 0 looks it in the face. Each photo
``photos/horse_NN.jpg`` comes with ``horse_NN.json`` (the ground truth in the same format
as ``pfs predict`` output: viewpoint, R_obj2cam, t_obj2cam, box, intrinsics) and
``horse_NN_mask.png`` (the object's true silhouette).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))

from pfs_cli.camera import Intrinsics, mask_to_bbox, ray_direction, translation_on_ray  # noqa: E402
from pfs_cli.camera import allocentric_to_egocentric, bbox_center, egocentric_to_allocentric  # noqa: E402
from pfs_cli.pose import CONVENTION_ID, Viewpoint, rotation_to_viewpoint, viewpoint_to_rotation  # noqa: E402

# (azimuth, elevation, in-plane) deg seen along the ray to the object centre, where the centre
# appears (u, v) px, depth (in bounding-sphere radii). The recorded ground truth is relative to the
# ray through the box centre instead (what a crop sees), so it differs from these by a degree or two.
PHOTO_POSES = [
    ((35.0, 12.0, 0.0), (300.0, 250.0), 4.2),
    ((120.0, 25.0, -8.0), (420.0, 220.0), 5.0),
    ((250.0, 5.0, 6.0), (230.0, 280.0), 4.6),
    ((300.0, 35.0, 0.0), (330.0, 230.0), 3.8),
]
IMAGE_W, IMAGE_H, FOV_Y_DEG = 640, 480, 45.0

# texture atlas regions (u0, v0, u1, v1) in [0, 1]: coat, mane/tail, hooves, face
REGIONS = {"coat": (0.0, 0.0, 0.5, 1.0), "mane": (0.5, 0.0, 1.0, 0.5), "hoof": (0.5, 0.5, 0.75, 1.0), "face": (0.75, 0.5, 1.0, 1.0)}


def _texture(rng: np.random.Generator, size: int = 256) -> np.ndarray:
    img = np.zeros((size, size, 3), np.float32)
    yy, xx = np.mgrid[0:size, 0:size] / size
    noise = rng.normal(size=(size // 8, size // 8))
    noise = np.kron(noise, np.ones((8, 8)))[:size, :size]
    coat = np.array([0.55, 0.33, 0.17]) + 0.06 * noise[..., None]
    spots = ((np.sin(xx * 40) * np.sin(yy * 33) + 0.3 * noise) > 0.9)[..., None]
    coat = np.where(spots, np.array([0.92, 0.88, 0.82]), coat)  # a piebald coat
    mane = np.array([0.12, 0.08, 0.06]) + 0.03 * noise[..., None]
    hoof = np.array([0.05, 0.05, 0.05]) + 0.0 * noise[..., None]
    face = np.array([0.62, 0.40, 0.22]) + 0.04 * noise[..., None]
    for name, val in (("coat", coat), ("mane", mane), ("hoof", hoof), ("face", face)):
        u0, v0, u1, v1 = REGIONS[name]
        sl = (slice(int(v0 * size), int(v1 * size)), slice(int(u0 * size), int(u1 * size)))
        img[sl] = val[sl] if val.shape[:2] == (size, size) else val
    # blaze on the face region
    u0, v0, u1, v1 = REGIONS["face"]
    img[int(0.55 * size) : int(0.95 * size), int(0.85 * size) : int(0.9 * size)] = (0.95, 0.95, 0.95)
    return (np.clip(img, 0, 1) * 255).astype(np.uint8)


def _part(mesh, region: str):
    """UV-map a part into its atlas region by a cylindrical projection about its own axis."""
    v = mesh.vertices - mesh.vertices.mean(axis=0)
    ang = (np.arctan2(v[:, 0], v[:, 1]) / (2 * np.pi)) + 0.5
    h = v[:, 2] if np.ptp(v[:, 2]) > 0 else v[:, 1]
    h = (h - h.min()) / max(np.ptp(h), 1e-9)
    u0, v0, u1, v1 = REGIONS[region]
    uv = np.stack([u0 + (u1 - u0) * (0.05 + 0.9 * ang), 1.0 - (v0 + (v1 - v0) * (0.05 + 0.9 * h))], axis=1)
    return mesh, uv


def make_horse(rng: np.random.Generator):
    """The horse as one textured trimesh, Y up, head towards +Z, in metres (~2.3 m long)."""
    import trimesh
    from trimesh.creation import box, capsule, cone, cylinder, icosphere
    from trimesh.transformations import rotation_matrix, translation_matrix

    def place(m, rot=None, at=(0, 0, 0)):
        T = translation_matrix(at)
        if rot is not None:
            T = T @ rotation_matrix(np.radians(rot[0]), rot[1])
        m.apply_transform(T)
        return m

    X = [1, 0, 0]
    parts = []
    body = icosphere(subdivisions=2, radius=1.0)
    body.apply_scale([0.42, 0.45, 0.85])
    parts.append(_part(place(body, at=(0, 1.35, 0)), "coat"))
    for sx in (-0.22, 0.22):
        for sz, name in ((0.55, "front"), (-0.6, "back")):
            leg = cylinder(radius=0.09 if name == "front" else 0.11, height=1.05, sections=10)
            parts.append(_part(place(leg, (90, X), (sx, 0.62, sz)), "coat"))
            hoof = cylinder(radius=0.11, height=0.12, sections=10)
            parts.append(_part(place(hoof, (90, X), (sx, 0.06, sz)), "hoof"))
    neck = capsule(height=0.75, radius=0.17, count=[10, 10])
    parts.append(_part(place(neck, (-40, X), (0, 1.85, 0.85)), "coat"))
    mane = box(extents=[0.06, 0.2, 0.8])
    parts.append(_part(place(mane, (-50, X), (0, 2.0, 0.72)), "mane"))
    head = box(extents=[0.26, 0.28, 0.62])
    parts.append(_part(place(head, (25, X), (0, 2.22, 1.3)), "face"))
    for sx in (-0.08, 0.08):
        ear = cone(radius=0.05, height=0.17, sections=8)
        parts.append(_part(place(ear, (-90, X), (sx, 2.42, 1.08)), "mane"))
    tail = cone(radius=0.09, height=0.8, sections=10)
    parts.append(_part(place(tail, (200, X), (0, 1.55, -0.85)), "mane"))

    verts, faces, uvs, off = [], [], [], 0
    for m, uv in parts:
        verts.append(m.vertices)
        faces.append(m.faces + off)
        uvs.append(uv)
        off += len(m.vertices)
    from PIL import Image

    tex = Image.fromarray(_texture(rng))
    material = trimesh.visual.material.SimpleMaterial(image=tex, diffuse=(255, 255, 255, 255))
    visual = trimesh.visual.TextureVisuals(uv=np.concatenate(uvs), image=tex, material=material)
    return trimesh.Trimesh(np.concatenate(verts), np.concatenate(faces), visual=visual, process=False)


def background(rng: np.random.Generator, w: int = IMAGE_W, h: int = IMAGE_H) -> np.ndarray:
    """A meadow: sky gradient with soft clouds over a grassy field with texture and a horizon."""
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    horizon = 0.42 * h + 12 * np.sin(xx / 90.0)
    sky_t = np.clip(yy / horizon, 0, 1)[..., None]
    sky = (1 - sky_t) * np.array([0.45, 0.62, 0.88]) + sky_t * np.array([0.80, 0.87, 0.95])

    def smooth_noise(scale):
        n = rng.normal(size=(h // scale + 2, w // scale + 2))
        from PIL import Image

        img = Image.fromarray(((n - n.min()) / np.ptp(n) * 255).astype(np.uint8)).resize((w, h), Image.BICUBIC)
        return np.asarray(img, np.float32) / 255.0 - 0.5

    clouds = np.clip(smooth_noise(40) * 2.5, 0, 1)[..., None]
    sky = sky * (1 - clouds * 0.6) + clouds * 0.6
    grass_t = np.clip((yy - horizon) / (h - horizon.min()), 0, 1)[..., None]
    grass = (1 - grass_t) * np.array([0.42, 0.55, 0.25]) + grass_t * np.array([0.22, 0.40, 0.12])
    grass = grass + 0.10 * smooth_noise(6)[..., None] + 0.06 * rng.normal(size=(h, w, 1))
    ground = (yy > horizon)[..., None]
    img = np.where(ground, grass, sky)
    return (np.clip(img, 0, 1) * 255).astype(np.uint8)


def make_photos(mesh_path: Path, out_dir: Path, rng: np.random.Generator) -> None:
    from PIL import Image

    from pfs_cli.mesh import load_mesh
    from pfs_cli.render import Renderer

    mesh = load_mesh(mesh_path)  # default up axis
    intr = Intrinsics.from_fov(IMAGE_W, IMAGE_H, FOV_Y_DEG)
    out_dir.mkdir(parents=True, exist_ok=True)
    with Renderer() as r:
        for i, ((a, e, ip), (u, v), depth) in enumerate(PHOTO_POSES):
            vp = Viewpoint(a, e, ip)
            ray = ray_direction((u, v), intr.K)
            R_norm2cam = allocentric_to_egocentric(viewpoint_to_rotation(vp), ray)
            t_norm2cam = translation_on_ray(ray, depth)  # norm units
            res = r.render(mesh, R_norm2cam, t_norm2cam, intr, style="color")
            bg = background(rng)
            alpha = res.mask[..., None].astype(np.float32)
            img = (res.color * alpha + bg * (1 - alpha)).astype(np.uint8)
            name = f"horse_{i:02d}"
            Image.fromarray(img).save(out_dir / f"{name}.jpg", quality=92)
            Image.fromarray((res.mask * 255).astype(np.uint8)).save(out_dir / f"{name}_mask.png")
            R_obj2cam, t_obj2cam = mesh.pose_to_orig(R_norm2cam, t_norm2cam / mesh.scale)
            bbox = mask_to_bbox(res.mask)
            # the viewpoint as the crop sees it: relative to the ray through the box centre
            box_ray = ray_direction(bbox_center(bbox), intr.K)
            vp_box = rotation_to_viewpoint(egocentric_to_allocentric(R_norm2cam, box_ray))
            gt = {
                "image": f"{name}.jpg",
                "mesh": "../horse.obj",
                "bbox": list(bbox),
                "viewpoint": {k: round(v, 4) for k, v in vp_box.as_dict().items()},
                "frame": "egocentric",
                "R_obj2cam": R_obj2cam.tolist(),
                "t_obj2cam": t_obj2cam.tolist(),
                "intrinsics": intr.as_dict(),
                "up": mesh.up,
                "convention": CONVENTION_ID,
                "note": "ground truth; viewpoint: of the mesh (up y) seen along the ray through the box centre",
            }
            (out_dir / f"{name}.json").write_text(json.dumps(gt, indent=2) + "\n")
            print(f"wrote {out_dir / name}.jpg  viewpoint {vp.as_dict()}  bbox {gt['bbox']}")


def main() -> None:
    rng = np.random.default_rng(7)
    horse = make_horse(rng)
    out = HERE / "horse.obj"
    horse.export(out, include_texture=True, mtl_name="horse.mtl")
    print(f"wrote {out} ({len(horse.faces)} faces)")
    make_photos(out, HERE / "photos", rng)


if __name__ == "__main__":
    main()
