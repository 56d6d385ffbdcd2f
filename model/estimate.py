"""From FFB6D's per-point outputs to 6D poses: instances, keypoint votes, least squares, ICP.

1. Each point takes its most likely class; the centre votes of each class are clustered by
   MeanShift, so several instances of one object become several estimates.
2. Per instance, MeanShift finds one vote per keypoint and one for the centre.
3. The object's model keypoints and centre are fitted to the voted ones (Kabsch with the
   reflection fix); optionally ICP refines the pose on the instance's points.
"""

from dataclasses import dataclass

import numpy as np
import torch

from kpgen.model.fitting import pose_from_keypoints
from kpgen.model.voting import instances_from_predictions, vote_instances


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


def estimate_poses(points, seg_logits, center_offset, keypoint_offset, objects: dict,
                   min_points: int = 30, bandwidth: float = 0.04, refine=None) -> list:
    """Pose estimates of one frame.

    points (N,3) m camera frame; seg_logits (C,N); center_offset (N,3); keypoint_offset
    (K,N,3); objects: id -> (model keypoints (K,3), model centre (3,)) in metres, object
    frame. ``refine``, when given, is called as ``refine(obj_id, observed (n,3), R, t) ->
    (R, t)`` (see `kpgen.model.refine`). Classes without an object entry are ignored.
    """
    points = torch.as_tensor(points, dtype=torch.float32)
    labels = torch.as_tensor(seg_logits).argmax(dim=0)
    found = [(c, m) for c, m in instances_from_predictions(points, labels, center_offset, min_points=min_points,
                                                           bandwidth=bandwidth) if c in objects]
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


def oracle_outputs(labels, keypoint_offset, center_offset, n_classes: int) -> tuple:
    """Network-shaped outputs that say exactly the ground truth: one-hot logits (C,N) of
    labels (N,), and the true offsets. The oracle pipeline of the evaluation."""
    labels = torch.as_tensor(labels, dtype=torch.int64)
    logits = torch.nn.functional.one_hot(labels, n_classes).T.float() * 10.0
    return logits, torch.as_tensor(center_offset), torch.as_tensor(keypoint_offset)
