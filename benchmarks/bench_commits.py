"""Benchmark of `kpgen scenes generate` across commits: the whole command's rate at each
commit, same run, for hunting a regression.

Each commit is checked out into a temporary git worktree and run from there (a folder that
maps the ``kpgen`` package onto the worktree's ``kpgen``, ``render``, ``datasets``, ``model``
and ``cli``, as pyproject.toml does; this checkout's environment provides the dependencies).
Each run is the real command, ``kpgen scenes generate --workers W``, on bench_scenes.py's
five shared meshes and scenes (5 objects and 0-3 distractors per scene), with
the keypoints selected beforehand (untimed). It is timed whole, start-up included, for
``--short`` and ``--long`` scenes: the long job's extra scenes over its extra seconds are
the steady rate of a long job, whatever a process does once (start-up, first-use pools);
the short job's scenes over its seconds are what a short benchmark sees. Commits are
measured in turn within each repeat, so that all see the same load; the medians are
reported, and each commit's rates over the first commit's.

Pictures: commits that know the photographic settings (issue 21) run with all of them off
(plain), so that every commit renders the same kind of picture; ``--photographic`` keeps
their defaults instead.

    python benchmarks/bench_commits.py [COMMIT ...] [--workers 2] [--short 40] [--long 160] [--repeats 2]

Default commits: 3bee532 (2026-12-14, when the README said 8.9 scenes/s with 2 workers),
e7d1e96 (the end of 2026-12-16, 4.95 scenes/s) and HEAD.
"""

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from bench_scenes import CONFIG, MESHES, PLAIN_CONFIG, write_library

from kpgen.io import toml_value

ROOT = Path(__file__).resolve().parents[1]
PACKAGE_PARTS = ("render", "datasets", "model", "cli")  # pyproject.toml's package-dir, besides kpgen/
RUN_CLI = ("import sys; import kpgen; from kpgen.cli.main import main; "
           "assert kpgen.__file__.startswith(sys.argv.pop(1)), kpgen.__file__; sys.argv[0] = 'kpgen'; main()")


def git(*args) -> str:
    return subprocess.run(["git", "-C", str(ROOT), *args], check=True, capture_output=True, text=True).stdout.strip()


class Checkout:
    """Commit ``commit`` in a worktree under ``folder``, importable as ``kpgen``."""

    def __init__(self, commit: str, folder: Path, photographic: bool, library: Path):
        self.commit = git("rev-parse", "--short", commit)
        self.tree = folder / f"tree_{self.commit}"
        self.package = folder / f"package_{self.commit}"
        git("worktree", "add", "--detach", str(self.tree), self.commit)
        (self.package / "kpgen").mkdir(parents=True)
        for path in (self.tree / "kpgen").iterdir():
            (self.package / "kpgen" / path.name).symlink_to(path)
        for part in PACKAGE_PARTS:
            (self.package / "kpgen" / part).symlink_to(self.tree / part)
        knows_plain = subprocess.run(["git", "-C", str(ROOT), "grep", "-q", "colour_camera", self.commit, "--",
                                      "datasets"]).returncode == 0
        self.config = folder / f"scenes_{self.commit}.toml"
        scenes = PLAIN_CONFIG if knows_plain and not photographic else CONFIG
        self.config.write_text("".join(f"{key} = {toml_value(value)}\n" for key, value in scenes.items()))
        self.pictures = ("plain" if knows_plain and not photographic else "photographic" if knows_plain
                         else "before issue 21")
        self.library = library
        self.keypoints = folder / f"first_{self.commit}" / "keypoints"
        self._run(self.keypoints.parent, 1, 1)  # selects the keypoints, untimed

    def generate(self, out: Path, scenes: int, workers: int) -> float:
        """Seconds of one whole `kpgen scenes generate` of ``scenes`` into ``out`` (then removed),
        with the keypoints selected before."""
        shutil.copytree(self.keypoints, out / "keypoints")
        seconds = self._run(out, scenes, workers)
        shutil.rmtree(out)
        return seconds

    def _run(self, out: Path, scenes: int, workers: int) -> float:
        command = [sys.executable, "-c", RUN_CLI, str(self.package), "scenes", "generate",
                   "--objects", str(self.library), "--config", str(self.config), "--out", str(out),
                   "--num-scenes", str(scenes), "--workers", str(workers), "--shard-size", str(scenes)]
        environment = dict(os.environ, PYTHONPATH=str(self.package))
        start = time.perf_counter()
        run = subprocess.run(command, cwd=self.package, env=environment, capture_output=True, text=True)
        seconds = time.perf_counter() - start
        if run.returncode:
            raise SystemExit(f"{self.commit}: scenes generate failed:\n{run.stderr[-2000:]}")
        return seconds

    def remove(self):
        git("worktree", "remove", "--force", str(self.tree))


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("commits", nargs="*", default=["3bee532", "e7d1e96", "HEAD"])
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--short", type=int, default=40)
    parser.add_argument("--long", type=int, default=160)
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--photographic", action="store_true", help="keep the photographic defaults where known")
    args = parser.parse_args()
    missing = [str(path) for _, path in MESHES if not path.exists()]
    if missing:
        raise SystemExit(f"shared meshes missing: {', '.join(missing)}")
    if args.long <= args.short:
        raise SystemExit("--long must be more scenes than --short")
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        library = write_library(folder)
        checkouts = []
        try:
            for commit in args.commits:
                checkouts.append(Checkout(commit, folder, args.photographic, library))
            seconds = {c.commit: {"short": [], "long": []} for c in checkouts}
            for repeat in range(args.repeats):
                for checkout in checkouts:
                    for kind in ("short", "long"):
                        count = getattr(args, kind)
                        seconds[checkout.commit][kind].append(
                            checkout.generate(folder / f"run_{checkout.commit}_{kind}_{repeat}", count, args.workers))
        finally:
            for checkout in checkouts:
                checkout.remove()
    rows = []
    for checkout in checkouts:
        short = statistics.median(seconds[checkout.commit]["short"])
        long = statistics.median(seconds[checkout.commit]["long"])
        rows.append({"commit": checkout.commit, "pictures": checkout.pictures,
                     "date": git("show", "-s", "--format=%ad", "--date=short", checkout.commit),
                     "short_job_s": round(short, 2), "long_job_s": round(long, 2),
                     "short_job_scenes_per_s": round(args.short / short, 2),
                     "steady_scenes_per_s": round((args.long - args.short) / (long - short), 2)})
    first = rows[0]
    print(f"kpgen scenes generate --workers {args.workers}, whole command, {args.short} and {args.long} scenes, "
          f"median of {args.repeats} runs each (commits in turn)")
    for row in rows:
        row["steady_over_first"] = round(row["steady_scenes_per_s"] / first["steady_scenes_per_s"], 3)
        row["short_over_first"] = round(row["short_job_scenes_per_s"] / first["short_job_scenes_per_s"], 3)
        print(f"  {row['commit']} ({row['date']}, {row['pictures']}): steady {row['steady_scenes_per_s']} scenes/s "
              f"({row['steady_over_first']:.2f}x of {first['commit']}), {args.short}-scene job "
              f"{row['short_job_scenes_per_s']} scenes/s ({row['short_over_first']:.2f}x)")
    print(json.dumps({"benchmark": "commits", "workers": args.workers, "short": args.short, "long": args.long,
                      "repeats": args.repeats, "rows": rows}))


if __name__ == "__main__":
    main()
