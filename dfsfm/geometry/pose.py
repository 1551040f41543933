"""Rigid poses.

Convention: a pose is named `b_from_a` and maps points of frame `a` into frame `b`:
``x_b = R @ x_a + t``. Camera poses are `cam_from_world` (world-to-camera), as in COLMAP and in
the scene-folder `poses/<stem>.txt` files (4x4 matrices).

`Pose` holds `R: (..., 3, 3)` and `t: (..., 3)` as numpy arrays or torch tensors (all leading
dimensions are batch dimensions and broadcast). `a @ b` composes: ``c_from_a = c_from_b @ b_from_a``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import _backend as B
from ._backend import Array


@dataclass
class Pose:
    R: Array  # (..., 3, 3) rotation
    t: Array  # (..., 3) translation

    # ---- construction -----------------------------------------------------------------------
    @classmethod
    def from_matrix(cls, T: Array) -> "Pose":
        """`T: (..., 4, 4)` or `(..., 3, 4)` homogeneous matrix."""
        T = B.as_float(T)
        return cls(T[..., :3, :3], T[..., :3, 3])

    @classmethod
    def identity(cls, batch: tuple[int, ...] = (), like: Array | None = None) -> "Pose":
        like = np.zeros(1) if like is None else like
        return cls(B.eye_like(like, 3, batch), B.zeros_like(like, (*batch, 3)))

    @classmethod
    def from_Rt(cls, R: Array, t: Array) -> "Pose":
        return cls(B.as_float(R), B.as_float(t))

    # ---- accessors ----------------------------------------------------------------------------
    @property
    def shape(self) -> tuple[int, ...]:
        return tuple(self.t.shape[:-1])

    def matrix(self) -> Array:
        """`(..., 4, 4)` homogeneous matrix."""
        batch = self.shape
        top = B.cat([self.R, self.t[..., None]], axis=-1)  # (..., 3, 4)
        bottom = B.zeros_like(self.t, (*batch, 1, 4))
        bottom[..., 0, 3] = 1
        return B.cat([top, bottom], axis=-2)

    def matrix34(self) -> Array:
        """`(..., 3, 4)` matrix [R | t]."""
        return B.cat([self.R, self.t[..., None]], axis=-1)

    @property
    def center(self) -> Array:
        """Origin of frame `b` expressed in frame `a`, `-R^T t`, shape `(..., 3)`; for a
        `cam_from_world` pose, the camera centre in world coordinates."""
        return -(B.transpose(self.R) @ self.t[..., None])[..., 0]

    def __getitem__(self, idx) -> "Pose":
        return Pose(self.R[idx], self.t[idx])

    def __len__(self) -> int:
        return self.shape[0]

    # ---- algebra ------------------------------------------------------------------------------
    def inv(self) -> "Pose":
        """`a_from_b` from `b_from_a`."""
        Rt = B.transpose(self.R)
        return Pose(Rt, -(Rt @ self.t[..., None])[..., 0])

    def __matmul__(self, other: "Pose") -> "Pose":
        """Composition: ``(c_from_b @ b_from_a) = c_from_a``."""
        if not isinstance(other, Pose):
            return NotImplemented
        return Pose(self.R @ other.R, (self.R @ other.t[..., None])[..., 0] + self.t)

    def transform(self, points: Array) -> Array:
        """Apply to points `(..., N, 3)` (batch dims of the pose broadcast over N)."""
        return _apply(self.R, self.t, points)

    __call__ = transform


def _apply(R: Array, t: Array, points: Array) -> Array:
    # points: (..., N, 3); R: (..., 3, 3); t: (..., 3)
    return points @ B.transpose(R) + t[..., None, :]


def relative_pose(cam0_from_world: Pose, cam1_from_world: Pose) -> Pose:
    """`cam1_from_cam0` of two camera poses (batched)."""
    return cam1_from_world @ cam0_from_world.inv()


def similarity_transform_pose(cam_from_world: Pose, scale: float, R: Array, t: Array) -> Pose:
    """Pose of the same camera after the world is mapped by ``x' = scale * R x + t``.

    The new pose satisfies ``cam' (x') = scale * cam(x)``: rotation ``R_c R^T``, translation
    ``scale * t_c - R_c R^T t``.
    """
    Rn = cam_from_world.R @ B.transpose(R)
    tn = scale * cam_from_world.t - (Rn @ t[..., None])[..., 0]
    return Pose(Rn, tn)


def rotation_angle(R: Array) -> Array:
    """Rotation angle in degrees of rotation matrices `(..., 3, 3)` -> `(...)`."""
    # atan2 of (sin, cos) stays accurate near 0 and 180 degrees, unlike arccos of the trace.
    trace = R[..., 0, 0] + R[..., 1, 1] + R[..., 2, 2]
    axis = B.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]])
    return B.degrees(B.arctan2(0.5 * B.norm(axis), (trace - 1) / 2))


def angle_between(a: Array, b: Array) -> Array:
    """Angle in degrees between vectors `(..., 3)` and `(..., 3)`; a zero vector gives 0."""
    return B.degrees(B.arctan2(B.norm(B.cross(a, b)), (a * b).sum(-1)))


def relative_pose_error(gt_cam1_from_cam0: Pose, est_cam1_from_cam0: Pose,
                        ignore_translation_sign: bool = False) -> tuple[Array, Array]:
    """Rotation and translation-direction errors (degrees) of relative poses.

    Returns `(err_R, err_t)`, each `(...)`: the angle of ``R_gt^T R_est`` and the angle between the
    translation directions. `ignore_translation_sign` folds the error to [0, 90] (two-view
    essential-matrix sign ambiguity); SfM poses keep the sign.
    """
    err_R = rotation_angle(B.transpose(gt_cam1_from_cam0.R) @ est_cam1_from_cam0.R)
    err_t = angle_between(gt_cam1_from_cam0.t, est_cam1_from_cam0.t)
    if ignore_translation_sign:
        err_t = B.where(err_t > 90, 180 - err_t, err_t)
    return err_R, err_t


def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray = np.array([0.0, 0.0, 1.0])) -> Pose:
    """`cam_from_world` of a camera at `eye (3,)` looking at `target (3,)` (OpenCV camera axes:
    x right, y down, z forward); `up` is the world up direction."""
    eye, target, up = (np.asarray(v, dtype=np.float64) for v in (eye, target, up))
    z = target - eye
    z = z / np.linalg.norm(z)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-9:  # looking along up: pick any perpendicular
        x = np.cross(z, np.array([1.0, 0.0, 0.0]))
    x = x / np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z], axis=0)
    return Pose(R, -R @ eye)
