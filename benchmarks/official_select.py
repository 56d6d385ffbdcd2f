"""Baseline for bench_select: a stand-in for the official FFB6D keypoint tool, timed as a whole.

It behaves as ethnhe/FFB6D ``ffb6d/utils/dataset_tools/pyrender_sift_kp3ds.py`` (with the
helpers of its ``utils.py``) is published to behave; written for this benchmark, not copied:

* start-up: PYOPENGL_PLATFORM=egl (headless), the same modules imported (cv2, trimesh, pyrender, scipy.stats, tqdm; plyfile,
  which its utils.py also imports, is not installed here and is left out);
* views: ``CameraPositions(3, 3, r)``, polar angles ``linspace(0.1, pi, 4)[:-1]`` times azimuths
  ``linspace(0, 2 pi, 4)[:-1]`` on a sphere of radius ``r / 0.035 * 0.18``, r half the
  bounding-box diagonal; each camera looks at the origin with world +z as "up" (getCameraPose);
  the object is shifted by minus its vertex mean;
* per view: the mesh file loaded again with trimesh, a new pyrender Scene (ambient 0.9, one
  directional light of intensity 1 at the origin), a NEW ``OffscreenRenderer(640, 480)``,
  K = [[700, 0, 320], [0, 700, 240], [0, 0, 1]];
* detection: ``cv2.ORB_create()`` with its defaults on the grey image (the tool's
  ``--extractor SIFTO`` also runs ORB: only the exact string "SIFT" selects SIFT);
* lifting: each keypoint's position truncated to whole pixels, the rendered depth there
  back-projected with K, points with z <= 1e-8 dropped, then taken into the object frame;
* FPS over all lifted points from a random start (its C++ sampler seeds ``rand()`` with the
  time; here a fixed seed), written as an ``n x 3`` text file.

One deliberate difference: the official script renders the file as it is but places the
cameras in metres (``scale2m``), which puts them inside a millimetre mesh; here the loaded
mesh is scaled by ``1 / scale2m`` so that the views see the object (same work per view). And
a file that trimesh reads as a scene (a glTF) is merged into one mesh (``force="mesh"``),
where the official script would stop, so that it runs on every mesh kpgen does.

    python benchmarks/official_select.py MESH --scale2m 1000 --out kps.txt
"""

import argparse
import math
import os

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")  # headless, as the tool runs on a server

import cv2
import numpy as np
import pyrender
import trimesh
from scipy import stats  # noqa: F401  (imported by the official tool; part of its start-up)
from tqdm import tqdm  # noqa: F401  (likewise)

from kpgen.keypoints.fps import farthest_point_sampling

WIDTH, HEIGHT = 640, 480
K = np.array([[700.0, 0.0, 320.0], [0.0, 700.0, 240.0], [0.0, 0.0, 1.0]])
OPENGL_TO_OPENCV = np.diag([1.0, -1.0, -1.0])


def camera_positions(n_polar: int, n_azimuth: int, radius: float) -> list:
    """Camera centres (x, y, z) m: the product of n_polar polar angles from 0.1 rad and
    n_azimuth azimuths from 0, each range split evenly and its end left out."""
    polar = np.linspace(0.1, np.pi, n_polar + 1)[:-1]
    azimuth = np.linspace(0.0, 2.0 * np.pi, n_azimuth + 1)[:-1]
    return [(radius * math.sin(t) * math.cos(p), radius * math.sin(t) * math.sin(p), radius * math.cos(t))
            for t in polar for p in azimuth]


def camera_pose_gl(centre) -> np.ndarray:
    """(4,4) camera-to-world pose, OpenGL axes: +z away from the origin, x = -(z x up), up = +z."""
    z = np.asarray(centre, dtype=float) / np.linalg.norm(centre)
    x = -np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    pose = np.eye(4)
    pose[:3, :3] = np.column_stack([x, y / np.linalg.norm(y), z])
    pose[:3, 3] = centre
    return pose


def object_to_camera_cv(camera_gl: np.ndarray, object_pose: np.ndarray) -> np.ndarray:
    """(4,4) object-to-camera pose, OpenCV axes, of a camera at ``camera_gl`` (camera to world)."""
    world_to_cv = np.eye(4)
    world_to_cv[:3, :3] = OPENGL_TO_OPENCV @ camera_gl[:3, :3].T
    world_to_cv[:3, 3] = -world_to_cv[:3, :3] @ camera_gl[:3, 3]
    return world_to_cv @ object_pose


def render_view(mesh_path, scale: float, object_pose, camera_gl):
    """(rgb (H,W,3) uint8, depth (H,W) float32 m) of one view, set up from scratch as the tool does."""
    loaded = trimesh.load(mesh_path, force="mesh")
    loaded.apply_scale(scale)
    scene = pyrender.Scene(ambient_light=[0.9, 0.9, 0.9])
    scene.add_node(pyrender.Node(mesh=pyrender.Mesh.from_trimesh(loaded), matrix=object_pose))
    scene.add(pyrender.IntrinsicsCamera(K[0, 0], K[1, 1], K[0, 2], K[1, 2]), pose=camera_gl)
    scene.add(pyrender.DirectionalLight(color=[1.0, 1.0, 1.0], intensity=1.0))
    renderer = pyrender.OffscreenRenderer(WIDTH, HEIGHT)
    return renderer.render(scene)


def lift_orb(rgb, depth, object_to_camera) -> np.ndarray:
    """(M,3) object-frame points of the default ORB detections: whole-pixel depth back-projected."""
    grey = cv2.cvtColor(cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), cv2.COLOR_BGR2GRAY)
    keypoints, _ = cv2.ORB_create().detectAndCompute(grey, None)
    if not keypoints:
        return np.zeros((0, 3))
    u, v = np.array([kp.pt for kp in keypoints]).astype(np.int32).T
    z = depth[v, u].astype(np.float64)
    cam = np.column_stack([(u - K[0, 2]) * z / K[0, 0], (v - K[1, 2]) * z / K[1, 1], z])
    cam = cam[np.isfinite(cam[:, 0]) & (cam[:, 2] > 1e-8)]
    return (cam - object_to_camera[:3, 3]) @ object_to_camera[:3, :3]


def official_keypoints(mesh_path, scale2m: float, n: int = 8, seed: int = 0) -> np.ndarray:
    """(n,3) keypoints in the mesh's frame, metres, the way the official tool chooses them."""
    vertices = np.asarray(trimesh.load(mesh_path, force="mesh").vertices) / scale2m
    object_pose = np.eye(4)
    object_pose[:3, 3] = -vertices.mean(axis=0)
    radius = np.linalg.norm(vertices.max(axis=0) - vertices.min(axis=0)) / 2.0
    lifted = []
    for centre in camera_positions(3, 3, radius / 0.035 * 0.18):
        camera_gl = camera_pose_gl(centre)
        rgb, depth = render_view(mesh_path, 1.0 / scale2m, object_pose, camera_gl)
        lifted.append(lift_orb(rgb, depth, object_to_camera_cv(camera_gl, object_pose)))
    points = np.concatenate(lifted)
    return points[farthest_point_sampling(points, n, start="random", rng=seed)]


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("mesh")
    parser.add_argument("--scale2m", type=float, default=1.0, help="file units per metre (1000 for mm)")
    parser.add_argument("-n", type=int, default=8)
    parser.add_argument("--out", required=True)
    args = parser.parse_args()
    np.savetxt(args.out, official_keypoints(args.mesh, args.scale2m, args.n))


if __name__ == "__main__":
    main()
