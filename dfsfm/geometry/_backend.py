"""Tiny numpy/torch dispatch so that the geometry functions take either array type.

Every public geometry function returns the array type it was given (numpy in, numpy out;
torch in, torch out, same device and dtype).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

Array = Any  # np.ndarray | torch.Tensor


def is_torch(x: Array) -> bool:
    return isinstance(x, torch.Tensor)


def transpose(x: Array) -> Array:
    """Swap the last two axes."""
    return x.transpose(-1, -2) if is_torch(x) else np.swapaxes(x, -1, -2)


def cat(xs: list[Array], axis: int = -1) -> Array:
    return torch.cat(xs, dim=axis) if is_torch(xs[0]) else np.concatenate(xs, axis=axis)


def stack(xs: list[Array], axis: int = -1) -> Array:
    return torch.stack(xs, dim=axis) if is_torch(xs[0]) else np.stack(xs, axis=axis)


def clip(x: Array, lo: float, hi: float) -> Array:
    return torch.clamp(x, lo, hi) if is_torch(x) else np.clip(x, lo, hi)


def arccos(x: Array) -> Array:
    return torch.acos(x) if is_torch(x) else np.arccos(x)


def arctan2(y: Array, x: Array) -> Array:
    return torch.atan2(y, x) if is_torch(y) else np.arctan2(y, x)


def cross(a: Array, b: Array) -> Array:
    return torch.linalg.cross(a, b, dim=-1) if is_torch(a) else np.cross(a, b)


def norm(x: Array, axis: int = -1, keepdims: bool = False) -> Array:
    if is_torch(x):
        return torch.linalg.norm(x, dim=axis, keepdim=keepdims)
    return np.linalg.norm(x, axis=axis, keepdims=keepdims)


def ones_like(x: Array, shape: tuple[int, ...]) -> Array:
    if is_torch(x):
        return torch.ones(shape, dtype=x.dtype, device=x.device)
    return np.ones(shape, dtype=x.dtype)


def zeros_like(x: Array, shape: tuple[int, ...]) -> Array:
    if is_torch(x):
        return torch.zeros(shape, dtype=x.dtype, device=x.device)
    return np.zeros(shape, dtype=x.dtype)


def eye_like(x: Array, n: int, batch: tuple[int, ...] = ()) -> Array:
    if is_torch(x):
        return torch.eye(n, dtype=x.dtype, device=x.device).expand(*batch, n, n).clone()
    return np.broadcast_to(np.eye(n, dtype=x.dtype), (*batch, n, n)).copy()


def as_float(x: Array) -> Array:
    """Floating view of `x`: keeps float32/float64, promotes integers to float64."""
    if is_torch(x):
        return x if x.is_floating_point() else x.double()
    x = np.asarray(x)
    return x if np.issubdtype(x.dtype, np.floating) else x.astype(np.float64)


def degrees(x: Array) -> Array:
    return torch.rad2deg(x) if is_torch(x) else np.degrees(x)


def where(c: Array, a: Array, b: Array) -> Array:
    return torch.where(c, a, b) if is_torch(c) else np.where(c, a, b)
