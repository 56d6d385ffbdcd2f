"""Keypoints on real photos: how often does SIFT fire where each tool's keypoints project?

`kpgen keypoints check` (radius 3 px, SIFT, the depth test) on every real frame with depth in
``../shared/assets``, for three keypoint sets per object beside plain FPS and chance:

* ``official``: the official FFB6D tool's keypoints (ORB, 9 views). For the LM-O ape, can and
  duck the files shipped with its code (``ffb6d_reference/``); for the four ``ycbv_mini``
  objects, whose official files are not here, ``benchmarks/official_select.py`` (the stand-in
  that behaves as the tool is published to) run on their meshes.
* ``kpgen``: ``kpgen select -n 8`` with its defaults.
* ``kpgen-camera``: ``kpgen select -n 8`` modelling the real camera without looking at the test
  frames: the dataset's focal length, distances of a table-top Kinect (0.6-1.3 m), and
  photometric degradation (blur 0.8 px, noise 3 levels, exposure 0.7-1.3, JPEG 80).
* ``kpgen-photographic``: ``kpgen select -n 8 --photographic``, views made like the scenes'
  pictures (lights with shadows, materials, a room, the fitted camera).

Frames: LM-O scene 2 frame 3 (the one LM-O frame here with its depth: 1 instance of each of
the three objects) and the five ``ycbv_mini`` frames (20 instances of four objects). Too few
for a precise figure: the per-set totals and their ratio are what to read, per object they
are noise. The ycbv_mini meshes have no texture (shading selection) while the real objects are
printed boxes and cans, so those keypoints are selected on geometry alone.

    python benchmarks/bench_keypoints_real.py [--keep DIR]
"""

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
ASSETS = ROOT.parent / "shared" / "assets"
LMO_OBJECTS = {1: "ape", 5: "can", 9: "duck"}  # BOP id -> LineMOD name (ffb6d_reference files)
YCBV_OBJECTS = {1: "002_master_chef_can", 2: "003_cracker_box", 3: "004_sugar_box", 5: "006_mustard_bottle"}
FOCAL_PX = {"lmo": 572.4, "ycbv": 1066.8}  # the datasets' fx
CAMERA_OPTIONS = ["--distance-m", "0.6", "1.3", "--blur-px", "0.8", "--noise", "3", "--exposure", "0.7", "1.3",
                  "--jpeg-quality", "80"]
SETS = ("official", "kpgen", "kpgen-camera", "kpgen-photographic")
KPGEN = [str(Path(sys.executable).parent / "kpgen")]


def run(command: list):
    result = subprocess.run(command, capture_output=True, text=True)
    if result.returncode:
        sys.exit(f"bench_keypoints_real: {' '.join(command)} failed:\n{result.stderr}")


def select(mesh: Path, name: str, out: Path, extra: list) -> Path:
    """The 8 keypoints `kpgen select` picks for ``mesh`` with the options ``extra``."""
    run(KPGEN + ["select", "--mesh", str(mesh), "-n", "8", "--name", name, "--out", str(out)] + extra)
    return out / f"{name}_8_kps.txt"


def keypoint_sets(dataset: str, objects: dict, meshes: dict, root: Path) -> dict:
    """{object id: {set name: keypoint file}} of one dataset (module docstring)."""
    sets = {}
    for obj_id, name in objects.items():
        mesh = meshes[obj_id]
        file_name = mesh.stem if dataset == "lmo" else name  # what the importer's --keypoints looks for
        if dataset == "lmo":
            official = ASSETS / "ffb6d_reference" / f"{name}_8_kps.txt"
        else:
            official = root / "official" / f"{name}_8_kps.txt"
            official.parent.mkdir(parents=True, exist_ok=True)
            run([sys.executable, str(ROOT / "benchmarks" / "official_select.py"), str(mesh), "--scale2m", "1",
                 "--out", str(official)])
        camera = CAMERA_OPTIONS + ["--focal-px", str(FOCAL_PX[dataset])]
        sets[obj_id] = {"official": official, "kpgen": select(mesh, file_name, root / "kpgen", []),
                        "kpgen-camera": select(mesh, file_name, root / "kpgen-camera", camera),
                        "kpgen-photographic": select(mesh, file_name, root / "kpgen-photographic",
                                                     ["--photographic"])}
    return sets


def import_real(dataset: str, root: Path, keypoints: Path) -> Path:
    """The real frames of ``dataset`` as shards (their library's keypoints: ``keypoints``)."""
    out = root / f"{dataset}_data"
    source = ["from-bop", str(ASSETS / "bop_lmo_mini"), "--split", "test"] if dataset == "lmo" \
        else ["from-ycbv", str(ASSETS / "ycbv_mini")]
    run(KPGEN + ["shards"] + source + ["--out", str(out), "--keypoints", str(keypoints)])
    return out


def check(data: Path, obj_id: int, files: dict, out: Path) -> dict:
    """{set name or "plain FPS": (visible, hits)} and the pooled chance of one object."""
    run(KPGEN + ["keypoints", "check", "--data", str(data), "--object", str(obj_id), "--out", str(out)]
        + [str(files[s]) for s in SETS])
    report = json.loads(next(out.glob("*_check.json")).read_text())
    rows = report["keypoint_sets"]
    counts = {name: (row["visible"], row["hits"]) for name, row in zip(SETS + ("plain FPS",), rows)}
    mask_px = sum(i["mask_px"] for i in report["per_instance"])
    return {"instances": report["instances"], "counts": counts, "chance_hits": report["chance"]["pooled"] * mask_px,
            "mask_px": mask_px}


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--keep", type=Path, help="keep the keypoint files, datasets and reports here")
    args = parser.parse_args()
    if not (ASSETS / "bop_lmo_mini").is_dir() or not (ASSETS / "ycbv_mini").is_dir():
        sys.exit(f"bench_keypoints_real: shared assets missing under {ASSETS}")
    root = args.keep or Path(tempfile.mkdtemp())
    root.mkdir(parents=True, exist_ok=True)
    lmo_meshes = {i: ASSETS / "bop_lmo_mini" / "models" / f"obj_{i:06d}.ply" for i in LMO_OBJECTS}
    ycbv_meshes = {i: ASSETS / "ycbv_mini" / "models" / n / "textured_simple.obj" for i, n in YCBV_OBJECTS.items()}
    results = []
    for dataset, objects, meshes in (("lmo", LMO_OBJECTS, lmo_meshes), ("ycbv", YCBV_OBJECTS, ycbv_meshes)):
        sets = keypoint_sets(dataset, objects, meshes, root / dataset)
        data = import_real(dataset, root, root / dataset / "kpgen")
        for obj_id, name in objects.items():
            found = check(data, obj_id, sets[obj_id], root / dataset / "check" / name)
            results.append({"dataset": dataset, "object": name, **found})
            shares = "  ".join(f"{s} {h}/{v}" for s, (v, h) in found["counts"].items())
            print(f"{dataset:<4} {name:<20} {found['instances']:>2} inst  {shares}", flush=True)
    totals = {s: [sum(r["counts"][s][k] for r in results) for k in (0, 1)] for s in SETS + ("plain FPS",)}
    share = {s: (h / v if v else None) for s, (v, h) in totals.items()}
    chance = sum(r["chance_hits"] for r in results) / sum(r["mask_px"] for r in results)
    print(f"\npooled over {sum(r['instances'] for r in results)} instances of 7 objects "
          "(share of visible keypoints with a SIFT detection within 3 px):")
    for s in SETS + ("plain FPS",):
        print(f"  {s:<13} {share[s]:.3f}  ({totals[s][1]}/{totals[s][0]})")
    print(f"  {'chance':<13} {chance:.3f}")
    ratios = {s: round(share[s] / share["official"], 3) for s in SETS[1:] + ("plain FPS",)}
    print(f"ratio to official: " + ", ".join(f"{s} {r:.2f}x" for s, r in ratios.items()) + " (goal 1.2x)")
    print(json.dumps({"benchmark": "keypoints_real", "radius_px": 3, "baseline": "official", "share": share,
                      "chance": chance, "ratio_to_official": ratios, "totals": totals, "objects": results}))


if __name__ == "__main__":
    main()
