"""Procedural rooms: the built-in surroundings of a scene when the user gives no environment
images.

A room is a box around the scene: painted walls, a wooden, laminate or carpeted floor, a pale
ceiling with rectangular light panels, and sometimes windows onto a bright sky. It is
evaluated analytically along any ray, so the same room lights the scene (as an
`kpgen.render.environment.Environment` made from its equirectangular view at the scene's
centre) and is the background the camera sees beyond the table, at the camera's resolution
and from the camera's own position.

Room frame: metres, +z up, origin at the scene's centre (the point on the table the camera
looks at). Radiance is linear; a surface of albedo a away from the lights shows about a.
"""

from dataclasses import dataclass

import cv2
import numpy as np

from kpgen.datasets.synth.textures import procedural_image
from kpgen.render.environment import make_environment, pixel_directions, sample_points, srgb_to_linear

_TEXTURE_PX = 256
_METRES_PER_TEXTURE = {"floor": 1.6, "wall": 2.0, "ceiling": 2.0}
_ENVIRONMENT_SIZE = (128, 256)


@dataclass(frozen=True, eq=False)
class Room:
    """low, high (3,) the box's corners (m, room frame); textures {"floor", "wall", "ceiling"}:
    (T,T,3) float32 linear albedo; panels (P,5) ceiling lights [x0, y0, x1, y1, radiance];
    windows (Q,6) [wall (0-3), along0, along1, z0, z1, radiance]; sky (3,) its colour."""

    low: np.ndarray
    high: np.ndarray
    textures: dict
    panels: np.ndarray
    windows: np.ndarray
    sky: np.ndarray


def random_room(rng) -> Room:
    """A room drawn from ``rng``: 3-8 m across, the scene 0.7-1.0 m above the floor."""
    half = rng.uniform(1.5, 4.0, 2)
    offset = rng.uniform(-0.5, 0.5, 2) * (half - 1.2)
    floor = -rng.uniform(0.7, 1.0)
    low = np.array([-half[0] + offset[0], -half[1] + offset[1], floor])
    high = np.array([half[0] + offset[0], half[1] + offset[1], rng.uniform(1.8, 2.6)])
    floor_kind = ("wood", "laminate", "cloth")[int(rng.integers(3))]  # boards, or a carpet
    textures = {"floor": procedural_image(rng, _TEXTURE_PX, _TEXTURE_PX, floor_kind),
                "wall": procedural_image(rng, _TEXTURE_PX, _TEXTURE_PX, "paint"),
                "ceiling": np.clip(procedural_image(rng, _TEXTURE_PX, _TEXTURE_PX, "paper").astype(int) + 15, 0, 255)}
    textures = {k: srgb_to_linear(v.astype(np.uint8)) for k, v in textures.items()}
    panels = []
    for _ in range(int(rng.integers(1, 5))):
        size = rng.uniform([0.3, 0.3], [1.2, 0.7])
        centre = rng.uniform(low[:2] + 0.5, high[:2] - 0.5)
        panels.append([*(centre - size / 2), *(centre + size / 2), rng.uniform(8, 25)])
    windows = []
    for _ in range(int(rng.integers(0, 3))):
        wall = int(rng.integers(4))
        length = high[1 - wall % 2] - low[1 - wall % 2]  # along the wall: the other horizontal axis
        width = rng.uniform(0.8, min(2.0, length - 0.4))
        start = rng.uniform(0.2, length - width - 0.2)
        bottom = low[2] + rng.uniform(0.8, 1.1)
        windows.append([wall, start, start + width, bottom, min(high[2] - 0.2, bottom + rng.uniform(1.0, 1.5)),
                        rng.uniform(3, 10)])
    sky = np.array([0.75, 0.85, 1.0]) * rng.uniform(0.9, 1.1, 3)
    return Room(low, high, textures, np.array(panels).reshape(-1, 5), np.array(windows).reshape(-1, 6), sky)


def room_radiance(room: Room, origin: np.ndarray, directions: np.ndarray) -> np.ndarray:
    """(N,3) float32 linear radiance along unit ``directions`` (3,N) from ``origin`` (3,),
    room frame; ``origin`` must lie inside the room."""
    d = np.where(np.abs(directions) < 1e-9, np.float32(1e-9), directions)
    bounds = np.where(d > 0, room.high[:, None], room.low[:, None])
    along = (bounds - origin[:, None]) / d  # distance to the box's plane on each axis
    axis = np.argmin(along, axis=0)
    hit = origin[:, None] + d * along[axis, np.arange(d.shape[1])]
    out = np.zeros((d.shape[1], 3), dtype=np.float32)
    up = d[2] > 0
    height = np.ptp([room.low[2], room.high[2]])
    for face, chosen in (("floor", (axis == 2) & ~up), ("ceiling", (axis == 2) & up), ("wall", axis < 2)):
        rays = np.nonzero(chosen)[0]
        if not len(rays):
            continue
        x, y, z = hit[0, rays], hit[1, rays], hit[2, rays]
        if face == "wall":
            coords = np.stack([np.where(axis[rays] == 0, y, x), z], axis=1)
            light = 0.65 + 0.35 * (z - room.low[2]) / height  # brighter towards the ceiling lights
        else:
            coords, light = np.stack([x, y], axis=1), np.float32(0.8 if face == "floor" else 0.55)
        out[rays] = _texture(room.textures[face], coords / _METRES_PER_TEXTURE[face]) * np.reshape(light, (-1, 1))
    _emitters(room, hit.T, axis, d[2], out)
    return out


def _texture(image: np.ndarray, coords: np.ndarray) -> np.ndarray:
    """(N,3) bilinear samples of a tiling (T,T,3) image at ``coords`` (N,2) in tiles."""
    size = image.shape[0]
    uv = (np.mod(coords, 1.0) * size - 0.5).astype(np.float32)
    return sample_points(image, uv[:, 0], uv[:, 1], cv2.BORDER_WRAP)


def _emitters(room: Room, hit: np.ndarray, axis: np.ndarray, rising: np.ndarray, out: np.ndarray):
    """Overwrite ``out`` (N,3) where the rays' ``hit`` points (N,3) lie on a light or a window
    (``axis`` (N,) the hit plane's axis, ``rising`` (N,) the rays' z component)."""
    on_ceiling = (axis == 2) & (rising > 0)
    for x0, y0, x1, y1, radiance in room.panels:
        inside = on_ceiling & (hit[:, 0] >= x0) & (hit[:, 0] <= x1) & (hit[:, 1] >= y0) & (hit[:, 1] <= y1)
        out[inside] = radiance
    for wall, a0, a1, z0, z1, radiance in room.windows:
        axis_of_wall, side = int(wall) % 2, int(wall) // 2
        plane = (room.low, room.high)[side][axis_of_wall]
        other = 1 - axis_of_wall
        position = hit[:, other] - room.low[other]
        inside = ((axis == axis_of_wall) & np.isclose(hit[:, axis_of_wall], plane) & (position >= a0)
                  & (position <= a1) & (hit[:, 2] >= z0) & (hit[:, 2] <= z1))
        height = np.clip((hit[inside, 2] - z0) / max(z1 - z0, 1e-6), 0, 1)
        out[inside] = (room.sky * radiance)[None] * (0.8 + 0.4 * height)[:, None]


def room_environment(room: Room):
    """The room seen from its origin as an `Environment` (for lighting)."""
    h, w = _ENVIRONMENT_SIZE
    directions, _ = pixel_directions(h, w)
    image = room_radiance(room, np.zeros(3), directions.reshape(-1, 3).T).reshape(h, w, 3)
    return make_environment(image)
