"""A small disk for the full-disk faults: a tmpfs mounted over a folder while a test runs."""

import os
import shutil
import subprocess
from pathlib import Path

import pytest


class SmallDisk:
    """A tmpfs of ``size`` (mount's syntax, e.g. "4m") at ``folder``, unmounted on exit; the
    test is skipped with the reason when it does not run as root or cannot mount."""

    def __init__(self, folder: Path, size: str):
        if os.geteuid() != 0:
            pytest.skip("mounting a small tmpfs to fill the disk needs root")
        folder.mkdir(parents=True, exist_ok=True)
        mounted = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(folder)],
                                 capture_output=True, text=True)
        if mounted.returncode != 0:
            pytest.skip(f"cannot mount a tmpfs here: {mounted.stderr.strip()}")
        self.folder = folder

    def grow(self, size: str = "256m"):
        """Room again, the files kept."""
        subprocess.run(["mount", "-o", f"remount,size={size}", str(self.folder)], check=True)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        if subprocess.run(["umount", str(self.folder)], capture_output=True).returncode != 0:
            subprocess.run(["umount", "-l", str(self.folder)], capture_output=True)


def fill(folder: Path, leave: int, name: str = "filler") -> Path:
    """A file that leaves about ``leave`` bytes free on the file system of ``folder``."""
    filler = folder / name
    free = shutil.disk_usage(folder).free
    with open(filler, "wb") as handle:
        handle.write(b"\0" * max(0, free - leave))
    return filler
