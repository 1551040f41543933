"""Camera intrinsics: pinhole and simple-radial models (COLMAP's parameter order).

Pixel convention (project-wide): the centre of the top-left pixel is at (0, 0); a pixel spans
[-0.5, 0.5]. COLMAP puts that centre at (0.5, 0.5); the conversion lives only in
`dfsfm/sfm/colmap.py`. Camera frame: x right, y down, z forward (OpenCV).

Models and `params` layout (last axis of `params`):
- ``PINHOLE``: ``(fx, fy, cx, cy)``
- ``SIMPLE_RADIAL``: ``(f, cx, cy, k)``; distortion ``u_d = u (1 + k r^2)`` on normalised
  coordinates ``u = X / Z``, ``r^2 = |u|^2``.

`params` may carry batch dimensions `(..., P)`; `project` broadcasts them over points
`(..., N, 3)`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import _backend as B
from ._backend import Array

MODELS = {"PINHOLE": 4, "SIMPLE_RADIAL": 4}


@dataclass
class Camera:
    model: str
    width: int
    height: int
    params: Array  # (..., 4)

    def __post_init__(self):
        if self.model not in MODELS:
            raise ValueError(f"unsupported camera model {self.model!r}; expected one of {sorted(MODELS)}")
        self.params = B.as_float(self.params)
        if self.params.shape[-1] != MODELS[self.model]:
            raise ValueError(f"{self.model} takes {MODELS[self.model]} parameters, got {self.params.shape[-1]}")

    # ---- construction -----------------------------------------------------------------------
    @classmethod
    def from_K(cls, K: Array, width: int, height: int) -> "Camera":
        """PINHOLE camera from `K: (..., 3, 3)`."""
        K = B.as_float(K)
        params = B.stack([K[..., 0, 0], K[..., 1, 1], K[..., 0, 2], K[..., 1, 2]], axis=-1)
        return cls("PINHOLE", int(width), int(height), params)

    # ---- accessors ----------------------------------------------------------------------------
    @property
    def focal(self) -> Array:
        """`(..., 2)` focal lengths (fx, fy)."""
        p = self.params
        if self.model == "PINHOLE":
            return p[..., 0:2]
        return B.stack([p[..., 0], p[..., 0]], axis=-1)

    @property
    def principal_point(self) -> Array:
        """`(..., 2)` principal point (cx, cy), pixel-centre-at-0 convention."""
        p = self.params
        return p[..., 2:4] if self.model == "PINHOLE" else p[..., 1:3]

    @property
    def distortion(self) -> Array | None:
        return self.params[..., 3] if self.model == "SIMPLE_RADIAL" else None

    def K(self) -> Array:
        """`(..., 3, 3)` calibration matrix (distortion dropped)."""
        f, c = self.focal, self.principal_point
        zero = f[..., 0] * 0
        one = zero + 1
        rows = [B.stack([f[..., 0], zero, c[..., 0]]), B.stack([zero, f[..., 1], c[..., 1]]),
                B.stack([zero, zero, one])]
        return B.stack(rows, axis=-2)

    # ---- geometry -----------------------------------------------------------------------------
    def _distort(self, u: Array) -> Array:
        if self.model != "SIMPLE_RADIAL":
            return u
        k = self.params[..., 3][..., None, None]
        r2 = (u * u).sum(-1, keepdims=True)
        return u * (1 + k * r2)

    def _undistort(self, ud: Array, iterations: int = 20) -> Array:
        if self.model != "SIMPLE_RADIAL":
            return ud
        k = self.params[..., 3][..., None, None]
        u = ud
        for _ in range(iterations):  # fixed point u = ud / (1 + k |u|^2); converges for |k r^2| < 1
            r2 = (u * u).sum(-1, keepdims=True)
            u = ud / (1 + k * r2)
        return u

    def project(self, points_cam: Array, eps: float = 1e-8) -> tuple[Array, Array]:
        """Project camera-frame points.

        points_cam: `(..., N, 3)`. Returns `(pixels (..., N, 2), valid (..., N) bool)` where
        `valid` means in front of the camera (z > eps). Pixels of invalid points are finite garbage.
        """
        z = points_cam[..., 2:3]
        valid = z[..., 0] > eps
        zs = B.where(z > eps, z, z * 0 + 1)
        u = self._distort(points_cam[..., :2] / zs)
        f = self.focal[..., None, :]
        c = self.principal_point[..., None, :]
        return u * f + c, valid

    def image_to_normalized(self, pixels: Array) -> Array:
        """Undistorted normalised coordinates `(..., N, 2)` (z = 1 plane) of pixels `(..., N, 2)`."""
        f = self.focal[..., None, :]
        c = self.principal_point[..., None, :]
        return self._undistort((pixels - c) / f)

    def unproject(self, pixels: Array, depth: Array | None = None) -> Array:
        """Back-project pixels `(..., N, 2)`.

        With `depth (..., N)` (z-depth, as in the depth maps): camera-frame points `(..., N, 3)`.
        Without: rays on the z = 1 plane `(..., N, 3)`.
        """
        u = self.image_to_normalized(pixels)
        rays = B.cat([u, u[..., :1] * 0 + 1], axis=-1)
        return rays if depth is None else rays * depth[..., None]

    def scale(self, sx: float, sy: float | None = None) -> "Camera":
        """The camera of the image resized by (sx, sy): ``x' = (x + 0.5) * s - 0.5``."""
        sy = sx if sy is None else sy
        p = self.params
        if self.model == "PINHOLE":
            new = B.stack([p[..., 0] * sx, p[..., 1] * sy, (p[..., 2] + 0.5) * sx - 0.5,
                           (p[..., 3] + 0.5) * sy - 0.5], axis=-1)
        else:
            if abs(sx - sy) > 1e-6 * max(sx, sy):
                raise ValueError("SIMPLE_RADIAL has one focal length: scale x and y equally")
            new = B.stack([p[..., 0] * sx, (p[..., 1] + 0.5) * sx - 0.5, (p[..., 2] + 0.5) * sy - 0.5,
                           p[..., 3]], axis=-1)
        return Camera(self.model, int(round(self.width * sx)), int(round(self.height * sy)), new)

    def in_image(self, pixels: Array, margin: float = 0.0) -> Array:
        """`(..., N)` bool: pixel inside the image area [-0.5, W - 0.5) x [-0.5, H - 0.5), shrunk
        by `margin`."""
        x, y = pixels[..., 0], pixels[..., 1]
        return ((x >= -0.5 + margin) & (x < self.width - 0.5 - margin)
                & (y >= -0.5 + margin) & (y < self.height - 0.5 - margin))


def pixel_grid(width: int, height: int, step: int = 1, dtype=np.float64) -> np.ndarray:
    """`(H' * W', 2)` pixel centres (x, y) of every `step`-th pixel, row-major."""
    xs = np.arange(0, width, step, dtype=dtype)
    ys = np.arange(0, height, step, dtype=dtype)
    gx, gy = np.meshgrid(xs, ys)
    return np.stack([gx.ravel(), gy.ravel()], axis=-1)
