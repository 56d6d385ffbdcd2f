"""Benchmark of `kpgen select`: per-mesh stages and repeatability, texture-less meshes on their
shading, and the whole command against a stand-in for the official FFB6D tool.

1. Each mesh runs in its own process (so that peak memory is its own) with default settings,
   ``--runs`` times; the figures are medians. In the same process a render-only pass over the
   same views (what the detector sees: the texture, or the normals that the shading is made
   of) is the baseline: ``per_view_vs_render_only`` says what detection, lifting, selection and
   the report add on top of rendering.
2. Texture-less meshes (an STL CAD part, the YCB-Video models whose texture file is missing, the
   LM-O duck with its colours stripped) select on their shading (``appearance`` "shading");
   ``repeatability_selected`` is the shading selection's held-out repeatability,
   ``repeatability_plain_fps`` that of plain FPS on the same held-out views.
3. The whole command, interpreter start-up included, for the LM-O ape with 9 selection views
   (``--views 9``; kpgen also renders its 16 held-out views), against, in the same run and
   alternating with it, ``benchmarks/official_select.py`` (the official tool's 3x3 views, a new
   OffscreenRenderer per view, ORB, whole-pixel depth lifting). ``ratio`` = kpgen / official;
   ``import_s`` is each command's module import time (``python -X importtime``, one extra run).

4. Batch: one `kpgen select --mesh-dir DIR --views 9` over the six shared meshes above and
   the two built-in examples (`kpgen.examples`, the meshes of ``make demo``), start-up
   included, against the stand-in run once per mesh (the official tool takes one mesh per
   run), in the same run and alternating with it: seconds per mesh and ``ratio`` = kpgen /
   official.

Goals on a 2-core machine: at most 40 ms per view amortised; the 9-view ape at 0.25x the
official tool's time; 9 views per mesh in batch at 0.5x.

    python benchmarks/bench_select.py [--runs 3] [--command-only] [--batch-only]

``--command-only`` runs part 3 alone (the whole ape command against the stand-in),
``--batch-only`` part 4 alone.
"""

import argparse
import json
import re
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
YCBV_MODELS = ("002_master_chef_can", "003_cracker_box", "004_sugar_box", "006_mustard_bottle")
APE = MESHES["lmo_ape"]
OFFICIAL = ROOT / "benchmarks" / "official_select.py"


def textureless_meshes(folder: Path) -> dict:
    """Name -> mesh path of the texture-less meshes; the STL part and the bare duck are written
    into ``folder``."""
    import trimesh

    sys.path.insert(0, str(ROOT / "tests"))
    from test_select_shading import l_bracket  # the L-bracket with two through-holes of the tests

    meshes = {"stl_bracket": folder / "bracket.stl"}
    l_bracket().export(meshes["stl_bracket"])
    duck = trimesh.load(MESHES["lmo_duck"], process=False)
    meshes["lmo_duck_bare"] = folder / "duck_bare.ply"
    trimesh.Trimesh(duck.vertices, duck.faces, process=False).export(meshes["lmo_duck_bare"])
    for name in YCBV_MODELS:
        meshes[f"ycbv_{name[4:]}"] = ASSETS / "ycbv_mini/models" / name / "textured_simple.obj"
    return meshes


def measure_one(path: Path, runs: int) -> dict:
    """Run the job ``runs`` times in this process; median stage times, memory, repeatability."""
    from kpgen.keypoints.appearance import normal_model
    from kpgen.keypoints.job import JobSettings, camera_setup, run_job, selection_poses
    from kpgen.render.renderer import shared_renderer
    from kpgen.timing import peak_rss_mb

    settings = JobSettings()
    views = settings.views + settings.holdout_views
    renderer = shared_renderer()
    results = [run_job(path, settings, renderer) for _ in range(runs)]
    model, appearance = results[0].model, results[0].appearance
    K, distance = camera_setup(model, settings)
    poses = selection_poses(model, settings, distance)
    seen = ([model] if appearance != "shading" else []) + ([normal_model(model)] if appearance != "texture" else [])
    render_only = []
    for _ in range(runs):
        start = time.perf_counter()
        for pose in poses:
            for shown in seen:
                renderer.render_colour([(shown, pose)], K, settings.image_size, settings.image_size)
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
        "appearance": appearance,
        "method": "plain-fps-fallback" if last.selection.fallback else "sift-fps",
        "repeatability_selected": round(last.report["selected_mean"], 3),
        "repeatability_kept": round(last.report["keypoints"]["mean"], 3),
        "repeatability_plain_fps": round(last.report["baseline"]["mean"], 3),
        "candidates": last.selection.stats.get("repeatable_candidates", 0),
    }


def _wall(command: list) -> tuple:
    """(wall seconds, stdout) of one run of ``command``, start-up included."""
    start = time.perf_counter()
    done = subprocess.run(command, check=True, capture_output=True, text=True)
    return time.perf_counter() - start, done.stdout


def _import_seconds(command: list) -> float:
    """Seconds ``command`` spends importing modules: the top-level entries of -X importtime."""
    done = subprocess.run([command[0], "-X", "importtime", *command[1:]], check=True, capture_output=True, text=True)
    top = re.findall(r"^import time:\s+\d+ \|\s+(\d+) \| (\S.*)$", done.stderr, flags=re.M)
    return sum(int(us) for us, _ in top) / 1e6


def time_ape_commands(runs: int) -> dict:
    """The whole `kpgen select --views 9` of the LM-O ape and the official-tool stand-in,
    alternating, ``runs`` times each: medians, ratio, import times."""
    with tempfile.TemporaryDirectory() as out:
        kpgen = [sys.executable, "-m", "kpgen.cli.main", "select", "--mesh", str(APE), "--views", "9",
                 "--out", out]
        official = [sys.executable, str(OFFICIAL), str(APE), "--scale2m", "1000", "--out", f"{out}/official.txt"]
        times = {"kpgen": [], "official": []}
        job = []
        for _ in range(runs):
            seconds, stdout = _wall(kpgen)
            times["kpgen"].append(seconds)
            job.append(float(re.search(r", ([0-9.]+) s -> ", stdout).group(1)))
            times["official"].append(_wall(official)[0])
        imports = {"kpgen": _import_seconds(kpgen), "official": _import_seconds(official)}
    kpgen_s, official_s = statistics.median(times["kpgen"]), statistics.median(times["official"])
    return {"views": 9, "holdout_views": 16, "kpgen_s": round(kpgen_s, 3), "official_s": round(official_s, 3),
            "ratio": round(kpgen_s / official_s, 3), "goal_ratio": 0.25,
            "kpgen_job_s": round(statistics.median(job), 3),
            "kpgen_import_s": round(imports["kpgen"], 3), "official_import_s": round(imports["official"], 3),
            "kpgen_import_share": round(imports["kpgen"] / kpgen_s, 3),
            "official_import_share": round(imports["official"] / official_s, 3),
            "kpgen_runs_s": [round(t, 3) for t in times["kpgen"]],
            "official_runs_s": [round(t, 3) for t in times["official"]]}


def batch_folder(folder: Path) -> dict:
    """{name: mesh path} of the batch: the shared meshes linked into ``folder`` with the
    files beside them that they name (MTL, textures), and the built-in examples written there."""
    from kpgen.examples import write_examples

    meshes = {}
    for key, path in MESHES.items():
        sidecars = [] if path.suffix == ".ply" else [p for p in path.parent.iterdir() if p.suffix.lower() not in
                                                     (".obj", ".ply", ".glb", ".gltf")]
        for source in (path, *sidecars):
            (folder / source.name).symlink_to(source)
        meshes[key] = folder / path.name
    for path in write_examples(folder):
        meshes[f"example_{path.stem}"] = path
    return meshes


def time_batch(runs: int) -> dict:
    """The batch `kpgen select --mesh-dir` of 9 views against the stand-in once per mesh,
    alternating, ``runs`` times each: medians of the seconds per mesh, and their ratio."""
    with tempfile.TemporaryDirectory() as tmp:
        folder, out = Path(tmp) / "meshes", Path(tmp) / "out"
        folder.mkdir()
        meshes = batch_folder(folder)
        kpgen = [sys.executable, "-m", "kpgen.cli.main", "select", "--mesh-dir", str(folder), "--views", "9",
                 "--out", str(out)]
        times = {"kpgen": [], "official": []}
        for _ in range(runs):
            times["kpgen"].append(_wall(kpgen)[0])
            times["official"].append(sum(
                _wall([sys.executable, str(OFFICIAL), str(path), "--scale2m", "1000" if key.startswith("lmo") else "1",
                       "--out", f"{out}/official-{key}.txt"])[0] for key, path in meshes.items()))
    per_mesh = {name: statistics.median(t) / len(meshes) for name, t in times.items()}
    return {"meshes": sorted(meshes), "views": 9, "kpgen_s_per_mesh": round(per_mesh["kpgen"], 3),
            "official_s_per_mesh": round(per_mesh["official"], 3),
            "ratio": round(per_mesh["kpgen"] / per_mesh["official"], 3), "goal_ratio": 0.5,
            "kpgen_runs_s": [round(t, 2) for t in times["kpgen"]],
            "official_runs_s": [round(t, 2) for t in times["official"]]}


def _print_batch(batch: dict):
    print(f"batch of {len(batch['meshes'])} meshes, 9 views: kpgen --mesh-dir {batch['kpgen_s_per_mesh']:.2f} s per "
          f"mesh, official stand-in once per mesh {batch['official_s_per_mesh']:.2f} s: ratio {batch['ratio']:.2f} "
          f"(goal 0.5)")


def _require(paths):
    """Exit naming the shared assets among ``paths`` that are missing."""
    missing = [str(p) for p in paths if not p.exists()]
    if missing:
        sys.exit(f"bench_select: shared assets missing: {', '.join(missing)}")


def _measure_in_process(path: Path, runs: int) -> dict:
    out = subprocess.run([sys.executable, __file__, "--one", str(path), "--runs", str(runs)],
                         check=True, capture_output=True, text=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def _print_row(key: str, f: dict):
    s = f["stages_s"]
    print(f"{key:<17} {f['wall_s']:>7.2f} {f['ms_per_view']:>8.1f} {f['render_only_ms_per_view']:>7.1f} "
          f"{f['per_view_vs_render_only']:>6.2f} {f['peak_rss_mb']:>6.0f}  "
          + " ".join(f"{s.get(k, 0):>{w}.2f}" for k, w in
                     (("load", 5), ("render", 6), ("detect", 6), ("lift", 5), ("select", 6), ("report", 6)))
          + f"  {f['appearance']:<8} {f['repeatability_selected']:.3f} / {f['repeatability_plain_fps']:.3f}"
            f" ({f['method']})")


def _print_ape(ape: dict):
    print(f"whole command, LM-O ape, 9 views: kpgen {ape['kpgen_s']:.2f} s (job {ape['kpgen_job_s']:.2f} s, "
          f"imports {ape['kpgen_import_s']:.2f} s = {100 * ape['kpgen_import_share']:.0f}%), official stand-in "
          f"{ape['official_s']:.2f} s (imports {ape['official_import_s']:.2f} s): ratio {ape['ratio']:.2f} (goal 0.25)")


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=3)
    parser.add_argument("--command-only", action="store_true",
                        help="only the whole-command part: the 9-view ape against the official stand-in")
    parser.add_argument("--batch-only", action="store_true",
                        help="only the batch part: --mesh-dir of eight meshes against the stand-in per mesh")
    parser.add_argument("--one", type=Path, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.one:
        print(json.dumps(measure_one(args.one, args.runs)))
        return
    if args.batch_only:
        _require(MESHES.values())
        batch = time_batch(args.runs)
        _print_batch(batch)
        print(json.dumps({"benchmark": "select", "runs": args.runs, "batch": batch}))
        return
    if args.command_only:
        _require([APE])
        ape = time_ape_commands(args.runs)
        _print_ape(ape)
        print(json.dumps({"benchmark": "select", "runs": args.runs, "ape_command": ape}))
        return
    _require([*MESHES.values(), *(ASSETS / "ycbv_mini/models" / n / "textured_simple.obj" for n in YCBV_MODELS)])

    print(f"{'mesh':<17} {'wall s':>7} {'ms/view':>8} {'render':>7} {'x rend':>6} {'MiB':>6}  "
          f"{'load':>5} {'render':>6} {'detect':>6} {'lift':>5} {'select':>6} {'report':>6}  "
          "seen on  held-out repeatability: selected / plain FPS")
    figures, textureless = {}, {}
    for key, path in MESHES.items():
        figures[key] = _measure_in_process(path, args.runs)
        _print_row(key, figures[key])
    with tempfile.TemporaryDirectory() as folder:
        for key, path in textureless_meshes(Path(folder)).items():
            textureless[key] = _measure_in_process(path, args.runs)
            _print_row(key, textureless[key])
    ape = time_ape_commands(args.runs)
    batch = time_batch(args.runs)
    worst_per_view = max(f["ms_per_view"] for f in [*figures.values(), *textureless.values()])
    print(f"\nworst amortised time per view: {worst_per_view:.1f} ms (goal 40 ms); detection runs in a "
          "thread beside rendering, so stage times overlap")
    _print_ape(ape)
    _print_batch(batch)
    print(json.dumps({"benchmark": "select", "runs": args.runs, "ape_command": ape, "batch": batch,
                      "worst_ms_per_view": worst_per_view, "meshes": figures, "textureless": textureless}))


if __name__ == "__main__":
    main()
