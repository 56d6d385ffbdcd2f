"""Click options that more than one command takes.

`kpgen.datasets.synth.holefill.METHODS` and its DEFAULT_METHOD are written out here so that the
command starts without OpenCV; tests/test_cli_defaults.py holds them equal.
"""

from pathlib import Path

import click

HOLEFILL_METHODS = ("ffb6d", "multiscale", "fast", "multiscale-scaled", "fast-scaled")
HOLEFILL_DEFAULT = "ffb6d"

holefill_option = click.option(
    "--holefill", default=HOLEFILL_DEFAULT, show_default=True, type=click.Choice(HOLEFILL_METHODS),
    help="Hole filling of depth_filled (ffb6d: IP-Basic as FFB6D's YCB-Video loader runs it).")


def keypoints_dir_option(files: str):
    """--keypoints DIR of an importer; ``files``: which files it holds, for the help."""
    return click.option("--keypoints", "keypoints_dir", default=None, type=click.Path(path_type=Path),
                        help=f"Folder of keypoint files to use as they are ({files}); default: kpgen select files "
                             f"next to the mesh, else SIFT-FPS (on the shading for meshes without texture).")


def share_options(command):
    """--workers, --shard-index and --num-shards of an importer: plain integers, which the
    library checks (`kpgen.datasets.store.batch.check_share`), so a bad one is one error line."""
    command = click.option("--num-shards", default=1, show_default=True, type=int,
                           help="Jobs the dataset is split over (e.g. the size of a Slurm array).")(command)
    command = click.option("--shard-index", default=0, show_default=True, type=int,
                           help="This job's share: shards k with k % num-shards == shard-index.")(command)
    return click.option("--workers", default=1, show_default=True, type=int,
                        help="Processes converting frames, each with its own renderer (same bytes as 1).")(command)
