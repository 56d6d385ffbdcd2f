"""kpgen select --score-on-real: the duck (LM-O object 9) selected with the real LM-O frame 3
(imported with from_bop) scored too; the record's real-frame figures against `kpgen keypoints
check` on the same dataset and files, and a dominant real weight against the selection that
ignores the real frame."""

import json

import pytest
from click.testing import CliRunner

from conftest import LMO, SHARED_MESHES, asset, mirror
from kpgen.cli.main import main
from kpgen.datasets.analysis.keypoint_check import check_keypoints, read_keypoint_file
from kpgen.datasets.convert.from_bop import from_bop

DUCK = 9
FAST = ["-n", "8", "--views", "12", "--holdout-views", "4", "--image-size", "160", "--focal-px", "2500",
        "--name", "duck"]


@pytest.fixture(scope="module")
def lmo(tmp_path_factory, renderer):
    """LM-O frame 3 imported with from_bop."""
    root = tmp_path_factory.mktemp("lmo")
    from_bop(mirror(asset(LMO), root / "bop"), "test", root / "data", renderer=renderer)
    return root / "data"


def select(out, dataset, *extra) -> dict:
    """Run kpgen select on the duck with views from ``dataset``; its keypoints JSON."""
    result = CliRunner().invoke(main, ["select", "--mesh", str(asset(SHARED_MESHES["duck"])), *FAST,
                                       "--poses-from", str(dataset), "--object", str(DUCK),
                                       "--out", str(out), *extra])
    assert result.exit_code == 0, result.output
    return json.loads((out / "duck_keypoints.json").read_text())


@pytest.fixture(scope="module")
def runs(lmo, tmp_path_factory):
    """(folder, record) of the selection without the real frame and with it at weight 1."""
    plain, real = tmp_path_factory.mktemp("plain"), tmp_path_factory.mktemp("real")
    return {"plain": (plain, select(plain, lmo)),
            "real": (real, select(real, lmo, "--score-on-real", "--real-weight", "1"))}


def checked(lmo, folder) -> dict:
    """`kpgen keypoints check`'s figures of the selected keypoints in ``folder`` and of plain FPS."""
    report, _ = check_keypoints(lmo, DUCK, {"duck": read_keypoint_file(folder / "duck_8_kps.txt")})
    return {entry["keypoints"]: entry for entry in report["keypoint_sets"]}


def test_record_reports_the_real_frame_figures_of_keypoints_check(lmo, runs):
    folder, record = runs["real"]
    figures = record["real_frames"]
    assert figures["frames"] == 1 and figures["weight"] == 1.0
    assert record["settings"]["real_frames"] == 1 and record["candidates"]["real_frames"] == 1
    truth = checked(lmo, folder)
    for key, label in (("keypoints", "duck"), ("baseline", "plain FPS 8")):
        assert {k: figures[key][k] for k in ("visible", "hits", "share")} == \
               {k: truth[label][k] for k in ("visible", "hits", "share")}, key
    assert figures["keypoints"]["visible"] > 0


def test_dominant_real_weight_raises_the_real_hit_share(lmo, runs):
    plain_folder, plain_record = runs["plain"]
    real_folder, real_record = runs["real"]
    assert "real_frames" not in plain_record and plain_record["settings"]["real_frames"] == 0
    assert not real_record["fallback"]
    without, with_real = checked(lmo, plain_folder)["duck"], checked(lmo, real_folder)["duck"]
    print(f"real-frame hits: without {without['hits']}/{without['visible']}, "
          f"with weight 1 {with_real['hits']}/{with_real['visible']}")
    assert with_real["share"] > without["share"]


def test_score_on_real_needs_the_dataset(tmp_path):
    result = CliRunner().invoke(main, ["select", "--mesh", str(asset(SHARED_MESHES["duck"])), "--score-on-real",
                                       "--out", str(tmp_path / "out")])
    assert result.exit_code == 2 and "--score-on-real needs --poses-from" in result.output
