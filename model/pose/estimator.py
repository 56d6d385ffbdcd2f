"""From a checkpoint and one RGB-D frame to 6D poses: `PoseEstimator`, shared by eval and predict.

1. The input pipeline (`kpgen.model.data.pipeline.frame_inputs`) samples the frame's points,
   the same points for the same frame whoever asks, and the network predicts per point.
2. Each point takes its most likely class; the centre votes of each class are clustered by
   MeanShift, so several instances of one object become several estimates. Instances with a
   smaller share of the points than ``min_score`` are dropped, and of each object only the
   ``max_instances`` with the largest shares are kept.
3. Per instance, MeanShift finds one vote per keypoint and one for the centre.
4. The object's model keypoints and centre are fitted to the voted ones (Kabsch with the
   reflection fix); optionally ICP refines the pose on the instance's points.
"""

from dataclasses import dataclass, fields

import numpy as np
import torch

from kpgen.errors import InputError
from kpgen.model.data.dataset import collate
from kpgen.model.data.pipeline import frame_inputs
from kpgen.model.net.config import FFB6DConfig, pipeline_config
from kpgen.model.net.ffb6d import FFB6D
from kpgen.model.net.inputs import FFB6DInputs
from kpgen.model.pose.fitting import pose_from_keypoints
from kpgen.model.pose.refine import refine_icp
from kpgen.model.pose.voting import DEFAULT_BANDWIDTH, instances_from_predictions, vote_instances
from kpgen.model.settings import EstimatorOptions
from kpgen.model.train.checkpoint import load_checkpoint
from kpgen.objects import records_from_json


@dataclass
class PoseEstimate:
    """obj_id; R (3,3), t (3,) m object to camera; score in [0,1] (the instance's share of the
    points); voted (K+1,3) m camera frame, the keypoints then the centre; mask (N,) bool."""

    obj_id: int
    R: np.ndarray
    t: np.ndarray
    score: float
    voted: np.ndarray
    mask: np.ndarray


def min_instance_points(config: FFB6DConfig) -> int:
    """Fewest points that make an instance: 30 of FFB6D's 12288, in proportion for fewer."""
    return max(8, round(30 * config.n_points / 12288))


class PoseEstimator:
    """A trained network with everything that turns its outputs into poses.

    ``records``: the checkpoint's `ObjectRecord` objects (with model points); ``limits``: obj_id
    -> most instances kept (absent: no limit). `estimate` gives the poses of one frame.
    """

    def __init__(self, net: FFB6D, records: list, limits: dict, options: EstimatorOptions = EstimatorOptions(),
                 device=None):
        self.device = torch.device(device or ("cuda" if torch.cuda.is_available() else "cpu"))
        self.net = net.to(self.device).eval()
        self.config = net.config
        self.records = records
        self.objects = {r.id: r for r in records}
        self.options = options
        self.limits = limits
        self.inputs_config = pipeline_config(self.config)

    @classmethod
    def from_checkpoint(cls, path, options: EstimatorOptions = EstimatorOptions(), device=None) -> "PoseEstimator":
        """The estimator of the checkpoint at ``path``; `InputError` naming it when it is unusable."""
        ck = load_checkpoint(path)
        net, _ = network_from_checkpoint(ck, path)
        records = records_from_json(ck["objects"], path)
        return cls(net, records, instance_limits(ck, options, records), options, device)

    def estimate(self, rgb: np.ndarray, depth: np.ndarray, K: np.ndarray, source=None) -> list:
        """The `PoseEstimate` list of one frame: rgb (H,W,3) uint8, depth (H,W) float32 m (the
        hole-filled depth, 0 = none), K (3,3). `InputError` naming ``source`` (a file, a
        sample) when too few pixels have depth."""
        name = str(source or "frame")
        try:
            item = frame_inputs(rgb, depth, K, self.inputs_config, self.options.seed, name)
        except ValueError as error:
            raise InputError(str(error).removeprefix(f"{name}: "), source) from None
        with torch.no_grad():
            out = self.net(FFB6DInputs.from_batch(collate([item])).to(self.device))
        refine = self._refine if self.options.icp else None
        return estimate_poses(item["points"][:, :3], out["seg"][0].cpu(), out["center_offset"][0].cpu(),
                              out["keypoint_offset"][0].cpu(), keypoint_table(self.records),
                              min_points=min_instance_points(self.config), refine=refine,
                              min_score=self.options.min_score, limits=self.limits)

    def _refine(self, obj_id, observed, R, t):
        return refine_icp(self.objects[obj_id].model_points(), None, observed, R, t)


def instance_limits(ck: dict, options: EstimatorOptions, records: list) -> dict:
    """obj_id -> most instances kept: ``options.max_instances`` for every object when set (0: no
    limit), else the checkpoint's "most_instances" (at least one for an object of the library)."""
    if options.max_instances == 0:
        return {}
    if options.max_instances is not None:
        return {r.id: int(options.max_instances) for r in records}
    seen = ck.get("most_instances")
    if seen is None:  # a checkpoint from before the record
        return {}
    return {r.id: max(1, int(seen.get(r.id, 0))) for r in records}


def keypoint_table(records) -> dict:
    """id -> (model keypoints (K,3), model centre (3,)) of `ObjectRecord` objects: what
    `estimate_poses` fits to."""
    return {r.id: (r.keypoints, r.center) for r in records}


def estimate_poses(points, seg_logits, center_offset, keypoint_offset, objects: dict,
                   min_points: int = 30, bandwidth: float = DEFAULT_BANDWIDTH, refine=None,
                   min_score: float = 0.0, limits: dict | None = None) -> list:
    """Pose estimates of one frame.

    points (N,3) m camera frame; seg_logits (C,N); center_offset (N,3); keypoint_offset
    (K,N,3); objects: id -> (model keypoints (K,3), model centre (3,)) in metres, object
    frame. ``refine``, when given, is called as ``refine(obj_id, observed (n,3), R, t) ->
    (R, t)`` (see `kpgen.model.pose.refine`). Classes without an object entry are ignored;
    instances with a share of the points below ``min_score`` are dropped, and of an object
    with an entry in ``limits`` (id -> count) only that many, the largest, are kept.
    """
    points = torch.as_tensor(points, dtype=torch.float32)
    labels = torch.as_tensor(seg_logits).argmax(dim=0)
    found = [(c, m) for c, m in instances_from_predictions(points, labels, center_offset, min_points=min_points,
                                                           bandwidth=bandwidth) if c in objects]
    found = kept_instances(found, min_score, limits or {})
    if not found:
        return []
    masks = torch.stack([m for _, m in found])
    voted = vote_instances(points, keypoint_offset, center_offset, masks, bandwidth).double().cpu().numpy()
    estimates = []
    for (obj_id, mask), votes in zip(found, voted):
        model_keypoints, model_center = objects[obj_id]
        R, t = pose_from_keypoints(model_keypoints, model_center, votes)
        mask = mask.cpu().numpy()
        if refine is not None:
            R, t = refine(obj_id, points.numpy()[mask], R, t)
        estimates.append(PoseEstimate(int(obj_id), R, t, float(mask.mean()), votes, mask))
    return estimates


def kept_instances(found: list, min_score: float, limits: dict) -> list:
    """The (class, mask) pairs of ``found`` whose share of the points is at least ``min_score``,
    at most ``limits[class]`` of a class (those with the largest shares), in their order."""
    scores = [float(m.float().mean()) for _, m in found]
    ranked = sorted(range(len(found)), key=lambda i: -scores[i])
    taken, keep = {}, set()
    for i in ranked:
        c = found[i][0]
        if scores[i] >= min_score and taken.get(c, 0) < limits.get(c, len(found)):
            taken[c] = taken.get(c, 0) + 1
            keep.add(i)
    return [f for i, f in enumerate(found) if i in keep]


def oracle_outputs(labels, keypoint_offset, center_offset, n_classes: int) -> tuple:
    """Network-shaped outputs that say exactly the ground truth: one-hot logits (C,N) of
    labels (N,), and the true offsets. The oracle pipeline of the evaluation."""
    labels = torch.as_tensor(labels, dtype=torch.int64)
    logits = torch.nn.functional.one_hot(labels, n_classes).T.float() * 10.0
    return logits, torch.as_tensor(center_offset), torch.as_tensor(keypoint_offset)


def network_from_checkpoint(ck: dict, path=None):
    """(FFB6D with the checkpoint's weights, its FFB6DConfig); `InputError` naming ``path``
    when the weights, the network configuration and the object library do not fit together."""
    config = _network_config(ck, path)
    records = records_from_json(ck.get("objects") or [], path)
    counts = sorted({len(r.keypoints) for r in records})
    if not records or counts != [config.n_keypoints] or max(r.id for r in records) >= config.n_classes:
        raise InputError(f"checkpoint's object library ({len(records)} objects, ids "
                         f"{sorted(r.id for r in records)}, keypoints {counts}) does not fit its network "
                         f"({config.n_classes} classes, {config.n_keypoints} keypoints)", path)
    try:
        net = FFB6D(config)
    except (TypeError, ValueError) as error:
        raise InputError(f"checkpoint holds an unusable network configuration ({type(error).__name__}: "
                         f"{str(error)[:200]})", path) from None
    try:
        net.load_state_dict(ck["model"])
    except RuntimeError as error:
        first = " ".join(line.strip() for line in str(error).splitlines())[:240]
        raise InputError(f"checkpoint's weights do not fit its network configuration ({first})", path) from None
    return net, config


def _network_config(ck: dict, path) -> FFB6DConfig:
    names = {f.name for f in fields(FFB6DConfig) if f.init}
    try:
        return FFB6DConfig(**{k: tuple(v) if isinstance(v, list) else v
                              for k, v in ck["network"].items() if k in names})
    except (KeyError, TypeError, ValueError, AttributeError) as error:
        raise InputError(f"checkpoint holds an unusable network configuration ({type(error).__name__}: "
                         f"{str(error)[:200]})", path) from None
