"""Synthetic scenes: settings, placement, physics, textures, presets, sensor depth, hole filling
and the generate job."""
