"""Everything about data, torch-free: the object library, the shard store, file formats, scene
synthesis, conversions and analysis of real data.

Import order inside: store < formats < library < synth < convert < analysis
(tests/test_layering.py)."""
