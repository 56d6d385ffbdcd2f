"""`SceneSettings`: every setting of a synthetic scene, read from a config table or TOML file
and checked, with one line naming the file and the key for a bad value (docs/datasets.md,
"Scene settings")."""

import tomllib
from functools import lru_cache
from dataclasses import asdict, dataclass, fields
from pathlib import Path

import numpy as np

from kpgen.constants import MAX_INSTANCES
from kpgen.datasets.synth.camera import camera_model
from kpgen.datasets.synth.holefill import DEFAULT_METHOD as HOLEFILL_DEFAULT, METHODS as HOLEFILL_METHODS
from kpgen.datasets.synth.sensor import SensorModel, sensor_from_toml
from kpgen.errors import InputError
from kpgen.geometry import intrinsics

# fx, fy, cx, cy, width, height
INTRINSICS = {
    "ycb": (1066.778, 1067.487, 312.9869, 241.3109, 640, 480),
    "linemod": (572.4114, 573.57043, 325.2611, 242.04899, 640, 480),
}
PLACEMENTS = ("table", "floating", "physics")
ENVIRONMENTS = ("rooms", "uniform")
INTO_OBJECTS = ("background", "labelled")
REAL_INSTANCES = 16  # annotated instances a real frame may bring with into_objects = "labelled"
TABLES = ("materials", "patterns")
UNTEXTURED = ("painted", "as_is")
ARRANGEMENTS = ("scatter", "staged")


@dataclass(frozen=True)
class SceneSettings:
    """Everything that shapes a scene; ranges are (low, high) and drawn uniformly.

    Lengths in metres, angles in degrees. ``intrinsics`` is "ycb" (YCB-Video's Kinect, the
    default), "linemod", or [fx, fy, cx, cy, width, height]. ``sensor`` names a
    `SensorModel` preset ("structured_light", "time_of_flight", "perfect") or a sensor TOML file
    (`kpgen sensor fit --out sensor.toml`).

    The picture (docs/datasets.md, "Pictures"): ``environments`` is "rooms" (procedural
    rooms light the scene and show behind it), "uniform" (plain ambient light) or a folder
    of equirectangular images; ``backgrounds`` a folder of photos shown behind the scene
    instead (else the environment, or procedural patterns under "uniform"); ``tables``
    "materials" (wood, laminate, cloth, paper), "patterns" (stripes, tiles, noise, blobs) or
    a folder of photos. ``shadows`` from every light, ``shadow_softness`` px of filter;
    ``ambient_occlusion`` its strength (0 = off) within ``occlusion_radius_m``; ``specular``
    turns GGX reflection on, with ``roughness`` drawn per object and ``metallic_share`` of
    them metal (a mesh's own material wins); lights of ``light_temperature_k``; ``colour_camera``
    a `CameraModel` preset ("kinect", "ideal") or a camera TOML file. ``untextured`` "painted"
    gives each object whose mesh shows one flat colour or none a random paint in every scene
    (`kpgen.datasets.synth.paint`), "as_is" renders it as its mesh is.

    ``into`` an imported real dataset whose frames the objects are rendered into (its camera
    replaces ``intrinsics``), its annotated objects ``into_objects`` "background" or
    "labelled" (`kpgen.datasets.synth.into`).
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
    light_temperature_k: tuple = (2700.0, 6500.0)
    environments: str = "rooms"
    backgrounds: str = ""
    tables: str = "materials"
    shadows: bool = True
    shadow_softness: tuple = (1.0, 4.0)
    ambient_occlusion: float = 1.0
    occlusion_radius_m: float = 0.04
    specular: bool = True
    roughness: tuple = (0.25, 0.9)
    metallic_share: float = 0.1
    colour_camera: str = "kinect"
    untextured: str = "painted"
    into: str = ""
    into_objects: str = "background"
    sensor: str = "structured_light"
    holefill: str = HOLEFILL_DEFAULT
    max_depth_m: float = 3.0

    def camera(self):
        """(K (3,3), width, height): the real frames' with ``into``, else ``intrinsics``."""
        if self.into:
            return real_camera(self.into)
        values = INTRINSICS.get(self.intrinsics) if isinstance(self.intrinsics, str) else self.intrinsics
        if values is None or len(values) != 6:
            raise InputError(f"intrinsics must be one of {', '.join(INTRINSICS)} or [fx, fy, cx, cy, width, height]")
        fx, fy, cx, cy, width, height = values
        return intrinsics(fx, fy, cx, cy), int(width), int(height)

    @property
    def max_instances(self) -> int:
        real = REAL_INSTANCES if self.into and self.into_objects == "labelled" else 0
        return int(self.objects_per_scene[1]) + real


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
    check_settings(settings, source)
    return settings


def check_settings(settings: SceneSettings, source="config"):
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
    for name in ("lights", "light_intensity", "ambient", "shadow_softness", "roughness"):
        if not 0 <= getattr(settings, name)[0] <= getattr(settings, name)[1]:
            raise InputError(f"{name} must be 0 <= low <= high", source)
    if not 1000 <= settings.light_temperature_k[0] <= settings.light_temperature_k[1] <= 20000:
        raise InputError("light_temperature_k must be 1000 <= low <= high <= 20000 (kelvin)", source)
    if settings.roughness[1] > 1:
        raise InputError("roughness must lie in [0, 1]", source)
    if not 0 <= settings.metallic_share <= 1:
        raise InputError("metallic_share must lie in [0, 1]", source)
    if not settings.ambient_occlusion >= 0 or not settings.occlusion_radius_m > 0:
        raise InputError("ambient_occlusion must be >= 0 and occlusion_radius_m > 0 (m)", source)
    for name, names in (("environments", ENVIRONMENTS), ("tables", TABLES)):
        value = getattr(settings, name)
        if value not in names and not Path(value).is_dir():
            raise InputError(f"{name} {value!r} is neither one of {', '.join(names)} nor a folder", source)
    if settings.untextured not in UNTEXTURED:
        raise InputError(f"untextured {settings.untextured!r} is not one of {', '.join(UNTEXTURED)}", source)
    if settings.into_objects not in INTO_OBJECTS:
        raise InputError(f"into_objects {settings.into_objects!r} is not one of {', '.join(INTO_OBJECTS)}", source)
    if settings.into and settings.placement == "physics":
        raise InputError("into (objects rendered into real frames) stands them on the frames' support plane: "
                         "use placement = 'table'", source)
    if settings.backgrounds and not Path(settings.backgrounds).is_dir():
        raise InputError(f"backgrounds {settings.backgrounds!r} is not a folder", source)
    if settings.holefill not in HOLEFILL_METHODS:
        raise InputError(f"holefill {settings.holefill!r} is not one of {', '.join(HOLEFILL_METHODS)}", source)
    if not settings.max_depth_m > 0:
        raise InputError("max_depth_m must be > 0 (m)", source)
    if not isinstance(settings.intrinsics, str):
        fx, fy, _, _, width, height = settings.intrinsics
        if not (fx > 0 and fy > 0 and 0 < width <= 8192 and 0 < height <= 8192):
            raise InputError("intrinsics [fx, fy, cx, cy, width, height] need fx, fy > 0 and a width and height "
                             "of 1..8192 pixels", source)
    if settings.into:
        real_camera(settings.into)
    settings.camera()
    sensor_model(settings.sensor, source)
    camera_model(settings.colour_camera, source)


def open_real(folder):
    """The imported real dataset ``folder`` (a `Dataset`); `InputError` when it is not a kpgen
    dataset or holds no frames."""
    from kpgen.datasets.store.shards import Dataset

    path = Path(folder)
    if not (path / "manifest.json").is_file():
        raise InputError("into: not a kpgen dataset (no manifest.json); import real frames with kpgen shards "
                         "from-ycbv, from-bop or from-linemod first", path)
    dataset = Dataset(path)
    if not len(dataset):
        raise InputError("into: the dataset holds no frames", path)
    return dataset


@lru_cache(maxsize=4)
def real_camera(folder: str) -> tuple:
    """(K (3,3), width, height) of the first frame of the real dataset ``folder`` (its frames
    share one camera)."""
    first = open_real(folder).read(0, skip=("rgb", "depth_filled", "instance"))
    height, width = first.depth.shape
    return first.K.astype(np.float64), int(width), int(height)


def settings_dict(settings: SceneSettings) -> dict:
    return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(settings).items()}


def sensor_model(name: str, source="config") -> SensorModel:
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


def read_config(path) -> dict:
    """The scene settings of a TOML file: its ``[scenes]`` table, or its top level when it has
    none; `InputError` naming the file when it cannot be read or holds anything else."""
    if path is None:
        return {}
    try:
        doc = tomllib.loads(Path(path).read_text())
    except FileNotFoundError:
        raise InputError("no such scene config file", path) from None
    except IsADirectoryError:
        raise InputError("scene config is a folder, not a TOML file", path) from None
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as error:
        reason = error.strerror if isinstance(error, OSError) and error.strerror else error
        raise InputError(f"cannot read scene config ({reason})", path) from None
    if "scenes" not in doc:
        return doc
    others = sorted(set(doc) - {"scenes"})
    if not isinstance(doc["scenes"], dict):
        raise InputError(f"scenes must be a table ([scenes] followed by key = value lines), got "
                         f"{type(doc['scenes']).__name__} {doc['scenes']!r}", path)
    if others:
        raise InputError(f"unknown key{'s' if len(others) > 1 else ''} {', '.join(others)} outside [scenes] "
                         f"(the settings go in [scenes], or all at the top level)", path)
    return doc["scenes"]
