"""`kpgen train`, `eval` and `predict` under faults and bad input: real subprocesses, real files.

Every case checks the same rule: a non-zero exit, exactly one `kpgen: error:` or
`kpgen: interrupted:` line that names the file and the problem, no traceback anywhere, and
nothing half-written (no *.tmp left, previous outputs as they were).
"""

import hashlib
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import cv2
import h5py
import numpy as np
import pytest
import torch

from kpgen.datasets.store.shards import Dataset, ShardReader, UnreadableSample, sha256_file
from kpgen.errors import InputError
from kpgen.model.eval import bop_csv
from kpgen.model.eval.evaluate import frame_ids
from kpgen.model.train.checkpoint import load_checkpoint
from kpgen.model.train.trainer import train
from disks import SmallDisk, fill
from meshes import example_library, scene_dataset
from test_train import TINY_CAMERA, digest, quick

TIMEOUT = 300
# One torch thread in every kpgen process and in this one (which trains runs to compare with
# theirs): on two cores, two-thread processes side by side spin more than they compute.
ONE_THREAD = dict(os.environ, OMP_NUM_THREADS="1")


@pytest.fixture(scope="module", autouse=True)
def one_torch_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def data(tmp_path_factory, renderer):
    """8 scenes of the two built-in examples at 80x64 pixels, in two shards of 4."""
    root = tmp_path_factory.mktemp("faults")
    library = example_library(root / "library", renderer)
    settings = {"intrinsics": TINY_CAMERA, "objects_per_scene": [2, 3], "camera_distance": [0.5, 0.9]}
    return scene_dataset(root / "data", library, 8, 1, **settings)


@pytest.fixture(scope="module")
def long_data(data, tmp_path_factory):
    """``data`` 32 times over (shards copied under new names): 256 frames, for an evaluation
    that lasts long enough to be stopped midway on a fast machine too."""
    folder = tmp_path_factory.mktemp("long")
    manifest = json.loads((data / "manifest.json").read_text())
    shards = []
    for k in range(32 * len(manifest["shards"])):
        entry = manifest["shards"][k % len(manifest["shards"])]
        shutil.copy(data / entry["file"], folder / f"shard-{k:05d}.h5")
        shards.append(dict(entry, file=f"shard-{k:05d}.h5"))
    (folder / "manifest.json").write_text(json.dumps(dict(manifest, shards=shards)))
    return folder


@pytest.fixture(scope="module")
def checkpoint(data, tmp_path_factory):
    """last.pt of a one-step run of the tiny network."""
    run = tmp_path_factory.mktemp("checkpoint")
    train([data], data, run, quick(max_steps=1, batch_size=1), progress=False)
    return run / "last.pt"


# -- helpers ----------------------------------------------------------------------------------


def command(*args) -> list:
    return [sys.executable, "-m", "kpgen.cli.main", *map(str, args)]


def kpgen(*args) -> subprocess.CompletedProcess:
    return subprocess.run(command(*args), capture_output=True, text=True, timeout=TIMEOUT, env=ONE_THREAD)


def kpgen_pairs(cases: list) -> list:
    """The results of ``cases`` (lists of arguments), two at a time."""
    with ThreadPoolExecutor(max_workers=2) as pool:
        return list(pool.map(lambda args: kpgen(*args), cases))




def _default_sigint():
    signal.signal(signal.SIGINT, signal.SIG_DFL)  # a background shell may have left it ignored


class Job:
    """A kpgen subprocess whose stderr is collected as it comes (for progress bars)."""

    def __init__(self, *args):
        self.proc = subprocess.Popen(command(*args), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                     env=ONE_THREAD, preexec_fn=_default_sigint)
        self._err = []
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self):
        for chunk in iter(lambda: self.proc.stderr.read1(4096), b""):
            self._err.append(chunk)

    def stderr(self) -> str:
        return b"".join(self._err).decode(errors="replace")

    def wait_for(self, ready, what: str):
        deadline = time.monotonic() + TIMEOUT
        while not ready():
            assert self.proc.poll() is None, f"ended before {what}: {self.stderr()[-3000:]}"
            assert time.monotonic() < deadline, f"no {what} after {TIMEOUT} s"
            time.sleep(0.05)

    def stop(self, signum) -> subprocess.CompletedProcess:
        self.proc.send_signal(signum)
        out = self.proc.stdout.read().decode(errors="replace")
        self.proc.wait(timeout=TIMEOUT)
        self._reader.join(timeout=10)
        return subprocess.CompletedProcess(self.proc.args, self.proc.returncode, out, self.stderr())


def one_line(result, kind: str, *words) -> str:
    """The one `kpgen: KIND:` line of ``result``, checked to hold ``words``; no traceback, and
    no second error or interrupted line."""
    text = result.stdout + result.stderr
    assert "Traceback" not in text, text[-3000:]
    assert result.returncode != 0, text[-3000:]
    lines = [l for l in result.stderr.splitlines() if l.startswith(("kpgen: error:", "kpgen: interrupted:"))]
    assert len(lines) == 1 and lines[0].startswith(f"kpgen: {kind}:"), result.stderr[-3000:]
    for word in words:
        assert str(word) in lines[0], (word, lines[0])
    return lines[0]


def snapshot(folder: Path) -> dict:
    """relative path -> SHA-256 of every file under ``folder``."""
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


def assert_no_tmp(folder: Path):
    left = [p for p in folder.rglob("*") if p.name.endswith(".tmp")]
    assert not left, left


def previous_outputs(folder: Path) -> dict:
    """``folder`` holding the files of an earlier report (made-up contents); its snapshot."""
    folder.mkdir(parents=True, exist_ok=True)
    for name in ("table.json", "table.txt", "poses.json", "results.csv", "accuracy_threshold.png",
                 "poses.json", "overlay.png"):
        (folder / name).write_text(f"an earlier {name}\n")
    return snapshot(folder)


def train_config(path: Path, **changes) -> Path:
    """A TOML file of `test_train.quick` settings with ``changes``."""
    values = quick(**changes).__dict__
    path.write_text("[train]\n" + "".join(f"{k} = {json.dumps(v)}\n" for k, v in values.items()))
    return path


def train_lines(run: Path) -> int:
    path = run / "metrics.jsonl"
    if not path.is_file():
        return 0
    return sum(1 for line in path.read_text().splitlines() if '"split": "train"' in line)


def copy_dataset(source: Path, target: Path) -> Path:
    shutil.copytree(source, target, ignore=shutil.ignore_patterns("*.lock"))
    return target


def rehash(folder: Path):
    """Make the manifest list the shards' present SHA-256 (a damage the checksum cannot see)."""
    manifest = json.loads((folder / "manifest.json").read_text())
    for entry in manifest["shards"]:
        entry["sha256"] = sha256_file(folder / entry["file"])
    (folder / "manifest.json").write_text(json.dumps(manifest))


def flip_bytes(shard: Path, field: str, sample: int):
    """Invert 16 bytes in the middle of the compressed chunk of ``field`` of ``sample``."""
    with h5py.File(shard, "r") as f:
        dataset = f[field]
        info = dataset.id.get_chunk_info_by_coord((sample,) + (0,) * (dataset.ndim - 1))
    with open(shard, "r+b") as handle:
        handle.seek(info.byte_offset + info.size // 2)
        middle = handle.read(16)
        handle.seek(info.byte_offset + info.size // 2)
        handle.write(bytes(b ^ 0xFF for b in middle))


def thin_depth(shard: Path, sample: int, keep: int = 50):
    """Leave only ``keep`` pixels of the filled depth of ``sample``."""
    with h5py.File(shard, "r+") as f:
        depth = f["depth_filled"][sample]
        thin = np.zeros_like(depth)
        valid = np.flatnonzero(depth)[:keep]
        thin.flat[valid] = depth.flat[valid]
        f["depth_filled"][sample] = thin


@pytest.fixture(scope="module")
def damaged(data, tmp_path_factory):
    """Copies of ``data``: "flipped" (the RGB chunk of shard 0 sample 2 damaged), "truncated"
    (shard 1 cut to half), "thin" (shard 0 sample 1 with 50 depth pixels), "all" (all three),
    "other" (the same shards under another object library); the damage checked to be real."""
    root = tmp_path_factory.mktemp("damaged")
    out = {name: copy_dataset(data, root / name) for name in ("flipped", "truncated", "thin", "all", "other")}
    for name in ("flipped", "all"):
        flip_bytes(out[name] / "shard-00000.h5", "rgb", 2)
    for name in ("truncated", "all"):
        shard = out[name] / "shard-00001.h5"
        os.truncate(shard, shard.stat().st_size // 2)
    for name in ("thin", "all"):
        thin_depth(out[name] / "shard-00000.h5", 1)
    for folder in out.values():
        rehash(folder)
    manifest = json.loads((out["other"] / "manifest.json").read_text())
    manifest["objects"][0]["mesh_sha256"] = "0" * 64
    (out["other"] / "manifest.json").write_text(json.dumps(manifest))

    reader = ShardReader(out["flipped"] / "shard-00000.h5")
    with pytest.raises(UnreadableSample, match="sample 2 is unreadable"):
        reader.read(2)
    for i in (0, 1, 3):
        reader.read(i)  # the damage is that one sample's
    with pytest.raises(InputError, match="cannot open shard"):
        ShardReader(out["truncated"] / "shard-00001.h5").read(0)
    return out


# -- 1. SIGINT and SIGTERM during training ---------------------------------------------------


def test_train_saves_last_pt_on_sigint_and_on_sigterm_and_resume_ends_bit_exact(data, tmp_path):
    run = tmp_path / "run"
    config = train_config(tmp_path / "train.toml", max_steps=1000)
    steps = [0]
    for signum, resume in ((signal.SIGINT, []), (signal.SIGTERM, ["--resume"])):
        logged = train_lines(run)
        job = Job("train", "--data", data, "--val", data, "--out", run, "--config", config, *resume)
        job.wait_for(lambda: train_lines(run) > logged, "logged training step")
        result = job.stop(signum)
        assert result.returncode == 128 + signum, result.stderr[-3000:]
        line = one_line(result, "interrupted", run / "last.pt", "--resume")
        step = int(re.search(r"stopped at step (\d+)", line).group(1))
        assert step > steps[-1]
        assert load_checkpoint(run / "last.pt")["step"] == step
        assert_no_tmp(run)
        steps.append(step)
    # the twice-stopped run, resumed, ends where an uninterrupted one does, to the bit
    end = steps[-1] + 1
    resumed = train([data], data, run, quick(max_steps=end), resume=True, progress=False)
    straight = train([data], data, tmp_path / "straight", quick(max_steps=end), progress=False)
    assert resumed["step"] == end
    assert digest(resumed["model"].state_dict()) == digest(straight["model"].state_dict())


# -- 2. SIGINT and SIGTERM during evaluation -------------------------------------------------


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_eval_stops_cleanly_and_leaves_the_previous_report(long_data, checkpoint, tmp_path, signum):
    out = tmp_path / "eval"
    before = previous_outputs(out)
    job = Job("eval", "--checkpoint", checkpoint, "--data", long_data, "--out", out)
    job.wait_for(lambda: re.search(r"(?:^|\r)[1-9]frame \[", job.stderr()), "evaluated frame")
    result = job.stop(signum)
    assert result.returncode == 128 + signum, result.stderr[-3000:]
    one_line(result, "interrupted", out, "nothing was written", "of 256 frames")
    assert snapshot(out) == before
    assert_no_tmp(out)


# -- 3. A full disk while writing checkpoints and reports ------------------------------------


@pytest.fixture
def small_disk(tmp_path):
    """A 4 MiB tmpfs (root only), unmounted afterwards."""
    with SmallDisk(tmp_path / "disk", "4m") as disk:
        yield disk.folder


def bop_rows(folder: Path) -> list:
    dataset = Dataset(folder)
    return [{"scene_id": s, "im_id": i, "obj_id": int(o), "score": 1.0, "R": p[:, :3], "t": p[:, 3], "time": 0.1}
            for index, (s, i) in enumerate(frame_ids(dataset))
            for o, p in zip(dataset[index].obj_id, dataset[index].pose)]


def test_a_full_disk_keeps_the_last_checkpoint_and_report_and_a_rerun_with_space_completes(
        data, small_disk, tmp_path):
    run = small_disk / "run"
    train([data], data, run, quick(max_steps=1), progress=False)  # last.pt and best.pt of step 1
    size = (run / "last.pt").stat().st_size
    eval_out = small_disk / "eval"
    csv = bop_csv.write_bop_csv(tmp_path / "poses.csv", bop_rows(data))
    earlier_report = previous_outputs(eval_out)
    fillers = [fill(small_disk, leave=size // 3)]  # room for a line of metrics, not for a checkpoint
    before = snapshot(run)
    config = train_config(tmp_path / "train.toml", max_steps=2)

    result = kpgen("train", "--data", data, "--val", data, "--out", run, "--config", config, "--resume")
    line = one_line(result, "error", "cannot write checkpoint", "No space left on device",
                    "the file there before is unchanged")
    assert re.search(r"/(last|best)\.pt: ", line)
    assert {k: v for k, v in snapshot(run).items() if k != "metrics.jsonl"} == \
        {k: v for k, v in before.items() if k != "metrics.jsonl"}
    assert load_checkpoint(run / "last.pt")["step"] == 1
    assert_no_tmp(run)

    fillers.append(fill(small_disk, leave=0, name="filler2"))
    result = kpgen("eval", "--poses", csv, "--data", data, "--out", eval_out)
    one_line(result, "error", eval_out, "cannot write the evaluation report", "No space left on device")
    assert snapshot(eval_out) == earlier_report
    assert [p.name for p in eval_out.iterdir() if p.name.startswith(".")] == []  # no staging folder left

    for filler in fillers:
        filler.unlink()
    assert train([data], data, run, quick(max_steps=2), resume=True, progress=False)["step"] == 2
    assert load_checkpoint(run / "last.pt")["step"] == 2
    assert_no_tmp(small_disk)


# -- 4. and 5. Damaged shards and unusable samples, also inside DataLoader workers -------------


def test_train_and_eval_name_the_damaged_shard_and_sample(data, damaged, checkpoint, tmp_path):
    out = tmp_path / "eval"
    before = previous_outputs(out)
    in_a_worker = train_config(tmp_path / "train.toml", max_steps=4, workers=1)
    csv = bop_csv.write_bop_csv(tmp_path / "poses.csv", bop_rows(data))
    cases = [
        (["train", "--data", damaged["flipped"], "--val", data, "--out", tmp_path / "run", "--config", in_a_worker],
         [damaged["flipped"] / "shard-00000.h5", "sample 2 is unreadable"]),
        (["eval", "--checkpoint", checkpoint, "--data", damaged["thin"], "--out", out],
         [damaged["thin"] / "shard-00000.h5", "sample 1", "only 50 pixels with valid depth"]),
        (["eval", "--poses", csv, "--data", damaged["truncated"], "--out", out],
         [damaged["truncated"] / "shard-00001.h5", "sample 0 is unreadable", "cannot open"]),
    ]
    for (args, words), result in zip(cases, kpgen_pairs([args for args, _ in cases])):
        assert result.returncode == 2, (args, result.stderr[-3000:])
        one_line(result, "error", *words)
        assert "DataLoader worker" not in result.stderr
    assert snapshot(out) == before
    assert_no_tmp(tmp_path)


def test_skip_bad_trains_past_damaged_samples_and_names_them(data, damaged, tmp_path):
    config = train_config(tmp_path / "train.toml", max_steps=4)  # one epoch: every sample once
    result = kpgen("train", "--data", damaged["all"], "--val", data, "--out", tmp_path / "run", "--config", config,
                   "--skip-bad")
    assert result.returncode == 0, result.stderr[-3000:]
    assert "Traceback" not in result.stdout + result.stderr
    warnings = [l for l in result.stderr.splitlines() if l.startswith("kpgen: warning:")]
    assert warnings == [f"kpgen: warning: skipped 6 unreadable or unusable samples: "
                        f"{damaged['all'] / 'shard-00000.h5'} samples 1, 2; "
                        f"{damaged['all'] / 'shard-00001.h5'} samples 0, 1, 2, 3"], result.stderr[-3000:]
    assert load_checkpoint(tmp_path / "run" / "last.pt")["step"] == 4


# -- 6. Bad input to predict, eval and train -------------------------------------------------


def test_bad_input_is_one_line_naming_file_and_problem(data, damaged, checkpoint, tmp_path):
    sample = Dataset(data)[0]
    rgb = tmp_path / "rgb.png"
    cv2.imwrite(str(rgb), sample.rgb[..., ::-1])
    depth = tmp_path / "depth.png"
    cv2.imwrite(str(depth), sample.depth)
    images = {"small.png": sample.depth[:32, :40], "depth8.png": (sample.depth // 256).astype(np.uint8),
              "depth_m.tiff": sample.depth.astype(np.float32) / 1000}
    for name, image in images.items():
        assert cv2.imwrite(str(tmp_path / name), image)
    K = ",".join(str(v) for v in TINY_CAMERA[:4])

    ck = load_checkpoint(checkpoint)
    bad_checkpoints = {
        "net.pt": dict(ck, network=dict(ck["network"], psp_channels=ck["network"]["psp_channels"] * 2)),
        "kps.pt": dict(ck, objects=[dict(o, keypoints=o["keypoints"][:-1]) for o in ck["objects"]]),
    }
    for name, content in bad_checkpoints.items():
        torch.save(content, tmp_path / name)

    header = ",".join(bop_csv.BOP_HEADER)
    good_row = "0,0,1,1.0," + " ".join(["1", "0", "0", "0", "1", "0", "0", "0", "1"]) + ",0 0 600,0.1"
    csvs = {"fields.csv": f"{header}\n{good_row}\n0,1,1,1.0\n",
            "number.csv": f"{header}\n{good_row.replace('600', 'six')}\n",
            "object.csv": f"{header}\n{good_row}\n\n{good_row}\n{good_row.replace('0,0,1,', '0,1,99,')}\n"}
    for name, text in csvs.items():
        (tmp_path / name).write_text(text)
    (tmp_path / "binary.csv").write_bytes(b"\x89PNG\r\n\x1a\n\xff\xfe" * 8)


    out = tmp_path / "out"
    predict = ["predict", "--rgb", rgb, "--out", out]
    cases = [
        (predict + ["--checkpoint", checkpoint, "--depth", tmp_path / "small.png", "--K", K],
         [tmp_path / "small.png", "depth is 40x32 but the colour image is 80x64"]),
        (predict + ["--checkpoint", checkpoint, "--depth", tmp_path / "depth8.png", "--K", K],
         [tmp_path / "depth8.png", "uint8", "8 bits cannot hold depth"]),
        (predict + ["--checkpoint", checkpoint, "--depth", tmp_path / "depth_m.tiff", "--K", K],
         [tmp_path / "depth_m.tiff", "float32"]),
        (predict + ["--checkpoint", checkpoint, "--depth", depth, "--K", "133.3,133.4,39.5"],
         ["--K must be fx,fy,cx,cy", "got 3 values"]),
        (predict + ["--checkpoint", tmp_path / "net.pt", "--depth", depth, "--K", K],
         [tmp_path / "net.pt", "weights do not fit its network configuration"]),
        (predict + ["--checkpoint", tmp_path / "kps.pt", "--depth", depth, "--K", K],
         [tmp_path / "kps.pt", "object library", "does not fit its network"]),
        (["eval", "--poses", tmp_path / "fields.csv", "--data", data, "--out", out],
         [f"{tmp_path / 'fields.csv'}:3:", "expected 7 fields, got 4"]),
        (["eval", "--poses", tmp_path / "number.csv", "--data", data, "--out", out],
         [f"{tmp_path / 'number.csv'}:2: t is not numeric"]),
        (["eval", "--poses", tmp_path / "object.csv", "--data", data, "--out", out],
         [f"{tmp_path / 'object.csv'}:5:", "object id 99 is not in the dataset's object library (ids 1, 2)"]),
        (["eval", "--poses", tmp_path / "binary.csv", "--data", data, "--out", out],
         [tmp_path / "binary.csv", "not a text file"]),
        (["eval", "--checkpoint", checkpoint, "--data", damaged["other"], "--out", out],
         [checkpoint, "of the dataset has another mesh in the checkpoint"]),
    ]
    before = previous_outputs(out)
    for (args, words), result in zip(cases, kpgen_pairs([args for args, _ in cases])):
        assert result.returncode == 2, (args, result.stderr[-3000:])
        one_line(result, "error", *words)
    assert snapshot(out) == before
    assert_no_tmp(tmp_path)
