"""Faults and bad input for the file formats: BOP import (`shards from-bop`) and export
(`shards export-bop`), shards (`shards show`, `shards info`), scene configs and `fill-depth`.

Real `kpgen` processes on real files (the LM-O slice of ../shared/assets), no mocks. The rule
for every command that fails: a non-zero exit, exactly one ``kpgen: error:`` line naming the
file and the problem, every other line of stderr a ``kpgen:`` line (no traceback, no raw Python
or C library warning), and nothing half-written: no temporary file, the previous outputs
byte for byte as they were, and the same command run again (with the fault removed) completes.
The fuzz tests at the end feed seeded random damage to the shard, manifest and BOP readers:
every failure must be an `InputError`.
"""

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import h5py
import numpy as np
import pytest

from conftest import LMO, asset, mirror
from disks import SmallDisk
from kpgen.datasets.convert.from_bop import frame_sample, scan_split
from kpgen.datasets.store.inspect import info, show
from kpgen.datasets.store.shards import (Dataset, Sample, ShardReader, sha256_file, shard_name, write_manifest,
                                         write_shard)
from kpgen.errors import InputError
from kpgen.keypoints.files import points_text
from kpgen.mesh import load_model

SCENE = "000002"  # the LM-O scene of the slice; frame 3 is the one with depth
NO_MODEL = (6, 8, 10, 11, 12)  # objects of frame 3 whose meshes the slice lacks
MANY = 6  # scenes of the "many" mirror (scene 000002 linked 6 times, one frame each)


# ---------------------------------------------------------------------------- helpers

def kpgen(*args) -> list:
    return [sys.executable, "-m", "kpgen.cli.main", *map(str, args)]


def environment() -> dict:
    env = dict(os.environ)
    env.pop("PYTHONWARNINGS", None)  # Python's default: warnings are shown, so the test sees them
    return env


def run(*args, timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run(kpgen(*args), capture_output=True, text=True, timeout=timeout, env=environment())


def start(*args) -> subprocess.Popen:
    return subprocess.Popen(kpgen(*args), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=environment())


def detail(result) -> str:
    return f"exit {result.returncode}\nstdout:\n{result.stdout[-3000:]}\nstderr:\n{result.stderr[-3000:]}"


def assert_clean_output(result):
    """No traceback, no raw warning line; every stderr line is one of kpgen's."""
    for stream in (result.stdout, result.stderr):
        assert "Traceback" not in stream, detail(result)
        assert "Warning" not in stream and "WARN" not in stream, detail(result)
    raw = [line for line in result.stderr.splitlines() if line.strip() and not line.startswith("kpgen: ")]
    assert raw == [], detail(result)


def assert_one_error(result, names, words) -> str:
    """The failure rule: non-zero exit, one error line naming every one of ``names`` and
    saying one of ``words`` (case-insensitive); the line."""
    assert result.returncode != 0, detail(result)
    assert_clean_output(result)
    errors = [line for line in result.stderr.splitlines() if line.startswith("kpgen: error:")]
    assert len(errors) == 1, detail(result)
    for name in [names] if isinstance(names, (str, Path)) else names:
        assert str(name) in errors[0], f"{name} not named\n{detail(result)}"
    assert any(w.lower() in errors[0].lower() for w in words), f"none of {words} said\n{detail(result)}"
    return errors[0]


def temporaries(folder: Path) -> list:
    """Temporary files and folders anywhere under ``folder`` (hidden ones too)."""
    if not folder.exists():
        return []
    return sorted(str(p) for p in folder.rglob("*") if ".tmp" in p.name)


def files_of(folder: Path) -> dict:
    """name -> bytes of the files in ``folder`` (the state a failed command must keep)."""
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir()) if p.is_file()} if folder.is_dir() else {}


def text_of(path: Path) -> str:
    """The file's text, "" while it is not there."""
    try:
        return path.read_text()
    except FileNotFoundError:
        return ""


def summary_of(result) -> dict:
    assert result.returncode == 0, detail(result)
    return json.loads(result.stdout)


def listed_shards_intact(out: Path) -> list:
    """The manifest's shard entries, each checked to be on disk with its listed checksum."""
    manifest = json.loads((out / "manifest.json").read_text())
    for entry in manifest["shards"]:
        assert sha256_file(out / entry["file"]) == entry["sha256"], entry
    return manifest["shards"]


def lmo_mirror(target: Path, scenes: int = 1) -> Path:
    """A mirror of the LM-O slice with keypoint files beside its models (so no SIFT-FPS runs),
    and scene 000002 linked as scenes 000003, 000004, ... up to ``scenes`` scenes."""
    root = mirror(asset(LMO), target)
    for obj_id in (1, 5, 9):
        mesh = root / "models" / f"obj_{obj_id:06d}.ply"
        model = load_model(mesh, units="mm", name=mesh.stem)
        (mesh.parent / f"{mesh.stem}_8_kps.txt").write_text(points_text(model.corners))
        (mesh.parent / f"{mesh.stem}_keypoints.json").write_text(json.dumps({"mesh": {"sha256": model.mesh_hash}}))
    for scene in range(3, scenes + 2):
        (root / "test" / f"{scene:06d}").symlink_to(root / "test" / SCENE, target_is_directory=True)
    return root


def replace(link: Path, data: bytes | str):
    """Put a file of its own in place of a mirror's link."""
    link.unlink()
    link.write_bytes(data.encode() if isinstance(data, str) else data)


def wait_for(condition, process: subprocess.Popen, what: str, timeout: float = 120):
    deadline = time.time() + timeout
    while not condition():
        assert process.poll() is None, f"the command ended before {what}: {process.communicate()}"
        assert time.time() < deadline, f"no {what} after {timeout} s"
        time.sleep(0.005)


# ---------------------------------------------------------------------------- fixtures

@pytest.fixture(scope="module")
def root(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("formats")


@pytest.fixture(scope="module")
def lmo(root) -> Path:
    """The LM-O slice mirrored (one scene, frame 3 converts)."""
    return lmo_mirror(root / "lmo")


@pytest.fixture(scope="module")
def many(root) -> Path:
    """The LM-O slice with scene 000002 repeated as MANY scenes: MANY frames, MANY equal shards."""
    return lmo_mirror(root / "many", MANY)


@pytest.fixture(scope="module")
def converted(many, root) -> Path:
    """`from-bop` of ``many``, uninterrupted, one frame a shard: the reference."""
    out = root / "converted"
    result = run("shards", "from-bop", many, "--split", "test", "--out", out, "--shard-size", 1)
    assert summary_of(result)["shards"] == MANY
    return out


@pytest.fixture(scope="module")
def one_shard(converted, root) -> Path:
    """A dataset of the first shard of ``converted`` alone (real LM-O frame 3)."""
    folder = root / "one_shard"
    folder.mkdir()
    shutil.copy(converted / shard_name(0), folder / shard_name(0))
    manifest = json.loads((converted / "manifest.json").read_text())
    write_manifest(folder, dict(manifest, shards=manifest["shards"][:1]))
    return folder


# ---------------------------------------------------------------------------- 1. from-bop's messages

def test_a_missing_model_is_one_kpgen_line_per_object(lmo, tmp_path):
    result = run("shards", "from-bop", lmo, "--split", "test", "--out", tmp_path / "out")
    assert summary_of(result)["objects"] == [1, 5, 9]
    assert_clean_output(result)  # no UserWarning with its source line
    for obj_id in NO_MODEL:
        lines = [line for line in result.stderr.splitlines() if f"object {obj_id} has no model" in line]
        assert lines == [f"kpgen: object {obj_id} has no model ({lmo / 'models' / f'obj_{obj_id:06d}.ply'}); "
                         f"its instances are dropped"], detail(result)


@pytest.mark.parametrize("content, found", [
    ({"0001": "dir", "0002": "dir"}, "0001, 0002"),  # numbered like YCB-Video's videos, not BOP scenes
    ({"rgb": "dir", "depth": "dir", "scene_gt.json": "{}"}, "depth/, rgb/, scene_gt.json"),  # a scene as a split
])
def test_a_split_without_six_digit_scene_folders_says_what_it_holds(tmp_path, content, found):
    split = tmp_path / "bop" / "0001"
    (tmp_path / "bop" / "models").mkdir(parents=True)
    for name, kind in content.items():
        if kind == "dir":
            (split / name).mkdir(parents=True)
        else:
            (split / name).write_text(kind)
    out = tmp_path / "out"
    result = run("shards", "from-bop", tmp_path / "bop", "--split", "0001", "--out", out)
    line = assert_one_error(result, [split, found], ["six-digit"])
    assert "named by number" not in line
    assert files_of(out) == {}


# ---------------------------------------------------------------------------- 2. from-bop on bad input

def _no_scene_camera(root):
    (root / "test" / SCENE / "scene_camera.json").unlink()
    return root / "test" / SCENE / "scene_camera.json", ["not found"]


def _a_mask_missing(root):
    """A mask_visib folder with the masks of frame 3 but that of instance 1 (the can)."""
    folder = root / "test" / SCENE / "mask_visib"
    folder.mkdir()
    gt = json.loads((LMO / "test" / SCENE / "scene_gt.json").read_text())["3"]
    for index in range(len(gt)):
        if index != 1:
            cv2.imwrite(str(folder / f"000003_{index:06d}.png"), np.zeros((480, 640), np.uint8))
    return folder / "000003_000001.png", ["mask", "missing"]


def _no_depth_scale(root):
    path = root / "test" / SCENE / "scene_camera.json"
    cameras = json.loads(path.read_text())
    del cameras["3"]["depth_scale"]
    replace(path, json.dumps(cameras))
    return path, ["depth_scale"]


def _no_model_at_all(root):
    for ply in (root / "models").glob("*.ply"):
        ply.unlink()
    return root / "models", ["has a model"]


def _no_colour(root):
    (root / "test" / SCENE / "rgb" / "000003.png").unlink()
    return root / "test" / SCENE / "rgb" / "000003", ["no colour image"]


def _no_depth(root):
    (root / "test" / SCENE / "depth" / "000003.png").unlink()
    return root / "test" / SCENE / "depth" / "000003.png", ["no depth image"]


def _truncated_colour(root):
    path = root / "test" / SCENE / "rgb" / "000003.png"
    replace(path, path.read_bytes()[:60000])
    return path, ["cannot decode"]


def _damaged_depth(root):
    path = root / "test" / SCENE / "depth" / "000003.png"
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0x55
    replace(path, bytes(data))
    return path, ["cannot decode"]


@pytest.mark.parametrize("fault", [_no_scene_camera, _a_mask_missing, _no_depth_scale, _no_model_at_all,
                                   _no_colour, _no_depth, _truncated_colour, _damaged_depth],
                         ids=lambda f: f.__name__.strip("_"))
def test_from_bop_bad_input_is_one_line_and_writes_nothing(tmp_path, fault):
    root = lmo_mirror(tmp_path / "bop")
    named, words = fault(root)
    out = tmp_path / "out"
    result = run("shards", "from-bop", root, "--split", "test", "--out", out)
    assert_one_error(result, named, words)
    assert files_of(out) == {} and temporaries(out) == []


# ---------------------------------------------------------------------------- 3. interrupts

@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_from_bop_interrupted_stops_cleanly_and_the_rerun_completes(many, converted, tmp_path, signum):
    out = tmp_path / "out"
    command = ("shards", "from-bop", many, "--split", "test", "--out", out, "--shard-size", 1)
    process = start(*command)
    wait_for(lambda: '"file": "shard-00000.h5"' in text_of(out / "manifest.json"), process, "first shard listed")
    process.send_signal(signum)
    stdout, stderr = process.communicate(timeout=120)
    result = subprocess.CompletedProcess(process.args, process.returncode, stdout, stderr)
    assert result.returncode == 128 + signum, detail(result)
    assert_clean_output(result)
    assert [line for line in stderr.splitlines() if "interrupted" in line] == [
        f"kpgen: interrupted by {signal.Signals(signum).name}: stopped cleanly, nothing half-written was left; "
        f"run the same command again to continue"], detail(result)
    assert temporaries(out) == []
    kept = listed_shards_intact(out)
    assert 1 <= len(kept) < MANY

    summary = summary_of(run(*command))
    assert summary["shards_resumed"] == len(kept) and summary["shards"] == MANY
    assert (out / "manifest.json").read_bytes() == (converted / "manifest.json").read_bytes()
    for k in range(MANY):
        assert (out / shard_name(k)).read_bytes() == (converted / shard_name(k)).read_bytes()


def test_from_bop_rerun_writes_a_damaged_listed_shard_again(many, converted, tmp_path):
    out = tmp_path / "out"
    shutil.copytree(converted, out)
    flip_in(out / shard_name(MANY - 2), "rgb")
    result = run("shards", "from-bop", many, "--split", "test", "--out", out, "--shard-size", 1)
    assert summary_of(result)["shards_resumed"] == MANY - 1  # the damaged one alone is written again
    assert f"kpgen: {out / shard_name(MANY - 2)} was damaged since it was written" in result.stderr, detail(result)
    assert files_of(out) == files_of(converted)


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_export_bop_interrupted_leaves_nothing_and_the_rerun_completes(converted, tmp_path, signum):
    bop = tmp_path / "bop"
    process = start("shards", "export-bop", converted, bop)
    wait_for(lambda: any(tmp_path.glob(".bop.tmp-*/test/000003")), process, "second scene")  # scenes 2, 3, ...
    process.send_signal(signum)
    stdout, stderr = process.communicate(timeout=120)
    result = subprocess.CompletedProcess(process.args, process.returncode, stdout, stderr)
    assert result.returncode == 128 + signum, detail(result)
    assert_clean_output(result)
    assert len([line for line in stderr.splitlines() if "interrupted" in line]) == 1, detail(result)
    assert sorted(p.name for p in tmp_path.iterdir()) == []  # neither the export nor its temporary folder

    summary = summary_of(run("shards", "export-bop", converted, bop))
    assert summary["scenes"] == MANY and summary["images"] == MANY
    assert len(list((bop / "test").iterdir())) == MANY and temporaries(tmp_path) == []


# ---------------------------------------------------------------------------- 4. a full disk

def test_from_bop_on_a_full_disk_keeps_the_complete_shards_and_resumes(many, converted, tmp_path):
    with SmallDisk(tmp_path / "disk", "2600k") as disk:
        out = disk.folder / "out"
        command = ("shards", "from-bop", many, "--split", "test", "--out", out, "--shard-size", 1)
        result = run(*command)
        line = assert_one_error(result, [out], ["no space left on device"])
        assert "shard-" in line or "manifest.json" in line
        assert temporaries(out) == []
        kept = listed_shards_intact(out)
        assert 1 <= len(kept) < MANY
        before = files_of(out)

        disk.grow("64m")
        summary = summary_of(run(*command))
        assert summary["shards_resumed"] == len(kept) and summary["shards"] == MANY
        assert all(files_of(out)[name] == data for name, data in before.items() if name != "manifest.json")
        for k in range(MANY):
            assert (out / shard_name(k)).read_bytes() == (converted / shard_name(k)).read_bytes()


def test_export_bop_on_a_full_disk_names_the_file_and_keeps_nothing(one_shard, tmp_path):
    with SmallDisk(tmp_path / "disk", "700k") as disk:
        bop = disk.folder / "bop"
        (disk.folder / "earlier.txt").write_text("an earlier output")
        result = run("shards", "export-bop", one_shard, bop)
        assert_one_error(result, [bop], ["no space left on device"])
        assert sorted(p.name for p in disk.folder.iterdir()) == ["earlier.txt"]

        disk.grow("64m")
        assert summary_of(run("shards", "export-bop", one_shard, bop))["images"] == 1
        assert (bop / "test" / "000002" / "rgb" / "000003.png").is_file() and temporaries(disk.folder) == []
        assert (disk.folder / "earlier.txt").read_text() == "an earlier output"


# ---------------------------------------------------------------------------- 5. damaged shards

def flip_in(shard: Path, field: str, sample: int = 0):
    """Invert 8 bytes in the middle of the stored chunk of ``field`` of ``sample``."""
    with h5py.File(shard, "r") as f:
        dataset = f[field]
        if dataset.chunks:
            where = dataset.id.get_chunk_info_by_coord((sample,) + (0,) * (dataset.ndim - 1))
            offset = where.byte_offset + where.size // 2
        else:
            offset = dataset.id.get_offset() + sample * dataset[0].nbytes
    with open(shard, "r+b") as handle:
        handle.seek(offset)
        chunk = handle.read(8)
        handle.seek(offset)
        handle.write(bytes(b ^ 0xFF for b in chunk))


def rehash(folder: Path):
    """List the shards' present checksums: damage that the checksum cannot see."""
    manifest = json.loads((folder / "manifest.json").read_text())
    for entry in manifest["shards"]:
        entry["sha256"] = sha256_file(folder / entry["file"])
    (folder / "manifest.json").write_text(json.dumps(manifest))


def _truncated(folder):
    shard = folder / shard_name(0)
    os.truncate(shard, shard.stat().st_size // 2)


def _flipped(folder):
    flip_in(folder / shard_name(0), "rgb")


def _flipped_and_listed(folder):
    flip_in(folder / shard_name(0), "visib_fract")
    rehash(folder)


@pytest.mark.parametrize("damage", [_truncated, _flipped, _flipped_and_listed], ids=lambda f: f.__name__.strip("_"))
@pytest.mark.parametrize("command", ["show", "info"])
def test_show_and_info_on_a_damaged_shard_name_it(one_shard, tmp_path, damage, command):
    folder = tmp_path / "data"
    shutil.copytree(one_shard, folder)
    damage(folder)
    picture = tmp_path / "picture.png"
    args = ("show", folder, "--index", 0, "--out", picture) if command == "show" else ("info", folder)
    line = assert_one_error(run("shards", *args), [folder / shard_name(0)], ["damaged"])
    if command == "show" and damage is _flipped_and_listed:
        assert "sample 0" in line
    assert not picture.exists() and temporaries(tmp_path) == []


# ---------------------------------------------------------------------------- 6. fill-depth, scene configs

@pytest.fixture
def previous_output(tmp_path) -> Path:
    out = tmp_path / "filled.png"
    out.write_bytes(b"an earlier output")
    return out


@pytest.mark.parametrize("kind, words", [
    ("colour", ["uint8"]),
    ("not-an-image", ["cannot decode"]),
    ("missing", ["no such"]),
    ("truncated", ["cannot decode"]),
])
def test_fill_depth_bad_input_is_one_line(tmp_path, previous_output, kind, words):
    scene = asset(LMO) / "test" / SCENE
    source = scene / "rgb" / "000003.png" if kind == "colour" else tmp_path / f"{kind}.png"
    if kind == "not-an-image":
        source.write_text("this is no PNG\n")
    if kind == "truncated":
        source.write_bytes((scene / "depth" / "000003.png").read_bytes()[:5000])
    assert_one_error(run("fill-depth", source, previous_output), [source], words)
    assert previous_output.read_bytes() == b"an earlier output" and temporaries(tmp_path) == []


BAD_CONFIGS = {  # name: (TOML, what the error line says: the key, the expected type, the value found)
    "str-for-float": ('occlusion = "high"\n', ["occlusion", "must be a number", "'high' (a string)"]),
    "int-for-pair": ("objects_per_scene = 4\n", ["objects_per_scene", "list of two integers", "4 (an integer)"]),
    "unknown-key": ("placment = 'table'\n", ["placment", "unknown"]),
    "key-beside-table": ("[scenes]\nocclusion = 0.5\n[other]\nx = 1\n", ["other", "outside [scenes]"]),
    "scenes-not-table": ("scenes = 3\n", ["scenes must be a table"]),
    "binary": (b"\xff\xfe\x00binary", ["cannot read scene config"]),
}


def test_scene_config_with_a_bad_key_is_one_line(tmp_path):
    """`scenes generate --config` with each of BAD_CONFIGS, the commands run side by side."""
    processes = {}
    for name, (toml, _) in BAD_CONFIGS.items():
        config = tmp_path / f"{name}.toml"
        config.write_bytes(toml if isinstance(toml, bytes) else toml.encode())
        processes[name] = start("scenes", "generate", "--objects", tmp_path / "library.toml", "--out",
                                tmp_path / f"out-{name}", "--num-scenes", 1, "--config", config)
    for name, process in processes.items():
        stdout, stderr = process.communicate(timeout=300)
        result = subprocess.CompletedProcess(process.args, process.returncode, stdout, stderr)
        words = BAD_CONFIGS[name][1]
        line = assert_one_error(result, [tmp_path / f"{name}.toml"], words[:1])
        assert all(word in line for word in words), f"{name}: {detail(result)}"
        assert not (tmp_path / f"out-{name}").exists()


# ---------------------------------------------------------------------------- 7. fuzzing the readers

def damaged_copies(data: bytes, seed: int, count: int):
    """``count`` seeded variants of ``data``: a quarter truncated, the rest with 1 to 4 bits
    flipped (each (kind, bytes))."""
    rng = np.random.default_rng(seed)
    for case in range(count):
        if case % 4 == 0:
            yield "truncated", data[:int(rng.integers(0, len(data)))]
        else:
            damaged = bytearray(data)
            for _ in range(int(rng.integers(1, 5))):
                damaged[int(rng.integers(0, len(damaged)))] ^= 1 << int(rng.integers(0, 8))
            yield "flipped", bytes(damaged)


ODD_VALUES = [None, True, False, -1, 0, 2 ** 70, -1e308, 1e308, float("inf"), float("nan"), 0.5, "3", "",
              [], {}, [1, 2], [[1]], {"x": 1}]


def mutated_json(data: bytes, seed: int, count: int):
    """``count`` seeded variants of a JSON document that still parse: one value somewhere in
    it replaced by an odd one (a wrong type, a huge or non-finite number, an empty list...),
    or one key dropped or renamed (each ("mutated", bytes))."""
    rng = np.random.default_rng(seed)
    for _ in range(count):
        doc = json.loads(data)
        parent, key = None, None
        node = doc
        for _ in range(int(rng.integers(1, 6))):  # walk down a random path
            if not isinstance(node, (dict, list)) or not node:
                break
            parent = node
            key = list(node)[int(rng.integers(len(node)))] if isinstance(node, dict) else int(rng.integers(len(node)))
            node = node[key]
        if parent is None:
            doc = ODD_VALUES[int(rng.integers(len(ODD_VALUES)))]
        elif isinstance(parent, dict) and rng.random() < 0.3:
            value = parent.pop(key)
            if rng.random() < 0.5:
                parent[key + "x"] = value  # renamed
        else:
            parent[key] = ODD_VALUES[int(rng.integers(len(ODD_VALUES)))]
        yield "mutated", json.dumps(doc).encode()


def small_real_shard(converted: Path, path: Path) -> dict:
    """A shard of two 80x96 crops of the real LM-O frame 3 (the ape and the duck), written
    by the real writer: small, so that random damage often lands in HDF5's own structures."""
    sample = Dataset(converted)[0]
    crops = []
    for y, x in ((150, 380), (230, 200)):
        window = (slice(y, y + 80), slice(x, x + 96))
        K = sample.K.copy()
        K[0, 2] -= x
        K[1, 2] -= y
        crops.append(Sample(rgb=sample.rgb[window], depth=sample.depth[window],
                            depth_filled=sample.depth_filled[window], instance=sample.instance[window], K=K,
                            obj_id=sample.obj_id, pose=sample.pose, visib_fract=sample.visib_fract,
                            bbox_visib=sample.bbox_visib, seed=-1))
    return write_shard(path, crops)


def read_everything(folder: Path):
    """What the commands read of a dataset: every sample, `info` and `show` of sample 0."""
    dataset = Dataset(folder)
    for i in range(len(dataset)):
        dataset[i]
    info(folder)
    if len(dataset):
        show(folder, 0)


def outcome_of(call, unexpected: list, label: str) -> str:
    """Run ``call``: "read", "InputError", or the name of any other exception, which is also
    noted in ``unexpected`` (what the fuzz tests look for)."""
    try:
        call()
    except InputError:
        return "InputError"
    except Exception as error:
        unexpected.append(f"{label}: {type(error).__name__}: {error}")
        return type(error).__name__
    return "read"


def read_all(reader: ShardReader):
    for i in range(len(reader)):
        reader.read(i)
    reader.column("obj_id")
    reader.column("visib_fract")


def fuzz_raw_shards(path: Path, data: bytes, seed: int, count: int, pipe):
    """(In a child process.) ``count`` damaged copies of a shard read with no checksum to
    compare against; sends back a tally and the first unexpected exceptions."""
    tally, unexpected = {}, []
    for case, (kind, damaged) in enumerate(damaged_copies(data, seed, count)):
        path.write_bytes(damaged)
        reader = ShardReader(path)
        try:
            outcome = outcome_of(lambda: read_all(reader), unexpected, f"case {case} ({kind})")
        finally:
            reader.close()
        tally[outcome] = tally.get(outcome, 0) + 1
    pipe.send((tally, unexpected[:5]))


def test_fuzz_shard_and_manifest_readers(converted, tmp_path):
    import multiprocessing

    folder = tmp_path / "data"
    folder.mkdir()
    entry = small_real_shard(converted, folder / shard_name(0))
    manifest = json.loads((converted / "manifest.json").read_text())
    write_manifest(folder, dict(manifest, shards=[entry]))
    read_everything(folder)  # the undamaged dataset reads
    shard, manifest_path = folder / shard_name(0), folder / "manifest.json"
    shard_bytes, manifest_bytes = shard.read_bytes(), manifest_path.read_bytes()

    # 1. The shard as listed: the manifest's checksum refuses every damaged copy.
    for kind, damaged in damaged_copies(shard_bytes, 1, 60):
        shard.write_bytes(damaged)
        with pytest.raises(InputError, match="damaged"):
            read_everything(folder)
    shard.write_bytes(shard_bytes)

    # 2. The shard read with no checksum (a damage done before it was listed): HDF5 parses the
    # damaged bytes. In a child process, as damaged HDF5 metadata can make libhdf5 loop forever.
    context = multiprocessing.get_context("fork")
    receive, send = context.Pipe(duplex=False)
    child = context.Process(target=fuzz_raw_shards, args=(tmp_path / "raw.h5", shard_bytes, 2, 160, send))
    child.start()
    try:
        assert receive.poll(120), "the HDF5 library did not come back from a damaged shard"
        tally, unexpected = receive.recv()
    finally:
        child.kill()
        child.join()
    assert unexpected == [], unexpected
    assert sum(tally.values()) == 160 and tally.get("InputError", 0) > 80, tally

    # 3. The manifest: whatever the damage, it reads as it did or fails with an InputError.
    outcomes, unexpected = {"read": 0, "InputError": 0}, []
    variants = list(damaged_copies(manifest_bytes, 3, 60)) + list(mutated_json(manifest_bytes, 4, 60))
    for case, (kind, damaged) in enumerate(variants):
        manifest_path.write_bytes(damaged)
        try:
            read_everything(folder)
            outcomes["read"] += 1
        except InputError:
            outcomes["InputError"] += 1
        except Exception as error:  # what the test is looking for
            unexpected.append(f"case {case} ({kind}): {type(error).__name__}: {error}")
    assert unexpected == [], unexpected[:5]
    assert outcomes["InputError"] > 40, outcomes


BOP_FILES = {"test/000002/scene_gt.json": 60, "test/000002/scene_camera.json": 60,
             "test/000002/scene_gt_info.json": 60, "models/models_info.json": 50,
             "test/000002/rgb/000003.png": 25, "test/000002/depth/000003.png": 25}


def test_fuzz_bop_readers(lmo, tmp_path, renderer, capfd):
    root = mirror(lmo, tmp_path / "bop")
    models = {i: load_model(root / "models" / f"obj_{i:06d}.ply", units="mm", name=f"obj_{i:06d}") for i in (1, 5, 9)}

    def convert():
        """What from-bop reads: the split's tables and headers, then each frame's images."""
        scan = scan_split(root, "test")
        for frame in scan.frames:
            frame_sample(frame, {i: m for i, m in models.items() if i in scan.present}, renderer)

    convert()
    tally, unexpected = {}, []
    for seed, (name, count) in enumerate(BOP_FILES.items()):
        link = root / name
        original = link.read_bytes()
        variants = list(damaged_copies(original, 10 + seed, count))
        if name.endswith(".json"):
            variants += list(mutated_json(original, 20 + seed, count))
        for case, (kind, damaged) in enumerate(variants):
            replace(link, damaged)
            outcome = outcome_of(convert, unexpected, f"{name} case {case} ({kind})")
            key = (name, outcome)
            tally[key] = tally.get(key, 0) + 1
        replace(link, original)
    assert unexpected == [], unexpected[:5]
    said = capfd.readouterr()
    assert said.out == "" and said.err == "", said  # the decoders' own messages are in the errors, not printed
    for name in BOP_FILES:
        assert tally.get((name, "InputError"), 0) >= BOP_FILES[name] // 4, tally
