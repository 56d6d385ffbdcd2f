"""Pose error metrics of 6D object pose estimation (numpy, exact).

Poses are object to camera, metres: X_cam = R @ X_obj + t; R (3,3), t (3,). Model points
(M,3) in the object frame, metres. Errors are in metres, accuracies and AUCs in percent.
Each figure follows a published definition, named here and in its function:

* ADD (Hinterstoisser et al. 2012; bop_toolkit ``pose_error.add``, FFB6D ``cal_add_cuda``):
  mean over the model points x of |(R_e x + t_e) - (R_g x + t_g)|.
* ADD-S (bop_toolkit ``pose_error.adi``, FFB6D ``cal_adds_cuda``, PoseCNN's YCB-Video toolbox):
  mean over the model points in the GROUND-TRUTH pose of the distance to the nearest model
  point in the estimated pose (exact nearest neighbour).
* ADD(S): ADD-S for symmetric objects, ADD otherwise (FFB6D's tables).
* AUC of the accuracy-threshold curve up to 0.1 m: PoseCNN's ``VOCap`` as FFB6D's ``cal_auc``
  calls it (`auc`); the exact area beside it (kpgen's, no reference); with few instances
  VOCap overstates (one instance under 0.1 m scores 100), hence `AUC_MIN_INSTANCES`.
* ADD-S < 2 cm (PoseCNN, FFB6D): the share strictly below 0.02 m (`accuracy_under`).
* ADD-0.1d (LineMOD, FFB6D ``cal_lm_add``): the share strictly below 10 % of the diameter.
* Several estimates or instances of one object in a frame: bop_toolkit's ``match_poses``
  (`match_estimates`).
"""

from __future__ import annotations

import math

import numpy as np
from scipy.spatial import cKDTree

from kpgen.geometry import to_homogeneous, transform

AUC_MAX_THRESHOLD = 0.1  # m
AUC_MIN_INSTANCES = 30  # fewer instances than this per object: its AUC earns a warning


def _posed(R, t, points) -> np.ndarray:
    """Points (M,3) moved by the pose (R, t), float64 (`kpgen.geometry.transform`)."""
    pose = to_homogeneous(np.asarray(R, dtype=np.float64).reshape(3, 3), np.asarray(t, dtype=np.float64))
    return transform(pose, np.asarray(points, dtype=np.float64).reshape(-1, 3))


def add(R_est, t_est, R_gt, t_gt, points) -> float:
    """ADD (m) as bop_toolkit's ``add`` defines it: the mean distance between the model points
    (M,3) in the estimated and in the ground-truth pose."""
    return float(np.linalg.norm(_posed(R_est, t_est, points) - _posed(R_gt, t_gt, points), axis=1).mean())


def adds(R_est, t_est, R_gt, t_gt, points) -> float:
    """ADD-S (m) as bop_toolkit's ``adi`` and FFB6D's ``cal_adds_cuda`` define it: the mean,
    over the model points (M,3) in the ground-truth pose, of the distance to the nearest model
    point in the estimated pose. Exact nearest neighbours; ADD-S <= ADD always."""
    est, gt = _posed(R_est, t_est, points), _posed(R_gt, t_gt, points)
    dist, _ = cKDTree(est).query(gt, k=1)
    return float(dist.mean())


def add_or_adds(R_est, t_est, R_gt, t_gt, points, symmetric: bool) -> float:
    """ADD(S) (m): `adds` for a symmetric object, `add` otherwise."""
    return (adds if symmetric else add)(R_est, t_est, R_gt, t_gt, points)


def match_estimates(errors, scores) -> np.ndarray:
    """Which estimate each ground-truth instance is scored with, as bop_toolkit's
    ``match_poses`` pairs them: of E estimates of one object in one frame, the G with the
    highest scores (E,) are taken in falling score order (ties in the given order), each
    taking the unmatched instance of the lowest error (E,G) (ties: the lowest index).
    Returns (G,) int the estimate index of each instance, -1 for none.

    bop_toolkit matches anew at each error threshold, leaving unmatched an estimate whose
    lowest error is not below it; this is its matching at an unbounded threshold, so that each
    instance has one error for every threshold and curve. With at most one instance of an
    object per frame (YCB-Video, LineMOD, LM-O) the two agree at every threshold."""
    errors = np.asarray(errors, dtype=np.float64).reshape(len(scores), -1)
    matched = np.full(errors.shape[1], -1)
    order = np.argsort(-np.asarray(scores, dtype=np.float64), kind="stable")[: errors.shape[1]]
    for e in order:
        free = np.flatnonzero(matched < 0)
        matched[free[np.argmin(errors[e, free])]] = e
    return matched


def as_errors(errors) -> np.ndarray:
    """errors as a float64 vector, NaN (failed or missing estimates) turned into +inf."""
    e = np.asarray(errors, dtype=np.float64).reshape(-1)
    return np.where(np.isnan(e), np.inf, e)


def auc(errors, max_threshold: float = AUC_MAX_THRESHOLD, method: str = "vocap", steps: int = 1000) -> float:
    """Area under the accuracy-threshold curve of the errors (n,) m up to ``max_threshold``,
    normalised to 100 (percent). NaN/inf errors count as failures; no errors gives NaN.

    ``method="vocap"`` (default) is the YCB-Video evaluation of PoseCNN (``VOCap``), reused by
    PVN3D and FFB6D (``cal_auc``), so the numbers compare with theirs. With the m errors
    d_1 <= ... <= d_m that are <= T (T = max_threshold) among n, accuracy a_i = i / n, d_0 = 0:

        AUC = 100 / T * [ sum_{i=1..m} a_i (d_i - d_{i-1}) + a_m (T - d_m) ]

    i.e. each rectangle takes the accuracy at its right end. That equals the exact integral
    plus d_m / n: AUC = 100 / (n T) * [ sum_{i<=m} (T - d_i) + d_m ]; one error below T gives
    100 whatever its size, and errors of exactly T still count (100 m / n for m of them).

    ``method="exact"``: (100 / T) * integral_0^T acc(tau) dtau for the step curve
    acc(tau) = #{e_i <= tau} / n, which is 100 * mean_i max(0, 1 - e_i / T).
    ``method="sweep"``: 100 * mean of acc(tau_j) over tau_j = T j / steps, j = 1..steps (the
    1000-threshold sweep some evaluations use; it tends to "exact" as steps grow).
    """
    e = as_errors(errors)
    n = e.size
    if n == 0:
        return float("nan")
    if method == "exact":
        return float(100.0 * np.mean(np.clip(1.0 - e / max_threshold, 0.0, None)))
    if method == "sweep":
        taus = max_threshold * np.arange(1, steps + 1) / steps
        return float(100.0 * np.mean(np.searchsorted(np.sort(e), taus, side="right") / n))
    if method != "vocap":
        raise ValueError(f"unknown AUC method {method!r}; use 'vocap', 'exact' or 'sweep'")
    d = np.sort(e[e <= max_threshold])
    m = d.size
    if m == 0:
        return 0.0
    acc = np.arange(1, m + 1) / n
    widths = np.diff(np.concatenate([[0.0], d]))
    area = float(np.sum(acc * widths) + acc[-1] * (max_threshold - d[-1]))
    return 100.0 * area / max_threshold


def accuracy_under(errors, threshold: float) -> float:
    """Percent of the errors (n,) strictly below ``threshold`` (same unit), as PoseCNN's and
    FFB6D's "ADD-S < 2 cm"; NaN counts as a miss; NaN for no errors."""
    e = as_errors(errors)
    return float(100.0 * np.mean(e < threshold)) if e.size else float("nan")


def add_01d(errors, diameter, fraction: float = 0.1) -> float:
    """LineMOD ADD-0.1d as FFB6D's ``cal_lm_add``: percent of ADD(S) errors (n,) m strictly
    below ``fraction`` times the object diameter (m; a scalar, or (n,) for errors of several
    objects)."""
    e = as_errors(errors)
    if e.size == 0:
        return float("nan")
    return float(100.0 * np.mean(e < fraction * np.broadcast_to(np.asarray(diameter, dtype=np.float64), e.shape)))


def keypoint_error(voted, true) -> float:
    """Mean distance (m) between voted (K,3) and true (K,3) keypoints in the camera frame
    (kpgen's own figure: FFB6D reports no keypoint error)."""
    v = np.asarray(voted, dtype=np.float64).reshape(-1, 3)
    g = np.asarray(true, dtype=np.float64).reshape(-1, 3)
    if v.shape != g.shape:
        raise ValueError(f"voted {v.shape} and true {g.shape} keypoints differ in shape")
    return float(np.linalg.norm(v - g, axis=1).mean())


def accuracy_by_visibility(errors_adds, visib_fract, bins: int = 10, threshold: float = 0.02) -> dict:
    """Accuracy (percent of ADD-S errors strictly below ``threshold`` m, `accuracy_under`)
    per bin of visible fraction, in the manner of FFB6D's and PVN3D's accuracy against
    occlusion (kpgen's own bins: the papers publish no binning).

    errors_adds (n,) m, visib_fract (n,) in [0, 1]; ``bins`` equal bins of [0, 1], the last one
    closed. Returns dict: edges (bins+1,), accuracy (bins,) percent (NaN for an empty bin),
    count (bins,) int.
    """
    e = as_errors(errors_adds)
    v = np.asarray(visib_fract, dtype=np.float64).reshape(-1)
    if v.shape != e.shape:
        raise ValueError(f"errors {e.shape} and visib_fract {v.shape} differ in shape")
    edges = np.linspace(0.0, 1.0, bins + 1)
    which = np.clip(np.floor(np.clip(v, 0.0, 1.0) * bins).astype(int), 0, bins - 1)
    count = np.bincount(which, minlength=bins)
    hits = np.bincount(which, weights=(e < threshold).astype(float), minlength=bins)
    with np.errstate(invalid="ignore", divide="ignore"):
        accuracy = np.where(count > 0, 100.0 * hits / np.maximum(count, 1), np.nan)
    return dict(edges=edges, accuracy=accuracy, count=count)


def _summary(add_e: np.ndarray, adds_e: np.ndarray, sym: np.ndarray, diam: np.ndarray) -> dict:
    """The table row of a group of records."""
    adds_or = np.where(sym, adds_e, add_e)
    return {
        "n": int(add_e.size),
        "adds_auc": auc(adds_e),
        "adds_auc_exact": auc(adds_e, method="exact"),
        "add_s_auc": auc(adds_or),
        "add_s_auc_exact": auc(adds_or, method="exact"),
        "add_auc": auc(add_e),
        "add_auc_exact": auc(add_e, method="exact"),
        "adds_2cm": accuracy_under(adds_e, 0.02),
        "add_s_2cm": accuracy_under(adds_or, 0.02),
        "add_01d": add_01d(adds_or, diam) if np.all(np.isfinite(diam)) else float("nan"),
    }


def per_object_table(records) -> dict:
    """Per-object and overall scores of a list of records (dicts, one per ground-truth
    instance) with keys obj_id, add (m), adds (m), and optionally symmetric (bool, default
    False) and diameter (m, for ADD-0.1d). NaN errors are failed estimates.

    Returns {"objects": {obj_id: row}, "all": row over all records pooled (the YCB-Video "ALL"),
    "mean": the mean of the per-object rows (the LineMOD average)}; a row holds n, adds_auc
    (ADD-S AUC), add_s_auc (ADD(S) AUC), add_auc (VOCap, `auc`) and each one's exact area
    (adds_auc_exact, ...), adds_2cm, add_s_2cm, add_01d, in percent.
    """
    records = list(records)
    if not records:
        raise ValueError("no records")
    obj = np.array([r["obj_id"] for r in records])
    add_e = as_errors([r["add"] for r in records])
    adds_e = as_errors([r["adds"] for r in records])
    sym = np.array([bool(r.get("symmetric", False)) for r in records])
    diam = np.array([float(r.get("diameter", math.nan)) for r in records])
    rows = {}
    for o in sorted(set(obj.tolist())):
        s = obj == o
        rows[o] = _summary(add_e[s], adds_e[s], sym[s], diam[s])
    keys = [k for k in next(iter(rows.values())) if k != "n"]
    mean = {"n": int(obj.size), **{k: float(np.mean([r[k] for r in rows.values()])) for k in keys}}
    return {"objects": rows, "all": _summary(add_e, adds_e, sym, diam), "mean": mean}
