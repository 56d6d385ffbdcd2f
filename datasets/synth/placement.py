"""Where the objects of a scene go; each layout returns camera-frame poses.

Three placement modes:
- "table": objects rest on a textured table plane in one of their stable orientations
  (trimesh's quasi-static stable poses of the convex hull) with a random yaw; footprints
  never overlap, so objects never interpenetrate. The camera looks down at the table from a
  random azimuth, an elevation and a distance drawn from their ranges.
- "floating": objects float in the view frustum at random orientations; bounding spheres
  never overlap.
- "physics": objects and distractors are dropped in a random orientation over a disk of the
  table and settle with a rigid-body simulation (`kpgen.datasets.synth.physics`), so they lean on
  and lie on each other; ``occluders`` more distractors fall between the camera and the pile.
  Slower (a simulation per scene) and needs pybullet.

``occlusion`` in [0,1] packs the objects tighter (table: a smaller part of the table;
floating: a smaller window of the image), which makes them hide each other more.
``arrangement`` "staged" (table only) sets the objects out as a person does for a camera,
as in YCB-Video: the tallest first, at the back, each next one as close in front of those
already there as it fits, so that they hide each other in part but seldom wholly.
"""

import numpy as np
from scipy.spatial.transform import Rotation

from kpgen.geometry import look_at, outlines_apart, pixel_rays, to_homogeneous

STAGING_CANDIDATES = 10  # free spots drawn per staged object, the one nearest its aim is taken


def table_layout(assets, models, settings, K, width, height, rng):
    """Poses (camera frame) resting ``models`` on the table without overlap, and the table.

    The objects are packed into the part of the table the camera sees (an ellipse, longer
    along the line of sight as the view is foreshortened), scaled down to a size that grows
    with their footprints and shrinks with ``occlusion``; the camera backs off (within its
    distance range) until that fits. An object that finds no free spot widens the ellipse,
    up to the whole view; one that finds none even then is left out.
    """
    placed = []  # [model, world pose, footprint centre xy, footprint outline around it, height]
    for model in models:
        world, outline, tall = resting_pose(assets, model, rng)
        centre = (outline.max(axis=0) + outline.min(axis=0)) / 2
        placed.append([model, world, centre, outline - centre, tall])
    radii = np.array([np.linalg.norm(p[3], axis=1).max() for p in placed])
    packing = max(radii.max(), np.sqrt((radii ** 2).sum()) * (2.2 - 1.8 * settings.occlusion))
    elevation = np.radians(rng.uniform(*settings.elevation_deg))
    azimuth = rng.uniform(0, 2 * np.pi)
    towards = np.array([np.cos(azimuth), np.sin(azimuth)])  # on the table, from the pile to the camera
    # per metre of camera distance: the seen table's half-width, and its half-depth (foreshortened)
    half_width = 0.8 * width / 2 / K[0, 0]
    half_depth = 0.8 * height / 2 / K[1, 1] / max(np.sin(elevation), 0.4)
    low, high = settings.camera_distance
    distance = float(np.clip(max(rng.uniform(low, high), packing / half_width), low, high))
    axes = distance * np.column_stack([[-towards[1], towards[0]], towards]) * [half_width, half_depth]
    scale = min(1.0, packing / (half_width * distance))
    outlines = [None] * len(placed)  # on the table, once placed
    staged = settings.arrangement == "staged"
    for k in np.argsort([-p[4] for p in placed], kind="stable") if staged else range(len(placed)):
        model, world, centre, outline, _ = placed[k]
        aim = _staging_aim(outlines, outline, towards, scale * axes[:, 1]) if staged else None
        spot, scale = _free_spot(outlines, outline, axes, scale, rng, aim)
        if spot is not None:
            world[:2, 3] += spot - centre
            outlines[k] = outline + spot
    target = np.array([*rng.uniform(-0.1, 0.1, 2) * scale * half_width * distance, 0.02])
    eye = target + distance * np.array([np.cos(elevation) * np.cos(azimuth),
                                        np.cos(elevation) * np.sin(azimuth), np.sin(elevation)])
    camera = look_at(eye, target, up=(0, 0, 1))
    poses = [None if o is None else camera @ p[1] for p, o in zip(placed, outlines)]
    table = assets.tables[int(rng.integers(len(assets.tables)))]
    return poses, (table, camera)


def resting_pose(assets, model, rng) -> tuple:
    """(world pose (4,4) resting ``model`` on z = 0 in one of its stable poses, drawn by their
    probabilities, turned by a random yaw; its footprint outline (F,2) m about its origin;
    its height there, m)."""
    transforms, probabilities = assets.stable_poses(model)
    rest = int(rng.choice(len(transforms), p=probabilities))
    yaw = Rotation.from_euler("z", rng.uniform(0, 2 * np.pi)).as_matrix()
    outline, tall = assets.footprint(model, rest)
    return to_homogeneous(yaw, np.zeros(3)) @ transforms[rest], outline @ yaw[:2, :2].T, tall


def _staging_aim(outlines: list, outline: np.ndarray, towards: np.ndarray, back: np.ndarray) -> np.ndarray:
    """(2,) metres: where a staged object of ``outline`` (F,2) would best stand: one footprint
    radius in front of (``towards`` the camera from) the middle of the ``outlines`` placed so
    far (None for those not yet placed); for the first, ``back``, the far end of the table seen."""
    others = [o for o in outlines if o is not None]
    if not others:
        return -back
    return np.mean([o.mean(axis=0) for o in others], axis=0) + towards * np.linalg.norm(outline, axis=1).max()


def _free_spot(outlines: list, outline: np.ndarray, axes: np.ndarray, scale: float, rng, aim=None, tries=50,
               growth=1.1) -> tuple:
    """(spot (2,) metres or None, scale): a point drawn uniformly in the ellipse of semi-axes
    ``scale`` x the columns of ``axes`` (2,2) metres where ``outline`` (F,2), moved there,
    stays 1 mm clear of ``outlines`` (None for those not placed). With an ``aim`` (2,), the
    one nearest it of `STAGING_CANDIDATES` such points. The scale grows by ``growth`` after
    ``tries`` draws that found none, up to 1; None when even that ellipse is full."""
    others = [o for o in outlines if o is not None]
    while True:
        found = []
        for _ in range(tries):
            angle = rng.uniform(0, 2 * np.pi)
            candidate = scale * np.sqrt(rng.random()) * axes @ [np.cos(angle), np.sin(angle)]
            if all(outlines_apart(outline + candidate, other, 1e-3) for other in others):
                found.append(candidate)
                if aim is None or len(found) == STAGING_CANDIDATES:
                    break
        if found:
            return (found[0] if aim is None else min(found, key=lambda c: np.linalg.norm(c - aim))), scale
        if scale >= 1.0:
            return None, scale
        scale = min(scale * growth, 1.0)


def physics_layout(assets, models, occluders, settings, K, width, height, rng):
    """Poses (camera frame) of ``models`` poured onto the table and settled, and the table.

    The last ``occluders`` models fall on the camera's side of the pile, the others over a
    disk that fits the view at the drawn camera distance and shrinks with ``occlusion``.
    """
    from kpgen.datasets.synth.physics import drop_poses, settle

    elevation = np.radians(rng.uniform(*settings.elevation_deg))
    azimuth = rng.uniform(0, 2 * np.pi)
    distance = rng.uniform(*settings.camera_distance)
    radii = np.array([m.radius for m in models])
    packing = max(radii.max(), np.sqrt((radii ** 2).sum()) * (1.2 - settings.occlusion))
    disk = min(packing, 0.8 * min(width / K[0, 0], height / K[1, 1]) / 2 * distance)
    angles = rng.uniform(0, 2 * np.pi, len(models))
    spots = disk * np.sqrt(rng.random(len(models)))[:, None] * np.column_stack([np.cos(angles), np.sin(angles)])
    towards = np.array([np.cos(azimuth), np.sin(azimuth)])
    for k in range(len(models) - occluders, len(models)):
        spots[k] = towards * disk * rng.uniform(0.7, 1.2) + towards[::-1] * [-1, 1] * disk * rng.uniform(-0.5, 0.5)
    rotations = [Rotation.random(random_state=rng).as_matrix() for _ in models]
    world = settle(models, drop_poses(models, rotations, spots))
    target = np.array([*rng.uniform(-0.1, 0.1, 2) * disk, 0.02])
    eye = target + distance * np.array([np.cos(elevation) * np.cos(azimuth),
                                        np.cos(elevation) * np.sin(azimuth), np.sin(elevation)])
    camera = look_at(eye, target, up=(0, 0, 1))
    table = assets.tables[int(rng.integers(len(assets.tables)))]
    return [None if w is None else camera @ w for w in world], (table, camera)


def floating_layout(models, settings, K, width, height, rng):
    """Poses in the view frustum at random orientations whose bounding spheres do not meet."""
    window = 1.0 - 0.6 * settings.occlusion
    spheres, poses = [], []
    for model in models:
        pose = None
        for _ in range(200):
            z = rng.uniform(*settings.camera_distance)
            uv = np.array([width, height]) * (0.5 + (rng.random(2) - 0.5) * window)
            centre = pixel_rays(K, uv[None])[0] * z
            if all(np.linalg.norm(centre - c) >= model.radius + r for c, r in spheres):
                R = Rotation.random(random_state=rng).as_matrix()
                pose = to_homogeneous(R, centre - R @ model.center)
                spheres.append((centre, model.radius))
                break
        poses.append(pose)
    return poses
