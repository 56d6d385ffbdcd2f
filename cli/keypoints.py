"""`kpgen keypoints ...`: keypoint files checked against real data."""

from pathlib import Path

import click

from kpgen.constants import VISIB_TOLERANCE_MM


@click.group("keypoints")
def keypoints():
    """Keypoint files checked against real data (check)."""


@keypoints.command("check")
@click.option("--data", "dataset", required=True, type=click.Path(path_type=Path),
              help="A kpgen dataset with real frames (shards from-bop, from-ycbv or from-linemod).")
@click.option("--object", "obj_id", required=True, type=int, help="Object id in the dataset's library.")
@click.argument("kpfiles", nargs=-1, required=True, type=click.Path(path_type=Path))
@click.option("--radius-px", default=3.0, show_default=True, type=click.FloatRange(min=0.5),
              help="A detection within this many pixels of a keypoint's projection is a hit.")
@click.option("--detector", default="sift", show_default=True,
              type=click.Choice(["sift", "orb", "akaze"], case_sensitive=False))
@click.option("--depth-tolerance-mm", default=VISIB_TOLERANCE_MM, show_default=True, type=click.FloatRange(min=0),
              help="A keypoint is visible where its projected depth is this close to the real depth "
                   "(to the model's, where the real depth has a hole).")
@click.option("--seed", default=0, show_default=True, type=int, help="Seed of the plain-FPS baseline.")
@click.option("--out", "out_dir", default="keypoint_check", show_default=True, type=click.Path(path_type=Path))
def check_command(dataset, obj_id, kpfiles, radius_px, detector, depth_tolerance_mm, seed, out_dir):
    """Share of visible keypoints (KPFILE: N lines x y z, metres) that a detector finds in the
    object's real frames, beside plain FPS and chance; writes NAME_check.json and NAME_check.png."""
    from kpgen.datasets.analysis.keypoint_check import check_files, check_keypoints, read_keypoint_file, table
    from kpgen.io import prepare_output_dir, write_all_or_nothing

    sets = {str(path): read_keypoint_file(path) for path in kpfiles}
    prepare_output_dir(out_dir)
    report, checks = check_keypoints(dataset, obj_id, sets, radius_px, detector.lower(), depth_tolerance_mm, seed)
    files = check_files(report, checks)
    write_all_or_nothing(out_dir, files, "check file")
    click.echo(table(report))
    for name in files:
        click.echo(f"-> {Path(out_dir) / name}")
