"""Training checkpoints that load without unpickling arbitrary objects.

A checkpoint holds the model, optimiser, scheduler and grad-scaler states, every RNG state,
the step and epoch, the network config and the object library it was trained for. Python
and NumPy RNG states are stored as tensors and lists, so ``torch.load(weights_only=True)``
reads the whole file.

Also the helpers that keep a stopped or failed job from leaving anything half-written:
`signals_held` (SIGINT and SIGTERM wait for a block to finish) and `staged_outputs` (a set of
output files appears all at once or not at all).
"""

import os
import random
import shutil
import signal
import tempfile
import threading
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import torch

from kpgen.errors import InputError

FORMAT = "kpgen-ffb6d-checkpoint"
VERSION = 1


def rng_state() -> dict:
    numpy_state = np.random.get_state()
    state = {
        "torch": torch.get_rng_state(),
        "numpy": {"keys": torch.from_numpy(numpy_state[1].astype(np.int64)), "pos": int(numpy_state[2]),
                  "has_gauss": int(numpy_state[3]), "cached": float(numpy_state[4])},
        "python": [list(random.getstate()[1]), random.getstate()[0]],
    }
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict):
    torch.set_rng_state(state["torch"])
    n = state["numpy"]
    np.random.set_state(("MT19937", n["keys"].numpy().astype(np.uint32), n["pos"], n["has_gauss"], n["cached"]))
    keys, version = state["python"]
    random.setstate((version, tuple(keys), None))
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def save_checkpoint(path, **content):
    """Write ``content`` (plus format and version) to ``path`` atomically: to ``path.tmp``,
    flushed and fsynced, then renamed. A failed write (a full disk, an I/O error) removes the
    temporary and raises `InputError` naming ``path``; whatever ``path`` held before stays as it
    was. So does a KeyboardInterrupt or SIGTERM during the write (re-raised)."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    sink = None
    try:
        with open(tmp, "wb") as handle:
            sink = _Sink(handle)
            torch.save({"format": FORMAT, "version": VERSION, **content}, sink)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(tmp, path)
    except BaseException as error:
        free = _free_space(path.parent)  # as the write found it
        tmp.unlink(missing_ok=True)
        if isinstance(error, (OSError, RuntimeError)):
            cause = sink.error if sink is not None and sink.error is not None else error
            kept = f"; the previous {path.name} is kept as it was" if path.is_file() else ""
            raise InputError(f"cannot write checkpoint ({_reason(cause)}{free}){kept}", path) from None
        raise


class _Sink:
    """The file torch.save writes to, keeping the OSError of a failed write: torch turns it into
    a RuntimeError without the errno ("unexpected pos ...") when it writes through its own code."""

    def __init__(self, handle):
        self.handle = handle
        self.error = None

    def write(self, data) -> int:
        try:
            return self.handle.write(data)
        except OSError as error:
            self.error = self.error or error
            raise

    def flush(self):
        try:
            self.handle.flush()
        except OSError as error:
            self.error = self.error or error
            raise


def _reason(error: BaseException) -> str:
    if isinstance(error, OSError) and error.strerror:
        return error.strerror
    return str(error).splitlines()[0][:200] if str(error) else type(error).__name__


def _free_space(folder: Path) -> str:
    try:
        free = shutil.disk_usage(folder).free
    except OSError:
        return ""
    return f", {free / 2 ** 20:.1f} MiB free there"


@contextmanager
def signals_held(deliver: bool = True):
    """Run the block with SIGINT and SIGTERM held back: one that arrives meanwhile takes effect
    when the block ends (``deliver``) or is dropped (``deliver=False``, for the cleanup of a job
    that stops anyway). Only the main thread handles signals; elsewhere this does nothing."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    caught = []

    def hold(signum, frame):
        caught.append(signum)

    previous = {s: signal.signal(s, hold) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for s, handler in previous.items():
            signal.signal(s, signal.SIG_DFL if handler is None else handler)
        if caught and deliver:
            signal.raise_signal(caught[0])


@contextmanager
def staged_outputs(out_dir, what: str = "outputs"):
    """Yields a fresh folder inside ``out_dir`` to write files into; when the block ends without
    error they are fsynced and moved into ``out_dir`` together (signals held meanwhile), so
    ``out_dir`` gets all of them or none and keeps its previous files otherwise. The staging
    folder is removed in every case; a failed write raises `InputError` naming ``out_dir``."""
    out_dir = Path(out_dir)
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
        stage = Path(tempfile.mkdtemp(prefix=".kpgen-", suffix=".tmp", dir=out_dir))
    except OSError as error:
        raise InputError(f"cannot write the {what} ({_reason(error)})", out_dir) from None
    try:
        yield stage
        files = sorted(p for p in stage.iterdir() if p.is_file())
        for file in files:
            with open(file, "rb+") as handle:
                os.fsync(handle.fileno())
        with signals_held():
            for file in files:
                os.replace(file, out_dir / file.name)
    except OSError as error:
        raise InputError(f"cannot write the {what} ({_reason(error)}{_free_space(out_dir)}); the folder "
                         f"keeps its previous files", out_dir) from None
    finally:
        shutil.rmtree(stage, ignore_errors=True)


def load_checkpoint(path, map_location="cpu") -> dict:
    """The checkpoint at ``path``; `InputError` for a missing, foreign or damaged file."""
    path = Path(path)
    if not path.is_file():
        raise InputError("no such checkpoint", path)
    try:
        content = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as error:  # torch raises many types for damaged or foreign files
        raise InputError(f"cannot read checkpoint ({type(error).__name__}: {str(error)[:200]})", path) from None
    if not isinstance(content, dict) or content.get("format") != FORMAT:
        raise InputError("not a kpgen FFB6D checkpoint", path)
    if content.get("version") != VERSION:
        raise InputError(f"checkpoint version {content.get('version')} is not supported (this kpgen reads {VERSION})",
                         path)
    return content
