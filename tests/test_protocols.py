"""`kpgen eval --protocol`: the papers' tables on the real LM-O frame, analytic AUC cases, the
plot's label, frame ids from the manifest and the YCB-Video keyframe selection."""

import json
import re
import subprocess
import sys

import numpy as np
import pytest

from conftest import ASSETS, LMO, asset, mirror
from kpgen.datasets.convert.from_bop import from_bop
from kpgen.datasets.convert.from_ycbv import from_ycbv
from kpgen.datasets.store.shards import Dataset, write_manifest
from kpgen.errors import InputError
from kpgen.model.eval import bop_csv, metrics, plots, protocols
from kpgen.model.eval.evaluate import evaluate_csv, frame_ids
from test_bop import precreate_keypoints

T = metrics.AUC_MAX_THRESHOLD
UP = np.array([0.6, 0.0, 0.8])  # unit vector: a translation offset d along it gives ADD = d exactly


def kpgen(*args):
    return subprocess.run([sys.executable, "-m", "kpgen.cli.main", *map(str, args)], capture_output=True, text=True)


# --- AUC: analytic cases ----------------------------------------------------------------------

@pytest.mark.parametrize("e", [0.0, 0.01, 0.065, 0.0999, 0.1])
def test_one_instance_exact_area_and_vocap(e):
    assert metrics.auc([e], method="exact") == pytest.approx(100 * (T - e) / T, abs=1e-9)
    # VOCap: mrec = [0, e, 0.1], mpre = [0, 1, 1]: e * 1 + (0.1 - e) * 1 over 0.1 -> 100 for any e <= 0.1
    assert metrics.auc([e]) == pytest.approx(100.0)


def test_several_errors_inf_and_none():
    e = [0.01, 0.03, 0.05, np.inf]  # n = 4, a failure among them
    exact = 100 * np.mean([0.9, 0.7, 0.5, 0.0])
    assert metrics.auc(e, method="exact") == pytest.approx(exact)
    # VOCap = exact + 100 * d_max / (n T), d_max = 0.05 the largest error within 0.1 m
    assert metrics.auc(e) == pytest.approx(exact + 100 * 0.05 / (4 * T))
    assert metrics.auc([0.2, np.inf, np.nan]) == 0.0 == metrics.auc([0.2, np.inf], method="exact")
    assert np.isnan(metrics.auc([])) and np.isnan(metrics.auc([], method="exact"))


def test_the_plot_label_gives_the_area_of_the_curve_it_draws(tmp_path):
    """What `accuracy_threshold_plot` draws for each curve (either backend): the polyline of
    `accuracy_curve` and the legend of `curve_label`; the legend's number is that polyline's area."""
    rng = np.random.default_rng(3)
    curves = {"ADD-S": np.r_[rng.uniform(0, 0.12, 40), np.inf], "one": [0.065], "steps": [0.0, 0.0, 0.05, 0.1]}
    path = plots.accuracy_threshold_plot(curves, tmp_path / "plot.png")
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    for name, errors in curves.items():
        x, y = plots.accuracy_curve(errors)
        assert x[0] == 0.0 and x[-1] == T and np.all(np.diff(x) >= 0)
        drawn = 100 * np.trapezoid(y / 100, x) / T  # percent of the square 0..0.1 m x 0..100 %
        label = plots.curve_label(name, errors)
        assert float(re.search(r"area ([\d.]+)", label).group(1)) == pytest.approx(drawn, abs=0.05)
        assert drawn == pytest.approx(metrics.auc(errors, method="exact"), abs=1e-9)
        assert label.endswith(f"n={len(errors)}")
        # the curve is the empirical CDF: at every threshold, the share of errors <= it
        for tau in np.linspace(0, T, 37):
            assert np.interp(tau, x, y, right=np.nan) == pytest.approx(
                100 * np.mean(np.asarray(errors) <= tau), abs=1e-9) or tau in x
    assert plots.curve_label("one", [0.065]) == "one: area 35.0 (VOCap 100.0), n=1"


# --- the real LM-O frame ----------------------------------------------------------------------

@pytest.fixture(scope="module")
def lmo(tmp_path_factory, renderer):
    """LM-O test frame 3 (ape, can, duck) imported with from_bop; its ground truth."""
    linked = mirror(asset(LMO), tmp_path_factory.mktemp("protocols") / "bop_lmo_mini")
    for i in (1, 5, 9):
        precreate_keypoints(linked / "models" / f"obj_{i:06d}.ply", "mm", f"obj_{i:06d}")
    from_bop(linked, "test", linked.parent / "dataset", renderer=renderer)
    dataset = Dataset(linked.parent / "dataset")
    sample = dataset[0]
    return {"data": dataset.folder, "gt": list(zip(sample.obj_id.tolist(), sample.pose.astype(np.float64))),
            "diameter": {o["id"]: o["diameter"] for o in dataset.objects}}


def _rows(frames: dict) -> list:
    return [{"scene_id": s, "im_id": i, "obj_id": o, "score": 1.0, "R": pose[:, :3], "t": pose[:, 3] + d * UP}
            for (s, i), (gt, offsets) in frames.items() for o, pose in gt if o in offsets for d in [offsets[o]]]


def write_poses(path, lmo, frames: dict):
    """``frames``: frame id -> {obj_id: offset m}; the LM-O ground truth moved by the offsets."""
    return bop_csv.write_bop_csv(path, _rows({f: (lmo["gt"], offsets) for f, offsets in frames.items()}))


def test_the_importer_names_the_frame_as_bop_does(lmo):
    assert frame_ids(Dataset(lmo["data"])) == [(2, 3)]  # LM-O test scene 2, image 3


@pytest.mark.parametrize("protocol", ["linemod", "lmo"])
def test_linemod_protocols_of_ground_truth_and_of_known_offsets(lmo, tmp_path, protocol):
    exact = write_poses(tmp_path / "gt.csv", lmo, {(2, 3): {1: 0.0, 5: 0.0, 9: 0.0}})
    table = evaluate_csv(exact, lmo["data"], tmp_path / "gt", protocol=protocol)["protocol"]
    assert [row["add_01d"] for row in table["objects"].values()] == [100.0, 100.0, 100.0]
    assert table["mean"]["add_01d"] == 100.0
    # ADD = offset exactly: 0.05 d and 0.099 d pass, 0.15 d fails the 0.1 d threshold
    fractions = {1: 0.05, 5: 0.15, 9: 0.099}
    moved = write_poses(tmp_path / "moved.csv", lmo,
                        {(2, 3): {o: f * lmo["diameter"][o] for o, f in fractions.items()}})
    table = evaluate_csv(moved, lmo["data"], tmp_path / "moved", protocol=protocol, reference="ffb6d")["protocol"]
    assert [row["add_01d"] for row in table["objects"].values()] == [100.0, 0.0, 100.0]
    assert table["mean"]["add_01d"] == pytest.approx(200 / 3)
    text = (tmp_path / "moved" / "protocol.txt").read_text()
    assert text == protocols.protocol_text(table)
    mean_line = next(line for line in text.splitlines() if line.startswith("MEAN"))
    assert mean_line.split()[2:] == ["66.7", {"linemod": "99.7", "lmo": "66.2"}[protocol]]
    assert json.loads((tmp_path / "moved" / "protocol.json").read_text())["mean"]["add_01d"] == \
        pytest.approx(200 / 3)


def test_cli_prints_the_protocol_table_and_warns_of_few_instances(lmo, tmp_path):
    exact = write_poses(tmp_path / "gt.csv", lmo, {(2, 3): {1: 0.0, 5: 0.0, 9: 0.0}})
    result = kpgen("eval", "--poses", exact, "--data", lmo["data"], "--out", tmp_path / "out", "--protocol", "lmo",
                   "--reference", "ffb6d")
    assert result.returncode == 0, result.stderr
    assert result.stdout.startswith("Occlusion LineMOD (LM-O): ADD(-S)-0.1d accuracy; 1 frame\n")
    assert re.search(r"^MEAN +3 +100\.0 +66\.2$", result.stdout, re.M), result.stdout
    # the default table: n and the exact area beside each AUC, and one warning per object (n = 1 < 30)
    report = json.loads((tmp_path / "out" / "table.json").read_text())
    assert len(report["warnings"]) == 3 and all("1 instance," in w for w in report["warnings"])
    assert report["all"]["adds_auc_exact"] == pytest.approx(100.0, abs=1e-6)
    assert "kpgen: warning:" in (tmp_path / "out" / "table.txt").read_text()
    plain = kpgen("eval", "--poses", exact, "--data", lmo["data"], "--out", tmp_path / "plain")
    assert plain.returncode == 0 and plain.stderr.count("kpgen: warning: ") == 3, plain.stderr
    assert "(exact)" in plain.stdout.splitlines()[0]


def test_ycbv_protocol_without_a_keyframe_list_is_one_line_of_error(lmo, tmp_path):
    exact = write_poses(tmp_path / "gt.csv", lmo, {(2, 3): {1: 0.0}})
    result = kpgen("eval", "--poses", exact, "--data", lmo["data"], "--out", tmp_path / "out", "--protocol", "ycbv")
    assert result.returncode != 0 and not (tmp_path / "out" / "table.json").exists()
    assert result.stderr.count("\n") == 1 and "kpgen: error:" in result.stderr and "--keyframes FILE" in result.stderr
    result = kpgen("eval", "--poses", exact, "--data", lmo["data"], "--out", tmp_path / "out", "--reference", "ffb6d")
    assert result.returncode != 0 and "--reference needs --protocol" in result.stderr


# --- YCB-Video keyframes on a manifest-level copy ---------------------------------------------

def ycbv_like(lmo, folder, names: dict, root=None):
    """The LM-O dataset twice over (a second link to its shard) as YCB-Video frames 0048/000001
    and 0048/000002, objects renamed by ``names`` (id -> name), source root ``root``."""
    original = Dataset(lmo["data"])
    folder.mkdir()
    entry = original.manifest["shards"][0]
    shards = []
    for k, frame in enumerate([[48, 1], [48, 2]]):
        name = f"copy_{k}.h5"
        (folder / name).symlink_to(lmo["data"] / entry["file"])
        shards.append(dict(entry, file=name, frames=[frame]))
    objects = [dict(o, name=names.get(o["id"], o["name"])) for o in original.objects]
    source = {"kind": "ycbv", "root": str(root)} if root else original.manifest["source"]
    write_manifest(folder, dict(original.manifest, shards=shards, objects=objects, source=source))
    return folder


def test_ycbv_protocol_keeps_the_keyframes_and_gives_the_analytic_aucs(lmo, tmp_path):
    root = tmp_path / "YCB_Video_Dataset"
    (root / "image_sets").mkdir(parents=True)
    (root / "image_sets" / "keyframe.txt").write_text("0048/000001\n0059/000007\n")
    data = ycbv_like(lmo, tmp_path / "data", {1: "024_bowl", 5: "002_master_chef_can"}, root)
    assert frame_ids(Dataset(data)) == [(48, 1), (48, 2)]
    offsets = {1: 0.02, 5: 0.065, 9: 0.12}  # the keyframe; frame (48, 2) is off by 0.5 m: it must not count
    poses = write_poses(tmp_path / "p.csv", lmo, {(48, 1): offsets, (48, 2): {1: 0.5, 5: 0.5, 9: 0.5}})
    summary = evaluate_csv(poses, data, tmp_path / "out", protocol="ycbv", reference="ffb6d")
    table = summary["protocol"]
    assert list(table["objects"]) == ["024_bowl", "002_master_chef_can", "obj_000009"]
    assert table["symmetric"] == ["024_bowl"] and table["frames"] == 1 and summary["frames"] == 1
    can, duck = table["objects"]["002_master_chef_can"], table["objects"]["obj_000009"]
    assert can["add_s_auc"] == pytest.approx(100.0) and can["add_s_auc_exact"] == pytest.approx(35.0)
    assert duck["add_s_auc"] == 0.0 == duck["add_s_auc_exact"]
    bowl = table["objects"]["024_bowl"]  # symmetric by its YCB-Video name: ADD(S) is ADD-S there
    assert bowl["add_s_auc_exact"] == bowl["adds_auc_exact"] > 80.0  # ADD-S < ADD = 2 cm
    # ALL, pooled ADD(S) of three instances: exact = mean(1 - e / 0.1), VOCap adds d_max / (n T)
    e_bowl = 0.1 * (1 - bowl["add_s_auc_exact"] / 100)
    exact = 100 * np.mean([1 - e_bowl / T, 1 - 0.065 / T, 0.0])
    assert table["all"]["add_s_auc_exact"] == pytest.approx(exact, abs=1e-6)
    assert table["all"]["add_s_auc"] == pytest.approx(exact + 100 * 0.065 / (3 * T), abs=1e-6)
    assert table["mean"]["add_s_auc"] == pytest.approx(np.mean([100.0, 100.0, 0.0]))
    assert any("1 of the 2 keyframes" in w for w in table["warnings"])
    assert sum("fewer than 30" in w for w in table["warnings"]) == 3
    text = (tmp_path / "out" / "protocol.txt").read_text()
    assert re.search(r"^ALL +3 +[\d.]+ \([\d.]+\) +[\d.]+ \([\d.]+\) +96\.6 +92\.7$", text, re.M), text
    assert re.search(r"^024_bowl \* +1 ", text, re.M)
    # the same CSV without the protocol scores both frames
    assert evaluate_csv(poses, data, tmp_path / "all")["objects"]["002_master_chef_can"]["n"] == 2
    # an explicit --keyframes list wins; one without any of the dataset's frames is refused
    (tmp_path / "other.txt").write_text("0001/000001\n")
    with pytest.raises(InputError, match="none of the dataset's 2 frames is in the keyframe list"):
        evaluate_csv(poses, data, tmp_path / "x", protocol="ycbv", keyframes=tmp_path / "other.txt")
    (tmp_path / "bad.txt").write_text("0048/000001\n48-2\n")
    with pytest.raises(InputError, match=r"bad.txt: line 2: expected VIDEO/FRAME"):
        evaluate_csv(poses, data, tmp_path / "x", protocol="ycbv", keyframes=tmp_path / "bad.txt")


@pytest.fixture(scope="module")
def ycbv(tmp_path_factory, renderer, ycbv_keypoints):
    """The five real YCB-Video frames of ycbv_mini (video 0001) imported with from_ycbv."""
    out = tmp_path_factory.mktemp("ycbv") / "data"
    from_ycbv(asset(ASSETS / "ycbv_mini"), out, renderer, keypoints_dir=ycbv_keypoints)
    dataset = Dataset(out)
    truth = {frame: list(zip(dataset[k].obj_id.tolist(), dataset[k].pose.astype(np.float64)))
             for k, frame in enumerate(frame_ids(dataset))}
    return out, truth


def test_ycbv_protocol_on_the_real_frames(ycbv, tmp_path):
    """Keyframes 2 and 4 of the five: the ground truth scores 100 in every row; every pose
    moved by 3 cm gives ADD(S) = ADD = 3 cm (no symmetric object here): exact 70, VOCap
    70 + 30 / n, whatever the object."""
    data, truth = ycbv
    assert sorted(truth) == [(1, f) for f in range(1, 6)]
    (tmp_path / "keyframe.txt").write_text("0001/000002\n0001/000004\n")
    for name, d in (("gt", 0.0), ("moved", 0.03)):
        rows = _rows({f: (gt, {o: d for o, _ in gt}) for f, gt in truth.items()})
        bop_csv.write_bop_csv(tmp_path / f"{name}.csv", rows)
        result = kpgen("eval", "--poses", tmp_path / f"{name}.csv", "--data", data, "--out", tmp_path / name,
                       "--protocol", "ycbv", "--keyframes", tmp_path / "keyframe.txt", "--reference", "ffb6d")
        assert result.returncode == 0, result.stderr
        table = json.loads((tmp_path / name / "protocol.json").read_text())
        assert table["frames"] == 2 and table["all"]["n"] == sum(len(truth[(1, f)]) for f in (2, 4))
        assert list(table["objects"]) == ["002_master_chef_can", "003_cracker_box", "004_sugar_box",
                                          "006_mustard_bottle"]
        for row in [*table["objects"].values(), table["all"]]:
            if d == 0:
                assert row["adds_auc"] == row["add_s_auc"] == pytest.approx(100.0, abs=1e-6)
            else:
                assert row["add_s_auc_exact"] == pytest.approx(70.0, abs=1e-6)
                assert row["add_s_auc"] == pytest.approx(70.0 + 30.0 / row["n"], abs=1e-6)
    assert "ALL" in result.stdout and "96.6" in result.stdout
    # the source root (the shared assets) has no image_sets/keyframe.txt: one line saying what to give
    refused = kpgen("eval", "--poses", tmp_path / "gt.csv", "--data", data, "--out", tmp_path / "x",
                    "--protocol", "ycbv")
    assert refused.returncode != 0 and refused.stderr.count("\n") == 1, refused.stderr
    assert "image_sets/keyframe.txt does not exist" in refused.stderr and "--keyframes FILE" in refused.stderr


def test_frames_in_the_manifest_are_checked(lmo, tmp_path):
    data = ycbv_like(lmo, tmp_path / "data", {})
    manifest = json.loads((data / "manifest.json").read_text())
    manifest["shards"][1]["frames"] = [[48, 1]]  # the same frame twice
    write_manifest(data, manifest)
    with pytest.raises(InputError, match=r"frame \[48, 1\] is listed twice"):
        frame_ids(Dataset(data))
    manifest["shards"][1]["frames"] = [[48, "2"]]
    write_manifest(data, manifest)
    with pytest.raises(InputError, match=r"'frames' must list 1 \[scene_id, im_id\] integer pairs"):
        frame_ids(Dataset(data))
    for entry in manifest["shards"]:
        del entry["frames"]
    write_manifest(data, manifest)
    assert frame_ids(Dataset(data)) == [(0, 0), (1, 0)]  # no frames recorded: shard index, position
    (tmp_path / "k.txt").write_text("0000/000000\n")
    with pytest.raises(InputError, match="needs the YCB-Video frame ids"):
        evaluate_csv(write_poses(tmp_path / "p.csv", lmo, {(0, 0): {1: 0.0}}), data, tmp_path / "o",
                     protocol="ycbv", keyframes=tmp_path / "k.txt")


def test_the_cli_choices_are_the_library_s():
    from kpgen.cli.model import EVAL_PROTOCOLS, EVAL_REFERENCES

    assert EVAL_PROTOCOLS == protocols.PROTOCOLS and EVAL_REFERENCES == tuple(protocols.REFERENCES)
