"""The shard store: HDF5 shards and the manifest, reading samples, info / verify / show."""
