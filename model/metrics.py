"""Pose error metrics of 6D object pose estimation (numpy, exact), BOP CSV results, plots.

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

import csv
import math
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from kpgen.geometry import to_homogeneous, transform

AUC_MAX_THRESHOLD = 0.1  # m
AUC_MIN_INSTANCES = 30  # fewer instances than this per object: its AUC earns a warning
BOP_HEADER = ("scene_id", "im_id", "obj_id", "score", "R", "t", "time")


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


def _errors(errors) -> np.ndarray:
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
    e = _errors(errors)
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
    e = _errors(errors)
    return float(100.0 * np.mean(e < threshold)) if e.size else float("nan")


def add_01d(errors, diameter, fraction: float = 0.1) -> float:
    """LineMOD ADD-0.1d as FFB6D's ``cal_lm_add``: percent of ADD(S) errors (n,) m strictly
    below ``fraction`` times the object diameter (m; a scalar, or (n,) for errors of several
    objects)."""
    e = _errors(errors)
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
    e = _errors(errors_adds)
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
    add_e = _errors([r["add"] for r in records])
    adds_e = _errors([r["adds"] for r in records])
    sym = np.array([bool(r.get("symmetric", False)) for r in records])
    diam = np.array([float(r.get("diameter", math.nan)) for r in records])
    rows = {}
    for o in sorted(set(obj.tolist())):
        s = obj == o
        rows[o] = _summary(add_e[s], adds_e[s], sym[s], diam[s])
    keys = [k for k in next(iter(rows.values())) if k != "n"]
    mean = {"n": int(obj.size), **{k: float(np.mean([r[k] for r in rows.values()])) for k in keys}}
    return {"objects": rows, "all": _summary(add_e, adds_e, sym, diam), "mean": mean}


def write_bop_csv(path, rows) -> Path:
    """Write pose estimates in the BOP results format.

    rows: dicts with scene_id, im_id, obj_id (ints), score (float), R (3,3), t (3,) in METRES
    (written as millimetres), time (seconds per image, -1 if unknown; default -1). The file
    has the header ``scene_id,im_id,obj_id,score,R,t,time``; R is 9 numbers row-major and t 3
    numbers in mm, space-separated.
    """
    path = Path(path)
    lines = [",".join(BOP_HEADER)]
    for i, row in enumerate(rows):
        try:
            R = np.asarray(row["R"], dtype=np.float64).reshape(9)
            t = np.asarray(row["t"], dtype=np.float64).reshape(3) * 1000.0
            fields = [str(int(row["scene_id"])), str(int(row["im_id"])), str(int(row["obj_id"])),
                      repr(float(row["score"])), " ".join(repr(float(x)) for x in R),
                      " ".join(repr(float(x)) for x in t), repr(float(row.get("time", -1.0)))]
        except (KeyError, ValueError, TypeError) as exc:
            raise ValueError(f"row {i}: {exc!r}") from exc
        lines.append(",".join(fields))
    path.write_text("\n".join(lines) + "\n")
    return path


def _numbers(text: str, count: int, what: str, where: str) -> np.ndarray:
    """``count`` space-separated finite numbers of a CSV field."""
    parts = text.split()
    if len(parts) != count:
        raise ValueError(f"{where}: {what} needs {count} space-separated numbers, got {len(parts)}")
    try:
        values = np.array([float(p) for p in parts])
    except ValueError:
        raise ValueError(f"{where}: {what} is not numeric: {text!r}") from None
    if not np.all(np.isfinite(values)):
        raise ValueError(f"{where}: {what} is not finite: {text!r}")
    return values


def read_bop_csv(path) -> list[dict]:
    """Read a BOP results CSV (see `write_bop_csv`) into rows with R (3,3) and t (3,) in
    METRES. Blank lines are skipped. Raises ValueError naming the file and line number on a
    wrong header, a wrong field count, or a field that does not parse."""
    path = Path(path)
    rows = []
    with path.open(newline="") as fh:
        for lineno, fields in enumerate(csv.reader(fh), start=1):
            where = f"{path}:{lineno}"
            if lineno == 1:
                if tuple(f.strip() for f in fields) != BOP_HEADER:
                    raise ValueError(f"{where}: header must be {','.join(BOP_HEADER)}, got {','.join(fields)!r}")
                continue
            if not fields or all(not f.strip() for f in fields):
                continue
            if len(fields) != len(BOP_HEADER):
                raise ValueError(f"{where}: expected {len(BOP_HEADER)} fields, got {len(fields)}")
            try:
                ids = [int(fields[i]) for i in range(3)]
            except ValueError:
                raise ValueError(f"{where}: scene_id, im_id and obj_id must be integers") from None
            score = _numbers(fields[3], 1, "score", where)[0]
            R = _numbers(fields[4], 9, "R", where).reshape(3, 3)
            t = _numbers(fields[5], 3, "t", where) / 1000.0
            time_s = _numbers(fields[6], 1, "time", where)[0]
            rows.append(dict(scene_id=ids[0], im_id=ids[1], obj_id=ids[2], score=float(score), R=R, t=t,
                             time=float(time_s)))
    if not rows and not path.read_text().strip():
        raise ValueError(f"{path}:1: empty file, no header")
    return rows


def accuracy_curve(errors, max_threshold: float = AUC_MAX_THRESHOLD):
    """The accuracy-threshold step curve of the errors (n,) m as polyline vertices: thresholds
    x (k,) m from 0 to ``max_threshold`` and y (k,) the percent of errors <= x, with a vertical
    step at each error, so that the polyline is the curve exactly and its area
    (trapezoids) / ``max_threshold`` is ``auc(errors, method="exact")``."""
    e = np.sort(_errors(errors))
    n = max(e.size, 1)
    inside = np.unique(e[(e > 0) & (e <= max_threshold)])
    before = 100.0 * np.searchsorted(e, inside, side="left") / n
    after = 100.0 * np.searchsorted(e, inside, side="right") / n
    x = np.concatenate([[0.0], np.repeat(inside, 2), [max_threshold]])
    y = np.concatenate([[100.0 * np.sum(e <= 0) / n], np.column_stack([before, after]).reshape(-1),
                        [100.0 * np.sum(e <= max_threshold) / n]])
    return x, y


def curve_label(name: str, errors, max_threshold: float = AUC_MAX_THRESHOLD) -> str:
    """The legend of a curve: the area under it (what is drawn, `auc` "exact"), then PoseCNN's
    VOCap figure that papers report, and the number of instances."""
    e = _errors(errors)
    return (f"{name}: area {auc(e, max_threshold, 'exact'):.1f} (VOCap {auc(e, max_threshold):.1f}), "
            f"n={e.size}")


def accuracy_threshold_plot(curves: dict, path, max_threshold: float = AUC_MAX_THRESHOLD,
                            title: str = "accuracy-threshold curve") -> Path:
    """Write a PNG of accuracy (percent) against threshold (m) for each name -> errors (n,) m
    of ``curves``: the exact step curve (`accuracy_curve`), its area in its legend
    (`curve_label`). matplotlib (Agg) when installed, else an OpenCV drawing."""
    path = Path(path)
    data = {name: accuracy_curve(e, max_threshold) for name, e in curves.items()}
    labels = {name: curve_label(name, e, max_threshold) for name, e in curves.items()}
    try:
        import matplotlib

        matplotlib.use("Agg", force=False)
        import matplotlib.pyplot as plt
    except ImportError:
        return _plot_cv2(data, labels, path, max_threshold, title)
    fig, ax = plt.subplots(figsize=(6, 4.5), dpi=100)
    for name, (taus, acc) in data.items():
        ax.plot(taus * 100.0, acc, label=labels[name])
    ax.set(xlabel="threshold (cm)", ylabel="accuracy (%)", xlim=(0, max_threshold * 100), ylim=(0, 100),
           title=title)
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right")
    fig.tight_layout()
    fig.savefig(path, format="png")
    plt.close(fig)
    return path


def _plot_cv2(data: dict, labels: dict, path: Path, max_threshold: float, title: str) -> Path:
    """`accuracy_threshold_plot` drawn with OpenCV (no matplotlib)."""
    import cv2

    w, h, m = 640, 480, 60
    img = np.full((h, w, 3), 255, np.uint8)
    cv2.rectangle(img, (m, m // 2), (w - m // 2, h - m), (0, 0, 0), 1)
    colours = [(31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189), (140, 86, 75)]
    for i, (name, (taus, acc)) in enumerate(data.items()):
        x = m + taus / max_threshold * (w - 1.5 * m)
        y = (h - m) - acc / 100.0 * (h - 1.5 * m)
        pts = np.stack([x, y], 1).round().astype(np.int32)
        colour = colours[i % len(colours)][::-1]
        cv2.polylines(img, [pts], False, colour, 2, cv2.LINE_AA)
        cv2.putText(img, labels[name], (m + 10, h - m - 15 - 18 * i), cv2.FONT_HERSHEY_SIMPLEX, 0.45, colour, 1,
                    cv2.LINE_AA)
    cv2.putText(img, title, (m, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(img, f"threshold 0..{max_threshold * 100:g} cm", (w // 2 - 60, h - 20), cv2.FONT_HERSHEY_SIMPLEX,
                0.45, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(img, "accuracy 0..100 %", (5, m // 2 + 15), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    if not cv2.imwrite(str(path), img):
        raise OSError(f"could not write {path}")
    return path
