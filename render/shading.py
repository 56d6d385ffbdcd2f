"""Deferred physically based shading of an unlit render from its exact depth.

Software rasterisers spend most of their time in per-pixel shaders; shading the flat albedo
image once, on the CPU, from normals of the exact depth map, costs milliseconds instead.
The model is the metallic-roughness one of glTF: a Lambert diffuse term and a GGX
microfacet specular term (Trowbridge-Reitz distribution, Smith-Schlick masking, Schlick
Fresnel; Walter et al. 2007, Karis 2013), lit by point and directional lights, each with an
optional visibility (shadow) map, and by an environment (`kpgen.render.environment`)
whose diffuse and specular parts an ambient-occlusion map darkens.

All shading is in linear light: the albedo image is sRGB and is linearised first. A light of
``intensity`` 1 lights a white diffuse surface facing it to 1; an environment of mean
radiance 1 scaled by ``ambient`` lights it to ``ambient``.
"""

from dataclasses import dataclass

import numpy as np

from kpgen.geometry import backproject_pixels, normal_components
from kpgen.render.environment import irradiance, specular, srgb_to_linear

MIN_ROUGHNESS = 0.05  # below it highlights of point lights become single pixels


@dataclass(frozen=True)
class Light:
    """A light in the camera frame (OpenCV axes).

    kind "directional" shines along ``vector`` (a direction); "point" sits at ``vector``
    (metres). colour RGB in [0,1]; intensity 1 lights a surface facing it to its full albedo.
    """

    kind: str
    vector: tuple
    color: tuple = (1.0, 1.0, 1.0)
    intensity: float = 0.7


@dataclass(frozen=True)
class Surface:
    """An instance's material: GGX ``roughness`` in [0,1], ``metalness`` in [0,1] and, for the
    dielectric part, ``specular`` in [0,1], which scales its whole reflection (at normal
    incidence 0.08 x specular: 0.5 gives the 4 % of plastic and paint; 0 is pure Lambert)."""

    roughness: float = 0.8
    metalness: float = 0.0
    specular: float = 0.5


@dataclass(frozen=True)
class Ambient:
    """Light from everywhere: ``level`` x the environment ``env`` (an `Environment`, or None
    for a uniform one of radiance 1), turned by ``rotation`` (3,3) from the camera frame into
    the environment's."""

    level: float
    env: object = None
    rotation: np.ndarray = None


@dataclass(frozen=True)
class Surfels:
    """The surface a depth map sees, pixel by pixel: ``rows``, ``cols`` (N,) of the pixels with
    a depth, their camera-frame ``points`` (3,N) float32 m and unit ``normals`` (3,N) float32
    (from the depth's gradient, facing the camera). Per-pixel vectors are (3,N) arrays, one
    row per axis, throughout the shading code: numpy is several times faster on them."""

    rows: np.ndarray
    cols: np.ndarray
    points: np.ndarray
    normals: np.ndarray


def surfels(depth: np.ndarray, K: np.ndarray) -> Surfels:
    """The `Surfels` of an (H,W) depth map (m, 0 = nothing) seen with K (3,3)."""
    rows, cols = np.nonzero(depth > 0)
    points = np.ascontiguousarray(backproject_pixels(depth, K, rows, cols).T, dtype=np.float32)  # rows contiguous
    normals = np.stack([c[rows, cols] for c in normal_components(depth, K)])
    return Surfels(rows, cols, points, normals)


def shade(albedo, surface: Surfels, lights, ambient: Ambient, instance=None, surfaces=(), visibility=(),
          occlusion=None) -> np.ndarray:
    """(H,W,3) float32 linear radiance of the ``surface`` pixels (0 elsewhere).

    albedo (H,W,3) uint8 sRGB; ``surface`` the `Surfels` of the render's depth; ``lights`` a
    list of `Light`; ``instance`` (H,W) int with ``surfaces[i - 1]`` the `Surface` of instance
    i (0 and instances without one take the default `Surface`); ``visibility`` one (H,W)
    float32 map in [0,1] per light (1 = lit) or empty; ``occlusion`` (H,W) float32 ambient
    occlusion in [0,1] (1 = open) or None.
    """
    rows, cols = surface.rows, surface.cols
    out = np.zeros(albedo.shape, dtype=np.float32)
    if not len(rows):
        return out
    n, p = surface.normals, surface.points
    v = -p / np.sqrt(dot(p, p))
    base = np.ascontiguousarray(srgb_to_linear(albedo[rows, cols]).T)
    rough, metal, spec, material = _material_maps(instance, surfaces, rows, cols)
    diffuse_colour = base * (1 - metal)
    # with neither specular nor metal anywhere, reflection is Lambert's alone (the same figures, faster)
    reflection = None if not (spec.any() or metal.any()) else _Reflection(
        0.08 * spec * (1 - metal) + base * metal, 2 * spec * (1 - metal) + metal, rough, material)
    nv = np.clip(dot(n, v), 1e-4, 1.0)
    radiance = np.zeros_like(base)
    for index, light in enumerate(lights):
        l, strength = _incident(light, p)
        if len(visibility):
            strength = strength * visibility[index][rows, cols]
        radiance += _direct(n, v, l, nv, diffuse_colour, reflection) * strength * np.float32(light.color)[:, None]
    surroundings = _environment(ambient, n, v, nv, diffuse_colour, reflection)
    radiance += surroundings if occlusion is None else surroundings * occlusion[rows, cols]
    out[rows, cols] = radiance.T
    return out


def relative_lighting(surface: Surfels, lights, level: float, visibility=(), occlusion=None) -> np.ndarray:
    """(3,N) float32: the diffuse light each ``surface`` pixel receives over what it would
    without shadows and occlusion, (level x occlusion + sum of light x n.l x visibility) /
    (level + sum of light x n.l). For darkening a photograph by what is rendered into it."""
    rows, cols = surface.rows, surface.cols
    ambient = np.float32(level) * (1.0 if occlusion is None else occlusion[rows, cols])
    received = np.zeros((3, len(rows)), dtype=np.float32) + ambient
    full = np.zeros((3, len(rows)), dtype=np.float32) + np.float32(level)
    for index, light in enumerate(lights):
        l, strength = _incident(light, surface.points)
        direct = np.clip(dot(surface.normals, l), 0.0, 1.0) * strength * np.float32(light.color)[:, None]
        full += direct
        received += direct * (visibility[index][rows, cols] if len(visibility) else 1.0)
    return received / np.maximum(full, 1e-6)


def dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(N,) dot products of (3,N) vectors (faster than a sum over an axis)."""
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def rotate(rotation: np.ndarray, a: np.ndarray) -> np.ndarray:
    """(3,N) vectors ``a`` (3,N) turned by ``rotation`` (3,3)."""
    r = np.asarray(rotation, dtype=np.float32)
    return np.stack([r[i, 0] * a[0] + r[i, 1] * a[1] + r[i, 2] * a[2] for i in range(3)])


def _material_maps(instance, surfaces, rows, cols):
    """(roughness, metalness, specular), each (N,) float32, and the material (N,) int (0 the
    default `Surface`, i that of instance i) at the pixels (rows, cols)."""
    table = np.array([[s.roughness, s.metalness, s.specular] for s in (Surface(), *surfaces)], dtype=np.float32)
    ids = np.zeros(len(rows), dtype=np.int64) if instance is None else instance[rows, cols].astype(np.int64)
    ids[ids >= len(table)] = 0
    values = table[ids].T
    return np.maximum(values[0], MIN_ROUGHNESS), values[1], values[2], ids


def _incident(light: Light, p: np.ndarray):
    """(unit directions (3,N) from the points ``p`` (3,N) toward the light, strength (N,))."""
    vector = np.asarray(light.vector, dtype=np.float32)[:, None]
    if light.kind == "directional":
        return np.broadcast_to(-vector / np.linalg.norm(vector), p.shape), np.float32(light.intensity)
    if light.kind == "point":
        offset = vector - p
        squared = dot(offset, offset)
        return offset / np.sqrt(np.maximum(squared, 1e-18)), light.intensity / np.maximum(squared, 1.0)
    raise ValueError(f"unknown light kind {light.kind!r}")


@dataclass(frozen=True)
class _Reflection:
    """Per pixel: Schlick's Fresnel ``f0 + (grazing - f0) (1 - cos)^5``, f0 (3,N) and grazing
    (N,) (1 for physical materials, the specular scale for dielectrics), GGX roughness (N,),
    and the ``material`` (N,) int of each pixel (its roughness is the material's)."""

    f0: np.ndarray
    grazing: np.ndarray
    roughness: np.ndarray
    material: np.ndarray


def _direct(n, v, l, nv, diffuse_colour, reflection: _Reflection | None) -> np.ndarray:
    """(3,N) reflected radiance per unit light strength: (diffuse + GGX specular) x n.l; the
    diffuse term alone when ``reflection`` is None."""
    if reflection is None:
        return diffuse_colour * np.clip(dot(n, l), 0.0, 1.0)
    rough = reflection.roughness
    h = l + v
    h /= np.maximum(np.sqrt(dot(h, h)), 1e-9)
    nl = np.clip(dot(n, l), 0.0, 1.0)
    nh = np.clip(dot(n, h), 0.0, 1.0)
    vh = np.clip(dot(v, h), 0.0, 1.0)
    alpha2 = (rough * rough) ** 2
    distribution = alpha2 / (np.pi * (nh * nh * (alpha2 - 1) + 1) ** 2)
    k = rough * rough / 2
    masking = (nl / (nl * (1 - k) + k)) * (nv / (nv * (1 - k) + k))
    fresnel = reflection.f0 + (reflection.grazing - reflection.f0) * (1 - vh) ** 5
    # pi x the BRDF: a light of strength 1 is irradiance pi (the diffuse term is then the albedo)
    specular_term = fresnel * (np.pi * distribution * masking / (4 * nv * np.maximum(nl, 1e-4)))
    return ((1 - fresnel) * diffuse_colour + specular_term) * nl


def _environment(ambient: Ambient, n, v, nv, diffuse_colour, reflection: _Reflection | None) -> np.ndarray:
    """(3,N) radiance reflected from the environment: diffuse irradiance plus prefiltered
    specular (split-sum, with Karis' analytic fit of the GGX reflectance); the diffuse part
    alone when ``reflection`` is None."""
    if reflection is None:
        light = 1.0 if ambient.env is None else irradiance(ambient.env, rotate(ambient.rotation, n))
        return diffuse_colour * light * np.float32(ambient.level)
    rough = reflection.roughness
    a, b = _reflectance_fit(rough, nv)
    specular_weight = reflection.f0 * a + reflection.grazing * b
    if ambient.env is None:
        diffuse_light = specular_light = np.float32(1.0)
    else:
        r = 2 * nv * n - v
        diffuse_light = irradiance(ambient.env, rotate(ambient.rotation, n))
        specular_light = specular(ambient.env, rotate(ambient.rotation, r), rough, reflection.material)
    radiance = diffuse_colour * (1 - specular_weight) * diffuse_light + specular_weight * specular_light
    return radiance * np.float32(ambient.level)


def _reflectance_fit(rough: np.ndarray, nv: np.ndarray):
    """(scale, bias), each (N,): the hemispherical GGX reflectance is f0 x scale + bias
    (Karis' analytic fit, "Physically Based Shading on Mobile", 2014). Cheap and smooth, it
    underestimates smooth surfaces: at roughness 0.3 seen head-on it gives 0.84 where the
    integral of `_direct` is 0.99 (tests/test_photographic.py)."""
    rx = 1.0 - rough
    ry = 0.0425 - 0.0275 * rough
    a004 = np.minimum(rx * rx, np.exp2(-9.28 * nv)) * rx + ry
    scale = 1.04 - 0.572 * rough - 1.04 * a004
    bias = np.maximum(0.022 * rough - 0.04 + 1.04 * a004, 0.0)  # the fit dips below 0 at roughness 1
    return scale.astype(np.float32), bias.astype(np.float32)
