"""Benchmark of `kpgen select`: wall time per stage, peak memory and repeatability per shared mesh.

Each mesh runs in its own process (so that peak memory is its own) with default settings,
``--runs`` times; the figures are medians. In the same process a render-only pass over the
same views is the baseline: ``per_view_vs_render_only`` says what detection, lifting,
selection and the report add on top of rendering. Finally the whole command for the LM-O ape
is timed from the shell, start-up included.

Goals on a 2-core machine: at most 40 ms per view amortised; at most 4 s for the ape.

    python benchmarks/bench_select.py [--runs 3]
"""

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
ASSETS = ROOT.parent / "shared" / "assets"
MESHES = {
    "lmo_ape": ASSETS / "bop_lmo_mini/models/obj_000001.ply",
    "lmo_can": ASSETS / "bop_lmo_mini/models/obj_000005.ply",
    "lmo_duck": ASSETS / "bop_lmo_mini/models/obj_000009.ply",
    "ycb_banana": ASSETS / "meshes/ycb_banana/textured_simple_reoriented.obj",
    "fuze": ASSETS / "meshes/fuze/fuze.obj",
    "gltf_duck": ASSETS / "meshes/duck/Duck.glb",
}


def measure_one(path: Path, runs: int) -> dict:
    """Run the job ``runs`` times in this process; median stage times, memory, repeatability."""
    from kpgen.render.renderer import shared_renderer
    from kpgen.keypoint_job import JobSettings, camera_setup, run_job, selection_poses
    from kpgen.timing import peak_rss_mb

    settings = JobSettings()
    views = settings.views + settings.holdout_views
    renderer = shared_renderer()
    results = [run_job(path, settings, renderer) for _ in range(runs)]
    model = results[0].model
    K, distance = camera_setup(model, settings)
    poses = selection_poses(model, settings, distance)
    render_only = []
    for _ in range(runs):
        start = time.perf_counter()
        for pose in poses:
            renderer.render_colour([(model, pose)], K, settings.image_size, settings.image_size)
        render_only.append((time.perf_counter() - start) / len(poses))
    stages = {stage: statistics.median(r.timings.get(stage, 0.0) for r in results)
              for stage in results[0].timings}
    wall = statistics.median(r.wall_s for r in results)
    per_view = statistics.median((r.wall_s - r.timings["load"]) / views for r in results)
    last = results[-1]
    return {
        "stages_s": {k: round(v, 4) for k, v in stages.items()},
        "wall_s": round(wall, 3),
        "ms_per_view": round(1000 * per_view, 2),
        "render_only_ms_per_view": round(1000 * statistics.median(render_only), 2),
        "per_view_vs_render_only": round(per_view / statistics.median(render_only), 2),
        "peak_rss_mb": round(peak_rss_mb(), 1),
        "views": views,
        "method": "plain-fps-fallback" if last.selection.fallback else "sift-fps",
        "repeatability_sift_fps": round(last.report["keypoints"]["mean"], 3),
        "repeatability_plain_fps": round(last.report["baseline"]["mean"], 3),
        "candidates": last.selection.stats.get("repeatable_candidates", 0),
    }


def time_command(path: Path, runs: int) -> float:
    """Median wall seconds of the whole `kpgen select` command, interpreter start-up included."""
    times = []
    with tempfile.TemporaryDirectory() as out:
        for _ in range(runs):
            start = time.perf_counter()
            subprocess.run([sys.executable, "-m", "kpgen.cli.main", "select", "--mesh", str(path),
                            "--out", out], check=True, capture_output=True)
            times.append(time.perf_counter() - start)
    return statistics.median(times)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=3)
    parser.add_argument("--one", type=Path, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.one:
        print(json.dumps(measure_one(args.one, args.runs)))
        return
    missing = [str(p) for p in MESHES.values() if not p.exists()]
    if missing:
        sys.exit(f"bench_select: shared assets missing: {', '.join(missing)}")

    figures = {}
    header = f"{'mesh':<11} {'wall s':>7} {'ms/view':>8} {'render':>7} {'x rend':>6} {'MiB':>6}  " \
             f"{'load':>5} {'render':>6} {'detect':>6} {'lift':>5} {'select':>6} {'report':>6}  repeat SIFT-FPS / FPS"
    print(header)
    for key, path in MESHES.items():
        out = subprocess.run([sys.executable, __file__, "--one", str(path), "--runs", str(args.runs)],
                             check=True, capture_output=True, text=True)
        f = json.loads(out.stdout.strip().splitlines()[-1])
        figures[key] = f
        s = f["stages_s"]
        print(f"{key:<11} {f['wall_s']:>7.2f} {f['ms_per_view']:>8.1f} {f['render_only_ms_per_view']:>7.1f} "
              f"{f['per_view_vs_render_only']:>6.2f} {f['peak_rss_mb']:>6.0f}  "
              + " ".join(f"{s.get(k, 0):>{w}.2f}" for k, w in
                         (("load", 5), ("render", 6), ("detect", 6), ("lift", 5), ("select", 6), ("report", 6)))
              + f"  {f['repeatability_sift_fps']:.3f} / {f['repeatability_plain_fps']:.3f} ({f['method']})")
    ape_command = time_command(MESHES["lmo_ape"], args.runs)
    worst_per_view = max(f["ms_per_view"] for f in figures.values())
    print(f"\nkpgen select of the LM-O ape, start-up included: {ape_command:.2f} s (goal 4 s)")
    print(f"worst amortised time per view: {worst_per_view:.1f} ms (goal 40 ms); "
          "detection runs in a thread beside rendering, so stage times overlap")
    print(json.dumps({"benchmark": "select", "runs": args.runs, "ape_command_s": round(ape_command, 3),
                      "worst_ms_per_view": worst_per_view, "meshes": figures}))


if __name__ == "__main__":
    main()
