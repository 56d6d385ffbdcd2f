"""The FFB6D input pipeline (kpgen.model.data.pipeline) on analytic RGB-D scenes and a real frame."""

import json

import cv2
import numpy as np
from scipy.spatial.transform import Rotation
import pytest
import torch

from kpgen.datasets.store.shards import FORMAT, FORMAT_VERSION, Sample, write_manifest, write_shard
from kpgen.geometry import backproject
from kpgen.model.data.augment import AugmentConfig
from kpgen.model.data.dataset import FFB6DDataset, collate
from kpgen.model.data.pipeline import InputConfig, build_inputs
from kpgen.model.stages import map_size
from conftest import LMO, asset

H, W = 480, 640
K = np.array([[572.4, 0.0, 325.3], [0.0, 573.6, 242.0], [0.0, 0.0, 1.0]])
SPHERE_R = 0.07
BOX_HALF = np.array([0.06, 0.045, 0.035])
OBJECTS = [
    {"id": 1, "name": "ball", "keypoints": (np.random.default_rng(1).normal(size=(8, 3)) * 0.04).tolist(),
     "center": [0.0, 0.0, 0.0], "corners": []},
    {"id": 3, "name": "brick", "keypoints": (np.random.default_rng(2).normal(size=(8, 3)) * 0.04).tolist(),
     "center": [0.001, -0.002, 0.0], "corners": []},
]


def analytic_scene(seed: int, height: int = H, width: int = W, plane: bool = True, K=K):
    """A ray-cast scene: a tilted background plane, a sphere (object 1) and a box (object 3).

    Returns the Sample and the exact (H,W) depth (m) and normals (H,W,3) and the sphere mask."""
    rng = np.random.default_rng(seed)
    u, v = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    d = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)
    depth = np.full((height, width), np.inf)
    normal = np.zeros((height, width, 3))
    inst = np.zeros((height, width), np.uint8)
    if plane:  # n . X = c, through (0, 0, 1.1)
        n = np.array([0.15, -0.5, -1.0])
        n /= np.linalg.norm(n)
        z = (n @ [0, 0, 1.1]) / (d @ n)
        z[z <= 0] = np.inf
        depth, normal[:] = z, n
    poses = []
    # sphere
    R1, t1 = Rotation.random(random_state=rng).as_matrix(), np.array([-0.09 + rng.uniform(-0.02, 0.02), 0.0, 0.75])
    dd = d / np.linalg.norm(d, axis=-1, keepdims=True)
    b = dd @ t1
    disc = b * b - (t1 @ t1 - SPHERE_R ** 2)
    s = b - np.sqrt(np.maximum(disc, 0))
    zs = np.where(disc > 0, s * dd[..., 2], np.inf)
    hit = zs < depth
    depth = np.where(hit, zs, depth)
    normal[hit] = zs[hit, None] * d[hit] - t1
    inst[hit] = 1
    sphere = hit
    poses.append(np.column_stack([R1, t1]))
    # box
    R2, t2 = Rotation.random(random_state=rng).as_matrix(), np.array([0.1, 0.02 + rng.uniform(-0.02, 0.02), 0.8])
    o = -R2.T @ t2
    db = d @ R2  # rays in the box frame (rows: R2.T @ d)
    with np.errstate(divide="ignore", invalid="ignore"):
        t_lo = (-BOX_HALF - o) / db
        t_hi = (BOX_HALF - o) / db
    t_near = np.minimum(t_lo, t_hi).max(-1)
    t_far = np.maximum(t_lo, t_hi).min(-1)
    zb = np.where((t_near < t_far) & (t_near > 0), t_near, np.inf)
    hit = zb < depth
    axis = np.minimum(t_lo, t_hi).argmax(-1)
    local = np.zeros((height, width, 3))
    np.put_along_axis(local, axis[..., None], 1.0, axis=-1)
    normal_b = local @ R2.T
    depth = np.where(hit, zb, depth)
    normal[hit] = normal_b[hit]
    inst[hit] = 2
    sphere &= ~hit
    poses.append(np.column_stack([R2, t2]))
    normal /= np.maximum(np.linalg.norm(normal, axis=-1, keepdims=True), 1e-12)
    depth = np.where(np.isfinite(depth), depth, 0.0)
    normal *= -np.sign((normal * (depth[..., None] * d)).sum(-1, keepdims=True))
    mm = np.rint(depth * 1000).astype(np.uint16)
    rgb = (rng.random((height, width, 3)) * 60 + 100).astype(np.uint8)
    rgb[inst == 1] = (200, 40, 40)
    rgb[inst == 2] = (40, 40, 200)
    sample = Sample(rgb=rgb, depth=mm, depth_filled=mm, instance=inst, K=K.astype(np.float32),
                    obj_id=np.array([1, 3], np.int16), pose=np.stack(poses).astype(np.float32),
                    visib_fract=np.ones(2, np.float32), bbox_visib=np.zeros((2, 4), np.int32), seed=seed)
    return sample, depth, normal, sphere


def make_dataset(folder, samples):
    folder.mkdir(parents=True, exist_ok=True)
    entry = write_shard(folder / "shard-00000.h5", samples)
    write_manifest(folder, {"format": FORMAT, "format_version": FORMAT_VERSION, "objects": OBJECTS,
                            "shards": [entry]})
    return folder


@pytest.fixture(scope="module")
def scene():
    return analytic_scene(0)


@pytest.fixture(scope="module")
def inputs(scene):
    return build_inputs(scene[0], OBJECTS, InputConfig(), rng=0)


@pytest.fixture(scope="module")
def dataset_folder(tmp_path_factory):
    root = tmp_path_factory.mktemp("ffb6d")
    return make_dataset(root / "a", [analytic_scene(s)[0] for s in range(3)])


def test_shapes_default(inputs):
    cfg = InputConfig()
    sizes = cfg.stage_sizes
    assert sizes == [12288, 3072, 768, 192, 48]
    x = inputs
    assert x["rgb"].shape == (3, H, W) and x["rgb"].dtype == np.float32
    assert 0 <= x["rgb"].min() and x["rgb"].max() <= 1
    assert x["points"].shape == (12288, 9) and x["points"].dtype == np.float32
    assert x["choose"].shape == (12288,) and x["choose"].dtype == np.int64
    assert len(np.unique(x["choose"])) == 12288
    assert len(x["xyz"]) == 5 and [a.shape for a in x["xyz"]] == [(n, 3) for n in sizes]
    np.testing.assert_array_equal(x["xyz"][0], x["points"][:, :3])
    for i in range(4):
        np.testing.assert_array_equal(x["xyz"][i + 1], x["xyz"][i][:sizes[i + 1]])
        assert x["neighbors"][i].shape == (sizes[i], 16) and x["neighbors"][i].dtype == np.int64
        assert x["pool"][i].shape == (sizes[i + 1], 16) and x["pool"][i].dtype == np.int64
        assert x["up"][i].shape == (sizes[i], 1) and x["up"][i].dtype == np.int64
    for key, fusions in (("enc", cfg.enc_fusions), ("dec", cfg.dec_fusions)):
        assert len(x["r2p_" + key]) == len(fusions) == len(x["p2r_" + key])
        for (stride, stage), r2p, p2r in zip(fusions, x["r2p_" + key], x["p2r_" + key]):
            hs, ws = map_size(H, W, stride)
            assert r2p.shape == (sizes[stage], 16) and r2p.dtype == np.int64
            assert p2r.shape == (hs * ws, 1) and p2r.dtype == np.int64
            assert r2p.min() >= 0 and r2p.max() < hs * ws and p2r.min() >= 0 and p2r.max() < sizes[stage]
    assert x["labels"].shape == x["instance"].shape == (12288,)
    assert set(np.unique(x["labels"])) == {0, 1, 3}
    assert x["keypoint_offset"].shape == (8, 12288, 3) and x["center_offset"].shape == (12288, 3)
    assert x["obj_id"].tolist() == [1, 3] and x["pose"].shape == (2, 3, 4)
    assert x["keypoints_cam"].shape == (2, 8, 3) and x["center_cam"].shape == (2, 3) and x["K"].shape == (3, 3)
    # rgb and choose agree
    np.testing.assert_allclose(x["points"][:, 3:6], x["rgb"].reshape(3, -1)[:, x["choose"]].T)


def test_small_n_shapes(scene):
    cfg = InputConfig(n_points=1000)
    x = build_inputs(scene[0], OBJECTS, cfg, rng=3)
    assert cfg.stage_sizes == [1000, 250, 62, 15, 3]
    assert [a.shape[0] for a in x["xyz"]] == cfg.stage_sizes
    assert x["neighbors"][3].shape == (15, 16)  # fewer points than k: the neighbours wrap
    assert set(x["neighbors"][3][0].tolist()) == set(range(15))
    assert x["pool"][3].shape == (3, 16)


def _brute_knn_check(queries, base, idx, k, rows=3000):
    """idx (Q,k) holds the k nearest: its distances equal the k smallest brute-force ones
    (comparing distances handles ties). Checks ``rows`` random query rows (all when fewer)."""
    if len(queries) > rows:
        pick = np.random.default_rng(0).choice(len(queries), rows, replace=False)
        queries, idx = np.asarray(queries)[pick], idx[pick]
    q, b = torch.from_numpy(np.asarray(queries, np.float64)), torch.from_numpy(np.asarray(base, np.float64))
    dist = torch.cdist(q, b)
    best = torch.topk(dist, min(k, len(base)), dim=1, largest=False).values
    got = torch.gather(dist, 1, torch.from_numpy(idx))
    torch.testing.assert_close(torch.sort(got, dim=1).values, best, atol=1e-9, rtol=0)
    assert all(len(set(row)) == k for row in idx[:200].tolist()) or len(base) < k


def test_knn_indices_equal_brute_force(inputs):
    cfg = InputConfig()
    x, sizes = inputs, cfg.stage_sizes
    for i in range(4):
        _brute_knn_check(x["xyz"][i], x["xyz"][i], x["neighbors"][i], 16)
        _brute_knn_check(x["xyz"][i + 1], x["xyz"][i], x["pool"][i], 16)
        _brute_knn_check(x["xyz"][i], x["xyz"][i + 1], x["up"][i], 1)
        assert (x["neighbors"][i][:, 0] == np.arange(sizes[i])).mean() > 0.99  # self first (ties aside)


def test_fusion_indices_equal_brute_force(scene, inputs):
    _check_fusion(scene[0], inputs, InputConfig())


def test_fusion_with_pixels_without_depth():
    sample = analytic_scene(5, plane=False)[0]
    assert (sample.depth_filled == 0).mean() > 0.5
    cfg = InputConfig(n_points=4096)
    _check_fusion(sample, build_inputs(sample, OBJECTS, cfg, rng=2), cfg)


def test_xyz_maps_are_the_nearest_resized_backprojection(scene, inputs):
    assert "xyz_maps" not in inputs  # opt-in only
    sample = analytic_scene(5, plane=False)[0]  # pixels without depth too
    cfg = InputConfig(n_points=4096, xyz_maps=True)
    maps = build_inputs(sample, OBJECTS, cfg, rng=2)["xyz_maps"]
    full = backproject(sample.depth_filled.astype(np.float32) * np.float32(0.001), sample.K.astype(np.float64))
    assert cfg.map_strides == (2, 4, 8) and len(maps) == 3
    for stride, xyz_map in zip(cfg.map_strides, maps):
        hs, ws = map_size(H, W, stride)
        expected = cv2.resize(full, (ws, hs), interpolation=cv2.INTER_NEAREST).astype(np.float32)
        assert xyz_map.shape == (hs, ws, 3) and xyz_map.dtype == np.float32
        np.testing.assert_array_equal(xyz_map, expected)


def test_indices_on_the_real_lmo_frame_with_its_holes():
    """The real Kinect frame of LM-O, holes left in (about 20% of the pixels have no depth)."""
    scene = asset(LMO / "test" / "000002")
    camera = json.loads((scene / "scene_camera.json").read_text())["3"]
    depth = cv2.imread(str(scene / "depth" / "000003.png"), cv2.IMREAD_ANYDEPTH)
    rgb = cv2.cvtColor(cv2.imread(str(scene / "rgb" / "000003.png")), cv2.COLOR_BGR2RGB)
    mm = np.rint(depth * camera["depth_scale"]).astype(np.uint16)
    assert 0.05 < (mm == 0).mean() < 0.5
    sample = Sample(rgb=rgb, depth=mm, depth_filled=mm, instance=np.zeros(mm.shape, np.uint8),
                    K=np.reshape(camera["cam_K"], (3, 3)).astype(np.float32), obj_id=np.zeros(0, np.int16),
                    pose=np.zeros((0, 3, 4), np.float32), visib_fract=np.zeros(0, np.float32),
                    bbox_visib=np.zeros((0, 4), np.int32))
    cfg = InputConfig()
    x = build_inputs(sample, [], cfg, rng=0)
    for i in range(cfg.n_stages):
        _brute_knn_check(x["xyz"][i], x["xyz"][i], x["neighbors"][i], 16)
        _brute_knn_check(x["xyz"][i], x["xyz"][i + 1], x["up"][i], 1)
    _check_fusion(sample, x, cfg)


def _check_fusion(sample, inputs, cfg):
    xyz_map = backproject(sample.depth_filled.astype(np.float32) * np.float32(0.001), sample.K.astype(np.float64))
    for key, fusions in (("enc", cfg.enc_fusions), ("dec", cfg.dec_fusions)):
        for (stride, stage), r2p, p2r in zip(fusions, inputs["r2p_" + key], inputs["p2r_" + key]):
            hs, ws = map_size(H, W, stride)
            small = cv2.resize(xyz_map, (ws, hs), interpolation=cv2.INTER_NEAREST).reshape(-1, 3)
            ok = small[:, 2] > 0
            pts = inputs["xyz"][stage]
            assert ok[r2p].all()  # never a pixel without depth
            good = np.flatnonzero(ok)
            local = np.searchsorted(good, r2p)
            _brute_knn_check(pts, small[good], local, 16)
            _brute_knn_check(small[ok], pts, p2r[ok], 1)
            if (~ok).any():  # pixels without depth: nearest in the image plane
                bad = np.flatnonzero(~ok)
                src = np.column_stack([np.floor((bad % ws) * (W / ws)), np.floor((bad // ws) * (H / hs))])
                ch = inputs["choose"][:len(pts)]
                uv = np.column_stack([ch % W, ch // W]).astype(np.float64)
                _brute_knn_check(src, uv, p2r[bad], 1)


def test_targets_exact(scene, inputs):
    x = inputs
    on = x["instance"] >= 0
    assert on.any() and (~on).any()
    np.testing.assert_array_equal(x["labels"][~on], 0)
    np.testing.assert_array_equal(x["labels"][on], x["obj_id"][x["instance"][on]])
    # instance and label agree with the instance map
    np.testing.assert_array_equal(x["instance"], scene[0].instance.reshape(-1)[x["choose"]].astype(int) - 1)
    pose = scene[0].pose.astype(np.float64)
    for m, oid in enumerate(x["obj_id"]):
        entry = next(o for o in OBJECTS if o["id"] == oid)
        kp = np.asarray(entry["keypoints"]) @ pose[m, :, :3].T + pose[m, :, 3]
        np.testing.assert_allclose(x["keypoints_cam"][m], kp, atol=1e-6)
        cen = pose[m, :, :3] @ np.asarray(entry["center"]) + pose[m, :, 3]
        np.testing.assert_allclose(x["center_cam"][m], cen, atol=1e-6)
        sel = x["instance"] == m
        recon = x["points"][sel, None, :3] + x["keypoint_offset"][:, sel].transpose(1, 0, 2)
        np.testing.assert_allclose(recon, np.broadcast_to(kp, recon.shape), atol=2e-7, rtol=0)
        np.testing.assert_allclose(x["points"][sel, :3] + x["center_offset"][sel],
                                   np.broadcast_to(cen, (sel.sum(), 3)), atol=2e-7, rtol=0)
    assert not x["keypoint_offset"][:, ~on].any() and not x["center_offset"][~on].any()
    # xyz are the back-projected filled depth (m)
    z = scene[0].depth_filled.reshape(-1)[x["choose"]] / 1000.0
    np.testing.assert_allclose(x["points"][:, 2], z, atol=1e-6)


def _angles(a, b):
    return np.degrees(np.arccos(np.clip((a * b).sum(-1), -1, 1)))


def test_normals_agree_with_open3d(scene, inputs):
    import open3d as o3d

    x = inputs
    pts = x["points"][:, :3].astype(np.float64)
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    cloud.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(30))
    cloud.orient_normals_towards_camera_location(np.zeros(3))
    ref = np.asarray(cloud.normals)
    normals = x["points"][:, 6:]
    np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1.0, atol=1e-5)
    assert ((normals * pts).sum(1) < 0).all()  # facing the camera
    # smooth surfaces: the plane (background) and the sphere away from its silhouette
    sphere = scene[3].reshape(-1)[x["choose"]]
    plane = x["instance"] < 0
    exact = scene[2].reshape(-1, 3)[x["choose"]]
    for name, sel in (("plane", plane), ("sphere", sphere)):
        against_o3d = np.median(_angles(normals[sel], ref[sel]))
        against_truth = np.median(_angles(normals[sel], exact[sel]))
        assert against_o3d < 3.0, (name, against_o3d)
        assert against_truth < 3.0, (name, against_truth)


def test_wrap_padding_and_minimum():
    sample = analytic_scene(5, plane=False)[0]
    sample.depth_filled[sample.instance != 1] = 0  # only the sphere has depth
    valid = int((sample.depth_filled > 0).sum())
    assert 400 < valid < 12288
    x = build_inputs(sample, OBJECTS, InputConfig(), rng=1)
    ch = x["choose"]
    assert len(np.unique(ch)) == valid
    np.testing.assert_array_equal(ch[valid:], ch[:len(ch) - valid])  # the chosen order repeats
    assert (sample.depth_filled.reshape(-1)[ch] > 0).all()
    tiny = Sample(**{**sample.__dict__, "depth_filled": np.where(sample.instance == 1, 0,
                                                               sample.depth_filled).astype(np.uint16)})
    tiny.depth_filled[:, 100:] = 0
    count = int((tiny.depth_filled > 0).sum())
    assert count < 400
    with pytest.raises(ValueError, match=rf"my-frame: only {count} pixels with valid depth"):
        build_inputs(tiny, OBJECTS, InputConfig(), rng=1, name="my-frame")
    # max depth: the plane at ~1.1 m drops out
    full = analytic_scene(0)[0]
    near = build_inputs(full, OBJECTS, InputConfig(max_depth=0.95), rng=1)
    assert near["points"][:, 2].max() <= 0.95
    kept = full.depth_filled.reshape(-1)[near["choose"]]
    assert (kept <= 950).all() and (full.depth_filled > 950).sum() > 10000


def _same(a, b):
    assert a.keys() == b.keys()
    for key in a:
        va, vb = a[key], b[key]
        if isinstance(va, list):
            assert all(np.asarray(p).tobytes() == np.asarray(q).tobytes() for p, q in zip(va, vb)), key
        else:
            assert np.asarray(va).tobytes() == np.asarray(vb).tobytes(), key


def test_seeding_and_augmentation(dataset_folder, tmp_path):
    bg = tmp_path / "bg"
    bg.mkdir()
    cv2.imwrite(str(bg / "a.png"), np.full((50, 70, 3), (10, 200, 30), np.uint8))
    aug = AugmentConfig(p_background=1.0, background_folder=str(bg), p_color=1.0, p_hsv=1.0,
                        p_blur=1.0, p_rgb_noise=1.0, p_depth_noise=1.0)
    a = FFB6DDataset(dataset_folder, InputConfig(n_points=2048), augment=aug, seed=7)
    b = FFB6DDataset([dataset_folder], InputConfig(n_points=2048), augment=aug, seed=7)
    _same(a[1], b[1])
    first = a[1]
    a.set_epoch(1)
    second = a[1]
    assert first["rgb"].tobytes() != second["rgb"].tobytes()
    assert first["points"].tobytes() != second["points"].tobytes()
    # the background became the folder's image (then jittered): green dominates on background
    bgpix = first["rgb"][:, analytic_scene(1)[0].instance == 0]
    assert bgpix[1].mean() > bgpix[0].mean() + 0.2
    # procedural backgrounds, and off: the plain pixels
    c = FFB6DDataset(dataset_folder, InputConfig(n_points=2048), augment=AugmentConfig(p_background=1.0), seed=7)
    assert c[0]["rgb"].tobytes() != FFB6DDataset(dataset_folder, InputConfig(n_points=2048))[0]["rgb"].tobytes()
    plain = FFB6DDataset(dataset_folder, InputConfig(n_points=2048), seed=7)
    x = plain[2]
    np.testing.assert_array_equal(x["rgb"], analytic_scene(2)[0].rgb.transpose(2, 0, 1) / np.float32(255))
    # the point choice does not depend on augmentation
    assert x["choose"].tobytes() == FFB6DDataset(dataset_folder, InputConfig(n_points=2048), augment=aug,
                                                 seed=7)[2]["choose"].tobytes()
    # a different seed: different points
    assert FFB6DDataset(dataset_folder, InputConfig(n_points=2048), seed=8)[2]["choose"].tobytes() != x["choose"].tobytes()


def test_dataloader_and_collate(dataset_folder, tmp_path):
    second = make_dataset(tmp_path / "b", [analytic_scene(10, plane=False)[0]])
    ds = FFB6DDataset([dataset_folder, second], InputConfig(n_points=1024), augment=True, seed=3)
    assert len(ds) == 4
    loader = torch.utils.data.DataLoader(ds, batch_size=2, num_workers=2, collate_fn=collate, shuffle=False)
    batches = list(loader)
    assert len(batches) == 2
    batch = batches[0]
    assert batch["rgb"].shape == (2, 3, H, W) and batch["rgb"].dtype == torch.float32
    assert batch["points"].shape == (2, 1024, 9)
    assert [t.shape for t in batch["neighbors"]] == [(2, n, 16) for n in (1024, 256, 64, 16)]
    assert batch["neighbors"][0].dtype == torch.int64 and batch["labels"].dtype == torch.int64
    assert len(batch["r2p_dec"]) == 3 and batch["p2r_enc"][0].shape == (2, 120 * 160, 1)
    assert batch["keypoint_offset"].shape == (2, 8, 1024, 3)
    assert batch["index"].tolist() == [0, 1]
    # the workers give what the main process gives
    torch.testing.assert_close(batch["points"][1], torch.from_numpy(ds[1]["points"]))
    # variable M padded with -1 / NaN
    pieces = [ds[0], ds[3]]
    pieces[1] = dict(pieces[1], obj_id=pieces[1]["obj_id"][:1], pose=pieces[1]["pose"][:1],
                     keypoints_cam=pieces[1]["keypoints_cam"][:1], center_cam=pieces[1]["center_cam"][:1])
    padded = collate(pieces)
    assert padded["obj_id"].tolist() == [[1, 3], [1, -1]]
    assert torch.isnan(padded["pose"][1, 1]).all() and torch.isnan(padded["keypoints_cam"][1, 1]).all()
    assert not torch.isnan(padded["pose"][0]).any()


def test_pickles_with_open_handles(dataset_folder):
    import pickle

    ds = FFB6DDataset(dataset_folder, InputConfig(n_points=512), seed=1)
    first = ds[0]  # opens the HDF5 file in this process
    clone = pickle.loads(pickle.dumps(ds))  # spawn / forkserver workers get such a copy
    _same(first, clone[0])
