"""Voting, fitting, metrics and ICP of kpgen.model: analytic cases with known answers."""

import time

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from conftest import SHARED_MESHES, asset
from kpgen.geometry import to_homogeneous, transform
from kpgen.model.eval.bop_csv import read_bop_csv, write_bop_csv
from kpgen.model.eval.metrics import (accuracy_by_visibility, accuracy_under, add, add_01d, add_or_adds, adds, auc,
                                      keypoint_error, per_object_table)
from kpgen.model.eval.plots import accuracy_threshold_plot
from kpgen.model.pose import voting
from kpgen.model.pose.fitting import fit_rigid, pose_from_keypoints, rotation_error_deg


@pytest.fixture(autouse=True, scope="module")
def one_thread():
    """One torch thread: on a small, busy CPU more threads only spin against each other."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def random_pose(rng):
    return Rotation.random(random_state=rng).as_matrix(), rng.uniform(-0.3, 0.3, 3) + [0, 0, 1.0]


def cylinder(n_rings=20, n_around=36, radius=0.04, height=0.1):
    """Points on a cylinder about z, ``n_around`` per ring: symmetric under turns of 2 pi / n_around."""
    a = np.arange(n_around) * 2 * np.pi / n_around
    z = np.linspace(-height / 2, height / 2, n_rings)
    return np.array([[radius * np.cos(x), radius * np.sin(x), h] for h in z for x in a])


# --- metrics ---------------------------------------------------------------------------------

def test_identity_gives_zero_add():
    pts = np.random.default_rng(0).normal(0, 0.05, (500, 3))
    R, t = random_pose(np.random.default_rng(1))
    assert add(R, t, R, t, pts) == pytest.approx(0.0, abs=1e-15)
    assert adds(R, t, R, t, pts) == pytest.approx(0.0, abs=1e-15)


def test_translation_gives_its_length():
    rng = np.random.default_rng(2)
    pts = rng.normal(0, 0.05, (400, 3))
    R, t = random_pose(rng)
    d = np.array([0.01, -0.02, 0.005])
    assert add(R, t + d, R, t, pts) == pytest.approx(np.linalg.norm(d), rel=1e-12)
    assert adds(R, t + d, R, t, pts) <= np.linalg.norm(d) + 1e-12


def test_adds_never_exceeds_add():
    rng = np.random.default_rng(3)
    for _ in range(25):
        pts = rng.normal(0, rng.uniform(0.01, 0.1), (rng.integers(50, 800), 3)) * rng.uniform(0.3, 1.0, 3)
        (R1, t1), (R2, t2) = random_pose(rng), random_pose(rng)
        e_add = add(R1, t1, R2, t2, pts)
        assert adds(R1, t1, R2, t2, pts) <= e_add + 1e-12


def test_symmetric_object_turned_about_its_axis():
    pts = cylinder()
    R, t = random_pose(np.random.default_rng(4))
    turn = Rotation.from_rotvec([0, 0, 2 * np.pi * 7 / 36]).as_matrix()  # 7 steps of the sampling
    R_est = R @ turn
    assert adds(R_est, t, R, t, pts) < 1e-9
    assert add(R_est, t, R, t, pts) > 0.04  # points move by 2 r sin(35 deg) = 4.6 cm
    assert add_or_adds(R_est, t, R, t, pts, symmetric=True) < 1e-9
    assert add_or_adds(R_est, t, R, t, pts, symmetric=False) > 0.04


def test_auc_hand_computed_cases():
    assert auc(np.zeros(7)) == pytest.approx(100.0)
    assert auc([0.1001, 0.2, 5.0]) == 0.0
    assert auc([np.nan, np.inf]) == 0.0
    # errors 0, 2, 4, 6, 8 cm (n = 5): accuracies a_i = 0.2 .. 1.0. VOCap takes the accuracy at
    # the right end of each interval: 0*0.2 + 0.02*(0.4 + 0.6 + 0.8 + 1.0) + (0.1 - 0.08)*1.0
    # = 0.076, divided by 0.1 -> 76 %. The exact step integral is mean(1 - e / 0.1) = 60 %.
    e = [0.06, 0.0, 0.04, 0.02, 0.08]
    assert auc(e) == pytest.approx(76.0)
    assert auc(e, method="exact") == pytest.approx(60.0)
    # a failure (NaN) adds to n only: accuracies 1/6 .. 5/6 -> 76 * 5 / 6
    assert auc(e + [np.nan]) == pytest.approx(76.0 * 5 / 6)
    # the thousand-threshold sweep approaches the exact integral
    assert auc(e, method="sweep") == pytest.approx(60.0, abs=0.2)


def test_auc_vocap_is_exact_integral_plus_last_error_over_n():
    rng = np.random.default_rng(5)
    for _ in range(10):
        e = rng.uniform(0, 0.15, rng.integers(1, 300))
        inside = np.sort(e[e <= 0.1])
        extra = 100 * (inside[-1] / e.size) / 0.1 if inside.size else 0.0
        assert auc(e) == pytest.approx(auc(e, method="exact") + extra, abs=1e-9)


def test_accuracies():
    e = np.array([0.001, 0.019, 0.02, 0.05, np.nan])
    assert accuracy_under(e, 0.02) == pytest.approx(40.0)
    assert add_01d(e, diameter=0.25) == pytest.approx(60.0)  # below 2.5 cm
    assert add_01d(e, diameter=0.6) == pytest.approx(80.0)
    assert keypoint_error(np.zeros((4, 3)), [[0.003, 0.004, 0]] * 4) == pytest.approx(0.005)
    res = accuracy_by_visibility([0.01, 0.03, 0.001, 0.0], [0.05, 0.07, 0.95, 1.0], bins=10)
    assert res["count"].tolist() == [2, 0, 0, 0, 0, 0, 0, 0, 0, 2]
    assert res["accuracy"][0] == pytest.approx(50.0) and res["accuracy"][9] == pytest.approx(100.0)
    assert np.isnan(res["accuracy"][1])


def test_per_object_table():
    recs = [dict(obj_id=1, add=0.0, adds=0.0, diameter=0.1), dict(obj_id=1, add=0.2, adds=0.005, diameter=0.1),
            dict(obj_id=2, add=0.05, adds=0.0, symmetric=True, diameter=0.1)]
    table = per_object_table(recs)
    assert table["objects"][1]["n"] == 2 and table["all"]["n"] == 3
    assert table["objects"][1]["add_s_auc"] == pytest.approx(50.0)  # ADD 0 and 0.2 m
    assert table["objects"][2]["add_s_auc"] == pytest.approx(100.0)  # symmetric: ADD-S 0
    assert table["objects"][1]["add_01d"] == pytest.approx(50.0)
    assert table["mean"]["add_01d"] == pytest.approx(75.0)
    assert table["all"]["add_01d"] == pytest.approx(200.0 / 3)


def test_bop_csv_round_trip_and_errors(tmp_path):
    rng = np.random.default_rng(6)
    rows = []
    for i in range(5):
        R, t = random_pose(rng)
        rows.append(dict(scene_id=2, im_id=i, obj_id=i + 1, score=float(rng.random()), R=R, t=t, time=0.25))
    path = write_bop_csv(tmp_path / "res.csv", rows)
    lines = path.read_text().splitlines()
    assert lines[0] == "scene_id,im_id,obj_id,score,R,t,time"
    assert len(lines[1].split(",")) == 7 and len(lines[1].split(",")[4].split()) == 9
    assert float(lines[1].split(",")[5].split()[2]) == pytest.approx(rows[0]["t"][2] * 1000)  # mm on disk
    back = read_bop_csv(path)
    assert len(back) == 5
    for a, b in zip(rows, back):
        assert (a["scene_id"], a["im_id"], a["obj_id"]) == (b["scene_id"], b["im_id"], b["obj_id"])
        np.testing.assert_allclose(b["R"], a["R"], atol=1e-12)
        np.testing.assert_allclose(b["t"], a["t"], atol=1e-12)
        assert b["score"] == pytest.approx(a["score"]) and b["time"] == pytest.approx(0.25)
    bad = lines[:3] + ["2,7,1,0.5,1 0 0 0 1 0 0 0,0 0 500,-1"] + lines[3:]  # 8 numbers for R
    (tmp_path / "bad.csv").write_text("\n".join(bad) + "\n")
    with pytest.raises(ValueError, match=r"bad\.csv:4: R needs 9"):
        read_bop_csv(tmp_path / "bad.csv")
    (tmp_path / "bad2.csv").write_text(lines[0] + "\n2,x,1,0.5,1 0 0 0 1 0 0 0 1,0 0 500,-1\n")
    with pytest.raises(ValueError, match=r":2: .*integers"):
        read_bop_csv(tmp_path / "bad2.csv")
    (tmp_path / "bad3.csv").write_text("scene,im\n")
    with pytest.raises(ValueError, match=r":1: header"):
        read_bop_csv(tmp_path / "bad3.csv")


def test_accuracy_threshold_plot(tmp_path):
    rng = np.random.default_rng(7)
    path = accuracy_threshold_plot({"ours": rng.uniform(0, 0.05, 100), "baseline": rng.uniform(0, 0.12, 100)},
                                   tmp_path / "curve.png")
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


# --- fitting ---------------------------------------------------------------------------------

def test_least_squares_recovers_random_poses_exactly():
    rng = np.random.default_rng(8)
    for _ in range(50):
        model = rng.normal(0, 0.05, (9, 3))
        R, t = random_pose(rng)
        R_est, t_est = fit_rigid(model, transform(to_homogeneous(R, t), model))
        assert np.abs(R_est - R).max() < 1e-10 and np.abs(t_est - t).max() < 1e-10
        assert np.linalg.det(R_est) == pytest.approx(1.0, abs=1e-12)


def test_least_squares_fixes_reflections():
    rng = np.random.default_rng(9)
    model = rng.normal(0, 0.05, (9, 3))
    mirrored = model * [1, 1, -1]  # the best orthogonal fit is the reflection diag(1, 1, -1)
    c = model - model.mean(0)
    u, _, vt = np.linalg.svd(c.T @ (mirrored - mirrored.mean(0)))
    assert np.linalg.det(vt.T @ u.T) < 0  # plain SVD would return a reflection
    R, t = fit_rigid(model, mirrored)
    assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-12)
    # the best proper rotation, as scipy's independent Wahba solver finds it
    ref, _ = Rotation.align_vectors(mirrored - mirrored.mean(0), c)
    np.testing.assert_allclose(R, ref.as_matrix(), atol=1e-9)


def test_least_squares_degrades_gracefully_with_noise():
    rng = np.random.default_rng(10)
    model = rng.normal(0, 0.05, (9, 3))
    sigmas = [1e-4, 1e-3, 1e-2]
    mean_err = []
    for s in sigmas:
        errs = []
        for _ in range(200):
            R, t = random_pose(rng)
            obs = transform(to_homogeneous(R, t), model) + rng.normal(0, s, model.shape)
            R_est, t_est = fit_rigid(model, obs)
            errs.append(add(R_est, t_est, R, t, model))
        mean_err.append(np.mean(errs))
    assert all(e < 2 * s for e, s in zip(mean_err, sigmas))  # bounded by about the noise
    ratios = np.array(mean_err[1:]) / np.array(mean_err[:-1])
    assert np.all((ratios > 7) & (ratios < 13))  # linear in sigma


def test_pose_from_keypoints_uses_centre_last_and_weights():
    rng = np.random.default_rng(11)
    kps, ctr = rng.normal(0, 0.05, (8, 3)), np.zeros(3)
    R, t = random_pose(rng)
    voted = transform(to_homogeneous(R, t), np.vstack([kps, ctr]))
    voted[2] = np.nan  # a keypoint without votes is skipped
    R_est, t_est = pose_from_keypoints(kps, ctr, voted)
    assert rotation_error_deg(R_est, R) < 1e-6 and np.abs(t_est - t).max() < 1e-10
    with pytest.raises(ValueError):
        pose_from_keypoints(kps, ctr, voted[:-1])
    with pytest.raises(ValueError):
        fit_rigid(kps[:2], kps[:2])


# --- MeanShift voting ------------------------------------------------------------------------

def clusters_with_outliers(rng, centres, n=12288, sigma=0.008, outlier_fraction=0.1):
    n_out = int(n * outlier_fraction)
    per = (n - n_out) // len(centres)
    parts = [c + rng.normal(0, sigma, (per, 3)) for c in centres]
    parts.append(rng.uniform(-0.5, 0.5, (n - per * len(centres), 3)) + [0, 0, 1.0])
    return rng.permutation(np.concatenate(parts)).astype(np.float32)


def test_mean_shift_finds_cluster_modes_without_n_by_n(monkeypatch):
    rng = np.random.default_rng(12)
    centres = np.array([[0.1, 0.0, 1.0], [-0.2, 0.1, 0.8], [0.0, -0.15, 1.2]])
    pts = clusters_with_outliers(rng, centres)
    n = len(pts)
    assert n == 12288
    largest = [0]
    real_kernel, real_dist = voting._kernel, voting.squared_distances

    def kernel(x):
        largest[0] = max(largest[0], x.numel())
        return real_kernel(x)

    def dist(a, b):
        out = real_dist(a, b)
        largest[0] = max(largest[0], out.numel())
        return out

    monkeypatch.setattr(voting, "_kernel", kernel)
    monkeypatch.setattr(voting, "squared_distances", dist)
    start = time.perf_counter()
    res = voting.mean_shift(torch.from_numpy(pts), bandwidth=0.04)
    elapsed = time.perf_counter() - start
    assert largest[0] < n * n / 100  # every kernel / distance block is far below N x N
    assert elapsed < 10.0
    found = res.modes[:3].double().numpy()
    for c in centres:
        assert np.linalg.norm(found - c, axis=1).min() < 0.003
    assert res.support[:3].min() > 0.9 * (n * 0.9 / 3) * 0.7  # most of a cluster within 4 cm
    assert np.linalg.norm(res.mode.double().numpy() - centres, axis=1).min() < 0.003
    # labels: nearest mode; the points of each cluster share one label
    labels = res.labels.numpy()
    near = np.linalg.norm(pts[:, None] - centres[None], axis=2)
    for k in range(3):
        members = labels[near[:, k] < 0.02]
        assert np.mean(members == np.bincount(members).argmax()) > 0.99
    # the same modes with tiny kernel blocks
    small = voting.mean_shift(torch.from_numpy(pts), bandwidth=0.04, chunk=1 << 14)
    np.testing.assert_allclose(small.modes[:3].numpy(), res.modes[:3].numpy(), atol=1e-5)


def test_mean_shift_explicit_seeds_and_cpu_numpy_input():
    rng = np.random.default_rng(13)
    pts = clusters_with_outliers(rng, np.array([[0.0, 0.0, 0.7]]), n=3000, outlier_fraction=0.3)
    for seeds in (16, np.array([[0.05, 0.0, 0.72]])):
        res = voting.mean_shift(pts, seeds=seeds)
        assert np.linalg.norm(res.mode.numpy() - [0, 0, 0.7]) < 0.003


def test_cluster_centers_separates_two_instances():
    rng = np.random.default_rng(14)
    a, b = np.array([0.0, 0.0, 1.0]), np.array([0.12, 0.02, 1.05])
    votes = np.concatenate([a + rng.normal(0, 0.01, (900, 3)), b + rng.normal(0, 0.01, (600, 3))])
    labels = voting.cluster_centers(torch.from_numpy(votes.astype(np.float32)), bandwidth=0.04, min_support=30)
    labels = labels.numpy()
    assert set(labels.tolist()) == {0, 1}
    assert np.all(labels[:900] == 0) and np.all(labels[900:] == 1)  # densest (larger) first


def test_instances_from_predictions():
    rng = np.random.default_rng(15)
    centres = {1: [np.array([0.0, 0.0, 1.0]), np.array([0.2, 0.0, 1.0])], 3: [np.array([-0.2, 0.1, 0.9])]}
    pts, seg, off, truth = [], [], [], []
    for cls, cs in centres.items():
        for c in cs:
            p = c + rng.uniform(-0.04, 0.04, (700, 3))
            pts.append(p)
            seg.append(np.full(700, cls))
            off.append(c - p + rng.normal(0, 0.003, p.shape))
            truth.append((cls, len(truth)))
    pts.append(rng.uniform(-0.5, 0.5, (500, 3)) + [0, 0, 1.5])
    seg.append(np.zeros(500, int))
    off.append(rng.normal(0, 0.1, (500, 3)))
    pts, seg, off = (np.concatenate(x) for x in (pts, seg, off))
    inst = voting.instances_from_predictions(torch.from_numpy(pts).float(), torch.from_numpy(seg),
                                             torch.from_numpy(off).float())
    assert [c for c, _ in inst] == [1, 1, 3]
    owner = np.repeat(np.arange(3), 700)
    for cls, mask in inst:
        m = mask.numpy()
        assert m.sum() == 700 and len(set(owner[m[:2100]].tolist())) == 1
    assert voting.instances_from_predictions(pts[-500:], np.zeros(500, int), off[-500:]) == []


def sample_mesh(path, n, rng):
    import trimesh

    mesh = trimesh.load(path, force="mesh")
    mesh.apply_scale(0.001)  # BOP models are in mm
    pts, _ = trimesh.sample.sample_surface(mesh, n, seed=int(rng.integers(1 << 31)))
    return mesh, np.asarray(pts)


def test_oracle_pipeline_reaches_sub_millimetre_add():
    rng = np.random.default_rng(16)
    mesh, surface = sample_mesh(asset(SHARED_MESHES["ape"]), 12288, rng)
    model = np.asarray(mesh.vertices)
    kps = model[rng.choice(len(model), 8, replace=False)]
    ctr = 0.5 * (model.min(0) + model.max(0))
    poses, all_pts, all_kp, all_ctr, masks = [], [], [], [], []
    per = 2048
    for i in range(3):
        R, t = Rotation.random(random_state=rng).as_matrix(), np.array([0.15 * (i - 1), 0.0, 0.8])
        p = transform(to_homogeneous(R, t), surface[i * per:(i + 1) * per])
        all_pts.append(p)
        all_kp.append(transform(to_homogeneous(R, t), kps)[:, None] - p[None])
        all_ctr.append(transform(to_homogeneous(R, t), ctr) - p)
        poses.append((R, t))
    pts = torch.from_numpy(np.concatenate(all_pts)).float()
    kp_off = torch.from_numpy(np.concatenate(all_kp, 1)).float()
    ctr_off = torch.from_numpy(np.concatenate(all_ctr)).float()
    masks = torch.zeros((3, len(pts)), dtype=torch.bool)
    for i in range(3):
        masks[i, i * per:(i + 1) * per] = True
    batched = voting.vote_instances(pts, kp_off, ctr_off, masks)
    for i, (R, t) in enumerate(poses):
        voted = voting.vote_keypoints(pts, kp_off, ctr_off, masks[i])
        assert keypoint_error(voted[:8], transform(to_homogeneous(R, t), kps)) < 2e-4
        np.testing.assert_allclose(batched[i].numpy(), voted.numpy(), atol=1e-6)
        R_est, t_est = pose_from_keypoints(kps, ctr, voted)
        assert add(R_est, t_est, R, t, model) < 0.001


def test_vote_keypoints_with_noise_and_outliers_and_empty_mask():
    rng = np.random.default_rng(17)
    n, k = 3000, 8
    pts = rng.uniform(-0.05, 0.05, (n, 3)) + [0, 0, 0.9]
    targets = rng.uniform(-0.05, 0.05, (k + 1, 3)) + [0, 0, 0.9]
    off = targets[:, None] - pts[None] + rng.normal(0, 0.004, (k + 1, n, 3))
    bad = rng.random(n) < 0.3
    off[:, bad] += rng.uniform(-0.2, 0.2, (k + 1, int(bad.sum()), 3))
    mask = np.ones(n, bool)
    voted = voting.vote_keypoints(pts, off[:k], off[k], mask).numpy()
    assert np.linalg.norm(voted - targets, axis=1).max() < 0.002
    empty = voting.vote_keypoints(pts, off[:k], off[k], np.zeros(n, bool))
    assert empty.shape == (k + 1, 3) and torch.isnan(empty).all()


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device here")
def test_voting_on_cuda_matches_cpu():
    rng = np.random.default_rng(18)
    pts = clusters_with_outliers(rng, np.array([[0.0, 0.0, 1.0], [0.2, 0.0, 1.0]]), n=12288)
    cpu = voting.mean_shift(torch.from_numpy(pts))
    gpu = voting.mean_shift(torch.from_numpy(pts).cuda())
    np.testing.assert_allclose(gpu.modes[:2].cpu().numpy(), cpu.modes[:2].numpy(), atol=1e-4)


# --- ICP -------------------------------------------------------------------------------------

@pytest.mark.parametrize("with_normals", [True, False])
def test_icp_improves_a_perturbed_pose(with_normals):
    pytest.importorskip("open3d")
    from kpgen.model.pose.refine import refine_icp

    rng = np.random.default_rng(19)
    mesh, surface = sample_mesh(asset(SHARED_MESHES["ape"]), 6000, rng)
    model_pts, faces = mesh.sample(4000, return_index=True)
    normals = mesh.face_normals[faces] if with_normals else None
    R, t = Rotation.random(random_state=rng).as_matrix(), np.array([0.05, -0.02, 0.7])
    observed = transform(to_homogeneous(R, t), surface)
    dR = Rotation.from_rotvec(np.radians(2.0) * np.array([0.6, 0.0, 0.8])).as_matrix()
    R0, t0 = dR @ R, t + [0.003, -0.002, 0.002]
    before = add(R0, t0, R, t, model_pts)
    R1, t1 = refine_icp(model_pts, normals, observed, R0, t0, max_distance=0.01)
    after = add(R1, t1, R, t, model_pts)
    assert after < 0.3 * before and after < 0.0015
    assert np.linalg.det(R1) == pytest.approx(1.0, abs=1e-9)


def test_accuracy_threshold_plot_without_matplotlib(tmp_path):
    from kpgen.model.eval import plots

    data = {"a": plots.accuracy_curve([0.01, 0.03, 0.2])}
    path = plots._plot_cv2(data, {"a": "a (AUC 50)"}, tmp_path / "cv.png", 0.1, "curve")
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
