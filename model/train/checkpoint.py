"""Training checkpoints that load without unpickling arbitrary objects.

A checkpoint holds the model, optimiser, scheduler and grad-scaler states, every RNG state,
the step and epoch, the network config and the object library it was trained for. Python
and NumPy RNG states are stored as tensors and lists, so ``torch.load(weights_only=True)``
reads the whole file.

`save_checkpoint` writes one atomically, with an error that names the checkpoint and says the
previous one is kept; the generic helpers (`kpgen.io`, `kpgen.signals`) do the rest.
"""

import random
from pathlib import Path

import numpy as np
import torch

from kpgen.errors import InputError
from kpgen.io import write_atomic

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
    """Write ``content`` (plus format and version) to ``path`` whole or not at all
    (`kpgen.io.write_atomic`): a failed write (a full disk, an I/O error) raises `InputError`
    naming ``path`` and the operating system's reason, and whatever ``path`` held before stays
    as it was; so does a KeyboardInterrupt or SIGTERM during the write (re-raised)."""

    def write(handle):
        sink = _Sink(handle)
        try:
            torch.save({"format": FORMAT, "version": VERSION, **content}, sink)
        except RuntimeError:
            if sink.error is not None:  # the OSError behind torch's message
                raise sink.error from None
            raise

    write_atomic(path, write, "checkpoint")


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
