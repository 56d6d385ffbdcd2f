"""`kpgen train` with the tiny network: the loss falls, resume is bit-exact, torchrun DDP works."""

import hashlib
import json
import os
import subprocess
import sys
import textwrap
import threading
from pathlib import Path

import numpy as np
import pytest
import torch

from kpgen.errors import InputError
from kpgen.model.train.checkpoint import load_checkpoint
from kpgen.model.train.trainer import TrainConfig, read_train_config, train
from meshes import example_library, scene_dataset

TINY_CAMERA = [133.3, 133.4, 39.5, 31.5, 80, 64]


@pytest.fixture(scope="module")
def tiny_data(tmp_path_factory, renderer):
    """Train and validation datasets of the two built-in examples at 80x64 pixels."""
    root = tmp_path_factory.mktemp("tiny")
    library = example_library(root / "library", renderer)
    settings = {"intrinsics": TINY_CAMERA, "objects_per_scene": [2, 3], "camera_distance": [0.5, 0.9]}
    return [scene_dataset(root / name, library, count, seed, **settings)
            for name, count, seed in (("train", 8, 1), ("val", 2, 2))]


def quick(**changes) -> TrainConfig:
    base = dict(preset="tiny", batch_size=2, workers=0, augment=False, validate_every=1000,
                checkpoint_every=1000, cycle_steps=50)
    return TrainConfig(**{**base, **changes})


def digest(state_dict) -> str:
    h = hashlib.sha256()
    for key in sorted(state_dict):
        h.update(key.encode())
        h.update(state_dict[key].detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()


def test_a_few_steps_of_the_tiny_network_lower_the_loss(tiny_data, tmp_path):
    train_dir, val_dir = tiny_data
    # Ten passes over the same two samples: the network must fit them.
    result = train([val_dir], val_dir, tmp_path / "run", quick(max_steps=40, lr_min=1e-3, lr_max=3e-3),
                   progress=False)
    import json

    losses = [json.loads(line)["total"] for line in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()
              if json.loads(line)["split"] == "train"]
    assert len(losses) == 40
    assert sum(losses[-5:]) / 5 < 0.7 * sum(losses[:5]) / 5
    assert result["step"] == 40 and (tmp_path / "run" / "last.pt").is_file()


def test_resume_continues_bit_exactly(tiny_data, tmp_path):
    train_dir, val_dir = tiny_data
    straight = train([train_dir], val_dir, tmp_path / "a", quick(max_steps=6, checkpoint_every=3), progress=False)
    train([train_dir], val_dir, tmp_path / "b", quick(max_steps=3), progress=False)
    resumed = train([train_dir], val_dir, tmp_path / "b", quick(max_steps=6), resume=True, progress=False)
    assert resumed["step"] == 6
    assert digest(resumed["model"].state_dict()) == digest(straight["model"].state_dict())
    a, b = load_checkpoint(tmp_path / "a" / "last.pt"), load_checkpoint(tmp_path / "b" / "last.pt")
    assert digest(a["model"]) == digest(b["model"])
    assert a["optimizer"]["state"][0]["exp_avg"].equal(b["optimizer"]["state"][0]["exp_avg"])


def _loader_workers() -> int:
    """The DataLoader worker processes (spawned) of this process alive now."""
    count = 0
    for entry in Path("/proc").iterdir():
        try:
            parent = int((entry / "stat").read_text().rsplit(")", 1)[1].split()[1])
            command = (entry / "cmdline").read_bytes()
        except (OSError, IndexError, ValueError):
            continue
        count += parent == os.getpid() and b"spawn_main" in command
    return count


def test_validation_workers_start_after_the_training_workers_end_and_change_nothing(tiny_data, tmp_path):
    """Two sets of DataLoader workers at once held twice their memory (benchmarks/bench_memory.py):
    the training loader is let go before a validation and a new one goes on after it, with
    the same result as a run that never stops to validate."""
    train_dir, val_dir = tiny_data
    seen, stop = [], threading.Event()

    def watch():
        while not stop.is_set():
            seen.append(_loader_workers())
            stop.wait(0.05)

    watcher = threading.Thread(target=watch, daemon=True)
    watcher.start()
    try:  # 4 steps per epoch: validations at steps 2 and 6, within epochs
        validated = train([train_dir], val_dir, tmp_path / "a", quick(max_steps=6, validate_every=2, workers=1),
                          progress=False)
    finally:
        stop.set()
        watcher.join()
    assert max(seen) == 1  # workers ran, never two sets at once
    lines = [json.loads(line) for line in (tmp_path / "a" / "metrics.jsonl").read_text().splitlines()]
    assert [line["step"] for line in lines if line["split"] == "val"] == [2, 4, 6]
    straight = train([train_dir], val_dir, tmp_path / "b", quick(max_steps=6), progress=False)
    assert digest(validated["model"].state_dict()) == digest(straight["model"].state_dict())


def test_checkpoints_are_checked_on_load(tiny_data, tmp_path):
    train_dir, val_dir = tiny_data
    train([train_dir], val_dir, tmp_path / "run", quick(max_steps=1), progress=False)
    checkpoint = load_checkpoint(tmp_path / "run" / "best.pt")
    assert checkpoint["step"] == 1 and checkpoint["objects"][0]["name"] in ("box", "can")
    bad = tmp_path / "bad.pt"
    torch.save({"weights": torch.zeros(3)}, bad)
    with pytest.raises(InputError, match="not a kpgen FFB6D checkpoint"):
        load_checkpoint(bad)
    evil = tmp_path / "evil.pt"
    torch.save({"format": "kpgen-ffb6d-checkpoint", "payload": Path("x")}, evil)  # a pickled object
    with pytest.raises(InputError, match="cannot read checkpoint"):
        load_checkpoint(evil)
    with pytest.raises(InputError, match="another network configuration"):
        train([train_dir], val_dir, tmp_path / "run", quick(max_steps=2, preset="linemod"), resume=True,
              progress=False)


def test_torchrun_with_two_cpu_processes_keeps_the_replicas_equal(tiny_data, tmp_path):
    train_dir, val_dir = tiny_data
    script = tmp_path / "ddp.py"
    script.write_text(textwrap.dedent(f"""
        import hashlib, os, sys
        sys.path.insert(0, {str(Path(__file__).parent)!r})
        from test_train import digest, quick
        from kpgen.model.train.trainer import train
        result = train([{str(train_dir)!r}], {str(val_dir)!r}, {str(tmp_path / "run")!r},
                       quick(max_steps=3), progress=False)
        rank = os.environ["RANK"]
        open({str(tmp_path)!r} + f"/rank{{rank}}.txt", "w").write(digest(result["model"].state_dict()))
    """))
    torchrun = Path(sys.executable).parent / "torchrun"
    done = subprocess.run([str(torchrun), "--standalone", "--nproc_per_node", "2", str(script)],
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    first, second = (tmp_path / "rank0.txt").read_text(), (tmp_path / "rank1.txt").read_text()
    assert first == second
    single = train([train_dir], val_dir, tmp_path / "single", quick(max_steps=3), progress=False)
    assert digest(single["model"].state_dict()) != first  # two ranks really saw other batches


def test_a_diverging_run_stops_with_a_clear_message_and_keeps_the_last_good_checkpoint(tiny_data, tmp_path):
    import re

    from kpgen.errors import KpgenError

    train_dir, val_dir = tiny_data
    with pytest.raises(KpgenError, match="not finite at step") as caught:
        # An absurd learning rate blows the weights up within a few steps.
        train([train_dir], val_dir, tmp_path / "run", quick(max_steps=40, lr_min=1e15, lr_max=1e15,
                                                             checkpoint_every=1), progress=False)
    failed, kept = (int(v) for v in re.search(r"at step (\d+).*\(step (\d+)\)", str(caught.value)).groups())
    assert kept == failed - 1 >= 1
    assert load_checkpoint(tmp_path / "run" / "last.pt")["step"] == kept


def test_print_config_lists_every_setting_with_its_default_and_meaning(tmp_path):
    from dataclasses import fields

    from click.testing import CliRunner

    from kpgen.cli.model import train_command

    result = CliRunner().invoke(train_command, ["--print-config"])  # no --data, --val, --out needed
    assert result.exit_code == 0, result.output
    (tmp_path / "train.toml").write_text(result.output)
    assert read_train_config(tmp_path / "train.toml") == TrainConfig()
    lines = result.output.splitlines()
    assert lines[0] == "[train]"
    comments, settings = lines[1::2], lines[2::2]  # each setting under the one line saying what it is
    assert [line.split(" = ")[0] for line in settings] == [f.name for f in fields(TrainConfig)]
    assert all(c.startswith("# ") and len(c) > 12 for c in comments)
    assert 'resolution = [0, 0]' in settings and 'resize = "downscale"' in settings and "max_minutes = 0.0" in settings
    skip_bad = next(p for p in train_command.params if p.name == "skip_bad")
    assert skip_bad.default == TrainConfig.skip_bad


def test_a_settings_file_round_trips_and_bad_resolutions_are_refused(tmp_path):
    from kpgen.model.train.trainer import config_text

    changed = TrainConfig(resolution=(240, 320), resize="crop", max_minutes=8.0, val_frames=16)
    (tmp_path / "train.toml").write_text(config_text(changed))
    assert read_train_config(tmp_path / "train.toml") == changed
    for text, problem in (("resolution = [250, 320]", "multiples of 8"), ('resize = "stretch"', "not one of"),
                          ("max_minutes = -1.0", "max_minutes must be >= 0")):
        (tmp_path / "bad.toml").write_text(f"[train]\n{text}\n")
        with pytest.raises(InputError, match=problem) as caught:
            read_train_config(tmp_path / "bad.toml")
        assert str(caught.value.path) == str(tmp_path / "bad.toml")


def test_the_time_budget_ends_with_a_checkpoint_and_a_validation_and_resumes_bit_exactly(tiny_data, tmp_path):
    import json

    train_dir, val_dir = tiny_data
    # A budget of 60 microseconds is spent by the end of the first step; 40 steps were asked for.
    stopped = train([train_dir], val_dir, tmp_path / "b", quick(max_steps=40, max_minutes=1e-6, val_frames=1),
                    progress=False)
    assert stopped["step"] == 1 and "budget" in stopped["note"] and "--resume" in stopped["note"]
    records = [json.loads(line) for line in (tmp_path / "b" / "metrics.jsonl").read_text().splitlines()]
    assert [(r["step"], r["split"]) for r in records] == [(1, "train"), (1, "val"), (1, "stop")]
    assert stopped["val"]["total"] == records[1]["total"] > 0
    assert load_checkpoint(tmp_path / "b" / "last.pt")["step"] == 1
    assert load_checkpoint(tmp_path / "b" / "best.pt")["best_val"] == records[1]["total"]
    resumed = train([train_dir], val_dir, tmp_path / "b", quick(max_steps=4), resume=True, progress=False)
    straight = train([train_dir], val_dir, tmp_path / "a", quick(max_steps=4), progress=False)
    assert resumed["step"] == 4 and resumed["note"] is None
    assert digest(resumed["model"].state_dict()) == digest(straight["model"].state_dict())


def test_the_cli_budget_option_overrides_the_settings_file_and_says_why_it_stopped(tiny_data, tmp_path):
    from click.testing import CliRunner

    from kpgen.cli.model import train_command
    from kpgen.model.train.trainer import config_text

    train_dir, val_dir = tiny_data
    (tmp_path / "train.toml").write_text(config_text(quick(max_steps=40, max_minutes=30.0)))
    result = CliRunner().invoke(train_command, ["--data", str(train_dir), "--val", str(val_dir), "--out",
                                                str(tmp_path / "run"), "--config", str(tmp_path / "train.toml"),
                                                "--max-minutes", "0.000001"])
    assert result.exit_code == 0, result.output
    assert "step 1," in result.output and "1-minute budget" not in result.output
    assert "stopped at the 1e-06-minute budget (max_minutes) after step 1 of 40" in result.output


def test_the_validation_subset_is_fixed_by_the_seed():
    from kpgen.model.train.trainer import validation_indices

    first = validation_indices(60, 8, seed=3)
    assert first == validation_indices(60, 8, seed=3) == sorted(set(first)) and len(first) == 8
    assert all(0 <= i < 60 for i in first) and first != validation_indices(60, 8, seed=4)
    assert validation_indices(5, 0, 3) == validation_indices(5, 9, 3) == [0, 1, 2, 3, 4]


def test_a_network_trained_at_a_lower_resolution_is_evaluated_at_it(tiny_data, tmp_path):
    from kpgen.model.data.dataset import FFB6DDataset
    from kpgen.model.net.config import pipeline_config
    from kpgen.model.pose.estimator import PoseEstimator

    train_dir, val_dir = tiny_data
    config = quick(max_steps=2, resolution=(48, 64))  # the data are 64 x 80 pixels
    train([train_dir], val_dir, tmp_path / "run", config, progress=False)
    ck = load_checkpoint(tmp_path / "run" / "last.pt")
    assert tuple(ck["network"]["resolution"]) == (48, 64) and ck["network"]["resize"] == "downscale"
    estimator = PoseEstimator.from_checkpoint(tmp_path / "run" / "last.pt")
    assert estimator.inputs_config.resolution == (48, 64)  # eval and predict downscale as training did
    item = FFB6DDataset([val_dir], pipeline_config(estimator.config))[0]
    assert item["rgb"].shape == (3, 48, 64) and item["choose"].max() < 48 * 64
    assert item["K"][0, 0] == pytest.approx(TINY_CAMERA[0] * 0.8, rel=1e-6)
    with pytest.raises(InputError, match="another network configuration .*resolution"):
        train([train_dir], val_dir, tmp_path / "run", quick(max_steps=3), resume=True, progress=False)


def test_a_checkpoint_from_before_the_resolution_setting_resumes(tiny_data, tmp_path):
    from kpgen.model.train.checkpoint import save_checkpoint

    train_dir, val_dir = tiny_data
    train([train_dir], val_dir, tmp_path / "run", quick(max_steps=1), progress=False)
    ck = load_checkpoint(tmp_path / "run" / "last.pt")
    for key in ("resolution", "resize"):
        del ck["network"][key]
    save_checkpoint(tmp_path / "run" / "last.pt", **{k: v for k, v in ck.items() if k not in ("format", "version")})
    assert train([train_dir], val_dir, tmp_path / "run", quick(max_steps=2), resume=True, progress=False)["step"] == 2


def test_a_mixture_draws_each_dataset_in_proportion_to_its_weight():
    """Weights 0.8 / 0.2 over datasets of 300 and 20 samples: about 80 % of the 320 draws from
    the first (binomial bound, 5 sigma), the second's 20 samples each drawn 3 or 4 times
    (permutations, not independent draws); the same seed and epoch give the same order."""
    from kpgen.model.train.trainer import Context, mixture_order

    ctx = Context(rank=0, world=1)
    order = mixture_order([300, 20], [0.8, 0.2], seed=4, epoch=2, ctx=ctx)
    assert order == mixture_order([300, 20], [0.8, 0.2], seed=4, epoch=2, ctx=ctx)
    assert order != mixture_order([300, 20], [0.8, 0.2], seed=4, epoch=3, ctx=ctx)
    first = sum(i < 300 for i in order)
    assert len(order) == 320 and abs(first - 256) < 5 * (320 * 0.8 * 0.2) ** 0.5
    counts = np.bincount([i - 300 for i in order if i >= 300], minlength=20)
    assert counts.min() >= (320 - first) // 20 and counts.max() <= -(-(320 - first) // 20)
    halves = [mixture_order([300, 20], [0.8, 0.2], 4, 2, Context(rank, 2)) for rank in (0, 1)]
    assert sorted(halves[0] + halves[1]) == sorted(order)  # two ranks deal the same draws


def test_train_on_a_weighted_mixture_counts_the_frames_of_each(tiny_data, tmp_path):
    from click.testing import CliRunner

    from kpgen.cli.model import train_command
    from kpgen.model.train.trainer import config_text

    train_dir, val_dir = tiny_data
    data = ["--data", f"{train_dir}:3", "--data", f"{val_dir}:1"]
    shown = CliRunner().invoke(train_command, [*data, "--print-config"])
    assert shown.exit_code == 0 and f"# {train_dir}: weight 3, 75.0 % of the frames" in shown.output
    assert f"# {val_dir}: weight 1, 25.0 % of the frames" in shown.output
    (tmp_path / "train.toml").write_text(config_text(quick(max_steps=3)))
    result = CliRunner().invoke(train_command, [*data, "--val", str(val_dir), "--out", str(tmp_path / "run"),
                                                "--config", str(tmp_path / "train.toml")])
    assert result.exit_code == 0, result.output
    records = [json.loads(line) for line in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    frames = [r["frames"] for r in records if r["split"] == "train"]
    assert len(frames) == 3 and set(frames[-1]) == {str(train_dir), str(val_dir)}
    batch = quick().batch_size
    assert [sum(f.values()) for f in frames] == [batch, 2 * batch, 3 * batch]
    refused = CliRunner().invoke(train_command, ["--data", f"{train_dir}:0", "--val", str(val_dir), "--out",
                                                 str(tmp_path / "zero")])
    assert refused.exit_code != 0 and "must be a number > 0" in str(refused.exception or refused.output)
