"""`kpgen model-info` and `kpgen train`."""

from pathlib import Path

import click


@click.command("model-info")
@click.option("--preset", default="ycb", show_default=True, type=click.Choice(["ycb", "linemod", "tiny"]))
@click.option("--classes", type=click.IntRange(min=2), help="Classes including background.")
@click.option("--keypoints", type=click.IntRange(min=1), help="Keypoints per object.")
def model_info_command(preset, classes, keypoints):
    """Parameter count per component (ResNet, PSP, RandLA encoder/decoder, fusion, heads)."""
    from kpgen.model.ffb6d import describe
    from kpgen.model.train import PRESETS

    overrides = {k: v for k, v in (("n_classes", classes), ("n_keypoints", keypoints)) if v}
    click.echo(describe(PRESETS[preset](**overrides)))


@click.command("train")
@click.option("--data", "data", multiple=True, required=True, type=click.Path(path_type=Path),
              help="Training dataset folder; repeat for several.")
@click.option("--val", required=True, type=click.Path(path_type=Path), help="Validation dataset folder.")
@click.option("--out", "out_dir", required=True, type=click.Path(path_type=Path), help="Run folder.")
@click.option("--config", type=click.Path(path_type=Path), help="Training settings (TOML).")
@click.option("--resume", is_flag=True, help="Continue from OUT/last.pt exactly.")
@click.option("--backbone-weights", type=click.Path(path_type=Path),
              help="A torchvision-format ResNet34 state dict (never downloaded).")
def train_command(data, val, out_dir, config, resume, backbone_weights):
    """Train FFB6D on shards; run under torchrun for several GPUs or machines."""
    from kpgen.keypoint_io import prepare_output_dir
    from kpgen.model.train import read_train_config, train

    settings = read_train_config(config)
    prepare_output_dir(out_dir)
    figures = train(list(data), val, out_dir, settings, resume=resume, backbone_weights=backbone_weights)
    click.echo(f"{out_dir}: step {figures['step']}, loss {figures.get('total', float('nan')):.4f}; "
               f"checkpoints last.pt and best.pt")
