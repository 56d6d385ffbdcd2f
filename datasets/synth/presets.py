"""Scene settings named after the real test sets they imitate (`kpgen scenes generate --preset`).

Each preset is a table of `SceneSettings` keys; a config file's keys override it. The
figures they aim at (share of instances below 0.9 and 0.5 visible, median camera-to-object
distance, instances per frame) are those of the test set's real frames.
"""

from kpgen.errors import InputError

PRESETS = {
    # LM-O test scene 2: 8 objects in a tight pile on a table, a Kinect at about 1 m (the ground
    # truth of its frames: 0.30-1.45 m, median 0.95 m). Low views and occluders in front give its
    # occlusion: 96 scenes of the LM-O ape, can and duck (seed 5, bench_presets.py) had 53 % of
    # the instances below 0.9 visible (LM-O: 54 %), 23 % below 0.5 (18 %), median distance
    # 0.95 m (0.95), 7.6 instances per frame (7.6); 32 scenes at half size of another dataset
    # (seed 7) 46 % and 17 %.
    "lmo": {
        "placement": "physics", "intrinsics": "linemod", "objects_per_scene": [7, 8], "repeats": True,
        "occlusion": 1.0, "distractors": [1, 3], "occluders": [4, 6], "camera_distance": [0.8, 1.1],
        "elevation_deg": [20.0, 50.0],
    },
    # YCB-Video: a few household objects set out side by side on a table, a Kinect at about
    # 1 m, 35 degrees above the table (the five ycbv_mini frames: 4 objects each, 50 % of the
    # instances below 0.9 visible, none below 0.5, median distance 1.03 m). Staged, as
    # people set them out for the camera: the tall ones at the back hide in part behind
    # those in front, seldom wholly. On 96 scenes of their four objects (seed 5,
    # bench_presets.py) 45 % were below 0.9 and 3 % below 0.5, median distance 1.02 m, 4.0
    # instances per frame. Views at 20-40 degrees, a little lower than the real 35: higher
    # views hide less.
    "ycbv": {
        "placement": "table", "arrangement": "staged", "intrinsics": "ycb", "objects_per_scene": [4, 5],
        "repeats": False, "occlusion": 1.0, "distractors": [0, 2], "camera_distance": [0.85, 1.2],
        "elevation_deg": [20.0, 40.0],
    },
}


def preset(name: str) -> dict:
    """The settings table of preset ``name``; `InputError` naming the known ones otherwise."""
    if name not in PRESETS:
        raise InputError(f"unknown scene preset {name!r}; known: {', '.join(sorted(PRESETS))}")
    return dict(PRESETS[name])
