"""Shadow maps with soft edges for deferred shading.

For each light the scene is rendered once more, depth only, from the light: orthographically
along a directional light, in perspective from a point light. A visible point is lit where
nothing in that depth map lies nearer the light than the point itself. Edges are softened by
percentage-closer filtering: the test is made at `TAPS` offsets on a disk of ``softness``
shadow-map pixels and averaged. Points are moved one shadow-map pixel along their normal
before the test, and a small bias is added, so that a surface does not shadow itself.

Casters are drawn into the maps as simplified copies of their meshes (`shadow_caster`),
within `CASTER_TOLERANCE_M` of the surface: far below the bias and a map pixel (a few mm),
and several times cheaper for the software rasteriser (a 45,000-triangle mesh casts the
shadow of its 4,000-triangle copy).
"""

from functools import lru_cache

import cv2
import numpy as np
import trimesh

from kpgen.geometry import transform
from kpgen.mesh import model_from_trimesh
from kpgen.render.renderer import Projection
from kpgen.render.shading import rotate
from kpgen.signals import signals_held

TAPS = 12
MAP_SCALE = 0.5  # shadow-map pixels per image pixel along each axis
CASTER_TOLERANCE_M = 1e-3  # a simplified caster's greatest distance from the mesh, both ways
CASTER_MIN_TRIANGLES = 1000  # the fewest triangles a simplified caster is tried with
_MAX_HALF_ANGLE = np.radians(75.0)  # a point light's map covers at most 150 degrees


def shadow_visibility(renderer, instances, light, surface, shape: tuple, softness: float, rng=None) -> np.ndarray:
    """(H,W) float32 in [0,1], the share of ``light`` (a `kpgen.render.shading.Light`) that
    reaches each pixel of ``surface`` (the `kpgen.render.shading.Surfels` of an image of
    ``shape`` (H, W)); 1 where there is no surface.

    ``instances`` are the (model, pose) casters as rendered; ``softness`` the filter radius
    in shadow-map pixels. The taps are turned by an angle drawn from ``rng`` (a Generator),
    or not at all. Only pixels near the edge of a hard shadow are filtered (within
    ``softness`` + 2 image pixels of one).
    """
    h, w = shape
    rows, cols = surface.rows, surface.cols
    out = np.ones((h, w), dtype=np.float32)
    if not len(rows) or not instances:
        return out
    map_w, map_h = max(16, int(w * MAP_SCALE)), max(16, int(h * MAP_SCALE))
    view, projection, in_light = light_camera(light, surface.points, instances, map_w, map_h)
    casters = [(shadow_caster(model), pose) for model, pose in instances]
    shadow_depth = renderer.render_depth_view(casters, view, projection, map_w, map_h)
    texel = _texel_metres(projection, in_light[2])
    in_light += rotate(view[:3, :3], surface.normals) * texel  # one shadow-map pixel off the surface
    uv = projection.project(in_light)
    z = in_light[2] - (1.5 * texel + 1e-3)
    out[rows, cols] = _taps(shadow_depth, uv, z, [(0.0, 0.0)])
    present = np.zeros((h, w), dtype=bool)
    present[rows, cols] = True
    edge = _near_edges(out, present, int(np.ceil(softness)) + 2)[rows, cols]
    out[rows[edge], cols[edge]] = _taps(shadow_depth, uv[:, edge], z[edge], _disk(softness, rng))
    return out


@lru_cache(maxsize=256)
def shadow_caster(model):
    """``model`` for the shadow maps, computed once per model: the coarsest of its
    quadric-decimated copies (`CASTER_MIN_TRIANGLES`, twice as many, ...) that lies within
    `CASTER_TOLERANCE_M` of its surface and its surface of the copy (at the vertices), or
    ``model`` itself when no copy of fewer than half its triangles does."""
    faces = len(model.faces)
    if faces < 2 * CASTER_MIN_TRIANGLES:
        return model
    with signals_held():  # heavy (about 0.7 s), and an import broken off by a stop signal exits 1
        import open3d as o3d

    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(model.vertices.astype(np.float64)),
                                     o3d.utility.Vector3iVector(model.faces.astype(np.int32)))
    mesh.remove_duplicated_vertices()  # texture seams split vertices; the copy must not crack there
    whole = _distance_to(mesh)
    count = CASTER_MIN_TRIANGLES
    while 2 * count <= faces:
        copy = mesh.simplify_quadric_decimation(count)
        vertices, triangles = np.asarray(copy.vertices), np.asarray(copy.triangles)
        if max(_distance_to(copy)(model.vertices).max(), whole(vertices).max()) <= CASTER_TOLERANCE_M:
            return model_from_trimesh(trimesh.Trimesh(vertices, triangles, process=False),
                                      f"{model.name} (shadow caster)")
        count *= 2
    return model


def _distance_to(mesh):
    """A function of points (N,3) m -> (N,) their distance (m) to the open3d ``mesh``'s surface."""
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
    return lambda points: scene.compute_distance(o3d.core.Tensor(np.asarray(points, dtype=np.float32))).numpy()


def light_camera(light, points: np.ndarray, instances, width: int, height: int):
    """(view (4,4) camera frame -> light frame, `Projection`, ``points`` in the light frame
    (3,N)): a (width, height) map that covers ``points`` (3,N, camera frame) and sees every
    caster of ``instances`` in front of them."""
    if light.kind == "directional":
        forward = np.asarray(light.vector, dtype=float)
        rotation = _look_rotation(forward / np.linalg.norm(forward))
        local = rotate(rotation, points)
        low, high = local.min(axis=1).astype(float), local.max(axis=1).astype(float)
        centre = (low + high) / 2
        near = min(_caster_near(instances, rotation), low[2]) - 0.05
        shift = -np.array([centre[0], centre[1], near])
        span = np.maximum(high[:2] - low[:2], 1e-3) * 1.05
        scale = min(width / span[0], height / span[1])
        projection = Projection(True, scale, scale, width / 2 - 0.5, height / 2 - 0.5, 0.01, high[2] - near + 0.05)
        return _view(rotation, shift), projection, local + shift.astype(np.float32)[:, None]
    position = np.asarray(light.vector, dtype=float)
    target = points.mean(axis=1) - position
    rotation = _look_rotation(target / max(np.linalg.norm(target), 1e-9))
    local = rotate(rotation, points - position.astype(np.float32)[:, None])
    ahead = local[2] > 1e-6
    slopes = (np.abs(local[:2]) / np.where(ahead, local[2], np.inf)).max(axis=1) if ahead.any() else np.ones(2)
    tangent = np.minimum(slopes * 1.05, np.tan(_MAX_HALF_ANGLE))
    f = min(width / 2 / tangent[0], height / 2 / tangent[1])
    far = max(float(local[2].max()), 0.1) + 0.05
    projection = Projection(False, f, f, width / 2 - 0.5, height / 2 - 0.5, 0.01, far)
    return _view(rotation, -rotation @ position), projection, local


def _look_rotation(forward: np.ndarray) -> np.ndarray:
    """(3,3) rows = the light camera's x, y, z axes in the scene camera's frame; z = ``forward``."""
    helper = np.array([0.0, 1.0, 0.0]) if abs(forward[1]) < 0.9 else np.array([1.0, 0.0, 0.0])
    x = np.cross(helper, forward)
    x /= np.linalg.norm(x)
    return np.stack([x, np.cross(forward, x), forward])


def _view(rotation: np.ndarray, translation: np.ndarray) -> np.ndarray:
    view = np.eye(4)
    view[:3, :3], view[:3, 3] = rotation, translation
    return view


def _caster_near(instances, rotation: np.ndarray) -> float:
    """The smallest light-axis coordinate (m) of any caster's bounding sphere."""
    return min(float((rotation @ transform(np.asarray(pose, float), model.center[None])[0])[2]) - model.radius
               for model, pose in instances)


def _texel_metres(projection: Projection, z: np.ndarray) -> np.ndarray:
    """(N,) size (m) of one shadow-map pixel at light-frame depth ``z`` (N,)."""
    if projection.orthographic:
        return np.full(len(z), 1.0 / projection.fx, dtype=np.float32)
    return (np.maximum(z, 1e-3) / projection.fx).astype(np.float32)


def _near_edges(visibility: np.ndarray, surface: np.ndarray, reach: int) -> np.ndarray:
    """(H,W) bool: surface pixels within ``reach`` px of both a lit and a shadowed pixel."""
    window = cv2.getStructuringElement(cv2.MORPH_RECT, (2 * reach + 1, 2 * reach + 1))
    shadowed = ((visibility < 1) & surface).astype(np.uint8)
    lit = ((visibility >= 1) & surface).astype(np.uint8)
    return (cv2.dilate(shadowed, window) & cv2.dilate(lit, window)).astype(bool) & surface


def _disk(softness: float, rng) -> list:
    """`TAPS` (du, dv) offsets (px) evenly over a disk of radius ``softness`` (a golden-angle
    spiral), turned by an angle drawn from ``rng`` (or 0)."""
    angle = 0.0 if rng is None else float(rng.uniform(0, 2 * np.pi))
    k = np.arange(TAPS) + 0.5
    radius = softness * np.sqrt(k / TAPS)
    theta = k * 2.399963 + angle
    return list(zip(radius * np.cos(theta), radius * np.sin(theta)))


def _taps(shadow_depth: np.ndarray, uv: np.ndarray, z: np.ndarray, offsets) -> np.ndarray:
    """(N,) share of the ``offsets`` (du, dv) around ``uv`` (2,N) where the map is empty, or
    no nearer the light than ``z`` (N,); outside the map counts as lit."""
    h, w = shadow_depth.shape
    lit = np.zeros(len(z), dtype=np.float32)
    for du, dv in offsets:
        c = np.rint(uv[0] + du).astype(np.int64)
        r = np.rint(uv[1] + dv).astype(np.int64)
        inside = (c >= 0) & (c < w) & (r >= 0) & (r < h)
        occluder = np.zeros(len(z), dtype=np.float32)
        occluder[inside] = shadow_depth[r[inside], c[inside]]
        lit += (occluder <= 0) | (occluder >= z)
    return lit / len(offsets)
