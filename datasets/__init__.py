"""Synthetic scenes, sensor depth, hole filling, HDF5 shards and BOP conversion."""
