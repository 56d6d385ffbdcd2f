"""Time FFB6D's post-processing per frame: instance clustering, MeanShift keypoint voting and
least-squares fitting (kpgen.model.pose.voting, kpgen.model.pose.fitting).

The frame is synthetic: N = 12288 points, 6 object instances (boxes of 6-12 cm at random poses
0.6-1.2 m from the camera, about 1700 points each) plus background points; the "network
predictions" are the exact segmentation with 2 % of labels flipped, and the exact offsets to 8
keypoints and the centre plus Gaussian noise (sigma 4 mm) with 5 % outlier votes (+-15 cm).

Steps timed, each the median of ``--runs`` calls after a warm-up:

* ``cluster``: `instances_from_predictions` (MeanShift of the centre votes per class),
* ``vote``: `vote_instances` (one batched MeanShift for the 6 x 9 vote sets),
* ``fit``: `pose_from_keypoints` for each instance,

next to two baselines run in the same process: the plain mean of the votes (the cost floor of
any voting) and a naive MeanShift in the style of the reference FFB6D code (every vote a seed,
an n x n kernel matrix per set, 10 iterations; the reference runs up to 300).

Prints a table (ms per frame, the ADD of the recovered poses), then ONE JSON line.

    python benchmarks/bench_pose.py [--runs 20] [--threads 1] [--device cpu|cuda|all]
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import numpy as np
import torch

from kpgen.model.eval.metrics import add
from kpgen.model.pose.fitting import pose_from_keypoints
from kpgen.model.pose.voting import gaussian_weights, instances_from_predictions, squared_distances, vote_instances

N_POINTS = 12288
N_OBJECTS = 6
N_KEYPOINTS = 8
GOAL_MS = 18.0


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    """A uniformly random rotation (3,3) from a normalised Gaussian quaternion."""
    w, x, y, z = rng.standard_normal(4) / 1.0
    n = np.sqrt(w * w + x * x + y * y + z * z)
    w, x, y, z = w / n, x / n, y / n, z / n
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def box_surface(rng: np.random.Generator, half: np.ndarray, n: int) -> np.ndarray:
    """n points (n,3) uniformly on the surface of a box of half extents ``half`` (m)."""
    areas = np.array([half[1] * half[2], half[0] * half[2], half[0] * half[1]] * 2)
    face = rng.choice(6, size=n, p=areas / areas.sum())
    pts = rng.uniform(-1, 1, (n, 3)) * half
    axis = face % 3
    pts[np.arange(n), axis] = np.where(face < 3, 1, -1) * half[axis]
    return pts


def synthetic_frame(seed: int = 0, n_points: int = N_POINTS, n_objects: int = N_OBJECTS,
                    n_keypoints: int = N_KEYPOINTS, noise: float = 0.004, outliers: float = 0.05):
    """A frame of predictions. Returns a dict: points (N,3) float32 m, seg (N,) int64 (0 =
    background, class c = instance c), kp_offsets (K,N,3), ctr_offsets (N,3), and per object
    (lists) R, t, model keypoints (K,3), model points (2000,3)."""
    rng = np.random.default_rng(seed)
    per = int(n_points * 0.85) // n_objects
    points, seg, kp_off, ctr_off, objects = [], [], [], [], []
    for i in range(n_objects):
        half = rng.uniform(0.03, 0.06, 3)
        model = box_surface(rng, half, 2000)
        kps = box_surface(rng, half, n_keypoints)
        r, t = random_rotation(rng), np.array([0.35 * (i % 3 - 1), 0.25 * (i // 3 - 0.5), rng.uniform(0.6, 1.2)])
        surf = box_surface(rng, half, per) @ r.T + t
        kp_cam, ctr_cam = kps @ r.T + t, t
        points.append(surf)
        seg.append(np.full(per, i + 1))
        kp_off.append(kp_cam[:, None] - surf[None])
        ctr_off.append(ctr_cam[None] - surf)
        objects.append(dict(R=r, t=t, keypoints=kps, model=model))
    n_bg = n_points - per * n_objects
    points.append(rng.uniform([-0.6, -0.45, 1.3], [0.6, 0.45, 1.5], (n_bg, 3)))
    seg.append(np.zeros(n_bg, dtype=np.int64))
    kp_off.append(rng.normal(0, 0.05, (n_keypoints, n_bg, 3)))
    ctr_off.append(rng.normal(0, 0.05, (n_bg, 3)))
    points, seg = np.concatenate(points), np.concatenate(seg)
    kp_off, ctr_off = np.concatenate(kp_off, 1), np.concatenate(ctr_off)
    kp_off = kp_off + rng.normal(0, noise, kp_off.shape)
    ctr_off = ctr_off + rng.normal(0, noise, ctr_off.shape)
    bad = rng.random(n_points) < outliers
    kp_off[:, bad] += rng.uniform(-0.15, 0.15, (n_keypoints, int(bad.sum()), 3))
    ctr_off[bad] += rng.uniform(-0.15, 0.15, (int(bad.sum()), 3))
    flip = rng.random(n_points) < 0.02
    seg[flip] = rng.integers(0, n_objects + 1, int(flip.sum()))
    perm = rng.permutation(n_points)
    return dict(points=points[perm].astype(np.float32), seg=seg[perm], kp_offsets=kp_off[:, perm].astype(np.float32),
                ctr_offsets=ctr_off[perm].astype(np.float32), objects=objects)


def to_device(frame: dict, device: str) -> dict:
    """The frame's prediction arrays as tensors on ``device``."""
    out = dict(frame)
    for key in ("points", "seg", "kp_offsets", "ctr_offsets"):
        out[key] = torch.as_tensor(frame[key], device=device)
    return out


def sync(device: str) -> None:
    if device.startswith("cuda"):
        torch.cuda.synchronize()


def run_pipeline(f: dict, device: str, times: dict | None = None):
    """Cluster, vote and fit one frame; returns [(class_id, R, t)]; adds step times (ms) to
    ``times``."""
    t0 = time.perf_counter()
    instances = instances_from_predictions(f["points"], f["seg"], f["ctr_offsets"], f["kp_offsets"])
    sync(device)
    t1 = time.perf_counter()
    masks = torch.stack([m for _, m in instances]) if instances else torch.zeros((0, len(f["seg"])), dtype=torch.bool)
    voted = vote_instances(f["points"], f["kp_offsets"], f["ctr_offsets"], masks).cpu().numpy()
    t2 = time.perf_counter()
    poses = []
    for (cls, _), v in zip(instances, voted):
        obj = f["objects"][cls - 1]
        r, t = pose_from_keypoints(obj["keypoints"], np.zeros(3), v)
        poses.append((cls, r, t))
    t3 = time.perf_counter()
    if times is not None:
        for key, a, b in (("cluster", t0, t1), ("vote", t1, t2), ("fit", t2, t3), ("total", t0, t3)):
            times.setdefault(key, []).append((b - a) * 1e3)
    return poses


def baseline_mean(f: dict, device: str) -> np.ndarray:
    """Plain mean of the votes of each ground-truth class (the floor of any voting), (I,K+1,3)."""
    votes = torch.cat([f["kp_offsets"], f["ctr_offsets"][None]]) + f["points"][None]
    out = [votes[:, f["seg"] == c].mean(1) for c in range(1, N_OBJECTS + 1)]
    res = torch.stack(out).cpu().numpy()
    sync(device)
    return res


def baseline_naive(f: dict, device: str, bandwidth: float = 0.04, iterations: int = 10) -> np.ndarray:
    """Naive MeanShift in the style of the reference code: every vote is a seed, an n x n
    Gaussian kernel per set and step, the seed with most votes within a bandwidth wins."""
    votes = torch.cat([f["kp_offsets"], f["ctr_offsets"][None]]) + f["points"][None]
    out = []
    for c in range(1, N_OBJECTS + 1):
        v = votes[:, f["seg"] == c]
        v = v - v.mean(1, keepdim=True)
        x = v.clone()
        for _ in range(iterations):
            k = gaussian_weights(x, v, bandwidth)
            x = torch.bmm(k, v) / k.sum(-1, keepdim=True)
        count = (squared_distances(x, v) < bandwidth ** 2).sum(-1)
        out.append(torch.gather(x, 1, count.argmax(1).view(-1, 1, 1).expand(-1, 1, 3))[:, 0])
    res = torch.stack(out).cpu().numpy()
    sync(device)
    return res


def median_ms(fn, runs: int) -> float:
    fn()
    samples = []
    for _ in range(runs):
        t = time.perf_counter()
        fn()
        samples.append((time.perf_counter() - t) * 1e3)
    return statistics.median(samples)


def bench_device(device: str, runs: int, naive_runs: int) -> dict:
    frame = synthetic_frame()
    f = to_device(frame, device)
    run_pipeline(f, device)  # warm-up
    times: dict = {}
    for _ in range(runs):
        poses = run_pipeline(f, device, times)
    errs = [add(r, t, frame["objects"][c - 1]["R"], frame["objects"][c - 1]["t"], frame["objects"][c - 1]["model"])
            for c, r, t in poses]
    steps = {k: statistics.median(v) for k, v in times.items()}
    mean_ms = median_ms(lambda: baseline_mean(f, device), runs)
    naive_ms = median_ms(lambda: baseline_naive(f, device), naive_runs) if naive_runs > 0 else None
    return dict(device=device, steps_ms=steps, instances=len(poses), add_mm_max=1e3 * max(errs) if errs else None,
                add_mm_mean=1e3 * float(np.mean(errs)) if errs else None, baseline_mean_ms=mean_ms,
                baseline_naive_ms=naive_ms, speedup_vs_naive=naive_ms / steps["total"] if naive_ms else None,
                ratio_vs_mean=steps["total"] / mean_ms)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", type=int, default=20)
    ap.add_argument("--naive-runs", type=int, default=3, help="runs of the slow naive baseline (0 = skip)")
    ap.add_argument("--threads", type=int, default=1,
                    help="torch CPU threads (0 = torch's default); 1 is fastest on a small or busy CPU")
    ap.add_argument("--device", default="all", choices=["cpu", "cuda", "all"])
    args = ap.parse_args()
    if args.threads > 0:
        torch.set_num_threads(args.threads)
    devices = ["cpu"] if args.device == "cpu" else ["cuda"] if args.device == "cuda" else ["cpu"]
    if args.device == "all" and torch.cuda.is_available():
        devices.append("cuda")
    if "cuda" in devices and not torch.cuda.is_available():
        raise SystemExit("CUDA is not available")
    results = []
    for dev in devices:
        r = bench_device(dev, args.runs, args.naive_runs)
        results.append(r)
        s = r["steps_ms"]
        print(f"[{dev}] {r['instances']} instances, N={N_POINTS}, K={N_KEYPOINTS}, threads={torch.get_num_threads()}")
        print(f"  cluster {s['cluster']:7.2f} ms   vote {s['vote']:7.2f} ms   fit {s['fit']:6.2f} ms   "
              f"total {s['total']:7.2f} ms  (goal <= {GOAL_MS} ms: {'met' if s['total'] <= GOAL_MS else 'NOT met'})")
        print(f"  ADD of recovered poses: mean {r['add_mm_mean']:.2f} mm, max {r['add_mm_max']:.2f} mm")
        print(f"  baseline plain mean of votes {r['baseline_mean_ms']:7.2f} ms (total / mean = {r['ratio_vs_mean']:.1f}x)")
        if r["baseline_naive_ms"] is not None:
            print(f"  baseline naive n x n MeanShift, 10 it {r['baseline_naive_ms']:9.1f} ms "
                  f"(naive / ours = {r['speedup_vs_naive']:.0f}x)")
    print(json.dumps(dict(benchmark="bench_pose", n_points=N_POINTS, n_objects=N_OBJECTS,
                          n_keypoints=N_KEYPOINTS, goal_ms=GOAL_MS, threads=torch.get_num_threads(),
                          results=results)))


if __name__ == "__main__":
    main()
