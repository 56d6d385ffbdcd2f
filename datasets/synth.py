"""Random multi-object RGB-D scenes with exact ground truth.

A sample is a pure function of the settings, the object library and its seed: the seed is
split into independent streams for the scene layout, the lights, the background and the
sensor, so the same seed always gives the same bytes, in whichever process it is made.

Three placement modes:
- "table": objects rest on a textured table plane in one of their stable orientations
  (trimesh's quasi-static stable poses of the convex hull) with a random yaw; footprints
  never overlap, so objects never interpenetrate. The camera looks down at the table from a
  random azimuth, an elevation and a distance drawn from their ranges.
- "floating": objects float in the view frustum at random orientations; bounding spheres
  never overlap.
- "physics": objects and distractors are dropped in a random orientation over a disk of the
  table and settle with a rigid-body simulation (`kpgen.datasets.physics`), so they lean on
  and lie on each other; ``occluders`` more distractors fall between the camera and the pile.
  Slower (a simulation per scene) and needs pybullet.

``occlusion`` in [0,1] packs the objects tighter (table: a smaller part of the table;
floating: a smaller window of the image), which makes them hide each other more.
``arrangement`` "staged" (table only) sets the objects out as a person does for a camera,
as in YCB-Video: the tallest first, at the back, each next one as close in front of those
already there as it fits, so that they hide each other in part but seldom wholly.
"""

from dataclasses import asdict, dataclass, field, fields
from pathlib import Path

import cv2
import numpy as np
import trimesh
from scipy.spatial.transform import Rotation

from kpgen.constants import MAX_INSTANCES
from kpgen.errors import InputError
from kpgen.geometry import convex_outline, intrinsics, look_at, outlines_apart, pixel_rays, to_homogeneous
from kpgen.io import IMAGE_SUFFIXES
from kpgen.mesh import model_from_trimesh
from kpgen.timing import StageTimer
from kpgen.datasets.holefill import DEFAULT_METHOD as HOLEFILL_DEFAULT, METHODS as HOLEFILL_METHODS, fill_depth
from kpgen.datasets.sensor import SensorModel, apply_sensor, sensor_from_toml
from kpgen.datasets.shards import Sample, depth_to_mm
from kpgen.datasets.textures import procedural_image
from kpgen.render.renderer import Light
from kpgen.render.silhouette import mask_extent, silhouettes

# fx, fy, cx, cy, width, height
INTRINSICS = {
    "ycb": (1066.778, 1067.487, 312.9869, 241.3109, 640, 480),
    "linemod": (572.4114, 573.57043, 325.2611, 242.04899, 640, 480),
}
PLACEMENTS = ("table", "floating", "physics")
ARRANGEMENTS = ("scatter", "staged")
STAGING_CANDIDATES = 10  # free spots drawn per staged object, the one nearest its aim is taken
TABLE_SIZE_M = 2.4
DISTRACTORS = 32  # the pool of distractor shapes per dataset: enough that its sizes average out


@dataclass(frozen=True)
class SceneSettings:
    """Everything that shapes a scene; ranges are (low, high) and drawn uniformly.

    Lengths in metres, angles in degrees. ``intrinsics`` is "ycb" (YCB-Video's Kinect, the
    default), "linemod", or [fx, fy, cx, cy, width, height]. ``sensor`` names a
    `SensorModel` preset ("structured_light", "time_of_flight", "perfect") or a sensor TOML file
    (`kpgen sensor fit --out sensor.toml`). ``backgrounds``
    is a folder of images; procedural backgrounds when empty.
    """

    placement: str = "table"
    arrangement: str = "scatter"
    objects_per_scene: tuple = (3, 6)
    repeats: bool = True
    occlusion: float = 0.3
    distractors: tuple = (0, 3)
    occluders: tuple = (0, 0)
    camera_distance: tuple = (0.6, 1.5)
    elevation_deg: tuple = (25.0, 80.0)
    intrinsics: object = "ycb"
    lights: tuple = (1, 3)
    light_intensity: tuple = (0.3, 0.8)
    ambient: tuple = (0.25, 0.5)
    backgrounds: str = ""
    sensor: str = "structured_light"
    holefill: str = HOLEFILL_DEFAULT
    max_depth_m: float = 3.0

    def camera(self):
        """(K (3,3), width, height)."""
        values = INTRINSICS.get(self.intrinsics) if isinstance(self.intrinsics, str) else self.intrinsics
        if values is None or len(values) != 6:
            raise InputError(f"intrinsics must be one of {', '.join(INTRINSICS)} or [fx, fy, cx, cy, width, height]")
        fx, fy, cx, cy, width, height = values
        return intrinsics(fx, fy, cx, cy), int(width), int(height)

    @property
    def max_instances(self) -> int:
        return int(self.objects_per_scene[1])


def _kind(name: str, default) -> str:
    """What a setting holds, from its default: "bool", "int", "number", "text",
    "int pair", "number pair" or "intrinsics"."""
    if name == "intrinsics":
        return "intrinsics"
    if isinstance(default, tuple):
        return "int pair" if all(isinstance(v, int) for v in default) else "number pair"
    if isinstance(default, bool):
        return "bool"
    return {int: "int", float: "number", str: "text"}[type(default)]


_EXPECTED = {
    "bool": "true or false", "int": "an integer", "number": "a number", "text": "a string",
    "int pair": "a list of two integers [low, high]", "number pair": "a list of two numbers [low, high]",
    "intrinsics": f"one of {', '.join(repr(k) for k in INTRINSICS)} or a list [fx, fy, cx, cy, width, height]",
}


def _is_int(value) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _is_number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and np.isfinite(value)


def _converted(kind: str, value):
    """``value`` as the setting of ``kind`` holds it, or None when it is of the wrong type."""
    if kind == "bool":
        return value if isinstance(value, bool) else None
    if kind == "int":
        return value if _is_int(value) else None
    if kind == "number":
        return float(value) if _is_number(value) else None
    if kind == "text":
        return value if isinstance(value, str) else None
    if kind in ("int pair", "number pair"):
        if not isinstance(value, list) or len(value) != 2:
            return None
        if kind == "int pair":
            return tuple(value) if all(_is_int(v) for v in value) else None
        return tuple(float(v) for v in value) if all(_is_number(v) for v in value) else None
    if isinstance(value, str):  # intrinsics
        return value if value in INTRINSICS else None
    if (isinstance(value, list) and len(value) == 6 and all(_is_number(v) for v in value)
            and all(_is_int(v) for v in value[4:])):
        return tuple(float(v) for v in value[:4]) + tuple(value[4:])
    return None


def _shown(value) -> str:
    kind = {bool: "a boolean", int: "an integer", float: "a number", str: "a string", list: "a list",
            dict: "a table"}.get(type(value), type(value).__name__)
    text = repr(value)
    return f"{text[:60] + '...' if len(text) > 60 else text} ({kind})"


def settings_from_dict(values: dict, source="config") -> SceneSettings:
    """`SceneSettings` from a config table (a TOML file's, say); `InputError` naming the
    source and the key for an unknown key, a value of the wrong type (what was expected and
    what was found) or out of range."""
    if not isinstance(values, dict):
        raise InputError(f"scene settings must be a table of key = value, got {_shown(values)}", source)
    defaults = {f.name: f.default for f in fields(SceneSettings)}
    unknown = sorted(set(values) - set(defaults))
    if unknown:
        raise InputError(f"unknown scene settings {', '.join(unknown)}; known: {', '.join(sorted(defaults))}", source)
    converted = {}
    for key, value in values.items():
        kind = _kind(key, defaults[key])
        converted[key] = _converted(kind, value)
        if converted[key] is None:
            raise InputError(f"scene setting {key} must be {_EXPECTED[kind]}, got {_shown(value)}", source)
    settings = SceneSettings(**converted)
    validate(settings, source)
    return settings


def validate(settings: SceneSettings, source="config"):
    """`InputError` naming ``source`` and the setting whose value is out of range."""
    if settings.placement not in PLACEMENTS:
        raise InputError(f"placement {settings.placement!r} is not one of {', '.join(PLACEMENTS)}", source)
    low, high = settings.objects_per_scene
    if not 1 <= low <= high <= MAX_INSTANCES:
        raise InputError(f"objects_per_scene must be 1 <= low <= high <= {MAX_INSTANCES}", source)
    if not 0 <= settings.distractors[0] <= settings.distractors[1]:
        raise InputError("distractors must be 0 <= low <= high", source)
    if not 0 <= settings.occluders[0] <= settings.occluders[1]:
        raise InputError("occluders must be 0 <= low <= high", source)
    if settings.arrangement not in ARRANGEMENTS:
        raise InputError(f"arrangement {settings.arrangement!r} is not one of {', '.join(ARRANGEMENTS)}", source)
    if settings.arrangement == "staged" and settings.placement != "table":
        raise InputError("arrangement = 'staged' needs placement = 'table'", source)
    if settings.occluders[1] > 0 and settings.placement != "physics":
        raise InputError("occluders (distractors between the camera and the objects) need placement = 'physics'",
                         source)
    if not 0.0 <= settings.occlusion <= 1.0:
        raise InputError("occlusion must lie in [0, 1]", source)
    if not 0 < settings.camera_distance[0] <= settings.camera_distance[1]:
        raise InputError("camera_distance must be 0 < low <= high (m)", source)
    if not -90 < settings.elevation_deg[0] <= settings.elevation_deg[1] < 90:
        raise InputError("elevation_deg must be -90 < low <= high < 90 (degrees)", source)
    for name in ("lights", "light_intensity", "ambient"):
        if not 0 <= getattr(settings, name)[0] <= getattr(settings, name)[1]:
            raise InputError(f"{name} must be 0 <= low <= high", source)
    if settings.holefill not in HOLEFILL_METHODS:
        raise InputError(f"holefill {settings.holefill!r} is not one of {', '.join(HOLEFILL_METHODS)}", source)
    if not settings.max_depth_m > 0:
        raise InputError("max_depth_m must be > 0 (m)", source)
    if not isinstance(settings.intrinsics, str):
        fx, fy, _, _, width, height = settings.intrinsics
        if not (fx > 0 and fy > 0 and 0 < width <= 8192 and 0 < height <= 8192):
            raise InputError("intrinsics [fx, fy, cx, cy, width, height] need fx, fy > 0 and a width and height "
                             "of 1..8192 pixels", source)
    settings.camera()
    _sensor_model(settings.sensor, source)


def settings_dict(settings: SceneSettings) -> dict:
    return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(settings).items()}


def _sensor_model(name: str, source="config") -> SensorModel:
    """The preset ``name``, or the `sensor_from_toml` file ``name`` ends in .toml (as `kpgen
    sensor fit` writes it; the manifest records its path, so keep the file as it is while
    its dataset is made or resumed)."""
    if name.endswith(".toml"):
        return sensor_from_toml(name)
    presets = {"structured_light": SensorModel.structured_light, "time_of_flight": SensorModel.time_of_flight,
               "perfect": SensorModel.perfect}
    if name not in presets:
        raise InputError(f"sensor {name!r} is not one of {', '.join(presets)}, nor a sensor .toml file", source)
    return presets[name]()


# -- what is shared by all samples of a dataset -------------------------------------------


@dataclass
class SceneAssets:
    """Models and everything derived from them once per process: stable poses and
    distractors (made on first use), table tops and background images (the user's, or a
    pool of procedural ones). ``objects`` maps object id to `ObjectModel`."""

    objects: dict
    seed: int
    tables: list
    backgrounds: list
    distractors: dict = field(default_factory=dict)
    stable: dict = field(default_factory=dict)
    hulls: dict = field(default_factory=dict)
    footprints: dict = field(default_factory=dict)

    def distractor(self, index: int):
        """Distractor ``index`` of the pool of `DISTRACTORS`, made from the seed on first use."""
        if index not in self.distractors:
            self.distractors[index] = _distractor(np.random.default_rng([self.seed, 2, index]), index)
        return self.distractors[index]

    def hull(self, model) -> trimesh.Trimesh:
        """The convex hull of ``model``, computed on first use."""
        if id(model) not in self.hulls:
            self.hulls[id(model)] = trimesh.Trimesh(model.vertices, model.faces, process=False).convex_hull
        return self.hulls[id(model)]

    def footprint(self, model, rest: int) -> tuple:
        """((F,2) metres, counter-clockwise: the outline of ``model`` on the table in its stable
        pose ``rest``; its height there, m), computed for all its poses on first use."""
        if id(model) not in self.footprints:
            vertices = np.array(self.hull(model).vertices)
            found = []
            for T in self.stable_poses(model)[0]:
                points = vertices @ T[:3, :3].T + T[:3, 3]
                found.append((convex_outline(points[:, :2]), float(np.ptp(points[:, 2]))))
            self.footprints[id(model)] = found
        return self.footprints[id(model)][rest]

    def stable_poses(self, model):
        """(transforms (P,4,4), probabilities (P,)) that rest ``model`` on z = 0; computed on
        first use (a second or so for a detailed mesh), the same in every process."""
        if id(model) not in self.stable:
            transforms, probabilities = trimesh.poses.compute_stable_poses(self.hull(model), n_samples=1)
            self.stable[id(model)] = (transforms, probabilities / probabilities.sum())
        return self.stable[id(model)]


def make_assets(objects: dict, settings: SceneSettings, seed: int) -> SceneAssets:
    """The per-dataset pools, drawn from ``seed`` (so every process builds the same ones)."""
    rng = np.random.default_rng([seed, 1])
    tables = [_table(rng, i) for i in range(4)]
    backgrounds = _background_images(settings.backgrounds)
    if not backgrounds:
        _, width, height = settings.camera()
        backgrounds = [procedural_image(rng, height * 5 // 4, width * 5 // 4) for _ in range(12)]
    return SceneAssets(objects, seed, tables, backgrounds)


def _distractor(rng, index: int):
    """A primitive 3-15 cm across with colours from a procedural image mapped by position."""
    size = rng.uniform(0.03, 0.15)
    kind = index % 4
    if kind == 0:
        mesh = trimesh.creation.box(extents=rng.uniform(0.3, 1.0, 3) * size)
    elif kind == 1:
        mesh = trimesh.creation.cylinder(radius=size * rng.uniform(0.15, 0.5), height=size, sections=48)
    elif kind == 2:
        # round shapes coarse enough that the stable poses of their hulls take a fraction of a second
        mesh = trimesh.creation.icosphere(subdivisions=2, radius=size / 2)
    else:
        mesh = trimesh.creation.capsule(height=size * 0.6, radius=size * rng.uniform(0.15, 0.35), count=[12, 12])
    mesh = mesh.subdivide_to_size(size / 24, max_iter=6)
    image = procedural_image(rng, 256, 256)
    v = mesh.vertices - mesh.vertices.min(axis=0)
    uv = (v[:, :2] + v[:, 2:3] * 0.5) / max(float(np.ptp(v)), 1e-9)
    pixels = np.clip((uv * 255).astype(int), 0, 255)
    colors = np.column_stack([image[pixels[:, 1], pixels[:, 0]], np.full(len(v), 255)])
    mesh.visual = trimesh.visual.ColorVisuals(mesh, vertex_colors=colors.astype(np.uint8))
    return model_from_trimesh(mesh, f"distractor-{index}")


def _table(rng, index: int):
    """A square textured plane at z = 0, ``TABLE_SIZE_M`` across, facing +z."""
    h = TABLE_SIZE_M / 2
    vertices = np.array([[-h, -h, 0], [h, -h, 0], [h, h, 0], [-h, h, 0]], dtype=float)
    faces = np.array([[0, 1, 2], [0, 2, 3]])
    uv = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], dtype=float)
    kind = ("stripes", "tiles", "noise", "blobs")[index % 4]
    image = procedural_image(rng, 1024, 1024, kind)
    from PIL import Image

    visual = trimesh.visual.TextureVisuals(uv=uv, image=Image.fromarray(image))
    return model_from_trimesh(trimesh.Trimesh(vertices, faces, visual=visual, process=False), f"table-{index}")


def _background_images(folder: str) -> list:
    if not folder:
        return []
    path = Path(folder)
    if not path.is_dir():
        raise InputError("background folder not found", path)
    files = sorted(p for p in path.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
    images = [cv2.imread(str(p), cv2.IMREAD_COLOR) for p in files]
    images = [cv2.cvtColor(im, cv2.COLOR_BGR2RGB) for im in images if im is not None]
    if not images:
        raise InputError("no readable images (.png, .jpg, .bmp) in background folder", path)
    return images


# -- one scene ---------------------------------------------------------------------------


@dataclass
class Scene:
    """A sampled layout in the camera frame: object instances (id, model, 4x4 pose),
    other visible things (distractors, table) as (model, pose), and the camera."""

    objects: list
    others: list
    K: np.ndarray
    width: int
    height: int


def sample_scene(assets: SceneAssets, settings: SceneSettings, rng, timer=None) -> Scene:
    """Draw a scene layout; ``timer`` (a `StageTimer`) hears "physics", the settling."""
    K, width, height = settings.camera()
    ids = sorted(assets.objects)
    count = int(rng.integers(settings.objects_per_scene[0], settings.objects_per_scene[1] + 1))
    if not settings.repeats:
        count = min(count, len(ids))
    chosen = [int(i) for i in rng.choice(ids, size=count, replace=settings.repeats)]
    distractors = _drawn_distractors(assets, settings.distractors, rng)
    if settings.placement == "physics":
        occluders = _drawn_distractors(assets, settings.occluders, rng)
        distractors += occluders
    models = [assets.objects[i] for i in chosen] + distractors
    if settings.placement == "physics":
        with (timer or StageTimer())("physics"):
            poses, table = _physics_layout(assets, models, len(occluders), settings, K, width, height, rng)
        others = [(m, p) for m, p in zip(distractors, poses[count:])] + [table]
    elif settings.placement == "table":
        poses, table = _table_layout(assets, models, settings, K, width, height, rng)
        others = [(m, p) for m, p in zip(distractors, poses[count:])] + [table]
    else:
        poses = _floating_layout(models, settings, K, width, height, rng)
        others = [(m, p) for m, p in zip(distractors, poses[count:])]
    objects = [(i, assets.objects[i], p) for i, p in zip(chosen, poses[:count]) if p is not None]
    others = [(m, p) for m, p in others if p is not None]
    return Scene(objects, others, K, width, height)


def _drawn_distractors(assets: SceneAssets, counts: tuple, rng) -> list:
    """Models of a number in ``counts`` (low, high) of distractors drawn from the pool."""
    count = int(rng.integers(counts[0], counts[1] + 1))
    return [assets.distractor(int(i)) for i in rng.integers(0, DISTRACTORS, count)]


def _table_layout(assets, models, settings, K, width, height, rng):
    """Poses (camera frame) resting ``models`` on the table without overlap, and the table.

    The objects are packed into the part of the table the camera sees (an ellipse, longer
    along the line of sight as the view is foreshortened), scaled down to a size that grows
    with their footprints and shrinks with ``occlusion``; the camera backs off (within its
    distance range) until that fits. An object that finds no free spot widens the ellipse,
    up to the whole view; one that finds none even then is left out.
    """
    placed = []  # [model, world pose, footprint centre xy, footprint outline around it, height]
    for model in models:
        transforms, probabilities = assets.stable_poses(model)
        rest = int(rng.choice(len(transforms), p=probabilities))
        yaw = Rotation.from_euler("z", rng.uniform(0, 2 * np.pi)).as_matrix()
        world = to_homogeneous(yaw, np.zeros(3)) @ transforms[rest]
        outline, tall = assets.footprint(model, rest)
        outline = outline @ yaw[:2, :2].T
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


def _physics_layout(assets, models, occluders, settings, K, width, height, rng):
    """Poses (camera frame) of ``models`` poured onto the table and settled, and the table.

    The last ``occluders`` models fall on the camera's side of the pile, the others over a
    disk that fits the view at the drawn camera distance and shrinks with ``occlusion``.
    """
    from kpgen.datasets.physics import drop_poses, settle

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


def _floating_layout(models, settings, K, width, height, rng):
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


def sample_lights(settings: SceneSettings, rng) -> list:
    """Directional lights from above the camera's hemisphere and point lights near it."""
    lights = []
    for _ in range(int(rng.integers(settings.lights[0], settings.lights[1] + 1))):
        color = tuple(np.clip(1.0 + rng.normal(0, 0.08, 3), 0.7, 1.0))
        intensity = float(rng.uniform(*settings.light_intensity))
        if rng.random() < 0.6:
            direction = np.array([rng.uniform(-1, 1), rng.uniform(0.2, 1.0), rng.uniform(0.3, 1.0)])
            lights.append(Light("directional", tuple(direction / np.linalg.norm(direction)), color, intensity))
        else:
            position = rng.uniform([-1.0, -1.0, -0.2], [1.0, 0.2, 0.5])
            lights.append(Light("point", tuple(position), color, intensity))
    return lights


def background(assets: SceneAssets, width: int, height: int, rng) -> np.ndarray:
    """(H,W,3) uint8: a random crop of a random background (user or procedural), maybe mirrored."""
    image = assets.backgrounds[int(rng.integers(len(assets.backgrounds)))]
    scale = max(width / image.shape[1], height / image.shape[0]) * rng.uniform(1.0, 1.5)
    image = cv2.resize(image, (max(width, round(image.shape[1] * scale)), max(height, round(image.shape[0] * scale))))
    top = int(rng.integers(0, image.shape[0] - height + 1))
    left = int(rng.integers(0, image.shape[1] - width + 1))
    crop = image[top:top + height, left:left + width]
    return crop[:, ::-1] if rng.random() < 0.5 else crop


def visible_box(mask: np.ndarray) -> list:
    """[x, y, w, h] of a (H,W) bool mask; [-1, -1, -1, -1] when empty (as BOP)."""
    extent = mask_extent(mask)
    if extent is None:
        return [-1, -1, -1, -1]
    x0, y0, x1, y1 = extent
    return [x0, y0, x1 - x0 + 1, y1 - y0 + 1]


def render_sample(renderer, assets: SceneAssets, settings: SceneSettings, seed: int, timer=None) -> Sample:
    """The sample of ``seed``: scene, lit render, exact ground truth, sensor and filled depth."""
    timer = timer or StageTimer()
    scene_rng, light_rng, background_rng, sensor_rng = (
        np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(4))
    with timer("sampling"):
        scene = sample_scene(assets, settings, scene_rng, timer)
        lights = sample_lights(settings, light_rng)
        ambient = float(light_rng.uniform(*settings.ambient))
        backdrop = background(assets, scene.width, scene.height, background_rng)
    with timer("rendering"):
        instances = [(m, p) for _, m, p in scene.objects] + scene.others
        result = renderer.render(instances, scene.K, scene.width, scene.height, lit=True, lights=lights,
                                 ambient=ambient)
        alone = [shape.count for shape in silhouettes(renderer, [(m, p) for _, m, p in scene.objects],
                                                      scene.K, scene.width, scene.height)]
    with timer("sensor"):
        empty = result.depth == 0
        rgb = np.where(empty[..., None], backdrop, result.rgb)
        count = len(scene.objects)
        instance = np.where(result.instance <= count, result.instance, 0).astype(np.uint8)
        depth = apply_sensor(result.depth, _sensor_model(settings.sensor), sensor_rng, scene.K)
    with timer("hole_filling"):
        filled = fill_depth(depth, method=settings.holefill, max_depth=settings.max_depth_m)
    # visib_fract as BOP defines it: visible pixels over the whole silhouette, even the part
    # outside the image.
    masks = [instance == i for i in range(1, count + 1)]
    return Sample(
        rgb=rgb, depth=depth_to_mm(depth), depth_filled=depth_to_mm(filled), instance=instance,
        K=scene.K.astype(np.float32),
        obj_id=np.array([i for i, _, _ in scene.objects], dtype=np.int16),
        pose=np.array([p[:3] for _, _, p in scene.objects], dtype=np.float32).reshape(-1, 3, 4),
        visib_fract=np.array([m.sum() / a if a else 0.0 for m, a in zip(masks, alone)], dtype=np.float32),
        bbox_visib=np.array([visible_box(m) for m in masks], dtype=np.int32).reshape(-1, 4),
        seed=seed,
    )
