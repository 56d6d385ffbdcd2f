"""`kpgen eval --poses` against the published definitions, on the figures a user reports.

The case of issue 19, as a new user runs it: ``--scenes`` generated scenes of the LM-O ape, can
and duck (``bop_lmo_mini`` meshes; seed 5, several instances of an object per scene allowed),
exported with ``kpgen shards export-bop``, the ground-truth poses disturbed (a rotation of a few
degrees and a translation of a few millimetres, seeded) and written as a BOP results CSV with a
score per row, then ``kpgen eval --poses``. Beside it the same figures computed from the BOP
folder alone (json, plyfile, numpy; no kpgen code): ADD and ADD-S of bop_toolkit's ``add`` and
``adi`` over the exported PLY vertices (mm), estimates paired with instances
as bop_toolkit's ``match_poses`` pairs them (falling score, then lowest error, per error
type), PoseCNN's VOCap AUC step by step, the exact area, ADD-S < 2 cm, ADD(-S)-0.1d with the
diameters of models_info.json. Prints per figure the largest absolute difference over the
objects and ALL, and one JSON line.

    python benchmarks/bench_metrics_reference.py [--scenes 16] [--keep DIR]
"""

import argparse
import json
import math
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
from plyfile import PlyData
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

ROOT = Path(__file__).resolve().parents[1]
LMO_MODELS = ROOT.parent / "shared" / "assets" / "bop_lmo_mini" / "models"
OBJECTS = ((1, "ape"), (5, "can"), (9, "duck"))


def kpgen(*args):
    result = subprocess.run([sys.executable, "-m", "kpgen.cli.main", *map(str, args)], capture_output=True,
                            text=True)
    if result.returncode:
        raise SystemExit(f"kpgen {' '.join(map(str, args))}:\n{result.stderr}")


def noisy_csv(bop: Path, path: Path, seed: int = 7):
    """Every ground-truth pose of the export turned by 1-6 degrees and moved by 1-8 mm, with a
    random score; rows as the BOP results format has them (R row-major, t mm)."""
    rng = np.random.default_rng(seed)
    lines = ["scene_id,im_id,obj_id,score,R,t,time"]
    for scene in sorted((bop / "test").iterdir()):
        for im_id, gts in json.loads((scene / "scene_gt.json").read_text()).items():
            for gt in gts:
                R = np.reshape(gt["cam_R_m2c"], (3, 3))
                turn = Rotation.from_rotvec(rng.normal(size=3) / 1.7 * np.radians(rng.uniform(1, 6))).as_matrix()
                t = np.asarray(gt["cam_t_m2c"]) + rng.normal(size=3) / 1.7 * rng.uniform(1, 8)
                lines.append(f"{int(scene.name)},{im_id},{gt['obj_id']},{rng.uniform(0.1, 1):.6f},"
                             f"{' '.join(repr(float(v)) for v in (turn @ R).reshape(-1))},{' '.join(repr(float(v)) for v in t)},-1")
    path.write_text("\n".join(lines) + "\n")


# --- the independent side: BOP files, brute force, the published formulas ---------------------

def ply_points(path: Path) -> np.ndarray:
    v = PlyData.read(str(path))["vertex"]
    return np.column_stack([v["x"], v["y"], v["z"]]).astype(np.float64)


def nearest_mean(source: np.ndarray, target: np.ndarray) -> float:
    """Mean over ``source`` of the distance to the nearest point of ``target`` (exact; scipy's
    k-d tree, since brute force over every pair of these meshes takes an hour on 2 cores; the
    tests check ADD-S against brute force on smaller meshes)."""
    return float(cKDTree(target).query(source)[0].mean())


def errors_of(R_e, t_e, R_g, t_g, points) -> dict:
    est, gt = points @ R_e.T + t_e, points @ R_g.T + t_g
    return {"add": float(np.linalg.norm(est - gt, axis=1).mean()), "adds": nearest_mean(gt, est)}  # mm


def match(errors: list, scores: list) -> list:
    order = sorted(range(len(scores)), key=lambda i: scores[i], reverse=True)[: len(errors[0])]
    matched = [-1] * len(errors[0])
    for e in order:
        best, low = -1, math.inf
        for g in range(len(errors[0])):
            if matched[g] < 0 and errors[e][g] < low:
                best, low = g, errors[e][g]
        matched[best] = e
    return matched


def vocap(errors, limit=0.1) -> float:
    d = sorted(math.inf if e > limit else e for e in errors)
    n = len(d)
    kept = [(e, (i + 1) / n) for i, e in enumerate(d) if e != math.inf]
    if not kept:
        return 0.0
    rec, pre = [0.0] + [e for e, _ in kept] + [limit], [0.0] + [a for _, a in kept] + [kept[-1][1]]
    return 100.0 * sum((rec[i] - rec[i - 1]) * pre[i] for i in range(1, len(rec)) if rec[i] != rec[i - 1]) / limit


def reference_table(bop: Path, csv_path: Path) -> dict:
    info = json.loads((bop / "models" / "models_info.json").read_text())
    points = {int(o): ply_points(bop / "models" / f"obj_{int(o):06d}.ply") for o in info}
    symmetric = {int(o): bool(v.get("kpgen_symmetric") or v.get("symmetries_discrete")
                              or v.get("symmetries_continuous")) for o, v in info.items()}
    estimates = {}
    for line in csv_path.read_text().splitlines()[1:]:
        s, i, o, score, R, t, _ = line.split(",")
        estimates.setdefault((int(s), int(i), int(o)), []).append(
            (float(score), np.array(R.split(), float).reshape(3, 3), np.array(t.split(), float)))
    found = {}  # obj_id -> {"add": [m], "adds": [m]}
    for scene in sorted((bop / "test").iterdir()):
        for im_id, gts in json.loads((scene / "scene_gt.json").read_text()).items():
            for obj in sorted({g["obj_id"] for g in gts}):
                mine = [g for g in gts if g["obj_id"] == obj]
                ests = estimates.get((int(scene.name), int(im_id), obj), [])
                table = [[errors_of(R, t, np.reshape(g["cam_R_m2c"], (3, 3)), np.asarray(g["cam_t_m2c"], float),
                                    points[obj]) for g in mine] for _, R, t in ests]
                for kind in ("add", "adds"):
                    pairs = match([[e[kind] for e in row] for row in table], [s for s, _, _ in ests]) if ests \
                        else [-1] * len(mine)
                    found.setdefault(obj, {"add": [], "adds": []})[kind] += [
                        table[e][g][kind] / 1000.0 if e >= 0 else math.inf for g, e in enumerate(pairs)]
    rows = {}
    for obj, e in found.items():
        add_s = e["adds"] if symmetric[obj] else e["add"]
        limit = 0.1 * info[str(obj)]["diameter"] / 1000.0
        rows[obj] = {"adds_auc": vocap(e["adds"]), "add_s_auc": vocap(add_s), "add_auc": vocap(e["add"]),
                     "adds_auc_exact": 100 * float(np.mean([max(0.0, 1 - x / 0.1) for x in e["adds"]])),
                     "adds_2cm": 100 * float(np.mean([x < 0.02 for x in e["adds"]])),
                     "add_01d": 100 * float(np.mean([x < limit for x in add_s])), "n": len(e["add"])}
    pooled = {k: [x for e in found.values() for x in e[k]] for k in ("add", "adds")}
    rows["ALL"] = {"adds_auc": vocap(pooled["adds"]), "add_auc": vocap(pooled["add"]),
                   "adds_2cm": 100 * float(np.mean([x < 0.02 for x in pooled["adds"]]))}
    return rows


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", type=int, default=16)
    parser.add_argument("--keep", type=Path)
    args = parser.parse_args()
    root = args.keep or Path(tempfile.mkdtemp(prefix="kpgen-metrics-"))
    root.mkdir(parents=True, exist_ok=True)
    library = root / "objects.toml"
    library.write_text("\n".join(f'[[object]]\nid = {i}\nname = "{n}"\nmesh = "{LMO_MODELS / f"obj_{i:06d}.ply"}"\n'
                                 for i, n in OBJECTS))
    (root / "scenes.toml").write_text("objects_per_scene = [4, 6]\nrepeats = true\n")
    kpgen("scenes", "generate", "--objects", library, "--out", root / "scenes", "--num-scenes", args.scenes,
          "--seed", 5, "--config", root / "scenes.toml")
    kpgen("shards", "export-bop", root / "scenes", root / "bop")
    noisy_csv(root / "bop", root / "poses.csv")
    kpgen("eval", "--poses", root / "poses.csv", "--data", root / "scenes", "--out", root / "eval")
    ours = json.loads((root / "eval" / "table.json").read_text())
    names = {i: n for i, n in OBJECTS}
    reference = reference_table(root / "bop", root / "poses.csv")
    largest, print_rows = {}, []
    for obj, ref in reference.items():
        row = ours["all"] if obj == "ALL" else ours["objects"][names[obj]]
        for key, value in ref.items():
            if key == "n":
                assert row["n"] == value, (obj, row["n"], value)
                continue
            largest[key] = max(largest.get(key, 0.0), abs(row[key] - value))
        print_rows.append((names.get(obj, obj), row["n"], row["adds_auc"], ref["adds_auc"]))
    print(f"{'object':<8} {'n':>4} {'kpgen ADD-S AUC':>16} {'reference':>10}")
    for name, n, a, b in print_rows:
        print(f"{name:<8} {n:>4} {a:>16.4f} {b:>10.4f}")
    print("largest |kpgen - reference| per figure: " + ", ".join(f"{k} {v:.2g}" for k, v in largest.items()))
    print(json.dumps({"benchmark": "metrics_reference", "scenes": args.scenes,
                      "instances": ours["instances"], "largest_difference": largest}))


if __name__ == "__main__":
    main()
