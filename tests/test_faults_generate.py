"""Fault catalogue of `kpgen scenes generate` and `kpgen select`: real processes, real files.

Each job is killed (SIGKILL of its process group), interrupted (Ctrl-C's SIGINT to the group,
SIGTERM to the parent as ``kill`` sends it), run twice at once, or starved of disk space,
and then run again with the same command. The rule: the rerun ends with exactly the files
of an uninterrupted run (manifest, shards and cached keypoints, byte for byte), no
temporary file is left, and every failure says so in one line.
"""

import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from conftest import SHARED_MESHES, asset
from disks import SmallDisk, fill

NUM_SCENES, SHARD_SIZE = 8, 2
SCENES_TOML = ("intrinsics = [286.2, 286.8, 161.6, 120.5, 320, 240]\n"
               "objects_per_scene = [2, 3]\ndistractors = [0, 1]\n")
QUICK_SELECT = ["--views", "16", "--holdout-views", "4", "--image-size", "160"]
# `kpgen select` interrupted after its first mesh: still over a second of work left per mesh.
SIGNALLED_SELECT = ["--views", "32", "--holdout-views", "8", "--image-size", "240"]
# The library TOML names objects unlike their files, as BOP-style folders do (obj_000001.ply = "ape").
RENAMED = {"can.glb": "soup", "box.glb": "cereal"}


# ---------------------------------------------------------------------------- helpers

def kpgen_command(*args) -> list:
    return [sys.executable, "-m", "kpgen.cli.main", *map(str, args)]


def generate_command(library: Path, out: Path, workers: int = 1, seed: int = 5) -> list:
    return kpgen_command("scenes", "generate", "--objects", library, "--out", out, "--num-scenes", NUM_SCENES,
                         "--shard-size", SHARD_SIZE, "--workers", workers, "--seed", seed,
                         "--config", library.parent / "scenes.toml")


def start(command) -> subprocess.Popen:
    """The job in a process group of its own, so that the whole group can be signalled."""
    return subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)


def run(command) -> subprocess.CompletedProcess:
    return subprocess.run(command, capture_output=True, text=True, timeout=300)


def wait_until(condition, what: str, timeout: float = 120.0):
    deadline = time.time() + timeout
    while time.time() < deadline:
        if condition():
            return
        time.sleep(0.01)
    raise AssertionError(f"timed out waiting until {what}")


def listed(out: Path) -> list:
    manifest = out / "manifest.json"
    try:
        return json.loads(manifest.read_text())["shards"]
    except (FileNotFoundError, ValueError):
        return []


def dataset_files(out: Path) -> dict:
    """Relative path -> bytes of everything a dataset is: manifest, shards, cached keypoints."""
    return {str(p.relative_to(out)): p.read_bytes() for p in sorted(out.rglob("*"))
            if p.is_file() and not p.name.endswith(".lock")}


def temporaries(folder: Path) -> list:
    return sorted(str(p) for p in folder.rglob("*") if ".tmp" in p.name)


def one_line(stderr: str, prefix: str) -> str:
    lines = [line for line in stderr.splitlines() if line.startswith(prefix)]
    assert len(lines) == 1, stderr
    assert "Traceback" not in stderr, stderr
    return lines[0]


def assert_resumes_to(command, out: Path, reference: Path):
    """Run ``command`` again: it succeeds, leaves no temporary and ends with the reference files."""
    rerun = run(command)
    assert rerun.returncode == 0, rerun.stderr
    assert "Traceback" not in rerun.stderr, rerun.stderr
    assert temporaries(out) == []
    expected, got = dataset_files(reference), dataset_files(out)
    assert sorted(got) == sorted(expected)
    assert [name for name in expected if got[name] != expected[name]] == []
    return rerun


# ---------------------------------------------------------------------------- libraries

@pytest.fixture(scope="module")
def fresh_library(tmp_path_factory) -> Path:
    """A folder of the two built-in example meshes, no keypoint files: the job selects them."""
    folder = tmp_path_factory.mktemp("fresh") / "meshes"
    assert run(kpgen_command("examples", folder)).returncode == 0
    (folder.parent / "scenes.toml").write_text(SCENES_TOML)
    return folder


@pytest.fixture(scope="module")
def named_library(tmp_path_factory) -> Path:
    """The same meshes with `kpgen select` files beside them, in a TOML that names the objects
    otherwise than the files."""
    folder = tmp_path_factory.mktemp("named")
    models = folder / "models"
    assert run(kpgen_command("examples", models)).returncode == 0
    done = run(kpgen_command("select", "--mesh-dir", models, "--out", models, *QUICK_SELECT))
    assert done.returncode == 0, done.stderr
    (folder / "objects.toml").write_text("".join(
        f'[[object]]\nid = {i}\nname = "{name}"\nmesh = "models/{mesh}"\n\n'
        for i, (mesh, name) in enumerate(RENAMED.items(), start=1)))
    (folder / "scenes.toml").write_text(SCENES_TOML)
    return folder / "objects.toml"


@pytest.fixture(scope="module")
def references(fresh_library, named_library, tmp_path_factory) -> dict:
    """Uninterrupted runs of both libraries (the two at once), and what they printed."""
    outs = {kind: tmp_path_factory.mktemp(f"reference-{kind}") / "ds" for kind in ("fresh", "named")}
    jobs = {kind: start(generate_command(library, outs[kind], workers=2))
            for kind, library in (("fresh", fresh_library), ("named", named_library))}
    made = {}
    for kind, job in jobs.items():
        stdout, stderr = job.communicate(timeout=300)
        assert job.returncode == 0, stderr
        made[kind] = (outs[kind], subprocess.CompletedProcess(job.args, job.returncode, stdout, stderr))
    return made


def with_cached_keypoints(out: Path, references) -> Path:
    """``out`` as a job on the fresh library leaves it when killed after selecting and before its
    first manifest: the keypoint cache alone (the reference's). The cases about shards start
    there instead of paying for SIFT-FPS again; the rerun reads the cache as after any kill."""
    shutil.copytree(references["fresh"][0] / "keypoints", out / "keypoints")
    return out


# kind -> (library fixture, reference); "cached": the fresh library, its keypoints already in the cache
LIBRARIES = {"fresh": ("fresh_library", "fresh"), "cached": ("fresh_library", "fresh"),
             "named": ("named_library", "named")}


# ---------------------------------------------------------------------------- keypoint files

def test_keypoint_files_round_trip_bit_exactly(tmp_path):
    """The text files a job caches its keypoints in give back the very floats that went in."""
    import numpy as np

    from kpgen.keypoints.files import points_text, read_points

    rng = np.random.default_rng(3)
    points = np.concatenate([rng.normal(scale=0.1, size=(500, 3)), rng.normal(scale=1e-7, size=(20, 3)),
                             [[0.0, -0.0, 1e-300], [1 / 3, 2 / 3, np.pi]]])
    path = tmp_path / "points.txt"
    path.write_text(points_text(points))
    assert read_points(path).tobytes() == points.tobytes()


def test_library_keypoints_are_found_by_the_mesh_stem_and_named(references):
    out, result = references["named"]
    assert not (out / "keypoints").exists(), "SIFT-FPS ran again although the files were there"
    for mesh, name in RENAMED.items():
        stem = mesh.split(".")[0]
        assert re.search(rf"kpgen: {name}: keypoints from \S*{stem}_8_kps.txt", result.stderr), result.stderr
    manifest = json.loads((out / "manifest.json").read_text())
    models = Path(manifest["objects"][0]["mesh"]).parent
    from kpgen.keypoints.files import read_points

    for entry, stem in zip(manifest["objects"], ("can", "box")):
        assert read_points(models / f"{stem}_8_kps.txt").tolist() == entry["keypoints"]


def test_a_fresh_library_says_why_it_selects(references):
    out, result = references["fresh"]
    for name in ("can", "box"):
        assert re.search(rf"kpgen: {name}: no {name}_8_kps.txt .*; selecting 8 SIFT-FPS keypoints",
                         result.stderr), result.stderr
    assert sorted(p.name for p in (out / "keypoints").glob("*_8_kps.txt")) == [
        "box_8_kps.txt", "box_fps_8_kps.txt", "can_8_kps.txt", "can_fps_8_kps.txt"]


# ---------------------------------------------------------------------------- SIGKILL at each stage

def during_selection(out: Path) -> bool:
    return (out / "keypoints" / "box_keypoints.json").exists()  # box first, can still running


def inside_first_shard(out: Path) -> bool:
    return (out / "shard-00000.h5.tmp").exists()


def inside_second_shard(out: Path) -> bool:
    return (out / "shard-00001.h5.tmp").exists()


def between_shards(out: Path) -> bool:
    return len(listed(out)) >= 1


KILLS = [  # (library, workers, moment, shards listed when it landed)
    ("fresh", 1, during_selection, None),
    ("fresh", 2, inside_second_shard, range(0, 2)),  # the case reported in the issue: selected, then killed
    ("cached", 1, inside_first_shard, range(0, 1)),
    ("cached", 1, between_shards, range(1, 4)),
    ("named", 2, inside_first_shard, range(0, 1)),
    ("named", 1, between_shards, range(1, 4)),
]


@pytest.mark.parametrize("kind, workers, moment, landed", KILLS,
                         ids=[f"{k}-{w}w-{m.__name__}" for k, w, m, _ in KILLS])
def test_sigkill_then_rerun_gives_the_uninterrupted_dataset(kind, workers, moment, landed, references,
                                                              request, tmp_path):
    fixture, reference = LIBRARIES[kind]
    library = request.getfixturevalue(fixture)
    out = tmp_path / "ds"
    if kind == "cached":
        with_cached_keypoints(out, references)
    command = generate_command(library, out, workers)
    job = start(command)
    wait_until(lambda: moment(out), moment.__name__)
    os.killpg(job.pid, signal.SIGKILL)
    job.wait()
    if landed is None:
        assert not (out / "manifest.json").exists(), "the kill should land before the manifest exists"
    else:
        assert len(listed(out)) in landed, "the kill landed at another stage"
    assert_resumes_to(command, out, references[reference][0])


def test_kill_while_the_manifest_is_rewritten(fresh_library, references, tmp_path):
    """The manifest is written to manifest.json.tmp, fsynced and renamed: a kill during that
    write leaves the old manifest and part of the new one. The rerun must not trip on it."""
    out = with_cached_keypoints(tmp_path / "ds", references)
    command = generate_command(fresh_library, out)
    job = start(command)
    wait_until(lambda: between_shards(out), "a shard is listed")
    os.killpg(job.pid, signal.SIGKILL)
    job.wait()
    text = (out / "manifest.json").read_text()
    (out / "manifest.json.tmp").write_text(text[: len(text) // 2])  # what the kill would have left
    assert_resumes_to(command, out, references["fresh"][0])


# ---------------------------------------------------------------------------- Ctrl-C and SIGTERM

@pytest.mark.parametrize("signum, group", [(signal.SIGINT, True), (signal.SIGTERM, False)],
                         ids=["ctrl-c-to-the-group", "sigterm-to-the-parent"])
def test_generate_stops_cleanly_on_a_signal_and_continues(signum, group, fresh_library, references, tmp_path):
    out = with_cached_keypoints(tmp_path / "ds", references)
    command = generate_command(fresh_library, out, workers=2)
    job = start(command)
    wait_until(lambda: inside_second_shard(out), "the second shard is being written")
    (os.killpg if group else os.kill)(job.pid, signum)
    _, stderr = job.communicate(timeout=60)
    assert job.returncode == 128 + signum, stderr
    assert signal.Signals(signum).name in one_line(stderr, "kpgen: interrupted")
    assert temporaries(out) == []
    assert 1 <= len(listed(out)) < NUM_SCENES // SHARD_SIZE
    assert "were already complete" in assert_resumes_to(command, out, references["fresh"][0]).stdout


@pytest.fixture(scope="module")
def three_meshes(fresh_library, tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("three")
    for mesh in fresh_library.iterdir():
        shutil.copy(mesh, folder / mesh.name)
    shutil.copy(asset(SHARED_MESHES["duck"]), folder / "duck.ply")
    return folder


def keypoint_sets(folder: Path) -> dict:
    """Object name -> the names of its keypoint files in ``folder``."""
    sets = {}
    for path in folder.iterdir():
        match = re.match(r"(box|can|duck)_(.*)", path.name)
        if match:
            sets.setdefault(match[1], set()).add(path.name)
    return sets


@pytest.mark.parametrize("signum, workers", [(signal.SIGINT, 2), (signal.SIGTERM, 1)],
                         ids=["sigint-2-workers", "sigterm-1-worker"])
def test_select_stops_cleanly_on_a_signal_and_continues(signum, workers, three_meshes, tmp_path):
    out = tmp_path / "keypoints"
    command = kpgen_command("select", "--mesh-dir", three_meshes, "--out", out, "--workers", workers,
                            *SIGNALLED_SELECT)
    job = start(command)
    wait_until(lambda: out.is_dir() and any(out.glob("*_keypoints.json")), "a first mesh is written")
    os.killpg(job.pid, signum)
    _, stderr = job.communicate(timeout=120)
    assert job.returncode == 128 + signum, stderr
    one_line(stderr, "kpgen: interrupted")
    assert temporaries(out) == []
    before = keypoint_sets(out)
    assert 1 <= len(before) <= 3 and all(len(files) == 6 for files in before.values()), before
    written = {p.name: p.read_bytes() for p in out.iterdir()}
    rerun = run(command)
    assert rerun.returncode == 0, rerun.stderr
    assert {name: len(files) for name, files in keypoint_sets(out).items()} == {"box": 6, "can": 6, "duck": 6}
    assert all((out / name).read_bytes() == data for name, data in written.items()), "same seed, other bytes"


# ---------------------------------------------------------------------------- two jobs at once

def scenes_made(stdout: str) -> int:
    return int(re.search(r": (\d+) scenes in", stdout)[1])


def test_two_jobs_with_the_same_settings_share_the_work(fresh_library, references, tmp_path):
    out = tmp_path / "ds"
    command = generate_command(fresh_library, out)
    jobs = [start(command), start(command)]
    results = [job.communicate(timeout=300) for job in jobs]
    for job, (_, stderr) in zip(jobs, results):
        assert job.returncode == 0, stderr
    assert sum(scenes_made(stdout) for stdout, _ in results) == NUM_SCENES, "a sample was made twice"
    selecting = sum(stderr.count("selecting 8 SIFT-FPS") for _, stderr in results)
    assert selecting == 2, "keypoints were selected twice"
    assert_resumes_to(command, out, references["fresh"][0])


def test_a_job_with_other_settings_is_refused_before_it_writes(fresh_library, references, tmp_path):
    out = tmp_path / "ds"
    first = start(generate_command(fresh_library, out))
    wait_until(lambda: (out / "keypoints").is_dir(), "the first job is selecting keypoints")
    other = run(generate_command(fresh_library, out, seed=6))
    assert other.returncode == 2
    line = one_line(other.stderr, "kpgen: error")
    assert str(out) in line and "seed" in line
    assert "selecting" not in other.stderr
    _, stderr = first.communicate(timeout=300)
    assert first.returncode == 0, stderr
    assert_resumes_to(generate_command(fresh_library, out), out, references["fresh"][0])


# ---------------------------------------------------------------------------- disk full

def test_select_on_a_full_disk_keeps_the_files_there_before(fresh_library, tmp_path):
    mesh = fresh_library / "box.glb"
    with SmallDisk(tmp_path / "disk", "1m") as disk:
        out = tmp_path / "disk"
        first = run(kpgen_command("select", "--mesh", mesh, "--out", out, *QUICK_SELECT, "--seed", 1))
        assert first.returncode == 0, first.stderr
        before = {p.name: p.read_bytes() for p in out.iterdir()}
        fill(out, leave=4096)
        full = run(kpgen_command("select", "--mesh", mesh, "--out", out, *QUICK_SELECT, "--seed", 2))
        assert full.returncode == 2
        line = one_line(full.stderr, "kpgen: error")
        assert str(out) in line and "space" in line.lower()
        assert temporaries(out) == []
        assert {p.name: p.read_bytes() for p in out.iterdir() if p.name != "filler"} == \
            {k: v for k, v in before.items()}
        disk.grow()
        again = run(kpgen_command("select", "--mesh", mesh, "--out", out, *QUICK_SELECT, "--seed", 2))
        assert again.returncode == 0, again.stderr
        assert json.loads((out / "box_keypoints.json").read_text())["settings"]["seed"] == 2


def test_generate_on_a_full_disk_names_the_shard_and_continues(named_library, references, tmp_path):
    with SmallDisk(tmp_path / "disk", "4m") as disk:
        fill(tmp_path / "disk", leave=400_000)  # room for a shard or so of 320x240 scenes
        out = tmp_path / "disk" / "ds"
        full = run(generate_command(named_library, out))
        assert full.returncode == 2, full.stderr
        line = one_line(full.stderr, "kpgen: error")
        assert re.search(r"shard-\d{5}\.h5", line) and "space" in line.lower(), line
        assert temporaries(out) == []
        kept = listed(out)
        assert all((out / s["file"]).is_file() for s in kept)
        disk.grow()
        assert_resumes_to(generate_command(named_library, out), out, references["named"][0])


# ---------------------------------------------------------------------------- bad library files

BAD_ENTRIES = [  # (TOML of the one entry, words the message must hold)
    ('id = 1\nname = "box"\nmesh = "box.glb"\ncolour = "red"\n', ["unknown key", "'colour'"]),
    ('id = "1"\nname = "box"\nmesh = "box.glb"\n', ["id must be int", "str"]),
    ('id = 1.0\nname = "box"\nmesh = "box.glb"\n', ["id must be int", "float"]),
    ('id = true\nname = "box"\nmesh = "box.glb"\n', ["id must be int", "bool"]),
    ('id = 1\nname = "box"\nmesh = "box.glb"\nsymmetric = "yes"\n', ["symmetric must be bool"]),
    ('id = 1\nname = "box"\nmesh = "box.glb"\nunits = "cm"\n', ["units must be one of", "'cm'"]),
    ('id = 1\nname = "box"\n', ["needs mesh"]),
    ('id = 300\nname = "box"\nmesh = "box.glb"\n', ["outside 1..255"]),
]


@pytest.mark.parametrize("entry, words", BAD_ENTRIES, ids=[w[0] for _, w in BAD_ENTRIES])
def test_a_bad_library_entry_is_named(entry, words, fresh_library, tmp_path):
    from kpgen.datasets.library import read_library
    from kpgen.errors import InputError

    path = tmp_path / "objects.toml"
    shutil.copy(fresh_library / "box.glb", tmp_path / "box.glb")
    path.write_text("[[object]]\n" + entry)
    with pytest.raises(InputError) as error:
        read_library(path)
    assert str(path) in str(error.value) and all(w in str(error.value) for w in words), error.value


def test_a_bad_library_fails_in_one_line_before_any_work(fresh_library, tmp_path):
    path = tmp_path / "objects.toml"
    path.write_text('[[object]]\nid = "one"\nname = "box"\nmesh = "box.glb"\n')
    (tmp_path / "scenes.toml").write_text(SCENES_TOML)
    out = tmp_path / "ds"
    result = run(generate_command(path, out))
    assert result.returncode == 2
    line = one_line(result.stderr, "kpgen: error")
    assert str(path) in line and "id must be int" in line
    assert not (out / "manifest.json").exists() and not (out / "keypoints").exists()
