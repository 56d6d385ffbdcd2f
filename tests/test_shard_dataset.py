"""`kpgen.ShardDataset`: plain tensors of the shards, checked against the stored samples, through
a DataLoader with workers, and the example of docs/other_trainers.md run as it is written."""

import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

import kpgen
from kpgen.datasets.store.shards import Dataset
from meshes import example_library, scene_dataset

DOC = Path(__file__).resolve().parents[1] / "docs" / "other_trainers.md"


@pytest.fixture(scope="module")
def folder(tmp_path_factory, renderer):
    root = tmp_path_factory.mktemp("shard_dataset")
    library = example_library(root / "library", renderer)
    return scene_dataset(root / "data", library, 8, seed=3, intrinsics=[133.3, 133.4, 39.5, 31.5, 80, 64],
                         objects_per_scene=[2, 3], camera_distance=[0.5, 0.9])


def test_every_field_is_the_stored_sample_in_the_documented_units(folder):
    data, store = kpgen.ShardDataset(folder), Dataset(folder)
    keypoints = {r.id: r.keypoints for r in store.records()}
    for index in range(len(data)):
        item, sample = data[index], store[index]
        m = len(sample.obj_id)
        assert item["index"] == index
        assert item["rgb"].shape == (3, 64, 80) and item["rgb"].dtype == torch.float32
        assert torch.equal((item["rgb"] * 255).round().to(torch.uint8).permute(1, 2, 0), torch.from_numpy(sample.rgb))
        np.testing.assert_allclose(item["depth"].numpy(), sample.depth / 1000.0, rtol=1e-6)
        np.testing.assert_allclose(item["depth_filled"].numpy(), sample.depth_filled / 1000.0, rtol=1e-6)
        assert torch.equal(item["instance"], torch.from_numpy(sample.instance.astype(np.int64)))
        assert item["masks"].shape == (m, 64, 80)
        for k in range(m):
            visible = sample.instance == k + 1
            assert np.array_equal(item["masks"][k].numpy() == 1, visible)
            if visible.any():
                rows, cols = np.nonzero(visible)  # the box holds the mask's pixels, edges exclusive
                assert item["boxes"][k].tolist() == [cols.min(), rows.min(), cols.max() + 1, rows.max() + 1]
            else:
                assert item["boxes"][k].tolist() == [-1.0] * 4
            R, t = sample.pose[k][:, :3].astype(np.float64), sample.pose[k][:, 3].astype(np.float64)
            expected = np.array([R @ p + t for p in keypoints[int(sample.obj_id[k])]])
            np.testing.assert_allclose(item["keypoints"][k].numpy(), expected, atol=1e-6)
        assert item["obj_id"].tolist() == sample.obj_id.tolist()
        assert torch.equal(item["pose"], torch.from_numpy(sample.pose))
        assert torch.equal(item["K"], torch.from_numpy(sample.K.astype(np.float32)))
        np.testing.assert_array_equal(item["visib_fract"].numpy(), sample.visib_fract)


def test_a_loader_with_two_workers_gives_the_same_items(folder):
    data = kpgen.ShardDataset(folder, fields=("rgb", "obj_id", "boxes", "index"))
    assert set(data[0]) == {"rgb", "obj_id", "boxes", "index"}
    loader = torch.utils.data.DataLoader(data, batch_size=3, num_workers=2, collate_fn=kpgen.ShardDataset.collate)
    seen = 0
    for batch in loader:
        assert batch["rgb"].shape[1:] == (3, 64, 80) and isinstance(batch["obj_id"], list)
        for b, index in enumerate(batch["index"].tolist()):
            direct = data[index]
            assert torch.equal(batch["rgb"][b], direct["rgb"]) and torch.equal(batch["boxes"][b], direct["boxes"])
            seen += 1
    assert seen == len(data) == 8


def test_unknown_fields_are_refused():
    with pytest.raises(ValueError, match="unknown fields colour"):
        kpgen.ShardDataset("anywhere", fields=("rgb", "colour"))


def test_the_documented_example_trains(folder, tmp_path):
    code = re.search(r"## Example.*?```python\n(.*?)```", DOC.read_text(), re.S).group(1)
    assert 'DATASET = "out/train"' in code
    script = tmp_path / "example.py"
    script.write_text(code.replace('DATASET = "out/train"', f"DATASET = {str(folder)!r}"))
    result = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stderr
    first, last = map(float, re.search(r"loss ([\d.]+) -> ([\d.]+) in 30 steps", result.stdout).groups())
    assert last < 0.7 * first  # it learns
