"""The lights and shading of renders: :class:`Light`, :class:`Lighting` (the public lighting API of
:meth:`pfs_cli.render.Renderer.render`) and :func:`shade_depth`, the grey view style's Lambert shading
computed from a depth map.

* Each render style has its own lighting (:meth:`Lighting.default`: ambient light, a headlight and a
  light from the camera's upper left); ``Renderer.render(..., lighting=Lighting(...))`` sets other
  light strengths and colours, adds lights fixed in the ``norm`` frame and overrides the material's
  roughness / metalness, for that render only.
* Directions are in the ``norm`` (object) frame; light poses are OpenGL poses (a directional light
  shines along its -z), used only by :mod:`pfs_cli.render`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .camera import Intrinsics, mask_to_bbox


def _rgb(value) -> tuple[float, float, float]:
    rgb = tuple(float(c) for c in np.broadcast_to(np.asarray(value, dtype=np.float64), (3,)))
    if not all(0.0 <= c <= 1.0 for c in rgb):
        raise ValueError(f"an RGB colour has components in [0, 1], got {rgb}")
    return rgb


@dataclass(frozen=True)
class Light:
    """A directional light: ``intensity`` (pyrender's units) and RGB ``color`` in [0, 1].

    ``from_norm``: ``None`` for the two camera lights of :class:`Lighting` (posed with the camera by
    :meth:`Renderer.render`); for an object light, the direction (``norm`` frame) the light
    comes FROM (it shines along ``-from_norm``), fixed to the object whatever the camera pose.
    """

    intensity: float
    color: tuple[float, float, float] = (1.0, 1.0, 1.0)
    from_norm: tuple[float, float, float] | None = None

    def __post_init__(self):
        object.__setattr__(self, "intensity", float(self.intensity))
        object.__setattr__(self, "color", _rgb(self.color))
        if self.from_norm is not None:
            d = tuple(float(c) for c in np.asarray(self.from_norm, dtype=np.float64).reshape(3))
            if not np.linalg.norm(d) > 0:
                raise ValueError("a light's from_norm direction must be non-zero")
            object.__setattr__(self, "from_norm", d)


@dataclass(frozen=True)
class Lighting:
    """The lights and material of a render (``Renderer.render(..., lighting=...)``).

    The camera lights move with the camera: ``headlight`` along the optical axis, ``side_light``
    from the camera's upper left (turned 40 deg about its x axis, then -35 deg about its y axis).
    ``object_lights`` (each with ``from_norm``) are fixed in the ``norm`` frame. ``roughness`` /
    ``metallic``: the metallic-roughness factors of every material of the mesh; ``None`` keeps the
    mesh's own. :meth:`default` gives a style's lighting, the one of a render without ``lighting``.
    """

    ambient: tuple[float, float, float]  # RGB ambient light
    headlight: Light
    side_light: Light
    object_lights: tuple[Light, ...] = ()
    roughness: float | None = None
    metallic: float | None = None

    def __post_init__(self):
        object.__setattr__(self, "ambient", _rgb(self.ambient))
        object.__setattr__(self, "object_lights", tuple(self.object_lights))
        if self.headlight.from_norm is not None or self.side_light.from_norm is not None:
            raise ValueError("the headlight and side light move with the camera: give them no from_norm")
        if any(light.from_norm is None for light in self.object_lights):
            raise ValueError("an object light needs its from_norm direction")
        for name in ("roughness", "metallic"):
            v = getattr(self, name)
            if v is not None:
                if not 0.0 <= float(v) <= 1.0:
                    raise ValueError(f"lighting {name} must be in [0, 1], got {v}")
                object.__setattr__(self, name, float(v))

    @classmethod
    def default(cls, style: str) -> "Lighting":
        """The lighting of a style's scene: white headlight 1.6, side light 1.0, ambient 0.25 (grey) / 0.4 (color)."""
        if style not in ("grey", "color"):
            raise ValueError(f"unknown render style {style!r} (grey or color)")
        ambient = 0.25 if style == "grey" else 0.4
        return cls(ambient=(ambient,) * 3, headlight=Light(1.6), side_light=Light(1.0))


def light_pose(from_norm) -> np.ndarray:
    """Pose of a pyrender directional light shining along ``-from_norm`` (OpenGL lights shine along -z)."""
    direction = np.asarray(from_norm, dtype=np.float64)
    z = direction / np.linalg.norm(direction)
    x = np.cross([0.0, 0.0, 1.0], z)
    x = x / np.linalg.norm(x) if np.linalg.norm(x) > 1e-6 else np.array([1.0, 0.0, 0.0])
    pose = np.eye(4)
    pose[:3, :3] = np.stack([x, np.cross(z, x), z], axis=1)
    return pose


def shade_depth(depth: np.ndarray, intr: Intrinsics, ambient: float = 0.25, light: float = 0.7) -> np.ndarray:
    """Grey Lambert shading (headlight plus a light from above-left) computed from a depth map.

    Normals come from the back-projected depth, with per-pixel one-sided differences that
    avoid stepping across depth edges. Returns (H, W, 3) uint8, black where depth is 0.
    """
    h, w = depth.shape
    out = np.zeros((h, w, 3), np.uint8)
    box = mask_to_bbox(depth > 0)
    if box is None:
        return out
    x0, y0 = max(box[0] - 1, 0), max(box[1] - 1, 0)
    x1, y1 = min(box[0] + box[2] + 1, w), min(box[1] + box[3] + 1, h)
    z = depth[y0:y1, x0:x1].astype(np.float32)
    mask = z > 0
    u = ((np.arange(x0, x1) + 0.5 - intr.cx) / intr.fx).astype(np.float32)
    v = ((np.arange(y0, y1) + 0.5 - intr.cy) / intr.fy).astype(np.float32)
    P = np.stack([u[None, :] * z, v[:, None] * z, z], axis=2)  # camera points, OpenCV
    far = np.float32(1e9)

    def grad(axis):
        d = np.diff(P, axis=axis)  # d[k] = P[k+1] - P[k]
        m = mask.astype(np.float32)
        pad = [(0, 0)] * 3
        pad[axis] = (1, 0)
        bwd = np.pad(d, pad, mode="edge")  # P[k] - P[k-1]
        pad[axis] = (0, 1)
        fwd = np.pad(d, pad, mode="edge")  # P[k+1] - P[k]
        mpad = [(0, 0)] * 2
        mpad[axis] = (1, 1)
        mm = np.pad(m, mpad)
        sl_next = [slice(None)] * 2
        sl_prev = [slice(None)] * 2
        sl_next[axis], sl_prev[axis] = slice(2, None), slice(0, -2)
        zf = np.abs(fwd[..., 2]) + (1 - mm[tuple(sl_next)]) * far
        zb = np.abs(bwd[..., 2]) + (1 - mm[tuple(sl_prev)]) * far
        return np.where((zf <= zb)[..., None], fwd, bwd)

    n = np.cross(grad(1), grad(0))
    n /= np.maximum(np.linalg.norm(n, axis=2, keepdims=True), 1e-12)
    view = -P / np.maximum(np.linalg.norm(P, axis=2, keepdims=True), 1e-12)
    facing = np.sum(n * view, axis=2)
    n *= np.where(facing < 0, -1.0, 1.0).astype(np.float32)[..., None]  # face the camera (no culling)
    above_left = np.array([-0.45, -0.6, -0.66], np.float32)
    above_left /= np.linalg.norm(above_left)
    shade = ambient + light * np.abs(facing) + 0.3 * np.clip(n @ above_left, 0, 1)
    grey = np.clip(shade * (0.75 * 255.0), 0, 255).astype(np.uint8)
    grey[~mask] = 0
    out[y0:y1, x0:x1] = grey[..., None]
    return out
