"""`kpgen scenes generate`, `kpgen scenes fit-config` and `kpgen fill-depth`."""

import sys
from pathlib import Path

import click

from kpgen.cli.options import HOLEFILL_DEFAULT, HOLEFILL_METHODS
from kpgen.errors import InputError


@click.group("scenes")
def scenes():
    """Synthetic RGB-D training scenes."""


@scenes.command("generate")
@click.option("--objects", "library", required=True, type=click.Path(path_type=Path),
              help="Object library: a .toml/.json file or a folder of meshes.")
@click.option("--out", required=True, type=click.Path(path_type=Path), help="Dataset folder.")
@click.option("--num-scenes", required=True, type=click.IntRange(min=1))
@click.option("--shard-size", default=500, show_default=True, type=click.IntRange(min=1))
@click.option("--workers", default=1, show_default=True, type=click.IntRange(min=1))
@click.option("--shard-index", default=0, show_default=True, type=click.IntRange(min=0),
              help="This machine's share: shards k with k % num-shards == shard-index.")
@click.option("--num-shards", default=1, show_default=True, type=click.IntRange(min=1))
@click.option("--seed", default=0, show_default=True, type=int)
@click.option("--config", type=click.Path(path_type=Path), help="Scene settings (TOML); its keys override --preset's.")
@click.option("--preset", help="Scene settings imitating a test set: lmo (physics piles, needs pybullet) or ycbv "
                                   "(objects staged on a table).")
@click.option("--into", type=click.Path(path_type=Path),
              help="An imported real dataset (shards from-ycbv, from-bop, from-linemod): render the objects into its "
                   "frames, on their support plane, composited by depth.")
@click.option("--gl", default="egl", show_default=True, type=click.Choice(["egl", "osmesa"]))
def generate_command(library, out, num_scenes, shard_size, workers, shard_index, num_shards, seed, config, preset,
                     into, gl):
    """Render random scenes with exact ground truth into HDF5 shards (resumable)."""
    from tqdm import tqdm

    from kpgen.datasets.synth.generate import Job, generate
    from kpgen.datasets.synth.presets import preset as preset_settings
    from kpgen.datasets.synth.settings import read_config, settings_from_dict
    from kpgen.io import prepare_output_dir

    base = preset_settings(preset) if preset else {}
    values = {**base, **read_config(config), **({"into": str(into.resolve())} if into else {})}
    settings = settings_from_dict(values, config or (f"preset {preset}" if preset else "defaults"))
    prepare_output_dir(out)
    job = Job(library=library, out=out, num_scenes=num_scenes, settings=settings, seed=seed,
              shard_size=shard_size, shard_index=shard_index, num_shards=num_shards, workers=workers, gl=gl)
    with tqdm(unit="scene", file=sys.stderr, desc="scenes") as bar:
        summary = generate(job, progress=bar.update, notify=lambda line: bar.write(f"kpgen: {line}", file=sys.stderr))
    elsewhere = summary["shards_made_elsewhere"]
    click.echo(f"{out}: {summary['scenes_made']} scenes in {summary['shards_made']} new shards "
               f"({summary['shards_already_done']} were already complete"
               + (f", {elsewhere} left to another process making them" if elsewhere else "") + ")")


@scenes.command("fit-config")
@click.option("--data", required=True, type=click.Path(path_type=Path),
              help="Dataset to imitate (shards, e.g. from `kpgen shards from-bop`).")
@click.option("--out", required=True, type=click.Path(path_type=Path), help="Scene config TOML to write.")
@click.option("--objects", type=click.Path(path_type=Path),
              help="Object library to calibrate the occlusion on (generates a few small batches of scenes); "
                   "without it the level is chosen from the ladder's nominal shares.")
@click.option("--calibrate-scenes", default=12, show_default=True, type=click.IntRange(min=1),
              help="Scenes per calibration trial.")
@click.option("--calibrate-trials", default=3, show_default=True, type=click.IntRange(min=1),
              help="Calibration trials (a bisection over the occlusion ladder).")
@click.option("--seed", default=0, show_default=True, type=int, help="Seed of the calibration scenes.")
@click.option("--workers", default=1, show_default=True, type=click.IntRange(min=1))
def fit_config_command(data, out, objects, calibrate_scenes, calibrate_trials, seed, workers):
    """Write scene settings (TOML for `scenes generate --config`) that imitate a dataset's camera,
    distances, instances per frame, elevation and occlusion; prints target against fitted."""
    from kpgen.datasets.analysis.fit_config import fit_config, fit_table_text, write_config
    from kpgen.datasets.library import read_library

    if not out.parent.is_dir():
        raise InputError("the folder to write the scene config in does not exist", out.parent)
    if objects is not None:
        read_library(objects)
    fit = fit_config(data, objects, calibrate_scenes, calibrate_trials, seed, workers,
                     notify=lambda line: click.echo(f"kpgen: {line}", err=True))
    write_config(fit, out, data)
    click.echo(fit_table_text(fit))
    click.echo(f"kpgen: wrote {out}", err=True)


@click.command("fill-depth")
@click.argument("depth_in", type=click.Path(path_type=Path))
@click.argument("depth_out", type=click.Path(path_type=Path))
@click.option("--depth-scale", default=1.0, show_default=True, type=click.FloatRange(min=0, min_open=True),
              help="Millimetres per PNG unit (BOP's depth_scale).")
@click.option("--method", default=HOLEFILL_DEFAULT, show_default=True, type=click.Choice(HOLEFILL_METHODS))
@click.option("--blur", default="bilateral", show_default=True, type=click.Choice(["bilateral", "gaussian"]))
@click.option("--max-depth", default=3.0, show_default=True, type=click.FloatRange(min=0, min_open=True),
              help="Metres, the inversion depth: readings beyond it are holes to ffb6d, multiscale and fast, "
                   "kept as they are by the -scaled methods.")
@click.option("--extrapolate", is_flag=True, help="Extend the top rows upwards, as IP-Basic can.")
def fill_depth_command(depth_in, depth_out, depth_scale, method, blur, max_depth, extrapolate):
    """Fill the holes of a uint16 depth PNG with IP-Basic; writes a uint16 PNG of the same scale."""
    from kpgen.datasets.synth.holefill import fill_depth_png
    from kpgen.io import read_image, write_image

    raw = read_image(depth_in, what="depth image")
    out, far = fill_depth_png(raw, depth_scale, method, blur, max_depth, extrapolate, depth_in)
    write_image(depth_out, out)
    holes_before, holes_after = int((raw == 0).sum()), int((out == 0).sum())
    click.echo(f"{depth_out}: {holes_before - holes_after} of {holes_before} holes filled ({method}, {blur})"
               + (f"; {far} readings beyond {max_depth} m " + ("kept as they were" if method.endswith("-scaled")
                                                              else "taken as holes") if far else ""))
