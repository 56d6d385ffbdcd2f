"""FFB6D's training losses: focal loss on segmentation, L1 on keypoint and centre offsets."""

import torch
import torch.nn.functional as F

from kpgen.model.settings import LossWeights


def focal_loss(logits: torch.Tensor, labels: torch.Tensor, gamma: float = LossWeights.gamma) -> torch.Tensor:
    """Mean focal loss (Lin et al. 2017) of (B,C,N) logits against (B,N) int64 labels."""
    log_p = F.log_softmax(logits.float(), dim=1)
    log_pt = log_p.gather(1, labels.unsqueeze(1)).squeeze(1)
    return (-(1.0 - log_pt.exp()) ** gamma * log_pt).mean()


def offset_loss(predicted: torch.Tensor, target: torch.Tensor, on_object: torch.Tensor) -> torch.Tensor:
    """L1 offset loss over object points, normalised per point and averaged over the batch.

    predicted, target (B,...,N,3) metres; on_object (B,N) bool. Each sample's loss is the
    summed absolute error of its object points divided by their number (times the leading
    keypoint axis, if any), so it does not grow with the number of points or the batch.
    """
    error = (predicted.float() - target.float()).abs().sum(dim=-1)  # (B, ..., N)
    mask = on_object.float()
    while mask.dim() < error.dim():
        mask = mask.unsqueeze(1)
    per_sample = (error * mask).flatten(1).sum(dim=1)
    count = mask.expand_as(error).flatten(1).sum(dim=1)
    return (per_sample / count.clamp(min=1.0)).mean()


def ffb6d_loss(outputs: dict, labels: torch.Tensor, keypoint_target: torch.Tensor,
               center_target: torch.Tensor, weights: LossWeights = LossWeights()) -> dict:
    """The weighted total and its parts.

    outputs: the network's ``seg`` (B,C,N), ``keypoint_offset`` (B,K,N,3), ``center_offset``
    (B,N,3); labels (B,N) int64 (0 = background); targets with the outputs' shapes.
    """
    on_object = labels > 0
    parts = {
        "segmentation": focal_loss(outputs["seg"], labels, weights.gamma),
        "keypoints": offset_loss(outputs["keypoint_offset"], keypoint_target, on_object),
        "center": offset_loss(outputs["center_offset"], center_target, on_object),
    }
    parts["total"] = (weights.segmentation * parts["segmentation"] + weights.keypoints * parts["keypoints"]
                      + weights.center * parts["center"])
    return parts
