"""YCB-Video in its own layout: the five real frames of ycbv_mini imported once, checked
against their meta.mat, label.png and depth.png, re-rendered, verified and evaluated; bad
input, resumption and the frame selection."""

import shutil

import cv2
import numpy as np
import pytest
import scipy.io

from conftest import ASSETS, asset, mirror
from kpgen.datasets.convert.from_ycbv import from_ycbv, scan_ycbv
from kpgen.datasets.formats.ycbv import DATA_SYN_SCENE, FrameId, load_image_set, load_meta
from kpgen.datasets.library import surface_distances
from kpgen.datasets.store.inspect import verify
from kpgen.datasets.store.shards import Dataset, read_manifest, shard_name
from kpgen.errors import InputError
from kpgen.geometry import to_homogeneous
from kpgen.mesh import load_model

YCBV = ASSETS / "ycbv_mini"
VIDEO = YCBV / "data" / "0001"
FRAMES = [1, 2, 3, 4, 5]
SHARD_SIZE = 2  # three shards, so that resumption has shards to keep and to write again


def meta_of(frame: int) -> dict:
    return scipy.io.loadmat(str(VIDEO / f"{frame:06d}-meta.mat"))


def image_of(frame: int, kind: str) -> np.ndarray:
    return cv2.imread(str(VIDEO / f"{frame:06d}-{kind}.png"), cv2.IMREAD_UNCHANGED)


def classes() -> list:
    return (YCBV / "classes.txt").read_text().split()


@pytest.fixture(scope="module")
def imported(tmp_path_factory, renderer):
    """(dataset folder, summary) of the five frames, imported once for the module."""
    out = tmp_path_factory.mktemp("ycbv") / "out"
    summary = from_ycbv(asset(YCBV), out, renderer, shard_size=SHARD_SIZE)
    return out, summary


def samples(out):
    dataset = Dataset(out)
    return [dataset[i] for i in range(len(dataset))]


def test_poses_classes_and_K_are_meta_mat_s(imported):
    out, summary = imported
    assert summary["samples"] == 5 and summary["shards"] == 3 and summary["videos"] == [1]
    manifest = read_manifest(out)
    assert [f for s in manifest["shards"] for f in s["frames"]] == [[1, n] for n in FRAMES]
    assert manifest["source"]["root"] == str(YCBV) and manifest["source"]["kind"] == "ycbv"
    names = {o["id"]: o["name"] for o in manifest["objects"]}
    assert names == {1: "002_master_chef_can", 2: "003_cracker_box", 3: "004_sugar_box", 5: "006_mustard_bottle"}
    for frame, sample in zip(FRAMES, samples(out)):
        meta = meta_of(frame)
        assert sample.obj_id.tolist() == meta["cls_indexes"].ravel().tolist()
        np.testing.assert_array_equal(sample.pose, meta["poses"].transpose(2, 0, 1).astype(np.float32))
        np.testing.assert_array_equal(sample.K, meta["intrinsic_matrix"].astype(np.float32))
        depth = image_of(frame, "depth").astype(np.float64) / float(meta["factor_depth"][0, 0])  # metres
        np.testing.assert_array_equal(sample.depth, np.clip(np.rint(depth * 1000.0), 0, 65535).astype(np.uint16))
        np.testing.assert_array_equal(sample.rgb, image_of(frame, "color")[..., ::-1])


def test_masks_are_the_label_image_and_boxes_their_extent(imported):
    out, _ = imported
    for frame, sample in zip(FRAMES, samples(out)):
        label = image_of(frame, "label")
        for k, class_id in enumerate(sample.obj_id):
            mask = label == class_id
            np.testing.assert_array_equal(sample.instance == k + 1, mask)
            ys, xs = np.nonzero(mask)
            box = [xs.min(), ys.min(), xs.max() - xs.min() + 1, ys.max() - ys.min() + 1]
            assert sample.bbox_visib[k].tolist() == box


def whole_silhouette(renderer, model, pose4, K, width, height) -> int:
    """Pixels of the model's silhouette on a canvas three times the image's (as BOP's
    calc_gt_info), rendered here independently of kpgen's window logic."""
    big = np.array(K, np.float64)
    big[0, 2] += width
    big[1, 2] += height
    ids, _ = renderer.render_masks([(model, pose4)], big, 3 * width, 3 * height)
    return int((ids > 0).sum())


def test_models_at_the_ground_truth_poses_cover_the_labels_and_the_real_depth(imported, renderer):
    out, _ = imported
    names, cut_by_border = classes(), 0
    for frame, sample in zip(FRAMES, samples(out)):
        label, height, width = image_of(frame, "label"), *sample.instance.shape
        real = sample.depth.astype(np.float64) / 1000.0
        for k, class_id in enumerate(sample.obj_id):
            model = load_model(YCBV / "models" / names[class_id - 1] / "textured_simple.obj", units="m")
            pose4 = to_homogeneous(sample.pose[k][:, :3].astype(np.float64), sample.pose[k][:, 3].astype(np.float64))
            ids, rendered = renderer.render_masks([(model, pose4)], sample.K.astype(np.float64), width, height)
            silhouette, mask = ids > 0, label == class_id
            whole = whole_silhouette(renderer, model, pose4, sample.K, width, height)
            assert sample.visib_fract[k] == pytest.approx(mask.sum() / whole, abs=0.005)
            cut_by_border += whole > silhouette.sum() + 100
            assert (silhouette & mask).sum() >= 0.95 * mask.sum(), (frame, names[class_id - 1])  # covers its label
            if sample.visib_fract[k] > 0.5:  # the part no nearer surface hides (2 cm) against the label
                unhidden = silhouette & ((real == 0) | (rendered <= real + 0.02))
                iou = (unhidden & mask).sum() / (unhidden | mask).sum()
                assert iou >= 0.8, (frame, names[class_id - 1], iou)
            both = mask & silhouette & (real > 0)
            assert np.median(np.abs(rendered[both] - real[both])) < 0.01, (frame, names[class_id - 1])
    assert cut_by_border > 0  # the sugar box runs off the image's bottom: its outside part is counted


def test_verify_passes(imported, renderer):
    out, _ = imported
    assert verify(out, spot_checks=5, renderer=renderer) == []


def test_eval_of_the_meta_mat_poses_gives_100(imported, tmp_path):
    from kpgen.model.eval.evaluate import evaluate_csv, frame_ids

    out, _ = imported
    lines = ["scene_id,im_id,obj_id,score,R,t,time"]
    for (scene_id, im_id), frame in zip(frame_ids(Dataset(out)), FRAMES):
        meta = meta_of(frame)
        for k, class_id in enumerate(meta["cls_indexes"].ravel()):
            R, t = meta["poses"][:, :3, k], meta["poses"][:, 3, k] * 1000.0
            lines.append(f"{scene_id},{im_id},{class_id},1.0,{' '.join(f'{v:.9f}' for v in R.ravel())},"
                         f"{' '.join(f'{v:.6f}' for v in t)},0.1")
    (tmp_path / "gt.csv").write_text("\n".join(lines) + "\n")
    summary = evaluate_csv(tmp_path / "gt.csv", out, tmp_path / "eval")
    assert summary["instances"] == 20
    assert summary["all"]["adds_auc"] == pytest.approx(100.0) and summary["all"]["add_auc"] == pytest.approx(100.0)


def test_texture_less_meshes_get_shading_keypoints_on_their_surface(imported):
    """The ycbv_mini meshes have lost their texture: their keypoints are selected on shading."""
    out, summary = imported
    shading = [n for n in summary["notes"] if "on its shading" in n]
    assert len(shading) == 4 and all("no texture or colours" in n for n in shading), summary["notes"]
    for entry in read_manifest(out)["objects"]:
        model = load_model(entry["mesh"], units="m")
        keypoints = np.asarray(entry["keypoints"])
        assert keypoints.shape == (8, 3)
        assert surface_distances(model, keypoints).max() < 0.005 * model.diameter  # lifted onto the surface
        spacing = np.linalg.norm(keypoints[:, None] - keypoints[None], axis=2) + np.eye(8) * model.diameter
        assert spacing.min() > 0.02 * model.diameter  # eight distinct places, thinned by FPS


def test_ffb6d_keypoint_files_are_used_as_they_are(tmp_path, renderer):
    kps = tmp_path / "ycb_kps"
    kps.mkdir()
    expected = {}
    for class_id in (1, 2, 3, 5):
        name = classes()[class_id - 1]
        vertices = load_model(YCBV / "models" / name / "textured_simple.obj", units="m").vertices
        expected[class_id] = vertices[:: len(vertices) // 8][:8]
        np.savetxt(kps / f"{name}_8_kps.txt", expected[class_id])
    listing = tmp_path / "two.txt"
    listing.write_text("0001/000001\n")
    summary = from_ycbv(asset(YCBV), tmp_path / "out", renderer, split=str(listing), keypoints_dir=kps)
    assert not [n for n in summary["notes"] if "selecting" in n]
    for entry in read_manifest(tmp_path / "out")["objects"]:
        np.testing.assert_allclose(entry["keypoints"], expected[entry["id"]], atol=1e-9)


def test_a_rerun_after_a_damaged_and_a_missing_shard_resumes(imported, tmp_path, renderer):
    out, _ = imported
    copy = tmp_path / "copy"
    shutil.copytree(out, copy)
    damaged = copy / shard_name(1)
    data = bytearray(damaged.read_bytes())
    data[len(data) // 2] ^= 0xFF
    damaged.write_bytes(bytes(data))
    (copy / shard_name(2)).unlink()
    summary = from_ycbv(YCBV, copy, renderer, shard_size=SHARD_SIZE)
    assert summary["shards_resumed"] == 1 and summary["shards_written"] == 2
    assert any("damaged" in n for n in summary["notes"])
    for name in ("manifest.json", shard_name(0), shard_name(1), shard_name(2)):
        assert (copy / name).read_bytes() == (out / name).read_bytes(), name


# --------------------------------------------------------------------------- bad input


def _missing_depth(root):
    path = root / "data" / "0001" / "000003-depth.png"
    path.unlink()
    return path, "lacks its depth.png"


def _meta_without_poses(root):
    path = root / "data" / "0001" / "000002-meta.mat"
    meta = meta_of(2)
    path.unlink()
    scipy.io.savemat(str(path), {k: v for k, v in meta.items() if not k.startswith("__") and k != "poses"})
    return path, "lacks poses"


def _class_outside_the_list(root):
    path = root / "data" / "0001" / "000004-meta.mat"
    meta = meta_of(4)
    meta["cls_indexes"][0, 0] = 22
    path.unlink()
    scipy.io.savemat(str(path), {k: v for k, v in meta.items() if not k.startswith("__")})
    return path, "class id 22 is outside the 21 classes"


def _model_without_points(root):
    path = root / "models" / "003_cracker_box" / "textured_simple.obj"
    path.unlink()
    path.write_text("# no vertices, no faces\nmtllib textured_simple.obj.mtl\n")
    return path, "no triangle mesh"


def _depth_of_another_size(root):
    path = root / "data" / "0001" / "000005-depth.png"
    small = cv2.resize(image_of(5, "depth"), (320, 240), interpolation=cv2.INTER_NEAREST)
    path.unlink()
    cv2.imwrite(str(path), small)
    return path, "depth image is 320x240, colour image 640x480"


@pytest.mark.parametrize("fault", [_missing_depth, _meta_without_poses, _class_outside_the_list,
                                   _model_without_points, _depth_of_another_size],
                         ids=lambda f: f.__name__.strip("_"))
def test_bad_input_is_one_line_naming_the_file_and_writes_nothing(tmp_path, renderer, fault):
    root = mirror(asset(YCBV), tmp_path / "ycbv")
    named, words = fault(root)
    out = tmp_path / "out"
    out.mkdir()  # as the CLI's prepare_output_dir leaves it
    with pytest.raises(InputError) as caught:
        from_ycbv(root, out, renderer)
    message = str(caught.value)
    assert "\n" not in message and str(named) in message and words in message, message
    assert list(out.iterdir()) == []


def test_the_cli_reports_one_error_line(tmp_path):
    from click.testing import CliRunner
    from kpgen.cli.main import main

    root = mirror(asset(YCBV), tmp_path / "ycbv")
    named, words = _missing_depth(root)
    result = CliRunner().invoke(main, ["shards", "from-ycbv", str(root), "--out", str(tmp_path / "out")])
    assert result.exit_code != 0
    errors = [line for line in result.output.splitlines() if line.startswith("kpgen: error:")]
    assert len(errors) == 1 and str(named) in errors[0] and words in errors[0], result.output
    assert not (tmp_path / "out").exists()  # a bad input leaves no folder behind


# --------------------------------------------------------------------------- frame selection and formats


def test_image_sets_videos_and_data_syn_select_and_name_the_frames(tmp_path):
    root = mirror(asset(YCBV), tmp_path / "ycbv")
    (root / "image_sets").mkdir()
    (root / "image_sets" / "keyframe.txt").write_text("0001/000004\n0001/000002\n\n")
    assert [f.id for f in scan_ycbv(root, "keyframe").frames] == [FrameId(1, 2), FrameId(1, 4)]
    listing = tmp_path / "list.txt"
    listing.write_text("data/0001/000005\n")
    assert [f.name for f in scan_ycbv(root, str(listing)).frames] == [(1, 5)]
    syn = root / "data_syn"
    syn.mkdir()
    for suffix in ("color.png", "depth.png", "label.png", "meta.mat"):
        (syn / f"000007-{suffix}").symlink_to(VIDEO / f"000001-{suffix}")
    assert [f.name for f in scan_ycbv(root, "all").frames][-1] == (DATA_SYN_SCENE, 7)
    assert [f.name for f in scan_ycbv(root, "data_syn").frames] == [(DATA_SYN_SCENE, 7)]
    assert len(scan_ycbv(root, "all", videos=[1]).frames) == 5
    with pytest.raises(InputError, match="video 0048 has no frame"):
        scan_ycbv(root, "all", videos=[48])
    with pytest.raises(InputError, match="image_sets has: keyframe"):
        scan_ycbv(root, "train")


def test_points_only_models_are_left_out_with_a_note(tmp_path):
    root = mirror(asset(YCBV), tmp_path / "ycbv")
    for file in ("textured_simple.obj", "textured_simple.obj.mtl"):
        (root / "models" / "002_master_chef_can" / file).unlink()
    scan = scan_ycbv(root)
    assert sorted(scan.meshes) == [2, 3, 5]
    assert any("002_master_chef_can" in n and "only points.xyz" in n for n in scan.notes)


def test_load_meta_and_image_set_refuse_malformed_files(tmp_path):
    one = tmp_path / "one-meta.mat"
    meta = meta_of(1)
    scipy.io.savemat(str(one), {"poses": meta["poses"][:, :, 0], "cls_indexes": np.array([[3]]),
                                "intrinsic_matrix": meta["intrinsic_matrix"], "factor_depth": meta["factor_depth"]})
    read = load_meta(one)  # one object: MATLAB keeps poses (3,4)
    assert read.poses.shape == (1, 3, 4) and read.class_ids.tolist() == [3] and read.factor_depth == 10000.0
    bad = tmp_path / "bad-meta.mat"
    scipy.io.savemat(str(bad), {"poses": meta["poses"], "cls_indexes": np.array([[1], [2]]),
                                "intrinsic_matrix": meta["intrinsic_matrix"], "factor_depth": meta["factor_depth"]})
    with pytest.raises(InputError, match=r"cls_indexes must be \(4,1\)"):
        load_meta(bad)
    listing = tmp_path / "set.txt"
    listing.write_text("0048/000001\n48/1\n")
    with pytest.raises(InputError, match="line 2: expected VIDEO/FRAME"):
        load_image_set(listing)


@pytest.mark.parametrize("compressed", [True, False], ids=["compressed", "uncompressed"])
def test_load_meta_reads_what_scipy_reads_and_names_a_truncated_file(tmp_path, compressed):
    """load_meta passes over vertmap without inflating it; the four variables are scipy's own."""
    path = tmp_path / "000001-meta.mat"
    scipy.io.savemat(str(path), {k: v for k, v in meta_of(1).items() if not k.startswith("__")},
                     do_compression=compressed)
    for source in (VIDEO / "000001-meta.mat", path):
        meta, expected = load_meta(source), scipy.io.loadmat(str(source))
        assert np.array_equal(meta.poses, expected["poses"].transpose(2, 0, 1))
        assert meta.class_ids.tolist() == expected["cls_indexes"].ravel().tolist()
        assert np.array_equal(meta.K, expected["intrinsic_matrix"]) and meta.factor_depth == 10000.0
    path.write_bytes(path.read_bytes()[:5000])  # inside vertmap, before poses
    with pytest.raises(InputError, match="cannot read meta.mat .*truncated"):
        load_meta(path)
