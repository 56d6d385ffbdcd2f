"""`kpgen eval`: score poses on a dataset of shards the way the field does.

Poses come from a checkpoint (the network, voting and fitting, optionally ICP) or from any
method's BOP results CSV. A frame is named as `kpgen shards export-bop` names it: scene_id
= shard index, im_id = sample index within the shard. Each ground-truth instance is matched
to the unused estimate of its object with the nearest translation; an instance without one
counts as a failure (infinite error).

Written to the output folder: ``table.json`` and ``table.txt`` (per object and overall:
ADD-S AUC, ADD(S) AUC, ADD-0.1d, accuracy by visible fraction, keypoint error),
``accuracy_threshold.png``, ``poses.json`` (every frame's estimates and ground truth) and
``results.csv`` (BOP format, mm).
"""

import json
import math
import time
from pathlib import Path

import numpy as np
import torch

from kpgen.errors import InputError
from kpgen.mesh import load_model
from kpgen.datasets.shards import Dataset
from kpgen.model import metrics
from kpgen.model.estimate import estimate_poses

MAX_MODEL_POINTS = 10000


def frame_ids(dataset: Dataset) -> list:
    """(scene_id, im_id) of every sample: shard index and position in the shard."""
    return [(k, i) for k, shard in enumerate(dataset.manifest["shards"]) for i in range(shard["samples"])]


def object_models(objects: list) -> dict:
    """id -> dict(points (P,3) m model vertices, at most `MAX_MODEL_POINTS`, diameter m,
    symmetric, name, keypoints (K,3), center (3,))."""
    models = {}
    for entry in objects:
        model = load_model(entry["mesh"], units=entry["units"], name=entry["name"])
        vertices = model.vertices[:: max(1, len(model.vertices) // MAX_MODEL_POINTS)]
        models[entry["id"]] = {"points": vertices, "diameter": model.diameter, "symmetric": entry["symmetric"],
                               "name": entry["name"], "keypoints": np.asarray(entry["keypoints"]),
                               "center": np.asarray(entry["center"]), "model": model}
    return models


def score_frame(frame: tuple, sample, estimates: list, models: dict, true_keypoints=None) -> list:
    """One record per ground-truth instance of ``sample``: obj_id, add, adds (m, inf when
    missed), symmetric, diameter, visib_fract, and keypoint_error (m) when the estimate
    carries its votes and ``true_keypoints`` (M,K+1,3) are given."""
    used, records = set(), []
    for m, (obj_id, pose, visib) in enumerate(zip(sample.obj_id, sample.pose, sample.visib_fract)):
        obj_id = int(obj_id)
        info = models[obj_id]
        R_gt, t_gt = pose[:, :3].astype(np.float64), pose[:, 3].astype(np.float64)
        candidates = [i for i, e in enumerate(estimates) if e["obj_id"] == obj_id and i not in used]
        record = {"scene_id": frame[0], "im_id": frame[1], "obj_id": obj_id, "symmetric": info["symmetric"],
                  "diameter": info["diameter"], "visib_fract": float(visib), "add": math.inf, "adds": math.inf}
        if candidates:
            best = min(candidates, key=lambda i: np.linalg.norm(estimates[i]["t"] - t_gt))
            used.add(best)
            e = estimates[best]
            record["add"] = metrics.add(e["R"], e["t"], R_gt, t_gt, info["points"])
            record["adds"] = metrics.adds(e["R"], e["t"], R_gt, t_gt, info["points"])
            if true_keypoints is not None and e.get("voted") is not None:
                record["keypoint_error"] = metrics.keypoint_error(e["voted"], true_keypoints[m])
        records.append(record)
    return records


def keypoint_table(models: dict) -> dict:
    """id -> (model keypoints (K,3), model centre (3,)), what `estimate_poses` fits to."""
    return {i: (m["keypoints"], m["center"]) for i, m in models.items()}


def network_estimates(checkpoint, dataset: Dataset, models: dict, icp: bool = False, device=None,
                      progress=None):
    """Yield (frame, sample, estimates as dicts, true keypoints (M,K+1,3), seconds) per sample
    of ``dataset``; ``models`` from `object_models`."""
    from kpgen.datasets.ffb6d_input import FFB6DDataset, collate
    from kpgen.model.checkpoint import load_checkpoint
    from kpgen.model.inputs import FFB6DInputs, pipeline_config
    from kpgen.model.train import network_from_checkpoint

    ck = load_checkpoint(checkpoint)
    check_library(ck["objects"], dataset.objects, checkpoint)
    device = torch.device(device or ("cuda" if torch.cuda.is_available() else "cpu"))
    net, config = network_from_checkpoint(ck)
    net = net.to(device).eval()
    inputs = FFB6DDataset([dataset.folder], pipeline_config(config), augment=None, seed=0)
    table = keypoint_table(models)
    refine = _icp(models) if icp else None
    for index, frame in enumerate(frame_ids(dataset)):
        start = time.perf_counter()
        item = inputs[index]
        batch = collate([item])
        with torch.no_grad():
            out = net(FFB6DInputs.from_batch(batch).to(device))
        estimates = estimate_poses(item["points"][:, :3], out["seg"][0].cpu(), out["center_offset"][0].cpu(),
                                   out["keypoint_offset"][0].cpu(), table, min_points=min_instance_points(config),
                                   refine=refine)
        seconds = time.perf_counter() - start
        truth = np.concatenate([item["keypoints_cam"], item["center_cam"][:, None]], axis=1)
        if progress:
            progress(1)
        yield frame, dataset[index], [_as_dict(e) for e in estimates], truth, seconds


def min_instance_points(config) -> int:
    """Fewest points that make an instance: 30 of FFB6D's 12288, in proportion for fewer."""
    return max(8, round(30 * config.n_points / 12288))


def _as_dict(e) -> dict:
    return {"obj_id": e.obj_id, "R": e.R, "t": e.t, "score": e.score, "voted": e.voted}


def _icp(models: dict):
    from kpgen.model.refine import refine_icp

    def refine(obj_id, observed, R, t):
        return refine_icp(models[obj_id]["points"], None, observed, R, t)

    return refine


def check_library(trained: list, data: list, checkpoint):
    theirs = {(o["id"], o["mesh_sha256"]) for o in data}
    ours = {(o["id"], o["mesh_sha256"]) for o in trained}
    if not theirs <= ours:
        missing = sorted(i for i, _ in theirs - ours)
        raise InputError(f"checkpoint was trained for another object library (objects {missing} of the data "
                         f"are unknown to it or have other meshes)", checkpoint)


def evaluate_checkpoint(checkpoint, dataset_dir, out_dir, icp: bool = False, progress=None) -> dict:
    """Score a checkpoint on a dataset; writes the report into ``out_dir``; the summary."""
    dataset = Dataset(dataset_dir)
    models = object_models(dataset.objects)
    frames, records = [], []
    for frame, sample, estimates, truth, seconds in network_estimates(checkpoint, dataset, models, icp,
                                                                      progress=progress):
        records += score_frame(frame, sample, estimates, models, truth)
        frames.append({"scene_id": frame[0], "im_id": frame[1], "time": seconds,
                       "estimates": estimates, "gt": _gt(sample)})
    return write_report(records, frames, models, out_dir)


def evaluate_csv(csv_path, dataset_dir, out_dir) -> dict:
    """Score the poses of a BOP results CSV on a dataset; writes the report; the summary."""
    try:
        rows = metrics.read_bop_csv(csv_path)
    except (OSError, ValueError) as error:
        raise InputError(str(error)) from None
    dataset = Dataset(dataset_dir)
    models = object_models(dataset.objects)
    by_frame = {}
    for row in rows:
        by_frame.setdefault((row["scene_id"], row["im_id"]), []).append(row)
    frames, records = [], []
    for index, frame in enumerate(frame_ids(dataset)):
        sample = dataset[index]
        estimates = [dict(r, voted=None) for r in by_frame.pop(frame, []) if r["obj_id"] in models]
        records += score_frame(frame, sample, estimates, models)
        frames.append({"scene_id": frame[0], "im_id": frame[1], "time": max((r["time"] for r in estimates),
                                                                              default=-1.0),
                       "estimates": estimates, "gt": _gt(sample)})
    summary = write_report(records, frames, models, out_dir)
    if by_frame:
        summary["notes"] = [f"{len(by_frame)} frames of the CSV are not in the dataset (first: {min(by_frame)})"]
    return summary


def _gt(sample) -> list:
    return [{"obj_id": int(o), "R": p[:, :3], "t": p[:, 3], "visib_fract": float(v)}
            for o, p, v in zip(sample.obj_id, sample.pose, sample.visib_fract)]


def write_report(records: list, frames: list, models: dict, out_dir) -> dict:
    """table.json, table.txt, accuracy_threshold.png, poses.json, results.csv; the summary."""
    if not records:
        raise InputError("the dataset holds no object instances to score")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    table = metrics.per_object_table(records)
    adds = np.array([r["adds"] for r in records])
    add_s = np.array([r["adds"] if r["symmetric"] else r["add"] for r in records])
    visibility = metrics.accuracy_by_visibility(adds, [r["visib_fract"] for r in records])
    keypoint_errors = [r["keypoint_error"] for r in records if "keypoint_error" in r]
    summary = {
        "objects": {models[o]["name"]: row for o, row in table["objects"].items()},
        "all": table["all"], "mean": table["mean"],
        "adds_2cm_by_visib_fract": {f"{a:.1f}-{b:.1f}": {"accuracy": _finite(acc), "instances": int(n)}
                                    for a, b, acc, n in zip(visibility["edges"][:-1], visibility["edges"][1:],
                                                            visibility["accuracy"], visibility["count"])},
        "keypoint_error_m": float(np.mean(keypoint_errors)) if keypoint_errors else None,
        "frames": len(frames), "instances": len(records),
    }
    (out_dir / "table.json").write_text(json.dumps(summary, indent=1, default=float) + "\n")
    (out_dir / "table.txt").write_text(table_text(summary))
    metrics.accuracy_threshold_plot({"ADD-S": adds, "ADD(S)": add_s}, out_dir / "accuracy_threshold.png")
    (out_dir / "poses.json").write_text(json.dumps(frames, indent=1, default=_jsonable) + "\n")
    metrics.write_bop_csv(out_dir / "results.csv", [
        {"scene_id": f["scene_id"], "im_id": f["im_id"], "obj_id": e["obj_id"], "score": e["score"],
         "R": e["R"], "t": e["t"], "time": f["time"]} for f in frames for e in f["estimates"]])
    return summary


def table_text(summary: dict) -> str:
    lines = [f"{'object':<20} {'n':>5} {'ADD-S AUC':>10} {'ADD(S) AUC':>11} {'ADD-0.1d':>9}"]
    rows = list(summary["objects"].items()) + [("ALL", summary["all"]), ("MEAN", summary["mean"])]
    for name, row in rows:
        lines.append(f"{name:<20} {row['n']:>5} {row['adds_auc']:>10.2f} {row['add_s_auc']:>11.2f} "
                     f"{row['add_01d']:>9.2f}")
    lines.append("")
    lines.append("ADD-S < 2 cm by visible fraction: " + ", ".join(
        f"{k}: {v['accuracy']:.1f}% of {v['instances']}" for k, v in summary["adds_2cm_by_visib_fract"].items()
        if v["instances"]))
    if summary["keypoint_error_m"] is not None:
        lines.append(f"mean keypoint error: {1000 * summary['keypoint_error_m']:.1f} mm")
    return "\n".join(lines) + "\n"


def _finite(value):
    return None if value is None or not np.isfinite(value) else float(value)


def _jsonable(value):
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, (np.floating, np.integer)):
        return value.item()
    raise TypeError(f"{type(value).__name__} is not JSON serialisable")
