"""The YCB-Video dataset in its own layout (PoseCNN's release): one load function per file.

    ROOT/data/NNNN/XXXXXX-{color.png,depth.png,label.png,meta.mat}   real videos 0000..0091
    ROOT/data_syn/XXXXXX-{color.png,depth.png,label.png,meta.mat}    synthetic frames
    ROOT/image_sets/{train,val,keyframe,...}.txt                     lines NNNN/XXXXXX
    ROOT/classes.txt (or ROOT/image_sets/classes.txt)                 the 21 names, class id = line
    ROOT/models/NAME/{textured.obj,textured_simple.obj,points.xyz}    metres

``meta.mat`` holds ``poses`` (3,4,n) metres object to camera, ``cls_indexes`` (n,1) 1-based
class ids, ``intrinsic_matrix`` (3,3) (videos 0060 and later come from a second camera) and
``factor_depth`` (depth PNG / factor = metres; 10000). ``label.png`` holds the class id of
each pixel (one instance per class and frame). Every loader raises `InputError` naming the
file on anything missing or malformed.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from kpgen.errors import InputError

__all__ = ["YCBV_SYMMETRIC", "DATA_SYN_SCENE", "FRAME_FILES", "FrameId", "Meta", "load_meta", "load_classes",
           "load_image_set", "frame_paths", "model_file"]

# ADD-S objects of PoseCNN's and FFB6D's YCB-Video evaluation (FFB6D's class ids 13, 16, 19, 20, 21).
YCBV_SYMMETRIC = frozenset({"024_bowl", "036_wood_block", "051_large_clamp", "052_extra_large_clamp",
                            "061_foam_brick"})
# The scene id of data_syn frames: real videos are four-digit folders (at most 9999).
DATA_SYN_SCENE = 10000
FRAME_FILES = ("color.png", "depth.png", "label.png", "meta.mat")
MODEL_FILES = ("textured.obj", "textured_simple.obj", "points.xyz")
META_KEYS = ("poses", "cls_indexes", "intrinsic_matrix", "factor_depth")
_LINE = re.compile(r"(?:data/)?(?P<video>\d{4})/(?P<frame>\d{6})|data_syn/(?P<syn>\d{6})")


@dataclass(frozen=True)
class FrameId:
    """One frame: ``video`` (None for data_syn) and ``frame`` numbers, as in ``0048/000001``."""

    video: int | None
    frame: int

    @property
    def name(self) -> tuple:
        """(scene id, image id) ints: (video, frame), data_syn frames under `DATA_SYN_SCENE`."""
        return (DATA_SYN_SCENE if self.video is None else self.video), self.frame

    def sort_key(self) -> tuple:
        return self.name

    def __str__(self) -> str:
        return f"data_syn/{self.frame:06d}" if self.video is None else f"{self.video:04d}/{self.frame:06d}"


@dataclass(frozen=True)
class Meta:
    """A frame's meta.mat: poses (n,3,4) float64 metres object to camera, class_ids (n,) int
    (1-based), K (3,3) float64, factor_depth (depth PNG units per metre)."""

    poses: np.ndarray
    class_ids: np.ndarray
    K: np.ndarray
    factor_depth: float


def frame_paths(root: Path, frame: FrameId) -> dict:
    """{"color.png": path, ...} of the frame's four files (`FRAME_FILES`)."""
    folder = root / "data_syn" if frame.video is None else root / "data" / f"{frame.video:04d}"
    return {suffix: folder / f"{frame.frame:06d}-{suffix}" for suffix in FRAME_FILES}


def load_meta(path) -> Meta:
    """The checked content of one meta.mat (see `Meta`); a one-object file whose ``poses`` MATLAB
    saved as (3,4) is read as (3,4,1)."""
    import scipy.io

    path = Path(path)
    try:
        raw = scipy.io.loadmat(str(path), variable_names=list(META_KEYS))
    except FileNotFoundError:
        raise InputError("no such meta.mat file", path) from None
    except Exception as error:  # scipy raises ValueError, TypeError, MatReadError, OSError, zlib.error
        raise InputError(f"cannot read meta.mat ({type(error).__name__}: {error})", path) from None
    missing = [key for key in META_KEYS if key not in raw]
    if missing:
        raise InputError(f"meta.mat lacks {', '.join(missing)} (it needs {', '.join(META_KEYS)})", path)
    poses = _numeric(raw["poses"], "poses", path)
    if poses.shape == (3, 4):
        poses = poses[..., None]
    if poses.ndim != 3 or poses.shape[:2] != (3, 4):
        raise InputError(f"meta.mat poses must be (3,4,n), is {poses.shape}", path)
    ids = _numeric(raw["cls_indexes"], "cls_indexes", path)
    if ids.size != poses.shape[2] or ids.size != max(ids.shape, default=0):
        raise InputError(f"meta.mat cls_indexes must be ({poses.shape[2]},1) like poses, is {ids.shape}", path)
    if np.any(ids != np.round(ids)):
        raise InputError("meta.mat cls_indexes must be whole numbers", path)
    K = _numeric(raw["intrinsic_matrix"], "intrinsic_matrix", path)
    if K.shape != (3, 3) or not (K[0, 0] > 0 and K[1, 1] > 0):
        raise InputError(f"meta.mat intrinsic_matrix must be (3,3) with positive focal lengths, is {K.shape}", path)
    factor = _numeric(raw["factor_depth"], "factor_depth", path)
    if factor.size != 1 or not factor.ravel()[0] > 0:
        raise InputError(f"meta.mat factor_depth must be one positive number, is {factor.ravel()[:3].tolist()}",
                         path)
    return Meta(np.ascontiguousarray(poses.transpose(2, 0, 1)), ids.ravel().astype(np.int64), K,
                float(factor.ravel()[0]))


def _numeric(value, key: str, path: Path) -> np.ndarray:
    """``value`` as finite float64; `InputError` naming ``key`` otherwise."""
    try:
        array = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(f"meta.mat {key} is not numeric", path) from None
    if not np.all(np.isfinite(array)):
        raise InputError(f"meta.mat {key} holds non-finite values", path)
    return array


def load_classes(root) -> list:
    """The object names in class order (class id = index + 1): ROOT/classes.txt, else
    ROOT/image_sets/classes.txt, else the folder names under ROOT/models sorted."""
    root = Path(root)
    for path in (root / "classes.txt", root / "image_sets" / "classes.txt"):
        if path.is_file():
            try:
                names = [line.strip() for line in path.read_text().splitlines() if line.strip()]
            except (OSError, UnicodeDecodeError) as error:
                raise InputError(f"cannot read the class list ({error})", path) from None
            break
    else:
        path = root / "models"
        if not path.is_dir():
            raise InputError("no classes.txt, image_sets/classes.txt or models folder to name the classes", root)
        names = sorted(p.name for p in path.iterdir() if p.is_dir())
    if not names:
        raise InputError("names no classes", path)
    if len(set(names)) != len(names):
        raise InputError("names a class twice", path)
    return names


def load_image_set(path) -> list:
    """The sorted, distinct `FrameId` of an image set: lines ``0048/000001``,
    ``data/0048/000001`` or ``data_syn/000001`` (blank lines skipped)."""
    path = Path(path)
    try:
        lines = path.read_text().splitlines()
    except FileNotFoundError:
        raise InputError("no such image set file", path) from None
    except (OSError, UnicodeDecodeError) as error:
        raise InputError(f"cannot read the image set ({error})", path) from None
    frames = set()
    for number, line in enumerate(lines, start=1):
        if not line.strip():
            continue
        match = _LINE.fullmatch(line.strip())
        if match is None:
            raise InputError(f"line {number}: expected VIDEO/FRAME such as 0048/000001 (or data/0048/000001, "
                             f"data_syn/000001), got {line.strip()!r}", path)
        if match["syn"] is not None:
            frames.add(FrameId(None, int(match["syn"])))
        else:
            frames.add(FrameId(int(match["video"]), int(match["frame"])))
    if not frames:
        raise InputError("the image set lists no frame", path)
    return sorted(frames, key=FrameId.sort_key)


def model_file(models_dir: Path, name: str) -> Path | None:
    """The object's model: textured.obj, else textured_simple.obj, else points.xyz; None when
    it has none of them."""
    for file in MODEL_FILES:
        path = models_dir / name / file
        if path.is_file():
            return path
    return None
