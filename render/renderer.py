"""Offscreen RGB-D rendering of posed object models with pyrender.

One GL context serves every view and every object: meshes and textures are uploaded once
per model and stay on the GPU; a render only moves nodes and the camera. Poses and K are in
the OpenCV convention; the conversion to OpenGL happens here and nowhere else.

Each render makes two passes: a colour pass (4x multisampled, antialiased RGB) and a
segmentation pass without multisampling, whose depth and instance ids are exact at pixel
centres.
"""

import importlib
import importlib.util
import os
import sys
import types
from dataclasses import dataclass

import numpy as np

from kpgen.errors import SetupError
from kpgen.geometry import CV_TO_GL, transform
from kpgen.mesh import vertex_normals
from kpgen.render.environment import linear_to_srgb
from kpgen.render.shading import Ambient, shade, surfels

GL_PLATFORMS = ("egl", "osmesa")
GL_PACKAGES = {
    "egl": "libegl1 libegl-mesa0 libgl1-mesa-dri (Debian/Ubuntu) or the NVIDIA driver",
    "osmesa": "libosmesa6 (Debian/Ubuntu) and PyOpenGL>=3.1.7",
}


@dataclass
class RenderResult:
    """rgb (H,W,3) uint8; depth (H,W) float32 metres, 0 = background;
    instance (H,W) uint8, 0 = background, i = the i-th instance passed in (1-based)."""

    rgb: np.ndarray
    depth: np.ndarray
    instance: np.ndarray


@dataclass(frozen=True)
class Projection:
    """A camera for `Renderer.render_depth_view`, OpenCV axes: a pixel of a point (x, y, z) is
    (fx x / z + cx, fy y / z + cy), or (fx x + cx, fy y + cy) when ``orthographic`` (fx, fy
    then pixels per metre and cx, cy the image centre); depth is z, within [znear, zfar] m."""

    orthographic: bool
    fx: float
    fy: float
    cx: float
    cy: float
    znear: float
    zfar: float

    def project(self, points: np.ndarray) -> np.ndarray:
        """(2,N) float32 pixel coordinates (u, v) of (3,N) points in this camera's frame."""
        x, y, z = points
        if not self.orthographic:
            x, y = x / np.maximum(z, 1e-9), y / np.maximum(z, 1e-9)
        return np.stack([self.fx * x + self.cx, self.fy * y + self.cy]).astype(np.float32)


def _import_pyrender(gl: str):
    """Import pyrender's offscreen parts for the chosen GL platform (`_pyrender_offscreen`), or
    raise `SetupError` with what to install."""
    if gl not in GL_PLATFORMS:
        raise SetupError(f"unknown GL platform {gl!r}; use one of {', '.join(GL_PLATFORMS)}")
    current = os.environ.setdefault("PYOPENGL_PLATFORM", gl)
    if current != gl:
        if "OpenGL" in sys.modules:
            raise SetupError(f"OpenGL is already loaded for {current!r} in this process; cannot switch to {gl!r}")
        os.environ["PYOPENGL_PLATFORM"] = gl
    try:
        return _pyrender_offscreen()
    except Exception as error:
        raise SetupError(f"cannot load pyrender for {gl} ({error}); install {GL_PACKAGES[gl]}") from None


def _pyrender_offscreen() -> types.SimpleNamespace:
    """The pyrender classes the renderer uses, imported without pyrender's interactive viewer.

    pyrender's ``__init__`` imports its ``Viewer``, and with it pyglet and imageio (about 0.1 s of
    every start-up) that offscreen rendering never uses. Where pyrender is not loaded yet, its
    package is made without running ``__init__`` and only the offscreen modules are imported;
    the first access to any other name of the package (``pyrender.Viewer``, ``from pyrender
    import Scene`` elsewhere) runs ``__init__`` then, so other code still sees all of pyrender.
    """
    if "pyrender" not in sys.modules:
        spec = importlib.util.find_spec("pyrender")
        package = importlib.util.module_from_spec(spec)

        def complete(name):  # the package's module __getattr__: only names not set yet get here
            if package.__dict__.pop("__getattr__", None) is None:
                raise AttributeError(f"module 'pyrender' has no attribute {name!r}")
            spec.loader.exec_module(package)
            return getattr(package, name)

        package.__getattr__ = complete
        sys.modules["pyrender"] = package
        try:
            for part in _PYRENDER_PARTS:
                importlib.import_module(f"pyrender.{part}")
        except BaseException:
            for name in [name for name in sys.modules if name == "pyrender" or name.startswith("pyrender.")]:
                del sys.modules[name]
            raise
    pyrender = sys.modules["pyrender"]
    return types.SimpleNamespace(
        Scene=pyrender.scene.Scene, Node=pyrender.node.Node, Mesh=pyrender.mesh.Mesh,
        Primitive=pyrender.primitive.Primitive, MetallicRoughnessMaterial=pyrender.material.MetallicRoughnessMaterial,
        Texture=pyrender.texture.Texture, IntrinsicsCamera=pyrender.camera.IntrinsicsCamera,
        OrthographicCamera=pyrender.camera.OrthographicCamera,
        OffscreenRenderer=pyrender.offscreen.OffscreenRenderer, RenderFlags=pyrender.constants.RenderFlags)


# The pyrender modules `_pyrender_offscreen` imports (their own imports bring the rest they need).
_PYRENDER_PARTS = ("constants", "camera", "material", "texture", "primitive", "mesh", "node", "scene", "offscreen")


class Renderer:
    """Renders lists of (model, pose) instances; one GL context for its whole life.

    The GPU copies of the ``max_models`` most recently rendered models are kept; older ones
    are freed (or call `forget`). Use as a context manager or call `close()`. Not
    thread-safe; one per process.
    """

    def __init__(self, gl: str = "egl", max_models: int = 16):
        self.gl = gl
        self.max_models = max_models
        self._pyrender = _import_pyrender(gl)
        self._offscreen = None
        self._scene = self._pyrender.Scene(bg_color=[0.0, 0.0, 0.0, 1.0], ambient_light=[0.0] * 3)
        # id(model) -> (model, [pyrender.Node, ...]), one node per instance slot, least recent first.
        # Holding the model keeps its id from being reused while it is cached.
        self._slots = {}
        self._textures = {}  # id(part) -> pyrender.Texture, shared by that part's slots
        self._camera_node = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def forget(self, model):
        """Free the GPU copy of ``model`` (it is uploaded again if rendered later)."""
        entry = self._slots.pop(id(model), None)
        if entry is None:
            return
        for node in entry[1]:
            self._scene.remove_node(node)
        for part in model.parts:
            self._textures.pop(id(part), None)

    def close(self):
        if self._offscreen is not None:
            self._offscreen.delete()
            self._offscreen = None

    def render(self, instances, K: np.ndarray, width: int, height: int, lit: bool = False,
               lights=(), ambient: float = 0.3, background=(0, 0, 0)) -> RenderResult:
        """Render ``instances``, a list of ``(ObjectModel, pose)`` with 4x4 object-to-camera poses.

        Unlit (default) shows textures and vertex colours exactly as they are; lit shades
        them with ``lights`` (a list of `kpgen.render.shading.Light`) plus ``ambient`` uniform
        white light (`kpgen.render.shading.shade` with its default material, no shadows).
        ``background`` is an RGB uint8 triple.
        """
        nodes = self._prepare(instances, K, width, height)
        rgb, _ = self._colour_pass(background)
        instance, depth = self._segmentation_pass(nodes)
        if lit:
            radiance = shade(rgb, surfels(depth, K), lights, Ambient(ambient))
            rgb = np.where((depth > 0)[..., None], linear_to_srgb(radiance), rgb)
        return RenderResult(rgb, depth, instance)

    def render_colour(self, instances, K: np.ndarray, width: int, height: int, background=(0, 0, 0)):
        """Only the unlit colour pass: ``(rgb (H,W,3) uint8, depth (H,W) float32 m)``. Its depth
        is one of the four multisamples: ``depth > 0`` misses exact silhouettes by a fraction
        of a pixel, good enough for a mask that is eroded anyway, and a third cheaper."""
        self._prepare(instances, K, width, height)
        return self._colour_pass(background)

    def render_depth_view(self, instances, view: np.ndarray, projection: Projection, width: int, height: int):
        """(H,W) float32 depth (m, 0 = nothing) of ``instances`` seen from another camera:
        ``view`` (4,4) maps this scene's camera frame into that camera's (OpenCV axes). For
        shadow maps; the scene's own camera is left as it was."""
        self._ensure_context(width, height)
        self._place_instances(instances)
        pyrender = self._pyrender
        if projection.orthographic:
            camera = pyrender.OrthographicCamera(xmag=width / (2 * projection.fx), ymag=height / (2 * projection.fy),
                                                 znear=projection.znear, zfar=projection.zfar)
        else:
            camera = pyrender.IntrinsicsCamera(fx=projection.fx, fy=projection.fy, cx=projection.cx + 0.5,
                                               cy=projection.cy + 0.5, znear=projection.znear, zfar=projection.zfar)
        node = self._scene.add(camera, pose=CV_TO_GL @ np.linalg.inv(view) @ CV_TO_GL)
        main = self._scene.main_camera_node
        self._scene.main_camera_node = node
        try:
            depth = self._offscreen.render(self._scene, flags=pyrender.RenderFlags.DEPTH_ONLY
                                           | pyrender.RenderFlags.SKIP_CULL_FACES)
        finally:
            self._scene.remove_node(node)
            if main is not None:
                self._scene.main_camera_node = main
        depth = depth.astype(np.float32)
        if projection.orthographic:
            depth = _orthographic_depth(depth, projection.znear, projection.zfar)
        return depth

    def render_masks(self, instances, K: np.ndarray, width: int, height: int):
        """Only the exact pass: ``(instance (H,W) uint8, depth (H,W) float32 m)`` as in `render`."""
        return self._segmentation_pass(self._prepare(instances, K, width, height))

    def _prepare(self, instances, K, width, height) -> list:
        self._ensure_context(width, height)
        nodes = self._place_instances(instances)
        self._place_camera(instances, K, width, height)
        return nodes

    def _colour_pass(self, background):
        """The unlit, 4x multisampled colour pass of the prepared scene: (rgb, depth)."""
        self._scene.bg_color = np.append(np.asarray(background, dtype=float) / 255.0, 1.0)
        flags = self._pyrender.RenderFlags.SKIP_CULL_FACES | self._pyrender.RenderFlags.FLAT
        rgb, depth = self._offscreen.render(self._scene, flags=flags)
        return np.ascontiguousarray(rgb[..., :3]), depth.astype(np.float32)

    def _segmentation_pass(self, nodes):
        """Instance ids and depth, exact at pixel centres (no multisampling)."""
        flags = self._pyrender.RenderFlags.SEG | self._pyrender.RenderFlags.SKIP_CULL_FACES
        seg_map = {node: (index, 0, 0) for index, node in enumerate(nodes, start=1)}
        seg, depth = self._offscreen.render(self._scene, flags=flags, seg_node_map=seg_map)
        return np.ascontiguousarray(seg[..., 0]), depth.astype(np.float32)

    # -- scene management -------------------------------------------------------------

    def _ensure_context(self, width: int, height: int):
        if self._offscreen is None:
            try:
                self._offscreen = self._pyrender.OffscreenRenderer(width, height)
            except Exception as error:
                raise SetupError(
                    f"no working {self.gl.upper()} GL context ({type(error).__name__}); "
                    f"install {GL_PACKAGES[self.gl]}, or try --gl "
                    f"{'osmesa' if self.gl == 'egl' else 'egl'}") from None
        elif (self._offscreen.viewport_width, self._offscreen.viewport_height) != (width, height):
            self._offscreen.viewport_width, self._offscreen.viewport_height = width, height

    def _place_instances(self, instances):
        """Show one slot per instance at its pose, hide every other slot; the shown nodes in order."""
        for _, nodes in self._slots.values():
            for node in nodes:
                node.mesh.is_visible = False
        used, shown = {}, []
        for model, pose in instances:
            slot = used.get(id(model), 0)
            used[id(model)] = slot + 1
            node = self._slot_node(model, slot)
            node.mesh.is_visible = True
            self._scene.set_pose(node, CV_TO_GL @ np.asarray(pose, dtype=float))
            shown.append(node)
        return shown

    def _slot_node(self, model, slot: int):
        entry = self._slots.pop(id(model), None) or (model, [])
        self._slots[id(model)] = entry  # now the most recently used
        while len(self._slots) > self.max_models:
            self.forget(next(iter(self._slots.values()))[0])
        nodes = entry[1]
        while len(nodes) <= slot:
            node = self._pyrender.Node(mesh=self._make_mesh(model), matrix=np.eye(4))
            self._scene.add_node(node)
            nodes.append(node)
        return nodes[slot]

    def _make_mesh(self, model):
        pyrender = self._pyrender
        primitives = []
        for part in model.parts:
            normals = vertex_normals(part.vertices, part.faces)
            material = pyrender.MetallicRoughnessMaterial(
                baseColorFactor=[1.0, 1.0, 1.0, 1.0], metallicFactor=0.0, roughnessFactor=0.8,
                alphaMode="OPAQUE", doubleSided=True,
                baseColorTexture=self._texture(part) if part.textured else None)
            colors = None
            if not part.textured:
                colors = (part.colors / 255.0 if part.colors is not None
                          else np.full((len(part.vertices), 3), 0.7))
            primitives.append(pyrender.Primitive(
                positions=part.vertices.astype(np.float32), normals=normals.astype(np.float32),
                indices=part.faces.astype(np.uint32),
                texcoord_0=part.uv.astype(np.float32) if part.textured else None,
                color_0=None if colors is None else colors.astype(np.float32),
                material=material))
        return self._pyrender.Mesh(primitives=primitives, is_visible=False)

    def _texture(self, part):
        if id(part) not in self._textures:
            self._textures[id(part)] = self._pyrender.Texture(source=part.texture, source_channels="RGB")
        return self._textures[id(part)]

    def _place_camera(self, instances, K, width, height):
        """An intrinsics camera at the origin; near and far planes bracket the instances. One
        camera node for the renderer's life, its intrinsics set per render."""
        znear, zfar = _depth_range(instances)
        # OpenCV puts pixel centres at integers, OpenGL at integer + 0.5.
        intrinsics = dict(fx=K[0, 0], fy=K[1, 1], cx=K[0, 2] + 0.5, cy=K[1, 2] + 0.5, znear=znear, zfar=zfar)
        if self._camera_node is None:
            self._camera_node = self._scene.add(self._pyrender.IntrinsicsCamera(**intrinsics), pose=np.eye(4))
            return
        for name, value in intrinsics.items():
            setattr(self._camera_node.camera, name, value)


_shared = {}


def shared_renderer(gl: str = "egl") -> "Renderer":
    """The process's renderer for ``gl``, made on first use and kept until the process ends.

    Several EGL contexts in one process fight over the display (deleting one can end the
    others), so library code that is not handed a renderer takes this one.
    """
    if gl not in _shared:
        _shared[gl] = Renderer(gl, max_models=128)
    return _shared[gl]


def _depth_range(instances):
    """(znear, zfar) in metres that contain every instance's bounding sphere."""
    if not instances:
        return 0.01, 10.0
    near, far = np.inf, 0.0
    for model, pose in instances:
        z = transform(np.asarray(pose, dtype=float), model.center[None])[0, 2]
        near, far = min(near, z - model.radius), max(far, z + model.radius)
    return max(0.5 * near, 1e-3), max(2.0 * far, 0.1)


def _orthographic_depth(depth: np.ndarray, znear: float, zfar: float) -> np.ndarray:
    """Undo pyrender's perspective linearisation, which it applies to orthographic cameras too:
    (H,W) float32 true depth (m) of its (H,W) output, 0 kept."""
    n, f = np.float32(znear), np.float32(zfar)
    present = depth > 0
    ndc = (f + n - 2 * n * f / np.where(present, depth, 1)) / (f - n)
    return np.where(present, (f + n + ndc * (f - n)) / 2, 0).astype(np.float32)
