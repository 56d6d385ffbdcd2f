"""File formats of other tools (BOP, PLY, COCO, YCB-Video, LineMOD): load and save, no rendering,
no jobs."""
