"""The FFB6D input pipeline: from shard samples to the network's inputs, camera KNN, augmentation,
the dataset and collate."""
