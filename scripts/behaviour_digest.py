"""SHA-256 of every output of a fixed run of kpgen's main commands, to show that a refactor
changes no behaviour: run it before and after (same OUT path) and compare the two listings.

    python scripts/behaviour_digest.py OUT > before.txt     # on the old code (--digest-only: no run)
    python scripts/behaviour_digest.py OUT > after.txt      # on the new code
    diff before.txt after.txt

The run: `kpgen examples`, `select` (2 meshes, 16 views), `scenes generate` (6 small scenes),
`shards from-bop` (LM-O frame 3) and `from-ycbv` (the five ycbv_mini frames) when the test
assets are beside the repository, `export-bop`, `train` (2 steps of the tiny network) and
`eval` (checkpoint and CSV). Run times are no output: the fields that hold them (``time``,
``seconds``, ``elapsed``, ...) in JSON, JSON-lines and CSV files are blanked before hashing,
and checkpoints are hashed by their tensors and settings. Uses the Python that runs it, so a
PYTHONPATH that points at another checkout runs that checkout's code.
"""

import csv
import hashlib
import io
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

ASSETS = Path(__file__).resolve().parents[2] / "shared" / "assets"
TIMING = {"time", "seconds", "elapsed", "elapsed_s", "wall_s", "step_s", "data_s", "duration_s", "created",
          "timings", "stage_seconds", "ms", "started", "finished"}
SCENES = """intrinsics = [266.7, 266.9, 79.5, 63.5, 160, 128]
objects_per_scene = [2, 3]
camera_distance = [0.5, 0.8]
distractors = [0, 1]
"""
TRAIN = """preset = "tiny"
max_steps = 2
batch_size = 2
workers = 0
augment = false
"""


def kpgen(*args):
    result = subprocess.run([sys.executable, "-m", "kpgen.cli.main", *map(str, args)], capture_output=True,
                            text=True)
    if result.returncode != 0:
        raise SystemExit(f"kpgen {' '.join(map(str, args))} failed:\n{result.stderr}")


def run(out: Path):
    if out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True)
    (out / "scenes.toml").write_text(SCENES)
    (out / "train.toml").write_text(TRAIN)
    kpgen("examples", out / "examples")
    kpgen("select", "--mesh-dir", out / "examples", "-n", 8, "--views", 16, "--holdout-views", 4, "--image-size",
          240, "--out", out / "examples")
    kpgen("scenes", "generate", "--objects", out / "examples", "--out", out / "scenes", "--num-scenes", 6,
          "--shard-size", 3, "--seed", 5, "--config", out / "scenes.toml")
    kpgen("shards", "export-bop", out / "scenes", out / "bop")
    if ASSETS.is_dir():
        kpgen("shards", "from-bop", ASSETS / "bop_lmo_mini", "--split", "test", "--out", out / "lmo")
        kpgen("shards", "from-ycbv", ASSETS / "ycbv_mini", "--out", out / "ycbv")
    kpgen("train", "--data", out / "scenes", "--val", out / "scenes", "--out", out / "run", "--config",
          out / "train.toml")
    kpgen("eval", "--checkpoint", out / "run" / "last.pt", "--data", out / "scenes", "--out", out / "eval")
    kpgen("eval", "--poses", out / "eval" / "results.csv", "--data", out / "scenes", "--out", out / "eval_csv")


def blank(value):
    if isinstance(value, dict):
        return {k: None if str(k) in TIMING or str(k).endswith(("_s", "_ms", "_seconds")) else blank(v)
                for k, v in value.items()}
    if isinstance(value, list):
        return [blank(v) for v in value]
    return value


def content(path: Path) -> bytes:
    """The bytes hashed for ``path``: run times blanked, checkpoints by their contents."""
    data = path.read_bytes()
    if path.suffix == ".json":
        return json.dumps(blank(json.loads(data)), sort_keys=True).encode()
    if path.suffix == ".jsonl":
        return b"\n".join(json.dumps(blank(json.loads(line)), sort_keys=True).encode()
                          for line in data.splitlines() if line.strip())
    if path.suffix == ".csv":
        rows = list(csv.reader(io.StringIO(data.decode())))
        drop = [i for i, name in enumerate(rows[0]) if name in TIMING] if rows else []
        return "\n".join(",".join(v for i, v in enumerate(r) if i not in drop) for r in rows).encode()
    if path.suffix == ".pt":
        import torch

        ck = torch.load(path, map_location="cpu", weights_only=False)
        digest = hashlib.sha256()
        for key in sorted(ck["model"]):
            digest.update(key.encode() + ck["model"][key].numpy().tobytes())
        rest = {k: v for k, v in ck.items() if k not in ("model", "optimizer", "scheduler", "scaler", "rng")}
        return digest.digest() + json.dumps(blank(rest), sort_keys=True, default=str).encode()
    return data


def main():
    out = Path(sys.argv[1]).resolve()
    if "--digest-only" not in sys.argv:
        run(out)
    for path in sorted(p for p in out.rglob("*") if p.is_file()):
        if path.suffix in (".log", ".tmp") or "tensorboard" in path.parts:
            continue
        print(hashlib.sha256(content(path)).hexdigest(), path.relative_to(out))


if __name__ == "__main__":
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    main()
