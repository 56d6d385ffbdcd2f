"""Every figure of `kpgen eval` against an independent computation of its published definition.

The references: ADD and ADD-S (``adi``) of bop_toolkit's pose_error.py and FFB6D's
basic_utils.py (ADD-S from the ground-truth points to the nearest estimated point), PoseCNN's
VOCap as FFB6D's ``cal_auc`` calls it, the strict "< 2 cm" and "< 0.1 d" shares of PoseCNN and
FFB6D, and bop_toolkit's greedy ``match_poses``. Each is written out again here the slow, plain
way (loops, brute force), on inputs where a wrong convention shows: vertex density that varies
across the mesh, errors of exactly the threshold, ties, misses, several instances of one object.
"""

import math
from types import SimpleNamespace

import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from conftest import SHARED_MESHES, asset
from kpgen.mesh import load_model
from kpgen.model.eval import metrics
from kpgen.model.eval.evaluate import score_frame
from kpgen.objects import ObjectRecord


def brute_force_adds(R_est, t_est, R_gt, t_gt, points) -> float:
    """The references' ADD-S by the O(N^2) distance table: for each point in the ground-truth
    pose, the distance to the nearest point in the estimated pose, averaged."""
    est = points @ np.asarray(R_est).T + t_est
    gt = points @ np.asarray(R_gt).T + t_gt
    nearest = [np.sqrt(((est[None] - block[:, None]) ** 2).sum(axis=2)).min(axis=1)
               for block in np.array_split(gt, max(1, len(gt) // 256))]
    return float(np.concatenate(nearest).mean())


def brute_force_add(R_est, t_est, R_gt, t_gt, points) -> float:
    moved = [np.linalg.norm((R_est @ x + t_est) - (R_gt @ x + t_gt)) for x in points]
    return float(np.mean(moved))


def capped_sphere(radius=0.05) -> np.ndarray:
    """Vertices (N,3) m of a sphere whose cap z > 0.6 r is subdivided three more times: about
    nine in ten vertices on a fifth of the surface."""
    mesh = trimesh.creation.icosphere(subdivisions=2, radius=radius)
    vertices, faces = mesh.vertices, mesh.faces
    for _ in range(3):
        cap = np.flatnonzero(vertices[faces].mean(axis=1)[:, 2] > 0.6 * radius)
        vertices, faces = trimesh.remesh.subdivide(vertices, faces, face_index=cap)
    vertices = radius * vertices / np.linalg.norm(vertices, axis=1, keepdims=True)
    return np.unique(vertices.round(12), axis=0)


def poses(count, seed, spread=0.4):
    """``count`` (R_est, t_est, R_gt, t_gt): random ground truths, estimates off by up to
    ``spread`` rad and a few cm."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(count):
        R_gt = Rotation.random(random_state=rng).as_matrix()
        t_gt = rng.uniform(-0.2, 0.2, 3) + [0, 0, 0.8]
        R_est = Rotation.from_rotvec(rng.normal(0, spread / 2, 3)).as_matrix() @ R_gt
        out.append((R_est, t_gt + rng.normal(0, 0.02, 3), R_gt, t_gt))
    return out


# --- ADD-S and ADD ----------------------------------------------------------------------------

def test_adds_goes_from_the_ground_truth_points_as_the_references_do():
    points = capped_sphere()
    assert len(points) > 1500
    gaps = []
    for R_est, t_est, R_gt, t_gt in poses(5, seed=1):
        reference = brute_force_adds(R_est, t_est, R_gt, t_gt, points)
        assert metrics.adds(R_est, t_est, R_gt, t_gt, points) == pytest.approx(reference, abs=1e-9)
        reverse = brute_force_adds(R_gt, t_gt, R_est, t_est, points)  # from the estimated points
        gaps.append(abs(reverse - reference))
    # the other direction is a different number on this mesh: the test tells the two apart
    assert max(gaps) > 1e-3


def test_adds_and_add_on_a_real_scanned_mesh():
    """The LM-O duck (texture-poor scan, density varying over its surface), model points as
    the evaluator takes them."""
    model = load_model(asset(SHARED_MESHES["duck"]), units="mm")
    points = model.vertices[:: max(1, len(model.vertices) // 3000)].astype(np.float64)
    for R_est, t_est, R_gt, t_gt in poses(2, seed=2):
        assert metrics.adds(R_est, t_est, R_gt, t_gt, points) == pytest.approx(
            brute_force_adds(R_est, t_est, R_gt, t_gt, points), abs=1e-9)
        assert metrics.add(R_est, t_est, R_gt, t_gt, points) == pytest.approx(
            brute_force_add(R_est, t_est, R_gt, t_gt, points), abs=1e-12)


def test_add_or_adds_takes_adds_for_symmetric_objects_only():
    points = capped_sphere()
    (R_est, t_est, R_gt, t_gt), = poses(1, seed=3)
    assert metrics.add_or_adds(R_est, t_est, R_gt, t_gt, points, symmetric=True) == pytest.approx(
        brute_force_adds(R_est, t_est, R_gt, t_gt, points), abs=1e-9)
    assert metrics.add_or_adds(R_est, t_est, R_gt, t_gt, points, symmetric=False) == pytest.approx(
        brute_force_add(R_est, t_est, R_gt, t_gt, points), abs=1e-12)


# --- AUC, 2 cm, 0.1 d -------------------------------------------------------------------------

def vocap_reference(errors, max_threshold=0.1) -> float:
    """PoseCNN's VOCap step by step: errors above the threshold become inf, sorted; recall
    0, d_1.., T and precision 0, i/n.., a_m; the precision made non-decreasing; the area summed
    over the points where the recall changes; in percent."""
    d = sorted(math.inf if (math.isnan(e) or e > max_threshold) else e for e in errors)
    n = len(d)
    finite = [(e, (i + 1) / n) for i, e in enumerate(d) if e != math.inf]
    if not finite:
        return 0.0
    rec = [0.0] + [e for e, _ in finite] + [max_threshold]
    pre = [0.0] + [a for _, a in finite] + [finite[-1][1]]
    for i in range(1, len(pre)):
        pre[i] = max(pre[i], pre[i - 1])
    area = sum((rec[i] - rec[i - 1]) * pre[i] for i in range(1, len(rec)) if rec[i] != rec[i - 1])
    return 100.0 * area / max_threshold


@pytest.mark.parametrize("errors", [
    [0.0, 0.0, 0.05],  # ties at zero
    [0.03, 0.03, 0.03, 0.07],  # ties inside
    [0.1, 0.1, 0.02],  # errors of exactly the threshold count
    [0.1000001, 0.2, math.inf],  # none within
    [0.01, math.nan, math.inf, 0.099],  # failures
])
def test_vocap_auc_equals_posecnn_s_vocap(errors):
    assert metrics.auc(errors) == pytest.approx(vocap_reference(errors), abs=1e-9)


def test_vocap_auc_on_many_random_errors():
    rng = np.random.default_rng(4)
    for _ in range(20):
        e = np.round(rng.uniform(0, 0.13, rng.integers(1, 200)), 3)  # rounded: ties
        e[rng.random(e.size) < 0.1] = np.inf
        assert metrics.auc(e) == pytest.approx(vocap_reference(e.tolist()), abs=1e-9)


def test_exact_auc_is_the_integral_of_the_step_curve():
    rng = np.random.default_rng(5)
    e = np.r_[rng.uniform(0, 0.12, 50), np.inf, 0.1, 0.0]
    taus = np.linspace(0, 0.1, 200001)
    integral = np.trapezoid([np.mean(e <= tau) for tau in taus], taus) / 0.1 * 100
    assert metrics.auc(e, method="exact") == pytest.approx(integral, abs=1e-3)


def test_two_cm_and_tenth_of_diameter_are_strictly_below():
    e = [0.02, 0.0199999, 0.0, math.inf, math.nan]
    assert metrics.accuracy_under(e, 0.02) == pytest.approx(100.0 * 2 / 5)
    diameter = 0.2  # an error of exactly 0.1 d (as FFB6D computes it: diameter * 0.1) is no hit
    assert metrics.add_01d([0.2 * 0.1, 0.0199, math.inf, 0.0], diameter) == pytest.approx(50.0)
    assert metrics.add_01d([0.015, 0.015], [0.1, 0.2]) == pytest.approx(50.0)  # per-error diameters


def test_visible_fraction_bins_count_each_instance_once():
    rng = np.random.default_rng(6)
    visib = np.r_[rng.uniform(0, 1, 300), 0.0, 0.1, 0.5, 1.0, 0.9999]
    errors = np.r_[rng.uniform(0, 0.04, visib.size - 1), math.inf]
    result = metrics.accuracy_by_visibility(errors, visib, bins=10)
    for k in range(10):
        lo, hi = k / 10, (k + 1) / 10
        members = [i for i, v in enumerate(visib) if lo <= v < hi or (k == 9 and v == 1.0)]
        assert result["count"][k] == len(members)
        hits = sum(errors[i] < 0.02 for i in members)
        assert result["accuracy"][k] == pytest.approx(100.0 * hits / len(members))
    assert result["count"].sum() == visib.size


# --- matching estimates to instances ----------------------------------------------------------

def bop_match(errors, scores, threshold=math.inf) -> list:
    """bop_toolkit's match_poses for one object in one frame: estimates by falling score (a
    stable sort), at most as many as instances, each to the unmatched instance of the strictly
    lowest error below the threshold (the first of equal ones)."""
    ranked = sorted(range(len(scores)), key=lambda i: scores[i], reverse=True)[: len(errors[0])]
    matched = [-1] * len(errors[0])
    for e in ranked:
        best, best_error = -1, threshold
        for g in range(len(errors[0])):
            if matched[g] < 0 and errors[e][g] < best_error:
                best, best_error = g, errors[e][g]
        if best >= 0:
            matched[best] = e
    return matched


def test_matching_follows_score_then_lowest_error():
    # the best-scored estimate takes instance 0 though estimate 1 is nearer to it; estimate 2
    # (lowest score) is beyond the instance count and never matched
    errors = [[0.05, 0.06], [0.01, 0.30], [0.0, 0.0]]
    scores = [0.9, 0.5, 0.1]
    assert metrics.match_estimates(errors, scores).tolist() == [0, 1] == bop_match(errors, scores)
    assert metrics.match_estimates([[0.2, 0.2]], [1.0]).tolist() == [0, -1]  # a miss; a tie to the first
    assert metrics.match_estimates([[0.1], [0.1]], [0.5, 0.5]).tolist() == [0]  # equal scores: first given
    rng = np.random.default_rng(7)
    for _ in range(200):
        n_est, n_gt = rng.integers(1, 5), rng.integers(1, 5)
        errors = np.round(rng.uniform(0, 0.1, (n_est, n_gt)), 2).tolist()
        scores = np.round(rng.uniform(0, 1, n_est), 1).tolist()
        assert metrics.match_estimates(errors, scores).tolist() == bop_match(errors, scores)


def test_one_instance_per_object_matches_as_bop_does_at_every_threshold():
    rng = np.random.default_rng(8)
    for _ in range(100):
        n_est = rng.integers(1, 4)
        errors = rng.uniform(0, 0.1, (n_est, 1)).tolist()
        scores = rng.uniform(0, 1, n_est).tolist()
        ours = metrics.match_estimates(errors, scores)[0]
        for threshold in (0.02, 0.05, 0.1):
            bop = bop_match(errors, scores, threshold)[0]
            assert (bop >= 0) == (errors[ours][0] < threshold)
            assert bop in (-1, ours)


def record(obj_id, points, symmetric=False, diameter=0.1, keypoints=2):
    return ObjectRecord(obj_id, f"obj{obj_id}", "", "", "m", diameter, symmetric, np.zeros((keypoints, 3)),
                        np.zeros(3), np.zeros((8, 3)), points)


def test_score_frame_of_two_instances_of_one_object_and_a_miss():
    """Object 1 twice, object 2 once without any estimate; object 1's best-scored estimate is
    nearer to the second instance, its other one to neither."""
    points = capped_sphere()[::4]
    (R0, _, _, _), (R1, _, _, _), (R2, _, _, _) = poses(3, seed=9)
    pose = np.stack([np.c_[R0, [0.0, 0.0, 0.8]], np.c_[R1, [0.12, 0.0, 0.8]], np.c_[R2, [0.0, 0.1, 0.9]]])
    sample = SimpleNamespace(obj_id=np.array([1, 1, 2]), pose=pose.astype(np.float32),
                             visib_fract=np.array([1.0, 0.6, 0.3]))
    turn = Rotation.from_rotvec([0.0, 0.3, 0.0]).as_matrix()
    estimates = [
        {"obj_id": 1, "R": R1 @ turn, "t": np.array([0.11, 0.0, 0.8]), "score": 0.9,
         "voted": np.full((3, 3), 0.01)},
        {"obj_id": 1, "R": R0, "t": np.array([0.03, 0.0, 0.8]), "score": 0.4, "voted": np.zeros((3, 3))},
        {"obj_id": 1, "R": R0, "t": np.array([0.0, 0.0, 0.8]), "score": 0.1, "voted": np.zeros((3, 3))},
    ]
    objects = {1: record(1, points), 2: record(2, points)}
    truth = np.zeros((3, 3, 3))
    records = score_frame((2, 7), sample, estimates, objects, truth)
    assert [r["obj_id"] for r in records] == [1, 1, 2]
    expected = {}
    for name, error in (("add", brute_force_add), ("adds", brute_force_adds)):
        table = [[error(e["R"], e["t"], pose[m][:, :3], pose[m][:, 3], points) for m in (0, 1)]
                 for e in estimates]
        expected[name] = [table[e][g] for g, e in enumerate(bop_match(table, [0.9, 0.4, 0.1]))]
    for m in (0, 1):
        assert records[m]["add"] == pytest.approx(expected["add"][m], abs=1e-6)
        assert records[m]["adds"] == pytest.approx(expected["adds"][m], abs=1e-6)
    # the perfect third estimate is dropped (only two instances), and the nearest-translation
    # pairing would have given instance 0 an ADD of 0
    assert records[0]["add"] > 0.01
    assert records[1]["keypoint_error"] == pytest.approx(0.01 * math.sqrt(3))  # the first estimate's votes
    assert records[0]["keypoint_error"] == pytest.approx(0.0)
    assert records[2]["add"] == math.inf == records[2]["adds"] and "keypoint_error" not in records[2]


def test_per_object_table_follows_the_definitions():
    """Two objects, one symmetric; its ADD(S) is its ADD-S, ADD-0.1d uses each diameter, ALL
    pools the instances and MEAN averages the objects."""
    rng = np.random.default_rng(10)
    add_e, adds_e = rng.uniform(0, 0.12, 12), rng.uniform(0, 0.05, 12)
    add_e[3] = math.inf
    adds_e[3] = math.inf
    obj = np.array([1] * 7 + [2] * 5)
    sym = obj == 2
    diam = np.where(obj == 1, 0.1, 0.3)
    table = metrics.per_object_table([dict(obj_id=int(o), add=a, adds=s, symmetric=bool(y), diameter=d)
                                      for o, a, s, y, d in zip(obj, add_e, adds_e, sym, diam)])
    add_s = np.where(sym, adds_e, add_e)
    for o in (1, 2):
        row, k = table["objects"][o], obj == o
        assert row["add_s_auc"] == pytest.approx(vocap_reference(add_s[k].tolist()))
        assert row["adds_auc"] == pytest.approx(vocap_reference(adds_e[k].tolist()))
        assert row["add_01d"] == pytest.approx(100.0 * np.mean(add_s[k] < 0.1 * diam[k]))
        assert row["adds_2cm"] == pytest.approx(100.0 * np.mean(adds_e[k] < 0.02))
    assert table["all"]["add_s_auc"] == pytest.approx(vocap_reference(add_s.tolist()))
    assert table["mean"]["add_01d"] == pytest.approx(
        np.mean([table["objects"][o]["add_01d"] for o in (1, 2)]))
