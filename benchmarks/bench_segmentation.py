"""Sim-to-real on RGB alone: which photographic features of the scenes help a segmenter on real photos?

A CPU-cheap, dense figure beside ``bench_sim2real.py``: per generator setting, a small U-Net
learns RGB -> per-pixel class (background + one class per library object) from synthetic
scenes only, and is scored by mask IoU on every real photo here with exact labels.

1. Library: seven objects in one library (ids 1-7), so one generation and one network per
   setting serve both real test sets, and each test set's objects are hard distractors for the
   other's: the four YCB-Video objects of ``ycbv_0001`` (002_master_chef_can, 003_cracker_box,
   004_sugar_box, 006_mustard_bottle; ``textured_simple.obj``, whose ``texture_map.png`` is
   absent, so their meshes show one uniform grey, while the real ones are printed; by default
   the generator paints them anew in every scene, ``untextured = "painted"``: the network can
   tell them apart by shape alone, and their real IoU measures shape transfer under a large
   colour gap) and the LM-O ape, can and duck (``bop_lmo_mini``, PLYs with vertex
   colours). Keypoint files (needed by the generator and the importers, unused here): plain
   FPS, 8 mesh vertices, and the bounding-box corners. Expect small real figures: in a trial
   (60 ``all_on`` scenes, 420 steps) the held-out synthetic mIoU reached 0.66 and the real one
   0.017, the network marking the real white table as the grey objects.
2. Real test set, 21 frames: the 20 frames of YCB-Video video 0001 (``kpgen shards from-ycbv``:
   masks from ``label.png``) and LM-O scene 2 frame 3, the one LM-O frame with depth
   (``from-bop --split test``: the three modelled objects rendered at their ground-truth poses
   and cut by the real depth; the five unmodelled LM-O objects are background). Each frame is
   resized (area; labels nearest) so that its focal length is the training camera's (YCB-Video
   frames to 320x240, the LM-O frame from fx 572 to 596x447), so objects have their training
   size in pixels. The 20 YCB frames are one slow camera move (1.4 degrees, 3.4 cm): they are
   views of ONE scene, so an interval over frames measures view jitter, not scene variance;
   train several seeds (``--seeds``) for the interval that counts.
3. Settings (``--settings``), each the ``ycbv`` preset's layout (staged table scenes, 4-5
   objects, a Kinect at about 1 m) at 320x240 with YCB-Video's Kinect scaled by 1/2:
   ``all_on`` (the photographic defaults), one feature off each (``shadows``,
   ``ambient_occlusion``, ``specular``, ``environment`` = uniform light and pattern
   backgrounds, ``table_materials`` = patterns, ``camera`` = the ideal colour camera,
   ``paint`` = the grey meshes as they are) and ``plain`` (all seven off). Training seed s
   (1..``--seeds``) is the dataset seed of the ``--scenes`` training scenes and 16 more held
   out (the last 16 samples of the same dataset: other scenes, the same pools of rooms and
   distractor shapes) and the network's initialisation: the same seed set for every setting.
4. Model and budget, the same for every setting: a U-Net (a 4x4 stride-4 stem, four levels of
   widths 12-96, 0.28 M parameters), cross-entropy, Adam (lr 2e-3, cosine to 1e-4), ``--steps``
   steps of ``--batch`` whole 320x240 frames (``--crop`` for random crops), horizontal flips
   (``--augment colour`` adds gain and contrast jitter; off by default, since it would stand in
   for the camera features measured here). Every ``--eval-every`` steps: mIoU on the held-out
   synthetic frames and on the real frames (the learning curve; the change of its last two
   points shows whether the budget was enough). On 2 quiet cores a step takes about 0.2 s and a
   scene about 0.25 s to make, so a setting takes about 3.5 min with the defaults. Two torch
   threads slow down several times when another job holds one of the two cores; ``--threads 1``
   is then the faster choice.
5. Figures: per object, IoU of predicted class pixels against labelled pixels pooled over the
   frames; mIoU, their mean over the seven objects; and the objects IoU, class-agnostic (any
   object predicted against any object labelled: whether the network finds the objects in a
   real photo at all, apart from naming them). 95 % bootstrap intervals (1000 resamples,
   seeded): frames resampled with replacement within each real test set (so each resample
   holds all seven objects; the single LM-O frame adds no spread), and training seeds too when
   there are several. The ablation compares each feature off with ``all_on``, on both
   figures: "helps" or "hurts" only where their intervals do not overlap, else "not shown to help"; beside it the
   paired difference (the same resamples for both) and its interval. With one seed (the
   default) the intervals hold the frame resampling alone, narrow for views of one scene, and
   leave out how much another training run would move the figure: verdicts need ``--seeds 3``
   or more.

    python benchmarks/bench_segmentation.py [--scenes 240] [--steps 600] [--seeds 1] [--device cpu|cuda]
        [--threads 2] [--settings all_on,shadows,...] [--keep DIR]

Prints a table and ends with one JSON line of all the figures.
"""

import argparse
import json
import shutil
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

ROOT = Path(__file__).resolve().parents[1]
ASSETS = ROOT.parent / "shared" / "assets"
YCBV, LMO = ASSETS / "ycbv_0001", ASSETS / "bop_lmo_mini"
# (library and importer name, short name, mesh, units); class index = position + 1, 0 = background
OBJECTS = [(n, n[4:], YCBV / "models" / n / "textured_simple.obj", "m")
           for n in ("002_master_chef_can", "003_cracker_box", "004_sugar_box", "006_mustard_bottle")]
OBJECTS += [(f"obj_{i:06d}", short, LMO / "models" / f"obj_{i:06d}.ply", "mm")
            for i, short in ((1, "ape"), (5, "can"), (9, "duck"))]
NAMES = [short for _, short, _, _ in OBJECTS]
SCALE = 0.5  # YCB-Video's Kinect (640x480) scaled by 1/2, edges kept
CAMERA = [1066.778 * SCALE, 1067.487 * SCALE, (312.9869 + 0.5) * SCALE - 0.5, (241.3109 + 0.5) * SCALE - 0.5,
          320, 240]
FEATURES = {"shadows": {"shadows": False}, "ambient_occlusion": {"ambient_occlusion": 0.0},
            "specular": {"specular": False}, "environment": {"environments": "uniform"},
            "table_materials": {"tables": "patterns"}, "camera": {"colour_camera": "ideal"},
            "paint": {"untextured": "as_is"}}
SETTINGS = ["all_on", *FEATURES, "plain"]
HELD_OUT = 16  # held-out synthetic scenes per setting and seed
RESAMPLES = 1000


# =========================================================================== data


def write_keypoints(folder: Path) -> Path:
    """Plain-FPS keypoint files (NAME_8_kps.txt: 8 mesh vertices; NAME_corners.txt: the box
    corners; metres, object frame) of every object in ``folder``, as the importers read them."""
    from kpgen.keypoints.files import points_text
    from kpgen.keypoints.fps import farthest_point_sampling
    from kpgen.mesh import load_model

    folder.mkdir(parents=True, exist_ok=True)
    for name, _, mesh, units in OBJECTS:
        model = load_model(mesh, units=units, name=name)
        points = model.vertices[farthest_point_sampling(model.vertices, 8)]
        (folder / f"{name}_8_kps.txt").write_text(points_text(points))
        (folder / f"{name}_corners.txt").write_text(points_text(model.corners))
    return folder


def write_library(root: Path, keypoints: Path) -> Path:
    """objects.toml of the seven objects, ids 1-7 (the class indices), with their keypoint files."""
    entries = [f'[[object]]\nid = {k}\nname = "{name}"\nmesh = "{mesh}"\nunits = "{units}"\n'
               f'keypoints = "{keypoints / f"{name}_8_kps.txt"}"\ncorners = "{keypoints / f"{name}_corners.txt"}"\n'
               for k, (name, _, mesh, units) in enumerate(OBJECTS, 1)]
    path = root / "objects.toml"
    path.write_text("\n".join(entries))
    return path


def scene_settings(name: str) -> dict:
    """The scene settings table of setting ``name`` (module docstring, 3)."""
    from kpgen.datasets.synth.presets import preset

    off = {k: v for change in FEATURES.values() for k, v in change.items()} if name == "plain" \
        else FEATURES.get(name, {})
    return {**preset("ycbv"), "intrinsics": CAMERA, **off}


def make_scenes(out: Path, library: Path, settings: dict, count: int, seed: int, workers: int) -> Path:
    """``count`` synthetic scenes of ``settings`` with dataset seed ``seed`` in ``out``."""
    from kpgen.datasets.synth.generate import Job, generate
    from kpgen.datasets.synth.settings import settings_from_dict

    out.mkdir(parents=True, exist_ok=True)
    generate(Job(library=library, out=out, num_scenes=count, settings=settings_from_dict(settings), seed=seed,
                 shard_size=500, workers=workers))
    return out


def import_real(root: Path, keypoints: Path) -> dict:
    """{"ycbv": folder, "lmo": folder}: the real frames as shards (module docstring, 2)."""
    from kpgen.datasets.convert.from_bop import from_bop
    from kpgen.datasets.convert.from_ycbv import from_ycbv
    from kpgen.render.renderer import shared_renderer

    folders = {"ycbv": root / "real_ycbv", "lmo": root / "real_lmo"}
    from_ycbv(YCBV, folders["ycbv"], shared_renderer(), split="all", keypoints_dir=keypoints)
    from_bop(LMO, "test", folders["lmo"], shared_renderer(), keypoints_dir=keypoints)
    return folders


def class_labels(instance: np.ndarray, obj_id: np.ndarray, names: dict) -> np.ndarray:
    """(H,W) uint8 class per pixel (0 = background, k = OBJECTS[k-1]) of an instance map (H,W)
    uint8 with ``obj_id`` (M,) per instance; ``names``: the dataset's object id -> name."""
    index = {name: k for k, (name, _, _, _) in enumerate(OBJECTS, 1)}
    lut = np.zeros(256, np.uint8)
    lut[1:len(obj_id) + 1] = [index.get(names[int(i)], 0) for i in obj_id]
    return lut[instance]


def load_frames(folder: Path) -> list:
    """[(rgb (H,W,3) uint8, class labels (H,W) uint8)] of a dataset, each frame resized so that
    its fx is the training camera's (area for colour, nearest for labels)."""
    from kpgen.datasets.store.shards import Dataset

    data = Dataset(folder)
    names = {o["id"]: o["name"] for o in data.objects}
    frames = []
    for i in range(len(data)):
        s = data.read(i, skip=("depth", "depth_filled"))
        labels = class_labels(s.instance, s.obj_id, names)
        factor = CAMERA[0] / float(s.K[0, 0])
        if abs(factor - 1) > 1e-3:
            size = (round(s.rgb.shape[1] * factor), round(s.rgb.shape[0] * factor))
            s.rgb = cv2.resize(s.rgb, size, interpolation=cv2.INTER_AREA)
            labels = cv2.resize(labels, size, interpolation=cv2.INTER_NEAREST)
        frames.append((s.rgb, labels))
    return frames


# =========================================================================== the network


def conv_block(cin: int, cout: int) -> nn.Sequential:
    """Two 3x3 conv + BatchNorm + ReLU."""
    return nn.Sequential(nn.Conv2d(cin, cout, 3, padding=1, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True),
                         nn.Conv2d(cout, cout, 3, padding=1, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True))


class UNet(nn.Module):
    """A compact U-Net: a 4x4 stride-4 stem (every pixel seen, once), four levels of widths w,
    2w, 4w, 8w (1/4 to 1/32 of the image), skip connections, logits upsampled bilinearly to the
    input size. The stride-4 stem keeps whole 320x240 frames affordable on a CPU."""

    def __init__(self, classes: int, width: int = 16):
        super().__init__()
        w = [width, 2 * width, 4 * width, 8 * width]
        self.stem = nn.Sequential(nn.Conv2d(3, w[0], 4, stride=4, bias=False), nn.BatchNorm2d(w[0]),
                                  nn.ReLU(inplace=True))
        self.down = nn.ModuleList([conv_block(a, b) for a, b in zip([w[0]] + w[:-1], w)])
        self.up = nn.ModuleList([conv_block(w[k + 1] + w[k], w[k]) for k in (2, 1, 0)])
        self.head = nn.Conv2d(w[0], classes, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x (B,3,H,W) float in [0, 1] -> logits (B,classes,H,W)."""
        height, width = x.shape[-2:]
        x = F.pad(x, (0, -width % 32, 0, -height % 32), mode="replicate")
        x = self.stem((x - 0.5) / 0.25)
        skips = []
        for level, block in enumerate(self.down):
            x = block(F.max_pool2d(x, 2) if level else x)
            skips.append(x)
        for block, skip in zip(self.up, reversed(skips[:-1])):
            x = block(torch.cat([F.interpolate(x, size=skip.shape[-2:], mode="bilinear"), skip], 1))
        x = F.interpolate(self.head(x), scale_factor=4, mode="bilinear")
        return x[..., :height, :width]


def to_tensor(rgb: np.ndarray, device: str) -> torch.Tensor:
    """(B,H,W,3) or (H,W,3) uint8 -> (B,3,H,W) float32 in [0, 1] on ``device``."""
    x = torch.from_numpy(np.ascontiguousarray(rgb)).to(device)
    x = x[None] if x.ndim == 3 else x
    return x.permute(0, 3, 1, 2).float() / 255


def batch(images: np.ndarray, labels: np.ndarray, size: int, crop: int, augment: str, rng, device: str) -> tuple:
    """(x (B,3,h,w) float, y (B,h,w) int64) of ``size`` random training frames (``images``
    (N,H,W,3) uint8, ``labels`` (N,H,W) uint8), whole (``crop`` 0) or random crop x crop px
    crops of them, flipped at random; ``augment`` "colour" also jitters gain (0.7-1.3, per
    channel +-10 %) and contrast (0.8-1.2)."""
    n, height, width = labels.shape
    crop_h, crop_w = (min(crop, height), min(crop, width)) if crop else (height, width)
    picks = list(zip(rng.integers(n, size=size), rng.integers(height - crop_h + 1, size=size),
                     rng.integers(width - crop_w + 1, size=size)))
    x = np.stack([images[i, top:top + crop_h, left:left + crop_w] for i, top, left in picks])
    y = np.stack([labels[i, top:top + crop_h, left:left + crop_w] for i, top, left in picks])
    flip = rng.random(size) < 0.5
    x[flip], y[flip] = x[flip, :, ::-1], y[flip, :, ::-1]
    x, y = to_tensor(x, device), torch.from_numpy(y.astype(np.int64)).to(device)
    if augment == "colour":
        gain = rng.uniform(0.7, 1.3, (size, 1, 1, 1)) * rng.uniform(0.9, 1.1, (size, 3, 1, 1))
        contrast = rng.uniform(0.8, 1.2, (size, 1, 1, 1))
        gain, contrast = (torch.tensor(v, dtype=torch.float32, device=device) for v in (gain, contrast))
        mean = x.mean(dim=(1, 2, 3), keepdim=True)
        x = ((x * gain - mean) * contrast + mean).clamp(0, 1)
    return x, y


# =========================================================================== scoring


def frame_counts(pred: np.ndarray, labels: np.ndarray) -> np.ndarray:
    """(C+1,3) int64 (intersection, predicted, labelled) pixels of one frame, per object class
    1..C and last for "objects", any class against any class (class-agnostic); pred, labels
    (H,W) class indices."""
    classes = np.arange(1, len(OBJECTS) + 1)[:, None]
    p, t = pred.reshape(1, -1) == classes, labels.reshape(1, -1) == classes
    p, t = np.vstack([p, pred.reshape(1, -1) > 0]), np.vstack([t, labels.reshape(1, -1) > 0])
    return np.stack([(p & t).sum(1), p.sum(1), t.sum(1)], axis=1)


@torch.inference_mode()
def evaluate(net: nn.Module, frames: list, device: str, chunk: int = 8) -> np.ndarray:
    """(F,C+1,3) `frame_counts` of ``net``'s argmax on each (rgb, labels) frame; frames of one
    size go through the network ``chunk`` at a time."""
    net.eval()
    counts = [None] * len(frames)
    for shape in {rgb.shape for rgb, _ in frames}:
        same = [k for k, (rgb, _) in enumerate(frames) if rgb.shape == shape]
        for part in (same[i:i + chunk] for i in range(0, len(same), chunk)):
            pred = net(to_tensor(np.stack([frames[k][0] for k in part]), device)).argmax(1).cpu().numpy()
            for k, p in zip(part, pred):
                counts[k] = frame_counts(p, frames[k][1])
    net.train()
    return np.stack(counts)


def iou(counts: np.ndarray) -> np.ndarray:
    """(...,C) pooled IoU from (...,C,3) summed counts; NaN where a class is neither labelled nor predicted."""
    inter, pred, true = counts[..., 0], counts[..., 1], counts[..., 2]
    union = (pred + true - inter).astype(np.float64)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(union > 0, inter / union, np.nan)


def miou(counts: np.ndarray) -> float:
    """mIoU over the object classes labelled in (F,C+1,3) per-frame counts."""
    pooled = counts[:, :-1].sum(0)
    return float(np.mean(iou(pooled)[pooled[:, 2] > 0]))


def objects_iou(counts: np.ndarray) -> float:
    """The class-agnostic objects IoU of (F,C+1,3) per-frame counts."""
    return float(iou(counts[:, -1].sum(0)))


def bootstrap_draws(counts: np.ndarray, strata: np.ndarray, seed: int = 0, resamples: int = RESAMPLES) -> np.ndarray:
    """(resamples,) mIoU of resampled frames and seeds. counts (S,F,C,3) per training seed and
    frame (C classes; the objects row alone gives the objects IoU); frames are resampled with
    replacement within each stratum (``strata`` (F,) labels), seeds with replacement. The
    draws depend only on the shapes, strata and ``seed``, so two settings' draws are paired.
    mIoU is over the classes labelled in all frames."""
    rng = np.random.default_rng(seed)
    n_seeds, n_frames = counts.shape[:2]
    weights = np.zeros((resamples, n_frames))
    for stratum in np.unique(strata):
        members = np.flatnonzero(strata == stratum)
        picks = members[rng.integers(len(members), size=(resamples, len(members)))]
        for b in range(resamples):
            np.add.at(weights[b], picks[b], 1)
    seed_weights = np.stack([np.bincount(rng.integers(n_seeds, size=n_seeds), minlength=n_seeds)
                             for _ in range(resamples)]) / n_seeds
    labelled = counts[0].sum(0)[:, 2] > 0
    per_seed = np.nanmean(iou(np.einsum("bf,sfck->bsck", weights, counts))[..., labelled], axis=-1)  # (B,S)
    return (per_seed * seed_weights).sum(1)


def interval(draws: np.ndarray) -> list:
    """[2.5 %, 97.5 %] percentiles, rounded."""
    return [round(float(v), 4) for v in np.percentile(draws, [2.5, 97.5])]


# =========================================================================== one setting


def train_and_score(train: list, held_out: list, real: list, args, seed: int) -> dict:
    """Train a fresh U-Net (seed ``seed``) on ``train`` frames for ``args.steps`` steps; its real
    and held-out counts and its curve [{step, real_miou, synthetic_miou}] every ``args.eval_every`` steps."""
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    images, labels = np.stack([f[0] for f in train]), np.stack([f[1] for f in train])
    net = UNet(len(OBJECTS) + 1, args.width).to(args.device)
    optimiser = torch.optim.Adam(net.parameters(), lr=2e-3)
    schedule = torch.optim.lr_scheduler.CosineAnnealingLR(optimiser, args.steps, eta_min=1e-4)
    curve, start, eval_s = [], time.perf_counter(), 0.0
    for step in range(1, args.steps + 1):
        x, y = batch(images, labels, args.batch, args.crop, args.augment, rng, args.device)
        loss = F.cross_entropy(net(x), y)
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
        schedule.step()
        if step % args.eval_every == 0 or step == args.steps:
            t = time.perf_counter()
            real_counts, synthetic_counts = evaluate(net, real, args.device), evaluate(net, held_out, args.device)
            curve.append({"step": step, "loss": round(loss.item(), 4), "real_miou": round(miou(real_counts), 4),
                          "real_objects_iou": round(objects_iou(real_counts), 4),
                          "synthetic_miou": round(miou(synthetic_counts), 4)})
            eval_s += time.perf_counter() - t
            print(f"    step {step}: loss {curve[-1]['loss']:.3f}, real mIoU {curve[-1]['real_miou']:.3f}, objects "
                  f"{curve[-1]['real_objects_iou']:.3f}, held-out "
                  f"synthetic {curve[-1]['synthetic_miou']:.3f} ({time.perf_counter() - start:.0f} s)", flush=True)
    return {"real": real_counts, "synthetic": synthetic_counts, "curve": curve,
            "train_s": time.perf_counter() - start - eval_s, "eval_s": eval_s}


def run_setting(name: str, root: Path, library: Path, real: list, args) -> dict:
    """Scenes, training and scores of one setting over the training seeds 1..args.seeds."""
    runs, data_s = [], 0.0
    for seed in range(1, args.seeds + 1):
        start = time.perf_counter()
        folder = root / name / f"seed{seed}"
        frames = load_frames(make_scenes(folder, library, scene_settings(name), args.scenes + HELD_OUT, seed,
                                         args.workers))
        train, held_out = frames[:args.scenes], frames[args.scenes:]
        data_s += time.perf_counter() - start
        runs.append(train_and_score(train, held_out, real, args, seed))
        if not args.keep:
            shutil.rmtree(folder)
        print(f"  {name} seed {seed}: real mIoU {runs[-1]['curve'][-1]['real_miou']:.3f}, held-out synthetic "
              f"{runs[-1]['curve'][-1]['synthetic_miou']:.3f}", flush=True)
    return {"real": np.stack([r["real"] for r in runs]), "synthetic": np.stack([r["synthetic"] for r in runs]),
            "curves": [r["curve"] for r in runs], "data_s": data_s, "train_s": sum(r["train_s"] for r in runs),
            "eval_s": sum(r["eval_s"] for r in runs)}


def mean_curve(curves: list) -> list:
    """The per-step mean over seeds of [{step, loss, real_miou, synthetic_miou}] curves."""
    return [{k: (p[0][k] if k == "step" else round(float(np.mean([c[k] for c in p])), 4)) for k in p[0]}
            for p in zip(*curves)]


def summary(result: dict, strata: np.ndarray) -> dict:
    """The figures of one setting (JSON-ready) and its bootstrap draws of the real mIoU and
    objects IoU under keys "draws" and "objects_draws"."""
    draws = bootstrap_draws(result["real"][..., :-1, :], strata)
    objects_draws = bootstrap_draws(result["real"][..., -1:, :], strata)
    synthetic = bootstrap_draws(result["synthetic"][..., :-1, :], np.zeros(result["synthetic"].shape[1], int))
    per_object = np.nanmean(iou(result["real"][..., :-1, :].sum(1)), axis=0)  # (C,) pooled per seed, mean over seeds
    curve = mean_curve(result["curves"])
    last = curve[-2:] if len(curve) > 1 else curve * 2
    return {"real_miou": round(float(np.mean([miou(c) for c in result["real"]])), 4), "real_interval": interval(draws),
            "real_objects_iou": round(float(np.mean([objects_iou(c) for c in result["real"]])), 4),
            "real_objects_interval": interval(objects_draws),
            "real_iou": {n: round(float(v), 4) for n, v in zip(NAMES, per_object)},
            "real_miou_ycbv": round(float(np.mean(per_object[:4])), 4),
            "real_miou_lmo": round(float(np.mean(per_object[4:])), 4),
            "synthetic_miou": round(float(np.mean([miou(c) for c in result["synthetic"]])), 4),
            "synthetic_interval": interval(synthetic), "curve": curve,
            "last_change": {key: round(last[1][key] - last[0][key], 4)
                            for key in ("real_miou", "real_objects_iou", "synthetic_miou")},
            "seconds": {k: round(result[f"{k}_s"], 1) for k in ("data", "train", "eval")}, "draws": draws,
            "objects_draws": objects_draws}


FIGURES = {"miou": ("real_miou", "real_interval", "draws"),
           "objects_iou": ("real_objects_iou", "real_objects_interval", "objects_draws")}


def verdict(base: list, other: list, higher: bool = True) -> str:
    """The ablation's verdict on a feature from the 95 % intervals [low, high] of all_on
    (``base``) and of the setting without it (``other``): "helps" or "hurts" only where they do
    not overlap, else "not shown to help"; ``higher``: whether a larger figure is better."""
    if base[0] > other[1]:
        return "helps" if higher else "hurts"
    if base[1] < other[0]:
        return "hurts" if higher else "helps"
    return "not shown to help"


def ablation(rows: dict) -> dict:
    """{feature or "plain": {figure: delta, its paired interval, verdict}} against "all_on", for
    the real mIoU and the real objects IoU."""
    base, out = rows["all_on"], {}
    for name, row in rows.items():
        if name == "all_on":
            continue
        out[name] = {}
        for figure, (value, bounds, draws) in FIGURES.items():
            out[name][figure] = {"delta": round(base[value] - row[value], 4),
                                 "delta_interval": interval(base[draws] - row[draws]),
                                 "verdict": verdict(base[bounds], row[bounds])}
    return out


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--settings", default=",".join(SETTINGS), help=f"comma-separated, of {', '.join(SETTINGS)}")
    parser.add_argument("--scenes", type=int, default=240, help="training scenes per setting and seed")
    parser.add_argument("--steps", type=int, help="training steps (default 600 on a CPU, 5000 on cuda)")
    parser.add_argument("--batch", type=int, default=8)
    parser.add_argument("--width", type=int, default=12, help="U-Net width of the first level (12: 0.28 M parameters)")
    parser.add_argument("--crop", type=int, default=0, help="square random training crops of this size, px; "
                                                            "0: whole frames")
    parser.add_argument("--augment", choices=("flip", "colour"), default="flip")
    parser.add_argument("--eval-every", type=int, help="steps between evaluations (default steps / 8)")
    parser.add_argument("--seeds", type=int, default=1, help="training seeds per setting")
    parser.add_argument("--device", default="cpu", help="cpu or cuda")
    parser.add_argument("--threads", type=int, default=2, help="torch threads on a CPU (at most 2 here)")
    parser.add_argument("--workers", type=int, default=2, help="scene generation processes")
    parser.add_argument("--keep", type=Path, help="keep the scenes and the real shards in this folder")
    args = parser.parse_args()
    names = args.settings.split(",")
    unknown = [n for n in names if n not in SETTINGS]
    if unknown:
        sys.exit(f"bench_segmentation: unknown settings {', '.join(unknown)}; known: {', '.join(SETTINGS)}")
    if not all(mesh.is_file() for _, _, mesh, _ in OBJECTS):
        sys.exit(f"bench_segmentation: shared assets missing under {ASSETS}")
    gpu = args.device.startswith("cuda")
    args.steps = args.steps or (5000 if gpu else 600)
    args.eval_every = args.eval_every or max(1, args.steps // 8)
    if not gpu:
        torch.set_num_threads(args.threads)

    root = args.keep or Path(tempfile.mkdtemp(prefix="bench_segmentation_"))
    root.mkdir(parents=True, exist_ok=True)
    keypoints = write_keypoints(root / "keypoints")
    library = write_library(root, keypoints)
    start = time.perf_counter()
    folders = import_real(root, keypoints)
    ycbv, lmo = load_frames(folders["ycbv"]), load_frames(folders["lmo"])
    real, strata = ycbv + lmo, np.array([0] * len(ycbv) + [1] * len(lmo))
    parameters = sum(p.numel() for p in UNet(len(OBJECTS) + 1, args.width).parameters())
    print(f"real frames: {len(ycbv)} YCB-Video + {len(lmo)} LM-O, imported in {time.perf_counter() - start:.0f} s; "
          f"U-Net of {parameters:,} parameters", flush=True)

    rows = {}
    for name in names:
        start = time.perf_counter()
        rows[name] = summary(run_setting(name, root, library, real, args), strata)
        rows[name]["seconds"]["total"] = round(time.perf_counter() - start, 1)
    verdicts = ablation(rows) if "all_on" in rows else {}

    frames = f"{args.crop} px crops" if args.crop else "whole frames"
    print(f"\nbudget: {args.steps} steps of batch {args.batch} ({frames}, {args.augment}), "
          f"{args.scenes} scenes per setting and seed, {args.seeds} seed(s), {args.device}")
    print(f"{'setting':<18} {'real mIoU':>9} {'95 % interval':>15} {'ycbv':>6} {'lmo':>6} {'objects':>7} "
          f"{'95 % interval':>15} {'synth':>6} {'last d real':>11} {'last d obj':>10} {'last d syn':>10} {'min':>5}")
    for name, row in rows.items():
        change = row["last_change"]
        print(f"{name:<18} {row['real_miou']:>9.3f} [{row['real_interval'][0]:.3f}, {row['real_interval'][1]:.3f}] "
              f"{row['real_miou_ycbv']:>6.3f} {row['real_miou_lmo']:>6.3f} {row['real_objects_iou']:>7.3f} "
              f"[{row['real_objects_interval'][0]:.3f}, {row['real_objects_interval'][1]:.3f}] "
              f"{row['synthetic_miou']:>6.3f} {change['real_miou']:>+11.3f} {change['real_objects_iou']:>+10.3f} "
              f"{change['synthetic_miou']:>+10.3f} {row['seconds']['total'] / 60:>5.1f}")
    if verdicts:
        print(f"\ngain of the feature(s), all_on - this, paired\n{'setting':<18} {'real mIoU':<40} real objects IoU")
    for name, v in verdicts.items():
        cells = [f"{f['delta']:+.3f} [{f['delta_interval'][0]:+.3f}, {f['delta_interval'][1]:+.3f}] {f['verdict']}"
                 for f in v.values()]
        print(f"{name:<18} {cells[0]:<40} {cells[1]}")
    if args.seeds == 1 and verdicts:
        print("note: one training seed, so the intervals resample frames only (views of one YCB-Video scene and "
              "one LM-O frame) and leave out the training spread; verdicts need --seeds 3 or more")
    print(f"\nreal IoU per object\n{'setting':<18} " + " ".join(f"{n:>15}" for n in NAMES))
    for name, row in rows.items():
        print(f"{name:<18} " + " ".join(f"{row['real_iou'][n]:>15.3f}" for n in NAMES))
    for row in rows.values():
        del row["draws"], row["objects_draws"]
    print(json.dumps({"benchmark": "segmentation", "scenes": args.scenes, "held_out_scenes": HELD_OUT,
                      "steps": args.steps, "batch": args.batch, "crop": args.crop, "augment": args.augment,
                      "resolution": CAMERA[4:], "seeds": args.seeds, "device": args.device,
                      "real_frames": {"ycbv": len(ycbv), "lmo": len(lmo)}, "objects": NAMES,
                      "settings": rows, "ablation": verdicts}))
    if not args.keep:
        shutil.rmtree(root)


if __name__ == "__main__":
    main()
