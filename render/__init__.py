"""Offscreen rendering (pyrender over EGL or OSMesa): the renderer, shading, silhouettes."""
