"""Time the FFB6D forward pass (kpgen.model.net.ffb6d) and measure its peak memory.

Configurations: the full YCB network (480x640 image, 12288 points, batch 1) and the tiny preset
(its own 64x80 image, 1024 points), each on the CPU and, when available, on CUDA. Every
(configuration, device) runs in its own subprocess so that its memory figures are its own:

- time: median of ``--runs`` forward passes (eval mode, ``torch.inference_mode``) after one
  warm-up, with the inputs built beforehand (``random_inputs``: brute-force KNN, not timed);
- baseline in the same process: the RGB branch alone (``FFB6D.rgb_branch``: ResNet34 + PSP,
  no points, no fusion) on the same image, timed interleaved with the full forward so both
  see the same machine load; ``ratio`` = full forward / RGB branch;
- peak memory of one forward (the warm-up), the full network first in its fresh process:
  CUDA ``torch.cuda.max_memory_allocated`` above what was allocated before; CPU ``VmHWM`` of
  /proc/self/status after minus ``VmRSS`` before, the high-water mark reset through
  /proc/self/clear_refs ("5") just before (``hwm_reset`` says whether the kernel allowed it;
  tracemalloc / ru_maxrss do not see torch's allocations correctly). The RGB branch's figure is
  measured second in the same process and can be understated by memory the allocator kept.

CPU timings on a shared machine vary with its load; the minimum is reported next to the
median. Prints a table, then ONE JSON line with all figures.

    python benchmarks/bench_forward.py [--runs 3] [--tiny-runs 20] [--no-full] [--no-cuda]
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))  # random_inputs, the tests' reference


def _status_kib(field: str) -> int:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(field + ":"):
                return int(line.split()[1])
    return -1


def _reset_hwm() -> bool:
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
        return True
    except OSError:
        return False


def _peak(fn, device: str) -> tuple[float, bool]:
    """Peak memory (MiB) of one call of ``fn`` above the memory in use before it."""
    if device == "cuda":
        torch.cuda.synchronize()
        torch.cuda.reset_peak_memory_stats()
        base = torch.cuda.memory_allocated()
        fn()
        torch.cuda.synchronize()
        return (torch.cuda.max_memory_allocated() - base) / 2**20, True
    reset = _reset_hwm()
    base = _status_kib("VmRSS")
    fn()
    return (_status_kib("VmHWM") - base) / 1024, reset


def _measure(fns: dict, runs: int, device: str) -> dict:
    """Per callable: peak memory of its first call (also the warm-up), in the order given, then
    the median of ``runs`` timed calls, interleaved so that both see the same machine load."""
    sync = torch.cuda.synchronize if device == "cuda" else (lambda: None)
    out = {}
    with torch.inference_mode():
        for name, fn in fns.items():
            peak, reset = _peak(fn, device)
            out[name] = dict(peak_mib=round(peak, 1), hwm_reset=reset, times=[])
        for _ in range(runs):
            for name, fn in fns.items():
                t0 = time.perf_counter()
                fn()
                sync()
                out[name]["times"].append(time.perf_counter() - t0)
    for v in out.values():
        times = v.pop("times")
        v["ms"] = 1000 * statistics.median(times)
        v["min_ms"] = 1000 * min(times)
    return out


def worker(name: str, device: str, runs: int) -> dict:
    from kpgen.model.net.config import FFB6DConfig
    from kpgen.model.net.ffb6d import FFB6D
    from random_inputs import random_inputs

    cfg = FFB6DConfig.ycb() if name == "full" else FFB6DConfig.tiny()
    h, w = cfg.image_size
    t0 = time.perf_counter()
    inputs = random_inputs(cfg, 1, h, w, cfg.n_points, generator=0)
    t_inputs = time.perf_counter() - t0
    torch.manual_seed(0)
    model = FFB6D(cfg).eval().to(device)
    inputs = inputs.to(device)
    rgb = inputs.rgb
    m = _measure({"full": lambda: model(inputs), "rgb": lambda: model.rgb_branch(rgb)},
                 runs, device)
    full, base = m["full"], m["rgb"]
    return dict(config=name, device=device, image=f"{h}x{w}", points=cfg.n_points,
                threads=torch.get_num_threads(), inputs_s=round(t_inputs, 2),
                forward_ms=round(full["ms"], 2), rgb_branch_ms=round(base["ms"], 2),
                forward_min_ms=round(full["min_ms"], 2), rgb_branch_min_ms=round(base["min_ms"], 2),
                ratio=round(full["ms"] / base["ms"], 3), peak_mib=full["peak_mib"],
                rgb_branch_peak_mib=base["peak_mib"], runs=runs,
                hwm_reset=full["hwm_reset"] and base["hwm_reset"],
                device_name=(torch.cuda.get_device_name() if device == "cuda" else "cpu"))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=3, help="timed runs of the full config")
    ap.add_argument("--tiny-runs", type=int, default=20, help="timed runs of the tiny config")
    ap.add_argument("--no-full", action="store_true", help="skip the full configuration")
    ap.add_argument("--no-cuda", action="store_true", help="CPU only")
    ap.add_argument("--worker", nargs=3, metavar=("CONFIG", "DEVICE", "RUNS"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.worker:
        name, device, runs = args.worker
        print(json.dumps(worker(name, device, int(runs))))
        return

    devices = ["cpu"] + (["cuda"] if torch.cuda.is_available() and not args.no_cuda else [])
    jobs = [("tiny", args.tiny_runs)] + ([] if args.no_full else [("full", args.runs)])
    results = []
    for device in devices:
        for name, runs in jobs:
            proc = subprocess.run([sys.executable, __file__, "--worker", name, device, str(runs)],
                                  capture_output=True, text=True)
            if proc.returncode != 0:
                print(f"{name}/{device} failed:\n{proc.stderr[-2000:]}", file=sys.stderr)
                results.append(dict(config=name, device=device, error=proc.stderr[-500:]))
                continue
            results.append(json.loads(proc.stdout.strip().splitlines()[-1]))
    print(f"{'config':<6} {'device':<6} {'image':<8} {'points':>6} {'forward ms':>11} "
          f"{'rgb-only ms':>12} {'ratio':>6} {'min ms':>9} {'peak MiB':>9} {'rgb-only MiB':>13}")
    for r in results:
        if "error" in r:
            print(f"{r['config']:<6} {r['device']:<6} failed")
            continue
        print(f"{r['config']:<6} {r['device']:<6} {r['image']:<8} {r['points']:>6} "
              f"{r['forward_ms']:>11.1f} {r['rgb_branch_ms']:>12.1f} {r['ratio']:>6.2f} "
              f"{r['forward_min_ms']:>9.1f} "
              f"{r['peak_mib']:>9.1f} {r['rgb_branch_peak_mib']:>13.1f}")
    print(json.dumps(dict(benchmark="ffb6d_forward", torch=torch.__version__, results=results)))


if __name__ == "__main__":
    main()
