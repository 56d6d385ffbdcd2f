"""Objects rendered into the frames of a real RGB-D dataset (``into = REAL_DS``): FFB6D's
"fused" training data, made depth-consistent.

Each sample draws one frame of an imported real dataset (`kpgen shards from-ycbv`, ...). Its
support plane is fitted to the hole-filled depth of the pixels of no annotated instance
(`kpgen.geometry.support_plane`); the library objects and distractors stand on it in their
stable poses, at free spots of the view that no real annotated object covers. The real
colour and depth are the background: a rendered pixel shows only where the object is nearer
the camera than the real surface there (up to `CONTACT_M` behind it, so that objects stand
on the plane), so real surfaces in front hide the objects and the masks, visib_fract and
boxes count those real occluders. The objects are shaded as in synthetic scenes and cast
their shadows and ambient occlusion onto the real surfaces (computed over the frame's
depth). The frame's own annotated objects keep their labels (``into_objects =
"labelled"``, for objects the library holds by name) or are left unlabelled as part of the
background (``"background"``).
"""

import cv2
import numpy as np

from kpgen.datasets.store.shards import Sample, depth_to_mm, mm_to_depth
from kpgen.datasets.synth.camera import apply_camera, camera_model
from kpgen.datasets.synth.holefill import fill_depth
from kpgen.datasets.synth.paint import painted_albedo
from kpgen.datasets.synth.photo import sample_look, shadow_maps
from kpgen.datasets.synth.placement import resting_pose
from kpgen.datasets.synth.scene import Scene, drawn_distractors, drawn_objects, visible_box
from kpgen.datasets.synth.sensor import apply_sensor
from kpgen.datasets.synth.settings import REAL_INSTANCES, open_real, sensor_model
from kpgen.errors import InputError
from kpgen.geometry import outlines_apart, support_plane, to_homogeneous
from kpgen.render.environment import linear_to_srgb, srgb_to_linear
from kpgen.render.occlusion import ambient_occlusion
from kpgen.render.shading import relative_lighting, shade, surfels
from kpgen.render.silhouette import silhouettes
from kpgen.timing import StageTimer

CONTACT_M = 0.01  # a rendered surface this far behind the real one still shows (objects touch the plane)
CLEARANCE_PX = 12  # new objects stand this far from real annotated objects in the image
SPOT_TRIES = 40
PLANE_TRIES = 8  # frames drawn before giving up on finding a support plane


class RealFrames:
    """The frames of a real dataset to render into, their support planes found on first use,
    and ``labels``: real object id -> library object id (for ``into_objects = "labelled"``)."""

    def __init__(self, folder, library_names: dict, objects: str):
        self.dataset = open_real(folder)
        self.objects = objects
        self.planes = {}
        self.labels = {}
        if objects == "labelled":
            ids = {name: i for i, name in library_names.items()}
            missing = [o["name"] for o in self.dataset.objects if o.get("name") not in ids]
            if missing:
                raise InputError(f"into_objects = 'labelled' needs the real frames' objects in the library, by name; "
                                 f"missing: {', '.join(sorted(map(str, missing)))}", self.dataset.folder)
            self.labels = {o["id"]: ids[o["name"]] for o in self.dataset.objects}

    def __len__(self) -> int:
        return len(self.dataset)

    def frame(self, index: int) -> Sample:
        return self.dataset[index]

    def plane(self, index: int, frame: Sample):
        """(camera-from-plane (4,4), +z up out of the plane, origin on it) of frame ``index``, or None."""
        if index not in self.planes:
            found = support_plane(mm_to_depth(frame.depth_filled), frame.K.astype(float), frame.instance == 0,
                                  seed=index)
            self.planes[index] = None if found is None else _plane_pose(*found)
        return self.planes[index]


def _plane_pose(normal: np.ndarray, point: np.ndarray) -> np.ndarray:
    """(4,4) camera-from-plane pose: +z along ``normal`` (3,), origin at ``point`` (3,)."""
    helper = np.array([1.0, 0, 0]) if abs(normal[0]) < 0.9 else np.array([0, 1.0, 0])
    x = np.cross(helper, normal)
    x /= np.linalg.norm(x)
    return to_homogeneous(np.column_stack([x, np.cross(normal, x), normal]), point)


def into_scene(assets, settings, real: RealFrames, rng):
    """(`Scene` on a drawn real frame's support plane, that frame's index, the frame)."""
    for _ in range(PLANE_TRIES):
        index = int(rng.integers(len(real)))
        frame = real.frame(index)
        plane = real.plane(index, frame)
        if plane is not None:
            break
    else:
        raise InputError(f"into: no support plane found in {PLANE_TRIES} frames drawn (the frames must show the "
                         f"surface the objects stand on)", real.dataset.folder)
    K = frame.K.astype(np.float64)
    height, width = frame.depth.shape
    chosen = drawn_objects(assets, settings, rng)
    distractors = drawn_distractors(assets, settings.distractors, rng)
    models = [assets.objects[i] for i in chosen] + distractors
    poses = _on_plane(assets, models, plane, frame, K, rng)
    objects = [(i, assets.objects[i], p) for i, p in zip(chosen, poses) if p is not None]
    others = [(m, p) for m, p in zip(distractors, poses[len(chosen):]) if p is not None]
    return Scene(objects, others, K, width, height, plane), index, frame


def _on_plane(assets, models, plane: np.ndarray, frame: Sample, K: np.ndarray, rng) -> list:
    """Camera-frame poses of ``models`` resting on the plane (camera-from-plane (4,4)) at
    spots seen in ``frame`` away from its annotated objects and from each other; None for a
    model that finds no spot."""
    height, width = frame.depth.shape
    taken = cv2.dilate((frame.instance > 0).astype(np.uint8), np.ones((2 * CLEARANCE_PX + 1,) * 2, np.uint8)) > 0
    real_depth = mm_to_depth(frame.depth_filled)
    normal, origin = plane[:3, 2], plane[:3, 3]
    plane_from_camera = np.linalg.inv(plane)
    outlines, poses = [], []
    for model in models:
        world, outline, _ = resting_pose(assets, model, rng)
        pose = None
        for _ in range(SPOT_TRIES):
            u, v = rng.uniform(0.1 * width, 0.9 * width), rng.uniform(0.2 * height, 0.95 * height)
            ray = np.linalg.solve(K, [u, v, 1.0])
            t = (normal @ origin) / (normal @ ray)
            row, col = int(v), int(u)
            if t <= 0 or taken[row, col] or abs(real_depth[row, col] - t * ray[2]) > 0.03:
                continue  # behind the camera, on a real object, or where something else stands
            spot = (plane_from_camera @ np.append(t * ray, 1.0))[:2]
            placed = outline + spot
            if all(outlines_apart(placed, other, 5e-3) for other in outlines):
                outlines.append(placed)
                world[:2, 3] += spot
                pose = plane @ world
                break
        poses.append(pose)
    return poses


def render_into(renderer, assets, settings, real: RealFrames, seed: int, timer=None) -> Sample:
    """The sample of ``seed``: objects on a real frame's support plane, composited by depth."""
    timer = timer or StageTimer()
    scene_rng, light_rng, sensor_rng, camera_rng = (np.random.default_rng(s) for s in
                                                    np.random.SeedSequence(seed).spawn(4))
    with timer("sampling"):
        scene, index, frame = into_scene(assets, settings, real, scene_rng)
        instances = [(m, p) for _, m, p in scene.objects] + scene.others
        look = sample_look(assets, settings, scene, [m for m, _ in instances], light_rng)
    K, width, height = scene.K, scene.width, scene.height
    real_depth = mm_to_depth(frame.depth_filled)
    with timer("rendering"):
        rendered = renderer.render(instances, K, width, height)
        alone = [s.count for s in silhouettes(renderer, [(m, p) for _, m, p in scene.objects], K, width, height)]
    shows = (rendered.depth > 0) & ((real_depth <= 0) | (rendered.depth < real_depth + CONTACT_M))
    depth = np.where(shows, rendered.depth, real_depth).astype(np.float32)
    with timer("shading"):
        rgb = _composite(renderer, settings, instances, rendered, depth, real_depth, shows, frame, look, camera_rng,
                         timer)
    with timer("sensor"):
        sensed = apply_sensor(depth, sensor_model(settings.sensor), sensor_rng, K)
        sensor = np.where(shows, sensed, mm_to_depth(frame.depth))
    with timer("hole_filling"):
        filled = fill_depth(sensor, method=settings.holefill, max_depth=settings.max_depth_m)
    return _labelled(frame, real, scene, rendered.instance, shows, alone, rgb, sensor, filled, seed)


def _composite(renderer, settings, instances, rendered, depth, real_depth, shows, frame, look, rng,
               timer) -> np.ndarray:
    """(H,W,3) uint8: the rendered objects shaded where they show, the real photo elsewhere
    darkened by the objects' shadows and ambient occlusion; ``depth`` (H,W) m the composite,
    ``real_depth`` the frame's filled depth."""
    K = frame.K.astype(np.float64)
    surface = surfels(depth, K)
    visibility = shadow_maps(renderer, settings, instances, look, surface, depth.shape, rng, timer)
    occlusion = added = None
    if settings.ambient_occlusion > 0:
        with timer("occlusion"):
            radius, strength = settings.occlusion_radius_m, settings.ambient_occlusion
            occlusion = ambient_occlusion(depth, K, radius, strength)
            before = ambient_occlusion(real_depth, K, radius, strength)
            added = np.minimum(1.0, occlusion / np.maximum(before, 1e-3))  # what the objects add to the photo's own
    albedo = painted_albedo(rendered, K, [pose for _, pose in instances], look.paints)
    radiance = shade(albedo, surface, look.lights, look.ambient, rendered.instance, look.surfaces, visibility,
                     occlusion)
    darkening = relative_lighting(surface, look.lights, look.ambient.level, visibility, added)
    photo = srgb_to_linear(frame.rgb)
    photo[surface.rows, surface.cols] *= darkening.T
    # the camera meters the whole composite (so the objects are exposed as the real scene is),
    # but only the objects take its output: the photo has been through a camera already
    objects = apply_camera(linear_to_srgb(np.where(shows[..., None], radiance, photo)),
                           camera_model(settings.colour_camera), rng)
    return np.where(shows[..., None], objects, linear_to_srgb(photo))


def _labelled(frame, real, scene, rendered_instance, shows, alone, rgb, sensor, filled, seed) -> Sample:
    """The `Sample`: rendered objects first (ids 1..n), then the frame's annotated instances
    when they keep their labels, each with what still shows of it."""
    count = len(scene.objects)
    instance = np.where(shows & (rendered_instance <= count), rendered_instance, 0).astype(np.uint8)
    masks = [instance == i for i in range(1, count + 1)]
    visib = [m.sum() / a if a else 0.0 for m, a in zip(masks, alone)]
    ids = [i for i, _, _ in scene.objects]
    poses = [p[:3] for _, _, p in scene.objects]
    if real.objects == "labelled":
        if len(frame.obj_id) > REAL_INSTANCES:
            raise InputError(f"into: frame has {len(frame.obj_id)} annotated instances, more than {REAL_INSTANCES}",
                             real.dataset.folder)
        for k, (obj, pose, fraction) in enumerate(zip(frame.obj_id, frame.pose, frame.visib_fract), start=1):
            before = frame.instance == k
            after = before & ~shows
            instance[after] = len(ids) + 1
            masks.append(after)
            visib.append(float(fraction) * after.sum() / before.sum() if before.any() else 0.0)
            ids.append(real.labels[int(obj)])
            poses.append(pose)
    return Sample(
        rgb=rgb, depth=depth_to_mm(sensor), depth_filled=depth_to_mm(filled), instance=instance,
        K=scene.K.astype(np.float32), obj_id=np.array(ids, dtype=np.int16),
        pose=np.array(poses, dtype=np.float32).reshape(-1, 3, 4), visib_fract=np.array(visib, dtype=np.float32),
        bbox_visib=np.array([visible_box(m) for m in masks], dtype=np.int32).reshape(-1, 4), seed=seed)
