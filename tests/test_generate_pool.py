"""`kpgen scenes generate --workers N` selects missing keypoints in its worker pool.

A job with several workers hands each object without `kpgen select` files to a worker of
its own; the parent loads no GL at all (it checks, writes and lists). The dataset must be
byte for byte the one a single-process job makes, with the same progress lines.
"""

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

CONFIG = {"intrinsics": [286.2, 286.8, 161.6, 120.5, 320, 240], "objects_per_scene": [1, 2]}

# Runs `generate` with --workers N in a process of its own and reports its notify lines and
# whether that (parent) process ever loaded pyrender.
JOB = """
import json, sys
from pathlib import Path
from kpgen.datasets.synth.generate import Job, generate
from kpgen.datasets.synth.settings import settings_from_dict
lines = []
job = Job(library=Path(sys.argv[1]), out=Path(sys.argv[2]), num_scenes=1,
          settings=settings_from_dict(json.loads(sys.argv[3])), seed=3, workers=int(sys.argv[4]))
job.out.mkdir(parents=True)
generate(job, notify=lines.append)
print(json.dumps({"lines": lines, "parent_loaded_gl": "pyrender" in sys.modules}))
"""


def start_job(library: Path, out: Path, workers: int) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-c", JOB, str(library), str(out), json.dumps(CONFIG), str(workers)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def finish_job(started: subprocess.Popen) -> dict:
    """What the job of `start_job` reported, once it has ended well."""
    stdout, stderr = started.communicate(timeout=300)
    assert started.returncode == 0, stderr
    return json.loads(stdout.splitlines()[-1])


def job(library: Path, out: Path, workers: int) -> dict:
    return finish_job(start_job(library, out, workers))


def dataset_files(out: Path) -> dict:
    """Relative path -> bytes of the manifest, the shards and the cached keypoints."""
    return {str(p.relative_to(out)): p.read_bytes() for p in sorted(out.rglob("*"))
            if p.is_file() and not p.name.endswith(".lock")}


@pytest.fixture(scope="module")
def fresh_library(tmp_path_factory) -> Path:
    """The two built-in example meshes, no keypoint files: a job selects both."""
    from kpgen.examples import write_examples

    folder = tmp_path_factory.mktemp("fresh") / "meshes"
    write_examples(folder)
    return folder


@pytest.fixture(scope="module")
def runs(fresh_library, tmp_path_factory) -> dict:
    """workers -> (dataset, report) of a pooled and a single-process job, run at the same time."""
    root = tmp_path_factory.mktemp("runs")
    started = {workers: start_job(fresh_library, root / f"w{workers}", workers) for workers in (2, 1)}
    return {workers: (root / f"w{workers}", finish_job(process)) for workers, process in started.items()}


def test_the_pool_selects_what_one_process_selects_byte_for_byte(runs):
    (pooled_out, pooled), (serial_out, serial) = runs[2], runs[1]
    expected, got = dataset_files(serial_out), dataset_files(pooled_out)
    assert sorted(got) == sorted(expected)
    assert "keypoints/can_8_kps.txt" in got and "keypoints/box_8_kps.txt" in got
    assert [name for name in expected if got[name] != expected[name]] == []
    assert [line.replace(str(pooled_out), "OUT") for line in pooled["lines"]] == \
        [line.replace(str(serial_out), "OUT") for line in serial["lines"]]
    assert sum("selecting 8 SIFT-FPS keypoints" in line for line in serial["lines"]) == 2, serial["lines"]


def test_the_parent_of_a_pool_loads_no_gl(runs, fresh_library, tmp_path):
    """Selecting (in the workers) or not (keypoints beside the meshes), the parent renders nothing."""
    assert runs[1][1]["parent_loaded_gl"]  # the check would see it: one worker renders in the parent
    assert not runs[2][1]["parent_loaded_gl"]
    library = tmp_path / "selected"
    shutil.copytree(fresh_library, library)
    for cached in (runs[2][0] / "keypoints").iterdir():
        shutil.copy(cached, library / cached.name)
    again = job(library, tmp_path / "ds", workers=2)
    assert not again["parent_loaded_gl"]
    assert again["lines"] == [f"{name}: keypoints from {library / name}_8_kps.txt" for name in ("box", "can")]
