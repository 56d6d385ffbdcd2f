"""Least-squares rigid fitting of voted keypoints (numpy, float64).

FFB6D turns the voted keypoints and centre of an instance (camera frame) and the same points
on the model (object frame) into a pose with the closed-form least-squares solution of

    min_{R in SO(3), t}  sum_i w_i |R p_i + t - q_i|^2

(Kabsch / Umeyama without scale): with weighted centroids p0, q0 and the cross-covariance
H = sum_i w_i (p_i - p0)(q_i - q0)^T = U S V^T, R = V diag(1, 1, d) U^T with
d = sign(det(V U^T)), t = q0 - R p0. The factor d turns the best orthogonal matrix into the best
rotation when the plain solution V U^T would be a reflection (det = -1), which happens with
mirrored, noisy or nearly planar point sets.

Poses are object to camera, metres: X_cam = R @ X_obj + t.
"""

from __future__ import annotations

import numpy as np


def _array(x, name: str) -> np.ndarray:
    """``x`` (numpy, list or CPU/CUDA torch tensor) as a float64 array."""
    if hasattr(x, "detach"):
        x = x.detach().cpu().numpy()
    return np.asarray(x, dtype=np.float64)


def fit_rigid(model_points, observed, weights=None) -> tuple[np.ndarray, np.ndarray]:
    """Rotation R (3,3) and translation t (3,) m minimising sum_i w_i |R p_i + t - q_i|^2.

    model_points (K,3) p_i, object frame; observed (K,3) q_i, camera frame; weights (K,) >= 0
    or None (all 1). K >= 3 points with positive weight; det(R) = +1 always. Rows where either
    array is not finite are ignored. Raises ValueError on bad shapes or fewer than 3 usable
    points. The solution is unique when the usable points are not collinear.
    """
    p = _array(model_points, "model_points")
    q = _array(observed, "observed")
    if p.ndim != 2 or p.shape[1] != 3 or p.shape != q.shape:
        raise ValueError(f"model_points and observed must both be (K,3), got {p.shape} and {q.shape}")
    w = np.ones(len(p)) if weights is None else _array(weights, "weights").reshape(-1)
    if w.shape != (len(p),):
        raise ValueError(f"weights must be ({len(p)},), got {w.shape}")
    if np.any(w < 0):
        raise ValueError("weights must be >= 0")
    use = np.isfinite(p).all(1) & np.isfinite(q).all(1) & np.isfinite(w) & (w > 0)
    if use.sum() < 3:
        raise ValueError(f"need at least 3 finite points with positive weight, got {int(use.sum())}")
    p, q, w = p[use], q[use], w[use]
    w = w / w.sum()
    p0, q0 = w @ p, w @ q
    h = (p - p0).T @ ((q - q0) * w[:, None])
    u, _, vt = np.linalg.svd(h)
    d = np.sign(np.linalg.det(vt.T @ u.T)) or 1.0
    r = vt.T @ np.diag([1.0, 1.0, d]) @ u.T
    return r, q0 - r @ p0


def pose_from_keypoints(model_keypoints, model_center, voted, weights=None) -> tuple[np.ndarray, np.ndarray]:
    """Pose (R (3,3), t (3,) m) of one instance from its voted keypoints and centre.

    model_keypoints (K,3) and model_center (3,) in the object frame (m); voted (K+1,3) in the
    camera frame, the K keypoints first and the centre last (the order of
    `kpgen.model.pose.voting.vote_keypoints`); weights (K+1,) or None. Rows of ``voted`` that are
    NaN (no votes) are skipped.
    """
    kp = _array(model_keypoints, "model_keypoints").reshape(-1, 3)
    ctr = _array(model_center, "model_center").reshape(1, 3)
    voted = _array(voted, "voted")
    if voted.shape != (len(kp) + 1, 3):
        raise ValueError(f"voted must be ({len(kp) + 1},3) for {len(kp)} keypoints plus the centre, "
                         f"got {voted.shape}")
    return fit_rigid(np.concatenate([kp, ctr]), voted, weights)


def rotation_error_deg(r_est, r_gt) -> float:
    """Angle (degrees) of the rotation r_est r_gt^T, both (3,3)."""
    c = (np.trace(_array(r_est, "r_est") @ _array(r_gt, "r_gt").T) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))
