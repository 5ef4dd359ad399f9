"""Offscreen rendering of a :class:`pfs_cli.mesh.Mesh` (pyrender, headless).

* Poses are given in the OpenCV camera frame (``R_norm2cam``, ``t_norm2cam`` of
  the ``norm`` mesh, norm units: camera distances in bounding-sphere radii, ``*_radii``);
  the OpenGL flip happens here, through :func:`pfs_cli.camera.opencv_to_opengl`, and nowhere else.
* GL platform: ``PFS_GL_PLATFORM=egl|osmesa`` overrides; otherwise EGL when
  libEGL is installed, else OSMesa. It must be chosen before OpenGL is
  imported, so this module sets ``PYOPENGL_PLATFORM`` on import of pyrender.
* All ``Renderer`` objects of a process share one GL context (created on the
  first render, freed at exit); each keeps its own scenes. Create renderers
  inside each worker process (never fork after a GL context exists).
* Styles: ``grey`` (untextured, headlight-lit, as the paper's views) or
  ``color`` (the mesh's own texture / vertex colours, grey where it has none).
* Lighting (:mod:`pfs_cli.lighting`): each style has its own
  (:meth:`Lighting.default`: ambient light, a headlight and a light from the
  camera's upper left); ``render(..., lighting=Lighting(...))`` sets other light
  strengths and colours, adds lights fixed in the ``norm`` frame and overrides the
  material's roughness / metalness, for that render only (the next render without
  ``lighting`` has the default). The grey view style's depth shading
  (:func:`pfs_cli.lighting.shade_depth`) lives there too.
* Scenes are kept per ``(mesh object, style)``; :meth:`Renderer.forget` drops
  them (a mesh used once, or before a freed mesh's ``id`` can be reused).
"""

from __future__ import annotations

import atexit
import ctypes.util
import math
import os
from dataclasses import dataclass, field

import numpy as np

from .errors import PfsError

from .camera import Intrinsics, mask_to_bbox, opencv_to_opengl
from .lighting import Lighting, light_pose, shade_depth
from .pose import Viewpoint, angle_to_rotation_x, angle_to_rotation_y, viewpoint_to_rotation

DEFAULT_VIEW_ELEVATIONS_DEG = (0.0, 30.0)
DEFAULT_VIEW_AZIMUTHS_DEG = (0.0, 60.0, 120.0, 180.0, 240.0, 300.0)
VIEW_DISTANCE = 2.0  # camera distance for views, in radii (of the bounding sphere: norm units; as the paper)


class RenderError(PfsError):
    """The renderer could not start or render; the message says what to install or set."""


def gl_platform() -> str:
    """The GL platform to use (see module doc); sets PYOPENGL_PLATFORM if unset."""
    chosen = os.environ.get("PFS_GL_PLATFORM") or os.environ.get("PYOPENGL_PLATFORM")
    if not chosen:
        if ctypes.util.find_library("EGL"):
            chosen = "egl"
        elif ctypes.util.find_library("OSMesa"):
            chosen = "osmesa"
        else:
            raise RenderError(
                "no headless OpenGL found: install libegl1 libegl-mesa0 libgl1-mesa-dri libopengl0 libgl1 "
                "(EGL) or libosmesa6 (OSMesa), e.g. `make setup`"
            )
    if chosen not in ("egl", "osmesa"):
        raise RenderError(f"PFS_GL_PLATFORM={chosen!r}: use egl or osmesa")
    os.environ.setdefault("PYOPENGL_PLATFORM", chosen)
    return os.environ["PYOPENGL_PLATFORM"]


def _pyrender():
    gl_platform()
    import pyrender

    return pyrender


@dataclass
class RenderResult:
    color: np.ndarray  # (H, W, 3) uint8, black background
    depth: np.ndarray  # (H, W) float32, camera z in norm units, 0 = background
    mask: np.ndarray  # (H, W) bool: pixel centre covered (from the MSAA coverage; depth-only: depth > 0)

    @property
    def rgba(self) -> np.ndarray:
        return np.dstack([self.color, (self.mask * 255).astype(np.uint8)])


@dataclass
class _Scene:
    """A cached pyrender scene of one (mesh, style) and the lighting it is set to now."""

    mesh: object  # held, so that its id cannot be reused while the scene is cached
    scene: object
    mesh_node: object
    cam_node: object
    camera_lights: list  # [headlight node, side light node]
    lighting: Lighting
    materials: list  # (material, default roughnessFactor, default metallicFactor) of each primitive
    object_light_nodes: list = field(default_factory=list)


def fit_fov_deg(distance_radii: float, margin: float = 1.0) -> float:
    """Vertical field of view in which the unit bounding sphere (grown by ``margin``) fits at ``distance_radii``."""
    return math.degrees(2.0 * math.asin(min(1.0, margin / distance_radii)))


def viewpoint_pose(vp: Viewpoint, distance_radii: float) -> tuple[np.ndarray, np.ndarray]:
    """``(R_norm2cam, t_norm2cam)`` of a camera at ``vp`` looking at the origin from ``distance_radii``."""
    return viewpoint_to_rotation(vp), np.array([0.0, 0.0, float(distance_radii)])


_GL = None  # the process's one OffscreenRenderer


def _shared_context(width: int, height: int):
    global _GL
    pyrender = _pyrender()
    if _GL is None:
        try:
            _GL = pyrender.OffscreenRenderer(width, height)
        except Exception as e:
            plat = os.environ.get("PYOPENGL_PLATFORM")
            other = "osmesa" if plat == "egl" else "egl"
            raise RenderError(
                f"cannot start the {plat} renderer ({type(e).__name__}: {str(e)[:100]}); "
                f"install the GL libraries (`make setup`) or set PFS_GL_PLATFORM={other}"
            ) from None
        atexit.register(_delete_shared_context)
    elif (_GL.viewport_width, _GL.viewport_height) != (width, height):
        _GL.viewport_width, _GL.viewport_height = width, height
    return _GL


def _delete_shared_context():
    global _GL
    if _GL is not None:
        try:
            _GL.delete()
        except Exception:
            pass
        _GL = None


class Renderer:
    """A reusable offscreen renderer. ``with Renderer() as r: ...`` or call :meth:`close`."""

    def __init__(self):
        self._scenes: dict[tuple[int, str], _Scene] = {}  # (id(mesh), style) -> its scene

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def close(self):
        """Forget this renderer's scenes. The GL context is shared by the process and freed at exit
        (pyrender's EGL delete calls eglTerminate, which would kill every other context too)."""
        self._scenes.clear()

    @property
    def n_scenes(self) -> int:
        """How many scenes are cached (one per mesh and style)."""
        return len(self._scenes)

    def forget(self, mesh=None) -> None:
        """Drop the cached scenes of ``mesh`` (every style), or all of them when ``mesh`` is None.

        Scenes are keyed by ``id(mesh)``: forget a mesh used only once (its scene would stay until the
        cache is full), and forget everything before a mesh is freed and a new one loaded in a loop.
        The scenes of its simplified copies (:meth:`pfs_cli.mesh.Mesh.simplified`) go with it."""
        if mesh is None:
            self._scenes.clear()
            return
        meshes = [mesh, *getattr(mesh, "simplified_copies", ())]
        for key in [k for k, entry in self._scenes.items() if any(entry.mesh is m for m in meshes)]:
            del self._scenes[key]

    def _context(self, width: int, height: int):
        return _shared_context(width, height)

    def _scene(self, mesh, style: str, lighting: Lighting | None = None) -> _Scene:
        """The cached scene of (mesh, style), set to ``lighting`` (None: the style's default)."""
        key = (id(mesh), style)  # the entry holds the mesh, so its id cannot be reused while cached
        entry = self._scenes.get(key)
        if entry is None or entry.mesh is not mesh:
            entry = self._new_scene(mesh, style)
        self._set_lighting(entry, lighting or Lighting.default(style))
        return entry

    def _new_scene(self, mesh, style: str) -> _Scene:
        key = (id(mesh), style)
        if len(self._scenes) > 8:
            self._scenes.clear()
        pyrender = _pyrender()
        tm = mesh.trimesh
        if style == "grey":
            pm = pyrender.Mesh.from_trimesh(tm, smooth=False)
            for prim in pm.primitives:
                prim.material = pyrender.MetallicRoughnessMaterial(
                    baseColorFactor=(0.75, 0.75, 0.75, 1.0), metallicFactor=0.0, roughnessFactor=0.9, doubleSided=True
                )
                prim.color_0 = None
                prim.texcoord_0 = None
        elif style == "color":
            kind = getattr(tm.visual, "kind", None)
            pm = pyrender.Mesh.from_trimesh(tm, smooth=(kind == "vertex"))
            for prim in pm.primitives:
                if prim.material is not None:
                    prim.material.doubleSided = True
        else:
            raise ValueError(f"unknown render style {style!r} (grey or color)")
        lighting = Lighting.default(style)
        scene = pyrender.Scene(bg_color=(0.0, 0.0, 0.0, 0.0), ambient_light=lighting.ambient)
        mesh_node = scene.add(pm)
        cam_node = scene.add(pyrender.IntrinsicsCamera(1.0, 1.0, 0.5, 0.5, znear=0.01, zfar=100.0))
        camera_lights = [
            scene.add(pyrender.DirectionalLight(color=light.color, intensity=light.intensity))
            for light in (lighting.headlight, lighting.side_light)
        ]
        materials = [(prim.material, prim.material.roughnessFactor, prim.material.metallicFactor)
                     for prim in pm.primitives if prim.material is not None]
        self._scenes[key] = _Scene(mesh, scene, mesh_node, cam_node, camera_lights, lighting, materials)
        return self._scenes[key]

    def _set_lighting(self, entry: _Scene, lighting: Lighting) -> None:
        if lighting == entry.lighting:
            return
        pyrender = _pyrender()
        scene = entry.scene
        for node, light in zip(entry.camera_lights, (lighting.headlight, lighting.side_light)):
            node.light.intensity = light.intensity
            node.light.color = light.color
        scene.ambient_light = lighting.ambient
        for node in entry.object_light_nodes:
            scene.remove_node(node)
        entry.object_light_nodes = [
            scene.add(pyrender.DirectionalLight(color=light.color, intensity=light.intensity),
                      pose=light_pose(light.from_norm))
            for light in lighting.object_lights
        ]
        for material, roughness, metallic in entry.materials:
            material.roughnessFactor = roughness if lighting.roughness is None else lighting.roughness
            material.metallicFactor = metallic if lighting.metallic is None else lighting.metallic
        entry.lighting = lighting

    def render(
        self,
        mesh,
        R_norm2cam: np.ndarray,
        t_norm2cam: np.ndarray,
        intrinsics: Intrinsics,
        style: str = "grey",
        depth_only: bool = False,
        lighting: Lighting | None = None,
    ) -> RenderResult:
        """Render the ``norm`` mesh at a pose (OpenCV camera, norm units) with given intrinsics.

        ``lighting``: the lights and material of this render (None: :meth:`Lighting.default` of the style)."""
        pyrender = _pyrender()
        entry = self._scene(mesh, style, lighting)
        scene, cam_node, lights = entry.scene, entry.cam_node, entry.camera_lights
        cam_node.camera.fx, cam_node.camera.fy = intrinsics.fx, intrinsics.fy
        cam_node.camera.cx, cam_node.camera.cy = intrinsics.cx, intrinsics.cy
        # the pose in an OpenGL camera; the camera pose in the world (= norm) frame is its inverse
        R_norm2gl, t_norm2gl = opencv_to_opengl(R_norm2cam, t_norm2cam)
        cam_pose = np.eye(4)
        cam_pose[:3, :3] = R_norm2gl.T
        cam_pose[:3, 3] = -R_norm2gl.T @ t_norm2gl
        scene.set_pose(cam_node, cam_pose)
        scene.set_pose(lights[0], cam_pose)
        up_left = cam_pose.copy()
        tilt = angle_to_rotation_x(40.0) @ angle_to_rotation_y(-35.0)
        up_left[:3, :3] = cam_pose[:3, :3] @ tilt
        scene.set_pose(lights[1], up_left)
        gl = self._context(intrinsics.width, intrinsics.height)
        flags = pyrender.RenderFlags.SKIP_CULL_FACES
        try:
            if depth_only:
                depth = gl.render(scene, flags=flags | pyrender.RenderFlags.DEPTH_ONLY)
                color = np.zeros((*depth.shape, 3), np.uint8)
                mask = depth > 0
            else:
                rgba, depth = gl.render(scene, flags=flags | pyrender.RenderFlags.RGBA)
                # the mask from the resolved alpha (coverage >= 1/2 of the 4 MSAA samples) is centred
                # on the pixel; the depth buffer is blitted from one MSAA sample, about 0.3 px off
                mask = rgba[..., 3] >= 128
                color = np.array(rgba[..., :3], dtype=np.uint8)
                color[~mask] = 0
        except Exception as e:
            raise RenderError(f"render failed ({type(e).__name__}: {str(e)[:120]})") from None
        depth = np.asarray(depth, dtype=np.float32)
        return RenderResult(color, depth, mask)

    def render_viewpoint(
        self,
        mesh,
        vp: Viewpoint,
        size_px: int,
        distance_radii: float = VIEW_DISTANCE,
        fov_deg: float | None = None,
        style: str = "grey",
    ) -> RenderResult:
        """Render at a viewpoint, camera on the optical axis through the origin, square image."""
        intr = Intrinsics.from_fov(size_px, size_px, fov_deg or fit_fov_deg(distance_radii, margin=1.02))
        R_norm2cam, t_norm2cam = viewpoint_pose(vp, distance_radii)
        return self.render(mesh, R_norm2cam, t_norm2cam, intr, style=style)

    def render_grey(self, mesh, R_norm2cam: np.ndarray, distance_radii: float, size_px: int) -> RenderResult:
        """The grey view style at any rotation: the ``norm`` mesh on the optical axis at ``distance_radii``
        (the bounding sphere fits the square image of side ``size_px``), one depth-only pass
        shaded by :func:`shade_depth` (several times faster than a lit render on llvmpipe).
        The views and the refinement's renders (:mod:`pfs_cli.predict.refine`) both come from here."""
        intr = Intrinsics.from_fov(size_px, size_px, fit_fov_deg(distance_radii, margin=1.02))
        res = self.render(mesh, R_norm2cam, np.array([0.0, 0.0, float(distance_radii)]), intr, depth_only=True)
        res.color = shade_depth(res.depth, intr)
        return res

    def render_views(
        self,
        mesh,
        size_px: int,
        elevations_deg=DEFAULT_VIEW_ELEVATIONS_DEG,
        azimuths_deg=DEFAULT_VIEW_AZIMUTHS_DEG,
        style: str = "grey",
        tight: bool = True,
        supersample: int = 2,
    ) -> tuple[np.ndarray, list[Viewpoint]]:
        """The views ring: elevation-major order (all azimuths at the first elevation, then the next).

        Returns ``(views (V, size_px, size_px, 3) uint8, viewpoints)``; see :meth:`render_view_list`.
        """
        vps = [Viewpoint(a, e, 0.0) for e in elevations_deg for a in azimuths_deg]
        return self.render_view_list(mesh, vps, size_px, style=style, tight=tight, supersample=supersample), vps

    def render_view_list(self, mesh, viewpoints, size_px: int, style: str = "grey", tight: bool = True, supersample: int = 2) -> np.ndarray:
        """Views at the given viewpoints, each looking at the origin from :data:`VIEW_DISTANCE`.

        With ``tight`` each view is cropped to the object's box and resize-padded to ``size_px``
        (as the paper's views); otherwise the whole bounding sphere fits the view.
        Returns (V, size_px, size_px, 3) uint8, black background.
        """
        from PIL import Image

        from .images import resize_and_pad

        render_size_px = max(size_px * supersample, 64)
        out = []
        for vp in viewpoints:
            if style == "grey":
                res = self.render_grey(mesh, viewpoint_to_rotation(vp), VIEW_DISTANCE, render_size_px)
            else:
                res = self.render_viewpoint(mesh, vp, render_size_px, style=style)
            img = Image.fromarray(res.color)
            box = mask_to_bbox(res.mask) if tight else None
            if box is not None:
                img = resize_and_pad(img, box, size_px)
            else:
                img = img.resize((size_px, size_px), Image.BILINEAR)
            out.append(np.asarray(img))
        return np.stack(out)
