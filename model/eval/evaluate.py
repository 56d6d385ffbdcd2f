"""`kpgen eval`: score poses on a dataset of shards the way the field does.

Poses come from a checkpoint (`kpgen.model.pose.estimator.PoseEstimator`: the network, voting and
fitting, optionally ICP; the same as ``kpgen predict``) or from any method's BOP results CSV. A
frame is named by the (scene_id, im_id) its importer recorded in the manifest (each shard
entry's "frames": BOP scene and image ids, YCB-Video video and frame numbers), else as `kpgen
shards export-bop` names it: scene_id = shard index, im_id = sample index within the shard.
Estimates are paired with the ground-truth instances of their object as bop_toolkit pairs
them (`kpgen.model.eval.metrics.match_estimates`: by score, then lowest error); an instance
without one counts as a failure (infinite error).

Written to the output folder: ``table.json`` and ``table.txt`` (per object and overall:
n, ADD-S AUC, ADD(S) AUC (VOCap, each with its exact area), ADD-0.1d, accuracy by visible
fraction, keypoint error; warnings for objects of fewer than 30 instances),
``accuracy_threshold.png``, ``poses.json`` (every frame's estimates and ground truth),
``results.csv`` (BOP format, mm), and with a protocol ``protocol.json`` and ``protocol.txt``
(`kpgen.model.eval.protocols`: the paper's table), all at once when the evaluation is done
(`staged_outputs`): a stopped (SIGINT, SIGTERM) or failed evaluation leaves the folder as it was.

torch, the meshes and the input pipeline are imported where they are used (start-up speed), so
that a bad CSV is refused before seconds of imports.
"""

import csv
import json
import math
import time

import numpy as np

from kpgen.datasets.store.shards import Dataset, frame_ids, mm_to_depth, read_sample, shard_of
from kpgen.errors import InputError, Interrupted
from kpgen.io import staged_outputs
from kpgen.model.eval import bop_csv, metrics, plots, protocols
from kpgen.objects import check_sub_library
from kpgen.signals import raise_pending_stop, signal_of


def evaluated_frames(dataset: Dataset, protocol=None, keyframes=None) -> tuple:
    """([(sample index, (scene_id, im_id))] to evaluate, warnings): every frame, or under the
    ycbv protocol the keyframes only (the list ``keyframes``, else the source's own;
    `protocols.keyframe_file`)."""
    frames = frame_ids(dataset)
    if protocol != "ycbv":
        return list(enumerate(frames)), []
    path = protocols.keyframe_file(dataset.manifest, dataset.folder, keyframes)
    wanted = protocols.read_keyframes(path)
    if not all("frames" in shard for shard in dataset.manifest["shards"]):
        raise InputError("--protocol ycbv needs the YCB-Video frame ids that the importer records ('frames' in "
                         "each shard entry); this dataset has none, so no frame can be matched to a keyframe",
                         dataset.folder / "manifest.json")
    return protocols.keyframe_selection(frames, wanted, path)


def score_frame(frame: tuple, sample, estimates: list, objects: dict, true_keypoints=None) -> list:
    """One record per ground-truth instance of ``sample``: obj_id, add, adds (m, inf when
    missed), symmetric, diameter, visib_fract, and keypoint_error (m) when the estimate
    carries its votes and ``true_keypoints`` (M,K+1,3) are given. ``estimates``: dicts with
    obj_id, R, t, score (and voted); ``objects``: id -> `ObjectRecord`.

    Estimates and instances of an object are paired by `metrics.match_estimates` for each error
    on its own (ADD by ADD, ADD-S by ADD-S, as bop_toolkit does per error type); the keypoint
    error is that of the estimate paired by ADD(S)."""
    records = [{"scene_id": frame[0], "im_id": frame[1], "obj_id": int(o), "symmetric": objects[int(o)].symmetric,
                "diameter": objects[int(o)].diameter, "visib_fract": float(v), "add": math.inf, "adds": math.inf}
               for o, v in zip(sample.obj_id, sample.visib_fract)]
    for obj_id in sorted(set(int(o) for o in sample.obj_id)):
        mine = [e for e in estimates if e["obj_id"] == obj_id]
        if not mine:
            continue
        gts = [m for m, o in enumerate(sample.obj_id) if int(o) == obj_id]
        points = objects[obj_id].model_points()
        scores = [e["score"] for e in mine]
        errors = {name: np.array([[error(e["R"], e["t"], sample.pose[m][:, :3], sample.pose[m][:, 3], points)
                                   for m in gts] for e in mine])
                  for name, error in (("add", metrics.add), ("adds", metrics.adds))}
        for name, table in errors.items():
            for g, (m, e) in enumerate(zip(gts, metrics.match_estimates(table, scores))):
                if e >= 0:
                    records[m][name] = float(table[e, g])
        if true_keypoints is None:
            continue
        by = "adds" if objects[obj_id].symmetric else "add"
        for m, e in zip(gts, metrics.match_estimates(errors[by], scores)):
            if e >= 0 and mine[e].get("voted") is not None:
                records[m]["keypoint_error"] = metrics.keypoint_error(mine[e]["voted"], true_keypoints[m])
    return records


def true_keypoints(sample, objects: dict) -> np.ndarray:
    """(M,K+1,3) float32 m camera frame: each instance's keypoints, then its centre."""
    pose = np.asarray(sample.pose, dtype=np.float64).reshape(-1, 3, 4)
    local = [np.vstack([objects[int(o)].keypoints, objects[int(o)].center]) for o in sample.obj_id]
    if not local:
        return np.zeros((0, 0, 3), np.float32)
    return (np.einsum("mij,mkj->mki", pose[:, :, :3], np.stack(local)) + pose[:, None, :, 3]).astype(np.float32)


def evaluate_checkpoint(checkpoint, dataset_dir, out_dir, options=None, progress=None, device=None,
                        protocol=None, keyframes=None, reference=None) -> dict:
    """Score a checkpoint on a dataset; writes the report into ``out_dir``; the summary.
    ``options``: a `kpgen.model.pose.estimator.EstimatorOptions` (its defaults when None);
    ``protocol``, ``keyframes``, ``reference``: see `write_report` and `evaluated_frames`."""
    # here, not at the top, for start-up speed (torch): a bad CSV is refused before these load
    from kpgen.model.pose.estimator import EstimatorOptions, PoseEstimator

    dataset = Dataset(dataset_dir)
    selected, notes = evaluated_frames(dataset, protocol, keyframes)
    estimator = PoseEstimator.from_checkpoint(checkpoint, options or EstimatorOptions(), device)
    check_sub_library(dataset.records(), estimator.records, "checkpoint", checkpoint)
    frames, records = [], []
    try:
        for index, frame in selected:
            raise_pending_stop()
            sample = read_sample(dataset, index, skip=("depth",))  # the sensor depth is no input
            source = "{} sample {}".format(*shard_of(dataset, index))
            start = time.perf_counter()
            estimates = estimator.estimate(sample.rgb, mm_to_depth(sample.depth_filled), sample.K, source)
            seconds = time.perf_counter() - start
            estimates = [estimate_dict(e) for e in estimates]
            records += score_frame(frame, sample, estimates, estimator.objects,
                                   true_keypoints(sample, estimator.objects))
            frames.append({"scene_id": frame[0], "im_id": frame[1], "time": seconds,
                           "estimates": estimates, "gt": _gt(sample)})
            if progress:
                progress(1)
    except KeyboardInterrupt as stop:
        raise _stopped(stop, len(frames), len(selected), out_dir) from None
    return write_report(records, frames, estimator.objects, out_dir, protocol, reference, notes)


def estimate_dict(e) -> dict:
    """A `kpgen.model.pose.estimator.PoseEstimate` as `score_frame` takes it."""
    return {"obj_id": e.obj_id, "R": e.R, "t": e.t, "score": e.score, "voted": e.voted}


def _stopped(stop: KeyboardInterrupt, done: int, total: int, out_dir) -> Interrupted:
    return Interrupted(f"evaluation stopped after {done} of {total} frames; nothing was written to {out_dir}",
                       signal_of(stop))


def evaluate_csv(csv_path, dataset_dir, out_dir, protocol=None, keyframes=None, reference=None) -> dict:
    """Score the poses of a BOP results CSV on a dataset; writes the report; the summary.
    ``protocol``, ``keyframes``, ``reference``: see `write_report` and `evaluated_frames`."""
    rows = read_poses_csv(csv_path)
    dataset = Dataset(dataset_dir)
    check_csv_objects(rows, dataset.objects, csv_path)
    selected, notes = evaluated_frames(dataset, protocol, keyframes)

    frames, records = [], []
    by_frame = {}
    for row in rows:
        by_frame.setdefault((row["scene_id"], row["im_id"]), []).append(row)
    try:
        objects = {r.id: r for r in dataset.records()}
        for index, frame in selected:
            raise_pending_stop()
            sample = read_sample(dataset, index)
            estimates = [{**{k: v for k, v in r.items() if k != "line"}, "voted": None}
                         for r in by_frame.pop(frame, [])]
            records += score_frame(frame, sample, estimates, objects)
            frames.append({"scene_id": frame[0], "im_id": frame[1],
                           "time": max((r["time"] for r in estimates), default=-1.0),
                           "estimates": estimates, "gt": _gt(sample)})
    except KeyboardInterrupt as stop:
        raise _stopped(stop, len(frames), len(selected), out_dir) from None
    summary = write_report(records, frames, objects, out_dir, protocol, reference, notes)
    if by_frame:
        where = "in the dataset" if len(selected) == len(dataset) else f"among the {len(selected)} frames evaluated"
        summary["notes"] = [f"{len(by_frame)} frames of the CSV are not {where} (first: {min(by_frame)})"]
    return summary


def read_poses_csv(path) -> list:
    """The rows of a BOP results CSV (`bop_csv.read_bop_csv`), each with its "line" number
    (as read_bop_csv counts them); `InputError` naming the file and the line otherwise."""
    try:
        rows = bop_csv.read_bop_csv(path)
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


def write_report(records: list, frames: list, objects: dict, out_dir, protocol=None, reference=None,
                 protocol_warnings=()) -> dict:
    """table.json, table.txt, accuracy_threshold.png, poses.json, results.csv, and with a
    ``protocol`` (`protocols.PROTOCOLS`) protocol.json and protocol.txt, its table (with the
    published figures of ``reference``, a `protocols.REFERENCES` key, and ``protocol_warnings``
    first among its warnings); the summary, the protocol table under "protocol".
    ``objects``: id -> `ObjectRecord`."""
    if not records:
        raise InputError("the dataset holds no object instances to score")
    table = metrics.per_object_table(records)
    adds = np.array([r["adds"] for r in records])
    add_s = np.array([r["adds"] if r["symmetric"] else r["add"] for r in records])
    visibility = metrics.accuracy_by_visibility(adds, [r["visib_fract"] for r in records])
    keypoint_errors = [r["keypoint_error"] for r in records if "keypoint_error" in r]
    summary = {
        "objects": {objects[o].name: row for o, row in table["objects"].items()},
        "all": table["all"], "mean": table["mean"],
        "adds_2cm_by_visib_fract": {f"{a:.1f}-{b:.1f}": {"accuracy": _finite(acc), "instances": int(n)}
                                    for a, b, acc, n in zip(visibility["edges"][:-1], visibility["edges"][1:],
                                                            visibility["accuracy"], visibility["count"])},
        "keypoint_error_m": float(np.mean(keypoint_errors)) if keypoint_errors else None,
        "frames": len(frames), "instances": len(records),
    }
    summary["warnings"] = protocols.few_instance_warnings(summary["objects"])
    paper = protocols.protocol_table(records, objects, protocol, reference, protocol_warnings) if protocol else None
    with staged_outputs(out_dir, "evaluation report") as stage:  # all the files or none
        (stage / "table.json").write_text(json.dumps(summary, indent=1, default=float) + "\n")
        (stage / "table.txt").write_text(table_text(summary) + "".join(
            f"kpgen: warning: {w}\n" for w in summary["warnings"]))
        if paper:
            (stage / "protocol.json").write_text(json.dumps(paper, indent=1, default=float) + "\n")
            (stage / "protocol.txt").write_text(protocols.protocol_text(paper))
        plots.accuracy_threshold_plot({"ADD-S": adds, "ADD(S)": add_s}, stage / "accuracy_threshold.png")
        (stage / "poses.json").write_text(json.dumps(frames, indent=1, default=_jsonable) + "\n")
        bop_csv.write_bop_csv(stage / "results.csv", [
            {"scene_id": f["scene_id"], "im_id": f["im_id"], "obj_id": e["obj_id"], "score": e["score"],
             "R": e["R"], "t": e["t"], "time": f["time"]} for f in frames for e in f["estimates"]])
    if paper:
        summary["protocol"] = paper
    return summary


def table_text(summary: dict) -> str:
    """The summary's table: per object, ALL and MEAN, n, each AUC (VOCap) with its exact area."""
    lines = [f"{'object':<20} {'n':>5} {'ADD-S AUC':>10} {'(exact)':>8} {'ADD(S) AUC':>11} {'(exact)':>8} "
             f"{'ADD-0.1d':>9}"]
    rows = list(summary["objects"].items()) + [("ALL", summary["all"]), ("MEAN", summary["mean"])]
    for name, row in rows:
        lines.append(f"{name:<20} {row['n']:>5} {row['adds_auc']:>10.2f} {row['adds_auc_exact']:>8.2f} "
                     f"{row['add_s_auc']:>11.2f} {row['add_s_auc_exact']:>8.2f} {row['add_01d']:>9.2f}")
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
