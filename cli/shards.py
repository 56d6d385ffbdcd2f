"""`kpgen shards ...`: inspect, check, picture and convert datasets of HDF5 shards."""

import json
import sys
from pathlib import Path

import click

from kpgen.cli.options import holefill_option, keypoints_dir_option, share_options
from kpgen.errors import InputError


def _renderer():
    """The process's renderer, which the library functions are handed; imported here, not at
    start-up (pyrender takes a second), and whole (an interrupted import of it exits 1)."""
    from kpgen.signals import signals_held

    with signals_held():
        from kpgen.render.renderer import shared_renderer
    return shared_renderer()


@click.group("shards")
def shards():
    """Tools for datasets of HDF5 shards (info, verify, show, stats, from-bop, from-ycbv, from-linemod, export-bop,
    export-ycbv, export-linemod)."""


@shards.command("info")
@click.argument("dataset", type=click.Path(path_type=Path))
def shards_info_command(dataset):
    """Samples, objects, instances per object, visibility histogram and bytes, as JSON."""
    from kpgen.datasets.store.inspect import info

    click.echo(json.dumps(info(dataset), indent=2))


@shards.command("verify")
@click.argument("dataset", type=click.Path(path_type=Path))
@click.option("--spot-checks", default=3, show_default=True, type=click.IntRange(min=0),
              help="Samples whose ground truth is re-rendered and compared.")
def verify_command(dataset, spot_checks):
    """Check the manifest, every shard's checksum and format, and spot-check the ground truth."""
    from kpgen.datasets.store.inspect import verify

    problems = verify(dataset, spot_checks, _renderer() if spot_checks else None)
    for problem in problems:
        click.echo(f"kpgen: error: {problem}", err=True)
    if problems:
        sys.exit(2)
    click.echo(f"{dataset}: ok")


@shards.command("show")
@click.argument("dataset", type=click.Path(path_type=Path))
@click.option("--index", default=0, show_default=True, type=click.IntRange(min=0))
@click.option("--out", required=True, type=click.Path(path_type=Path), help="PNG to write.")
def show_command(dataset, index, out):
    """Picture of one sample: RGB with keypoints and 3D boxes, depth, filled depth, masks."""
    from kpgen.datasets.store.inspect import show
    from kpgen.io import write_image

    panel = show(dataset, index)
    write_image(out, panel[..., ::-1])
    click.echo(str(out))


@shards.command("export-bop")
@click.argument("dataset", type=click.Path(path_type=Path))
@click.argument("bop_dir", type=click.Path(path_type=Path))
@click.option("--split", default="test", show_default=True)
def export_bop_command(dataset, bop_dir, split):
    """Write the dataset as BOP scene folders plus models/ (mm)."""
    from kpgen.datasets.convert.to_bop import export_bop

    summary = export_bop(dataset, bop_dir, _renderer(), split=split)
    click.echo(json.dumps(summary, indent=2, default=str))


@shards.command("export-linemod")
@click.argument("dataset", type=click.Path(path_type=Path))
@click.argument("out", type=click.Path(path_type=Path))
@click.option("--split", default="train", show_default=True, type=click.Choice(["train", "test"]),
              help="The list (train.txt or test.txt) of each object folder that names all its frames; "
                   "the other is written empty.")
def export_linemod_command(dataset, out, split):
    """Write the dataset in LineMOD's preprocessed layout (data/NN/, models/ in mm, kps_orb9_fps/)."""
    from kpgen.datasets.convert.to_linemod import export_linemod

    _print_summary(export_linemod(dataset, out, split=split))


@shards.command("export-ycbv")
@click.argument("dataset", type=click.Path(path_type=Path))
@click.argument("out", type=click.Path(path_type=Path))
@click.option("--as", "layout", default="data", show_default=True, type=click.Choice(["data", "data_syn"]),
              help="data/NNNN/XXXXXX-* (videos) or data_syn/XXXXXX-* (one flat folder).")
@click.option("--video", default=None, type=click.IntRange(0, 9999),
              help="Put every frame in this video, numbered 1, 2, ... (default: a video per scene: the recorded "
                   "YCB-Video video or BOP scene, or the shard index of synthetic data).")
@click.option("--vertmap", is_flag=True, help="Add vertmap (object coordinates per labelled pixel) to meta.mat.")
@click.option("--split-instances", is_flag=True,
              help="Write a frame with two instances of one class as several frames (default: refuse it, as "
                   "label.png and meta.mat hold one instance per class).")
def export_ycbv_command(dataset, out, layout, video, vertmap, split_instances):
    """Write the dataset in YCB-Video's layout (data/ or data_syn/ frames, image_sets, classes.txt,
    models/NAME/points.xyz, ycb_kps/) as the PoseCNN, PVN3D and FFB6D loaders read it."""
    from kpgen.datasets.convert.to_ycbv import export_ycbv

    _print_summary(export_ycbv(dataset, out, _renderer() if vertmap else None, layout=layout, video=video,
                               vertmap=vertmap, split_instances=split_instances))


@shards.command("from-bop")
@click.argument("bop_dir", type=click.Path(path_type=Path))
@click.option("--split", required=True, help="BOP split folder, e.g. test, train_pbr, train_real.")
@click.option("--scenes", default=None, help="Comma-separated scene ids (default: all).")
@click.option("--out", required=True, type=click.Path(path_type=Path), help="Dataset folder to write.")
@click.option("--shard-size", default=500, show_default=True, type=click.IntRange(min=1))
@holefill_option
@keypoints_dir_option("obj_XXXXXX_8_kps.txt and obj_XXXXXX_corners.txt, as `kpgen select --mesh-dir` writes them")
@share_options
def from_bop_command(bop_dir, split, scenes, out, shard_size, holefill, keypoints_dir, workers, shard_index,
                     num_shards):
    """Convert real BOP data (LM, LM-O, YCB-V, T-LESS layouts) into shards, with filled depth."""
    from kpgen.datasets.convert.from_bop import from_bop

    try:
        scene_ids = [int(s) for s in (scenes or "").split(",") if s.strip()] or None
    except ValueError:
        raise InputError(f"--scenes must be comma-separated integers, got {scenes!r}") from None
    _writable_if_there(out)
    summary = from_bop(bop_dir, split, out, _renderer(), scenes=scene_ids, shard_size=shard_size,
                       holefill=holefill, keypoints_dir=keypoints_dir, workers=workers, shard_index=shard_index,
                       num_shards=num_shards)
    _print_summary(summary)


@shards.command("from-ycbv")
@click.argument("root", type=click.Path(path_type=Path))
@click.option("--out", required=True, type=click.Path(path_type=Path), help="Dataset folder to write.")
@click.option("--split", default="all", show_default=True,
              help="all, data_syn, an image set of ROOT/image_sets (train, val, keyframe, ...) or an image set file.")
@click.option("--videos", default="", help="Comma-separated video numbers, e.g. 0048,0049 (default: all).")
@click.option("--shard-size", default=500, show_default=True, type=click.IntRange(min=1))
@holefill_option
@keypoints_dir_option("NAME_8_kps.txt and NAME_corners.txt, e.g. FFB6D's ycb_kps/")
@share_options
def from_ycbv_command(root, out, split, videos, shard_size, holefill, keypoints_dir, workers, shard_index, num_shards):
    """Convert YCB-Video in its own layout (data/NNNN/XXXXXX-*, image_sets, models) into shards."""
    from kpgen.datasets.convert.from_ycbv import from_ycbv

    try:
        video_ids = [int(v) for v in videos.split(",") if v.strip()] or None
    except ValueError:
        raise InputError(f"--videos must be comma-separated video numbers, got {videos!r}") from None
    _writable_if_there(out)
    summary = from_ycbv(root, out, _renderer(), split=split, videos=video_ids, shard_size=shard_size,
                        holefill=holefill, keypoints_dir=keypoints_dir, workers=workers, shard_index=shard_index,
                        num_shards=num_shards)
    _print_summary(summary)


@shards.command("from-linemod")
@click.argument("root", type=click.Path(path_type=Path))
@click.option("--out", required=True, type=click.Path(path_type=Path), help="Dataset folder to write.")
@click.option("--objects", default="",
              help="Comma-separated object names as FFB6D names them (ape,cam,...; default: all of ROOT/data).")
@click.option("--split", default="test", show_default=True, type=click.Choice(["train", "test", "all"]),
              help="Frames of each folder's train.txt or test.txt, or all of its gt.yml.")
@click.option("--shard-size", default=500, show_default=True, type=click.IntRange(min=1))
@holefill_option
@keypoints_dir_option("NAME_8_kps.txt and NAME_corners.txt, e.g. FFB6D's kps_orb9_fps/")
@share_options
def from_linemod_command(root, out, objects, split, shard_size, holefill, keypoints_dir, workers, shard_index,
                         num_shards):
    """Convert LineMOD in its preprocessed layout (Linemod_preprocessed: data/NN/, models/) into shards."""
    from kpgen.datasets.convert.from_linemod import from_linemod

    names = [name.strip() for name in objects.split(",") if name.strip()] or None
    _writable_if_there(out)
    summary = from_linemod(root, out, _renderer(), objects=names, split=split, shard_size=shard_size,
                           holefill=holefill, keypoints_dir=keypoints_dir, workers=workers,
                           shard_index=shard_index, num_shards=num_shards)
    _print_summary(summary)


@shards.command("stats")
@click.argument("dataset", type=click.Path(path_type=Path))
@click.option("--compare", "others", multiple=True, type=click.Path(path_type=Path),
              help="Another dataset to compare with (repeatable): Wasserstein-1 and KS per distribution.")
@click.option("--out", default=None, type=click.Path(path_type=Path),
              help="Folder for stats.json and stats.png (histograms side by side).")
def stats_command(dataset, others, out):
    """Scene statistics (visibility, instances, distance, elevation, in-plane angle, box size,
    depth holes, objects) as JSON, compared with other datasets."""
    from kpgen.datasets.analysis.stats import stats_report
    from kpgen.io import encode_image, staged_outputs

    if out is not None:
        _writable_if_there(out)
    report, picture = stats_report(dataset, others)
    text = json.dumps(report, indent=1)
    if out is not None:
        with staged_outputs(out, "statistics") as stage:
            (stage / "stats.json").write_text(text + "\n")
            (stage / "stats.png").write_bytes(encode_image(stage / "stats.png", picture))
        click.echo(f"kpgen: wrote {out / 'stats.json'} and {out / 'stats.png'}", err=True)
    click.echo(text)


def _writable_if_there(out: Path):
    """An existing output folder proved writable before the input is read; a new one is made
    by the import once its input is checked, so that bad input leaves none behind."""
    from kpgen.io import prepare_output_dir

    if out.exists():
        prepare_output_dir(out)


def _print_summary(summary: dict):
    """An import's notes as kpgen lines on stderr, the rest as JSON on stdout."""
    for note in summary.get("notes", []):
        click.echo(f"kpgen: {note}", err=True)
    click.echo(json.dumps({k: v for k, v in summary.items() if k != "notes"}, indent=2, default=str))
