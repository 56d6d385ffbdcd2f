"""Scene statistics (kpgen.datasets.analysis.stats, `kpgen shards stats`) against hand-computed values."""

import json

import numpy as np
import pytest
from click.testing import CliRunner
from scipy.spatial.transform import Rotation
from scipy.stats import ks_2samp, wasserstein_distance

from conftest import LMO, asset, mirror
from kpgen.datasets.analysis import stats
from kpgen.datasets.store.shards import FORMAT, FORMAT_VERSION, Sample, shard_name, write_manifest, write_shard

H, W = 6, 8
K = np.float32([[500, 0, 4], [0, 500, 3], [0, 0, 1]])


def rotation(*steps):
    """Product of rotations given as ("z", degrees), ... applied right to left (camera axes)."""
    R = np.eye(3)
    for axis, degrees in steps:
        R = R @ Rotation.from_euler(axis, degrees, degrees=True).as_matrix()
    return R


def sample(instances, holes):
    """A frame of (obj_id, R, t, visib_fract, bbox) instances whose depth has ``holes`` zeros."""
    depth = np.full(H * W, 700, np.uint16)
    depth[:holes] = 0
    depth = depth.reshape(H, W)
    return Sample(
        rgb=np.zeros((H, W, 3), np.uint8), depth=depth, depth_filled=depth, instance=np.zeros((H, W), np.uint8),
        K=K, obj_id=np.array([i[0] for i in instances], np.int16).reshape(-1),
        pose=np.array([np.column_stack([i[1], i[2]]) for i in instances], np.float32).reshape(-1, 3, 4),
        visib_fract=np.array([i[3] for i in instances], np.float32).reshape(-1),
        bbox_visib=np.array([i[4] for i in instances], np.int32).reshape(-1, 4))


FRAMES = [
    sample([(1, rotation(("z", 30)), [0.0, 0.0, 0.8], 0.95, [0, 0, 4, 9]),
            (2, rotation(("z", -120), ("x", 40)), [0.3, 0.0, 0.4], 0.4, [1, 1, 2, 2])], holes=12),
    sample([(1, rotation(("z", 170), ("y", 20)), [0.0, 0.6, 0.8], 0.1, [-1, -1, -1, -1])], holes=0),
    sample([(2, rotation(("z", 90), ("y", -30), ("x", 70)), [0.0, 0.0, 1.2], 0.6, [2, 0, 3, 3]),
            (2, rotation(("y", 10)), [0.9, 1.2, 0.0], 0.85, [0, 2, 1, 16]),
            (1, rotation(("z", -45)), [0.0, 0.0, 0.3], 1.0, [0, 0, 5, 5])], holes=H * W),
]
# Hand-computed truth of FRAMES, in instance order.
DISTANCES = [0.8, 0.5, 1.0, 1.2, 1.5, 0.3]
INPLANE = [30, -120, 170, 90, 0, -45]
VISIB = [0.95, 0.4, 0.1, 0.6, 0.85, 1.0]
BOXES = [6, 2, 3, 4, 5]  # the invisible instance has none
HOLES = [0.25, 0.0, 1.0]
PER_FRAME = [2, 1, 3]


def write_dataset(folder, frames, splits=(2,)):
    folder.mkdir()
    bounds = [0, *splits, len(frames)]
    shards = [write_shard(folder / shard_name(k), frames[a:b]) for k, (a, b) in enumerate(zip(bounds, bounds[1:]))]
    write_manifest(folder, {"format": FORMAT, "format_version": FORMAT_VERSION, "objects": [], "settings": {},
                            "seed": 0, "shards": shards})
    return folder


@pytest.fixture(scope="module")
def known(tmp_path_factory):
    return write_dataset(tmp_path_factory.mktemp("stats") / "known", FRAMES)


def test_each_statistic_matches_the_hand_computed_values(known):
    found = stats.scene_values(known)
    assert np.allclose(found.array("distance_m"), DISTANCES, atol=1e-6)
    assert np.allclose(found.array("inplane_deg"), INPLANE, atol=1e-4)
    assert np.allclose(found.array("visib_fract"), VISIB, atol=1e-6)
    assert np.allclose(found.array("box_px"), BOXES)
    assert np.allclose(found.array("hole_fraction"), HOLES)
    assert found.array("instances_per_frame").tolist() == PER_FRAME
    assert found.objects == {1: 3, 2: 3}
    # frames of 48 pixels hold too few points for a plane: all left out, and said so
    assert found.array("elevation_deg").size == 0 and "3 of 3 frames without a clear plane" in found.elevation_note


def test_summary_rows_histograms_and_quantiles(known):
    report = stats.dataset_stats(stats.scene_values(known))
    rows = report["summary"]
    assert rows["visible_below_0.9"] == pytest.approx(4 / 6)
    assert rows["visible_below_0.5"] == pytest.approx(2 / 6)
    assert rows["visible_below_0.2"] == pytest.approx(1 / 6)
    assert rows["median_distance_m"] == pytest.approx(np.median(DISTANCES)) == pytest.approx(0.9)
    assert rows["mean_instances_per_frame"] == pytest.approx(2.0)
    assert rows["frames"] == 3 and rows["instances"] == 6
    distance = report["distributions"]["distance_m"]
    assert distance["edges"][:3] == [0.0, 0.1, 0.2] and len(distance["histogram"]) == 30
    expected = np.zeros(30, int)
    for d in DISTANCES:
        expected[int(round(d * 10))] += 1  # each value on a left edge falls in the bin it opens
    assert distance["histogram"] == expected.tolist() and distance["below"] == distance["above"] == 0
    assert distance["quantiles"]["q25"] == pytest.approx(np.quantile(DISTANCES, 0.25))
    assert report["distributions"]["instances_per_frame"]["histogram"][1:4] == [1, 1, 1]
    assert report["objects"] == {"1": {"instances": 3, "share": 0.5}, "2": {"instances": 3, "share": 0.5}}


def test_inplane_angle_of_a_rotation_about_the_optical_axis():
    for degrees in (-179, -30, 0, 30, 135):
        for tilt in (("x", 0), ("x", 55), ("y", -60)):
            pose = np.column_stack([rotation(("z", degrees), tilt), [0, 0, 1]])[None]
            assert stats.inplane_angle_deg(pose)[0] == pytest.approx(degrees)


def test_distances_to_another_dataset_are_scipy_s_and_zero_to_itself(known, tmp_path):
    other_frames = [sample([(1, rotation(("z", 10)), [0.0, 0.0, 2.0], 0.3, [0, 0, 10, 10])], holes=6)]
    other = write_dataset(tmp_path / "other", other_frames, splits=())
    found, theirs = stats.scene_values(known), stats.scene_values(other)
    itself = stats.compare(found, found)
    for name in ("visib_fract", "distance_m", "inplane_deg", "box_px", "hole_fraction", "instances_per_frame"):
        assert itself["distances"][name]["wasserstein"] == 0 and itself["distances"][name]["ks"] == 0
    assert itself["distances"]["elevation_deg"]["wasserstein"] is None  # unknown on both sides
    assert itself["objects_total_variation"] == 0
    versus = stats.compare(found, theirs)["distances"]
    for name, mine, their in [("distance_m", DISTANCES, [2.0]), ("visib_fract", VISIB, [0.3]),
                              ("hole_fraction", HOLES, [0.125]), ("inplane_deg", INPLANE, [10])]:
        assert versus[name]["wasserstein"] == pytest.approx(wasserstein_distance(mine, their), rel=1e-5)
        assert versus[name]["ks"] == pytest.approx(ks_2samp(mine, their).statistic)
    assert versus["distance_m"]["wasserstein"] == pytest.approx(2.0 - np.mean(DISTANCES))
    assert stats.compare(found, theirs)["objects_total_variation"] == pytest.approx(0.5)


def test_cli_writes_json_and_one_picture(known, tmp_path):
    from kpgen.cli.main import main
    from kpgen.io import read_image

    out = tmp_path / "out"
    result = CliRunner().invoke(main, ["shards", "stats", str(known), "--compare", str(known), "--out", str(out)])
    assert result.exit_code == 0, result.output
    report = json.loads((out / "stats.json").read_text())
    assert report["summary"]["visible_below_0.5"] == pytest.approx(2 / 6)
    assert report["compared"][0]["distances"]["distance_m"]["wasserstein"] == 0
    picture = read_image(out / "stats.png")
    assert picture.shape[1] == 2 * stats.PANEL_W and picture.shape[0] > 4 * stats.PANEL_H
    assert sorted(p.name for p in out.iterdir()) == ["stats.json", "stats.png"]
    missing = CliRunner().invoke(main, ["shards", "stats", str(tmp_path / "nowhere")])
    assert missing.exit_code != 0 and "no manifest.json" in missing.output


def test_real_lmo_frame_gives_its_scene_gt_info_visib_fractions(tmp_path, renderer):
    from kpgen.datasets.convert.from_bop import from_bop
    from test_bop import precreate_keypoints

    linked = mirror(asset(LMO), tmp_path / "bop_lmo_mini")
    for i in (1, 5, 9):
        precreate_keypoints(linked / "models" / f"obj_{i:06d}.ply", "mm", f"obj_{i:06d}")
    from_bop(linked, "test", tmp_path / "lmo", renderer=renderer)
    found = stats.scene_values(tmp_path / "lmo")
    gt = json.loads((LMO / "test" / "000002" / "scene_gt.json").read_text())["3"]
    info = json.loads((LMO / "test" / "000002" / "scene_gt_info.json").read_text())["3"]
    kept = [k for k, g in enumerate(gt) if g["obj_id"] in (1, 5, 9)]
    assert np.allclose(found.array("visib_fract"), [info[k]["visib_fract"] for k in kept], atol=1e-6)
    assert np.allclose(found.array("distance_m"), [np.linalg.norm(gt[k]["cam_t_m2c"]) / 1000 for k in kept])
    # no recorded plane: estimated from the depth; LM-O's objects stand upright on the table
    # (model z up), so the elevation of their z axes over the image plane is the table's
    upright = np.median([np.degrees(np.arcsin(abs(gt[k]["cam_R_m2c"][8]))) for k in kept])
    assert found.elevation_note.startswith("estimated from the depth")
    assert found.array("elevation_deg") == pytest.approx([upright], abs=3.0)


def test_table_scene_elevation_is_replayed_from_the_seed_and_refused_when_poses_differ(tmp_path, renderer):
    """Layouts of `kpgen scenes generate` with the elevation fixed at 40 degrees (stored with
    blank images): the statistic gives the configured 40; a changed pose makes it unknown."""
    from kpgen.datasets.library import LibraryObject, library_records
    from kpgen.datasets.synth.scene import make_assets, sample_scene
    from kpgen.datasets.synth.settings import SceneSettings, settings_dict
    from meshes import write_box
    from test_bop import precreate_keypoints

    mesh = write_box(tmp_path, (0.08, 0.05, 0.03), name="box.ply")
    precreate_keypoints(mesh, "m", "box")
    records = library_records([LibraryObject(1, "box", mesh, units="m")], 8, renderer)
    settings = SceneSettings(elevation_deg=(40.0, 40.0), objects_per_scene=(1, 2), distractors=(0, 0),
                             intrinsics=[200.0, 200.0, 80.0, 60.0, 160, 120])  # small procedural backgrounds
    assets = make_assets({1: records[0].model()}, settings, seed=3)
    frames = []
    for seed in (11, 12):
        scene = sample_scene(assets, settings, np.random.default_rng(np.random.SeedSequence(seed).spawn(4)[0]))
        frame = sample([(i, p[:3, :3], p[:3, 3], 1.0, [0, 0, 2, 2]) for i, _, p in scene.objects], holes=0)
        frame.seed = seed
        frames.append(frame)

    def dataset(name, frames):
        folder = write_dataset(tmp_path / name, frames, splits=())
        write_manifest(folder, {**json.loads((folder / "manifest.json").read_text()), "seed": 3,
                                "objects": [r.to_json() for r in records], "settings": settings_dict(settings)})
        return folder

    found = stats.scene_values(dataset("table", frames))
    assert np.allclose(found.array("elevation_deg"), [40.0, 40.0], atol=1e-9)
    frames[1].pose[0, 2, 3] += 0.01
    moved = stats.scene_values(dataset("moved", frames))
    assert moved.array("elevation_deg").size == 0 and "sample 1" in moved.elevation_note
