"""`kpgen scenes generate`: exact ground truth, determinism, resume after SIGKILL, verify."""

import json
import os
import shutil
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from conftest import SHARED_MESHES, asset
from kpgen.datasets.store.inspect import info, show, verify
from kpgen.datasets.store.shards import Dataset, mm_to_depth
from kpgen.datasets.synth.generate import Job, generate, sample_seed
from kpgen.datasets.synth.sensor import SensorModel, noise_bound
from kpgen.datasets.synth.settings import SceneSettings, settings_from_dict
from kpgen.geometry import to_homogeneous
from kpgen.keypoints.job import JobSettings, run_and_write
from kpgen.mesh import load_model
from meshes import example_library

SMALL_CAMERA = [286.2, 286.8, 161.6, 120.5, 320, 240]  # LineMOD's K at half resolution
CONFIG = {"intrinsics": SMALL_CAMERA, "objects_per_scene": [3, 5], "distractors": [0, 2]}


@pytest.fixture(scope="module")
def library(tmp_path_factory, renderer):
    """A library of the two built-in examples and the LM-O duck, keypoint files beside them."""
    folder = example_library(tmp_path_factory.mktemp("library"), renderer)
    duck = folder / "duck.ply"
    shutil.copy(asset(SHARED_MESHES["duck"]), duck)
    assert run_and_write(duck, JobSettings(views=16, holdout_views=4), None, folder, False,
                         renderer=renderer).error is None
    meshes = [folder / "can.glb", folder / "box.glb"]
    text = "".join(f'[[object]]\nid = {i}\nname = "{p.stem}"\nmesh = "{p.name}"\n\n'
                   for i, p in enumerate([*meshes, duck], start=1))
    (folder / "objects.toml").write_text(text)
    return folder / "objects.toml"


def make(library, out, workers=1, scenes=6, shard_size=3, **config):
    settings = settings_from_dict({**CONFIG, **config})
    job = Job(library=library, out=out, num_scenes=scenes, settings=settings, seed=11,
              shard_size=shard_size, workers=workers)
    out.mkdir(parents=True, exist_ok=True)
    generate(job)
    return out


def dataset_bytes(folder):
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir()) if p.name.startswith(("shard-", "manifest.json"))}


@pytest.fixture(scope="module")
def table_dataset(library, tmp_path_factory):
    return make(library, tmp_path_factory.mktemp("table") / "ds", workers=1, distractors=[0, 0])


def test_stored_masks_are_the_objects_rendered_at_their_stored_poses(table_dataset, renderer):
    """No distractors, camera above the table: the only occluders are the stored instances."""
    dataset = Dataset(table_dataset)
    models = {o["id"]: load_model(o["mesh"], units=o["units"]) for o in dataset.objects}
    sensor = SensorModel.structured_light()
    checked = 0
    for index in range(len(dataset)):
        sample = dataset[index]
        K = sample.K.astype(float)
        h, w = sample.instance.shape
        for k, (obj, pose, visib) in enumerate(zip(sample.obj_id, sample.pose, sample.visib_fract), start=1):
            alone_ids, alone_depth = renderer.render_masks([(models[int(obj)], to_homogeneous(pose[:, :3], pose[:, 3]))], K, w, h)
            alone = alone_ids > 0
            stored = sample.instance == k
            others = (sample.instance > 0) & ~stored
            visible = alone & ~others
            assert np.count_nonzero(stored & ~alone) == 0
            if alone.any():
                # visib_fract divides by the whole silhouette (BOP), which exceeds the part in the
                # image only when the silhouette reaches the border.
                in_image = stored.sum() / alone.sum()
                cut = alone[0].any() or alone[-1].any() or alone[:, 0].any() or alone[:, -1].any()
                if cut:
                    assert visib <= in_image + 1e-6
                else:
                    assert visib == pytest.approx(in_image, abs=1e-6)
            if visib > 0.5:
                iou = (stored & visible).sum() / (stored | visible).sum()
                assert iou > 0.98, (index, k, iou)
                depth = mm_to_depth(sample.depth)
                reading = stored & (depth > 0)
                z = alone_depth[reading]
                error = np.abs(depth[reading] - z)
                assert np.all(error <= noise_bound(z, sensor) + 0.0005 + 1e-6)
                checked += 1
    assert checked >= 6


def test_same_seed_gives_identical_bytes_whatever_the_workers(library, table_dataset, tmp_path):
    again = make(library, tmp_path / "w2", workers=2, distractors=[0, 0])
    assert dataset_bytes(again) == dataset_bytes(table_dataset)


def test_sample_seeds_regenerate_samples_and_settings_matter(library, tmp_path, table_dataset):
    dataset = Dataset(table_dataset)
    assert [dataset[i].seed for i in range(len(dataset))] == [sample_seed(11, i) for i in range(6)]
    floating = Dataset(make(library, tmp_path / "floating", placement="floating"))
    assert not np.array_equal(floating[0].rgb, dataset[0].rgb)
    assert floating[0].seed == dataset[0].seed


def test_resume_after_sigkill_ends_with_the_uninterrupted_dataset(library, tmp_path):
    reference = make(library, tmp_path / "reference", workers=2, scenes=12, shard_size=3)
    config = tmp_path / "scenes.toml"
    config.write_text("intrinsics = %s\nobjects_per_scene = [3, 5]\ndistractors = [0, 2]\n" % SMALL_CAMERA)
    out = tmp_path / "killed"
    command = [sys.executable, "-m", "kpgen.cli.main", "scenes", "generate", "--objects", str(library),
               "--out", str(out), "--num-scenes", "12", "--shard-size", "3", "--workers", "2",
               "--seed", "11", "--config", str(config)]
    job = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    deadline = time.time() + 120
    while time.time() < deadline:
        manifest = out / "manifest.json"
        if manifest.exists() and len(json.loads(manifest.read_text())["shards"]) >= 1:
            break
        time.sleep(0.05)
    os.killpg(job.pid, signal.SIGKILL)  # the parent and its worker processes, mid-run
    job.wait()
    listed = json.loads((out / "manifest.json").read_text())["shards"]
    assert 1 <= len(listed) < 4, "the kill should land while shards remain"
    finished = subprocess.run(command, capture_output=True, text=True)
    assert finished.returncode == 0, finished.stderr
    assert "were already complete" in finished.stdout
    assert dataset_bytes(out) == dataset_bytes(reference)
    assert not list(out.glob("*.tmp"))


def test_verify_names_a_shard_with_a_flipped_byte(table_dataset, tmp_path, renderer):
    assert verify(table_dataset, spot_checks=2, renderer=renderer) == []
    copy = tmp_path / "damaged"
    shutil.copytree(table_dataset, copy)
    shard = copy / "shard-00001.h5"
    data = bytearray(shard.read_bytes())
    data[len(data) // 2] ^= 0x01
    shard.write_bytes(bytes(data))
    problems = verify(copy, spot_checks=0)
    assert len(problems) == 1 and "shard-00001.h5" in problems[0]
    result = subprocess.run([sys.executable, "-m", "kpgen.cli.main", "shards", "verify", str(copy)],
                            capture_output=True, text=True)
    assert result.returncode != 0 and "shard-00001.h5" in result.stderr


def test_info_and_show(table_dataset):
    figures = info(table_dataset)
    assert figures["samples"] == 6 and figures["shards"] == 2
    assert sum(o["instances"] for o in figures["objects"]) == figures["instances"]
    assert sum(figures["visib_fract_histogram"].values()) == figures["instances"]
    panel = show(table_dataset, 2)
    assert panel.shape[0] > 2 * 240 and panel.shape[1] == 2 * 320


def test_resuming_with_other_settings_is_refused(library, table_dataset, tmp_path):
    copy = tmp_path / "copy"
    shutil.copytree(table_dataset, copy)
    settings = settings_from_dict({**CONFIG, "occlusion": 0.9, "distractors": [0, 0]})
    from kpgen.errors import InputError

    with pytest.raises(InputError, match="other settings"):
        generate(Job(library=library, out=copy, num_scenes=6, settings=settings, seed=11, shard_size=3))


def test_bad_scene_settings_are_refused():
    from kpgen.errors import InputError

    with pytest.raises(InputError, match="unknown scene settings"):
        settings_from_dict({"placment": "table"})
    with pytest.raises(InputError, match="placement"):
        settings_from_dict({"placement": "shelf"})
    assert SceneSettings().camera()[1:] == (640, 480)


def _kpgen(*args):
    return subprocess.run([sys.executable, "-m", "kpgen.cli.main", *map(str, args)], capture_output=True, text=True)


def test_generate_reports_bad_input_in_one_line(tmp_path):
    missing = _kpgen("scenes", "generate", "--objects", tmp_path / "nope.toml", "--out", tmp_path / "o",
                     "--num-scenes", 2)
    assert missing.returncode == 2 and "nope.toml" in missing.stderr and "Traceback" not in missing.stderr
    config = tmp_path / "bad.toml"
    config.write_text('placement = "shelf"\n')
    bad = _kpgen("scenes", "generate", "--objects", tmp_path, "--out", tmp_path / "o", "--num-scenes", 2,
                 "--config", config)
    assert bad.returncode == 2 and "bad.toml" in bad.stderr and "placement" in bad.stderr
    assert len([l for l in bad.stderr.splitlines() if l.startswith("kpgen: error")]) == 1


def test_fill_depth_fills_the_real_kinect_frame(tmp_path):
    import cv2

    from conftest import LMO

    source = asset(LMO / "test" / "000002" / "depth" / "000003.png")
    out = tmp_path / "filled.png"
    result = _kpgen("fill-depth", source, out)
    assert result.returncode == 0, result.stderr
    raw = cv2.imread(str(source), cv2.IMREAD_UNCHANGED)
    filled = cv2.imread(str(out), cv2.IMREAD_UNCHANGED)
    assert filled.dtype == np.uint16 and filled.shape == raw.shape
    # Without extrapolation IP-Basic cannot reach the frame's empty top rows and left band.
    assert (filled[12:, 10:] == 0).sum() == 0 < (raw[12:, 10:] == 0).sum()
    assert np.median(np.abs(filled[raw > 0].astype(int) - raw[raw > 0])) <= 10  # mm
    not_depth = tmp_path / "colour.png"
    cv2.imwrite(str(not_depth), np.zeros((8, 8, 3), np.uint8))
    wrong = _kpgen("fill-depth", not_depth, tmp_path / "x.png")
    assert wrong.returncode == 2 and "uint16" in wrong.stderr and not (tmp_path / "x.png").exists()
