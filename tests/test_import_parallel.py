"""Parallel and distributed imports: `shards from-ycbv | from-bop | from-linemod` with
``--workers N`` and ``--shard-index I --num-shards K``.

Every dataset must be byte for byte the one a single job with one worker makes: with two
workers, as K jobs' shares written into one folder, after a job that another one's claim kept
from a shard is run again, and after lost shards are made again. One frame per shard (two for
YCB-Video), so that the few real frames span several shards.
"""

import subprocess
import sys

import numpy as np
import pytest
from click.testing import CliRunner

from conftest import ASSETS, LMO, asset
from test_faults_formats import lmo_mirror
from test_linemod import FFB6D, write_layout
from kpgen.cli.main import main
from kpgen.datasets.convert.from_bop import from_bop
from kpgen.datasets.convert.from_linemod import from_linemod
from kpgen.datasets.convert.from_ycbv import from_ycbv
from kpgen.datasets.store.shards import Dataset, read_manifest, shard_name, write_manifest

YCBV = ASSETS / "ycbv_mini"
YCBV_SHARD_SIZE = 2  # five frames: shards of 2, 2 and 1


def dataset_files(out) -> dict:
    """name -> bytes of the manifest and the shards (not the lock files)."""
    return {p.name: p.read_bytes() for p in sorted(out.iterdir()) if p.name.endswith((".json", ".h5"))}


@pytest.fixture(scope="module")
def ycbv(tmp_path_factory, renderer, ycbv_keypoints) -> dict:
    """The import of the five ycbv_mini frames by one job with one worker: the reference."""
    root = tmp_path_factory.mktemp("ycbv")

    def run(out, **options):
        return from_ycbv(asset(YCBV), root / out, renderer, shard_size=YCBV_SHARD_SIZE,
                         keypoints_dir=ycbv_keypoints, **options)

    summary = run("reference")
    assert summary["shards"] == 3
    return {"run": run, "root": root, "files": dataset_files(root / "reference")}


def test_ycbv_with_two_workers_gives_the_same_bytes(ycbv):
    summary = ycbv["run"]("two_workers", workers=2)
    assert (summary["shards_written"], summary["samples"]) == (3, 5)
    assert dataset_files(ycbv["root"] / "two_workers") == ycbv["files"]


def test_the_shares_of_two_jobs_make_the_dataset_of_one(ycbv):
    first = ycbv["run"]("shares", shard_index=0, num_shards=2)
    assert (first["shards_written"], first["shards"]) == (2, 2)  # shards 0 and 2
    assert sorted(s["file"] for s in read_manifest(ycbv["root"] / "shares")["shards"]) == [shard_name(0),
                                                                                          shard_name(2)]
    second = ycbv["run"]("shares", shard_index=1, num_shards=2)
    assert (second["shards_written"], second["shards_resumed"], second["shards"]) == (1, 0, 3)
    assert dataset_files(ycbv["root"] / "shares") == ycbv["files"]


# Holds the claim on shard ARGV[2] of the folder ARGV[1], as a job making it does, until its stdin closes.
HOLD_CLAIM = """
import fcntl, sys
claims = open(sys.argv[1] + "/claims.lock", "a+b")
fcntl.lockf(claims, fcntl.LOCK_EX, 1, int(sys.argv[2]))
print("held", flush=True)
sys.stdin.read()
"""


def test_a_shard_claimed_by_another_job_is_left_to_it_and_a_rerun_completes(ycbv):
    out = ycbv["root"] / "claimed"
    out.mkdir()
    holder = subprocess.Popen([sys.executable, "-c", HOLD_CLAIM, str(out), "1"], stdin=subprocess.PIPE,
                              stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline() == "held\n"
        summary = ycbv["run"]("claimed", workers=2)  # the pool's workers claim the shards
    finally:
        holder.communicate(timeout=30)  # closes its stdin: the claim ends with the process
    assert (summary["shards_written"], summary["shards_made_elsewhere"]) == (2, 1)
    again = ycbv["run"]("claimed")
    assert (again["shards_written"], again["shards_resumed"], again["shards_made_elsewhere"]) == (1, 2, 0)
    assert dataset_files(out) == ycbv["files"]


def test_lost_shards_are_made_again_by_a_pooled_rerun(ycbv):
    out = ycbv["root"] / "lost"
    out.mkdir()
    for name, data in ycbv["files"].items():
        (out / name).write_bytes(data)
    lost = {shard_name(0), shard_name(2)}  # as two jobs killed while they made them leave the folder
    manifest = read_manifest(out)
    write_manifest(out, dict(manifest, shards=[s for s in manifest["shards"] if s["file"] not in lost]))
    for name in lost:
        (out / name).unlink()
    summary = ycbv["run"]("lost", workers=2)
    assert (summary["shards_written"], summary["shards_resumed"]) == (2, 1)
    assert dataset_files(out) == ycbv["files"]


# --------------------------------------------------------------------------- BOP and LineMOD


@pytest.fixture(scope="module")
def bop(tmp_path_factory, renderer) -> dict:
    """LM-O frame 3 as three BOP scenes (the mirror of test_faults_formats), one frame a shard,
    imported with one worker and with two."""
    root = tmp_path_factory.mktemp("bop")
    source = lmo_mirror(root / "lmo", 3)
    runs = {workers: from_bop(source, "test", root / f"w{workers}", renderer, shard_size=1, workers=workers)
            for workers in (1, 2)}
    return {"root": root, "runs": runs}


def test_bop_with_two_workers_gives_the_same_bytes(bop):
    assert bop["runs"][2]["shards"] == 3 and bop["runs"][2]["masks"] == {2: "rendered", 3: "rendered", 4: "rendered"}
    assert dataset_files(bop["root"] / "w2") == dataset_files(bop["root"] / "w1")


def test_linemod_with_two_workers_gives_the_same_bytes(bop, renderer, tmp_path):
    frame = Dataset(bop["root"] / "w1")[0]  # LM-O frame 3: folder 01 takes its ape mask (see test_linemod)
    masks = {1: frame.instance == 1, 2: np.zeros_like(frame.instance, bool)}
    root = write_layout(tmp_path / "Linemod_preprocessed", masks)
    runs = {workers: from_linemod(root, tmp_path / f"w{workers}", renderer, shard_size=1, keypoints_dir=asset(FFB6D),
                                  workers=workers) for workers in (1, 2)}
    assert runs[2]["shards"] == 2 and runs[2]["folders"] == [1, 2]
    assert dataset_files(tmp_path / "w2") == dataset_files(tmp_path / "w1")


# --------------------------------------------------------------------------- bad options


@pytest.mark.parametrize("command", ["from-ycbv", "from-bop", "from-linemod"])
@pytest.mark.parametrize("options, words", [
    (["--workers", "0"], "--workers must be at least 1, got 0"),
    (["--shard-index", "2", "--num-shards", "2"], "--shard-index must lie in 0..1, got 2"),
    (["--shard-index", "-1"], "--shard-index must lie in 0..0, got -1"),
    (["--num-shards", "0"], "--num-shards must be at least 1, got 0"),
], ids=["workers", "index-too-high", "index-negative", "no-shards"])
def test_bad_share_options_are_one_line_before_the_input_is_read(command, options, words, tmp_path):
    source = {"from-ycbv": [str(YCBV)], "from-bop": [str(LMO), "--split", "test"],
              "from-linemod": [str(tmp_path / "Linemod_preprocessed")]}[command]
    result = CliRunner().invoke(main, ["shards", command, *source, "--out", str(tmp_path / "out"), *options])
    assert result.exit_code == 2, result.output
    assert result.output.splitlines() == [f"kpgen: error: {words}"]
    assert not (tmp_path / "out").exists()
