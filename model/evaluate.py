"""`kpgen eval`: score poses on a dataset of shards the way the field does.

Poses come from a checkpoint (the network, voting and fitting, optionally ICP) or from any
method's BOP results CSV. A frame is named as `kpgen shards export-bop` names it: scene_id
= shard index, im_id = sample index within the shard. Each ground-truth instance is matched
to the unused estimate of its object with the nearest translation; an instance without one
counts as a failure (infinite error).

Written to the output folder: ``table.json`` and ``table.txt`` (per object and overall:
ADD-S AUC, ADD(S) AUC, ADD-0.1d, accuracy by visible fraction, keypoint error),
``accuracy_threshold.png``, ``poses.json`` (every frame's estimates and ground truth) and
``results.csv`` (BOP format, mm), all at once when the evaluation is done (`staged_outputs`):
a stopped (SIGINT, SIGTERM) or failed evaluation leaves the folder as it was.

torch, the meshes and the input pipeline are imported where they are used, so that a bad CSV
is refused before seconds of imports.
"""

import csv
import json
import math
import time
from pathlib import Path

import numpy as np

from kpgen.errors import InputError, Interrupted, signal_of
from kpgen.datasets.shards import Dataset
from kpgen.model import metrics

MAX_MODEL_POINTS = 10000


def frame_ids(dataset: Dataset) -> list:
    """(scene_id, im_id) of every sample: shard index and position in the shard."""
    return [(k, i) for k, shard in enumerate(dataset.manifest["shards"]) for i in range(shard["samples"])]


def object_models(objects: list) -> dict:
    """id -> dict(points (P,3) m model vertices, at most `MAX_MODEL_POINTS`, diameter m,
    symmetric, name, keypoints (K,3), center (3,))."""
    from kpgen.mesh import load_model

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
    import torch

    from kpgen.datasets.ffb6d_input import FFB6DDataset, collate, read_sample
    from kpgen.model.checkpoint import load_checkpoint
    from kpgen.model.estimate import estimate_poses
    from kpgen.model.inputs import FFB6DInputs, pipeline_config
    from kpgen.model.train import network_from_checkpoint

    ck = load_checkpoint(checkpoint)
    check_library(ck["objects"], dataset.objects, checkpoint)
    device = torch.device(device or ("cuda" if torch.cuda.is_available() else "cpu"))
    net, config = network_from_checkpoint(ck, checkpoint)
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
        yield frame, read_sample(dataset, index), [_as_dict(e) for e in estimates], truth, seconds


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
    frames, records = [], []
    try:
        models = object_models(dataset.objects)
        for frame, sample, estimates, truth, seconds in network_estimates(checkpoint, dataset, models, icp,
                                                                          progress=progress):
            records += score_frame(frame, sample, estimates, models, truth)
            frames.append({"scene_id": frame[0], "im_id": frame[1], "time": seconds,
                           "estimates": estimates, "gt": _gt(sample)})
    except KeyboardInterrupt as stop:
        raise _stopped(stop, len(frames), len(dataset), out_dir) from None
    return write_report(records, frames, models, out_dir)


def _stopped(stop: KeyboardInterrupt, done: int, total: int, out_dir) -> Interrupted:
    return Interrupted(f"evaluation stopped after {done} of {total} frames; nothing was written to {out_dir}",
                       signal_of(stop))


def evaluate_csv(csv_path, dataset_dir, out_dir) -> dict:
    """Score the poses of a BOP results CSV on a dataset; writes the report; the summary."""
    rows = read_poses_csv(csv_path)
    dataset = Dataset(dataset_dir)
    check_csv_objects(rows, dataset.objects, csv_path)
    from kpgen.datasets.ffb6d_input import read_sample

    frames, records = [], []
    by_frame = {}
    for row in rows:
        by_frame.setdefault((row["scene_id"], row["im_id"]), []).append(row)
    try:
        models = object_models(dataset.objects)
        for index, frame in enumerate(frame_ids(dataset)):
            sample = read_sample(dataset, index)
            estimates = [{**{k: v for k, v in r.items() if k != "line"}, "voted": None}
                         for r in by_frame.pop(frame, [])]
            records += score_frame(frame, sample, estimates, models)
            frames.append({"scene_id": frame[0], "im_id": frame[1],
                           "time": max((r["time"] for r in estimates), default=-1.0),
                           "estimates": estimates, "gt": _gt(sample)})
    except KeyboardInterrupt as stop:
        raise _stopped(stop, len(frames), len(dataset), out_dir) from None
    summary = write_report(records, frames, models, out_dir)
    if by_frame:
        summary["notes"] = [f"{len(by_frame)} frames of the CSV are not in the dataset (first: {min(by_frame)})"]
    return summary


def read_poses_csv(path) -> list:
    """The rows of a BOP results CSV (`metrics.read_bop_csv`), each with its "line" number
    (as read_bop_csv counts them); `InputError` naming the file and the line otherwise."""
    try:
        rows = metrics.read_bop_csv(path)
        with open(path, newline="") as handle:
            lines = [n for n, fields in enumerate(csv.reader(handle), start=1)
                     if n > 1 and fields and any(f.strip() for f in fields)]
    except UnicodeDecodeError as error:
        raise InputError(f"not a text file (a byte at offset {error.start} is not UTF-8); expected a BOP "
                         f"results CSV", path) from None
    except ValueError as error:  # the message names the file and the line
        raise InputError(str(error)) from None
    except OSError as error:
        raise InputError(f"cannot read poses ({error.strerror or error})", path) from None
    return [dict(row, line=line) for row, line in zip(rows, lines)]


def check_csv_objects(rows: list, objects: list, path):
    """`InputError` naming the first line of ``rows`` whose obj_id the dataset does not know."""
    known = sorted(int(o["id"]) for o in objects)
    unknown = [r for r in rows if r["obj_id"] not in known]
    if unknown:
        more = f" ({len(unknown) - 1} more rows name unknown objects)" if len(unknown) > 1 else ""
        raise InputError(f"{path}:{unknown[0]['line']}: object id {unknown[0]['obj_id']} is not in the "
                         f"dataset's object library (ids {', '.join(map(str, known))}){more}")


def _gt(sample) -> list:
    return [{"obj_id": int(o), "R": p[:, :3], "t": p[:, 3], "visib_fract": float(v)}
            for o, p, v in zip(sample.obj_id, sample.pose, sample.visib_fract)]


def write_report(records: list, frames: list, models: dict, out_dir) -> dict:
    """table.json, table.txt, accuracy_threshold.png, poses.json, results.csv; the summary."""
    if not records:
        raise InputError("the dataset holds no object instances to score")
    from kpgen.model.checkpoint import staged_outputs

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
    with staged_outputs(out_dir, "evaluation report") as stage:  # all five files or none
        (stage / "table.json").write_text(json.dumps(summary, indent=1, default=float) + "\n")
        (stage / "table.txt").write_text(table_text(summary))
        metrics.accuracy_threshold_plot({"ADD-S": adds, "ADD(S)": add_s}, stage / "accuracy_threshold.png")
        (stage / "poses.json").write_text(json.dumps(frames, indent=1, default=_jsonable) + "\n")
        metrics.write_bop_csv(stage / "results.csv", [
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
