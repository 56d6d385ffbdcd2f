"""kpgen: SIFT-FPS keypoints, synthetic RGB-D data and an FFB6D trainer for 6D object pose.

The public API beyond the command line: `kpgen.ShardDataset` (kpgen shards for any PyTorch
trainer; imported on first use, so that ``import kpgen`` stays free of torch).
"""

__version__ = "0.1.0"


def __getattr__(name: str):
    if name == "ShardDataset":
        from kpgen.model.data.shard_dataset import ShardDataset

        return ShardDataset
    raise AttributeError(f"module 'kpgen' has no attribute {name!r}")
