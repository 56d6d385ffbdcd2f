"""Random multi-object RGB-D scenes with exact ground truth.

A sample is a pure function of the settings, the object library and its seed: the seed is
split into independent streams for the scene layout, the lights, the background and the
sensor, so the same seed always gives the same bytes, in whichever process it is made.
Where the objects go is `kpgen.datasets.synth.placement`'s.
"""

from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import trimesh
from PIL import Image

from kpgen.datasets.store.shards import Sample, depth_to_mm
from kpgen.datasets.synth.holefill import fill_depth
from kpgen.datasets.synth.placement import floating_layout, physics_layout, table_layout
from kpgen.datasets.synth.sensor import apply_sensor
from kpgen.datasets.synth.settings import ENVIRONMENTS, SceneSettings, sensor_model
from kpgen.datasets.synth.photo import photograph, sample_look
from kpgen.datasets.synth.rooms import random_room, room_environment
from kpgen.datasets.synth.textures import MATERIALS, procedural_image
from kpgen.errors import InputError
from kpgen.geometry import convex_outline, mask_extent
from kpgen.io import IMAGE_SUFFIXES
from kpgen.mesh import model_from_trimesh
from kpgen.render.environment import load_environments
from kpgen.render.silhouette import silhouettes
from kpgen.timing import StageTimer

TABLE_SIZE_M = 2.4
DISTRACTORS = 32  # the pool of distractor shapes per dataset: enough that its sizes average out
ROOMS = 16  # the pool of procedural rooms per dataset


# -- what is shared by all samples of a dataset -------------------------------------------


@dataclass
class SceneAssets:
    """Models and everything derived from them once per process: stable poses, distractors
    and surroundings (made on first use), table tops and background images (the user's, or
    a pool of procedural ones). ``objects`` maps object id to `ObjectModel`; ``environments``
    the user's `Environment`s (empty: procedural rooms, or none under "uniform")."""

    objects: dict
    seed: int
    tables: list
    backgrounds: list
    environments: list
    rooms: bool
    distractors: dict = field(default_factory=dict)
    stable: dict = field(default_factory=dict)
    hulls: dict = field(default_factory=dict)
    footprints: dict = field(default_factory=dict)
    made_rooms: dict = field(default_factory=dict)

    def surroundings_count(self) -> int:
        """How many surroundings a scene draws from (0: plain ambient light)."""
        return ROOMS if self.rooms else len(self.environments)

    def surroundings(self, index: int) -> tuple:
        """(`Environment`, `Room` or None) number ``index``; a room is made from the seed on first use."""
        if not self.rooms:
            return self.environments[index], None
        if index not in self.made_rooms:
            room = random_room(np.random.default_rng([self.seed, 3, index]))
            self.made_rooms[index] = (room_environment(room), room)
        return self.made_rooms[index]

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
    tables = [_table(image, i) for i, image in enumerate(_table_images(settings.tables, rng))]
    backgrounds = _images(settings.backgrounds, "background")
    rooms = settings.environments == "rooms"
    environments = [] if settings.environments in ENVIRONMENTS else load_environments(settings.environments)
    if not backgrounds and not rooms and not environments:
        _, width, height = settings.camera()
        backgrounds = [procedural_image(rng, height * 5 // 4, width * 5 // 4) for _ in range(12)]
    return SceneAssets(objects, seed, tables, backgrounds, environments, rooms)


def _distractor(rng, index: int):
    """A primitive 3-15 cm across, textured with a procedural image mapped by position (a
    texture, not vertex colours: the few hundred triangles of the primitive are enough)."""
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
    image = procedural_image(rng, 256, 256)
    v = mesh.vertices - mesh.vertices.min(axis=0)
    uv = (v[:, :2] + v[:, 2:3] * 0.5) / max(float(np.ptp(v)), 1e-9)
    mesh.visual = trimesh.visual.TextureVisuals(uv=uv, image=Image.fromarray(image))
    return model_from_trimesh(mesh, f"distractor-{index}")


def _table_images(tables: str, rng) -> list:
    """(T,T,3) uint8 table tops: two of each procedural material, four patterns, or the photos
    of the folder ``tables``."""
    if tables == "materials":
        return [procedural_image(rng, 1024, 1024, kind) for kind in MATERIALS for _ in range(2)]
    if tables == "patterns":
        return [procedural_image(rng, 1024, 1024, kind) for kind in ("stripes", "tiles", "noise", "blobs")]
    return _images(tables, "table")


def _table(image: np.ndarray, index: int):
    """A square plane at z = 0, ``TABLE_SIZE_M`` across, facing +z, showing ``image``."""
    h = TABLE_SIZE_M / 2
    vertices = np.array([[-h, -h, 0], [h, -h, 0], [h, h, 0], [-h, h, 0]], dtype=float)
    faces = np.array([[0, 1, 2], [0, 2, 3]])
    uv = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], dtype=float)
    visual = trimesh.visual.TextureVisuals(uv=uv, image=Image.fromarray(image))
    return model_from_trimesh(trimesh.Trimesh(vertices, faces, visual=visual, process=False), f"table-{index}")


def _images(folder: str, what: str) -> list:
    """The readable images (H,W,3) uint8 RGB of ``folder`` (none when it is empty text)."""
    if not folder:
        return []
    path = Path(folder)
    if not path.is_dir():
        raise InputError(f"{what} folder not found", path)
    files = sorted(p for p in path.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
    images = [cv2.imread(str(p), cv2.IMREAD_COLOR) for p in files]
    images = [cv2.cvtColor(im, cv2.COLOR_BGR2RGB) for im in images if im is not None]
    if not images:
        raise InputError(f"no readable images (.png, .jpg, .bmp) in {what} folder", path)
    return images


# -- one scene ---------------------------------------------------------------------------


@dataclass
class Scene:
    """A sampled layout in the camera frame: object instances (id, model, 4x4 pose),
    other visible things (distractors, table) as (model, pose), the camera, and ``support``
    the table's (4,4) pose (its +z up), None for floating objects."""

    objects: list
    others: list
    K: np.ndarray
    width: int
    height: int
    support: np.ndarray | None = None


def sample_scene(assets: SceneAssets, settings: SceneSettings, rng, timer=None) -> Scene:
    """Draw a scene layout; ``timer`` (a `StageTimer`) hears "physics", the settling."""
    K, width, height = settings.camera()
    chosen = drawn_objects(assets, settings, rng)
    count = len(chosen)
    distractors = drawn_distractors(assets, settings.distractors, rng)
    if settings.placement == "physics":
        occluders = drawn_distractors(assets, settings.occluders, rng)
        distractors += occluders
    models = [assets.objects[i] for i in chosen] + distractors
    table = None
    if settings.placement == "physics":
        with (timer or StageTimer())("physics"):
            poses, table = physics_layout(assets, models, len(occluders), settings, K, width, height, rng)
    elif settings.placement == "table":
        poses, table = table_layout(assets, models, settings, K, width, height, rng)
    else:
        poses = floating_layout(models, settings, K, width, height, rng)
    others = [(m, p) for m, p in zip(distractors, poses[count:])] + ([table] if table else [])
    objects = [(i, assets.objects[i], p) for i, p in zip(chosen, poses[:count]) if p is not None]
    others = [(m, p) for m, p in others if p is not None]
    return Scene(objects, others, K, width, height, None if table is None else table[1])


def drawn_objects(assets: SceneAssets, settings: SceneSettings, rng) -> list:
    """Library object ids of one scene: a number in ``objects_per_scene`` of them (at most the
    library's size without ``repeats``), drawn with or without repeats."""
    ids = sorted(assets.objects)
    count = int(rng.integers(settings.objects_per_scene[0], settings.objects_per_scene[1] + 1))
    if not settings.repeats:
        count = min(count, len(ids))
    return [int(i) for i in rng.choice(ids, size=count, replace=settings.repeats)]


def drawn_distractors(assets: SceneAssets, counts: tuple, rng) -> list:
    """Models of a number in ``counts`` (low, high) of distractors drawn from the pool."""
    count = int(rng.integers(counts[0], counts[1] + 1))
    return [assets.distractor(int(i)) for i in rng.integers(0, DISTRACTORS, count)]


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
    """The sample of ``seed``: scene, photographed render, exact ground truth, sensor and
    filled depth."""
    timer = timer or StageTimer()
    scene_rng, light_rng, background_rng, sensor_rng, camera_rng = (
        np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(5))
    with timer("sampling"):
        scene = sample_scene(assets, settings, scene_rng, timer)
        instances = [(m, p) for _, m, p in scene.objects] + scene.others
        look = sample_look(assets, settings, scene, [m for m, _ in instances], light_rng)
        backdrop = background(assets, scene.width, scene.height, background_rng) if assets.backgrounds else None
    with timer("rendering"):
        result = renderer.render(instances, scene.K, scene.width, scene.height)
        alone = [shape.count for shape in silhouettes(renderer, [(m, p) for _, m, p in scene.objects],
                                                      scene.K, scene.width, scene.height)]
    rgb = photograph(renderer, settings, instances, result, scene.K, look, backdrop, camera_rng, timer)
    with timer("sensor"):
        count = len(scene.objects)
        instance = np.where(result.instance <= count, result.instance, 0).astype(np.uint8)
        depth = apply_sensor(result.depth, sensor_model(settings.sensor), sensor_rng, scene.K)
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
