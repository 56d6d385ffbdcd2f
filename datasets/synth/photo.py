"""The picture of a synthetic scene: lights, materials, surroundings and the camera.

Given a scene's unlit render (albedo, exact depth, instance ids of everything rendered),
`photograph` makes the colour image a camera would have taken: every light casts soft
shadows (`kpgen.render.shadows`), creases and contacts are darkened (ambient occlusion),
surfaces reflect with GGX materials, the surroundings (a procedural room or the user's
environment images) light the scene and show behind it, and the camera's exposure, white
balance, blur, noise, mosaic and JPEG (`kpgen.datasets.synth.camera`) come last. Each of
these is a scene setting and can be turned off (docs/datasets.md, "Pictures").

Everything drawn comes from the generator handed in, so a seed gives the same bytes.
"""

import hashlib
from dataclasses import dataclass, field

import numpy as np

from kpgen.datasets.synth.camera import apply_camera, camera_model
from kpgen.datasets.synth.paint import draw_paint, painted_albedo
from kpgen.datasets.synth.rooms import random_room, room_environment, room_radiance
from kpgen.render.environment import linear_to_srgb, lookup, srgb_to_linear
from kpgen.render.occlusion import ambient_occlusion
from kpgen.render.shading import Ambient, Light, Surface, dot, rotate, shade, surfels
from kpgen.render.shadows import shadow_visibility
from kpgen.timing import StageTimer

WHITE_KELVIN = 6500.0  # sRGB's white point (D65): a light of this temperature is white
_WAVELENGTHS_UM = np.array([0.610, 0.550, 0.465])  # about where sRGB's red, green and blue peak


@dataclass
class Look:
    """What a scene's picture is drawn with: ``lights`` (`Light`, camera frame), ``ambient``
    (`Ambient`), one `Surface` per rendered instance, shadow ``softness`` (px) per light, and
    what shows behind the scene: the ``room`` (a `Room`) seen from ``eye`` (3,), environment
    frame, or else ``ambient.env`` at infinity, at ``exposure``; nothing when ``backdrop`` is False;
    ``paints`` one `Paint` or None (as the mesh is) per rendered instance."""

    lights: list
    ambient: Ambient
    surfaces: list
    softness: list
    backdrop: bool = False
    room: object = None
    eye: np.ndarray = None
    exposure: float = 1.0
    paints: list = field(default_factory=list)


def backdrop_radiance(look: Look, K: np.ndarray, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
    """(N,3) float32 linear radiance the camera sees of the surroundings at the pixels (rows,
    cols) (N,): the room from the camera's position, or the environment image at infinity."""
    rays = np.stack([(cols - K[0, 2]) / K[0, 0], (rows - K[1, 2]) / K[1, 1], np.ones(len(rows))]).astype(np.float32)
    rays = rotate(look.ambient.rotation, rays / np.sqrt(dot(rays, rays)))
    if look.room is None:
        return lookup(look.ambient.env.radiance, rays).T * np.float32(look.exposure)
    inside = np.clip(look.eye, look.room.low + 0.05, look.room.high - 0.05)
    return room_radiance(look.room, inside, rays) * np.float32(look.exposure)


def temperature_colour(kelvin: float) -> tuple:
    """RGB in (0, 1] of a black body at ``kelvin``, relative to `WHITE_KELVIN` and scaled to a
    largest channel of 1 (Planck's law at one wavelength per channel: warm below 6500 K)."""

    def planck(t):
        return _WAVELENGTHS_UM ** -5 / np.expm1(14387.77 / (_WAVELENGTHS_UM * t))

    rgb = planck(kelvin) / planck(WHITE_KELVIN)
    return tuple(float(c) for c in rgb / rgb.max())


def sample_lights(settings, rng) -> list:
    """Directional lights from above the camera's hemisphere and point lights near it, each of
    a colour temperature drawn from ``settings.light_temperature_k``."""
    lights = []
    for _ in range(int(rng.integers(settings.lights[0], settings.lights[1] + 1))):
        color = temperature_colour(rng.uniform(*settings.light_temperature_k))
        intensity = float(rng.uniform(*settings.light_intensity))
        if rng.random() < 0.6:
            direction = np.array([rng.uniform(-1, 1), rng.uniform(0.2, 1.0), rng.uniform(0.3, 1.0)])
            lights.append(Light("directional", tuple(direction / np.linalg.norm(direction)), color, intensity))
        else:
            position = rng.uniform([-1.0, -1.0, -0.2], [1.0, 0.2, 0.5])
            lights.append(Light("point", tuple(position), color, intensity))
    return lights


def sample_surfaces(models, settings, rng) -> list:
    """One `Surface` per model: the mesh's own material where it states one, else drawn from
    ``settings.roughness`` and ``settings.metallic_share``; Lambert only when specular is off."""
    surfaces = []
    for model in models:
        roughness = float(rng.uniform(*settings.roughness))
        metal = rng.random() < settings.metallic_share
        stated = model.material
        surface = Surface(*stated) if stated else Surface(roughness, 1.0 if metal else 0.0, 0.5)
        surfaces.append(surface if settings.specular else Surface(1.0, 0.0, 0.0))
    return surfaces


def environment_rotation(support, rng):
    """((3,3) rotation camera frame -> environment frame, the camera's position (3,) in the
    environment frame): +z along the table's normal (or the camera's up when there is no
    table), at a random azimuth about it; the origin at the table's centre."""
    angle = rng.uniform(0, 2 * np.pi)
    spin = np.array([[np.cos(angle), -np.sin(angle), 0], [np.sin(angle), np.cos(angle), 0], [0, 0, 1]])
    if support is None:
        to_world = np.array([[1.0, 0, 0], [0, 0, 1.0], [0, -1.0, 0]])  # camera x, z, -y as world x, y, z
        return spin @ to_world, np.zeros(3)
    world_from_camera = np.asarray(support, dtype=float)[:3, :3].T  # the table pose's inverse rotation
    eye = -world_from_camera @ np.asarray(support, dtype=float)[:3, 3]
    return spin @ world_from_camera, spin @ eye


def sample_look(assets, settings, scene, models, rng) -> Look:
    """The `Look` of ``scene``, whose rendered instances are ``models`` (in render order); its
    backdrop is the surroundings unless ``assets`` holds background photos."""
    lights = sample_lights(settings, rng)
    level = float(rng.uniform(*settings.ambient))
    surfaces = sample_surfaces(models, settings, rng)
    softness = [float(rng.uniform(*settings.shadow_softness)) for _ in lights]
    rotation, eye = environment_rotation(scene.support, rng)
    surroundings = assets.surroundings(int(rng.integers(assets.surroundings_count()))) \
        if assets.surroundings_count() else None
    paints = sample_paints(models, settings, rng)
    if surroundings is None:
        return Look(lights, Ambient(level), surfaces, softness, paints=paints)
    env, room = surroundings
    exposure = level + 0.5 * sum(light.intensity for light in lights)  # about the light on the table
    return Look(lights, Ambient(level, env, rotation), surfaces, softness, not assets.backgrounds, room, eye,
                exposure, paints)


def sample_paints(models, settings, rng) -> list:
    """One `Paint` per model whose mesh shows no appearance when ``settings.untextured`` is
    "painted", else None (drawn last, so the other draws of a look do not depend on them)."""
    painted = settings.untextured == "painted"
    return [draw_paint(rng) if painted and not model.has_appearance else None for model in models]


def shadow_maps(renderer, settings, instances, look: Look, surface, shape: tuple, rng, timer) -> list:
    """One (H,W) visibility map of each of the look's lights over ``surface`` (`Surfels` of an
    image of ``shape``) cast by ``instances``; none when ``settings.shadows`` is off."""
    if not (settings.shadows and look.lights):
        return []
    with timer("shadows"):
        return [shadow_visibility(renderer, instances, light, surface, shape, softness, rng)
                for light, softness in zip(look.lights, look.softness)]


def photograph(renderer, settings, instances, rendered, K, look: Look, photo, rng, timer=None) -> np.ndarray:
    """(H,W,3) uint8 picture of ``instances`` ((model, pose) as rendered) from their unlit
    render ``rendered`` (a `RenderResult`) with K (3,3), and ``look``; ``photo`` (H,W,3) uint8 sRGB is the
    backdrop when the look has none (a photograph or a procedural image)."""
    timer = timer or StageTimer()
    depth = rendered.depth
    with timer("shading"):
        surface = surfels(depth, K)
    visibility = shadow_maps(renderer, settings, instances, look, surface, depth.shape, rng, timer)
    occlusion = None
    if settings.ambient_occlusion > 0:
        with timer("occlusion"):
            occlusion = ambient_occlusion(depth, K, settings.occlusion_radius_m, settings.ambient_occlusion)
    with timer("shading"):
        albedo = painted_albedo(rendered, K, [pose for _, pose in instances], look.paints)
        radiance = shade(albedo, surface, look.lights, look.ambient, rendered.instance, look.surfaces,
                         visibility, occlusion)
        rows, cols = np.nonzero(depth <= 0)
        radiance[rows, cols] = (backdrop_radiance(look, K, rows, cols) if look.backdrop
                                else srgb_to_linear(photo[rows, cols]))
    with timer("camera"):
        return apply_camera(linear_to_srgb(radiance), camera_model(settings.colour_camera), rng)


VIEW_ROOMS = 4  # the rooms photographic views are lit by


class PhotographicViews:
    """A renderer whose `render_colour` photographs: the wrapped `kpgen.render.renderer.Renderer`'s
    unlit render lit by drawn lights with shadows and ambient occlusion, in a procedural room,
    with GGX materials and the colour camera of ``settings`` (a `SceneSettings`; its defaults
    when None), over a black background. For `kpgen select --photographic`: keypoints chosen
    on views like photographs. What a view draws is seeded by its pose, K and size, so a view
    gives the same bytes whenever it is rendered. Everything else is the wrapped renderer's."""

    def __init__(self, renderer, settings=None, seed: int = 0):
        from kpgen.datasets.synth.settings import SceneSettings

        self.renderer = renderer
        self.settings = settings or SceneSettings()
        self.seed = seed
        self.rooms = {}

    def __getattr__(self, name):
        return getattr(self.renderer, name)

    def render_colour(self, instances, K, width, height, background=(0, 0, 0)):
        """(rgb (H,W,3) uint8 photographed, depth (H,W) float32 m, exact)."""
        settings = self.settings
        digest = hashlib.sha256(np.ascontiguousarray([np.asarray(p, float) for _, p in instances]).tobytes()
                                + np.asarray(K, float).tobytes() + bytes(f"{width}x{height}", "ascii"))
        rng = np.random.default_rng([self.seed, int.from_bytes(digest.digest()[:8], "little")])
        rendered = self.renderer.render(instances, K, width, height)
        surface = surfels(rendered.depth, K)
        lights = sample_lights(settings, rng)
        surfaces = sample_surfaces([m for m, _ in instances], settings, rng)
        visibility = [shadow_visibility(self.renderer, instances, light, surface, rendered.depth.shape,
                                        float(rng.uniform(*settings.shadow_softness)), rng) for light in lights]
        occlusion = ambient_occlusion(rendered.depth, K, settings.occlusion_radius_m, settings.ambient_occlusion)
        env = self._room(int(rng.integers(VIEW_ROOMS)))
        rotation, _ = environment_rotation(None, rng)
        ambient = Ambient(float(rng.uniform(*settings.ambient)), env, rotation)
        radiance = shade(rendered.rgb, surface, lights, ambient, rendered.instance, surfaces, visibility, occlusion)
        rgb = apply_camera(linear_to_srgb(radiance), camera_model(settings.colour_camera), rng)
        return rgb, rendered.depth

    def _room(self, index: int):
        if index not in self.rooms:
            self.rooms[index] = room_environment(random_room(np.random.default_rng([self.seed, 3, index])))
        return self.rooms[index]


def photographic_renderer(gl: str = "egl") -> PhotographicViews:
    """`PhotographicViews` around this process's shared renderer for ``gl`` (picklable, for worker pools)."""
    from kpgen.render.renderer import shared_renderer

    return PhotographicViews(shared_renderer(gl))
