"""SIFT-FPS keypoint selection: viewpoints, appearance, detection, lifting, FPS, the select job,
its files and contact sheet (docs/design.md, "Keypoint files")."""
