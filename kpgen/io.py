"""Files written whole or not at all, and images read and written with one-line errors.

Every output of kpgen goes through `write_atomic` (one file), `write_all_or_nothing` (a set of
files from bytes) or `staged_outputs` (a set of files written by other code): each is
written to a temporary name, flushed, fsynced and renamed, so a crash, an interrupt or a full
disk never leaves a half-written file, and the file that was there before stays as it was
when writing fails. A failure is an `InputError` naming the file and the operating system's
reason.
"""

import dataclasses
import json
import math
import numbers
import os
import re
import shutil
import sys
import tempfile
import tomllib
from contextlib import contextmanager
from pathlib import Path

import cv2
import numpy as np

from kpgen.errors import InputError
from kpgen.signals import signals_held

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp")


def os_reason(error: BaseException) -> str:
    """The operating system's words for ``error`` ("No space left on device"), also when a
    library (HDF5, torch) wrapped them in a message of its own."""
    if isinstance(error, OSError) and error.strerror:
        return error.strerror
    text = str(error)
    found = re.search(r"error message = '([^']*)'", text)
    if found:
        return found.group(1)
    return text.splitlines()[0][:200] if text else type(error).__name__


def free_space(folder) -> str:
    """", N MiB free there" for the file system of ``folder`` (empty when unknown)."""
    try:
        return f", {shutil.disk_usage(folder).free / 2 ** 20:.1f} MiB free there"
    except OSError:
        return ""


def fsync_folder(folder):
    """Make the renames in ``folder`` durable (best effort: not every file system allows it)."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def write_atomic(path, data, what: str = "file"):
    """Write ``data`` to ``path`` whole or not at all. ``data`` is bytes, or a function that
    writes into the binary file handle it is given (e.g. ``lambda f: torch.save(obj, f)``)."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp")
    try:
        with open(tmp, "wb") as handle:
            if callable(data):
                data(handle)
            else:
                handle.write(data)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(tmp, path)
    except BaseException as error:
        tmp.unlink(missing_ok=True)
        if isinstance(error, (OSError, RuntimeError)):
            kept = "; the file there before is unchanged" if path.is_file() else ""
            raise InputError(f"cannot write {what} ({os_reason(error)}{free_space(path.parent)}){kept}",
                             path) from None
        raise
    fsync_folder(path.parent)


def write_all_or_nothing(folder, files: dict, what: str = "file"):
    """Write ``files`` (name -> bytes) into ``folder`` together: each to ``.NAME.tmp`` first,
    then all renamed (signals held), so all appear or none does. The temporary names are
    fixed, so a rerun after a crash writes over what the crash left."""
    folder = Path(folder)
    temporaries = []
    try:
        for name, data in files.items():
            tmp = folder / f".{name}.tmp"
            temporaries.append((tmp, folder / name))
            try:
                with open(tmp, "wb") as handle:
                    handle.write(data)
                    handle.flush()
                    os.fsync(handle.fileno())
            except OSError as error:
                raise InputError(f"cannot write {what} ({os_reason(error)}{free_space(folder)}); the files "
                                 f"there before are unchanged", folder / name) from None
        with signals_held():
            for tmp, final in temporaries:
                os.replace(tmp, final)
    except BaseException:
        for tmp, _ in temporaries:
            tmp.unlink(missing_ok=True)
        raise
    fsync_folder(folder)


@contextmanager
def staged_outputs(out_dir, what: str = "outputs"):
    """Yields a fresh hidden folder inside ``out_dir`` to write files into; when the block ends
    without error they are fsynced and moved into ``out_dir`` together (signals held
    meanwhile), so ``out_dir`` gets all of them or none and keeps its previous files
    otherwise. The staging folder is removed in every case."""
    out_dir = Path(out_dir)
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
        stage = Path(tempfile.mkdtemp(prefix=".kpgen-", suffix=".tmp", dir=out_dir))
    except OSError as error:
        raise InputError(f"cannot write the {what} ({os_reason(error)})", out_dir) from None
    try:
        yield stage
        files = sorted(p for p in stage.iterdir() if p.is_file())
        for file in files:
            with open(file, "rb+") as handle:
                os.fsync(handle.fileno())
        with signals_held():
            for file in files:
                os.replace(file, out_dir / file.name)
        fsync_folder(out_dir)
    except OSError as error:
        raise InputError(f"cannot write the {what} ({os_reason(error)}{free_space(out_dir)}); the folder "
                         f"keeps its previous files", out_dir) from None
    finally:
        shutil.rmtree(stage, ignore_errors=True)


def prepare_output_dir(path) -> Path:
    """Create ``path`` if needed and prove it is writable, before any work is done."""
    path = Path(path)
    try:
        path.mkdir(parents=True, exist_ok=True)
        probe = path / f".kpgen-write-test-{os.getpid()}"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as error:
        raise InputError(f"output folder is not writable ({os_reason(error)})", path) from None
    return path


def toml_value(value) -> str:
    """The TOML literal of a bool, integer, real number (inf and nan too), string or list of
    them (numpy scalars included), for the TOML files kpgen writes."""
    if isinstance(value, (bool, np.bool_)):
        return "true" if value else "false"
    if isinstance(value, numbers.Integral):
        return str(int(value))
    if isinstance(value, numbers.Real):
        value = float(value)
        if math.isnan(value):
            return "nan"
        if math.isinf(value):
            return "inf" if value > 0 else "-inf"
        return repr(value)
    if isinstance(value, str):
        return json.dumps(value)  # a JSON string is a TOML basic string
    return "[" + ", ".join(toml_value(v) for v in value) + "]"


def table_toml(name: str, model) -> str:
    """Every field of the dataclass ``model`` as a TOML ``[name]`` table (text)."""
    lines = [f"[{name}]"] + [f"{item.name} = {toml_value(getattr(model, item.name))}"
                             for item in dataclasses.fields(model)]
    return "\n".join(lines) + "\n"


def read_toml(path, what: str) -> dict:
    """The document of the TOML file ``path``; `InputError` "cannot read {what} file (why)"
    naming it when it is missing, unreadable or not TOML."""
    try:
        return tomllib.loads(Path(path).read_text())
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as error:
        reason = error.strerror if isinstance(error, OSError) and error.strerror else error
        raise InputError(f"cannot read {what} file ({reason})", path) from None


def check_real(name, value, low=None, high=None, low_open=False, high_open=False, inf=False) -> None:
    """Raise ValueError naming ``name`` unless ``value`` is a real number (finite unless ``inf``)
    within ``low``..``high`` (either end open where asked)."""
    is_number = isinstance(value, numbers.Real) and not isinstance(value, bool)
    if not is_number or math.isnan(value) or (math.isinf(value) and not inf):
        raise ValueError(f"{name} must be a {'' if inf else 'finite '}number, got {value!r}")
    if low is not None and (value <= low if low_open else value < low):
        raise ValueError(f"{name} must be {'>' if low_open else '>='} {low}, got {value!r}")
    if high is not None and (value >= high if high_open else value > high):
        raise ValueError(f"{name} must be {'<' if high_open else '<='} {high}, got {value!r}")



# -- images -------------------------------------------------------------------------------


def image_size(path) -> tuple:
    """(height, width) of an image from its header only (nothing is decoded); `InputError`
    naming it when the header is damaged or it is no image."""
    import struct
    import warnings

    from PIL import Image

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)  # only the header is read
            with Image.open(path) as image:
                return image.size[1], image.size[0]
    except (OSError, SyntaxError, ValueError, EOFError, struct.error, Image.DecompressionBombError) as error:
        # Pillow's words for damaged headers: SyntaxError "broken PNG file", ...
        raise InputError(f"cannot read the image's header, it is damaged or not an image ({error})", path) from None


def read_image(path, flags: int = cv2.IMREAD_UNCHANGED, what: str = "image") -> np.ndarray:
    """The image file ``path`` decoded by OpenCV with ``flags`` (colour comes BGR); `InputError`
    naming it when it is missing, unreadable or undecodable (a truncated or damaged PNG), with
    the decoder's own words, which are not printed."""
    path = Path(path)
    try:
        data = np.frombuffer(path.read_bytes(), np.uint8)
    except FileNotFoundError:
        raise InputError(f"no such {what} file", path) from None
    except OSError as error:
        raise InputError(f"cannot read {what} ({os_reason(error)})", path) from None
    if not data.size:
        raise InputError(f"{what} file is empty", path)
    with _stderr_captured() as said:
        try:
            image = cv2.imdecode(data, flags)
        except cv2.error as error:
            image, said = None, [str(error).strip().splitlines()[-1]]
    if image is None:
        reason = "; ".join(dict.fromkeys(said)) or "not an image format OpenCV reads"
        raise InputError(f"cannot decode {what}, it is damaged or not an image ({reason[:200]})", path)
    return image


def encode_image(path, image: np.ndarray) -> bytes:
    """``image`` (OpenCV channel order) encoded as ``path``'s suffix says; `InputError` naming it."""
    try:
        ok, data = cv2.imencode(Path(path).suffix or ".png", image)
    except cv2.error:
        ok = False
    if not ok:
        raise InputError(f"cannot encode a {image.dtype} {image.shape} image as {Path(path).suffix}", path)
    return data.tobytes()


def write_image(path, image: np.ndarray, what: str = "image"):
    """Write ``image`` (OpenCV channel order) to ``path`` whole or not at all."""
    write_atomic(path, encode_image(path, image), what)


@contextmanager
def _stderr_captured():
    """What C libraries (libpng, libtiff, OpenCV's log) print on file descriptor 2 meanwhile,
    caught instead of shown: yields a list that gets the lines."""
    lines = []
    sys.stderr.flush()
    saved = os.dup(2)
    try:
        with tempfile.TemporaryFile() as capture:
            os.dup2(capture.fileno(), 2)
            try:
                yield lines
            finally:
                os.dup2(saved, 2)
                capture.seek(0)
                lines += [line.strip() for line in capture.read().decode("utf-8", "replace").splitlines()
                          if line.strip()]
    finally:
        os.close(saved)
