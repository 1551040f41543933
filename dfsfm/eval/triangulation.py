"""Point-cloud metrics: similarity alignment (Umeyama) and ETH3D-style accuracy / completeness.

Conventions: points are `(N, 3)` float64 in a world frame; a similarity maps ``x' = s R x + t``
(``s > 0``, ``R`` a proper rotation). Distances and thresholds are in the units of the ground-truth
frame (metres for ETH3D and the synthetic scenes).

- accuracy(τ)     = % of reconstructed points within τ of their nearest ground-truth point;
- completeness(τ) = % of ground-truth points within τ of their nearest reconstructed point
  (the ETH3D benchmark's definitions, without its occlusion-aware masking of the scans).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree


@dataclass
class Similarity:
    """``x' = scale * R @ x + t``."""

    scale: float
    R: np.ndarray  # (3, 3)
    t: np.ndarray  # (3,)

    def apply(self, points: np.ndarray) -> np.ndarray:
        """`points (N, 3)` -> `(N, 3)`."""
        return self.scale * np.asarray(points, np.float64) @ self.R.T + self.t


def umeyama(src: np.ndarray, dst: np.ndarray, with_scale: bool = True) -> Similarity:
    """Least-squares similarity with ``dst ≈ s R src + t`` (Umeyama 1991).

    Args:
        src, dst: `(N, 3)` corresponding points, N >= 3 and not all collinear.
    Raises:
        ValueError: shapes differ, fewer than 3 points, or the points are (nearly) degenerate.
    """
    src = np.asarray(src, np.float64)
    dst = np.asarray(dst, np.float64)
    if src.shape != dst.shape or src.ndim != 2 or src.shape[1] != 3:
        raise ValueError(f"umeyama needs two (N, 3) arrays of the same shape, got {src.shape} and {dst.shape}")
    if len(src) < 3:
        raise ValueError(f"umeyama needs at least 3 points, got {len(src)}")
    mu_s, mu_d = src.mean(0), dst.mean(0)
    xs, xd = src - mu_s, dst - mu_d
    var_s = (xs ** 2).sum() / len(src)
    if var_s < 1e-18:
        raise ValueError("umeyama: the source points coincide")
    cov = xd.T @ xs / len(src)
    U, D, Vt = np.linalg.svd(cov)
    if D[1] < 1e-12 * max(D[0], 1e-300):
        raise ValueError("umeyama: the points are collinear, the rotation is not determined")
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2, 2] = -1
    R = U @ S @ Vt
    scale = float(np.trace(np.diag(D) @ S) / var_s) if with_scale else 1.0
    t = mu_d - scale * R @ mu_s
    return Similarity(scale, R, t)


def cloud_extent(points: np.ndarray) -> float:
    """Diagonal of the axis-aligned bounding box of `points (N, 3)`: the scene scale that relative
    thresholds are fractions of."""
    points = np.asarray(points, np.float64)
    if len(points) == 0:
        raise ValueError("cloud_extent of an empty cloud")
    return float(np.linalg.norm(points.max(0) - points.min(0)))


def accuracy_completeness(points: np.ndarray, gt_points: np.ndarray,
                          thresholds) -> dict[str, dict[float, float]]:
    """ETH3D-style accuracy and completeness in percent at each threshold.

    Args:
        points: `(N, 3)` reconstructed points, already in the ground-truth frame.
        gt_points: `(M, 3)` ground-truth cloud, M > 0.
        thresholds: distances, same units as the points.
    Returns:
        ``{"accuracy": {τ: %}, "completeness": {τ: %}}``; an empty reconstruction has 0 for both.
    """
    points = np.asarray(points, np.float64).reshape(-1, 3)
    gt_points = np.asarray(gt_points, np.float64).reshape(-1, 3)
    if len(gt_points) == 0:
        raise ValueError("accuracy_completeness: the ground-truth cloud is empty")
    thresholds = [float(t) for t in thresholds]
    if len(points) == 0:
        zeros = {t: 0.0 for t in thresholds}
        return {"accuracy": dict(zeros), "completeness": dict(zeros)}
    d_acc, _ = cKDTree(gt_points).query(points, k=1)
    d_comp, _ = cKDTree(points).query(gt_points, k=1)
    return {"accuracy": {t: float((d_acc <= t).mean() * 100) for t in thresholds},
            "completeness": {t: float((d_comp <= t).mean() * 100) for t in thresholds}}
