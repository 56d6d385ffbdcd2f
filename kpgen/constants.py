"""Limits and tolerances that several parts of kpgen share, named once."""

MIN_DIAMETER_M = 0.005  # the smallest object a mesh may be, m (`units="auto"` decides by it)
MAX_DIAMETER_M = 5.0  # the largest, m
MAX_OBJECT_ID = 255  # object ids run 1..255: they label masks and classes stored as uint8
MAX_INSTANCES = 255  # instances per frame: the instance map is uint8, 0 = background
VISIB_TOLERANCE_MM = 20.0  # a rendered pixel of an instance counts as visible unless a depth
#                            reading lies this much in front of it (BOP's calc_gt_info uses 15)
ROTATION_TOLERANCE = 0.02  # most |R R^T - I| of a rotation read from a file (BOP rounds to ~1e-3)
