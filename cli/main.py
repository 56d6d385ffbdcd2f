"""The `kpgen` command: parses options and calls library functions, nothing more.

A user's mistake (a `KpgenError`) is printed as one line on stderr with exit status 2.
"""

import atexit
import json
import os
import signal
import sys
from pathlib import Path

import click

from kpgen.errors import InputError, Interrupted, KpgenError
from kpgen.signals import handle_stop_signals, signal_of

ERROR_EXIT = 2
# Commands whose process ends as soon as they have returned (see `_Group.main`): everything they
# write is written and closed (atomically) before they return.
QUICK_EXIT_COMMANDS = frozenset({"select"})


class _Group(click.Group):
    """A click group that turns `KpgenError` into one line and a non-zero exit, and Ctrl-C
    or SIGTERM (after the job's own cleanup) into one line and exit status 128 + signal."""

    def main(self, args=None, **extra):
        """As a process's command (arguments from ``sys.argv``), a `QUICK_EXIT_COMMANDS` command
        ends the process once it is done: exit status and messages as ever, atexit handlers run,
        stdout and stderr flushed, but the interpreter is not torn down (unloading numpy, scipy,
        trimesh, OpenCV and OpenGL takes about 0.25 s, a tenth of a small `kpgen select`)."""
        words = sys.argv[1:] if args is None else args
        if args is not None or not words or words[0] not in QUICK_EXIT_COMMANDS or not extra.get("standalone_mode", True):
            return super().main(args, **extra)
        try:
            super().main(args, **extra)
        except SystemExit as done:
            _exit_now(done.code)

    def invoke(self, ctx):
        handle_stop_signals()
        try:
            return super().invoke(ctx)
        except Interrupted as stop:
            click.echo(f"kpgen: interrupted: {stop}", err=True)
            ctx.exit(128 + stop.signum)
        except KpgenError as error:
            click.echo(f"kpgen: error: {error}", err=True)
            ctx.exit(ERROR_EXIT)
        except KeyboardInterrupt as stop:
            signum = signal_of(stop)
            click.echo(f"kpgen: interrupted by {signal.Signals(signum).name}: stopped cleanly, nothing "
                       f"half-written was left; run the same command again to continue", err=True)
            ctx.exit(128 + signum)


def _exit_now(code):
    """End the process with ``code`` (a `SystemExit` code: None, a number or a message) after the
    atexit handlers, with stdout and stderr flushed, without finalising the interpreter."""
    if code is None:
        code = 0
    elif not isinstance(code, int):
        print(code, file=sys.stderr)
        code = 1
    atexit._run_exitfuncs()
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):  # a closed pipe: as Python's own exit reports it
            code = code or 120
    os._exit(code)


@click.group(cls=_Group)
@click.version_option(package_name="kpgen")
def main():
    """kpgen: SIFT-FPS keypoints, synthetic RGB-D data and an FFB6D trainer for 6D object pose."""


@main.command("select")
@click.option("--mesh", "meshes", multiple=True, type=click.Path(path_type=Path),
              help="Mesh file (.ply, .obj, .glb, .gltf); repeat for several.")
@click.option("--mesh-dir", type=click.Path(path_type=Path), help="Folder of mesh files.")
@click.option("-n", "n", default=8, show_default=True, type=click.IntRange(min=1),
              help="Number of keypoints.")
@click.option("--views", default=64, show_default=True, type=click.IntRange(min=4),
              help="Selection views on a Fibonacci sphere.")
@click.option("--holdout-views", default=16, show_default=True, type=click.IntRange(min=1),
              help="Held-out views for the repeatability report.")
@click.option("--detector", default="sift", show_default=True,
              type=click.Choice(["sift", "orb", "akaze"], case_sensitive=False))
@click.option("--units", default="auto", show_default=True, type=click.Choice(["auto", "m", "mm"]))
@click.option("--seed", default=0, show_default=True, type=int)
@click.option("--image-size", default=480, show_default=True, type=click.IntRange(min=64, max=4096),
              help="Side of the square rendered views, pixels.")
@click.option("--radius-px", default=3.0, show_default=True, type=click.FloatRange(min=0.5),
              help="A detection within this many pixels counts as a repeat.")
@click.option("--out", "out_dir", default="keypoints", show_default=True, type=click.Path(path_type=Path))
@click.option("--name", help="Object name for the output files (one mesh only).")
@click.option("--vis", is_flag=True, help="Also write NAME_keypoints.png, a contact sheet of held-out views.")
@click.option("--workers", default=1, show_default=True, type=click.IntRange(min=1),
              help="Meshes processed in parallel.")
@click.option("--gl", default="egl", show_default=True, type=click.Choice(["egl", "osmesa"]),
              help="OpenGL platform for offscreen rendering.")
@click.option("--appearance", default="auto", show_default=True,
              type=click.Choice(["auto", "texture", "shading", "texture+shading", "photographic"]),
              help="What the detector sees: the unlit texture, the shading under fixed lights, or the "
                   "texture lit by it; auto: texture, or shading for a mesh without texture or colours; "
                   "photographic: views made like scenes' pictures (lights with shadows, materials, camera).")
@click.option("--photographic", is_flag=True, help="Short for --appearance photographic.")
@click.option("--elevation-deg", type=(float, float), default=None, metavar="LOW HIGH",
              help="Views only from this band of elevations above the object's x-y plane (+z up), "
                   "degrees  [default: the whole sphere].")
@click.option("--distance-m", type=(click.FloatRange(min=1e-3), click.FloatRange(min=1e-3)), default=None,
              metavar="NEAR FAR", help="Camera distances from the object's centre, metres, drawn uniformly  "
                                       "[default: the object fills 85% of the image].")
@click.option("--focal-px", type=click.FloatRange(min=1.0), default=None,
              help="Focal length, pixels; with distances the image is sized to hold the object, so it "
                   "appears at a real camera's pixel size  [default: 40 degree field of view].")
@click.option("--poses-from", type=click.Path(path_type=Path), default=None, metavar="DATASET",
              help="Views from the ground-truth poses of --object in this kpgen dataset (shards), "
                   "and its focal length unless --focal-px is given.")
@click.option("--object", "object_id", type=int, default=None, help="Object id for --poses-from.")
@click.option("--score-on-real", is_flag=True,
              help="Also score the candidates on the real frames (seed -1) of --poses-from with their "
                   "ground truth: detections there within --radius-px of a visible candidate's projection.")
@click.option("--real-weight", default=0.5, show_default=True, type=click.FloatRange(0, 1),
              help="With --score-on-real: weight of the real-frame repeatability in the score of a "
                   "candidate seen in a real frame (the rendered views' weigh 1 - this).")
@click.option("--blur-px", default=0.0, show_default=True, type=click.FloatRange(min=0),
              help="Gaussian blur of every view before detection, sigma in pixels.")
@click.option("--exposure", type=(click.FloatRange(min=0), click.FloatRange(min=0)), default=(1.0, 1.0),
              show_default=True, metavar="LOW HIGH", help="Exposure gain range, one gain drawn per view.")
@click.option("--noise", "noise_std", default=0.0, show_default=True, type=click.FloatRange(min=0),
              help="Gaussian sensor noise, standard deviation in 8-bit levels.")
@click.option("--jpeg-quality", default=0, show_default=True, type=click.IntRange(0, 100),
              help="JPEG re-encoding quality of every view (0: none).")
def select_command(meshes, mesh_dir, n, views, holdout_views, detector, units, seed, image_size,
                   radius_px, out_dir, name, vis, workers, gl, appearance, photographic, elevation_deg, distance_m,
                   focal_px, poses_from, object_id, score_on_real, real_weight, blur_px, exposure, noise_std,
                   jpeg_quality):
    """Choose SIFT-FPS keypoints for each mesh and write FFB6D keypoint files."""
    from functools import partial

    from kpgen.degrade import Degradation
    from kpgen.io import prepare_output_dir
    from kpgen.keypoints.job import JobSettings, run_batch
    from kpgen.mesh import find_meshes
    from kpgen.render.renderer import shared_renderer

    paths = list(meshes) + (find_meshes(mesh_dir) if mesh_dir else [])
    if not paths:
        raise InputError("select: give --mesh PATH or --mesh-dir DIR")
    if name and len(paths) > 1:
        raise InputError(f"--name {name!r} needs exactly one mesh, got {len(paths)}: "
                         + ", ".join(str(p) for p in paths))
    for path in paths:
        if not Path(path).is_file():
            raise InputError("no such file", path)
    _check_unique_names(paths, name)
    if (poses_from is None) != (object_id is None):
        raise InputError("--poses-from DATASET and --object ID go together")
    if poses_from is not None and len(paths) > 1:
        raise InputError(f"--poses-from needs exactly one mesh (the object's), got {len(paths)}")
    if elevation_deg is not None and not -90 <= elevation_deg[0] <= elevation_deg[1] <= 90:
        raise InputError(f"--elevation-deg {elevation_deg[0]:g} {elevation_deg[1]:g}: need -90 <= LOW <= HIGH <= 90")
    if distance_m is not None and distance_m[0] > distance_m[1]:
        raise InputError(f"--distance-m {distance_m[0]:g} {distance_m[1]:g}: NEAR must not exceed FAR")
    if score_on_real and poses_from is None:
        raise InputError("--score-on-real needs --poses-from DATASET --object ID (the real frames)")
    centres, real = (), ()
    if poses_from is not None:
        from kpgen.datasets.analysis.stats import camera_centres

        centres, dataset_focal = camera_centres(poses_from, object_id)
        focal_px = focal_px or dataset_focal
    if score_on_real:
        from kpgen.datasets.analysis.keypoint_check import real_frames

        real = real_frames(poses_from, object_id, detector.lower(), radius_px)
    appearance = "photographic" if photographic else appearance
    prepare_output_dir(out_dir)
    settings = JobSettings(n=n, views=views, holdout_views=holdout_views, detector=detector.lower(),
                           image_size=image_size, radius_px=radius_px, units=units, seed=seed,
                           appearance=appearance, elevation_deg=elevation_deg, distance_m=distance_m,
                           camera_centres=centres, focal_px=focal_px,
                           degradation=Degradation(blur_px, tuple(exposure), noise_std, jpeg_quality),
                           real_frames=real, real_weight=real_weight)
    jobs = [(path, name) for path in paths]
    if appearance == "photographic":
        from kpgen.datasets.synth.photo import photographic_renderer

        make_renderer = partial(photographic_renderer, gl)
    else:
        make_renderer = partial(shared_renderer, gl)
    outcomes = _with_progress(run_batch(jobs, settings, out_dir, vis, workers, make_renderer), len(jobs))
    failed = _print_outcomes(outcomes)
    if failed:
        sys.exit(ERROR_EXIT)


def _check_unique_names(paths, name):
    names = {}
    for path in paths:
        stem = name or Path(path).name.split(".")[0]
        if stem in names:
            raise InputError(f"writes the same files as {names[stem]} (both are named {stem!r}); "
                             f"run them separately with --name", path)
        names[stem] = path


def _with_progress(outcomes, total: int):
    """Collect outcomes with a progress bar on stderr (when there is more than one mesh)."""
    from tqdm import tqdm

    with tqdm(total=total, unit="mesh", disable=total < 2, file=sys.stderr) as bar:
        collected = []
        for outcome in outcomes:
            collected.append(outcome)
            bar.update(1)
        return collected


def _print_outcomes(outcomes) -> int:
    """One line per mesh (warnings and errors on stderr); the number of failures."""
    failed = 0
    for outcome in sorted(outcomes, key=lambda o: o.path):
        for note in outcome.notes:
            click.echo(f"kpgen: {outcome.name}: {note}", err=True)
        for warning in outcome.warnings:
            click.echo(f"kpgen: warning: {outcome.name}: {warning}", err=True)
        if outcome.error:
            failed += 1
            click.echo(f"kpgen: error: {outcome.error}", err=True)
            continue
        s = outcome.summary
        click.echo(f"{outcome.name}: {s['keypoints']} keypoints ({s['method']}), held-out repeatability "
                   f"{s['repeatability']:.3f} vs plain FPS {s['baseline']:.3f}, {s['seconds']:.2f} s -> "
                   f"{Path(outcome.files[0]).parent}")
    return failed


@main.command("info")
@click.option("--mesh", required=True, type=click.Path(path_type=Path), help="Mesh file.")
@click.option("--units", default="auto", show_default=True, type=click.Choice(["auto", "m", "mm"]))
def mesh_info_command(mesh, units):
    """Print a mesh's units, size, diameter, appearance and BOP models_info entry as JSON."""
    from kpgen.mesh import load_model

    model = load_model(mesh, units=units)
    extent = model.bbox_max - model.bbox_min
    info = {
        "path": str(model.path),
        "name": model.name,
        "units": model.units,
        "notes": list(model.notes),
        "size_m": extent.tolist(),
        "diameter_m": model.diameter,
        "vertices": len(model.vertices),
        "faces": len(model.faces),
        "textured": model.textured,
        "texture_sizes": [list(p.texture.shape[1::-1]) for p in model.parts if p.textured],
        "vertex_colors": any(p.colors is not None for p in model.parts),
        "sha256": model.mesh_hash,
        "models_info": model.bop_info(),
    }
    click.echo(json.dumps(info, indent=2))


@main.command("examples")
@click.argument("out_dir", type=click.Path(path_type=Path))
@click.option("--seed", default=0, show_default=True, type=int)
def examples_command(out_dir, seed):
    """Write the built-in textured example objects (a labelled can, a printed box) as GLB files."""
    from kpgen.examples import write_examples
    from kpgen.io import prepare_output_dir

    for path in write_examples(prepare_output_dir(out_dir), seed=seed):
        click.echo(str(path))


def _register_subcommands():
    """Command groups that live in their own modules."""
    from kpgen.cli.keypoints import keypoints
    from kpgen.cli.model import eval_command, model_info_command, predict_command, train_command
    from kpgen.cli.scenes import fill_depth_command, scenes
    from kpgen.cli.sensor import sensor
    from kpgen.cli.shards import shards

    main.add_command(scenes)
    main.add_command(shards)
    main.add_command(fill_depth_command)
    main.add_command(model_info_command)
    main.add_command(train_command)
    main.add_command(eval_command)
    main.add_command(predict_command)
    main.add_command(keypoints)
    main.add_command(sensor)


_register_subcommands()

if __name__ == "__main__":
    main()
