"""Viewpoint sampling and offscreen rendering (pyrender over EGL or OSMesa)."""
