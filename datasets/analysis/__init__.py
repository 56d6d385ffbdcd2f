"""Analysis of datasets and real frames: statistics, the sensor fit, fit-config and the keypoint
check."""
