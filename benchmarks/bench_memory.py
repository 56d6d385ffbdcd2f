"""Does memory stay flat over long runs? One `scenes generate` job and one training run.

1. ``--scenes`` scenes (default 5,000) in one `scenes generate` job with one worker (so
   everything runs in this process), photographic defaults, the five shared meshes of
   bench_scenes.py, 640x480. After each finished scene: this process's resident memory
   (current and peak, /proc/self/status), its open file descriptors (/proc/self/fd) and the
   GL contexts alive (pyrender ``OffscreenRenderer`` objects).
2. ``--steps`` training steps (default 2,000) of the tiny network on 160x128 scenes of the LM-O
   ape and duck (as bench_train_tiny.py), with its DataLoader workers: every half second the
   resident memory of the trainer's whole process tree and its open descriptors, placed on
   the step count by the step times in metrics.jsonl.

For each: the peak resident memory at 10 % and at 100 % of the run and their ratio (the goal:
within 10 %, i.e. ratio <= 1.10), and the descriptors and contexts at the same points.

    python benchmarks/bench_memory.py [--scenes 5000] [--steps 2000] [--skip-training] [--skip-generate]
"""

import argparse
import gc
import json
import os
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
GOAL = 1.10  # peak at the end over peak at 10 %


def status_kb(pid="self") -> dict:
    """{"VmRSS": kB, "VmHWM": kB} of a process (/proc/PID/status)."""
    fields = {}
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        key, _, value = line.partition(":")
        if key in ("VmRSS", "VmHWM"):
            fields[key] = int(value.split()[0])
    return fields


def descendants(pid: int) -> list:
    """``pid`` and every process below it (from /proc/*/stat parent ids)."""
    children = {}
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                parent = int((entry / "stat").read_text().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                continue
            children.setdefault(parent, []).append(int(entry.name))
    found, todo = [], [pid]
    while todo:
        current = todo.pop()
        found.append(current)
        todo += children.get(current, [])
    return found


def tree_rss_mb(pid: int) -> float:
    total = 0
    for member in descendants(pid):
        try:
            total += status_kb(member).get("VmRSS", 0)
        except OSError:
            pass
    return total / 1024


def open_fds(pid="self") -> int:
    return len(os.listdir(f"/proc/{pid}/fd"))


def gl_contexts() -> int:
    """pyrender offscreen renderers alive in this process (one GL context each)."""
    import pyrender

    return sum(isinstance(o, pyrender.OffscreenRenderer) for o in gc.get_objects())


def at_fraction(samples: list, fraction: float, key: str):
    """The largest ``key`` among ``samples`` (dicts with "progress" in [0, 1]) up to ``fraction``."""
    return max(s[key] for s in samples if s["progress"] <= fraction + 1e-9)


def summary(samples: list, keys: tuple) -> dict:
    figures = {f"{key}_at_10pct": at_fraction(samples, 0.1, key) for key in keys}
    figures.update({f"{key}_at_100pct": at_fraction(samples, 1.0, key) for key in keys})
    return figures


def generate_run(scenes: int) -> dict:
    from bench_scenes import CONFIG, write_library

    from kpgen.datasets.synth.generate import Job, generate
    from kpgen.datasets.synth.settings import settings_from_dict

    samples = []
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "ds"
        out.mkdir()
        job = Job(library=write_library(Path(tmp)), out=out, num_scenes=scenes, settings=settings_from_dict(CONFIG),
                  shard_size=500, workers=1)

        def record(_):
            done = len(samples) + 1
            memory = status_kb()
            samples.append({"progress": done / scenes, "rss_mb": memory["VmRSS"] / 1024,
                            "peak_rss_mb": memory["VmHWM"] / 1024, "fds": open_fds(),
                            "gl_contexts": gl_contexts() if done % max(1, scenes // 20) == 0 or done == scenes else None})
            if done % 500 == 0:
                print(f"  {done} scenes: rss {samples[-1]['rss_mb']:.0f} MB, fds {samples[-1]['fds']}", flush=True)

        start = time.perf_counter()
        generate(job, progress=record)
        seconds = time.perf_counter() - start
    contexts = [s for s in samples if s["gl_contexts"] is not None]
    figures = summary(samples, ("peak_rss_mb", "fds"))
    figures.update(summary(contexts, ("gl_contexts",)))
    figures["ratio"] = figures["peak_rss_mb_at_100pct"] / figures["peak_rss_mb_at_10pct"]
    figures.update(scenes=scenes, seconds=round(seconds, 1))
    return figures


def training_run(steps: int) -> dict:
    from bench_train_tiny import make_data

    from kpgen.model.train.trainer import TrainConfig, train

    samples, stop = [], threading.Event()

    def sample():
        pid = os.getpid()
        while not stop.is_set():
            samples.append({"time": time.time(), "rss_mb": tree_rss_mb(pid), "fds": open_fds()})
            stop.wait(0.5)

    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        folders = make_data(root, 200, 8, 2)
        config = TrainConfig(preset="tiny", n_points=2048, batch_size=8, workers=2, max_steps=steps,
                             checkpoint_every=max(10, steps // 5), validate_every=max(10, steps // 5))
        thread = threading.Thread(target=sample, daemon=True)
        thread.start()
        start = time.perf_counter()
        train([folders["train"]], folders["val"], root / "run", config, progress=False)
        seconds = time.perf_counter() - start
        stop.set()
        thread.join()
        times = [json.loads(line)["time"] for line in (root / "run" / "metrics.jsonl").read_text().splitlines()
                 if json.loads(line)["split"] == "train"]
    for s in samples:  # the share of the steps done when the sample was taken
        s["progress"] = sum(t <= s["time"] for t in times) / len(times)
    figures = summary(samples, ("rss_mb", "fds"))
    figures["ratio"] = figures["rss_mb_at_100pct"] / figures["rss_mb_at_10pct"]
    figures.update(steps=steps, seconds=round(seconds, 1))
    return figures


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", type=int, default=5000)
    parser.add_argument("--steps", type=int, default=2000)
    parser.add_argument("--skip-training", action="store_true")
    parser.add_argument("--skip-generate", action="store_true")
    args = parser.parse_args()
    figures = {"benchmark": "memory", "goal_ratio": GOAL}
    if not args.skip_generate:
        print(f"scenes generate, {args.scenes} scenes, 1 worker:")
        figures["generate"] = g = generate_run(args.scenes)
        print(f"  peak RSS {g['peak_rss_mb_at_10pct']:.0f} MB at 10 %, {g['peak_rss_mb_at_100pct']:.0f} MB at 100 % "
              f"(ratio {g['ratio']:.3f}, goal <= {GOAL}); fds {g['fds_at_10pct']} -> {g['fds_at_100pct']}; "
              f"GL contexts {g['gl_contexts_at_10pct']} -> {g['gl_contexts_at_100pct']}")
    if not args.skip_training:
        print(f"training, {args.steps} steps of the tiny network:")
        figures["training"] = t = training_run(args.steps)
        print(f"  RSS of the process tree {t['rss_mb_at_10pct']:.0f} MB up to 10 %, {t['rss_mb_at_100pct']:.0f} MB "
              f"up to 100 % (ratio {t['ratio']:.3f}, goal <= {GOAL}); fds {t['fds_at_10pct']} -> {t['fds_at_100pct']}")
    print(json.dumps(figures))


if __name__ == "__main__":
    main()
