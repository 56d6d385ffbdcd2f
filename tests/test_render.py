"""The renderer against analytic geometry, exact ray casting and a real Kinect frame."""

import json
import resource

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from conftest import LMO, asset
from kpgen.geometry import intrinsics, pixel_rays, square_intrinsics, to_homogeneous
from kpgen.keypoints.lift import SurfaceCaster
from kpgen.mesh import load_model
from kpgen.render.shading import Light
from meshes import box_model

K = intrinsics(500.0, 500.0, 159.5, 119.5)
W, H = 320, 240


def test_depth_of_a_box_face_is_the_analytic_distance(renderer, tmp_path):
    model = box_model(tmp_path)
    result = renderer.render([(model, to_homogeneous(np.eye(3), [0, 0, 1.0]))], K, W, H)
    centre = result.depth[H // 2 - 20:H // 2 + 20, W // 2 - 20:W // 2 + 20]
    np.testing.assert_allclose(centre, 0.9, atol=2e-5)  # front face at z = 1.0 - 0.1


def test_depth_of_a_tilted_face_follows_its_plane(renderer, tmp_path):
    model = box_model(tmp_path)
    R = Rotation.from_euler("xy", [25, -30], degrees=True).as_matrix()
    t = np.array([0.02, -0.01, 1.2])
    result = renderer.render([(model, to_homogeneous(R, t))], K, W, H)
    # The face turned most towards the camera has outward normal n (in camera coordinates) and
    # passes through t + 0.1 n; pixels that see it lie where their ray meets that plane.
    normals = np.hstack([R, -R]).T
    n = normals[np.argmin(normals[:, 2])]
    sees = result.instance > 0
    v, u = np.nonzero(sees)
    rays = pixel_rays(K, np.column_stack([u, v]).astype(float))
    with np.errstate(divide="ignore"):
        z = (n @ (t + 0.1 * n)) / (rays @ n)
    hit = rays * z[:, None]
    on_face = np.all(np.abs((hit - t) @ R) <= 0.1 + 1e-9, axis=1) & (np.abs(result.depth[v, u] - z) < 1e-3)
    assert on_face.sum() > 1000
    np.testing.assert_allclose(result.depth[v, u][on_face], z[on_face], atol=5e-5)


def test_masks_and_depth_match_exact_ray_casting_at_pixel_centres(renderer):
    model = load_model(asset(LMO / "models" / "obj_000005.ply"))
    caster = SurfaceCaster(model)
    Kc = square_intrinsics(240)
    for angles in ([10, 20, 30], [120, -40, 75], [-80, 10, 200]):
        pose = to_homogeneous(Rotation.from_euler("xyz", angles, degrees=True).as_matrix(), [0, 0, 0.6])
        result = renderer.render([(model, pose)], Kc, 240, 240)
        exact = caster.depth_map(Kc, pose, 240, 240)
        rendered, truth = result.instance > 0, exact > 0
        iou = (rendered & truth).sum() / (rendered | truth).sum()
        assert iou > 0.995  # half a pixel off would give about 0.976
        both = rendered & truth
        assert np.median(np.abs(result.depth[both] - exact[both])) < 1e-5


def test_two_instances_of_one_model_get_their_own_ids(renderer, tmp_path):
    model = box_model(tmp_path, extents=(0.1, 0.1, 0.1))
    left, right = to_homogeneous(np.eye(3), [-0.15, 0, 1.0]), to_homogeneous(np.eye(3), [0.15, 0, 1.0])
    both = renderer.render([(model, left), (model, right)], K, W, H)
    alone = renderer.render([(model, right)], K, W, H)
    assert set(np.unique(both.instance)) == {0, 1, 2}
    np.testing.assert_array_equal(both.instance == 2, alone.instance == 1)
    assert (both.instance == 1).sum() == pytest.approx((both.instance == 2).sum(), rel=0.02)


def test_unlit_shows_vertex_colours_as_they_are(renderer, tmp_path):
    model = box_model(tmp_path)
    result = renderer.render([(model, to_homogeneous(np.eye(3), [0, 0, 1.0]))], K, W, H)
    front = result.rgb[H // 2 - 10:H // 2 + 10, W // 2 - 10:W // 2 + 10].reshape(-1, 3)
    # The face towards the camera is the box's -z face, coloured (10, 200, 30) by `write_box`.
    np.testing.assert_array_equal(np.unique(front, axis=0), [[10, 200, 30]])


def test_lit_mode_shades_faces_by_their_angle_to_the_light(renderer, tmp_path):
    model = box_model(tmp_path)
    pose = to_homogeneous(Rotation.from_euler("y", 45, degrees=True).as_matrix(), [0, 0, 1.0])
    light = Light("directional", vector=(-1.0, 0.0, 0.3), intensity=4.0)
    lit = renderer.render([(model, pose)], K, W, H, lit=True, lights=[light], ambient=0.1)
    gray = lit.rgb.astype(float).mean(axis=2)
    left = gray[H // 2, W // 2 - 40]
    right = gray[H // 2, W // 2 + 40]
    # Light travels towards -x: it falls on the face turned towards +x (the right half).
    assert right > left + 20


def test_memory_does_not_grow_over_1000_renders(renderer, tmp_path):
    a, b = box_model(tmp_path), load_model(asset(LMO / "models" / "obj_000001.ply"))
    Ks = square_intrinsics(96)
    poses = [to_homogeneous(Rotation.random(random_state=i).as_matrix(), [0, 0, 0.8]) for i in range(20)]

    def rss_mb():
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * resource.getpagesize() / 2**20

    for i in range(100):
        renderer.render([(a, poses[i % 20]), (b, poses[(i + 7) % 20])], Ks, 96, 96)
    before = rss_mb()
    for i in range(900):
        instances = [(a, poses[i % 20]), (b, poses[(i + 3) % 20])][: 1 + i % 2]
        renderer.render(instances, Ks, 96, 96)
    assert rss_mb() - before < 15.0


def test_rendered_lmo_objects_match_the_real_kinect_depth_of_frame_3(renderer):
    """Can and duck are over 90% visible in frame 3 (scene_gt_info): the median depth error on
    their pixels is under 1 cm. The ape is 80% hidden behind objects without meshes here, so on
    its pixels the real surface may come nearer (occluders) but almost never lies behind it."""
    depth_path = asset(LMO / "test" / "000002" / "depth" / "000003.png")
    gt = json.loads((LMO / "test" / "000002" / "scene_gt.json").read_text())["3"]
    cam = json.loads((LMO / "test" / "000002" / "scene_camera.json").read_text())["3"]
    Kk = np.array(cam["cam_K"]).reshape(3, 3)
    real = cv2.imread(str(depth_path), cv2.IMREAD_UNCHANGED).astype(np.float32) * cam["depth_scale"] / 1000.0
    instances = []
    for entry in gt:
        path = LMO / "models" / f"obj_{entry['obj_id']:06d}.ply"
        if path.exists():
            pose = to_homogeneous(np.array(entry["cam_R_m2c"]).reshape(3, 3), np.array(entry["cam_t_m2c"]) / 1000.0)
            instances.append((load_model(path), pose))
    assert len(instances) == 3
    result = renderer.render(instances, Kk, real.shape[1], real.shape[0])
    for index, (model, _) in enumerate(instances, start=1):
        pixels = (result.instance == index) & (real > 0)
        difference = result.depth[pixels] - real[pixels]
        if model.name == "obj_000001":
            assert pixels.sum() > 1000
            assert np.mean(difference < -0.01) < 0.1
        else:
            assert pixels.sum() > 1500
            assert np.median(np.abs(difference)) < 0.01, f"{model.name}: {np.median(np.abs(difference)):.4f} m"


RENDER_WITHOUT_VIEWER = """
import json, sys
import numpy as np, trimesh
from kpgen.geometry import intrinsics, to_homogeneous
from kpgen.mesh import model_from_trimesh
from kpgen.render.renderer import Renderer
box = model_from_trimesh(trimesh.creation.box((0.2, 0.2, 0.2)), "box")
with Renderer() as renderer:
    rgb, depth = renderer.render_colour([(box, to_homogeneous(np.eye(3), [0, 0, 1.0]))],
                                        intrinsics(100.0, 100.0, 31.5, 31.5), 64, 64)
loaded = sorted(name for name in ("pyglet", "imageio", "pyrender.viewer") if name in sys.modules)
import pyrender
print(json.dumps({"centre_depth": float(depth[32, 32]), "loaded_for_rendering": loaded,
                  "scene_is_pyrender_scene": pyrender.Scene is pyrender.scene.Scene,
                  "viewer": pyrender.Viewer.__module__}))
"""


def test_rendering_loads_no_viewer_and_pyrender_stays_whole_for_others():
    import subprocess
    import sys

    done = subprocess.run([sys.executable, "-c", RENDER_WITHOUT_VIEWER], capture_output=True, text=True,
                          timeout=120)
    assert done.returncode == 0, done.stderr
    seen = json.loads(done.stdout.strip().splitlines()[-1])
    assert seen["centre_depth"] == pytest.approx(0.9, abs=1e-4)  # the front face of the box
    assert seen["loaded_for_rendering"] == []  # pyglet and imageio are the viewer's, never rendering's
    assert seen["scene_is_pyrender_scene"] and seen["viewer"] == "pyrender.viewer"
