"""`kpgen sensor fit`: a depth sensor and a colour camera fitted to the real frames of an imported dataset."""

from pathlib import Path

import click


@click.group("sensor")
def sensor():
    """Depth sensor and colour camera models: fit them to real frames."""


@sensor.command("fit")
@click.option("--data", "data_dir", required=True, type=click.Path(path_type=Path),
              help="A kpgen dataset imported from real frames (from-bop, from-ycbv, from-linemod).")
@click.option("--out", "out_path", default="sensor.toml", show_default=True, type=click.Path(path_type=Path),
              help="The fitted [sensor] and [camera] tables (TOML).")
@click.option("--seed", default=0, show_default=True, type=int, help="Seed of the calibrating simulations.")
@click.option("--gl", default="egl", show_default=True, type=click.Choice(["egl", "osmesa"]))
def fit_command(data_dir, out_path, seed, gl):
    """Fit noise, edge dropout and holes of a structured-light sensor to real depth vs GT-rendered depth,
    and noise, blur, JPEG and exposure of the colour camera to the real colour frames."""
    from kpgen.datasets.analysis.camera_fit import camera_table, fit_camera_dataset
    from kpgen.datasets.analysis.sensor_fit import comparison_table, fit_dataset
    from kpgen.datasets.synth.camera import camera_toml
    from kpgen.datasets.synth.sensor import sensor_toml
    from kpgen.io import write_atomic
    from kpgen.render.renderer import shared_renderer

    model, real, simulated = fit_dataset(data_dir, shared_renderer(gl), seed=seed)
    camera, real_colour, simulated_colour = fit_camera_dataset(data_dir, seed=seed)
    write_atomic(out_path, (sensor_toml(model) + "\n" + camera_toml(camera)).encode(), "sensor file")
    click.echo(comparison_table({"real": real, "fitted": simulated}))
    click.echo(camera_table(real_colour, simulated_colour, camera))
    click.echo(f"-> {out_path}")
