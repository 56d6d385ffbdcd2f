"""`kpgen model-info`, `kpgen train`, `kpgen eval` and `kpgen predict`.

Option defaults and choice lists come from the settings dataclasses of `kpgen.model.settings`
(torch-free, so the command starts fast); the library is imported when a command runs.
"""

from pathlib import Path

import click

from kpgen.model.settings import PRESET_NAMES, EstimatorOptions, TrainConfig


@click.command("model-info")
@click.option("--preset", default="ycb", show_default=True, type=click.Choice(PRESET_NAMES))
@click.option("--classes", type=click.IntRange(min=2), help="Classes including background.")
@click.option("--keypoints", type=click.IntRange(min=1), help="Keypoints per object.")
def model_info_command(preset, classes, keypoints):
    """Parameter count per component (ResNet, PSP, RandLA encoder/decoder, fusion, heads)."""
    from kpgen.model.net.config import PRESETS
    from kpgen.model.net.ffb6d import describe

    overrides = {k: v for k, v in (("n_classes", classes), ("n_keypoints", keypoints)) if v}
    click.echo(describe(PRESETS[preset](**overrides)))


def _data_and_weight(_ctx, _param, values) -> tuple:
    """``--data DS[:WEIGHT]`` values as (folder, weight or None): the part after the last colon
    is the weight when it is a number."""
    parsed = []
    for value in values:
        folder, _, weight = value.rpartition(":")
        try:
            parsed.append((Path(folder), float(weight)) if folder else (Path(value), None))
        except ValueError:
            parsed.append((Path(value), None))
    return tuple(parsed)


@click.command("train")
@click.option("--data", "data", multiple=True, callback=_data_and_weight, metavar="DS[:WEIGHT]",
              help="Training dataset folder; repeat for several. With weights (DS:0.8 --data REAL:0.2) each "
                   "frame is drawn from a dataset in proportion to its weight, as FFB6D mixes synthetic and "
                   "real frames; without, every sample once per epoch.")
@click.option("--val", type=click.Path(path_type=Path), help="Validation dataset folder.  [required]")
@click.option("--out", "out_dir", type=click.Path(path_type=Path), help="Run folder.  [required]")
@click.option("--config", type=click.Path(path_type=Path), help="Training settings (TOML; see --print-config).")
@click.option("--print-config", is_flag=True,
              help="Print every training setting (with --config's values), as a TOML file --config reads, and "
                   "the --data mixture, and exit.")
@click.option("--resume", is_flag=True, help="Continue from OUT/last.pt exactly.")
@click.option("--backbone-weights", type=click.Path(path_type=Path),
              help="A torchvision-format ResNet34 state dict (never downloaded).")
@click.option("--skip-bad", is_flag=True, default=TrainConfig.skip_bad,
              help="Skip samples that cannot be read or used (damaged shards), and name them at the end "
                   "(the skip_bad setting).")
@click.option("--max-minutes", type=click.FloatRange(min=0),
              help="Wall-clock budget in minutes: stop at the step boundary past it, validate and save last.pt "
                   "(the max_minutes setting; 0: none).")
def train_command(data, val, out_dir, config, print_config, resume, backbone_weights, skip_bad, max_minutes):
    """Train FFB6D on shards; run under torchrun for several GPUs or machines.

    Ctrl-C or SIGTERM saves OUT/last.pt and stops; --resume continues from it."""
    from dataclasses import replace

    from kpgen.io import prepare_output_dir
    from kpgen.model.train.trainer import config_text, mixture_text, read_train_config, skipped_note, train

    settings = read_train_config(config)
    if skip_bad:
        settings = replace(settings, skip_bad=True)
    if max_minutes is not None:
        settings = replace(settings, max_minutes=max_minutes)
    if print_config:
        click.echo(config_text(settings) + mixture_text(data), nl=False)
        return
    for name, value in (("--data", data), ("--val", val), ("--out", out_dir)):
        if not value:
            raise click.UsageError(f"Missing option '{name}'.")
    prepare_output_dir(out_dir)
    figures = train(list(data), val, out_dir, settings, resume=resume, backbone_weights=backbone_weights)
    if figures.get("skipped"):
        click.echo(f"kpgen: warning: {skipped_note(figures['skipped'])}", err=True)
    if figures.get("note"):
        click.echo(f"kpgen: {figures['note']}", err=True)
    click.echo(f"{out_dir}: step {figures['step']}, loss {figures.get('total', float('nan')):.4f}; "
               f"checkpoints last.pt and best.pt")


def estimator_options(command):
    """The `EstimatorOptions` of ``kpgen eval --checkpoint`` and ``kpgen predict`` as options."""
    defaults = EstimatorOptions()
    options = [
        click.option("--min-score", default=defaults.min_score, show_default=True, type=click.FloatRange(0, 1),
                     help="Drop instances holding a smaller share of the frame's points."),
        click.option("--max-instances", default=defaults.max_instances, type=click.IntRange(min=0),
                     help="Most instances kept per object (0: no limit). Default: the most of each object in "
                          "one training frame, as the checkpoint records."),
        click.option("--icp", is_flag=True, default=defaults.icp, help="Refine each pose with point-to-plane ICP."),
    ]
    for option in reversed(options):
        command = option(command)
    return command


EVAL_PROTOCOLS = ("ycbv", "linemod", "lmo")  # kpgen.model.eval.protocols.PROTOCOLS, without importing it (start-up)
EVAL_REFERENCES = ("ffb6d",)  # kpgen.model.eval.protocols.REFERENCES


@click.command("eval")
@click.option("--checkpoint", type=click.Path(path_type=Path), help="A kpgen train checkpoint.")
@click.option("--poses", type=click.Path(path_type=Path), help="A BOP results CSV from any method.")
@click.option("--data", required=True, type=click.Path(path_type=Path), help="Dataset folder.")
@click.option("--out", "out_dir", required=True, type=click.Path(path_type=Path))
@click.option("--protocol", type=click.Choice(EVAL_PROTOCOLS),
              help="Print the paper's table: ycbv (YCB-Video keyframes, ADD-S / ADD(S) AUC), linemod or lmo "
                   "(ADD(-S)-0.1d). Default: kpgen's own table.")
@click.option("--keyframes", type=click.Path(path_type=Path),
              help="YCB-Video keyframe list for --protocol ycbv (default: image_sets/keyframe.txt of the "
                   "dataset's source).")
@click.option("--reference", type=click.Choice(EVAL_REFERENCES), help="Print a paper's figures beside (--protocol).")
@estimator_options
def eval_command(checkpoint, poses, data, out_dir, protocol, keyframes, reference, min_score, max_instances, icp):
    """ADD-S / ADD(S) AUC and ADD-0.1d per object, plots, per-frame poses and a BOP CSV."""
    import sys

    from tqdm import tqdm

    from kpgen.errors import InputError
    from kpgen.io import prepare_output_dir
    from kpgen.model.eval.evaluate import evaluate_checkpoint, evaluate_csv, table_text
    from kpgen.model.eval.protocols import protocol_text

    if (checkpoint is None) == (poses is None):
        raise InputError("give exactly one of --checkpoint and --poses")
    if (reference or keyframes) and not protocol:
        raise InputError(f"{'--reference' if reference else '--keyframes'} needs --protocol")
    prepare_output_dir(out_dir)
    paper = {"protocol": protocol, "keyframes": keyframes, "reference": reference}
    if checkpoint:
        options = EstimatorOptions(min_score=min_score, max_instances=max_instances, icp=icp)
        with tqdm(unit="frame", file=sys.stderr) as bar:
            summary = evaluate_checkpoint(checkpoint, data, out_dir, options, progress=bar.update, **paper)
    else:
        summary = evaluate_csv(poses, data, out_dir, **paper)
    for note in summary.get("notes", []):
        click.echo(f"kpgen: {note}", err=True)
    table = summary.get("protocol")
    for warning in (table or summary)["warnings"]:
        click.echo(f"kpgen: warning: {warning}", err=True)
    text = protocol_text(dict(table, warnings=[])) if table else table_text(summary)
    click.echo(text, nl=False)


@click.command("predict")
@click.option("--checkpoint", required=True, type=click.Path(path_type=Path))
@click.option("--rgb", "rgb_path", required=True, type=click.Path(path_type=Path))
@click.option("--depth", "depth_path", required=True, type=click.Path(path_type=Path), help="uint16 PNG.")
@click.option("--K", "K", required=True, help="Intrinsics fx,fy,cx,cy (pixels).")
@click.option("--depth-scale", default=1.0, show_default=True, type=float, help="Millimetres per depth unit.")
@click.option("--out", "out_dir", required=True, type=click.Path(path_type=Path))
@estimator_options
def predict_command(checkpoint, rgb_path, depth_path, K, depth_scale, out_dir, min_score, max_instances, icp):
    """Poses of one RGB-D frame as JSON, and an overlay PNG of outlines and keypoints."""
    from kpgen.io import prepare_output_dir
    from kpgen.model.pose.predict import parse_K, predict

    camera = parse_K(K)
    prepare_output_dir(out_dir)
    options = EstimatorOptions(min_score=min_score, max_instances=max_instances, icp=icp)
    poses = predict(checkpoint, rgb_path, depth_path, camera, out_dir, depth_scale, options)
    click.echo(f"{out_dir}: {len(poses)} objects found" + "".join(
        f"\n  {p['name']}: t = ({p['t'][0]:.3f}, {p['t'][1]:.3f}, {p['t'][2]:.3f}) m, score {p['score']:.2f}"
        for p in poses))
