"""kpgen: SIFT-FPS keypoints, synthetic RGB-D data and an FFB6D trainer for 6D object pose."""

__version__ = "0.1.0"
