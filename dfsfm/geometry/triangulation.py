"""Multi-view DLT triangulation (batched).

Inputs are undistorted normalised coordinates or pixels together with the matching projection
matrices; invisible views are masked out with zero weights.
"""

from __future__ import annotations

import numpy as np
import torch

from . import _backend as B
from ._backend import Array
from .camera import Camera
from .pose import Pose


def triangulate_dlt(P: Array, x: Array, weights: Array | None = None) -> Array:
    """Linear (DLT) triangulation.

    P: `(..., V, 3, 4)` projection matrices (K [R | t], or [R | t] with normalised `x`).
    x: `(..., V, 2)` observations of each point in each view.
    weights: `(..., V)` non-negative; 0 drops a view (default all ones). At least two views need
    non-zero weight.
    Returns `X: (..., 3)` world points (homogeneous solution of the 2V x 4 system, dehomogenised).
    """
    x = B.as_float(x)
    P = B.as_float(P)
    rows_x = x[..., 0:1] * P[..., 2, :] - P[..., 0, :]  # (..., V, 4)
    rows_y = x[..., 1:2] * P[..., 2, :] - P[..., 1, :]
    if weights is not None:
        w = weights[..., None]
        rows_x, rows_y = rows_x * w, rows_y * w
    A = B.cat([rows_x, rows_y], axis=-2)  # (..., 2V, 4)
    # Normalise rows for conditioning (zero rows stay zero).
    scale = B.norm(A, axis=-1, keepdims=True)
    A = A / B.where(scale > 0, scale, scale * 0 + 1)
    if B.is_torch(A):
        _, _, Vh = torch.linalg.svd(A, full_matrices=False)
    else:
        _, _, Vh = np.linalg.svd(A, full_matrices=False)
    Xh = Vh[..., -1, :]
    return Xh[..., :3] / Xh[..., 3:4]


def track_reprojection_errors(P: np.ndarray, xy: np.ndarray, track_start: np.ndarray) -> np.ndarray:
    """Each observation's distance to the projection of its track triangulated (DLT) with the
    cameras `P (M, 3, 4)` (one per observation); tracks are rows `track_start[t]:track_start[t + 1]`
    of the observations `xy (M, 2)`, batched by length."""
    err = np.full(len(xy), np.nan)
    lengths = np.diff(track_start)
    for n in np.unique(lengths[lengths >= 2]):
        idx = track_start[:-1][lengths == n][:, None] + np.arange(n)  # (T_n, n)
        X = triangulate_dlt(P[idx], xy[idx])  # (T_n, 3)
        proj = np.einsum("tnij,tj->tni", P[idx], np.concatenate([X, np.ones((len(X), 1))], -1))
        err[idx] = np.linalg.norm(proj[..., :2] / proj[..., 2:3] - xy[idx], axis=-1)
    return err


def triangulate_views(cameras: list[Camera], poses: Pose, pixels: Array,
                      visible: Array | None = None) -> Array:
    """Triangulate tracks seen by V calibrated views.

    cameras: V cameras (distortion removed before the DLT); poses: `cam_from_world` of shape `(V,)`;
    pixels: `(N, V, 2)`; visible: `(N, V)` bool. Returns `(N, 3)` world points.
    """
    norm = B.stack([cam.image_to_normalized(pixels[:, v][None])[0] for v, cam in enumerate(cameras)],
                   axis=1)  # (N, V, 2)
    P = poses.matrix34()  # (V, 3, 4)
    w = None if visible is None else B.as_float(visible) * 1.0
    return triangulate_dlt(P[None], norm, w)
